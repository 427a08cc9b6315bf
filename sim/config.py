"""Top-level configuration of the simulated machine (TOML), with embedded defaults.

Every key is optional; unknown keys are rejected. Errors are
:class:`sim.config_errors.SimConfigError` whose message starts with the dotted key, e.g.
``axes.x.soft_max: must be > soft_min``. Units: mm (deg for theta), seconds, counts.

.. code-block:: toml

    [sim]
    seed = 0              # world and fault randomness (--seed overrides)
    time_scale = 1.0      # machine seconds per real second (--time-scale overrides)
    tick_ms = 2.0         # physics tick period, real ms

    [endpoints]
    host = "127.0.0.1"    # loopback only
    modbus_tcp_port = 0   # 0 = ephemeral
    socketcand_port = 0
    camera_port = 0
    control_port = 0
    pty_dir = ""          # where the pty links go; "" = a new temp dir
    modbus_rtu_baudrate = 115200
    io_baudrate = 115200
    wire_delay = false    # pace pty output like a real line at its baud rate
    can_channel = "can0"
    can_bitrate = 500000

    [axes.x]              # also y, z, theta; defaults in DEFAULT_AXES
    soft_min = 0.0
    soft_max = 300.0
    hard_min = -2.0
    hard_max = 302.0
    max_speed = 400.0
    max_accel = 4000.0
    quick_stop_decel = 8000.0
    jerk = 0.0            # 0 = trapezoid, else units/s^3 (S-curve)
    home_speed = 100.0
    home_accel = 1000.0
    home_latch = 0.2      # s, final slow approach to the home switch
    start = 150.0         # physical position at power-up
    following_window = 0.5
    in_position_window = 0.001

    [drives.x]            # x, y: Modbus device id; z, theta: CANopen node id
    address = 1
    counts_per_unit = 10000.0

    [[faults.scheduled]]  # any control-endpoint fault command plus `at` (machine s)
    at = 5.0
    kind = "drive_alarm"
    axis = "x"

    [world]               # see sim/world_config.py
"""

from __future__ import annotations

import ipaddress
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from sim.config_errors import SimConfigError
from sim.faults import FaultBoard, FaultCommandError
from sim.motion import AxisConfig
from sim.world_config import WorldConfig

AXIS_NAMES = ("x", "y", "z", "theta")
MODBUS_AXES = ("x", "y")
CANOPEN_AXES = ("z", "theta")


@dataclass(frozen=True)
class SimSection:
    seed: int = 0
    time_scale: float = 1.0
    tick_ms: float = 2.0


@dataclass(frozen=True)
class Endpoints:
    host: str = "127.0.0.1"
    modbus_tcp_port: int = 0
    socketcand_port: int = 0
    camera_port: int = 0
    control_port: int = 0
    pty_dir: str = ""
    modbus_rtu_baudrate: int = 115200
    io_baudrate: int = 115200
    wire_delay: bool = False
    can_channel: str = "can0"
    can_bitrate: int = 500000


@dataclass(frozen=True)
class DriveConfig:
    """``address``: Modbus device id (x, y) or CANopen node id (z, theta)."""

    address: int
    counts_per_unit: float


DEFAULT_AXES: dict[str, dict[str, Any]] = {
    "x": dict(unit="mm", soft_min=0.0, soft_max=300.0, hard_min=-2.0, hard_max=302.0,
              max_speed=400.0, max_accel=4000.0, quick_stop_decel=8000.0, jerk=0.0,
              home_speed=100.0, home_accel=1000.0, home_latch=0.2, start=150.0,
              following_window=0.5, in_position_window=0.001),
    "y": dict(unit="mm", soft_min=0.0, soft_max=200.0, hard_min=-2.0, hard_max=202.0,
              max_speed=400.0, max_accel=4000.0, quick_stop_decel=8000.0, jerk=0.0,
              home_speed=100.0, home_accel=1000.0, home_latch=0.2, start=100.0,
              following_window=0.5, in_position_window=0.001),
    "z": dict(unit="mm", soft_min=-10.0, soft_max=0.0, hard_min=-11.0, hard_max=0.5,
              max_speed=100.0, max_accel=2000.0, quick_stop_decel=4000.0, jerk=0.0,
              home_speed=20.0, home_accel=500.0, home_latch=0.1, start=0.0,
              following_window=0.5, in_position_window=0.001),
    "theta": dict(unit="deg", soft_min=-200.0, soft_max=200.0, hard_min=-360.0,
                  hard_max=360.0, max_speed=720.0, max_accel=7200.0,
                  quick_stop_decel=14400.0, jerk=0.0, home_speed=180.0, home_accel=3600.0,
                  home_latch=0.1, start=0.0, following_window=1.0, in_position_window=0.001),
}

DEFAULT_DRIVES: dict[str, dict[str, Any]] = {
    "x": {"address": 1, "counts_per_unit": 10000.0},
    "y": {"address": 2, "counts_per_unit": 10000.0},
    "z": {"address": 3, "counts_per_unit": 10000.0},
    "theta": {"address": 4, "counts_per_unit": 1000.0},
}


