"""The station service every adapter uses: status, commands with the same refusals, events."""

from __future__ import annotations

from pathlib import Path

import pytest

from controller.journal import Journal
from controller.station.access import StationAccess, StationEvent
from controller.station.states import CommandRefused, Mode, State, StateMachine


def test_commands_go_through_the_state_machine_with_its_refusals(tmp_path: Path) -> None:
    machine = StateMachine()
    access = StationAccess(machine)
    assert access.command("reset", "test") is State.RESETTING
    with pytest.raises(CommandRefused, match="Resetting"):
        access.command("start", "test")
    with pytest.raises(CommandRefused):
        access.set_mode(Mode.MANUAL, "test")  # not in Resetting
    status = access.status()
    assert status["state"] == "Resetting" and "Stop" in status["allowed_commands"]
    assert "Start" not in status["legal_commands"] and status["job"] is None


def test_every_transition_and_journal_write_is_an_event(tmp_path: Path) -> None:
    machine = StateMachine()
    journal = Journal.open(tmp_path / "j.sqlite")
    journal.start_job("job-1", "digest", station_id="s", die_count=2)
    access = StationAccess(machine, journal)
    seen: list[StationEvent] = []
    access.subscribe(seen.append)
    machine.command("reset")
    unit = journal.record_unit("W1-R00C00", result="pending")
    journal.update_unit(unit, result="placed", site_id="S1-00")
    journal.record_fault("vacuum_lost", "dropped", unit_id=unit, action="skip_unit")
    journal.record_event("strip_indexed", "2", {"strip": 2})
    kinds = [e.kind for e in seen]
    assert kinds == ["state", "unit", "unit", "fault", "event"]
    assert seen[0].data["target"] == "Resetting" and seen[2].data["result"] == "placed"
    assert seen[3].data["fault_class"] == "vacuum_lost" and seen[4].data["data"] == {"strip": 2}
    assert access.status()["counters"]["placed"] == 1
    access.close()
    machine.command("stop")
    journal.record_event("after_close")
    assert len(seen) == 5
    journal.close()


def test_a_failing_subscriber_does_not_stop_the_others() -> None:
    machine = StateMachine()
    access = StationAccess(machine)
    seen: list[str] = []

    def broken(event: StationEvent) -> None:
        raise RuntimeError("boom")

    access.subscribe(broken)
    access.subscribe(lambda e: seen.append(e.data["target"]))
    machine.command("reset")
    assert seen == ["Resetting"]
