"""Fail-safe drivers against ``chipcell-sim`` over the real wires: a quick stop from a second
thread stops an axis another thread waits on (Modbus TCP, RTU, CANopen on the socketcand hub and
SLCAN); the controller's CANopen heartbeat on the bus (an independent python-can client
listening); the consumer time in 0x1016:01; a silent controller faults the drive with 0x8130;
the AZ comm_timeout written and the keep-alive holding an idle station out of alarm; make_safe
leaving Z at the height and the vacuum as it was. The drive side of the watchdogs runs in wall
time, so these waits are real."""

from __future__ import annotations

import itertools
import statistics
import threading
import time
from collections.abc import Iterator
from typing import Any

import can
import pytest

from controller.demo.ready import MACHINE_AXES, SIM_WATCHDOG_S, sim_drivers
from drivers.axis import Axis
from drivers.canopen_axis import CanopenAxis
from drivers.errors import DriveAlarm, MotionCancelled
from drivers.protocol.az_map import ALARM_COMM_TIMEOUT
from drivers.protocol.cia402 import EMCY_HEARTBEAT
from drivers.station import Station
from tests.support.simproc import SimProcess
from tests.unit.drivers.sim_axes import can_network, sim_axis

MASTER_HEARTBEAT = 0x700 + 127


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    with SimProcess("--time-scale", "10") as proc:
        yield proc


def sim_axes(sim: SimProcess) -> dict[str, Any]:
    axes: dict[str, Any] = sim.control({"cmd": "status"})["axes"]
    return axes


def stop_kinds(sim: SimProcess, name: str, since: float) -> list[str]:
    log = sim.control({"cmd": "motion_log", "axis": name, "since": since})["axes"][name]
    return [e["kind"] for e in log if e["event"] == "stop"]


def listener(sim: SimProcess) -> can.BusABC:
    """An independent python-can client on the sim's socketcand hub."""
    sc = sim.ready["can"]["socketcand"]
    return can.Bus(interface="socketcand", channel=sc["channel"], host=sc["host"],
                   port=sc["port"], tcp_tune=True)


# --- stops from another thread ---------------------------------------------------------------
STOP_BACKENDS = (("modbus-tcp", "x"), ("modbus-rtu", "y"), ("canopen-socketcand", "z"),
                 ("canopen-slcan", "theta"))


@pytest.mark.parametrize(("backend", "name"), STOP_BACKENDS,
                         ids=[f"{b}-{n}" for b, n in STOP_BACKENDS])
def test_quick_stop_from_another_thread_stops_a_waited_on_axis(sim: SimProcess, backend: str,
                                                                name: str) -> None:
    m = MACHINE_AXES[name]
    lo, hi = float(m["min"]), float(m["max"])
    with sim_axis(sim.ready, backend, name) as axis:
        axis.enable()
        axis.home(10.0)
        start, far = lo + 0.1 * (hi - lo), lo + 0.9 * (hi - lo)
        axis.move_to(start)
        axis.wait_in_position(5.0)
        since = sim.control({"cmd": "time"})["t"]
        axis.move_to(far, velocity=(hi - lo) / 20.0)  # 20 s machine, 2 s real for the travel
        cancel = threading.Event()
        outcome: list[BaseException | None] = []

        def wait() -> None:
            try:
                axis.wait_in_position(30.0, cancel)
                outcome.append(None)
            except BaseException as exc:  # handed to the assertions
                outcome.append(exc)

        waiter = threading.Thread(target=wait, name="cycle-waiter")
        waiter.start()
        time.sleep(0.2)  # the waiter is polling the drive now
        assert axis.status.moving
        t0 = time.monotonic()
        cancel.set()  # what the controller's state listener does: cancel, then stop
        axis.quick_stop()
        stop_call = time.monotonic() - t0
        waiter.join(5.0)
        assert not waiter.is_alive()
        assert isinstance(outcome[0], MotionCancelled) and outcome[0].axis == name
        axis.wait_in_position(2.0)  # at rest after the stop
        where = axis.position
        assert start < where < far
        truth = sim_axes(sim)[name]
        assert not truth["moving"] and truth["position"] == pytest.approx(where, abs=2e-3)
        assert stop_kinds(sim, name, since)[-1:] in (["quick_stop"], ["stop"])
        assert stop_call < 0.1, f"quick_stop() took {stop_call * 1000:.1f} ms"
        axis.move_to(start)  # the axis moves again after the quick stop
        axis.wait_in_position(5.0)
        assert axis.position == pytest.approx(start, abs=axis.tolerance)


