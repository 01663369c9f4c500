"""The paper's per-episode Speed, Comfort and Safety percentages (its §V-B).

    Speed   = 100 (1 - |mean speed - target speed| / max_error)
    Comfort = 100 (1 - w_c mean|jerk| / max_jerk - (1 - w_c) mean|yaw rate| / max_yaw_rate)
    Safety  = (100 / n) sum_i max(0, 1 - TTC_min / TTC_i)

over the ticks an episode ran; Safety sums over the ``n`` ticks where the ego
closes on a leader (``TTC_i = gap / (v_ego - v_lead)`` finite and positive),
is 100 when it never does, and 0 for an episode that ends in a collision.
Each score is clipped to [0, 100]; ``average`` is the mean of the three.

The paper gives no values for max_error, max_jerk, max_yaw_rate, w_c or
TTC_min.  Ours (:class:`MetricParams`), chosen once before any agent was
evaluated:

* ``target_speed`` 13.89 m/s and ``max_error`` 13.89 m/s: the environment's
  target speed, so standing still scores 0 and driving at the target 100;
* ``max_jerk`` 5 m/s^3: the magnitude of the (s, d) jerk vector; ~2 m/s^3 is
  the usual comfort bound for passengers and ~10 an emergency manoeuvre, so
  5 separates a smooth driver from a harsh one without saturating;
* ``max_yaw_rate`` 0.5 rad/s, the Cartesian yaw rate (road curvature
  included, as a passenger feels it; a 75 m bend at 13.89 m/s alone is
  0.19 rad/s);
* ``w_c`` 0.5: jerk and yaw rate weigh the same;
* ``ttc_min`` 1.0 s: a closing time below one second counts as fully unsafe.
  ``ttc_min_from_episode=True`` reads the formula's "min TTC" instead as the
  episode's own smallest TTC (so Safety measures how far the other closing
  ticks stay above the worst one); ``benchmarks.metric_sensitivity`` lays the
  readings side by side.

A :class:`MetricParams` whose fields carry a leading axis ``[K]``
(:func:`stack`) holds ``K`` readings of the metrics; the evaluation functions
of :mod:`jaxfrenet.evaluate` then score all ``K`` from one rollout (``jax.vmap``
of :func:`update` and :func:`scores` over the parameters).

The functions are pure and batched (``[B]`` episodes): :func:`init`, then
:func:`update` once per environment step with the step's ``info``, then
:func:`scores`.  Each environment's *first* episode is scored; later steps
(after the auto-reset) are ignored, so a batch of ``B`` scenarios gives ``B``
scores.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

__all__ = ["MetricParams", "EpisodeAccumulator", "init", "update", "scores", "stack", "num_readings", "METRICS"]

METRICS = ("speed", "safety", "comfort", "average")


@struct.dataclass
class MetricParams:
    target_speed: float = 13.89
    max_error: float = 13.89
    max_jerk: float = 5.0
    max_yaw_rate: float = 0.5
    w_comfort: float = 0.5
    ttc_min: float = 1.0
    ttc_min_from_episode: bool = False


def stack(readings) -> MetricParams:
    """One :class:`MetricParams` with a leading axis ``[K]`` from ``K`` of them."""
    readings = list(readings)
    return MetricParams(**{f: jnp.asarray([getattr(r, f) for r in readings])
                           for f in MetricParams.__dataclass_fields__})


def num_readings(params: MetricParams) -> int | None:
    """``K`` for stacked parameters (:func:`stack`), ``None`` for one reading."""
    return None if jnp.ndim(params.ttc_min) == 0 else int(jnp.shape(params.ttc_min)[0])


@struct.dataclass
class EpisodeAccumulator:
    """Running sums for each environment's first episode, arrays [B]."""

    ticks: jnp.ndarray
    sum_speed: jnp.ndarray
    sum_jerk: jnp.ndarray
    sum_yaw_rate: jnp.ndarray
    safety_sum: jnp.ndarray
    closing_ticks: jnp.ndarray
    inv_ttc_sum: jnp.ndarray     # sum of 1 / TTC over the closing ticks [1/s]
    min_ttc: jnp.ndarray         # smallest TTC of the closing ticks [s] (inf before the first)
    done: jnp.ndarray            # bool: the first episode has ended
    collision: jnp.ndarray
    offroad: jnp.ndarray
    success: jnp.ndarray
    episode_return: jnp.ndarray
    episode_length: jnp.ndarray
    distance: jnp.ndarray


