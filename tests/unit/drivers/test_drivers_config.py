"""Driver config: checked on load, unknown keys rejected, errors name the dotted key; the
sim mapping; Station.connect on an unreachable config reports every failed part."""

from __future__ import annotations

import copy
import socket
from pathlib import Path
from typing import Any

import pydantic
import pytest

from controller.demo.ready import SIM_WATCHDOG_S, sim_drivers, sim_mapping
from drivers.config import DriversConfig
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
    rtu = sim_drivers(READY, modbus="rtu", can="slcan")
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
    cfg = sim_drivers(ready)
    for ac in cfg.axes.values():
        if ac.modbus is not None:
            object.__setattr__(ac.modbus, "timeout", 0.05)
    with pytest.raises(StationConnectError) as info:
        Station.connect(cfg, timeout=0.5)
    failures = info.value.failures
    assert set(failures) == {"can", "x", "y", "z", "theta", "io", "camera.top", "camera.bottom"}
    for name in ("x", "y", "z", "theta", "io", "camera.top"):
        assert name in str(info.value)


# --- communication watchdogs (issue 10) --------------------------------------------------------
def test_watchdog_and_heartbeat_defaults() -> None:
    t = table()
    for entry in t["axes"].values():
        entry.pop("watchdog_s")
    t["can"].pop("heartbeat_s")
    cfg = DriversConfig.from_mapping(t)
    assert {name: a.watchdog_s for name, a in cfg.axes.items()} == dict.fromkeys(cfg.axes, 0.5)
    assert cfg.can.heartbeat_s == 0.1 and cfg.can.master_node_id == 127


def test_sim_drivers_arms_every_watchdog() -> None:
    for modbus, can in (("tcp", "socketcand"), ("rtu", "slcan")):
        cfg = sim_drivers(READY, modbus=modbus, can=can)
        assert {a.watchdog_s for a in cfg.axes.values()} == {SIM_WATCHDOG_S} == {1.0}
        assert cfg.can.heartbeat_s == 0.1 and cfg.can.master_node_id == 127


def test_watchdog_values_are_read() -> None:
    t = table()
    t["axes"]["x"]["watchdog_s"] = 0  # off
    t["axes"]["z"]["watchdog_s"] = 2
    t["axes"]["theta"]["watchdog_s"] = 1.0
    t["can"].update(heartbeat_s=0.5, master_node_id=100)
    cfg = DriversConfig.from_mapping(t)
    assert cfg.axes["x"].watchdog_s == 0.0 and cfg.axes["z"].watchdog_s == 2.0
    assert cfg.can.heartbeat_s == 0.5 and cfg.can.master_node_id == 100


@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t["axes"]["x"].update(watchdog_s=-0.1), "drivers.axes.x.watchdog_s: must be >= 0"),
    (lambda t: t["axes"]["z"].update(watchdog_s="0.5"),
     "drivers.axes.z.watchdog_s: must be a number"),
    (lambda t: t["axes"]["z"].update(watchdog=0.5), "drivers.axes.z.watchdog: unknown key"),
    (lambda t: t["axes"]["y"].update(watchdog_s=70.0),
     "drivers.axes.y.watchdog_s: must be <= 65.535"),  # 16-bit ms on the wire
    (lambda t: t["can"].update(heartbeat_s=66), "drivers.can.heartbeat_s: must be <= 65.535"),
    (lambda t: t["can"].update(heartbeat_s=-1), "drivers.can.heartbeat_s: must be >= 0"),
    (lambda t: t["can"].update(heartbeat_s=True), "drivers.can.heartbeat_s: must be a number"),
    (lambda t: t["can"].update(heartbeat=0.1), "drivers.can.heartbeat: unknown key"),
    (lambda t: t["can"].update(master_node_id=0), "drivers.can.master_node_id: must be >= 1"),
    (lambda t: t["can"].update(master_node_id=128),
     "drivers.can.master_node_id: must be <= 127"),
    (lambda t: t["can"].update(master_node_id=127.0),
     "drivers.can.master_node_id: must be an integer"),
    (lambda t: t["can"].update(master_node_id=4),
     "drivers.can.master_node_id: same node id as axis theta"),
    (lambda t: t["can"].update(master_node=1), "drivers.can.master_node: unknown key"),
])
def test_watchdog_keys_are_checked(edit: Any, message: str) -> None:
    t = table()
    edit(t)
    with pytest.raises(DriverConfigError) as info:
        DriversConfig.from_mapping(t)
    assert str(info.value).startswith(message), str(info.value)


