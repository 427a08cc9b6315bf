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
and Tukey re-weighting (after a least-median-of-squares photometric start) so occluded
pixels lose their pull. The image is sampled with Catmull-Rom bicubic interpolation at the
posed template pixels; the geometric Jacobian uses the template's
gradient rotated into the image (an ESM-style constant-Jacobian approximation), which changes
only the convergence path, not the least-squares optimum. A template-Laplacian column absorbs
a blur difference between template and image, and pixels next to clipped (0/255) pixels are
left out. This module holds the alignment model, the sampling and the robust weights; the
iteration itself, for several poses at once, is :func:`vision._align.align`.
"""

from __future__ import annotations

import functools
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


def quadratic_peak(values: np.ndarray) -> tuple[np.ndarray, float, bool]:
    """Peak (3,) in grid steps, its fitted value and whether the quadric gave it, from 27
    similarities on ``_GRID``.

    Falls back to the best grid cell (third value False) when the fitted quadric is not
    concave or its stationary point lies outside the neighbourhood (|step| > 1 in any
    coordinate).
    """
    a = _PINV @ values
    grad = a[1:4]
    hess = np.array([[2 * a[4], a[5], a[6]], [a[5], 2 * a[7], a[8]], [a[6], a[8], 2 * a[9]]])
    # cv2's symmetric eigen-solver and LU cost a fifth of numpy's at 3x3
    eig = cv2.eigen(hess)[1]
    solved, z = (False, None) if float(eig.max()) >= -1e-9 else cv2.solve(hess, -grad[:, None])
    if not solved or z is None or float(np.abs(z).max()) > 1.0:
        best = int(np.argmax(values))
        return _GRID[best].copy(), float(values[best]), False
    z = z.reshape(-1)
    value = float(a[0] + grad @ z + 0.5 * z @ hess @ z)
    return z, value, True


def eq9_refine(
    field: sim.DirectionField,
    rel: np.ndarray,
    unit: np.ndarray,
    poses: np.ndarray,
    angle_step: float,
    ignore_polarity: bool,
    climbs: int = 3,
    climb_above: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Poses (P, 3) refined by the eq. (9) fit on a (1 px, 1 px, ``angle_step`` deg) grid,
    and their fitted similarities (P,); one ``sim.scores`` call per round for all poses.

    A pose whose fit fell back to a neighbouring grid cell (the similarity is not
    quadratic over +-1 px when the pose is a cell or more off) is refitted about that
    cell, up to ``climbs`` fits in all, so it climbs to the peak instead of stopping a
    step short of it. Poses whose fitted similarity is below ``climb_above`` (they will be
    dropped anyway) do not climb.
    """
    steps = np.array([1.0, 1.0, angle_step])
    pose = np.array(poses, dtype=np.float64).reshape(-1, 3)
    value = np.zeros(len(pose))
    todo = np.arange(len(pose))
    for _ in range(max(int(climbs), 1)):
        grid = (pose[todo][:, None, :] + _GRID[None] * steps).reshape(-1, 3)
        values = sim.scores(field, rel, unit, grid, ignore_polarity).reshape(len(todo), -1)
        again = []
        for k, row in zip(todo.tolist(), values, strict=True):
            z, value[k], fitted = quadratic_peak(row)
            pose[k] += z * steps
            if not fitted and np.any(z != 0.0) and value[k] >= climb_above:
                again.append(k)
        if not again:
            break
        todo = np.array(again)
    return pose, value


@dataclass(frozen=True)
class AlignModel:
    """Template edge-band pixels for the photometric alignment at one pyramid level.

    Arrays are stored one row per quantity (N pixels along the last axis), which keeps the
    per-iteration arithmetic on contiguous rows. ``rel``: (2, N) offsets x, y of the pixels
    from the template origin (level px); ``grad``: (2, N) template 5-tap gradients gx, gy;
    ``cols``: (5, N) photometric design rows ``T, T u, T v, 1, L`` with T the template grey
    level, (u, v) = rel scaled to about [-1, 1] (spatial gain terms) and L the template
    Laplacian (to first order a blur difference between template and image adds a multiple
    of it); ``basis``: (3, N) ``1, u, v``, so the local gain is ``photometric[:3] @ basis``;
    ``radius``: RMS length of ``rel`` (px), converting an angle step into a pixel motion;
    ``neighbours``: (N, K) indices of the pixels within ``NEIGHBOUR_RADIUS`` of each (itself
    where there is none), so a rejection can be spread to them.
    """

    rel: np.ndarray
    grad: np.ndarray
    cols: np.ndarray
    basis: np.ndarray
    radius: float
    neighbours: np.ndarray | None = None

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
        rel = np.stack([xs - origin[0], ys - origin[1]]).astype(np.float64)
        norm = rel / (max(w, h) / 2.0)
        value = template[ys, xs].astype(np.float64)
        lap = cv2.Laplacian(template.astype(np.float32), cv2.CV_32F, ksize=1)[ys, xs]
        one = np.ones_like(value)
        radius = float(np.sqrt(np.mean(rel[0] ** 2 + rel[1] ** 2))) if len(xs) else 1.0
        return cls(
            rel=rel,
            grad=np.stack([gx[ys, xs], gy[ys, xs]]).astype(np.float64),
            cols=np.stack([value, value * norm[0], value * norm[1], one,
                           lap.astype(np.float64)]),
            basis=np.stack([one, norm[0], norm[1]]),
            radius=radius,
            neighbours=_neighbours(xs, ys, (h, w)),
        )


