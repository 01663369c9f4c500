"""Networks for the learners (flax linen), and the one place distributions are built.

Encoders turn an observation ``[..., *obs_shape]`` into features ``[..., H]``
for any number of leading batch axes:

* :class:`ConvEncoder` -- the paper's design: two separate 1-D convolutions
  along the time axis, one over the ego's own features (the first
  ``ego_features`` columns, in the inertial Frenet frame) and one over the
  surrounding vehicles' features (the other columns, relative to the ego),
  flattened, concatenated, then a dense layer.  Observations are
  ``[time, features]``: (30, 30) for the paper preset, (5, 9) for the reference.
* :class:`MLPEncoder` -- a flattening MLP; tanh 64-64 is what the released
  TRPO and A2C agents used.

Heads: :class:`ActorCritic` (Gaussian policy + value, for PPO / A2C / TRPO),
:class:`DeterministicActor` and :class:`QCritic` (DDPG), :class:`QNetwork`
(DQN, one Q per discrete action).  :func:`gaussian` builds the policy
distribution; distrax is imported here and nowhere else.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["EncoderConfig", "EncoderSpec", "Conv1D", "ConvEncoder", "MLPEncoder", "ActorCritic", "DeterministicActor",
           "QCritic", "QNetwork", "gaussian", "encoder_spec", "NETWORKS"]

NETWORKS = ("auto", "conv", "mlp")     # EncoderConfig.network

_ACTIVATIONS = {"relu": nn.relu, "tanh": nn.tanh, "elu": nn.elu, "gelu": nn.gelu}


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """A learner's observation encoder, the ``encoder`` field of every learner config (``algo.encoder.<key>``)."""

    network: str = "auto"
    """Encoder: conv (the paper's), mlp, or auto (conv for [time, features] obs)."""
    conv_features: int = 16
    """Filters of the other vehicles' 1-D convolution along time."""
    ego_conv_features: int = 4
    """Filters of the ego's 1-D convolution along time."""
    conv_kernel: int = 0
    """Conv width in history rows; 0 = one RL step's rows, else 2 (released code)."""
    conv_stride: int = 0
    """Conv stride in history rows; 0 = the auto kernel's, else 1 (released code)."""
    conv_hidden: tuple[int, ...] = (64,)
    """Dense layers after the convolutions."""
    conv_activation: str = "relu"
    """Activation of the conv encoder (the paper's extractor: ReLU)."""
    mlp_hidden: tuple[int, ...] = (64, 64)
    """Hidden layers of the MLP encoder (network=mlp or flat observations)."""
    mlp_activation: str = "tanh"
    """Activation of the MLP encoder."""


def encoder_field(**defaults):
    """A learner config's ``encoder`` field: an :class:`EncoderConfig` with these defaults."""
    return dataclasses.field(default_factory=lambda: EncoderConfig(**defaults))


def _symmetric_uniform(limit: float):
    """Initialiser uniform on [-limit, limit] (flax's ``uniform`` draws on [0, scale))."""
    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -limit, limit)
    return init


def orthogonal(scale: float = 1.0):
    """flax's orthogonal initialiser, with its QR factorisations one matrix at a time under ``vmap``.

    Under ``jax.vmap`` of an ``init`` (several seeds or sweep members), the factorisation would
    otherwise be one batched LAPACK call, which XLA-CPU runs by splitting the batch over the
    intra-op thread pool that the calling thunk itself occupies; two such calls at once can park
    every thread of the pool, and the program never finishes (docs/known-issues.md).  A
    ``lax.map`` over the batch makes the same unbatched LAPACK calls in turn, with the same values.
    """
    base = nn.initializers.orthogonal(scale)

    def init(key, shape, dtype=jnp.float32):
        @jax.custom_batching.custom_vmap
        def draw(k):
            return base(k, shape, dtype)

        @draw.def_vmap
        def _one_at_a_time(axis_size, in_batched, k):
            if not in_batched[0]:
                return draw(k), False
            return jax.lax.map(draw, k), True

        return draw(key)
    return init


def _dense(features, scale=np.sqrt(2.0), name=None):
    return nn.Dense(features, kernel_init=orthogonal(scale),
                    bias_init=nn.initializers.zeros, name=name)


@dataclasses.dataclass(frozen=True)
class EncoderSpec:
    """A hashable description of an encoder (a static field of the heads).

    Attributes:
      kind: ``"conv"`` (the paper's) or ``"mlp"``.
      obs_ndim: number of trailing observation axes (2 for the highway, 1 for flat probes).
      ego_features: leading observation columns that describe the ego (conv only).
      conv_features: filters of the surrounding-vehicle convolution.
      ego_conv_features: filters of the ego convolution.
      kernel: convolution width along time, in rows.
      stride: convolution stride along time.
      hidden: dense layer sizes after the convolutions (conv) or of the MLP.
      activation: ``relu`` | ``tanh`` | ``elu`` | ``gelu``.
    """

    kind: str = "conv"
    obs_ndim: int = 2
    ego_features: int = 2
    conv_features: int = 32
    ego_conv_features: int = 8
    kernel: int = 3
    stride: int = 1
    hidden: tuple[int, ...] = (256,)
    activation: str = "relu"

    def build(self, name=None) -> nn.Module:
        if self.kind == "conv":
            return ConvEncoder(self, name=name)
        if self.kind == "mlp":
            return MLPEncoder(self, name=name)
        raise ValueError(f"unknown encoder kind {self.kind!r}; choose 'conv' or 'mlp'")


