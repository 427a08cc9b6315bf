"""Pure GEM model of the station for the SECS/GEM adapter: ids, remote commands and their
HCACK, and the station events -> collection events mapping. No I/O; :mod:`.secs` sends.

Remote commands (S2F41 RCMD -> PackML command), answered with HCACK (SEMI E5):

=========  ================================  ==================================================
RCMD       station command                   HCACK
=========  ================================  ==================================================
START      Start                             0 done; 2 not now (state, interlock); 5 running
STOP       Stop                              0; 2 not now; 5 already Stopping/Stopped
PAUSE      Hold                              0; 2 not now; 5 already Holding/Held
RESUME     Unhold (Held) / Unsuspend         0; 2 not now; 5 already executing
ABORT      Abort                             0; 2 not now; 5 already Aborting/Aborted
RESET      Reset                             0; 2 not now
CLEAR      Clear                             0; 2 not now
PP-SELECT  (PPID = recipe name) select       0 selected as the next job; 3 PPID missing /
                                             unknown / invalid; 2 not in a state that allows
                                             it (Stopped, Idle, Complete, Aborted), with the
                                             reason
=========  ================================  ==================================================

Any RCMD not listed: HCACK 1. A parameter a command does not take: HCACK 3. Every command
in a control state other than ONLINE REMOTE: HCACK 2.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from controller.station.states import Command, State

__all__ = [
    "CE",
    "DV",
    "HCACK",
    "RCMDS",
    "SV",
    "CollectionEventDef",
    "EventMapper",
    "Outgoing",
    "plan_command",
]


class HCACK:
    """S2F42 host command acknowledge codes (SEMI E5)."""

    OK = 0
    INVALID_COMMAND = 1
    CANNOT_PERFORM_NOW = 2
    PARAMETER_INVALID = 3
    ALREADY_IN_CONDITION = 5


class SV:
    """Status variable ids (1001..1005 are secsgem's own: Clock, ControlState,
    EventsEnabled, AlarmsEnabled, AlarmsSet)."""

    PACKML_STATE = 2001       # U4, TR88 state number
    PACKML_STATE_NAME = 2002  # A, e.g. "Execute"
    UNIT_MODE = 2003          # A, Produce / Maintenance / Manual
    PP_EXEC_NAME = 2004       # A, the loaded job's recipe (job id)
    UNITS_PLACED = 2005       # U4
    UNITS_PROCESSED = 2006    # U4, units with a final result
    UNITS_DEFECTIVE = 2007    # U4, pick failed + dropped + failed
    UPH = 2008                # F4, placed units per hour


class DV:
    """Data value ids: the values an event carries (reported as they were at the event)."""

    JOB_ID = 3001        # A
    WAFER_ID = 3002      # A
    UNIT_ID = 3003       # U4
    DIE_ID = 3004        # A
    SITE_ID = 3005       # A
    POST_DX_UM = 3006    # F8 µm (L[0] when the place was not verified)
    POST_DY_UM = 3007    # F8 µm
    POST_DTHETA_DEG = 3008  # F8 degrees
    ALID = 3009          # U4
    ALTX = 3010          # A
    STATE = 3011         # A, the state entered
    PREVIOUS_STATE = 3012  # A, the state left
    PPID = 3013          # A
    UNITS_PLACED = 3014  # U4, placed when the event happened
    PP_CHANGE_STATUS = 3015  # U1: 1 created, 2 edited (E30 process program change)


@dataclass(frozen=True)
class CollectionEventDef:
    """A collection event: ``ceid``, name and the data values it can report."""

    ceid: int
    name: str
    dvs: tuple[int, ...]


class CE:
    """Collection event ids (1 EquipmentOffline, 2 ControlStateLocal, 3 ControlStateRemote
    are secsgem's control state events)."""

    STATE_CHANGED = 100
    JOB_STARTED = 101
    WAFER_LOADED = 102
    UNIT_PLACED = 103
    WAFER_DONE = 104
    JOB_COMPLETE = 105
    ALARM_SET = 106
    ALARM_CLEARED = 107
    PP_SELECTED = 108
    PP_CHANGED = 109

    ALL: tuple[CollectionEventDef, ...] = (
        CollectionEventDef(STATE_CHANGED, "PackMLStateChanged", (DV.PREVIOUS_STATE, DV.STATE)),
        CollectionEventDef(JOB_STARTED, "JobStarted", (DV.JOB_ID,)),
        CollectionEventDef(WAFER_LOADED, "WaferLoaded", (DV.JOB_ID, DV.WAFER_ID)),
        CollectionEventDef(UNIT_PLACED, "UnitPlaced", (
            DV.JOB_ID, DV.WAFER_ID, DV.UNIT_ID, DV.DIE_ID, DV.SITE_ID, DV.POST_DX_UM,
            DV.POST_DY_UM, DV.POST_DTHETA_DEG)),
        CollectionEventDef(WAFER_DONE, "WaferDone", (DV.JOB_ID, DV.WAFER_ID, DV.UNITS_PLACED)),
        CollectionEventDef(JOB_COMPLETE, "JobComplete", (DV.JOB_ID, DV.UNITS_PLACED)),
        CollectionEventDef(ALARM_SET, "AlarmSet", (DV.ALID, DV.ALTX)),
        CollectionEventDef(ALARM_CLEARED, "AlarmCleared", (DV.ALID, DV.ALTX)),
        CollectionEventDef(PP_SELECTED, "PPSelected", (DV.PPID,)),
        CollectionEventDef(PP_CHANGED, "ProcessProgramChanged", (DV.PPID, DV.PP_CHANGE_STATUS)),
    )


#: RCMD -> station command (PP-SELECT is handled apart: it takes PPID).
RCMDS: Mapping[str, tuple[Command, ...]] = {
    "START": (Command.START,),
    "STOP": (Command.STOP,),
    "PAUSE": (Command.HOLD,),
    "RESUME": (Command.UNHOLD, Command.UNSUSPEND),
    "ABORT": (Command.ABORT,),
    "RESET": (Command.RESET,),
    "CLEAR": (Command.CLEAR,),
}
PP_SELECT = "PP-SELECT"

#: States in which a command is "already done" (HCACK 5).
_ALREADY: Mapping[str, frozenset[State]] = {
    "START": frozenset({State.STARTING, State.EXECUTE}),
    "STOP": frozenset({State.STOPPING, State.STOPPED}),
    "PAUSE": frozenset({State.HOLDING, State.HELD}),
    "RESUME": frozenset({State.EXECUTE, State.UNHOLDING, State.UNSUSPENDING}),
    "ABORT": frozenset({State.ABORTING, State.ABORTED}),
}


@dataclass(frozen=True)
class CommandPlan:
    """What to do for an RCMD: ``command`` to issue (None: answer ``hcack`` at once),
    ``reason`` for the log and the host's terminal."""

    hcack: int
    command: Command | None = None
    reason: str = ""


def plan_command(rcmd: str, params: Mapping[str, Any], state: State, remote: bool,
                 legal: frozenset[Command]) -> CommandPlan:
    """The plan for RCMD ``rcmd`` with ``params`` in ``state`` (``remote``: control state
    ONLINE REMOTE; ``legal``: the commands the state table and mode accept now)."""
    if rcmd not in RCMDS and rcmd != PP_SELECT:
        return CommandPlan(HCACK.INVALID_COMMAND, reason=f"unknown remote command {rcmd!r}; "
                           f"commands: {', '.join([*RCMDS, PP_SELECT])}")
    if not remote:
        return CommandPlan(HCACK.CANNOT_PERFORM_NOW,
                           reason=f"{rcmd} refused: the equipment is not ONLINE REMOTE")
    if rcmd == PP_SELECT:
        extra = sorted(set(params) - {"PPID"})
        if extra or "PPID" not in params:
            return CommandPlan(HCACK.PARAMETER_INVALID,
                               reason="PP-SELECT takes exactly one parameter, PPID")
        return CommandPlan(HCACK.OK)
    if params:
        return CommandPlan(HCACK.PARAMETER_INVALID,
                           reason=f"{rcmd} takes no parameters, got {', '.join(sorted(params))}")
    for command in RCMDS[rcmd]:
        if command in legal:
            return CommandPlan(HCACK.OK, command)
    if state in _ALREADY.get(rcmd, frozenset()):
        return CommandPlan(HCACK.ALREADY_IN_CONDITION,
                           reason=f"{rcmd}: the station is already {state.value}")
    names = ", ".join(c.value for c in RCMDS[rcmd])
    return CommandPlan(HCACK.CANNOT_PERFORM_NOW,
                       reason=f"{rcmd} ({names}) refused in state {state.value}")


@dataclass(frozen=True)
class Outgoing:
    """One collection event to report: ``ceid`` and the data values at the event."""

    ceid: int
    values: dict[int, Any]


def _um(mm: Any) -> float | None:
    if mm is None:
        return None
    value = float(mm) * 1000.0
    return value if math.isfinite(value) else None


@dataclass
class EventMapper:
    """Station events -> collection events.

    - PackMLStateChanged on every state transition (not on mode changes);
    - JobStarted on Starting -> Execute; JobComplete on entering Complete; both name the job
      of the journal's last ``job_loaded`` event (a station runs job after job: the wafer
      and the placed count start over with each);
    - WaferLoaded on the journal's ``wafer_mapped`` event (the wafer is on the chuck and
      mapped); WaferDone on ``wafer_request`` (the wafer has no dies left for the job) or,
      for the wafer in work, when the job completes;
    - UnitPlaced once per placed unit, when its post-place offsets are recorded (the verify
      runs while the next unit moves); without a verify, when the next unit is finished or
      the state changes, with L[0] offsets.
    """

    job_id: str = ""
    wafer_id: str = ""
    placed: int = 0
    _reported: set[int] = field(default_factory=set)
    _waiting: dict[int, dict[str, Any]] = field(default_factory=dict)
    _done_wafers: set[str] = field(default_factory=set)

    def apply(self, kind: str, data: Mapping[str, Any]) -> list[Outgoing]:
        """The collection events one station event (``kind``, ``data``) makes."""
        if kind == "state":
            return self._state(data)
        if kind == "unit":
            return self._unit(data)
        if kind == "event":
            return self._event(data)
        return []

    def _state(self, data: Mapping[str, Any]) -> list[Outgoing]:
        source, target = str(data.get("source", "")), str(data.get("target", ""))
        if source == target:  # a mode change
            return []
        out = self._flush()
        out.append(Outgoing(CE.STATE_CHANGED, {DV.PREVIOUS_STATE: source, DV.STATE: target}))
        if source == State.STARTING.value and target == State.EXECUTE.value:
            out.append(Outgoing(CE.JOB_STARTED, {DV.JOB_ID: self.job_id}))
        if target == State.COMPLETE.value:
            if self.wafer_id and self.wafer_id not in self._done_wafers:
                out.append(self._wafer_done(self.wafer_id))
            out.append(Outgoing(CE.JOB_COMPLETE, {DV.JOB_ID: self.job_id,
                                                  DV.UNITS_PLACED: self.placed}))
        return out

    def _unit(self, data: Mapping[str, Any]) -> list[Outgoing]:
        out: list[Outgoing] = []
        unit_id = int(data.get("unit_id") or 0)
        if data.get("job_id"):
            self.job_id = str(data["job_id"])
        if data.get("wafer_id"):
            self.wafer_id = str(data["wafer_id"])
        result = data.get("result")
        if result not in (None, "pending"):
            # a later unit finished: the verify of every earlier one has run
            out.extend(self._flush(before=unit_id))
        if result != "placed" or unit_id in self._reported:
            return out
        if data.get("post_dx_mm") is None:
            self._waiting[unit_id] = dict(data)
            return out
        self._waiting.pop(unit_id, None)
        out.append(self._placed(data))
        return out

    def _event(self, data: Mapping[str, Any]) -> list[Outgoing]:
        kind, ref = str(data.get("kind", "")), str(data.get("ref", ""))
        if kind == "job_loaded" and ref:
            self.job_id, self.wafer_id, self.placed = ref, "", 0
            self._waiting.clear()
            self._done_wafers.clear()
            return []
        if data.get("job_id"):
            self.job_id = str(data["job_id"])
        if kind == "wafer_mapped" and ref:
            self.wafer_id = ref
            return [Outgoing(CE.WAFER_LOADED, {DV.JOB_ID: self.job_id, DV.WAFER_ID: ref})]
        if kind == "wafer_request" and ref and ref not in self._done_wafers:
            return [*self._flush(), self._wafer_done(ref)]
        return []

    def _wafer_done(self, wafer_id: str) -> Outgoing:
        self._done_wafers.add(wafer_id)
        return Outgoing(CE.WAFER_DONE, {DV.JOB_ID: self.job_id, DV.WAFER_ID: wafer_id,
                                        DV.UNITS_PLACED: self.placed})

    def _placed(self, data: Mapping[str, Any]) -> Outgoing:
        unit_id = int(data.get("unit_id") or 0)
        self._reported.add(unit_id)
        self.placed += 1
        theta = data.get("post_dtheta_deg")
        return Outgoing(CE.UNIT_PLACED, {
            DV.JOB_ID: str(data.get("job_id") or self.job_id),
            DV.WAFER_ID: str(data.get("wafer_id") or ""),
            DV.UNIT_ID: unit_id,
            DV.DIE_ID: str(data.get("die_id") or ""),
            DV.SITE_ID: str(data.get("site_id") or ""),
            DV.POST_DX_UM: _um(data.get("post_dx_mm")),
            DV.POST_DY_UM: _um(data.get("post_dy_mm")),
            DV.POST_DTHETA_DEG: None if theta is None else float(theta),
        })

    def _flush(self, before: int | None = None) -> list[Outgoing]:
        ids = sorted(u for u in self._waiting if before is None or u < before)
        return [self._placed(self._waiting.pop(u)) for u in ids]
