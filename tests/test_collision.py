"""Box overlap and time-to-collision."""
import numpy as np
import pytest

from jaxfrenet.sim.collision import box_overlap, pairwise_overlap, time_to_collision


def test_box_overlap_edges():
    assert bool(box_overlap(4.9, 0.0, 5.0, 5.0, 2.0, 2.0))
    assert not bool(box_overlap(5.0, 0.0, 5.0, 5.0, 2.0, 2.0))       # touching is not overlapping
    assert not bool(box_overlap(0.0, 2.0, 5.0, 5.0, 2.0, 2.0))
    assert bool(box_overlap(-7.4, 1.9, 10.0, 5.0, 2.0, 2.0))


def test_pairwise_overlap_is_symmetric_and_wraps():
    s = np.array([1.0, 398.0, 100.0], np.float32)
    d = np.zeros(3, np.float32)
    m = np.asarray(pairwise_overlap(s, d, np.full(3, 5.0), np.full(3, 2.0), np.ones(3, bool), 400.0))
    assert m[0, 1] and m[1, 0] and not m[0, 2] and not m.diagonal().any()
    assert not np.asarray(pairwise_overlap(s, d, np.full(3, 5.0), np.full(3, 2.0), np.ones(3, bool))).any()
    m2 = np.asarray(pairwise_overlap(s, d, np.full(3, 5.0), np.full(3, 2.0), np.array([1, 0, 1], bool), 400.0))
    assert not m2.any()


def test_time_to_collision_cases():
    assert float(time_to_collision(20.0, 15.0, 10.0)) == pytest.approx(4.0)
    assert np.isinf(float(time_to_collision(20.0, 10.0, 15.0)))          # opening
    assert np.isinf(float(time_to_collision(20.0, 10.0, 10.0)))
    assert np.isinf(float(time_to_collision(np.inf, 30.0, 0.0)))         # no leader
    assert float(time_to_collision(0.0, 10.0, 10.0)) == 0.0             # touching
    assert float(time_to_collision(-1.0, 5.0, 10.0)) == 0.0
