"""The cameras' image formation: the optical blur applied on a finer coverage grid before the
pixels integrate it (:func:`sim.render.compose` / :func:`sim.render.finish` with
``supersample``), as a sensor integrates the optical image.

Blurring the sampled coverage instead (``supersample`` 1, the renderer before) is not the
same image: a pixel's coverage is not band-limited, and the difference depends on an edge's
sub-pixel phase, which varies slowly along a near-axis edge. A cross mark a fraction of a
degree off the pixel axes then reads turned by several mdeg, whatever locator reads it.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim import render
from sim.substrate import cross_outline
from sim.world_config import CameraConfig
from vision import locate_cross


def _angle_errors_mdeg(supersample: int, n: int = 12, seed: int = 3) -> np.ndarray:
    """Noise-free bright crosses (120 px arms, 12 px strokes, 230 grey levels on 20) at
    random near-axis angles and sub-pixel centres, blur 0.85 px: located angle minus truth
    (the locator's angle is in image axes, y down: the posed CCW angle with its sign turned)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        angle = float(rng.uniform(-1.0, 1.0))
        centre = np.array([[150 + float(rng.uniform(0, 1)), 150 + float(rng.uniform(0, 1))]])
        ring = render.posed(cross_outline(120.0, 12.0), centre, np.array([angle]))
        with render.buffers():
            reflectance = render.compose((300, 300), 20.0, [(ring, 230.0)],
                                         supersample=supersample)
            image = render.finish(reflectance, 1.0, 1.0, 0.85, (0.0, 0.0), None, None,
                                  supersample)
        found = locate_cross(image)
        assert found is not None
        out.append((found.angle + angle) * 1000.0)
    return np.array(out)


def test_crosses_formed_on_the_finer_grid_read_their_true_angle() -> None:
    errors = _angle_errors_mdeg(2)
    assert np.std(errors) <= 1.5 and abs(np.mean(errors)) <= 1.0, errors


def test_blurring_the_sampled_coverage_turns_them_by_several_mdeg() -> None:
    """What the finer grid removes (so the test above can fail): 2.3 mdeg sd here, over the
    1.5 the test above allows (7.5 mdeg with the cross fit before 24 Dec, whose strips had no
    pixel box and which read such crosses worse whatever their image formation)."""
    assert np.std(_angle_errors_mdeg(1)) >= 2.0


def test_the_finer_grid_keeps_each_pixels_coverage() -> None:
    """Without blur the area-downsampled fine coverage is the exact coverage."""
    ring = render.posed(cross_outline(40.0, 6.0), np.array([[30.3, 29.8]]), np.array([17.0]))
    with render.buffers():
        coarse = render.finish(render.compose((60, 60), 0.0, [(ring, 200.0)]).copy(),
                               1.0, 1.0, 0.0, (0.0, 0.0), None)
        fine = render.finish(render.compose((60, 60), 0.0, [(ring, 200.0)], supersample=2),
                             1.0, 1.0, 0.0, (0.0, 0.0), None, None, 2)
    assert np.abs(coarse.astype(int) - fine.astype(int)).max() <= 1


def test_bad_supersampling_is_refused() -> None:
    with pytest.raises(ValueError, match="supersample must be >= 1"):
        render.compose((10, 10), 0.0, [], supersample=0)
    with pytest.raises(ValueError, match="not 2 times an image"):
        render.finish(np.zeros((11, 10), np.float32), 1.0, 1.0, 0.5, (0.0, 0.0), None,
                      None, 2)
    with pytest.raises(ValueError, match="supersample"):
        CameraConfig(supersample=5)
