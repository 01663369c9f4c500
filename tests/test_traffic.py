"""Traffic sanity: IDM traffic alone never collides and stays within [0, v0]."""
import jax
import jax.numpy as jnp
import pytest
from conftest import folded_rollout, make_env

from jaxfrenet.sim.collision import pairwise_overlap


@pytest.mark.slow
def test_idm_traffic_never_collides_over_1000_ticks_in_1024_scenarios():
    # One tick per step so that every tick is checked; the ego drives IDM in its
    # lane (discrete "keep"), i.e. it is one more IDM vehicle.
    env = make_env("paper", "discrete", ticks_per_step=1)
    p = env.default_params.replace(max_steps=2000)
    n = 1024

    def fold(worst, out):
        obs, state, r, te, tr, info = out
        t = state.traffic
        overlap = jax.vmap(lambda s, d, ln, w, a: pairwise_overlap(s, d, ln, w, a, env.road.length),
                           in_axes=-1)(t.s, t.d, t.length, t.width, t.active)
        too_fast = jnp.where(t.active, t.v - t.v0, -jnp.inf).max()
        too_slow = jnp.where(t.active, -t.v, -jnp.inf).max()
        return (worst[0] + overlap.any(axis=(1, 2)).sum(), jnp.maximum(worst[1], too_fast),
                jnp.maximum(worst[2], too_slow), worst[3] + info["collision"].sum())

    init = (jnp.int32(0), -jnp.inf, -jnp.inf, jnp.int32(0))
    run = folded_rollout(env, p, n, 1000, lambda k: jnp.zeros(n, jnp.int32), fold, init)
    overlaps, over_v0, under_0, ego_collisions = run(jax.random.key(0))
    assert int(overlaps) == 0
    assert float(over_v0) <= 1e-4 and float(under_0) <= 0.0
    assert int(ego_collisions) == 0
