"""Shared, session-scoped environments and compiled functions.

Compilation dominates test time on CPU, so every compiled function a test
needs is built once here and reused.
"""
import functools

import jax
import pytest

from jaxfrenet import HighwayEnv

B = 64          # batch used by the contract tests

# The longest tests, measured (seconds, one process): run first, so that with
# ``pytest -n 2`` neither worker is left with one of them at the end while the
# other idles (longest-first scheduling).  (* measured with ``-n 2`` under
# heavy CPU steal, so about twice what a quiet machine takes.)
_LONGEST_FIRST = (
    "tests/test_notebooks.py::test_each_notebook_runs_top_to_bottom",        # 283 for the three
    "tests/test_train.py::test_every_algorithm_runs_end_to_end",             # 27-58 each
    "tests/test_train.py::test_two_cpu_devices_train_like_one",              # 56
    "tests/test_env.py::test_no_nan_or_inf_over_1000_random_steps_with_1024_envs",  # 107 + 73 *
    "tests/test_render.py::test_case_study_comparison_draws_every_agent",    # 99 *
    "tests/test_render.py::test_animation_writes_one_frame_per_step",        # 80 *
    "tests/test_render.py::test_scene_draws_every_visible_vehicle",          # 39
    "tests/test_evaluate.py::test_baselines_on_a_small_test_set",            # 37
    "tests/test_env.py::test_single_env_api_jits_vmaps",                     # 33
)


def pytest_collection_modifyitems(config, items):
    rank = lambda item: next((i for i, p in enumerate(_LONGEST_FIRST) if item.nodeid.startswith(p)),
                             len(_LONGEST_FIRST))
    items.sort(key=rank)      # stable: the rest keep their collection order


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
