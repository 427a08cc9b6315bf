"""The evaluation corpus itself: the second renderer's truth, its sensor, the texture suite."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.corpus import DEV_SEEDS, EVAL_SEEDS, optics
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs
from benchmarks.corpus import surfaces as surf
from benchmarks.corpus import texture as tx
from sim import raster


def test_seed_sets_are_disjoint() -> None:
    assert not set(DEV_SEEDS) & set(EVAL_SEEDS)


def test_coverage_matches_exact_area_of_rotated_rectangle_and_disc() -> None:
    poly = lib.place_shape(lib.rect(31.0, 17.0), 40.3, 33.7, 23.0)
    assert isinstance(poly, np.ndarray)
    img = optics.render_fine((80, 80), [(poly, 1.0)], 0.0, 0.0)
    assert img.sum() == pytest.approx(31.0 * 17.0, abs=2e-3)
    # independent of sim.raster, and agrees with it pixel by pixel
    ref = raster.render((80, 80), [(poly, 1.0)], 0.0)
    assert np.abs(img - ref).max() < 2e-4
    disc = optics.render_fine((80, 80), [(optics.Disc(40.2, 39.6, 13.3), 1.0)], 0.0, 0.0)
    assert disc.sum() == pytest.approx(np.pi * 13.3**2, rel=2e-5)


def test_psf_is_applied_before_sampling_and_keeps_the_edge_in_place() -> None:
    # a vertical edge at x = 20.37: the centroid of the derivative of each row sits there,
    # blurred or not (a symmetric PSF applied at 8x, then area sampling)
    poly = np.array([[20.37, -10.0], [60.0, -10.0], [60.0, 50.0], [20.37, 50.0]])
    for sigma in (0.0, 1.3):
        img = optics.render_fine((40, 48), [(poly, 100.0)], 0.0, sigma)
        row = img[20]
        d = np.diff(row)
        x = (np.arange(len(d)) + 0.5) @ d / d.sum()
        assert x == pytest.approx(20.37, abs=1e-3)
    sharp = optics.render_fine((40, 48), [(poly, 100.0)], 0.0, 0.0)[20]
    assert np.count_nonzero((sharp > 0.5) & (sharp < 99.5)) == 1  # one partial pixel


def test_non_convex_polygon_is_refused() -> None:
    arrow = np.array([[0, 0], [10, 0], [5, 3], [10, 10], [0, 10]], dtype=float)
    with pytest.raises(optics.ShapeError, match="convex"):
        optics.render_fine((20, 20), [(arrow, 1.0)], 0.0, 0.0)


def test_sensor_noise_has_the_requested_sigma_at_grey_128() -> None:
    cond = cs.Condition(blur=0.0, noise=5.0)
    flat = np.full((200, 200), 128.0)
    img = optics.sensor(flat, cs.second_optics(cond), np.random.default_rng(3))
    assert float(img.std()) == pytest.approx(5.0, rel=0.1)
    # PRNU is fixed: the same camera gives the same pattern in two noise-free frames
    quiet = optics.Optics(psf_sigma=0.0, prnu=0.01, sensor_seed=9)
    a = optics.sensor(flat, quiet, np.random.default_rng(1))
    b = optics.sensor(flat, quiet, np.random.default_rng(2))
    assert np.array_equal(a, b) and a.std() > 0.5


def test_texture_motion_has_exact_truth() -> None:
    ref = tx.reference("coins")
    h, w = ref.shape
    moved = tx.warp("coins", tx.Motion(0.0, 1.0, (3.0, -2.0), ((w - 1) / 2, (h - 1) / 2)))
    # an integer shift of the scene: the moved photo is the reference shifted, exactly
    assert np.array_equal(moved[10:-10, 13:-10], ref[12:-8, 10:-13])
    m = tx.Motion(30.0, 1.0, (0.0, 0.0), (100.0, 50.0))
    assert np.allclose(m.apply(np.array([[100.0, 50.0], [110.0, 50.0]])),
                       [[100.0, 50.0], [100.0 + 10 * np.cos(np.pi / 6), 50.0 - 5.0]])


def test_every_photo_loads_without_network() -> None:
    for name in tx.PHOTOS:
        img = tx.photo(name)
        assert img.ndim == 2 and img.dtype == np.uint8 and min(img.shape) >= 150


def test_library_covers_the_issue() -> None:
    comps = lib.components()
    qfp = [d for d in comps if d.family == "QFP"]
    assert {d.lead_width for d in qfp} >= {3.0, 12.0}
    assert {d.tags["polarity"] for d in qfp} == set(lib.POLARITIES)
    assert {d.family for d in comps} == {"QFP", "SOIC", "QFN", "BGA", "die"}
    marks = lib.marks()
    assert {d.family for d in marks} == {"plus", "L", "circle"}
    assert {d.tags["framed"] for d in marks} == {"True", "False"}


def test_native_texture_motion_has_exact_truth() -> None:
    # the photo itself as the 4x scene: unmoved, each output pixel is the mean of 4 x 4
    # photo pixels; an integer output shift moves the output exactly
    h, w = tx.native_shape("camera")
    centre = ((w - 1) / 2, (h - 1) / 2)
    ref = tx.warp_native("camera", tx.Motion(0.0, 1.0, (0.0, 0.0), centre))
    photo = tx.photo("camera")[:h * tx.UP, :w * tx.UP].astype(np.float64)
    binned = photo.reshape(h, tx.UP, w, tx.UP).mean(axis=(1, 3))
    assert np.abs(ref.astype(np.float64) - binned).max() <= 0.5 + 1e-9
    moved = tx.warp_native("camera", tx.Motion(0.0, 1.0, (2.0, -1.0), centre))
    assert np.array_equal(moved[5:-5, 7:-5], ref[6:-4, 5:-7])


def test_an_untextured_surface_is_the_second_renderer() -> None:
    poly = lib.place_shape(lib.rect(30.0, 20.0), 32.3, 31.8, 17.0)
    cond = cs.Condition(0.8, 0.0)
    flat = cs.render(surf.Surface("camera", 0.0), (64, 64), [(poly, 180.0)], 60.0, cond,
                     np.random.default_rng(1), quantise=False)
    second = cs.render("second", (64, 64), [(poly, 180.0)], 60.0, cond,
                       np.random.default_rng(1), quantise=False)
    assert np.abs(flat - second).max() < 0.02  # grey levels: 4x grid of 8x8 cells vs 8x


@pytest.mark.parametrize("photo", tx.PHOTOS)
def test_surface_texture_scales_with_contrast_and_differs_per_region(photo: str) -> None:
    crop = surf.texture_crop(photo, (256, 256), np.random.default_rng(2))
    assert crop.shape == (256, 256)
    assert abs(crop.mean()) < 1e-9 and crop.std() == pytest.approx(1.0)
    spread = []
    for contrast in (0.01, 0.02):
        img = cs.render(surf.Surface(photo, contrast), (64, 64), [], 180.0,
                        cs.Condition(0.8, 0.0), np.random.default_rng(1), quantise=False)
        spread.append(float(img[8:-8, 8:-8].std()) / 180.0)
    # 1 % on the 4x grid is 0.6-0.9 % in the output (the blur and the area sampling)
    assert 0.005 < spread[0] < 0.01 and spread[1] == pytest.approx(2 * spread[0], rel=1e-6)
    # a region draws its own crop: a layer of the background's grey changes the texture
    # inside it and nothing outside it
    half = np.array([[32.0, -10.0], [80.0, -10.0], [80.0, 80.0], [32.0, 80.0]])
    args = (cs.Condition(0.0, 0.0),)
    plain = cs.render(surf.Surface(photo, 0.05), (64, 64), [], 100.0, *args,
                      np.random.default_rng(4), quantise=False)
    layered = cs.render(surf.Surface(photo, 0.05), (64, 64), [(half, 100.0)], 100.0, *args,
                        np.random.default_rng(4), quantise=False)
    assert np.array_equal(plain[:, :32], layered[:, :32])
    assert np.abs(plain[:, 33:] - layered[:, 33:]).mean() > 1.0


def test_bad_surfaces_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown photo"):
        surf.Surface("lena", 0.01)
    with pytest.raises(ValueError, match="contrast"):
        surf.Surface("camera", 0.9)
    with pytest.raises(ValueError, match="noise-free"):
        cs.render(surf.Surface("camera", 0.01), (16, 16), [], 100.0, cs.Condition(0.8, 1.0),
                  np.random.default_rng(0), quantise=False)
