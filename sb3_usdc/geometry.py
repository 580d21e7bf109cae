"""
Plane geometry and kinematics shared by the environment (``envs/``), the safety filter (``safety/``) and the scripted
drivers: numpy only, no road network, no filter.

- :class:`Polyline`: a centre line as vertices, with vectorised projection (arc length, signed offset, tangent),
  point-at and tangent-at queries; :class:`PolylineSet` projects on several polylines at once.
- :func:`travel_time`: the time to cover a distance accelerating up to a top speed (gap acceptance, path rows).
- :func:`to_physical` / :func:`to_normalized`: the map between the normalised action ``[-1, 1]^2`` and the
  physical ``[a_lon, delta_f]`` of an action range.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

MIN_SEGMENT_LENGTH = 1e-12
"""Floor of a segment's length (m), so that repeated vertices give no division by zero."""


def _project_on_segments(
    points: np.ndarray,
    starts: np.ndarray,
    tangents: np.ndarray,
    lengths: np.ndarray,
    arcs: np.ndarray,
    firsts: Sequence[int],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Project points on one or several polylines stored as consecutive segments (the first and last segment of each
    polyline extend beyond its ends).

    :param points: positions, shape (K, 2)
    :param starts: segment start points, shape (S, 2)
    :param tangents: unit segment directions, shape (S, 2)
    :param lengths: segment lengths, shape (S,)
    :param arcs: arc length of each segment start along its polyline, shape (S,)
    :param firsts: index of the first segment of each polyline (increasing)
    :return: arc lengths, signed offsets (positive to the left of the tangent, ``t x (point - foot) > 0``) and the
        index of the closest segment, shapes (P, K) for P polylines
    """
    lasts = [*(first - 1 for first in firsts[1:]), len(lengths) - 1]
    low, high = np.zeros(len(lengths)), lengths.copy()
    low[list(firsts)], high[lasts] = -np.inf, np.inf
    tx, ty = tangents[:, 0], tangents[:, 1]
    # (points, segments) in separate x and y arrays: several times faster than (points, segments, 2) with einsum
    dx = points[:, 0:1] - starts[None, :, 0]
    dy = points[:, 1:2] - starts[None, :, 1]
    t = np.clip(dx * tx + dy * ty, low, high)
    ex, ey = dx - t * tx, dy - t * ty
    squared = ex * ex + ey * ey
    rows = np.arange(len(points))
    shape = (len(firsts), len(points))
    out_arcs, out_offsets, out_segments = np.empty(shape), np.empty(shape), np.empty(shape, dtype=int)
    for p, (first, last) in enumerate(zip(firsts, lasts, strict=True)):
        nearest = first + np.argmin(squared[:, first : last + 1], axis=1)
        near_ex, near_ey = ex[rows, nearest], ey[rows, nearest]
        left = tx[nearest] * near_ey - ty[nearest] * near_ex >= 0.0
        out_arcs[p] = arcs[nearest] + t[rows, nearest]
        out_offsets[p] = np.where(left, 1.0, -1.0) * np.hypot(near_ex, near_ey)
        out_segments[p] = nearest
    return out_arcs, out_offsets, out_segments


class Polyline:
    """
    A polyline through ``points`` with arc-length queries; projections extend its first and last segments.

    :param points: vertices, shape (P, 2), P >= 2
    :raises ValueError: on fewer than two vertices or non-finite ones
    """

    def __init__(self, points: np.ndarray) -> None:
        points = np.array(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2 or not np.all(np.isfinite(points)):
            raise ValueError(f"a polyline needs at least two finite (x, y) vertices, got shape {points.shape}")
        self.points = points
        """Vertices, shape (P, 2) (m)."""
        vectors = np.diff(points, axis=0)
        self.lengths = np.maximum(np.hypot(vectors[:, 0], vectors[:, 1]), MIN_SEGMENT_LENGTH)
        """Segment lengths, shape (P - 1,) (m)."""
        self.tangents = vectors / self.lengths[:, None]
        """Unit segment directions, shape (P - 1, 2)."""
        self.arcs = np.concatenate(([0.0], np.cumsum(self.lengths)))
        """Arc length of each vertex, shape (P,) (m)."""
        self.length = float(self.arcs[-1])
        """Total length (m)."""

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """
        Closest points of the polyline (its first and last segments extended beyond its ends).

        :param points: positions, shape (..., 2)
        :return: arc lengths from the first vertex, signed offsets (positive to the left of the tangent) and unit
            tangents there, shapes (...), (...), (..., 2)
        """
        points = np.asarray(points, dtype=np.float64)
        arcs, offsets, segments = _project_on_segments(
            points.reshape(-1, 2), self.points[:-1], self.tangents, self.lengths, self.arcs[:-1], [0]
        )
        shape = points.shape[:-1]
        return arcs[0].reshape(shape), offsets[0].reshape(shape), self.tangents[segments[0]].reshape(*shape, 2)

    def point_at(self, arc: np.ndarray | float) -> np.ndarray:
        """Points at the given arc lengths (clamped to the polyline), shape (len(arc), 2)."""
        arc = np.clip(np.asarray(arc, dtype=np.float64), 0.0, self.length)
        return np.stack([np.interp(arc, self.arcs, self.points[:, 0]), np.interp(arc, self.arcs, self.points[:, 1])], axis=-1)

    def tangent_at(self, arc: np.ndarray | float) -> np.ndarray:
        """Unit tangents at the given arc lengths (of the end segments beyond the ends), shape (len(arc), 2)."""
        segment = np.clip(np.searchsorted(self.arcs, arc, side="right") - 1, 0, len(self.lengths) - 1)
        return self.tangents[segment]


class PolylineSet:
    """
    Several polylines projected on at once (one vectorised pass over all their segments).

    :param polylines: the polylines
    """

    def __init__(self, polylines: Sequence[Polyline]) -> None:
        if not polylines:
            raise ValueError("a polyline set needs at least one polyline")
        self.polylines = tuple(polylines)
        self._starts = np.concatenate([line.points[:-1] for line in polylines])
        self._tangents = np.concatenate([line.tangents for line in polylines])
        self._lengths = np.concatenate([line.lengths for line in polylines])
        self._arcs = np.concatenate([line.arcs[:-1] for line in polylines])
        self._firsts = np.cumsum([0, *(len(line.lengths) for line in polylines[:-1])]).tolist()

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """
        Arc length and unsigned distance of each point's closest point on every polyline (ends extended).

        :param points: positions, shape (K, 2)
        :return: arc lengths and distances, shapes (P, K) for P polylines
        """
        arcs, offsets, _ = _project_on_segments(
            np.asarray(points, dtype=np.float64), self._starts, self._tangents, self._lengths, self._arcs, self._firsts
        )
        return arcs, np.abs(offsets)


def travel_time(distance: np.ndarray | float, speed: np.ndarray | float, acceleration: float, top_speed: float) -> np.ndarray:
    """
    Time to cover ``distance`` from ``speed`` accelerating at ``acceleration`` up to ``max(top_speed, speed)``.

    :param distance: distance(s) to cover (m); zero or negative distances take no time
    :param speed: current speed(s) (m/s), a scalar or one per distance; negative ones count as 0
    :param acceleration: acceleration until the top speed (m/s^2, > 0)
    :param top_speed: top speed (m/s)
    :return: the time(s) (s), broadcast shape of ``distance`` and ``speed``
    """
    distance = np.maximum(distance, 0.0)
    speed = np.maximum(speed, 0.0)
    top = np.maximum(np.maximum(top_speed, speed), 1e-6)
    ramp = (top**2 - speed**2) / (2.0 * acceleration)
    accelerating = (np.sqrt(speed**2 + 2.0 * acceleration * np.minimum(distance, ramp)) - speed) / acceleration
    return accelerating + np.maximum(distance - ramp, 0.0) / top


def to_physical(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """
    Map a normalised action to the physical range: clip to ``[-1, 1]``, then ``low + (action + 1) (high - low) / 2``.

    :param action: normalised action(s), shape (..., n)
    :param low: lower end of each physical component, shape (n,)
    :param high: upper end of each physical component, shape (n,)
    """
    action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return low + 0.5 * (action + 1.0) * (high - low)


def to_normalized(physical: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """
    Inverse of :func:`to_physical` (no clipping): ``2 (physical - low) / (high - low) - 1``.

    :param physical: physical action(s), shape (..., n)
    :param low: lower end of each physical component, shape (n,)
    :param high: upper end of each physical component, shape (n,)
    """
    physical = np.asarray(physical, dtype=np.float64)
    return 2.0 * (physical - low) / (high - low) - 1.0
