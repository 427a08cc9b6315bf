"""Sub-cell refinement: the paper's eq. (9) quadratic fit and a final photometric alignment.

Eq. (9) (paper §II.B, after B6): similarities on the 3x3x3 neighbourhood of the voted
(x, y, phi) are fitted by least squares with the full second-order polynomial

    f = a0 + a1 x + a2 y + a3 phi + a4 x^2 + a5 xy + a6 x phi + a7 y^2 + a8 y phi + a9 phi^2

and the pose moves to the stationary point of f. The paper does not say what to do when f has
no maximum inside the neighbourhood; we then keep the best grid pose (and clip the step to
the neighbourhood), which is the only reading that cannot move a pose away from the data.

This gives roughly 0.1 px. To reach a few hundredths of a pixel we add a final stage the paper
does not have (documented here as our extension): a Gauss-Newton least-squares alignment of
the template's edge-band pixels to the image, with a photometric model (gain linear in the
template coordinates, plus offset) so gain changes and linear illumination ramps are absorbed,
and Huber re-weighting so occluded pixels lose their pull. The image is sampled with Lanczos-4
interpolation at the posed template pixels; the geometric Jacobian uses the template's
gradient rotated into the image (an ESM-style constant-Jacobian approximation), which changes
only the convergence path, not the least-squares optimum.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vision import _similarity as sim

# 3x3x3 neighbourhood offsets (dx, dy, dphi) in grid steps, shape (27, 3)
_GRID = np.stack(np.meshgrid([-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], [-1.0, 0.0, 1.0],
                             indexing="ij"), axis=-1).reshape(-1, 3)


def _design(z: np.ndarray) -> np.ndarray:
    """Eq. (9) design matrix (n, 10) for normalised offsets z (n, 3) = (x, y, phi)."""
    x, y, p = z[:, 0], z[:, 1], z[:, 2]
    one = np.ones_like(x)
    return np.stack([one, x, y, p, x * x, x * y, x * p, y * y, y * p, p * p], axis=1)


_PINV = np.linalg.pinv(_design(_GRID))  # (10, 27): least-squares solution operator


def quadratic_peak(values: np.ndarray) -> tuple[np.ndarray, float]:
    """Peak (3,) in grid steps and its fitted value from 27 similarities on ``_GRID``.

    Falls back to the best grid cell when the fitted quadric is not concave or its
    stationary point lies outside the neighbourhood (|step| > 1 in any coordinate).
    """
    a = _PINV @ values
    grad = a[1:4]
    hess = np.array([[2 * a[4], a[5], a[6]], [a[5], 2 * a[7], a[8]], [a[6], a[8], 2 * a[9]]])
    best = int(np.argmax(values))
    fallback = _GRID[best].copy(), float(values[best])
    eig = np.linalg.eigvalsh(hess)
    if not np.all(eig < -1e-9):
        return fallback
    z = -np.linalg.solve(hess, grad)
    if np.any(np.abs(z) > 1.0):
        return fallback
    value = float(a[0] + grad @ z + 0.5 * z @ hess @ z)
    return z, value


def eq9_refine(
    field: sim.DirectionField,
    rel: np.ndarray,
    unit: np.ndarray,
    pose: np.ndarray,
    angle_step: float,
    ignore_polarity: bool,
) -> tuple[np.ndarray, float]:
    """Pose (3,) refined by the eq. (9) fit on a (1 px, 1 px, ``angle_step`` deg) grid."""
    steps = np.array([1.0, 1.0, angle_step])
    poses = pose[None, :] + _GRID * steps
    values = sim.scores(field, rel, unit, poses, ignore_polarity)
    z, value = quadratic_peak(values)
    return pose + z * steps, value


@dataclass(frozen=True)
class AlignModel:
    """Template edge-band pixels for the photometric alignment at one pyramid level.

    ``rel``: (N, 2) float64 offsets of the pixels from the template origin (level px);
    ``value``: (N,) template grey levels; ``grad``: (N, 2) template 5-tap gradients;
    ``norm``: (N, 2) offsets scaled to about [-1, 1] (for the spatial gain terms).
    """

    rel: np.ndarray
    value: np.ndarray
    grad: np.ndarray
    norm: np.ndarray

    @classmethod
    def from_template(
        cls,
        template: np.ndarray,
        gx: np.ndarray,
        gy: np.ndarray,
        origin: tuple[float, float],
        max_points: int,
        seed: int = 0,
    ) -> AlignModel:
        """Pick pixels with gradient >= 10 % of the template's strong gradients."""
        mag = np.hypot(gx, gy)
        h, w = template.shape
        ref = float(np.percentile(mag, 99.5)) if mag.size else 0.0
        mask = mag >= 0.1 * max(ref, 1e-6)
        mask[:3, :] = False
        mask[-3:, :] = False
        mask[:, :3] = False
        mask[:, -3:] = False
        ys, xs = np.nonzero(mask)
        if len(xs) > max_points:
            pick = np.random.default_rng(seed).choice(len(xs), max_points, replace=False)
            pick.sort()
            ys, xs = ys[pick], xs[pick]
        rel = np.stack([xs - origin[0], ys - origin[1]], axis=1).astype(np.float64)
        half = max(w, h) / 2.0
        return cls(
            rel=rel,
            value=template[ys, xs].astype(np.float64),
            grad=np.stack([gx[ys, xs], gy[ys, xs]], axis=1).astype(np.float64),
            norm=rel / half,
        )


