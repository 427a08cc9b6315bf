"""From voted poses to level-0 matches, for all candidate dies of a frame at once.

Each voted pose (eq. (9) already applied at the voting level) is aligned photometrically at
every finer pyramid level down to level 0 (:func:`vision._align.align`), restarted from
nearby poses when level 0 ended in a false minimum, tried at the other strong rotation peaks
of a near-symmetric die (the one with the higher gradient-direction similarity wins), and
scored at level 0 by the fraction of model edge points matched (:mod:`vision.match_score`).
Dies whose alignment windows lie close together (a wafer grid) share one crop per level:
one conversion, one presmoothing, one clipped-pixel mask and one alignment pass for all of
them, so the cost per die falls as dies are added. Poses are (x, y, angle): template
origin in level-0 px, degrees CCW on screen.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from vision import _align, edges, match_score
from vision import _refine as refine
from vision import _similarity as sim
from vision.match import Match

if TYPE_CHECKING:
    from vision._locator import Locator

#: dies share one crop when its area is at most this many times the sum of their windows'
SHARED_CROP_RATIO = 1.25
COARSE_HUBER = 0
#: restarts of a level-0 fit that ended in a false minimum: offsets (px) from its estimate
_RESTARTS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                      [0.0, -1.0, 0.0]])


@dataclass
class Fits:
    """Level-0 poses (D, 3) with their RMS residuals (D,), photometric parameters (D, 5)
    (NaN rows: none yet) and largest plausible residuals (D,) (inf before level 0)."""

    pose: np.ndarray
    residual: np.ndarray
    photo: np.ndarray
    limit: np.ndarray

    @classmethod
    def start(cls, poses: np.ndarray) -> Fits:
        n = len(poses)
        return cls(pose=np.array(poses, dtype=np.float64).reshape(n, 3),
                   residual=np.full(n, np.nan), photo=np.full((n, 5), np.nan),
                   limit=np.full(n, np.inf))

    def update(self, other: Fits, valid: np.ndarray, where: np.ndarray | None = None) -> None:
        """Take ``other``'s rows flagged ``valid`` (into rows ``where``, default the same)."""
        rows = np.flatnonzero(valid) if where is None else where[valid]
        self.pose[rows] = other.pose[valid]
        self.residual[rows] = other.residual[valid]
        self.photo[rows] = other.photo[valid]
        self.limit[rows] = other.limit[valid]


def refine_poses(
    loc: Locator,
    pyr: list[np.ndarray],
    poses: np.ndarray,
    alternatives: list[list[float]],
    votes: list[float],
) -> list[Match]:
    """Matches (one per row of ``poses`` (D, 3), level-0 px) refined down to level 0.

    ``alternatives[k]``: rotation offsets (deg) of other strong rotation peaks of pose k;
    each is tried about the refined reference point at level 0 and wins if its
    gradient-direction similarity is higher. The match score is the matched fraction of
    :func:`vision.match_score.coverage`. ``votes[k]``: the accumulator height, carried into
    the match.
    """
    fits = Fits.start(poses)
    if len(poses) == 0:
        return []
    for lv in range(max(loc.level - 1, 0), -1, -1):
        photo = fits.photo if lv > 0 else np.full_like(fits.photo, np.nan)
        new, valid = align_level(loc, pyr[lv], lv, fits.pose, photo)
        fits.update(new, valid)
    _restart_false_minima(loc, pyr[0], fits)
    if any(alternatives):  # decided on the gradient-direction similarity (finer than a count)
        similarity = score_poses(loc, pyr[0], fits.pose)
        for k, offsets in enumerate(alternatives):
            if offsets:
                _try_alternatives(loc, pyr[0], fits, k, offsets, float(similarity[k]))
    score = match_score.coverage(loc.coverage_model, pyr[0], fits.pose, loc.ignore_polarity,
                                 loc.score_distance, loc.score_angle)
    return [Match(x=float(p[0]), y=float(p[1]), angle=float(sim.wrap_deg(p[2])),
                  score=float(s), votes=float(v), residual=float(r), level=loc.level)
            for p, s, v, r in zip(fits.pose, score, votes, fits.residual, strict=True)]


