"""Motion safety: every move is checked here before anything reaches a drive.

A :class:`MotionGuard` holds the soft limits, velocity/acceleration maxima, which axes are homed
and the Z-down interlock; each :class:`GuardedAxis` wraps a backend axis and asks the guard
before it forwards a move. A refused move raises (LimitViolation, NotHomed,
InterlockViolation) and sends nothing to the refused axis' drive.

Interlock: while Z is below ``z_safe`` (commanded or actual), X and Y may only move within
``xy_window`` mm of where they were when Z went down; Z may only go down while X and Y stand
still, and never in the same group move as an X/Y move outside that window.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from dataclasses import dataclass

from drivers.axis import Axis, AxisStatus, DriveState
from drivers.errors import InterlockViolation, LimitViolation, NotHomed


@dataclass(frozen=True)
class AxisLimits:
    """Soft travel ``minimum``..``maximum`` (unit) and ``max_velocity`` (unit/s),
    ``max_accel`` (unit/s^2) of one axis."""

    minimum: float
    maximum: float
    max_velocity: float
    max_accel: float

    def __post_init__(self) -> None:
        if not self.minimum < self.maximum:
            raise ValueError(f"soft limits need minimum < maximum, got {self.minimum}, "
                             f"{self.maximum}")
        if not (self.max_velocity > 0 and self.max_accel > 0):
            raise ValueError("max_velocity and max_accel must be > 0")


class MotionGuard:
    """Shared safety state of the guarded axes of one station."""

    def __init__(
        self,
        limits: Mapping[str, AxisLimits],
        *,
        z_axis: str = "z",
        xy_axes: tuple[str, ...] = ("x", "y"),
        z_safe: float = -1.0,
        xy_window: float = 0.05,
        require_homing: bool = True,
    ) -> None:
        self.limits = dict(limits)
        self.z_axis = z_axis
        self.xy_axes = xy_axes
        self.z_safe = z_safe
        self.xy_window = xy_window
        self.require_homing = require_homing
        self.axes: dict[str, GuardedAxis] = {}
        self.homed: set[str] = set()
        self._commanded: dict[str, float] = {}
        self._anchor: dict[str, float] = {}

    def wrap(self, axis: Axis) -> GuardedAxis:
        """A guarded view of ``axis`` (its name must have limits)."""
        if axis.name not in self.limits:
            raise ValueError(f"no soft limits configured for axis {axis.name!r}")
        guarded = GuardedAxis(axis, self)
        self.axes[axis.name] = guarded
        return guarded

    def sync(self) -> None:
        """Adopt the drives' present state (homed flags, Z down) after connecting."""
        for name, axis in self.axes.items():
            if axis.inner.status.homed:
                self.homed.add(name)
        if self.z_down():
            self._set_anchors()

    # --- checks -----------------------------------------------------------------------------
    def check_move(self, name: str, target: float, velocity: float | None,
                   accel: float | None) -> tuple[float, float]:
        """Check one move; returns the (clamped) velocity and acceleration to use."""
        lim = self.limits[name]
        if not math.isfinite(target) or not lim.minimum <= target <= lim.maximum:
            raise LimitViolation(name, target, (lim.minimum, lim.maximum))
        if self.require_homing and name not in self.homed:
            raise NotHomed(name)
        inner = self.axes[name].inner
        v = inner.default_velocity if velocity is None else velocity
        a = inner.default_accel if accel is None else accel
        if not (v > 0 and a > 0):
            raise ValueError(f"axis {name}: velocity and acceleration must be > 0, got {v}, {a}")
        if name in self.xy_axes and self.z_down():
            self._check_in_window(name, target)
        if name == self.z_axis and target < self.z_safe and not self.z_down():
            for xy in self.xy_axes:
                if xy not in self.axes:
                    continue
                status = self.axes[xy].inner.status
                commanded = self._commanded.get(xy, status.position)
                if status.moving or abs(status.position - commanded) > self.xy_window:
                    raise InterlockViolation(
                        f"axis {name}: refusing to lower Z to {target:g} while {xy} moves "
                        f"(at {status.position:g}, going to {commanded:g}); nothing sent", name)
        return min(v, lim.max_velocity), min(a, lim.max_accel)

    def check_group(self, targets: Mapping[str, float]) -> None:
        """Check moves started together: Z going down with X/Y leaving their window is refused."""
        z_target = targets.get(self.z_axis)
        if z_target is None or z_target >= self.z_safe:
            return
        for xy in self.xy_axes:
            if xy in targets:
                here = self._anchor.get(xy, self._commanded.get(xy))
                if here is None or abs(targets[xy] - here) > self.xy_window:
                    raise InterlockViolation(
                        f"moving {xy} together with Z going down to {z_target:g} is refused; "
                        "nothing sent", xy)

    def _check_in_window(self, name: str, target: float) -> None:
        anchor = self._anchor.get(name)
        if anchor is None or abs(target - anchor) > self.xy_window:
            where = "unknown" if anchor is None else f"{anchor:g}"
            raise InterlockViolation(
                f"axis {name}: move to {target:g} refused while Z is below its safe height "
                f"{self.z_safe:g} (allowed within {self.xy_window:g} of {where}); nothing sent",
                name)

    def z_down(self) -> bool:
        """True while Z is commanded or actually below its safe height."""
        z = self.axes.get(self.z_axis)
        if z is None:
            return False
        commanded = self._commanded.get(self.z_axis)
        if commanded is not None and commanded < self.z_safe:
            return True
        return z.inner.position < self.z_safe

    def _set_anchors(self) -> None:
        for xy in self.xy_axes:
            if xy in self.axes:
                here = self._commanded.get(xy)
                self._anchor[xy] = self.axes[xy].inner.position if here is None else here

    # --- bookkeeping by the guarded axes ------------------------------------------------------
    def about_to_move(self, name: str, target: float) -> None:
        """Called after the checks, before the move is sent: Z going down fixes the X/Y window."""
        if name == self.z_axis and target < self.z_safe and not self.z_down():
            self._set_anchors()

    def moved(self, name: str, target: float) -> None:
        """Called once the drive accepted a move to ``target``."""
        self._commanded[name] = target

    def stopped(self, name: str) -> None:
        """A stop leaves the axis somewhere short of its target: forget the target."""
        self._commanded.pop(name, None)


