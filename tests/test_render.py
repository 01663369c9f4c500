"""Pictures are drawn from the state they are given (headless matplotlib)."""
import pytest

pytest.importorskip("matplotlib")

from conftest import make_env
from jaxfrenet import render
from jaxfrenet.agents import baselines as BL
from jaxfrenet.env.scenarios import CASE_STUDIES, case_study_state


def test_scene_draws_every_visible_vehicle_and_the_candidates():
    env = make_env("paper")
    p = env.default_params
    obs, state = case_study_state(env, "case1", 1, p)
    ax = render.draw_scene(env, state, 0, candidates=BL.safe(), window=(-30.0, 110.0))
    n_vehicles = len(CASE_STUDIES["case1"].vehicles)
    assert len(ax.patches) == n_vehicles + 2                  # every vehicle in the window, the ego, the road
    speeds = sorted(t.get_text() for t in ax.texts)
    assert "10.0" in speeds and "12.0" in speeds              # labelled in m/s
    grid = BL.safe().grid
    lanes_on_road = 3                                         # case1's ego is in lane 0: both neighbours exist
    drawn = [line for line in ax.lines if line.get_linewidth() in (0.6, 2.2)]
    assert len(drawn) == grid.num_speeds * grid.num_times * lanes_on_road
    ax.figure.clf()


def test_animation_writes_one_frame_per_step(tmp_path):
    from PIL import Image
    env = make_env("paper")
    p = env.default_params
    obs, state = case_study_state(env, "case3", 1, p)
    act = BL.make_policy(env, p, "agile")
    states, infos = render.rollout_frames(env, p, state, lambda s, o, k: act(s), steps=4)
    assert len(states) == 5 and len(infos) == 4
    path = render.animate(env, states, tmp_path / "ep.gif")
    assert path.suffix == ".gif" and path.exists()
    assert Image.open(path).n_frames == 5


def test_case_study_comparison_draws_every_agent_on_every_case(tmp_path):
    env = make_env("paper")
    p = env.default_params
    safe, agile = BL.make_policy(env, p, "safe"), BL.make_policy(env, p, "agile")
    fig = render.compare_agents(("case1", "case3"), {"safe": (lambda s, o, k: safe(s), env, p),
                                                    "agile": (lambda s, o, k: agile(s), env, p)},
                                steps=2, path=tmp_path / "cases.png")
    assert len(fig.axes) == 4 and (tmp_path / "cases.png").exists()
    assert [a.get_title() for a in fig.axes] == ["case1: safe", "case1: agile", "case3: safe", "case3: agile"]
