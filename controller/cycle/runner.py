"""Runs units through the cycle's steps, with the gate, the observer and the step deadlines.

A step that fails leaves no axis moving: the cycle quick-stops the axes of the move in flight
(:meth:`controller.cycle.motion.Motion.halt`) before it reports the fault (a
:class:`CycleError` with its class, see :func:`controller.cycle.faults.classify`). A wait cut
short because the state left Execute raises :class:`CycleInterrupted` (the drives were already
stopped by the station's stop listener).

Besides ``step_times`` (wall s per step, the context's clock) each unit's ``motion_times`` gets
``cpu:<step>``: the CPU seconds the cycle's own thread spent in the step (``cpu_clock``,
default :func:`time.thread_time`; wall-independent, so it shows the software's cost per step
even on a loaded machine or a scaled simulator).

Deferred vision (:meth:`controller.cycle.context.CycleContext.defer`) runs on a worker thread
during the move of the step that flushes it (``background_vision``, default on) and is waited
for when that step ends.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

from controller.cycle.context import CycleContext, Deadline
from controller.cycle.faults import classify
from controller.cycle.model import CycleError, StepTimeoutError, UnitState
from controller.cycle.steps import DEFAULT_STEPS, Step

log = logging.getLogger(__name__)

#: called with (unit, fault) for a deferred job of another unit than the one running
DeferredFaultHandler = Callable[[UnitState, CycleError], None]


class Cycle:
    """Runs units through the steps; ``gate(step)`` runs before each (hold / stop / abort).

    ``on_deferred_fault(unit, error)`` hears of a deferred job that failed for a unit other
    than the one running (e.g. the previous unit's post-place verify); a failed deferred job of
    the running unit is raised as that unit's fault once the step's move is over.
    """

    def __init__(
        self,
        context: CycleContext,
        steps: Sequence[Step] = DEFAULT_STEPS,
        gate: Callable[[str], None] | None = None,
        on_deferred_fault: DeferredFaultHandler | None = None,
        cpu_clock: Callable[[], float] = time.thread_time,
        background_vision: bool = True,
    ) -> None:
        self.cx = context
        context.background = background_vision
        self.steps = list(steps)
        self._gate = gate or (lambda step: None)
        self._on_deferred = on_deferred_fault or _raise_deferred
        self._cpu = cpu_clock

    def step_names(self) -> list[str]:
        return [s.name for s in self.steps]

    def run_unit(self, unit: UnitState, start_at: str | None = None) -> UnitState:
        """Run ``unit`` from ``start_at`` (default the first step) until it ends.

        Returns the unit with ``outcome`` set; raises CycleError when a step fails and
        CycleInterrupted when a motion wait was cancelled.
        """
        names = self.step_names()
        first = names.index(start_at) if start_at else 0
        cx = self.cx
        for step in self.steps[first:]:
            self._gate(step.name)
            cx.observer.step_started(unit, step.name)
            t0, c0 = cx.clock(), self._cpu()
            deadline = Deadline(cx.clock, cx.settings.timeout(step.name), step.name)
            try:
                ended = step.run(cx, unit, deadline)
                # vision started during the step's move is done before the next step reads it
                cx.join_pending(deadline.left(), step.name)
                deadline.remaining()  # a step that overran its timeout fails even if it got there
            except Exception as exc:
                unit.step_times[step.name] = cx.clock() - t0
                cx.motion.halt()
                try:  # nothing may still write to the unit while the fault is handled
                    cx.join_pending(cx.settings.timeout(step.name), step.name)
                except StepTimeoutError as late:
                    log.error("%s", late)
                raise classify(exc, step.name, unit) from exc
            finally:
                booked = cx.motion.ledger.take()
                booked[f"cpu:{step.name}"] = self._cpu() - c0
                for label, sec in booked.items():
                    unit.motion_times[label] = unit.motion_times.get(label, 0.0) + sec
            unit.step_times[step.name] = cx.clock() - t0
            self._report_deferred(unit)
            cx.observer.step_done(unit, step.name, unit.step_times[step.name])
            if ended is not None:
                unit.outcome = ended
                return unit
        return unit

    def finish(self) -> None:
        """Run any deferred vision work (end of job, or before a hold) and report its faults."""
        self.cx.flush_pending()
        self.cx.join_pending(None)
        self._report_deferred(None)

    def _report_deferred(self, running: UnitState | None) -> None:
        faults, self.cx.deferred_faults = self.cx.deferred_faults, []
        own = [f.error for f in faults if f.unit is running]
        for fault in faults:
            if fault.unit is not running:
                self._on_deferred(fault.unit, fault.error)
        if own:
            raise own[0]


def _raise_deferred(unit: UnitState, error: CycleError) -> None:
    raise error
