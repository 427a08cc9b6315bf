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


def worth_weighting(white: np.ndarray, texture: np.ndarray, mean_square_grey: np.ndarray
                    ) -> np.ndarray:
    """Whether a texture of relative variance ``texture`` on regions of mean squared grey
    ``mean_square_grey`` is strong enough, against white noise of variance ``white``, to
    weight the fit by it."""
    return (texture > TEXTURE_FLOOR**2) & (texture * mean_square_grey > TEXTURE_SHARE * white)


def grid_positions(dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of (n, m) pixel offsets (px, on one pixel grid), the integer columns and rows
    from the row's least."""
    ix = np.rint(dx - dx.min(axis=1, keepdims=True)).astype(np.int64)
    iy = np.rint(dy - dy.min(axis=1, keepdims=True)).astype(np.int64)
    return ix, iy


def texture_rows(dx: np.ndarray, dy: np.ndarray, wgt: np.ndarray, res: np.ndarray,
                 grey_in: np.ndarray, grey_out: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(white (n,), texture (n,), weighted (n,) bool): per row, the white noise's variance
    (at least the 8-bit floor's) and the texture's relative variance (at least 0), read off
    the residuals ``res`` (n, m) of the pixels at offsets (dx, dy) px with ``wgt`` > 0 by least
    squares on the products of the pairs within TEXTURE_LAG px, and whether the texture is
    worth weighting. ``grey_in`` / ``grey_out``: each pixel's grey from the wedge's (bright)
    region and from the rest."""
    n, m = res.shape
    reach = int(TEXTURE_LAG)
    ix, iy = grid_positions(dx, dy)
    ix = ix + reach
    width, height = int(ix.max()) + 1 + reach, int(iy.max()) + 1 + reach
    used = wgt > 0
    rows = np.broadcast_to(np.arange(n)[:, None], (n, m))
    grid = np.full((n, height, width), -1, dtype=np.int64)
    grid[rows[used], iy[used], ix[used]] = np.broadcast_to(np.arange(m), (n, m))[used]
    res_u = np.where(used, res, 0.0)
    # normal equations of products = white * [same pixel] + texture * shared, summed per row
    s11 = used.sum(axis=1).astype(np.float64)
    b1 = (res_u * res_u).sum(axis=1)
    s12 = ((grey_in * grey_in + grey_out * grey_out) * used).sum(axis=1)
    s22 = np.zeros(n)
    b2 = np.zeros(n)
    for ox, oy in LAG_OFFSETS:
        if (ox, oy) == (0, 0):
            shared = (grey_in * grey_in + grey_out * grey_out) * used
            products = res_u * res_u
        else:
            partner = grid[rows, iy + oy, ix + ox]
            pair = used & (partner >= 0)
            j = np.where(pair, partner, 0)
            shared = (grey_in * np.take_along_axis(grey_in, j, axis=1)
                      + grey_out * np.take_along_axis(grey_out, j, axis=1)) * pair
            shared *= float(correlation(np.array(ox), np.array(oy)))
            products = res_u * np.take_along_axis(res_u, j, axis=1)
        s22 += (shared * shared).sum(axis=1)
        b2 += (shared * products).sum(axis=1)
    det = np.maximum(s11 * s22 - s12 * s12, 1e-300)
    white = np.maximum((s22 * b1 - s12 * b2) / det, QUANTISATION**2)
    texture = np.maximum((s11 * b2 - s12 * b1) / det, 0.0)
    mean_square = s12 / np.maximum(s11, 1.0)
    return white, texture, worth_weighting(white, texture, mean_square)


def texture_whitening(px: np.ndarray, py: np.ndarray, res: np.ndarray, grey_in: np.ndarray,
                      grey_out: np.ndarray) -> np.ndarray | None:
    """The lower Cholesky factor of the texture-and-noise covariance C (m, m) of the pixels at
    (px, py) px, from an unweighted fit's residuals ``res`` (grey levels) and each pixel's grey
    from the wedge's region and from the rest; None when the texture is too weak to weight."""
    white_a, texture_a, weighted = texture_rows(px[None], py[None], np.ones((1, len(px))),
                                                res[None], grey_in[None], grey_out[None])
    if not weighted[0]:
        return None
    white, texture = float(white_a[0]), float(texture_a[0])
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
    ix, iy = (a[0] for a in grid_positions(px[None], py[None]))
    wx, wy = int(ix.max()), int(iy.max())
    oy, ox = np.mgrid[-wy:wy + 1, -wx:wx + 1]
    table = correlation(ox, oy).ravel()
    flat = (iy[:, None] - iy[None, :] + wy) * (2 * wx + 1) + (ix[:, None] - ix[None, :] + wx)
    return table[flat]
