"""Driver config: checked on load, unknown keys rejected, errors name the dotted key; the
sim mapping; Station.connect on an unreachable config reports every failed part."""

from __future__ import annotations

import copy
import socket
from pathlib import Path
from typing import Any

import pytest

from drivers.config import DriversConfig, sim_mapping
from drivers.errors import DriverConfigError, StationConnectError
from drivers.protocol.az_map import ORIENTAL_AZ
from drivers.station import Station

READY: dict[str, Any] = {
    "event": "ready", "pid": 1, "time_scale": 10.0, "seed": 1,
    "modbus": {"tcp": {"host": "127.0.0.1", "port": 1},
               "rtu": {"port": "/nonexistent/chipcell-rtu", "baudrate": 115200},
               "devices": {"x": 1, "y": 2}},
    "can": {"socketcand": {"host": "127.0.0.1", "port": 1, "channel": "can0"},
            "slcan": {"port": "/nonexistent/slcan"}, "bitrate": 500000,
            "nodes": {"z": 3, "theta": 4}, "eds": "/nonexistent/cia402_axis.eds"},
    "io": {"port": "/nonexistent/io", "baudrate": 115200},
    "camera": {"host": "127.0.0.1", "port": 1},
    "control": {"host": "127.0.0.1", "port": 1},
}


def table() -> dict[str, Any]:
    return copy.deepcopy(sim_mapping(READY))


def test_sim_mapping_builds_the_default_machine() -> None:
    cfg = DriversConfig.from_mapping(table())
    assert set(cfg.axes) == {"x", "y", "z", "theta"}
    x = cfg.axes["x"]
    assert x.kind == "modbus" and x.modbus is not None and x.modbus.device_id == 1
    assert x.scale == 10000 and x.modbus.register_map is ORIENTAL_AZ
    theta = cfg.axes["theta"]
    assert theta.unit == "deg" and theta.scale == 1000 and theta.canopen is not None
    assert theta.canopen.node_id == 4
    assert cfg.can.interface == "socketcand" and cfg.can.port == 1
    assert cfg.safety.limits["x"].maximum == 300.0 and cfg.safety.limits["z"].minimum == -10.0
    assert cfg.cameras["bottom"].camera == "bottom"
    rtu = DriversConfig.for_sim(READY, modbus="rtu", can="slcan")
    assert rtu.axes["y"].modbus is not None and rtu.axes["y"].modbus.transport == "rtu"
    assert rtu.can.interface == "slcan" and rtu.can.channel == "/nonexistent/slcan"


@pytest.mark.parametrize(("edit", "key"), [
    (lambda t: t["axes"]["x"].update(scale=0), "drivers.axes.x.scale"),
    (lambda t: t["axes"]["x"].update(speed=3), "drivers.axes.x.speed"),
    (lambda t: t["axes"]["x"].update(kind="ethercat"), "drivers.axes.x.kind"),
    (lambda t: t["axes"]["y"].update(device_id=300), "drivers.axes.y.device_id"),
    (lambda t: t["axes"]["x"].update(register_map={"targett": 1}), "drivers.axes.x.register_map"),
    (lambda t: t["axes"]["z"].pop("node_id"), "drivers.axes.z.node_id"),
    (lambda t: t["can"].update(interface="pcan"), "drivers.can.interface"),
    (lambda t: t["io"].pop("port"), "drivers.io.port"),
    (lambda t: t["cameras"]["top"].update(kind="gige"), "drivers.cameras.top.kind"),
    (lambda t: t["safety"]["limits"].pop("theta"), "drivers.safety.limits.theta"),
    (lambda t: t["safety"]["limits"]["x"].update(max=-1.0), "drivers.safety.limits.x.max"),
    (lambda t: t["safety"].update(z_safe="high"), "drivers.safety.z_safe"),
    (lambda t: t.update(extra={}), "drivers.extra"),
])
def test_bad_config_names_the_dotted_key(edit: Any, key: str) -> None:
    t = table()
    edit(t)
    with pytest.raises(DriverConfigError) as info:
        DriversConfig.from_mapping(t)
    assert str(info.value).startswith(key + ":"), str(info.value)
    assert isinstance(info.value, ValueError)


def test_custom_register_map_from_hex_strings() -> None:
    t = table()
    t["axes"]["x"]["register_map"] = {"target_position": "0x0100", "speed": 0x0102}
    cfg = DriversConfig.from_mapping(t)
    assert cfg.axes["x"].modbus is not None
    m = cfg.axes["x"].modbus.register_map
    assert m.target_position.address == 0x100 and m.speed.address == 0x102
    assert m.trigger.address == ORIENTAL_AZ.trigger.address


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_station_connect_reports_every_failed_part(tmp_path: Path) -> None:
    ready = copy.deepcopy(READY)
    port = closed_port()
    for section in (ready["modbus"]["tcp"], ready["can"]["socketcand"], ready["camera"]):
        section["port"] = port
    ready["io"]["port"] = str(tmp_path / "no-such-tty")
    cfg = DriversConfig.for_sim(ready)
    for ac in cfg.axes.values():
        if ac.modbus is not None:
            object.__setattr__(ac.modbus, "timeout", 0.05)
    with pytest.raises(StationConnectError) as info:
        Station.connect(cfg, timeout=0.5)
    failures = info.value.failures
    assert set(failures) == {"can", "x", "y", "z", "theta", "io", "camera.top", "camera.bottom"}
    for name in ("x", "y", "z", "theta", "io", "camera.top"):
        assert name in str(info.value)
