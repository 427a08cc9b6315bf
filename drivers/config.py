"""The ``[drivers]`` part of station.toml as typed dataclasses, checked when loaded.

Unknown keys are rejected; every error is a :class:`DriverConfigError` whose message starts with
the dotted key (``drivers.axes.x.scale: must be > 0, got 0``). Layout (all keys shown in the
README)::

    [drivers.axes.<name>]      kind = "modbus" | "canopen", unit, scale (counts/unit),
                               default_velocity, default_accel, tolerance, + backend keys
    [drivers.can]              interface, channel, host, port, bitrate, sync_period, ...
    [drivers.io]               port, baudrate, timeout, retries
    [drivers.cameras.<name>]   kind = "sim" | "opencv" | "folder", + backend keys
    [drivers.safety]           z_axis, xy_axes, z_safe, xy_window, require_homing
    [drivers.safety.limits.<axis>]  min, max, max_velocity, max_accel
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from drivers.can_network import INTERFACES
from drivers.errors import DriverConfigError
from drivers.protocol.az_map import ORIENTAL_AZ, RegisterMap
from drivers.safety import AxisLimits

REGISTER_MAPS: dict[str, RegisterMap] = {"oriental_az": ORIENTAL_AZ}
_MISSING = object()


class _Section:
    """Reads typed keys from one table and rejects the keys nobody asked for."""

    def __init__(self, data: Any, key: str) -> None:
        if not isinstance(data, Mapping):
            raise DriverConfigError(key, f"must be a table, got {type(data).__name__}")
        self.data = data
        self.key = key
        self.used: set[str] = set()

    def raw(self, name: str, default: Any) -> Any:
        self.used.add(name)
        if name not in self.data:
            if default is _MISSING:
                raise DriverConfigError(f"{self.key}.{name}", "missing")
            return default
        return self.data[name]

    def number(self, name: str, default: Any = _MISSING, *, positive: bool = False,
               minimum: float | None = None) -> float:
        value = self.raw(name, default)
        where = f"{self.key}.{name}"
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DriverConfigError(where, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise DriverConfigError(where, f"must be finite, got {value!r}")
        if positive and not value > 0:
            raise DriverConfigError(where, f"must be > 0, got {value!r}")
        if minimum is not None and value < minimum:
            raise DriverConfigError(where, f"must be >= {minimum:g}, got {value!r}")
        return float(value)

    def integer(self, name: str, default: Any = _MISSING, *, lo: int | None = None,
                hi: int | None = None) -> int:
        value = self.raw(name, default)
        where = f"{self.key}.{name}"
        if isinstance(value, bool) or not isinstance(value, int):
            raise DriverConfigError(where, f"must be an integer, got {value!r}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise DriverConfigError(where, f"must be in {lo}..{hi}, got {value}")
        return value

    def text(self, name: str, default: Any = _MISSING, choices: tuple[str, ...] | None = None
             ) -> str:
        value = self.raw(name, default)
        where = f"{self.key}.{name}"
        if not isinstance(value, str) or not value:
            raise DriverConfigError(where, f"must be a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            raise DriverConfigError(where, f"must be one of {', '.join(choices)}, got {value!r}")
        return value

    def flag(self, name: str, default: Any = _MISSING) -> bool:
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise DriverConfigError(f"{self.key}.{name}", f"must be true or false, got {value!r}")
        return value

    def table(self, name: str, default: Any = _MISSING) -> Mapping[str, Any]:
        value = self.raw(name, default)
        if not isinstance(value, Mapping):
            raise DriverConfigError(f"{self.key}.{name}", "must be a table")
        return value

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise DriverConfigError(f"{self.key}.{unknown[0]}",
                                    f"unknown key (known: {', '.join(sorted(self.used))})")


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
    """One axis: ``kind`` "modbus" (``modbus`` set) or "canopen" (``canopen`` set)."""

    name: str
    kind: str
    unit: str
    scale: float
    default_velocity: float
    default_accel: float
    tolerance: float = 0.001
    modbus: ModbusConfig | None = None
    canopen: CanopenConfig | None = None


def _register_map(value: Any, key: str) -> RegisterMap:
    if isinstance(value, str):
        if value not in REGISTER_MAPS:
            raise DriverConfigError(key, f"unknown map {value!r} (known: "
                                    f"{', '.join(REGISTER_MAPS)}) or give a table role = address")
        return REGISTER_MAPS[value]
    if isinstance(value, Mapping):
        addresses: dict[str, int] = {}
        for role, address in value.items():
            if isinstance(address, str):
                try:
                    address = int(address, 0)
                except ValueError:
                    raise DriverConfigError(f"{key}.{role}",
                                            f"bad address {address!r}") from None
            if isinstance(address, bool) or not isinstance(address, int) \
                    or not 0 <= address <= 0xFFFF:
                raise DriverConfigError(f"{key}.{role}", f"must be an address 0..0xFFFF, got "
                                        f"{address!r}")
            addresses[role] = address
        try:
            return RegisterMap.from_dict("custom", addresses)
        except ValueError as exc:
            raise DriverConfigError(key, str(exc)) from exc
    raise DriverConfigError(key, "must be a map name or a table of role = address")


def _axis(name: str, data: Any, key: str) -> AxisConfig:
    s = _Section(data, key)
    kind = s.text("kind", choices=("modbus", "canopen"))
    unit = s.text("unit", choices=("mm", "deg"))
    common = dict(
        name=name, kind=kind, unit=unit, scale=s.number("scale", positive=True),
        default_velocity=s.number("default_velocity", positive=True),
        default_accel=s.number("default_accel", positive=True),
        tolerance=s.number("tolerance", 0.001, positive=True),
    )
    if kind == "modbus":
        transport = s.text("transport", choices=("tcp", "rtu"))
        modbus = ModbusConfig(
            transport=transport,
            device_id=s.integer("device_id", lo=1, hi=247),
            host=s.text("host", "127.0.0.1") if transport == "tcp" else "",
            port=s.integer("port", lo=1, hi=65535) if transport == "tcp" else 0,
            device=s.text("device") if transport == "rtu" else "",
            baudrate=s.integer("baudrate", 115200, lo=300) if transport == "rtu" else 115200,
            parity=s.text("parity", "N", ("N", "E", "O")) if transport == "rtu" else "N",
            stopbits=s.integer("stopbits", 1, lo=1, hi=2) if transport == "rtu" else 1,
            timeout=s.number("timeout", 0.25, positive=True),
            retries=s.integer("retries", 2, lo=0, hi=10),
            register_map=_register_map(s.raw("register_map", "oriental_az"),
                                       f"{key}.register_map"),
            operating_current=s.integer("operating_current", 1000, lo=0, hi=1000),
        )
        s.done()
        return AxisConfig(**common, modbus=modbus)  # type: ignore[arg-type]
    method = s.raw("homing_method", None)
    canopen = CanopenConfig(
        node_id=s.integer("node_id", lo=1, hi=127),
        eds=s.text("eds") if "eds" in s.data else None,
        homing_method=None if method is None else s.integer("homing_method", lo=-128, hi=127),
        sdo_timeout=s.number("sdo_timeout", 0.3, positive=True),
        retries=s.integer("retries", 2, lo=0, hi=10),
        ack_timeout=s.number("ack_timeout", 0.3, positive=True),
        status_timeout=s.number("status_timeout", 1.0, positive=True),
    )
    s.done()
    return AxisConfig(**common, canopen=canopen)  # type: ignore[arg-type]


# --- bus, IO, cameras, safety ------------------------------------------------------------------
@dataclass(frozen=True)
class CanConfig:
    """The CAN network of the CANopen axes (see drivers/can_network.py for interfaces)."""

    interface: str = "socketcand"
    channel: str = "can0"
    host: str | None = None
    port: int | None = None
    bitrate: int = 500_000
    sync_period: float = 0.01


@dataclass(frozen=True)
class IoConfig:
    """The IO board's serial port."""

    port: str = ""
    baudrate: int = 115200
    timeout: float = 0.2
    retries: int = 2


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


