"""The lattice planner: constraints of what it returns, blocked lanes, cost against NumPy."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.sim.planner import LatticeGrid, LatticeParams, candidate_grid, evaluate_candidates, plan
from jaxfrenet.sim.polynomials import polyval
from jaxfrenet.sim.road import Lanes

LANES = Lanes()
P = LatticeParams()
GRID = LatticeGrid()
EGO_L, EGO_W = 5.0, 2.0


def _random_scene(rng, B=128, N=20):
    lane = rng.integers(-1, 3, (N, B))
    others = (rng.uniform(-60, 120, (N, B)), lane * 3.5 + rng.normal(0, 0.2, (N, B)),
              rng.uniform(0, 14, (N, B)), rng.choice([4.8, 5.5, 10.0], (N, B)), np.full((N, B), 2.0),
              rng.uniform(size=(N, B)) < 0.7)
    ego_lane = rng.integers(-1, 3, B)
    ego = (rng.uniform(0, 16, B), rng.uniform(-1, 1, B), ego_lane * 3.5 + rng.normal(0, 0.3, B),
           rng.normal(0, 0.3, B), rng.normal(0, 0.2, B))
    # Nothing overlaps the ego at the start.
    hl = 0.5 * (EGO_L + others[3]) + 1.0
    clash = (np.abs(others[0]) < hl) & (np.abs(others[1] - ego[2][None]) < 3.0)
    active = others[5] & ~clash
    others = others[:5] + (active,)
    f = lambda x: jnp.asarray(x, jnp.float32)
    return tuple(f(x) for x in ego), tuple(f(x) if x.dtype != bool else jnp.asarray(x) for x in others), ego_lane


@pytest.fixture(scope="module")
def planned():
    rng = np.random.default_rng(0)
    ego, others, ego_lane = _random_scene(rng)
    v_target = jnp.asarray(rng.uniform(5, 14, ego[0].shape), jnp.float32)
    run = jax.jit(lambda e, o, vt, tl: plan(*e, vt, tl, o, EGO_L, EGO_W, LANES, P, GRID))
    return ego, others, run(ego, others, v_target, jnp.asarray(ego_lane)), v_target


def test_every_returned_trajectory_meets_its_constraints(planned):
    ego, others, p, _ = planned
    feasible = np.asarray(p.feasible)
    assert feasible.mean() > 0.5                       # the (dense, random) scene is not all blocked
    t = np.linspace(0, float(P.horizon), 601, dtype=np.float32)               # 10 ms, 30x the planner's
    T = np.asarray(p.t_f)[None, :]
    tau = np.minimum(t[:, None], T)
    lon, lat = p.lon_coeffs, p.lat_coeffs
    ev = lambda c, order, at: np.asarray(polyval(c[:, None, :], jnp.asarray(at), order, axis=0))
    after = t[:, None] > T
    s = ev(lon, 0, tau) + np.where(after, ev(lon, 1, T) * (t[:, None] - T), 0.0)
    v = ev(lon, 1, tau)
    a = np.where(after, 0.0, ev(lon, 2, tau))
    d = ev(lat, 0, tau)
    ok = feasible[None]
    assert (v[:, feasible] >= P.v_min - 1e-3).all() and (v[:, feasible] <= P.v_max + 1e-3).all()
    assert (np.abs(a[:, feasible]) <= P.a_max + 1e-3).all()
    ds, d_o, v_o, length, width, active = (np.asarray(x) for x in others)
    for j in range(ds.shape[0]):
        s_j = ds[j][None] + v_o[j][None] * t[:, None]
        overlap = ((np.abs(s - s_j) < 0.5 * (EGO_L + length[j]) + P.safety_margin)
                   & (np.abs(d - d_o[j][None]) < 0.5 * (EGO_W + width[j]) + P.safety_margin))
        assert not (overlap & active[j][None] & ok).any(), f"vehicle {j} is hit"
    # Aimed at a lane that exists.
    assert (np.abs(np.asarray(p.d_f)[feasible] - 1.75) <= 5.25 + 1e-3).all()


def test_a_blocked_lane_is_never_chosen_when_a_free_lane_exists():
    B = 32
    f = lambda x: jnp.asarray(x, jnp.float32)
    rng = np.random.default_rng(1)
    ego_lane = rng.integers(0, 2, B)                   # lanes 0 and 1: both neighbours exist
    # Far enough that a 3 s lane change clears a stopped car at 12 m/s (~36 m), near
    # enough that the lattice's slowest speed (11.9 m/s) reaches it within its 6 s horizon.
    stop_at = rng.uniform(45, 60, B)
    free = rng.choice([-1, 1], B)                      # one neighbour is free...
    # ... our lane and the other neighbour are blocked by stopped vehicles ahead.
    others = (f(np.stack([stop_at, stop_at + rng.uniform(-10, 10, B)])),
              f(np.stack([ego_lane * 3.5, (ego_lane - free) * 3.5])),
              f(np.zeros((2, B))), f(np.full((2, B), 5.0)), f(np.full((2, B), 2.0)), jnp.ones((2, B), bool))
    ego = (f(np.full(B, 12.0)), f(np.zeros(B)), f(ego_lane * 3.5), f(np.zeros(B)), f(np.zeros(B)))
    p = plan(*ego, f(np.full(B, 13.89)), jnp.asarray(ego_lane), others, EGO_L, EGO_W, LANES, P, GRID)
    assert np.asarray(p.feasible).all()
    np.testing.assert_allclose(np.asarray(p.d_f), (ego_lane + free) * 3.5, atol=1e-4)


def test_cost_of_a_hand_made_candidate_matches_numpy():
    v, a, d, dd0, ddd0 = 11.0, 0.4, 0.3, -0.2, 0.1
    v_f, d_f, t_f, v_t, d_t = 13.0, 3.5, 4.0, 13.89, 3.5
    one = lambda x: jnp.asarray([[x]], jnp.float32)
    no_one = tuple(jnp.zeros((1, 1)) for _ in range(5)) + (jnp.zeros((1, 1), bool),)
    cost, ok, _, _ = evaluate_candidates(
        *(jnp.asarray([x], jnp.float32) for x in (v, a, d, dd0, ddd0)), one(v_f), one(d_f), one(t_f),
        jnp.asarray([v_t]), jnp.asarray([d_t]), no_one, EGO_L, EGO_W, P, GRID)
    # NumPy: solve the boundary problems directly and average on the planner's samples.
    K = GRID.horizon_points
    t = float(P.horizon) * np.arange(K) / (K - 1)
    lon = np.linalg.solve([[3 * t_f**2, 4 * t_f**3], [6 * t_f, 12 * t_f**2]],
                          [v_f - v - a * t_f, -a])
    c_lon = np.array([0.0, v, a / 2, *lon])
    M = np.array([[t_f**3, t_f**4, t_f**5], [3 * t_f**2, 4 * t_f**3, 5 * t_f**4], [6 * t_f, 12 * t_f**2, 20 * t_f**3]])
    rhs = [d_f - d - dd0 * t_f - ddd0 / 2 * t_f**2, -dd0 - ddd0 * t_f, -ddd0]
    c_lat = np.array([d, dd0, ddd0 / 2, *np.linalg.solve(M, rhs)])
    P_lon, P_lat = np.polynomial.Polynomial(c_lon), np.polynomial.Polynomial(c_lat)
    tau = np.minimum(t, t_f)
    inside = t <= t_f
    sd = P_lon.deriv(1)(tau)
    sdd = np.where(inside, P_lon.deriv(2)(tau), 0.0)
    sddd = np.where(inside, P_lon.deriv(3)(tau), 0.0)
    dv = np.where(inside, P_lat.deriv(1)(tau), 0.0)
    ddv = np.where(inside, P_lat.deriv(2)(tau), 0.0)
    dddv = np.where(inside, P_lat.deriv(3)(tau), 0.0)
    dpos = P_lat(tau)
    yaw = (sd * ddv - dv * sdd) / np.maximum(sd**2 + dv**2, 1.0)
    J = (P.w_offset * np.mean((dpos - d_t) ** 2) + P.w_speed * np.mean((sd - v_t) ** 2)
         + P.w_accel * np.mean(sdd**2 + ddv**2) + P.w_jerk * np.mean(sddd**2 + dddv**2)
         + P.w_yaw_rate * np.mean(yaw**2))
    assert float(cost[0, 0]) == pytest.approx(J, rel=1e-4)
    assert bool(ok[0, 0])


def test_grid_has_the_documented_shape_and_marks_lanes_off_the_road():
    v_f, d_f, t_f, on_road = candidate_grid(jnp.asarray([13.0, 13.0]), jnp.asarray([2, 0]), LANES, P, GRID)
    assert v_f.shape == (GRID.num_candidates, 2) == (45, 2)
    d = np.asarray(d_f)
    assert set(np.round(d[:, 0], 3)) == {3.5, 7.0, 10.5} and not np.asarray(on_road)[d[:, 0] > 9, 0].any()
    assert set(np.round(np.asarray(t_f)[:, 0], 3)) == {3.0, 4.5, 6.0}


def test_factored_lattice_and_chunking_match_the_per_candidate_evaluation():
    """plan() works the lattice out per axis and in chunks; neither may change a number."""
    import dataclasses

    from jaxfrenet.sim.planner import _evaluate_grid
    rng = np.random.default_rng(3)
    ego, others, ego_lane = _random_scene(rng, B=300)
    v_target = jnp.asarray(rng.uniform(5, 14, 300), jnp.float32)
    lane = jnp.asarray(ego_lane)
    cost, ok, lon, lat, on_road, _ = _evaluate_grid(*ego, v_target, lane, others, EGO_L, EGO_W, LANES, P, GRID)
    v_f, d_f, t_f, on_road_ref = candidate_grid(v_target, lane, LANES, P, GRID)
    cost_ref, ok_ref, lon_ref, lat_ref = evaluate_candidates(
        *ego, v_f, d_f, t_f, v_target, lane.astype(jnp.float32) * LANES.width, others, EGO_L, EGO_W, P, GRID)
    np.testing.assert_array_equal(np.asarray(ok), np.asarray(ok_ref))
    np.testing.assert_array_equal(np.asarray(on_road), np.asarray(on_road_ref))
    np.testing.assert_allclose(np.asarray(cost), np.asarray(cost_ref), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(lon), np.asarray(lon_ref), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(lat), np.asarray(lat_ref), rtol=1e-6)
    assert 0.05 < np.asarray(ok).mean() < 0.95           # both outcomes are exercised
    # 300 environments = 2 full chunks of 128 and a padded one of 44.
    whole = plan(*ego, v_target, lane, others, EGO_L, EGO_W, LANES, P, dataclasses.replace(GRID, chunk=0))
    chunked = plan(*ego, v_target, lane, others, EGO_L, EGO_W, LANES, P, dataclasses.replace(GRID, chunk=128))
    for name, x, y in zip(whole._fields, whole, chunked):
        x, y = np.asarray(x), np.asarray(y)
        if x.dtype.kind == "f":          # compiled apart: the last bits of a float may differ
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)
