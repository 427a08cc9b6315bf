"""The gradient-peak edge estimate, and refine_edge_points on photographed edges."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import erf

from benchmarks import vision_corpus as vc
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import scenes as cs
from vision.edge_gradient import gradient_peaks

PAD = 12  # px of background round the corpus disc: the curvature window is 17 px wide


def _disc(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """(image, start points 0.4 px outside the circle, their inward normals, centre, radius)
    of a corpus disc."""
    sc = cs.curved_edges("second", [seed], cs.Condition(1.0, 0.0))[0]
    c, r = sc.truth["centre"] + PAD, sc.truth["radius"]
    ang = np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False)
    start = c + (r + 0.4) * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    img = np.pad(sc.image.astype(np.float64), PAD, mode="edge")
    return img, start, ang + np.pi, c, r


@pytest.mark.parametrize("seed", DEV_SEEDS[:3])
def test_gradient_peak_lies_on_a_curved_edge(seed: int) -> None:
    # a 12-40 px disc: the smoothed gradient's peak lies c S^2 / 2 inside the circle
    # (0.02-0.09 px here); the estimate removes it with the curvature of the peaks traced
    # along the edge and its own blur (left: 0.0020-0.0039 px mean |error|, radius 14-26 px)
    img, start, normals, centre, r = _disc(seed)
    out, ok = gradient_peaks(img, start, normals)
    assert ok.all()
    err = np.hypot(*(out - centre).T) - r
    assert np.abs(err).mean() <= 0.005, (np.abs(err).mean(), r)


def test_gradient_peak_refuses_a_window_off_the_image_or_no_peak() -> None:
    img, start, normals, _c, _r = _disc(DEV_SEEDS[0])
    near = np.array([[3.0, 3.0], [start[0, 0], start[0, 1]]])
    out, ok = gradient_peaks(img, near, normals[:2])
    assert not ok[0] and np.array_equal(out[0], near[0])
    assert ok[1]
    # the normal pointing to the dark side: a minimum of the gradient, not a peak
    _out, ok = gradient_peaks(img, start[:4], normals[:4] + np.pi)
    assert not ok.any()


def _photo_pairs(photo: str, noise: float, source: str = "upsampled") -> np.ndarray:
    """The real-texture pairs' |d| (px), two development seeds, contour support."""
    return np.array(vc.texture_edge_pairs(photo, list(DEV_SEEDS[:2]), source, "contour",
                                          noise=noise))


@pytest.mark.parametrize(("photo", "limit"), [("camera", 0.009), ("coins", 0.008)])
def test_photographed_edges_move_with_the_photo(photo: str, limit: float) -> None:
    # the real-texture pairs (benchmarks.vision_corpus.texture_edge_pairs), two development
    # seeds, noise-free: one measurement 0.0040 px (camera) and 0.0039 (coins); with the
    # blurred-step fit alone 0.0127 and 0.0131. The pairs' 99th percentile is 0.034 and
    # 0.020 px; without the contour stages' shift test (vision.edge_contour.point_sd) camera's
    # was 0.061, from bands that took in another structure in one position and not the other.
    # (0.0047 and 0.0041 while the fit read the photo's texture as noise: see the next test)
    pairs = _photo_pairs(photo, 0.0)
    assert len(pairs) >= 80
    single = pairs.mean() / np.sqrt(2.0)
    assert single <= limit, single
    assert np.percentile(pairs, 99) <= 0.045, np.percentile(pairs, 99)


@pytest.mark.parametrize(("noise", "limit"), [(0.0, 0.0055), (1.0, 0.0088)])
def test_the_texture_of_a_photo_is_not_taken_for_noise(noise: float, limit: float) -> None:
    # camera with the photo itself as the 4x scene: its texture reads as noise sigma 1.9 (no
    # noise added) and 2.5 (noise 1) to vision.zernike_candidates.noise_sigma, against 0.3
    # and 1.1 in its flattest blocks (flat_noise_sigma). Read from the flattest blocks, the
    # residual left by a texture is not discounted as noise, so more points take the gradient
    # peak: one measurement 0.0046 px noise-free and 0.0078 at noise 1, against 0.0065 and
    # 0.0099 with noise_sigma
    pairs = _photo_pairs("camera", noise, "native")
    assert len(pairs) >= 100
    assert pairs.mean() / np.sqrt(2.0) <= limit, pairs.mean() / np.sqrt(2.0)


@pytest.mark.parametrize(("photo", "limit"), [("camera", 0.0083), ("coins", 0.0072)])
def test_noisy_photographed_edges_use_the_length_of_the_edge(photo: str, limit: float) -> None:
    # the same pairs at noise sigma 1, where most points take the gradient peak: the peaks
    # traced 10 px along the edge give one measurement 0.0077 px (camera) and 0.0064 (coins);
    # the centre peak alone gives 0.0088 and 0.0081
    pairs = _photo_pairs(photo, 1.0)
    assert len(pairs) >= 400
    assert pairs.mean() / np.sqrt(2.0) <= limit, pairs.mean() / np.sqrt(2.0)


def test_an_edge_traced_too_short_keeps_its_centre_peak() -> None:
    # a blurred step at y = 20.3, the point 10 px from the left border: the window leaves the
    # image after 2 peaks on that side (fewer than MIN_SIDE), so the centre peak, with the
    # local curvature, is the estimate
    ys = np.arange(48, dtype=np.float64)[:, None]
    img = np.repeat(30.0 + 170.0 * 0.5 * (1.0 + erf((ys - 20.3) / np.sqrt(2.0))), 48, axis=1)
    start = np.array([[10.0, 20.0], [24.0, 20.0]])
    out, ok = gradient_peaks(img, start, np.full(2, np.pi / 2))
    assert ok.all()
    assert np.abs(out[:, 1] - 20.3).max() <= 0.005, out
    assert np.array_equal(out[:, 0], start[:, 0])
