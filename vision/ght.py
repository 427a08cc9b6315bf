"""Conventional generalised Hough transform (Ballard; LI-GHT paper §II.A), the baseline.

R-table: model edge points binned by gradient angle theta (``theta_bin`` degrees, each entry
also entered in the neighbouring bins within ``theta_tol``), holding the vector r from the
point to the reference point (the edge centroid). Search: for every quantised rotation
phi_k in the angle range (step ``angle_step``), every image edge point looks up
``theta_i + phi_k`` and votes for ``P_i + R(phi_k) r`` in a 3-D accumulator (x, y, phi)
(``theta = theta_i + phi_k`` is the paper's step three; eq. (1) as printed omits the rotation
of r by phi_k, which is needed for the vote to land on the reference point of a rotated
object, so we apply it). Each slice gets the same 5x5 fuzzy kernel as LI-GHT so the two
accumulators are comparable.

The baseline uses the same pyramid level and the same refinement and scoring as LI-GHT
(:mod:`vision._locator`), so timings compare the voting schemes; its cost grows linearly
with the angle range (paper Fig. 7), LI-GHT's does not.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from vision import _inputs, edges
from vision import light_tables as tables
from vision._locator import Candidate, Locator, peaks_2d
from vision.light import FUZZY_KERNEL, rotation_peaks


class GHT(Locator):
    """Conventional GHT locator with a 3-D (x, y, phi) accumulator; same API as LIGHT.

    Options: ``angle_step`` rotation quantum in degrees (default 1); ``theta_bin`` /
    ``theta_tol`` R-table bin width and tolerance in degrees (2, 2); plus the common
    ``ignore_polarity`` and ``level``.
    """

    kind = "GHT"

    def __init__(
        self,
        template: np.ndarray,
        origin: tuple[float, float] | None = None,
        *,
        angle_step: float = 1.0,
        theta_bin: float = 2.0,
        theta_tol: float = 2.0,
        **options: Any,
    ) -> None:
        self.angle_step = _inputs.check_option("angle_step", angle_step, 0, 45)
        self.theta_bins = round(360.0 / _inputs.check_option("theta_bin", theta_bin, 0, 45))
        self.theta_tol = np.deg2rad(_inputs.check_option("theta_tol", theta_tol, 0, 45,
                                                         include_low=True))
        super().__init__(template, origin, **options)

    def _build_tables(self) -> None:
        lm = self.levels[self.level]
        self.r_vec = self.ref_rel - lm.rel  # P_r - P_n, template frame
        self.r_table = tables.BinnedTable.build(np.angle(lm.unit), self.theta_bins,
                                                self.theta_tol)

    def angles(self, angle_range: tuple[float, float] | None = None) -> np.ndarray:
        """Quantised rotations phi_k (deg) searched for ``angle_range`` (lo, hi) as in find."""
        return self._angles(_inputs.check_angle_range(angle_range))

    def _angles(self, angle_range: tuple[float, float] | None) -> np.ndarray:
        """Quantised rotations for a checked range (start, width) (None = full circle)."""
        if angle_range is None:
            return np.arange(0.0, 360.0, self.angle_step)
        start, width = angle_range
        n = int(np.floor(width / self.angle_step)) + 1
        return start + self.angle_step * np.arange(n)

    def _vote(
        self,
        top: np.ndarray,
        grad: tuple[np.ndarray, np.ndarray],
        pts: edges.EdgePoints,
        angle_range: tuple[float, float] | None,
        n_candidates: int,
    ) -> list[Candidate]:
        h, w = top.shape
        phis = self._angles(angle_range)
        theta = np.angle(pts.unit)
        pos = pts.x + 1j * pts.y
        acc = np.zeros((len(phis), h, w), dtype=np.float32)
        for k, phi in enumerate(phis):
            # image theta_i = theta_n - phi  =>  look up theta_n = theta_i + phi
            bins = tables.angle_bins(theta + np.deg2rad(phi), self.theta_bins)
            q, e = self.r_table.expand(bins)
            if len(q) == 0:
                continue
            vote = pos[q] + self.r_vec[e] * np.exp(-1j * np.deg2rad(phi))
            vx = np.rint(vote.real).astype(np.int64)
            vy = np.rint(vote.imag).astype(np.int64)
            ok = (vx >= 0) & (vx < w) & (vy >= 0) & (vy < h)
            plane = np.bincount(vy[ok] * w + vx[ok], minlength=h * w).astype(np.float32)
            acc[k] = cv2.filter2D(plane.reshape(h, w), cv2.CV_32F, FUZZY_KERNEL,
                                  borderType=cv2.BORDER_CONSTANT)
        best = acc.max(axis=0)
        th, tw = self.levels[self.level].edge_mask.shape
        radius = max(int(0.4 * min(th, tw)), 2)
        found = peaks_2d(best, radius, n_candidates, 0.35 * float(best.max()))
        out = []
        for x, y in found:
            profile = acc[:, y, x].astype(np.float64)
            angles = _profile_peaks(profile, phis, self.angle_step, angle_range is None)
            rho = np.exp(-1j * np.deg2rad(np.array(angles)))
            origin = (x + 1j * y) - rho * self.ref_rel
            poses = tuple((float(o.real), float(o.imag), float(a))
                          for o, a in zip(origin, angles, strict=True))
            out.append(Candidate(poses=poses, votes=float(best[y, x])))
        return out


def _profile_peaks(
    profile: np.ndarray, phis: np.ndarray, step: float, cyclic: bool
) -> list[float]:
    """Rotation peaks (deg) of the accumulator's angle profile at one position."""
    if cyclic and abs(step - 1.0) < 1e-9 and len(profile) == 360:
        return [a - 0.5 for a in rotation_peaks(profile)]  # histogram bins are [k, k+1)
    order = np.argsort(-profile)
    out: list[float] = []
    top = profile[order[0]] if len(order) else 0.0
    for i in order:
        if profile[i] < 0.5 * top or len(out) == 4:
            break
        left = profile[i - 1] if (i > 0 or cyclic) else profile[i]
        right = profile[(i + 1) % len(profile)] if (i + 1 < len(profile) or cyclic) else profile[i]
        if profile[i] < left or profile[i] < right:
            continue
        denom = left - 2 * profile[i] + right
        frac = 0.5 * (left - right) / denom if denom < 0 else 0.0
        a = float(phis[i] + step * np.clip(frac, -0.5, 0.5))
        if all(abs((a - b + 180.0) % 360.0 - 180.0) >= 10.0 for b in out):
            out.append(a)
    return out
