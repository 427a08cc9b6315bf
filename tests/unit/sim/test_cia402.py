"""CiA 402 drive: object dictionary/EDS, state machine, profile position, homing, PDOs, EMCY.

In-process: the drive and a canopen master share a CanHub; machine time is a ManualClock, and
so is the wall clock the heartbeat consumer counts in.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import canopen
import pytest
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.protocol import cia402
from sim.can_bus import CanHub, HubBus
from sim.cia402_drive import Cia402Drive
from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.motion import Axis, AxisConfig, move_time

NODE = 3
SCALE = 10000.0


@dataclass
class Rig:
    clock: ManualClock
    faults: FaultBoard
    drive: Cia402Drive
    master: canopen.RemoteNode
    network: canopen.Network
    frames: dict[int, list[bytes]]
    lock: threading.Lock
    wall: ManualClock

    def received(self, cob_id: int) -> list[bytes]:
        with self.lock:
            return list(self.frames.get(cob_id, []))

    def wait_for(self, cob_id: int, count: int, timeout: float = 1.0) -> list[bytes]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            got = self.received(cob_id)
            if len(got) >= count:
                return got
            time.sleep(0.002)
        return self.received(cob_id)

    def cw(self, value: int) -> None:
        self.master.sdo[0x6040].raw = value

    def sw(self) -> int:
        return int(self.master.sdo[0x6041].raw)

    def enable(self) -> None:
        for value in (0x06, 0x07, 0x0F):
            self.cw(value)


@pytest.fixture
def rig() -> Iterator[Rig]:
    clock = ManualClock()
    faults = FaultBoard(clock=clock.now)
    hub = CanHub(faults)
    drive_net = canopen.Network(HubBus(hub))
    drive_net.NOTIFIER_CYCLE = 0.05
    drive_net.connect()
    axis = Axis(AxisConfig(name="z", soft_min=-10.0, soft_max=0.0, hard_min=-11.0,
                           hard_max=0.5, max_speed=100.0, max_accel=2000.0,
                           quick_stop_decel=4000.0, home_speed=20.0, home_accel=500.0,
                           home_latch=0.1, start=-3.0), clock)
    wall = ManualClock(1000.0)
    drive = Cia402Drive(axis, faults, "z", NODE, SCALE, drive_net, wall=wall.now)
    master_net = canopen.Network(HubBus(hub))
    master_net.NOTIFIER_CYCLE = 0.05
    master_net.connect()
    frames: dict[int, list[bytes]] = {}
    lock = threading.Lock()

    def record(can_id: int, data: bytearray, timestamp: float) -> None:
        with lock:
            frames.setdefault(can_id, []).append(bytes(data))

    for cob in (0x700 + NODE, 0x80 + NODE, 0x180 + NODE, 0x280 + NODE):
        master_net.subscribe(cob, record)
    master = canopen.RemoteNode(NODE, str(cia402.EDS_PATH))
    master_net.add_node(master)
    master.sdo.RESPONSE_TIMEOUT = 0.3
    master.sdo.MAX_RETRIES = 1  # 1 = one attempt (0 would retry forever)
    drive.start()
    try:
        yield Rig(clock, faults, drive, master, master_net, frames, lock, wall)
    finally:
        master_net.disconnect()
        drive.close()
        drive_net.disconnect()


def _state(sw: int) -> str:
    for name, (mask, value) in (("SWITCH ON DISABLED", (0x4F, 0x40)),
                                ("READY TO SWITCH ON", (0x6F, 0x21)),
                                ("SWITCHED ON", (0x6F, 0x23)),
                                ("OPERATION ENABLED", (0x6F, 0x27)),
                                ("QUICK STOP ACTIVE", (0x6F, 0x07)),
                                ("FAULT", (0x4F, 0x08))):
        if sw & mask == value:
            return name
    return "UNKNOWN"


# --- object dictionary ------------------------------------------------------------------------
def test_committed_eds_is_the_exported_dictionary(tmp_path: Path) -> None:
    fresh = cia402.export_eds(tmp_path / "cia402_axis.eds")
    assert fresh.read_text() == cia402.EDS_PATH.read_text()


def test_eds_loads_with_node_relative_cob_ids() -> None:
    od = canopen.import_od(str(cia402.EDS_PATH), 5)
    device_type = od.get_variable(0x1000)
    assert device_type is not None and device_type.default == 0x00020192
    expected = {(0x1800, 1): 0x185, (0x1400, 1): 0x205, (0x1A00, 1): (0x6041 << 16) | 16,
                (0x1600, 2): (0x607A << 16) | 32}
    for (index, sub), value in expected.items():
        var = od.get_variable(index, sub)
        assert var is not None and var.default == value, hex(index)
    for entry in cia402.entries():
        var = od.get_variable(entry.index, entry.subindex)
        assert var is not None and var.data_type == entry.data_type, hex(entry.index)


# --- state machine --------------------------------------------------------------------------
def test_boot_up_and_state_machine(rig: Rig) -> None:
    assert rig.wait_for(0x700 + NODE, 1) == [b"\x00"]
    assert _state(rig.sw()) == "SWITCH ON DISABLED"
    rig.cw(0x06)
    assert _state(rig.sw()) == "READY TO SWITCH ON"
    rig.cw(0x07)
    assert _state(rig.sw()) == "SWITCHED ON"
    rig.cw(0x0F)
    assert _state(rig.sw()) == "OPERATION ENABLED"
    rig.cw(0x02)
    assert _state(rig.sw()) == "QUICK STOP ACTIVE"
    rig.cw(0x0F)
    assert _state(rig.sw()) == "OPERATION ENABLED"
    assert rig.drive.axis.enabled
    rig.cw(0x02)
    rig.cw(0x00)  # quick stop active -> disable voltage
    assert _state(rig.sw()) == "SWITCH ON DISABLED"
    assert not rig.drive.axis.enabled
    assert rig.master.sdo[0x6502].raw == 0x21


def test_homing_attained_only_after_the_search(rig: Rig) -> None:
    rig.enable()
    rig.master.sdo[0x6060].raw = 6
    assert rig.master.sdo[0x6061].raw == 6
    sw = rig.sw()
    assert sw & 0x3400 == 0x0000  # not started: nothing set yet
    assert rig.master.sdo[0x6064].raw == 0  # counter 0 at power-up (physical -3)
    rig.cw(0x1F)
    assert rig.sw() & 0x3400 == 0x0000  # in progress
    rig.clock.advance(move_time(3.0, 20.0, 500.0, 500.0) + 0.05)
    assert rig.sw() & 0x3400 == 0x0000  # still latching onto the switch
    rig.clock.advance(0.1)
    assert rig.sw() & 0x3400 == 0x1400  # attained + target reached
    assert rig.drive.axis.position(rig.clock.now()) == 0.0


def _home(rig: Rig) -> None:
    rig.enable()
    rig.master.sdo[0x6060].raw = 6
    rig.cw(0x1F)
    rig.clock.advance(2.0)
    rig.cw(0x0F)
    rig.master.sdo[0x6060].raw = 1


def test_profile_position_set_point_handshake(rig: Rig) -> None:
    _home(rig)
    rig.master.sdo[0x6081].raw = 500_000  # 50 mm/s
    rig.master.sdo[0x607A].raw = -80_000
    rig.cw(0x1F)
    sw = rig.sw()
    assert sw & cia402.SW_SET_POINT_ACK and not sw & cia402.SW_TARGET_REACHED
    rig.cw(0x0F)
    assert not rig.sw() & cia402.SW_SET_POINT_ACK
    rig.clock.advance(move_time(8.0, 50.0, 500.0, 500.0) + 1e-6)
    assert rig.sw() & cia402.SW_TARGET_REACHED
    assert rig.master.sdo[0x6064].raw == -80_000


def test_buffered_and_immediate_set_points(rig: Rig) -> None:
    _home(rig)
    rig.master.sdo[0x607A].raw = -20_000
    rig.cw(0x1F)
    rig.cw(0x0F)
    rig.master.sdo[0x607A].raw = -40_000
    rig.cw(0x1F)  # single set-point, buffered behind the running move
    rig.cw(0x0F)
    rig.clock.advance(2.0)
    rig.sw()
    rig.clock.advance(2.0)
    assert rig.master.sdo[0x6064].raw == -40_000
    rig.master.sdo[0x607A].raw = 10_000  # relative, change immediately
    rig.cw(0x7F)
    rig.cw(0x0F)
    rig.clock.advance(2.0)
    assert rig.master.sdo[0x6064].raw == -30_000


def test_target_outside_software_limits_is_clamped(rig: Rig) -> None:
    _home(rig)
    rig.master.sdo[0x607A].raw = -150_000
    rig.cw(0x1F)
    rig.cw(0x0F)
    rig.clock.advance(3.0)
    sw = rig.sw()
    assert sw & cia402.SW_INTERNAL_LIMIT and sw & cia402.SW_TARGET_REACHED
    assert rig.master.sdo[0x6064].raw == -100_000


def test_sdo_aborts_for_bad_values(rig: Rig) -> None:
    with pytest.raises(SdoAbortedError) as err:
        rig.master.sdo[0x6060].raw = 3
    assert err.value.code == 0x06090030
    with pytest.raises(SdoAbortedError) as err:
        rig.master.sdo[0x6081].raw = 0
    assert err.value.code == 0x06090032
    with pytest.raises(SdoAbortedError):
        rig.master.sdo[0x6041].raw = 1  # read-only


# --- PDOs, EMCY, faults ---------------------------------------------------------------------
def _sync(rig: Rig, n: int = 1) -> None:
    for _ in range(n):
        rig.network.send_message(0x80, b"")


def test_tpdos_on_sync_only_when_operational(rig: Rig) -> None:
    _sync(rig, 2)
    time.sleep(0.05)
    assert rig.received(0x180 + NODE) == []
    rig.network.send_message(0, bytes([1, NODE]))  # NMT start
    _sync(rig, 3)
    frames = rig.wait_for(0x180 + NODE, 3)
    assert len(frames) == 3
    sw, pos = struct.unpack("<Hi", frames[-1])
    assert _state(sw) == "SWITCH ON DISABLED" and pos == 0
    mode, vel = struct.unpack("<bi", rig.wait_for(0x280 + NODE, 3)[-1])
    assert (mode, vel) == (1, 0)


def test_rpdo_applies_target_before_controlword(rig: Rig) -> None:
    _home(rig)
    rig.network.send_message(0, bytes([1, NODE]))
    rig.network.send_message(0x200 + NODE, struct.pack("<Hi", 0x1F, -50_000))
    deadline = time.monotonic() + 1.0
    while not rig.drive.axis.is_moving(rig.clock.now()) and time.monotonic() < deadline:
        time.sleep(0.002)
    rig.network.send_message(0x200 + NODE, struct.pack("<Hi", 0x0F, -50_000))
    rig.clock.advance(2.0)
    _sync(rig)
    sw, pos = struct.unpack("<Hi", rig.wait_for(0x180 + NODE, 1)[-1])
    assert pos == -50_000 and sw & cia402.SW_TARGET_REACHED


def test_alarm_enters_fault_with_emcy_and_reset_clears_it(rig: Rig) -> None:
    rig.enable()
    rig.faults.apply({"kind": "drive_alarm", "axis": "z", "code": 0x10})
    rig.drive.poll()
    assert _state(rig.sw()) == "FAULT"
    emcy = rig.wait_for(0x80 + NODE, 1)
    code, register, data = struct.unpack("<HB5s", emcy[0])
    assert (code, register, data[0]) == (0x8611, 0x01, 0x10)
    assert rig.master.sdo[0x603F].raw == 0x8611
    rig.cw(0x00)
    rig.cw(0x80)
    assert _state(rig.sw()) == "SWITCH ON DISABLED"
    assert struct.unpack("<HB5s", rig.wait_for(0x80 + NODE, 2)[1])[0] == 0
    assert rig.master.sdo[0x603F].raw == 0


def test_estop_faults_the_drive_until_released(rig: Rig) -> None:
    rig.enable()
    rig.faults.apply({"kind": "estop", "on": True})
    rig.drive.poll()
    assert _state(rig.sw()) == "FAULT"
    assert struct.unpack("<HB5s", rig.wait_for(0x80 + NODE, 1)[0])[0] == 0x9000
    rig.cw(0x00)
    rig.cw(0x80)
    assert _state(rig.sw()) == "FAULT"
    rig.faults.apply({"kind": "estop", "on": False})
    rig.cw(0x00)
    rig.cw(0x80)
    assert _state(rig.sw()) == "SWITCH ON DISABLED"


def test_silent_drive_answers_nothing(rig: Rig) -> None:
    rig.faults.apply({"kind": "drive_silent", "axis": "z", "seconds": 5.0})
    with pytest.raises(SdoCommunicationError):
        rig.master.sdo[0x6041].raw  # noqa: B018
    rig.clock.advance(5.1)
    assert _state(rig.sw()) == "SWITCH ON DISABLED"


def test_heartbeat_when_configured(rig: Rig) -> None:
    rig.master.sdo[0x1017].raw = 10  # ms
    deadline = time.monotonic() + 1.0
    while len(rig.received(0x700 + NODE)) < 3 and time.monotonic() < deadline:
        rig.drive.poll()
        rig.wall.advance(0.01)
        time.sleep(0.005)
    beats = rig.received(0x700 + NODE)
    assert len(beats) >= 3 and beats[-1] == bytes([127])


def test_heartbeat_producer_counts_in_the_injected_wall_clock(rig: Rig) -> None:
    rig.master.sdo[0x1017].raw = 10  # ms
    rig.drive.poll()
    sent = len(rig.wait_for(0x700 + NODE, 2))  # boot-up and the first beat
    rig.wall.advance(0.005)
    rig.drive.poll()
    time.sleep(0.02)
    assert len(rig.received(0x700 + NODE)) == sent  # 5 ms: not due
    rig.wall.advance(0.006)
    rig.drive.poll()
    assert len(rig.wait_for(0x700 + NODE, sent + 1)) == sent + 1


# --- heartbeat consumer (0x1016) ----------------------------------------------------------------
MASTER = 1


def _beat(rig: Rig, state: int = 5) -> None:
    """One heartbeat of the master, waited for until the drive has taken it."""
    before = rig.drive.heartbeat_watch.kicks_since_trip
    rig.network.send_message(0x700 + MASTER, bytes([state]))
    deadline = time.monotonic() + 1.0
    while rig.drive.heartbeat_watch.kicks_since_trip == before:
        assert time.monotonic() < deadline, "the drive never took the heartbeat"
        time.sleep(0.001)


def _moving_z(rig: Rig) -> None:
    _home(rig)
    rig.master.sdo[0x6081].raw = 1_000_000  # 100 mm/s
    rig.master.sdo[0x607A].raw = -100_000
    rig.cw(0x3F)
    rig.cw(0x0F)
    rig.clock.advance(0.04)


def test_consumer_heartbeat_object_and_bad_values(rig: Rig) -> None:
    assert rig.master.sdo[0x1016][0].raw == 1
    assert rig.master.sdo[0x1016][1].raw == 0
    value = cia402.consumer_heartbeat(MASTER, 100)
    rig.master.sdo[0x1016][1].raw = value
    assert rig.master.sdo[0x1016][1].raw == value == 0x0001_0064
    assert cia402.split_consumer_heartbeat(value) == (MASTER, 100)
    with pytest.raises(SdoAbortedError) as err:
        rig.master.sdo[0x1016][1].raw = 100  # producer node id 0
    assert err.value.code == 0x06090030
    with pytest.raises(ValueError, match="producer"):
        cia402.consumer_heartbeat(0, 100)
    with pytest.raises(ValueError, match="65535"):
        cia402.consumer_heartbeat(1, 70_000)


def test_no_monitoring_before_the_first_heartbeat(rig: Rig) -> None:
    rig.enable()
    rig.master.sdo[0x1016][1].raw = cia402.consumer_heartbeat(MASTER, 100)
    rig.network.send_message(0x700 + MASTER, bytes([0]))  # a boot-up is not a heartbeat
    rig.wall.advance(10.0)
    time.sleep(0.02)
    rig.drive.check_watchdog()
    assert _state(rig.sw()) == "OPERATION ENABLED"
    assert not rig.drive.heartbeat_watch.monitoring


def test_heartbeats_keep_the_drive_running_and_silence_faults_it(rig: Rig) -> None:
    _moving_z(rig)
    rig.master.sdo[0x1016][1].raw = cia402.consumer_heartbeat(MASTER, 100)
    for _ in range(10):
        _beat(rig)
        rig.wall.advance(0.09)
        rig.drive.check_watchdog()
    assert _state(rig.sw()) == "OPERATION ENABLED"
    assert rig.drive.axis.is_moving(rig.clock.now())
    rig.wall.advance(0.009)  # 99 ms since the last beat
    rig.drive.check_watchdog()
    assert _state(rig.sw()) == "OPERATION ENABLED"
    rig.wall.advance(0.002)  # 101 ms
    t_trip = rig.clock.now()
    v = rig.drive.axis.velocity(t_trip)
    rig.drive.check_watchdog()
    assert _state(rig.sw()) == "FAULT"
    code, register, data = struct.unpack("<HB5s", rig.wait_for(0x80 + NODE, 1)[0])
    assert (code, register, data[0]) == (0x8130, 0x01, 0x85)
    assert rig.master.sdo[0x603F].raw == 0x8130 == cia402.EMCY_HEARTBEAT
    stop = [e for e in rig.drive.axis.motion_log() if e["event"] == "stop"]
    assert [(e["kind"], e["t"]) for e in stop] == [("watchdog", t_trip)]
    assert "node 1" in stop[0]["detail"]
    rig.clock.advance(abs(v) / 4000.0 + 1e-6)  # the axis's quick-stop deceleration
    rest = rig.drive.axis.motion_log()[-1]
    assert rest["event"] == "rest"
    assert rest["t"] == pytest.approx(t_trip + abs(v) / 4000.0)


def test_fault_reset_only_after_heartbeats_resume(rig: Rig) -> None:
    rig.enable()
    rig.master.sdo[0x1016][1].raw = cia402.consumer_heartbeat(MASTER, 50)
    _beat(rig)
    rig.wall.advance(0.06)
    rig.drive.check_watchdog()
    assert _state(rig.sw()) == "FAULT"
    rig.cw(0x00)
    rig.cw(0x80)
    assert _state(rig.sw()) == "FAULT"  # the master is still silent
    _beat(rig)
    rig.cw(0x00)
    rig.cw(0x80)
    assert _state(rig.sw()) == "SWITCH ON DISABLED"
    assert rig.master.sdo[0x603F].raw == 0
    assert struct.unpack("<HB5s", rig.wait_for(0x80 + NODE, 2)[1])[0] == 0  # error reset
    rig.wall.advance(0.06)  # monitoring restarted at that beat
    rig.drive.check_watchdog()
    assert _state(rig.sw()) == "FAULT"


def test_writing_zero_switches_monitoring_off(rig: Rig) -> None:
    rig.enable()
    rig.master.sdo[0x1016][1].raw = cia402.consumer_heartbeat(MASTER, 50)
    _beat(rig)
    assert rig.drive.heartbeat_watch.monitoring
    rig.master.sdo[0x1016][1].raw = 0
    rig.wall.advance(60.0)
    rig.drive.check_watchdog()
    assert _state(rig.sw()) == "OPERATION ENABLED"
    assert not rig.drive.heartbeat_watch.monitoring
