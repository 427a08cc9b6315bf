"""Pure PackML mapping for the OPC UA server: state and mode numbers, the three nested state
machine levels of OPC 30050, the PackTags counters, and the method names.

State numbers are those of ISA-TR88.00.02 (the PackML ``StateCurrent`` tag, and the
``StateNumber`` of the OPC 30050 state objects); unit modes 1 Produce, 2 Maintenance,
3 Manual. OPC 30050 nests the states in three machines:

- ``BaseStateMachine``: Aborting, Aborted, or Cleared (every other state);
- ``BaseStateMachine/MachineState`` (while Cleared): Stopped, Stopping, Clearing, or Running;
- ``.../MachineState/ExecuteState`` (while Running): Resetting, Idle, Starting, Execute,
  Completing, Complete, Holding, Held, Unholding, Suspending, Suspended, Unsuspending.

Methods sit where OPC 30050 puts them: Abort and Clear on the base machine, Stop on
MachineState, Reset, Start, Hold, Unhold, Suspend and Unsuspend on ExecuteState.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from controller.station.states import Command, Mode, State

__all__ = [
    "BASE_METHODS",
    "EXECUTE_METHODS",
    "MACHINE_METHODS",
    "MODE_NUMBERS",
    "STATE_NUMBERS",
    "Counts",
    "StateLevels",
    "counts_of",
    "mode_of_number",
    "state_levels",
]

#: TR88.00.02 state numbers.
STATE_NUMBERS: Mapping[State, int] = {
    State.CLEARING: 1, State.STOPPED: 2, State.STARTING: 3, State.IDLE: 4,
    State.SUSPENDED: 5, State.EXECUTE: 6, State.STOPPING: 7, State.ABORTING: 8,
    State.ABORTED: 9, State.HOLDING: 10, State.HELD: 11, State.UNHOLDING: 12,
    State.SUSPENDING: 13, State.UNSUSPENDING: 14, State.RESETTING: 15,
    State.COMPLETING: 16, State.COMPLETE: 17,
}

#: PackML unit mode numbers.
MODE_NUMBERS: Mapping[Mode, int] = {Mode.PRODUCE: 1, Mode.MAINTENANCE: 2, Mode.MANUAL: 3}

BASE_METHODS: tuple[Command, ...] = (Command.ABORT, Command.CLEAR)
MACHINE_METHODS: tuple[Command, ...] = (Command.STOP,)
EXECUTE_METHODS: tuple[Command, ...] = (Command.RESET, Command.START, Command.HOLD,
                                        Command.UNHOLD, Command.SUSPEND, Command.UNSUSPEND)

_BASE_OWN = {State.ABORTING, State.ABORTED}
_MACHINE_OWN = {State.STOPPED, State.STOPPING, State.CLEARING}


@dataclass(frozen=True)
class StateLevels:
    """The current state name of each OPC 30050 level ("" when that level is inactive) and
    the TR88 number of the station's state."""

    base: str
    machine: str
    execute: str
    number: int


def state_levels(state: State) -> StateLevels:
    """The three levels for ``state``."""
    number = STATE_NUMBERS[state]
    if state in _BASE_OWN:
        return StateLevels(state.value, "", "", number)
    if state in _MACHINE_OWN:
        return StateLevels("Cleared", state.value, "", number)
    return StateLevels("Cleared", "Running", state.value, number)


def mode_of_number(number: int) -> Mode:
    """The unit mode of a PackML mode number; ValueError naming the valid ones otherwise."""
    for mode, n in MODE_NUMBERS.items():
        if n == number:
            return mode
    valid = ", ".join(f"{n} {m.value}" for m, n in MODE_NUMBERS.items())
    raise ValueError(f"unknown unit mode {number}; modes: {valid}")


@dataclass(frozen=True)
class Counts:
    """PackTags counts: ``processed`` units with a final result, ``defective`` ones lost or
    given up (pick failed, dropped, failed), ``placed`` the good ones."""

    processed: int
    defective: int
    placed: int

    def minus(self, other: Counts) -> Counts:
        """The counts since ``other`` (never below 0)."""
        return Counts(max(0, self.processed - other.processed),
                      max(0, self.defective - other.defective),
                      max(0, self.placed - other.placed))


def counts_of(status: Mapping[str, Any]) -> Counts:
    """The counts of a :meth:`StationAccess.status` document (zeros without a job)."""
    c = status.get("counters") or {}
    return Counts(int(c.get("finished", 0)), int(c.get("failed_total", 0)),
                  int(c.get("placed", 0)))
