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

1. :func:`vision.texture_noise.texture_rows`: the white noise's and the texture's variances
   from the residual products of pixel pairs within ``TEXTURE_LAG`` px (the pixels of a band
   lie on one pixel grid), and whether the texture is worth weighting;
2. :func:`band_whitening`: the pixels binned by arc length into blocks, each block's
   covariance, its Cholesky factor's inverse; :meth:`BandWhitening.apply` maps a Jacobian and
   a residual to whitened ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vision.texture_noise import correlation, grid_positions

BLOCK = 8.0  # px along the edge per block of the block-diagonal covariance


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
    ix, iy = grid_positions(dx, dy)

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
