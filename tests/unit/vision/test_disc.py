"""Sub-pixel bright-disc locator (vision.disc) on exact synthetic scenes."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support import scenes
from vision.disc import locate_disc
from vision.errors import VisionInputError


def disc_image(cx: float, cy: float, r: float, rng: np.random.Generator, noise: float = 1.5,
               blur: float = 0.8, shape: tuple[int, int] = (640, 640),
               ramp: float = 0.0) -> np.ndarray:
    """A nozzle tip as the bottom camera sees it: bright disc on a darker body on black."""
    img = scenes.render(shape, [(scenes.circle(2.5 * r, (cx, cy)), 70.0),
                                (scenes.circle(r, (cx, cy)), 235.0)], background=12.0)
    img = scenes.light(scenes.blur(img, blur), 1.0, ramp)
    return scenes.to_uint8(scenes.noise(img, noise, rng))


def test_centre_and_radius_are_sub_pixel_accurate() -> None:
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(12):
        cx, cy = rng.uniform(200.0, 440.0, 2)
        r = rng.uniform(30.0, 45.0)
        found = locate_disc(disc_image(cx, cy, r, rng))
        assert found is not None
        errors.append((found[0] - cx, found[1] - cy, found[2] - r))
    err = np.abs(np.array(errors))
    assert err[:, :2].max() < 0.02, err[:, :2].max()
    assert err[:, 2].max() < 0.1


def test_uneven_light_does_not_shift_the_centre() -> None:
    rng = np.random.default_rng(3)
    found = locate_disc(disc_image(320.3, 301.7, 40.0, rng, ramp=0.3))
    assert found is not None
    assert found[:2] == pytest.approx((320.3, 301.7), abs=0.03)


@pytest.mark.parametrize(
    "image",
    [
        np.full((200, 200), 40, np.uint8),
        np.random.default_rng(1).integers(0, 256, (200, 200)).astype(np.uint8),
    ],
    ids=["blank", "noise"],
)
def test_no_disc_gives_none(image: np.ndarray) -> None:
    assert locate_disc(image) is None


def test_disc_cut_by_the_border_gives_none() -> None:
    rng = np.random.default_rng(2)
    assert locate_disc(disc_image(20.0, 320.0, 40.0, rng)) is None


def test_colour_image_is_refused() -> None:
    with pytest.raises(VisionInputError, match="colour"):
        locate_disc(np.zeros((50, 50, 3), np.uint8))