#: pixels within this distance (px) of a rejected alignment pixel are left out with it
NEIGHBOUR_RADIUS = 2.5


def _neighbours(xs: np.ndarray, ys: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Indices (N, K) of the chosen pixels within ``NEIGHBOUR_RADIUS`` of each chosen pixel
    (xs, ys) (the pixel itself where a neighbour is not chosen). The relation is symmetric:
    j is among i's neighbours exactly when i is among j's."""
    index = np.full(shape, -1, np.int64)
    index[ys, xs] = np.arange(len(xs))
    r = int(NEIGHBOUR_RADIUS)
    d = np.arange(-r, r + 1)
    dx, dy = (a.reshape(-1) for a in np.meshgrid(d, d))
    keep = dx * dx + dy * dy <= NEIGHBOUR_RADIUS ** 2
    nx = np.clip(xs[:, None] + dx[keep][None, :], 0, shape[1] - 1)
    ny = np.clip(ys[:, None] + dy[keep][None, :], 0, shape[0] - 1)
    out = index[ny, nx]
    self_index = np.broadcast_to(np.arange(len(xs))[:, None], out.shape)
    return np.where(out >= 0, out, self_index)


def catmull_rom(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bicubic (Catmull-Rom, a = -0.5) samples of ``image`` at points (N,), float64.

    Not ``cv2.remap``: it rounds sub-pixel positions to 1/32 px and its cubic (a = -0.75)
    does not reproduce linear ramps, which together bias a pose by up to 0.05 px when all
    samples share one sub-pixel phase (a die at 0 or 90 degrees). Catmull-Rom reproduces
    quadratics exactly. Points are clamped to the image.
    """
    return sample_points(image, np.stack([np.asarray(x, np.float64), np.asarray(y, np.float64)]))


def sample_points(image: np.ndarray, q: np.ndarray) -> np.ndarray:
    """:func:`catmull_rom` at points ``q`` (2, N) = (x, y): one (16, N) gather of the 4x4
    neighbourhoods, then the separable weights by ``einsum``."""
    h, w = image.shape
    qc = np.minimum(np.maximum(q, 1.0), np.array([[w - 2.000001], [h - 2.000001]]))
    iq = qc.astype(np.int64)
    wts = _cr_weights(qc - iq)  # (4, 2, N)
    base = (iq[1] - 1) * w + (iq[0] - 1)
    block = image.reshape(-1).take(base + _block_offsets(w)).reshape(4, 4, -1)
    out: np.ndarray = np.einsum("ijn,jn,in->n", block, wts[:, 0, :], wts[:, 1, :])
    return out


@functools.lru_cache(maxsize=16)
def _block_offsets(width: int) -> np.ndarray:
    """Flat offsets (16, 1) of a 4x4 block in an image ``width`` px wide, row by row."""
    return (np.arange(4)[:, None] * width + np.arange(4)[None, :]).reshape(-1, 1)


def _cr_weights(t: np.ndarray) -> np.ndarray:
    """Catmull-Rom weights (4, ...) for taps at -1, 0, 1, 2 and fractional offsets t (...):
    the cubic polynomials ``_CR_COEFFS @ (1, t, t^2, t^3)``."""
    flat = t.reshape(-1)
    powers = np.empty((4, flat.size))
    powers[0] = 1.0
    powers[1] = flat
    np.multiply(flat, flat, out=powers[2])
    np.multiply(powers[2], flat, out=powers[3])
    out: np.ndarray = (_CR_COEFFS @ powers).reshape(4, *t.shape)
    return out


# Catmull-Rom (a = -0.5) tap weights as polynomials in t, rows: taps -1, 0, 1, 2
_CR_COEFFS = np.array([[0.0, -0.5, 1.0, -0.5],  # (2 t^2 - t^3 - t) / 2
                       [1.0, 0.0, -2.5, 1.5],  # 1.5 t^3 - 2.5 t^2 + 1
                       [0.0, 0.5, 2.0, -1.5],  # (4 t^2 + t - 3 t^3) / 2
                       [0.0, 0.0, -0.5, 0.5]])  # (t^3 - t^2) / 2


def presmooth(image: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing (float32) applied identically to template and image before the
    alignment: it removes the frequencies that sub-pixel interpolation gets wrong (an area-
    sampled edge is not band-limited, and at 0/90 degrees every sample has the same sub-pixel
    phase, so interpolation errors add up instead of averaging out)."""
    img: np.ndarray = image.astype(np.float32, copy=False)
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigmaX=sigma, sigmaY=sigma,
                               borderType=cv2.BORDER_REPLICATE)
    return img


def clipped_mask(image: np.ndarray) -> np.ndarray | None:
    """uint8 mask of pixels within 2 px of a clipped (0 or 255) pixel, or None if none."""
    lo, hi = cv2.minMaxLoc(image)[:2]
    if lo > 0.5 and hi < 254.5:
        return None
    bad = (image >= 254.5) | (image <= 0.5)
    return cv2.dilate(bad.astype(np.uint8), np.ones((5, 5), np.uint8))


def _median(values: np.ndarray, max_count: int = 800) -> float:
    """Median of (an evenly strided subsample of at most ~``max_count`` of) ``values``."""
    if values.size == 0:
        return 0.0
    sub = values[:: max(values.size // max_count, 1)]
    k = sub.size // 2
    return float(np.partition(sub, k)[k])


def median_abs(values: np.ndarray, max_count: int = 800) -> float:
    """Median of ``|values|`` (any shape) over an evenly strided subsample of at most
    ~``max_count`` of them (the upper median for an even count)."""
    flat = values.reshape(-1)
    return _median(np.abs(flat[:: max(flat.size // max_count, 1)]), max_count)


def tukey(residual: np.ndarray, sigma: float | np.ndarray) -> np.ndarray:
    """Tukey biweight weights for residuals, tuning constant 4.685 sigma."""
    t = np.minimum(np.abs(residual) * (1.0 / (4.685 * sigma + 1e-9)), 1.0)
    t *= t
    return np.square(1.0 - t)


def huber(residual: np.ndarray, sigma: float | np.ndarray) -> np.ndarray:
    """Huber weights for residuals, k = 2 sigma (convex: one minimum, bounded bias)."""
    k = 2.0 * sigma + 1e-9
    return np.minimum(1.0, k / np.maximum(np.abs(residual), 1e-12))


def _solve(a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Solution of the small system ``(a + 1e-9 I) x = b`` (LU; ``cv2.solve`` costs a fifth
    of ``np.linalg.solve`` at this size), or None if it is singular."""
    reg = a.copy()
    reg.flat[:: len(a) + 1] += 1e-9
    ok, x = cv2.solve(reg, b.reshape(-1, 1), flags=cv2.DECOMP_LU)
    if not ok:
        return None
    out: np.ndarray = x.reshape(-1)
    return out


@functools.lru_cache(maxsize=32)
def _lmeds_pairs(n: int, count: int = 40) -> tuple[np.ndarray, np.ndarray]:
    """Fixed pseudo-random pixel pairs (i, j) for the least-median-of-squares start."""
    rng = np.random.default_rng(0)
    i = rng.integers(0, n, count)
    j = rng.integers(0, n, count)
    i.flags.writeable = False
    j.flags.writeable = False
    return i, j


#: least |gain| (image contrast over the template's) a least-median start may take
MIN_GAIN = 0.25


def robust_photometric(cols: np.ndarray, sample: np.ndarray, rounds: int = 1) -> np.ndarray:
    """Photometric parameters, robust to occlusion.

    Least median of squares over 40 random pixel pairs (those implying a gain of at least
    ``MIN_GAIN`` in magnitude) gives a gain and offset that ignore up to half of the pixels;
    ``rounds`` of Tukey-reweighted least squares over all columns follow (one is enough: the
    alignment re-fits all five parameters every step). (Plain
    least squares first would let an occluded quarter skew gain and offset so much that every
    pixel looks like an outlier afterwards.) ``cols`` rows (5, N): T, T u, T v, 1, Laplacian.
    """
    T = cols[0]
    n = len(T)
    photo = np.zeros(cols.shape[0])
    photo[0] = 1.0
    i, j = _lmeds_pairs(n)
    dt = T[j] - T[i]
    good = np.abs(dt) > 10.0
    gain = (sample[j[good]] - sample[i[good]]) / dt[good]
    # a gain near 0 "explains" every flat pixel: with half of the template's edge band on
    # background (its margin, plus a broken-off part of the die) it would win the median
    # and the alignment would then slide freely; such pairs are not candidates
    plausible = np.abs(gain) >= MIN_GAIN
    i, gain = i[good][plausible], gain[plausible]
    if len(gain):
        offset = sample[i] - gain * T[i]
        sub = np.arange(0, n, max(n // 200, 1))  # the median of 200 pixels is enough
        dev = np.abs(sample[None, sub] - gain[:, None] * T[None, sub] - offset[:, None])
        k = dev.shape[1] // 2
        med = np.partition(dev, k, axis=1)[:, k]
        best = int(np.argmin(med))
        photo[0], photo[3] = gain[best], offset[best]
    for _ in range(rounds):
        r = sample - photo @ cols
        w = tukey(r, 1.4826 * _median(np.abs(r)))
        cw = cols * w
        x = _solve(cw @ cols.T, cw @ sample)
        if x is None:
            break
        photo = x
    return photo


def nearest(mask: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Nearest-pixel samples of a uint8 mask at points (N,); 1 outside."""
    mx = x.astype(np.float32).reshape(1, -1)
    my = y.astype(np.float32).reshape(1, -1)
    out = cv2.remap(mask, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=1)
    return out.reshape(-1)
