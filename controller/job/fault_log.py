"""Recording faults: the journal row, the operator's line, and the drive alarm behind a fault.

:class:`FaultLog` is the one place a fault is written down (journal ``faults`` table with its
class, source and the action taken, and a line to the operator). :meth:`FaultLog.alarm_behind`
asks every drive whether a refused command or a timeout hides a drive alarm;
:meth:`FaultLog.note_interlocks` records an active interlock as the source of a fault.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from controller.cycle import CycleError, UnitState
from controller.cycle.faults import FOLLOWING_ERROR_CODES
from controller.journal import Journal
from controller.station.interlocks import Condition, Interlocks
from controller.vocabulary import FaultClass
from drivers.errors import DriverError

log = logging.getLogger(__name__)

#: fault classes that may hide a drive alarm (the drive refused, or stopped answering)
_MAY_HIDE_ALARM = frozenset({FaultClass.COMMUNICATION, FaultClass.DRIVER,
                             FaultClass.STEP_TIMEOUT, FaultClass.DRIVE_ALARM})


class FaultLog:
    """Writes faults to ``journal`` and tells ``say``; ``axes`` are asked for alarms."""

    def __init__(self, journal: Journal, axes: dict[str, Any], say: Callable[[str], None]
                 ) -> None:
        self.journal = journal
        self.axes = axes
        self.say = say
        self.interlocks: Interlocks | None = None
        self._noted: frozenset[Condition] = frozenset()

    def record(self, fault_class: FaultClass, message: str, *, unit: UnitState | None = None,
               source: dict[str, Any] | None = None, action: str = "") -> None:
        """One fault row (with its source: axis or part, die, site) and one operator line."""
        src = dict(source or {})
        self.journal.record_fault(
            str(fault_class), message,
            unit_id=unit.unit_id if unit else None,
            axis=src.get("axis") or src.get("part"),
            die_id=src.get("die") or (unit.die.die_id if unit else None),
            site_id=src.get("site") or (unit.site.site_id if unit else None),
            action=action, data={k: str(v) for k, v in src.items()},
        )
        self.say(f"fault {fault_class}: {message} -> {action}")

    def alarm_behind(self, err: CycleError) -> CycleError:
        """A refused command or a timeout may hide a drive alarm: ask every drive."""
        if err.fault_class not in _MAY_HIDE_ALARM:
            return err
        for name, axis in self.axes.items():
            try:
                status = axis.status
            except DriverError as exc:  # the drive does not answer: keep the original fault
                log.debug("alarm check on %s failed: %s", name, exc)
                continue
            if status.alarm_code:
                crash = status.alarm_code in FOLLOWING_ERROR_CODES
                return CycleError(
                    FaultClass.CRASH if crash else FaultClass.DRIVE_ALARM,
                    f"drive {name} in alarm {status.alarm_code:#x} {status.alarm_text} ({err})",
                    err.step, {**err.source, "axis": name}, err.outcome,
                )
        return err

    def note_interlocks(self) -> None:
        """A fault while an interlock is active: record the interlock as its source too."""
        interlocks = self.interlocks
        if interlocks is None:
            return
        try:
            interlocks.poll()  # a fresh look: the e-stop may be why a drive refused
        except DriverError as exc:  # the poller thread reports unreadable inputs itself
            log.debug("interlock poll: %s", exc)
        active = interlocks.active
        if active and active != self._noted:
            self.record(FaultClass.INTERLOCK, "; ".join(interlocks.describe()),
                        source={"part": "io"}, action="(interlock active)")
        self._noted = active
