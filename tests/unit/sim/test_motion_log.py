"""Motion log of an axis (machine time, ManualClock) and the control endpoint's motion_log and
fault replies (ControlServer.handle_line, no socket)."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from sim.clock import ManualClock
from sim.control import ControlServer
from sim.faults import FaultBoard
from sim.motion import Axis, AxisConfig, move_time
from sim.motion_log import MotionLog


def _axis(clock: ManualClock) -> Axis:
    return Axis(AxisConfig(name="x", max_speed=400.0, max_accel=4000.0,
                           quick_stop_decel=8000.0, start=10.0), clock)


def _kinds(events: list[dict[str, Any]]) -> list[str]:
    return [e["event"] if e["event"] != "stop" else f"stop:{e['kind']}" for e in events]


def test_move_then_rest_at_the_exact_end_time() -> None:
    clock = ManualClock(5.0)
    axis = _axis(clock)
    axis.move_to(110.0 - 10.0, 200.0, 2000.0, 2000.0)  # drive coordinate: start reads 0
    duration = move_time(100.0, 200.0, 2000.0, 2000.0)
    assert _kinds(axis.motion_log()) == ["move"]  # not at rest yet
    clock.advance(duration + 0.5)
    log = axis.motion_log()
    assert _kinds(log) == ["move", "rest"]
    move, rest = log
    assert move == {"event": "move", "t": 5.0, "from": 10.0, "target": 110.0,
                    "velocity": 200.0, "detail": "move"}
    assert rest["t"] == pytest.approx(5.0 + duration) and rest["position"] == 110.0
    assert json.loads(json.dumps(log)) == log


def test_stops_by_kind_and_the_rest_after_each() -> None:
    clock = ManualClock()
    axis = _axis(clock)
    for kind, act in (("stop", lambda: axis.stop(2000.0)),
                      ("quick_stop", lambda: axis.quick_stop()),
                      ("alarm", lambda: axis.raise_alarm(0x10)),
                      ("watchdog", lambda: axis.raise_alarm(0x85, "watchdog", "silent"))):
        axis.reset_alarm()
        since = clock.now()
        axis.move_to(280.0 if axis.position(since) < 150 else 0.0, 400.0, 4000.0, 4000.0)
        clock.advance(0.2)  # cruising at 400 mm/s
        t_stop = clock.now()
        act()
        log = axis.motion_log(since=since)
        assert _kinds(log) == ["move", f"stop:{kind}"]
        decel = 2000.0 if kind == "stop" else 8000.0
        assert log[1]["t"] == t_stop and abs(log[1]["velocity"]) == pytest.approx(400.0)
        clock.advance(0.5)
        rest = axis.motion_log(since=since)[-1]
        assert rest["event"] == "rest"
        assert rest["t"] == pytest.approx(t_stop + 400.0 / decel)
    assert axis.motion_log(since=1e9) == []


def test_a_move_replaced_in_flight_has_no_rest_of_its_own() -> None:
    clock = ManualClock()
    axis = _axis(clock)
    axis.move_to(200.0, 400.0, 4000.0, 4000.0)
    clock.advance(0.1)
    axis.move_to(50.0, 400.0, 4000.0, 4000.0)
    clock.advance(5.0)
    log = axis.motion_log()
    assert _kinds(log) == ["move", "move", "rest"]
    assert log[2]["position"] == pytest.approx(60.0)  # physical: start 10 + target 50


def test_stops_at_rest_and_repeated_stops_are_not_logged() -> None:
    clock = ManualClock()
    axis = _axis(clock)
    axis.stop()
    axis.disable()  # quick stop at rest
    assert axis.motion_log() == []
    axis.enable()
    axis.move_to(200.0, 400.0, 4000.0, 4000.0)
    clock.advance(0.2)
    axis.raise_alarm(0x85, "watchdog")
    axis.disable()  # a quick stop while the watchdog stop goes on: same decel, kept
    axis.stop()  # softer: kept too
    clock.advance(1.0)
    assert _kinds(axis.motion_log()) == ["move", "stop:watchdog", "rest"]


def test_homing_is_a_move_to_the_switch() -> None:
    clock = ManualClock()
    axis = _axis(clock)
    axis.home()
    clock.advance(2.0)
    log = axis.motion_log()
    assert _kinds(log) == ["move", "rest"]
    assert (log[0]["detail"], log[0]["target"], log[1]["position"]) == ("home", 0.0, 0.0)


def test_log_keeps_the_last_events_only() -> None:
    log = MotionLog(max_events=3)
    for i in range(5):
        log.move(float(i), 0.0, 1.0, 1.0)
    assert [e["t"] for e in log.events(10.0)] == [2.0, 3.0, 4.0]
    with pytest.raises(ValueError, match="stop kind"):
        log.stop(0.0, "brake", "", 0.0, 0.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_events"):
        MotionLog(0)


def test_axis_log_is_bounded_at_2000() -> None:
    clock = ManualClock()
    axis = _axis(clock)
    for i in range(1100):
        axis.move_to(float(i % 2) * 10.0, 400.0, 4000.0, 4000.0)
        clock.advance(1.0)
    log = axis.motion_log()
    assert len(log) == 2000 and log[-1]["event"] == "rest"


# --- control endpoint ------------------------------------------------------------------------
def _server(axes: dict[str, Axis], clock: ManualClock) -> ControlServer:
    def motion_log(axis: str | None, since: float | None) -> dict[str, list[dict[str, Any]]]:
        if axis is not None and axis not in axes:
            raise ValueError(f"axis must be one of {', '.join(axes)}, got {axis!r}")
        return {n: a.motion_log(since) for n, a in axes.items() if axis in (None, n)}

    return ControlServer(FaultBoard(clock=clock.now), dict, lambda: None, motion_log=motion_log)


def _ask(server: ControlServer, request: Any) -> dict[str, Any]:
    reply, shutdown = server.handle_line(json.dumps(request).encode())
    assert not shutdown
    return reply


def test_control_motion_log_with_filters() -> None:
    clock = ManualClock()
    axes = {"x": _axis(clock), "y": _axis(clock)}
    server = _server(axes, clock)
    try:
        axes["x"].move_to(100.0, 400.0, 4000.0, 4000.0)
        clock.advance(1.0)
        axes["y"].move_to(50.0, 400.0, 4000.0, 4000.0)
        clock.advance(1.0)
        reply = _ask(server, {"cmd": "motion_log"})
        assert reply["ok"] and reply["time"] == 2.0
        assert {n: _kinds(e) for n, e in reply["axes"].items()} == {
            "x": ["move", "rest"], "y": ["move", "rest"]}
        only_x = _ask(server, {"cmd": "motion_log", "axis": "x", "since": 0.2})
        assert list(only_x["axes"]) == ["x"] and _kinds(only_x["axes"]["x"]) == ["rest"]
        for bad, word in (({"axis": "w"}, "axis must be one of"),
                          ({"axis": 3}, "axis must be a string"),
                          ({"since": "soon"}, "since must be a finite number"),
                          ({"since": True}, "since must be a finite number"),
                          ({"since": math.inf}, "since must be a finite number"),
                          ({"until": 3}, "unknown key")):
            reply = _ask(server, {"cmd": "motion_log", **bad})
            assert reply["ok"] is False and word in reply["error"], (bad, reply)
    finally:
        server.close()


def test_control_fault_entry_carries_its_machine_time() -> None:
    clock = ManualClock(12.5)
    server = _server({}, clock)
    try:
        reply = _ask(server, {"cmd": "fault", "kind": "door", "open": True})
        assert reply["ok"] and reply["entry"]["t"] == 12.5
        assert reply["entry"]["kind"] == "door"
        unknown = _ask(server, {"cmd": "nope"})
        assert not unknown["ok"] and "motion_log" in unknown["error"]
    finally:
        server.close()
