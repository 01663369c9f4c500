"""The Frenet frame as a picture: the road straightened, ``s`` along it and ``d`` across it.

The planning figures (the paper's Figs. 2, 3 and 6) are drawn in the frame the
planner works in: a vehicle is the box ``[s - l/2, s + l/2] x [d - w/2, d + w/2]``
of its Frenet position, a lane is a straight line of constant ``d`` and a bend
of the track does not show.  ``s`` is measured from a reference arc length (the
ego's start), unwrapped around the closed track.  The two axes may have
different scales -- the figures label both in metres -- so that four lanes and
120 m of road fit a narrow panel.

``vertical=True`` draws the road upward (``s`` on the y axis, ``+d``, the left
side, to the left); otherwise it runs to the right (``s`` on x, ``+d`` up).

:func:`episode` drives one environment like :func:`jaxfrenet.evaluate.evaluate_policy`
does -- the same keys for the same steps -- and keeps every decision's state,
the ego's 0.1 s trace and the episode's scores; :func:`lattice_step` lays out a
baseline's lattice of candidates for one planning step.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from matplotlib import patheffects
from matplotlib.patches import Rectangle

from jaxfrenet import metrics as M
from jaxfrenet.evaluation import EVAL_SEED  # the episodes' key: the figures show the episodes it scores
from jaxfrenet.render.scene import planning_step
from jaxfrenet.sim import road as road_lib
from jaxfrenet.sim.polynomials import polyval

__all__ = ["Episode", "episode", "draw_road", "draw_vehicle", "draw_traffic", "LatticeStep", "lattice_step",
           "EGO_COLOUR", "KIND_COLOURS", "FONT"]

EGO_COLOUR = "#d62728"
KIND_COLOURS = ("#1f77b4", "#2ca02c", "#9467bd")     # car, van, truck
FONT = 8.0            # pt: the smallest text of every figure, read at the figure's own width


@dataclasses.dataclass
class Episode:
    """One environment's first episode, decision by decision.

    ``states[i]`` is the batched state (one environment) after ``i`` decisions;
    the last one is where the episode ended (before any reset).  The ego trace
    ``t, s, d, v`` has the start and then every simulator tick that ran.
    """

    states: list
    infos: list
    s0: float             # m, the ego's start arc length on the track
    t: np.ndarray         # [K] s since the start
    s: np.ndarray         # [K] m, the ego's arc length since the start (unwrapped)
    d: np.ndarray         # [K] m
    v: np.ndarray         # [K] m/s
    scores: dict          # the episode's metrics as floats (:func:`jaxfrenet.metrics.scores`)
    outcome: str          # "success", "collision", "offroad", "truncated" or "running" (not ended)
    step_s: float         # s of simulated time per decision

    def ticks_until(self, decisions: int) -> int:
        """How many entries of the trace lie within the first ``decisions`` decisions."""
        return int(np.searchsorted(self.t, decisions * self.step_s + 1e-6, side="right"))


@functools.partial(jax.jit, static_argnames=("env", "policy"))
def _decide_and_step(key, state, obs, params, *, env, policy):
    """One decision and simulator step, keyed like ``evaluate_policy``'s scan, without the auto-reset.

    ``step_batch`` splits its key into the step's and the reset's; the step
    proper (``step_env_batch``) with the first half is the same step, and its state is
    the one the episode ended in rather than a fresh one.
    """
    k_act, k_env = jax.random.split(key)
    action = policy(state, obs, k_act)
    k_step, _ = jax.random.split(k_env)
    obs, nxt, _, terminated, truncated, info = env.step_env_batch(k_step, state, action, params)
    return obs, nxt, terminated | truncated, info


def episode(env, params, policy, state, max_steps: int | None = None, key=None) -> Episode:
    """Drives ``policy(state, obs, key) -> action`` from ``state`` (a batch of one) until its episode ends.

    ``max_steps`` (default: the episode limit) bounds the decisions; ``key``
    (default ``jax.random.key(1)``, the evaluation's) keys them as
    :func:`jaxfrenet.evaluate.evaluate_policy` does, so the scores are that
    function's for this scenario.
    """
    steps = int(params.max_steps) if max_steps is None else int(max_steps)
    # as many keys as the evaluation splits, so that a shorter drive is that episode's beginning
    keys = jax.random.split(jax.random.key(EVAL_SEED) if key is None else key, max(steps, int(params.max_steps)))
    metric_params = M.MetricParams(target_speed=float(params.v_target))
    acc = M.init(1)
    obs = env.observe(state)
    s0 = float(state.ego.s[0])
    dt = float(params.dt)
    t, s, d, v = [0.0], [0.0], [float(state.ego.d[0])], [float(state.ego.v[0])]
    states, infos, outcome = [state], [], "running"
    for i in range(steps):
        obs, state, done, info = _decide_and_step(keys[i], state, obs, params, env=env, policy=policy)
        acc = M.update(acc, info, metric_params)
        states.append(state)
        infos.append(info)
        ticks = info["ticks"]
        alive = np.asarray(ticks["alive"][0])
        n = int(alive.sum())
        t += list((i * env.ticks_per_step + np.arange(1, n + 1)) * dt)
        s += list(np.asarray(road_lib.delta_s(env.road, s0, ticks["s"][0][:n])))
        d += list(np.asarray(ticks["d"][0][:n]))
        v += list(np.asarray(ticks["speed"][0][:n]))
        if bool(done[0]):
            outcome = next((k for k in ("collision", "offroad", "success") if bool(info[k][0])), "truncated")
            break
    scores = {k: float(np.asarray(x)[0]) for k, x in M.scores(acc, metric_params).items()}
    return Episode(states, infos, s0, np.asarray(t), np.asarray(s, np.float64), np.asarray(d), np.asarray(v),
                   scores, outcome, env.ticks_per_step * dt)


def _xy(s, d, vertical: bool):
    return (d, s) if vertical else (s, d)


def draw_road(ax, lanes, s_range, vertical: bool = True, margin: float = 0.6):
    """The road between ``s_range`` (m): its surface, edges and dashed lane lines; sets the axis limits."""
    right, left = lanes.edges
    lo, hi = s_range
    if vertical:
        surface = Rectangle((right, lo), left - right, hi - lo, color="0.92", lw=0, zorder=0)
    else:
        surface = Rectangle((lo, right), hi - lo, left - right, color="0.92", lw=0, zorder=0)
    surface.set_gid("road")
    ax.add_patch(surface)
    for d in (right, left):
        ax.plot(*_xy(np.array([lo, hi]), np.array([d, d]), vertical), color="0.3", lw=1.0, zorder=1)
    for c in lanes.centres[:-1]:
        b = c + 0.5 * lanes.width
        ax.plot(*_xy(np.array([lo, hi]), np.array([b, b]), vertical), color="0.6", lw=0.7, ls=(0, (6, 6)), zorder=1)
    if vertical:
        ax.set_xlim(left + margin, right - margin)        # +d (the left lanes) on the left
        ax.set_ylim(lo, hi)
    else:
        ax.set_xlim(lo, hi)
        ax.set_ylim(right - margin, left + margin)


def draw_vehicle(ax, s, d, length, width, colour, *, vertical: bool = True, label: str | None = None,
                 alpha: float = 1.0, outline: bool = False, gid: str | None = None, zorder: float = 5,
                 fontsize: float = FONT):
    """A vehicle's box at Frenet ``(s, d)``; ``label`` (its speed) in white with an outline of its colour,
    so that a label wider than the box stays legible on the road."""
    x, y = _xy(s - 0.5 * length, d - 0.5 * width, vertical)
    w, h = _xy(length, width, vertical)
    if outline:
        box = Rectangle((x, y), w, h, fill=False, edgecolor=colour, lw=1.0, ls=(0, (2, 1.5)), alpha=alpha,
                        zorder=zorder)
    else:
        box = Rectangle((x, y), w, h, facecolor=colour, edgecolor="white", lw=0.4, alpha=alpha, zorder=zorder)
    box.set_gid(gid)
    ax.add_patch(box)
    if label is not None:
        ax.text(*_xy(s, d, vertical), label, ha="center", va="center", fontsize=fontsize, color="white",
                weight="bold", zorder=zorder + 0.5, alpha=max(alpha, 0.8),
                path_effects=[patheffects.withStroke(linewidth=2.2, foreground=colour)])
    return box


def traffic_positions(env, state, s_ref: float) -> dict:
    """Environment 0's active vehicles as numpy arrays: ``slot, s`` (m from ``s_ref``), ``d, v, length,
    width, kind``."""
    tr = state.traffic
    active = np.asarray(tr.active[:, 0])
    slot = np.flatnonzero(active)
    rel = np.asarray(road_lib.delta_s(env.road, jnp.float32(s_ref), tr.s[:, 0]), np.float64)
    pick = lambda x: np.asarray(x[:, 0])[slot]
    return {"slot": slot, "s": rel[slot], "d": pick(tr.d), "v": pick(tr.v), "length": pick(tr.length),
            "width": pick(tr.width), "kind": pick(tr.kind)}


def draw_traffic(ax, env, state, s_ref: float, s_range, *, vertical: bool = True, labels: bool = True,
                 outline: bool = False, alpha: float = 1.0, gid: str = "vehicle"):
    """Every active vehicle of environment 0 whose box reaches into ``s_range``; ``labels``: its speed."""
    cars = traffic_positions(env, state, s_ref)
    drawn = []
    for i, j in enumerate(cars["slot"]):
        s, length = cars["s"][i], cars["length"][i]
        if s + 0.5 * length < s_range[0] or s - 0.5 * length > s_range[1]:
            continue
        draw_vehicle(ax, s, cars["d"][i], length, cars["width"][i], KIND_COLOURS[int(cars["kind"][i]) % 3],
                     vertical=vertical, label=f"{cars['v'][i]:.1f}" if labels else None, outline=outline,
                     alpha=alpha, gid=f"{gid}-{j}")
        drawn.append(int(j))
    return drawn


@dataclasses.dataclass
class LatticeStep:
    """A baseline's lattice for one planning step of environment 0 (``C`` candidates).

    Positions are relative to the ego (``s = 0`` is the ego's arc length).
    ``t, s, d`` sample every candidate densely for drawing; ``t_check``
    are the planner's own sample times, at which ``hit`` is the first sample
    where the candidate's box meets a vehicle's (-1: none) and ``hit_vehicle``
    that vehicle's slot.
    """

    t: np.ndarray            # [K] s, 0 .. horizon
    s: np.ndarray            # [C, K] m
    d: np.ndarray            # [C, K] m
    cost: np.ndarray         # [C] the planner's cost J
    feasible: np.ndarray     # [C] bool: on the road and within every constraint
    on_road: np.ndarray      # [C] bool: aimed at a lane of the road
    chosen: int              # the plan's candidate, -1 where none is feasible (the fallback brakes)
    v_f: np.ndarray          # [C] m/s
    d_f: np.ndarray          # [C] m
    t_f: np.ndarray          # [C] s
    t_check: np.ndarray      # [P] s
    s_check: np.ndarray      # [C, P] m
    d_check: np.ndarray      # [C, P] m
    hit: np.ndarray          # [C] int
    hit_vehicle: np.ndarray  # [C] int
    v_target: float          # m/s, the behaviour planner's speed
    target_lane: int
    ego_lane: int            # the lane the ego is in
    margin: float            # m, the baseline's safety margin
    ego_length: float
    ego_width: float


def _held(coeffs, t, t_f, v_f=None):
    """Position and rate of polynomials ``coeffs [n, C]`` at times ``t [K]``, held at their end after
    ``t_f [C]``: going on at ``v_f`` (``s(t)``) or standing (``d(t)``, ``v_f=None``).  [C, K] each."""
    tau = np.minimum(t[None], t_f[:, None])
    x = np.asarray(polyval(coeffs[:, :, None], tau, 0, axis=0), np.float64)
    x_d = np.asarray(polyval(coeffs[:, :, None], tau, 1, axis=0), np.float64)
    after = t[None] > t_f[:, None]
    if v_f is None:
        return x, np.where(after, 0.0, x_d)
    return x + np.where(after, v_f[:, None] * (t[None] - t_f[:, None]), 0.0), x_d


def lattice_step(env, state, baseline, env_params=None, samples: int = 61) -> LatticeStep:
    """The lattice ``baseline`` (a :class:`~jaxfrenet.agents.baselines.BaselineParams`) plans over in
    ``state`` (environment 0), with every candidate's cost and feasibility as the planner finds them."""
    if env_params is not None and baseline.v0 != float(env_params.v_target):
        baseline = baseline.replace(v0=float(env_params.v_target))          # as make_policy drives it
    one = lambda x: x[..., :1]
    state = jax.tree.map(one, state).replace(history=state.history[:1])
    ego, tr = state.ego, state.traffic
    lat_p, grid = baseline.lattice, baseline.grid
    chosen, others, (v_f, d_f, t_f, on_road), (cost, ok, lon, lat), (v_target, lane) = planning_step(env)(
        state, baseline)
    col = lambda x: np.asarray(x)[..., 0]
    v_f, d_f, t_f, on_road = col(v_f), col(d_f), col(t_f), col(on_road)
    lon, lat = col(lon), col(lat)                                           # [5, C], [6, C]
    horizon = float(lat_p.horizon)
    t = np.linspace(0.0, horizon, samples)
    s_draw, _ = _held(lon, t, t_f, v_f)
    d_draw, _ = _held(lat, t, t_f)
    # The planner's collision test, at its own samples: along each axis the
    # boxes (grown by the margin on every side) overlap, the gap widened by the
    # relative motion over half a sample interval.
    t_check = horizon * np.arange(grid.horizon_points) / (grid.horizon_points - 1)
    s_c, s_rate = _held(lon, t_check, t_f, v_f)
    d_c, d_rate = _held(lat, t_check, t_f)
    margin = float(lat_p.safety_margin)
    half_step = 0.5 * t_check[1]
    o = {k: col(x).astype(np.float64) for k, x in zip(("ds", "d", "v", "length", "width"), others[:5])}
    active = col(tr.active)
    s_o = o["ds"][:, None] + o["v"][:, None] * t_check[None]                                     # [N, P]
    lon_hit = (np.abs(s_c[:, None] - s_o[None]) < 0.5 * (env.ego_length + o["length"])[None, :, None] + margin
               + np.abs(s_rate[:, None] - o["v"][None, :, None]) * half_step)
    lat_hit = (np.abs(d_c[:, None] - o["d"][None, :, None]) < 0.5 * (env.ego_width + o["width"])[None, :, None]
               + margin + np.abs(d_rate[:, None]) * half_step)
    both = lon_hit & lat_hit & active[None, :, None]                                             # [C, N, P]
    any_t = both.any(axis=1)
    hit = np.where(any_t.any(axis=1), any_t.argmax(axis=1), -1)
    hit_vehicle = np.array([int(both[c, :, h].argmax()) if h >= 0 else -1 for c, h in enumerate(hit)])
    return LatticeStep(t=t, s=s_draw, d=d_draw, cost=col(cost).astype(np.float64),
                       feasible=col(ok) & on_road, on_road=on_road, chosen=int(np.asarray(chosen.index)[0]),
                       v_f=v_f, d_f=d_f, t_f=t_f, t_check=t_check, s_check=s_c, d_check=d_c, hit=hit,
                       hit_vehicle=hit_vehicle, v_target=float(np.asarray(v_target)[0]),
                       target_lane=int(np.asarray(lane)[0]), ego_lane=int(np.asarray(env.lanes.index(ego.d))[0]),
                       margin=margin, ego_length=env.ego_length,
                       ego_width=env.ego_width)
