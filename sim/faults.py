"""Fault injection board of the simulated machine.

Faults come from the loopback control endpoint (one JSON command each) or from the config's
``[[faults.scheduled]]`` list (the same command plus ``at``, machine seconds). Components ask
the board, at the moment they act, whether a fault applies to them. All methods are
thread-safe. Commands (``kind`` and its keys):

==================  ====================================  =====================================
kind                keys                                  effect
==================  ====================================  =====================================
drive_alarm         axis, code (int, default 0x10)        the drive enters alarm now
drive_silent        axis, seconds (> 0)                   the drive answers nothing for a while
modbus_exception    axis, code (1..11), count (>= 1)      next ``count`` Modbus requests get it
can_frame_loss      count (>= 1) or rate (0..1)           drop next frames, or a random share
vacuum_leak         kpa (>= 0)                            nozzle vacuum falls by ``kpa``
vacuum_supply       kpa (>= 0)                            supply pressure reads ``kpa``
camera_black        camera (top|bottom), count (>= 1)     next frames are all black
camera_missing      camera (top|bottom), count (>= 1)     next grabs return no frame
die_missing         die (die id)                          that die is gone when picked
vacuum_stuck        count (>= 1, default 1)               next ``count`` releases at place
                                                          height do not release (valve
                                                          sticks: die stays, vacuum held)
place_slip          dx, dy (mm), dtheta (deg), count      next ``count`` dies released at
                    (>= 1, default 1)                     place height land offset by that
io_reply_lost       command (e.g. "SET VAC 0"), count     the IO board acts on the next
                    (>= 1, default 1)                     ``count`` requests starting with
                                                          ``command`` but sends no reply
estop               on (bool)                             e-stop input pressed / released
door                open (bool)                           door interlock open / closed
clear               (none)                                clear every active fault, incl.
                                                          a die_missing not yet picked
==================  ====================================  =====================================

``vacuum_stuck`` counts add up; a new ``place_slip`` replaces the offsets and count of one
still pending. Missing ``dx``, ``dy``, ``dtheta`` are 0, but at least one must be given.

Every applied fault is appended to :attr:`FaultBoard.log` as ``{"t", "kind", "detail"}``.
"""

from __future__ import annotations

import math
import random
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

AXES = ("x", "y", "z", "theta")
CAMERAS = ("top", "bottom")


class FaultCommandError(ValueError):
    """A fault command with a missing, unknown or out-of-range key (the message names it)."""


@dataclass
class _DriveFaults:
    pending_alarm: int | None = None
    silent_until: float = -math.inf
    exception_code: int = 0
    exception_count: int = 0


@dataclass
class _CameraFaults:
    black: int = 0
    missing: int = 0


