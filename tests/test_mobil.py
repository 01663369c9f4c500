"""MOBIL incentive and safety against hand computation and simple scenes."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.sim.idm import IDMParams, idm_acceleration
from jaxfrenet.sim.mobil import MOBILParams, evaluate_lane_change, mobil_decision, mobil_incentive, mobil_safe


def test_incentive_formula():
    inc = mobil_incentive(0.1, 0.9, -0.2, -0.6, -0.5, 0.0, politeness=0.5)
    assert float(inc) == pytest.approx((0.9 - 0.1) + 0.5 * ((-0.6 + 0.2) + (0.0 + 0.5)))
    assert bool(mobil_safe(-1.9, 2.0)) and not bool(mobil_safe(-2.1, 2.0))
    p = MOBILParams(politeness=0.5, threshold=0.2, b_safe=2.0)
    assert bool(mobil_decision(0.3, -1.0, p)) and not bool(mobil_decision(0.1, -1.0, p))
    assert not bool(mobil_decision(3.0, -2.5, p))


def _scene(others):
    """One changer at s=0, d=0, v=15 (v0 30); others = [(s, d, v)]."""
    s, d, v = (np.asarray(x, np.float32) for x in zip(*others))
    n = len(s)
    f = lambda x: jnp.asarray(x, jnp.float32)
    return dict(ds=f(s), d_others=f(d), d_self=f(0.0), v_self=f(15.0), v_others=f(v),
                length_self=f(5.0), length_others=f(np.full(n, 5.0)), width_self=f(2.0),
                width_others=f(np.full(n, 2.0)), valid=jnp.ones(n, bool), v0_self=f(30.0),
                v0_others=f(np.full(n, 30.0)), idm_self=IDMParams(), idm_others=IDMParams())


def test_slow_leader_and_free_left_lane_means_change():
    scene = _scene([(20.0, 0.0, 5.0)])          # a slow car 15 m ahead in our lane
    change, inc, a_n = evaluate_lane_change(d_target=jnp.float32(3.5), mobil=MOBILParams(), **scene)
    assert bool(change) and float(inc) > 0.2
    a_now = idm_acceleration(15.0, 30.0, 15.0, 5.0)
    a_free = idm_acceleration(15.0, 30.0, jnp.inf, 0.0)
    assert float(inc) == pytest.approx(float(a_free - a_now), rel=1e-5)   # nobody else affected


def test_close_fast_follower_in_target_lane_blocks_change():
    scene = _scene([(20.0, 0.0, 5.0), (-8.0, 3.5, 25.0)])
    change, inc, a_n = evaluate_lane_change(d_target=jnp.float32(3.5), mobil=MOBILParams(b_safe=2.0), **scene)
    assert not bool(change) and float(a_n) < -2.0


def test_occupied_target_is_never_chosen():
    scene = _scene([(20.0, 0.0, 5.0), (1.0, 3.5, 15.0)])    # a car right beside us
    change, _, _ = evaluate_lane_change(d_target=jnp.float32(3.5),
                                        mobil=MOBILParams(threshold=-100.0, b_safe=100.0), **scene)
    assert not bool(change)
