"""Backlash: one-sided approach or directional compensation, per axis.

A ball nut or gear with play ``p`` leaves the load ``p / 2`` behind the motor in the direction
it last moved; the drive's encoder reads the motor. Two remedies, chosen per axis
(``[compensation] backlash``):

- ``one_sided``: every move ends travelling in +: a move towards - first goes ``overshoot``
  below its target, then up to it. The load then always lags by the same ``p / 2``, which the
  calibration (made with the same moves) absorbs; no value needs to be known. It costs a short
  extra move on each reversal.
- ``compensate``: the measured play (``chipcell calibrate``, :mod:`controller.calibration`) is
  added in the direction of motion (target + p/2 moving +, - p/2 moving -), and the position
  read back is corrected by the same amount (:meth:`BacklashPlan.load_position`), so the
  cycle's pixel-to-machine conversions use where the load is, not the motor.
- ``off``: nothing.

Units: mm for x, y; deg for theta. Pure: :class:`BacklashPlan` turns a target into the moves
to make and remembers each axis's last direction.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

MODES = ("off", "one_sided", "compensate")


@dataclass(frozen=True)
class AxisBacklash:
    """One axis: ``mode`` (see the module doc), ``overshoot`` of the one-sided approach,
    ``play`` (measured total lost motion) for ``compensate``."""

    mode: str = "off"
    overshoot: float = 0.02
    play: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"backlash mode must be one of {MODES}, got {self.mode!r}")
        if not self.overshoot > 0:
            raise ValueError(f"backlash overshoot must be > 0, got {self.overshoot}")
        if self.play < 0:
            raise ValueError(f"backlash play must be >= 0, got {self.play}")


@dataclass
class BacklashPlan:
    """Backlash handling of the named axes (axes not named are left alone)."""

    axes: Mapping[str, AxisBacklash]
    #: last direction of motion per axis (+1, -1; 0 before any move)
    direction: dict[str, int] = field(default_factory=dict)

    def approach(self, targets: Mapping[str, float], positions: Mapping[str, float]
                 ) -> tuple[dict[str, float] | None, dict[str, float]]:
        """For a move to ``targets`` from the motor ``positions``: the intermediate one-sided
        approach targets (None when no axis needs one) and the final motor targets."""
        first: dict[str, float] = {}
        final: dict[str, float] = {}
        for name, target in targets.items():
            cfg = self.axes.get(name)
            here = positions.get(name, target)
            final[name] = target
            if cfg is None or cfg.mode == "off":
                continue
            if cfg.mode == "one_sided":
                if target < here - 1e-9 or (target <= here + 1e-9
                                            and self.direction.get(name, 1) < 0):
                    first[name] = target - cfg.overshoot
                    self.direction[name] = 1
                elif target > here + 1e-9:
                    self.direction[name] = 1
            else:  # compensate
                moving = 1 if target > self.load_position(name, here) + 1e-9 else (
                    -1 if target < self.load_position(name, here) - 1e-9 else
                    self.direction.get(name, 0))
                if moving:
                    self.direction[name] = moving
                final[name] = target + moving * cfg.play / 2.0
        if first:
            for name in targets:
                first.setdefault(name, final[name])
            return first, final
        return None, final

    def load_position(self, name: str, motor: float) -> float:
        """Where the load is (mm or deg) when the motor reads ``motor``: corrected only for a
        ``compensate`` axis, by half the play against its last direction."""
        cfg = self.axes.get(name)
        if cfg is None or cfg.mode != "compensate":
            return motor
        return motor - self.direction.get(name, 0) * cfg.play / 2.0


def plan_from_config(modes: Mapping[str, str], overshoot_mm: float, overshoot_deg: float,
                     play: Mapping[str, float]) -> tuple[BacklashPlan | None, list[str]]:
    """The plan of ``[compensation] backlash`` (axis -> mode) with the calibration's measured
    ``play`` (axis -> mm or deg); also the axes set to ``compensate`` that have no measured
    play (the caller holds: recalibrate). None when every axis is ``off``."""
    axes: dict[str, AxisBacklash] = {}
    missing: list[str] = []
    for name, mode in modes.items():
        if mode == "off":
            continue
        overshoot = overshoot_deg if name == "theta" else overshoot_mm
        measured = play.get(name)
        if mode == "compensate" and measured is None:
            missing.append(name)
            continue
        axes[name] = AxisBacklash(mode, overshoot, float(measured or 0.0))
    return (BacklashPlan(axes) if axes else None), missing
