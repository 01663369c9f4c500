"""Observation rows: regions around the ego, one feature row per simulator tick.

The environment keeps the rows its observation needs (the last ``HISTORY`` =
30 ticks) and assembles the observation once per RL step.  All functions here
take the environment axis **last** and the vehicle axis second to last:
``ds: [..., N, B]``, ``ego_d: [..., B]``; rows come out as ``[..., F, B]``.

``paper`` layout (30 features per row, the paper's eq. 7):
  * ``xi_1 = distance travelled / episode distance``;
  * ``xi_2 = (d - d_road_centre) / (2 LW)``: the paper measures ``d`` from the
    shoulder, ours from the reference line, so we centre it on the road and the
    two road edges map to exactly -1 and +1;
  * then for each of 14 regions the nearest vehicle's
    ``(Δs / sensing_range, Δd / (2 LW))``, clipped to [-1, 1], or ``(-1, -1)``
    when the region is empty or its lane does not exist.

  Regions, in order: ego lane front, back; then for the left, left-left,
  right and right-right lanes: alongside, up (ahead), down (behind).  A
  vehicle's lane is its nearest lane centre (so vehicles between lanes are
  never invisible, unlike the code's Δd windows); *alongside* means the two
  boxes overlap longitudinally, ``|Δs| < (L_ego + L_other) / 2`` (a vehicle that
  blocks a lane change right now), which adapts to trucks where the code's
  fixed 5 m does not.

``reference`` layout (9 features per row, the released code's v1 env):
  ego speed / 25, then ``Δs / 3000`` for LEADING, FOLLOWING, LEFT, LEFT_UP,
  LEFT_DOWN, RIGHT, RIGHT_UP, RIGHT_DOWN with the code's Δd windows, 5 m
  alongside window and fill constants (PAPER_CODE.md §2.2-2.3), mirrored to
  our d-positive-left convention.  The observation samples rows at ticks
  -30, -22, -14, -6, -1.

:func:`state_features` is not an observation: the exact state of one moment
(the paper regions' nearest vehicles without noise, with relative speeds),
which DDPG's asymmetric critic learns from while its actor sees the rows above.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["HISTORY", "PAPER_FEATURES", "REFERENCE_FEATURES", "PAPER_ROWS", "REFERENCE_ROWS",
           "PAPER_REGIONS", "REFERENCE_REGIONS", "STATE_FEATURES", "nearest_in_regions", "paper_rows",
           "reference_rows", "state_features"]

HISTORY = 30
PAPER_REGIONS = ("front", "back",
                 "left_alongside", "left_up", "left_down",
                 "leftleft_alongside", "leftleft_up", "leftleft_down",
                 "right_alongside", "right_up", "right_down",
                 "rightright_alongside", "rightright_up", "rightright_down")
REFERENCE_REGIONS = ("leading", "following", "left", "left_up", "left_down",
                     "right", "right_up", "right_down")
PAPER_FEATURES = 2 + 2 * len(PAPER_REGIONS)
REFERENCE_FEATURES = 1 + len(REFERENCE_REGIONS)
PAPER_ROWS = tuple(range(HISTORY))
REFERENCE_ROWS = (0, 8, 16, 24, 29)   # ticks -30, -22, -14, -6, -1 of the 30-tick window
# Lane of each paper region relative to the ego's (+ = left).
_PAPER_REGION_LANE = np.asarray([0, 0, 1, 1, 1, 2, 2, 2, -1, -1, -1, -2, -2, -2], np.float32)


def nearest_in_regions(region, ds, dd, num_regions: int):
    """Nearest vehicle (by ``|Δs|``) of each region.

    Args:
      region: [..., N, B] int region id per vehicle, ``-1`` for none.
      ds, dd: [..., N, B] offsets of the vehicles from the ego, m.
      num_regions: static count R.
    Returns:
      ``(occupied, ds_sel, dd_sel)``, each [R, ..., B]; zeros where unoccupied.

    The minimum over vehicles is a running update unrolled over the N
    vehicles: XLA fuses it into one pass over ``[R, ..., B]`` vectorised across
    environments, ~3.5x faster on CPU than a dense ``[R, N, B]`` reduction and
    ~6x faster than the batch-first layout ``vmap`` gives.
    """
    n = ds.shape[-2]
    r = jnp.arange(num_regions, dtype=jnp.int32).reshape((num_regions,) + (1,) * (ds.ndim - 1))
    best = jnp.full((num_regions,) + ds.shape[:-2] + ds.shape[-1:], jnp.inf, jnp.float32)
    best_s = jnp.zeros_like(best)
    best_d = jnp.zeros_like(best)
    for j in range(n):
        a = jnp.abs(ds[..., j, :])
        better = (region[..., j, :] == r) & (a < best)
        best = jnp.where(better, a, best)
        best_s = jnp.where(better, ds[..., j, :], best_s)
        best_d = jnp.where(better, dd[..., j, :], best_d)
    return jnp.isfinite(best), best_s, best_d


def _nearest_by_lane_block(ds, dd, half_length_sum, active, ego_lane, lanes, per_lane: int,
                           materialise=None):
    """The 14 paper regions when slot ``j`` always holds a vehicle of lane ``j // per_lane``.

    Searches each lane's ``per_lane`` slots for its nearest vehicle in five
    categories (ahead, behind, alongside, up, down), then maps lanes to the
    ego-relative regions: ~2.3x fewer operations than searching all vehicles
    for every region.  Same result as the general search for traffic at its
    lanes' centres.  ``materialise(fn)`` (optional) computes the per-lane
    search into a buffer of its own; without it XLA-CPU fuses the whole search
    into each of the 28 feature outputs (measured: ~20 % of an RL step).
    """
    search = lambda: _search_lane_blocks(ds, dd, half_length_sum, active, lanes, per_lane)
    per_block = search() if materialise is None else materialise(search)
    region_cat = [0, 1] + [2, 3, 4] * 4
    e = ego_lane - lanes.min_index
    out = [jnp.full(ego_lane.shape, jnp.inf, jnp.float32), jnp.zeros(ego_lane.shape, jnp.float32),
           jnp.zeros(ego_lane.shape, jnp.float32)]
    results = [[], [], []]
    for r, rel in enumerate(_PAPER_REGION_LANE.astype(int)):
        vals = list(out)
        for a in range(lanes.num):
            here = (e + rel) == a
            vals = [jnp.where(here, per_block[a][q][region_cat[r]], vals[q]) for q in range(3)]
        for q in range(3):
            results[q].append(vals[q])
    best, s_sel, d_sel = (jnp.stack(x) for x in results)
    return jnp.isfinite(best), s_sel, d_sel


def _search_lane_blocks(ds, dd, half_length_sum, active, lanes, per_lane: int):
    """Per lane: ``(|Δs|, Δs, Δd)`` of its nearest vehicle per category, each [5, ..., B]."""
    per_block = []
    for a in range(lanes.num):
        lo = a * per_lane
        sl = lambda x: x[..., lo:lo + per_lane, :]
        bds, bdd, bhl, bact = sl(ds), sl(dd), sl(half_length_sum), sl(active)
        ahead = bds > 0.0
        along = jnp.abs(bds) < bhl
        member = jnp.stack([ahead, ~ahead, along, ahead & ~along, ~ahead & ~along]) & bact   # [5, ..., k, B]
        best = jnp.full(member.shape[:-2] + member.shape[-1:], jnp.inf, jnp.float32)
        best_s, best_d = jnp.zeros_like(best), jnp.zeros_like(best)
        for j in range(per_lane):
            dist = jnp.abs(bds[..., j, :])
            better = member[..., j, :] & (dist < best)
            best = jnp.where(better, dist, best)
            best_s = jnp.where(better, bds[..., j, :], best_s)
            best_d = jnp.where(better, bdd[..., j, :], best_d)
        per_block.append((best, best_s, best_d))
    return per_block


def _ego_lane(ego_d, lanes):
    return jnp.clip(jnp.round(ego_d / lanes.width), lanes.min_index, lanes.max_index)


def _paper_region(ego_d, ego_lane, ds, dd, half_length_sum, active, lanes):
    """[..., N, B] paper region id of every vehicle (index into PAPER_REGIONS), ``-1`` for none."""
    rel = jnp.round((ego_d[..., None, :] + dd) / lanes.width) - ego_lane[..., None, :]
    ahead = ds > 0.0
    side = jnp.where(jnp.abs(ds) < half_length_sum, 0, jnp.where(ahead, 1, 2))
    base = jnp.select([rel == 1, rel == 2, rel == -1, rel == -2], [2, 5, 8, 11], -1)
    region = jnp.where(rel == 0, jnp.where(ahead, 0, 1), jnp.where(base >= 0, base + side, -1))
    return jnp.where(active, region, -1).astype(jnp.int32)


def _region_lane_exists(ego_lane, lanes):
    """[R, ..., B] whether each paper region's lane is on the road."""
    region_lane = ego_lane + _PAPER_REGION_LANE.reshape((-1,) + (1,) * ego_lane.ndim)
    return (region_lane >= lanes.min_index) & (region_lane <= lanes.max_index)


