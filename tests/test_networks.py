"""jaxfrenet.agents.networks: the orthogonal initialiser under vmap, the conv encoder's convolution against
flax's, and the encoder's window."""
import re

import flax.linen as nn
import jax
import numpy as np
import probes
import pytest
from test_learners import CONFIGS, changed

from jaxfrenet import HighwayEnv
from jaxfrenet.agents import a2c, ddpg, dqn, networks, ppo, trpo


def test_orthogonal_under_vmap_factorises_one_matrix_at_a_time():
    """networks.orthogonal equals flax's initialiser bit for bit, per key and under (nested) vmap, and a
    vmapped draw lowers to unbatched QR calls: a batched one is what deadlocks XLA-CPU's thread pool."""
    ours, ref = networks.orthogonal(np.sqrt(2.0)), nn.initializers.orthogonal(np.sqrt(2.0))
    shape = (3, 4, 6)                                   # a Conv1D kernel: a [12, 6] matrix inside
    keys = jax.random.split(jax.random.key(0), 6)
    one_by_one = np.stack([ref(k, shape) for k in keys])
    vmapped = jax.jit(jax.vmap(lambda k: ours(k, shape)))
    np.testing.assert_array_equal(vmapped(keys), one_by_one)
    nested = jax.jit(jax.vmap(jax.vmap(lambda k: ours(k, shape))))(keys.reshape(2, 3))
    np.testing.assert_array_equal(nested.reshape(one_by_one.shape), one_by_one)
    # The key not batched, under a vmap over something else: one draw, broadcast.
    shared = jax.jit(jax.vmap(lambda x, k: ours(k, shape) * x, in_axes=(0, None)))(np.ones(2, np.float32), keys[0])
    np.testing.assert_array_equal(shared, np.stack([one_by_one[0]] * 2))
    # Every LAPACK call of the vmapped draw is on one matrix (no batch dimension), as unvmapped.
    calls = re.findall(r'custom_call @(lapack_\w+)\(.*?num_batch_dims = "(\d+)"', vmapped.lower(keys).as_text())
    assert calls and all(batch_dims == "0" for _, batch_dims in calls), calls


def test_conv1d_matches_flax_conv():
    """networks.Conv1D (the conv encoder's convolution as a matmul) equals nn.Conv, parameters and all."""
    x = jax.random.normal(jax.random.key(0), (5, 30, 7))

    @jax.jit
    def both(x):
        out = []
        for k, s in ((3, 1), (10, 10), (4, 3)):        # overlapping, reshape, strided windows
            ours = networks.Conv1D(6, k, s)
            ref = nn.Conv(6, (k,), strides=(s,), padding="VALID",
                          kernel_init=nn.initializers.orthogonal(np.sqrt(2.0)))
            params, ref_params = ours.init(jax.random.key(1), x), ref.init(jax.random.key(1), x)
            out.append((params, ref_params, ours.apply(params, x), ref.apply(params, x)))
        return out

    for params, ref_params, y, y_ref in both(x):
        jax.tree.map(np.testing.assert_array_equal, params, ref_params)
        np.testing.assert_allclose(y, y_ref, rtol=1e-5, atol=1e-5)


def test_conv_kernel_longer_than_the_history_is_rejected():
    with pytest.raises(ValueError, match="conv_kernel"):
        ppo.make_learner(changed(CONFIGS["ppo"], network="conv", conv_kernel=5),
                         probes.AsTimeSeries(probes.Target(), rows=4), None)


def test_auto_conv_window_fits_both_presets():
    """conv_kernel = conv_stride = 0: a window per RL step on the paper preset's 30 rows, the
    released code's kernel 2, stride 1 on the reference preset's 5 (the default config of every
    learner must build on both)."""
    want = {"paper": (10, 10), "reference": (2, 1)}
    for preset, window in want.items():
        for mode, configs in (("continuous", (ppo.PPOConfig(), a2c.A2CConfig(), trpo.TRPOConfig(), ddpg.DDPGConfig())),
                              ("discrete", (dqn.DQNConfig(),))):
            env = HighwayEnv(preset, action_mode=mode)
            for config in configs:
                spec = networks.encoder_spec(config.encoder, env)
                assert (spec.kernel, spec.stride) == window, (preset, type(config).__name__)
    # An explicit window is kept.
    spec = networks.encoder_spec(networks.EncoderConfig(conv_kernel=3, conv_stride=2), HighwayEnv())
    assert (spec.kernel, spec.stride) == (3, 2)