@pytest.mark.parametrize(("z", "theta", "heartbeat", "ok"), [
    (0.5, 0.5, 0.25, True),   # exactly half
    (0.5, 0.5, 0.26, False),  # more than half
    (0.5, 0.2, 0.1, True),    # the shortest watchdog decides
    (0.5, 0.2, 0.2, False),
    (0.5, 0.5, 0.0, False),   # a watched drive needs a heartbeat
    (0.0, 0.0, 0.0, True),    # no CANopen watchdog: no heartbeat needed
    (0.0, 0.0, 5.0, True),
])
def test_heartbeat_at_most_half_the_canopen_watchdog(
    z: float, theta: float, heartbeat: float, ok: bool
) -> None:
    t = table()
    t["axes"]["z"]["watchdog_s"], t["axes"]["theta"]["watchdog_s"] = z, theta
    t["axes"]["x"]["watchdog_s"] = 0.01  # Modbus watchdogs do not involve the CAN heartbeat
    t["can"]["heartbeat_s"] = heartbeat
    if ok:
        assert DriversConfig.from_mapping(t).can.heartbeat_s == heartbeat
        return
    with pytest.raises(DriverConfigError) as info:
        DriversConfig.from_mapping(t)
    assert str(info.value).startswith("drivers.can.heartbeat_s: must be > 0 and <= "), \
        str(info.value)
    assert f"watchdog_s = {min(w for w in (z, theta) if w > 0):g}" in str(info.value)


# --- the declarative models' error form ---------------------------------------------------------
@pytest.mark.parametrize(("edit", "message"), [
    (lambda t: t["axes"]["x"].update(transport="udp"),
     "drivers.axes.x.transport: must be one of tcp, rtu, got 'udp'"),
    (lambda t: t["axes"]["x"].pop("transport"), "drivers.axes.x.transport: missing"),
    (lambda t: t["axes"]["x"].update(device="/dev/ttyS0"),
     "drivers.axes.x.device: unknown key (known: "),  # an RTU key on a TCP axis
    (lambda t: t["axes"]["x"].update(kind="ethercat"),
     "drivers.axes.x.kind: must be one of modbus, canopen, got 'ethercat'"),
    (lambda t: t["axes"]["x"].update(register_map={"speed": "0xZZ"}),
     "drivers.axes.x.register_map.speed: bad address '0xZZ'"),
    (lambda t: t["axes"]["z"].update(homing_method=1.5),
     "drivers.axes.z.homing_method: must be an integer, got 1.5"),
    (lambda t: t["cameras"]["top"].update(source=0), "drivers.cameras.top.source: unknown key"),
    (lambda t: t["cameras"].update(side={"kind": "opencv", "source": True}),
     "drivers.cameras.side.source: must be a device index or a URL/path"),
    (lambda t: t["cameras"].update(side={"kind": "sim", "port": 5}),
     "drivers.cameras.side.camera: missing"),
    (lambda t: t["can"].update(interface="slcan"),
     'drivers.can.host: unknown key (only with interface = "socketcand")'),
    (lambda t: t["can"].pop("port"), "drivers.can.port: missing"),
    (lambda t: t.update(axes={}), "drivers.axes: needs at least one axis"),
    (lambda t: t.pop("can"), "drivers.can: missing (CANopen axes need a CAN network)"),
    (lambda t: t["io"].update(port=""), "drivers.io.port: must not be empty"),
    (lambda t: t["safety"].update(xy_axes="xy"), "drivers.safety.xy_axes: must be a list"),
    (lambda t: t["safety"]["limits"]["x"].update(max_accel=float("inf")),
     "drivers.safety.limits.x.max_accel: must be finite"),
    (lambda t: t.update(io=3), "drivers.io: must be a table, got int"),
])
def test_errors_read_like_the_toml(edit: Any, message: str) -> None:
    t = table()
    edit(t)
    with pytest.raises(DriverConfigError) as info:
        DriversConfig.from_mapping(t)
    assert str(info.value).startswith(message), str(info.value)
    assert info.value.key == str(info.value).split(":")[0]
    assert isinstance(info.value.__cause__, pydantic.ValidationError)


def test_several_problems_in_one_message() -> None:
    t = table()
    t["axes"]["x"].update(scale=0, unit="inch")
    with pytest.raises(DriverConfigError) as info:
        DriversConfig.from_mapping(t)
    assert " (and 1 more: drivers.axes.x." in str(info.value)
