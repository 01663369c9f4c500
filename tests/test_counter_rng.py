"""The counter-based hash generator: determinism, moments, independence."""
import jax
import numpy as np
import pytest

from jaxfrenet.sim import counter_rng as crng


def test_deterministic_by_key_and_distinct_across_keys_streams_offsets():
    s0, s1 = crng.seed_from_key(jax.random.key(0)), crng.seed_from_key(jax.random.key(1))
    a = np.asarray(crng.uniform(s0, (1000,)))
    np.testing.assert_array_equal(a, np.asarray(crng.uniform(s0, (1000,))))
    for other in (crng.uniform(s1, (1000,)), crng.uniform(s0, (1000,), stream=1),
                  crng.uniform(s0, (1000,), offset=1)):
        assert abs(np.corrcoef(a, np.asarray(other))[0, 1]) < 0.1


def test_uniform_and_normal_moments():
    seed = crng.seed_from_key(jax.random.key(7))
    u = np.asarray(crng.uniform(seed, (400_000,), minval=-2.0, maxval=3.0))
    assert u.min() >= -2.0 and u.max() < 3.0
    assert u.mean() == pytest.approx(0.5, abs=0.01) and u.var() == pytest.approx(25 / 12, rel=0.01)
    z = np.asarray(crng.normal(seed, (400_001,)))
    assert z.mean() == pytest.approx(0.0, abs=0.01) and z.std() == pytest.approx(1.0, abs=0.01)
    kurt = ((z - z.mean()) ** 4).mean() / z.var() ** 2
    assert kurt == pytest.approx(3.0, abs=0.05)
    # Tail mass beyond 3 sigma of a standard normal: 0.27 %.
    assert np.mean(np.abs(z) > 3) == pytest.approx(0.0027, abs=0.0005)


def test_no_serial_correlation():
    u = np.asarray(crng.uniform(crng.seed_from_key(jax.random.key(3)), (200_000,)))
    for lag in (1, 2, 7, 64):
        assert abs(np.corrcoef(u[:-lag], u[lag:])[0, 1]) < 0.01


def test_traced_offset():
    seed = crng.seed_from_key(jax.random.key(0))
    f = jax.jit(lambda o: crng.uniform(seed, (8,), offset=o))
    np.testing.assert_array_equal(np.asarray(f(3)), np.asarray(crng.uniform(seed, (8,), offset=3)))
