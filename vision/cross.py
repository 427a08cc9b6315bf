"""Substrate cross-mark locator: sub-pixel centre and angle of a "+" of two perpendicular bars.

Method:

1. Flatten the light: a white top-hat (bright cross) or black top-hat (dark cross) with a
   41 x 41 square removes illumination that varies slower than the bars (<= 16 px wide).
   ``polarity`` picks one of them or both.
2. Otsu threshold of the top-hat (and at least 5 noise sigmas), 2x2 opening, connected
   components. Each large component gets a coarse pose: orientation (mod 90 degrees) from the
   4th-harmonic mean of its gradient directions, centre at its centroid, arm lengths and bar
   widths from percentiles of its pixels in the rotated frame; score = intersection-over-union
   with the ideal cross of that pose. A frame, pads or text are separate components, or fail
   the checks below.
3. Sub-pixel: a blur-aware photometric fit of the four arms (:mod:`vision.cross_fit`: two
   blurred strips of fitted width, a light ramp, Huber weights), so thin (3 px) and thick
   strokes, a light gradient and clutter in the band are handled alike.
4. Checks: the fitted contrast has the candidate's polarity and is >= 6 robust noise sigmas,
   each of the four arms is present along its centre line (``MIN_ARM_SUPPORT``; an L, a T, a
   bar or a square fails), the widths are plausible. The best-scoring candidate that passes is
   the cross; none -> None.

A taught mark (:class:`CrossModel`, ``CrossModel.from_template(image)``) also fixes the
polarity, the stroke widths and arm lengths (within ``CrossModel.tolerance``).

Conventions: (x, y) px with pixel (0, 0)'s centre at (0.0, 0.0), y down; ``angle`` in degrees,
counter-clockwise on screen, of the bar directions, reported in (-45, 45] (a "+" repeats every
90 degrees).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from vision.cross_fit import CrossFit, CrossFitError, fit_cross
from vision.errors import VisionInputError
from vision.preprocess import as_grey, to_uint8
from vision.zernike import estimate_edges
from vision.zernike_candidates import edge_pixels, noise_sigma

HAT_SIZE = 41  # px, > 2.5 x the widest bar
MIN_AREA = 150  # px
MIN_SCORE = 0.45  # coarse IoU; the fit's checks do the rest
CORNER_CLEARANCE = 5.0  # px: edge points this close (along the edge) to a bar corner are unused
MIN_ARM_SUPPORT = 0.4  # fraction of an arm's centre line that must show the mark's contrast
MAX_CANDIDATES = 8
Polarity = Literal["either", "bright", "dark"]


class CrossMarkError(ValueError):
    """Internal: a candidate region cannot be fitted as a cross (never escapes this module)."""


@dataclass(frozen=True)
class CrossMark:
    """A located cross: centre (x, y) px, angle deg in (-45, 45], shape score in [0, 1]."""

    x: float
    y: float
    angle: float
    score: float


@dataclass(frozen=True)
class _Coarse:
    theta: float  # rad, image axes: direction of bar "u"
    centre: np.ndarray
    half_len: np.ndarray  # (2,) half lengths of the u and v bars
    half_width: np.ndarray  # (2,) half widths of the u and v bars
    score: float
    mask: np.ndarray
    bright: bool = True


def _frames(theta: float) -> tuple[np.ndarray, np.ndarray]:
    return np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])


def _cross_polygons(c: _Coarse) -> list[np.ndarray]:
    eu, ev = _frames(c.theta)
    polys = []
    for along, across, hl, hw in ((eu, ev, c.half_len[0], c.half_width[0]),
                                  (ev, eu, c.half_len[1], c.half_width[1])):
        corners = [c.centre + sa * hl * along + sb * hw * across
                   for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        polys.append(np.array(corners))
    return polys


def _coarse(hat: np.ndarray, region: np.ndarray) -> _Coarse | None:
    ys, xs = np.nonzero(region)
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    gx = cv2.Sobel(hat, cv2.CV_64F, 1, 0, ksize=3)
    gy = cv2.Sobel(hat, cv2.CV_64F, 0, 1, ksize=3)
    square = np.ones((3, 3), np.uint8)
    band = cv2.dilate(region, square) > cv2.erode(region, square)
    by, bx = np.nonzero(band)
    g2 = gx[by, bx] ** 2 + gy[by, bx] ** 2
    phi = np.arctan2(gy[by, bx], gx[by, bx])
    theta = float(np.angle(np.sum(g2 * np.exp(4j * phi))) / 4.0)
    eu, ev = _frames(theta)
    centre = pts.mean(axis=0)
    for _ in range(2):  # centre on the bars' centre lines (robust to a damaged arm)
        u, v = (pts - centre) @ eu, (pts - centre) @ ev
        reach = np.percentile(np.abs(np.concatenate([u, v])), 99.5)
        on_u, on_v = np.abs(u) > 0.4 * reach, np.abs(v) > 0.4 * reach
        if on_u.sum() < 10 or on_v.sum() < 10:
            break
        centre = centre + float(np.median(u[on_v])) * eu + float(np.median(v[on_u])) * ev
    u, v = (pts - centre) @ eu, (pts - centre) @ ev
    half_len = np.array([np.percentile(np.abs(u), 99.5), np.percentile(np.abs(v), 99.5)])
    if min(half_len) < 8:
        return None
    arm_u = np.abs(u) > 0.5 * half_len[0]
    arm_v = np.abs(v) > 0.5 * half_len[1]
    if arm_u.sum() < 10 or arm_v.sum() < 10:
        return None
    half_width = np.array([np.percentile(np.abs(v[arm_u]), 98),
                           np.percentile(np.abs(u[arm_v]), 98)]) + 0.5
    shape = _Coarse(theta, centre, half_len + 0.5, half_width, 0.0, region)
    ideal = np.zeros(region.shape, np.uint8)
    for poly in _cross_polygons(shape):
        cv2.fillPoly(ideal, [np.rint(poly).astype(np.int32)], 1)
    inter = np.logical_and(ideal > 0, region > 0).sum()
    union = np.logical_or(ideal > 0, region > 0).sum()
    score = float(inter / max(union, 1))
    return _Coarse(theta, centre, half_len + 0.5, half_width, score, region)


def _candidates(grey: np.ndarray, sigma: float, polarity: Polarity = "either") -> list[_Coarse]:
    img8 = to_uint8(grey)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (HAT_SIZE, HAT_SIZE))
    found: list[_Coarse] = []
    ops = {"either": (cv2.MORPH_TOPHAT, cv2.MORPH_BLACKHAT), "bright": (cv2.MORPH_TOPHAT,),
           "dark": (cv2.MORPH_BLACKHAT,)}[polarity]
    for op in ops:
        hat = cv2.morphologyEx(img8, op, kernel).astype(np.float64)
        if hat.max() <= 0:
            continue
        otsu, _ = cv2.threshold(to_uint8(hat), 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        level = max(float(otsu), 5.0 * sigma, 4.0)
        mask = cv2.morphologyEx((hat > level).astype(np.uint8), cv2.MORPH_OPEN,
                                np.ones((2, 2), np.uint8))
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
        for i in range(1, count):
            if stats[i, cv2.CC_STAT_AREA] < MIN_AREA:
                continue
            coarse = _coarse(hat, (labels == i).astype(np.uint8))
            if coarse is not None and coarse.score >= MIN_SCORE:
                found.append(_Coarse(coarse.theta, coarse.centre, coarse.half_len,
                                     coarse.half_width, coarse.score, coarse.mask,
                                     op == cv2.MORPH_TOPHAT))
    return sorted(found, key=lambda c: -c.score)


def _edge_groups(
    points: np.ndarray, normals: np.ndarray, c: _Coarse
) -> tuple[np.ndarray, np.ndarray]:
    """Label (N,) in {-1: unused, 0/1: u-bar edges at -/+ v, 2/3: v-bar edges at -/+ u}."""
    eu, ev = _frames(c.theta)
    u, v = (points - c.centre) @ eu, (points - c.centre) @ ev
    nu = np.cos(normals) * eu[0] + np.sin(normals) * eu[1]
    nv = np.cos(normals) * ev[0] + np.sin(normals) * ev[1]
    label = np.full(len(points), -1)
    hw, hl = c.half_width, c.half_len
    tol = 2.5
    on_u_bar = (np.abs(nv) > 0.94) & (np.abs(np.abs(v) - hw[0]) < tol)
    on_u_bar &= (np.abs(u) > hw[1] + CORNER_CLEARANCE) & (np.abs(u) < hl[0] - CORNER_CLEARANCE)
    on_v_bar = (np.abs(nu) > 0.94) & (np.abs(np.abs(u) - hw[1]) < tol)
    on_v_bar &= (np.abs(v) > hw[0] + CORNER_CLEARANCE) & (np.abs(v) < hl[1] - CORNER_CLEARANCE)
    label[on_u_bar] = np.where(v[on_u_bar] > 0, 1, 0)
    label[on_v_bar] = np.where(u[on_v_bar] > 0, 3, 2)
    return label, np.stack([u, v], axis=1)


def _fit(points: np.ndarray, label: np.ndarray, c: _Coarse) -> tuple[float, np.ndarray, float]:
    """Common angle, centre, rms (px) of the four bar edge lines (Gauss-Newton, 6 steps)."""
    use = label >= 0
    pts, lab = points[use], label[use]
    if any(np.sum(lab == g) < 5 for g in range(4)):
        raise CrossMarkError("too few edge points on a bar edge")
    theta = c.theta
    offsets = np.zeros(4)
    origin = c.centre
    for _ in range(6):
        eu, ev = _frames(theta)
        d = pts - origin
        u, v = d @ eu, d @ ev
        coord = np.where(lab < 2, v, u)  # v for u-bar edges, u for v-bar edges
        # d(v)/d(theta) = -u, d(u)/d(theta) = v
        dcoord = np.where(lab < 2, -u, v)
        jac = np.zeros((len(pts), 5))
        jac[:, 0] = dcoord
        jac[np.arange(len(pts)), 1 + lab] = -1.0
        resid = coord - offsets[lab]
        step, *_ = np.linalg.lstsq(jac, -resid, rcond=None)
        theta += float(step[0])
        offsets = offsets + step[1:]
        if abs(step[0]) < 1e-10 and np.all(np.abs(step[1:]) < 1e-8):
            break
    eu, ev = _frames(theta)
    d = pts - origin
    resid = np.where(lab < 2, d @ ev, d @ eu) - offsets[lab]
    centre = origin + 0.5 * (offsets[2] + offsets[3]) * eu + 0.5 * (offsets[0] + offsets[1]) * ev
    return theta, centre, float(np.sqrt(np.mean(resid**2)))


def _refine(grey: np.ndarray, c: _Coarse) -> tuple[float, np.ndarray]:
    kernel = np.ones((7, 7), np.uint8)
    band = cv2.dilate(c.mask, kernel) > cv2.erode(c.mask, kernel)
    px = edge_pixels(grey, margin=5, relative=0.2, mask=band)
    if len(px) < 20:
        raise CrossMarkError("too few edge pixels")
    est = estimate_edges(grey, px, "zernike7")
    ok = (est.step > 0) & (np.hypot(*(est.points - px).T) < 1.5)
    points, normals = est.points[ok], est.normal[ok]
    coarse = c
    theta, centre = c.theta, c.centre
    for _ in range(2):  # second pass re-classifies with the refined pose
        label, _ = _edge_groups(points, normals, coarse)
        theta, centre, rms = _fit(points, label, coarse)
        resid_gate = max(4.0 * rms, 0.3)
        keep = np.ones(len(points), bool)
        eu, ev = _frames(theta)
        d = points - centre
        u, v = d @ eu, d @ ev
        for g, coord in ((0, v), (1, v), (2, u), (3, u)):
            sel = label == g
            if sel.any():
                med = np.median(coord[sel])
                keep[sel] = np.abs(coord[sel] - med) < resid_gate
        points, normals = points[keep], normals[keep]
        coarse = _Coarse(theta, centre, c.half_len, c.half_width, c.score, c.mask)
    return theta, centre


def _wrap_quarter_deg(a: float) -> float:
    a = (a + 45.0) % 90.0 - 45.0
    return a + 90.0 if a <= -45.0 else a


def _accept(fit: CrossFit, c: _Coarse) -> bool:
    if (fit.contrast > 0) != c.bright:
        return False
    if abs(fit.contrast) < max(6.0 * fit.sigma, 8.0):
        return False
    if min(fit.arm_support) < MIN_ARM_SUPPORT:
        return False
    return bool(min(fit.half_width) >= 0.5 and max(fit.half_width) <= 0.3 * min(c.half_len) + 2)


@dataclass(frozen=True)
class _Found:
    mark: CrossMark
    fit: CrossFit
    half_len: tuple[float, float]


def _locate(grey: np.ndarray, polarity: Polarity, keep: object = None) -> _Found | None:
    if min(grey.shape) < 32:
        return None
    sigma = noise_sigma(grey)
    for coarse in _candidates(grey, sigma, polarity)[:MAX_CANDIDATES]:
        hl = (float(coarse.half_len[0]), float(coarse.half_len[1]))
        try:
            fit = fit_cross(grey, coarse.centre, coarse.theta,
                            (float(coarse.half_width[0]), float(coarse.half_width[1])), hl)
        except (CrossFitError, np.linalg.LinAlgError):
            continue
        if not _accept(fit, coarse):
            continue
        if callable(keep) and not keep(fit, hl):
            continue
        angle = _wrap_quarter_deg(-float(np.degrees(fit.theta)))
        mark = CrossMark(x=fit.x, y=fit.y, angle=angle, score=coarse.score)
        return _Found(mark, fit, hl)
    return None


def _check_polarity(polarity: object) -> Polarity:
    if polarity not in ("either", "bright", "dark"):
        raise VisionInputError(
            f"polarity must be 'either', 'bright' or 'dark', got {polarity!r}")
    return polarity


def locate_cross(image: np.ndarray, *, polarity: Polarity = "either") -> CrossMark | None:
    """Find the cross mark in a grey image; None when there is none (e.g. a blank frame).

    ``polarity``: ``"either"`` (default; bright-on-dark and dark-on-bright crosses), or only
    ``"bright"`` / ``"dark"`` ones. See the module docstring.
    """
    grey = as_grey(image)
    found = _locate(grey, _check_polarity(polarity))
    return None if found is None else found.mark


class CrossModel:
    """A taught cross mark: its polarity, stroke half widths and arm half lengths (px).

    ``CrossModel.from_template(image)`` teaches it from an image of the mark (any pose);
    :meth:`find` then accepts only crosses of that polarity whose fitted widths and arm
    lengths are within ``tolerance`` (relative, default 0.35) of the taught ones. Without a
    template, :func:`locate_cross` is the generic locator.
    """

    def __init__(self, polarity: Literal["bright", "dark"], half_width: tuple[float, float],
                 half_len: tuple[float, float], tolerance: float = 0.35) -> None:
        if not 0.0 < tolerance < 1.0:
            raise VisionInputError(f"tolerance must be in (0, 1), got {tolerance!r}")
        self.polarity: Literal["bright", "dark"] = polarity
        self.half_width = (float(min(half_width)), float(max(half_width)))
        self.half_len = (float(min(half_len)), float(max(half_len)))
        self.tolerance = float(tolerance)

    @classmethod
    def from_template(cls, image: np.ndarray, tolerance: float = 0.35) -> CrossModel:
        """Teach from an image showing the mark; :class:`vision.VisionInputError` if none."""
        found = _locate(as_grey(image, "template"), "either")
        if found is None:
            raise VisionInputError("template shows no cross mark to teach")
        pol: Literal["bright", "dark"] = "bright" if found.fit.contrast > 0 else "dark"
        return cls(pol, found.fit.half_width, found.half_len, tolerance)

    def _matches(self, fit: CrossFit, half_len: tuple[float, float]) -> bool:
        t = self.tolerance
        w = sorted(fit.half_width)
        ln = sorted(half_len)
        ok_w = all(abs(a - b) <= t * b + 0.5 for a, b in zip(w, self.half_width, strict=True))
        ok_l = all(abs(a - b) <= t * b + 2.0 for a, b in zip(ln, self.half_len, strict=True))
        return ok_w and ok_l

    def find(self, image: np.ndarray) -> CrossMark | None:
        """The taught cross in ``image``, or None."""
        found = _locate(as_grey(image), self.polarity, self._matches)
        return None if found is None else found.mark