@dataclass(frozen=True)
class AlignResult:
    """Outcome of :func:`align`: pose (3,), RMS residual (grey levels), iterations run."""

    pose: np.ndarray
    residual: float
    iterations: int
    converged: bool


def _sample(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Lanczos-4 samples of a float32 image at points (N,); NaN outside the image."""
    mx = x.astype(np.float32).reshape(1, -1)
    my = y.astype(np.float32).reshape(1, -1)
    out = cv2.remap(image, mx, my, cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REPLICATE)
    h, w = image.shape
    inside = (x >= 2) & (x <= w - 3) & (y >= 2) & (y <= h - 3)
    return np.where(inside, out.reshape(-1).astype(np.float64), np.nan)


def align(
    image: np.ndarray,
    model: AlignModel,
    pose: np.ndarray,
    max_iterations: int = 12,
    tolerance: float = 2e-4,
    robust_after: int = 3,
) -> AlignResult:
    """Gauss-Newton alignment of ``model`` to a float32 ``image`` from ``pose`` (x, y, deg).

    Minimises sum_k w_k (I(c + R(a) r_k) - (g0 + g1 u_k + g2 v_k) T_k - e)^2 over the pose
    (c, a) and photometric (g0, g1, g2, e), with Huber weights w_k (k = 2 sigma, sigma from
    the median absolute residual) from iteration ``robust_after + 1`` on (plain least
    squares before, so large residuals can pull a pose that starts a pixel or two off).
    Stops when the pose step moves every model point by less than ``tolerance`` px.
    """
    p = np.asarray(pose, dtype=np.float64).copy()
    rx, ry = model.rel[:, 0], model.rel[:, 1]
    radius = float(np.sqrt(np.mean(rx * rx + ry * ry))) if len(rx) else 1.0
    photo: np.ndarray | None = None
    weights = np.ones(len(rx))
    residual = float("nan")
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        a = np.deg2rad(p[2])
        c, s = np.cos(a), np.sin(a)
        qx = p[0] + c * rx + s * ry
        qy = p[1] - s * rx + c * ry
        sample = _sample(image, qx, qy)
        ok = np.isfinite(sample)
        if ok.sum() < 20:
            break
        T = model.value
        u, v = model.norm[:, 0], model.norm[:, 1]
        photo_cols = np.stack([T, T * u, T * v, np.ones_like(T)], axis=1)
        if photo is None:  # initial photometric fit at the starting pose
            photo, *_ = np.linalg.lstsq(photo_cols[ok], sample[ok], rcond=None)
        gain = photo[0] + photo[1] * u + photo[2] * v
        predicted = photo_cols @ photo
        r = np.where(ok, sample - predicted, 0.0)
        # image gradient predicted from the template gradient rotated into the image frame
        gtx, gty = model.grad[:, 0], model.grad[:, 1]
        gix = gain * (c * gtx + s * gty)
        giy = gain * (-s * gtx + c * gty)
        # d q / d a for q = c + R(a) r, R = [[cos, sin], [-sin, cos]]
        dqx = -s * rx + c * ry
        dqy = -c * rx - s * ry
        J = np.concatenate(
            [np.stack([gix, giy, (gix * dqx + giy * dqy) * (np.pi / 180.0)], axis=1),
             -photo_cols], axis=1)
        if it <= robust_after:  # plain least squares while far from the optimum
            weights = ok.astype(np.float64)
        else:
            absr = np.abs(r)
            k = 2.0 * (1.4826 * float(np.median(absr[ok])) + 1e-6)
            weights = np.where(absr <= k, 1.0, k / np.maximum(absr, 1e-12)) * ok
        Jw = J * weights[:, None]
        H = Jw.T @ J
        g = Jw.T @ r
        try:
            delta = -np.linalg.solve(H + 1e-9 * np.eye(7), g)
        except np.linalg.LinAlgError:
            break
        p += delta[:3]
        photo = photo + delta[3:]
        residual = float(np.sqrt(np.sum(weights * r * r) / max(np.sum(weights), 1.0)))
        step_px = np.hypot(delta[0], delta[1]) + abs(np.deg2rad(delta[2])) * radius
        if step_px < tolerance:
            converged = True
            break
    return AlignResult(pose=p, residual=residual, iterations=it, converged=converged)
