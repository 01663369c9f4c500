"""Pictures are drawn from the state they are given (headless matplotlib).

Every figure is rendered on a tiny scenario, checked not to be blank, and its
drawn artists (boxes, lines, bands, bars) are compared with the states,
plans and tables they come from.
"""
import functools
import io
import json
import math
import subprocess
import sys

import jax
import numpy as np
import pytest

pytest.importorskip("matplotlib")

from conftest import make_env

from jaxfrenet import render
from jaxfrenet.agents import baselines as BL
from jaxfrenet.env.scenarios import CASE_STUDIES, case_study_state
from jaxfrenet.evaluate import PAPER_TABLE, evaluate_policy, table
from jaxfrenet.render import charts, drive, figures
from jaxfrenet.render import frenet as F
from jaxfrenet.sim import road as road_lib


@pytest.mark.slow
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


# ----------------------------------------------------------------------------- helpers

@functools.cache
def _setup():
    """The paper preset with 3-step episodes, and the two baselines as policies (one compilation each)."""
    env = make_env("paper")
    params = env.default_params.replace(max_steps=3)
    agents = {}
    for name in ("safe", "agile"):
        act = BL.make_policy(env, params, name)
        agents[name] = ((lambda s, o, k, act=act: act(s)), env, params)
    return env, params, agents


