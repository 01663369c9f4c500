"""Scoring a run's policies while it trains: the validation set picks ``best.jfc``, the development
set scores the policies a run hands on (:class:`Evaluator`)."""
from __future__ import annotations

import math

import jax
import numpy as np

from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet.evaluation import make_evaluator, scenario_set, summarise

__all__ = ["Evaluator"]


class Evaluator:
    """Table II scores of every seed's deterministic policy, from one compiled function.

    It validates the chunks in :attr:`chunks` on the fixed validation set
    (``validation_scenarios``; those scores pick best.jfc) and scores the final
    policies on the development set (``eval_scenarios``).  The policy is built inside
    the compiled function from the runner state it is given
    (:func:`~jaxfrenet.evaluation.make_evaluator`), so every chunk reuses one
    compilation per scenario count.
    """

    FIELDS = ("speed", "safety", "comfort", "average", "success_rate", "mean_return")

    def __init__(self, cfg, env, params, spec, acfg, num_chunks: int, num_members: int):
        # A sweep's members are scored as seeds: the policy does not depend on the swept values.
        self.env, self.params, self.num_seeds = env, params, num_members
        self.validating = int(cfg.validation_scenarios) > 0
        self.column = C.select_column(cfg)                 # e.g. val_average: what best.jfc maximises
        names = {"val_average": "average", "val_mean_return": "return", "val_success_rate": "success"}
        self.criterion = f"validation {names[self.column]}" if self.validating else "training success, then return"
        k = min(int(cfg.validations), num_chunks)
        self.chunks = {math.ceil(num_chunks * (i + 1) / k) for i in range(k)}
        self.num_validation = int(cfg.validation_scenarios)

        def make_act(agent):
            act = spec.make_policy(agent, acfg, env, deterministic=True)
            return lambda s, obs, key: act(obs, key)

        self.scores = make_evaluator(env, params, make_act)
        self._sets = {}

    def _set(self, name: str, num: int):
        if name not in self._sets:
            self._sets[name] = scenario_set(self.env, self.params, name, num)
        return self._sets[name]

    def per_seed(self, agent, name: str, num: int) -> list[dict]:
        """``summarise`` of each seed of a (policy) state with a leading seed axis."""
        obs, state = self._set(name, num)
        return [summarise(self.scores(jax.tree.map(lambda x: x[i], agent), state, obs))
                for i in range(self.num_seeds)]

    def validate(self, state) -> dict:
        """A metrics row's ``val_*`` columns (means over seeds, and per seed)."""
        per_seed = self.per_seed(R.policy_state(state), "validation", self.num_validation)
        out = {}
        for k in self.FIELDS:
            vals = [s[k] for s in per_seed]
            out[f"val_{k}"] = float(np.mean(vals))
            out[f"val_{k}_per_seed"] = vals
        return out

    def blank(self) -> dict:
        nan = float("nan")
        return {c: v for k in self.FIELDS
                for c, v in ((f"val_{k}", nan), (f"val_{k}_per_seed", [nan] * self.num_seeds))}
