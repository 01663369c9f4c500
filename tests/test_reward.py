"""Reward terms of both presets against hand computation."""
import numpy as np
import pytest

from jaxfrenet.env import HighwayEnv
from jaxfrenet.env.reward import paper_reward, reference_reward

PAPER = HighwayEnv("paper").default_params
REF = HighwayEnv("reference").default_params


def test_paper_speed_bell():
    for v, e in ((13.89, 0.0), (8.89, 5.0), (0.0, 13.89)):
        r, terms = paper_reward(10.0, v, False, False, False, PAPER)
        assert float(r) == pytest.approx(10 * np.exp(-e * e / 125.0), rel=1e-5)
        assert float(terms["lane_change"]) == 0.0


def test_paper_lane_change_gain_and_penalty():
    rv = 10 * np.exp(-(13.89 - 11.0) ** 2 / 125.0)
    r, t = paper_reward(10.0, 11.0, True, False, False, PAPER)            # +10 % speed
    assert float(r) == pytest.approx(rv * 2.07, rel=1e-5)
    assert float(t["speed"]) + float(t["lane_change"]) == pytest.approx(float(r), rel=1e-6)
    rv = 10 * np.exp(-(13.89 - 10.5) ** 2 / 125.0)
    r, _ = paper_reward(10.0, 10.5, True, False, False, PAPER)            # +5 %: penalised
    assert float(r) == pytest.approx(rv * 0.8, rel=1e-5)


def test_paper_terminal_penalties_replace_the_shaped_reward():
    r, t = paper_reward(10.0, 13.89, True, True, True, PAPER)
    assert float(r) == -10.0 and float(t["collision"]) == -10.0 and float(t["offroad"]) == 0.0
    r, t = paper_reward(10.0, 13.89, False, False, True, PAPER)
    assert float(r) == -10.0 and float(t["offroad"]) == -10.0 and float(t["speed"]) == 0.0


def test_reference_reward_is_the_codes():
    for v in (0.0, 10.0, 12.89, 13.89):
        r, _ = reference_reward(10.0, v, False, False, False, REF)
        assert float(r) == pytest.approx(10 * np.exp(-(13.89 - v) ** 2 / 5.0), rel=1e-5, abs=1e-12)
    r, _ = reference_reward(10.0, 10.8, True, False, False, REF)          # +8 %: doubled
    assert float(r) == pytest.approx(2 * 10 * np.exp(-(13.89 - 10.8) ** 2 / 5.0), rel=1e-5)
    r, _ = reference_reward(10.0, 10.5, True, False, False, REF)          # +5 %: x 0.8
    assert float(r) == pytest.approx(0.8 * 10 * np.exp(-(13.89 - 10.5) ** 2 / 5.0), rel=1e-5)
    r, _ = reference_reward(0.0, 3.0, True, False, False, REF)            # from rest: gain = -1
    assert float(r) == pytest.approx(0.8 * 10 * np.exp(-(13.89 - 3.0) ** 2 / 5.0), rel=1e-4)
    assert float(reference_reward(10.0, 13.0, False, False, True, REF)[0]) == -10.0
    assert float(reference_reward(10.0, 13.0, False, True, True, REF)[0]) == -10.0
