"""Preprocessing (paper §2) and the input checks shared by the sub-pixel functions."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from tests.support import scenes
from vision.leads import label_regions
from vision.preprocess import as_grey, preprocess


def test_closing_joins_a_lead_broken_by_a_dim_detail() -> None:
    image = scenes.render((40, 60), [(scenes.place(scenes.rectangle(30, 8), 30, 20, 0), 200.0)],
                          20.0)
    image[:, 30] = 60.0  # a dark one-pixel crack across the lead
    broken = (image > 110).astype(np.uint8)
    assert len(label_regions(broken)) == 2
    assert len(label_regions(preprocess(image))) == 1


def test_opening_removes_one_pixel_burrs() -> None:
    image = scenes.render((40, 60), [(scenes.place(scenes.rectangle(30, 8), 30, 20, 0), 200.0)],
                          20.0)
    image[15, 25] = 200.0  # a burr just outside the top side (rows 16..23 are the lead)
    binary = preprocess(image)
    assert binary[15, 25] == 0
    assert binary[20, 30] == 1


def test_dark_objects_with_invert() -> None:
    image = np.full((30, 30), 200.0)
    image[10:20, 10:20] = 40.0
    assert preprocess(image, invert=True)[15, 15] == 1
    assert preprocess(image)[15, 15] == 0


def test_constant_image_has_no_foreground() -> None:
    assert not preprocess(np.full((20, 20), 50.0)).any()


@pytest.mark.parametrize("bad", [np.zeros((4, 4, 3)), np.zeros(5), np.zeros((0, 4)),
                                 np.array([["a", "b"]]), np.full((3, 3), np.nan)])
def test_as_grey_rejects_what_is_not_a_grey_image(bad: np.ndarray) -> None:
    with pytest.raises(vision.VisionInputError, match="image"):
        as_grey(bad)
