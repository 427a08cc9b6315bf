"""Corners and edges under uneven light and on textured surfaces: the shaded fits.

The scenes are the corpus's (development seeds) with a gain ramp (``Condition.ramp``: the own
renderer's gain changes by that fraction across the frame, the second renderer's light falls off
as r^2 about the frame's centre by that fraction at its corner),
or drawn on surfaces textured by real photographs (:mod:`benchmarks.corpus.surfaces`). Each
limit fails with the shading switched off (the figures quoted "flat fit").
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import vision_corpus as vc
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import scenes as cs
from benchmarks.corpus import surfaces as surf
from vision.intersections import fit_intersections

SEEDS = DEV_SEEDS[:8]


@pytest.mark.parametrize(("kind", "limit"), [("L", 0.02), ("X", 0.012)])
def test_corners_under_a_gain_ramp(kind: str, limit: float) -> None:
    # own renderer, the gain 30 % higher on one side of the 64 px frame, noise 1: L-corners
    # 0.012 px mean (flat fit 0.026), X-junctions 0.0061 (flat fit 0.078)
    e = vc.corner_errors("own", SEEDS, cs.Condition(0.8, 1.0, 0.3), kind)
    assert np.mean(e) <= limit, e


@pytest.mark.parametrize(("kind", "limit"), [("straight", 0.007), ("curved", 0.005)])
def test_edges_under_a_gain_ramp(kind: str, limit: float) -> None:
    # own renderer, the gain 10 % higher on one side of the 48-104 px frame (0.1-0.2 % per
    # px), noise-free: straight 0.0029 px mean (flat fit 0.015), curved 0.0025 (0.0084)
    e = vc.edge_errors("own", SEEDS, cs.Condition(0.8, 0.0, 0.1), kind)
    assert np.mean(e) <= limit, np.mean(e)


@pytest.mark.parametrize("vignetting", [0.1, 0.3])
def test_l_corners_under_vignetting(vignetting: float) -> None:
    # second renderer, light falling off as r^2 about the frame's centre (within 1.4 px of the
    # apex) to 1 - vignetting at the 64 px frame's corner, noise 1: 0.0091 and 0.0096 px mean
    # with the gain's radial curvature, 0.027 and 0.042 with a planar gain only
    e = vc.corner_errors("second", SEEDS, cs.Condition(0.8, 1.0, vignetting), "L")
    assert np.mean(e) <= 0.014, e


@pytest.mark.parametrize("photo", ["camera", "coins"])
def test_junctions_on_a_photo_textured_surface(photo: str) -> None:
    # every region textured at 1 % by its own crop of the photo, noise 1: camera 0.0033 px
    # mean, coins 0.0031 with the texture weighting (test_textured_corners.py), 0.0059 and
    # 0.0066 without it; flat fit 0.018, 0.011
    e = vc.corner_errors(surf.Surface(photo, 0.01), SEEDS, cs.Condition(0.8, 1.0), "X")
    assert np.mean(e) <= 0.0095, e


@pytest.mark.parametrize(("renderer", "ramp"), [("own", 0.0), ("second", 0.0), ("own", 0.3)])
def test_an_evenly_lit_corner_keeps_the_flat_fit(renderer: cs.Renderer, ramp: float) -> None:
    for kind in ("L", "X"):
        for sc in cs.corners(renderer, SEEDS[:4], cs.Condition(0.8, 1.0, ramp), kind):
            found = fit_intersections(sc.image, np.rint(sc.truth["point"])[None, :])[0]
            assert found is not None and found[1] is not None
            assert found[1].shaded is (ramp > 0), (renderer, kind, ramp)
            assert not found[1].curved, (renderer, kind, ramp)


def test_vignetting_is_fitted_as_curved_light() -> None:
    for kind in ("L", "X"):
        for sc in cs.corners("second", SEEDS[:4], cs.Condition(0.8, 1.0, 0.1), kind):
            found = fit_intersections(sc.image, np.rint(sc.truth["point"])[None, :])[0]
            assert found[1] is not None and found[1].shaded and found[1].curved, kind
