"""Track geometry: piecewise line/arc reference lines and the Frenet frame.

A :class:`Road` is a chain of segments, each a straight line (curvature 0) or a
circular arc (constant curvature ``kappa``).  Because every segment has exact
closed-form geometry, ``x(s)``, ``y(s)``, ``heading(s)`` and ``curvature(s)``
need no spline fitting: a position is a segment lookup plus one chord formula.

Conventions (used throughout jaxfrenet):

* ``s`` [m] is arc length along the reference line.  On a closed loop it wraps
  modulo ``road.length``; :func:`wrap_s` and :func:`delta_s` do the wrapping.
* ``d`` [m] is the signed lateral offset, **positive to the left** of the
  driving direction (a right-handed frame).  Frenet -> Cartesian is
  ``x = x_r(s) - d sin(theta_r(s))``, ``y = y_r(s) + d cos(theta_r(s))``.
* Curvature is positive for left (counter-clockwise) bends.

All functions are pure ``jnp``, float32, and broadcast over any leading shape
of their ``s`` / ``d`` / ``x`` / ``y`` arguments.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np
from flax import struct

__all__ = [
    "Road",
    "Lanes",
    "from_pieces",
    "closed_loop",
    "straight_road",
    "wrap_s",
    "delta_s",
    "segment_index",
    "pose",
    "curvature",
    "frenet_to_cartesian",
    "cartesian_to_frenet",
    "frenet_heading",
]


@struct.dataclass
class Road:
    """A reference line made of line and arc segments.

    Attributes:
      seg_s0: [M] m, arc length at the start of each segment (``seg_s0[0] == 0``).
      seg_len: [M] m, segment lengths.
      seg_x0, seg_y0: [M] m, Cartesian start point of each segment.
      seg_theta0: [M] rad, heading at the start of each segment.
      seg_kappa: [M] 1/m, constant curvature of each segment (0 for lines).
      length: scalar m, total arc length.
      closed: static bool; ``True`` if the end joins the start and ``s`` wraps.
    """

    seg_s0: jnp.ndarray
    seg_len: jnp.ndarray
    seg_x0: jnp.ndarray
    seg_y0: jnp.ndarray
    seg_theta0: jnp.ndarray
    seg_kappa: jnp.ndarray
    length: jnp.ndarray
    closed: bool = struct.field(pytree_node=False, default=True)

    @property
    def num_segments(self) -> int:
        return int(self.seg_s0.shape[0])


@dataclasses.dataclass(frozen=True)
class Lanes:
    """Static lane layout: ``num`` lanes of ``width`` metres, centres at ``d = width * n``.

    The default is the paper's: 4 lanes of 3.5 m, n in {-1, 0, 1, 2}, so the
    centres are d = -3.5, 0, 3.5, 7.0 and the road edges d = -5.25 and +8.75.
    With d positive to the left, lane n = 2 is the leftmost (the reference
    line is the second lane from the right: the mirror image of Town04's
    layout, where d grows to the right).
    """

    width: float = 3.5
    min_index: int = -1
    max_index: int = 2

    @property
    def num(self) -> int:
        return self.max_index - self.min_index + 1

    @property
    def centres(self) -> tuple[float, ...]:
        return tuple(self.width * n for n in range(self.min_index, self.max_index + 1))

    @property
    def min_centre(self) -> float:
        return self.width * self.min_index

    @property
    def max_centre(self) -> float:
        return self.width * self.max_index

    @property
    def edges(self) -> tuple[float, float]:
        """(right edge, left edge) in metres of d."""
        return self.min_centre - 0.5 * self.width, self.max_centre + 0.5 * self.width

    @property
    def road_centre(self) -> float:
        return 0.5 * (self.min_centre + self.max_centre)

    def index(self, d):
        """Index of the nearest lane centre to ``d`` (not clipped to the road)."""
        return jnp.round(jnp.asarray(d) / self.width).astype(jnp.int32)


def _chord(u, theta0, kappa):
    """Displacement after arc length ``u`` from heading ``theta0`` on curvature ``kappa``.

    Uses the chord form ``u * sinc(kappa u / 2) * (cos, sin)(theta0 + kappa u / 2)``,
    exact for lines and arcs and free of a division by ``kappa``.
    """
    half = 0.5 * kappa * u
    # jnp.sinc is sin(pi x)/(pi x).
    chord = u * jnp.sinc(half / jnp.pi)
    mid = theta0 + half
    return chord * jnp.cos(mid), chord * jnp.sin(mid)


def from_pieces(pieces: Sequence[tuple[float, float]], *, closed: bool,
                x0: float = 0.0, y0: float = 0.0, theta0: float = 0.0) -> Road:
    """Builds a :class:`Road` from ``(length [m], curvature [1/m])`` pieces.

    Start poses are integrated exactly in float64 with NumPy, then stored as
    float32.  For ``closed=True`` the caller is responsible for the pieces
    actually closing (see :func:`closed_loop`); a gap larger than 1 mm raises.
    """
    lengths = np.asarray([p[0] for p in pieces], dtype=np.float64)
    kappas = np.asarray([p[1] for p in pieces], dtype=np.float64)
    if np.any(lengths <= 0):
        raise ValueError(f"every road piece needs a positive length, got {lengths.tolist()}")
    xs, ys, ths = [x0], [y0], [theta0]
    for length, kappa in zip(lengths, kappas):
        half = 0.5 * kappa * length
        chord = length * np.sinc(half / np.pi)
        xs.append(xs[-1] + chord * np.cos(ths[-1] + half))
        ys.append(ys[-1] + chord * np.sin(ths[-1] + half))
        ths.append(ths[-1] + kappa * length)
    if closed:
        gap = np.hypot(xs[-1] - xs[0], ys[-1] - ys[0])
        turn = (ths[-1] - ths[0]) / (2 * np.pi)
        if gap > 1e-3 or abs(turn - round(turn)) > 1e-9 or round(turn) == 0:
            raise ValueError(
                f"road pieces do not close: end is {gap:.4f} m from the start and the "
                f"total turn is {turn:.6f} revolutions (need a non-zero whole number)")
    s0 = np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
    f32 = lambda a: jnp.asarray(np.asarray(a, dtype=np.float64), dtype=jnp.float32)
    return Road(seg_s0=f32(s0), seg_len=f32(lengths), seg_x0=f32(xs[:-1]), seg_y0=f32(ys[:-1]),
                seg_theta0=f32(ths[:-1]), seg_kappa=f32(kappas),
                length=jnp.float32(lengths.sum()), closed=closed)


def _arc(radius: float, degrees: float) -> tuple[float, float]:
    """An arc piece turning ``degrees`` (positive = left) on ``radius`` metres."""
    return abs(np.deg2rad(degrees)) * radius, float(np.sign(degrees)) / radius


def closed_loop() -> Road:
    """The default track: a closed ~3.2 km loop with bends of 75-200 m radius.

    Modelled loosely on CARLA Town04's highway (which the paper used): four
    long-radius bends (200, 165, 180, 190 m) and an S-bend of two tight 75 m
    bends.  Two straights are solved so that the loop closes exactly.
    """
    def pieces(a, b):
        return [(a, 0.0), _arc(200.0, 90), (b, 0.0), _arc(165.0, 90), (250.0, 0.0),
                _arc(75.0, -90), (120.0, 0.0), _arc(75.0, 90), (200.0, 0.0), _arc(180.0, 90),
                (450.0, 0.0), _arc(190.0, 90)]

    # The end point is affine in the two free straights (headings 0 and pi/2), so
    # one evaluation with zero lengths gives the closing lengths directly.
    x, y = 0.0, 0.0
    th = 0.0
    for length, kappa in pieces(0.0, 0.0):
        if length > 0:
            half = 0.5 * kappa * length
            chord = length * np.sinc(half / np.pi)
            x += chord * np.cos(th + half)
            y += chord * np.sin(th + half)
            th += kappa * length
    return from_pieces(pieces(-x, -y), closed=True)


def straight_road(length: float = 10_000.0) -> Road:
    """A single straight segment along +x; ``s`` does not wrap.  For tests."""
    return from_pieces([(length, 0.0)], closed=False)


def wrap_s(road: Road, s):
    """Wraps ``s`` into ``[0, road.length)`` on a closed road; identity otherwise."""
    if not road.closed:
        return s
    # floor instead of jnp.mod: same result for a positive modulus, cheaper in
    # the simulator's inner loop.  The final clamp guards the rounding case
    # s = -tiny -> L.
    wrapped = s - road.length * jnp.floor(s / road.length)
    return jnp.where(wrapped >= road.length, 0.0, wrapped)


def delta_s(road: Road, s_from, s_to):
    """Signed arc-length offset ``s_to - s_from`` [m], wrapped into ``[-L/2, L/2)`` on a loop."""
    ds = s_to - s_from
    if not road.closed:
        return ds
    return ds - road.length * jnp.round(ds / road.length)


def segment_index(road: Road, s):
    """Index of the segment holding ``s`` (after wrapping), shape of ``s``, int32."""
    s = wrap_s(road, s)
    # A sum of comparisons beats searchsorted for the ~10 segments of a track.
    return jnp.sum(s[..., None] >= road.seg_s0[1:], axis=-1).astype(jnp.int32)


def _segment_fields(road: Road, s, *fields):
    """The per-segment ``fields`` of the segment holding each (wrapped) ``s``.

    A chain of selects over the (few, sorted) segments instead of a gather:
    on CPU an index gather inside the simulator's tick costs as much as the
    rest of the ego's update.
    """
    out = [f[0] * jnp.ones_like(s) for f in fields]
    for k in range(1, road.num_segments):
        here = s >= road.seg_s0[k]
        out = [jnp.where(here, f[k], o) for f, o in zip(fields, out)]
    return out


def pose(road: Road, s):
    """Reference-line pose at ``s``.

    Args:
      s: [...] m.
    Returns:
      ``(x, y, theta, kappa)``, each shaped like ``s``: metres, metres, rad, 1/m.
      ``theta`` is continuous within a segment but not unwrapped across the loop.
    """
    s = jnp.asarray(s, jnp.float32)
    s = wrap_s(road, s)
    s0, x0, y0, theta0, kappa = _segment_fields(road, s, road.seg_s0, road.seg_x0, road.seg_y0,
                                                road.seg_theta0, road.seg_kappa)
    u = s - s0
    dx, dy = _chord(u, theta0, kappa)
    return x0 + dx, y0 + dy, theta0 + kappa * u, kappa


def curvature(road: Road, s):
    """Curvature [1/m] of the reference line at ``s``, shaped like ``s``."""
    s = wrap_s(road, jnp.asarray(s, jnp.float32))
    return _segment_fields(road, s, road.seg_kappa)[0]


def frenet_to_cartesian(road: Road, s, d):
    """Maps Frenet ``(s, d)`` [m] to Cartesian ``(x, y)`` [m]; broadcasts ``s`` with ``d``."""
    xr, yr, th, _ = pose(road, s)
    return xr - d * jnp.sin(th), yr + d * jnp.cos(th)


def frenet_heading(road: Road, s, d, s_dot, d_dot):
    """Cartesian heading [rad] of a point moving with Frenet rates ``(s_dot, d_dot)``.

    ``theta_r(s) + atan2(d_dot, s_dot (1 - kappa d))``: the reference heading plus
    the angle of the velocity relative to it.
    """
    _, _, th, kappa = pose(road, s)
    return th + jnp.arctan2(d_dot, s_dot * (1.0 - kappa * d))


def _wrap_angle(a):
    return jnp.mod(a + jnp.pi, 2 * jnp.pi) - jnp.pi


def cartesian_to_frenet(road: Road, x, y):
    """Projects Cartesian points onto the reference line.

    Every segment's closest point is computed in closed form (a clamped
    projection for lines, a clamped angle about the centre for arcs) and the
    nearest one is kept.  Exact wherever ``|d|`` is below the smallest bend
    radius and the projection is unique.

    Args:
      x, y: [...] m.
    Returns:
      ``(s, d)``: [...] m; ``s`` in ``[0, road.length)``, ``d`` positive to the left.
    """
    x = jnp.asarray(x, jnp.float32)[..., None]
    y = jnp.asarray(y, jnp.float32)[..., None]
    kappa, th0 = road.seg_kappa, road.seg_theta0
    x0, y0, length = road.seg_x0, road.seg_y0, road.seg_len
    is_line = kappa == 0.0
    safe_k = jnp.where(is_line, 1.0, kappa)
    # Lines: projection on the tangent.
    u_line = (x - x0) * jnp.cos(th0) + (y - y0) * jnp.sin(th0)
    # Arcs: centre c = p0 + n0 / kappa; the point at parameter u sits at angle
    # phi = theta0 + kappa u, with p(u) - c = (sin phi, -cos phi) / kappa.
    cx = x0 - jnp.sin(th0) / safe_k
    cy = y0 + jnp.cos(th0) / safe_k
    sgn = jnp.sign(safe_k)
    phi = jnp.arctan2(sgn * (x - cx), -sgn * (y - cy))
    half_turn = 0.5 * kappa * length
    u_arc = (_wrap_angle(phi - th0 - half_turn) + half_turn) / safe_k
    u = jnp.clip(jnp.where(is_line, u_line, u_arc), 0.0, length)
    dx, dy = _chord(u, th0, kappa)
    px, py = x0 + dx, y0 + dy
    th = th0 + kappa * u
    dist2 = (x - px) ** 2 + (y - py) ** 2
    best = jnp.argmin(dist2, axis=-1)
    take = lambda a: jnp.take_along_axis(a, best[..., None], axis=-1)[..., 0]
    s = road.seg_s0[best] + take(u)
    d = take(-(x - px) * jnp.sin(th) + (y - py) * jnp.cos(th))
    return wrap_s(road, s), d
