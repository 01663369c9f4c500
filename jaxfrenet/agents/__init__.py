"""Learners (PPO, A2C, TRPO, DDPG, DQN), their networks, and the baseline drivers.

:data:`LEARNERS` / :func:`get_learner` name each learner with its config class,
``make_learner`` / ``make_train`` / ``make_policy``, ``validate`` and action kind.
"""
from jaxfrenet.agents.registry import LEARNERS, LearnerSpec, get_learner

__all__ = ["LEARNERS", "LearnerSpec", "get_learner"]
