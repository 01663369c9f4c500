"""The Safe and Agile baselines drive the paper preset: safely, and in their own styles."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import make_env

from jaxfrenet import metrics as M
from jaxfrenet.agents import baselines as BL

N_SCENARIOS = 64


@pytest.fixture(scope="module")
def results():
    env = make_env("paper")
    p = env.default_params
    out = {}
    for style in ("safe", "agile"):
        act = BL.make_policy(env, p, style)

        @jax.jit
        def run(key):
            obs, st = env.reset_batch(key, p, N_SCENARIOS)

            def body(c, k):
                st, acc = c
                a = act(st, k)
                obs, st, r, te, tr, info = env.step_batch(k, st, a, p)
                return (st, M.update(acc, info)), (jnp.abs(a) <= 1.0).all()

            (st, acc), in_range = jax.lax.scan(body, (st, M.init(N_SCENARIOS)), jax.random.split(key, 80))
            return M.scores(acc), in_range.all()

        scores, in_range = run(jax.random.key(2020))
        out[style] = ({k: np.asarray(v) for k, v in scores.items()}, bool(in_range))
    return out


@pytest.mark.parametrize("style", ["safe", "agile"])
def test_baselines_finish_their_episodes_without_crashing(results, style):
    s, in_range = results[style]
    assert in_range
    assert s["done"].all() and s["success"].mean() >= 0.95
    assert s["collision"].mean() <= 0.02 and not s["offroad"].any()


def test_safe_is_safer_and_smoother_agile_is_faster(results):
    safe, agile = results["safe"][0], results["agile"][0]
    assert safe["comfort"].mean() > agile["comfort"].mean()
    assert safe["safety"].mean() > agile["safety"].mean()
    assert agile["speed"].mean() > safe["speed"].mean()


def test_unknown_style_and_wrong_mode_are_rejected():
    with pytest.raises(ValueError, match="unknown baseline style"):
        BL.make_policy(make_env("paper"), make_env("paper").default_params, "reckless")
    env = make_env("paper", "discrete")
    with pytest.raises(ValueError, match="continuous"):
        BL.make_policy(env, env.default_params, "safe")
