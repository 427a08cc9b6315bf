"""Sub-pixel L-corners and X-junctions: the public ``vision.refine_intersections``.

1. Start: the line method of :mod:`vision.zernike_corners` (improved-Zernike edge points on
   the two edges leaving the corner, 5.5 ... 24 px from it, two orientation groups, one
   least-squares line each; with 12 or 8 px when other edges come nearer and the lines do not
   meet within ``MAX_MOVE`` px of the point).
2. The quadrants round that apex tell an L-corner (one odd quadrant, brighter or darker than
   the other three) from an X-junction (opposite quadrants alike), and orient both normals.
   Edge pixels on neither line (farther than ``ON_LINE`` px from both, and ``APEX_ZONE`` px
   from the apex) belong to other structures, a neighbouring pad's for one: a quadrant's
   grey is taken only over the pixels seen from the apex before such an edge.
3. Both lines are then fitted at once, photometrically, to every pixel within 4 px of either
   line and ``reach`` px of the apex (:mod:`vision.corner_fit`): the exact blurred wedge
   (a bivariate normal probability, any angle), seven unknowns. Each arm is used over its
   whole visible length, up to ``reach``, and cut where it ends or meets another structure;
   the pixels round the apex are used too, and no pixel within 3 px of another structure's
   edge pixel. Beside a pad 4 px away the corners' mean went 0.060 -> 0.0036 px noise-free
   (as far as alone), 3 px 0.16 -> 0.011 (``python -m benchmarks.vision_corpus --only
   pads``). The apex is the intersection of the fitted lines.
   Under uneven light the light's gain is fitted too, planar or with a radial curvature
   (vignetting); on a textured surface the last round
   is weighted by the texture's covariance estimated from the residual
   (:mod:`vision.texture_noise`).

A point whose refinement fails (no two edge directions, parallel lines, a start more than
``MAX_MOVE`` px away) is returned unchanged; if only the photometric fit fails, or it moves
the apex more than 1 px, the start apex is returned.
"""

from __future__ import annotations

import numpy as np

from vision.corner_fit import CornerFit, fit_corner
from vision.errors import VisionInputError
from vision.lines import Line, LineFitError, intersect
from vision.preprocess import as_grey
from vision.zernike import check_points
from vision.zernike_candidates import edge_pixels, noise_sigma
from vision.zernike_corners import corner_lines

MAX_MOVE = 3.0  # px
DEFAULT_REACH = 40.0  # px
ON_LINE = 1.5  # px: an edge pixel this near a corner's line is one of its arms'
APEX_ZONE = 2.5  # px: edge pixels this near the apex belong to the corner's own rounding
SIGHT = 0.75  # px: a quadrant's pixel counts when its line of sight passes this clear of them
QUADRANT_MARGIN = 2.0  # px: a quadrant's pixels lie this far beyond both lines
SEED_REACHES = (24.0, 12.0, 8.0)  # px: the Zernike lines that start the fit, tried in turn


def _oriented(grey: np.ndarray, lines: tuple[Line, Line], apex: np.ndarray, reach: float,
              foreign: np.ndarray) -> tuple[tuple[float, float], tuple[float, float], bool] | None:
    """Normal angles and offsets with the normals into the odd (L) or the (+, +) (X)
    quadrant, and whether the four quadrants look like an X-junction; None if flat. Each
    quadrant's grey is taken over the pixels seen from the apex before any ``foreign`` edge
    pixel (:func:`_visible`), so a neighbouring pad does not pass for a bright quadrant."""
    h, w = grey.shape
    r = int(np.ceil(min(reach, 10.0)))
    x0, x1 = max(int(apex[0]) - r, 0), min(int(apex[0]) + r + 1, w)
    y0, y1 = max(int(apex[1]) - r, 0), min(int(apex[1]) + r + 1, h)
    ys, xs = np.mgrid[y0:y1, x0:x1]
    vals = grey[y0:y1, x0:x1].ravel()
    # a sight line within the box stays within r sqrt 2 of the apex: farther edges cannot block it
    blocking = foreign[np.hypot(*(foreign - apex).T) <= r * np.sqrt(2.0) + SIGHT]
    seen = _visible(np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64), apex,
                    blocking)
    u = [xs.ravel() * ln.normal[0] + ys.ravel() * ln.normal[1] - ln.rho for ln in lines]
    med = {}
    for s1 in (1, -1):
        for s2 in (1, -1):
            sel = (s1 * u[0] > QUADRANT_MARGIN) & (s2 * u[1] > QUADRANT_MARGIN) & seen
            if sel.sum() < 3:
                return None
            med[s1, s2] = float(np.median(vals[sel]))
    contrast = abs(med[1, 1] + med[-1, -1] - med[1, -1] - med[-1, 1]) / 2.0
    if contrast <= 1e-6:
        return None
    cross = abs(med[1, 1] - med[-1, -1]) + abs(med[1, -1] - med[-1, 1]) < 0.5 * contrast
    if cross:
        odd = (1, 1) if med[1, 1] > med[1, -1] else (1, -1)
    else:
        def oddness(q: tuple[int, int]) -> float:
            return abs(med[q] - np.median([v for k, v in med.items() if k != q]))
        odd = max(med, key=oddness)
    angles, rhos = [], []
    for ln, sign in zip(lines, odd, strict=True):
        nrm = ln.normal * sign
        angles.append(float(np.arctan2(nrm[1], nrm[0])))
        rhos.append(float(ln.rho * sign))
    return (angles[0], angles[1]), (rhos[0], rhos[1]), cross


