"""Named fault-injection profiles for ``chipcell demo --faults PROFILE`` and the fault tests.

A profile is a list of :class:`Trigger` s. A trigger fires when the cycle starts a given step
for the n-th time in the job (counted over all units, 1-based) and runs its actions in order,
in a thread of its own (so it may wait for the station to reach a state while the cycle runs):

- ``("fault", {...})``: a fault command to the simulator's control endpoint (``sim/faults.py``
  kinds: ``die_missing``, ``camera_missing``, ``vacuum_leak``, ``drive_alarm``, ``door``, ...);
  the die id ``"{die}"`` is replaced by the die of the unit that fired the trigger;
- ``("wait_state", "Held")``: wait (up to 60 s) until the state machine is in that state;
- ``("command", "Unhold")``: a PackML command, as an operator would give it;
- ``("sleep", s)``: wait ``s`` wall seconds;
- ``("wait_step", name)``: wait until the cycle starts step ``name`` again.

Leading ``fault`` actions are sent before the step goes on (so they act within it); the rest
runs in the trigger's thread.

The controller talks to the simulator only over its documented loopback TCP control protocol
(one JSON object per line), never by importing it.

Profiles: ``none``; ``light`` (a die gone at pick, a lost camera frame, a vacuum that does not
build up once -> retried); ``door`` (door opened during a move, closed, Unhold); ``estop``
(e-stop: Abort, then release, Clear, Reset, Start); ``drive_alarm`` (an X alarm: Abort, then
Clear, Reset, Start); ``drop`` (vacuum lost in the air: the die is dropped).
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

Action = tuple[str, Any]


class FaultProfileError(ValueError):
    """Unknown profile name (the message lists the known ones)."""


@dataclass(frozen=True)
class Trigger:
    """Fire ``actions`` when step ``step`` starts for the ``nth`` time in the job."""

    step: str
    nth: int
    actions: tuple[Action, ...]


PROFILES: dict[str, tuple[Trigger, ...]] = {
    "none": (),
    "light": (
        Trigger("move_to_pick", 2, (("fault", {"kind": "die_missing", "die": "{die}"}),)),
        Trigger("locate_die", 4, (("fault", {"kind": "camera_missing", "camera": "top",
                                             "count": 1}),)),
        Trigger("pick", 6, (("fault", {"kind": "vacuum_leak", "kpa": 50.0}),
                            ("wait_step", "move_to_die"),
                            ("fault", {"kind": "vacuum_leak", "kpa": 0.0}))),
    ),
    "door": (
        Trigger("move_to_site", 3, (
            ("fault", {"kind": "door", "open": True}),
            ("wait_state", "Held"),
            ("sleep", 0.3),
            ("fault", {"kind": "door", "open": False}),
            ("sleep", 0.3),
            ("command", "Unhold"),
        )),
    ),
    "estop": (
        Trigger("move_to_site", 3, (
            ("fault", {"kind": "estop", "on": True}),
            ("wait_state", "Aborted"),
            ("fault", {"kind": "estop", "on": False}),
            ("sleep", 0.3),
            ("command", "Clear"),
            ("wait_state", "Stopped"),
            ("command", "Reset"),
            ("wait_state", "Idle"),
            ("command", "Start"),
        )),
    ),
    "drive_alarm": (
        Trigger("move_to_site", 2, (
            ("fault", {"kind": "drive_alarm", "axis": "x", "code": 0x30}),
            ("wait_state", "Aborted"),
            ("command", "Clear"),
            ("wait_state", "Stopped"),
            ("command", "Reset"),
            ("wait_state", "Idle"),
            ("command", "Start"),
        )),
    ),
    "drop": (
        Trigger("move_to_site", 2, (("fault", {"kind": "vacuum_leak", "kpa": 50.0}),
                                    ("wait_step", "move_to_die"),
                                    ("fault", {"kind": "vacuum_leak", "kpa": 0.0}))),
    ),
}


def profile(name: str) -> tuple[Trigger, ...]:
    """The triggers of profile ``name`` (FaultProfileError if unknown)."""
    try:
        return PROFILES[name]
    except KeyError:
        raise FaultProfileError(
            f"--faults: unknown profile {name!r}; known: {', '.join(PROFILES)}"
        ) from None


class SimControl:
    """Client of the simulator's loopback control endpoint (one JSON object per line)."""

    def __init__(self, host: str, port: int, timeout: float = 5.0) -> None:
        self._sock = socket.create_connection((host, port), timeout=timeout)
        self._file = self._sock.makefile("rwb")
        self._lock = threading.Lock()

    def send(self, message: Mapping[str, Any]) -> dict[str, Any]:
        """Send one command; return the reply (ValueError if the sim says ``ok: false``)."""
        with self._lock:
            self._file.write(json.dumps(dict(message)).encode() + b"\n")
            self._file.flush()
            line = self._file.readline()
        if not line:
            raise ConnectionError("sim control endpoint closed the connection")
        reply: dict[str, Any] = json.loads(line)
        if not reply.get("ok"):
            raise ValueError(f"sim control refused {dict(message)}: {reply.get('error')}")
        return reply

    def fault(self, **command: Any) -> dict[str, Any]:
        return self.send({"cmd": "fault", **command})

    def close(self) -> None:
        with self._lock:
            self._file.close()
            self._sock.close()


