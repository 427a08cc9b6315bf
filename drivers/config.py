"""The ``[drivers]`` part of station.toml as typed objects, checked when loaded.

The TOML tables are declarative models (:class:`drivers.config_model.ConfigModel`: unknown keys
rejected, strict types, bounds); every error is a :class:`DriverConfigError` whose message starts
with the dotted key (``drivers.axes.x.scale: must be > 0, got 0``). Units: mm or deg (``unit``),
s, counts. Layout (all keys shown in the README)::

    [drivers.axes.<name>]      kind = "modbus" | "canopen", unit = "mm" | "deg",
                               scale (counts/unit, > 0), default_velocity (unit/s, > 0),
                               default_accel (unit/s^2, > 0), tolerance (unit, default 0.001),
                               watchdog_s (s, 0..65.535, default 0.5; 0 = off): CANopen: the
                               heartbeat consumer time written to the drive's 0x1016:01;
                               Modbus: the AZ-style communication-timeout parameter,
      modbus:                  transport = "tcp" (host = "127.0.0.1", port) | "rtu" (device,
                               baudrate = 115200, parity = "N" | "E" | "O", stopbits = 1),
                               device_id (1..247), timeout (s per try, 0.25), retries (0..10, 2),
                               register_map ("oriental_az" or a table role = address),
                               operating_current (0.1 %, 0..1000, 1000)
      canopen:                 node_id (1..127), eds (path; default chipcell's own),
                               homing_method (-128..127), sdo_timeout (0.3), retries (2),
                               ack_timeout (0.3), status_timeout (1.0)
    [drivers.can]              interface ("socketcand" | "slcan" | "socketcan" | "virtual"),
                               channel ("can0"), host ("127.0.0.1") and port (socketcand only),
                               bitrate (10000..1000000, 500000), sync_period (s, 0.01; 0 = none),
                               heartbeat_s (s, 0..65.535, default 0.1; period of the controller's
                               own CANopen heartbeat, 0 = none), master_node_id (1..127, default
                               127; the node id of that heartbeat). When a CANopen axis has
                               watchdog_s > 0, heartbeat_s must be > 0 and at most half of it.
    [drivers.io]               port, baudrate (115200), timeout (s, 0.2), retries (2)
    [drivers.cameras.<name>]   kind = "sim" (host, port, camera = "top" | "bottom", default the
                               table name) | "opencv" (source, width, height) | "folder"
                               (path, loop = false); timeout (s, 2.0)
    [drivers.safety]           z_axis ("z"), xy_axes (["x", "y"]), z_safe (mm, -1.0),
                               xy_window (mm, 0.05), require_homing (true)
    [drivers.safety.limits.<axis>]  min, max, max_velocity, max_accel (every axis needs one)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, InstanceOf, field_validator, model_validator

from drivers.can_network import INTERFACES
from drivers.config_model import ConfigModel, FieldError, NonEmptyStr, validate
from drivers.errors import DriverConfigError
from drivers.protocol.az_map import ORIENTAL_AZ, RegisterMap
from drivers.safety import AxisLimits

REGISTER_MAPS: dict[str, RegisterMap] = {"oriental_az": ORIENTAL_AZ}

Positive = Annotated[float, Field(gt=0)]
Port = Annotated[int, Field(ge=1, le=65535)]
Retries = Annotated[int, Field(ge=0, le=10)]


# --- axes -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModbusConfig:
    """Modbus link and drive: ``transport`` "tcp" (host, port) or "rtu" (device, serial line)."""

    transport: str
    device_id: int
    host: str = "127.0.0.1"
    port: int = 502
    device: str = ""
    baudrate: int = 115200
    parity: str = "N"
    stopbits: int = 1
    timeout: float = 0.25
    retries: int = 2
    register_map: RegisterMap = ORIENTAL_AZ
    operating_current: int = 1000

    @property
    def link_key(self) -> tuple[object, ...]:
        """Axes with the same key share one link (one TCP connection or one serial port)."""
        if self.transport == "tcp":
            return ("tcp", self.host, self.port)
        return ("rtu", self.device)


@dataclass(frozen=True)
class CanopenConfig:
    """CiA 402 node on the station's CAN network."""

    node_id: int
    eds: str | None = None
    homing_method: int | None = None
    sdo_timeout: float = 0.3
    retries: int = 2
    ack_timeout: float = 0.3
    status_timeout: float = 1.0


