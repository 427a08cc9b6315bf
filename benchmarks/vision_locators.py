"""Side-by-side benchmark: LI-GHT, the conventional GHT and OpenCV's GeneralizedHoughGuil.

Run ``python -m benchmarks.vision_locators [--out DIR] [--frames N] [--guil-frames K]``.
All three methods see the same exactly rendered 800x800 scenes (one ~180 px die at a
random pose over the full 360 degrees, or a 3x3 wafer grid with one die missing) in one
process. Prints, per method and
scenario: median and p95 time per frame, mean / max position error (px), mean / max angle
error (deg), detection rate and false positives; then the LI-GHT / Guil speed ratio. Times
are wall-clock per ``find``; the ``cpu ms`` column (process CPU time) shows how much of a slow
median is the machine being busy with other work. Writes
``bench.json`` and the paper's Fig. 7 (time against angle search range for LI-GHT and GHT)
as ``fig7.png`` and ``fig7.json`` into ``--out`` (default ``./bench-out/vision``).

A hit counts as a detection of a die when it lies within 5 px and 3 degrees of it (Guil
reports whole pixels and whole degrees); a hit that detects no die is a false positive.
Guil is slow (seconds per frame), so it runs on the first ``--guil-frames`` frames of each
scenario only; its rows say how many.

``--speed`` runs only the speed study instead: the cost per die with 1, 2, 4 and 8 dies on
the wafer grid, then every LI-GHT suite of the evaluation corpus (``benchmarks.corpus``, both
renderers, evaluation seeds), each frame ``--repeats`` times with a fixed baseline (Canny and
two Sobel filters of the same frame) timed after every find, so the figures can be judged on a
busy machine; ``--quiet-load L`` first waits until the load average is at most L. Writes
``speed.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks import vision_scenes as scenes
from vision.ght import GHT
from vision.light import LIGHT

Pose = tuple[float, float, float]
Finder = Callable[[np.ndarray, int], list[Pose]]
SHAPE = (800, 800)


@dataclass
class Frame:
    """One benchmark image and the true poses of the dies in it."""

    image: np.ndarray
    truth: list[Pose]


@dataclass
class Row:
    """Results of one method on one scenario."""

    method: str
    scenario: str
    frames: int
    times_ms: list[float] = field(default_factory=list)
    cpu_ms: list[float] = field(default_factory=list)
    pos_err: list[float] = field(default_factory=list)
    ang_err: list[float] = field(default_factory=list)
    dies: int = 0
    detected: int = 0
    false_positives: int = 0

    def summary(self) -> dict[str, float | int | str]:
        t = np.array(self.times_ms) if self.times_ms else np.array([np.nan])
        c = np.array(self.cpu_ms) if self.cpu_ms else np.array([np.nan])
        p = np.array(self.pos_err) if self.pos_err else np.array([np.nan])
        a = np.array(self.ang_err) if self.ang_err else np.array([np.nan])
        return {
            "method": self.method, "scenario": self.scenario, "frames": self.frames,
            "median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "median_cpu_ms": float(np.median(c)),
            "pos_mean_px": float(p.mean()), "pos_max_px": float(p.max()),
            "ang_mean_deg": float(a.mean()), "ang_max_deg": float(a.max()),
            "detection_rate": self.detected / max(self.dies, 1),
            "false_positives": self.false_positives,
        }


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _random_pose(rng: np.random.Generator, margin: float = 160.0) -> Pose:
    h, w = SHAPE
    return (float(rng.uniform(margin, w - margin)), float(rng.uniform(margin, h - margin)),
            float(rng.uniform(-180.0, 180.0)))


def make_scenarios(frames: int, seed: int = 7) -> dict[str, list[Frame]]:
    """The benchmark scenes, reproducible from ``seed``."""
    rng = np.random.default_rng(seed)
    layers = scenes.die_layers()
    out: dict[str, list[Frame]] = {}

    def single(n: int, blur: float, noise: float, gain: float = 1.0,
               gradient: float = 0.0) -> list[Frame]:
        result = []
        for _ in range(n):
            pose = _random_pose(rng)
            img = scenes.scene(SHAPE, [pose], layers, rng, blur=blur, noise=noise, gain=gain,
                               gradient=gradient)
            result.append(Frame(img, [pose]))
        return result

    out["near-clean s=1 b=0.8"] = single(frames, 0.8, 1.0)
    out["harder s=5 b=1 light"] = single(frames, 1.0, 5.0, gain=0.7, gradient=0.5)
    occluded = []
    for i in range(max(frames // 2, 1)):
        pose = _random_pose(rng)
        occ = [scenes.occluder(*pose, corner=i)]
        img = scenes.scene(SHAPE, [pose], layers, rng, blur=0.8, noise=2.0, occluders=occ)
        occluded.append(Frame(img, [pose]))
    out["occluded 25%"] = occluded
    grid = []
    for _ in range(max(frames // 6, 2)):
        dies = [(150.0 + 250 * i + rng.uniform(-4, 4), 150.0 + 250 * j + rng.uniform(-4, 4),
                 float(rng.uniform(-180, 180))) for j in range(3) for i in range(3)]
        del dies[int(rng.integers(0, 9))]
        grid.append(Frame(scenes.scene(SHAPE, dies, layers, rng, blur=0.8, noise=2.0), dies))
    out["3x3 grid, 1 missing"] = grid
    return out


def _score_frame(row: Row, truth: Sequence[Pose], hits: Sequence[Pose]) -> None:
    used = [False] * len(hits)
    for x, y, a in truth:
        row.dies += 1
        best, best_d = -1, 5.0
        for k, (hx, hy, ha) in enumerate(hits):
            d = float(np.hypot(hx - x, hy - y))
            if not used[k] and d <= best_d and _angle_diff(ha, a) <= 3.0:
                best, best_d = k, d
        if best >= 0:
            used[best] = True
            row.detected += 1
            row.pos_err.append(best_d)
            row.ang_err.append(_angle_diff(hits[best][2], a))
    row.false_positives += used.count(False)


def run_method(name: str, finder: Finder, scenario: str, frames: Sequence[Frame]) -> Row:
    """Time ``finder`` on every frame and score it against the truth."""
    row = Row(method=name, scenario=scenario, frames=len(frames))
    for frame in frames:
        n = len(frame.truth) + (1 if len(frame.truth) > 1 else 0)
        c0 = time.process_time()
        t0 = time.perf_counter()
        hits = finder(frame.image, n)
        row.times_ms.append((time.perf_counter() - t0) * 1e3)
        row.cpu_ms.append((time.process_time() - c0) * 1e3)
        _score_frame(row, frame.truth, hits)
    return row


def locator_finder(model: LIGHT | GHT) -> Finder:
    def find(image: np.ndarray, n: int) -> list[Pose]:
        return [(m.x, m.y, m.angle) for m in model.find(image, max_matches=n, min_score=0.5)]
    return find


def guil_finder(template: np.ndarray) -> Finder:
    """``cv2.createGeneralizedHoughGuil`` over 0..360 degrees in 1 degree steps, scale ~1.

    ``maxBufferSize`` is 100: with 300 one 800x800 frame took 27 s of CPU here, with
    OpenCV's default of 1000 it did not finish in ten minutes. Hits are ranked by their
    position votes.

    Guil reports the position of template pixel (w // 2, h // 2) and a clockwise angle; both
    are converted to our origin ((w - 1) / 2, (h - 1) / 2) and counter-clockwise degrees.
    """
    g = cv2.createGeneralizedHoughGuil()
    g.setMinDist(100)
    g.setLevels(360)
    g.setDp(1)
    g.setMaxBufferSize(100)  # OpenCV's default 1000 takes minutes per frame here
    g.setMinAngle(0)
    g.setMaxAngle(360)
    g.setAngleStep(1)
    g.setAngleThresh(100)
    g.setMinScale(0.95)  # Guil needs min < max; three scales around 1
    g.setMaxScale(1.05)
    g.setScaleStep(0.05)
    g.setScaleThresh(50)
    g.setPosThresh(20)
    g.setCannyLowThresh(50)
    g.setCannyHighThresh(100)
    g.setTemplate(template)
    h, w = template.shape
    shift = np.array([w // 2 - (w - 1) / 2.0, h // 2 - (h - 1) / 2.0])

    def find(image: np.ndarray, n: int) -> list[Pose]:
        positions, votes = g.detect(image)
        if positions is None or len(positions) == 0:
            return []
        pos = positions.reshape(-1, 4)
        order = np.argsort(-votes.reshape(len(pos), -1)[:, 0]) if votes is not None else None
        pos = pos[order] if order is not None else pos
        out = []
        for x, y, _scale, angle in pos[:n]:
            a = float(-angle)
            r = np.deg2rad(a)
            c, s = np.cos(r), np.sin(r)
            dx = c * shift[0] + s * shift[1]
            dy = -s * shift[0] + c * shift[1]
            out.append((float(x - dx), float(y - dy), float((a + 180.0) % 360.0 - 180.0)))
        return out
    return find


def fig7(light: LIGHT, ght: GHT, out: Path, frames: int, seed: int = 11) -> dict[str, list[float]]:
    """Median time against angle search range for LI-GHT and GHT (paper Fig. 7)."""
    rng = np.random.default_rng(seed)
    layers = scenes.die_layers()
    ranges = [10.0, 30.0, 60.0, 90.0, 180.0, 270.0, 360.0]
    data: dict[str, list[float]] = {"range_deg": ranges, "LIGHT_ms": [], "GHT_ms": [],
                                    "LIGHT_cpu_ms": [], "GHT_cpu_ms": []}
    for span in ranges:
        imgs = []
        for _ in range(frames):
            x, y, _a = _random_pose(rng)
            a = float(rng.uniform(-0.4 * span, 0.4 * span))
            imgs.append(scenes.scene(SHAPE, [(x, y, a)], layers, rng, blur=0.8, noise=1.0))
        window = (-span / 2.0, span / 2.0)
        for name, model in (("LIGHT", light), ("GHT", ght)):
            times, cpu = [], []
            for img in imgs:
                c0 = time.process_time()
                t0 = time.perf_counter()
                model.find(img, angle_range=window)
                times.append((time.perf_counter() - t0) * 1e3)
                cpu.append((time.process_time() - c0) * 1e3)
            data[f"{name}_ms"].append(float(np.median(times)))
            data[f"{name}_cpu_ms"].append(float(np.median(cpu)))
    (out / "fig7.json").write_text(json.dumps(data, indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(ranges, data["GHT_ms"], "o-", color="C0", label="conventional GHT (3-D acc.)")
    ax.plot(ranges, data["LIGHT_ms"], "s-", color="C1", label="LI-GHT (2-D + 1-D acc.)")
    ax.plot(ranges, data["GHT_cpu_ms"], "o--", color="C0", alpha=0.5, label="GHT, CPU time")
    ax.plot(ranges, data["LIGHT_cpu_ms"], "s--", color="C1", alpha=0.5,
            label="LI-GHT, CPU time")
    ax.set_xlabel("angle search range (deg)")
    ax.set_ylabel("median time per 800x800 frame (ms)")
    ax.set_yscale("log")
    ax.set_title("Fig. 7 reproduction: time vs angle search range")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "fig7.png", dpi=120)
    plt.close(fig)
    return data


def _format(rows: Sequence[dict[str, float | int | str]]) -> str:
    head = (f"{'method':<7} {'scenario':<22} {'n':>3} {'med ms':>9} {'p95 ms':>9} "
            f"{'cpu ms':>9} "
            f"{'pos mean':>9} {'pos max':>8} {'ang mean':>9} {'ang max':>8} {'det':>6} {'FP':>3}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['method']:<7} {r['scenario']:<22} {r['frames']:>3} {r['median_ms']:>9.1f} "
            f"{r['p95_ms']:>9.1f} {r['median_cpu_ms']:>9.1f} "
            f"{r['pos_mean_px']:>9.4f} {r['pos_max_px']:>8.4f} "
            f"{r['ang_mean_deg']:>9.4f} {r['ang_max_deg']:>8.4f} "
            f"{100 * float(r['detection_rate']):>5.0f}% {r['false_positives']:>3}")
    return "\n".join(lines)


# -- speed study: time per suite against a fixed baseline, and the cost per die -------------

SPEED_SUITES = ("clean", "noisy", "occluded", "damaged", "missing", "textured", "grid")


def baseline_work(image: np.ndarray) -> None:
    """The fixed reference work timed beside every find: ``cv2.Canny`` and two ``cv2.Sobel``
    of the same frame (its time tracks how busy the machine is)."""
    cv2.Canny(image, 50, 150)
    cv2.Sobel(image, cv2.CV_16S, 1, 0)
    cv2.Sobel(image, cv2.CV_16S, 0, 1)


def _clock(fn: Callable[..., Any], *args: Any, **kwargs: Any) -> tuple[Any, float, float]:
    """(result, wall ms, CPU ms) of one call of ``fn``."""
    c0, t0 = time.process_time(), time.perf_counter()
    result = fn(*args, **kwargs)
    return result, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3


def time_frames(model: LIGHT, frames: Sequence[Frame], repeats: int) -> dict[str, Any]:
    """Wall and CPU ms per frame, ``repeats`` times each, every find followed by the baseline.

    ``*_first``: the first pass (one find per frame, as a user sees it); ``*_min``: per frame
    the least of the repeats (the cost with the least interference from other work);
    ``ratio_*``: per frame, least find CPU time over least baseline CPU time. Detection and
    errors are scored on the first pass.
    """
    row = Row(method="LIGHT", scenario="", frames=len(frames))
    first, least, base, ratio = [], [], [], []
    load0 = os.getloadavg()[0]
    for frame in frames:
        n = len(frame.truth) + (1 if len(frame.truth) > 1 else 0)
        runs, refs = [], []
        for r in range(repeats):
            hits, wall, cpu = _clock(model.find, frame.image, max_matches=n)
            runs.append((wall, cpu))
            refs.append(_clock(baseline_work, frame.image)[1:])
            if r == 0:
                _score_frame(row, frame.truth, [(m.x, m.y, m.angle) for m in hits])
        first.append(runs[0])
        least.append((min(w for w, _ in runs), min(c for _, c in runs)))
        base.append((min(w for w, _ in refs), min(c for _, c in refs)))
        ratio.append(least[-1][1] / max(base[-1][1], 1e-6))
    f, m, b = np.array(first), np.array(least), np.array(base)
    out: dict[str, Any] = {"frames": len(frames), "load_before": load0,
                           "load_after": os.getloadavg()[0]}
    for name, arr in (("first", f), ("min", m)):
        out |= {f"wall_median_{name}": float(np.median(arr[:, 0])),
                f"wall_max_{name}": float(arr[:, 0].max()),
                f"cpu_median_{name}": float(np.median(arr[:, 1])),
                f"cpu_max_{name}": float(arr[:, 1].max())}
    s = row.summary()
    out |= {"baseline_cpu_median": float(np.median(b[:, 1])),
            "baseline_wall_median": float(np.median(b[:, 0])),
            "ratio_median": float(np.median(ratio)), "ratio_max": float(np.max(ratio)),
            "detected": row.detected, "dies": row.dies, "false_positives": row.false_positives,
            "pos_mean_px": float(s["pos_mean_px"]), "ang_mean_deg": float(s["ang_mean_deg"])}
    return out


def grid_frames(dies: int, count: int, seed: int = 3) -> list[Frame]:
    """Own-renderer frames with ``dies`` dies on random cells of the 3x3 wafer grid."""
    rng = np.random.default_rng(seed + dies)
    cells = [(150.0 + 250 * i, 150.0 + 250 * j) for j in range(3) for i in range(3)]
    out = []
    for _ in range(count):
        poses = [(cells[c][0] + rng.uniform(-4, 4), cells[c][1] + rng.uniform(-4, 4),
                  float(rng.uniform(-180, 180))) for c in rng.permutation(9)[:dies]]
        out.append(Frame(scenes.scene(SHAPE, poses, scenes.die_layers(), rng, blur=0.8,
                                      noise=2.0), poses))
    return out


def wait_for_quiet(limit: float, max_wait: float, poll: float = 15.0) -> float:
    """Wait until the 1-minute load average is at most ``limit`` or ``max_wait`` s passed;
    returns the load average seen last."""
    deadline = time.monotonic() + max_wait
    load = os.getloadavg()[0]
    while load > limit and time.monotonic() < deadline:
        time.sleep(min(poll, max(deadline - time.monotonic(), 0.0)))
        load = os.getloadavg()[0]
    return load


def speed(out: Path, repeats: int, per_suite: int) -> dict[str, object]:
    """Cost per die for 1, 2, 4, 8 dies, then every corpus suite on both renderers
    (evaluation seeds), each against the baseline in the same run; prints the tables."""
    from benchmarks import vision_corpus as vc  # the corpus (and its renderers) only here
    from benchmarks.corpus import EVAL_SEEDS
    from benchmarks.corpus import scenes as cs

    template = scenes.template(scenes.die_layers())
    plain = LIGHT.from_template(template)
    textured = _textured_model(vc, cs)
    plain.find(grid_frames(1, 1)[0].image)
    scaling = []
    print(f"\ncost per die (own renderer, 3x3 grid cells, min of {repeats} per frame):")
    print("  dies  cpu ms/frame  cpu ms/die  wall ms/frame  x baseline  found  load")
    for k in (1, 2, 4, 8):
        r = time_frames(plain, grid_frames(k, 4), repeats)
        r["dies_per_frame"] = k
        scaling.append(r)
        print(f"  {k:4d}  {r['cpu_median_min']:12.1f}  {r['cpu_median_min'] / k:10.2f}  "
              f"{r['wall_median_min']:13.1f}  {r['ratio_median']:10.1f}  "
              f"{r['detected']}/{r['dies']}  {r['load_after']:.1f}", flush=True)
    suites = []
    print("\nLI-GHT per suite (evaluation seeds): ms median/max, first pass and least of "
          f"{repeats}; x baseline (CPU, median/max)")
    print("  renderer suite      wall first   cpu first    wall least   cpu least    "
          "x base      found  err px/deg     load")
    for renderer in cs.RENDERERS:
        for suite in SPEED_SUITES:
            n = per_suite if suite != "grid" else max(per_suite // 4, 2)
            frames = [Frame(img, truth) for img, truth in
                      vc.light_frames(renderer, suite, EVAL_SEEDS[:n])]
            model = textured if suite == "textured" else plain
            r = time_frames(model, frames, repeats)
            r |= {"renderer": renderer, "suite": suite}
            suites.append(r)
            print(f"  {renderer:8s} {suite:9s}"
                  f"  {r['wall_median_first']:5.1f}/{r['wall_max_first']:5.1f}"
                  f"  {r['cpu_median_first']:5.1f}/{r['cpu_max_first']:5.1f}"
                  f"  {r['wall_median_min']:5.1f}/{r['wall_max_min']:5.1f}"
                  f"  {r['cpu_median_min']:5.1f}/{r['cpu_max_min']:5.1f}"
                  f"  {r['ratio_median']:4.1f}/{r['ratio_max']:4.1f}"
                  f"  {r['detected']}/{r['dies']} fp {r['false_positives']}"
                  f"  {r['pos_mean_px']:.4f}/{r['ang_mean_deg']:.4f}"
                  f"  {r['load_before']:.1f}-{r['load_after']:.1f}", flush=True)
    result: dict[str, object] = {"scaling": scaling, "suites": suites, "repeats": repeats,
                                 "cpus": os.cpu_count(), "cv2": cv2.__version__}
    (out / "speed.json").write_text(json.dumps(result, indent=1))
    print(f"\nwrote {out / 'speed.json'}")
    return result


def _textured_model(vc: Any, cs: Any) -> LIGHT:
    """LI-GHT taught on the corpus's textured die (as ``benchmarks.vision_corpus`` does)."""
    from benchmarks.corpus import library as lib

    tpl = cs.render("second", (220, 220), lib.place(vc.die_design("textured"), 109.5, 109.5,
                                                     0.0),
                    scenes.BACKGROUND, cs.Condition(0.8, 0.0), np.random.default_rng(0))
    return LIGHT.from_template(tpl)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.vision_locators",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench-out/vision"))
    parser.add_argument("--frames", type=int, default=30, help="frames per scenario")
    parser.add_argument("--guil-frames", type=int, default=3,
                        help="frames per scenario for Guil (0 = skip Guil)")
    parser.add_argument("--fig7-frames", type=int, default=5)
    parser.add_argument("--speed", action="store_true",
                        help="run only the speed study (cost per die, every corpus suite, "
                             "against a Canny + Sobel baseline) and write speed.json")
    parser.add_argument("--repeats", type=int, default=5, help="--speed: finds per frame")
    parser.add_argument("--per-suite", type=int, default=15,
                        help="--speed: frames per corpus suite (the grid gets a quarter)")
    parser.add_argument("--quiet-load", type=float, default=None,
                        help="--speed: first wait until the 1-minute load average is at "
                             "most this (up to --max-wait s)")
    parser.add_argument("--max-wait", type=float, default=600.0)
    args = parser.parse_args(argv)
    if args.frames < 1 or args.guil_frames < 0 or args.fig7_frames < 1:
        parser.error("--frames and --fig7-frames must be >= 1, --guil-frames >= 0")
    if args.repeats < 1 or args.per_suite < 1 or args.max_wait < 0:
        parser.error("--repeats and --per-suite must be >= 1, --max-wait >= 0")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.speed:
        if args.quiet_load is not None:
            print(f"load average {wait_for_quiet(args.quiet_load, args.max_wait):.2f} "
                  f"(waited for <= {args.quiet_load})")
        speed(args.out, args.repeats, args.per_suite)
        return 0

    template = scenes.template(scenes.die_layers())
    t0 = time.perf_counter()
    light = LIGHT.from_template(template)
    light_train = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    ght = GHT.from_template(template)
    ght_train = (time.perf_counter() - t0) * 1e3
    guil = guil_finder(template) if args.guil_frames else None
    scen = make_scenarios(args.frames)
    warm = scen["near-clean s=1 b=0.8"][0].image
    light.find(warm)
    ght.find(warm)

    rows: list[dict[str, float | int | str]] = []
    methods: list[tuple[str, Finder, int]] = [
        ("LIGHT", locator_finder(light), args.frames),
        ("GHT", locator_finder(ght), args.frames),
    ]
    if guil is not None:
        methods.append(("Guil", guil, args.guil_frames))
    for scenario, frames in scen.items():
        for name, finder, limit in methods:
            row = run_method(name, finder, scenario, frames[:limit])
            rows.append(row.summary())
            print(f"  done {name:<6} {scenario} ({row.frames} frames)", file=sys.stderr,
                  flush=True)

    print()
    print(f"chip locator benchmark: {SHAPE[1]}x{SHAPE[0]} frames, ~180 px die, "
          f"full 360 deg search, {os.cpu_count()} CPUs, cv2 {cv2.__version__}, "
          f"numpy {np.__version__}")
    print(f"training: LIGHT {light_train:.0f} ms, GHT {ght_train:.0f} ms")
    print(_format(rows))
    ratio = None
    near = [r for r in rows if r["scenario"] == "near-clean s=1 b=0.8"]
    by = {str(r["method"]): r for r in near}
    if "Guil" in by:
        ratio = float(by["Guil"]["median_ms"]) / float(by["LIGHT"]["median_ms"])
        ght_ratio = float(by["GHT"]["median_ms"]) / float(by["LIGHT"]["median_ms"])
        print(f"\nspeed (near-clean wall-time medians): Guil / LIGHT = {ratio:.0f}x, "
              f"GHT / LIGHT = {ght_ratio:.1f}x")
    f7 = fig7(light, ght, args.out, args.fig7_frames)
    print("\nFig. 7 (median ms vs angle search range):")
    print("  range  " + " ".join(f"{r:>7.0f}" for r in f7["range_deg"]))
    print("  LIGHT  " + " ".join(f"{t:>7.1f}" for t in f7["LIGHT_ms"]))
    print("  GHT    " + " ".join(f"{t:>7.1f}" for t in f7["GHT_ms"]))
    print("  (CPU)  LIGHT " + " ".join(f"{t:.1f}" for t in f7["LIGHT_cpu_ms"])
          + " | GHT " + " ".join(f"{t:.1f}" for t in f7["GHT_cpu_ms"]))
    result = {
        "rows": rows, "guil_over_light": ratio, "fig7": f7,
        "train_ms": {"LIGHT": light_train, "GHT": ght_train},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "cv2": cv2.__version__, "numpy": np.__version__},
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    (args.out / "bench.json").write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out / 'bench.json'}, {args.out / 'fig7.png'}, {args.out / 'fig7.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