class Conv1D(nn.Module):
    """VALID 1-D convolution along axis -2, ``[n, T, C] -> [n, P, F]``, as one matrix product.

    The parameters (``kernel [k, C, F]`` orthogonal x sqrt(2), ``bias [F]``) and outputs are
    those of ``nn.Conv(F, (k,), strides=(s,), padding="VALID")``; the windows are stacked
    (a reshape when ``k == s``) and multiplied by the kernel instead, because XLA:CPU runs
    the weight gradient of a convolution inside a ``while`` loop -- every ``lax.scan``
    over minibatches -- 10-40x slower than the same product as a dot (2 cores, 16 k samples:
    k 10 / s 10: 123 vs 3.4 us per sample; k 3 / s 1: 528 vs 33).
    """

    features: int
    kernel: int
    stride: int = 1

    @nn.compact
    def __call__(self, x):
        k, s = self.kernel, self.stride
        n, t, c = x.shape
        kernel = self.param("kernel", orthogonal(np.sqrt(2.0)), (k, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        p = (t - k) // s + 1
        if k == s:
            windows = x[:, :p * k].reshape(n, p, k * c)
        else:
            windows = jnp.concatenate([x[:, j:j + s * (p - 1) + 1:s] for j in range(k)], axis=-1)
        return windows @ kernel.reshape(k * c, self.features) + bias


class ConvEncoder(nn.Module):
    """The paper's encoder: separate 1-D convolutions for the ego and the others."""

    spec: EncoderSpec

    @nn.compact
    def __call__(self, obs):
        spec = self.spec
        if obs.ndim < 2:
            raise ValueError(f"the conv encoder needs [..., time, features] observations, got {obs.shape}")
        act = _ACTIVATIONS[spec.activation]
        batch = obs.shape[:-2]
        flat = obs.reshape((-1,) + obs.shape[-2:])
        ego, others = flat[..., :spec.ego_features], flat[..., spec.ego_features:]
        conv = lambda f, name: Conv1D(f, spec.kernel, spec.stride, name=name)
        parts = []
        if spec.ego_features:
            parts.append(act(conv(spec.ego_conv_features, "ego_conv")(ego)).reshape(flat.shape[0], -1))
        parts.append(act(conv(spec.conv_features, "vehicle_conv")(others)).reshape(flat.shape[0], -1))
        x = jnp.concatenate(parts, axis=-1)
        for i, h in enumerate(spec.hidden):
            x = act(_dense(h, name=f"dense_{i}")(x))
        return x.reshape(batch + x.shape[-1:])


class MLPEncoder(nn.Module):
    """Flatten, then dense layers."""

    spec: EncoderSpec

    @nn.compact
    def __call__(self, obs):
        spec = self.spec
        act = _ACTIVATIONS[spec.activation]
        x = obs.reshape(obs.shape[:obs.ndim - spec.obs_ndim] + (-1,))
        for i, h in enumerate(spec.hidden):
            x = act(_dense(h, name=f"dense_{i}")(x))
        return x


class ActorCritic(nn.Module):
    """Gaussian policy and state value (PPO, A2C, TRPO).

    Returns ``(mean [..., A], log_std [A], value [...])``; the log-std is a
    state-independent parameter (CleanRL / SB convention), initialised to
    ``log_std_init``.  ``shared=False`` gives the actor and the critic their own
    encoders (the released TRPO / A2C); ``True`` shares one (the released PPO2).
    """

    action_dim: int
    encoder: EncoderSpec = EncoderSpec()
    shared: bool = False
    log_std_init: float = 0.0

    @nn.compact
    def __call__(self, obs):
        actor_features = self.encoder.build(name="actor_encoder")(obs)
        critic_features = actor_features if self.shared else self.encoder.build(name="critic_encoder")(obs)
        mean = _dense(self.action_dim, 0.01, name="mean")(actor_features)
        log_std = self.param("log_std", nn.initializers.constant(self.log_std_init), (self.action_dim,))
        value = _dense(1, 1.0, name="value")(critic_features)[..., 0]
        return mean, log_std, value


def gaussian(mean, log_std) -> distrax.Distribution:
    """Diagonal Gaussian over actions; ``log_std`` broadcasts against ``mean``."""
    return distrax.MultivariateNormalDiag(mean, jnp.exp(jnp.broadcast_to(log_std, mean.shape)))


class DeterministicActor(nn.Module):
    """DDPG actor: encoder, dense layers, tanh into [-1, 1]^A.

    The last layer starts uniform in +-3e-3 (Lillicrap et al.; the paper's code).
    """

    action_dim: int
    encoder: EncoderSpec = EncoderSpec()
    hidden: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, obs):
        x = self.encoder.build(name="encoder")(obs)
        for i, h in enumerate(self.hidden):
            x = nn.relu(_dense(h, name=f"dense_{i}")(x))
        out = nn.Dense(self.action_dim, kernel_init=_symmetric_uniform(3e-3),
                       bias_init=nn.initializers.zeros, name="out")(x)
        return jnp.tanh(out)


class QCritic(nn.Module):
    """DDPG critic ``Q(s, a)``: encoder, a dense layer, the action joins, a dense layer, Q.

    ``layer_norm=True`` normalises every hidden dense layer before its ReLU
    (LayerNorm critics: Ball et al. 2023, RLPD; Nauman et al. 2024, BRO),
    which bounds the features a Q extrapolates from.
    """

    encoder: EncoderSpec = EncoderSpec()
    hidden: Sequence[int] = (64, 64)
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs, action):
        def hidden(x, h, i):
            x = _dense(h, name=f"dense_{i}")(x)
            if self.layer_norm:
                x = nn.LayerNorm(name=f"norm_{i}")(x)
            return nn.relu(x)

        x = self.encoder.build(name="encoder")(obs)
        x = hidden(x, self.hidden[0], 0)
        x = jnp.concatenate([x, action], axis=-1)
        for i, h in enumerate(self.hidden[1:], start=1):
            x = hidden(x, h, i)
        return nn.Dense(1, kernel_init=_symmetric_uniform(3e-3), name="q")(x)[..., 0]


