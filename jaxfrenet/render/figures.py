"""The paper's planning figures, in the Frenet frame, legible at a page's width.

* :func:`compare_agents` (Fig. 6 with Table I): one row per case study, one
  column per agent; a window of road that follows the ego, every vehicle's
  speed written on it, the ego's driven path solid, the end poses, and below
  each panel that episode's Speed / Safety / Comfort beside the paper's;
* :func:`lattice_figure` (Fig. 2): a baseline's lattice for one planning step,
  every candidate coloured by its cost, the infeasible ones dashed with a
  cross where they first meet a vehicle, the chosen one bold;
* :func:`corridor_figure` (Fig. 3): the same step in the driving corridors --
  the s-t and d-t views of the other vehicles' predicted occupancy and of the
  candidates.

Each figure is ``width`` inches wide with text of at least
:data:`~jaxfrenet.render.frenet.FONT` points: shown at that width (a PNG of
130 dpi at 100 %) its text is at least 8 pt.
"""
from __future__ import annotations

import numpy as np
from matplotlib import colors as mcolors
from matplotlib import patheffects
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from jaxfrenet.agents import baselines as BL
from jaxfrenet.env.scenarios import CASE_STUDIES, case_study_state
from jaxfrenet.evaluation import PAPER_TABLE
from jaxfrenet.render import frenet as F
from jaxfrenet.render.scene import _plt

__all__ = ["compare_agents", "case_episodes", "draw_cases", "lattice_figure", "corridor_figure", "AGENT_NAMES",
           "AGENT_COLOURS", "PAPER_COLUMNS", "DPI"]

DPI = 130            # PNGs of a 6.5 in figure are 845 px wide: a page's (or a README's) width at 100 %
AGENT_NAMES = {"safe": "Safe baseline", "agile": "Agile baseline", "dqn-lattice": "Discrete RL\n(DQN + lattice)",
               "ddpg": "End-to-end RL\n(DDPG)", "ddpgfd+state-critic": "End-to-end RL (DDPG,\nstate critic, demos)"}
# One colour per agent in every chart (matplotlib's cycle, in Table II's column order).
AGENT_COLOURS = {"safe": "C0", "agile": "C1", "dqn-lattice": "C2", "ddpg": "C3", "ddpgfd+state-critic": "C4"}
# The paper's column of Tables I and II that each of our agents re-builds.
PAPER_COLUMNS = {"safe": "Safe Baseline", "agile": "Agile Baseline", "dqn-lattice": "Discrete RL",
                 "ddpg": "End-to-end RL"}
CHOSEN = "black"
INFEASIBLE = "0.45"


def _figure(width, height):
    return _plt().figure(figsize=(width, height), dpi=DPI)


def _axes(fig, left, bottom, width, height):
    """Axes placed in inches from the figure's lower left corner."""
    W, H = fig.get_size_inches()
    return fig.add_axes((left / W, bottom / H, width / W, height / H))


# ----------------------------------------------------------------------------- Fig. 6 and Table I

def case_episodes(cases, agents: dict, key=None, max_steps: int | None = None) -> dict:
    """``{(case, label): Episode}``: each agent's episode from each case study, keyed as the evaluation is."""
    out = {}
    for label, (policy, env, params) in agents.items():
        for case in cases:
            state = case_study_state(env, case, 1, params)[1]
            out[case, label] = F.episode(env, params, policy, state, max_steps, key)
    return out


def _outcome(ep: F.Episode) -> str:
    end = f"{ep.t[-1]:.0f} s"
    return {"success": f"500 m in {end}", "collision": f"collision at {end}", "offroad": f"off the road at {end}",
            "truncated": f"{ep.s[-1]:.0f} m in {end}", "running": f"{ep.s[-1]:.0f} m in {end}"}[ep.outcome]