@dataclass(frozen=True)
class SimConfig:
    """The whole machine. Build with :func:`load_config` or :meth:`from_mapping`."""

    sim: SimSection = field(default_factory=SimSection)
    endpoints: Endpoints = field(default_factory=Endpoints)
    axes: dict[str, AxisConfig] = field(default_factory=dict)
    drives: dict[str, DriveConfig] = field(default_factory=dict)
    scheduled_faults: list[dict[str, Any]] = field(default_factory=list)
    world: WorldConfig = field(default_factory=WorldConfig.default)

    @classmethod
    def default(cls) -> SimConfig:
        return cls.from_mapping({})

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> SimConfig:
        """Check and convert a parsed TOML document; raises SimConfigError."""
        _reject_unknown(d, {"sim", "endpoints", "axes", "drives", "faults", "world"}, "")
        sim = _dataclass(SimSection, _table(d, "sim", "sim"), "sim")
        if not (sim.time_scale > 0 and math.isfinite(sim.time_scale)):
            raise SimConfigError("sim.time_scale: must be > 0")
        if not 0.1 <= sim.tick_ms <= 100.0:
            raise SimConfigError("sim.tick_ms: must be 0.1..100")
        endpoints = _dataclass(Endpoints, _table(d, "endpoints", "endpoints"), "endpoints")
        _check_endpoints(endpoints)
        axes = _axes(_table(d, "axes", "axes"))
        drives = _drives(_table(d, "drives", "drives"))
        faults = _table(d, "faults", "faults")
        _reject_unknown(faults, {"scheduled"}, "faults")
        scheduled = _scheduled(faults.get("scheduled", []))
        world = WorldConfig.from_mapping(_table(d, "world", "world"), "world")
        return cls(sim, endpoints, axes, drives, scheduled, world)

    def with_overrides(self, seed: int | None = None, time_scale: float | None = None) -> SimConfig:
        """The config with command-line overrides applied (checked)."""
        sim = self.sim
        if seed is not None:
            sim = replace(sim, seed=seed)
        if time_scale is not None:
            if not (time_scale > 0 and math.isfinite(time_scale)):
                raise SimConfigError(f"--time-scale: must be > 0, got {time_scale}")
            sim = replace(sim, time_scale=time_scale)
        return replace(self, sim=sim)


def load_config(path: str | Path | None) -> SimConfig:
    """Read a TOML file (None: the embedded defaults). Raises SimConfigError."""
    if path is None:
        return SimConfig.default()
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise SimConfigError(f"config: cannot read {path}: {exc.strerror}") from exc
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SimConfigError(f"config: {path} is not valid TOML: {exc}") from exc
    return SimConfig.from_mapping(document)


