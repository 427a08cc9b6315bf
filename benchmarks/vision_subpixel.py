"""Benchmark: the paper's Tables 2-8 side by side (pixel level, Ghosal 5x5, improved 7x7).

Run from the repository root (it renders its scenes with ``tests/unit/vision/subpixel_scenes``,
exact area coverage and known ground truth)::

    python -m benchmarks.vision_subpixel [--quick]

For every row: mean and max absolute error and the run time per 1000 edge points (median of
repeated runs, after a warm-up that builds the masks), or per call for the pose and cross
tables. Edges are reported for two blur models: ``optics`` (blur before pixel integration, as a
lens) and ``post`` (``scenes.blur`` on the sampled pixels).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vision.component import measure_component
from vision.cross import locate_cross
from vision.harris import harris_corners
from vision.zernike import refine_edge_points
from vision.zernike_corners import refine_intersections

METHODS = ("pixel", "ghosal5", "zernike7")


def _median_time(fn: Callable[[], Any], repeats: int) -> float:
    fn()  # warm-up: mask tables, caches
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _refine(method: str, image: np.ndarray, pts: np.ndarray) -> np.ndarray:
    if method == "pixel":
        return pts.copy()
    return refine_edge_points(image, pts, method=method)  # type: ignore[arg-type]


def _row(label: str, errors: np.ndarray, seconds: float, unit: str = "ms/1000 pts") -> str:
    return (f"  {label:<34s} mean {np.mean(errors):8.4f}  max {np.max(errors):8.4f}   "
            f"{seconds * 1000:9.2f} {unit}")


def edge_tables(ss: Any, quick: bool) -> None:
    """Tables 2-5: hypotenuse, horizontal, vertical and round edges (error: distance to edge)."""
    offsets = np.linspace(-0.5, 0.5, 3 if quick else 7)
    cases = [("Table 2  hypotenuse (45 deg)", 45.0), ("Table 3  horizontal edge", 90.0),
             ("Table 4  vertical edge", 0.0), ("Table 5  round edge (r = 30 px)", None)]
    for optics in (True, False):
        print(f"\nEdges, blur sigma {ss.EDGE_BLUR} px, {'optics' if optics else 'post'} blur model"
              " (error = distance to the true edge, px)")
        for title, angle in cases:
            print(f" {title}")
            if angle is None:
                scenes_ = [ss.round_edge(optics=optics)]
            else:
                scenes_ = [ss.straight_edge(angle, e, optics=optics) for e in offsets]
            s0 = scenes_[0]
            reps = int(np.ceil(1000 / len(s0.pixels)))
            pts = np.tile(s0.pixels, (reps, 1))[:1000]
            seconds = {m: _median_time(functools.partial(_refine, m, s0.image, pts),
                                       3 if quick else 5) for m in METHODS}
            for method in METHODS:
                errs = np.concatenate([s.errors(_refine(method, s.image, s.pixels))
                                       for s in scenes_])
                ratio = seconds[method] / seconds["ghosal5"]
                print(_row(method, errs, seconds[method]) + f"  ({ratio:5.1f} x ghosal5)")


def _nearest_abs(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    d = found[:, None, :] - truth[None, :, :]
    idx = np.argmin(np.hypot(d[..., 0], d[..., 1]), axis=1)
    return np.abs(found - truth[idx])


def lattice_table(ss: Any, quick: bool) -> None:
    """Table 6: lattice intersections (error: |dx|, |dy| to the nearest true corner)."""
    print("\nTable 6  lattice intersections (Harris corners; error |dx|, |dy| px; x then y)")
    for angle in (0.0,) if quick else (0.0, 17.0):
        image, truth = ss.lattice(angle, seed=int(angle))
        corners = harris_corners(image, border=4)
        print(f" lattice at {angle:g} deg, {len(corners)} corners of {len(truth)}")
        rows: list[tuple[str, Callable[[], np.ndarray]]] = [
            ("pixel (Harris)", corners.copy),
            ("ghosal5 (corner as edge point)",
             functools.partial(refine_edge_points, image, corners, "ghosal5")),
            ("zernike7 (corner as edge point)",
             functools.partial(refine_edge_points, image, corners, "zernike7")),
            ("improved: lines (default)", functools.partial(refine_intersections, image, corners)),
            ("improved: moments, eq. 39 Newton",
             functools.partial(refine_intersections, image, corners, "moments")),
        ]
        for label, fn in rows:
            err = _nearest_abs(fn(), truth)
            seconds = _median_time(fn, 1 if quick else 3) * 1000 / len(corners)
            print(f"  {label:<34s} mean {err[:, 0].mean():7.4f},{err[:, 1].mean():7.4f}  "
                  f"max {err[:, 0].max():7.4f},{err[:, 1].max():7.4f}  "
                  f"{seconds * 1000:9.2f} ms/1000 pts")


def _pose_rows(ref: np.ndarray, images: list[tuple[float, np.ndarray]],
               pick: Callable[[Any], float]) -> dict[str, list[float]]:
    found: dict[str, list[float]] = {m: [] for m in METHODS}
    for _, image in images:
        for m in METHODS:
            found[m].append(pick(measure_component(image, ref, m)))  # type: ignore[arg-type]
    return found


def pose_tables(ss: Any, quick: bool) -> None:
    """Tables 7 and 8: TQFP48-like component, deflection 1..10 deg and offsets 0.5..1.5 px."""
    x0, y0 = 180.3, 179.6
    ref = ss.tqfp48(x0, y0, 0.0)
    angles = [1.0, 5.0, 10.0] if quick else [float(a) for a in range(1, 11)]
    shifts = [0.5, 0.99, 1.5] if quick else [0.5, 0.6, 0.7, 0.8, 0.9, 0.99, 1.0, 1.1, 1.3, 1.49,
                                             1.5]
    for title, truths, make, pick in (
        ("Table 7  deflection (deg): theta, theta1 pixel, theta2 Ghosal, theta3 improved",
         angles, lambda a: ss.tqfp48(x0, y0, a), lambda p: p.angle),
        ("Table 8  offset (px): S, S1 pixel, S2 Ghosal, S3 improved",
         shifts, lambda s: ss.tqfp48(x0 + s, y0, 0.0), lambda p: p.dx),
    ):
        print(f"\n{title}")
        images = [(t, make(t)) for t in truths]
        found = _pose_rows(ref, images, pick)
        for i, t in enumerate(truths):
            cells = "  ".join(f"{found[m][i]:8.4f} ({abs(found[m][i] - t):.4f})" for m in METHODS)
            print(f"  {t:5.2f}   {cells}")
        for m in METHODS:
            errs = np.abs(np.array(found[m]) - np.array(truths))
            call = functools.partial(measure_component, images[0][1], ref, m)  # type: ignore[arg-type]
            seconds = _median_time(call, 1 if quick else 3)
            print(_row(m, errs, seconds, "ms/call"))


def cross_table(ss: Any, quick: bool) -> None:
    """Cross marks at noise sigma 5, random pose, size and polarity, some with a light ramp."""
    n = 8 if quick else 30
    rng = np.random.default_rng(11)
    centre, angle, times = [], [], []
    missed = 0
    for i in range(n):
        x, y, a = rng.uniform(110, 210), rng.uniform(100, 140), rng.uniform(-44, 44)
        image = ss.cross(x, y, a, length=rng.uniform(60, 120), width=rng.uniform(8, 16),
                         bright=bool(i % 2), noise=5.0, gradient=0.4 if i % 3 == 0 else 0.0,
                         seed=1000 + i)
        t0 = time.perf_counter()
        mark = locate_cross(image)
        times.append(time.perf_counter() - t0)
        if mark is None:
            missed += 1
            continue
        centre.append(np.hypot(mark.x - x, mark.y - y))
        angle.append(abs((mark.angle - a + 45.0) % 90.0 - 45.0))
    print(f"\nCross marks, 320x240, noise sigma 5, {n} random marks, {missed} missed")
    print(_row("centre error (px)", np.array(centre), statistics.median(times), "ms/call"))
    print(_row("angle error (deg)", np.array(angle), statistics.median(times), "ms/call"))


def main(argv: list[str] | None = None) -> int:
    """Print all tables; ``--quick`` runs fewer cases."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer cases, fewer repeats")
    args = parser.parse_args(argv)
    from tests.unit.vision import subpixel_scenes as ss
    edge_tables(ss, args.quick)
    lattice_table(ss, args.quick)
    pose_tables(ss, args.quick)
    cross_table(ss, args.quick)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
