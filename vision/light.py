"""LI-GHT: local-invariant generalised Hough transform chip locator (Wei et al., §II.B).

Training (A1-A5) on the template at the voting pyramid level: Canny edges with 5-tap
gradients; for each edge point its pair point on the circle of radius lambda; the
rotation-invariant index beta (angle between the two gradients); an R-table beta -> (phi, d)
and an A-table phi -> (theta, d). See :mod:`vision.light_tables` for the readings chosen where
the paper is ambiguous.

Search (B1-B6): every image edge point looks up its beta bin and casts one vote per entry into
a 2-D position accumulator (5x5 Gaussian fuzzy vote, the paper's kernel; voting single cells
and convolving once with the kernel is the same sum). At each position peak, a 1-D rotation
accumulator collects ``theta_n - theta_i`` (eq. 8) from the A-table. The voted poses are then
refined (eq. 9 and the alignment in :mod:`vision._refine`) and scored, see
:mod:`vision._locator`.

Score (``Match.score``, what ``min_score`` thresholds): as shape matchers score, the fraction
of the template's full-resolution (level-0) model edge points that are matched at the refined
pose: an image Canny edge pixel within ``score_distance`` px (1) whose gradient direction
agrees within ``score_angle`` degrees (30); with ``ignore_polarity`` the better of the two
polarities. A die with 40 % of its outline missing or covered scores about 0.6, an unrelated
frame about 0.1 or less (:mod:`vision.match_score`). It is no longer the gradient-direction
similarity (mean cosine), which still drives the eq. (9) fit and the coarse cuts.

Voting runs on a coarse pyramid level (template's smaller side >= 40 px), which is what makes
an 800x800 frame take milliseconds; refinement climbs back to full resolution.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from vision import _inputs, edges
from vision import light_tables as tables
from vision._locator import Candidate, Locator, peaks_2d

#: the paper's 5x5 fuzzy-vote kernel (B3)
FUZZY_KERNEL: np.ndarray = np.array(
    [[2, 4, 5, 4, 2], [4, 9, 12, 9, 4], [5, 12, 15, 12, 5], [4, 9, 12, 9, 4], [2, 4, 5, 4, 2]],
    dtype=np.float32,
) / 159.0


class LIGHT(Locator):
    """LI-GHT locator. Build with :meth:`from_template`, search with :meth:`find`.

    Options (keywords of ``from_template``): ``lam`` pair-circle radius in voting-level px
    (default 5, the paper's); ``beta_bin`` and ``beta_tol`` R-table bin width and +-Delta in
    degrees (3, 3); ``phi_bin`` A-table bin (2 degrees); ``ignore_polarity`` score
    contrast-inverted instances as matches; ``level`` voting pyramid level (default: auto);
    ``max_votes`` cap on position votes per search (image points are subsampled beyond it);
    ``score_distance`` (px) and ``score_angle`` (degrees) the tolerances of the score.

    ``find`` returns matches whose ``score`` is the matched fraction of the template's
    level-0 edge points (module docstring): 1.0 for an undamaged instance, about the visible
    fraction for a damaged or partly covered one.
    """

    kind = "LIGHT"

    def __init__(
        self,
        template: np.ndarray,
        origin: tuple[float, float] | None = None,
        *,
        lam: float = 5.0,
        beta_bin: float = 3.0,
        beta_tol: float = 3.0,
        phi_bin: float = 2.0,
        max_votes: int = 400_000,
        **options: Any,
    ) -> None:
        self.lam = _inputs.check_option("lam", lam, 0, 90)
        self.beta_bins = round(360.0 / _inputs.check_option("beta_bin", beta_bin, 0, 90))
        self.beta_tol = np.deg2rad(_inputs.check_option("beta_tol", beta_tol, 0, 45,
                                                        include_low=True))
        self.phi_bins = round(360.0 / _inputs.check_option("phi_bin", phi_bin, 0, 90))
        self.max_votes = int(max_votes)
        super().__init__(template, origin, **options)

    def _build_tables(self) -> None:
        lm = self.levels[self.level]
        has, beta = tables.pair_points(lm.points, lm.gx, lm.gy, self.lam)
        to_ref = self.ref_rel - lm.rel  # P_r - P_n
        # R-table entries: w_n = d_n exp(i phi_n), phi_n = arg((P_r - P_n) / G_n)
        w = to_ref * np.conj(lm.unit)
        keep = np.nonzero(has)[0]
        self.r_w = w[keep]
        self.r_unit = lm.unit[keep]
        self.r_table = tables.BinnedTable.build(beta[keep], self.beta_bins, self.beta_tol)
        # A-table: phi -> (theta via unit gradient, d)
        self.a_phi = np.angle(w)
        self.a_d = np.abs(w)
        self.a_unit = lm.unit
        self.a_table = tables.BinnedTable.build(self.a_phi, self.phi_bins,
                                                2.0 * np.pi / self.phi_bins)
        self.max_d = float(self.a_d.max())
        # the same entries laid out by table slot, so a search gathers them in one step
        self.r_w_slot = self.r_table.by_slot(self.r_w)
        self.r_theta_slot = self.r_table.by_slot(np.angle(self.r_unit))
        self.a_d_slot = self.a_table.by_slot(self.a_d)
        self.a_theta_slot = self.a_table.by_slot(np.angle(self.a_unit))
        if len(keep) < 8:
            raise _inputs.NoEdgesError("template has too few edge pairs for LI-GHT")

    def _vote(
        self,
        top: np.ndarray,
        grad: tuple[np.ndarray, np.ndarray],
        pts: edges.EdgePoints,
        angle_range: tuple[float, float] | None,
        n_candidates: int,
    ) -> list[Candidate]:
        h, w = top.shape
        gx, gy = grad
        has, beta = tables.pair_points(pts, gx, gy, self.lam)
        idx = np.flatnonzero(has)
        bins = tables.angle_bins(beta[idx], self.beta_bins)
        sizes = self.r_table.sizes(bins)
        total = int(sizes.sum())
        if total > self.max_votes:  # cluttered frame: subsample image points evenly
            keep = np.random.default_rng(0).random(len(idx)) < self.max_votes / total
            idx, bins = idx[keep], bins[keep]
        q, slot = self.r_table.expand_slots(bins)
        if len(q) == 0:
            return []
        src = idx[q]
        if angle_range is not None:  # vote only for pairs implying an allowed rotation
            rot = np.rad2deg(self.r_theta_slot[slot] - pts.theta[src])
            ok = _in_range(rot, angle_range, 3.0)
            src, slot = src[ok], slot[ok]
        # votes land within max_d of their image point, so an accumulator padded by that
        # much on every side holds them all: no bounds test; the pad is cut off after
        pad = int(np.ceil(self.max_d)) + 1
        wp = w + 2 * pad
        vote = pts.pos[src] + pts.unit[src] * self.r_w_slot[slot]
        cell = (vote.imag + (pad + 0.5)).astype(np.int64) * wp
        cell += (vote.real + (pad + 0.5)).astype(np.int64)
        cells = np.bincount(cell, minlength=(h + 2 * pad) * wp).astype(np.float32)
        inner = np.ascontiguousarray(cells.reshape(h + 2 * pad, wp)[pad:pad + h, pad:pad + w])
        acc = cv2.filter2D(inner, cv2.CV_32F, FUZZY_KERNEL, borderType=cv2.BORDER_CONSTANT)
        th, tw = self.levels[self.level].edge_mask.shape
        radius = max(int(0.4 * min(th, tw)), 2)
        peak_max = float(acc.max())
        found = peaks_2d(acc, radius, n_candidates, 0.35 * peak_max)
        out = []
        for (x, y), angles in zip(found, self._rotations(pts, found, angle_range), strict=True):
            if not angles:
                continue
            rho = np.exp(-1j * np.deg2rad(np.array(angles)))
            origin = (x + 1j * y) - rho * self.ref_rel
            poses = tuple((float(o.real), float(o.imag), float(a))
                          for o, a in zip(origin, angles, strict=True))
            out.append(Candidate(poses=poses, votes=float(acc[y, x])))
        return out

    def _rotations(
        self,
        pts: edges.EdgePoints,
        peaks: list[tuple[int, int]],
        angle_range: tuple[float, float] | None,
        d_tol: float = 1.5,
    ) -> list[list[float]]:
        """B5-B6: rotation peaks (deg) of a 1-degree rotation accumulator at each reference
        position (x, y) of ``peaks``, all positions in one pass.

        Each vote is ``theta_n - theta_i`` (eq. 8), the model's minus the image point's
        gradient direction, from the image points within the model's reach of the position.
        When the points are in row-major order (sorted by y, as Canny's are), only the band
        of rows within reach of each position is looked at.
        """
        if not peaks or len(pts) == 0:
            return [[] for _ in peaks]
        px = np.array([p[0] for p in peaks], dtype=np.float64)
        py = np.array([p[1] for p in peaks], dtype=np.float64)
        reach = self.max_d + d_tol
        if bool(np.all(pts.y[1:] >= pts.y[:-1])):
            lo = np.searchsorted(pts.y, py - reach)
            hi = np.searchsorted(pts.y, py + reach, side="right")
        else:
            lo, hi = np.zeros(len(peaks), np.int64), np.full(len(peaks), len(pts))
        count = hi - lo
        owner = np.repeat(np.arange(len(peaks)), count)
        src = np.arange(int(count.sum())) + np.repeat(lo - (np.cumsum(count) - count), count)
        to_ref = (px[owner] + 1j * py[owner]) - pts.pos[src]
        d = np.abs(to_ref)
        near = d <= reach
        owner, src, to_ref, d = owner[near], src[near], to_ref[near], d[near]
        phi = np.angle(to_ref * np.conj(pts.unit[src]))
        q, slot = self.a_table.expand_slots(tables.angle_bins(phi, self.phi_bins))
        ok = np.abs(self.a_d_slot[slot] - d[q]) <= d_tol
        q, slot = q[ok], slot[ok]
        rot = np.rad2deg(self.a_theta_slot[slot] - pts.theta[src[q]])
        who = owner[q]
        if angle_range is not None:
            inside = _in_range(rot, angle_range, 1.0)
            rot, who = rot[inside], who[inside]
        cell = who * 360 + np.floor(np.mod(rot, 360.0)).astype(np.int64) % 360
        hist = np.bincount(cell, minlength=360 * len(peaks)).astype(np.float64)
        return [rotation_peaks(row) if row.any() else [] for row in hist.reshape(-1, 360)]


_PEAK_SMOOTHING = np.array([1.0, 4.0, 6.0, 4.0, 1.0]) / 16.0


def rotation_peaks(hist: np.ndarray, max_peaks: int = 4, ratio: float = 0.5) -> list[float]:
    """Peaks (deg, sub-bin by a parabola) of a cyclic 1-degree histogram, strongest first."""
    n = len(hist)
    # smoothed histogram with one cyclic neighbour on either side: bins -1 .. n
    ext = np.convolve(np.concatenate([hist[-3:], hist, hist[:3]]), _PEAK_SMOOTHING, "valid")
    sm, left, right = ext[1:n + 1], ext[:n], ext[2:]
    floor = max(ratio * float(sm.max()), 0.0)
    is_peak = (sm >= left) & (sm > right) & (sm >= floor) & (sm > 0)
    idx = np.flatnonzero(is_peak)
    order: list[int] = idx[np.argsort(-sm[idx], kind="stable")].tolist()
    out: list[float] = []
    for i in order:
        lv, cv, rv = float(left[i]), float(sm[i]), float(right[i])
        denom = lv - 2 * cv + rv
        frac = 0.5 * (lv - rv) / denom if denom < 0 else 0.0
        a = i + 0.5 + min(max(frac, -0.5), 0.5)
        if all(abs((a - b + 180.0) % 360.0 - 180.0) >= 10.0 for b in out):
            out.append(a)
        if len(out) == max_peaks:
            break
    return out


def _in_range(angle: np.ndarray, angle_range: tuple[float, float], tol: float) -> np.ndarray:
    """Mask of angles (deg) inside the CCW span (start, width), widened by ``tol`` deg."""
    start, width = angle_range
    off = np.mod(angle - start + tol, 360.0)
    return off <= width + 2.0 * tol