# --- helpers ----------------------------------------------------------------------------------
def _key(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _reject_unknown(d: Mapping[str, Any], known: set[str] | tuple[str, ...], prefix: str) -> None:
    for key in d:
        if key not in known:
            raise SimConfigError(
                f"{_key(prefix, key)}: unknown key (known: {', '.join(sorted(known))})"
            )


def _table(d: Mapping[str, Any], name: str, key: str) -> Mapping[str, Any]:
    value = d.get(name, {})
    if not isinstance(value, Mapping):
        raise SimConfigError(f"{key}: must be a table")
    return value


def _convert(value: Any, kind: type, key: str) -> Any:
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise SimConfigError(f"{key}: must be a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise SimConfigError(f"{key}: must be finite")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise SimConfigError(f"{key}: must be an integer, got {type(value).__name__}")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise SimConfigError(f"{key}: must be true or false, got {type(value).__name__}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise SimConfigError(f"{key}: must be a string, got {type(value).__name__}")
        return value
    raise SimConfigError(f"{key}: unsupported type")


def _dataclass(cls: Any, d: Mapping[str, Any], prefix: str) -> Any:
    known = {f.name: f for f in fields(cls)}
    _reject_unknown(d, set(known), prefix)
    defaults = cls()
    values = {}
    for name in known:
        kind = type(getattr(defaults, name))
        values[name] = _convert(d[name], kind, _key(prefix, name)) if name in d \
            else getattr(defaults, name)
    return cls(**values)


def _check_endpoints(e: Endpoints) -> None:
    try:
        if not ipaddress.ip_address(e.host).is_loopback:
            raise SimConfigError(f"endpoints.host: must be a loopback address, got {e.host!r}")
    except ValueError as exc:
        if isinstance(exc, SimConfigError):
            raise
        raise SimConfigError(f"endpoints.host: not an IP address: {e.host!r}") from exc
    for name in ("modbus_tcp_port", "socketcand_port", "camera_port", "control_port"):
        port = getattr(e, name)
        if not 0 <= port <= 65535:
            raise SimConfigError(f"endpoints.{name}: must be 0..65535, got {port}")
    fixed = [p for p in (e.modbus_tcp_port, e.socketcand_port, e.camera_port, e.control_port)
             if p]
    if len(fixed) != len(set(fixed)):
        raise SimConfigError("endpoints: two endpoints share one fixed port")
    for name in ("modbus_rtu_baudrate", "io_baudrate"):
        if getattr(e, name) <= 0:
            raise SimConfigError(f"endpoints.{name}: must be > 0")
    if e.can_bitrate not in (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000,
                             750_000, 1_000_000):
        raise SimConfigError(f"endpoints.can_bitrate: not a CAN bitrate: {e.can_bitrate}")
    if not e.can_channel or any(c.isspace() or c in "<>" for c in e.can_channel):
        raise SimConfigError(f"endpoints.can_channel: invalid channel name {e.can_channel!r}")


_AXIS_TYPES: dict[str, type] = {
    "unit": str, "soft_min": float, "soft_max": float, "hard_min": float, "hard_max": float,
    "max_speed": float, "max_accel": float, "quick_stop_decel": float, "jerk": float,
    "home_speed": float, "home_accel": float, "home_latch": float, "start": float,
    "following_window": float, "in_position_window": float,
}


def _axes(d: Mapping[str, Any]) -> dict[str, AxisConfig]:
    _reject_unknown(d, AXIS_NAMES, "axes")
    out: dict[str, AxisConfig] = {}
    for name in AXIS_NAMES:
        prefix = f"axes.{name}"
        section = _table(d, name, prefix)
        _reject_unknown(section, set(_AXIS_TYPES), prefix)
        values = dict(DEFAULT_AXES[name])
        for key, value in section.items():
            values[key] = _convert(value, _AXIS_TYPES[key], f"{prefix}.{key}")
        if values["unit"] not in ("mm", "deg"):
            raise SimConfigError(f"{prefix}.unit: must be 'mm' or 'deg'")
        for key in ("max_speed", "max_accel", "quick_stop_decel", "home_speed", "home_accel"):
            if not values[key] > 0:
                raise SimConfigError(f"{prefix}.{key}: must be > 0")
        for key in ("jerk", "home_latch", "following_window", "in_position_window"):
            if not values[key] >= 0:
                raise SimConfigError(f"{prefix}.{key}: must be >= 0")
        if not values["soft_min"] < values["soft_max"]:
            raise SimConfigError(f"{prefix}.soft_max: must be > soft_min")
        if not values["hard_min"] <= values["soft_min"]:
            raise SimConfigError(f"{prefix}.hard_min: must be <= soft_min")
        if not values["soft_max"] <= values["hard_max"]:
            raise SimConfigError(f"{prefix}.hard_max: must be >= soft_max")
        if not values["hard_min"] <= 0.0 <= values["hard_max"]:
            raise SimConfigError(f"{prefix}.hard_min: the home switch (0) must lie within "
                                 "the hard limits")
        if not values["hard_min"] <= values["start"] <= values["hard_max"]:
            raise SimConfigError(f"{prefix}.start: must lie within the hard limits")
        jerk = values.pop("jerk")
        out[name] = AxisConfig(name=name, jerk=jerk or None, **values)
    return out


def _drives(d: Mapping[str, Any]) -> dict[str, DriveConfig]:
    _reject_unknown(d, AXIS_NAMES, "drives")
    out: dict[str, DriveConfig] = {}
    for name in AXIS_NAMES:
        prefix = f"drives.{name}"
        section = _table(d, name, prefix)
        _reject_unknown(section, {"address", "counts_per_unit"}, prefix)
        values = dict(DEFAULT_DRIVES[name])
        if "address" in section:
            values["address"] = _convert(section["address"], int, f"{prefix}.address")
        if "counts_per_unit" in section:
            values["counts_per_unit"] = _convert(section["counts_per_unit"], float,
                                                 f"{prefix}.counts_per_unit")
        limit = 247 if name in MODBUS_AXES else 127
        if not 1 <= values["address"] <= limit:
            raise SimConfigError(f"{prefix}.address: must be 1..{limit}")
        if not values["counts_per_unit"] > 0:
            raise SimConfigError(f"{prefix}.counts_per_unit: must be > 0")
        out[name] = DriveConfig(**values)
    for group in (MODBUS_AXES, CANOPEN_AXES):
        ids = [out[a].address for a in group]
        if len(set(ids)) != len(ids):
            raise SimConfigError(f"drives.{group[1]}.address: same address as {group[0]}")
    return out


def _scheduled(items: Any) -> list[dict[str, Any]]:
    if not isinstance(items, list):
        raise SimConfigError("faults.scheduled: must be an array of tables")
    checker = FaultBoard(clock=lambda: 0.0)
    out: list[dict[str, Any]] = []
    for i, item in enumerate(items):
        key = f"faults.scheduled[{i}]"
        if not isinstance(item, Mapping):
            raise SimConfigError(f"{key}: must be a table")
        command = dict(item)
        try:
            checker.schedule([command])
            body = {k: v for k, v in command.items() if k != "at"}
            checker.apply(body)  # validates every key of the command
        except FaultCommandError as exc:
            raise SimConfigError(f"{key}: {exc}") from exc
        out.append(command)
    return out
