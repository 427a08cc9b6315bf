"""Fakes for world tests: scripted axes (AxisState) and a world on a manual clock."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.world import World
from sim.world_config import WorldConfig


class FakeAxis:
    """An axis at a fixed position, or following ``path(t)`` when one is set."""

    def __init__(self, position: float = 0.0) -> None:
        self.value = position
        self.path: Callable[[float], float] | None = None

    def position(self, t: float) -> float:
        return self.path(t) if self.path is not None else self.value

    def planned_position(self, t: float) -> float:
        return self.position(t)

    def velocity(self, t: float) -> float:
        if self.path is None:
            return 0.0
        h = 1e-6
        return (self.path(t + h) - self.path(t - h)) / (2 * h)

    def move_linear(self, t0: float, start: float, end: float, duration: float) -> None:
        """Constant-speed move from ``start`` at ``t0`` to ``end`` ``duration`` s later."""
        def path(t: float) -> float:
            if t <= t0:
                return start
            if t >= t0 + duration:
                return end
            return start + (end - start) * (t - t0) / duration
        self.path = path


def make_world(config: WorldConfig | None = None, seed: int = 1, truth_out: str | None = None,
               **overrides: Any) -> tuple[World, dict[str, FakeAxis], ManualClock, FaultBoard]:
    """A world with fake axes at x = y = z = theta = 0 on a manual clock."""
    clock = ManualClock()
    axes = {name: FakeAxis() for name in ("x", "y", "z", "theta")}
    faults = FaultBoard(clock=clock.now, seed=seed)
    cfg = config if config is not None else WorldConfig.from_mapping(overrides or {})
    world = World(cfg, clock, axes, faults, seed=seed, truth_out=truth_out)
    return world, axes, clock, faults


def perfect(**sections: dict[str, Any]) -> WorldConfig:
    """A config with every imperfection off, plus ``sections`` overrides."""
    mapping: dict[str, Any] = {"imperfections": {"enabled": False}}
    mapping.update(sections)
    return WorldConfig.from_mapping(mapping)
