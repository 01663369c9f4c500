"""IDM and the leader search against Treiber's formula and a brute-force NumPy search."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.sim.idm import IDMParams, equilibrium_gap, find_leaders, idm_acceleration

P = IDMParams()


def treiber(v, v0, gap, vl, a=1.0, b=1.7, T=1.6, s0=2.0, delta=4.0):
    """Treiber, Hennecke & Helbing (2000), in float64."""
    s_star = s0 + np.maximum(0.0, v * T + v * (v - vl) / (2 * np.sqrt(a * b)))
    return a * (1 - (v / v0) ** delta - (s_star / gap) ** 2)


def test_defaults_are_the_paper_codes():
    assert (P.a_max, P.b, P.time_headway, P.min_gap, P.delta) == (1.0, 1.7, 1.6, 2.0, 4.0)


def test_matches_treiber_formula():
    rng = np.random.default_rng(1)
    v = rng.uniform(0, 30, 5000)
    v0 = rng.uniform(5, 35, 5000)
    gap = rng.uniform(3, 200, 5000)
    vl = rng.uniform(0, 30, 5000)
    expected = np.maximum(treiber(v, v0, gap, vl), -P.max_decel)
    got = idm_acceleration(v, v0, gap, vl, P)
    np.testing.assert_allclose(np.asarray(got), expected, rtol=2e-5, atol=2e-5)


def test_traced_delta_takes_the_general_power():
    f = jax.jit(lambda d: idm_acceleration(10.0, 20.0, 50.0, 10.0, IDMParams(delta=d)))
    assert float(f(4.0)) == pytest.approx(float(idm_acceleration(10.0, 20.0, 50.0, 10.0)), rel=1e-5)
    assert float(f(2.0)) == pytest.approx(treiber(10.0, 20.0, 50.0, 10.0, delta=2.0), rel=1e-5)


def test_zero_at_equilibrium_gap():
    v0 = 20.0
    for v in (1.0, 5.0, 10.0, 15.0, 19.0):
        s_eq = float(equilibrium_gap(v, v0))
        expected = (2.0 + 1.6 * v) / np.sqrt(1 - (v / v0) ** 4)
        assert s_eq == pytest.approx(expected, rel=1e-6)
        assert abs(float(idm_acceleration(v, v0, s_eq, v))) < 1e-5


def test_free_road_converges_to_desired_speed():
    def body(v, _):
        a = idm_acceleration(v, 25.0, jnp.inf, 0.0, P)
        return v + 0.1 * a, v
    v_end, trace = jax.lax.scan(body, jnp.float32(0.0), None, length=3000)
    assert float(v_end) == pytest.approx(25.0, abs=0.05)
    assert float(trace.max()) <= 25.0 + 1e-4
    assert float(idm_acceleration(0.0, 25.0, jnp.inf, jnp.nan)) == pytest.approx(1.0)


def test_tiny_or_negative_gap_demands_the_braking_limit():
    for gap in (0.0, -3.0, 1e-6):
        assert float(idm_acceleration(10.0, 20.0, gap, 10.0, P)) == pytest.approx(-P.max_decel)
    assert np.isfinite(float(idm_acceleration(0.0, 20.0, 0.0, 0.0, P)))


def _brute_leaders(s, d, length, width, active, L):
    n = len(s)
    idx = np.full(n, -1)
    gap = np.full(n, np.inf)
    for i in range(n):
        if not active[i]:
            continue
        for j in range(n):
            if j == i or not active[j]:
                continue
            ds = (s[j] - s[i]) % L if L else s[j] - s[i]
            if L and ds > L / 2:
                ds -= L
            if ds > 0 and abs(d[j] - d[i]) < 0.5 * (width[i] + width[j]):
                g = ds - 0.5 * (length[i] + length[j])
                if g < gap[i]:
                    gap[i], idx[i] = g, j
    return idx, gap


@pytest.mark.parametrize("L", [None, 400.0])
def test_find_leaders_matches_brute_force_with_wrap(L):
    rng = np.random.default_rng(2)
    for _ in range(20):
        n = 12
        s = rng.uniform(0, 400.0, n).astype(np.float32)
        d = rng.choice([-3.5, 0, 3.5, 7.0], n).astype(np.float32) + rng.normal(0, 0.3, n).astype(np.float32)
        length = rng.uniform(4, 10, n).astype(np.float32)
        width = np.full(n, 2.0, np.float32)
        active = rng.uniform(size=n) < 0.8
        idx, gap = find_leaders(s, d, length, width, active, L)
        e_idx, e_gap = _brute_leaders(s, d, length, width, active, L)
        np.testing.assert_array_equal(np.asarray(idx), e_idx)
        np.testing.assert_allclose(np.asarray(gap), e_gap, atol=1e-3)


def test_leader_across_the_loop_seam():
    s = np.array([399.0, 5.0], np.float32)   # the second is 6 m ahead of the first, across s = 0
    idx, gap = find_leaders(s, np.zeros(2), np.full(2, 4.0), np.full(2, 2.0), np.ones(2, bool), 400.0)
    assert int(idx[0]) == 1 and float(gap[0]) == pytest.approx(2.0, abs=1e-3)
    # "Ahead" means within half a loop: the first car is 6 m behind the second, not 394 m ahead.
    assert int(idx[1]) == -1 and np.isinf(float(gap[1]))