def paper_rows(distance, ego_d, ds, dd, half_length_sum, active, params, lanes, noise=None,
               lane_blocks: int | None = None, materialise=None):
    """``paper``-layout rows.

    Args:
      distance: [..., B] m travelled this episode.  ego_d: [..., B] m.
      ds, dd: [..., N, B] offsets other - ego (wrapped), m.
      half_length_sum: [N, B] (L_ego + L_other) / 2, m.  active: [N, B] bool.
      params: EnvParams.  lanes: the env's static ``Lanes``.
      noise: optional [2, R, ..., B] standard normals; ``params.obs_noise``
        times them is added to the (Δs, Δd) features of occupied regions
        (perception error), before clipping.
      lane_blocks: static; if set, slot ``j`` holds a vehicle of lane
        ``min_index + j // lane_blocks`` (the paper scenario layout), which
        allows a cheaper search.
      materialise: optional ``fn -> fn()`` that computes ``fn`` into buffers
        of its own (the env's fusion barrier), applied to the lane-block search.
    Returns:
      rows [..., 30, B].
    """
    lw = lanes.width
    ego_lane = _ego_lane(ego_d, lanes)
    if lane_blocks:
        occ, s_sel, d_sel = _nearest_by_lane_block(ds, dd, half_length_sum, active, ego_lane, lanes,
                                                   lane_blocks, materialise)
    else:
        region = _paper_region(ego_d, ego_lane, ds, dd, half_length_sum, active, lanes)
        occ, s_sel, d_sel = nearest_in_regions(region, ds, dd, len(PAPER_REGIONS))
    occ = occ & _region_lane_exists(ego_lane, lanes)
    s_feat = s_sel / params.sensing_range
    d_feat = d_sel / (2.0 * lw)
    if noise is not None:
        s_feat = s_feat + params.obs_noise * noise[0]
        d_feat = d_feat + params.obs_noise * noise[1]
    s_feat = jnp.where(occ, jnp.clip(s_feat, -1.0, 1.0), -1.0)
    d_feat = jnp.where(occ, jnp.clip(d_feat, -1.0, 1.0), -1.0)
    xi1 = jnp.clip(distance / params.episode_distance, -1.0, 1.0)
    xi2 = jnp.clip((ego_d - lanes.road_centre) / (2.0 * lw), -1.0, 1.0)
    # [R, ..., B] x 2 -> [..., 2R, B], interleaved (s, d) per region.
    vehicles = jnp.stack([s_feat, d_feat], axis=1)
    vehicles = jnp.moveaxis(vehicles.reshape((-1,) + vehicles.shape[2:]), 0, -2)
    return jnp.concatenate([xi1[..., None, :], xi2[..., None, :], vehicles], axis=-2)


