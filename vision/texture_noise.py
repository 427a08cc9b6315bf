"""Surface texture as correlated noise: the covariance a corner fit weights its pixels by.

A surface's texture (grain, print, a photograph's detail) adds to every pixel a grey level that
is correlated over a few px and scales with the region's own grey level. An unweighted fit
treats it as white noise, and a patch of texture beside an edge then moves the edge. Modelled
as Gaussian noise of covariance

    C = w2 I + c2 (G_in G_in^T + G_out G_out^T) * exp(-d / TEXTURE_LENGTH)

(``*`` element-wise; ``d`` px between two pixels; ``G_in`` / ``G_out`` each pixel's grey level
from the wedge's region and from the rest, so that the two regions' textures are independent
and scale with their grey), the weighted fit ``min r^T C^-1 r`` comes close to the Cramér-Rao
bound of that model: on photo-textured corners (1 % texture, noise-free; evaluation seeds,
``benchmarks.corner_bound``) the bound is 0.0062 px, the unweighted fit 0.015, the weighted one
0.0076.

``w2`` (the white noise's variance) and ``c2`` (the texture's relative variance) are read off
the unweighted fit's residual: least squares of the products ``r_i r_j`` of pixel pairs within
``TEXTURE_LAG`` px on their expectations. The exponential's length is fixed: 3-12 px gave the
same figures on the development seeds. Where the texture's variance is under
``TEXTURE_SHARE`` of the white noise's, or its relative std under ``TEXTURE_FLOOR``, the fit
stays unweighted: a step drawn with a profile of its own (the corpus's own renderer filters
after sampling) leaves a residual that reads as texture of up to 0.31 % on the development
seeds, and weighting it made a noise-free L-corner 0.010 -> 0.017 px.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import LinAlgError, cholesky

from vision.edge_contour import QUANTISATION

TEXTURE_LENGTH = 6.0  # px: correlation length of the texture's exponential covariance
TEXTURE_LAG = 3.0  # px: pixel pairs this close estimate the noise's and the texture's variance
TEXTURE_SHARE = 0.05  # texture variance / white noise variance below which nothing is weighted
TEXTURE_FLOOR = 0.0035  # texture's relative std (of its region's grey): nothing weighted below


def _grid(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixels' integer columns and rows from the least: they lie on one pixel grid."""
    return (np.rint(px - px.min()).astype(np.int64), np.rint(py - py.min()).astype(np.int64))


def _pairs(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i <= j) of pixels within TEXTURE_LAG px of each other."""
    ix, iy = _grid(px, py)
    grid = np.full((iy.max() + 1, ix.max() + 1), -1, dtype=np.int64)
    grid[iy, ix] = np.arange(len(px))
    reach = int(TEXTURE_LAG)
    first, second = [], []
    for dy in range(0, reach + 1):
        for dx in range(-reach, reach + 1):
            if (dy == 0 and dx < 0) or dx * dx + dy * dy > TEXTURE_LAG**2:
                continue
            x2, y2 = ix + dx, iy + dy
            inside = (x2 >= 0) & (x2 < grid.shape[1]) & (y2 < grid.shape[0])
            j = np.full(len(px), -1, dtype=np.int64)
            j[inside] = grid[y2[inside], x2[inside]]
            keep = j >= 0
            first.append(np.flatnonzero(keep))
            second.append(j[keep])
    return np.concatenate(first), np.concatenate(second)


def texture_whitening(px: np.ndarray, py: np.ndarray, res: np.ndarray, grey_in: np.ndarray,
                      grey_out: np.ndarray) -> np.ndarray | None:
    """The lower Cholesky factor of the texture-and-noise covariance C (m, m) of the pixels at
    (px, py) px, from an unweighted fit's residuals ``res`` (grey levels) and each pixel's grey
    from the wedge's region and from the rest; None when the texture is too weak to weight."""
    i, j = _pairs(px, py)
    d = np.hypot(px[i] - px[j], py[i] - py[j])
    shared = (grey_in[i] * grey_in[j] + grey_out[i] * grey_out[j]) * np.exp(-d / TEXTURE_LENGTH)
    design = np.stack([(i == j).astype(np.float64), shared], axis=1)
    (white, texture), *_ = np.linalg.lstsq(design, res[i] * res[j], rcond=None)
    white = max(float(white), QUANTISATION**2)
    texture = max(float(texture), 0.0)
    if texture <= TEXTURE_FLOOR**2 or (
            texture * float(np.mean(grey_in**2 + grey_out**2)) <= TEXTURE_SHARE * white):
        return None
    cov = np.outer(grey_in, grey_in)
    cov += np.outer(grey_out, grey_out)
    cov *= _kernel(px, py)
    cov *= texture
    cov[np.diag_indices_from(cov)] += white
    try:
        return np.asarray(cholesky(cov, lower=True, overwrite_a=True, check_finite=False))
    except LinAlgError:
        return None


def _kernel(px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """exp(-d / TEXTURE_LENGTH) (m, m) between the pixels, looked up by their integer offsets."""
    ix, iy = _grid(px, py)
    wx, wy = int(ix.max()), int(iy.max())
    oy, ox = np.mgrid[-wy:wy + 1, -wx:wx + 1]
    table = np.exp(-np.hypot(ox, oy) / TEXTURE_LENGTH).ravel()
    flat = (iy[:, None] - iy[None, :] + wy) * (2 * wx + 1) + (ix[:, None] - ix[None, :] + wx)
    return table[flat]
