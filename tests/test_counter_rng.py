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


@pytest.mark.parametrize("draw", [crng.bits, crng.uniform, crng.normal])
@pytest.mark.parametrize("shape", [(4,), (3, 4), (2, 5, 4)])
def test_per_environment_seeds_give_each_environment_its_own_draw(draw, shape):
    """Seeds [B, 2]: environment b's numbers are those of a draw with seed b and a last axis of 1.

    The bits are equal; the normal's log and sqrt may differ by an ulp between vector widths.
    """
    keys = jax.random.split(jax.random.key(3), shape[-1])
    seeds = crng.seed_from_key(keys)
    assert seeds.shape == (shape[-1], 2) and crng.is_key_batch(keys) and not crng.is_key_batch(keys[0])
    together = np.asarray(draw(seeds, shape, 5, offset=2))
    for b in range(shape[-1]):
        alone = np.asarray(draw(crng.seed_from_key(keys[b]), shape[:-1] + (1,), 5, offset=2))
        if draw is crng.normal:
            np.testing.assert_allclose(together[..., b], alone[..., 0], rtol=1e-6, atol=1e-7)
        else:
            np.testing.assert_array_equal(together[..., b], alone[..., 0])
    # Raw uint32 keys count as keys too, one [2] or a batch [B, 2].
    raw = jax.random.split(jax.random.PRNGKey(3), shape[-1])
    assert crng.is_key_batch(raw) and not crng.is_key_batch(raw[0])


def test_per_environment_seeds_need_the_environment_axis_last():
    seeds = crng.seed_from_key(jax.random.split(jax.random.key(0), 4))
    with pytest.raises(ValueError, match="last axis is the environment axis"):
        crng.uniform(seeds, (4, 3))
