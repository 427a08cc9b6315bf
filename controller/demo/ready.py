"""A running simulator's ready line -> the station's ``[drivers]`` config and time scale.

``chipcell-sim`` prints one JSON line ``{"event": "ready", ...}`` naming every endpoint (save
it: ``chipcell-sim > ready.json``). :func:`read_ready` reads it back with a clear error for a
missing, empty or foreign file; :func:`sim_drivers` builds the drivers config of the
simulator's machine on those endpoints (Modbus TCP for X/Y, socketcand for Z/theta by default).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from drivers.config import DriversConfig
from drivers.errors import DriverConfigError, DriverError


class ReadyFileError(ValueError):
    """The ready file is missing, empty, or not a simulator's ready line (message names it)."""


#: the simulator's white tile (``[world.marks] white_tile``), its top camera's flat-field
#: target, machine mm
SIM_WHITE_TILE_XY = (40.0, 20.0)


def read_ready(path: Path) -> dict[str, Any]:
    """The simulator's ready line (first line of ``path``, JSON) as a dict."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise ReadyFileError(f"--ready {path}: cannot read it ({exc.strerror})") from exc
    if not lines:
        raise ReadyFileError(f"--ready {path}: the file is empty (is chipcell-sim running?)")
    try:
        ready = json.loads(lines[0])
    except json.JSONDecodeError as exc:
        raise ReadyFileError(f"--ready {path}: first line is not JSON: {exc}") from exc
    if not isinstance(ready, dict) or ready.get("event") != "ready":
        raise ReadyFileError(f"--ready {path}: first line is not the simulator's ready line")
    return ready


def sim_drivers(ready: Mapping[str, Any], *, modbus: str = "tcp", can: str = "socketcand"
                ) -> DriversConfig:
    """The drivers config of the default machine served by a ``chipcell-sim`` whose ready line
    is ``ready``; ``modbus`` "tcp" | "rtu", ``can`` "socketcand" | "slcan". Every axis gets
    ``watchdog_s`` = :data:`SIM_WATCHDOG_S`, the CAN heartbeat :data:`SIM_HEARTBEAT_S`."""
    return DriversConfig.from_mapping(sim_mapping(ready, modbus=modbus, can=can))


MACHINE_AXES: dict[str, dict[str, Any]] = {
    # unit, counts/unit, soft min, max, max velocity, max accel (machine.md defaults)
    "x": {"unit": "mm", "scale": 10000.0, "min": 0.0, "max": 300.0, "v": 400.0, "a": 4000.0},
    "y": {"unit": "mm", "scale": 10000.0, "min": 0.0, "max": 200.0, "v": 400.0, "a": 4000.0},
    "z": {"unit": "mm", "scale": 10000.0, "min": -10.0, "max": 0.0, "v": 100.0, "a": 2000.0},
    "theta": {"unit": "deg", "scale": 1000.0, "min": -200.0, "max": 200.0, "v": 720.0,
              "a": 7200.0},
}


#: s, every axis of the sim's machine: twice a real station's default (0.5 s), as a simulator
#: shares its machine with the controller and the test tools, and a starved 2-core machine
#: tripped 0.5 s now and then with nothing wrong
SIM_WATCHDOG_S = 1.0
SIM_HEARTBEAT_S = 0.1  # s, the controller's CANopen heartbeat against the sim


def sim_mapping(ready: Mapping[str, Any], *, modbus: str = "tcp", can: str = "socketcand"
                ) -> dict[str, Any]:
    """The ``[drivers]`` table (plain data) for a sim's ready line; see :func:`sim_drivers`."""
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
                                     "device_id": dev, "transport": modbus,
                                     "watchdog_s": SIM_WATCHDOG_S}
            if modbus == "tcp":
                entry.update(host=mb["tcp"]["host"], port=mb["tcp"]["port"])
            else:
                entry.update(device=mb["rtu"]["port"], baudrate=mb["rtu"]["baudrate"])
            axes[name] = entry
        for name, node in cn["nodes"].items():
            m = MACHINE_AXES[name]
            axes[name] = {"kind": "canopen", "unit": m["unit"], "scale": m["scale"],
                          "default_velocity": m["v"], "default_accel": m["a"],
                          "node_id": node, "eds": cn["eds"], "watchdog_s": SIM_WATCHDOG_S}
        if can == "socketcand":
            can_table = {"interface": "socketcand", "host": cn["socketcand"]["host"],
                         "port": cn["socketcand"]["port"],
                         "channel": cn["socketcand"].get("channel", "can0"),
                         "bitrate": cn["bitrate"], "heartbeat_s": SIM_HEARTBEAT_S}
        else:
            can_table = {"interface": "slcan", "channel": cn["slcan"]["port"],
                         "bitrate": cn["bitrate"], "heartbeat_s": SIM_HEARTBEAT_S}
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


def sim_time_scale(ready: dict[str, Any]) -> float:
    """The simulator's time scale (machine s per wall s) from its ready line."""
    scale = ready.get("time_scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not scale > 0:
        raise ReadyFileError(f"ready line: time_scale must be a number > 0, got {scale!r}")
    return float(scale)


def station_drivers(drivers: DriversConfig | None, ready_path: str | None, source: str
                    ) -> tuple[DriversConfig, float]:
    """The drivers to connect and the station's time scale: from the ready line at
    ``ready_path`` if given, else ``drivers`` (station.toml's, time scale 1). ValueError
    naming ``source`` (station.toml) when there are none."""
    time_scale = 1.0
    if ready_path:
        ready = read_ready(Path(ready_path))
        drivers, time_scale = sim_drivers(ready), sim_time_scale(ready)
    if drivers is None:
        raise ValueError(f"{source}: no [drivers] table; add one or pass --ready")
    return drivers, time_scale


def connect_station(drivers: DriversConfig, command: str) -> Any:
    """The connected :class:`drivers.station.Station` of ``drivers``, or None after printing
    "``command``: cannot connect the station: ..." to stderr (the caller exits 3)."""
    import sys

    from drivers.station import Station

    try:
        return Station.connect(drivers)
    except DriverError as exc:
        print(f"{command}: cannot connect the station: {exc}", file=sys.stderr)
        return None
