"""The learner registry: each learner by name, with what a front end needs to build and check it.

::

    from jaxfrenet.agents import LEARNERS, get_learner
    spec = get_learner("ppo")
    config = spec.config(num_envs=64)
    spec.validate(config)                       # ValueError naming the field at fault
    train = jax.jit(spec.make_train(config, env, env.default_params))

``action_kind`` says which action space the learner drives (``"continuous"``
boxes of shape ``(A,)``, or ``"discrete"`` actions ``0 .. n-1``).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

from jaxfrenet.agents import a2c, ddpg, dqn, ppo, trpo

__all__ = ["LearnerSpec", "LEARNERS", "get_learner"]


class LearnerSpec(NamedTuple):
    """One learner: its name, config dataclass and the functions of the learner contract."""

    name: str
    config: type
    make_learner: Callable      # (config, env, env_params[, demonstrator]) -> Learner
    make_train: Callable        # (config, env, env_params) -> train(key) -> (runner_state, metrics)
    make_policy: Callable       # (runner_state, config, env, deterministic=True) -> act(obs, key)
    validate: Callable          # (config) -> None, or ValueError naming the field at fault
    action_kind: str            # "continuous" or "discrete"


def _spec(name, module, config, action_kind) -> LearnerSpec:
    return LearnerSpec(name, config, module.make_learner, module.make_train, module.make_policy,
                       module.validate, action_kind)


LEARNERS: dict[str, LearnerSpec] = {
    "ppo": _spec("ppo", ppo, ppo.PPOConfig, "continuous"),
    "a2c": _spec("a2c", a2c, a2c.A2CConfig, "continuous"),
    "trpo": _spec("trpo", trpo, trpo.TRPOConfig, "continuous"),
    "ddpg": _spec("ddpg", ddpg, ddpg.DDPGConfig, "continuous"),
    "dqn": _spec("dqn", dqn, dqn.DQNConfig, "discrete"),
}


def get_learner(name: str) -> LearnerSpec:
    """The registered learner ``name``; ``KeyError`` listing the names for an unknown one."""
    try:
        return LEARNERS[name]
    except KeyError:
        raise KeyError(f"unknown learner {name!r}: choose one of {', '.join(LEARNERS)}") from None