class QNetwork(nn.Module):
    """DQN: one Q value per discrete action, ``[..., num_actions]``."""

    num_actions: int
    encoder: EncoderSpec = EncoderSpec()
    hidden: Sequence[int] = (64,)

    @nn.compact
    def __call__(self, obs):
        x = self.encoder.build(name="encoder")(obs)
        for i, h in enumerate(self.hidden):
            x = nn.relu(_dense(h, name=f"dense_{i}")(x))
        return _dense(self.num_actions, 1.0, name="q")(x)


# ----------------------------------------------------------------------------- from a config
def _auto_window(rows: int, ticks_per_step: int | None) -> tuple[int, int]:
    """``conv_kernel = conv_stride = 0``: the conv window for a history of ``rows``.

    Where the history holds a whole number (> 1) of RL steps of one row per
    tick (the paper preset: 30 rows, 10 ticks per step), one non-overlapping
    window per step; otherwise (the reference preset's 5 sampled rows) the
    released code's kernel 2, stride 1 (PAPER_CODE.md §8.1).
    """
    if ticks_per_step and rows > ticks_per_step and rows % ticks_per_step == 0:
        return ticks_per_step, ticks_per_step
    return min(2, rows), 1


def encoder_spec(config: EncoderConfig, env) -> EncoderSpec:
    """The encoder an :class:`EncoderConfig` describes, for ``env``'s observations.

    ``config.network``: ``"conv"`` (the paper's, needs ``[time, features]``
    observations), ``"mlp"``, or ``"auto"`` (conv for 2-D observations, MLP
    for flat ones).  Raises ``ValueError`` naming the field at fault (``encoder.<field>``).
    """
    obs_shape = tuple(env.observation_shape)
    kind = config.network
    if kind not in NETWORKS:
        raise ValueError(f"encoder.network={kind!r}; choose one of {NETWORKS}")
    if kind == "auto":
        kind = "conv" if len(obs_shape) == 2 else "mlp"
    activation = config.conv_activation if kind == "conv" else config.mlp_activation
    if activation not in _ACTIVATIONS:
        field = "encoder.conv_activation" if kind == "conv" else "encoder.mlp_activation"
        raise ValueError(f"{field}={activation!r}; choose one of {tuple(_ACTIVATIONS)}")
    if kind == "mlp":
        return EncoderSpec(kind="mlp", obs_ndim=len(obs_shape),
                                    hidden=tuple(config.mlp_hidden), activation=activation)
    if len(obs_shape) != 2:
        raise ValueError(f"encoder.network='conv' needs [time, features] observations; this env's are "
                         f"{obs_shape} (use encoder.network='mlp')")
    kernel, stride = config.conv_kernel, config.conv_stride
    if kernel == 0 or stride == 0:
        auto_kernel, auto_stride = _auto_window(obs_shape[0], getattr(env, "ticks_per_step", None))
        kernel, stride = kernel or auto_kernel, stride or auto_stride
    if not 1 <= kernel <= obs_shape[0]:
        raise ValueError(f"encoder.conv_kernel={kernel} must be in [1, {obs_shape[0]}] (the "
                         f"observation has {obs_shape[0]} time rows; 0 picks one)")
    if stride < 1:
        raise ValueError(f"encoder.conv_stride={stride} must be >= 1 (0 picks one)")
    ego = int(env.ego_features)
    if not 0 <= ego < obs_shape[1]:
        raise ValueError(f"env.ego_features={ego} leaves no vehicle columns in {obs_shape}")
    return EncoderSpec(
        kind="conv", obs_ndim=2, ego_features=ego, conv_features=config.conv_features,
        ego_conv_features=config.ego_conv_features, kernel=kernel,
        stride=stride, hidden=tuple(config.conv_hidden), activation=activation)
