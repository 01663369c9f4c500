"""Interval estimates for evaluation scores: bootstrap, stratified bootstrap, paired comparisons.

Every agent of a table is scored on the same ``n`` scenarios, so its scores are
a matrix ``x [seeds, scenarios]`` (one row for a baseline, which has no
training seed).  What an interval means here follows rliable (Agarwal et al.
2021, "Deep RL at the edge of the statistical precipice"):

* a **baseline's** mean is uncertain through the scenarios drawn: the interval
  is a percentile bootstrap over scenarios;
* a **learned agent's** is uncertain through the scenarios and through its
  training run: each resample draws the ``S`` seeds (rows, whole) and the
  ``n`` scenarios (columns) with replacement, independently, and takes the
  mean of that sub-matrix.  A seed is resampled whole because a bad seed is
  bad on every scenario; the scenario draw is shared by the rows because every
  seed met the same scenarios.  With few seeds (5) a bootstrap over seeds
  runs narrow (it cannot see variation beyond the seeds it has): read a
  learned column's interval as a lower bound on its uncertainty;
* a **comparison** of two agents is paired: one scenario draw serves both, and
  each draws its own seeds.  The interval is that of the difference of means;
  a lead counts when the interval excludes zero.

All functions are NumPy, outside ``jit``: a table's statistics cost
milliseconds beside the rollouts.  Resamples are drawn from
``numpy.random.default_rng(seed)`` as multinomial counts, so a resample costs
a matrix-vector product, and the same ``seed`` gives the same interval.
"""
from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

__all__ = ["Interval", "interval", "paired_difference", "paired_permutation_test", "bootstrap_means",
           "NUM_RESAMPLES", "CONFIDENCE"]

NUM_RESAMPLES = 4000
CONFIDENCE = 0.95


class Interval(NamedTuple):
    """A mean and its percentile interval; ``per_seed`` are the rows' means."""

    mean: float
    low: float
    high: float
    n_seeds: int
    n_scenarios: int
    per_seed: tuple[float, ...]

    @property
    def half_width(self) -> float:
        return 0.5 * (self.high - self.low)

    def excludes_zero(self) -> bool:
        return self.low > 0.0 or self.high < 0.0


def _matrix(x) -> np.ndarray:
    x = np.asarray(x, np.float64)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"scores must be [scenarios] or [seeds, scenarios] and non-empty, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("scores hold a non-finite value")
    return x


def _counts(rng, n: int, num: int) -> np.ndarray:
    """``[num, n]`` resample counts: how often each of ``n`` items is drawn, ``n`` draws each."""
    return rng.multinomial(n, np.full(n, 1.0 / n), size=num).astype(np.float64)


def bootstrap_means(x, num_resamples: int = NUM_RESAMPLES, seed: int = 0, scenario_counts=None) -> np.ndarray:
    """``[num_resamples]`` bootstrap means of a score matrix ``x [S, n]`` (see the module docstring).

    ``scenario_counts [num_resamples, n]`` fixes the scenario draws (a paired
    comparison passes the same to both agents); the seed draws come from
    ``seed``.  A single row resamples scenarios only.
    """
    x = _matrix(x)
    s, n = x.shape
    rng = np.random.default_rng(seed)
    cols = _counts(rng, n, num_resamples) if scenario_counts is None else scenario_counts
    rows = _counts(rng, s, num_resamples) if s > 1 else np.ones((num_resamples, 1))
    # mean of x[rows][:, cols] = rows_b . x . cols_b / (S n), for every resample b at once
    return np.einsum("bs,sn,bn->b", rows, x, cols) / (s * n)


def _percentiles(samples: np.ndarray, confidence: float) -> tuple[float, float]:
    a = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(samples, [a, 1.0 - a])
    return float(lo), float(hi)


def interval(x, confidence: float = CONFIDENCE, num_resamples: int = NUM_RESAMPLES, seed: int = 0) -> Interval:
    """The mean of ``x [S, n]`` (or ``[n]``) with its percentile bootstrap interval."""
    x = _matrix(x)
    lo, hi = _percentiles(bootstrap_means(x, num_resamples, seed), confidence)
    return Interval(float(x.mean()), lo, hi, x.shape[0], x.shape[1], tuple(float(v) for v in x.mean(1)))


def paired_difference(a, b, confidence: float = CONFIDENCE, num_resamples: int = NUM_RESAMPLES,
                      seed: int = 0) -> Interval:
    """``mean(a) - mean(b)`` of two agents scored on the same scenarios, with its paired interval.

    ``a [Sa, n]`` and ``b [Sb, n]``: column ``j`` of both is scenario ``j``.
    One scenario draw per resample serves both; each agent draws its own seeds.
    ``per_seed`` is empty (the seeds of two agents do not pair).
    """
    a, b = _matrix(a), _matrix(b)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"a paired comparison needs the same scenarios: {a.shape[1]} against {b.shape[1]}")
    n = a.shape[1]
    rng = np.random.default_rng(seed)
    cols = _counts(rng, n, num_resamples)
    seeds = rng.integers(0, 2 ** 31, size=2)
    diff = (bootstrap_means(a, num_resamples, int(seeds[0]), cols)
            - bootstrap_means(b, num_resamples, int(seeds[1]), cols))
    lo, hi = _percentiles(diff, confidence)
    return Interval(float(a.mean() - b.mean()), lo, hi, max(a.shape[0], b.shape[0]), n, ())


def paired_permutation_test(a, b, num_permutations: int = 20000, seed: int = 0, exact_below: int = 16) -> float:
    """Two-sided p-value of "no difference" by sign flips of the per-scenario differences.

    ``a`` and ``b`` are ``[n]`` (or ``[S, n]``, averaged over seeds first):
    under the null each scenario's difference is as likely to have either
    sign.  With ``n <= exact_below`` every one of the ``2**n`` sign patterns
    is enumerated; otherwise ``num_permutations`` random ones are drawn (the
    observed pattern counted in, so p > 0).
    """
    d = _matrix(a).mean(0) - _matrix(b).mean(0)
    n = d.shape[0]
    observed = abs(d.mean())
    tol = 1e-12 * max(1.0, np.abs(d).max())
    if n <= exact_below:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=n)))
        return float(np.mean(np.abs(signs @ d) / n >= observed - tol))
    rng = np.random.default_rng(seed)
    signs = rng.choice((1.0, -1.0), size=(num_permutations, n))
    hits = np.sum(np.abs(signs @ d) / n >= observed - tol)
    return float((hits + 1) / (num_permutations + 1))
