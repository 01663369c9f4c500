"""Bird's-eye scenes in Cartesian coordinates, and episode animations of them (matplotlib).

Everything here runs outside ``jit`` on one environment of a batched state
(pick it with ``index``).  The view is centred on the ego and rotated so that
it drives to the right; the road is drawn in Cartesian coordinates, so bends
look like bends.

* :func:`draw_scene` -- road, lane lines, vehicles as boxes labelled with their
  speed in m/s, the ego's current plan, and (for the baselines) the lattice
  candidates: feasible in grey, infeasible in red, the chosen one in green;
* :func:`rollout_frames` + :func:`animate` -- an episode as a GIF (or MP4
  when ffmpeg is installed);
* :func:`draw_rollout` -- a scene with the path a policy drives from it.

The paper's figures are drawn in the Frenet frame instead (:mod:`.frenet`,
:mod:`.figures`).
"""
from __future__ import annotations

import functools
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxfrenet.agents import baselines as BL
from jaxfrenet.env.batching import as_batch_of_one, env_slice
from jaxfrenet.sim import road as road_lib
from jaxfrenet.sim.planner import candidate_grid, evaluate_candidates
from jaxfrenet.sim.polynomials import polyval

__all__ = ["draw_scene", "rollout_frames", "animate", "draw_rollout"]

EGO_COLOUR = "#d62728"
CAR_COLOURS = ("#1f77b4", "#2ca02c", "#9467bd")      # car, van, truck


def _plt():
    try:
        import matplotlib.pyplot as plt  # the session's backend (Agg on a headless machine)
    except ImportError as e:                                        # pragma: no cover
        raise ImportError("jaxfrenet.render needs matplotlib: pip install matplotlib") from e
    return plt


class _View:
    """Frenet -> rotated Cartesian coordinates centred on the ego."""

    def __init__(self, road, s_ego, d_ego):
        x0, y0 = road_lib.frenet_to_cartesian(road, s_ego, d_ego)
        _, _, th, _ = road_lib.pose(road, s_ego)
        self.road, self.x0, self.y0, self.th = road, float(x0), float(y0), float(th)

    def xy(self, s, d):
        x, y = road_lib.frenet_to_cartesian(self.road, jnp.asarray(s, jnp.float32), jnp.asarray(d, jnp.float32))
        x, y = np.asarray(x) - self.x0, np.asarray(y) - self.y0
        c, s_ = np.cos(-self.th), np.sin(-self.th)
        return c * x - s_ * y, s_ * x + c * y


def _box(view, s, d, length, width, n=6):
    """Polygon of an (s, d) box following the road's curvature."""
    ss = np.linspace(s - length / 2, s + length / 2, n)
    xs_r, ys_r = view.xy(ss, np.full(n, d - width / 2))
    xs_l, ys_l = view.xy(ss[::-1], np.full(n, d + width / 2))
    return np.stack([np.concatenate([xs_r, xs_l]), np.concatenate([ys_r, ys_l])], axis=1)


def _plan_path(ego, steps=40):
    """(Δs, d) along the ego's current plan, from now to its end, relative to the ego's s."""
    t_now, t_end = float(ego.plan_t), max(float(ego.plan_T), float(ego.plan_t) + 1e-3)
    t = np.linspace(t_now, t_end, steps, dtype=np.float32)
    s = np.asarray(polyval(ego.lon_coeffs[:, None], t, 0, axis=0))
    d = np.asarray(polyval(ego.lat_coeffs[:, None], np.minimum(t, float(ego.plan_T)), 0, axis=0))
    return s - s[0], d


