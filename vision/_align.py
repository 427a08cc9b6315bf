"""Photometric Gauss-Newton alignment of one template model at several poses at once.

The model is :class:`vision._refine.AlignModel` (template edge-band pixels, their gradients
and the photometric design rows). Every die of a multi-die frame shares the model, so the
per-pose arrays are (D, N) and one iteration is one numpy pass for all D poses: the cost per
die falls as dies are added. Each pose keeps its own photometric parameters, robust weights,
iteration count and convergence test, so a pose's result does not depend on the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision import _refine as refine

#: number of parameters: pose (x, y, angle) and photometric (g0, g1, g2, e, b)
_N_PARAMS = 8


@dataclass(frozen=True)
class AlignResult:
    """Outcome of :func:`align` for D poses: ``pose`` (D, 3), RMS ``residual`` (D,) grey
    levels (NaN if no step ran), ``iterations`` (D,), ``converged`` (D,) bool, and the
    ``photometric`` parameters (D, 5) (g0, g1, g2, e, b), reusable as another level's start."""

    pose: np.ndarray
    residual: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    photometric: np.ndarray


def align(
    image: np.ndarray,
    model: refine.AlignModel,
    poses: np.ndarray,
    max_iterations: int = 10,
    tolerance: float = 1e-3,
    photometric: np.ndarray | None = None,
    huber_iterations: int = 0,
    clipped: np.ndarray | None = None,
    exact: bool = True,
) -> AlignResult:
    """Align ``model`` to a float32 ``image`` from each of ``poses`` (D, 3) (x, y, deg).

    Minimises, per pose, sum_k w_k (I(c + R(a) r_k) - (g0 + g1 u_k + g2 v_k) T_k - e -
    b L_k)^2 over the pose (c, a) and the photometric parameters (see
    :class:`vision._refine.AlignModel`), with Huber weights (k = 2 sigma) for the first
    ``huber_iterations`` iterations (convex) and Tukey biweights (c = 4.685 sigma) after,
    so occluded pixels drop out; sigma = 1.4826 median |r|, re-estimated every iteration.
    With exact sampling, from the ``SPREAD_AFTER`` + 1-th Tukey iteration on, the pixels
    within ``vision._refine.NEIGHBOUR_RADIUS`` of a rejected one are left out as well (the
    blurred rim of a covered or broken-off region, whose moderate residuals bias the pose).
    ``photometric`` (D, 5) is the photometric start (a row of NaN, or None for all: a robust
    fit at the starting pose).
    Pixels outside the image's 2 px rim, or within 2 px of a clipped (0 or 255) pixel
    (``clipped``: :func:`vision._refine.clipped_mask` of the raw image, nonzero = leave out),
    are left out. A pose stops (converged) when its step moves the model by less than
    ``tolerance`` px, from the second iteration on, or stops unconverged with fewer than 20
    usable pixels. ``exact``: sample with :func:`vision._refine.catmull_rom` (else
    ``cv2.remap``, faster but biased by up to ~0.05 px; for the intermediate pyramid levels).
    """
    p = np.array(poses, dtype=np.float64).reshape(-1, 3)
    n_pose = len(p)
    n = model.rel.shape[1]
    photo = (np.full((n_pose, 5), np.nan) if photometric is None
             else np.array(photometric, dtype=np.float64).reshape(n_pose, 5))
    need_start = np.asarray(np.isnan(photo).any(axis=1), dtype=bool)
    photo[need_start] = [1.0, 0.0, 0.0, 0.0, 0.0]
    residual = np.full(n_pose, np.nan)
    iterations = np.zeros(n_pose, np.int64)
    converged = np.zeros(n_pose, bool)
    active: np.ndarray | None = None  # rows still iterating (None: all of them)
    # Jacobian rows per pose: x, y, angle (filled each iteration), photometric (constant)
    jac = np.empty((n_pose, _N_PARAMS, n))
    np.negative(model.cols, out=jac[:, 3:])
    for it in range(1, max_iterations + 1):
        pa = p if active is None else p[active]  # views while every pose is active
        pha = photo if active is None else photo[active]
        start = None
        if it == 1 and need_start.any():
            start = need_start
        ran, res, step_px = _iterate(image, model, pa, pha, jac, start,
                                     it <= huber_iterations, clipped, exact,
                                     exact and it > huber_iterations + SPREAD_AFTER)
        rows = np.arange(n_pose) if active is None else active
        if active is not None:
            p[active], photo[active] = pa, pha
        iterations[rows[ran]] = it
        residual[rows[ran]] = res[ran]
        stop = ~ran
        if it > huber_iterations + 1:
            done = ran & (step_px < tolerance)
            converged[rows[done]] = True
            stop |= done
        if stop.any():
            active = rows[~stop]
            if len(active) == 0:
                break
            jac = np.ascontiguousarray(jac[~stop])
    return AlignResult(pose=p, residual=residual, iterations=iterations,
                       converged=converged, photometric=photo)


