"""Texture weighting for the contour fit's bands: block-diagonal whitening, many points at once.

The contour fit (:mod:`vision.edge_contour`) fits hundreds of points per frame, each on a band
of up to ~540 pixels. Weighting each band by the full texture covariance of
:mod:`vision.texture_noise` would factorise a 540 x 540 matrix per point. The texture is
correlated over a few px, so the band is cut along the edge into ``BLOCK`` px pieces and each
piece is weighted by its own covariance, the correlation between pieces left out. On a
straight edge on the camera surface at 1 %, noise-free, the band's Cramér-Rao bound is 0.0024
px with the full covariance, and 8 px blocks reach 0.0025; the unweighted fit's error under
the same model is 0.0057.

Per point (rows of the block's (n, m) arrays, masked by ``wgt``):

1. :func:`texture_rows`: the white noise's and the texture's variances from the residual
   products of pixel pairs within ``TEXTURE_LAG`` px (the pixels of a band lie on one pixel
   grid), and whether the texture is worth weighting;
2. :func:`band_whitening`: the pixels binned by arc length into blocks, each block's
   covariance, its Cholesky factor's inverse; :meth:`BandWhitening.apply` maps a Jacobian and
   a residual to whitened ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.texture_noise import (
    LAG_OFFSETS,
    TEXTURE_LAG,
    correlation,
    solve_texture,
    worth_weighting,
)

BLOCK = 8.0  # px along the edge per block of the block-diagonal covariance


def _grid_positions(dx: np.ndarray, dy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row, the pixels' integer columns and rows from the row's least."""
    ix = np.rint(dx - dx.min(axis=1, keepdims=True)).astype(np.int64)
    iy = np.rint(dy - dy.min(axis=1, keepdims=True)).astype(np.int64)
    return ix, iy


def texture_rows(dx: np.ndarray, dy: np.ndarray, wgt: np.ndarray, res: np.ndarray,
                 grey_in: np.ndarray, grey_out: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(white (n,), texture (n,), weighted (n,) bool): per row, the variances read off the
    residuals ``res`` (n, m) of the pixels at offsets (dx, dy) px with ``wgt`` > 0, and whether
    the texture is worth weighting. ``grey_in`` / ``grey_out``: each pixel's grey from the
    bright region and from the dark one."""
    n, m = res.shape
    reach = int(TEXTURE_LAG)
    ix, iy = _grid_positions(dx, dy)
    ix = ix + reach
    width, height = int(ix.max()) + 1 + reach, int(iy.max()) + 1 + reach
    used = wgt > 0
    rows = np.broadcast_to(np.arange(n)[:, None], (n, m))
    grid = np.full((n, height, width), -1, dtype=np.int64)
    grid[rows[used], iy[used], ix[used]] = np.broadcast_to(np.arange(m), (n, m))[used]
    res_u = np.where(used, res, 0.0)
    s11 = used.sum(axis=1).astype(np.float64)
    b1 = (res_u * res_u).sum(axis=1)
    s12 = np.zeros(n)
    s22 = np.zeros(n)
    b2 = np.zeros(n)
    for ox, oy in LAG_OFFSETS:
        weight = float(correlation(np.array(ox), np.array(oy)))
        if (ox, oy) == (0, 0):
            shared = (grey_in * grey_in + grey_out * grey_out) * weight * used
            products = res_u * res_u
        else:
            partner = grid[rows, iy + oy, ix + ox]
            pair = used & (partner >= 0)
            j = np.where(pair, partner, 0)
            shared = (grey_in * np.take_along_axis(grey_in, j, axis=1)
                      + grey_out * np.take_along_axis(grey_out, j, axis=1)) * (weight * pair)
            products = res_u * np.take_along_axis(res_u, j, axis=1)
        if (ox, oy) == (0, 0):
            s12 += shared.sum(axis=1)
        s22 += (shared * shared).sum(axis=1)
        b2 += (shared * products).sum(axis=1)
    white, texture = solve_texture(s11, s12, s22, b1, b2)
    count = np.maximum(s11, 1.0)
    mean_square = ((grey_in**2 + grey_out**2) * used).sum(axis=1) / count
    return white, texture, worth_weighting(white, texture, mean_square)


@dataclass(frozen=True)
class BandWhitening:
    """Per row: ``index`` (n, B * M) the band column of each block slot (0 for a padding
    slot), ``valid`` (n, B * M) whether the slot holds a pixel, ``inverse`` (n, B, M, M) each
    block's inverse Cholesky factor."""

    index: np.ndarray
    valid: np.ndarray
    inverse: np.ndarray

    def apply(self, jac: np.ndarray, res: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whitened (jac (n, B * M, p), res (n, B * M)) from jac (n, m, p) and res (n, m)."""
        n, blocks, size, _ = self.inverse.shape
        j = np.take_along_axis(jac, self.index[:, :, None], axis=1) * self.valid[:, :, None]
        r = np.take_along_axis(res, self.index, axis=1) * self.valid
        jw = np.matmul(self.inverse, j.reshape(n, blocks, size, -1))
        rw = np.matmul(self.inverse, r.reshape(n, blocks, size, 1))
        return jw.reshape(n, blocks * size, -1), rw.reshape(n, blocks * size)


def band_whitening(dx: np.ndarray, dy: np.ndarray, wgt: np.ndarray, arc: np.ndarray,
                   grey_in: np.ndarray, grey_out: np.ndarray, white: np.ndarray,
                   texture: np.ndarray, half: float) -> BandWhitening | None:
    """The block-diagonal whitening of the rows' bands (arc length within +-``half`` px),
    white noise ``white`` (n,) and relative texture ``texture`` (n,); None if a block's
    covariance does not factorise."""
    n = len(wgt)
    blocks = max(int(np.ceil(2.0 * half / BLOCK)), 1)
    used = wgt > 0
    which = np.clip(np.floor((arc + half) / BLOCK).astype(np.int64), 0, blocks - 1)
    which = np.where(used, which, blocks)
    order = np.argsort(which, axis=1, kind="stable")
    counts = np.stack([(which == b).sum(axis=1) for b in range(blocks)], axis=1)
    size = max(int(counts.max()), 1)
    starts = np.cumsum(counts, axis=1) - counts
    slot = np.arange(size)
    valid = slot[None, None, :] < counts[:, :, None]
    pos = np.where(valid, starts[:, :, None] + slot[None, None, :], 0).reshape(n, -1)
    index = np.take_along_axis(order, pos, axis=1)
    valid = valid.reshape(n, -1)
    ix, iy = _grid_positions(dx, dy)

    def gather(a: np.ndarray) -> np.ndarray:
        return np.take_along_axis(a, index, axis=1).reshape(n, blocks, size)

    bx, by = gather(ix), gather(iy)
    gi, go = gather(grey_in), gather(grey_out)
    ok = valid.reshape(n, blocks, size)
    gi, go = gi * ok, go * ok
    cov = gi[..., :, None] * gi[..., None, :] + go[..., :, None] * go[..., None, :]
    cov *= correlation(bx[..., :, None] - bx[..., None, :], by[..., :, None] - by[..., None, :])
    cov *= texture[:, None, None, None]
    diag = np.where(ok, white[:, None, None], 1.0)  # a padding slot: unit variance, no pixel
    cov[..., np.arange(size), np.arange(size)] += diag
    try:
        factor = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return None
    eye = np.broadcast_to(np.eye(size), factor.shape)
    inverse = np.linalg.solve(factor, eye)
    return BandWhitening(index, valid, inverse)
