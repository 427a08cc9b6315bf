"""The wafer magazine: N wafers, one on the chuck at a time, exchanged in a realistic time.

Wafer ``slot`` 1 is on the chuck at power-up (as the machine always had one wafer). An
exchange to slot ``k`` unloads the wafer on the chuck (``unload_time`` s) and loads wafer
``k`` (``load_time`` s); slot 0 only unloads. During an exchange no wafer is on the chuck.
Each wafer has its own id (the configured id for slot 1, then counted on: W1, W2, ...), its
own seeded dies (inked, missing, tape stretch) and its own pose on the chuck: an offset
(``offset_sigma`` mm), rotation (``rotation_sigma`` deg) about its grid centre and a height
(``height_sigma`` mm) the top camera's focus sees.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Annotated, Any

from pydantic import Field

from drivers.config_model import ConfigModel

NonNegative = Annotated[float, Field(ge=0)]


class MagazineConfig(ConfigModel):
    """``[world.magazine]``: number of wafers, exchange times (s), per-wafer pose spread."""

    wafers: Annotated[int, Field(ge=1, le=99)] = 1
    load_time: Annotated[float, Field(ge=0, le=600)] = 8.0
    unload_time: Annotated[float, Field(ge=0, le=600)] = 6.0
    offset_sigma: Annotated[float, Field(ge=0, le=5)] = 0.0
    rotation_sigma: Annotated[float, Field(ge=0, le=10)] = 0.0
    height_sigma: Annotated[float, Field(ge=0, le=1)] = 0.0


class ExchangeRefusedError(RuntimeError):
    """A wafer exchange the machine cannot do now (one is already running)."""


def wafer_ids(first: str, count: int) -> list[str]:
    """Ids of ``count`` wafers: ``first``, then its trailing number counted on (W1, W2, ...),
    or ``first-2``, ``first-3`` ... when it has none."""
    m = re.match(r"^(.*?)(\d+)$", first)
    if m is None:
        return [first] + [f"{first}-{k}" for k in range(2, count + 1)]
    stem, number = m.group(1), int(m.group(2))
    width = len(m.group(2))
    return [f"{stem}{number + k:0{width}d}" for k in range(count)]


@dataclass
class WaferSlot:
    """One wafer: slot number, id, pose on the chuck (mm, deg about ``centre``), height."""

    slot: int
    id: str
    centre: tuple[float, float]
    offset: tuple[float, float] = (0.0, 0.0)
    rotation_deg: float = 0.0
    height: float = 0.0
    dies: list[Any] = field(default_factory=list)

    def place(self, x: float, y: float) -> tuple[float, float]:
        """Chuck position of grid position (x, y) (mm)."""
        if self.rotation_deg == 0.0 and self.offset == (0.0, 0.0):
            return (x, y)
        a = math.radians(self.rotation_deg)
        dx, dy = x - self.centre[0], y - self.centre[1]
        return (self.centre[0] + math.cos(a) * dx - math.sin(a) * dy + self.offset[0],
                self.centre[1] + math.sin(a) * dx + math.cos(a) * dy + self.offset[1])

    def unplace(self, x: float, y: float) -> tuple[float, float]:
        """Grid position of chuck position (x, y): the inverse of :meth:`place`."""
        if self.rotation_deg == 0.0 and self.offset == (0.0, 0.0):
            return (x, y)
        a = math.radians(-self.rotation_deg)
        dx, dy = x - self.offset[0] - self.centre[0], y - self.offset[1] - self.centre[1]
        return (self.centre[0] + math.cos(a) * dx - math.sin(a) * dy,
                self.centre[1] + math.sin(a) * dx + math.cos(a) * dy)

    def to_dict(self) -> dict[str, Any]:
        return {"slot": self.slot, "id": self.id, "centre": list(self.centre),
                "offset": list(self.offset), "rotation_deg": self.rotation_deg,
                "height": self.height}


class Magazine:
    """Which wafer is on the chuck and the exchange in progress (machine time)."""

    def __init__(self, config: MagazineConfig, slots: list[WaferSlot]) -> None:
        self.config = config
        self.slots = {s.slot: s for s in slots}
        self.loaded: int = 1
        self.requested: int = 1
        self._phases: list[tuple[float, int]] = []  # (end time, slot on the chuck after it)
        self.history: list[dict[str, Any]] = []

    @property
    def busy(self) -> bool:
        return bool(self._phases)

    @property
    def done(self) -> bool:
        return not self._phases

    def start(self, slot: int, now: float) -> bool:
        """Start the exchange to ``slot`` (0 = unload only). Returns False if nothing is to
        be done. Raises ValueError for a slot the magazine lacks, ExchangeRefusedError while an
        exchange runs."""
        if slot != 0 and slot not in self.slots:
            raise ValueError(f"WAFER slot must be 0..{len(self.slots)}, got {slot}")
        if self._phases:
            raise ExchangeRefusedError("a wafer exchange is already running")
        self.requested = slot
        if slot == self.loaded:
            return False
        t = now
        if self.loaded:
            t += self.config.unload_time
            self._phases.append((t, 0))
        if slot:
            t += self.config.load_time
            self._phases.append((t, slot))
        self.history.append({"t": now, "from": self.loaded, "to": slot, "done_at": t})
        self.loaded = 0
        return True

    def advance(self, now: float) -> bool:
        """Finish the phases due by ``now``; True if the chuck's wafer changed."""
        changed = False
        while self._phases and self._phases[0][0] <= now:
            _, self.loaded = self._phases.pop(0)
            changed = True
        return changed

    def to_dict(self) -> dict[str, Any]:
        return {**self.config.model_dump(), "loaded": self.loaded, "requested": self.requested,
                "busy": self.busy, "slots": [s.to_dict() for s in self.slots.values()],
                "exchanges": list(self.history),
                "model": "exchange: unload_time s (if a wafer is on the chuck), then load_time "
                         "s (if a slot > 0); chuck pose = centre + R(rotation_deg) (grid - "
                         "centre) + offset"}
