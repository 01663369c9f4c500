"""Reward terms of the two presets, per RL step.

Both return ``(reward, terms)`` where ``terms`` is a dict of the separate
contributions (highway-env's ``info["rewards"]`` convention) that sum to the
reward when no terminal penalty applies; a collision or off-road penalty
*replaces* the shaped reward, as in the paper and the code.
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["speed_reward", "paper_reward", "reference_reward"]


def speed_reward(v, params, width_scale):
    """``w_v+ exp(-e^2 / width_scale)`` with ``e = |v_target - v|``."""
    e = params.v_target - v
    return params.w_speed * jnp.exp(-(e * e) / width_scale)


def paper_reward(v_start, v_end, lane_changed, collided, offroad, params):
    """The paper's reward (eq. 8-10).

    ``r_v = w_v+ exp(-e^2 / (w_v v_max))``.  When a lane change completes in
    this step (the ego's centre crosses into another lane),
    ``r_lc = r_v (1 + w_lc+)`` if the step's relative speed gain
    ``(v_end - v_start) / v_start`` exceeds the threshold, else ``-w_lc- r_v``;
    ``r = r_v + r_lc``.  Collision or off-road: ``-10``.

    Args: scalars (or broadcastable arrays); speeds in m/s, flags bool.
    """
    lane_changed, collided, offroad = (jnp.asarray(x, bool) for x in (lane_changed, collided, offroad))
    r_v = speed_reward(v_end, params, params.w_speed_width * params.v_max)
    gain = (v_end - v_start) / jnp.maximum(v_start, 1e-3)
    r_lc = jnp.where(gain > params.lc_gain_threshold, r_v * (1.0 + params.w_lc_plus),
                     -params.w_lc_minus * r_v)
    r_lc = jnp.where(lane_changed, r_lc, 0.0)
    crash = collided | offroad
    reward = jnp.where(collided, params.collision_reward,
                       jnp.where(offroad, params.offroad_reward, r_v + r_lc))
    terms = {
        "speed": jnp.where(crash, 0.0, r_v),
        "lane_change": jnp.where(crash, 0.0, r_lc),
        "collision": jnp.where(collided, params.collision_reward, 0.0),
        "offroad": jnp.where(collided | ~offroad, 0.0, params.offroad_reward),
    }
    return reward, terms


def reference_reward(v_start, v_end, lane_change_request, collided, offroad_request, params):
    """The released code's reward (PAPER_CODE.md §6).

    ``r = 10 exp(-e^2 / 5)`` (the code's ``e^2 / 25 * 5`` precedence), times 2
    for a requested lane change whose step gained at least 7 % speed, times
    0.8 for one that did not.  Gain is ``-1`` when the step starts at rest.
    A collision gives -10; an illegal lane-change request (left of the
    leftmost lane, right of the rightmost) gives -10 without ending the episode.
    """
    lane_change_request, collided, offroad_request = (
        jnp.asarray(x, bool) for x in (lane_change_request, collided, offroad_request))
    r_v = speed_reward(v_end, params, params.w_speed_width)
    gain = jnp.where(v_start > 0.0, (v_end - v_start) / jnp.maximum(v_start, 1e-6), -1.0)
    factor = jnp.where(gain < params.lc_gain_threshold, 1.0 - params.w_lc_minus, 1.0 + params.w_lc_plus)
    shaped = jnp.where(lane_change_request, factor * r_v, r_v)
    reward = jnp.where(collided, params.collision_reward,
                       jnp.where(offroad_request, params.offroad_reward, shaped))
    terms = {
        "speed": jnp.where(collided | offroad_request, 0.0, r_v),
        "lane_change": jnp.where(collided | offroad_request, 0.0, shaped - r_v),
        "collision": jnp.where(collided, params.collision_reward, 0.0),
        "offroad": jnp.where(collided | ~offroad_request, 0.0, params.offroad_reward),
    }
    return reward, terms