def _iterate(
    image: np.ndarray,
    model: refine.AlignModel,
    p: np.ndarray,
    photo: np.ndarray,
    jac: np.ndarray,
    robust_start: np.ndarray | None,
    huber: bool,
    clipped: np.ndarray | None,
    exact: bool,
    spread: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One Gauss-Newton step for poses ``p`` (A, 3) with photometric parameters ``photo``
    (A, 5), both updated in place; rows flagged in ``robust_start`` (A,) first get a robust
    photometric fit. ``jac`` (A, 8, N) has its photometric rows set (the pose rows are
    overwritten). Returns (ran (A,): the step ran, with >= 20 usable pixels and a regular
    system; weighted RMS residual (A,) before the step; model motion of the step (A,) px).
    """
    n_pose = len(p)
    n = model.rel.shape[1]
    h, w = image.shape
    a = np.radians(p[:, 2])
    c, s = np.cos(a), np.sin(a)
    # rotation of every pose stacked: rows 0..A-1 give x, rows A..2A-1 give y
    rot = np.empty((2 * n_pose, 2))
    rot[:n_pose, 0] = c
    rot[:n_pose, 1] = s
    rot[n_pose:, 0] = -s
    rot[n_pose:, 1] = c
    o = rot @ model.rel  # rotated offsets (2A, N)
    q = o + p[:, :2].T.reshape(-1, 1)  # + the column (x_1..x_A, y_1..y_A)
    qxy = q.reshape(2, -1)  # (2, A N): x then y of every pose's points
    qmin, qmax = qxy.min(axis=1), qxy.max(axis=1)
    ok: np.ndarray | None = None
    if not (qmin[0] >= 2.0 and qmin[1] >= 2.0 and qmax[0] <= w - 3.0 and qmax[1] <= h - 3.0):
        ok = ((q[:n_pose] >= 2.0) & (q[:n_pose] <= w - 3.0) & (q[n_pose:] >= 2.0)
              & (q[n_pose:] <= h - 3.0))
    if exact:
        sample = refine.sample_points(image, qxy).reshape(n_pose, n)
    else:  # cv2.remap: faster, up to ~0.05 px phase bias (fine on coarse levels)
        q32 = q.astype(np.float32)
        sample = cv2.remap(image, q32[:n_pose], q32[n_pose:], cv2.INTER_CUBIC,
                           borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    if clipped is not None:
        free = refine.nearest(clipped, qxy[0], qxy[1]).reshape(n_pose, n) == 0
        ok = free if ok is None else ok & free
    n_ok = np.full(n_pose, n) if ok is None else np.count_nonzero(ok, axis=1)
    ran = n_ok >= 20
    if robust_start is not None:
        for k in np.flatnonzero(ran & robust_start):
            use = slice(None) if ok is None else ok[k]
            photo[k] = refine.robust_photometric(model.cols[:, use], sample[k, use])
    r = sample - photo @ model.cols
    if ok is not None:
        r[~ok] = 0.0
    gain = photo[:, :3] @ model.basis
    # image gradient predicted from the template's, rotated into the image
    g = rot @ model.grad
    j0 = jac[:, 0]
    j1 = jac[:, 1]
    np.multiply(g[:n_pose], gain, out=j0)
    np.multiply(g[n_pose:], gain, out=j1)
    np.multiply(j0 * o[n_pose:] - j1 * o[:n_pose], np.pi / 180.0, out=jac[:, 2])  # (oy, -ox)
    sigma = 1.4826 * _median_abs_rows(r, ok, n_ok)
    wts = refine.huber(r, sigma[:, None]) if huber else refine.tukey(r, sigma[:, None])
    if spread and model.neighbours is not None:
        # damage is a region: the pixels next to a rejected one are half in it (blur) and
        # their moderate residuals would still pull the pose
        rejected = wts == 0.0
        if ok is not None:
            rejected &= ok
        if rejected.any():  # neighbourhoods are symmetric: scatter from the rejected pixels
            rows, cols = np.nonzero(rejected)
            wts[rows[:, None], model.neighbours[cols]] = 0.0
    if ok is not None:
        wts[~ok] = 0.0
    wr = wts * r
    hess = (jac * wts[:, None, :]) @ jac.transpose(0, 2, 1)
    rhs = jac @ wr[:, :, None]
    delta, solved = _solve_many(hess, rhs, ran)
    ran &= solved
    p[ran] -= delta[ran, :3]
    photo[ran] -= delta[ran, 3:]
    residual = np.sqrt((wr * r).sum(axis=1) / np.maximum(wts.sum(axis=1), 1.0))
    step_px = np.hypot(delta[:, 0], delta[:, 1]) + np.abs(np.radians(delta[:, 2])) * model.radius
    return ran, residual, step_px


#: from this many Tukey iterations on, the neighbours of rejected pixels are rejected too
SPREAD_AFTER = 2

_REGULARISE = 1e-9 * np.eye(_N_PARAMS)


def _solve_many(
    hess: np.ndarray, rhs: np.ndarray, use: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Solutions (A, 8) of ``(hess[k] + 1e-9 I) x = rhs[k]`` (A, 8, 1) for the poses ``use``
    (LU), and which were solved (singular systems and unused rows are not; their x is 0)."""
    reg = hess + _REGULARISE
    reg[~use] = np.eye(_N_PARAMS)
    try:
        x: np.ndarray = np.linalg.solve(reg, rhs)[:, :, 0]
        return np.where(use[:, None], x, 0.0), use.copy()
    except np.linalg.LinAlgError:
        pass  # one of them is singular: solve one by one
    x = np.zeros((len(use), _N_PARAMS))
    solved = np.zeros(len(use), bool)
    for k in np.flatnonzero(use):
        ok, xk = cv2.solve(reg[k], rhs[k], flags=cv2.DECOMP_LU)
        if ok:
            x[k], solved[k] = xk.reshape(-1), True
    return x, solved


def _median_abs_rows(r: np.ndarray, ok: np.ndarray | None, n_ok: np.ndarray) -> np.ndarray:
    """Per row of ``r`` (A, N): median |r| over the usable entries (``ok``), from an evenly
    strided subsample of about 800 of them (as :func:`vision._refine.median_abs`)."""
    n_pose, n = r.shape
    if ok is None:
        sub = np.abs(r[:, :: max(n // 800, 1)])
        k = sub.shape[1] // 2
        out: np.ndarray = np.partition(sub, k, axis=1)[:, k]
        return out
    med = np.zeros(n_pose)
    for k in range(n_pose):
        if n_ok[k] > 0:
            med[k] = refine.median_abs(r[k][ok[k]])
    return med
