"""jaxfrenet.stats against closed forms, exhaustive enumeration and invariants."""
import itertools

import numpy as np
import pytest

from jaxfrenet import stats as S


def test_the_interval_of_a_normal_sample_is_the_textbook_one():
    """For n normal draws the percentile bootstrap of the mean is mean +- 1.96 s / sqrt(n)."""
    x = np.random.default_rng(3).normal(50.0, 10.0, size=2000)
    iv = S.interval(x, num_resamples=20000)
    half = 1.959964 * x.std(ddof=1) / np.sqrt(x.size)
    assert iv.mean == pytest.approx(x.mean())
    assert iv.low == pytest.approx(x.mean() - half, abs=0.06 * half)
    assert iv.high == pytest.approx(x.mean() + half, abs=0.06 * half)
    assert (iv.n_seeds, iv.n_scenarios) == (1, 2000)


def test_the_interval_covers_the_true_mean_95_times_in_100():
    rng = np.random.default_rng(0)
    trials = 400
    covered = sum(_covers(rng, t) for t in range(trials))
    # binomial(400, 0.95): sd 4.4 trials; the percentile bootstrap runs a little narrow at n = 200
    assert 0.91 * trials <= covered <= 0.98 * trials


def _covers(rng, t):
    iv = S.interval(rng.normal(0.0, 1.0, size=200), num_resamples=1000, seed=t)
    return iv.low <= 0.0 <= iv.high


def _exact_quantiles(values, probs):
    """Quantiles of a discrete distribution given by equally likely ``values`` (lower / upper inverse CDF)."""
    v = np.sort(values)
    return [v[int(np.ceil(p * v.size)) - 1] for p in probs]


def test_paired_interval_matches_the_enumerated_bootstrap_on_a_tiny_set():
    """With 6 scenarios there are 6**6 equally likely resamples: their exact percentiles
    bound the Monte Carlo interval of the paired difference."""
    rng = np.random.default_rng(1)
    a, b = rng.normal(80, 8, size=6), rng.normal(77, 8, size=6)
    d = a - b
    every = np.array([d[list(idx)].mean() for idx in itertools.product(range(6), repeat=6)])
    lo_exact, hi_exact = _exact_quantiles(every, (0.025, 0.975))
    iv = S.paired_difference(a, b, num_resamples=200_000)
    assert iv.mean == pytest.approx(d.mean())
    spread = every.std()
    assert iv.low == pytest.approx(lo_exact, abs=0.02 * spread)
    assert iv.high == pytest.approx(hi_exact, abs=0.02 * spread)


def test_stratified_interval_matches_the_enumerated_two_level_bootstrap():
    """2 seeds x 4 scenarios: every (seed draw, scenario draw) pair, 2**2 * 4**4 of them, enumerated."""
    rng = np.random.default_rng(2)
    x = rng.normal(60, 10, size=(2, 4)) + np.array([[0.0], [6.0]])       # a seed effect
    every = np.array([x[list(r)][:, list(c)].mean() for r in itertools.product(range(2), repeat=2)
                      for c in itertools.product(range(4), repeat=4)])
    lo_exact, hi_exact = _exact_quantiles(every, (0.025, 0.975))
    iv = S.interval(x, num_resamples=200_000)
    assert iv.low == pytest.approx(lo_exact, abs=0.03 * every.std())
    assert iv.high == pytest.approx(hi_exact, abs=0.03 * every.std())
    assert iv.per_seed == pytest.approx(tuple(x.mean(1)))


def test_identical_seeds_add_no_uncertainty():
    """Rows that are all alike: resampling seeds changes nothing, so the interval is the
    scenario bootstrap's, draw for draw."""
    row = np.random.default_rng(4).uniform(0, 100, size=300)
    cols = np.random.default_rng(9).multinomial(300, np.full(300, 1 / 300), size=500).astype(float)
    one = S.bootstrap_means(row, 500, seed=0, scenario_counts=cols)
    five = S.bootstrap_means(np.tile(row, (5, 1)), 500, seed=7, scenario_counts=cols)
    np.testing.assert_allclose(five, one, rtol=1e-12)


def test_seed_variation_widens_the_interval():
    rng = np.random.default_rng(5)
    base = rng.normal(70, 10, size=(5, 400))
    shifted = base + np.array([[-4.0], [-2.0], [0.0], [2.0], [4.0]])
    assert S.interval(shifted).half_width > 1.5 * S.interval(base).half_width


def test_permutation_test_matches_every_sign_pattern():
    """Monte Carlo sign flips against all 2**12 of them."""
    rng = np.random.default_rng(6)
    a, b = rng.normal(1.0, 1.0, size=12), rng.normal(0.4, 1.0, size=12)
    d = a - b
    signs = np.array(list(itertools.product((1.0, -1.0), repeat=12)))
    exact = np.mean(np.abs(signs @ d) >= abs(d.sum()) - 1e-9)
    assert S.paired_permutation_test(a, b) == pytest.approx(exact)          # enumerated (n <= 16)
    mc = S.paired_permutation_test(a, b, num_permutations=100_000, exact_below=0)
    assert mc == pytest.approx(exact, abs=0.006)


def test_same_seed_same_interval_and_a_clear_error_on_bad_scores():
    x = np.random.default_rng(8).uniform(size=(3, 50))
    assert S.interval(x, seed=11) == S.interval(x, seed=11)
    assert S.interval(x, seed=11) != S.interval(x, seed=12)
    with pytest.raises(ValueError, match="non-finite"):
        S.interval(np.array([1.0, np.nan]))
    with pytest.raises(ValueError, match="same scenarios"):
        S.paired_difference(np.ones(3), np.ones(4))
