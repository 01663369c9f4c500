"""Gymnasium adapters: a vector env over the batched simulator, and a single env.

    import gymnasium as gym
    import jaxfrenet.wrappers.gymnasium                      # registers jaxfrenet/Highway-v0
    env = gym.make("jaxfrenet/Highway-v0", preset="paper", action_mode="continuous", render_mode="rgb_array")
    venv = gym.make_vec("jaxfrenet/Highway-v0", num_envs=1024, preset="paper")   # a HighwayVectorEnv
    venv = gym.wrappers.vector.RecordEpisodeStatistics(venv)                    # infos["episode"]

Both run the jitted batched step of :class:`~jaxfrenet.env.highway.HighwayEnv`
and hand back NumPy arrays.  ``gym.make_vec`` builds a :class:`HighwayVectorEnv`
(the registered ``vector_entry_point``; ``vectorization_mode="sync"`` gives a
``SyncVectorEnv`` of :class:`HighwayGymEnv` instead); its keyword arguments
reach the constructor.

**Autoreset.**  By default the vector env resets finished environments in the
same step (``metadata["autoreset_mode"] = AutoresetMode.SAME_STEP``): ``obs``
already belongs to the next episode, ``infos["final_obs"]`` holds the
observation the episode ended on and ``infos["final_info"]`` its step info.
``autoreset_mode=AutoresetMode.NEXT_STEP`` (Gymnasium's default, which
Gymnasium's vector observation wrappers such as ``NormalizeObservation``
require) returns the last observation instead and resets on the next step,
which ignores that sub-env's action and returns reward 0.

**infos** follow ``SyncVectorEnv`` over :class:`HighwayGymEnv`: each key of the
single env's info (``episode_return``, ``episode_length``, ``success``,
``collision``, ``offroad``, ``distance`` [m], ``invalid_action``, and the
``reward_terms`` dict) is an array over the sub-envs beside a boolean
``_key`` mask, zero where the mask is false.  The top level holds the step
info of the sub-envs that did not reset in this step; in SAME_STEP mode
``final_info`` (mask ``_final_info``) holds that of the sub-envs that
ended, and ``final_obs`` [num_envs, *obs_shape] (mask ``_final_obs``) their
last observation -- one float array, where ``SyncVectorEnv`` has an object
array.  Unlike ``SyncVectorEnv`` every key is present at every step, with an
all-false mask when no sub-env has it.  Episode statistics (``episode``) come
only from ``RecordEpisodeStatistics``; ``final_info["episode_return"]`` and
``["episode_length"]`` are the simulator's own totals.

**Actions.**  A discrete action that is not an integer in ``[0, n)`` (NaN,
inf, 1.5, 3, -1) raises ``ValueError``; continuous actions go to the
simulator, which clips them to [-1, 1] and replaces a NaN by the hold action,
flagged in ``info["invalid_action"]``.

Seeding follows Gymnasium: ``reset(seed=s)`` re-seeds (a JAX key from ``s``),
``reset()`` without a seed continues the same random stream, and equal seeds
give equal episodes.  Install with ``pip install "jaxfrenet[gym]"``.
"""
from __future__ import annotations

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from jaxfrenet.env.batching import select_env
from jaxfrenet.env.highway import HighwayEnv

__all__ = ["HighwayVectorEnv", "HighwayGymEnv", "to_gym_space", "ENV_ID"]

ENV_ID = "jaxfrenet/Highway-v0"

# The simulator's per-step info that the adapters pass on (all [B] in the simulator).
_INFO_KEYS = ("episode_return", "episode_length", "success", "collision", "offroad", "distance", "invalid_action")


def to_gym_space(space) -> spaces.Space:
    """A Gymnasium space for a :class:`~jaxfrenet.env.highway.Space`."""
    if space.n is not None:
        return spaces.Discrete(space.n)
    return spaces.Box(low=np.float32(space.low), high=np.float32(space.high), shape=space.shape, dtype=np.float32)


def _seed_key(seed):
    if seed is None:
        seed = int(np.random.SeedSequence().generate_state(1)[0])
    return jax.random.key(int(seed) % (2 ** 32))


def _check_render_mode(render_mode):
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")


