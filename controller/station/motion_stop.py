"""Stop motion in flight the moment the state leaves Execute: the station's stop listener.

:class:`MotionStopper` listens to the :class:`~controller.station.states.StateMachine`. On a
transition into Holding, Stopping or Aborting, whoever caused it (an operator's command over
the API, an interlock trip, a fault), it sets the cycle's cancel event (so no new move starts
and every motion wait returns at once) and quick-stops every drive, in the thread that made the
transition, before that thread's command returns. On the way back (Resetting, Starting,
Unholding, Unsuspending, Clearing, Execute) it clears the event.

Each stop is recorded as a :class:`StopRecord` (reaction time from the transition to the last
drive's stop command, per-axis failures) for the journal and the README's reaction figures.
The drives' own watchdogs and the hard-wired safety circuit are what make the machine safe when
this software cannot: see the README.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

from controller.station.states import State, StateMachine, Transition
from drivers.errors import DriverError

__all__ = ["CLEAR_STATES", "STOP_STATES", "MotionStopper", "StopRecord"]

log = logging.getLogger(__name__)

#: entering one of these stops every drive at once
STOP_STATES: frozenset[State] = frozenset({State.HOLDING, State.STOPPING, State.ABORTING})
#: entering one of these lets motion start again
CLEAR_STATES: frozenset[State] = frozenset({
    State.RESETTING, State.STARTING, State.UNHOLDING, State.UNSUSPENDING, State.CLEARING,
    State.EXECUTE,
})


class Stoppable(Protocol):
    """The part of an axis the stopper uses."""

    def quick_stop(self) -> None: ...


@dataclass(frozen=True)
class StopRecord:
    """One stop: the ``transition`` that caused it, ``seconds`` (wall) from the transition to
    the last drive's stop command sent, and one line per drive that could not be stopped."""

    transition: Transition
    seconds: float
    failures: tuple[str, ...]


class MotionStopper:
    """Quick-stops ``axes`` and sets ``cancel`` on the transitions into :data:`STOP_STATES`.

    ``on_stop(record)`` hears of each stop (keep it short: it runs in the transition's
    thread); ``clock`` gives wall seconds.
    """

    def __init__(self, machine: StateMachine, axes: Mapping[str, Stoppable],
                 cancel: threading.Event, *,
                 on_stop: Callable[[StopRecord], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self._axes = dict(axes)
        self._cancel = cancel
        self._on_stop = on_stop
        self._clock = clock
        self.records: list[StopRecord] = []
        self._remove = machine.on_change(self._on_change)

    def _on_change(self, transition: Transition) -> None:
        if transition.target in STOP_STATES:
            self.stop_all(transition)
        elif transition.target in CLEAR_STATES:
            self._cancel.clear()

    def stop_all(self, transition: Transition) -> StopRecord:
        """Set the cancel event and quick-stop every drive (each one, whatever the others do:
        a drive that raises anything, a driver error or not, is recorded as a failure and the
        next drive is still stopped)."""
        t0 = self._clock()
        self._cancel.set()
        failures = []
        for name, axis in self._axes.items():
            try:
                axis.quick_stop()
            except Exception as exc:  # one drive must never keep the rest moving
                if not isinstance(exc, DriverError):
                    log.error("quick stop of %s raised outside the driver errors", name,
                              exc_info=exc)
                failures.append(f"{name}: {type(exc).__name__}: {exc}")
        record = StopRecord(transition, self._clock() - t0, tuple(failures))
        self.records.append(record)
        if failures:
            log.error("stop on %s: %s", transition.target.value, "; ".join(failures))
        if self._on_stop is not None:
            try:
                self._on_stop(record)
            except Exception:
                log.exception("stop listener callback failed")
        return record

    def close(self) -> None:
        """Stop listening (idempotent)."""
        self._remove()