@dataclass(frozen=True)
class AxisConfig:
    """One axis: ``kind`` "modbus" (``modbus`` set) or "canopen" (``canopen`` set);
    ``watchdog_s`` the drive's communication watchdog (s, 0 = off)."""

    name: str
    kind: str
    unit: str
    scale: float
    default_velocity: float
    default_accel: float
    tolerance: float = 0.001
    modbus: ModbusConfig | None = None
    canopen: CanopenConfig | None = None
    watchdog_s: float = 0.5


def _register_map(value: Any) -> RegisterMap:
    if isinstance(value, RegisterMap):
        return value
    if isinstance(value, str):
        if value not in REGISTER_MAPS:
            raise FieldError("", f"unknown map {value!r} (known: {', '.join(REGISTER_MAPS)}) "
                                 "or give a table role = address")
        return REGISTER_MAPS[value]
    if not isinstance(value, Mapping):
        raise FieldError("", "must be a map name or a table of role = address")
    addresses: dict[str, int] = {}
    for role, address in value.items():
        if isinstance(address, str):
            try:
                address = int(address, 0)
            except ValueError:
                raise FieldError(role, f"bad address {address!r}") from None
        if isinstance(address, bool) or not isinstance(address, int) \
                or not 0 <= address <= 0xFFFF:
            raise FieldError(role, f"must be an address 0..0xFFFF, got {address!r}")
        addresses[role] = address
    try:
        return RegisterMap.from_dict("custom", addresses)
    except ValueError as exc:
        raise FieldError("", str(exc)) from exc


class _AxisEntry(ConfigModel):
    """Keys every axis has."""

    unit: Literal["mm", "deg"]
    scale: Positive
    default_velocity: Positive
    default_accel: Positive
    tolerance: Positive = 0.001
    watchdog_s: Annotated[float, Field(ge=0, le=65.535)] = 0.5  # 16-bit ms on the wire

    def _common(self, name: str, kind: str) -> dict[str, Any]:
        return dict(name=name, kind=kind, unit=self.unit, scale=self.scale,
                    default_velocity=self.default_velocity, default_accel=self.default_accel,
                    tolerance=self.tolerance, watchdog_s=self.watchdog_s)


class _ModbusEntry(_AxisEntry):
    kind: Literal["modbus"]
    device_id: Annotated[int, Field(ge=1, le=247)]
    timeout: Positive = 0.25
    retries: Retries = 2
    register_map: Annotated[InstanceOf[RegisterMap], BeforeValidator(_register_map)] = \
        ORIENTAL_AZ
    operating_current: Annotated[int, Field(ge=0, le=1000)] = 1000

    def _modbus(self, **link: Any) -> dict[str, Any]:
        return dict(device_id=self.device_id, timeout=self.timeout, retries=self.retries,
                    register_map=self.register_map, operating_current=self.operating_current,
                    **link)


class _TcpEntry(_ModbusEntry):
    transport: Literal["tcp"]
    host: NonEmptyStr = "127.0.0.1"
    port: Port

    def build(self, name: str) -> AxisConfig:
        modbus = ModbusConfig(**self._modbus(transport="tcp", host=self.host, port=self.port))
        return AxisConfig(**self._common(name, "modbus"), modbus=modbus)


class _RtuEntry(_ModbusEntry):
    transport: Literal["rtu"]
    device: NonEmptyStr
    baudrate: Annotated[int, Field(ge=300)] = 115200
    parity: Literal["N", "E", "O"] = "N"
    stopbits: Annotated[int, Field(ge=1, le=2)] = 1

    def build(self, name: str) -> AxisConfig:
        modbus = ModbusConfig(**self._modbus(
            transport="rtu", host="", port=0, device=self.device, baudrate=self.baudrate,
            parity=self.parity, stopbits=self.stopbits))
        return AxisConfig(**self._common(name, "modbus"), modbus=modbus)


class _CanopenEntry(_AxisEntry):
    kind: Literal["canopen"]
    node_id: Annotated[int, Field(ge=1, le=127)]
    eds: NonEmptyStr | None = None
    homing_method: Annotated[int, Field(ge=-128, le=127)] | None = None
    sdo_timeout: Positive = 0.3
    retries: Retries = 2
    ack_timeout: Positive = 0.3
    status_timeout: Positive = 1.0

    def build(self, name: str) -> AxisConfig:
        canopen = CanopenConfig(
            node_id=self.node_id, eds=self.eds, homing_method=self.homing_method,
            sdo_timeout=self.sdo_timeout, retries=self.retries, ack_timeout=self.ack_timeout,
            status_timeout=self.status_timeout)
        return AxisConfig(**self._common(name, "canopen"), canopen=canopen)


