"""The statistics the benchmark scripts compute (no training here)."""
import numpy as np

from benchmarks.ma100 import WINDOW, best_moving_average


def test_best_moving_average_matches_a_loop_over_windows():
    returns = np.random.default_rng(3).normal(40.0, 30.0, 700)
    got = best_moving_average(returns, episodes=500, shuffles=3, seed=7)
    rng = np.random.default_rng(7)
    want = []
    for _ in range(3):
        order = rng.permutation(returns)[:500]
        want.append(max(order[i:i + WINDOW].mean() for i in range(500 - WINDOW + 1)))
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # A maximum over windows sits above the mean of the episodes it saw.
    assert (got > returns.mean()).all()


def test_best_moving_average_of_constant_returns_is_the_constant():
    np.testing.assert_allclose(best_moving_average(np.full(300, 12.5), 300, shuffles=2), 12.5)
