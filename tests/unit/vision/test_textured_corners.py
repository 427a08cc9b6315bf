"""Corners on textured surfaces: the fit weighted by the texture's estimated covariance.

Scenes: the corpus's corners (development seeds) drawn on surfaces textured by real photographs
(:mod:`benchmarks.corpus.surfaces`). Each accuracy limit fails with the weighting switched off
(``TEXTURE_SHARE`` huge: the figures quoted "unweighted").
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import surface_bound
from benchmarks import vision_corpus as vc
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import scenes as cs
from benchmarks.corpus import surfaces as surf
from vision.intersections import fit_intersections
from vision.texture_noise import TEXTURE_LENGTH, texture_whitening

SEEDS = DEV_SEEDS[:8]


@pytest.mark.parametrize(("photo", "noise", "limit"),
                         [("camera", 0.0, 0.011), ("coins", 0.0, 0.014), ("coins", 1.0, 0.02)])
def test_l_corners_on_a_photo_textured_surface(photo: str, noise: float, limit: float) -> None:
    # every region textured at 1 % by its own crop of the photo: noise-free camera 0.0074 px
    # mean, coins 0.0115 (unweighted 0.023, 0.024); coins at noise 1 0.0156 (unweighted 0.023)
    e = vc.corner_errors(surf.Surface(photo, 0.01), SEEDS, cs.Condition(0.8, noise), "L")
    assert np.mean(e) <= limit, e


@pytest.mark.parametrize("surface", [surf.Surface("camera", 0.0), surf.Surface("camera", 0.01)])
def test_only_a_textured_corner_is_weighted(surface: surf.Surface) -> None:
    for kind in ("L", "X"):
        for sc in cs.corners(surface, SEEDS[:4], cs.Condition(0.8, 1.0), kind):
            found = fit_intersections(sc.image, np.rint(sc.truth["point"])[None, :])[0]
            assert found is not None and found[1] is not None
            assert found[1].textured is (surface.contrast > 0), (kind, surface)


def _band_pixels() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A 30 x 14 px band about a vertical edge at x = 0: coordinates and the two regions'
    grey levels (60 left, 180 right, a 1 px ramp between)."""
    ys, xs = np.mgrid[-15:15, -7:7]
    px, py = xs.ravel() + 0.3, ys.ravel() - 0.2
    inside = np.clip(px + 0.5, 0.0, 1.0)
    return px, py, 180.0 * inside, 60.0 * (1.0 - inside)


def test_white_noise_is_not_weighted() -> None:
    px, py, grey_in, grey_out = _band_pixels()
    for seed in range(5):
        res = np.random.default_rng(seed).normal(0.0, 1.0, len(px))
        assert texture_whitening(px, py, res, grey_in, grey_out) is None


def test_the_texture_covariance_is_read_off_the_residual() -> None:
    # residuals drawn from the model's own covariance: white variance 1, texture 1 % (1.8 grey
    # levels on the bright side); the estimate is read back from the returned factor, whose
    # off-diagonal part is the texture's alone
    px, py, grey_in, grey_out = _band_pixels()
    dist = np.hypot(px[:, None] - px[None, :], py[:, None] - py[None, :])
    shape = (np.outer(grey_in, grey_in) + np.outer(grey_out, grey_out)) * np.exp(
        -dist / TEXTURE_LENGTH)
    cov = 1e-4 * shape + np.eye(len(px))
    draw = np.linalg.cholesky(cov)
    texture = []
    for seed in range(10):
        res = draw @ np.random.default_rng(seed).normal(size=len(px))
        factor = texture_whitening(px, py, res, grey_in, grey_out)
        assert factor is not None
        est = factor @ factor.T
        texture.append(np.mean(est[shape > 1e4] - np.eye(len(px))[shape > 1e4])
                       / np.mean(shape[shape > 1e4]))
    # mean 0.78e-4 over these draws: within a factor 2 of the truth
    assert 0.5e-4 <= np.mean(texture) <= 1.5e-4, texture


def test_the_apex_bound_grows_with_texture_and_noise() -> None:
    cov = surface_bound.texture_autocovariance("camera", np.random.default_rng(1), crops=10)
    seed = SEEDS[0]
    bounds = [surface_bound.apex_bound("L", seed, cov, c, n)
              for c, n in ((0.0, 0.0), (0.0, 1.0), (0.01, 0.0), (0.01, 1.0))]
    # quantisation only, white noise, texture, both: 0.0019, 0.0072, 0.0049, 0.010 px
    assert bounds[0] < bounds[1] < bounds[3] and bounds[0] < bounds[2] < bounds[3], bounds
    assert 0.001 <= bounds[0] <= 0.003, bounds


def test_the_weighted_fit_is_near_its_bound() -> None:
    # camera surface at 1 %, noise-free: the weighted fit 0.0075 px mean on these seeds, its
    # bound 0.0054 (unweighted 0.023)
    cov = surface_bound.texture_autocovariance("camera", np.random.default_rng(7))
    bound = np.mean([surface_bound.apex_bound("L", s, cov, 0.01, 0.0) for s in SEEDS])
    e = vc.corner_errors(surf.Surface("camera", 0.01), SEEDS, cs.Condition(0.8, 0.0), "L")
    assert np.mean(e) <= 2.0 * bound, (np.mean(e), bound)
