"""Station state model after PackML (ISA-TR88.00.02): states, modes, commands, one transition table.

The station is always in exactly one :class:`State`. Operators (API, CLI) and the station itself
change it only through :meth:`StateMachine.command` (a :class:`Command`) and, for the *acting*
states, :meth:`StateMachine.complete_transition` (PackML "SC", state complete: the station
finished the work of the acting state, e.g. Resetting -> Idle once the axes are homed).

The whole model is the table :data:`TRANSITIONS` (command transitions) plus
:data:`STATE_COMPLETE` (SC transitions); nothing else moves the state.

====================  =======================================================  ==============
state                 commands accepted (-> next state)                        SC -> state
====================  =======================================================  ==============
Stopped               Reset -> Resetting, Abort                                 (wait)
Resetting             Stop, Abort                                               Idle
Idle                  Start -> Starting, Stop, Abort                            (wait)
Starting              Stop, Abort                                               Execute
Execute               Hold, Suspend, Stop, Abort                                Completing
Completing            Stop, Abort                                               Complete
Complete              Reset -> Resetting, Stop, Abort                           (wait)
Holding               Stop, Abort                                               Held
Held                  Unhold -> Unholding, Stop, Abort                          (wait)
Unholding             Hold, Stop, Abort                                         Execute
Suspending            Hold, Stop, Abort                                         Suspended
Suspended             Unsuspend -> Unsuspending, Hold, Stop, Abort              (wait)
Unsuspending          Hold, Stop, Abort                                         Execute
Stopping              Abort                                                     Stopped
Aborting              (none)                                                    Aborted
Aborted               Clear -> Clearing                                         (wait)
Clearing              Abort                                                     Stopped
====================  =======================================================  ==============

``Stop`` always leads to Stopping and ``Abort`` to Aborting. Hold from Suspending / Suspended /
Unsuspending is the optional extension of the 2015 model; Hold from Unholding is this station's
extension (a door opened while resuming holds again).

Modes (:class:`Mode`): Produce uses every state; Maintenance has no Suspend or Complete
sequence (Execute runs until Stop); Manual has neither Hold, Suspend nor Complete. A command
whose target state the current mode does not have is refused. The mode can change only in
Stopped, Idle or Aborted (:data:`MODE_CHANGE_STATES`).

Refusals raise :class:`CommandRefused` (a ``ValueError``) naming the state and the command; the
state is unchanged. Guards (see :meth:`StateMachine.add_guard`, used by
:mod:`controller.station.interlocks`) may refuse a legal command, e.g. Start while the door is open.

Thread-safe: every method may be called from any thread (the API thread, the operation loop,
the interlock poller). Listeners run in the thread that caused the change, right after it, in
the order they were added, while the machine's re-entrant lock is held (so no other thread
changes the state in between). Keep listeners short; a listener may issue a command, whose
transition is then delivered before the remaining listeners hear of the first one.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import StrEnum

__all__ = [
    "ACTING_STATES",
    "MODE_CHANGE_STATES",
    "MODE_STATES",
    "STATE_COMPLETE",
    "TRANSITIONS",
    "WAIT_STATES",
    "Command",
    "CommandRefused",
    "Mode",
    "ModeRefused",
    "State",
    "StateMachine",
    "StateTimeoutError",
    "Transition",
]

log = logging.getLogger(__name__)


class State(StrEnum):
    """The 17 PackML states; the value is the PackML name (e.g. ``"Execute"``)."""

    STOPPED = "Stopped"
    RESETTING = "Resetting"
    IDLE = "Idle"
    STARTING = "Starting"
    EXECUTE = "Execute"
    COMPLETING = "Completing"
    COMPLETE = "Complete"
    HOLDING = "Holding"
    HELD = "Held"
    UNHOLDING = "Unholding"
    SUSPENDING = "Suspending"
    SUSPENDED = "Suspended"
    UNSUSPENDING = "Unsuspending"
    STOPPING = "Stopping"
    ABORTING = "Aborting"
    ABORTED = "Aborted"
    CLEARING = "Clearing"

    @classmethod
    def parse(cls, name: str | State) -> State:
        """The state named ``name`` (case-insensitive); ``ValueError`` naming it otherwise."""
        if isinstance(name, State):
            return name
        for state in cls:
            if state.value.lower() == str(name).strip().lower():
                return state
        raise ValueError(f"unknown state {name!r}; states: {', '.join(s.value for s in cls)}")


class Mode(StrEnum):
    """PackML unit modes used by the station."""

    PRODUCE = "Produce"
    MAINTENANCE = "Maintenance"
    MANUAL = "Manual"

    @classmethod
    def parse(cls, name: str | Mode) -> Mode:
        """The mode named ``name`` (case-insensitive); ``ValueError`` naming it otherwise."""
        if isinstance(name, Mode):
            return name
        for mode in cls:
            if mode.value.lower() == str(name).strip().lower():
                return mode
        raise ValueError(f"unknown mode {name!r}; modes: {', '.join(m.value for m in cls)}")


class Command(StrEnum):
    """PackML state commands; the value is the PackML name (e.g. ``"Hold"``)."""

    RESET = "Reset"
    START = "Start"
    HOLD = "Hold"
    UNHOLD = "Unhold"
    SUSPEND = "Suspend"
    UNSUSPEND = "Unsuspend"
    STOP = "Stop"
    ABORT = "Abort"
    CLEAR = "Clear"

    @classmethod
    def parse(cls, name: str | Command) -> Command:
        """The command named ``name`` (case-insensitive, e.g. ``"hold"``).

        Raises :class:`CommandRefused` for an unknown name (so an API user gets one error type).
        """
        if isinstance(name, Command):
            return name
        for cmd in cls:
            if cmd.value.lower() == str(name).strip().lower():
                return cmd
        raise CommandRefused(
            None, None, f"unknown command {name!r}; commands: {', '.join(c.value for c in cls)}"
        )


class CommandRefused(ValueError):  # noqa: N818 (name fixed by the contracts)
    """A command (or state-complete) that is not legal now; the state is unchanged.

    ``.state`` is the state at the time of refusal, ``.command`` the refused command (a
    :class:`Command`, the string ``"SC"`` for a refused state-complete, or ``None`` for an
    unknown command name). The message names both, e.g.
    ``"Start refused in state Held: legal commands are Unhold, Stop, Abort"``.
    """

    def __init__(self, state: State | None, command: Command | str | None, message: str) -> None:
        super().__init__(message)
        self.state = state
        self.command = command


class ModeRefused(CommandRefused):
    """A mode change that is not allowed in the current state (or in the mode's state set)."""


class StateTimeoutError(TimeoutError):
    """:meth:`StateMachine.wait_for` did not see one of the wanted states within its timeout."""


_S = State
_C = Command

#: Command transitions: (state, command) -> next state. The single source of truth.
TRANSITIONS: Mapping[tuple[State, Command], State] = {
    (_S.STOPPED, _C.RESET): _S.RESETTING,
    (_S.STOPPED, _C.ABORT): _S.ABORTING,
    (_S.RESETTING, _C.STOP): _S.STOPPING,
    (_S.RESETTING, _C.ABORT): _S.ABORTING,
    (_S.IDLE, _C.START): _S.STARTING,
    (_S.IDLE, _C.STOP): _S.STOPPING,
    (_S.IDLE, _C.ABORT): _S.ABORTING,
    (_S.STARTING, _C.STOP): _S.STOPPING,
    (_S.STARTING, _C.ABORT): _S.ABORTING,
    (_S.EXECUTE, _C.HOLD): _S.HOLDING,
    (_S.EXECUTE, _C.SUSPEND): _S.SUSPENDING,
    (_S.EXECUTE, _C.STOP): _S.STOPPING,
    (_S.EXECUTE, _C.ABORT): _S.ABORTING,
    (_S.COMPLETING, _C.STOP): _S.STOPPING,
    (_S.COMPLETING, _C.ABORT): _S.ABORTING,
    (_S.COMPLETE, _C.RESET): _S.RESETTING,
    (_S.COMPLETE, _C.STOP): _S.STOPPING,
    (_S.COMPLETE, _C.ABORT): _S.ABORTING,
    (_S.HOLDING, _C.STOP): _S.STOPPING,
    (_S.HOLDING, _C.ABORT): _S.ABORTING,
    (_S.HELD, _C.UNHOLD): _S.UNHOLDING,
    (_S.HELD, _C.STOP): _S.STOPPING,
    (_S.HELD, _C.ABORT): _S.ABORTING,
    (_S.UNHOLDING, _C.HOLD): _S.HOLDING,
    (_S.UNHOLDING, _C.STOP): _S.STOPPING,
    (_S.UNHOLDING, _C.ABORT): _S.ABORTING,
    (_S.SUSPENDING, _C.HOLD): _S.HOLDING,
    (_S.SUSPENDING, _C.STOP): _S.STOPPING,
    (_S.SUSPENDING, _C.ABORT): _S.ABORTING,
    (_S.SUSPENDED, _C.UNSUSPEND): _S.UNSUSPENDING,
    (_S.SUSPENDED, _C.HOLD): _S.HOLDING,
    (_S.SUSPENDED, _C.STOP): _S.STOPPING,
    (_S.SUSPENDED, _C.ABORT): _S.ABORTING,
    (_S.UNSUSPENDING, _C.HOLD): _S.HOLDING,
    (_S.UNSUSPENDING, _C.STOP): _S.STOPPING,
    (_S.UNSUSPENDING, _C.ABORT): _S.ABORTING,
    (_S.STOPPING, _C.ABORT): _S.ABORTING,
    (_S.ABORTED, _C.CLEAR): _S.CLEARING,
    (_S.CLEARING, _C.ABORT): _S.ABORTING,
}

#: State-complete (SC) transitions of the acting states: acting state -> next state.
STATE_COMPLETE: Mapping[State, State] = {
    _S.RESETTING: _S.IDLE,
    _S.STARTING: _S.EXECUTE,
    _S.EXECUTE: _S.COMPLETING,
    _S.COMPLETING: _S.COMPLETE,
    _S.HOLDING: _S.HELD,
    _S.UNHOLDING: _S.EXECUTE,
    _S.SUSPENDING: _S.SUSPENDED,
    _S.UNSUSPENDING: _S.EXECUTE,
    _S.STOPPING: _S.STOPPED,
    _S.ABORTING: _S.ABORTED,
    _S.CLEARING: _S.STOPPED,
}

#: Acting states: the station is doing something and will report SC when done.
ACTING_STATES: frozenset[State] = frozenset(STATE_COMPLETE)
#: Wait states: nothing moves until a command arrives.
WAIT_STATES: frozenset[State] = frozenset(State) - ACTING_STATES

_HOLD_SET = {_S.HOLDING, _S.HELD, _S.UNHOLDING}
_SUSPEND_SET = {_S.SUSPENDING, _S.SUSPENDED, _S.UNSUSPENDING}
_COMPLETE_SET = {_S.COMPLETING, _S.COMPLETE}

#: The states each mode has. A transition into a state outside the mode's set is refused.
MODE_STATES: Mapping[Mode, frozenset[State]] = {
    Mode.PRODUCE: frozenset(State),
    Mode.MAINTENANCE: frozenset(State) - _SUSPEND_SET - _COMPLETE_SET,
    Mode.MANUAL: frozenset(State) - _HOLD_SET - _SUSPEND_SET - _COMPLETE_SET,
}

#: States in which the mode may be changed.
MODE_CHANGE_STATES: frozenset[State] = frozenset({_S.STOPPED, _S.IDLE, _S.ABORTED})

#: ``cause`` of a state-complete transition in :class:`Transition`.
SC = "SC"


@dataclass(frozen=True)
class Transition:
    """One state change, as passed to listeners.

    ``cause`` is the :class:`Command`, ``"SC"`` for a state-complete, or ``"mode"`` for a mode
    change (then ``source == target``). ``reason`` is free text from the caller (e.g.
    ``"interlock: door open"``). ``time`` is the machine clock (s) at the change.
    """

    source: State
    target: State
    cause: Command | str
    mode: Mode
    time: float
    reason: str = ""


Listener = Callable[[Transition], None]
#: A guard sees (state, command) for a legal command and returns a refusal reason or ``None``.
Guard = Callable[[State, Command], str | None]


class StateMachine:
    """The station's PackML state machine (thread-safe).

    ``clock`` gives the time stamp of transitions (s); default ``time.monotonic``.
    Starts in ``initial`` (default Stopped) and ``mode`` (default Produce).
    """

    def __init__(
        self,
        initial: State = State.STOPPED,
        mode: Mode = Mode.PRODUCE,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if initial not in MODE_STATES[mode]:
            raise ModeRefused(initial, None, f"mode {mode} has no state {initial}")
        self._state = initial
        self._mode = mode
        self._clock = clock
        self._cond = threading.Condition(threading.RLock())
        self._listeners: list[Listener] = []
        self._guards: list[Guard] = []
        self._since = clock()

    # ---- reading -------------------------------------------------------------------------

    @property
    def state(self) -> State:
        """The current state."""
        with self._cond:
            return self._state

    @property
    def mode(self) -> Mode:
        """The current mode."""
        with self._cond:
            return self._mode

    @property
    def since(self) -> float:
        """Clock time (s) of the last state change."""
        with self._cond:
            return self._since

    def snapshot(self) -> tuple[State, Mode]:
        """(state, mode) read together."""
        with self._cond:
            return self._state, self._mode

    def legal_commands(self) -> list[Command]:
        """Commands the transition table and the mode accept now (guards not consulted)."""
        with self._cond:
            return [c for c in Command if self._target(self._state, c) is not None]

    def can(self, command: Command | str) -> bool:
        """Whether ``command`` would be accepted now (table, mode and guards)."""
        cmd = Command.parse(command)
        with self._cond:
            return self._target(self._state, cmd) is not None and self._guard_reason(cmd) is None

    # ---- changing ------------------------------------------------------------------------

    def command(self, command: Command | str, reason: str = "") -> State:
        """Apply ``command`` (a :class:`Command` or its name, any case); return the new state.

        Raises :class:`CommandRefused` naming the state and the command when the table, the
        mode or a guard does not allow it; the state is then unchanged.
        """
        cmd = Command.parse(command)
        with self._cond:
            source = self._state
            target = self._target(source, cmd)
            if target is None:
                legal = ", ".join(c.value for c in self.legal_commands()) or "none"
                raise CommandRefused(
                    source,
                    cmd,
                    f"{cmd.value} refused in state {source.value} (mode {self._mode.value}): "
                    f"legal commands are {legal}",
                )
            why = self._guard_reason(cmd)
            if why is not None:
                raise CommandRefused(
                    source, cmd, f"{cmd.value} refused in state {source.value}: {why}"
                )
            self._move(source, target, cmd, reason)
            return target

    def complete_transition(self, expected: State | None = None, reason: str = "") -> State:
        """State complete (SC): leave the current acting state for its successor; return it.

        With ``expected``, refuse unless the machine is still in that state; use it so a
        finished Holding does not complete an Aborting that a concurrent Abort started.
        Raises :class:`CommandRefused` (command ``"SC"``) in a wait state, on a mismatch with
        ``expected``, or when the successor is not in the current mode (Execute in Manual or
        Maintenance has no SC: it runs until Stop).
        """
        with self._cond:
            source = self._state
            if expected is not None and source != expected:
                raise CommandRefused(
                    source,
                    SC,
                    f"state complete for {expected.value} refused: state is now {source.value}",
                )
            target = STATE_COMPLETE.get(source)
            if target is None:
                raise CommandRefused(
                    source, SC, f"state complete refused in wait state {source.value}"
                )
            if target not in MODE_STATES[self._mode]:
                raise CommandRefused(
                    source,
                    SC,
                    f"state complete refused in state {source.value}: mode {self._mode.value} "
                    f"has no state {target.value}",
                )
            self._move(source, target, SC, reason)
            return target

    #: Alias of :meth:`complete_transition` (PackML's name).
    state_complete = complete_transition

    def set_mode(self, mode: Mode | str, reason: str = "") -> None:
        """Change the mode; only in Stopped, Idle or Aborted (else :class:`ModeRefused`)."""
        new = Mode.parse(mode)
        with self._cond:
            if new == self._mode:
                return
            if self._state not in MODE_CHANGE_STATES:
                allowed = ", ".join(s.value for s in State if s in MODE_CHANGE_STATES)
                raise ModeRefused(
                    self._state,
                    None,
                    f"mode change to {new.value} refused in state {self._state.value}: "
                    f"allowed only in {allowed}",
                )
            self._mode = new
            self._notify(Transition(self._state, self._state, "mode", new, self._clock(), reason))
            self._cond.notify_all()

    # ---- observing -----------------------------------------------------------------------

    def on_change(self, listener: Listener) -> Callable[[], None]:
        """Call ``listener(transition)`` after every change; returns a function that removes it.

        A listener that raises is logged and does not stop the others or the transition.
        """
        with self._cond:
            self._listeners.append(listener)

        def remove() -> None:
            with self._cond:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return remove

    def add_guard(self, guard: Guard) -> Callable[[], None]:
        """Add a permissive check run for every otherwise-legal command; returns a remover.

        ``guard(state, command)`` returns ``None`` to allow, or a reason string to refuse.
        """
        with self._cond:
            self._guards.append(guard)

        def remove() -> None:
            with self._cond:
                if guard in self._guards:
                    self._guards.remove(guard)

        return remove

    def wait_for(self, states: Iterable[State] | State, timeout: float) -> State:
        """Block until the state is one of ``states``; return it.

        ``timeout`` is real seconds (the only real-time wait here); raises
        :class:`StateTimeoutError` naming the wanted and the current state.
        """
        wanted = {states} if isinstance(states, State) else set(states)
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._state not in wanted:
                left = deadline - time.monotonic()
                if left <= 0:
                    names = ", ".join(sorted(s.value for s in wanted))
                    raise StateTimeoutError(
                        f"state {self._state.value} after {timeout} s; waited for {names}"
                    )
                self._cond.wait(left)
            return self._state

    # ---- internals -----------------------------------------------------------------------

    def _target(self, source: State, cmd: Command) -> State | None:
        target = TRANSITIONS.get((source, cmd))
        if target is None or target not in MODE_STATES[self._mode]:
            return None
        return target

    def _guard_reason(self, cmd: Command) -> str | None:
        for guard in list(self._guards):
            why = guard(self._state, cmd)
            if why:
                return why
        return None

    def _move(self, source: State, target: State, cause: Command | str, reason: str) -> None:
        self._state = target
        self._since = self._clock()
        self._notify(Transition(source, target, cause, self._mode, self._since, reason))
        self._cond.notify_all()

    def _notify(self, transition: Transition) -> None:
        for listener in list(self._listeners):
            try:
                listener(transition)
            except Exception:
                log.exception("state listener %r failed on %s", listener, transition)
