"""The white-noise estimate behind the edge, cross and component thresholds."""

from __future__ import annotations

import numpy as np
import pytest

from vision.zernike_candidates import flat_noise_sigma, noise_sigma

QUANTISATION = 1.0 / 12.0  # grey levels^2: the variance rounding to whole grey levels adds


def _flat(sd: float, seed: int, bits8: bool) -> np.ndarray:
    rng = np.random.default_rng(seed)
    image = 128.3 + rng.normal(0.0, sd, (300, 300))
    return np.clip(np.rint(image), 0, 255).astype(np.uint8) if bits8 else image


@pytest.mark.parametrize("sd", [0.8, 1.0, 1.5, 2.0, 3.0, 5.0])
def test_an_8_bit_frame_reads_its_noise_not_a_whole_step(sd: float) -> None:
    # the median deviation of integer second differences is a whole number, which read
    # directly gives 0.61, 1.21, 1.82, ... (sd 1.5 and 2 both read 1.82, sd 0.8 reads 0.61)
    expected = np.sqrt(sd * sd + QUANTISATION)
    for seed in (3, 4):
        got = noise_sigma(_flat(sd, seed, bits8=True))
        assert abs(got - expected) <= 0.03 * expected, (sd, got, expected)


@pytest.mark.parametrize("sd", [0.3, 1.0, 2.5])
def test_a_float_frame_reads_its_noise(sd: float) -> None:
    got = noise_sigma(_flat(sd, 5, bits8=False))
    assert abs(got - sd) <= 0.03 * sd, (sd, got)


def test_an_edge_does_not_count_as_noise() -> None:
    image = np.full((200, 200), 40.0)
    assert noise_sigma(image) == 0.0
    image[:, 100:] = 200.0
    # 1 % of the differences are the edge's: far below rounding's own 0.29 grey levels
    assert noise_sigma(image) < 0.1
    rng = np.random.default_rng(6)
    noisy = np.clip(np.rint(image + rng.normal(0.0, 1.5, image.shape)), 0, 255)
    assert abs(noise_sigma(noisy) - np.sqrt(1.5**2 + QUANTISATION)) <= 0.05 * 1.5


def test_whole_valued_frames_off_the_usual_range_read_a_finite_noise() -> None:
    # second differences of 0 (30 %) and +-1 (70 %): no deviation above the median's whole
    # value; and a range where a table of whole values would not fit in memory
    rng = np.random.default_rng(8)
    steps = rng.choice([-1.0, 0.0, 1.0], p=[0.35, 0.3, 0.35], size=(60, 60))
    frame = np.cumsum(np.cumsum(steps, axis=1), axis=1)  # its second differences are steps
    assert 0.3 < noise_sigma(frame) < 0.8
    wide = np.rint(np.random.default_rng(9).normal(0.0, 1e8, (300, 300)))
    assert abs(noise_sigma(wide) - 1e8) <= 0.03 * 1e8


@pytest.mark.parametrize("sd", [0.5, 1.0, 2.0, 5.0])
def test_the_flattest_blocks_read_white_noise(sd: float) -> None:
    for bits8 in (True, False):
        expected = np.sqrt(sd * sd + QUANTISATION) if bits8 else sd
        got = flat_noise_sigma(_flat(sd, 7, bits8))
        assert abs(got - expected) <= 0.03 * expected, (sd, bits8, got, expected)


def test_texture_over_most_of_a_frame_is_not_read_as_noise() -> None:
    # fine texture (sd 6 grey levels, 1 px grain) over 80 % of the frame, noise sd 1.5
    # everywhere: the median of the second differences is the texture's, the flattest blocks
    # are not
    rng = np.random.default_rng(10)
    frame = 128.0 + rng.normal(0.0, 1.5, (240, 240))
    frame[:, 48:] += rng.normal(0.0, 6.0, (240, 192))
    assert noise_sigma(frame) > 4.0
    assert abs(flat_noise_sigma(frame) - 1.5) <= 0.05 * 1.5


def test_a_frame_too_small_for_flat_blocks_reads_the_median() -> None:
    image = _flat(1.0, 11, bits8=True)[:20, :30]
    assert flat_noise_sigma(image) == noise_sigma(image)
    assert flat_noise_sigma(np.zeros((40, 40))) == 0.0