def draw_scene(env, state, index: int = 0, *, ax=None, window=(-30.0, 110.0), show_plan: bool = True,
               candidates=None, title: str | None = None, path=None, ghost=None):
    """Draws one environment of a state.

    Args:
      env: the :class:`~jaxfrenet.env.highway.HighwayEnv`.
      state: a batched ``EnvState`` (``index`` picks the environment) or one
        environment's (from ``env.reset`` / ``env.step``).
      window: (behind, ahead) metres of road around the ego.
      show_plan: draw the ego's current trajectory plan.
      candidates: a :class:`~jaxfrenet.agents.baselines.BaselineParams` to draw
        that baseline's lattice candidates for this state.
      path: optional ``(s, d)`` arrays of a driven ego path to overlay.
      ghost: optional ``(s, d)`` of a later ego position, drawn transparent.
    Returns:
      The matplotlib axes.
    """
    plt = _plt()
    if np.ndim(state.step) == 0:                  # one environment: make it a batch of one
        state, index = as_batch_of_one(state), 0
    one = env_slice(state, index)
    ego, tr = one.ego, one.traffic
    s_e, d_e = float(ego.s), float(ego.d)
    view = _View(env.road, s_e, d_e)
    if ax is None:
        _, ax = plt.subplots(figsize=(12, 3.2))
    lanes = env.lanes
    s_line = s_e + np.linspace(window[0], window[1], 200)
    right, left = lanes.edges
    for d, style in [(right, "-"), (left, "-")] + [(c + 0.5 * lanes.width, "--") for c in lanes.centres[:-1]]:
        x, y = view.xy(s_line, np.full_like(s_line, d))
        ax.plot(x, y, style, color="0.35" if style == "-" else "0.7", lw=1.2 if style == "-" else 0.8)
    xr, yr = view.xy(s_line, np.full_like(s_line, right))
    xl, yl = view.xy(s_line[::-1], np.full_like(s_line, left))
    ax.fill(np.concatenate([xr, xl]), np.concatenate([yr, yl]), color="0.93", zorder=0)

    if candidates is not None:
        _draw_candidates(ax, view, env, state, index, candidates)
    if show_plan:
        ds_p, d_p = _plan_path(ego)
        x, y = view.xy(s_e + ds_p, d_p)
        ax.plot(x, y, color=EGO_COLOUR, lw=2.0, alpha=0.8, zorder=4)
        ax.annotate("", xy=(x[-1], y[-1]), xytext=(x[-2], y[-2]),
                    arrowprops=dict(arrowstyle="->", color=EGO_COLOUR, lw=2.0), zorder=4)
    if path is not None:
        x, y = view.xy(np.asarray(path[0]), np.asarray(path[1]))
        ax.plot(x, y, color=EGO_COLOUR, lw=1.5, ls=":", zorder=4)

    ds_all = np.asarray(road_lib.delta_s(env.road, ego.s, tr.s))
    for j in range(ds_all.shape[0]):
        if not bool(tr.active[j]) or not (window[0] - 10 < ds_all[j] < window[1] + 10):
            continue
        poly = _box(view, s_e + ds_all[j], float(tr.d[j]), float(tr.length[j]), float(tr.width[j]))
        ax.add_patch(plt.Polygon(poly, closed=True, color=CAR_COLOURS[int(tr.kind[j]) % 3], alpha=0.85, zorder=5))
        cx, cy = poly.mean(axis=0)
        ax.text(cx, cy, f"{float(tr.v[j]):.1f}", ha="center", va="center", fontsize=7, color="white", zorder=6)
    poly = _box(view, s_e, d_e, env.ego_length, env.ego_width)
    ax.add_patch(plt.Polygon(poly, closed=True, color=EGO_COLOUR, zorder=7))
    ax.text(*poly.mean(axis=0), f"{float(ego.v):.1f}", ha="center", va="center", fontsize=7, color="white",
            zorder=8, weight="bold")
    if ghost is not None:
        poly = _box(view, float(ghost[0]), float(ghost[1]), env.ego_length, env.ego_width)
        ax.add_patch(plt.Polygon(poly, closed=True, color=EGO_COLOUR, alpha=0.3, zorder=7))
    ax.set_aspect("equal")
    ax.set_xlim(window[0], window[1])
    ax.set_ylim(right - d_e - 6, left - d_e + 6)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=9)
    return ax


@functools.cache
def planning_step(env):
    """``step(state, baseline)``: a baseline's plan and every lattice candidate's cost and feasibility.

    Returns ``(chosen, others, (v_f, d_f, t_f, on_road), (cost, feasible, lon, lat), (v_target, lane))``
    for a batched state; compiled once per env (the figures call it for one state at a time).
    """
    def step(state, baseline):
        ego, tr = state.ego, state.traffic
        v_target, lane = BL.behaviour(env, state, baseline)
        chosen = BL.plan_for(env, state, baseline, v_target, lane)
        lat_p, grid = baseline.lattice, baseline.grid
        candidates = candidate_grid(v_target, lane, env.lanes, lat_p, grid)
        v_f, d_f, t_f, _ = candidates
        ds = road_lib.delta_s(env.road, ego.s, tr.s)
        others = (ds, tr.d, tr.v, tr.length, tr.width, tr.active)
        scored = evaluate_candidates(ego.v, ego.a, ego.d, ego.d_dot, ego.d_ddot, v_f, d_f, t_f, v_target,
                                     lane.astype(jnp.float32) * env.lanes.width, others, env.ego_length,
                                     env.ego_width, lat_p, grid)
        return chosen, others, candidates, scored, (v_target, lane)
    return jax.jit(step)


