"""The shape matchers' score: the fraction of model edge points matched in the image.

A model edge point (a level-0 template Canny pixel, moved to its sub-pixel edge position by
a parabola through the gradient magnitude along its gradient) is *matched* at a pose when an
image edge pixel lies within ``max_distance`` px of the posed point and its gradient
direction is within ``max_angle`` degrees of the posed model gradient. Image edge pixels are
Canny pixels of the level-0 image (the 5-tap gradient of :mod:`vision.edges`, non-maximum
suppression, hysteresis at 0.3 / 0.5 of a reference edge strength, and at least 1.5 / 3 times
the noise gradient level of the window; the reference is the template's median edge
strength, lowered to what the image's edges show at the posed model when they are weaker,
see :func:`_thresholds`). The score is the matched fraction, in
[0, 1]: a die with 40 % of its outline missing or covered scores about 0.6; a frame without
the object scores what chance alignments of clutter give (near 0 on a plain background).

With ``ignore_polarity`` a point also matches an edge of opposite gradient sign; the score
is the larger of the same-polarity and the inverted-polarity fractions (one polarity for the
whole instance, as the gradient-direction similarity's ``|sum cos|``).

Vectorised: per pose one gradient + ``cv2.Canny`` of a window around the posed model, then
one gather of the (2r+1)^2 pixels around every posed point (r = 1 for ``max_distance`` 1).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vision import _inputs, edges
from vision import _similarity as sim

#: image Canny thresholds, as fractions of the template's median level-0 edge strength
EDGE_LOW = 0.3
EDGE_HIGH = 0.5
#: ... and at least this many times the window's noise gradient level
NOISE_LOW = 1.5
NOISE_HIGH = 3.0


@dataclass(frozen=True)
class CoverageModel:
    """Model edge points for the score: ``rel`` (N,) complex sub-pixel offsets from the
    template origin (level-0 px), ``unit`` (N,) complex unit gradients (image coordinates),
    ``strength`` median gradient magnitude on them (grey levels/px)."""

    rel: np.ndarray
    unit: np.ndarray
    strength: float

    @classmethod
    def from_points(
        cls, points: edges.EdgePoints, gx: np.ndarray, gy: np.ndarray,
        origin: tuple[float, float],
    ) -> CoverageModel:
        """Model from a template's level-0 edge ``points``, its 5-tap gradients ``gx``,
        ``gy`` and the ``origin`` (x, y) in template px."""
        mag = edges.magnitude(gx, gy)
        u = points.unit
        shift = np.zeros(len(points))
        if len(points):
            # magnitude one pixel back / forward along the gradient (bilinear)
            mx = np.stack([points.x - u.real, points.x, points.x + u.real]).astype(np.float32)
            my = np.stack([points.y - u.imag, points.y, points.y + u.imag]).astype(np.float32)
            m = cv2.remap(mag, mx, my, cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
            denom = m[0] - 2.0 * m[1] + m[2]
            safe = np.where(denom < 0, denom, -1.0)
            shift = np.where(denom < 0, np.clip(0.5 * (m[0] - m[2]) / safe, -0.5, 0.5), 0.0)
        rel = (points.x + shift * u.real - origin[0]) + 1j * (points.y + shift * u.imag
                                                               - origin[1])
        strength = float(np.median(np.hypot(points.gx, points.gy))) if len(points) else 0.0
        return cls(rel=rel, unit=u, strength=strength)


def check_tolerances(max_distance: Any, max_angle: Any) -> None:
    """Raise :class:`vision._inputs.SearchParameterError` unless 0 < ``max_distance``
    <= 3 px and 0 < ``max_angle`` <= 90 degrees."""
    if not (isinstance(max_distance, int | float) and 0.0 < max_distance <= 3.0):
        raise _inputs.SearchParameterError(
            f"score_distance must be in (0, 3] px, got {max_distance!r}")
    if not (isinstance(max_angle, int | float) and 0.0 < max_angle <= 90.0):
        raise _inputs.SearchParameterError(
            f"score_angle must be in (0, 90] degrees, got {max_angle!r}")


def _thresholds(model: CoverageModel, mag: np.ndarray, on_model: np.ndarray
                ) -> tuple[float, float]:
    """Canny (low, high) for a window: ``EDGE_LOW`` / ``EDGE_HIGH`` of the reference edge
    strength, at least ``NOISE_LOW`` / ``NOISE_HIGH`` noise levels. The reference is the
    template's median edge strength, or less when the image's edges are weaker (blur, low
    contrast): the 75th percentile of the gradient magnitude at the posed model points
    ``on_model`` (a damaged quarter or half of the outline does not lower it)."""
    noise = edges.noise_gradient_level(mag)
    k = (3 * on_model.size) // 4
    seen = float(np.partition(on_model, k)[k]) if on_model.size else 0.0
    ref = min(model.strength, seen)
    low = max(EDGE_LOW * ref, NOISE_LOW * noise)
    return low, max(EDGE_HIGH * ref, NOISE_HIGH * noise, low)


def coverage(
    model: CoverageModel,
    image: np.ndarray,
    poses: np.ndarray,
    ignore_polarity: bool = False,
    max_distance: float = 1.0,
    max_angle: float = 30.0,
) -> np.ndarray:
    """Fraction (D,) of ``model``'s edge points matched at each of ``poses`` (D, 3) (x, y,
    deg; level-0 px) in the 2-D ``image`` (see the module docstring). Points whose
    neighbourhood leaves the image count as unmatched; a non-finite pose scores 0."""
    check_tolerances(max_distance, max_angle)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(p))
    if len(model.rel) == 0:
        return out
    r = int(np.floor(max_distance + 0.5))  # |e - round(q)| <= r per axis for |e - q| <= d
    for k in np.flatnonzero(np.isfinite(p).all(axis=1)):
        out[k] = _matched_fraction(model, image, p[k], ignore_polarity, r,
                                   float(max_distance) ** 2,
                                   float(np.cos(np.deg2rad(max_angle))))
    return out


def _matched_fraction(
    model: CoverageModel, image: np.ndarray, pose: np.ndarray, ignore_polarity: bool,
    r: int, d2_max: float, cos_min: float,
) -> float:
    """:func:`coverage` of one finite pose; ``r`` neighbourhood radius (px), ``d2_max``
    squared distance tolerance, ``cos_min`` cosine of the angle tolerance."""
    q = sim.posed_points(model.rel, pose.reshape(1, 3))[0]
    h, w = image.shape
    # window: every gathered pixel plus the 5-tap reach, clipped to the image
    x0 = int(np.floor(q.real.min())) - r - 3
    y0 = int(np.floor(q.imag.min())) - r - 3
    x1 = int(np.ceil(q.real.max())) + r + 4
    y1 = int(np.ceil(q.imag.max())) + r + 4
    clipped = x0 < 0 or y0 < 0 or x1 > w or y1 > h
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return 0.0
    crop = np.ascontiguousarray(image[y0:y1, x0:x1], dtype=np.float32)
    cw, ch = x1 - x0, y1 - y0
    gx, gy = edges.gradient(crop)
    mag = edges.magnitude(gx, gy)
    qx, qy = q.real - x0, q.imag - y0
    cx, cy = np.rint(qx), np.rint(qy)
    centre = (cy * cw + cx).astype(np.int64)
    if clipped:  # points near the image rim: their neighbourhoods are left out below
        centre = np.clip(centre, 0, cw * ch - 1)
    low, high = _thresholds(model, mag, mag.reshape(-1).take(centre))
    edge = edges.canny(gx, gy, low, high)
    # unit gradient on edge pixels, 0 elsewhere: a non-edge pixel never agrees in direction
    inv = np.zeros(mag.shape, np.float32)
    np.divide(np.float32(1.0), mag, out=inv, where=edge)
    ux, uy = cv2.multiply(gx, inv).reshape(-1), cv2.multiply(gy, inv).reshape(-1)
    ox, oy, oflat = _offsets(r, cw)
    fx, fy = (qx - cx).astype(np.float32), (qy - cy).astype(np.float32)
    near = np.square(ox - fx) + np.square(oy - fy) <= d2_max  # (K, N)
    idx = centre + oflat
    if clipped:
        ex, ey = cx + ox, cy + oy
        near &= (ex >= 2) & (ex < cw - 2) & (ey >= 2) & (ey < ch - 2)
        idx = np.where(near, idx, 0)
    m = model.unit * sim.rotor(pose[2])
    cos = ux.take(idx) * np.float32(m.real) + uy.take(idx) * np.float32(m.imag)
    n = len(model.rel)
    same = np.count_nonzero((near & (cos >= cos_min)).any(axis=0))
    if ignore_polarity:
        same = max(same, np.count_nonzero((near & (cos <= -cos_min)).any(axis=0)))
    return same / n


@functools.lru_cache(maxsize=32)
def _offsets(r: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Neighbourhood offsets (K, 1) x, y (float32) and flat (int64) in a ``width`` px wide
    window, for the (2r + 1)^2 pixels about a point."""
    off = np.arange(-r, r + 1)
    ox, oy = (a.reshape(-1, 1) for a in np.meshgrid(off, off))
    return ox.astype(np.float32), oy.astype(np.float32), (oy * width + ox).astype(np.int64)