def draw_cases(episodes: dict, agents: dict, steps: int = 8, window=(-20.0, 100.0), names: dict | None = None,
               paper: dict | None = None, width: float = 6.5, panel_height: float = 2.3):
    """Draws :func:`case_episodes`' episodes: rows are cases, columns agents (``agents`` gives the order and
    each one's ``(policy, env, params)``).  The first ``steps`` decisions are drawn: the scene at the start,
    the ego's path and everyone's pose when they end (the ego faded, the others dashed)."""
    names = {**AGENT_NAMES, **(names or {})}
    paper = PAPER_COLUMNS if paper is None else paper
    cases = list(dict.fromkeys(c for c, _ in episodes))
    labels = list(agents)
    left, gap, top, text_h, row_gap = 0.78, 0.1, 1.02, 0.44, 0.12
    col_w = (width - left - 0.05 - gap * (len(labels) - 1)) / len(labels)
    row_h = panel_height + text_h + row_gap
    height = top + row_h * len(cases) + 0.05
    fig = _figure(width, height)
    for r, case in enumerate(cases):
        bottom = height - top - (r + 1) * row_h + text_h + row_gap
        for c, label in enumerate(labels):
            ax = _axes(fig, left + c * (col_w + gap), bottom, col_w, panel_height)
            ep, env = episodes[case, label], agents[label][1]
            _draw_case_panel(ax, env, ep, steps, window, first_column=c == 0)
            ours = [ep.scores[k] for k in ("speed", "safety", "comfort")]
            column = PAPER_TABLE.get(case, {}).get(paper.get(label, ""))
            lines = ["ours  " + "/".join(f"{x:3.0f}" for x in ours)]
            lines.append("paper " + "/".join(f"{column[k]:3d}" for k in ("speed", "safety", "comfort"))
                         if column else "paper   \u2013")
            lines.append(_outcome(ep))
            ax.text(0.5, -0.03, "\n".join(lines), transform=ax.transAxes, ha="center", va="top",
                    fontsize=F.FONT, family="monospace", linespacing=1.15,
                    color="#8b0000" if ep.outcome in ("collision", "offroad") else "black")
            if r == 0:
                ax.set_title(names.get(label, label), fontsize=F.FONT + 1, weight="bold", pad=3)
        name, what = CASE_STUDIES[case].name if case in CASE_STUDIES else case, ""
        if case in CASE_STUDIES:
            what = CASE_STUDIES[case].description.split(":")[0].lower()
        fig.text(0.1 / width, (bottom + 0.5 * panel_height) / height, f"{name.replace('case', 'Case ')}\n{what}",
                 rotation=90, ha="left", va="center", fontsize=F.FONT + 1, weight="bold")
    kinds = tuple(Patch(color=c) for c in F.KIND_COLOURS)
    handles = [Patch(color=F.EGO_COLOUR), Patch(color=F.EGO_COLOUR, alpha=0.45),
               Line2D([], [], color=F.EGO_COLOUR, lw=1.6), kinds,
               tuple(Patch(fill=False, edgecolor=c, ls=(0, (2, 1.5))) for c in F.KIND_COLOURS)]
    texts = ["ego at the start", f"at {steps} s", "ego's path", "car, van, truck", f"at {steps} s"]
    fig.legend(handles=handles, labels=texts, loc="upper left", bbox_to_anchor=(0.08 / width, 1 - 0.03 / height),
               ncol=5, fontsize=F.FONT, frameon=False, handlelength=2.2, columnspacing=1.2, handletextpad=0.4,
               handler_map={tuple: HandlerTuple(ndivide=None, pad=0.1)})
    fig.text(0.12 / width, 1 - 0.3 / height,
             "Speeds in m/s on each vehicle; s: metres from the ego's start; the four lanes are widened.\n"
             f"\u201cAt {steps} s\u201d: or where the episode ended (the ego outlined in black where it crashed).\n"
             "Below: speed / safety / comfort (%) of this episode, the paper's (its Table I), and how it ended.",
             fontsize=F.FONT, ha="left", va="top", linespacing=1.3)
    return fig


