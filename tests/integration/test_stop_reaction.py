"""The station stops at once, on the wire: a door opened and an Abort in the middle of a long X
move stop the X drive within 50 ms of machine time, in Produce, Maintenance and Manual mode.

Each mode runs one job (:func:`controller.job.run.run_job` in a thread, the state machine
made in that mode, on nominal geometry: stopping needs no calibration) against
``chipcell-sim`` at time scale 1 (machine time = wall time). Once X is at speed on a move
longer than 50 mm, the door is opened through the sim's control endpoint; the reaction is
read off the sim's motion log (the door's fault entry -> the ``stop`` event on X, and -> its
``rest``). The door is then closed and the job brought back to Execute (Unhold; in Manual,
whose door trip is a Stop: Reset and Start), and on the next long X move an Abort is
commanded from the test thread (the sim's clock read just before it is the command's time).

The interlocks run as the packaged station.toml says (``poll_s`` 0.01 s, ``debounce_s``
0.02 s since 68b3e58): the reaction is at most one poll period plus the debounce plus the IO
read and the stop command. The earlier 0.05 s / 0.05 s put the door's stop at 70-270 ms
(``python -m benchmarks.stop_reaction --poll-s 0.05 --debounce-s 0.05`` measures it).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.stop_reaction import JobThread, Reaction, SimWire, back_to_execute, react
from controller.station.states import (
    Command,
    CommandRefused,
    Mode,
    State,
    StateMachine,
    Transition,
)
from tests.integration.job_support import job_with, station_config
from tests.support.simproc import SimProcess

SEED = 1
BUDGET_MS = 50.0  # cause -> X stop command, machine ms
#: the most an X stop from 400 mm/s may take to standstill (decel 4000 mm/s^2: 100 ms)
STANDSTILL_MS = 150.0


def _check(r: Reaction) -> None:
    assert r.stop_ms is not None, f"{r.case} in {r.mode}: X never stopped (the move ran on)"
    assert r.kind in ("stop", "quick_stop"), r.describe()
    assert 0.0 <= r.stop_ms <= BUDGET_MS, r.describe()
    assert r.rest_ms is not None and r.stop_ms <= r.rest_ms <= STANDSTILL_MS + BUDGET_MS, \
        r.describe()


def _abort(wire: SimWire, machine: StateMachine) -> float:
    """Abort from this thread; the sim's clock just before (the command's machine time)."""
    t0 = wire.now()
    machine.command(Command.ABORT, "test: abort mid-move")
    return t0


def _history(seen: list[Transition]) -> str:
    return "; ".join(f"{t.target.value}" + (f" ({t.reason})" if t.reason else "") for t in seen)


@pytest.mark.parametrize("mode", [  # the other modes in the slow run (time budget)
    Mode.PRODUCE, pytest.param(Mode.MAINTENANCE, marks=pytest.mark.slow),
    pytest.param(Mode.MANUAL, marks=pytest.mark.slow)], ids=lambda m: m.value)
def test_door_and_abort_stop_x_within_50_ms(tmp_path: Path, mode: Mode) -> None:
    machine = StateMachine(mode=mode)
    seen: list[Transition] = []
    machine.on_change(seen.append)
    with SimProcess("--seed", str(SEED), "--time-scale", "1") as sim:
        wire = SimWire(sim)
        config = station_config(tmp_path, sim.ready)  # [interlocks] as packaged
        with JobThread(config, job_with(12), machine, operator_timeout_s=3.0,
                       nominal=True) as run:
            try:
                reached = machine.wait_for({State.EXECUTE, State.ABORTED}, 60.0)
                assert reached is State.EXECUTE, "the job never reached Execute"
                executing = lambda: machine.state is State.EXECUTE and run.alive  # noqa: E731
                door = react(wire, "door", mode.value, lambda: wire.fault("door", open=True),
                             wire.now(), while_=executing)
                back_to_execute(machine, wire, "door")
                aborted = react(wire, "abort", mode.value, lambda: _abort(wire, machine),
                                door.cause_t, while_=executing)
            except (AssertionError, TimeoutError, CommandRefused) as exc:
                raise AssertionError(f"{exc}; states: {_history(seen)}") from exc
            result = run.end()
    print(door.describe())
    print(aborted.describe())
    assert run.error is None, run.error
    assert result is not None and result.status == "aborted", result
    # the job ran in the mode asked for, and the door acted as that mode says
    assert {t.mode for t in seen} == {mode}
    assert any(t.target is State.EXECUTE for t in seen)
    want = State.STOPPING if mode is Mode.MANUAL else State.HOLDING
    trip = next((t for t in seen if "door open" in t.reason), None)
    assert trip is not None and (trip.source, trip.target) == (State.EXECUTE, want), \
        _history(seen)
    _check(door)
    _check(aborted)
