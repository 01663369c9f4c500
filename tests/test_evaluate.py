"""``python -m jaxfrenet.evaluate``: the table, its files, and its errors."""
import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.evaluate import PAPER_TABLE, markdown_table


def evaluate(args, **kw):
    return subprocess.run([sys.executable, "-m", "jaxfrenet.evaluate", *args], capture_output=True, text=True,
                          timeout=900, **kw)


@pytest.mark.parametrize("args, expected", [
    (["agents=safe", "scenarios=tset"], "choose one of test, validation, case1, case2, case3, all (did you mean test?)"),
    (["agent=safe"], "unknown key 'agent'"),
    (["agents=sage"], "bad agent 'sage'"),
    (["agents=ppo:/no/such/run"], "not a run directory"),
    (["agents=safe", "num_scenarios=0"], "num_scenarios: must be >= 1"),
])
def test_bad_input_exits_2_with_one_clear_line(args, expected):
    out = evaluate(args)
    assert out.returncode == 2
    err = out.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and expected in err, err


def test_baselines_on_a_small_test_set_write_every_output(tmp_path):
    out = evaluate(["agents=safe,agile,random", "scenarios=test", "num_scenarios=32", f"out_dir={tmp_path}"])
    assert out.returncode == 0, out.stderr[-2000:]
    assert "| Speed |" in out.stdout and "paper Safe Baseline" in out.stdout
    for name in ("table-test.md", "table-test.csv", "bars-test.png", "results.json"):
        assert (tmp_path / name).exists(), name
    res = json.loads((tmp_path / "results.json").read_text())["test"]
    assert set(res) == {"safe", "agile", "random"}
    for s in res.values():
        assert 0 <= s["speed"] <= 100 and 0 <= s["safety"] <= 100 and s["episodes"] == 32
    assert res["random"]["success_rate"] < res["safe"]["success_rate"]     # uniform actions drive badly


def test_markdown_table_has_the_papers_layout():
    fake = {a: {"speed": 1, "safety": 2, "comfort": 3, "average": avg, "success_rate": 100, "collision_rate": 0,
                "mean_return": 1.0} for a, avg in (("x", 90.44), ("y", 90.46))}
    t = markdown_table("test", fake)
    assert t.splitlines()[2].startswith("|  | x | y | paper Safe Baseline | paper Agile Baseline")
    assert "| Average | 90.4 | **90.5** | 65 | 52 | 62 | 69 |" in t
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
    for k in ref:
        np.testing.assert_array_equal(ours[k], ref[k], err_msg=k)
    assert ours["speed"].shape == (4,) and np.isfinite(ours["average"]).all()
    # Another agent through the same compiled function: other actions, other scores.
    slow = scores({"action": jnp.array([-0.8, 0.0, -0.5], jnp.float32)}, state, obs)
    assert slow["speed"].mean() < ours["speed"].mean()
    v_obs, v_state = validation_set(env, params, 4)
    assert not np.allclose(np.asarray(v_state.ego.s), np.asarray(state.ego.s))