def _draw_case_panel(ax, env, ep: F.Episode, steps: int, window, first_column: bool):
    n = min(steps, len(ep.states) - 1)
    k = ep.ticks_until(n)
    s_end, d_end, v_end = ep.s[k - 1], ep.d[k - 1], ep.v[k - 1]
    lo, hi = window
    shift = max(0.0, s_end + 0.5 * env.ego_length + 3.0 - hi)      # the window follows the ego
    lo, hi = lo + shift, hi + shift
    F.draw_road(ax, env.lanes, (lo, hi), vertical=True)
    F.draw_traffic(ax, env, ep.states[n], ep.s0, (lo, hi), labels=False, outline=True, gid="vehicle-end")
    F.draw_traffic(ax, env, ep.states[0], ep.s0, (lo, hi), labels=True, gid="vehicle")
    ax.plot(ep.d[:k], ep.s[:k], color=F.EGO_COLOUR, lw=1.6, solid_capstyle="round", zorder=6, gid="ego-path")
    F.draw_vehicle(ax, 0.0, ep.d[0], env.ego_length, env.ego_width, F.EGO_COLOUR, label=f"{ep.v[0]:.1f}",
                   gid="ego", zorder=7)
    end = F.draw_vehicle(ax, s_end, d_end, env.ego_length, env.ego_width, F.EGO_COLOUR, label=f"{v_end:.1f}",
                         alpha=0.45, gid="ego-end", zorder=7)
    if ep.outcome in ("collision", "offroad") and n == len(ep.states) - 1:
        end.set_edgecolor("black")             # where it crashed: outlined, its speed still legible
        end.set_linewidth(1.6)
        end.set_alpha(0.8)
    ax.set_xticks([])
    ax.tick_params(labelsize=F.FONT, length=2, pad=1)
    ticks = np.arange(np.ceil(lo / 20) * 20, hi + 1e-6, 20)
    ax.set_yticks(ticks)
    if not first_column:
        ax.tick_params(left=False, labelleft=False)
    else:
        ax.set_ylabel("s (m)", fontsize=F.FONT, labelpad=1)
    for spine in ax.spines.values():
        spine.set_visible(False)


def compare_agents(cases, agents: dict, steps: int = 8, path=None, key=None, window=(-20.0, 100.0), *,
                   names: dict | None = None, paper: dict | None = None, max_steps: int | None = None):
    """The paper's Fig. 6 beside its Table I: rows are case studies, columns agents.

    Args:
      cases: case-study names (:data:`~jaxfrenet.env.scenarios.CASE_STUDIES`).
      agents: ``{label: (policy, env, env_params)}``; each agent drives its own
        environment (the baselines and DQN use different action modes), with
        ``policy(state, obs, key) -> action``.
      steps: RL decisions (seconds) drawn of each episode.
      key: the episodes' key (default: the evaluation's, so the scores are
        those of ``python -m jaxfrenet.evaluate scenarios=case1,...``).
      window: ``(behind, ahead)`` metres of road around the ego's start; it
        moves forward with the ego when its end pose would leave it.
      names: display names per label; paper: ``{label: the paper's column}``
        (default :data:`PAPER_COLUMNS`).
      max_steps: decisions of the scored episode (default: the episode limit).
    Returns:
      The matplotlib figure (saved to ``path`` if given).
    """
    episodes = case_episodes(cases, agents, key, max_steps)
    fig = draw_cases(episodes, agents, steps, window, names, paper)
    if path is not None:
        fig.savefig(path, dpi=DPI)
    return fig


# ----------------------------------------------------------------------------- Figs. 2 and 3

def _cost_norm(steps):
    costs = np.concatenate([st.cost[st.feasible] for st in steps] or [np.ones(1)])
    lo, hi = (float(costs.min()), float(costs.max())) if costs.size else (1.0, 10.0)
    return mcolors.LogNorm(max(lo, 1e-3), max(hi, lo * 1.01, 1e-2))


def _order(st: F.LatticeStep):
    """Candidates in drawing order: infeasible first, then feasible from the dearest to the chosen one."""
    bad = [c for c in np.flatnonzero(st.on_road & ~st.feasible)]
    good = sorted(np.flatnonzero(st.feasible), key=lambda c: -st.cost[c])
    return bad, [c for c in good if c != st.chosen]


