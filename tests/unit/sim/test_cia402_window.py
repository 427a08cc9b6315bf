"""CiA 402 target reached (statusword bit 10) with the position window 0x6067 and window
time 0x6068, on an axis that rings after its move (manual clock, SDO over the hub)."""

from __future__ import annotations

from collections.abc import Iterator

import canopen
import pytest

from drivers.protocol import cia402
from sim.can_bus import CanHub, HubBus
from sim.cia402_drive import Cia402Drive
from sim.clock import ManualClock
from sim.faults import FaultBoard
from sim.motion import Axis, AxisConfig
from sim.physics.axis import AxisPhysicsConfig

NODE = 5
SCALE = 10000.0
RING = AxisPhysicsConfig(excitation=0.3, frequency_hz=40.0, damping_ratio=0.05)


@pytest.fixture
def rig() -> Iterator[tuple[ManualClock, Axis, canopen.RemoteNode]]:
    clock = ManualClock()
    faults = FaultBoard(clock=clock.now)
    hub = CanHub(faults)
    drive_net = canopen.Network(HubBus(hub))
    drive_net.NOTIFIER_CYCLE = 0.05
    drive_net.connect()
    axis = Axis(AxisConfig(name="z", soft_min=-10.0, soft_max=0.0, hard_min=-11.0,
                           hard_max=0.5, max_speed=100.0, max_accel=2000.0,
                           quick_stop_decel=4000.0, start=-1.0, in_position_window=0.001,
                           in_position_time=0.005), clock, RING)
    drive = Cia402Drive(axis, faults, "z", NODE, SCALE, drive_net)
    master_net = canopen.Network(HubBus(hub))
    master_net.NOTIFIER_CYCLE = 0.05
    master_net.connect()
    master = canopen.RemoteNode(NODE, str(cia402.EDS_PATH))
    master_net.add_node(master)
    master.sdo.RESPONSE_TIMEOUT = 1.0  # real time: a loaded 2-core machine answers late
    master.sdo.MAX_RETRIES = 1
    drive.start()
    try:
        yield clock, axis, master
    finally:
        master_net.disconnect()
        drive.close()
        drive_net.disconnect()


def _move(master: canopen.RemoteNode, target_mm: float) -> None:
    for value in (0x06, 0x07, 0x0F):
        master.sdo[0x6040].raw = value
    master.sdo[0x607A].raw = round(target_mm * SCALE)
    master.sdo[0x6081].raw = round(100.0 * SCALE)
    master.sdo[0x6083].raw = round(2000.0 * SCALE)
    master.sdo[0x6084].raw = round(2000.0 * SCALE)
    master.sdo[0x6040].raw = 0x1F  # new set-point (rising bit 4)
    master.sdo[0x6040].raw = 0x0F


def _reached(master: canopen.RemoteNode) -> bool:
    return bool(int(master.sdo[0x6041].raw) & cia402.SW_TARGET_REACHED)


def test_position_window_objects_start_at_the_axis_config(rig: tuple) -> None:
    _, axis, master = rig
    assert int(master.sdo[0x6067].raw) == 10  # 1 um in counts
    assert int(master.sdo[0x6068].raw) == 5  # ms
    assert axis.in_position_window == (0.001, 0.005)


def test_target_reached_only_inside_the_window_for_the_window_time(rig: tuple) -> None:
    clock, axis, master = rig
    _move(master, -6.0)
    end = axis._actual.t_end
    clock.advance(end - clock.now() + 0.002)
    assert not _reached(master)  # ringing, several um
    settled = None
    for _ in range(400):
        clock.advance(0.002)
        if _reached(master):
            settled = clock.now() - end
            break
    assert settled is not None and 0.02 < settled < 0.4
    # the same moment with a window wide enough for the ringing: reached at once
    _move(master, -3.0)
    end = axis._actual.t_end
    master.sdo[0x6067].raw = 500  # 50 um
    master.sdo[0x6068].raw = 0
    clock.advance(end - clock.now() + 0.002)
    assert _reached(master)
    assert axis.in_position_window == (0.05, 0.0)
