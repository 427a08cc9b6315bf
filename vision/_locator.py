"""Coarse-to-fine search pipeline shared by :class:`vision.LIGHT` and :class:`vision.GHT`.

1. Build a Gaussian pyramid of the image (``vision._pyramid``); pick the voting level from
   the template size (its smaller side >= 40 px there).
2. Vote at that level (the subclass: LI-GHT's 2-D position + 1-D rotation accumulators, or the
   conventional GHT's 3-D accumulator) -> candidate poses, best first.
3. Refine each candidate with the paper's eq. (9) 3x3x3 quadratic fit of the similarity at
   the voting level, then with the photometric Gauss-Newton alignment at each finer level
   down to level 0 (``vision._refine``, ``vision._align``), all candidates of a round at
   once (``vision._poses``).
4. Score at level 0 as shape matchers do: the fraction of the template's level-0 edge
   points with an image edge pixel within ``score_distance`` px whose gradient direction
   agrees within ``score_angle`` degrees (:mod:`vision.match_score`; a die with 40 % of
   its outline missing or covered scores about 0.6); drop hits below ``min_score``;
   suppress hits closer than half the template's smaller side to a better one; return the
   best ``max_matches``. (The eq. (9) fit and the coarse cuts before refinement use the
   gradient-direction similarity of ``vision._similarity``.)

Poses are (x, y, angle): template origin in image pixels, angle in degrees CCW on screen.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Self

import cv2
import numpy as np

from vision import _inputs, _pyramid, edges, match_score
from vision import _poses as poses
from vision import _refine as refine
from vision import _similarity as sim
from vision.match import Match

_FORMAT = 4  # bump when the pickled model layout changes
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
    ``align_smoothing`` Gaussian sigma in px applied to template and image before it (0.7);
    ``score_distance`` (px, 1.0) and ``score_angle`` (degrees, 30) how near and how
    parallel an image edge pixel must be to match a model edge point in the score.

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
        score_distance: float = 1.0,
        score_angle: float = 30.0,
    ) -> None:
        tpl = _inputs.grey_image(template, "template")
        h, w = tpl.shape
        if min(h, w) < 8:
            raise _inputs.TemplateTooLargeError(
                f"template must be at least 8x8 px, got {w}x{h}")
        self.template_shape: tuple[int, int] = (h, w)
        self.origin: tuple[float, float] = _inputs.origin_point(origin, (h, w))
        self.ignore_polarity = bool(ignore_polarity)
        match_score.check_tolerances(score_distance, score_angle)
        #: score tolerances (:func:`vision.match_score.coverage`): px, degrees
        self.score_distance = float(score_distance)
        self.score_angle = float(score_angle)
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
        lm0 = self.levels[0]
        self.coverage_model = match_score.CoverageModel.from_points(
            lm0.points, lm0.gx, lm0.gy, lm0.origin)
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

        The points are in row-major order (as ``cv2.findNonZero`` lists them; the cap keeps
        it). The number of voting points is bounded whatever the scene: Canny's non-maximum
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
        # eq. (9) at the voting level for every (position, rotation peak) option that is not
        # clearly worse than its candidate's best: all candidates in one batch
        starts = [np.array(c.poses, dtype=np.float64).reshape(-1, 3) for c in cands]
        if not starts:
            return []
        quick = sim.scores(field, lm.rel, lm.unit, np.concatenate(starts), self.ignore_polarity)
        owner = np.repeat(np.arange(len(cands)), [len(s) for s in starts])
        best = np.zeros(len(cands))
        np.maximum.at(best, owner, quick)
        # ... and each candidate's four best options whatever their unrefined scores: a square
        # frame around a mark gives up to four rotation peaks at one position and out-votes
        # the mark (a framed L's true rotation scored 0.50 against 0.80 unrefined, 0.998 after)
        order = np.lexsort((-quick, owner))
        rank = np.empty(len(quick), dtype=np.int64)
        first = np.searchsorted(owner[order], owner[order])
        rank[order] = np.arange(len(quick)) - first
        fit = np.flatnonzero((quick >= 0.8 * best[owner]) | (rank < 4))
        fitted, values = refine.eq9_refine(field, lm.rel, lm.unit, np.concatenate(starts)[fit],
                                           angle_step, self.ignore_polarity,
                                           climb_above=0.5 * min_score)
        coarse: list[tuple[float, np.ndarray, list[float], float]] = []
        for c, cand in enumerate(cands):
            mine = np.flatnonzero(owner[fit] == c)
            options = sorted(zip(values[mine].tolist(), fitted[mine], strict=True),
                             key=lambda t: -t[0])
            value, pose = options[0]
            if value < 0.6 * min_score:
                continue
            # other rotation peaks nearly as good (near-symmetric die): decided at level 0
            alternatives = [float(p[2] - pose[2]) for v, p in options[1:] if v >= 0.85 * value]
            coarse.append((value, pose, alternatives, cand.votes))
        coarse.sort(key=lambda t: -t[0])
        return self._select(pyr, coarse, max_matches, min_score, angle_range, angle_step)

    def _select(
        self,
        pyr: list[np.ndarray],
        coarse: list[tuple[float, np.ndarray, list[float], float]],
        max_matches: int,
        min_score: float,
        angle_range: tuple[float, float] | None,
        angle_step: float,
    ) -> list[Match]:
        """Refine the coarse candidates (best first) into at most ``max_matches`` hits.

        Candidates are refined in rounds, each round all at once (``vision._poses``): as
        many as hits are still missing, none within half the template's smaller side of a
        hit or of an earlier candidate of the round. Once ``max_matches`` hits are found,
        candidates clearly weaker (< 0.85) than every hit are not refined.
        """
        L = self.level
        hits: list[Match] = []
        accepted_coarse: list[float] = []
        sep = 0.5 * min(self.template_shape)
        todo = [(value, np.array([pose[0] * 2.0 ** L, pose[1] * 2.0 ** L, pose[2]]), alt, votes)
                for value, pose, alt, votes in coarse]
        while todo:
            batch: list[tuple[float, np.ndarray, list[float], float]] = []
            later = []
            capacity = max(max_matches - len(hits), 1)
            for i, item in enumerate(todo):
                value, full = item[0], item[1]
                if len(hits) >= max_matches and value < 0.85 * min(accepted_coarse):
                    # the rest are clearly weaker than every hit so far (unless this
                    # round's hits lower that bar: then decide them after it)
                    later += todo[i:] if batch else []
                    break
                if any(np.hypot(full[0] - m.x, full[1] - m.y) < sep for m in hits):
                    continue
                if len(batch) >= capacity or any(
                        np.hypot(full[0] - b[1][0], full[1] - b[1][1]) < sep for b in batch):
                    later.append(item)  # decided after this round's hits are known
                    continue
                batch.append(item)
            if not batch:
                break
            refined = poses.refine_poses(self, pyr, np.array([b[1] for b in batch]),
                                         [b[2] for b in batch], [b[3] for b in batch])
            for (value, *_), m in zip(batch, refined, strict=True):
                if m.score < min_score:
                    continue
                if angle_range is not None and not _angle_in(m.angle, angle_range, angle_step):
                    continue
                hits.append(m)
                accepted_coarse.append(value)
            todo = later
        hits.sort(key=lambda m: -m.score)
        kept: list[Match] = []
        for m in hits:
            if all(np.hypot(m.x - k.x, m.y - k.y) >= sep for k in kept):
                kept.append(m)
            if len(kept) == max_matches:
                break
        return kept


def _angle_in(angle: float, angle_range: tuple[float, float], tol: float) -> bool:
    """Whether ``angle`` (deg) lies in the CCW span (start, width), widened by ``tol``."""
    start, width = angle_range
    return float(np.mod(angle - start + tol, 360.0)) <= width + 2.0 * tol


def _rms(rel: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.abs(rel) ** 2))) if rel.size else 0.0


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
