"""Edge intersections: the paper's intersection test (§5.3) and sub-pixel refinement.

Test quantities, from the 7x7 moments of the window on a pixel, in the edge frame of A11
(phi = normal angle) and divided by the step estimate k = 1.5 |A11|:

* ``eta = 3 A'11 + 15 A'31`` (eq. 37). For any window whose grey level depends only on the angle
  around its centre (a corner with its apex at the centre) the radial integrals make it zero;
  for a straight edge it is 12 k l^2 (1 - l^2)^(3/2) (eq. 35, checked).
* ``eps``: the paper's eq. (38) uses A'00 - A'40 with A'40 = h pi + (k + h) theta (eq. 32), but
  integrating R40 over the wedge gives int_0^1 (6 rho^4 - 6 rho^2 + 1) rho d rho = 0, so A'40
  = 0 at an apex while A'00 = h pi + k theta is the mean grey, not zero. The quantity that does
  vanish at an apex is A'40 itself, so ``eps = A40 / k`` here.
* ``eta`` and ``eps`` also vanish on a straight edge through the centre (l = 0), so they alone
  cannot tell a corner from an edge. Added: ``corner = (A'22 - A20) / k`` with A'22 the m = 2
  moment rotated by 2 phi. For any straight step edge A'22 = A20 = 2kl(1 - l^2)^(3/2)/3
  (integration by parts), so ``corner`` is 0; for a 90-degree corner at the centre it is about
  0.35. A pixel is an intersection when |eta| <= T1, |eps| <= T2 and |corner| >= T3.

Refinement of an intersection, two ways:

* ``"moments"``: the paper solves eta(x, y) = 0 and eps(x, y) = 0 on bilinearly interpolated
  grey levels with the update of eq. (39). That update adds two one-dimensional Newton steps of
  two different functions, which is not a Newton step for the pair; here the complex eta = 0
  (two real equations, two unknowns) is solved by Newton's method with a central-difference
  Jacobian, on 7x7 windows of bilinearly interpolated grey levels.
* ``"lines"`` (default): sub-pixel edge points (improved method) on the two edges leaving the
  corner, 5.5..``reach`` px from it, are split into two orientation groups, each fitted with a
  least-squares line, and the lines intersected. Of parallel edges in one group (a
  neighbouring pad's side a few px away) only the one nearest the corner is fitted: fitted as
  one line, they missed the apex and left a corner beside a pad unrefined (0.19 px). Blur
  rounds the apex, which biases any apex-local estimate; the straight edges away from it are
  unaffected, so this is more accurate (see the lattice test and the benchmark).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from vision.errors import VisionInputError
from vision.lines import Line, LineFitError, fit_line, intersect
from vision.preprocess import as_grey
from vision.zernike import centred_moments, check_points, estimate_edges
from vision.zernike_candidates import edge_pixels
from vision.zernike_masks import masks

CornerMethod = Literal["lines", "moments"]
# Thresholds for dimensionless values. Harris pixels sit ~2 px inside the apex, where eta ~ 1-1.8
# and eps ~ 0.1, so T1 and T2 only reject windows far from any apex; T3 does the work
# (corners 0.35-0.45, straight edges < 0.05, a 30 px circle ~0.03).
T_ETA = 2.5
T_EPS = 0.4
T_CORNER = 0.15
PARALLEL_GAP = 1.5  # px between the offsets of two parallel edges in one orientation group


@dataclass(frozen=True)
class IntersectionMeasures:
    """Dimensionless test values (N,) per point: eta, eps (corrected eq. 38), corner."""

    eta: np.ndarray
    eps: np.ndarray
    corner: np.ndarray

    def is_intersection(
        self, t_eta: float = T_ETA, t_eps: float = T_EPS, t_corner: float = T_CORNER
    ) -> np.ndarray:
        """Boolean (N,): |eta| <= t_eta and |eps| <= t_eps and |corner| >= t_corner."""
        return (
            (np.abs(self.eta) <= t_eta)
            & (np.abs(self.eps) <= t_eps)
            & (np.abs(self.corner) >= t_corner)
        )


def intersection_measures(image: np.ndarray, points: object) -> IntersectionMeasures:
    """Intersection test values at the pixels nearest ``points`` (N, 2) (7x7 windows)."""
    grey = as_grey(image)
    pts = check_points(points, grey.shape, 3)
    base = np.floor(pts + 0.5).astype(np.int64)
    m = centred_moments(grey, base, 7, ("11x", "11y", "20", "22x", "22y", "31x", "31y", "40"))
    return _measures(m)


def _measures(m: dict[str, np.ndarray]) -> IntersectionMeasures:
    phi = np.arctan2(m["11y"], m["11x"])
    a11 = np.hypot(m["11x"], m["11y"])
    a31 = np.cos(phi) * m["31x"] + np.sin(phi) * m["31y"]
    a22 = np.cos(2 * phi) * m["22x"] + np.sin(2 * phi) * m["22y"]
    k = np.maximum(1.5 * a11, 1e-12)
    return IntersectionMeasures(
        eta=(3 * a11 + 15 * a31) / k, eps=m["40"] / k, corner=(a22 - m["20"]) / k
    )


def refine_intersections(
    image: np.ndarray, points: object, method: CornerMethod = "lines", reach: float = 14.0
) -> np.ndarray:
    """Sub-pixel intersections (N, 2) (x, y) near pixel corners ``points`` (N, 2).

    A corner whose refinement fails (no two edge groups, parallel lines, Newton diverging by
    more than 2 px) is returned unchanged.
    """
    grey = as_grey(image)
    pts = check_points(points, grey.shape, 3)
    if method == "moments":
        return np.array([_newton_eta(grey, p) for p in pts]).reshape(-1, 2)
    if method != "lines":
        raise VisionInputError(f"method must be 'lines' or 'moments', got {method!r}")
    candidates = edge_pixels(grey, margin=4)
    out = pts.copy()
    if len(candidates) == 0:
        return out
    for i, p in enumerate(pts):
        found = _corner_from_lines(grey, p, candidates, reach)
        if found is not None:
            out[i] = found
    return out


def _corner_from_lines(
    grey: np.ndarray, corner: np.ndarray, candidates: np.ndarray, reach: float
) -> np.ndarray | None:
    lines = corner_lines(grey, corner, candidates, reach)
    if lines is None:
        return None
    try:
        found = intersect(lines[0], lines[1])
    except LineFitError:
        return None
    if np.hypot(*(found - corner)) > 3.0:
        return None
    return found


def corner_lines(
    grey: np.ndarray, corner: np.ndarray, candidates: np.ndarray, reach: float
) -> tuple[Line, Line] | None:
    """The two edge lines leaving a corner (``"lines"`` method), or None."""
    d = np.hypot(*(candidates - corner).T)
    near = candidates[(d >= 5.5) & (d <= reach)]
    if len(near) < 6:
        return None
    est = estimate_edges(grey, near, "zernike7")
    # orientation modulo 180 degrees -> doubled-angle unit vectors, split in two groups
    doubled = np.stack([np.cos(2 * est.normal), np.sin(2 * est.normal)], axis=1)
    ref = doubled[0]
    far = doubled[int(np.argmin(doubled @ ref))]
    if float(far @ ref) > 0.5:  # all one orientation: not a corner
        return None
    centres = np.stack([ref, far])
    for _ in range(5):
        label = np.argmax(doubled @ centres.T, axis=1)
        for g in (0, 1):
            if np.any(label == g):
                c = doubled[label == g].mean(axis=0)
                centres[g] = c / max(np.hypot(*c), 1e-12)
    lines = []
    for g in (0, 1):
        sel = _nearest_parallel(est.points[label == g], centres[g], corner)
        if len(sel) < 3:
            return None
        line = fit_line(sel)
        keep = np.abs(line.distance(sel)) < 0.5
        if keep.sum() < 3:
            return None
        lines.append(fit_line(sel[keep]))
    return lines[0], lines[1]


def _nearest_parallel(points: np.ndarray, doubled: np.ndarray, corner: np.ndarray
                      ) -> np.ndarray:
    """Of one orientation group's edge points (M, 2), those on the line nearest ``corner``:
    the group's offsets along its normal (from the doubled-angle mean ``doubled``) split where
    they jump by more than ``PARALLEL_GAP`` px, and the run whose median offset is nearest the
    corner's kept. A parallel edge nearby (a neighbouring pad or die) is another run."""
    if len(points) == 0:
        return points
    half = 0.5 * float(np.arctan2(doubled[1], doubled[0]))
    normal = np.array([np.cos(half), np.sin(half)])
    rho = points @ normal
    order = np.argsort(rho)
    runs = np.split(order, np.flatnonzero(np.diff(rho[order]) > PARALLEL_GAP) + 1)
    target = float(corner @ normal)
    best = min(runs, key=lambda run: abs(float(np.median(rho[run])) - target))
    return points[best]


