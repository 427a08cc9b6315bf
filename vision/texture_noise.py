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
``benchmarks.surface_bound``) the bound is 0.0066 px, the unweighted fit 0.015, the weighted one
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

QUANTISATION = 12.0 ** -0.5  # grey levels rms: an 8-bit frame's noise floor
TEXTURE_LENGTH = 6.0  # px: correlation length of the texture's exponential covariance
TEXTURE_LAG = 3.0  # px: pixel pairs this close estimate the noise's and the texture's variance
TEXTURE_SHARE = 0.05  # texture variance / white noise variance below which nothing is weighted
TEXTURE_FLOOR = 0.0035  # texture's relative std (of its region's grey): nothing weighted below


# pixel offsets (dx, dy) of the pairs within TEXTURE_LAG px, one of each +- pair, (0, 0) first
LAG_OFFSETS = tuple((dx, dy) for dy in range(int(TEXTURE_LAG) + 1)
                    for dx in range(-int(TEXTURE_LAG), int(TEXTURE_LAG) + 1)
                    if not (dy == 0 and dx < 0) and dx * dx + dy * dy <= TEXTURE_LAG**2)


def correlation(ox: np.ndarray, oy: np.ndarray) -> np.ndarray:
    """The texture's correlation exp(-d / TEXTURE_LENGTH) at pixel offsets (ox, oy) px."""
    return np.exp(-np.hypot(ox, oy) / TEXTURE_LENGTH)


def read_texture(products: np.ndarray, shared: np.ndarray, diagonal: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(white, texture) over the last axis of pixel pairs: the least-squares fit of the pairs'
    residual products on ``white * diagonal + texture * shared`` (``diagonal`` 1 for a pixel
    with itself; a pair left out has all three 0). The white noise's variance is at least the
    8-bit floor's, the texture's relative variance at least 0."""
    return solve_texture((diagonal * diagonal).sum(-1), (diagonal * shared).sum(-1),
                         (shared * shared).sum(-1), (diagonal * products).sum(-1),
                         (shared * products).sum(-1))


def solve_texture(s11: np.ndarray, s12: np.ndarray, s22: np.ndarray, b1: np.ndarray,
                  b2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_texture` from its normal equations' sums: ``s11`` = sum diagonal^2,
    ``s12`` = sum diagonal shared, ``s22`` = sum shared^2, ``b1`` = sum diagonal products,
    ``b2`` = sum shared products."""
    det = np.maximum(s11 * s22 - s12 * s12, 1e-300)
    white = (s22 * b1 - s12 * b2) / det
    texture = (s11 * b2 - s12 * b1) / det
    return np.maximum(white, QUANTISATION**2), np.maximum(texture, 0.0)


def worth_weighting(white: np.ndarray, texture: np.ndarray, mean_square_grey: np.ndarray
                    ) -> np.ndarray:
    """Whether a texture of relative variance ``texture`` on regions of mean squared grey
    ``mean_square_grey`` is strong enough, against white noise of variance ``white``, to
    weight the fit by it."""
    return (texture > TEXTURE_FLOOR**2) & (texture * mean_square_grey > TEXTURE_SHARE * white)


def _grid(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pixels' integer columns and rows from the least: they lie on one pixel grid."""
    return (np.rint(px - px.min()).astype(np.int64), np.rint(py - py.min()).astype(np.int64))


def _pairs(px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i <= j) of pixels within TEXTURE_LAG px of each other."""
    ix, iy = _grid(px, py)
    grid = np.full((iy.max() + 1, ix.max() + 1), -1, dtype=np.int64)
    grid[iy, ix] = np.arange(len(px))
    first, second = [], []
    for dx, dy in LAG_OFFSETS:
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
    shared = (grey_in[i] * grey_in[j] + grey_out[i] * grey_out[j]) * correlation(
        px[i] - px[j], py[i] - py[j])
    white_a, texture_a = read_texture(res[i] * res[j], shared, (i == j).astype(np.float64))
    white, texture = float(white_a), float(texture_a)
    if not worth_weighting(white_a, texture_a, np.mean(grey_in**2 + grey_out**2)):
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
    table = correlation(ox, oy).ravel()
    flat = (iy[:, None] - iy[None, :] + wy) * (2 * wx + 1) + (ix[:, None] - ix[None, :] + wx)
    return table[flat]
