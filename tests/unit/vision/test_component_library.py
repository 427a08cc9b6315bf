"""measure_component on a fast subset of the corpus's component library (both renderers).

The designs are the ones the paper's edge pipeline failed on (fine-pitch leads, a mid-grey
body between background and leads, leads darker than the body, BGA, QFN); limits are the
issue's targets. Development seeds only.
"""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs
from vision.component import NoComponentError

COND = cs.Condition(blur=0.8, noise=2.0)
DESIGNS = [
    lib.qfp(0.4, 3.0, "leads>body<bg"),
    lib.qfp(0.5, 4.0, "leads>body>bg"),  # the part: body mid-grey, 4 px leads
    lib.qfp(0.65, 4.0, "leads<body>bg"),  # body brighter than the leads
    lib.qfp(0.8, 12.0, "leads<body<bg"),
    lib.soic(4.0, "leads<body<bg"),
    lib.qfn(4.0, "leads>body<bg"),
    lib.bga(6.0, "leads>body<bg"),
    lib.bare_die("texture", "leads>body>bg"),
]


@pytest.mark.parametrize("renderer", cs.RENDERERS)
def test_library_subset_found_and_accurate(renderer: cs.Renderer) -> None:
    offsets, angles = [], []
    for k, design in enumerate(DESIGNS):
        ref, frames = cs.component_pairs(renderer, design, DEV_SEEDS[k:k + 1], COND)
        for sc in frames:
            pose = vision.measure_component(sc.image, ref)  # NoComponentError fails the test
            offsets.append(float(np.hypot(pose.dx - sc.truth["dx"], pose.dy - sc.truth["dy"])))
            angles.append(abs(pose.angle - sc.truth["angle"]))
    assert np.mean(offsets) <= 0.01 and max(offsets) <= 0.03, offsets
    assert np.mean(angles) <= 0.02 and max(angles) <= 0.04, angles


def test_frames_without_a_component_are_refused() -> None:
    ref, _ = cs.component_pairs("second", DESIGNS[1], DEV_SEEDS[:1], COND)
    for sc in cs.blank_component_frames("second", DEV_SEEDS[:3], COND, size=ref.shape[0]):
        with pytest.raises(NoComponentError):
            vision.measure_component(sc.image, ref)
    with pytest.raises(NoComponentError, match="reference"):
        vision.measure_component(ref, np.full(ref.shape, 60, np.uint8))


def test_unknown_method_is_refused() -> None:
    img = np.zeros((64, 64), np.uint8)
    with pytest.raises(vision.VisionInputError, match="method"):
        vision.measure_component(img, img, method="hough")  # type: ignore[arg-type]