# --- CANopen heartbeat and consumer ----------------------------------------------------------
def test_controller_heartbeat_is_on_the_bus_at_its_period(sim: SimProcess) -> None:
    bus = listener(sim)
    try:
        net = can_network(sim.ready, "socketcand")
        net.heartbeat_s = 0.05
        net.open()
        stamps: list[float] = []
        try:
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:
                msg = bus.recv(0.1)
                if msg is not None and msg.arbitration_id == MASTER_HEARTBEAT:
                    assert bytes(msg.data) == b"\x05"  # NMT operational
                    stamps.append(time.monotonic())
        finally:
            net.close()
            closed_at = time.time()  # the hub stamps frames with wall time
        gaps = [b - a for a, b in itertools.pairwise(stamps)]
        assert len(stamps) >= 20
        assert statistics.median(gaps) == pytest.approx(0.05, rel=0.2)
        late = []
        deadline = time.monotonic() + 0.4
        while time.monotonic() < deadline:  # closed: no more heartbeats
            msg = bus.recv(0.05)
            if msg is not None and msg.arbitration_id == MASTER_HEARTBEAT \
                    and msg.timestamp > closed_at + 0.01:
                late.append(msg)
        assert late == []
    finally:
        bus.shutdown()


def test_consumer_time_lands_in_0x1016_and_a_polite_close_clears_it(sim: SimProcess) -> None:
    with sim_axis(sim.ready, "canopen-socketcand", "theta", watchdog_s=0.5) as axis:
        assert axis.consumer_heartbeat_time() == (127, 500)  # type: ignore[attr-defined]
        time.sleep(1.0)  # twice the watchdog: the heartbeat keeps the drive out of fault
        watch = sim_axes(sim)["theta"]["heartbeat_consumer"]
        assert watch["producer"] == 127 and watch["time_s"] == pytest.approx(0.5)
        assert watch["monitoring"] and not watch["tripped"]
        assert axis.status.alarm_code == 0
    watch = sim_axes(sim)["theta"]["heartbeat_consumer"]
    assert watch["time_s"] == 0 and not watch["monitoring"]


def test_a_silent_controller_faults_the_drive_with_0x8130(sim: SimProcess) -> None:
    with sim_axis(sim.ready, "canopen-socketcand", "z", watchdog_s=0.3) as axis:
        axis.enable()
        axis.home(10.0)
        since = sim.control({"cmd": "time"})["t"]
        axis.move_to(-9.0, velocity=1.0)  # 9 s machine: still moving when the master dies
        network = axis.network  # type: ignore[attr-defined]
        t0 = time.monotonic()
        network.stop_heartbeat()  # the controller hangs: SYNC and SDO go on, no heartbeat
        with pytest.raises(DriveAlarm) as info:
            axis.wait_in_position(3.0)
        reaction = time.monotonic() - t0
        assert info.value.code == EMCY_HEARTBEAT and "heartbeat lost" in str(info.value)
        assert reaction < 0.3 + 0.3, f"drive faulted {reaction:.2f} s after the last heartbeat"
        assert "watchdog" in stop_kinds(sim, "z", since)
        assert not sim_axes(sim)["z"]["moving"]
        network.start_heartbeat()
        axis.reset_alarm()
        assert axis.status.alarm_code == 0