def reference_rows(ego_v, ego_d, ds, dd, active, params, lanes, noise=None):
    """``reference``-layout rows (the released code's v1 observation), [..., 9, B].

    ``noise``: optional [R, ..., B] standard normals, scaled by
    ``params.obs_noise`` and added to the offsets of occupied regions (the code
    had none; off by default).
    """
    same = jnp.abs(dd) < 1.0
    left = (dd > 3.0) & (dd < 4.0)
    right = (dd < -3.0) & (dd > -4.0)
    along = jnp.abs(ds) < 5.0
    up = ds > 5.0
    down = ds < -5.0
    region = jnp.select(
        [same & (ds > 0), same & (ds < 0),
         left & along, left & up, left & down,
         right & along, right & up, right & down],
        [0, 1, 2, 3, 4, 5, 6, 7], -1)
    region = jnp.where(active, region, -1).astype(jnp.int32)
    occ, s_sel, _ = nearest_in_regions(region, ds, dd, len(REFERENCE_REGIONS))
    # The code's fill constants: "lane exists but region empty" / "no such lane".
    half = 0.5 * lanes.width
    left_exists = ego_d <= lanes.max_centre - half
    right_exists = ego_d >= lanes.min_centre + half
    true = jnp.ones_like(left_exists)
    exists = jnp.stack([true, true, left_exists, left_exists, left_exists,
                        right_exists, right_exists, right_exists])
    shape = (-1,) + (1,) * ego_d.ndim
    empty = jnp.asarray([0.03, -0.03, -0.03, 0.03, -0.03, -0.03, 0.03, -0.03], jnp.float32).reshape(shape)
    missing = jnp.asarray([0.03, -0.03, 0.001, 0.004, -0.03, 0.001, 0.004, -0.03],
                          jnp.float32).reshape(shape)
    offset = s_sel / params.ref_s_scale
    if noise is not None:
        offset = offset + params.obs_noise * noise
    value = jnp.where(occ & exists, offset, jnp.where(exists, empty, missing))
    speed = (ego_v / params.ref_speed_scale)[None]
    return jnp.moveaxis(jnp.concatenate([speed, value], axis=0), 0, -2)


