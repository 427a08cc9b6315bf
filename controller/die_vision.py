"""The die model of a job: taught template, locating dies in a top-camera frame, ink check.

Teaching: the square outline of a reference die gives its absolute centre and angle (mod 90)
without any model (Otsu threshold, outer contour, polygon moments for the centre, a line fit
per side for the angle). The die is then cut out upright around its centre: that crop is the
LI-GHT template, whose origin is the die centre and whose angle 0 is "edges along the image
axes". Because the die pattern (pads + mark) is asymmetric, LI-GHT then gives a unique angle.

Ink check (choice and why): an ink dot is a *dark blob inside the die area* that a good die
does not have. We warp the frame into the template's frame at the located pose, match the gain
(median ratio), and threshold "template minus frame" (darker than the good die by more than
``ink_delta`` grey levels) inside the die, inset by a margin. A morphological opening removes
the one- or two-pixel seams that sub-pixel misalignment leaves along pad edges, and a blob of at
least ``ink_min_area_px`` pixels flags the die. This is independent of the LI-GHT score, which an
ink dot lowers only a little (the outline and pads still vote) and which noise and light move
just as much, so a score threshold could not tell an inked die from a noisy good one.

Pixel convention as in ``vision``: pixel (0, 0)'s centre is (0, 0), x right, y down, angles
counter-clockwise on screen.
"""

from __future__ import annotations

import math
import statistics
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

import vision
from controller.angles import fold90

#: placed dies whose (LI-GHT - outline) angle :meth:`DieModel.placed_angle` keeps
PLACED_OFFSETS_KEPT = 200


class TemplateZero:
    """The median of the last ``PLACED_OFFSETS_KEPT`` (LI-GHT - outline) angle offsets (deg)
    of placed dies: the die template's angle zero as the outlines show it. Thread-safe (the
    post-place verify that feeds it runs deferred)."""

    def __init__(self) -> None:
        self._offsets: deque[float] = deque(maxlen=PLACED_OFFSETS_KEPT)
        self._lock = threading.Lock()

    def observe(self, offset_deg: float) -> None:
        """One die's LI-GHT angle (before the mapping's bias) less its outline angle, deg."""
        with self._lock:
            self._offsets.append(float(offset_deg))

    def value(self) -> float | None:
        """The median offset (deg); None before any die was observed."""
        with self._lock:
            return statistics.median(self._offsets) if self._offsets else None


class TeachError(ValueError):
    """No die outline of the expected size near the expected point of the teach frame."""


@dataclass(frozen=True)
class DieSighting:
    """A located die in one frame: pixel pose, LI-GHT score and the ink verdict."""

    u: float
    v: float
    angle: float  # image degrees, CCW on screen
    score: float
    inked: bool


