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

Vectorised: one 5-tap gradient map for the windows of all poses of a frame when they lie
close together (:mod:`vision.gradient_map`), per pose one ``cv2.Canny`` of its window on
that map, then one gather of the (2r+1)^2 pixels around every posed point (r = 1 for
``max_distance`` 1).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vision import _inputs, edges, gradient_map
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
    neighbourhood leaves the image count as unmatched; a non-finite pose scores 0.

    The poses' windows share one gradient map when they lie close together (a wafer grid,
    :func:`vision.gradient_map.shared_maps`); each pose then runs only its own Canny."""
    check_tolerances(max_distance, max_angle)
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(p))
    if len(model.rel) == 0:
        return out
    r = int(np.floor(max_distance + 0.5))  # |e - round(q)| <= r per axis for |e - q| <= d
    finite = np.flatnonzero(np.isfinite(p).all(axis=1))
    if len(finite) == 0:
        return out
    q = sim.posed_points(model.rel, p[finite])  # (F, N)
    boxes = _windows(q, r, image.shape)
    usable = (boxes[:, 2] - boxes[:, 0] >= 8) & (boxes[:, 3] - boxes[:, 1] >= 8)
    rows = np.flatnonzero(usable)
    cos_min = float(np.cos(np.deg2rad(max_angle)))
    for gmap, mine in gradient_map.shared_maps(image, boxes[rows, :4]):
        for j in rows[mine]:
            out[finite[j]] = _matched_fraction(model, gmap, q[j], float(p[finite[j], 2]),
                                               tuple(int(v) for v in boxes[j, :4]),
                                               bool(boxes[j, 4]), ignore_polarity, r,
                                               float(max_distance) ** 2, cos_min)
        del gmap  # freed before the next one is built: one map in memory at a time
    return out


def _windows(q: np.ndarray, r: int, shape: tuple[int, ...]) -> np.ndarray:
    """Windows (F, 5) x0, y0, x1, y1 (exclusive), clipped (0/1) of the posed points ``q``
    (F, N) complex: every gathered pixel (``r`` px about each point) plus the 5-tap reach,
    clipped to an image of ``shape`` (h, w)."""
    h, w = shape
    x0 = np.floor(q.real.min(axis=1)).astype(np.int64) - r - 3
    y0 = np.floor(q.imag.min(axis=1)).astype(np.int64) - r - 3
    x1 = np.ceil(q.real.max(axis=1)).astype(np.int64) + r + 4
    y1 = np.ceil(q.imag.max(axis=1)).astype(np.int64) + r + 4
    clipped = (x0 < 0) | (y0 < 0) | (x1 > w) | (y1 > h)
    box = np.stack([np.maximum(x0, 0), np.maximum(y0, 0), np.minimum(x1, w),
                    np.minimum(y1, h), clipped.astype(np.int64)], axis=1)
    return box


def _matched_fraction(
    model: CoverageModel, gmap: gradient_map.GradientMap, q: np.ndarray, angle: float,
    box: tuple[int, ...], clipped: bool, ignore_polarity: bool, r: int, d2_max: float,
    cos_min: float,
) -> float:
    """:func:`coverage` of one finite pose: posed points ``q`` (N,) complex, rotation
    ``angle`` (deg), window ``box`` (x0, y0, x1, y1, clipped to the image: ``clipped``) in
    the shared map ``gmap``; ``r`` neighbourhood radius (px), ``d2_max`` squared distance
    tolerance, ``cos_min`` cosine of the angle tolerance."""
    x0, y0, x1, y1 = box[:4]
    cw, ch = x1 - x0, y1 - y0
    rows, cols = gmap.window((x0, y0, x1, y1))
    mag = gmap.mag[rows, cols]
    qx, qy = q.real - x0, q.imag - y0
    cx, cy = np.rint(qx), np.rint(qy)
    centre = (cy * cw + cx).astype(np.int64)
    # the same pixels in the map's (wider) rows: index = window index + row * (mw - cw) + at
    mw = gmap.shape[1]
    at = (y0 - gmap.y0) * mw + (x0 - gmap.x0)
    if clipped:  # points near the image rim: their neighbourhoods are left out below
        centre = np.clip(centre, 0, cw * ch - 1)
        on_model = mag[(centre // cw), (centre % cw)]
    else:
        map_centre = centre + cy.astype(np.int64) * (mw - cw) + at
        on_model = gmap.mag.reshape(-1).take(map_centre)
    low, high = _thresholds(model, mag, on_model)
    edge = gmap.canny((x0, y0, x1, y1), low, high).reshape(-1)
    ox, oy, oflat = _offsets(r, cw)
    fx, fy = (qx - cx).astype(np.float32), (qy - cy).astype(np.float32)
    near = np.square(ox - fx) + np.square(oy - fy) <= d2_max  # (K, N)
    if clipped:
        ex, ey = cx + ox, cy + oy
        near &= (ex >= 2) & (ex < cw - 2) & (ey >= 2) & (ey < ch - 2)
    # only the near pixels are looked at: (neighbour k, point i) pairs
    n = len(model.rel)
    kk, pt = np.divmod(np.flatnonzero(near), n)  # (a 2-D nonzero costs more)
    pix = centre.take(pt) + oflat.take(kk)
    # a non-edge pixel never agrees in direction: only edge pixels count
    on_edge = edge.take(pix) != 0
    if clipped:
        pix, pt = pix[on_edge], pt[on_edge]
        midx = pix + (pix // cw) * (mw - cw) + at
    else:
        kk, pt = kk[on_edge], pt[on_edge]
        midx = map_centre.take(pt) + _offsets(r, mw)[2].take(kk)
    # unit gradient there (float32, as 1 / |g| times g), against the posed model's
    inv = np.float32(1.0) / gmap.mag.reshape(-1).take(midx)
    m = model.unit * sim.rotor(angle)
    cos = ((gmap.gx.reshape(-1).take(midx) * inv) * m.real.astype(np.float32).take(pt)
           + (gmap.gy.reshape(-1).take(midx) * inv) * m.imag.astype(np.float32).take(pt))
    matched = np.zeros(n, bool)
    matched[pt[cos >= cos_min]] = True
    same = np.count_nonzero(matched)
    if ignore_polarity:
        inverted = np.zeros(n, bool)
        inverted[pt[cos <= -cos_min]] = True
        same = max(same, np.count_nonzero(inverted))
    return same / n


@functools.lru_cache(maxsize=32)
def _offsets(r: int, width: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Neighbourhood offsets (K, 1) x, y (float32) and flat (int64) in a ``width`` px wide
    window, for the (2r + 1)^2 pixels about a point."""
    off = np.arange(-r, r + 1)
    ox, oy = (a.reshape(-1, 1) for a in np.meshgrid(off, off))
    return ox.astype(np.float32), oy.astype(np.float32), (oy * width + ox).astype(np.int64)
