"""Probe environments for learner tests (Andy Jones' debugging probes).

Each has the highway's batched API (``reset_batch`` / ``step_batch``, auto-reset,
the same ``info`` keys) and a known answer:

==================  =========================================  ==============================
probe               dynamics                                   what a learner must get
==================  =========================================  ==============================
ConstantReward      1 step, reward 1                           V = 1
ObservationReward   obs = +-1, 1 step, reward = obs            V(obs) = obs
ActionReward        1 step; reward 1 for the right action      the right action
                    (discrete: action 1; continuous: a = 0.5,
                    reward 1 - (a - 0.5)^2)
TwoStep             obs 0 then 1, reward 1 on the 2nd step     V(0) = gamma, V(1) = 1
Target              obs = target ~ U(-0.8, 0.8), 1 step,       a = target
                    reward -(a - target)^2
Truncation          reward 1 every step, never terminates,     V = 1 / (1 - gamma): only if
                    truncated after ``horizon`` steps          truncation is bootstrapped
HiddenReward        obs 0; state s = +-1 (state_features       an asymmetric critic's
                    only), 1 step, reward s + 1 - (a - 0.5)^2  Q(s, 0.5) = s + 1
TwoPeaks            1 step, reward 1 + max(0.6 - 0.5 (a +      a = 0.7, which the local
                    0.5)^2, 1 - 10 (a - 0.7)^2): a broad peak  gradient from a = 0 misses
                    at -0.5, a narrower higher one at 0.7      (demonstrations find it)
==================  =========================================  ==============================

:class:`AsTimeSeries` shows any of them as ``[rows, features]`` observations, the
shape the paper's conv encoder takes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from jaxfrenet.env.highway import Space


@struct.dataclass
class ProbeState:
    obs: jnp.ndarray        # [B, obs_dim]
    t: jnp.ndarray          # [B] int32, step within the episode
    ret: jnp.ndarray        # [B] running return


class Probe:
    obs_dim = 1
    horizon = 1             # steps per episode
    terminates = True       # False: the horizon truncates instead
    action_mode = "continuous"
    ego_features = 0
    default_params = None

    def __init__(self, action_mode: str | None = None):
        if action_mode is not None:
            self.action_mode = action_mode

    # -- spaces -------------------------------------------------------------
    @property
    def observation_shape(self):
        return (self.obs_dim,)

    @property
    def action_shape(self):
        return () if self.action_mode == "discrete" else (1,)

    @property
    def num_actions(self):
        return 2 if self.action_mode == "discrete" else None

    @property
    def action_space(self):
        if self.action_mode == "discrete":
            return Space((), jnp.int32, n=2)
        return Space((1,), jnp.float32, -1.0, 1.0)

    # -- to override ----------------------------------------------------------
    def first_obs(self, key, n):
        return jnp.zeros((n, self.obs_dim))

    def next_obs(self, key, obs, t):
        return obs

    def reward(self, obs, action, t):
        raise NotImplementedError

    def success(self, ret):
        return jnp.ones_like(ret, bool)

    # -- batched API ------------------------------------------------------------
    def reset_batch(self, key, params=None, num_envs=1):
        obs = self.first_obs(key, num_envs)
        return obs, ProbeState(obs, jnp.zeros(num_envs, jnp.int32), jnp.zeros(num_envs))

    def step_batch(self, key, state, action, params=None):
        k_next, k_reset = jax.random.split(key)
        if self.action_mode == "continuous":
            action = jnp.clip(jnp.asarray(action, jnp.float32).reshape(-1, 1), -1.0, 1.0)
        r = self.reward(state.obs, action, state.t)
        t = state.t + 1
        end = t >= self.horizon
        terminated = end if self.terminates else jnp.zeros_like(end)
        truncated = end & ~terminated
        ret = state.ret + r
        next_obs = self.next_obs(k_next, state.obs, t)
        fresh = self.first_obs(k_reset, state.obs.shape[0])
        obs = jnp.where(end[:, None], fresh, next_obs)
        info = {"episode_done": end, "episode_return": ret, "episode_length": t,
                "success": end & self.success(ret), "final_obs": next_obs}
        new = ProbeState(obs, jnp.where(end, 0, t), jnp.where(end, 0.0, ret))
        return obs, new, r, terminated, truncated, info


class ConstantReward(Probe):
    def reward(self, obs, action, t):
        return jnp.ones(obs.shape[0])


class ObservationReward(Probe):
    def first_obs(self, key, n):
        return jnp.where(jax.random.bernoulli(key, 0.5, (n, 1)), 1.0, -1.0)

    def reward(self, obs, action, t):
        return obs[:, 0]


class ActionReward(Probe):
    def reward(self, obs, action, t):
        if self.action_mode == "discrete":
            return (jnp.asarray(action).reshape(-1) == 1).astype(jnp.float32)
        return 1.0 - (action[:, 0] - 0.5) ** 2

    def success(self, ret):
        return ret > 0.99


class TwoStep(Probe):
    horizon = 2

    def next_obs(self, key, obs, t):
        return jnp.ones_like(obs)

    def reward(self, obs, action, t):
        return (t == 1).astype(jnp.float32)


class Target(Probe):
    def first_obs(self, key, n):
        return jax.random.uniform(key, (n, 1), minval=-0.8, maxval=0.8)

    def reward(self, obs, action, t):
        return -((action[:, 0] - obs[:, 0]) ** 2)

    def success(self, ret):
        return ret > -0.01


class TwoPeaks(Probe):
    def reward(self, obs, action, t):
        a = action[:, 0]
        return 1.0 + jnp.maximum(0.6 - 0.5 * (a + 0.5) ** 2, 1.0 - 10.0 * (a - 0.7) ** 2)


class Truncation(Probe):
    horizon = 5
    terminates = False

    def next_obs(self, key, obs, t):
        return obs

    def reward(self, obs, action, t):
        return jnp.ones(obs.shape[0])


class HiddenReward(Probe):
    """The observation is always 0; the state holds ``s = +-1``, shown only through
    ``state_features``; reward ``s + 1 - (a - 0.5)^2``.

    A critic on the state can learn ``Q(s, a) = s + 1 - (a - 0.5)^2``; one on
    the observation only its mean over ``s``, ``1 - (a - 0.5)^2``.  Either way
    the best action is 0.5.
    """

    state_features_shape = (1,)

    def first_obs(self, key, n):                    # the hidden state
        return jnp.where(jax.random.bernoulli(key, 0.5, (n, 1)), 1.0, -1.0)

    def reward(self, obs, action, t):
        return obs[:, 0] + 1.0 - (action[:, 0] - 0.5) ** 2

    def state_features(self, state, params=None):
        return state.obs

    def reset_batch(self, key, params=None, num_envs=1):
        hidden, state = super().reset_batch(key, params, num_envs)
        return jnp.zeros_like(hidden), state

    def step_batch(self, key, state, action, params=None):
        hidden, new, r, terminated, truncated, info = super().step_batch(key, state, action, params)
        info = {**info, "final_state_features": info["final_obs"], "final_obs": jnp.zeros_like(hidden)}
        return jnp.zeros_like(hidden), new, r, terminated, truncated, info


class AsTimeSeries:
    """A probe whose flat observation ``[d]`` is shown as ``[rows, 2 d]`` (every entry repeated).

    The first column is the "ego" feature: the learners take the paper's conv
    encoder and float16 replay of 2-D observations, on a probe's known answer.
    """

    def __init__(self, probe, rows=3):
        self.probe, self.rows = probe, rows
        self.action_mode, self.action_shape = probe.action_mode, probe.action_shape
        self.action_space, self.num_actions = probe.action_space, probe.num_actions
        self.default_params = None
        self.ego_features = 1
        self.observation_shape = (rows, 2 * probe.obs_dim)

    def show(self, obs):
        """``[n, d] -> [n, rows, 2 d]``: flat observations as this env shows them."""
        return jnp.broadcast_to(jnp.tile(obs, 2)[:, None, :], (obs.shape[0],) + self.observation_shape)

    def reset_batch(self, key, params=None, num_envs=1):
        obs, state = self.probe.reset_batch(key, params, num_envs)
        return self.show(obs), state

    def step_batch(self, key, state, action, params=None):
        obs, state, r, term, trunc, info = self.probe.step_batch(key, state, action, params)
        return self.show(obs), state, r, term, trunc, {**info, "final_obs": self.show(info["final_obs"])}