def _discrete_actions(actions, n: int, num_envs: int, vector: bool) -> np.ndarray:
    """``actions`` as int32 [num_envs], refusing any that is not an integer in ``[0, n)``.

    Gymnasium envs raise or assert on an action outside their action space
    rather than repair it, so a bad discrete action is a ``ValueError`` here.
    The check comes before the cast to int: ``np.int32(nan)`` is INT_MIN,
    which the simulator would clip to a valid action without flagging it.
    """
    a = np.asarray(actions)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"discrete actions must be integers in [0, {n}), got dtype {a.dtype}")
    if a.size != num_envs:
        raise ValueError(f"expected {num_envs} discrete action(s), got shape {a.shape}")
    a = a.reshape(num_envs)
    problems = []
    if a.dtype.kind == "f":
        finite = np.isfinite(a)
        whole = np.where(finite, a, 0.0)
        problems += [(~finite, "not finite"), (whole != np.round(whole), "not an integer")]
    problems.append((np.isfinite(a) & ((a < 0) | (a >= n)), f"outside [0, {n})"))
    for bad, why in problems:
        if bad.any():
            where = f" for sub-env(s) {np.flatnonzero(bad).tolist()}" if vector else ""
            values = a[bad].tolist() if vector else a[0].item()
            raise ValueError(f"invalid discrete action {values}{where}: {why}; actions are integers in [0, {n})")
    return a.astype(np.int32)


def _host_info(info) -> dict:
    """The adapters' info [B] as NumPy: floats as float64 and integers as int64, the
    types ``SyncVectorEnv`` gives the single env's Python scalars."""
    widen = lambda x: x.astype(np.float64) if x.dtype.kind == "f" else x.astype(np.int64) if x.dtype.kind in "iu" else x
    picked = {k: info[k] for k in _INFO_KEYS + ("reward_terms",)}
    return jax.tree.map(lambda x: widen(np.asarray(x)), jax.device_get(picked))


def _masked(values: dict, mask: np.ndarray) -> dict:
    """``values`` (arrays over the sub-envs, nested dicts allowed) laid out as
    ``VectorEnv._add_info`` lays them: zero outside ``mask``, each key beside ``_key``."""
    zero_outside = lambda v: np.where(mask.reshape(mask.shape + (1,) * (v.ndim - 1)), v, np.zeros_like(v))
    return _with_masks(jax.tree.map(zero_outside, values), mask)


def _with_masks(values: dict, mask: np.ndarray) -> dict:
    """Already-masked ``values`` with each key's ``_key`` mask beside it (as :func:`_masked` lays them)."""
    out = {}
    for key, value in values.items():
        out[key] = _with_masks(value, mask) if isinstance(value, dict) else value
        out[f"_{key}"] = mask.copy()
    return out


class _Core:
    """The jitted batched functions shared by both adapters."""

    def __init__(self, env: HighwayEnv, params, num_envs: int):
        self.env, self.params, self.num_envs = env, params, num_envs
        self.reset = jax.jit(lambda key: env.reset_batch(key, params, num_envs))

        def step(key, state, action, hold=None):
            obs, next_state, reward, terminated, truncated, info = env.step_batch(key, state, action, params)
            if hold is not None:
                # Keep the state where ``hold`` [B]: NEXT_STEP autoreset shows the
                # already-reset state for one more step.
                next_state = select_env(hold, state, next_state)
            # Only what the adapters return, so XLA drops the rest (per-tick traces, state features).
            info = {k: info[k] for k in _INFO_KEYS + ("reward_terms", "final_obs")}
            return obs, next_state, reward, terminated, truncated, info
        self.step = jax.jit(step)

        def step_same(key, state, action):
            """SAME_STEP mode's step, with the host's work done on the device: the key split, the
            final observations and both info layouts masked, and every [B] output packed into one
            float32 array ``[3 + 2 L, B]`` (reward, terminated, truncated, then the L info leaves
            where live and where done), so that a step fetches three arrays.  float32 holds every
            value exactly: the info's floats are float32, its integers step counts, the rest bools."""
            key, k = jax.random.split(key)
            obs, next_state, reward, terminated, truncated, info = step(k, state, action)
            done = terminated | truncated
            final_obs = info.pop("final_obs")
            final_obs = jnp.where(done.reshape(done.shape + (1,) * (final_obs.ndim - 1)), final_obs, 0.0)
            leaves, self.info_treedef = jax.tree.flatten(info)
            self.info_dtypes = [np.dtype(x.dtype) for x in leaves]
            f32 = lambda x: x.astype(jnp.float32)
            rows = ([f32(reward), f32(terminated), f32(truncated)] + [f32(jnp.where(done, 0, x)) for x in leaves]
                    + [f32(jnp.where(done, x, 0)) for x in leaves])
            return key, next_state, (obs, final_obs, jnp.stack(rows))
        self.step_same = jax.jit(step_same)

    def unpack_same(self, packed: np.ndarray):
        """``(reward, terminated, truncated, live_info, done_info)`` from ``step_same``'s packed rows,
        in the types ``SyncVectorEnv`` gives: float64, int64 and bool."""
        n = len(self.info_dtypes)
        widen = {"f": np.float64, "i": np.int64, "u": np.int64, "b": np.bool_}
        info = lambda rows: jax.tree.unflatten(self.info_treedef, [
            r.astype(widen[d.kind]) for r, d in zip(rows, self.info_dtypes, strict=True)])
        return (packed[0].astype(np.float64), packed[1].astype(bool), packed[2].astype(bool),
                info(packed[3:3 + n]), info(packed[3 + n:3 + 2 * n]))