def _not_blank(fig):
    """The rendered figure has ink: many pixels that are neither white nor one flat colour."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=40)
    from PIL import Image
    img = np.asarray(Image.open(buf).convert("L"), np.float64)
    assert img.std() > 20 and (img < 200).mean() > 0.05, (img.std(), (img < 200).mean())


def _by_gid(artists, gid):
    found = [a for a in artists if a.get_gid() == gid]
    assert len(found) == 1, (gid, len(found))
    return found[0]


def _centre(rect):
    x, y = rect.get_xy()
    return x + 0.5 * rect.get_width(), y + 0.5 * rect.get_height()


def _rel_s(env, s0, s):
    return float(road_lib.delta_s(env.road, np.float32(s0), np.float32(s)))


# ----------------------------------------------------------------------------- Fig. 6

@pytest.mark.slow
def test_case_study_figure_draws_every_episode_where_its_states_are(tmp_path):
    env, params, agents = _setup()
    cases = ("case1", "case3")
    episodes = figures.case_episodes(cases, agents)
    steps = 2
    fig = figures.draw_cases(episodes, agents, steps=steps)
    assert len(fig.axes) == len(cases) * len(agents)
    _not_blank(fig)
    for r, case in enumerate(cases):
        for c, label in enumerate(agents):
            ax, ep = fig.axes[r * len(agents) + c], episodes[case, label]
            start, end = ep.states[0], ep.states[min(steps, len(ep.states) - 1)]
            # the ego: the box at its start state, the faded box at the state after `steps` decisions
            assert np.allclose(_centre(_by_gid(ax.patches, "ego")), (float(start.ego.d[0]), 0.0), atol=1e-4)
            s_end = _rel_s(env, ep.s0, end.ego.s[0])
            assert np.allclose(_centre(_by_gid(ax.patches, "ego-end")), (float(end.ego.d[0]), s_end), atol=1e-3)
            # its path is the simulator's tick trace, solid, ending at that state
            path = _by_gid(ax.lines, "ego-path")
            assert path.get_linestyle() == "-"
            xy = path.get_xydata()
            assert np.allclose(xy[-1], (float(end.ego.d[0]), s_end), atol=1e-3)
            assert np.allclose(xy[0], (float(start.ego.d[0]), 0.0))
            # every other vehicle in the window, at its start state and (outlined) at its end state
            tr0, tr1 = start.traffic, end.traffic
            for j in np.flatnonzero(np.asarray(tr0.active[:, 0])):
                for gid, tr in ((f"vehicle-{j}", tr0), (f"vehicle-end-{j}", tr1)):
                    s, half = _rel_s(env, ep.s0, tr.s[j, 0]), 0.5 * float(tr.length[j, 0])
                    boxes = [a for a in ax.patches if a.get_gid() == gid]
                    lo, hi = ax.get_ylim()
                    if s - half > hi or s + half < lo:
                        assert not boxes
                        continue
                    box = boxes[0]
                    assert np.allclose(_centre(box), (float(tr.d[j, 0]), s), atol=1e-3)
                    assert math.isclose(box.get_height(), float(tr.length[j, 0]), rel_tol=1e-6)
            speeds = {t.get_text() for t in ax.texts}
            assert f"{float(tr0.v[0, 0]):.1f}" in speeds
            # below the panel: the episode's scores and the paper's Table I
            text = next(t.get_text() for t in ax.texts if t.get_text().startswith("ours"))
            ours, paper = text.splitlines()[:2]
            assert [int(v) for v in ours[len("ours"):].split("/")] == [
                int(f"{ep.scores[k]:.0f}") for k in ("speed", "safety", "comfort")]
            column = PAPER_TABLE[case][figures.PAPER_COLUMNS[label]]
            assert [int(v) for v in paper[len("paper"):].split("/")] == [column[k] for k in
                                                                         ("speed", "safety", "comfort")]
    # the scores are the evaluation's, for the same scenario and key
    policy, env_, p = agents["safe"]
    state = case_study_state(env_, "case1", 1, p)[1]
    evaluated = evaluate_policy(env_, p, policy, state=state)
    for k in ("speed", "safety", "comfort"):
        assert math.isclose(episodes["case1", "safe"].scores[k], float(evaluated[k][0]), abs_tol=1e-3)
    # the old entry point still draws (and saves) the grid
    out = tmp_path / "cases.png"
    fig = render.compare_agents(("case1",), agents, steps=1, path=out)
    assert out.exists() and len(fig.axes) == len(agents)


# ----------------------------------------------------------------------------- Figs. 2 and 3

@pytest.mark.slow
def test_lattice_and_corridor_figures_draw_the_planners_candidates():
    env, params, _ = _setup()
    state = case_study_state(env, "case2", 1, params)[1]
    safe = BL.safe()
    st = F.lattice_step(env, state, safe, params)
    # the bold candidate is the one the baseline acts on, and the cheapest feasible one
    action = np.asarray(jax.jit(BL.make_policy(env, params, safe))(state))[0]
    lerp = lambda a, lo, hi: lo + 0.5 * (a + 1) * (hi - lo)
    assert st.chosen >= 0 and st.feasible[st.chosen]
    assert np.isclose(st.v_f[st.chosen], lerp(action[0], params.v_f_min, params.v_f_max), atol=1e-4)
    assert np.isclose(st.d_f[st.chosen], lerp(action[1], params.d_f_min, params.d_f_max), atol=1e-4)
    assert np.isclose(st.t_f[st.chosen], lerp(action[2], params.t_f_min, params.t_f_max), atol=1e-4)
    assert st.cost[st.chosen] == st.cost[st.feasible].min()
    # a candidate crossed at a contact is one the planner found infeasible; some are
    assert (st.hit >= 0).any() and not st.feasible[st.hit >= 0].any()
    # every candidate starts at the ego and settles at its end offset
    assert np.allclose(st.s[:, 0], 0.0, atol=1e-4) and np.allclose(st.d[:, 0], float(state.ego.d[0]), atol=1e-4)
    assert np.allclose(st.d[:, -1], st.d_f, atol=1e-3)

    fig = figures.lattice_figure(env, state, {"Safe baseline": safe}, params)
    _not_blank(fig)
    ax = fig.axes[0]
    lines = {line.get_gid(): line for line in ax.lines if line.get_gid()}
    drawn = [g for g in lines if g.startswith(("candidate-", "chosen-"))]
    assert len(drawn) == int(st.on_road.sum())
    for gid in drawn:
        c = int(gid.split("-")[1])
        assert np.allclose(lines[gid].get_xydata(), np.stack([st.s[c], st.d[c]], axis=1))
        if not st.feasible[c]:
            assert lines[gid].get_linestyle() != "-"
    chosen = lines[f"chosen-{st.chosen}"]
    assert chosen.get_linewidth() > max(lines[g].get_linewidth() for g in drawn if g.startswith("candidate-"))
    for c in np.flatnonzero(st.hit >= 0):
        assert np.allclose(lines[f"hit-{c}"].get_xydata()[0], (st.s_check[c, st.hit[c]], st.d_check[c, st.hit[c]]))
    tr = state.traffic
    for j in np.flatnonzero(np.asarray(tr.active[:, 0])):
        box = _by_gid(ax.patches, f"vehicle-{j}")
        assert np.allclose(_centre(box), (_rel_s(env, state.ego.s[0], tr.s[j, 0]), float(tr.d[j, 0])), atol=1e-3)

    fig = figures.corridor_figure(env, state, {"Safe baseline": safe}, params)
    _not_blank(fig)
    ax_s, ax_d = fig.axes[:2]
    s_lines = {line.get_gid(): line for line in ax_s.lines if line.get_gid()}
    assert np.allclose(s_lines[f"chosen-{st.chosen}"].get_xydata(), np.stack([st.t, st.s[st.chosen]], axis=1))
    d_lines = {line.get_gid(): line for line in ax_d.lines if line.get_gid()}
    assert np.allclose(d_lines[f"chosen-{st.chosen}"].get_xydata(), np.stack([st.t, st.d[st.chosen]], axis=1))
    bands = [b for b in ax_s.collections if (b.get_gid() or "").startswith("occupancy-s-")]
    assert bands
    for band in bands:
        j = int(band.get_gid().rsplit("-", 1)[1])
        xy = band.get_paths()[0].vertices
        at0 = xy[np.isclose(xy[:, 0], 0.0)][:, 1]
        half = 0.5 * (env.ego_length + float(tr.length[j, 0])) + st.margin
        ds = _rel_s(env, state.ego.s[0], tr.s[j, 0])
        assert np.isclose(at0.min(), ds - half, atol=1e-3) and np.isclose(at0.max(), ds + half, atol=1e-3)
        at_end = xy[np.isclose(xy[:, 0], st.t[-1])][:, 1]           # constant speed along its lane
        assert np.isclose(at_end.max(), ds + float(tr.v[j, 0]) * st.t[-1] + half, atol=1e-3)


# ----------------------------------------------------------------------------- charts

def test_table_chart_bars_are_the_table_and_the_paper_sits_on_its_agents_bar():
    rng = np.random.default_rng(0)
    mats = {label: {k: np.clip(rng.normal(loc, 5.0, (seeds, 20)), 0, 100) for k in
                    ("speed", "safety", "comfort", "average", "success", "collision", "episode_return")}
            for label, loc, seeds in (("safe", 70.0, 1), ("ddpg", 80.0, 3))}
    t = table("test", mats, {"safe": "baseline", "ddpg": "learned"}, resamples=200)
    fig = charts.table_chart(t)
    _not_blank(fig)
    ax = fig.axes[0]
    for label in ("safe", "ddpg"):
        bars = [p for p in ax.patches if p.get_gid() == f"bars-{label}"] or \
            [p for c in ax.containers if c.get_gid() == f"bars-{label}" for p in c]
        assert len(bars) == 4
        for bar, k in zip(bars, ("speed", "safety", "comfort", "average")):
            row = t["agents"][label]["metrics"][k]
            assert np.isclose(bar.get_height(), row["mean"])
        marker = _by_gid(ax.lines, f"paper-{label}")
        paper = PAPER_TABLE["test"][figures.PAPER_COLUMNS[label]]
        x_bars = [b.get_x() + 0.5 * b.get_width() for b in bars]
        assert np.allclose(marker.get_xydata(), np.stack([x_bars, [paper[k] for k in
                                                                   ("speed", "safety", "comfort", "average")]], 1))
    # the error bars span each 95 % interval
    segments = np.concatenate([c.get_segments() for c in ax.collections if hasattr(c, "get_segments")])
    lows_highs = sorted((round(s[0][1], 6), round(s[1][1], 6)) for s in segments)
    want = sorted((round(r["ci95"][0], 6), round(r["ci95"][1], 6)) for a in t["agents"].values()
                  for k, r in a["metrics"].items() if k in ("speed", "safety", "comfort", "average"))
    assert np.allclose(lows_highs, want)
    # the legend is outside the data
    fig.canvas.draw()
    assert fig.legends[0].get_window_extent().x0 > ax.get_window_extent().x1


def _fake_run(path, seed, val, success):
    path.mkdir()
    (path / "config.yaml").write_text(f"seed: {seed}\n")
    rows = ["chunk,update,env_steps,success_rate,val_average"]
    rows += [f"{i + 1},{i + 1},{(i + 1) * 1000},{s},{v}" for i, (v, s) in enumerate(zip(val, success))]
    (path / "metrics.csv").write_text("\n".join(rows) + "\n")
    return path


def test_learning_chart_draws_the_mean_over_seeds_and_its_interval(tmp_path):
    vals = [[80.0, float("nan"), 84.0], [82.0, float("nan"), 88.0], [78.0, float("nan"), 86.0]]
    runs = [_fake_run(tmp_path / f"r{k}", k, v, [0.5, 0.7, 0.9]) for k, v in enumerate(vals)]
    curves = charts.learning_curves({"ddpg": runs})
    assert curves["ddpg"]["seeds"] == [0, 1, 2] and curves["ddpg"]["env_steps"] == [1000, 2000, 3000]
    json.dumps(curves)                                          # the committed file's content
    fig = charts.learning_chart(curves)
    _not_blank(fig)
    mean = _by_gid(fig.axes[0].lines, "mean-ddpg-val_average")
    rows = np.array(vals)[:, [0, 2]]                            # the chunk without a validation is left out
    assert np.allclose(mean.get_xydata(), np.stack([[0.001, 0.003], rows.mean(0)], 1))
    band = _by_gid(fig.axes[0].collections, "band-ddpg-val_average").get_paths()[0].vertices
    half = charts.t_quantile(2) * rows.std(0, ddof=1) / math.sqrt(3)
    assert np.isclose(band[:, 1].max(), (rows.mean(0) + half).max())
    assert np.isclose(band[:, 1].min(), (rows.mean(0) - half).min())
    success = _by_gid(fig.axes[1].lines, "mean-ddpg-success_rate")
    assert np.allclose(success.get_ydata(), [50.0, 70.0, 90.0])
    assert math.isclose(charts.t_quantile(4), 2.776) and abs(charts.t_quantile(30) - 2.042) < 0.005


# ----------------------------------------------------------------------------- the GIF

def test_gif_frames_put_everyone_where_the_states_are(tmp_path):
    from PIL import Image
    env, params, agents = _setup()
    policy = agents["safe"][0]
    ep = F.episode(env, params, policy, case_study_state(env, "case3", 1, params)[1], max_steps=2)
    plt = render._plt()
    fig, ax = plt.subplots(figsize=(7, 1.2))
    drive.draw_frame(ax, env, ep, 1.0)                          # a decision: the state itself
    state = ep.states[1]
    s_e = _rel_s(env, ep.s0, state.ego.s[0])
    assert np.allclose(_centre(_by_gid(ax.patches, "ego")), (s_e, float(state.ego.d[0])), atol=1e-3)
    lo, hi = ax.get_xlim()
    tr = state.traffic
    for j in np.flatnonzero(np.asarray(tr.active[:, 0])):
        s = _rel_s(env, ep.s0, tr.s[j, 0])
        if lo < s < hi:
            assert np.allclose(_centre(_by_gid(ax.patches, f"vehicle-{j}")), (s, float(tr.d[j, 0])), atol=1e-3)
    ax.clear()
    drive.draw_frame(ax, env, ep, 0.5)                          # between two: the ego on its tick trace
    k = int(np.argmin(np.abs(ep.t - 0.5)))
    assert np.allclose(_centre(_by_gid(ax.patches, "ego")), (ep.s[k], ep.d[k]), atol=1e-3)
    _not_blank(fig)
    plt.close(fig)
    path = drive.drive_gif({"safe": (env, ep), "again": (env, ep)}, tmp_path / "d.gif", seconds=1.0, fps=4)
    img = Image.open(path)
    assert img.n_frames == 5 and path.stat().st_size < 2e6
    img.seek(2)
    frame = np.asarray(img.convert("L"), np.float64)
    assert frame.std() > 20


def test_gif_command_refuses_bad_input_in_one_line(tmp_path, capsys):
    from jaxfrenet.render.__main__ import main
    for args, expected in ((["gif"], "needs a run directory"), (["gof", "x"], "unknown command 'gof'"),
                           (["gif", str(tmp_path)], "is not a run directory"),
                           (["gif", str(tmp_path), "baseline=fast"], "bad value 'fast' for baseline"),
                           (["gif", str(tmp_path), "scenario=case9"], "bad value 'case9' for scenario"),
                           (["gif", str(tmp_path), "secnds=3"], "unknown key 'secnds'")):
        assert main(args) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and expected in err, err
    out = subprocess.run([sys.executable, "-m", "jaxfrenet.render", "gif", str(tmp_path / "none")],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "not a run directory" in out.stderr


def test_figures_command_names_the_missing_run_in_one_line(capsys):
    from benchmarks import figures as bench
    assert bench.main(["ddpg=/no/such/run", "only=gif"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "gif needs a trained run" in err and "ddpg=" in err
    assert bench.main(["only=fig9"]) == 2
    assert "bad value 'fig9'" in capsys.readouterr().err
