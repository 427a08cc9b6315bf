"""``[physics.<axis>]``: the error models that live in one axis (settling, lag, backlash)."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from sim.physics.settling import SettlingConfig


class AxisPhysicsConfig(SettlingConfig):
    """Settling and lag (:class:`SettlingConfig`) plus ``backlash``: the lost motion between
    motor and load (units: mm or deg; 0 = none)."""

    backlash: Annotated[float, Field(ge=0, le=1)] = 0.0

    @property
    def any(self) -> bool:
        return self.active or self.backlash > 0.0