def _restart_false_minima(loc: Locator, image: np.ndarray, fits: Fits) -> None:
    """Refit every pose whose level-0 residual is above its limit (a false minimum, seen with
    occlusion or a broken-off part when the start was > 1 px off or the photometric
    parameters carried from the coarser level were wrong); keep the best fit of each.

    First from the estimate with a fresh (robust) photometric start, which is usually
    enough; the poses still above their limit then from 1 px steps around the estimate.
    """
    bad = np.flatnonzero(~(fits.residual <= fits.limit))
    for offsets in (_RESTARTS[:1], _RESTARTS[1:]):
        if len(bad) == 0:
            return
        starts = (fits.pose[bad][:, None, :] + offsets[None]).reshape(-1, 3)
        owner = np.repeat(bad, len(offsets))
        new, valid = align_level(loc, image, 0, starts, np.full((len(starts), 5), np.nan))
        for k in bad:
            mine = np.flatnonzero(valid & (owner == k))
            if len(mine) == 0:
                continue
            best = mine[int(np.argmin(new.residual[mine]))]
            if not new.residual[best] >= fits.residual[k]:  # smaller, or the old one is NaN
                fits.pose[k], fits.residual[k] = new.pose[best], new.residual[best]
                fits.photo[k] = new.photo[best]
        bad = bad[~(fits.residual[bad] <= fits.limit[bad])]


def _try_alternatives(
    loc: Locator, image: np.ndarray, fits: Fits, k: int, offsets: list[float], score: float
) -> float:
    """Score of pose k after trying its alternative rotations (its row wins if better)."""
    ref0 = loc.ref_rel * 2.0 ** loc.level
    pose = fits.pose[k]
    p_ref = pose[0] + 1j * pose[1] + ref0 * sim.rotor(pose[2])
    angles = pose[2] + np.asarray(offsets, dtype=np.float64)
    centres = p_ref - ref0 * sim.rotor(angles)
    starts = np.stack([centres.real, centres.imag, angles], axis=1)
    photo = np.repeat(fits.photo[k:k + 1], len(starts), axis=0)
    new, valid = align_level(loc, image, 0, starts, photo)
    if not valid.any():
        return score
    alt_scores = score_poses(loc, image, new.pose)
    for j in np.flatnonzero(valid):
        if alt_scores[j] > score:
            fits.pose[k], fits.residual[k] = new.pose[j], new.residual[j]
            fits.photo[k] = new.photo[j]
            score = float(alt_scores[j])
    return score


def align_level(
    loc: Locator, image: np.ndarray, lv: int, poses: np.ndarray, photo: np.ndarray
) -> tuple[Fits, np.ndarray]:
    """Photometric alignment at level ``lv`` of level-0 ``poses`` (D, 3); (fits, valid (D,)).

    A pose is not valid when its window (the model's radius + 8 px) has fewer than 8 px a
    side in the image, when the fit is not finite, or when it moved more than 3 level px
    (diverged: keep the previous estimate). At level 0 each fit also carries the largest
    plausible RMS residual: four times the noise of its smoothed window (from the median
    absolute 4-neighbour Laplacian, whose variance is 20 sigma^2 for white noise), at least
    3 grey levels. Level 0 runs up to 10 exact iterations; a coarser level two ``cv2.remap``
    ones (level 0 converges from there as fast as after a third).
    """
    n = len(poses)
    out = Fits.start(poses)
    valid = np.zeros(n, bool)
    s = 2.0 ** -lv
    h, w = image.shape
    boxes = _windows(poses[:, :2] * s, loc.levels[lv].radius + 8.0, (h, w))
    usable = np.flatnonzero((boxes[:, 2] - boxes[:, 0] >= 8) & (boxes[:, 3] - boxes[:, 1] >= 8))
    for group in _groups(boxes, usable):
        x0, y0 = int(boxes[group, 0].min()), int(boxes[group, 1].min())
        x1, y1 = int(boxes[group, 2].max()), int(boxes[group, 3].max())
        crop = np.ascontiguousarray(image[y0:y1, x0:x1], dtype=np.float32)
        clipped = refine.clipped_mask(crop)
        start = poses[group] * np.array([s, s, 1.0]) - np.array([x0, y0, 0.0])
        if lv == 0:
            crop = refine.presmooth(crop, loc.align_smoothing)
            res = _align.align(crop, loc.align_models[0], start, max_iterations=10,
                               tolerance=4e-3, photometric=photo[group], clipped=clipped)
            # noise from every second pixel's Laplacian, one filter for the whole crop
            lap = cv2.Laplacian(np.ascontiguousarray(crop[::2, ::2]), cv2.CV_32F, ksize=1)
            for k in group:
                bx0, by0, bx1, by1 = (boxes[k] - np.array([x0, y0, x0, y0]) + 1) // 2
                noise = (1.4826 * refine.median_abs(lap[by0:by1, bx0:bx1], max_count=4000)
                         / np.sqrt(20.0))
                out.limit[k] = max(4.0 * noise, 3.0)
        else:
            res = _align.align(crop, loc.align_models[lv], start, max_iterations=2,
                               tolerance=2e-2, photometric=photo[group], clipped=clipped,
                               exact=False, huber_iterations=COARSE_HUBER)
        ok = (np.isfinite(res.pose).all(axis=1)
              & (np.hypot(*(res.pose[:, :2] - start[:, :2]).T) <= 3.0))
        out.pose[group] = (res.pose + np.array([x0, y0, 0.0])) / np.array([s, s, 1.0])
        out.residual[group] = res.residual
        out.photo[group] = res.photometric
        out.photo[group, 4] = 0.0  # the blur term is level-specific
        valid[group] = ok
    return out, valid


