"""One contract suite for every Axis backend, against ``chipcell-sim`` as a subprocess:
Modbus X and Y over TCP and RTU, CANopen Z and theta over the socketcand hub and SLCAN."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

from controller.demo.ready import MACHINE_AXES
from drivers.axis import Axis, AxisStatus, move_together, wait_all
from tests.support.simproc import SimProcess
from tests.unit.drivers.sim_axes import BACKENDS, sim_axis


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    with SimProcess("--time-scale", "10") as proc:
        yield proc


@pytest.fixture(params=BACKENDS, ids=[f"{b}-{n}" for b, n in BACKENDS])
def axis(request: pytest.FixtureRequest, sim: SimProcess) -> Iterator[Axis]:
    backend, name = request.param
    with sim_axis(sim.ready, backend, name) as ax:
        ax.enable()
        ax.home(timeout=10.0)
        yield ax


def sim_axis_state(sim: SimProcess, name: str) -> dict[str, Any]:
    axes: dict[str, Any] = sim.control({"cmd": "status"})["axes"]
    return dict(axes[name])


def travel(axis: Axis) -> tuple[float, float]:
    m = MACHINE_AXES[axis.name]
    return float(m["min"]), float(m["max"])


def inside(axis: Axis, fraction: float) -> float:
    lo, hi = travel(axis)
    return round(lo + fraction * (hi - lo), 3)


def test_enable_and_home_report_status(axis: Axis, sim: SimProcess) -> None:
    status = axis.status
    assert isinstance(status, AxisStatus)
    assert status.enabled and status.homed and not status.moving and status.alarm_code == 0
    assert axis.position == pytest.approx(0.0, abs=1e-3)
    truth = sim_axis_state(sim, axis.name)
    assert truth["homed"] and truth["position"] == pytest.approx(0.0, abs=1e-3)


def test_move_and_wait_reach_the_target_in_axis_units(axis: Axis, sim: SimProcess) -> None:
    target = inside(axis, 0.3)
    axis.move_to(target)
    axis.wait_in_position(timeout=5.0)
    assert axis.position == pytest.approx(target, abs=axis.tolerance)
    status = axis.status
    assert status.in_position and not status.moving
    assert sim_axis_state(sim, axis.name)["position"] == pytest.approx(target, abs=2e-3)
    second = inside(axis, 0.6)
    axis.move_to(second, velocity=MACHINE_AXES[axis.name]["v"] / 2)
    axis.wait_in_position(timeout=5.0)
    assert axis.position == pytest.approx(second, abs=axis.tolerance)


def test_status_shows_motion_and_stop_ends_it_short_of_the_target(axis: Axis) -> None:
    lo, hi = travel(axis)
    start, far = inside(axis, 0.05), inside(axis, 0.95)
    axis.move_to(start)
    axis.wait_in_position(5.0)
    slow = (hi - lo) / 5.0  # 5 s machine time for the whole travel, 0.5 s real
    axis.move_to(far, velocity=slow)
    assert axis.status.moving
    axis.stop()
    axis.wait_in_position(2.0)  # after a stop: at rest
    assert not axis.status.moving
    where = axis.position
    assert min(start, far) < where < max(start, far)
    axis.move_to(start)
    axis.wait_in_position(5.0)
    assert axis.position == pytest.approx(start, abs=axis.tolerance)


def test_a_new_move_replaces_a_running_one(axis: Axis) -> None:
    axis.move_to(inside(axis, 0.9), velocity=(travel(axis)[1] - travel(axis)[0]) / 5.0)
    target = inside(axis, 0.2)
    axis.move_to(target)
    axis.wait_in_position(5.0)
    assert axis.position == pytest.approx(target, abs=axis.tolerance)


def test_two_backends_move_together_and_wait_all(sim: SimProcess) -> None:
    with sim_axis(sim.ready, "modbus-tcp", "x") as x, \
            sim_axis(sim.ready, "canopen-socketcand", "theta") as theta:
        for ax in (x, theta):
            ax.enable()
            ax.home(10.0)
        move_together({x: 42.0, theta: -30.0})
        wait_all([x, theta], timeout=5.0)
        assert x.position == pytest.approx(42.0, abs=1e-3)
        assert theta.position == pytest.approx(-30.0, abs=1e-3)
