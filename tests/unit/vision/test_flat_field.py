"""Flat-field correction (:mod:`vision.flat_field`): the gain it measures, its typed errors,
and what it is worth to the edges and corners under the corpus's vignetting and PRNU
(development seeds; each figure-limit fails without the correction, figures quoted "raw")."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import vision_corpus as vc
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import scenes as cs
from vision import VisionInputError
from vision.flat_field import FlatField
from vision.preprocess import ImageSizeMismatchError

SEEDS = DEV_SEEDS[:8]
SHAPE = (40, 60)


def _vignette(shape: tuple[int, int], falloff: float) -> np.ndarray:
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = (xx - (w - 1) / 2.0) ** 2 + (yy - (h - 1) / 2.0) ** 2
    return np.asarray(1.0 - falloff * r2 / r2.max())


def _frames(light: np.ndarray, level: float, n: int, noise: float, seed: int = 0
            ) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.clip(np.rint(level * light + rng.normal(0.0, noise, light.shape)), 0, 255)
            .astype(np.uint8) for _ in range(n)]


def test_a_per_pixel_flat_takes_out_vignetting_and_prnu() -> None:
    prnu = 1.0 + np.random.default_rng(3).normal(0.0, 0.01, SHAPE)
    light = _vignette(SHAPE, 0.3) * prnu
    flat = FlatField.from_frames(_frames(light, 200.0, 32, 1.0))
    assert flat.shape == SHAPE and abs(float(flat.gain.mean()) - 1.0) < 1e-12
    scene = np.where(np.arange(SHAPE[1]) < 30, 80.0, 160.0)[None, :] * np.ones(SHAPE)
    raw = scene * light
    fixed = flat.correct(raw)
    ratio = fixed / scene
    # raw: 30 % fall-off and 1 % PRNU; corrected: the flat frames' noise (1/200/sqrt(32))
    assert float(np.std(raw / scene)) > 0.05
    assert float(np.std(ratio)) < 0.002 and float(np.ptp(ratio)) < 0.012


def test_a_polynomial_flat_holds_the_falloff_and_not_the_pixels() -> None:
    prnu = 1.0 + np.random.default_rng(4).normal(0.0, 0.01, SHAPE)
    light = _vignette(SHAPE, 0.3)
    flat = FlatField.from_frames(_frames(light * prnu, 200.0, 8, 1.0), order=4)
    # the smooth gain is the vignetting to 0.1 % rms; the PRNU (1 %) is left in the pixels
    miss = flat.gain / flat.gain.mean() - light / light.mean()
    assert float(np.sqrt(np.mean(miss**2))) < 1e-3
    per_pixel = FlatField.from_frames(_frames(light * prnu, 200.0, 8, 1.0))
    assert float(np.std(per_pixel.gain / flat.gain)) > 0.008
    # a low degree is the user's choice, not a sign of a target that is not uniform
    constant = FlatField.from_frames(_frames(light, 200.0, 4, 1.0), order=0)
    assert float(np.ptp(constant.gain)) < 1e-12


def test_dark_frames_are_taken_off_first() -> None:
    light = _vignette(SHAPE, 0.2)
    dark = [np.full(SHAPE, 16, np.uint8)] * 4
    flat = FlatField.from_frames([16 + 180 * light] * 4, dark)
    fixed = flat.correct(16 + 100 * light)
    assert float(np.ptp(fixed)) < 0.5
    assert abs(float(fixed.mean()) - 100 * float(light.mean())) < 0.5
    without_dark = FlatField.from_frames([16 + 180 * light] * 4)
    assert float(np.ptp(without_dark.correct(16 + 100 * light))) > 1.0


@pytest.mark.parametrize(("frames", "dark", "order", "message"), [
    ([], None, None, "no frames"),
    ([np.full(SHAPE, 200, np.uint8), np.full((40, 61), 200, np.uint8)], None, None,
     "has shape"),
    ([np.full(SHAPE, 15, np.uint8)], None, None, "above dark"),
    ([np.full(SHAPE, 100, np.uint8)], [np.full(SHAPE, 90, np.uint8)], None, "above dark"),
    ([np.full(SHAPE, 255, np.uint8)], None, None, "saturated"),
    ([np.where(np.arange(60) == 7, 10, 200).astype(np.uint8)[None, :].repeat(40, 0)], None,
     None, "x=7"),
    ([np.pad(np.full((10, 10), 250, np.uint8), ((15, 15), (25, 25)), constant_values=120)],
     None, None, "not uniform"),
    ([np.full(SHAPE, 200, np.uint8)], None, 9, "order"),
    ([np.full(SHAPE, 200, np.uint8)], None, 2.0, "order"),
    ([np.full(SHAPE, 200, np.uint8)], [np.full((4, 4), 0, np.uint8)], None, "shape"),
    ([np.full((2, 2, 3), 200, np.uint8)], None, None, "2-D"),
])
def test_unusable_flat_frames_raise_a_typed_error(frames: list[np.ndarray],
                                                   dark: list[np.ndarray] | None,
                                                   order: object, message: str) -> None:
    with pytest.raises(VisionInputError, match=message):
        FlatField.from_frames(frames, dark, order=order)  # type: ignore[arg-type]


def test_a_frame_of_another_size_is_refused() -> None:
    flat = FlatField.from_frames([np.full(SHAPE, 200, np.uint8)])
    with pytest.raises(ImageSizeMismatchError, match=r"\(41, 60\)"):
        flat.correct(np.zeros((41, 60)))


@pytest.mark.parametrize(("kind", "limit"), [("straight", 0.005), ("curved", 0.005)])
def test_edges_under_strong_vignetting_after_a_flat_field(kind: str, limit: float) -> None:
    # second renderer, light falling to 70 % at the frame's corner, noise 1: after the flat
    # field of 16 blank frames straight 0.0024 px mean, curved 0.0032; raw 0.016, 0.020
    cond = cs.Condition(0.8, 1.0, 0.3)
    e = vc.edge_errors("second", SEEDS, cond, kind, correct=vc.flat_corrector(cond))
    assert np.mean(e) <= limit, np.mean(e)


def test_l_corners_with_the_prnu_taken_out() -> None:
    # second renderer evenly lit, noise 1 with its 0.4 % PRNU: 0.0068 px mean after the flat
    # field, raw 0.0089
    cond = cs.Condition(0.8, 1.0)
    e = vc.corner_errors("second", SEEDS, cond, "L", correct=vc.flat_corrector(cond))
    assert np.mean(e) <= 0.008, np.mean(e)


def test_a_mono8_frame_is_corrected_as_correct_rounds_it() -> None:
    rng = np.random.default_rng(5)
    light = _vignette(SHAPE, 0.25)
    flat = FlatField.from_frames(_frames(light, 180.0, 8, 1.0), [np.full(SHAPE, 4, np.uint8)])
    frame = np.clip(rng.normal(120.0, 60.0, SHAPE), 0, 255).astype(np.uint8)  # dark and bright
    fixed = flat.correct_mono8(frame)
    assert fixed.dtype == np.uint8
    assert np.array_equal(fixed, np.clip(np.rint(flat.correct(frame)), 0, 255))
    with pytest.raises(VisionInputError, match="uint8"):
        flat.correct_mono8(frame.astype(np.float64))
    with pytest.raises(ImageSizeMismatchError):
        flat.correct_mono8(frame[:, 1:])
