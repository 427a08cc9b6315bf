"""Least-squares straight lines through sub-pixel points, and their intersections.

A line is ``n . p = rho`` with unit normal ``n = (cos t, sin t)`` (x right, y down). Fits are
total least squares (perpendicular distances), so every orientation is treated alike.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.errors import VisionInputError


class LineFitError(VisionInputError):
    """Too few or degenerate points to fit a line, or parallel lines to intersect."""


@dataclass(frozen=True)
class Line:
    """A fitted line: unit ``normal`` (2,), offset ``rho`` (px), centroid, rms residual (px)."""

    normal: np.ndarray
    rho: float
    centroid: np.ndarray
    rms: float
    count: int

    @property
    def direction(self) -> np.ndarray:
        """Unit vector along the line (normal turned by +90 degrees in x-right, y-down axes)."""
        return np.array([-self.normal[1], self.normal[0]])

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed perpendicular distances (N,) px of ``points`` (N, 2) to the line."""
        return np.asarray(points, dtype=np.float64) @ self.normal - self.rho


def fit_line(points: np.ndarray, weights: np.ndarray | None = None) -> Line:
    """Total-least-squares line through ``points`` (N >= 2, 2), optionally weighted (N,)."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
        raise LineFitError(f"need an (N >= 2, 2) point array, got shape {pts.shape}")
    w = np.ones(len(pts)) if weights is None else np.asarray(weights, dtype=np.float64)
    centroid = (w[:, None] * pts).sum(axis=0) / w.sum()
    d = pts - centroid
    cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(axis=0)
    vals, vecs = np.linalg.eigh(cov)
    if vals[1] <= 0:
        raise LineFitError("points are all identical: no line direction")
    normal = vecs[:, 0]
    rho = float(centroid @ normal)
    rms = float(np.sqrt(max(vals[0], 0.0) / w.sum()))
    return Line(normal=normal, rho=rho, centroid=centroid, rms=rms, count=len(pts))


def intersect(a: Line, b: Line) -> np.ndarray:
    """Intersection point (2,) of two lines; :class:`LineFitError` if (nearly) parallel."""
    m = np.stack([a.normal, b.normal])
    if abs(np.linalg.det(m)) < 1e-9:
        raise LineFitError("lines are parallel: no intersection")
    return np.linalg.solve(m, np.array([a.rho, b.rho]))
