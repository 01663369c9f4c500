"""Evaluation on the fixed scenarios: the paper's tables.

    python -m jaxfrenet.evaluate agents=safe,agile,ddpg:runs/a,dqn:runs/b scenarios=test

The library part, :func:`evaluate_policy`, runs a policy on a batch of
scenarios (each environment's first episode) and returns the per-episode
Speed / Safety / Comfort scores of :mod:`jaxfrenet.metrics`.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxfrenet import metrics as M
from jaxfrenet.env.scenarios import TEST_SET_SIZE, test_set_key

__all__ = ["evaluate_policy", "test_set", "summarise"]


def test_set(env, params, num_scenarios: int = TEST_SET_SIZE):
    """``(obs, state)`` of the fixed test scenarios (the same for every agent)."""
    return jax.jit(lambda k: env.reset_batch(k, params, num_scenarios))(test_set_key())


def evaluate_policy(env, params, policy: Callable, state=None, num_scenarios: int = TEST_SET_SIZE,
                    max_steps: int | None = None, key=None, metric_params: M.MetricParams | None = None):
    """Per-episode scores of ``policy`` on each environment's first episode.

    Args:
      policy: ``policy(state, obs, key) -> action [B, ...]`` (RL agents read
        ``obs``, the baselines the state).
      state: a batched initial state (default: the fixed test set).
      max_steps: RL steps to run (default: the episode step limit, so every
        episode ends by then).
    Returns:
      A dict of numpy arrays [B] (see :func:`jaxfrenet.metrics.scores`).
    """
    metric_params = M.MetricParams(target_speed=float(params.v_target)) if metric_params is None else metric_params
    if state is None:
        obs, state = test_set(env, params, num_scenarios)
    else:
        obs = env.observe(state)
    num = state.step.shape[-1]
    steps = int(params.max_steps) if max_steps is None else int(max_steps)
    key = jax.random.key(1) if key is None else key

    @jax.jit
    def run(state, obs, key):
        def body(carry, k):
            state, obs, acc = carry
            k_act, k_step = jax.random.split(k)
            action = policy(state, obs, k_act)
            obs, state, r, te, tr, info = env.step_batch(k_step, state, action, params)
            return (state, obs, M.update(acc, info, metric_params)), None

        (state, obs, acc), _ = jax.lax.scan(body, (state, obs, M.init(num)), jax.random.split(key, steps))
        return M.scores(acc, metric_params)

    return {k: np.asarray(v) for k, v in run(state, obs, key).items()}


def summarise(scores: dict) -> dict:
    """Means over episodes: the table's percentages, success and collision rates, return."""
    f = lambda k: float(np.mean(scores[k].astype(np.float64)))
    return {"speed": f("speed"), "safety": f("safety"), "comfort": f("comfort"), "average": f("average"),
            "success_rate": f("success"), "collision_rate": f("collision"), "offroad_rate": f("offroad"),
            "mean_return": f("episode_return"), "mean_length": f("episode_length"),
            "finished": f("done"), "episodes": int(scores["speed"].shape[0])}