_ModbusEntries = Annotated[_TcpEntry | _RtuEntry, Field(discriminator="transport")]
_AxisEntries = Annotated[_ModbusEntries | _CanopenEntry, Field(discriminator="kind")]


# --- bus, IO, cameras, safety ------------------------------------------------------------------
class CanConfig(ConfigModel):
    """The CAN network of the CANopen axes (see drivers/can_network.py for interfaces);
    ``heartbeat_s`` the controller's own heartbeat period (s, 0 = none) as node
    ``master_node_id``."""

    interface: str = "socketcand"
    channel: NonEmptyStr = "can0"
    host: NonEmptyStr | None = None
    port: Port | None = None
    bitrate: Annotated[int, Field(ge=10_000, le=1_000_000)] = 500_000
    sync_period: Annotated[float, Field(ge=0)] = 0.01
    heartbeat_s: Annotated[float, Field(ge=0, le=65.535)] = 0.1
    master_node_id: Annotated[int, Field(ge=1, le=127)] = 127

    @model_validator(mode="before")
    @classmethod
    def _default_host(cls, data: Any) -> Any:
        if isinstance(data, Mapping) and data.get("interface", "socketcand") == "socketcand":
            return {"host": "127.0.0.1", **data}
        return data

    @field_validator("interface")
    @classmethod
    def _known_interface(cls, value: str) -> str:
        if value not in INTERFACES:
            raise ValueError(f"must be one of {', '.join(INTERFACES)}, got {value!r}")
        return value

    @model_validator(mode="after")
    def _socketcand_endpoint(self) -> CanConfig:
        if self.interface == "socketcand" and self.port is None:
            raise FieldError("port", "missing (socketcand needs host and port)")
        if self.interface != "socketcand":
            for name in ("host", "port"):
                if getattr(self, name) is not None:
                    raise FieldError(name, 'unknown key (only with interface = "socketcand")')
        return self


class IoConfig(ConfigModel):
    """The IO board's serial port."""

    port: NonEmptyStr
    baudrate: Annotated[int, Field(ge=300)] = 115200
    timeout: Positive = 0.2
    retries: Retries = 2


@dataclass(frozen=True)
class CameraConfig:
    """One camera: ``kind`` "sim" (host, port, camera), "opencv" (source, width, height) or
    "folder" (path, loop)."""

    name: str
    kind: str
    host: str = "127.0.0.1"
    port: int = 0
    camera: str = "top"
    source: int | str = 0
    width: int | None = None
    height: int | None = None
    path: str = ""
    loop: bool = False
    timeout: float = 2.0


class _CameraEntry(ConfigModel):
    timeout: Positive = 2.0


class _SimCameraEntry(_CameraEntry):
    kind: Literal["sim"]
    host: NonEmptyStr = "127.0.0.1"
    port: Port
    camera: Literal["top", "bottom"] | None = None  # None: the table's name

    def build(self, name: str) -> CameraConfig:
        return CameraConfig(name, "sim", host=self.host, port=self.port,
                            camera=self.camera or name, timeout=self.timeout)


def _source(value: Any) -> Any:
    if isinstance(value, bool) or not isinstance(value, int | str) or value == "":
        raise ValueError("must be a device index or a URL/path")
    return value


class _OpencvCameraEntry(_CameraEntry):
    kind: Literal["opencv"]
    source: Annotated[int | str, BeforeValidator(_source)]
    width: Annotated[int, Field(ge=1)] | None = None
    height: Annotated[int, Field(ge=1)] | None = None

    def build(self, name: str) -> CameraConfig:
        return CameraConfig(name, "opencv", source=self.source, width=self.width,
                            height=self.height, timeout=self.timeout)


class _FolderCameraEntry(_CameraEntry):
    kind: Literal["folder"]
    path: NonEmptyStr
    loop: bool = False

    def build(self, name: str) -> CameraConfig:
        return CameraConfig(name, "folder", path=self.path, loop=self.loop,
                            timeout=self.timeout)


_CameraEntries = Annotated[_SimCameraEntry | _OpencvCameraEntry | _FolderCameraEntry,
                           Field(discriminator="kind")]


