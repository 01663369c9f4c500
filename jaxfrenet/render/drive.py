"""Agents driving the same scenario, one strip each, as a GIF.

Each strip is the Frenet frame drawn to scale (``s`` to the right, ``d`` up),
a window that follows its ego.  Frames come every ``1 / fps`` s of simulated
time: the ego is the simulator's 0.1 s trace (interpolated linearly between
ticks), the other vehicles are exact at every decision (1 s apart) and, in
between, on the cubic through their positions and speeds at the two
decisions.  An ego whose episode ended stays where it ended, marked.
"""
from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from jaxfrenet import config as C
from jaxfrenet import runs as R
from jaxfrenet.agents import baselines as BL
from jaxfrenet.env.highway import HighwayEnv
from jaxfrenet.env.scenarios import CASE_STUDIES, TEST_SET_SIZE, case_study_state
from jaxfrenet.evaluation import RANDOM_SETS, scenario_set
from jaxfrenet.render import frenet as F
from jaxfrenet.render.figures import AGENT_NAMES
from jaxfrenet.render.scene import _plt

__all__ = ["drive_gif", "pose_at", "draw_frame", "gif_from_run", "check_scenario", "start_state", "agent_label"]


def pose_at(env, ep: F.Episode, time: float) -> dict:
    """Everyone's pose at ``time`` s of episode ``ep``: ``{"ego": (s, d, v), "cars": traffic dict}``.

    Positions are metres from the ego's start (:func:`~jaxfrenet.render.frenet.traffic_positions`);
    past the episode's end, the end.
    """
    time = min(max(time, 0.0), float(ep.t[-1]))
    ego = tuple(float(np.interp(time, ep.t, x)) for x in (ep.s, ep.d, ep.v))
    i = min(int(time // ep.step_s), len(ep.states) - 2) if len(ep.states) > 1 else 0
    a = F.traffic_positions(env, ep.states[i], ep.s0)
    if len(ep.states) == 1:
        return {"ego": ego, "cars": a}
    b = F.traffic_positions(env, ep.states[i + 1], ep.s0)
    # the last step may have ended early: its state is at the last tick that ran
    span = min(ep.step_s, float(ep.t[-1]) - i * ep.step_s) if i == len(ep.states) - 2 else ep.step_s
    u = np.clip((time - i * ep.step_s) / max(span, 1e-9), 0.0, 1.0)
    h00, h10, h01, h11 = 2 * u ** 3 - 3 * u ** 2 + 1, u ** 3 - 2 * u ** 2 + u, -2 * u ** 3 + 3 * u ** 2, u ** 3 - u ** 2
    cars = dict(a)
    cars["s"] = h00 * a["s"] + h10 * span * a["v"] + h01 * b["s"] + h11 * span * b["v"]
    cars["v"] = (1 - u) * a["v"] + u * b["v"]
    cars["d"] = (1 - u) * a["d"] + u * b["d"]
    return {"ego": ego, "cars": cars}


def draw_frame(ax, env, ep: F.Episode, time: float, window=(-25.0, 75.0), title: str = ""):
    """One strip: the road around the ego at ``time``, every vehicle with its speed."""
    pose = pose_at(env, ep, time)
    s_e, d_e, v_e = pose["ego"]
    lo, hi = s_e + window[0], s_e + window[1]
    right, left = env.lanes.edges
    ax.add_patch(_plt().Rectangle((lo, right), hi - lo, left - right, color="0.9", lw=0, zorder=0))
    for d in (right, left):
        ax.plot([lo, hi], [d, d], color="0.3", lw=1.2, zorder=1)
    first = np.floor(lo / 12.0) * 12.0                 # dashes fixed to the road, so that it moves past
    for c in env.lanes.centres[:-1]:
        b = c + 0.5 * env.lanes.width
        ax.plot([first, hi], [b, b], color="0.55", lw=0.9, ls=(0, (4, 8)), zorder=1)
    cars = pose["cars"]
    for i, j in enumerate(cars["slot"]):
        if lo - 5 < cars["s"][i] < hi + 5:
            F.draw_vehicle(ax, cars["s"][i], cars["d"][i], cars["length"][i], cars["width"][i],
                           F.KIND_COLOURS[int(cars["kind"][i]) % 3], vertical=False, label=f"{cars['v'][i]:.0f}",
                           gid=f"vehicle-{j}")
    ego = F.draw_vehicle(ax, s_e, d_e, env.ego_length, env.ego_width, F.EGO_COLOUR, vertical=False,
                         label=f"{v_e:.0f}", gid="ego", zorder=7)
    ended = time >= ep.t[-1] and ep.outcome != "running"
    status = {"success": "reached 500 m", "collision": "collision", "offroad": "off the road",
              "truncated": "time limit"}.get(ep.outcome, "") if ended else ""
    if ended and ep.outcome in ("collision", "offroad"):
        ego.set_edgecolor("black")
        ego.set_linewidth(1.8)
    ax.set_xlim(lo, hi)
    ax.set_ylim(right - 0.8, left + 0.8)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
    ax.set_title(title, fontsize=F.FONT + 1, loc="left", pad=2, weight="bold")
    ax.set_title(f"{status}   t = {min(time, ep.t[-1]):4.1f} s  {s_e:4.0f} m".strip(), fontsize=F.FONT + 1,
                 loc="right", pad=2, family="monospace",
                 color="#b00000" if ep.outcome in ("collision", "offroad") and ended else "black")


def drive_gif(env_episodes: dict, path, seconds: float = 10.0, fps: float = 8.0, window=(-25.0, 75.0),
              names: dict | None = None, width: float = 7.0, dpi: int = 115, colours: int = 48,
              caption: str = "") -> Path:
    """Writes a GIF of ``{label: (env, Episode)}``, one strip per agent, ``seconds`` of simulated time.

    ``fps`` frames per simulated second, played in real time; ``colours`` per
    frame's palette (fewer: a smaller file).  Returns the path.
    """
    from PIL import Image
    names = {**AGENT_NAMES, **(names or {})}
    plt = _plt()
    strip = width * (window[1] - window[0]) ** -1 * 16.0            # inches of a to-scale 16 m road
    height = len(env_episodes) * (strip + 0.26) + (0.22 if caption else 0.04)
    fig = plt.figure(figsize=(width, height), dpi=dpi)
    axes = [fig.add_axes((0.01, 1 - (k + 1) * (strip + 0.26) / height, 0.975, strip / height))
            for k in range(len(env_episodes))]
    if caption:
        fig.text(0.01, 0.012, caption, fontsize=F.FONT, ha="left", va="bottom", color="0.25")
    frames = []
    for k in range(int(round(seconds * fps)) + 1):
        time = k / fps
        for ax, (label, (env, ep)) in zip(axes, env_episodes.items()):
            ax.clear()
            draw_frame(ax, env, ep, time, window, names.get(label, label).replace("\n", " "))
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        frames.append(Image.fromarray(rgba[..., :3]).quantize(colors=colours, method=Image.Quantize.MEDIANCUT))
    plt.close(fig)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(round(1000 / fps)), loop=0,
                   optimize=True)
    return path


def check_scenario(name: str, key: str = "scenario"):
    """``ConfigError`` unless ``name`` is a case study or ``<set>:<index>`` of a random set of 1000."""
    if name in CASE_STUDIES:
        return
    group, sep, index = name.partition(":")
    if not sep or group not in RANDOM_SETS or not index.isdigit() or int(index) >= TEST_SET_SIZE:
        raise C.ConfigError(f"bad value {name!r} for {key}: case1, case2, case3 or <set>:<index> with a set of "
                            f"{', '.join(RANDOM_SETS)} and an index below {TEST_SET_SIZE}")


def start_state(env, params, scenario: str):
    """The batch-of-one state of a case study or of ``<set>:<index>``."""
    if scenario in CASE_STUDIES:
        return case_study_state(env, scenario, 1, params)[1]
    group, _, index = scenario.partition(":")
    i = int(index)
    state = scenario_set(env, params, group)[1]
    return jax.tree.map(lambda x: x[..., i:i + 1], state).replace(history=state.history[i:i + 1])


def agent_label(cfg) -> str:
    """The evaluation's label of a run's learner: ``ddpg``, ``dqn-lattice``, ..."""
    algo = str(cfg.algo_name)
    return f"{algo}-lattice" if cfg.env.get("lane_planner") == "lattice" else algo


def gif_from_run(run_dir, out, baseline: str = "agile", scenario: str = "case1", seconds: float = 8.0,
                 fps: float = 8.0, which: str = "best", label: str = "") -> Path:
    """The GIF of ``python -m jaxfrenet.render gif``: a run's agent (seed 0) and a baseline from one start.

    Raises ``ConfigError`` / ``CheckpointError`` for a run it cannot use.
    """
    policy, env, params, cfg = R.load_agent(run_dir, which)
    if env.preset != "paper":
        raise C.ConfigError(f"{run_dir} drives the {env.preset} preset; the baselines drive the paper preset")
    label = label or agent_label(cfg)
    base_env = env if env.action_mode == "continuous" and env.lane_planner == "quintic" else HighwayEnv("paper")
    act = BL.make_policy(base_env, params, baseline)
    steps = int(np.ceil(seconds / (env.ticks_per_step * float(params.dt))))
    episodes = {}
    for name, (e, pol) in ((label, (env, policy)), (baseline, (base_env, lambda s, o, k: act(s)))):
        episodes[name] = (e, F.episode(e, params, pol, start_state(e, params, scenario), max_steps=steps))
    caption = f"{scenario}: the same start for both, keyed as the evaluation's episodes; numbers: speeds in m/s"
    return drive_gif(episodes, out, seconds, fps, caption=caption)