def _bilinear_window(grey: np.ndarray, centre: np.ndarray, size: int) -> np.ndarray:
    """size x size grey levels, bilinearly interpolated, on the grid centred at ``centre``."""
    half = size // 2
    off = np.arange(-half, half + 1, dtype=np.float64)
    xs = np.clip(centre[0] + off, 0, grey.shape[1] - 1.000001)
    ys = np.clip(centre[1] + off, 0, grey.shape[0] - 1.000001)
    x0, y0 = np.floor(xs).astype(np.int64), np.floor(ys).astype(np.int64)
    tx, ty = xs - x0, ys - y0
    g00 = grey[np.ix_(y0, x0)]
    g01 = grey[np.ix_(y0, x0 + 1)]
    g10 = grey[np.ix_(y0 + 1, x0)]
    g11 = grey[np.ix_(y0 + 1, x0 + 1)]
    top = g00 * (1 - tx)[None, :] + g01 * tx[None, :]
    bottom = g10 * (1 - tx)[None, :] + g11 * tx[None, :]
    return top * (1 - ty)[:, None] + bottom * ty[:, None]


def _eta_vector(grey: np.ndarray, centre: np.ndarray) -> np.ndarray:
    table = masks(7)
    win = _bilinear_window(grey, centre, 7)
    ex = 3 * np.sum(win * table["11x"]) + 15 * np.sum(win * table["31x"])
    ey = 3 * np.sum(win * table["11y"]) + 15 * np.sum(win * table["31y"])
    return np.array([ex, ey])


def _newton_eta(grey: np.ndarray, start: np.ndarray, steps: int = 12) -> np.ndarray:
    c = start.astype(np.float64).copy()
    step_h = 0.25
    for _ in range(steps):
        f = _eta_vector(grey, c)
        jac = np.empty((2, 2))
        for a in (0, 1):
            e = np.zeros(2)
            e[a] = step_h
            jac[:, a] = (_eta_vector(grey, c + e) - _eta_vector(grey, c - e)) / (2 * step_h)
        if abs(np.linalg.det(jac)) < 1e-12:
            break
        delta = -np.linalg.solve(jac, f)
        norm = float(np.hypot(*delta))
        if norm > 0.5:
            delta *= 0.5 / norm
        c = c + delta
        if norm < 1e-4:
            break
    if np.hypot(*(c - start)) > 2.0:
        return start.astype(np.float64)
    return c