@dataclass(frozen=True)
class SafetyConfig:
    """Soft limits per axis and the Z-down interlock (mm)."""

    limits: dict[str, AxisLimits] = field(default_factory=dict)
    z_axis: str = "z"
    xy_axes: tuple[str, ...] = ("x", "y")
    z_safe: float = -1.0
    xy_window: float = 0.05
    require_homing: bool = True


def _can(data: Any, key: str) -> CanConfig:
    s = _Section(data, key)
    interface = s.text("interface", "socketcand", INTERFACES)
    cfg = CanConfig(
        interface=interface,
        channel=s.text("channel", "can0"),
        host=s.text("host", "127.0.0.1") if interface == "socketcand" else None,
        port=s.integer("port", lo=1, hi=65535) if interface == "socketcand" else None,
        bitrate=s.integer("bitrate", 500_000, lo=10_000, hi=1_000_000),
        sync_period=s.number("sync_period", 0.01, minimum=0.0),
    )
    s.done()
    return cfg


def _io(data: Any, key: str) -> IoConfig:
    s = _Section(data, key)
    cfg = IoConfig(port=s.text("port"), baudrate=s.integer("baudrate", 115200, lo=300),
                   timeout=s.number("timeout", 0.2, positive=True),
                   retries=s.integer("retries", 2, lo=0, hi=10))
    s.done()
    return cfg


