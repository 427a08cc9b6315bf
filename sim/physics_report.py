"""The error models' magnitudes per profile: ``python -m sim.physics_report [profile ...]``.

For each profile (default: realistic and harsh) it prints, from the profile's own models on a
manual clock (no processes, no sleeping):

- per axis, after a move at the axis's maximum rates: the peak ringing seen by the encoder
  and when the drive first reports in-position (window for the window time);
- the camera-to-nozzle drift over the first hour of machine time, for seeds 1-3;
- the best single affine map of wafer 1's die grid (tape stretch alone, seed 6): its largest
  and rms residual, and the largest die rotation.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from sim.clock import ManualClock
from sim.config import SimConfig, load_config
from sim.config_errors import SimConfigError
from sim.faults import FaultBoard
from sim.motion import Axis
from sim.wafer import nominal_centre
from sim.world import World

MOVES = {"x": 100.0, "y": 100.0, "z": 7.0, "theta": 90.0}  # mm or deg


class _Still:
    """An axis standing at ``value`` (the world's AxisState)."""

    def __init__(self, value: float = 0.0) -> None:
        self.value = value

    def position(self, t: float) -> float:
        return self.value

    def planned_position(self, t: float) -> float:
        return self.value

    def velocity(self, t: float) -> float:
        return 0.0


def settling_lines(c: SimConfig) -> list[str]:
    out = []
    for name, distance in MOVES.items():
        cfg = c.axes[name]
        axis = Axis(cfg, ManualClock(), c.physics[name])
        end = axis.move_to(distance, cfg.max_speed, cfg.max_accel, cfg.max_accel)
        final = axis.motor_position(end + 10.0)
        peak = max(abs(axis.motor_position(end + k * 1e-4) - final) for k in range(3000))
        t = end
        while not axis.in_position(t) and t < end + 5.0:
            t += 1e-4
        unit = "mdeg" if cfg.unit == "deg" else "um"
        out.append(f"  {name:5s} {distance:g} {cfg.unit} at {cfg.max_speed:g}/s, "
                   f"{cfg.max_accel:g}/s^2: ringing peak {peak * 1000:.2f} {unit}, in position "
                   f"{(t - end) * 1000:.1f} ms after the move ends (window "
                   f"{cfg.in_position_window * 1000:g} {unit} for "
                   f"{cfg.in_position_time * 1000:g} ms)")
    return out


def _world(c: SimConfig, seed: int, **wafer: float) -> World:
    clock = ManualClock()
    world_cfg = c.world
    if wafer:
        world_cfg = world_cfg.model_copy(update={"wafer": world_cfg.wafer.model_copy(
            update=wafer)})
    axes = {name: _Still() for name in ("x", "y", "z", "theta")}
    return World(world_cfg, clock, axes, FaultBoard(clock=clock.now), seed)


def drift_lines(c: SimConfig) -> list[str]:
    out = []
    for seed in (1, 2, 3):
        world = _world(c, seed)
        a0, a1 = world.top_camera_axis(0.0), world.top_camera_axis(3600.0)
        out.append(f"  seed {seed}: camera-to-nozzle drift over the first hour "
                   f"{math.hypot(a1[0] - a0[0], a1[1] - a0[1]) * 1000:.1f} um "
                   f"(temperature {world.thermal.delta(3600.0):+.2f} K)")
        world.close()
    return out


def tape_lines(c: SimConfig) -> list[str]:
    world = _world(c, 6, offset_sigma=0.0, angle_sigma=0.0)
    cfg = world.config.wafer
    dies = [d for d in world._dies if d.wafer == world.magazine.slots[1].id]
    nominal = np.array([nominal_centre(cfg, d.row, d.col) for d in dies])
    actual = np.array([[d.x, d.y] for d in dies])
    design = np.hstack([nominal, np.ones((len(nominal), 1))])
    fit, *_ = np.linalg.lstsq(design, actual, rcond=None)
    residual = np.hypot(*(design @ fit - actual).T)
    world.close()
    rms = math.sqrt(float((residual ** 2).mean()))
    turn = max(abs(d.angle) for d in dies)
    return [f"  wafer 1 (seed 6, no per-die jitter): best affine map off by up to "
            f"{residual.max() * 1000:.1f} um (rms {rms * 1000:.1f} um); largest die rotation "
            f"{turn:.2f} deg (tape and the wafer's turn on the chuck)"]


def main(argv: list[str] | None = None) -> int:
    names = (sys.argv[1:] if argv is None else argv) or ["realistic", "harsh"]
    for name in names:
        try:
            c = load_config(None, name)
        except SimConfigError as exc:
            print(f"physics_report: {exc}", file=sys.stderr)
            return 2
        print(f"profile {name}")
        for line in (*settling_lines(c), *drift_lines(c), *tape_lines(c)):
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