def init(num_envs: int) -> EpisodeAccumulator:
    z = jnp.zeros((num_envs,), jnp.float32)
    f = jnp.zeros((num_envs,), bool)
    return EpisodeAccumulator(ticks=z, sum_speed=z, sum_jerk=z, sum_yaw_rate=z, safety_sum=z,
                              closing_ticks=z, inv_ttc_sum=z, min_ttc=jnp.full((num_envs,), jnp.inf),
                              done=f, collision=f, offroad=f, success=f,
                              episode_return=z, episode_length=z, distance=z)


def update(acc: EpisodeAccumulator, info, params: MetricParams = MetricParams()) -> EpisodeAccumulator:
    """Adds one environment step (``info`` of ``HighwayEnv.step_batch``) to the sums."""
    ticks = info["ticks"]
    running = ~acc.done
    w = (ticks["alive"] & running[:, None]).astype(jnp.float32)              # [B, T]
    ttc = ticks["ttc"]
    closing = jnp.isfinite(ttc) & (w > 0)
    safe_ttc = jnp.maximum(ttc, 1e-6)
    term = jnp.where(closing, jnp.maximum(0.0, 1.0 - params.ttc_min / safe_ttc), 0.0)
    ended = running & info["episode_done"]
    keep = lambda new, old: jnp.where(ended, new, old)
    return EpisodeAccumulator(
        ticks=acc.ticks + w.sum(-1),
        sum_speed=acc.sum_speed + (w * ticks["speed"]).sum(-1),
        sum_jerk=acc.sum_jerk + (w * ticks["jerk"]).sum(-1),
        sum_yaw_rate=acc.sum_yaw_rate + (w * jnp.abs(ticks["yaw_rate"])).sum(-1),
        safety_sum=acc.safety_sum + term.sum(-1),
        closing_ticks=acc.closing_ticks + closing.sum(-1),
        inv_ttc_sum=acc.inv_ttc_sum + jnp.where(closing, 1.0 / safe_ttc, 0.0).sum(-1),
        min_ttc=jnp.minimum(acc.min_ttc, jnp.where(closing, safe_ttc, jnp.inf).min(-1)),
        done=acc.done | ended,
        collision=keep(info["collision"], acc.collision),
        offroad=keep(info["offroad"], acc.offroad),
        success=keep(info["success"], acc.success),
        episode_return=keep(info["episode_return"].astype(jnp.float32), acc.episode_return),
        episode_length=keep(info["episode_length"].astype(jnp.float32), acc.episode_length),
        distance=keep(info["distance"].astype(jnp.float32), acc.distance))


def scores(acc: EpisodeAccumulator, params: MetricParams = MetricParams()) -> dict:
    """Per-episode percentages ``{speed, safety, comfort, average}`` [B], plus outcome flags."""
    n = jnp.maximum(acc.ticks, 1.0)
    clip = lambda x: jnp.clip(x, 0.0, 100.0)
    mean_speed = acc.sum_speed / n
    speed = clip(100.0 * (1.0 - jnp.abs(mean_speed - params.target_speed) / params.max_error))
    comfort = clip(100.0 * (1.0 - params.w_comfort * (acc.sum_jerk / n) / params.max_jerk
                            - (1.0 - params.w_comfort) * (acc.sum_yaw_rate / n) / params.max_yaw_rate))
    per_tick = jnp.maximum(acc.closing_ticks, 1.0)
    fixed = 100.0 * acc.safety_sum / per_tick
    # with the episode's own minimum m: mean(1 - m / TTC_i) = 1 - m mean(1 / TTC_i), each term >= 0
    own = 100.0 * (1.0 - jnp.where(jnp.isfinite(acc.min_ttc), acc.min_ttc, 0.0) * acc.inv_ttc_sum / per_tick)
    safety = jnp.where(acc.closing_ticks > 0, jnp.where(params.ttc_min_from_episode, own, fixed), 100.0)
    safety = jnp.where(acc.collision, 0.0, clip(safety))
    return {
        "speed": speed, "safety": safety, "comfort": comfort,
        "average": (speed + safety + comfort) / 3.0,
        "mean_speed": mean_speed, "mean_jerk": acc.sum_jerk / n, "mean_yaw_rate": acc.sum_yaw_rate / n,
        "success": acc.success, "collision": acc.collision, "offroad": acc.offroad, "done": acc.done,
        "episode_return": acc.episode_return, "episode_length": acc.episode_length,
        "distance": acc.distance,
    }
