"""Top-level configuration of the simulated machine (TOML), with embedded defaults.

Every key is optional; unknown keys are rejected. A profile (``sim/profiles/<name>.toml``,
``chipcell-sim --profile NAME``, default ``ideal``) is the base a ``--config`` file is laid
over. The tables are declarative models
(:class:`drivers.config_model.ConfigModel`); errors are :class:`sim.config_errors.SimConfigError`
whose message starts with the dotted key, e.g. ``axes.x.soft_max: must be > soft_min (1),
got 0``. Units: mm (deg for theta), seconds, counts.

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
    in_position_time = 0.0  # s the encoder must stay inside the window (0 = at once)

    [physics.x]           # also y, z, theta: error models of the axis, all 0 = off
    excitation = 0.0      # share of the acceleration exciting the structural mode (0..1)
    frequency_hz = 40.0   # its natural frequency
    damping_ratio = 0.05  # 0 < zeta < 1
    following_lag_s = 0.0 # servo lag: actual trails by lag * velocity
    backlash = 0.0        # lost motion motor -> load (mm or deg), unseen by the encoder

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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from drivers.config_model import ConfigModel, FieldError, keyed, validate
from sim.config_errors import SimConfigError
from sim.faults import FaultBoard, FaultCommandError
from sim.motion import AxisConfig
from sim.physics.axis import AxisPhysicsConfig
from sim.world_config import WorldConfig

PROFILES_DIR = Path(__file__).with_name("profiles")
DEFAULT_PROFILE = "ideal"

AXIS_NAMES = ("x", "y", "z", "theta")
MODBUS_AXES = ("x", "y")
CANOPEN_AXES = ("z", "theta")
CAN_BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 750_000, 1_000_000)

Port = Annotated[int, Field(ge=0, le=65535)]
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]


class SimSection(ConfigModel):
    """Seed, machine seconds per real second, physics tick (real ms)."""

    seed: int = 0
    time_scale: Positive = 1.0
    tick_ms: Annotated[float, Field(ge=0.1, le=100.0)] = 2.0


class Endpoints(ConfigModel):
    """Where the sim serves its wires (loopback only; port 0 = ephemeral)."""

    host: str = "127.0.0.1"
    modbus_tcp_port: Port = 0
    socketcand_port: Port = 0
    camera_port: Port = 0
    control_port: Port = 0
    pty_dir: str = ""
    modbus_rtu_baudrate: Annotated[int, Field(gt=0)] = 115200
    io_baudrate: Annotated[int, Field(gt=0)] = 115200
    wire_delay: bool = False
    can_channel: str = "can0"
    can_bitrate: int = 500000

    @field_validator("host")
    @classmethod
    def _loopback(cls, host: str) -> str:
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            raise ValueError(f"not an IP address: {host!r}") from None
        if not loopback:
            raise ValueError(f"must be a loopback address, got {host!r}")
        return host

    @field_validator("can_bitrate")
    @classmethod
    def _bitrate(cls, bitrate: int) -> int:
        if bitrate not in CAN_BITRATES:
            raise ValueError(f"not a CAN bitrate: {bitrate}")
        return bitrate

    @field_validator("can_channel")
    @classmethod
    def _channel(cls, channel: str) -> str:
        if not channel or any(c.isspace() or c in "<>" for c in channel):
            raise ValueError(f"invalid channel name {channel!r}")
        return channel

    @model_validator(mode="after")
    def _distinct_ports(self) -> Endpoints:
        fixed = [p for p in (self.modbus_tcp_port, self.socketcand_port, self.camera_port,
                             self.control_port) if p]
        if len(fixed) != len(set(fixed)):
            raise FieldError("", "two endpoints share one fixed port")
        return self


class DriveConfig(ConfigModel):
    """``address``: Modbus device id (x, y; 1..247) or CANopen node id (z, theta; 1..127)."""

    address: Annotated[int, Field(ge=1, le=247)]
    counts_per_unit: Positive


DEFAULT_AXES: dict[str, dict[str, Any]] = {
    "x": dict(unit="mm", soft_min=0.0, soft_max=300.0, hard_min=-2.0, hard_max=302.0,
              max_speed=400.0, max_accel=4000.0, quick_stop_decel=8000.0, jerk=0.0,
              home_speed=100.0, home_accel=1000.0, home_latch=0.2, start=150.0,
              following_window=0.5, in_position_window=0.001, in_position_time=0.0),
    "y": dict(unit="mm", soft_min=0.0, soft_max=200.0, hard_min=-2.0, hard_max=202.0,
              max_speed=400.0, max_accel=4000.0, quick_stop_decel=8000.0, jerk=0.0,
              home_speed=100.0, home_accel=1000.0, home_latch=0.2, start=100.0,
              following_window=0.5, in_position_window=0.001, in_position_time=0.0),
    "z": dict(unit="mm", soft_min=-10.0, soft_max=0.0, hard_min=-11.0, hard_max=0.5,
              max_speed=100.0, max_accel=2000.0, quick_stop_decel=4000.0, jerk=0.0,
              home_speed=20.0, home_accel=500.0, home_latch=0.1, start=0.0,
              following_window=0.5, in_position_window=0.001, in_position_time=0.0),
    "theta": dict(unit="deg", soft_min=-200.0, soft_max=200.0, hard_min=-360.0,
                  hard_max=360.0, max_speed=720.0, max_accel=7200.0,
                  quick_stop_decel=14400.0, jerk=0.0, home_speed=180.0, home_accel=3600.0,
                  home_latch=0.1, start=0.0, following_window=1.0, in_position_window=0.001,
                  in_position_time=0.0),
}
DEFAULT_DRIVES: dict[str, dict[str, Any]] = {
    "x": {"address": 1, "counts_per_unit": 10000.0},
    "y": {"address": 2, "counts_per_unit": 10000.0},
    "z": {"address": 3, "counts_per_unit": 10000.0},
    "theta": {"address": 4, "counts_per_unit": 1000.0},
}


class _AxisTable(ConfigModel):
    """One [axes.<name>] table, merged over its DEFAULT_AXES entry."""

    unit: Literal["mm", "deg"]
    soft_min: float
    soft_max: float
    hard_min: float
    hard_max: float
    max_speed: Positive
    max_accel: Positive
    quick_stop_decel: Positive
    jerk: NonNegative  # 0 = trapezoid
    home_speed: Positive
    home_accel: Positive
    home_latch: NonNegative
    start: float
    following_window: NonNegative
    in_position_window: NonNegative
    in_position_time: Annotated[float, Field(ge=0, le=10)]

    @model_validator(mode="after")
    def _limits_nest(self) -> _AxisTable:
        if not self.soft_min < self.soft_max:
            raise FieldError("soft_max", f"must be > soft_min ({self.soft_min:g}), got "
                                         f"{self.soft_max:g}")
        if not self.hard_min <= self.soft_min:
            raise FieldError("hard_min", f"must be <= soft_min ({self.soft_min:g}), got "
                                         f"{self.hard_min:g}")
        if not self.soft_max <= self.hard_max:
            raise FieldError("hard_max", f"must be >= soft_max ({self.soft_max:g}), got "
                                         f"{self.hard_max:g}")
        if not self.hard_min <= 0.0 <= self.hard_max:
            raise FieldError("hard_min", "the home switch (0) must lie within the hard limits")
        if not self.hard_min <= self.start <= self.hard_max:
            raise FieldError("start", f"must lie within the hard limits, got {self.start:g}")
        return self

    def build(self, name: str) -> AxisConfig:
        values = self.model_dump()
        jerk = values.pop("jerk")
        return AxisConfig(name=name, jerk=jerk or None, **values)


def _over_defaults(defaults: Mapping[str, Mapping[str, Any]], data: Any) -> Any:
    """Each named table given merged over its defaults (tables not given: the defaults)."""
    if not isinstance(data, Mapping):
        return data
    merged: dict[str, Any] = dict(data)
    for name, default in defaults.items():
        given = data.get(name, {})
        merged[name] = {**default, **given} if isinstance(given, Mapping) else given
    return merged


class _AxesTable(ConfigModel):
    x: _AxisTable
    y: _AxisTable
    z: _AxisTable
    theta: _AxisTable

    @model_validator(mode="before")
    @classmethod
    def _defaults(cls, data: Any) -> Any:
        return _over_defaults(DEFAULT_AXES, data)


class _DrivesTable(ConfigModel):
    x: DriveConfig
    y: DriveConfig
    z: DriveConfig
    theta: DriveConfig

    @model_validator(mode="before")
    @classmethod
    def _defaults(cls, data: Any) -> Any:
        return _over_defaults(DEFAULT_DRIVES, data)

    @model_validator(mode="after")
    def _addresses(self) -> _DrivesTable:
        for name in CANOPEN_AXES:
            address = getattr(self, name).address
            if address > 127:
                raise FieldError(f"{name}.address", f"must be <= 127 (CANopen), got {address}")
        for first, second in (MODBUS_AXES, CANOPEN_AXES):
            if getattr(self, first).address == getattr(self, second).address:
                raise FieldError(f"{second}.address", f"same address as {first}")
        return self


class _FaultsTable(ConfigModel):
    scheduled: list[dict[str, Any]] = Field(default_factory=list)

    @field_validator("scheduled")
    @classmethod
    def _commands(cls, items: list[dict[str, Any]]) -> list[dict[str, Any]]:
        checker = FaultBoard(clock=lambda: 0.0)
        for i, command in enumerate(items):
            try:
                checker.schedule([dict(command)])
                checker.apply({k: v for k, v in command.items() if k != "at"})
            except FaultCommandError as exc:
                raise FieldError(f"[{i}]", str(exc)) from exc
        return items


class _PhysicsTable(ConfigModel):
    """``[physics.<axis>]`` error models of each axis (all off by default)."""

    x: AxisPhysicsConfig = AxisPhysicsConfig()
    y: AxisPhysicsConfig = AxisPhysicsConfig()
    z: AxisPhysicsConfig = AxisPhysicsConfig()
    theta: AxisPhysicsConfig = AxisPhysicsConfig()


class _SimToml(ConfigModel):
    sim: SimSection = SimSection()
    physics: _PhysicsTable = _PhysicsTable()
    endpoints: Endpoints = Endpoints()
    axes: _AxesTable = Field(default_factory=lambda: _AxesTable.model_validate({}))
    drives: _DrivesTable = Field(default_factory=lambda: _DrivesTable.model_validate({}))
    faults: _FaultsTable = _FaultsTable()
    world: WorldConfig = WorldConfig()


@dataclass(frozen=True)
class SimConfig:
    """The whole machine. Build with :func:`load_config` or :meth:`from_mapping`."""

    sim: SimSection = field(default_factory=SimSection)
    endpoints: Endpoints = field(default_factory=Endpoints)
    axes: dict[str, AxisConfig] = field(default_factory=dict)
    drives: dict[str, DriveConfig] = field(default_factory=dict)
    scheduled_faults: list[dict[str, Any]] = field(default_factory=list)
    world: WorldConfig = field(default_factory=WorldConfig.default)
    physics: dict[str, AxisPhysicsConfig] = field(
        default_factory=lambda: {name: AxisPhysicsConfig() for name in AXIS_NAMES})
    profile: str = DEFAULT_PROFILE

    @classmethod
    def default(cls) -> SimConfig:
        return cls.from_mapping({})

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], profile: str = DEFAULT_PROFILE) -> SimConfig:
        """Check and convert a parsed TOML document; raises SimConfigError. ``profile`` only
        names where the document came from (see :func:`load_config`)."""
        t = validate(_SimToml, d, error=keyed(SimConfigError))
        axes = {name: getattr(t.axes, name).build(name) for name in AXIS_NAMES}
        drives = {name: getattr(t.drives, name) for name in AXIS_NAMES}
        physics = {name: getattr(t.physics, name) for name in AXIS_NAMES}
        return cls(t.sim, t.endpoints, axes, drives, t.faults.scheduled, t.world, physics,
                   profile)

    def with_overrides(self, seed: int | None = None, time_scale: float | None = None) -> SimConfig:
        """The config with command-line overrides applied (checked)."""
        sim = self.sim
        if seed is not None:
            sim = sim.model_copy(update={"seed": seed})
        if time_scale is not None:
            if not (time_scale > 0 and math.isfinite(time_scale)):
                raise SimConfigError(f"--time-scale: must be > 0, got {time_scale}")
            sim = sim.model_copy(update={"time_scale": time_scale})
        return replace(self, sim=sim)


def profiles() -> list[str]:
    """Names of the packaged profiles (``sim/profiles/<name>.toml``)."""
    return sorted(p.stem for p in PROFILES_DIR.glob("*.toml"))


def _read_toml(path: Path, what: str) -> dict[str, Any]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise SimConfigError(f"{what}: cannot read {path}: {exc.strerror}") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SimConfigError(f"{what}: {path} is not valid TOML: {exc}") from exc


def merge_tables(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` laid over ``base``: tables merged key by key, anything else replaced."""
    out: dict[str, Any] = dict(base)
    for key, value in over.items():
        below = out.get(key)
        if isinstance(value, Mapping) and isinstance(below, Mapping):
            out[key] = merge_tables(below, value)
        else:
            out[key] = value
    return out


def load_config(path: str | Path | None, profile: str | None = None) -> SimConfig:
    """The ``profile`` (default ``ideal``: the embedded defaults, every error model off) with
    the TOML file at ``path`` laid over it, if given. Raises SimConfigError, for an unknown
    profile too."""
    name = DEFAULT_PROFILE if profile is None else profile
    known = profiles()
    if name not in known:
        raise SimConfigError(f"--profile: unknown profile {name!r} (known: {', '.join(known)})")
    document = _read_toml(PROFILES_DIR / f"{name}.toml", "profile")
    if path is not None:
        document = merge_tables(document, _read_toml(Path(path), "config"))
    return SimConfig.from_mapping(document, name)