@dataclass
class FaultBoard:
    """Active faults, asked by each component when it acts. ``clock`` gives machine seconds."""

    clock: Callable[[], float]
    seed: int = 0
    log: list[dict[str, Any]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self._drives = {axis: _DriveFaults() for axis in AXES}
        self._cameras = {cam: _CameraFaults() for cam in CAMERAS}
        self._can_drop_count = 0
        self._can_drop_rate = 0.0
        self._rng = random.Random(self.seed)
        self.vacuum_leak_kpa = 0.0
        self.vacuum_supply_kpa: float | None = None
        self.missing_dies: set[str] = set()
        self._vacuum_stuck = 0
        self._place_slip: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._place_slip_count = 0
        self._io_reply_lost: tuple[str, int] = ("", 0)
        self.estop = False
        self.door_open = False
        self._scheduled: list[tuple[float, dict[str, Any]]] = []
        self._listeners: list[Callable[[dict[str, Any]], None]] = []

    # --- commands -------------------------------------------------------------------------
    def apply(self, command: Mapping[str, Any]) -> dict[str, Any]:
        """Validate and apply one command; returns the log entry. Raises FaultCommandError."""
        kind = _get(command, "kind", str)
        handler = _HANDLERS.get(kind)
        if handler is None:
            raise FaultCommandError(
                f"fault kind {kind!r} is unknown; known: {', '.join(sorted(_HANDLERS))}"
            )
        with self._lock:
            detail = handler(self, command)
            entry = {"t": round(self.clock(), 6), "kind": kind, "detail": detail}
            self.log.append(entry)
            listeners = list(self._listeners)
        for listener in listeners:
            listener(entry)
        return entry

    def on_fault(self, listener: Callable[[dict[str, Any]], None]) -> None:
        """Call ``listener(entry)`` after each applied fault (e.g. to update the truth file)."""
        self._listeners.append(listener)

    def schedule(self, commands: Iterable[Mapping[str, Any]]) -> None:
        """Queue commands that carry ``at`` (machine s); validated now, applied by poll()."""
        for command in commands:
            at = _get(command, "at", float)
            body = {k: v for k, v in command.items() if k != "at"}
            kind = _get(body, "kind", str)
            if kind not in _HANDLERS:
                raise FaultCommandError(f"faults.scheduled: unknown kind {kind!r}")
            self._scheduled.append((at, body))
        self._scheduled.sort(key=lambda item: item[0])

    def poll(self) -> None:
        """Apply every scheduled command whose time has come."""
        now = self.clock()
        while self._scheduled and self._scheduled[0][0] <= now:
            _, body = self._scheduled.pop(0)
            self.apply(body)

    # --- queries by components --------------------------------------------------------------
    def take_drive_alarm(self, axis: str) -> int | None:
        """Alarm code injected for ``axis`` since the last call, or None."""
        with self._lock:
            drive = self._drives[axis]
            code, drive.pending_alarm = drive.pending_alarm, None
            return code

    def drive_silent(self, axis: str) -> bool:
        """True while ``axis`` must not answer any request."""
        with self._lock:
            return self.clock() < self._drives[axis].silent_until

    def take_modbus_exception(self, axis: str) -> int | None:
        """Exception code the next Modbus request to ``axis`` must get, or None."""
        with self._lock:
            drive = self._drives[axis]
            if drive.exception_count <= 0:
                return None
            drive.exception_count -= 1
            return drive.exception_code

    def drop_can_frame(self) -> bool:
        """True if the CAN frame being relayed now is lost."""
        with self._lock:
            if self._can_drop_count > 0:
                self._can_drop_count -= 1
                return True
            return self._can_drop_rate > 0 and self._rng.random() < self._can_drop_rate

    def take_camera_fault(self, camera: str) -> str | None:
        """"black", "missing" or None for the frame ``camera`` is about to deliver."""
        with self._lock:
            cam = self._cameras[camera]
            if cam.missing > 0:
                cam.missing -= 1
                return "missing"
            if cam.black > 0:
                cam.black -= 1
                return "black"
            return None

    def take_vacuum_stuck(self) -> bool:
        """True if the release being made now does not release (one count used)."""
        with self._lock:
            if self._vacuum_stuck <= 0:
                return False
            self._vacuum_stuck -= 1
            return True

    def take_place_slip(self) -> tuple[float, float, float] | None:
        """(dx mm, dy mm, dtheta deg) the die being placed now slips by, or None."""
        with self._lock:
            if self._place_slip_count <= 0:
                return None
            self._place_slip_count -= 1
            return self._place_slip

    def take_io_reply_lost(self, request: str) -> bool:
        """True if the IO board must not answer ``request`` ("SET VAC 0", after acting on it;
        one count used)."""
        with self._lock:
            prefix, left = self._io_reply_lost
            if left <= 0 or not request.upper().startswith(prefix):
                return False
            self._io_reply_lost = (prefix, left - 1)
            return True

    def snapshot(self) -> dict[str, Any]:
        """Active faults as plain data (for the control endpoint's ``status``)."""
        with self._lock:
            now = self.clock()
            return {
                "drives": {
                    axis: {
                        "silent_for": max(0.0, d.silent_until - now),
                        "pending_alarm": d.pending_alarm,
                        "exceptions_left": d.exception_count,
                    }
                    for axis, d in self._drives.items()
                },
                "cameras": {c: vars(v).copy() for c, v in self._cameras.items()},
                "can_drop_count": self._can_drop_count,
                "can_drop_rate": self._can_drop_rate,
                "vacuum_leak_kpa": self.vacuum_leak_kpa,
                "vacuum_supply_kpa": self.vacuum_supply_kpa,
                "missing_dies": sorted(self.missing_dies),
                "vacuum_stuck_left": self._vacuum_stuck,
                "place_slip": {"dx": self._place_slip[0], "dy": self._place_slip[1],
                               "dtheta": self._place_slip[2],
                               "left": self._place_slip_count},
                "estop": self.estop,
                "door_open": self.door_open,
            }

    # --- handlers (called with the lock held) -----------------------------------------------
    def _drive_alarm(self, c: Mapping[str, Any]) -> str:
        axis = _axis(c)
        code = _get(c, "code", int, default=0x10)
        if not 1 <= code <= 0xFF:
            raise FaultCommandError(f"drive_alarm.code must be 1..255, got {code}")
        self._drives[axis].pending_alarm = code
        return f"axis {axis} alarm 0x{code:02X}"

    def _drive_silent(self, c: Mapping[str, Any]) -> str:
        axis = _axis(c)
        seconds = _positive(c, "seconds")
        self._drives[axis].silent_until = self.clock() + seconds
        return f"axis {axis} silent for {seconds} s"

    def _modbus_exception(self, c: Mapping[str, Any]) -> str:
        axis = _axis(c)
        code = _get(c, "code", int, default=4)
        count = _get(c, "count", int, default=1)
        if not 1 <= code <= 11:
            raise FaultCommandError(f"modbus_exception.code must be 1..11, got {code}")
        if count < 1:
            raise FaultCommandError(f"modbus_exception.count must be >= 1, got {count}")
        self._drives[axis].exception_code = code
        self._drives[axis].exception_count = count
        return f"axis {axis}: next {count} request(s) get exception {code}"

    def _can_frame_loss(self, c: Mapping[str, Any]) -> str:
        if "rate" in c:
            rate = _get(c, "rate", float)
            if not 0.0 <= rate <= 1.0:
                raise FaultCommandError(f"can_frame_loss.rate must be 0..1, got {rate}")
            self._can_drop_rate = rate
            return f"drop {rate:.0%} of CAN frames"
        count = _get(c, "count", int)
        if count < 1:
            raise FaultCommandError(f"can_frame_loss.count must be >= 1, got {count}")
        self._can_drop_count += count
        return f"drop next {count} CAN frame(s)"

    def _vacuum_leak(self, c: Mapping[str, Any]) -> str:
        self.vacuum_leak_kpa = _non_negative(c, "kpa")
        return f"vacuum leak {self.vacuum_leak_kpa} kPa"

    def _vacuum_supply(self, c: Mapping[str, Any]) -> str:
        self.vacuum_supply_kpa = _non_negative(c, "kpa")
        return f"vacuum supply {self.vacuum_supply_kpa} kPa"

    def _camera(self, c: Mapping[str, Any], what: str) -> str:
        camera = _get(c, "camera", str)
        if camera not in CAMERAS:
            raise FaultCommandError(f"camera must be one of {CAMERAS}, got {camera!r}")
        count = _get(c, "count", int, default=1)
        if count < 1:
            raise FaultCommandError(f"camera_{what}.count must be >= 1, got {count}")
        setattr(self._cameras[camera], what, getattr(self._cameras[camera], what) + count)
        return f"{camera} camera: next {count} frame(s) {what}"

    def _die_missing(self, c: Mapping[str, Any]) -> str:
        die = _get(c, "die", str)
        self.missing_dies.add(die)
        return f"die {die} missing"

    def _vacuum_stuck_fault(self, c: Mapping[str, Any]) -> str:
        count = _count(c)
        self._vacuum_stuck += count
        return f"vacuum valve sticks at the next {count} release(s) at place height"

    def _place_slip_fault(self, c: Mapping[str, Any]) -> str:
        if not any(k in c for k in ("dx", "dy", "dtheta")):
            raise FaultCommandError("place_slip: give at least one of 'dx', 'dy' (mm), "
                                    "'dtheta' (deg)")
        dx, dy, dtheta = (_finite(c, k) for k in ("dx", "dy", "dtheta"))
        count = _count(c)
        self._place_slip, self._place_slip_count = (dx, dy, dtheta), count
        return (f"next {count} place(s) slip by dx = {dx} mm, dy = {dy} mm, "
                f"dtheta = {dtheta} deg")

    def _io_reply_lost_fault(self, c: Mapping[str, Any]) -> str:
        command = " ".join(_get(c, "command", str).upper().split())
        if not command:
            raise FaultCommandError("io_reply_lost.command must name a request, e.g. 'SET VAC 0'")
        count = _count(c)
        self._io_reply_lost = (command, count)
        return f"IO board acts on the next {count} '{command}' request(s) but does not reply"

    def _estop(self, c: Mapping[str, Any]) -> str:
        self.estop = _get(c, "on", bool)
        return "e-stop pressed" if self.estop else "e-stop released"

    def _door(self, c: Mapping[str, Any]) -> str:
        self.door_open = _get(c, "open", bool)
        return "door open" if self.door_open else "door closed"

    def _clear(self, c: Mapping[str, Any]) -> str:
        self._drives = {axis: _DriveFaults() for axis in AXES}
        self._cameras = {cam: _CameraFaults() for cam in CAMERAS}
        self._can_drop_count, self._can_drop_rate = 0, 0.0
        self.vacuum_leak_kpa, self.vacuum_supply_kpa = 0.0, None
        self.estop = self.door_open = False
        self.missing_dies.clear()  # pending injections; a die already gone stays gone
        self._vacuum_stuck = 0  # a die already stuck on the nozzle stays until released
        self._place_slip, self._place_slip_count = (0.0, 0.0, 0.0), 0
        self._io_reply_lost = ("", 0)
        return "all faults cleared"


_HANDLERS: dict[str, Callable[[FaultBoard, Mapping[str, Any]], str]] = {
    "drive_alarm": FaultBoard._drive_alarm,
    "drive_silent": FaultBoard._drive_silent,
    "modbus_exception": FaultBoard._modbus_exception,
    "can_frame_loss": FaultBoard._can_frame_loss,
    "vacuum_leak": FaultBoard._vacuum_leak,
    "vacuum_supply": FaultBoard._vacuum_supply,
    "camera_black": lambda b, c: b._camera(c, "black"),
    "camera_missing": lambda b, c: b._camera(c, "missing"),
    "die_missing": FaultBoard._die_missing,
    "vacuum_stuck": FaultBoard._vacuum_stuck_fault,
    "place_slip": FaultBoard._place_slip_fault,
    "io_reply_lost": FaultBoard._io_reply_lost_fault,
    "estop": FaultBoard._estop,
    "door": FaultBoard._door,
    "clear": FaultBoard._clear,
}

_MISSING = object()


def _get(c: Mapping[str, Any], key: str, kind: type, default: Any = _MISSING) -> Any:
    kind_name = c.get("kind", "fault")
    if key not in c:
        if default is _MISSING:
            raise FaultCommandError(f"{kind_name}: missing key {key!r}")
        return default
    value = c[key]
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if (kind is not bool and isinstance(value, bool)) or not isinstance(value, kind):
        raise FaultCommandError(
            f"{kind_name}.{key} must be {kind.__name__}, got {type(value).__name__}"
        )
    return value


def _axis(c: Mapping[str, Any]) -> str:
    axis = _get(c, "axis", str)
    if axis not in AXES:
        raise FaultCommandError(f"{c.get('kind')}.axis must be one of {AXES}, got {axis!r}")
    return axis


def _positive(c: Mapping[str, Any], key: str) -> float:
    value = _get(c, key, float)
    if not value > 0:
        raise FaultCommandError(f"{c.get('kind')}.{key} must be > 0, got {value}")
    return float(value)


def _count(c: Mapping[str, Any]) -> int:
    count = _get(c, "count", int, default=1)
    if count < 1:
        raise FaultCommandError(f"{c.get('kind')}.count must be >= 1, got {count}")
    return int(count)


def _finite(c: Mapping[str, Any], key: str) -> float:
    value = _get(c, key, float, default=0.0)
    if not math.isfinite(value):
        raise FaultCommandError(f"{c.get('kind')}.{key} must be a finite number, got {value}")
    return float(value)


def _non_negative(c: Mapping[str, Any], key: str) -> float:
    value = _get(c, key, float)
    if not value >= 0:
        raise FaultCommandError(f"{c.get('kind')}.{key} must be >= 0, got {value}")
    return float(value)
