"""Render-time benchmark of the simulated cameras:
``python -m sim.render_bench [frames] [profile]``.

Times ``World.grab`` (scene snapshot, exact-coverage rasterisation, light, blur, noise, uint8)
with the profile's world (default ``ideal``: the embedded defaults; ``realistic`` adds
defocus and vignetting) and imperfections, in typical views, and prints the median per view
in ms (wall clock, and CPU time of this process, which a busy machine inflates less), plus
each wall-clock median as a ratio to one 800x800 float32 Gaussian blur timed in the same
process (a yardstick for the machine's speed).
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Callable
from functools import partial

import cv2
import numpy as np

from sim.clock import ManualClock
from sim.config import load_config
from sim.config_errors import SimConfigError
from sim.faults import FaultBoard
from sim.world import World


class _Axis:
    def __init__(self) -> None:
        self.value = 0.0
        self.speed = 0.0

    def position(self, t: float) -> float:
        return self.value + self.speed * t

    def planned_position(self, t: float) -> float:
        return self.position(t)

    def velocity(self, t: float) -> float:
        return self.speed


def _median_ms(action: Callable[[], object], frames: int,
               clock: Callable[[], float] = time.perf_counter) -> float:
    times = []
    for _ in range(frames):
        start = clock()
        action()
        times.append(clock() - start)
    return 1000.0 * statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    frames = int(args[0]) if args else 50
    profile = args[1] if len(args) > 1 else "ideal"
    try:
        config = load_config(None, profile).world
    except SimConfigError as exc:
        print(f"render_bench: {exc}", file=sys.stderr)
        return 2
    clock = ManualClock()
    axes = {name: _Axis() for name in ("x", "y", "z", "theta")}
    world = World(config, clock, axes, FaultBoard(clock=clock.now), seed=1)
    blur_input = np.random.default_rng(0).random((800, 800), dtype=np.float32)
    yardstick = _median_ms(lambda: cv2.GaussianBlur(blur_input, (0, 0), 0.6), frames)
    views = {
        "top, wafer centre (~16 dies)": ("top", 104.2, 136.0, 0.0),
        "top, substrate site": ("top", 240.0, 120.0, 0.0),
        "top, machine fiducial": ("top", 60.0, 20.0, 0.0),
        "top, wafer, moving 100 mm/s": ("top", 104.2, 136.0, 100.0),
        "bottom, nozzle tip (640x640)": ("bottom", 150.0, 20.0, 0.0),
    }
    print(f"profile: {profile}; frames per view: {frames}; yardstick (800x800 GaussianBlur): "
          f"{yardstick:.2f} ms")
    for label, (camera, x, y, speed) in views.items():
        axes["x"].value, axes["y"].value, axes["x"].speed = x, y, speed
        world.grab(camera)  # warm up buffers
        ms = _median_ms(partial(world.grab, camera), frames)
        cpu = _median_ms(partial(world.grab, camera), frames, time.process_time)
        print(f"{label:34s} median {ms:6.1f} ms wall, {cpu:6.1f} ms CPU "
              f"({ms / yardstick:5.1f} x yardstick)")
    world.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