@dataclass(frozen=True)
class SafetyConfig:
    """Soft limits per axis and the Z-down interlock (mm)."""

    limits: dict[str, AxisLimits] = field(default_factory=dict)
    z_axis: str = "z"
    xy_axes: tuple[str, ...] = ("x", "y")
    z_safe: float = -1.0
    xy_window: float = 0.05
    require_homing: bool = True


class _LimitsEntry(ConfigModel):
    min: float
    max: float
    max_velocity: Positive
    max_accel: Positive

    @model_validator(mode="after")
    def _ordered(self) -> _LimitsEntry:
        if not self.min < self.max:
            raise FieldError("max", f"must be > min ({self.min:g}), got {self.max:g}")
        return self


def _names(value: Any) -> Any:
    if not isinstance(value, list | tuple) or not all(isinstance(a, str) for a in value):
        raise ValueError("must be a list of axis names")
    return tuple(value)


class _SafetyTable(ConfigModel):
    limits: dict[str, _LimitsEntry] = Field(default_factory=dict)
    z_axis: NonEmptyStr = "z"
    xy_axes: Annotated[tuple[str, ...], BeforeValidator(_names)] = ("x", "y")
    z_safe: float = -1.0
    xy_window: Annotated[float, Field(ge=0)] = 0.05
    require_homing: bool = True

    def build(self) -> SafetyConfig:
        limits = {axis: AxisLimits(e.min, e.max, e.max_velocity, e.max_accel)
                  for axis, e in self.limits.items()}
        return SafetyConfig(limits=limits, z_axis=self.z_axis, xy_axes=self.xy_axes,
                            z_safe=self.z_safe, xy_window=self.xy_window,
                            require_homing=self.require_homing)


class _DriversTable(ConfigModel):
    """The whole ``[drivers]`` table, with the rules that span its parts."""

    axes: dict[str, _AxisEntries]
    can: CanConfig | None = None
    io: IoConfig
    cameras: dict[str, _CameraEntries] = Field(default_factory=dict)
    safety: _SafetyTable

    @model_validator(mode="after")
    def _consistent(self) -> _DriversTable:
        if not self.axes:
            raise FieldError("axes", "needs at least one axis")
        for name in self.axes:
            if name not in self.safety.limits:
                raise FieldError(f"safety.limits.{name}",
                                 "missing (every axis needs soft limits)")
        for name, cam in self.cameras.items():
            if isinstance(cam, _SimCameraEntry) and cam.camera is None \
                    and name not in ("top", "bottom"):
                raise FieldError(f"cameras.{name}.camera",
                                 "missing (the table is not named top or bottom)")
        canopen = {n: a for n, a in self.axes.items() if isinstance(a, _CanopenEntry)}
        if not canopen:
            return self
        if self.can is None:
            raise FieldError("can", "missing (CANopen axes need a CAN network)")
        for name, axis in canopen.items():
            if axis.node_id == self.can.master_node_id:
                raise FieldError("can.master_node_id",
                                 f"same node id as axis {name} ({axis.node_id})")
        watched = {n: a.watchdog_s for n, a in canopen.items() if a.watchdog_s > 0}
        if watched:
            name = min(watched, key=watched.__getitem__)
            hb, limit = self.can.heartbeat_s, watched[name] / 2
            if not 0 < hb <= limit:
                raise FieldError("can.heartbeat_s",
                                 f"must be > 0 and <= {limit:g} (half of axes.{name}."
                                 f"watchdog_s = {watched[name]:g}), got {hb:g}")
        return self


@dataclass
class DriversConfig:
    """Everything the drivers need to connect a station."""

    axes: dict[str, AxisConfig]
    can: CanConfig
    io: IoConfig
    cameras: dict[str, CameraConfig]
    safety: SafetyConfig

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], key: str = "drivers") -> DriversConfig:
        """Check and build from the ``[drivers]`` table (DriverConfigError naming the key)."""
        t = validate(_DriversTable, d, error=DriverConfigError, prefix=key)
        axes = {name: entry.build(name) for name, entry in t.axes.items()}
        # no CANopen axis: the bus is never opened, its defaults stand unchecked
        can = t.can if t.can is not None else CanConfig.model_construct()
        cameras = {name: entry.build(name) for name, entry in t.cameras.items()}
        return cls(axes, can, t.io, cameras, t.safety.build())