# Scales of the exact-state features (state_features); each feature is O(1).
STATE_ACCEL_SCALE = 3.0     # m/s^2
STATE_LATERAL_SCALE = 2.0   # m/s (d_dot) and m/s^2 (d_ddot)
STATE_SPEED_DIFF_SCALE = 10.0   # m/s, relative speeds, then clipped to [-2, 2]
STATE_EGO_FEATURES = 6
STATE_REGION_FEATURES = 5
STATE_FEATURES = STATE_EGO_FEATURES + STATE_REGION_FEATURES * len(PAPER_REGIONS)


def state_features(distance, ego_d, ego_v, ego_a, ego_d_dot, ego_d_ddot, ds, dd, dv, half_length_sum,
                   active, params, lanes):
    """The exact state an asymmetric critic learns from, [..., STATE_FEATURES, B].

    Not an observation: no perception noise, no history, and the relative speeds
    the paper observation leaves the agent to infer from its history.  Ego (6):
    ``xi_1``, ``xi_2`` (as :func:`paper_rows`), ``v / v_max``, ``a / 3``,
    ``d_dot / 2``, ``d_ddot / 2``.  Then for each of the 14 paper regions (5):
    whether its lane is on the road, whether it is occupied, and its nearest
    vehicle's ``Δs / sensing_range`` and ``Δd / (2 LW)`` (clipped to [-1, 1])
    and ``Δv / 10`` (``v_other - v_ego``, clipped to [-2, 2]); the last three
    are 0 for an empty region.

    Args: as :func:`paper_rows` (general region search), plus ``ego_v``,
    ``ego_a``, ``ego_d_dot``, ``ego_d_ddot`` [..., B] and ``dv`` [..., N, B].
    """
    lw = lanes.width
    ego_lane = _ego_lane(ego_d, lanes)
    region = _paper_region(ego_d, ego_lane, ds, dd, half_length_sum, active, lanes)
    occ, s_sel, d_sel = nearest_in_regions(region, ds, dd, len(PAPER_REGIONS))
    _, _, v_sel = nearest_in_regions(region, ds, dv, len(PAPER_REGIONS))
    exists = _region_lane_exists(ego_lane, lanes)
    occ = occ & exists
    on = occ.astype(jnp.float32)
    regions = jnp.stack([exists.astype(jnp.float32), on,
                         on * jnp.clip(s_sel / params.sensing_range, -1.0, 1.0),
                         on * jnp.clip(d_sel / (2.0 * lw), -1.0, 1.0),
                         on * jnp.clip(v_sel / STATE_SPEED_DIFF_SCALE, -2.0, 2.0)], axis=1)   # [R, 5, ..., B]
    regions = regions.reshape((-1,) + regions.shape[2:])
    ego = jnp.stack([jnp.clip(distance / params.episode_distance, -1.0, 1.0),
                     jnp.clip((ego_d - lanes.road_centre) / (2.0 * lw), -1.0, 1.0),
                     ego_v / params.v_max, ego_a / STATE_ACCEL_SCALE,
                     ego_d_dot / STATE_LATERAL_SCALE, ego_d_ddot / STATE_LATERAL_SCALE])
    return jnp.moveaxis(jnp.concatenate([ego, regions], axis=0), 0, -2)