def test_a_killed_bus_faults_the_drive_without_a_polite_close(sim: SimProcess) -> None:
    net = can_network(sim.ready, "socketcand")
    m = MACHINE_AXES["theta"]
    axis = CanopenAxis("theta", net.open(), sim.ready["can"]["nodes"]["theta"],
                       eds=sim.ready["can"]["eds"], unit=m["unit"], scale=m["scale"],
                       default_velocity=m["v"], default_accel=m["a"], watchdog_s=0.3)
    try:
        axis.connect()
        deadline = time.monotonic() + 2.0  # CiA 301: monitoring starts at the next heartbeat
        while not sim_axes(sim)["theta"]["heartbeat_consumer"]["monitoring"]:
            assert time.monotonic() < deadline, "the drive never started monitoring"
            time.sleep(0.02)
    finally:
        net.close()  # the controller's bus is gone; the axis was never closed politely
    deadline = time.monotonic() + 2.0
    while sim_axes(sim)["theta"]["alarm"] != ALARM_COMM_TIMEOUT:
        assert time.monotonic() < deadline, "the drive did not notice the silent controller"
        time.sleep(0.05)
    with sim_axis(sim.ready, "canopen-socketcand", "theta") as again:
        with pytest.raises(DriveAlarm, match="heartbeat lost"):
            again.wait_in_position(1.0)
        again.reset_alarm()
        assert again.status.alarm_code == 0


# --- Modbus comm_timeout and keep-alive, make_safe on a whole station --------------------------
@pytest.fixture
def station(sim: SimProcess) -> Iterator[Station]:
    st = Station.connect(sim_drivers(sim.ready))
    try:
        yield st
    finally:
        st.close()


def test_comm_timeout_written_and_the_keep_alive_holds_an_idle_station(
        sim: SimProcess, station: Station) -> None:
    axes = sim_axes(sim)
    for name in ("x", "y"):
        assert axes[name]["comm_timeout_s"] == pytest.approx(SIM_WATCHDOG_S)
    time.sleep(3.0)  # nobody polls: only the keep-alive and the heartbeat talk to the drives
    status = sim.control({"cmd": "status"})
    alarms = {name: a["alarm"] for name, a in status["axes"].items()}
    assert alarms == dict.fromkeys(alarms, 0), f"fault log: {status.get('fault_log')}"
    for keeper in station.keep_alives:
        keeper.stop()
    time.sleep(2 * SIM_WATCHDOG_S)
    status = station.axes["x"].status
    assert status.alarm_code == ALARM_COMM_TIMEOUT
    assert status.alarm_text == "RS-485 communication timeout"
    for name in ("x", "y"):
        station.axes[name].reset_alarm()


def test_make_safe_leaves_z_at_the_height_and_the_vacuum_as_it_was(
        sim: SimProcess, station: Station) -> None:
    for axis in station.axes.values():  # independent of what the tests before left behind
        if axis.status.alarm_code:
            axis.reset_alarm()
    station.enable_all()
    station.home_all(10.0)
    station.io.set_vacuum(True)
    z: Axis = station.axes["z"]
    z.move_to(-6.0, velocity=2.0)  # 3 s machine: moving down when the controller exits
    station.axes["theta"].move_to(170.0, velocity=20.0)
    time.sleep(0.1)
    lines = station.make_safe(-0.5)
    assert lines[:1] == ["z: quick stop"] and lines[-1] == "z: raised to -0.5 mm", lines
    assert {"x: quick stop", "y: quick stop", "theta: quick stop"} <= set(lines)
    axes = sim_axes(sim)
    assert axes["z"]["position"] == pytest.approx(-0.5, abs=2e-3)
    assert not any(a["moving"] for a in axes.values())
    assert station.io.status().vacuum, "a held die stays held"
    station.io.set_vacuum(False)