def square_pose(
    image: np.ndarray, size_px: float, near: tuple[float, float] | None = None
) -> tuple[float, float, float]:
    """Centre (u, v) px and angle (deg, CCW on screen, in (-45, 45]) of a square die outline.

    ``size_px`` is the die's side in pixels (within 25 %); ``near`` the expected centre
    (default the image centre). A rough outline (Otsu threshold, outer contour, minimum-area
    rectangle) is refined on sub-pixel edges: grey profiles across the middle half of each side
    (bilinear samples), the half-level crossing on each, one line fitted per side. The angle is
    the mean of the four sides' (mod 90), the centre the mean of the two mid-lines' crossing.
    Raises TeachError if no such outline is there.
    """
    img = _as_gray(image)
    h, w = img.shape
    cx0, cy0 = near if near is not None else ((w - 1) / 2.0, (h - 1) / 2.0)
    blurred = cv2.GaussianBlur(img, (5, 5), 1.0)
    _, binary = cv2.threshold(blurred, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    want = size_px * size_px
    best: tuple[float, np.ndarray] | None = None
    for mask in (binary, 255 - binary):
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        for contour in contours:
            area = cv2.contourArea(contour)
            if not 0.56 * want <= area <= 1.56 * want:
                continue
            m = cv2.moments(contour)
            u, v = m["m10"] / m["m00"], m["m01"] / m["m00"]
            dist = math.hypot(u - cx0, v - cy0)
            if dist < 0.5 * size_px and (best is None or dist < best[0]):
                best = (dist, contour)
    if best is None:
        raise TeachError(
            f"no square die outline of about {size_px:.0f} px near ({cx0:.0f}, {cy0:.0f}) px"
        )
    (rcx, rcy), (rw, rh), ra = cv2.minAreaRect(best[1].reshape(-1, 2).astype(np.float32))
    return _refine_square(img.astype(np.float32), (rcx, rcy), 0.25 * (rw + rh), ra)


def _refine_square(
    img: np.ndarray, centre: tuple[float, float], half: float, angle_deg: float
) -> tuple[float, float, float]:
    a = math.radians(angle_deg)
    ex = np.array([math.cos(a), math.sin(a)])  # image direction of the rectangle's first side
    ey = np.array([-math.sin(a), math.cos(a)])
    c = np.array(centre, dtype=np.float64)
    reach = 8.0
    offsets = np.linspace(-reach, reach, 33)  # along the normal, px
    along = np.linspace(-0.5 * half, 0.5 * half, max(16, int(half)))
    lines: list[tuple[np.ndarray, np.ndarray]] = []  # (point on line, unit direction)
    for normal, tangent in ((ex, ey), (-ex, ey), (ey, ex), (-ey, ex)):
        base = c + normal * half
        pts = (base[None, None, :] + along[:, None, None] * tangent[None, None, :]
               + offsets[None, :, None] * normal[None, None, :])
        mx = pts[..., 0].astype(np.float32)
        my = pts[..., 1].astype(np.float32)
        prof = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        inside = np.median(prof[:, :4])
        outside = np.median(prof[:, -4:])
        level = 0.5 * (inside + outside)
        sign = 1.0 if outside > inside else -1.0
        edge: list[np.ndarray] = []
        for i in range(prof.shape[0]):
            p = sign * (prof[i] - level)
            idx = np.nonzero((p[:-1] < 0) & (p[1:] >= 0))[0]
            if len(idx) != 1:
                continue
            k = int(idx[0])
            t = p[k] / (p[k] - p[k + 1])
            off = offsets[k] + t * (offsets[k + 1] - offsets[k])
            edge.append(base + along[i] * tangent + off * normal)
        if len(edge) < 8:
            raise TeachError("die outline: too few sub-pixel edge points on a side")
        e = np.array(edge)
        mean = e.mean(axis=0)
        _, _, vt = np.linalg.svd(e - mean)
        d = vt[0] if float(vt[0] @ tangent) >= 0 else -vt[0]
        lines.append(_fit_edge(img, mean, d, 0.7 * half))
    # angle: each side's direction, folded mod 90 (x4 circular mean)
    s4 = c4 = 0.0
    for _, d in lines:
        ang = math.atan2(-float(d[1]), float(d[0]))  # CCW on screen (y down)
        s4 += math.sin(4.0 * ang)
        c4 += math.cos(4.0 * ang)
    angle = fold90(math.degrees(math.atan2(s4, c4)) / 4.0)
    # centre: the two mid-lines (between opposite sides) cross at the die centre
    mid1 = 0.5 * (lines[0][0] + lines[1][0]), lines[0][1] + lines[1][1]
    mid2 = 0.5 * (lines[2][0] + lines[3][0]), lines[2][1] + lines[3][1]
    a_mat = np.array([mid1[1], -mid2[1]]).T
    t12 = np.linalg.solve(a_mat, mid2[0] - mid1[0])
    u, v = mid1[0] + t12[0] * mid1[1]
    return float(u), float(v), angle


LEVEL_NOISE = 4.0  # a plateau row this many noise sigmas off the level is not on it


def _fit_edge(
    img: np.ndarray, point: np.ndarray, direction: np.ndarray, half_len: float,
    reach: float = 3.0, passes: int = 3,
) -> tuple[np.ndarray, np.ndarray]:
    """A straight edge through ``point`` along ``direction`` refined by area integration.

    Each pixel row (columns for an edge nearer the horizontal) crossing the edge within
    ``half_len`` px of ``point`` is integrated over a window of +-``reach`` px centred on the
    current line: with the two grey levels known (the plateaus just beyond the window, fitted
    linearly along the edge, :func:`_level_along`), the normalised area on the first side is the
    distance from the window's start to the edge. That is exact for any symmetric or asymmetric
    blur that keeps the light (optics, motion, the pixel box), so the edge is not pulled towards
    pixel centres by an amount depending on its sub-pixel phase. Such a pull (a level crossing
    on interpolated samples, or a blurred-step model fitted to pixels) barely changes along a
    side a few tenths of a degree off the pixel axes, so it turns the side: 0.05-0.1 deg on a
    180 px die (the theta error of issue 11). A line is fitted to the row positions, the windows
    re-centred on it, ``passes`` times. Returns (point on the line, unit direction). Raises
    TeachError where fewer than 8 rows are usable (the side too short, its windows off the
    image, its plateaus not one level), rather than return the rough start.
    """
    t0 = direction / float(np.hypot(*direction))
    if abs(t0[0]) > abs(t0[1]):  # nearer the horizontal: the same on the transposed image
        p, d = _fit_edge(img.T, point[::-1].copy(), t0[::-1].copy(), half_len, reach, passes)
        return p[::-1].copy(), d[::-1].copy()
    h, w = img.shape
    slope = t0[0] / t0[1]  # x = x_c + slope * (y - y_c)
    xc, yc = float(point[0]), float(point[1])
    span = half_len * abs(t0[1])
    rows = np.arange(max(math.ceil(yc - span), 0), min(math.floor(yc + span), h - 1) + 1)
    if len(rows) < 8:
        raise TeachError(f"die outline: a side of {len(rows)} rows is too short to fit")
    plateau = 5.0
    for _ in range(passes):
        xe = xc + slope * (rows - yc)
        lo = xe - reach  # window start on each row
        first = np.floor(lo - plateau + 0.5).astype(np.int64)
        count = int(2 * (reach + plateau)) + 3
        cols = first[:, None] + np.arange(count)[None, :]
        if cols.min() < 0 or cols.max() >= w:
            raise TeachError("die outline: a side lies too near the frame's edge to fit")
        vals = img[rows[:, None], cols].astype(np.float64)
        # each pixel's overlap with the window [lo, lo + 2 reach], and with the plateaus
        left = np.clip(cols - 0.5, lo[:, None], (lo + 2 * reach)[:, None])
        right = np.clip(cols + 0.5, lo[:, None], (lo + 2 * reach)[:, None])
        inside = right - left
        before = np.clip(np.minimum(cols + 0.5, lo[:, None]) - np.maximum(
            cols - 0.5, (lo - plateau)[:, None]), 0.0, 1.0) >= 1.0
        after = np.clip(np.minimum(cols + 0.5, (lo + 2 * reach + plateau)[:, None])
                        - np.maximum(cols - 0.5, (lo + 2 * reach)[:, None]), 0.0, 1.0) >= 1.0
        a, a_flat = _level_along(vals, before)
        b, b_flat = _level_along(vals, after)
        contrast = a - b
        flat = a_flat & b_flat & (np.abs(contrast) > 1e-6)
        if int(flat.sum()) < 8:
            raise TeachError("die outline: too few rows of a side have one level beyond it")
        area = np.sum(inside * (vals - b[:, None]), axis=1) / np.where(flat, contrast, 1.0)
        x = lo + area
        keep = flat.copy()
        for _ in range(3):  # least squares, then without rows far off the line (clutter)
            k = np.polyfit(rows[keep] - yc, x[keep], 1)
            res = x - np.polyval(k, rows - yc)
            scale = max(1.4826 * float(np.median(np.abs(res[keep]))), 1e-3)
            keep = flat & (np.abs(res) <= 3.0 * scale)
            if int(keep.sum()) < 8:
                raise TeachError("die outline: too few rows of a side lie on one line")
        slope, xc = float(k[0]), float(k[1])
    d = np.array([slope, 1.0]) / math.hypot(slope, 1.0)
    if float(d @ t0) < 0:
        d = -d
    return np.array([xc, yc]), d


def _level_along(vals: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grey level per row of one plateau (the ``mask``ed pixels), and whether the row is on it.

    The level is a line along the rows through the rows' means, fitted outwards from the level
    most rows share and refitted on the rows within ``LEVEL_NOISE`` times the plateau's own
    noise (judged within each row) of it, so that where something else lies beyond part of the
    edge (the rim of the nozzle body behind a die picked off centre: the body's grey on one
    part, black on the rest, the rim's blurred edge between) the line is the largest part's
    level, not a ramp between them. A row is not on it where its mean strays from the line, or
    where its plateau is not one level (the rim's blurred edge lies in it): its edge position
    would be measured against the wrong level.
    """
    v = np.where(mask, vals, np.nan)
    level = np.nanmean(v, axis=1)
    spread = np.nanmax(v, axis=1) - np.nanmin(v, axis=1)
    noise = max(float(np.median(spread)) / 2.3, 0.5)  # the range of ~5 samples: ~2.3 sigma
    r = np.arange(len(level), dtype=np.float64) - 0.5 * (len(level) - 1)
    tol = LEVEL_NOISE * noise
    # start from the level most rows share (neither part need be a majority)
    shared = (np.abs(level[:, None] - level[None, :]) <= tol).sum(axis=1)
    k = np.array([0.0, float(level[int(np.argmax(shared))])])
    for _ in range(4):
        on = np.abs(level - np.polyval(k, r)) <= tol
        if int(on.sum()) < 4:
            return np.polyval(k, r), on
        k = np.polyfit(r[on], level[on], 1)
    on = np.abs(level - np.polyval(k, r)) <= tol
    return np.polyval(k, r), on & (spread <= LEVEL_NOISE * 2.3 * noise)


def upright_crop(
    image: np.ndarray, u: float, v: float, angle: float, size: int
) -> np.ndarray:
    """A ``size`` x ``size`` crop of ``image`` centred on (u, v), turned by -``angle``.

    The point (u, v) lands on the crop centre ((size-1)/2, (size-1)/2).
    """
    img = _as_gray(image)
    c = (size - 1) / 2.0
    m = cv2.getRotationMatrix2D((float(u), float(v)), -float(angle), 1.0)
    m[0, 2] += c - u
    m[1, 2] += c - v
    out: np.ndarray = cv2.warpAffine(
        img, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    return out


class DieModel:
    """A taught die: LI-GHT template + the good-die appearance for the ink check."""

    def __init__(
        self,
        template: np.ndarray,
        size_px: float,
        min_score: float = 0.6,
        ink_delta: float = 50.0,
        ink_min_area_px: int = 60,
        angle_range: tuple[float, float] | None = (-20.0, 20.0),
        matcher: Any | None = None,
    ) -> None:
        self.template = _as_gray(template)
        self.size_px = float(size_px)
        self.min_score = min_score
        self.ink_delta = ink_delta
        self.ink_min_area_px = ink_min_area_px
        self.angle_range = angle_range
        self.matcher = matcher if matcher is not None else vision.LIGHT.from_template(self.template)
        # template bias against the dies' outlines (template frame px, deg): see set_bias
        self.bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
        #: the template's angle against the placed dies' outlines: see placed_angle
        self.placed_zero = TemplateZero()

    def set_bias(self, samples: list[tuple[DieSighting, tuple[float, float, float]]]) -> None:
        """Average (LI-GHT pose - outline pose) over dies and subtract it from every locate.

        ``samples``: (sighting with no bias applied, ``square_pose`` of the same die). Removes
        what one teach die's outline fit left in the template's origin and angle.
        """
        if not samples:
            return
        du = dv = da = 0.0
        for seen, (u, v, a) in samples:
            d_ang = seen.angle - a
            da += (d_ang + 45.0) % 90.0 - 45.0
            # position difference turned into the template frame
            rx, ry = _turn(-seen.angle, seen.u - u, seen.v - v)
            du += rx
            dv += ry
        n = float(len(samples))
        self.bias = (du / n, dv / n, da / n)

    def outline_angle(self, image: np.ndarray, seen: DieSighting) -> float:
        """The image angle (deg) of the die ``seen`` in ``image`` by its square outline
        (:func:`square_pose` near LI-GHT's centre), folded next to LI-GHT's angle; LI-GHT's own
        where the outline cannot be measured (a neighbour or the frame's edge in the way)."""
        outline = self._outline(image, seen)
        return seen.angle if outline is None else outline

    def _outline(self, image: np.ndarray, seen: DieSighting) -> float | None:
        """:meth:`outline_angle`, None where the outline cannot be measured."""
        try:
            _, _, angle = square_pose(image, self.size_px, (seen.u, seen.v))
        except (TeachError, vision.VisionInputError):
            return None
        return seen.angle + fold90(angle - seen.angle)

    def placed_angle(self, image: np.ndarray, seen: DieSighting) -> float:
        """The image angle (deg) of a placed die ``seen``: LI-GHT's angle less the template's
        angle against the outlines of the dies placed so far (this one included).

        LI-GHT reads the whole die pattern, so die to die its angle scatters about half as
        much as the outline's line fits (4.5-5.5 against 7.6-9.8 mdeg verify - truth on
        ``realistic``), but it carries the template's zero (a few mdeg, a different amount
        per job, see :meth:`set_bias`). The median over the placed dies of (LI-GHT -
        outline) is that zero as the placed dies show it; for the first die the result is its
        outline angle, and it tends to LI-GHT's less the zero as dies are placed. Kept before
        the mapping's bias (:attr:`bias`), so a wafer's new mapping does not reset it.
        """
        raw = seen.angle + self.bias[2]
        outline = self._outline(image, seen)
        if outline is not None:
            self.placed_zero.observe(fold90(raw - outline))
        zero = self.placed_zero.value()
        return seen.angle if zero is None else raw - zero

    @classmethod
    def teach(
        cls,
        image: np.ndarray,
        size_px: float,
        near: tuple[float, float] | None = None,
        margin_px: int = 14,
        **kwargs: Any,
    ) -> DieModel:
        """Teach from a frame showing a good die near ``near`` (default: image centre)."""
        u, v, angle = square_pose(image, size_px, near)
        size = round(size_px) + 2 * margin_px
        size += size % 2 == 0  # odd: the centre is a pixel centre
        return cls(upright_crop(image, u, v, angle, size), size_px, **kwargs)

    def locate(
        self, image: np.ndarray, expect: tuple[float, float], radius_px: float
    ) -> DieSighting | None:
        """The die nearest ``expect`` (u, v) within ``radius_px``, or None if there is none."""
        h, w = image.shape[:2]
        reach = radius_px + self.template.shape[0] / 2.0 + 8.0
        x0, y0 = max(0, int(expect[0] - reach)), max(0, int(expect[1] - reach))
        x1, y1 = min(w, int(expect[0] + reach) + 1), min(h, int(expect[1] + reach) + 1)
        hits = self.matcher.find(
            image, max_matches=2, min_score=self.min_score, angle_range=self.angle_range,
            roi=(x0, y0, x1 - x0, y1 - y0),
        )
        best = None
        best_d = radius_px
        for hit in hits:
            d = math.hypot(hit.x - expect[0], hit.y - expect[1])
            if d <= best_d:
                best, best_d = hit, d
        if best is None:
            return None
        bu, bv, ba = self.bias
        ox, oy = _turn(best.angle, bu, bv)
        u, v, angle = best.x - ox, best.y - oy, best.angle - ba
        inked = self.is_inked(image, u, v, angle)
        return DieSighting(u, v, angle, best.score, inked)

    def is_inked(self, image: np.ndarray, u: float, v: float, angle: float) -> bool:
        """True if a dark blob (ink dot) lies inside the die at pixel pose (u, v, angle)."""
        size = self.template.shape[0]
        seen = upright_crop(image, u, v, angle, size).astype(np.float32)
        good = self.template.astype(np.float32)
        c = (size - 1) / 2.0
        inner = int(self.size_px / 2.0 - 6)
        lo, hi = round(c - inner), round(c + inner) + 1
        seen_in, good_in = seen[lo:hi, lo:hi], good[lo:hi, lo:hi]
        gain = float(np.median(seen_in)) / max(float(np.median(good_in)), 1.0)
        diff = cv2.GaussianBlur(good_in * gain - seen_in, (5, 5), 1.2)
        dark0 = (diff > self.ink_delta).astype(np.uint8)
        dark = cv2.morphologyEx(dark0, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
        n, _, stats, _ = cv2.connectedComponentsWithStats(dark)
        return any(stats[i, cv2.CC_STAT_AREA] >= self.ink_min_area_px for i in range(1, n))


def _turn(angle_deg: float, x: float, y: float) -> tuple[float, float]:
    """Image vector (x, y) (y down) turned CCW on screen by ``angle_deg``."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return c * x + s * y, -s * x + c * y


def _as_gray(image: np.ndarray) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2GRAY)
    if arr.ndim != 2 or arr.size == 0:
        raise ValueError(f"expected a 2-D image, got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=np.uint8)
