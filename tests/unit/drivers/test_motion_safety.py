"""Motion safety: refused moves raise a typed error and put nothing on the wire."""

from __future__ import annotations

import pytest

from drivers.axis import move_together
from drivers.errors import InterlockViolation, LimitViolation, NotHomed
from drivers.modbus_axis import ModbusAxis
from drivers.protocol.az_map import OUTPUT_HOME_END, OUTPUT_IN_POS, OUTPUT_READY
from drivers.safety import AxisLimits, MotionGuard
from tests.unit.drivers.fakes import MemoryAxis, RecordingLink

LIMITS = {
    "x": AxisLimits(0.0, 300.0, 400.0, 4000.0),
    "y": AxisLimits(0.0, 200.0, 400.0, 4000.0),
    "z": AxisLimits(-10.0, 0.0, 100.0, 2000.0),
}


def station(homed: bool = True) -> tuple[MotionGuard, RecordingLink, MemoryAxis]:
    link = RecordingLink()
    for dev in (1, 2):
        link.set32(dev, 0x7E, OUTPUT_READY | OUTPUT_IN_POS | (OUTPUT_HOME_END if homed else 0))
        link.set32(dev, 0xCC, 100_0000)  # 100 mm
    guard = MotionGuard(LIMITS, z_safe=-1.0, xy_window=0.05)
    for name, dev in (("x", 1), ("y", 2)):
        guard.wrap(ModbusAxis(name, link, dev, unit="mm", scale=10000, default_velocity=200.0,
                              default_accel=2000.0))
    z = MemoryAxis("z", homed=homed)
    guard.wrap(z)
    guard.sync()
    link.requests.clear()
    return guard, link, z


def test_move_past_soft_limit_is_refused_and_sends_nothing() -> None:
    guard, link, _ = station()
    with pytest.raises(LimitViolation) as info:
        guard.axes["x"].move_to(300.5)
    assert info.value.axis == "x" and info.value.limits == (0.0, 300.0)
    assert isinstance(info.value, ValueError)
    with pytest.raises(LimitViolation):
        guard.axes["y"].move_to(float("nan"))
    assert link.requests == []


def test_move_before_homing_is_refused_and_sends_nothing() -> None:
    guard, link, z = station(homed=False)
    with pytest.raises(NotHomed) as info:
        guard.axes["x"].move_to(10.0)
    assert info.value.axis == "x"
    with pytest.raises(NotHomed):
        guard.axes["z"].move_to(-2.0)
    assert link.requests == [] and z.calls == []


def test_homing_through_the_guard_allows_moves() -> None:
    guard, link, _ = station(homed=False)
    link.set32(1, 0x7E, OUTPUT_READY | OUTPUT_IN_POS | OUTPUT_HOME_END)  # drive homes at once
    guard.axes["x"].home(timeout=1.0)
    link.requests.clear()
    guard.axes["x"].move_to(10.0)
    assert [r[0] for r in link.requests_to(1)] == ["write"]


def test_xy_move_with_z_down_is_refused_and_sends_nothing() -> None:
    guard, link, _z = station()
    guard.axes["x"].move_to(100.0)
    guard.axes["z"].move_to(-8.0)  # z down over x=100
    link.requests.clear()
    with pytest.raises(InterlockViolation) as info:
        guard.axes["x"].move_to(101.0)
    assert info.value.axis == "x"
    with pytest.raises(InterlockViolation):
        move_together({guard.axes["x"]: 100.0, guard.axes["y"]: 150.0})
    assert link.requests == []
    # a small correction inside the window is allowed
    guard.axes["x"].move_to(100.03)
    assert [r[0] for r in link.requests_to(1)] == ["write"]
    # once z is up again, x may go anywhere
    guard.axes["z"].move_to(0.0)
    guard.axes["x"].move_to(250.0)


def test_z_actually_below_safe_height_blocks_xy_even_without_a_command() -> None:
    guard, link, z = station()
    z.counts = z.to_counts(-5.0)  # found down (e.g. after a restart)
    with pytest.raises(InterlockViolation):
        guard.axes["y"].move_to(10.0)
    assert link.requests_to(2) == []


def test_z_down_together_with_an_xy_move_is_refused_before_anything_is_sent() -> None:
    guard, link, z = station()
    guard.axes["x"].move_to(100.0)
    link.requests.clear()
    with pytest.raises(InterlockViolation):
        move_together({guard.axes["x"]: 120.0, guard.axes["z"]: -8.0})
    assert link.requests == [] and [c for c in z.calls if c[0] == "move"] == []


def test_velocity_and_accel_are_clamped_to_the_maxima() -> None:
    guard, link, z = station()
    guard.axes["z"].move_to(-0.5, velocity=1000.0, accel=1e6)
    assert z.calls[-1] == ("move", (-500, 100_000, 2_000_000))  # 100 mm/s, 2000 mm/s^2
    guard.axes["x"].move_to(50.0, velocity=5000.0)
    write = link.requests_to(1)[-1]
    speed = (write[3][6] << 16) | write[3][7]
    assert speed == 400 * 10000


def test_group_move_checks_all_before_sending_any() -> None:
    guard, link, _z = station()
    with pytest.raises(LimitViolation):
        move_together({guard.axes["x"]: 10.0, guard.axes["y"]: 999.0})
    assert link.requests == []
    move_together({guard.axes["x"]: 10.0, guard.axes["y"]: 20.0})
    assert [(r[0], r[1]) for r in link.requests] == [("write", 1), ("write", 2)]


def test_z_may_not_go_down_while_x_is_still_on_its_way() -> None:
    guard, link, z = station()
    link.set32(1, 0x7E, OUTPUT_READY | OUTPUT_HOME_END | (1 << 13))  # MOVE
    guard.axes["x"].move_to(150.0)
    with pytest.raises(InterlockViolation):
        guard.axes["z"].move_to(-8.0)
    link.set32(1, 0x7E, OUTPUT_READY | OUTPUT_HOME_END | OUTPUT_IN_POS)  # at rest, but at 100
    with pytest.raises(InterlockViolation):
        guard.axes["z"].move_to(-8.0)
    assert [c for c in z.calls if c[0] == "move"] == []
    link.set32(1, 0xCC, 150_0000)  # arrived
    guard.axes["z"].move_to(-8.0)
    assert z.calls[-1][0] == "move"
