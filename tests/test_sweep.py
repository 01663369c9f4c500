"""Sweeps in one program: ``sweep.algo.<field>=[...]`` trains every configuration x seed at once.

The sweep's members must be the runs the same hyper-parameters and seeds
train alone, its run directory must rank the configurations, and bad sweeps
must exit 2 with one line.
"""
import csv
import io
import json
import types

import jax
import numpy as np
import pytest
from conftest import assert_one_line_error
from omegaconf import OmegaConf
from test_train import train

from jaxfrenet import config as C
from jaxfrenet import evaluate as E
from jaxfrenet import runs as R
from jaxfrenet import train as T
from jaxfrenet.training.safety import Watchdog

# 6 updates of 16 envs x 8 steps in 2 chunks; no validation or evaluation: the sweep's own paths only.
TINY = ["algo=ppo", "num_envs=16", "algo.num_steps=8", "algo.num_minibatches=2", "total_timesteps=768",
        "chunk_updates=3", "eval_scenarios=0", "validation_scenarios=0", "progress=false", "tensorboard=false",
        "checkpoint_every_s=0"]
SWEEP = ["sweep.algo.learning_rate=[3e-4,1e-3]", "num_seeds=2"]


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A 2 learning rates x 2 seeds sweep, trained by the command line."""
    run_dir = tmp_path_factory.mktemp("sweep") / "run"
    out = train([*TINY, *SWEEP, f"run_dir={run_dir}"])    # compared with in-process runs: the same XLA flags
    assert out.returncode == 0, out.stderr[-3000:]
    return run_dir, out.stdout


def _params(run_dir):
    states, _, _ = R.load_run(run_dir, "last")
    return states.params


@pytest.mark.slow
def test_a_sweep_writes_one_run_with_a_ranked_table_per_configuration(swept):
    run_dir, stdout = swept
    summary = json.loads((run_dir / "summary.json").read_text())
    sweep = summary["sweep"]
    assert sweep["configurations"] == 2 and sweep["members"] == 4
    assert sweep["fields"] == {"learning_rate": [3e-4, 1e-3]}
    table = sweep["table"]
    assert sorted(e["rank"] for e in table) == [1, 2]
    assert sorted(e["learning_rate"] for e in table) == [3e-4, 1e-3]
    for e in table:
        ret = e["final_training"]["episode_return"]
        assert len(ret["per_seed"]) == 2
        if ret["low"] is not None:
            assert ret["low"] <= ret["mean"] <= ret["high"]
    assert sweep["ranked_by"] == "final training episode_return"
    # The markdown table, one row per configuration.
    assert "| rank | config | learning_rate | return | success |" in stdout
    assert sum(line.startswith("| ") and "cfg" in line for line in stdout.splitlines()) == 2
    rows = list(csv.DictReader(io.StringIO((run_dir / "metrics.csv").read_text())))
    for col in ("episode_return", "episode_return_cfg0", "episode_return_cfg1", "episode_return_cfg1_seed1",
                "success_rate_cfg0_seed0", "value_loss_cfg1"):
        assert col in rows[0], list(rows[0])
    # Each configuration's optimiser ran at its own (annealed) learning rate.
    for r in rows:
        ratio = float(r["learning_rate_cfg1"]) / float(r["learning_rate_cfg0"])
        assert ratio == pytest.approx(1e-3 / 3e-4, rel=1e-5), r
    saved = C.from_saved(OmegaConf.load(run_dir / "config.yaml"))
    assert C.sweep_fields(saved) == {"learning_rate": [3e-4, 1e-3]}


@pytest.mark.slow
def test_each_member_is_the_run_its_hyper_parameters_and_seed_train_alone(swept, tmp_path):
    run_dir, _ = swept
    single = tmp_path / "single"
    T.run([*TINY, "algo.learning_rate=1e-3", "seed=1", f"run_dir={single}"], out=io.StringIO())
    sweep, alone = _params(run_dir), _params(single)
    member = 1 * 2 + 1                        # configuration 1 (1e-3), seed 1: configuration-major
    for a, b in zip(jax.tree.leaves(sweep), jax.tree.leaves(alone)):
        np.testing.assert_allclose(np.asarray(a[member]), np.asarray(b[0]), rtol=2e-4, atol=2e-6)
    # ... and the members differ: other seed, other learning rate.
    first = jax.tree.leaves(sweep)[0]
    assert not np.allclose(first[member], first[member - 1]) and not np.allclose(first[member], first[1])


@pytest.mark.slow
def test_one_member_loads_as_an_agent_but_evaluate_does_not_pool_the_configurations(swept):
    run_dir, _ = swept
    policy, env, params, cfg = R.load_agent(run_dir, which="last", seed_index=3)     # configuration 1, seed 1
    assert callable(policy)
    with pytest.raises(R.CheckpointError, match="trained 4 member"):
        R.load_agent(run_dir, which="last", seed_index=4)
    with pytest.raises(C.ConfigError, match="is a sweep of 2 configurations"):
        E._learned("swept", [str(run_dir)], "last", {})


@pytest.mark.slow
def test_a_sweep_resumes_to_the_uninterrupted_run(swept, tmp_path):
    run_dir, _ = swept
    again = tmp_path / "again"
    cfg, _ = T.resolve([*TINY, *SWEEP, f"run_dir={again}"])
    # Asked to stop from the start: one chunk, a checkpoint, then resumed to the end.
    unwatched = Watchdog(on_hang=None, after_s=0)
    summary = T._train(cfg, False, io.StringIO(), types.SimpleNamespace(requested=True, signum=None), unwatched)
    assert summary["interrupted"]
    assert len(R.list_checkpoints(again)) == 1
    T.run([f"resume={again}"], out=io.StringIO())
    for a, b in zip(jax.tree.leaves(_params(run_dir)), jax.tree.leaves(_params(again))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("args, expected", [
    (["sweep.algo.num_minibatches=[2,4]"], "sweep.algo.num_minibatches changes the program's shape or structure"),
    (["sweep.algo.lerning_rate=[1e-3]"], "did you mean sweep.algo.learning_rate?"),
    # Known only once traced: PPO builds its network from log_std_init as a Python float.
    (["sweep.algo.log_std_init=[0,-0.5]"], "sweep.algo.log_std_init changes the program's shape or structure"),
])
def test_a_sweep_the_program_cannot_vary_exits_2_with_one_line(args, expected, tmp_path, in_process):
    assert_one_line_error(in_process(T.main, [*TINY, *args, f"run_dir={tmp_path / 'run'}"]), expected)


@pytest.mark.parametrize("args, expected", [
    (["sweep.algo.learning_rate=[]"], "empty list for sweep.algo.learning_rate"),
    (["sweep.algo.learning_rate=3e-4"], "a sweep takes a list of values"),
    (["sweep.algo.learning_rate=[fast]"], "expected numbers"),
    (["sweep.learning_rate=[1e-3]"], "did you mean sweep.algo.learning_rate?"),
    (["sweep.algo.anneal_lr=[true,false]"], "(a bool field); sweep it with separate runs"),
    (["sweep.algo.learning_rate=[1e-3,-1]"], "configuration learning_rate=-1): learning_rate=-1.0 must be > 0"),
])
def test_bad_sweeps_are_named_before_anything_is_traced(args, expected):
    with pytest.raises(C.ConfigError) as e:
        C.parse(["algo=ppo", *args])
    assert expected in str(e.value) and "\n" not in str(e.value)


def test_several_sweep_keys_make_a_grid_the_last_varying_fastest():
    cfg = C.parse(["algo=ppo", "sweep.algo.learning_rate=[1e-4,1e-3]", "sweep.algo.ent_coef=[0,0.01,0.1]"])
    grid = C.sweep_grid(cfg)
    assert len(grid) == 6 and grid[1] == {"learning_rate": 1e-4, "ent_coef": 0.01}
    assert R.num_members(cfg) == 6 and len(R.member_keys(cfg)) == 6
    assert "sweep.algo.ent_coef=[0.0,0.01,0.1]" in C.command_line(cfg)


@pytest.mark.slow
def test_a_validated_sweep_ranks_by_validation_and_scores_every_member(tmp_path):
    args = [a for a in TINY if not a.startswith(("eval_scenarios", "validation_scenarios"))]
    run_dir = tmp_path / "run"
    # Validation and development sets of one size: one compiled evaluator serves both.
    out = train([*args, "eval_scenarios=8", "validation_scenarios=8", "validations=2",
                 "sweep.algo.ent_coef=[0,0.01]", "num_seeds=2", f"run_dir={run_dir}"], timeout=420)
    assert out.returncode == 0, out.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert len(summary["evaluation"]["per_seed"]) == 4              # every member scored
    sweep = summary["sweep"]
    assert sweep["ranked_by"] == "validation val_average (last validated chunk)"
    table = sweep["table"]
    assert [e["rank"] for e in table] == [1, 2]
    assert table[0]["validation"]["mean"] >= table[1]["validation"]["mean"]
    for e in table:
        assert e["validation"]["chunk"] == 2 and len(e["evaluation_average"]["per_seed"]) == 2
    assert "| val_average | evaluation average |" in out.stdout
