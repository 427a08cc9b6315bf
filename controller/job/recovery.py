"""The station as crash recovery (:mod:`controller.job.resume`) asks it: Z, vacuum, a look."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from controller.angles import wrap180
from controller.cycle import Pose
from controller.job.context import JobContext


class StationRecovery:
    """Implements :class:`controller.job.resume.RecoveryHardware` on ``ctx``'s station;
    ``look(x, y, what)`` puts the top camera over (x, y) mm and returns a frame."""

    def __init__(self, ctx: JobContext, look: Callable[[float, float, str], np.ndarray]) -> None:
        self.ctx = ctx
        self.look = look

    def raise_z(self) -> None:
        ctx = self.ctx
        if ctx.motion.position("z") < ctx.settings.z_travel - 0.02:
            ctx.motion.move({"z": ctx.settings.z_travel}, "recover", 10.0)

    def vacuum_valve(self) -> bool:
        return bool(self.ctx.station.io.status().vacuum)

    def vacuum_kpa(self) -> float:
        return float(self.ctx.station.io.vacuum_kpa())

    def set_vacuum(self, on: bool) -> None:
        self.ctx.station.io.set_vacuum(on)

    def look_for_die(self, x: float, y: float) -> Pose | None:
        ctx = self.ctx
        if ctx.die_model is None:
            return None
        image = self.look(x, y, "recover")
        hx, hy = ctx.motion.position("x"), ctx.motion.position("y")
        h, w = image.shape[:2]
        seen = ctx.die_model.locate(image, ((w - 1) / 2.0, (h - 1) / 2.0),
                                    ctx.settings.search_radius_mm / ctx.settings.pixel_mm)
        if seen is None:
            return None
        px, py = ctx.cal.top_point(seen.u, seen.v, hx, hy)
        return Pose(px, py, wrap180(ctx.cal.top_angle(seen.angle)))
