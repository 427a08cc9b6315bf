"""vision.refine_intersections on corpus L-corners and X-junctions (both renderers)."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs
from vision.corner_fit import bivariate_cdf
from vision.cross_fit import _cdf


def _errors(renderer: cs.Renderer, kind: str, noise: float, n: int = 6) -> list[float]:
    out = []
    for k, sc in enumerate(cs.corners(renderer, DEV_SEEDS[:n], cs.Condition(0.8, noise), kind)):
        p = sc.truth["point"]
        start = np.rint(p) + np.array([(k % 3) - 1, ((k // 3) % 3) - 1])  # 0-1.4 px off
        found = vision.refine_intersections(sc.image, start[None, :])
        out.append(float(np.hypot(*(found[0] - p))))
    return out


@pytest.mark.parametrize("renderer", cs.RENDERERS)
def test_noise_free_corners_and_junctions(renderer: cs.Renderer) -> None:
    for kind in ("L", "X"):
        e = _errors(renderer, kind, 0.0)
        assert np.mean(e) <= 0.008 and max(e) <= 0.02, (kind, e)


@pytest.mark.parametrize("renderer", cs.RENDERERS)
def test_noisy_corners_and_junctions(renderer: cs.Renderer) -> None:
    # noise sigma 1 on a 120 grey step. Both lines fitted at once over the arms' whole length
    # (the wedge model): L 0.008, X 0.002-0.003 px; the separate band fits of each line,
    # 5.5-24 px from the apex, gave L 0.015-0.024, X 0.006
    x = _errors(renderer, "X", 1.0)
    assert np.mean(x) <= 0.005, x
    corner = _errors(renderer, "L", 1.0)
    assert np.mean(corner) <= 0.01, corner


@pytest.mark.parametrize("angle", [60.0, 75.0])
def test_corner_that_is_not_square(angle: float) -> None:
    # the blurred wedge is the bivariate normal probability: exact at any angle (a product of
    # two step profiles, exact at 90 degrees, is 0.02-0.05 px off here)
    errs = []
    for seed in DEV_SEEDS[:6]:
        rng = np.random.default_rng(seed)
        apex = 31.5 + rng.uniform(-1.0, 1.0, 2)
        a = np.deg2rad(angle)
        wedge = np.array([[0.0, 0.0], [150.0, 0.0], [150.0 * np.cos(a), 150.0 * np.sin(a)]])
        layers = [(lib.place_shape(wedge, apex[0], apex[1], float(rng.uniform(-180, 180))),
                   180.0)]
        img = cs.render("second", (64, 64), layers, 60.0, cs.Condition(0.8, 0.0), rng)
        found = vision.refine_intersections(img, np.rint(apex)[None, :])
        errs.append(float(np.hypot(*(found[0] - apex))))
    assert np.mean(errs) <= 0.005, errs


def test_bivariate_normal_distribution_function() -> None:
    h = np.array([-1.2, 0.3, 1.5, 0.0])
    k = np.array([0.4, -0.7, 2.0, 0.0])
    assert np.allclose(bivariate_cdf(h, k, 0.0), _cdf(h) * _cdf(k))
    # P(Y1 <= 0, Y2 <= 0) = 1/4 + asin(rho) / (2 pi)
    for rho in (-0.8, 0.5, 0.9):
        assert bivariate_cdf(np.zeros(1), np.zeros(1), rho)[0] == pytest.approx(
            0.25 + np.arcsin(rho) / (2 * np.pi), abs=1e-9)
    # against a brute-force sum over a fine grid of the density
    g = np.linspace(-8.0, 8.0, 1601)
    y1, y2 = np.meshgrid(g, g, indexing="ij")
    rho = 0.6
    dens = np.exp(-(y1**2 - 2 * rho * y1 * y2 + y2**2) / (2 * (1 - rho**2)))
    dens /= 2 * np.pi * np.sqrt(1 - rho**2)
    cell = (g[1] - g[0]) ** 2
    for a, b in zip(h, k, strict=True):
        brute = float(dens[(y1 <= a) & (y2 <= b)].sum() * cell)
        assert bivariate_cdf(np.array([a]), np.array([b]), rho)[0] == pytest.approx(
            brute, abs=5e-3)


def test_bad_arguments_are_refused() -> None:
    img = np.zeros((40, 40), np.uint8)
    with pytest.raises(vision.VisionInputError, match="reach"):
        vision.refine_intersections(img, [[20.0, 20.0]], reach=2.0)
    with pytest.raises(vision.VisionInputError):
        vision.refine_intersections(img, [[1.0, 20.0]])  # too near the border
    flat = vision.refine_intersections(img, [[20.0, 20.0]])
    assert np.array_equal(flat, [[20.0, 20.0]])  # nothing to refine: unchanged


def _rectangle_corners_beside_a_neighbour(gap: float, noise: float) -> list[float]:
    """|error| (px) at the four corners of a 30 x 20 px rectangle with a second one ``gap`` px
    beyond its long side: their short sides are collinear, their long sides parallel."""
    errs = []
    for sc in cs.pad_pairs("second", DEV_SEEDS[:10], cs.Condition(0.8, noise), gap):
        truth = sc.truth["corners"]
        found = vision.refine_intersections(sc.image, np.rint(truth))
        errs += np.hypot(*(found - truth).T).tolist()
    return errs


@pytest.mark.parametrize(("noise", "limit"), [(0.0, 0.008), (1.0, 0.015)])
def test_corners_beside_a_neighbouring_pad(noise: float, limit: float) -> None:
    # a neighbour 6 px away: 0.0036 / 0.0099 px mean. The Zernike seed lines used to fit the
    # two parallel long sides as one line, miss the apex by more than 3 px and leave the
    # corners facing the neighbour unrefined: 0.19 px mean, 0.53 max
    e = _rectangle_corners_beside_a_neighbour(6.0, noise)
    assert np.mean(e) <= limit, (np.mean(e), max(e))


@pytest.mark.parametrize(("gap", "noise", "limit", "worst"),
                         [(4.0, 0.0, 0.008, 0.03), (4.0, 1.0, 0.015, 0.03),
                          (3.0, 0.0, 0.02, 0.06), (3.0, 1.0, 0.03, 0.1)])
def test_corners_beside_a_nearer_pad(gap: float, noise: float, limit: float,
                                     worst: float) -> None:
    # 3-4 px away, the neighbour's blurred edge lies in the wedge fit's 4 px band, and its pad
    # fills a quadrant round the apex. 4 px: 0.0036 / 0.0099 px mean, as far away; 3 px:
    # 0.012 / 0.019. With the fit blind to the neighbour's edge pixels 4 px gave 0.059 / 0.058
    # (the facing corners 0.11); with the quadrants' grey taken past the neighbour's edge the
    # orientation failed, leaving those corners unrefined (3 px: 0.16 / 0.11)
    e = _rectangle_corners_beside_a_neighbour(gap, noise)
    assert np.mean(e) <= limit and max(e) <= worst, (np.mean(e), max(e))