class GuardedAxis(Axis):
    """An axis whose moves go through a :class:`MotionGuard` first (``guard`` attribute)."""

    def __init__(self, inner: Axis, guard: MotionGuard) -> None:
        super().__init__(inner.name, inner.unit, inner.scale,
                         default_velocity=inner.default_velocity,
                         default_accel=inner.default_accel, tolerance=inner.tolerance)
        self.inner = inner
        self.guard = guard

    @property
    def limits(self) -> AxisLimits:
        return self.guard.limits[self.name]

    def check_move(self, position: float, velocity: float | None = None,
                   accel: float | None = None) -> None:
        self.guard.check_move(self.name, position, velocity, accel)

    def move_to(self, position: float, velocity: float | None = None,
                accel: float | None = None) -> None:
        v, a = self.guard.check_move(self.name, position, velocity, accel)
        self.guard.about_to_move(self.name, position)
        self.inner.move_to(position, v, a)
        self.guard.moved(self.name, position)

    def home(self, timeout: float = 30.0, cancel: threading.Event | None = None) -> None:
        """Home the axis; X/Y homing is refused while Z is down, like any X/Y motion."""
        if self.name in self.guard.xy_axes and self.guard.z_down():
            raise InterlockViolation(f"axis {self.name}: homing refused while Z is down; "
                                     "nothing sent", self.name)
        self.guard.homed.discard(self.name)
        self.guard.stopped(self.name)
        self.inner.home(timeout, cancel)
        self.guard.homed.add(self.name)

    def wait_in_position(self, timeout: float, cancel: threading.Event | None = None) -> None:
        self.inner.wait_in_position(timeout, cancel)

    def sample_position(self) -> float:
        return self.inner.sample_position()

    def stop(self) -> None:
        self.guard.stopped(self.name)
        self.inner.stop()

    def quick_stop(self) -> None:
        self.guard.stopped(self.name)
        self.inner.quick_stop()

    def reset_alarm(self) -> None:
        self.inner.reset_alarm()

    def enable(self) -> None:
        self.inner.enable()

    def disable(self) -> None:
        self.inner.disable()

    def close(self) -> None:
        self.inner.close()

    @property
    def position(self) -> float:
        return self.inner.position

    @property
    def status(self) -> AxisStatus:
        return self.inner.status

    @property
    def target(self) -> float | None:
        return self.inner.target

    # hooks: never used (public methods are overridden), kept for the ABC
    def _enable(self) -> None:
        self.inner.enable()

    def _disable(self) -> None:
        self.inner.disable()

    def _start_homing(self) -> None:
        raise NotImplementedError("GuardedAxis homes through its inner axis")

    def _start_move(self, target: int, velocity: int, accel: int) -> None:
        raise NotImplementedError("GuardedAxis moves through its inner axis")

    def _stop(self) -> None:
        self.inner.stop()

    def _reset_alarm(self) -> None:
        self.inner.reset_alarm()

    def _read_state(self) -> DriveState:
        s = self.inner.status
        return DriveState(s.enabled, s.homed, s.moving, s.in_position, s.alarm_code,
                          s.alarm_text, self.inner.to_counts(s.position))
