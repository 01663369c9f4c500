"""Hyper-parameter sweeps trained as one program: ``sweep.algo.<field>=[v1,v2,...]``.

    python -m jaxfrenet.train algo=ppo "sweep.algo.learning_rate=[1e-4,3e-4,1e-3]" num_seeds=3

trains the 3 configurations x 3 seeds = 9 **members** at once: the learner is
built inside the vmapped ``init`` and ``update`` from a config whose swept
fields are traced scalars, so one compiled program runs every member.
Several sweep keys make a grid (their cartesian product, the last key varying
fastest: :func:`jaxfrenet.config.sweep_grid`).

Members are configuration-major: member ``m = c * num_seeds + s`` is
configuration ``c`` of the grid trained with seed ``seed + s``, from the same
PRNG key as seed ``s`` of a run without the sweep.  The runner state keeps one
leading axis of ``num_configs * num_seeds`` members, so checkpoints, resuming
and validation work on a sweep as on ``num_seeds`` seeds.

Sweepable are the float fields that the learner only computes with (learning
rates, coefficients, discounts ...).  Int, bool and str fields set sizes or
choose code paths and are refused when the command is parsed; a float field
the learner turns into a Python number (PPO's ``log_std_init`` builds the
network) is refused when the sweep is traced, with one line naming it.
"""
from __future__ import annotations

import contextlib
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet import stats

__all__ = ["Sweep", "TRACE_ERRORS", "config_column", "member_columns", "markdown", "nanmean"]

# What tracing raises where a traced value is needed as a Python number: a
# swept field used in an `if`, as a size, or converted with float()/int().
TRACE_ERRORS = (jax.errors.ConcretizationTypeError, jax.errors.TracerIntegerConversionError,
                jax.errors.TracerArrayConversionError)


def config_column(key: str, c: int) -> str:
    """The ``metrics.csv`` column of ``key`` averaged over configuration ``c``'s seeds."""
    return f"{key}_cfg{c}"


def member_columns(key: str, c: int, num_seeds: int) -> list[str]:
    """The ``metrics.csv`` columns of configuration ``c``'s seeds (its mean column for one seed)."""
    if num_seeds == 1:
        return [config_column(key, c)]
    return [f"{key}_cfg{c}_seed{s}" for s in range(num_seeds)]


def nanmean(values) -> float:
    """The mean of the finite values (NaN where there is none)."""
    v = np.asarray(values, np.float64)
    return float(v[np.isfinite(v)].mean()) if np.isfinite(v).any() else float("nan")


def _interval(values) -> dict:
    """Mean over seeds with its 95 % bootstrap interval over seeds (None for one seed, or where one has no value)."""
    v = np.asarray(values, np.float64)
    per_seed = [float(x) if math.isfinite(x) else None for x in v]
    if v.size < 2 or not np.isfinite(v).all():
        return {"mean": nanmean(v) if np.isfinite(v).any() else None, "low": None, "high": None,
                "per_seed": per_seed}
    iv = stats.interval(v[:, None])           # [seeds, 1]: resamples seeds
    return {"mean": iv.mean, "low": iv.low, "high": iv.high, "per_seed": per_seed}