class HighwayVectorEnv(VectorEnv):
    """``num_envs`` highway environments as one Gymnasium vector environment.

    Args:
      num_envs: number of sub-environments (one batch of the simulator).
      preset, action_mode, **env_kwargs: passed to :class:`~jaxfrenet.env.highway.HighwayEnv`.
      render_mode: ``None`` or ``"rgb_array"`` (``render()`` then returns one frame per sub-env).
      params: :class:`~jaxfrenet.env.state.EnvParams` (default: the preset's), e.g.
        ``HighwayEnv("paper").default_params.replace(max_steps=10)``.
      autoreset_mode: ``AutoresetMode.SAME_STEP`` (default) or ``AutoresetMode.NEXT_STEP``
        (or their values, ``"SameStep"`` / ``"NextStep"``).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, num_envs: int = 64, preset: str = "paper", action_mode: str = "continuous",
                 render_mode: str | None = None, params=None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP, **env_kwargs):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        _check_render_mode(render_mode)
        mode = autoreset_mode if isinstance(autoreset_mode, AutoresetMode) else AutoresetMode(autoreset_mode)
        if mode not in (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP):
            raise ValueError(f"autoreset_mode must be SAME_STEP or NEXT_STEP, got {mode}")
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.env = HighwayEnv(preset, action_mode=action_mode, **env_kwargs)
        self.params = self.env.default_params if params is None else params
        self.num_envs = int(num_envs)
        self._core = _Core(self.env, self.params, self.num_envs)
        self.single_observation_space = to_gym_space(self.env.observation_space)
        self.single_action_space = to_gym_space(self.env.action_space)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.render_mode = render_mode
        self._key = None
        self._state = None
        # NEXT_STEP: the sub-envs whose episode ended in the last step [B] and the
        # first observations of their next episodes, returned in the coming step.
        self._resetting = np.zeros(self.num_envs, bool)
        self._next_obs = None

    @property
    def autoreset_mode(self) -> AutoresetMode:
        return self.metadata["autoreset_mode"]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed, options=options)
        if seed is not None or self._key is None:
            self._key = _seed_key(seed)
        self._key, k = jax.random.split(self._key)
        obs, self._state = self._core.reset(k)
        self._resetting = np.zeros(self.num_envs, bool)
        self._next_obs = None
        return np.asarray(obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self.env.action_mode == "discrete":
            actions = _discrete_actions(actions, self.single_action_space.n, self.num_envs, vector=True)
        else:
            actions = np.asarray(actions, np.float32).reshape((self.num_envs,) + self.env.action_shape)
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            return self._step_same(jnp.asarray(actions))
        self._key, k = jax.random.split(self._key)
        return self._step_next(k, jnp.asarray(actions))

    def _step_same(self, actions):
        self._key, self._state, out = self._core.step_same(self._key, self._state, actions)
        obs, final_obs, packed = jax.device_get(out)
        reward, terminated, truncated, live, ended = self._core.unpack_same(packed)
        done = terminated | truncated
        infos = _with_masks(live, ~done)
        infos.update(final_obs=final_obs, _final_obs=done.copy(), final_info=_with_masks(ended, done),
                     _final_info=done.copy())
        return obs, reward, terminated, truncated, infos

    def _step_next(self, key, actions):
        hold = self._resetting
        obs, self._state, reward, terminated, truncated, info = self._core.step(
            key, self._state, actions, jnp.asarray(hold))
        live = ~hold
        terminated, truncated = np.asarray(terminated) & live, np.asarray(truncated) & live
        done = terminated | truncated
        obs = np.asarray(obs)                  # next episodes' first observations where ``done``
        shown = np.where(self._obs_mask(done), np.asarray(info["final_obs"]), obs)
        if hold.any():
            shown = np.where(self._obs_mask(hold), self._next_obs, shown)
        reward = np.where(live, np.asarray(reward, np.float64), 0.0)
        self._resetting, self._next_obs = done, obs
        return shown, reward, terminated, truncated, _masked(_host_info(info), live)

    def _obs_mask(self, mask):
        """A sub-env mask [B] broadcastable against observations [B, *obs_shape]."""
        return mask.reshape(mask.shape + (1,) * len(self.single_observation_space.shape))

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One RGB frame (H, W, 3) uint8 per sub-env, of the simulator's current state
        (in NEXT_STEP mode a sub-env whose episode just ended shows its next episode)."""
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        return tuple(_render_rgb(self.env, self._state, i) for i in range(self.num_envs))

    @property
    def state(self):
        """The current batched :class:`~jaxfrenet.env.state.EnvState` (for rendering or baselines)."""
        return self._state