def _candidates(ax, st: F.LatticeStep, x, y, hit_xy, norm, cmap):
    """Every on-road candidate as a line ``(x[c], y[c])``; the infeasible dashed with a cross at
    ``hit_xy(c)`` where they first meet a vehicle; the chosen one bold."""
    bad, good = _order(st)
    for c in bad:
        ax.plot(x[c], y[c], color=INFEASIBLE, lw=0.7, ls=(0, (3, 2)), zorder=2, gid=f"candidate-{c}")
        if st.hit[c] >= 0:
            ax.plot(*hit_xy(c), marker="x", ms=4.5, mew=1.0, color="black", zorder=3, gid=f"hit-{c}")
    for c in good:
        ax.plot(x[c], y[c], color=cmap(norm(st.cost[c])), lw=1.1, zorder=3, gid=f"candidate-{c}")
    if st.chosen >= 0:
        c = st.chosen
        ax.plot(x[c], y[c], color=cmap(norm(st.cost[c])), lw=2.6, zorder=4, gid=f"chosen-{c}",
                path_effects=[patheffects.Stroke(linewidth=4.2, foreground=CHOSEN), patheffects.Normal()])


def _step_title(name, st: F.LatticeStep):
    move = {0: "keep the lane", 1: "change left", -1: "change right"}.get(st.target_lane - st.ego_lane, "")
    return (f"{name}: {int(st.feasible.sum())} of {int(st.on_road.sum())} candidates feasible; behaviour: "
            f"{st.v_target:.1f} m/s, {move}; margin {st.margin:.1f} m")


def _legend(fig, y, norm_label="cost J"):
    handles = [Line2D([], [], color="#3b528b", lw=1.1, label=f"feasible (colour: {norm_label})"),
               Line2D([], [], color=INFEASIBLE, lw=0.7, ls=(0, (3, 2)), label="infeasible"),
               Line2D([], [], color="black", marker="x", ls="none", ms=4.5, label="first contact"),
               Line2D([], [], color="#fde725", lw=2.6, label="chosen",
                      path_effects=[patheffects.Stroke(linewidth=4.2, foreground=CHOSEN), patheffects.Normal()])]
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, y), ncol=4, fontsize=F.FONT,
               frameon=False, handlelength=2.0, columnspacing=1.2)


def _steps(env, state, baselines, env_params):
    return {name: F.lattice_step(env, state, b, env_params) for name, b in baselines.items()}


def lattice_figure(env, state, baselines: dict | None = None, env_params=None, path=None, width: float = 6.5,
                   ahead: float | None = None, cmap: str = "viridis"):
    """Fig. 2: each baseline's lattice candidates for one planning step of ``state`` (environment 0).

    ``baselines``: ``{name: BaselineParams}`` (default the Safe and the Agile
    baseline), one row each; ``ahead``: metres of road shown ahead of the ego
    (default: as far as the candidates reach).  Returns the figure (saved to
    ``path`` if given).
    """
    baselines = baselines or {"Safe baseline": BL.safe(), "Agile baseline": BL.agile()}
    steps = _steps(env, state, baselines, env_params)
    norm, cm = _cost_norm(steps.values()), _plt().get_cmap(cmap)
    far = ahead if ahead is not None else max(float(st.s[st.on_road].max()) for st in steps.values()) + 8.0
    lo = -15.0
    panel_h, head, gap, foot = 1.5, 0.62, 0.58, 0.36
    height = head + len(steps) * (panel_h + gap) - gap + foot
    fig = _figure(width, height)
    s0 = float(state.ego.s[0])
    for r, (name, st) in enumerate(steps.items()):
        bottom = foot + (len(steps) - 1 - r) * (panel_h + gap)
        ax = _axes(fig, 0.5, bottom, width - 1.35, panel_h)
        F.draw_road(ax, env.lanes, (lo, far), vertical=False)
        F.draw_traffic(ax, env, state, s0, (lo, far), vertical=False, labels=True)
        F.draw_vehicle(ax, 0.0, float(state.ego.d[0]), env.ego_length, env.ego_width, F.EGO_COLOUR, vertical=False,
                       label=f"{float(state.ego.v[0]):.1f}", gid="ego", zorder=7)
        _candidates(ax, st, st.s, st.d, lambda c: (st.s_check[c, st.hit[c]], st.d_check[c, st.hit[c]]), norm, cm)
        ax.set_title(_step_title(name, st), fontsize=F.FONT, loc="left", pad=3)
        ax.tick_params(labelsize=F.FONT, length=2, pad=1)
        ax.set_yticks(env.lanes.centres)
        ax.set_ylabel("d (m)", fontsize=F.FONT, labelpad=1)
        ax.set_xlabel("s \u2212 s$_{ego}$ (m)", fontsize=F.FONT, labelpad=1)
        bar = fig.colorbar(_plt().cm.ScalarMappable(norm=norm, cmap=cm), cax=_axes(fig, width - 0.75, bottom,
                                                                                      0.1, panel_h))
        bar.set_label("cost J (log scale)", fontsize=F.FONT)
        bar.ax.tick_params(labelsize=F.FONT)
    _legend(fig, 1 - 0.02 / height)
    fig.text(0.5, 1 - 0.27 / height, "One planning step: each candidate's path over the 6 s horizon; vehicles "
             "at t = 0 (m/s); d exaggerated", ha="center", va="top", fontsize=F.FONT)
    if path is not None:
        fig.savefig(path, dpi=DPI)
    return fig


