"""``python -m jaxfrenet.evaluate``: the table, its files, and its errors."""
import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_one_line_error

from jaxfrenet import evaluate as E
from jaxfrenet.evaluate import PAPER_TABLE


def evaluate(args, **kw):
    return subprocess.run([sys.executable, "-m", "jaxfrenet.evaluate", *args], capture_output=True, text=True,
                          timeout=900, **kw)


@pytest.mark.parametrize("args, expected", [
    (["agents=safe", "scenarios=tset"], "choose one of test, development, validation, case1, case2, case3, all, "
                                        "seed:<int> (did you mean test?)"),
    (["agents=safe", "scenarios=seed:x"], "seed:<int> takes an integer"),
    (["agents=safe", "scenarios=seed:-1"], "must be in [0, 2**32)"),
    (["agent=safe"], "unknown key 'agent'"),
    (["agents=sage"], "bad agent 'sage'"),
    (["agents=ppo:/no/such/run"], "not a run directory"),
    (["agents=ppo:/no/such/run-*"], "no run directory matches"),
    (["agents=safe,safe"], "a label twice: safe"),
    (["agents=safe", "num_scenarios=0"], "num_scenarios: must be >= 1"),
    (["agents=safe", "env.params.densty_max=0.5"], "unknown environment parameter 'densty_max' (did you mean "
                                                   "density_max?)"),
    (["agents=safe", "env.params.density_max=nan"], "must be finite"),
])
def test_bad_input_exits_2_with_one_clear_line(args, expected, in_process):
    assert_one_line_error(in_process(E.main, args), expected)


def test_bad_input_on_the_command_line_exits_2_with_one_clear_line():
    assert_one_line_error(evaluate(["agents=sage"]), "bad agent 'sage'")


@pytest.mark.slow
def test_baselines_on_a_small_set_write_every_output_with_intervals(tmp_path):
    out = evaluate(["agents=safe,agile,random", "scenarios=seed:5", "num_scenarios=32", f"out_dir={tmp_path}"])
    assert out.returncode == 0, out.stderr[-2000:]
    assert "| Speed |" in out.stdout and "paper Safe Baseline" in out.stdout and "95 % interval" in out.stdout
    for name in ("table-seed-5.md", "table-seed-5.csv", "table-seed-5.json", "scores-seed-5.npz", "bars-seed-5.png"):
        assert (tmp_path / name).exists(), name
    t = json.loads((tmp_path / "table-seed-5.json").read_text())
    assert t["n_scenarios"] == 32 and t["scenario_seed"] == 5 and set(t["agents"]) == {"safe", "agile", "random"}
    scores = np.load(tmp_path / "scores-seed-5.npz")
    for label, a in t["agents"].items():
        assert a["kind"] == ("random" if label == "random" else "baseline")
        for k, row in a["metrics"].items():
            assert row["n_seeds"] == 1 and row["n_scenarios"] == 32
            assert row["ci95"][0] <= row["mean"] <= row["ci95"][1]
            assert row["mean"] == pytest.approx(float(scores[f"{label}/{k}"].astype(np.float64).mean()), rel=1e-5)
    m = {a: v["metrics"] for a, v in t["agents"].items()}
    assert m["random"]["success"]["mean"] < m["safe"]["success"]["mean"]        # uniform actions drive badly
    # random's Safety is far below both baselines': the paired interval excludes zero
    pair = next(c for c in t["comparisons"]["safety"] if {c["a"], c["b"]} == {"safe", "random"})
    assert pair["ci95"][0] > 0 if pair["a"] == "safe" else pair["ci95"][1] < 0


@pytest.mark.slow
def test_environment_overrides_reach_every_agent():
    """No traffic (density 0): nobody to close on, so Safety is 100 for every baseline episode."""
    from jaxfrenet.evaluate import load_agents, score_matrices
    agents = load_agents([("safe", None, None), ("agile", None, None)],
                         {"density_min": 0.0, "density_max": 0.0, "max_steps": 20})
    mats = score_matrices(agents, "seed:3", 8)
    for label in ("safe", "agile"):
        assert mats[label]["safety"].shape == (1, 8)
        np.testing.assert_array_equal(mats[label]["safety"], 100.0)


def _fake_table(means, n_seeds=1):
    """A table from synthetic score matrices: agent -> per-scenario offset on every metric."""
    from jaxfrenet.evaluate import ROWS, table
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 1, size=(n_seeds, 400))
    mats = {a: {k: np.clip(m + noise, 0, 100) for k, _, _ in ROWS} for a, m in means.items()}
    return table("test", mats, {a: "learned" if n_seeds > 1 else "baseline" for a in means}, resamples=500)


def test_bold_marks_only_a_lead_whose_interval_excludes_zero():
    from jaxfrenet.evaluate import markdown_table
    clear = _fake_table({"x": 80.0, "y": 90.0})
    assert clear["best"]["average"] == "y"
    t = markdown_table(clear)
    assert t.splitlines()[2].startswith("|  | x | y | paper Safe Baseline | paper Agile Baseline")
    assert "| Average | 80.0 [" in t and "| **90.0 [" in t
    # equal means and the same noise: every paired difference is 0, a tie
    tie = _fake_table({"x": 90.0, "y": 90.0})
    assert tie["best"]["average"] is None
    text = markdown_table(tie)
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    assert not any("**" in line for line in rows) and "Average: x ties with y (+0.0" in text
    assert PAPER_TABLE["case2"]["End-to-end RL"] == {"speed": 87, "safety": 36, "comfort": 82, "average": 68}


def test_an_evaluator_built_from_data_scores_as_evaluate_policy_does():
    """make_evaluator (the policy built from a traced agent, as training validates) gives
    evaluate_policy's scores for the same policy; the validation set is not the test set."""
    from jaxfrenet.env.highway import HighwayEnv
    from jaxfrenet.evaluate import evaluate_policy, make_evaluator, test_set, validation_set
    env = HighwayEnv("paper")
    params = env.default_params.replace(max_steps=12)
    make_act = lambda agent: (lambda s, obs, key: jnp.broadcast_to(agent["action"], (obs.shape[0], 3)))
    scores = make_evaluator(env, params, make_act)
    obs, state = test_set(env, params, 4)
    action = jnp.array([0.1, 0.0, -0.5], jnp.float32)      # ~13.8 m/s, the lane at d = 0 (or across to it)
    ours = scores({"action": action}, state, obs)
    ref = evaluate_policy(env, params, make_act({"action": action}), state=state)
    assert set(ours) == set(ref)
    for k in ref:      # params baked in against traced: XLA may fuse the sums in another order (1 ulp)
        np.testing.assert_allclose(ours[k], ref[k], rtol=1e-6, err_msg=k)
        if ref[k].dtype == bool:
            np.testing.assert_array_equal(ours[k], ref[k], err_msg=k)
    assert ours["speed"].shape == (4,) and np.isfinite(ours["average"]).all()
    # Another agent through the same compiled function: other actions, other scores.
    slow = scores({"action": jnp.array([-0.8, 0.0, -0.5], jnp.float32)}, state, obs)
    assert slow["speed"].mean() < ours["speed"].mean()
    v_obs, v_state = validation_set(env, params, 4)
    assert not np.allclose(np.asarray(v_state.ego.s), np.asarray(state.ego.s))