def _draw_candidates(ax, view, env, state, index, baseline):
    state = as_batch_of_one(env_slice(state, index))
    chosen, _, (v_f, d_f, t_f, on_road), (_, ok, lon, lat), _ = planning_step(env)(state, baseline)
    ego = state.ego
    index = 0
    ok = np.asarray(ok & on_road)[:, 0]
    t = np.linspace(0.0, float(baseline.lattice.horizon), 30, dtype=np.float32)
    s_e = float(ego.s[0])
    best = int(chosen.index[index])
    for c in range(v_f.shape[0]):
        if not bool(on_road[c, 0]):
            continue
        T = float(t_f[c, 0])
        tau = np.minimum(t, T)
        s = np.asarray(polyval(lon[:, c, 0][:, None], tau, 0, axis=0))
        s = s + np.where(t > T, float(v_f[c, 0]) * (t - T), 0.0)
        d = np.asarray(polyval(lat[:, c, 0][:, None], tau, 0, axis=0))
        x, y = view.xy(s_e + s, d)
        colour, lw, z = ("#2ca02c", 2.2, 3) if c == best else (("0.55", 0.6, 2) if ok[c] else ("#ff9896", 0.6, 1))
        ax.plot(x, y, color=colour, lw=lw, zorder=z, alpha=0.9)


@functools.partial(jax.jit, static_argnames=("env", "policy"))
def _advance(key, state, obs, params, *, env, policy):
    """One policy decision and environment step (compiled once per env and policy)."""
    k_act, k_step = jax.random.split(key)
    return env.step_batch(k_step, state, policy(state, obs, k_act), params)


def rollout_frames(env, params, state, policy: Callable, steps: int, key=None, index: int = 0,
                   stop_at_end: bool = True):
    """Runs ``policy(state, obs, key) -> action [B, ...]`` and keeps every step's state.

    Returns ``(states, infos)``: lists of the batched states (the first is the
    initial one) and of the steps' ``info`` dicts.  Stops after environment
    ``index``'s first episode ends, unless ``stop_at_end=False``.
    """
    key = jax.random.key(0) if key is None else key
    obs = env.observe(state)
    states, infos = [state], []
    for _ in range(steps):
        key, k = jax.random.split(key)
        obs, nxt, r, te, tr, info = _advance(k, state, obs, params, env=env, policy=policy)
        infos.append(info)
        done = bool((te | tr)[index])
        states.append(state if done else nxt)      # keep the final pre-reset state on screen
        state = nxt
        if done and stop_at_end:
            break
    return states, infos


def animate(env, states: Sequence, path, index: int = 0, fps: int = 4, window=(-30.0, 110.0),
            candidates=None, title: str | None = None) -> Path:
    """Writes an animation of ``states`` (from :func:`rollout_frames`): GIF, or MP4 if ffmpeg exists.

    Returns the path written (its suffix says which format).
    """
    plt = _plt()
    from matplotlib import animation
    path = Path(path)
    fig, ax = plt.subplots(figsize=(10, 3.0))

    def frame(i):
        ax.clear()
        draw_scene(env, states[i], index, ax=ax, window=window, candidates=candidates,
                   title=f"{title + ' - ' if title else ''}t = {i * env.ticks_per_step * 0.1:.1f} s")

    anim = animation.FuncAnimation(fig, frame, frames=len(states), interval=1000 / fps)
    if path.suffix.lower() == ".mp4" and shutil.which("ffmpeg"):
        anim.save(path, writer=animation.FFMpegWriter(fps=fps))
    else:
        path = path.with_suffix(".gif")
        anim.save(path, writer=animation.PillowWriter(fps=fps))
    plt.close(fig)
    return path


def draw_rollout(env, params, state, policy: Callable, steps: int, ax, title: str | None = None,
                 key=None, window=(-30.0, 140.0)):
    """Drives ``policy`` for ``steps`` RL steps from ``state`` (environment 0) and draws the
    starting scene with the driven path and the final ego position (transparent)."""
    states, infos = rollout_frames(env, params, state, policy, steps, key)
    s_path = np.concatenate([np.asarray(i["ticks"]["s"][0]) for i in infos])
    d_path = np.concatenate([np.asarray(i["ticks"]["d"][0]) for i in infos])
    s0 = float(state.ego.s[0])
    s_path = s0 + np.asarray(road_lib.delta_s(env.road, s0, s_path))    # unwrap against the start
    return draw_scene(env, state, 0, ax=ax, window=window, show_plan=False, path=(s_path, d_path),
                      ghost=(s_path[-1], d_path[-1]), title=title)
