"""Sub-pixel locator for one bright disc on a darker background (the nozzle tip seen from below).

Method:

1. Otsu threshold (first of the bright class, for a bright tip inside a grey nozzle body, then
   of the whole image), largest compact bright component -> coarse centre and radius; a blob
   that touches the image border, is not compact, is out of the radius range, or has too
   little contrast gives ``None``.
2. Sub-pixel edge points on ``n`` rays from the centre: each ray's profile is sampled bilinearly
   across the boundary, and the edge is placed where the area between the profile and its outer
   level equals a step's (``s_edge = s0 + integral (p - outer) / (inner - outer) ds``). For a
   straight edge this is exact under any symmetric blur; it averages noise over the window.
3. Geometric circle fit (:func:`vision.calibration.fit_circle`) with outlier rejection, then
   one more pass with rays from the refined centre.
4. A blur-aware photometric fit of the whole boundary annulus (:mod:`vision.disc_fit`) from
   that estimate; if it fails, the step-3 circle is returned.

Pixel convention: pixel (0, 0)'s centre is (0.0, 0.0), x right, y down.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from vision._inputs import grey_image
from vision.calibration import fit_circle
from vision.disc_fit import fit_disc

#: below this contrast (grey levels) between disc and background there is no disc
MIN_CONTRAST = 20.0
#: smallest accepted disc radius, px
MIN_RADIUS_PX = 4.0


def _edge_points(
    image: np.ndarray, centre: np.ndarray, radius: float, n_rays: int
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel boundary points (M, 2) and a per-ray validity mask (n_rays,)."""
    half = max(4.0, 0.25 * radius)
    step = 0.25
    s = np.arange(radius - half, radius + half + step / 2, step)
    t = np.linspace(0.0, 2.0 * np.pi, n_rays, endpoint=False)
    dirs = np.stack([np.cos(t), np.sin(t)], axis=1)
    map_x = (centre[0] + dirs[:, 0:1] * s[None, :]).astype(np.float32)
    map_y = (centre[1] + dirs[:, 1:2] * s[None, :]).astype(np.float32)
    h, w = image.shape
    inside = (
        (map_x.min(axis=1) >= 0) & (map_y.min(axis=1) >= 0)
        & (map_x.max(axis=1) <= w - 1) & (map_y.max(axis=1) <= h - 1)
    )
    prof = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    prof = prof.astype(np.float64)
    k = max(2, len(s) // 6)
    inner = np.median(prof[:, :k], axis=1)
    outer = np.median(prof[:, -k:], axis=1)
    contrast = inner - outer
    ok = inside & (contrast > 0.5 * MIN_CONTRAST)
    frac = (prof - outer[:, None]) / np.where(contrast > 0, contrast, 1.0)[:, None]
    # trapezoid integral of the normalised profile from s[0] to s[-1]
    area = step * (np.sum(frac, axis=1) - 0.5 * (frac[:, 0] + frac[:, -1]))
    s_edge = s[0] + area
    ok &= (s_edge > s[0] + 1.0) & (s_edge < s[-1] - 1.0)
    pts = centre + dirs * s_edge[:, None]
    return pts, ok


def _thresholds(img: np.ndarray) -> list[float]:
    """Candidate thresholds, brightest first: Otsu of the bright class, then Otsu of all.

    The two-level split finds a bright tip inside a less bright nozzle body on a dark sky.
    """
    t1, _ = cv2.threshold(img, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    out = [float(t1)]
    upper = img[img > t1]
    if upper.size > 16:
        t2, _ = cv2.threshold(upper.reshape(1, -1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        hi, mid = upper[upper > t2], upper[upper <= t2]
        if hi.size and mid.size and float(hi.mean()) - float(mid.mean()) >= MIN_CONTRAST:
            out.insert(0, float(t2))
    return out


def _blob(
    img: np.ndarray, threshold: float, min_r: float, max_r: float
) -> tuple[np.ndarray, float] | None:
    """Coarse centre and radius of the largest compact blob above ``threshold``, or None."""
    h, w = img.shape
    mask = (img > threshold).astype(np.uint8)
    bright, dark = img[mask > 0], img[mask == 0]
    if bright.size == 0 or dark.size == 0:
        return None
    if float(np.median(bright)) - float(np.median(dark)) < MIN_CONTRAST:
        return None
    _count, _labels, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8)
    order = 1 + np.argsort(-stats[1:, cv2.CC_STAT_AREA])
    for label in order[:3]:
        x0, y0, bw, bh, area = (int(v) for v in stats[label])
        radius = math.sqrt(area / math.pi)
        if not min_r <= radius <= max_r:
            continue
        if x0 <= 0 or y0 <= 0 or x0 + bw >= w or y0 + bh >= h:
            continue
        if abs(bw - bh) > 0.2 * max(bw, bh) + 2 or not 0.6 <= area / (bw * bh) <= 0.95:
            continue
        return np.asarray(centroids[label], dtype=np.float64), radius
    return None


def locate_disc(
    image: np.ndarray,
    n_rays: int = 180,
    min_radius_px: float | None = None,
    max_radius_px: float | None = None,
) -> tuple[float, float, float] | None:
    """Centre (x, y) and radius r (px) of the brightest disc in ``image``, or ``None``.

    ``image`` is a 2-D uint8 array. ``None`` means no trustworthy disc: too little contrast, the
    blob touches the border, is not compact, its radius is outside ``min_radius_px`` (default
    4 px) .. ``max_radius_px``, or its boundary does not fit a circle to within a pixel.
    """
    img = grey_image(image, "image")
    min_r = MIN_RADIUS_PX if min_radius_px is None else max(float(min_radius_px), 1.0)
    max_r = math.inf if max_radius_px is None else float(max_radius_px)
    blob = None
    for threshold in _thresholds(img):
        blob = _blob(img, threshold, min_r, max_r)
        if blob is not None:
            break
    if blob is None:
        return None
    centre, radius = blob
    fimg = img.astype(np.float32)
    for _ in range(2):
        pts, ok = _edge_points(fimg, centre, radius, n_rays)
        if np.count_nonzero(ok) < max(8, n_rays // 2):
            return None
        pts = pts[ok]
        cx, cy, r, res = fit_circle(pts)
        keep = np.abs(res) < max(3.0 * 1.4826 * float(np.median(np.abs(res))), 0.05)
        if np.count_nonzero(keep) < 8:
            return None
        cx, cy, r, res = fit_circle(pts[keep])
        if float(np.sqrt(np.mean(res**2))) > 1.0:
            return None
        centre, radius = np.array([cx, cy]), r
    fitted = fit_disc(fimg, (float(centre[0]), float(centre[1])), float(radius))
    if fitted is not None:
        return fitted
    return float(centre[0]), float(centre[1]), float(radius)