class FaultInjector:
    """A cycle observer that fires a profile's triggers; ``close()`` joins its threads.

    ``send(command)`` delivers a fault command; ``machine`` is the station's state machine
    (for ``wait_state`` / ``command`` actions), set later with :meth:`attach` if need be.
    """

    def __init__(self, triggers: Sequence[Trigger], send: Callable[[dict[str, Any]], Any],
                 machine: Any = None, log: Callable[[str], None] = lambda m: None) -> None:
        self.triggers = list(triggers)
        self.send = send
        self.machine = machine
        self.log = log
        self.counts: dict[str, int] = {}
        self.fired: list[tuple[str, int, str]] = []
        self.errors: list[str] = []
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._cond = threading.Condition()

    def attach(self, machine: Any) -> None:
        self.machine = machine

    def step_started(self, unit: Any, step: str) -> None:
        n = self.counts[step] = self.counts.get(step, 0) + 1
        for trig in self.triggers:
            if trig.step == step and trig.nth == n:
                die = getattr(getattr(unit, "die", None), "die_id", "")
                self.fired.append((step, n, die))
                actions = list(trig.actions)
                while actions and actions[0][0] == "fault":
                    self._do(trig, actions.pop(0), die)
                if actions:
                    thread = threading.Thread(target=self._run, args=(trig, actions, die),
                                              name=f"fault-{step}-{n}", daemon=True)
                    self._threads.append(thread)
                    thread.start()
        with self._cond:
            self._cond.notify_all()

    def step_done(self, unit: Any, step: str, seconds: float) -> None:
        pass

    def unit_verified(self, unit: Any) -> None:
        pass

    def _run(self, trig: Trigger, actions: list[Action], die: str) -> None:
        for action in actions:
            if self._stop.is_set() or not self._do(trig, action, die):
                return

    def _do(self, trig: Trigger, action: Action, die: str) -> bool:
        kind, arg = action
        try:
            if kind == "fault":
                cmd = {k: (v.replace("{die}", die) if isinstance(v, str) else v)
                       for k, v in dict(arg).items()}
                self.send({"cmd": "fault", **cmd})
                self.log(f"injected fault {cmd}")
            elif kind == "wait_state":
                self._wait_state(str(arg))
            elif kind == "wait_step":
                self._wait_step(str(arg))
            elif kind == "command":
                if self.machine is None:
                    raise RuntimeError("no state machine attached")
                self.machine.command(str(arg), "fault profile operator")
                self.log(f"operator command {arg}")
            elif kind == "sleep":
                self._stop.wait(float(arg))
            else:
                raise ValueError(f"unknown action {kind!r}")
        except Exception as exc:
            self.errors.append(f"{trig.step}#{trig.nth} {kind} {arg}: {exc}")
            self.log(f"fault profile action failed: {kind} {arg}: {exc}")
            return False
        return True

    def _wait_step(self, step: str, timeout: float = 60.0) -> None:
        with self._cond:
            start = self.counts.get(step, 0)
            if not self._cond.wait_for(
                lambda: self.counts.get(step, 0) > start or self._stop.is_set(), timeout
            ):
                raise TimeoutError(f"step {step} not started again within {timeout} s")

    def _wait_state(self, name: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not self._stop.is_set():
            if self.machine is not None and str(self.machine.state.value) == name:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(f"state {name} not reached within {timeout} s")
            time.sleep(0.01)

    def close(self, timeout: float = 10.0) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for thread in self._threads:
            thread.join(timeout)