def _camera(name: str, data: Any, key: str) -> CameraConfig:
    s = _Section(data, key)
    kind = s.text("kind", choices=("sim", "opencv", "folder"))
    timeout = s.number("timeout", 2.0, positive=True)
    if kind == "sim":
        cfg = CameraConfig(name, kind, host=s.text("host", "127.0.0.1"),
                           port=s.integer("port", lo=1, hi=65535),
                           camera=s.text("camera", name, ("top", "bottom")), timeout=timeout)
    elif kind == "opencv":
        source = s.raw("source", _MISSING)
        if isinstance(source, bool) or not isinstance(source, int | str) or source == "":
            raise DriverConfigError(f"{key}.source", "must be a device index or a URL/path")
        width = s.integer("width", lo=1) if "width" in s.data else None
        height = s.integer("height", lo=1) if "height" in s.data else None
        cfg = CameraConfig(name, kind, source=source, width=width, height=height,
                           timeout=timeout)
    else:
        cfg = CameraConfig(name, kind, path=s.text("path"), loop=s.flag("loop", False),
                           timeout=timeout)
    s.done()
    return cfg


def _safety(data: Any, key: str, axes: Mapping[str, AxisConfig]) -> SafetyConfig:
    s = _Section(data, key)
    limits: dict[str, AxisLimits] = {}
    table = s.table("limits", {})
    for axis, entry in table.items():
        ls = _Section(entry, f"{key}.limits.{axis}")
        lo, hi = ls.number("min"), ls.number("max")
        if not lo < hi:
            raise DriverConfigError(f"{key}.limits.{axis}.max", f"must be > min ({lo:g}), got "
                                    f"{hi:g}")
        limits[axis] = AxisLimits(lo, hi, ls.number("max_velocity", positive=True),
                                  ls.number("max_accel", positive=True))
        ls.done()
    for axis in axes:
        if axis not in limits:
            raise DriverConfigError(f"{key}.limits.{axis}", "missing (every axis needs soft "
                                    "limits)")
    xy = s.raw("xy_axes", ["x", "y"])
    if not isinstance(xy, list | tuple) or not all(isinstance(a, str) for a in xy):
        raise DriverConfigError(f"{key}.xy_axes", "must be a list of axis names")
    cfg = SafetyConfig(limits=limits, z_axis=s.text("z_axis", "z"), xy_axes=tuple(xy),
                       z_safe=s.number("z_safe", -1.0),
                       xy_window=s.number("xy_window", 0.05, minimum=0.0),
                       require_homing=s.flag("require_homing", True))
    s.done()
    return cfg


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
        s = _Section(d, key)
        axes_table = s.table("axes")
        axes = {name: _axis(name, entry, f"{key}.axes.{name}")
                for name, entry in axes_table.items()}
        if not axes:
            raise DriverConfigError(f"{key}.axes", "needs at least one axis")
        can_table = s.table("can", {})
        if any(a.kind == "canopen" for a in axes.values()) and not can_table:
            raise DriverConfigError(f"{key}.can", "missing (CANopen axes need a CAN network)")
        can = _can(can_table, f"{key}.can") if can_table else CanConfig()
        io = _io(s.table("io"), f"{key}.io")
        cameras = {name: _camera(name, entry, f"{key}.cameras.{name}")
                   for name, entry in s.table("cameras", {}).items()}
        safety = _safety(s.table("safety"), f"{key}.safety", axes)
        s.done()
        return cls(axes, can, io, cameras, safety)

    @classmethod
    def for_sim(cls, ready: Mapping[str, Any], *, modbus: str = "tcp",
                can: str = "socketcand") -> DriversConfig:
        """The config of the default machine (machine.md) served by a ``chipcell-sim`` whose
        ready line is ``ready``; ``modbus`` "tcp" | "rtu", ``can`` "socketcand" | "slcan"."""
        return cls.from_mapping(sim_mapping(ready, modbus=modbus, can=can))


