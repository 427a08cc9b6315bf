"""Coarse-to-fine search pipeline shared by :class:`vision.LIGHT` and :class:`vision.GHT`.

1. Build a Gaussian pyramid of the image (``vision._pyramid``); pick the voting level from
   the template size (its smaller side >= 40 px there).
2. Vote at that level (the subclass: LI-GHT's 2-D position + 1-D rotation accumulators, or the
   conventional GHT's 3-D accumulator) -> candidate poses, best first.
3. Refine each candidate with the paper's eq. (9) 3x3x3 quadratic fit of the similarity at
   the voting level, then with the photometric Gauss-Newton alignment at each finer level
   down to level 0 (``vision._refine``).
4. Score at level 0 with the normalised gradient-direction similarity; drop hits below
   ``min_score``; suppress hits closer than half the template's smaller side to a better
   one; return the best ``max_matches``.

Poses are (x, y, angle): template origin in image pixels, angle in degrees CCW on screen.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, NamedTuple, Self

import cv2
import numpy as np

from vision import _inputs, _pyramid, edges
from vision import _refine as refine
from vision import _similarity as sim
from vision.match import Match

_FORMAT = 3  # bump when the pickled model layout changes
#: voting-level Canny thresholds, as fractions of the template's median edge strength
EDGE_FLOOR_HIGH = 0.5
EDGE_FLOOR_LOW = 0.3
#: at most this many voting edge points per voting-level pixel (the strongest are kept)
MAX_VOTING_POINTS_PER_PX = 0.1


@dataclass(frozen=True)
class LevelModel:
    """Template edge points at one pyramid level.

    ``rel``/``unit`` (N,) complex: offsets of the edge points from the template origin and
    their unit gradients (level px, image coordinates); ``strength``: median gradient
    magnitude on the edges (grey levels/px), used to set image edge thresholds; ``points``:
    the raw edge points (template pixel coordinates at this level).
    """

    level: int
    origin: tuple[float, float]
    points: edges.EdgePoints
    rel: np.ndarray
    unit: np.ndarray
    strength: float
    radius: float
    edge_mask: np.ndarray
    gx: np.ndarray
    gy: np.ndarray


def _template_thresholds(mag: np.ndarray) -> tuple[float, float]:
    """Canny (low, high) for a template: relative to its strongest gradients."""
    ref = float(np.percentile(mag, 99.5)) if mag.size else 0.0
    high = 0.3 * ref
    return 0.5 * high, high


def level_model(template_f: np.ndarray, origin: tuple[float, float], level: int) -> LevelModel:
    """Edge model of a float32 template already reduced to ``level``."""
    gx, gy = edges.gradient(template_f)
    mag = edges.magnitude(gx, gy)
    low, high = _template_thresholds(mag)
    pts = edges.edge_points(gx, gy, low, high, border=2)
    s = _pyramid.scale(level)
    o = (origin[0] * s, origin[1] * s)
    rel = (pts.x - o[0]) + 1j * (pts.y - o[1])
    mask = np.zeros(template_f.shape, dtype=bool)
    mask[pts.y.astype(int), pts.x.astype(int)] = True
    strength = float(np.median(np.hypot(pts.gx, pts.gy))) if len(pts) else 0.0
    radius = float(np.abs(rel).max()) if len(pts) else 0.0
    return LevelModel(level=level, origin=o, points=pts, rel=rel, unit=pts.unit,
                      strength=strength, radius=radius, edge_mask=mask, gx=gx, gy=gy)


class _Aligned(NamedTuple):
    """Result of one alignment: level-0 pose, RMS residual, photometric parameters, and the
    largest plausible residual given the image noise (level 0 only, else inf)."""

    pose: np.ndarray
    residual: float
    photo: np.ndarray
    limit: float


@dataclass(frozen=True)
class Candidate:
    """Voted poses (x, y, angle) at the voting level (level px, degrees) for one accumulator
    peak (several when the rotation accumulator has several strong peaks), and its height."""

    poses: tuple[tuple[float, float, float], ...]
    votes: float


class Locator:
    """Template model + search; subclasses implement :meth:`_vote` (see module docstring).

    Common options (keywords of ``from_template``): ``ignore_polarity`` also match
    contrast-inverted instances (votes with both gradient signs, scores ``|sum cos|``);
    ``level`` voting pyramid level (default: coarsest with the template's smaller side
    >= 40 px); ``max_align_points`` template pixels used by the level-0 alignment (1500);
    ``align_smoothing`` Gaussian sigma in px applied to template and image before it (0.7).

    Models are plain Python objects of numpy arrays: picklable, or :meth:`save` / :meth:`load`.
    """

    kind: ClassVar[str] = "locator"

    def __init__(
        self,
        template: np.ndarray,
        origin: tuple[float, float] | None = None,
        *,
        ignore_polarity: bool = False,
        level: int | None = None,
        max_align_points: int = 1500,
        align_smoothing: float = 0.7,
    ) -> None:
        tpl = _inputs.grey_image(template, "template")
        h, w = tpl.shape
        if min(h, w) < 8:
            raise _inputs.TemplateTooLargeError(
                f"template must be at least 8x8 px, got {w}x{h}")
        self.template_shape: tuple[int, int] = (h, w)
        self.origin: tuple[float, float] = _inputs.origin_point(origin, (h, w))
        self.ignore_polarity = bool(ignore_polarity)
        auto = _pyramid.choose_level((h, w))
        if level is not None and (not isinstance(level, int) or level < 0 or level > 6):
            raise _inputs.SearchParameterError(f"level must be an int in 0..6, got {level!r}")
        self.level: int = auto if level is None else level
        #: Gaussian sigma (px) applied to template and image before the level-0 alignment
        self.align_smoothing = float(align_smoothing)
        pyr = _pyramid.build(tpl.astype(np.float32), self.level)
        self.levels: list[LevelModel] = []
        self.align_models: list[refine.AlignModel] = []
        for lv, img in enumerate(pyr):
            lm = level_model(img, self.origin, lv)
            self.levels.append(lm)
            smooth = refine.presmooth(img, self.align_smoothing if lv == 0 else 0.0)
            sgx, sgy = edges.gradient(smooth)
            n_align = max_align_points if lv == 0 else max(max_align_points >> (2 * lv + 1), 200)
            self.align_models.append(refine.AlignModel.from_template(
                smooth, sgx, sgy, lm.origin, max_points=n_align))
        if len(self.levels[0].points) < 8 or len(self.levels[-1].points) < 8:
            raise _inputs.NoEdgesError(
                "template has no usable edges (flat or too faint); it cannot be matched")
        #: reference point P_r (edge centroid) relative to the origin, voting-level px
        self.ref_rel: complex = complex(self.levels[self.level].rel.mean())
        self._build_tables()

    # -- subclass hooks -------------------------------------------------------------------
    def _build_tables(self) -> None:
        """Build the voting tables from ``self.levels[self.level]``."""
        raise NotImplementedError

    def _vote(
        self,
        top: np.ndarray,
        grad: tuple[np.ndarray, np.ndarray],
        pts: edges.EdgePoints,
        angle_range: tuple[float, float] | None,
        n_candidates: int,
    ) -> list[Candidate]:
        """Candidate poses at the voting level, best first (``grad``: 5-tap gx, gy of top)."""
        raise NotImplementedError

    # -- construction / persistence ---------------------------------------------------------
    @classmethod
    def from_template(cls, template: np.ndarray, origin: Any = None, **options: Any) -> Self:
        """Train a model from a 2-D uint8 template; origin (x, y) in template px."""
        return cls(template, origin, **options)

    def save(self, path: str | Path) -> None:
        """Write the trained model to ``path`` (pickle; load only files you wrote)."""
        with open(path, "wb") as fh:
            pickle.dump({"format": _FORMAT, "kind": self.kind, "model": self}, fh)

    @classmethod
    def load(cls, path: str | Path) -> Self:
        """Read a model written by :meth:`save`."""
        with open(path, "rb") as fh:
            data = pickle.load(fh)
        if (not isinstance(data, dict) or data.get("format") != _FORMAT
                or not isinstance(data.get("model"), cls)):
            raise _inputs.SearchParameterError(f"{path} does not hold a {cls.__name__} model")
        model: Self = data["model"]
        return model

    # -- search ---------------------------------------------------------------------------
    def find(
        self,
        image: np.ndarray,
        max_matches: int = 1,
        min_score: float = 0.5,
        angle_range: tuple[float, float] | None = None,
        *,
        roi: tuple[int, int, int, int] | None = None,
    ) -> list[Match]:
        """Locate up to ``max_matches`` instances, best first.

        ``angle_range`` (lo, hi): degrees CCW, searched counter-clockwise from lo to hi;
        None = full circle. ``roi`` (x, y, w, h): only these image pixels are searched;
        results are still in full-image coordinates.
        """
        img = _inputs.grey_image(image, "image")
        n_max = _inputs.check_max_matches(max_matches)
        score_min = _inputs.check_min_score(min_score)
        arange = _inputs.check_angle_range(angle_range)
        rx, ry, rw, rh = _inputs.check_roi(roi, img.shape)
        th, tw = self.template_shape
        if th > rh or tw > rw:
            where = "image" if roi is None else "roi"
            raise _inputs.TemplateTooLargeError(
                f"template {tw}x{th} is larger than the {where} {rw}x{rh}")
        crop = img[ry:ry + rh, rx:rx + rw]
        hits = self._search(crop, n_max, score_min, arange)
        return [Match(x=m.x + rx, y=m.y + ry, angle=m.angle, score=m.score, votes=m.votes,
                      residual=m.residual, level=m.level) for m in hits]

    def _image_edges(
        self, top: np.ndarray
    ) -> tuple[edges.EdgePoints, np.ndarray, np.ndarray, np.ndarray]:
        """Edge points, gradients and gradient magnitude of the image at the voting level.

        The number of voting points is bounded whatever the scene: Canny's non-maximum
        suppression, hysteresis thresholds with a contrast floor relative to the template's
        own median edge strength (``EDGE_FLOOR_HIGH`` / ``EDGE_FLOOR_LOW`` of it, so fine
        texture and anti-aliasing steps weaker than the die's edges do not vote however clean
        the frame), and the noise (4 / 2 noise levels). Beyond ``MAX_VOTING_POINTS_PER_PX``
        points per image pixel (very cluttered frames) only the strongest are kept.
        """
        gx, gy = edges.gradient(top)
        mag = edges.magnitude(gx, gy)
        noise = edges.noise_gradient_level(mag)
        ref = self.levels[self.level].strength
        high = max(EDGE_FLOOR_HIGH * ref, 4.0 * noise)
        low = max(EDGE_FLOOR_LOW * ref, 2.0 * noise)
        pts = edges.edge_points(gx, gy, low, min(max(high, low), 1e9), border=2)
        cap = int(MAX_VOTING_POINTS_PER_PX * top.size)
        if len(pts) > cap:
            strength = np.hypot(pts.gx, pts.gy)
            keep = np.sort(np.argpartition(-strength, cap)[:cap])
            pts = edges.EdgePoints(x=pts.x[keep], y=pts.y[keep], gx=pts.gx[keep],
                                   gy=pts.gy[keep])
        return pts, gx, gy, mag

    def _search(
        self,
        img: np.ndarray,
        max_matches: int,
        min_score: float,
        angle_range: tuple[float, float] | None,
    ) -> list[Match]:
        L = self.level
        pyr = _pyramid.build(img, L)
        top = pyr[L].astype(np.float32)
        pts, gx, gy, mag = self._image_edges(top)
        if len(pts) < 8:
            return []
        lm = self.levels[L]
        field = sim.DirectionField.from_gradient(gx, gy, 0.1 * lm.strength, magnitude=mag)
        n_cand = max(2 * max_matches, max_matches + 3)
        cands = self._vote(top, (gx, gy), pts, angle_range, n_cand)
        if self.ignore_polarity:  # vote again as if the image were contrast-inverted
            flipped = edges.EdgePoints(x=pts.x, y=pts.y, gx=-pts.gx, gy=-pts.gy)
            cands += self._vote(top, (-gx, -gy), flipped, angle_range, n_cand)
            cands.sort(key=lambda c: -c.votes)
        angle_step = float(np.rad2deg(1.0 / max(_rms(lm.rel), 1.0)))
        # eq. (9) at the voting level for every (position, rotation peak) option
        coarse: list[tuple[float, np.ndarray, list[float], float]] = []
        for cand in cands:
            starts = np.array(cand.poses, dtype=np.float64).reshape(-1, 3)
            quick = sim.scores(field, lm.rel, lm.unit, starts, self.ignore_polarity)
            options = []
            for start, q in zip(starts, quick, strict=True):
                if q < 0.8 * quick.max():
                    continue  # a clearly worse rotation peak: not worth the 3x3x3 fit
                pose, value = refine.eq9_refine(field, lm.rel, lm.unit, start,
                                                angle_step, self.ignore_polarity)
                options.append((value, pose))
            options.sort(key=lambda t: -t[0])
            value, pose = options[0]
            if value < 0.6 * min_score:
                continue
            # other rotation peaks nearly as good (near-symmetric die): decided at level 0
            alternatives = [float(p[2] - pose[2]) for v, p in options[1:] if v >= 0.85 * value]
            coarse.append((value, pose, alternatives, cand.votes))
        coarse.sort(key=lambda t: -t[0])
        hits: list[Match] = []
        accepted_coarse: list[float] = []
        sep = 0.5 * min(self.template_shape)
        for value, pose, alternatives, votes in coarse:
            if len(hits) >= max_matches and value < 0.85 * min(accepted_coarse):
                break  # the rest are clearly weaker than every hit found so far
            full = np.array([pose[0] * 2.0 ** L, pose[1] * 2.0 ** L, pose[2]])
            if any(np.hypot(full[0] - m.x, full[1] - m.y) < sep for m in hits):
                continue
            m = self._refine(pyr, full, alternatives, votes)
            if m is None or m.score < min_score:
                continue
            if angle_range is not None and not _angle_in(m.angle, angle_range, angle_step):
                continue
            hits.append(m)
            accepted_coarse.append(value)
        hits.sort(key=lambda m: -m.score)
        kept: list[Match] = []
        for m in hits:
            if all(np.hypot(m.x - k.x, m.y - k.y) >= sep for k in kept):
                kept.append(m)
            if len(kept) == max_matches:
                break
        return kept

    def _refine(
        self, pyr: list[np.ndarray], pose0: np.ndarray, alternatives: list[float], votes: float
    ) -> Match | None:
        """Align from the voting level's pose down to level 0; score at level 0.

        ``alternatives``: rotation offsets (deg) of other strong rotation peaks; each is tried
        about the refined reference point at level 0 and wins if it scores higher.
        """
        L = self.level
        pose = pose0.copy()
        residual = float("nan")
        limit = float("inf")
        photo: np.ndarray | None = None
        for lv in range(max(L - 1, 0), -1, -1):
            aligned = self._align(pyr[lv], lv, pose, photo)
            if aligned is not None:
                pose, residual, photo, limit = aligned
        if not residual <= limit:
            # a false minimum (seen with occlusion when the start was > 1 px off): restart
            # from 1 px steps around the estimate, keep the best fit
            for dx, dy in ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)):
                retry = self._align(pyr[0], 0, pose + np.array([dx, dy, 0.0]))
                if retry is not None and retry.residual < residual:
                    pose, residual, photo = retry.pose, retry.residual, retry.photo
        score = self._score0(pyr[0], pose)
        if alternatives:
            ref0 = self.ref_rel * 2.0 ** L
            p_ref = pose[0] + 1j * pose[1] + ref0 * sim.rotor(pose[2])
            for offset in alternatives:
                a = pose[2] + offset
                c = p_ref - ref0 * sim.rotor(a)
                alt = self._align(pyr[0], 0, np.array([c.real, c.imag, a]), photo)
                if alt is None:
                    continue
                alt_score = self._score0(pyr[0], alt.pose)
                if alt_score > score:
                    pose, residual, photo = alt.pose, alt.residual, alt.photo
                    score = alt_score
        return Match(x=float(pose[0]), y=float(pose[1]), angle=float(sim.wrap_deg(pose[2])),
                     score=score, votes=float(votes), residual=residual, level=L)

    def _align(
        self,
        image: np.ndarray,
        lv: int,
        pose: np.ndarray,
        photometric: np.ndarray | None = None,
    ) -> _Aligned | None:
        """Photometric alignment at level ``lv`` of a level-0 pose; None if it fails.

        At level 0 the result also carries the largest plausible RMS residual: four times
        the noise of the smoothed window (from the median absolute 4-neighbour Laplacian,
        whose variance is 20 sigma^2 for white noise), at least 3 grey levels.
        """
        s = 2.0 ** -lv
        local, x0, y0 = _window(image, pose[0] * s, pose[1] * s, self.levels[lv].radius + 8.0)
        if local is None:
            return None
        start = np.array([pose[0] * s - x0, pose[1] * s - y0, pose[2]])
        clipped = refine.clipped_mask(local)
        limit = float("inf")
        if lv == 0:
            local = refine.presmooth(local, self.align_smoothing)
            lap = cv2.Laplacian(local[::2, ::2], cv2.CV_32F, ksize=1)
            noise = 1.4826 * refine.median_abs(lap, max_count=4000) / np.sqrt(20.0)
            limit = max(4.0 * noise, 3.0)
            res = refine.align(local, self.align_models[0], start, max_iterations=10,
                               tolerance=4e-3, photometric=photometric, clipped=clipped)
        else:  # two steps: level 0 converges from there as fast as after a third
            res = refine.align(local, self.align_models[lv], start, max_iterations=2,
                               tolerance=2e-2, photometric=photometric, clipped=clipped,
                               exact=False)
        if not np.all(np.isfinite(res.pose)):
            return None
        if np.hypot(res.pose[0] - start[0], res.pose[1] - start[1]) > 3.0:
            return None  # diverged: keep the previous estimate
        out = np.array([(res.pose[0] + x0) / s, (res.pose[1] + y0) / s, res.pose[2]])
        photo = res.photometric.copy()
        photo[4] = 0.0  # the blur term is level-specific
        return _Aligned(out, res.residual, photo, limit)

    def _score0(self, image: np.ndarray, pose: np.ndarray) -> float:
        """Normalised gradient-direction similarity at level 0.

        The image gradient at each posed model point is the paper's 5-tap mask applied to
        bilinear samples at +-1 and +-2 px along x and y (one ``cv2.remap`` of those eight
        offsets on a crop around the model's points, instead of filtering a whole window).
        """
        lm = self.levels[0]
        pts = sim.posed_points(lm.rel, pose[None, :])[0]
        px, py = pts.real, pts.imag
        h, w = image.shape
        # crop covering every sample (+-2 px and the bilinear neighbour); replicated borders
        # agree with the full image's because the crop only ends where the image does
        x0 = min(max(int(np.floor(px.min())) - 3, 0), w - 1)
        y0 = min(max(int(np.floor(py.min())) - 3, 0), h - 1)
        x1 = max(min(int(np.ceil(px.max())) + 4, w), x0 + 1)
        y1 = max(min(int(np.ceil(py.max())) + 4, h), y0 + 1)
        src = np.ascontiguousarray(image[y0:y1, x0:x1], dtype=np.float32)
        mx = ((px - x0)[None, :] + _TAP_DX).astype(np.float32)
        my = ((py - y0)[None, :] + _TAP_DY).astype(np.float32)
        v = cv2.remap(src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        gx = _TAP_WEIGHTS @ v[:4].astype(np.float64)
        gy = _TAP_WEIGHTS @ v[4:].astype(np.float64)
        inside = (px >= 2) & (px <= w - 3) & (py >= 2) & (py <= h - 3)
        mag = np.hypot(gx, gy)
        ok = inside & (mag >= 0.1 * lm.strength)
        m = lm.unit * sim.rotor(pose[2])
        cos = np.where(ok, (m.real * gx + m.imag * gy) / np.maximum(mag, 1e-9), 0.0)
        total = float(cos.mean())
        if self.ignore_polarity:
            total = abs(total)
        return min(max(total, 0.0), 1.0)


# sample offsets of :meth:`Locator._score0`: rows 0-3 along x, rows 4-7 along y, at -2, -1,
# 1, 2 px, and the 5-tap mask's weights for them
_TAP_DX = np.array([-2.0, -1.0, 1.0, 2.0, 0.0, 0.0, 0.0, 0.0])[:, None]
_TAP_DY = np.array([0.0, 0.0, 0.0, 0.0, -2.0, -1.0, 1.0, 2.0])[:, None]
_TAP_WEIGHTS = edges.GRADIENT_MASK[[0, 1, 3, 4]].astype(np.float64)


def _angle_in(angle: float, angle_range: tuple[float, float], tol: float) -> bool:
    """Whether ``angle`` (deg) lies in the CCW span (start, width), widened by ``tol``."""
    start, width = angle_range
    return float(np.mod(angle - start + tol, 360.0)) <= width + 2.0 * tol


def _rms(rel: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.abs(rel) ** 2))) if rel.size else 0.0


def _window(
    image: np.ndarray, x: float, y: float, radius: float
) -> tuple[np.ndarray | None, int, int]:
    """Float32 crop of ``image`` covering a disc (x, y, radius), clipped; with its offset."""
    h, w = image.shape
    x0 = max(int(np.floor(x - radius)), 0)
    y0 = max(int(np.floor(y - radius)), 0)
    x1 = min(int(np.ceil(x + radius)) + 1, w)
    y1 = min(int(np.ceil(y + radius)) + 1, h)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None, x0, y0
    crop = image[y0:y1, x0:x1]
    return np.ascontiguousarray(crop, dtype=np.float32), x0, y0


def peaks_2d(acc: np.ndarray, radius: int, count: int, floor: float) -> list[tuple[int, int]]:
    """Up to ``count`` local maxima (x, y) of ``acc`` >= ``floor``, >= ``radius`` px apart.

    Local maxima over 5x5 neighbourhoods, then greedy suppression by distance, best first.
    """
    keep = acc >= cv2.dilate(acc, _NEIGHBOURHOOD_5X5)
    keep &= (acc >= floor) if floor > 0 else (acc > 0)
    flat = np.flatnonzero(keep)
    if len(flat) == 0:
        return []
    order = np.argsort(-acc.reshape(-1)[flat], kind="stable")
    width = acc.shape[1]
    out: list[tuple[int, int]] = []
    r2 = radius * radius
    for i in flat[order].tolist():
        y, x = divmod(i, width)
        if all((x - px) ** 2 + (y - py) ** 2 >= r2 for px, py in out):
            out.append((x, y))
            if len(out) == count:
                break
    return out


_NEIGHBOURHOOD_5X5 = np.ones((5, 5), np.uint8)
