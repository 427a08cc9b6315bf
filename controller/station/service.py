"""The state service loop: serve the PackML state machine for one job until it ends.

:class:`StateService` runs in the job's thread. In each acting state it calls that state's
routine once and then reports state complete (SC), unless the routine changed the state
itself; in Execute (and the hold / suspend states around it) it calls the execute routine; in
a wait state it waits for the operator, at most ``operator_timeout_s``. With ``auto_start``
it issues Reset and Start itself once at the beginning.

:meth:`StateService.gate` is the step boundary of the execute routine: it returns in
Execute, completes Holding / Suspending (after ``on_pause``) and Unholding / Unsuspending,
waits in Held / Suspended, and raises :class:`JobInterruptedError` on Stopping / Aborting.

In a mode without Completing (Manual, Maintenance) Execute has no state complete: when the
execute routine has done its work (its :meth:`StateService.complete` of Execute is refused by
the mode) the service waits for the operator's Stop, at most ``operator_timeout_s``, instead
of running the routine again and again.
A routine that raises anything else is a fault: ``on_error`` records it and the state goes to
Abort (routines of Stopping, Aborting and Clearing only report it and finish).
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Mapping

from controller.station.states import Command, CommandRefused, State, StateMachine

__all__ = ["JobInterruptedError", "OperatorTimeoutError", "StateService"]

log = logging.getLogger(__name__)

_EXECUTING = frozenset({State.EXECUTE, State.UNHOLDING, State.HOLDING, State.HELD,
                        State.SUSPENDING, State.SUSPENDED, State.UNSUSPENDING})
_QUIET_ON_ERROR = frozenset({State.ABORTING, State.CLEARING, State.STOPPING})


class JobInterruptedError(Exception):
    """The state left Execute for Stopping / Aborting (raised at a step boundary)."""

    def __init__(self, state: State) -> None:
        super().__init__(f"interrupted: {state.value}")
        self.state = state


class OperatorTimeoutError(Exception):
    """Held, Suspended, Stopped or Aborted longer than the operator timeout."""

    def __init__(self, state: State, message: str) -> None:
        super().__init__(message)
        self.state = state


class StateService:
    """Serves ``machine`` with ``routines`` (acting state -> work) and ``execute``.

    ``on_error(state, exc)`` records a routine's failure; ``on_pause()`` runs before Holding or
    Suspending completes (e.g. finish deferred vision work); ``clock`` gives wall seconds.
    """

    def __init__(self, machine: StateMachine, routines: Mapping[State, Callable[[], None]],
                 execute: Callable[[], None], *, on_error: Callable[[State, Exception], None],
                 on_pause: Callable[[], None], say: Callable[[str], None],
                 auto_start: bool = True, operator_timeout_s: float = 600.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.sm = machine
        self._routines = dict(routines)
        self._execute = execute
        self._on_error = on_error
        self._on_pause = on_pause
        self._say = say
        self._auto_start = auto_start
        self._auto_done = False
        self.operator_timeout_s = operator_timeout_s
        self._clock = clock
        self._execute_done = False  # Execute's work is done; the mode has no Completing

    def serve(self) -> State:
        """Run until Complete (returned) or a wait state nobody leaves in time
        (OperatorTimeoutError)."""
        sm = self.sm
        waited_since: float | None = None
        while True:
            state = sm.state
            if state is State.COMPLETE:
                return state
            if state is not State.EXECUTE:
                self._execute_done = False
            elif self._execute_done:
                if waited_since is None:
                    waited_since = self._clock()
                    self._say(f"Execute done; mode {sm.mode.value} has no Completing: waiting "
                              f"for Stop (up to {self.operator_timeout_s:g} s)")
                if self._clock() - waited_since > self.operator_timeout_s:
                    raise OperatorTimeoutError(state, "Execute done; no operator Stop")
                self.wait_change(state, 0.2)
                continue
            if state in (State.STOPPED, State.IDLE, State.ABORTED):
                if self._auto_start and not self._auto_done:
                    self._auto(state)
                    continue
                if waited_since is None:
                    waited_since = self._clock()
                    self._say(f"{state.value}: waiting for the operator "
                              f"(up to {self.operator_timeout_s:g} s)")
                if self._clock() - waited_since > self.operator_timeout_s:
                    raise OperatorTimeoutError(state, f"{state.value}; no operator command")
                self.wait_change(state, 0.2)
                continue
            waited_since = None
            if state in _EXECUTING:
                with contextlib.suppress(JobInterruptedError):
                    self._execute()
            elif state in self._routines:
                self._act(state)
            else:
                self.wait_change(state, 0.2)

    def gate(self, step: str) -> None:
        """Step boundary: go on in Execute; complete Holding/Unholding; raise on Stop/Abort."""
        sm = self.sm
        held_since: float | None = None
        while True:
            state = sm.state
            if state is State.EXECUTE:
                return
            if state in (State.HOLDING, State.SUSPENDING):
                self._on_pause()
                self.complete(state)
            elif state in (State.UNHOLDING, State.UNSUSPENDING):
                self.complete(state)
            elif state in (State.HELD, State.SUSPENDED):
                if held_since is None:
                    held_since = self._clock()
                elif self._clock() - held_since > self.operator_timeout_s:
                    raise OperatorTimeoutError(
                        state, f"{state.value} for {self.operator_timeout_s:g} s with no "
                        "operator command")
                self.wait_change(state, 0.2)
            else:
                raise JobInterruptedError(state)

    def command(self, cmd: Command, reason: str) -> bool:
        """Issue ``cmd``; False (logged) when the state machine refuses it."""
        try:
            self.sm.command(cmd, reason)
        except CommandRefused as exc:
            log.info("command %s refused: %s", cmd, exc)
            return False
        return True

    def complete(self, state: State) -> None:
        """State-complete ``state`` if the machine is still in it. Execute in a mode without
        Completing stays in Execute, marked done (see the module doc)."""
        try:
            self.sm.complete_transition(expected=state)
        except CommandRefused:
            if state is State.EXECUTE and self.sm.state is State.EXECUTE:
                self._execute_done = True

    def wait_change(self, state: State, timeout: float) -> None:
        others = [s for s in State if s is not state]
        with contextlib.suppress(TimeoutError):
            self.sm.wait_for(others, timeout)

    def _auto(self, state: State) -> None:
        try:
            if state is State.STOPPED:
                self.sm.command(Command.RESET, "auto start")
            elif state is State.IDLE:
                self._auto_done = True
                self.sm.command(Command.START, "auto start")
            else:
                self._auto_done = True
        except CommandRefused as exc:
            self._say(f"auto start refused: {exc}")
            self._auto_done = True

    def _act(self, state: State) -> None:
        """Do the work of an acting state, then state-complete it (unless it changed)."""
        try:
            self._routines[state]()
        except JobInterruptedError:
            return
        except Exception as exc:
            if self.sm.state is not state:  # cut short by a Stop / Abort (motion cancelled)
                log.info("%s interrupted: %s", state.value, exc)
                return
            self._on_error(state, exc)
            if state not in _QUIET_ON_ERROR:
                self.command(Command.ABORT, f"{state.value} failed")
                return
        self.complete(state)
