"""Track geometry: unit speed, curvature, continuity, closure and the Frenet round trip."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.sim import road as R

LOOP = R.closed_loop()


def test_default_loop_is_about_3_km_with_bends_of_75_to_200_m():
    assert 2800.0 < float(LOOP.length) < 3400.0
    radii = 1.0 / np.abs(np.asarray(LOOP.seg_kappa)[np.asarray(LOOP.seg_kappa) != 0])
    assert radii.min() == pytest.approx(75.0) and radii.max() == pytest.approx(200.0)
    assert LOOP.closed


def test_unit_speed_parametrisation():
    s = np.linspace(0.0, float(LOOP.length), 20001)[:-1].astype(np.float32)
    h = 0.5
    x1, y1, _, _ = R.pose(LOOP, s - h)
    x2, y2, _, _ = R.pose(LOOP, s + h)
    speed = np.hypot(np.asarray(x2 - x1), np.asarray(y2 - y1)) / (2 * h)
    # float32 positions ~1 km from the origin carry ~1e-4 m of rounding; a 1 m
    # chord of a 75 m arc is shorter than the arc by 2e-5.
    np.testing.assert_allclose(speed, 1.0, atol=5e-4)


def test_heading_derivative_is_curvature():
    s = np.linspace(1.0, float(LOOP.length) - 1.0, 5000).astype(np.float32)
    h = 0.25
    _, _, th1, _ = R.pose(LOOP, s - h)
    _, _, th2, _ = R.pose(LOOP, s + h)
    dth = np.angle(np.exp(1j * (np.asarray(th2) - np.asarray(th1)))) / (2 * h)
    kappa = np.asarray(R.curvature(LOOP, s))
    # Away from the joints, where the curvature jumps.
    joints = np.asarray(LOOP.seg_s0)
    far = np.min(np.abs(s[:, None] - joints[None, :]), axis=1) > 2 * h
    np.testing.assert_allclose(dth[far], kappa[far], atol=1e-4)
    assert far.mean() > 0.95


def test_continuity_at_joints_and_closure():
    for s0 in list(np.asarray(LOOP.seg_s0)[1:]) + [float(LOOP.length)]:
        before = [np.asarray(v) for v in R.pose(LOOP, np.float32(s0) - 1e-3)[:3]]
        after = [np.asarray(v) for v in R.pose(LOOP, np.float32(s0) + 1e-3)[:3]]
        assert np.hypot(after[0] - before[0], after[1] - before[1]) < 5e-3
        assert abs(np.angle(np.exp(1j * (after[2] - before[2])))) < 1e-4


def test_wrap():
    L = float(LOOP.length)
    s = jnp.asarray([-1.0, 0.0, L - 1.0, L, L + 5.0, 3 * L + 2.0], jnp.float32)
    np.testing.assert_allclose(np.asarray(R.wrap_s(LOOP, s)), [L - 1, 0, L - 1, 0, 5, 2], atol=2e-3)
    np.testing.assert_allclose(float(R.delta_s(LOOP, L - 2.0, 3.0)), 5.0, atol=1e-3)
    np.testing.assert_allclose(float(R.delta_s(LOOP, 3.0, L - 2.0)), -5.0, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(R.wrap_s(R.straight_road(), s)), np.asarray(s))


def test_frenet_round_trip_within_a_centimetre_on_bends():
    rng = np.random.default_rng(3)
    kappa = np.asarray(LOOP.seg_kappa)
    starts, lens = np.asarray(LOOP.seg_s0), np.asarray(LOOP.seg_len)
    s_list = []
    for i in np.nonzero(kappa != 0)[0]:          # every bend, the 75 m ones included
        s_list.append(starts[i] + rng.uniform(0.5, lens[i] - 0.5, 400))
    s = np.concatenate(s_list).astype(np.float32)
    d = rng.uniform(-5.25, 8.75, s.shape).astype(np.float32)
    x, y = R.frenet_to_cartesian(LOOP, s, d)
    s2, d2 = R.cartesian_to_frenet(LOOP, x, y)
    ds = np.asarray(R.delta_s(LOOP, s, s2))
    assert np.abs(ds).max() < 0.01 and np.abs(np.asarray(d2) - d).max() < 0.01


def test_frenet_offset_is_left_positive():
    road = R.straight_road()
    x, y = R.frenet_to_cartesian(road, 10.0, 3.0)
    assert float(x) == pytest.approx(10.0) and float(y) == pytest.approx(3.0)
    assert float(R.frenet_heading(road, 10.0, 0.0, 10.0, 1.0)) == pytest.approx(np.arctan2(1.0, 10.0))


def test_lanes_layout():
    lanes = R.Lanes()
    assert lanes.centres == (-3.5, 0.0, 3.5, 7.0) and lanes.edges == (-5.25, 8.75)
    np.testing.assert_array_equal(np.asarray(lanes.index(jnp.asarray([-3.4, 1.6, 1.8, 7.2]))), [-1, 0, 1, 2])


def test_pieces_that_do_not_close_are_rejected():
    with pytest.raises(ValueError, match="do not close"):
        R.from_pieces([(100.0, 0.0), (50.0, 0.01)], closed=True)