class Sweep:
    """The members of a sweep run and the vmapped ``init(keys)`` / ``update(state)`` that train them."""

    def __init__(self, cfg, spec, acfg, env, env_params):
        self.algo = cfg.algo_name
        self.grid = C.sweep_grid(cfg)
        self.fields = list(C.sweep_fields(cfg))
        self.num_configs = len(self.grid)
        self.num_seeds = int(cfg.num_seeds)
        self.num_members = self.num_configs * self.num_seeds
        self.keys = R.member_keys(cfg)
        self._build = (spec, acfg, env, env_params)
        # [members] float32 per swept field, configuration-major like the keys.
        self.hparams = {f: jnp.asarray([g[f] for g in self.grid for _ in range(self.num_seeds)], jnp.float32)
                        for f in self.fields}
        self.init, self.update = self._vmapped(self.fields)

    def _vmapped(self, traced):
        """``(init, update)`` over the members, the ``traced`` fields traced and the others at configuration 0."""
        spec, acfg, env, env_params = self._build
        fixed = {f: self.grid[0][f] for f in self.fields if f not in traced}
        hp = {f: self.hparams[f] for f in traced}

        def learner(values):
            return R.make_learner(spec, dataclasses.replace(acfg, **fixed, **values), env, env_params)

        def init(keys):
            return jax.vmap(lambda v, k: learner(v).init(k))(hp, keys)

        def update(state):
            return jax.vmap(lambda v, s: learner(v).update(s))(hp, state)

        return init, update

    @contextlib.contextmanager
    def refusing_structure(self):
        """Turns the tracer errors of a swept field the learner needs as a Python number into a ConfigError."""
        try:
            yield
        except TRACE_ERRORS as e:
            raise C.ConfigError(self._structure_message()) from e

    def _structure_message(self) -> str:
        culprits = []
        for f in self.fields:                 # trace each field alone to name the one at fault
            init, update = self._vmapped([f])
            try:
                jax.eval_shape(update, jax.eval_shape(init, self.keys))
            except TRACE_ERRORS:
                culprits.append(f)
        names = culprits or self.fields
        keys = ", ".join(C.SWEEP_PREFIX + f for f in names)
        verb = "changes" if len(names) == 1 else "change"
        return (f"{keys} {verb} the program's shape or structure ({self.algo}'s learner needs it as a Python "
                "number: a size, a branch or a network setting); sweep it with separate runs")

    def metric_columns(self, metrics: dict, skip=()) -> dict:
        """``<metric>_cfg<c>``: each configuration's mean over a chunk's updates and its seeds.

        ``metrics``: a chunk's learner metrics, leaves ``[updates, members, ...]``;
        the keys in ``skip`` (the episode statistics, which metrics.csv weights by
        episodes) are left out.
        """
        out = {}
        for k, v in metrics.items():
            v = np.asarray(v, np.float64)
            if k in skip or v.ndim < 2 or v.shape[1] != self.num_members:
                continue
            v = v.reshape(v.shape[0], self.num_configs, self.num_seeds, -1)
            for c in range(self.num_configs):
                out[config_column(k, c)] = nanmean(v[:, c])
        return out

    def describe(self, c: int) -> str:
        """``learning_rate=0.0003 ent_coef=0.01``: configuration ``c``'s values."""
        return " ".join(f"{k}={v:g}" for k, v in self.grid[c].items())

    def table(self, rows: list[dict], score_column: str | None, evaluation: dict | None) -> list[dict]:
        """The summary's per-configuration table, best first.

        ``rows``: metrics.csv rows (strings or numbers).  Each configuration
        gets its final training return and success and, with validation, the
        ``score_column`` of the last validated chunk, as means over seeds with
        95 % bootstrap intervals over seeds; with ``evaluation`` (the summary's
        development-set scores per member) its Average too.  Ranked by the
        validation score where there is one, else by the final training return.
        """
        f = lambda x: float(x) if x not in (None, "") else float("nan")
        last = rows[-1] if rows else {}
        validated = [r for r in rows if score_column and math.isfinite(f(r.get(score_column)))]
        table = []
        for c in range(self.num_configs):
            entry = {"config": c, **self.grid[c], "final_training": {
                k: _interval([f(last.get(col)) for col in member_columns(k, c, self.num_seeds)])
                for k in ("episode_return", "success_rate")}}
            if validated:
                entry["validation"] = {"column": score_column, "chunk": int(f(validated[-1]["chunk"])),
                                       **_interval([f(validated[-1].get(col))
                                                    for col in member_columns(score_column, c, self.num_seeds)])}
            if evaluation is not None:
                scores = evaluation["per_seed"][c * self.num_seeds:(c + 1) * self.num_seeds]
                entry["evaluation_average"] = _interval([s["average"] for s in scores])
            table.append(entry)
        rank_by = (lambda e: e["validation"]["mean"]) if validated else \
            (lambda e: e["final_training"]["episode_return"]["mean"])
        order = sorted(table, key=lambda e: -rank_by(e) if rank_by(e) is not None and math.isfinite(rank_by(e))
                       else math.inf)
        for rank, e in enumerate(order, 1):
            e["rank"] = rank
        return order

    def ranked_by(self, table: list[dict]) -> str:
        return (f"validation {table[0]['validation']['column']} (last validated chunk)"
                if table and "validation" in table[0] else "final training episode_return")


def _cell(iv: dict | None, digits: int) -> str:
    if iv is None or iv.get("mean") is None:
        return "n/a"
    if iv["low"] is None:
        return f"{iv['mean']:.{digits}f}"
    return f"{iv['mean']:.{digits}f} [{iv['low']:.{digits}f}, {iv['high']:.{digits}f}]"


def markdown(table: list[dict], fields: list[str]) -> str:
    """The ranked table as markdown: each configuration's values and scores (mean [95 % interval])."""
    head = ["rank", "config", *fields, "return", "success"]
    has_val = any("validation" in e for e in table)
    has_eval = any("evaluation_average" in e for e in table)
    if has_val:
        head.append(table[0]["validation"]["column"])
    if has_eval:
        head.append("evaluation average")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in table:
        cells = [str(e["rank"]), f"cfg{e['config']}", *(f"{e[k]:g}" for k in fields),
                 _cell(e["final_training"]["episode_return"], 1), _cell(e["final_training"]["success_rate"], 2)]
        if has_val:
            cells.append(_cell(e.get("validation"), 2))
        if has_eval:
            cells.append(_cell(e.get("evaluation_average"), 1))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
