"""Edges on textured surfaces: the contour fit weighted by the texture's block covariance.

Scenes: the corpus's straight and curved edges (development seeds) drawn on surfaces textured
by real photographs (:mod:`benchmarks.corpus.surfaces`). Each accuracy limit fails with the
weighting switched off (``TEXTURE_SHARE`` huge: the figures quoted "unweighted").
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import surface_bound
from benchmarks import vision_corpus as vc
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import scenes as cs
from benchmarks.corpus import surfaces as surf
from vision.edge_texture import BLOCK, band_whitening
from vision.texture_noise import correlation, texture_rows

SEEDS = DEV_SEEDS[:4]


@pytest.mark.parametrize(("kind", "limit"), [("straight", 0.0048), ("curved", 0.0045)])
def test_edges_on_photo_textured_surfaces(kind: str, limit: float) -> None:
    # camera and coins surfaces at 1 %, noise-free, mean of the two: straight 0.0036 px
    # (unweighted 0.0060; the bound of the band, benchmarks.surface_bound.edge_bound, 0.0027),
    # curved 0.0034 (unweighted 0.0055)
    e = [np.mean(vc.edge_errors(surf.Surface(photo, 0.01), SEEDS, cs.Condition(0.8, 0.0), kind))
         for photo in ("camera", "coins")]
    assert np.mean(e) <= limit, e


def test_the_edge_bound_grows_with_texture_and_noise() -> None:
    cov = surface_bound.texture_autocovariance("camera", np.random.default_rng(1), crops=10)
    bounds = [surface_bound.edge_bound(cov, c, n)
              for c, n in ((0.0, 0.0), (0.0, 1.0), (0.01, 0.0), (0.01, 1.0))]
    # quantisation only, white noise, texture, both: about 0.0009, 0.0037, 0.0024, 0.0048 px
    assert bounds[0] < bounds[1] < bounds[3] and bounds[0] < bounds[2] < bounds[3], bounds
    assert 0.0005 <= bounds[0] <= 0.0015, bounds


def _bands(n: int) -> tuple[np.ndarray, ...]:
    """n bands of 11 x 49 px about a vertical edge at x = 0: offsets, arc length, the two
    regions' greys (60 left, 180 right, a 1 px ramp between), all pixels used."""
    ys, xs = np.mgrid[-24:25, -5:6]
    dx = np.tile(xs.ravel() + 0.3, (n, 1))
    dy = np.tile(ys.ravel() - 0.2, (n, 1))
    inside = np.clip(dx + 0.5, 0.0, 1.0)
    return dx, dy, np.ones_like(dx), dy.copy(), 180.0 * inside, 60.0 * (1.0 - inside)


def test_white_noise_is_not_weighted() -> None:
    dx, dy, wgt, _arc, grey_in, grey_out = _bands(6)
    res = np.random.default_rng(3).normal(0.0, 1.0, dx.shape)
    _white, _texture, weighted = texture_rows(dx, dy, wgt, res, grey_in, grey_out)
    assert not weighted.any()


def _block_covariance(dx: np.ndarray, dy: np.ndarray, grey_in: np.ndarray,
                      grey_out: np.ndarray, white: float, texture: float) -> np.ndarray:
    """The model's covariance of one band with the blocks' independence (BLOCK px along)."""
    same = np.floor((dy[:, None] + 24.0) / BLOCK) == np.floor((dy[None, :] + 24.0) / BLOCK)
    shape = np.outer(grey_in, grey_in) + np.outer(grey_out, grey_out)
    cov = texture * shape * correlation(dx[:, None] - dx[None, :], dy[:, None] - dy[None, :])
    return np.where(same, cov, 0.0) + white * np.eye(len(dx))


def test_texture_is_read_and_whitened() -> None:
    # residuals drawn from the model (white variance 1, texture 1 %): the texture is read
    # back within 2x, and the whitened residuals have unit variance
    n = 8
    dx, dy, wgt, arc, grey_in, grey_out = _bands(n)
    cov = _block_covariance(dx[0], dy[0], grey_in[0], grey_out[0], 1.0, 1e-4)
    draw = np.linalg.cholesky(cov)
    res = (draw @ np.random.default_rng(5).normal(size=(dx.shape[1], n))).T
    _white, texture, weighted = texture_rows(dx, dy, wgt, res, grey_in, grey_out)
    assert weighted.all()
    assert 0.5e-4 <= np.mean(texture) <= 2e-4, texture
    whitening = band_whitening(dx, dy, wgt, arc, grey_in, grey_out, np.ones(n),
                               np.full(n, 1e-4), 24.0)
    assert whitening is not None
    jac = np.zeros((*dx.shape, 1))
    _jw, rw = whitening.apply(jac, res)
    spread = rw[whitening.valid].std()
    assert 0.9 <= spread <= 1.1, spread  # unweighted: the residuals' std is 1.6
