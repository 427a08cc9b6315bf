"""The gradient map LI-GHT's score shares between the dies of a frame
(:mod:`vision.gradient_map`): its values are the full image's, its Canny is
:func:`vision.edges.canny`'s, and overlapping windows share one map."""

from __future__ import annotations

import numpy as np
import pytest

from vision import edges, gradient_map


@pytest.fixture(scope="module")
def image() -> np.ndarray:
    rng = np.random.default_rng(3)
    img = np.full((120, 160), 60.0)
    img[30:90, 40:120] = 190.0
    img += rng.normal(0.0, 3.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("box", [(10, 12, 90, 70), (0, 0, 50, 40), (100, 60, 160, 120)])
def test_map_values_are_the_full_image_gradient(image: np.ndarray,
                                                box: tuple[int, int, int, int]) -> None:
    gx, gy = edges.gradient(image)
    gmap = gradient_map.GradientMap.of(image, box)
    rows, cols = gmap.window(box)
    x0, y0, x1, y1 = box
    # (float32 sums in another order at other memory offsets: equal to rounding)
    assert np.allclose(gmap.gx[rows, cols], gx[y0:y1, x0:x1], rtol=0, atol=1e-4)
    assert np.allclose(gmap.gy[rows, cols], gy[y0:y1, x0:x1], rtol=0, atol=1e-4)
    assert np.allclose(gmap.mag[rows, cols], np.hypot(gx, gy)[y0:y1, x0:x1], atol=1e-3)


def test_map_canny_is_the_edges_canny_inside_the_box(image: np.ndarray) -> None:
    box = (20, 15, 140, 105)
    gx, gy = edges.gradient(image)
    x0, y0, x1, y1 = box
    want = edges.canny(np.ascontiguousarray(gx[y0:y1, x0:x1]),
                       np.ascontiguousarray(gy[y0:y1, x0:x1]), 20.0, 40.0)
    got = gradient_map.GradientMap.of(image, box).canny(box, 20.0, 40.0) > 0
    assert got.shape == (y1 - y0, x1 - x0)
    assert want.sum() > 100  # the bright rectangle's outline
    assert np.array_equal(got, want)


def test_overlapping_boxes_share_one_map_and_apart_boxes_do_not(image: np.ndarray) -> None:
    near = np.array([[10, 10, 90, 80], [12, 14, 92, 82], [8, 12, 88, 78]])
    maps = list(gradient_map.shared_maps(image, near))
    assert len(maps) == 1 and maps[0][1].tolist() == [0, 1, 2]
    assert all(maps[0][0].covers(tuple(b)) for b in near)
    apart = np.array([[0, 0, 40, 40], [120, 80, 160, 120]])
    maps = list(gradient_map.shared_maps(image, apart))
    assert [m[1].tolist() for m in maps] == [[0], [1]]
    assert maps[0][0].covers((0, 0, 40, 40)) and not maps[0][0].covers((120, 80, 160, 120))


def test_boxes_outside_the_image_or_map_are_refused(image: np.ndarray) -> None:
    with pytest.raises(ValueError, match="inside the 160x120 image"):
        gradient_map.GradientMap.of(image, (100, 10, 170, 50))
    with pytest.raises(ValueError, match="not a non-empty box"):
        gradient_map.GradientMap.of(image, (30, 30, 30, 60))
    gmap = gradient_map.GradientMap.of(image, (10, 10, 50, 50))
    with pytest.raises(ValueError, match="not inside the map"):
        gmap.window((40, 40, 80, 80))
