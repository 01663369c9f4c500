"""A gymnax-interface adapter, for training loops written against gymnax.

    import jaxfrenet.wrappers.gymnax as jfx
    env, env_params = jfx.make(preset="paper", action_mode="continuous")   # as gymnax.make returns
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, env_params)
    obs, state, reward, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(keys, state, actions, env_params)

PureJaxRL, Stoix and rejax consume this interface: ``reset(key, params) ->
(obs, state)``, ``step(key, state, action, params) -> (obs, state, reward,
done, info)`` (``step_api="classic"``, the default), ``action_space(params)``,
``observation_space(params)`` and ``default_params``.  gymnax 1.x returns six
values, ``(obs, state, reward, terminated, truncated, info)``; choose that with
``step_api="gymnax1"``.  When gymnax is installed the adapter subclasses its
``Environment`` and hands out its spaces, so ``isinstance`` checks in client
code pass; without gymnax it hands out look-alike spaces of its own.

Both calls are the single-environment ones of
:class:`~jaxfrenet.env.highway.HighwayEnv`, so under ``jax.vmap`` they run the
batched simulator (one key per environment).  ``step`` resets a finished
episode in the same call, as gymnax's does.  ``info`` holds the simulator's
step info (:mod:`jaxfrenet.env.highway`) plus ``terminated``, ``truncated``
(the step limit), ``discount`` (0 where terminated, else 1: a truncated
episode is bootstrapped from ``final_observation``), and
``final_observation``, the observation the step ended on before any reset.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxfrenet.env.batching import as_batch_of_one, env_slice
from jaxfrenet.env.highway import HighwayEnv

try:                                             # optional: pip install "jaxfrenet[gymnax]"
    from gymnax.environments import environment as _gymnax_env
    from gymnax.environments import spaces as _gymnax_spaces
except ImportError:
    _gymnax_env = _gymnax_spaces = None

__all__ = ["GymnaxHighway", "make", "Box", "Discrete", "STEP_APIS"]

STEP_APIS = ("classic", "gymnax1")


class Discrete:
    """The integers ``0 .. n - 1`` (gymnax's ``Discrete``, used when gymnax is absent)."""

    def __init__(self, num_categories: int):
        self.n, self.shape, self.dtype = int(num_categories), (), jnp.int32

    def sample(self, key):
        return jax.random.randint(key, (), 0, self.n, jnp.int32)

    def contains(self, x):
        return jnp.logical_and(x >= 0, x < self.n)


class Box:
    """A box ``[low, high]^shape`` (gymnax's ``Box``, used when gymnax is absent)."""

    def __init__(self, low, high, shape: tuple[int, ...], dtype=jnp.float32):
        self.low, self.high, self.shape, self.dtype = low, high, tuple(shape), dtype

    def sample(self, key):
        return jax.random.uniform(key, self.shape, self.dtype, self.low, self.high)

    def contains(self, x):
        return jnp.logical_and(jnp.all(x >= self.low), jnp.all(x <= self.high))


_Base = _gymnax_env.Environment if _gymnax_env is not None else object
_Spaces = _gymnax_spaces if _gymnax_spaces is not None else None


class GymnaxHighway(_Base):
    """:class:`~jaxfrenet.env.highway.HighwayEnv` behind gymnax's ``Environment`` interface.

    Args:
      env: the simulator to adapt.
      step_api: ``"classic"`` (five values, ``done = terminated | truncated``)
        or ``"gymnax1"`` (six values, as gymnax 1.x).
    """

    def __init__(self, env: HighwayEnv, step_api: str = "classic"):
        if step_api not in STEP_APIS:
            raise ValueError(f"unknown step_api {step_api!r}; choose one of {STEP_APIS}")
        super().__init__()
        self.env, self.step_api = env, step_api

    @property
    def default_params(self):
        return self.env.default_params

    @property
    def name(self) -> str:
        return f"jaxfrenet/{self.env.name}"

    @property
    def num_actions(self) -> int:
        n = self.env.num_actions
        return n if n is not None else int(self.env.action_shape[0])

    def action_space(self, params=None):
        if self.env.action_mode == "discrete":
            return _Spaces.Discrete(self.env.num_actions) if _Spaces else Discrete(self.env.num_actions)
        shape = self.env.action_shape
        return _Spaces.Box(-1.0, 1.0, shape, jnp.float32) if _Spaces else Box(-1.0, 1.0, shape)

    def observation_space(self, params=None):
        shape = self.env.observation_shape
        return _Spaces.Box(-1.0, 1.0, shape, jnp.float32) if _Spaces else Box(-1.0, 1.0, shape)

    def reset(self, key, params=None):
        """``(obs, state)`` of a new episode."""
        return self.env.reset(key, params)

    def step(self, key, state, action, params=None):
        """One step with auto-reset: five values (``classic``) or six (``gymnax1``)."""
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action, params)
        info = {**info, "terminated": terminated, "truncated": truncated,
                "discount": 1.0 - terminated.astype(jnp.float32), "final_observation": info["final_obs"]}
        if self.step_api == "gymnax1":
            return obs, state, reward, terminated, truncated, info
        return obs, state, reward, terminated | truncated, info

    # gymnax's subclass hooks, for clients that call them directly.
    def reset_env(self, key, params):
        return self.env.reset(key, params)

    def step_env(self, key, state, action, params):
        """One step without auto-reset: ``(obs, state, reward, terminated, info)``."""
        obs, state, reward, terminated, truncated, info = self.env.step_env_batch(
            key, as_batch_of_one(state), jnp.asarray(action)[None], params)
        first = lambda x: x[0]
        info = {**jax.tree.map(first, info), "truncated": truncated[0]}
        return obs[0], env_slice(state, 0), reward[0], terminated[0], info

    def get_obs(self, state, params=None, key=None):
        return self.env.observe(as_batch_of_one(state))[0]


def make(preset: str = "paper", action_mode: str = "continuous", *, step_api: str = "classic", **env_kwargs):
    """``(env, env_params)`` as ``gymnax.make`` returns them; ``env_kwargs`` reach :class:`HighwayEnv`."""
    env = GymnaxHighway(HighwayEnv(preset, action_mode=action_mode, **env_kwargs), step_api)
    return env, env.default_params
