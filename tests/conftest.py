"""Shared, session-scoped environments and compiled functions.

Compilation dominates test time on CPU, so every compiled function a test
needs is built once here and reused.
"""
import functools

import jax
import pytest

from jaxfrenet import HighwayEnv

B = 64          # batch used by the contract tests


@functools.lru_cache(maxsize=None)
def make_env(preset="paper", action_mode="continuous", **kw):
    return HighwayEnv(preset, action_mode=action_mode, **dict(kw))


@functools.lru_cache(maxsize=None)
def compiled_step(env):
    """jit(step_batch) with the params as an argument (compiled once per env and shape)."""
    return jax.jit(env.step_batch)


@functools.lru_cache(maxsize=None)
def compiled_reset(env, num_envs):
    return jax.jit(lambda key, params: env.reset_batch(key, params, num_envs))


ENV_CONFIGS = [("paper", "continuous"), ("paper", "discrete"), ("reference", "continuous"),
               ("reference", "discrete")]


@pytest.fixture(scope="session", params=ENV_CONFIGS, ids=lambda c: f"{c[0]}-{c[1]}")
def env(request):
    return make_env(*request.param)
