"""vision.refine_intersections on corpus L-corners and X-junctions (both renderers)."""

from __future__ import annotations

import numpy as np
import pytest

import vision
from benchmarks.corpus import DEV_SEEDS
from benchmarks.corpus import scenes as cs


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
    # noise sigma 1 on a 120 grey step; the L apex's Cramer-Rao bound here is ~0.012 px
    x = _errors(renderer, "X", 1.0)
    assert np.mean(x) <= 0.01, x
    corner = _errors(renderer, "L", 1.0)
    assert np.mean(corner) <= 0.025, corner


def test_bad_arguments_are_refused() -> None:
    img = np.zeros((40, 40), np.uint8)
    with pytest.raises(vision.VisionInputError, match="reach"):
        vision.refine_intersections(img, [[20.0, 20.0]], reach=2.0)
    with pytest.raises(vision.VisionInputError):
        vision.refine_intersections(img, [[1.0, 20.0]])  # too near the border
    flat = vision.refine_intersections(img, [[20.0, 20.0]])
    assert np.array_equal(flat, [[20.0, 20.0]])  # nothing to refine: unchanged
