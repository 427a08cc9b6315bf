"""The one station service every interface to the line adapts: HTTP API, HMI, OPC UA, SECS/GEM,
MQTT. No adapter keeps its own copy of the state.

:class:`StationAccess` gives

- :meth:`status`: the state, mode, legal and allowed commands (the state table, the mode and
  the interlock guards), active interlocks, and, with a journal, the job, counters, UPH,
  current unit and last faults;
- :meth:`command` / :meth:`set_mode`: through the same :class:`StateMachine` and its guards, so
  every adapter gets the same refusals (:class:`CommandRefused`, naming state and command);
- :meth:`subscribe`: a live stream of :class:`StationEvent` s: ``state`` (every transition),
  ``unit`` (a unit row changed), ``fault`` (a fault recorded) and ``event`` (a journal event:
  wafer mapped, strip indexed, wafer request, motion stop, ...). Subscribers are called in the
  thread that made the change and must be quick (hand the event to a queue); one that raises is
  logged and kept.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from controller.station.states import Command, Mode, State, StateMachine, Transition
from controller.version import software_version

if TYPE_CHECKING:
    from controller.journal import Journal
    from controller.station.interlocks import Interlocks

__all__ = ["StationAccess", "StationEvent", "journal_status"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StationEvent:
    """One change: ``kind`` "state" | "unit" | "fault" | "event"; ``data`` a JSON-able dict;
    ``time`` wall seconds (``time.time``)."""

    kind: str
    data: dict[str, Any]
    time: float = field(default_factory=time.time)


Subscriber = Callable[[StationEvent], None]


def journal_status(journal: Journal, n_faults: int = 5) -> dict[str, Any]:
    """Job, counters, UPH, current unit and the last ``n_faults`` faults from ``journal``."""
    job = journal.job
    unit = journal.current_unit()
    return {
        "job": {
            "job_id": job.job_id,
            "status": job.status,
            "die_count": job.die_count,
            "station_id": job.station_id,
        },
        "counters": journal.counters().to_dict(),
        "uph": round(journal.uph(), 1),
        "current_unit": None if unit is None else unit.to_dict(),
        "last_faults": [f.to_dict() for f in journal.faults(limit=n_faults)],
    }


class StationAccess:
    """The station service on ``machine`` (with an optional ``journal`` and ``interlocks``)."""

    def __init__(self, machine: StateMachine, journal: Journal | None = None,
                 interlocks: Interlocks | None = None) -> None:
        self.machine = machine
        self.journal = journal
        self.interlocks = interlocks
        self._subscribers: list[Subscriber] = []
        self._lock = threading.Lock()
        self._removers = [machine.on_change(self._on_transition)]
        if journal is not None:
            self._removers.append(journal.add_listener(self._on_journal))

    # ---- reading -------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """The station's status document (see the module doc)."""
        m = self.machine
        state, mode = m.snapshot()
        out: dict[str, Any] = {
            "state": state.value,
            "mode": mode.value,
            "since": m.since,
            "legal_commands": [c.value for c in m.legal_commands()],
            "allowed_commands": [c.value for c in Command if m.can(c)],
            "interlocks": [] if self.interlocks is None else self.interlocks.describe(),
            "software_version": software_version(),
            "job": None,
            "counters": None,
            "uph": None,
            "current_unit": None,
            "last_faults": [],
        }
        if self.journal is not None:
            try:
                out.update(journal_status(self.journal))
            except Exception as exc:  # no current job yet, or a closed journal
                log.debug("status without journal: %s", exc)
        return out

    # ---- acting --------------------------------------------------------------------------
    def command(self, command: Command | str, source: str) -> State:
        """Issue ``command`` (name or :class:`Command`) for ``source`` (e.g. "api", "opcua");
        returns the new state; CommandRefused naming state and command otherwise."""
        return self.machine.command(command, reason=source)

    def set_mode(self, mode: Mode | str, source: str) -> Mode:
        """Change the unit mode (name or :class:`Mode`); CommandRefused when the state does
        not allow it, ValueError for an unknown mode."""
        parsed = Mode.parse(mode)
        self.machine.set_mode(parsed, reason=source)
        return parsed

    # ---- events --------------------------------------------------------------------------
    def subscribe(self, subscriber: Subscriber) -> Callable[[], None]:
        """Hear every :class:`StationEvent` from now on; returns the unsubscriber."""
        with self._lock:
            self._subscribers.append(subscriber)

        def remove() -> None:
            with self._lock:
                if subscriber in self._subscribers:
                    self._subscribers.remove(subscriber)

        return remove

    def close(self) -> None:
        """Stop listening to the machine and the journal (idempotent)."""
        removers, self._removers = self._removers, []
        for remove in removers:
            remove()

    def _publish(self, event: StationEvent) -> None:
        with self._lock:
            subscribers = list(self._subscribers)
        for subscriber in subscribers:
            try:
                subscriber(event)
            except Exception:
                log.exception("station event subscriber failed on %s", event.kind)

    def _on_transition(self, t: Transition) -> None:
        self._publish(StationEvent("state", {
            "source": t.source.value, "target": t.target.value, "cause": str(t.cause),
            "mode": t.mode.value, "reason": t.reason, "since": t.time}))

    def _on_journal(self, kind: str, row: Any) -> None:
        data = row.to_dict() if hasattr(row, "to_dict") else dataclasses.asdict(row)
        self._publish(StationEvent(kind, data))
