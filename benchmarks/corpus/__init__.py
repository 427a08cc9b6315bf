"""An evaluation corpus the vision algorithms are not tuned on (issue 12).

* :mod:`benchmarks.corpus.optics`: a second renderer, built independently of ``sim/raster.py``
  (exact fine-grid coverage, PSF before sampling, vignetting, PRNU, shot and read noise);
* :mod:`benchmarks.corpus.texture`: real photographs (scikit-image's bundled data) under known
  sub-pixel rigid / similarity motions;
* :mod:`benchmarks.corpus.library`: the component and mark library;
* :mod:`benchmarks.corpus.scenes`: scenes with exact truth on either renderer.

Seeds. :data:`EVAL_SEEDS` were picked once (22:30 UTC, 17 Dec 2026, before any measurement)
and are the only seeds the figures in the README come from; nothing is tuned on them.
Development and the unit tests use :data:`DEV_SEEDS`, a disjoint range.
"""

from __future__ import annotations

#: evaluation seeds: benchmarks only, never used while developing
EVAL_SEEDS: tuple[int, ...] = tuple(range(900_001, 900_041))
#: development seeds (unit tests, tuning): disjoint from EVAL_SEEDS
DEV_SEEDS: tuple[int, ...] = tuple(range(1, 41))
