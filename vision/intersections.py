"""Sub-pixel L-corners and X-junctions: the public ``vision.refine_intersections``.

1. Start: the line method of :mod:`vision.zernike_corners` (improved-Zernike edge points on
   the two edges leaving the corner, ``MIN_DIST`` ... ``reach`` px from it, two orientation
   groups, one least-squares line each).
2. Each line is then refit photometrically on every pixel of its band (within
   ``BAND`` px of the line, ``MIN_DIST`` ... ``reach`` px from the apex along it, and more than
   ``BAND`` px from the other line): a blurred step ``b + k Phi((n . p - rho) / s)`` with its
   own blur ``s``, by Gauss-Newton on (angle, rho, s, b, k). Using all band pixels instead
   of one 7 x 7 window per edge point brings the line's noise error close to its Cramer-Rao
   bound, and the blurred step model has no phase-dependent pixel bias.
3. The apex is the intersection of the two refined lines. For an X-junction each line runs on
   both sides of the apex and both halves are used.

A point whose refinement fails (no two edge directions, parallel lines, a fit moving more than
``MAX_MOVE`` px) is returned unchanged.
"""

from __future__ import annotations

import numpy as np

from vision.cross_fit import _cdf, _phi
from vision.errors import VisionInputError
from vision.lines import Line, LineFitError, intersect
from vision.preprocess import as_grey
from vision.zernike import check_points
from vision.zernike_candidates import edge_pixels
from vision.zernike_corners import corner_lines

MIN_DIST = 5.5  # px from the apex: nearer, the two edges share the blur
BAND = 3.5  # px half width of a line's band
MAX_MOVE = 3.0  # px
DEFAULT_REACH = 24.0  # px


def _refit_line(grey: np.ndarray, line: Line, other: Line, apex: np.ndarray, reach: float
                ) -> Line | None:
    h, w = grey.shape
    r = int(np.ceil(reach + BAND))
    x0, x1 = max(int(apex[0]) - r, 0), min(int(apex[0]) + r + 1, w)
    y0, y1 = max(int(apex[1]) - r, 0), min(int(apex[1]) + r + 1, h)
    ys, xs = np.mgrid[y0:y1, x0:x1]
    px, py = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    vals = grey[y0:y1, x0:x1].ravel()
    t_dir = line.direction
    along = (px - apex[0]) * t_dir[0] + (py - apex[1]) * t_dir[1]
    d_other = np.abs(px * other.normal[0] + py * other.normal[1] - other.rho)
    near = np.abs(along) <= reach
    near &= np.hypot(px - apex[0], py - apex[1]) >= MIN_DIST
    near &= d_other > BAND + 1.0
    ang = float(np.arctan2(line.normal[1], line.normal[0]))
    rho = float(line.rho)
    d = px * np.cos(ang) + py * np.sin(ang) - rho
    sel = near & (np.abs(d) < BAND)
    if sel.sum() < 20:
        return None
    px, py, vals = px[sel], py[sel], vals[sel]
    d = d[sel]
    hi, lo = vals[d > 1.5], vals[d < -1.5]
    if len(hi) < 3 or len(lo) < 3:
        return None
    b, k, s = float(np.median(lo)), float(np.median(hi) - np.median(lo)), 1.0
    mx, my = float(apex[0]), float(apex[1])
    for _ in range(12):
        c, sn = np.cos(ang), np.sin(ang)
        d = px * c + py * sn - rho
        z = d / s
        f = _cdf(z)
        g = _phi(z)
        r_ = vals - (b + k * f)
        jac = np.column_stack([
            k * g / s * ((px - mx) * -sn + (py - my) * c),  # angle about the apex
            -k * g / s,                                       # rho
            -k * g * z / s,                                   # s
            np.ones_like(d),
            f,
        ])
        a = jac.T @ jac
        try:
            step = np.linalg.solve(a + 1e-9 * np.diag(np.diag(a) + 1e-12), jac.T @ r_)
        except np.linalg.LinAlgError:
            return None
        # rotating about the apex: rho changes with the angle
        new_ang = ang + float(np.clip(step[0], -0.05, 0.05))
        rho_apex = mx * np.cos(ang) + my * np.sin(ang) - rho  # apex's distance to the line
        rho = mx * np.cos(new_ang) + my * np.sin(new_ang) - rho_apex + float(
            np.clip(step[1], -0.5, 0.5))
        ang = new_ang
        s = float(np.clip(s + step[2], 0.3, 5.0))
        b, k = b + float(step[3]), k + float(step[4])
        if abs(step[0]) < 1e-7 and abs(step[1]) < 1e-6:
            break
    normal = np.array([np.cos(ang), np.sin(ang)])
    return Line(normal=normal, rho=float(rho), centroid=apex.copy(), rms=0.0, count=len(vals))


def refine_intersections(
    image: np.ndarray, points: object, *, reach: float = DEFAULT_REACH
) -> np.ndarray:
    """Sub-pixel L-corners / X-junctions (N, 2) (x, y) px near pixel-level ``points`` (N, 2).

    ``points`` come from a corner detector (e.g. :func:`vision.harris_corners`) or a coarse
    locator, within ~2 px of the apex. ``reach`` (px, 8 ... 60, default 24) is how far along
    each edge the lines are fitted: as long as the edges run straight and no other edge comes
    within ``BAND`` px of them. See the module docstring; a point that cannot be refined is
    returned unchanged. Raises :class:`vision.VisionInputError` for a bad image, points
    outside the image or nearer than 3 px to the border, or a bad ``reach``.
    """
    grey = as_grey(image)
    if not (isinstance(reach, int | float) and 8.0 <= float(reach) <= 60.0):
        raise VisionInputError(f"reach must be a number in [8, 60] px, got {reach!r}")
    pts = check_points(points, grey.shape, 3)
    out = pts.copy()
    candidates = edge_pixels(grey, margin=4)
    if len(candidates) == 0:
        return out
    for i, p in enumerate(pts):
        lines = corner_lines(grey, p, candidates, float(reach))
        if lines is None:
            continue
        try:
            apex = intersect(*lines)
        except LineFitError:
            continue
        if np.hypot(*(apex - p)) > MAX_MOVE:
            continue
        a = _refit_line(grey, lines[0], lines[1], apex, float(reach))
        b = _refit_line(grey, lines[1], lines[0], apex, float(reach))
        if a is None or b is None:
            out[i] = apex
            continue
        try:
            found = intersect(a, b)
        except LineFitError:
            out[i] = apex
            continue
        out[i] = found if np.hypot(*(found - apex)) <= 1.0 else apex
    return out
