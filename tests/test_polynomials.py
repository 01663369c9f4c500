"""Quintic / quartic kernels against their boundary conditions and NumPy."""
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.sim.polynomials import polyval, quartic_coefficients, quintic_coefficients

RNG = np.random.default_rng(0)
N = 2000
T = RNG.uniform(0.5, 10.0, N).astype(np.float32)
X0, V0, A0 = (RNG.uniform(-10, 10, N).astype(np.float32) for _ in range(3))
X1, V1, A1 = (RNG.uniform(-10, 10, N).astype(np.float32) for _ in range(3))


def _close(actual, expected, scale, rtol=1e-5):
    """float32-level agreement: within ~80 ulps of the magnitude of the summed terms
    (Horner evaluation cancels terms of ~300 to reach end values of ~1)."""
    err = np.abs(np.asarray(actual, np.float64) - expected)
    worst = np.max(err / scale)
    assert worst <= rtol, f"error {worst:.2e} x scale exceeds {rtol:.0e}"


def test_quintic_meets_all_six_boundary_conditions():
    c = quintic_coefficients(X0, V0, A0, X1, V1, A1, T)
    assert c.shape == (N, 6) and c.dtype == jnp.float32
    # Magnitude of the terms that are summed, for a float32 tolerance.
    scale = 10.0 * (1 + T + T**2) + np.abs(np.asarray(c)).max(-1) * np.maximum(T, 1) ** 5
    for order, at0, atT in ((0, X0, X1), (1, V0, V1), (2, A0, A1)):
        _close(polyval(c, 0.0 * T, order), at0, scale)
        _close(polyval(c, T, order), atT, scale)


def test_quartic_meets_all_five_boundary_conditions_and_leaves_end_free():
    c = quartic_coefficients(X0, V0, A0, V1, A1, T)
    assert c.shape == (N, 5)
    scale = 10.0 * (1 + T + T**2) + np.abs(np.asarray(c)).max(-1) * np.maximum(T, 1) ** 4
    for order, at0 in ((0, X0), (1, V0), (2, A0)):
        _close(polyval(c, 0.0 * T, order), at0, scale)
    _close(polyval(c, T, 1), V1, scale)
    _close(polyval(c, T, 2), A1, scale)
    # The end position is whatever the dynamics give: the integral of v(t).
    c64 = np.asarray(c, np.float64)
    x_end = sum(c64[:, k] * T.astype(np.float64) ** k for k in range(5))
    _close(polyval(c, T, 0), x_end, scale)


def test_no_nan_for_the_whole_duration_range():
    Ts = np.linspace(0.5, 10.0, 97, dtype=np.float32)
    for c in (quintic_coefficients(0.0, 25.0, -8.0, 14.0, 0.0, 0.0, Ts),
              quartic_coefficients(0.0, 25.0, -8.0, 0.0, 0.0, Ts)):
        vals = [polyval(c[:, None, :], Ts[:, None] * np.linspace(0, 1, 11)[None], o) for o in range(4)]
        assert all(np.isfinite(np.asarray(v)).all() for v in vals)


@pytest.mark.parametrize("order", [0, 1, 2, 3])
def test_polyval_matches_numpy_polyder(order):
    c = RNG.normal(size=(7, 6)).astype(np.float32)
    t = np.linspace(-2, 3, 13, dtype=np.float32)
    got = polyval(jnp.asarray(c)[:, None, :], t[None, :], order)
    assert got.shape == (7, 13)
    for i in range(7):
        p = np.polynomial.Polynomial(c[i].astype(np.float64)).deriv(order)
        np.testing.assert_allclose(np.asarray(got[i]), p(t), rtol=1e-4, atol=1e-3)


def test_known_lane_change_numbers():
    """PAPER_CODE.md §4.1: a 3.5 m lane change from rest in 5 s."""
    c = quintic_coefficients(0.0, 0.0, 0.0, 3.5, 0.0, 0.0, 5.0)
    t = np.linspace(0, 5, 5001, dtype=np.float32)
    assert float(jnp.max(polyval(c, t, 1))) == pytest.approx(1.3125, rel=1e-4)    # 15/8 * 3.5 / 5
    assert float(jnp.max(jnp.abs(polyval(c, t, 2)))) == pytest.approx(0.8083, rel=1e-3)
    assert float(jnp.max(jnp.abs(polyval(c, t, 3)))) == pytest.approx(1.68, rel=1e-3)
    assert float(polyval(c, 4.7, 0)) == pytest.approx(3.493, abs=1e-3)


def test_coefficient_axis_can_lead():
    c_last = quintic_coefficients(X0[:5], V0[:5], A0[:5], X1[:5], V1[:5], A1[:5], T[:5])
    c_first = quintic_coefficients(X0[:5], V0[:5], A0[:5], X1[:5], V1[:5], A1[:5], T[:5], axis=0)
    np.testing.assert_array_equal(np.asarray(c_first), np.asarray(c_last).T)
    np.testing.assert_allclose(np.asarray(polyval(c_first, T[:5], 1, axis=0)),
                               np.asarray(polyval(c_last, T[:5], 1)), rtol=1e-6)


def test_polyval_rejects_bad_order():
    with pytest.raises(ValueError, match="order"):
        polyval(jnp.ones(6), 1.0, order=4)
