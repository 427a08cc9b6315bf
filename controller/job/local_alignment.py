"""Local wafer alignment: the wafer map refined from where recent dies were really found.

One affine map (:mod:`controller.job.wafer_map`) fits the reference dies, but a stretched tape
moves dies by tens of um from it, differently across the wafer (pitch varies, dies turn). The
job walks the wafer die by die, so the dies just located are the best guide to the next one:
:class:`LocalAlignment` keeps the residual (found minus mapped, mm) of the last ``window``
located dies and predicts a die's position as the mapped one plus the inverse-distance
weighted mean residual of the recent dies within ``radius_mm`` of it (none near: the map
alone). A residual larger than ``max_residual_mm`` is not learned from (a die found at the
wrong place must not drag the map away), and the prediction's shift is bounded by it too.
Units: mm in the machine frame; no clock, no I/O.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field


@dataclass
class LocalAlignment:
    """Refines mapped die positions from the residuals of recently located dies."""

    window: int = 8
    radius_mm: float = 3.0
    max_residual_mm: float = 0.15
    enabled: bool = True
    _recent: deque[tuple[float, float, float, float]] = field(default_factory=deque)

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if not self.radius_mm > 0 or not self.max_residual_mm > 0:
            raise ValueError("radius_mm and max_residual_mm must be > 0")

    def observe(self, mapped: tuple[float, float], found: tuple[float, float]) -> bool:
        """Learn from a die mapped at ``mapped`` and found at ``found`` (mm); False when its
        residual is too large to learn from."""
        rx, ry = found[0] - mapped[0], found[1] - mapped[1]
        if not (math.isfinite(rx) and math.isfinite(ry)):
            raise ValueError(f"die positions must be finite, got {mapped} / {found}")
        if math.hypot(rx, ry) > self.max_residual_mm:
            return False
        self._recent.append((mapped[0], mapped[1], rx, ry))
        while len(self._recent) > self.window:
            self._recent.popleft()
        return True

    def shift(self, mapped: tuple[float, float]) -> tuple[float, float]:
        """The local correction (mm) to add to a die mapped at ``mapped``."""
        if not self.enabled or not self._recent:
            return (0.0, 0.0)
        wsum = sx = sy = 0.0
        for mx, my, rx, ry in self._recent:
            d = math.hypot(mx - mapped[0], my - mapped[1])
            if d > self.radius_mm:
                continue
            w = 1.0 / max(d, 0.05)
            wsum, sx, sy = wsum + w, sx + w * rx, sy + w * ry
        if wsum == 0.0:
            return (0.0, 0.0)
        sx, sy = sx / wsum, sy / wsum
        norm = math.hypot(sx, sy)
        if norm > self.max_residual_mm:
            sx, sy = sx * self.max_residual_mm / norm, sy * self.max_residual_mm / norm
        return (sx, sy)

    def refine(self, mapped: tuple[float, float]) -> tuple[float, float]:
        """The predicted position (mm) of a die mapped at ``mapped``."""
        dx, dy = self.shift(mapped)
        return (mapped[0] + dx, mapped[1] + dy)

    def reset(self) -> None:
        """Forget the recent dies (a new wafer)."""
        self._recent.clear()