class HighwayGymEnv(gym.Env):
    """One highway environment as a ``gymnasium.Env`` (registered as ``jaxfrenet/Highway-v0``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, preset: str = "paper", action_mode: str = "continuous", render_mode: str | None = None,
                 params=None, **env_kwargs):
        _check_render_mode(render_mode)
        self.env = HighwayEnv(preset, action_mode=action_mode, **env_kwargs)
        self.params = self.env.default_params if params is None else params
        self._core = _Core(self.env, self.params, 1)
        self.observation_space = to_gym_space(self.env.observation_space)
        self.action_space = to_gym_space(self.env.action_space)
        self.render_mode = render_mode
        self._key = None
        self._state = None
        self._done = False

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None or self._key is None:
            self._key = _seed_key(seed)
        self._key, k = jax.random.split(self._key)
        obs, self._state = self._core.reset(k)
        self._done = False
        return np.asarray(obs[0]), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self.env.action_mode == "discrete":
            a = _discrete_actions(action, self.action_space.n, 1, vector=False)
        else:
            a = np.asarray(action, np.float32).reshape((1,) + self.env.action_shape)
        self._key, k = jax.random.split(self._key)
        obs, state, reward, terminated, truncated, info = self._core.step(k, self._state, jnp.asarray(a))
        ended = bool(terminated[0] | truncated[0])
        # A single Gymnasium env does not reset itself: return the episode's
        # last observation (the batched core has already started the next one).
        if ended:
            obs = info["final_obs"]
        self._state = state
        self._done = ended
        out_info = {k: np.asarray(info[k][0]).item() for k in _INFO_KEYS}
        out_info["reward_terms"] = {k: float(v[0]) for k, v in info["reward_terms"].items()}
        return np.asarray(obs[0]), float(reward[0]), bool(terminated[0]), bool(truncated[0]), out_info

    def render(self):
        if self.render_mode != "rgb_array" or self._state is None:
            return None
        return _render_rgb(self.env, self._state, 0)


def _render_rgb(env, state, index) -> np.ndarray:
    """An RGB image (H, W, 3) uint8 of environment ``index``."""
    from jaxfrenet import render  # imports matplotlib (~0.4 s): only an env that renders pays for it
    plt = render._plt()
    fig, ax = plt.subplots(figsize=(8, 2.4), dpi=80)
    render.draw_scene(env, state, index, ax=ax)
    fig.canvas.draw()
    image = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return image


def _register():
    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point="jaxfrenet.wrappers.gymnasium:HighwayGymEnv",
                     vector_entry_point="jaxfrenet.wrappers.gymnasium:HighwayVectorEnv")


_register()
