"""jaxfrenet.env.scenarios: the seeded and the named scenario sets."""
import jax
import numpy as np


def test_a_seeded_scenario_set_is_the_same_for_the_same_seed_only():
    from jaxfrenet.env.highway import HighwayEnv
    from jaxfrenet.evaluate import scenario_set
    env = HighwayEnv("paper")
    params = env.default_params
    s7a, s7b, s8 = (scenario_set(env, params, n, 16)[1] for n in ("seed:7", "seed:7", "seed:8"))
    for a, b in zip(jax.tree.leaves(s7a), jax.tree.leaves(s7b)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(s7a.ego.s), np.asarray(s8.ego.s))
    sets = {n: np.asarray(scenario_set(env, params, n, 16)[1].ego.s) for n in ("test", "development", "validation")}
    assert not np.allclose(sets["test"], sets["development"]) and not np.allclose(sets["test"], sets["validation"])