def _obstacles(env, state, st: F.LatticeStep):
    """The vehicles a candidate of ``st`` can reach: ``(cars, lon_half, lat_half)`` where ``cars`` are the
    active vehicles (:func:`~jaxfrenet.render.frenet.traffic_positions`, relative to the ego) whose
    forbidden region -- their box grown by the ego's half size and the margin -- some candidate's
    lateral and longitudinal ranges meet."""
    cars = F.traffic_positions(env, state, float(state.ego.s[0]))
    lon_half = 0.5 * (st.ego_length + cars["length"]) + st.margin
    lat_half = 0.5 * (st.ego_width + cars["width"]) + st.margin
    on = st.on_road
    d_lo, d_hi = st.d[on].min(), st.d[on].max()
    s_lo, s_hi = st.s[on].min(axis=0), st.s[on].max(axis=0)                   # [K]
    s_o = cars["s"][:, None] + cars["v"][:, None] * st.t[None]
    reach = ((cars["d"] + lat_half > d_lo) & (cars["d"] - lat_half < d_hi)
             & ((s_o + lon_half[:, None] > s_lo) & (s_o - lon_half[:, None] < s_hi)).any(axis=1))
    keep = np.flatnonzero(reach)
    return {k: v[keep] for k, v in cars.items()}, lon_half[keep], lat_half[keep]


