"""LI-GHT finds an L-mark inside a square frame (issue 12: marks, all designs, found 100 %).

The frame's edge points out-vote the L, and at the voting level one position carries up to
four rotation peaks (the frame's symmetry). Pruning them on their unrefined scores dropped the
true rotation (0.50 against 0.80 before refinement, 0.998 after) and a pose ~36 px off won. On
the development seeds below, the pruning missed 3 of these 32 frames; each candidate's four best
rotation options are now refined whatever their unrefined score.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import vision_corpus as vc
from benchmarks.corpus import library as lib
from benchmarks.corpus import scenes as cs

SEEDS = list(range(1, 9))


@pytest.mark.parametrize("renderer", cs.RENDERERS)
@pytest.mark.parametrize("name", ["L bright s3 framed", "L bright s10 framed"])
def test_framed_l_marks_are_found_on_both_renderers(renderer: cs.Renderer, name: str) -> None:
    design = next(d for d in lib.marks() if d.name == name)
    find = vc._mark_locator(design, renderer)
    frames = cs.mark_scenes(renderer, design, SEEDS, cs.Condition(blur=1.0, noise=5.0))
    misses = []
    for sc in frames:
        hit = find(sc.image)
        if hit is None or np.hypot(hit[0] - sc.truth["x"], hit[1] - sc.truth["y"]) > 0.05:
            misses.append((sc.truth, hit))
    assert misses == [], misses
