"""Each lane's order of vehicles, from one sort per RL step: leaders and neighbours without all pairs.

Traffic that keeps its lane keeps its order in it: under the IDM a follower
never passes its leader.  A vehicle changing lanes is taken to occupy both
lanes, the one it leaves and the one it enters, for as long as the change
runs (as SUMO's continuous lane change keeps a "shadow" in the lane left
behind).  So over one RL step, during which no change starts, the members
of every lane keep their order, and a vehicle's leader in each lane it
occupies is the next member ahead: an index fixed for the step.  One search
over integer keys per step finds those indices; each tick then reads the
leaders' positions with a gather instead of comparing all pairs.

An **entry** is one vehicle's membership of one lane.  Its key packs, from
the most significant bits, the lane slot, the position along the road
(relative to the ego, quantised) and the entry's id, so that the keys order
the entries by lane, then rear to front, ties broken by id: an entry's
neighbour in its lane is the entry with the next greater (smaller) key.
Arrays keep the environment axis last: ``[E, B]`` for ``E`` entries.
"""
from __future__ import annotations

import jax.numpy as jnp

__all__ = ["ID_BITS", "NO_LANE", "entry_keys", "probe_keys", "lane_of", "id_of", "neighbours"]

ID_BITS = 6                     # entry ids 0..63
_S_BITS = 17                    # quantised positions 0 .. 2^17 - 1
_S_RANGE = 4096.0               # m: positions are clipped to [-_S_RANGE, _S_RANGE) from the reference
_S_STEP = 2.0 * _S_RANGE / (1 << _S_BITS)   # 1/16 m
_LANE_SHIFT = ID_BITS + _S_BITS
NO_LANE = 7                     # the lane slot of an entry that is no membership (sorts last)
_MAX_ID = (1 << ID_BITS) - 1
_NONE_ABOVE = (NO_LANE + 1) << _LANE_SHIFT     # above every key


def _quantise(s_rel):
    q = jnp.floor((jnp.clip(s_rel, -_S_RANGE, _S_RANGE - _S_STEP) + _S_RANGE) / _S_STEP)
    return q.astype(jnp.int32)


def entry_keys(lane_slot, s_rel, ids, member):
    """Sort keys [E, B] (int32) of entries.

    Args:
      lane_slot: [E, B] int, the lane's index from 0 (``lane - min_index``), below ``NO_LANE``.
      s_rel: [E, B] m, position along the road relative to a common reference (the ego), wrapped.
      ids: [E, 1] or [E, B] int, each entry's id, below ``2**ID_BITS``.
      member: [E, B] bool; other entries get ``NO_LANE`` and sort last.
    """
    slot = jnp.where(member, lane_slot, NO_LANE).astype(jnp.int32)
    return (slot << _LANE_SHIFT) | (_quantise(s_rel) << ID_BITS) | jnp.asarray(ids, jnp.int32)


def probe_keys(lane_slot, s_rel, valid):
    """Keys [Q, B] of probes, positions in a lane that belong to no entry: a probe sorts after every
    entry at its quantised position (so such an entry is behind it); invalid probes get ``NO_LANE``."""
    return entry_keys(lane_slot, s_rel, _MAX_ID, valid)


def lane_of(keys):
    return keys >> _LANE_SHIFT


def id_of(keys):
    return keys & _MAX_ID


def neighbours(entries, queries, want_behind: bool = True):
    """Ids of the nearest entries ahead of and behind each query in its lane, ``-1`` for none.

    Args:
      entries: [E, B] entry keys (any order).  queries: [Q, B] keys (entries' own keys, or probes).
      want_behind: static; ``False`` skips the search behind (``behind`` is then all ``-1``).
    Returns:
      ``(ahead, behind)``, each [Q, B]: the entries with the next greater and the next smaller key,
      where they are in the query's lane.

    A running minimum (maximum) over the entries, unrolled: ``E`` passes over ``[Q, B]``
    vectorised across environments, and no gather (XLA-CPU emits a gather, with whatever
    computes its indices, as a scalar loop).
    """
    above = jnp.full(queries.shape, _NONE_ABOVE, jnp.int32)
    below = jnp.full(queries.shape, -1, jnp.int32)
    for e in range(entries.shape[0]):
        k = entries[e][None]
        above = jnp.minimum(above, jnp.where(k > queries, k, _NONE_ABOVE))
        if want_behind:
            below = jnp.maximum(below, jnp.where(k < queries, k, -1))
    lane = lane_of(queries)
    valid = lane != NO_LANE
    ahead = jnp.where(valid & (above != _NONE_ABOVE) & (lane_of(above) == lane), id_of(above), -1)
    behind = jnp.where(valid & (below >= 0) & (lane_of(below) == lane), id_of(below), -1)
    return ahead, behind