def _visible(pixels: np.ndarray, apex: np.ndarray, foreign: np.ndarray) -> np.ndarray:
    """Per pixel (N, 2): whether the segment from ``apex`` to it passes farther than
    ``SIGHT`` px from every ``foreign`` edge pixel (M, 2)."""
    seen = np.ones(len(pixels), dtype=bool)
    if len(foreign) == 0:
        return seen
    d = pixels - apex  # (N, 2)
    f = foreign - apex  # (M, 2)
    length2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
    t = np.clip((d @ f.T) / length2[:, None], 0.0, 1.0)  # (N, M): nearest point's fraction
    gap2 = np.sum(f * f, axis=1)[None, :] - 2 * t * (d @ f.T) + t * t * length2[:, None]
    return ~np.any(gap2 <= SIGHT * SIGHT, axis=1)


def _seed_lines(grey: np.ndarray, p: np.ndarray, candidates: np.ndarray, reach: float
                ) -> tuple[tuple[Line, Line], np.ndarray] | None:
    """The Zernike edge lines of the corner near ``p`` and their intersection, from the
    longest seed reach whose lines meet within ``MAX_MOVE`` px of ``p``; None if none do."""
    for seed_reach in SEED_REACHES:  # shorter when other edges come near
        lines = corner_lines(grey, p, candidates, min(reach, seed_reach))
        if lines is None:
            continue
        try:
            apex = intersect(*lines)
        except LineFitError:
            continue
        if np.hypot(*(apex - p)) <= MAX_MOVE:
            return lines, apex
    return None


def _foreign_edges(candidates: np.ndarray, lines: tuple[Line, Line], apex: np.ndarray,
                   reach: float) -> np.ndarray:
    """The edge pixels within the fit's window that lie on neither line of the corner (more
    than ``ON_LINE`` px from both) nor round its apex (within ``APEX_ZONE`` px): the edges
    of other structures, a neighbouring pad's for one."""
    d_apex = np.hypot(*(candidates - apex).T)
    near = candidates[(d_apex <= reach + 8.0) & (d_apex > APEX_ZONE)]
    off = np.minimum(np.abs(lines[0].distance(near)), np.abs(lines[1].distance(near)))
    return near[off > ON_LINE]


def refine_intersections(
    image: np.ndarray, points: object, *, reach: float = DEFAULT_REACH
) -> np.ndarray:
    """Sub-pixel L-corners / X-junctions (N, 2) (x, y) px near pixel-level ``points`` (N, 2).

    ``points`` come from a corner detector (e.g. :func:`vision.harris_corners`) or a coarse
    locator, within ~2 px of the apex. ``reach`` (px, 8 ... 60, default 40) is the longest
    stretch of each arm, from the apex, that the fit uses; an arm that ends sooner (its edge
    stops, bends or meets another structure) is cut there. See the module docstring; a point
    that cannot be refined is returned unchanged. Raises :class:`vision.VisionInputError` for
    a bad image, points outside the image or nearer than 3 px to the border, or a bad
    ``reach``.
    """
    pts = np.asarray(points, dtype=np.float64)
    fits = fit_intersections(image, points, reach=reach)
    out = check_points(pts, as_grey(image).shape, 3).copy()
    for i, found in enumerate(fits):
        if found is not None:
            out[i] = found[0]
    return out


def fit_intersections(
    image: np.ndarray, points: object, *, reach: float = DEFAULT_REACH
) -> list[tuple[np.ndarray, CornerFit | None] | None]:
    """Per point of :func:`refine_intersections`: None (not refined), or (apex (2,) px, the
    wedge fit that gave it, or None when only the Zernike lines did). The fit's residual,
    blur and step tell a genuine blurred L-corner or X-junction from texture."""
    grey = as_grey(image)
    if not (isinstance(reach, int | float) and 8.0 <= float(reach) <= 60.0):
        raise VisionInputError(f"reach must be a number in [8, 60] px, got {reach!r}")
    pts = check_points(points, grey.shape, 3)
    out: list[tuple[np.ndarray, CornerFit | None] | None] = [None] * len(pts)
    candidates = edge_pixels(grey, margin=4)
    if len(candidates) == 0:
        return out
    noise = noise_sigma(grey)
    for i, p in enumerate(pts):
        seed = _seed_lines(grey, p, candidates, float(reach))
        if seed is None:
            continue
        lines, apex = seed
        out[i] = (apex, None)
        foreign = _foreign_edges(candidates, lines, apex, float(reach))
        start = _oriented(grey, lines, apex, float(reach), foreign)
        if start is None:
            continue
        fit = fit_corner(grey, start[0], start[1], start[2], float(reach), noise, foreign)
        if fit is not None and np.hypot(*(fit.apex - apex)) <= 1.0:
            out[i] = (fit.apex, fit)
    return out