def _windows(centres: np.ndarray, radius: float, shape: tuple[int, int]) -> np.ndarray:
    """Integer boxes (D, 4) x0, y0, x1, y1 (exclusive) covering discs of ``radius`` about
    ``centres`` (D, 2), clipped to an image of ``shape`` (h, w)."""
    h, w = shape
    x0 = np.maximum(np.floor(centres[:, 0] - radius), 0)
    y0 = np.maximum(np.floor(centres[:, 1] - radius), 0)
    x1 = np.minimum(np.ceil(centres[:, 0] + radius) + 1, w)
    y1 = np.minimum(np.ceil(centres[:, 1] + radius) + 1, h)
    boxes = np.stack([x0, y0, x1, y1], axis=1)
    boxes[~np.isfinite(boxes)] = 0
    return boxes.astype(np.int64)


def _groups(boxes: np.ndarray, rows: np.ndarray) -> list[np.ndarray]:
    """``rows`` as one group sharing a crop when the crop covering their boxes is at most
    ``SHARED_CROP_RATIO`` times their summed areas, else one group per row."""
    if len(rows) <= 1:
        return [rows] if len(rows) else []
    b = boxes[rows]
    area = float(np.prod(b[:, 2:] - b[:, :2], axis=1).sum())
    union = float((b[:, 2].max() - b[:, 0].min()) * (b[:, 3].max() - b[:, 1].min()))
    if union <= SHARED_CROP_RATIO * area:
        return [rows]
    return [rows[i:i + 1] for i in range(len(rows))]


def score_poses(loc: Locator, image: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Normalised gradient-direction similarity (D,) of the level-0 model at ``poses``.

    The image gradient at each posed model point is the paper's 5-tap mask applied to
    bilinear samples at +-1 and +-2 px along x and y (one ``cv2.remap`` of those eight
    offsets for all poses, on a crop around the posed points).
    """
    lm = loc.levels[0]
    pts = sim.posed_points(lm.rel, poses)  # (D, N)
    px, py = pts.real, pts.imag
    h, w = image.shape
    finite = np.isfinite(px).all(axis=1) & np.isfinite(py).all(axis=1)
    out = np.zeros(len(poses))
    if not finite.any():
        return out
    px, py, pose = px[finite], py[finite], poses[finite]
    # crop covering every sample (+-2 px and the bilinear neighbour); replicated borders
    # agree with the full image's because the crop only ends where the image does
    x0 = min(max(int(np.floor(px.min())) - 3, 0), w - 1)
    y0 = min(max(int(np.floor(py.min())) - 3, 0), h - 1)
    x1 = max(min(int(np.ceil(px.max())) + 4, w), x0 + 1)
    y1 = max(min(int(np.ceil(py.max())) + 4, h), y0 + 1)
    src = np.ascontiguousarray(image[y0:y1, x0:x1], dtype=np.float32)
    n_pose, n = px.shape
    mx = ((px - x0).reshape(1, -1) + _TAP_DX).astype(np.float32)
    my = ((py - y0).reshape(1, -1) + _TAP_DY).astype(np.float32)
    v = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    gx = (_TAP_WEIGHTS @ v[:4].astype(np.float64)).reshape(n_pose, n)
    gy = (_TAP_WEIGHTS @ v[4:].astype(np.float64)).reshape(n_pose, n)
    inside = (px >= 2) & (px <= w - 3) & (py >= 2) & (py <= h - 3)
    mag = np.hypot(gx, gy)
    ok = inside & (mag >= 0.1 * lm.strength)
    m = lm.unit[None, :] * sim.rotor(pose[:, 2])[:, None]
    cos = np.where(ok, (m.real * gx + m.imag * gy) / np.maximum(mag, 1e-9), 0.0)
    total = cos.mean(axis=1)
    if loc.ignore_polarity:
        total = np.abs(total)
    out[finite] = np.clip(total, 0.0, 1.0)
    return out


# sample offsets of :func:`score_poses`: rows 0-3 along x, rows 4-7 along y, at -2, -1, 1,
# 2 px, and the 5-tap mask's weights for them
_TAP_DX = np.array([-2.0, -1.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0])[:, None]
_TAP_DY = np.array([0.0, 0.0, 0.0, 0.0, -2.0, -1.0, 1.0, 2.0])[:, None]
_TAP_WEIGHTS = edges.GRADIENT_MASK[[0, 1, 3, 4]].astype(np.float64)
