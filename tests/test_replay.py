"""Replay buffer: ring wrap-around against a NumPy reference, sampling only filled slots, memory."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfrenet.agents import replay


def _example(obs_dtype=jnp.float32):
    return {"obs": jax.ShapeDtypeStruct((2,), obs_dtype), "id": jax.ShapeDtypeStruct((), jnp.int32)}


def _batch(ids):
    ids = jnp.asarray(ids, jnp.int32)
    return {"obs": jnp.stack([ids, -ids], axis=-1).astype(jnp.float32), "id": ids}


class NumpyRing:
    """The reference: a FIFO ring written one transition at a time."""

    def __init__(self, capacity):
        self.ids = np.zeros(capacity, np.int32)
        self.pos = self.size = 0

    def add(self, ids):
        for i in ids:
            self.ids[self.pos] = i
            self.pos = (self.pos + 1) % len(self.ids)
            self.size = min(self.size + 1, len(self.ids))


@pytest.mark.parametrize("capacity, n", [(8, 4), (6, 4), (12, 3), (7, 7)],
                         ids=["contiguous", "scatter", "contiguous-3", "one-add-fills"])
def test_wraps_around_like_a_numpy_ring(capacity, n):
    buf = replay.init(_example(), capacity)
    ref = NumpyRing(capacity)
    add = jax.jit(replay.add)
    for k in range(5):
        ids = np.arange(k * n, (k + 1) * n) + 1
        buf = add(buf, _batch(ids))
        ref.add(ids)
        np.testing.assert_array_equal(np.asarray(buf.data["id"]), ref.ids)
        np.testing.assert_array_equal(np.asarray(buf.data["obs"][:, 1]), -ref.ids)  # leaves stay aligned
        assert int(buf.position) == ref.pos and int(buf.size) == ref.size


def test_explicit_wrap_contents():
    buf = replay.init(_example(), 6)
    buf = replay.add(buf, _batch([1, 2, 3, 4]))
    assert int(buf.size) == 4 and int(buf.position) == 4
    buf = replay.add(buf, _batch([5, 6, 7, 8]))        # crosses the end: 5, 6 at the tail, 7, 8 at the head
    np.testing.assert_array_equal(np.asarray(buf.data["id"]), [7, 8, 3, 4, 5, 6])
    assert int(buf.size) == 6 and int(buf.position) == 2


def test_samples_only_filled_slots_and_uniformly():
    buf = replay.init(_example(), 64)
    buf = replay.add(buf, _batch(np.arange(1, 9)))     # 8 of 64 slots filled; the rest hold id 0
    out = jax.jit(replay.sample, static_argnums=2)(buf, jax.random.key(0), 4000)
    ids = np.asarray(out["id"])
    assert ids.min() >= 1 and ids.max() <= 8, "sampled an unfilled slot"
    counts = np.bincount(ids, minlength=9)[1:]
    # 500 expected per id; binomial sd ~21, so +-100 fails only for a biased sampler.
    assert np.all(np.abs(counts - 500) < 100), counts
    np.testing.assert_array_equal(np.asarray(out["obs"][:, 0]), ids)   # rows stay whole


def test_sampling_after_wrap_covers_the_whole_ring():
    buf = replay.init(_example(), 8)
    for k in range(3):
        buf = replay.add(buf, _batch(np.arange(4 * k, 4 * k + 4) + 1))   # ids 5..12 survive
    ids = np.asarray(replay.sample(buf, jax.random.key(1), 2000)["id"])
    assert set(ids.tolist()) == set(range(5, 13))


def test_slots_name_the_env_of_contiguous_adds():
    """``sample_with_slots``: the slots are where the rows came from, and with contiguous adds of
    one row of n envs (capacity a multiple of n, after wrapping) slot i holds env i % n."""
    n, capacity = 4, 12
    buf = replay.init(_example(), capacity)
    for k in range(5):                                  # wraps once: ids encode (add k, env e)
        buf = replay.add(buf, _batch(10 * np.arange(k, k + 1).repeat(n) + np.arange(n) + 1))
    out, slots = jax.jit(replay.sample_with_slots, static_argnums=2)(buf, jax.random.key(2), 500)
    ids, slots = np.asarray(out["id"]), np.asarray(slots)
    np.testing.assert_array_equal(ids, np.asarray(buf.data["id"])[slots])
    np.testing.assert_array_equal((ids - 1) % 10, slots % n)
    assert set(slots.tolist()) == set(range(capacity))
    same = replay.sample(buf, jax.random.key(2), 500)   # the same draw as sample's
    np.testing.assert_array_equal(np.asarray(same["id"]), ids)


def test_float16_storage_round_trip_and_upcast():
    ex = {"obs": jax.ShapeDtypeStruct((3,), jnp.float16), "reward": jax.ShapeDtypeStruct((), jnp.float32)}
    buf = replay.init(ex, 4)
    x = jnp.asarray([[-1.0, 0.3333333, 0.99991], [0.123456, -0.77777, 1e-3]], jnp.float32)
    buf = replay.add(buf, {"obs": x, "reward": jnp.asarray([1.5, -2.0])})
    assert buf.data["obs"].dtype == jnp.float16
    got = replay.as_float32(jax.tree.map(lambda d: d[:2], buf.data))
    assert got["obs"].dtype == jnp.float32
    # float16 keeps 11 significant bits: error <= 2^-12 for |x| <= 1.
    assert float(jnp.max(jnp.abs(got["obs"] - x))) <= 2.0 ** -12
    np.testing.assert_array_equal(np.asarray(got["reward"]), [1.5, -2.0])


def test_memory_estimate_and_refusal():
    paper = replay.transition_example((30, 30), jnp.float16, (3,), jnp.float32)
    assert replay.transition_nbytes(paper) == 2 * 900 * 2 + 12 + 4 + 4
    assert replay.nbytes(paper, 1000) == 1000 * 3620
    assert replay.check_memory(paper, 262_144, 4.0) == 262_144 * 3620
    with pytest.raises(ValueError, match=r"6\.74 GiB = 2 seed\(s\) x 1000000 transitions x 3620 bytes"):
        replay.check_memory(paper, 1_000_000, 4.0, seeds=2)


def test_bad_sizes_raise():
    with pytest.raises(ValueError, match="capacity"):
        replay.init(_example(), 0)
    with pytest.raises(ValueError, match="cannot add 5 transitions to a buffer of capacity 4"):
        replay.add(replay.init(_example(), 4), _batch(np.arange(5)))
    assert replay.round_capacity(1000, 256) == 1024 and replay.round_capacity(1024, 256) == 1024


def test_scan_carry_and_vmap():
    """The buffer is a pytree: it goes through lax.scan as a carry and vmap over seeds."""
    def fill(key):
        buf = replay.init(_example(), 8)

        def body(b, i):
            return replay.add(b, _batch(jnp.arange(4) + 4 * i)), None

        buf, _ = jax.lax.scan(body, buf, jnp.arange(3))
        return buf, replay.sample(buf, key, 16)["id"]

    bufs, ids = jax.jit(jax.vmap(fill))(jax.random.split(jax.random.key(0), 2))
    np.testing.assert_array_equal(np.asarray(bufs.data["id"][0]), [8, 9, 10, 11, 4, 5, 6, 7])
    assert bufs.position.shape == (2,) and int(bufs.size[1]) == 8
    assert ids.shape == (2, 16) and np.all(np.asarray(ids) >= 4)


def test_invalid_add_leaves_the_buffer_unchanged():
    buf = replay.add(replay.init(_example(), 6), _batch([1, 2, 3]))
    for cap in (6, 5):                                   # contiguous and scatter paths
        b = replay.add(replay.init(_example(), cap), _batch([1, 2, 3]))
        b2 = replay.add(b, _batch([7, 8, 9]), valid=jnp.asarray(False))
        assert int(b2.position) == 3 and int(b2.size) == 3
        np.testing.assert_array_equal(np.asarray(b2.data["id"]), np.asarray(b.data["id"]))
    assert int(buf.size) == 3


def nstep_reference(rewards, terminated, truncated, n, gamma):
    """Per (start t, env b): (return, discount, index of the bootstrap step) by brute force."""
    T, B = rewards.shape
    out = {}
    for b in range(B):
        for t in range(T - n + 1):
            ret, disc = 0.0, 0.0
            for k in range(n):
                ret += gamma ** k * rewards[t + k, b]
                end = terminated[t + k, b] or truncated[t + k, b]
                if end or k == n - 1:
                    disc = 0.0 if terminated[t + k, b] else gamma ** (k + 1)
                    out[t, b] = (ret, disc, t + k)
                    break
    return out


@pytest.mark.parametrize("n, paired", [(1, False), (3, False), (3, True)])
def test_nstep_transitions_match_brute_force(n, paired):
    """``paired``: observations are (obs, [obs, -obs]) pytrees (an asymmetric critic's pair)."""
    rng = np.random.default_rng(0)
    T, B, gamma = 12, 5, 0.9
    rewards = rng.normal(size=(T, B)).astype(np.float32)
    terminated = rng.uniform(size=(T, B)) < 0.15
    truncated = (rng.uniform(size=(T, B)) < 0.15) & ~terminated
    obs = np.arange(T * B, dtype=np.float32).reshape(T, B, 1)          # obs id = 5 t + b
    final_obs = 1000 + obs                                              # "final_obs" of step t
    example = replay.transition_example((1,), jnp.float32, (), jnp.int32)
    pair = lambda o: (o, jnp.concatenate([o, -o], axis=-1)) if paired else o
    if paired:
        both = (jax.ShapeDtypeStruct((1,), jnp.float32), jax.ShapeDtypeStruct((2,), jnp.float32))
        example = example._replace(obs=both, next_obs=both)
    window = replay.nstep_init(example, n, B)
    push = jax.jit(replay.nstep_push, static_argnums=7)
    ref = nstep_reference(rewards, terminated, truncated, n, gamma)
    for t in range(T):
        window, tr, valid = push(window, pair(jnp.asarray(obs[t])), jnp.full((B,), t, jnp.int32),
                                 jnp.asarray(rewards[t]), pair(jnp.asarray(final_obs[t])),
                                 jnp.asarray(terminated[t]), jnp.asarray(terminated[t] | truncated[t]), gamma)
        assert bool(valid) == (t >= n - 1)
        if t < n - 1:
            continue
        start = t - n + 1
        if paired:
            np.testing.assert_array_equal(np.asarray(tr.obs[1]), np.asarray(pair(tr.obs[0])[1]))
            np.testing.assert_array_equal(np.asarray(tr.next_obs[1]), np.asarray(pair(tr.next_obs[0])[1]))
            tr = tr._replace(obs=tr.obs[0], next_obs=tr.next_obs[0])
        for b in range(B):
            ret, disc, end = ref[start, b]
            assert float(tr.obs[b, 0]) == obs[start, b, 0] and int(tr.action[b]) == start
            np.testing.assert_allclose(float(tr.reward[b]), ret, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(float(tr.discount[b]), disc, rtol=1e-6)
            assert float(tr.next_obs[b, 0]) == final_obs[end, b, 0]
