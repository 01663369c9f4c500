"""Running a policy on fixed scenario sets and scoring its episodes.

:func:`evaluate_policy` runs a policy on a batch of scenarios (each
environment's first episode) and returns the per-episode Speed / Safety /
Comfort scores of :mod:`jaxfrenet.metrics`; :func:`make_evaluator` does the same
for policies built from data (checkpoints) inside one compilation.  The named
scenario sets (:func:`scenario_set`) are the same for every agent.
"""
from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxfrenet import metrics as M
from jaxfrenet.env.scenarios import TEST_SET_SIZE, scenario_set_key
from jaxfrenet.multihost import to_host

__all__ = ["EVAL_SEED", "RANDOM_SETS", "scenario_set", "test_set", "development_set", "validation_set",
           "evaluate_policy", "make_evaluator", "summarise"]

# The key of an evaluation's steps (perception noise; stochastic policies) unless one is given:
# the command's seed=, evaluate_policy and training's evaluations share it, so that they agree.
EVAL_SEED = 1
# The random scenario sets by name (``seed:<int>`` names a fresh one; see :func:`scenario_set`).
RANDOM_SETS = ("test", "development", "validation")


def scenario_set(env, params, name: str, num_scenarios: int = TEST_SET_SIZE):
    """``(obs, state)`` of a named random scenario set, the same for every agent.

    ``name``: ``validation`` (training picks checkpoints on it), ``development``
    (choices are made on it), ``test`` (sealed: it only reports) or
    ``seed:<int>`` (a fresh set from any integer); see
    :mod:`jaxfrenet.env.scenarios`.
    """
    return _reset(env, num_scenarios)(scenario_set_key(name), params)


@functools.cache
def _reset(env, num: int):
    """``jit(reset_batch)`` with the params traced: one compilation per env and size, any params."""
    return jax.jit(lambda key, params: env.reset_batch(key, params, num))


def test_set(env, params, num_scenarios: int = TEST_SET_SIZE):
    """``(obs, state)`` of the sealed test scenarios: for reporting, never for choosing."""
    return scenario_set(env, params, "test", num_scenarios)


def development_set(env, params, num_scenarios: int = TEST_SET_SIZE):
    """``(obs, state)`` of the development scenarios, on which defaults and options are chosen."""
    return scenario_set(env, params, "development", num_scenarios)


def validation_set(env, params, num_scenarios: int = TEST_SET_SIZE):
    """``(obs, state)`` of the validation scenarios, on which training picks its best checkpoint."""
    return scenario_set(env, params, "validation", num_scenarios)


def evaluate_policy(env, params, policy: Callable, state=None, num_scenarios: int = TEST_SET_SIZE,
                    max_steps: int | None = None, key=None, metric_params: M.MetricParams | None = None):
    """Per-episode scores of ``policy`` on each environment's first episode.

    Args:
      policy: ``policy(state, obs, key) -> action [B, ...]`` (RL agents read
        ``obs``, the baselines the state).
      state: a batched initial state (default: the development set, where choices are made;
        the sealed test set only reports).
      max_steps: RL steps to run (default: the episode step limit, so every
        episode ends by then).
    Returns:
      A dict of numpy arrays [B] (see :func:`jaxfrenet.metrics.scores`).
    """
    metric_params = M.MetricParams(target_speed=float(params.v_target)) if metric_params is None else metric_params
    if state is None:
        obs, state = development_set(env, params, num_scenarios)
    else:
        obs = env.observe(state)
    num = state.step.shape[-1]
    steps = int(params.max_steps) if max_steps is None else int(max_steps)
    key = jax.random.key(EVAL_SEED) if key is None else key
    out = _episodes(state, obs, key, params, metric_params, env=env, policy=policy, steps=steps, num=num)
    return {k: np.asarray(v) for k, v in to_host(out).items()}


def make_evaluator(env, params, make_act: Callable, max_steps: int | None = None,
                   metric_params: M.MetricParams | None = None):
    """``scores(agent, state, obs, key=None, params=None)``: :func:`evaluate_policy` for policies built from data.

    ``make_act(agent) -> policy(state, obs, key)`` builds the policy inside the
    compiled function from ``agent`` (a runner state, or anything that holds
    the parameters), so the checkpoints of one run share one compilation per
    scenario batch size, where :func:`evaluate_policy` compiles every new
    policy closure anew.  ``state`` / ``obs`` are a batched initial state and
    its observation (:func:`test_set`, :func:`validation_set`); ``key``
    defaults to :func:`evaluate_policy`'s.  ``params`` replaces the env
    params for one call as a traced argument, so a sweep over them (traffic
    density) shares one compilation.  Returns its per-episode arrays.
    """
    metric_params = M.MetricParams(target_speed=float(params.v_target)) if metric_params is None else metric_params
    steps = int(params.max_steps) if max_steps is None else int(max_steps)

    @jax.jit
    def run(agent, state, obs, key):
        return _scores(state, obs, key, params, metric_params, env=env, policy=make_act(agent), steps=steps,
                       num=state.step.shape[-1])

    @jax.jit
    def run_with(agent, state, obs, key, env_params):
        return _scores(state, obs, key, env_params, metric_params, env=env, policy=make_act(agent), steps=steps,
                       num=state.step.shape[-1])

    def scores(agent, state, obs, key=None, params=None):
        key = jax.random.key(EVAL_SEED) if key is None else key
        out = run(agent, state, obs, key) if params is None else run_with(agent, state, obs, key, params)
        return {k: np.asarray(v) for k, v in to_host(out).items()}

    return scores


@functools.partial(jax.jit, static_argnames=("env", "policy", "steps", "num"))
def _episodes(state, obs, key, params, metric_params, *, env, policy, steps, num):
    """The scores of ``steps`` steps of ``policy``; compiled once per (env, policy, steps, batch).

    Scenario sets of the same size (the three case studies) share one compilation.
    """
    return _scores(state, obs, key, params, metric_params, env=env, policy=policy, steps=steps, num=num)


def _scores(state, obs, key, params, metric_params, *, env, policy, steps, num):
    """Runs ``steps`` steps of ``policy`` from ``(state, obs)``; the episodes' scores (traced).

    Stacked ``metric_params`` (:func:`jaxfrenet.metrics.stack`, ``K`` readings)
    give every score a leading axis ``[K]`` from the same rollout.
    """
    k = M.num_readings(metric_params)
    init = M.init(num) if k is None else jax.vmap(lambda _: M.init(num))(jnp.arange(k))
    update = M.update if k is None else jax.vmap(M.update, in_axes=(0, None, 0))

    def body(carry, step_key):
        state, obs, acc = carry
        k_act, k_step = jax.random.split(step_key)
        action = policy(state, obs, k_act)
        obs, state, r, te, tr, info = env.step_batch(k_step, state, action, params)
        return (state, obs, update(acc, info, metric_params)), None

    (state, obs, acc), _ = jax.lax.scan(body, (state, obs, init), jax.random.split(key, steps))
    return (M.scores if k is None else jax.vmap(M.scores))(acc, metric_params)


def summarise(scores: dict) -> dict:
    """Means over episodes: the table's percentages, success and collision rates, return."""
    f = lambda k: float(np.mean(scores[k].astype(np.float64)))
    return {"speed": f("speed"), "safety": f("safety"), "comfort": f("comfort"), "average": f("average"),
            "success_rate": f("success"), "collision_rate": f("collision"), "offroad_rate": f("offroad"),
            "mean_return": f("episode_return"), "mean_length": f("episode_length"),
            "finished": f("done"), "episodes": int(scores["speed"].shape[0])}