MACHINE_AXES: dict[str, dict[str, Any]] = {
    # unit, counts/unit, soft min, max, max velocity, max accel (machine.md defaults)
    "x": {"unit": "mm", "scale": 10000.0, "min": 0.0, "max": 300.0, "v": 400.0, "a": 4000.0},
    "y": {"unit": "mm", "scale": 10000.0, "min": 0.0, "max": 200.0, "v": 400.0, "a": 4000.0},
    "z": {"unit": "mm", "scale": 10000.0, "min": -10.0, "max": 0.0, "v": 100.0, "a": 2000.0},
    "theta": {"unit": "deg", "scale": 1000.0, "min": -200.0, "max": 200.0, "v": 720.0,
              "a": 7200.0},
}


def sim_mapping(ready: Mapping[str, Any], *, modbus: str = "tcp", can: str = "socketcand"
                ) -> dict[str, Any]:
    """The ``[drivers]`` table (plain data) for a sim's ready line; see :meth:`for_sim`."""
    if modbus not in ("tcp", "rtu"):
        raise ValueError(f"modbus must be 'tcp' or 'rtu', got {modbus!r}")
    if can not in ("socketcand", "slcan"):
        raise ValueError(f"can must be 'socketcand' or 'slcan', got {can!r}")
    try:
        mb, cn = ready["modbus"], ready["can"]
        axes: dict[str, Any] = {}
        for name, dev in mb["devices"].items():
            m = MACHINE_AXES[name]
            entry: dict[str, Any] = {"kind": "modbus", "unit": m["unit"], "scale": m["scale"],
                                     "default_velocity": m["v"], "default_accel": m["a"],
                                     "device_id": dev, "transport": modbus}
            if modbus == "tcp":
                entry.update(host=mb["tcp"]["host"], port=mb["tcp"]["port"])
            else:
                entry.update(device=mb["rtu"]["port"], baudrate=mb["rtu"]["baudrate"])
            axes[name] = entry
        for name, node in cn["nodes"].items():
            m = MACHINE_AXES[name]
            axes[name] = {"kind": "canopen", "unit": m["unit"], "scale": m["scale"],
                          "default_velocity": m["v"], "default_accel": m["a"],
                          "node_id": node, "eds": cn["eds"]}
        if can == "socketcand":
            can_table = {"interface": "socketcand", "host": cn["socketcand"]["host"],
                         "port": cn["socketcand"]["port"],
                         "channel": cn["socketcand"].get("channel", "can0"),
                         "bitrate": cn["bitrate"]}
        else:
            can_table = {"interface": "slcan", "channel": cn["slcan"]["port"],
                         "bitrate": cn["bitrate"]}
        cameras = {name: {"kind": "sim", "host": ready["camera"]["host"],
                          "port": ready["camera"]["port"], "camera": name}
                   for name in ("top", "bottom")}
        io = {"port": ready["io"]["port"], "baudrate": ready["io"]["baudrate"]}
    except (KeyError, TypeError) as exc:
        raise DriverConfigError("ready", f"sim ready line lacks {exc}") from exc
    limits = {name: {"min": MACHINE_AXES[name]["min"], "max": MACHINE_AXES[name]["max"],
                     "max_velocity": MACHINE_AXES[name]["v"],
                     "max_accel": MACHINE_AXES[name]["a"]} for name in axes}
    return {"axes": axes, "can": can_table, "io": io, "cameras": cameras,
            "safety": {"limits": limits, "z_safe": -1.0, "xy_window": 0.05}}