def corridor_figure(env, state, baselines: dict | None = None, env_params=None, path=None, width: float = 6.5,
                    cmap: str = "viridis"):
    """Fig. 3: one planning step in the driving corridors, one row per baseline.

    Left, s-t: each reachable vehicle's predicted occupancy (constant speed in
    its lane; the band is where the ego's centre may not be: the vehicle's
    length plus the ego's, and the safety margin either side) and every
    candidate's ``s(t)``.  Right, d-t: the same vehicles' lateral bands while
    some candidate is level with them, and every candidate's ``d(t)``.  A
    candidate meets a vehicle where it is inside both of its bands at once
    (the crosses).  Returns the figure (saved to ``path`` if given).
    """
    baselines = baselines or {"Safe baseline": BL.safe(), "Agile baseline": BL.agile()}
    steps = _steps(env, state, baselines, env_params)
    norm, cm = _cost_norm(steps.values()), _plt().get_cmap(cmap)
    panel_h, head, gap, foot = 1.9, 0.62, 0.58, 0.36
    height = head + len(steps) * (panel_h + gap) - gap + foot
    fig = _figure(width, height)
    w = (width - 0.5 - 0.55 - 0.05) / 2
    for r, (name, st) in enumerate(steps.items()):
        bottom = foot + (len(steps) - 1 - r) * (panel_h + gap)
        ax_s = _axes(fig, 0.5, bottom, w, panel_h)
        ax_d = _axes(fig, 0.5 + w + 0.55, bottom, w, panel_h)
        cars, lon_half, lat_half = _obstacles(env, state, st)
        s_lo, s_hi = st.s[st.on_road].min(axis=0), st.s[st.on_road].max(axis=0)
        s_top = float(s_hi.max()) + 8
        s_bottom = min(-10.0, float(s_lo.min()) - 5)
        named = {}                 # vehicles with the same band along s share one label there
        for i, j in enumerate(cars["slot"]):
            colour, letter = F.KIND_COLOURS[int(cars["kind"][i]) % 3], chr(ord("A") + i)
            s_o = cars["s"][i] + cars["v"][i] * st.t
            ax_s.fill_between(st.t, s_o - lon_half[i], s_o + lon_half[i], color=colour, alpha=0.28, lw=0,
                              zorder=1, gid=f"occupancy-s-{j}")
            named.setdefault((round(cars["s"][i], 1), round(cars["v"][i], 1), colour), []).append(letter)
            level = (s_o + lon_half[i] > s_lo) & (s_o - lon_half[i] < s_hi)
            d = cars["d"][i]
            ax_d.fill_between(st.t, d - lat_half[i], d + lat_half[i], where=level, color=colour, alpha=0.28, lw=0,
                              zorder=1, gid=f"occupancy-d-{j}")
            if level.any():
                mid = st.t[level][len(st.t[level]) // 2]
                ax_d.text(mid, d, letter, fontsize=F.FONT, ha="center", va="center", color="black", zorder=5,
                          path_effects=[patheffects.withStroke(linewidth=2.0, foreground="white")])
        for (s_start, v, _colour), letters in named.items():
            s_o = s_start + v * st.t                  # the label sits on the band's first stretch in view
            inside = np.flatnonzero((s_o > s_bottom + 3) & (s_o < s_top - 3))
            if inside.size:
                k = inside[0] + 2
                ax_s.text(st.t[k], s_o[k], f"{', '.join(letters)}: {v:.1f} m/s", fontsize=F.FONT, va="center",
                          ha="left", color="black", zorder=5,
                          path_effects=[patheffects.withStroke(linewidth=2.0, foreground="white")])
        _candidates(ax_s, st, np.broadcast_to(st.t, st.s.shape), st.s,
                    lambda c: (st.t_check[st.hit[c]], st.s_check[c, st.hit[c]]), norm, cm)
        _candidates(ax_d, st, np.broadcast_to(st.t, st.d.shape), st.d,
                    lambda c: (st.t_check[st.hit[c]], st.d_check[c, st.hit[c]]), norm, cm)
        ax_s.set_ylim(s_bottom, s_top)
        right, left = env.lanes.edges
        ax_d.set_ylim(right, left)
        for c in env.lanes.centres[:-1]:
            ax_d.axhline(c + 0.5 * env.lanes.width, color="0.6", lw=0.7, ls=(0, (6, 6)), zorder=0)
        ax_d.set_yticks(env.lanes.centres)
        for ax, ylabel in ((ax_s, "s \u2212 s$_{ego}$ (m)"), (ax_d, "d (m)")):
            ax.set_xlim(0, st.t[-1])
            ax.set_xlabel("t (s)", fontsize=F.FONT, labelpad=1)
            ax.set_ylabel(ylabel, fontsize=F.FONT, labelpad=1)
            ax.tick_params(labelsize=F.FONT, length=2, pad=1)
            ax.grid(alpha=0.25, lw=0.5)
        ax_s.set_title(f"{name} (margin {st.margin:.1f} m): s\u2013t", fontsize=F.FONT, loc="left", pad=3)
        ax_d.set_title("d\u2013t: lateral bands while a candidate is level", fontsize=F.FONT, loc="left", pad=3)
    _legend(fig, 1 - 0.02 / height)
    fig.text(0.5, 1 - 0.27 / height, "Shaded: each vehicle's forbidden region for the ego's centre (A, B, ...)",
             ha="center", va="top", fontsize=F.FONT)
    if path is not None:
        fig.savefig(path, dpi=DPI)
    return fig
