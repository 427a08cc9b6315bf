"""The station's alarm table and its set/clear rule, for the line adapters (SECS/GEM S5F1 and
collection events; the OPC UA PackML ``Admin.Alarm`` list).

One alarm per :class:`controller.vocabulary.FaultClass`, ALID 1.. in the enum's order. An alarm
is *set* when a fault of its class is recorded, and *cleared* when the station is past it: a
unit placed after it, or a transition into Execute (production resumed, e.g. after Unhold),
Resetting (Reset) or Clearing (Clear after an abort). :class:`AlarmTracker` applies that rule
to :class:`controller.station.access.StationEvent` s and returns the changes; it keeps no
clock of its own (event times are the events').

ALCD categories (SEMI E5, bits 1..7 of ALCD; bit 8 = set): 1 personal safety, 2 equipment
safety, 4 parameter control error, 5 irrecoverable error, 6 equipment status warning,
7 attention flags, 8 data integrity.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from controller.vocabulary import FaultClass

__all__ = ["ALARMS", "CLEARING_STATES", "AlarmChange", "AlarmDef", "AlarmTracker"]

#: ALTX (alarm text) is at most this long in SEMI E5.
ALTX_MAX = 120


@dataclass(frozen=True)
class AlarmDef:
    """One alarm: ``alid`` (U4), the fault class it stands for, ALCD category, short name."""

    alid: int
    fault_class: FaultClass
    category: int
    name: str


_CATEGORY: Mapping[FaultClass, int] = {
    FaultClass.INTERLOCK: 1,
    FaultClass.CRASH: 2,
    FaultClass.DRIVE_ALARM: 2,
    FaultClass.VACUUM_LOST: 2,
    FaultClass.SOFTWARE: 5,
    FaultClass.JOURNAL: 8,
    FaultClass.CALIBRATION_DRIFT: 4,
    FaultClass.WAFER_MAP: 4,
    FaultClass.PLACE_VERIFY: 4,
    FaultClass.DIE_ON_NOZZLE: 2,
}

#: Every alarm, ALID 1.. in FaultClass order; category 6 (status warning) unless listed.
ALARMS: tuple[AlarmDef, ...] = tuple(
    AlarmDef(i + 1, fc, _CATEGORY.get(fc, 6), fc.value) for i, fc in enumerate(FaultClass))
_BY_CLASS = {a.fault_class.value: a for a in ALARMS}

#: Entering one of these states clears every set alarm.
CLEARING_STATES = frozenset({"Execute", "Resetting", "Clearing"})


@dataclass(frozen=True)
class AlarmChange:
    """An alarm set (``on``) or cleared; ``text`` the ALTX (≤ 120 chars), ``time`` wall s,
    ``fault_id`` the journal's fault row that set it (0 when unknown)."""

    alarm: AlarmDef
    on: bool
    text: str
    time: float
    fault_id: int = 0


class AlarmTracker:
    """The set alarms; feed it every station event with :meth:`apply`."""

    def __init__(self) -> None:
        self._set: dict[int, AlarmChange] = {}

    @property
    def active(self) -> list[AlarmChange]:
        """The set alarms, by ALID."""
        return [self._set[k] for k in sorted(self._set)]

    def is_set(self, alid: int) -> bool:
        """Whether alarm ``alid`` is set."""
        return alid in self._set

    def apply(self, kind: str, data: Mapping[str, Any], time: float) -> list[AlarmChange]:
        """The alarm changes one event (``kind``, ``data``, wall ``time``) makes."""
        if kind == "fault":
            alarm = _BY_CLASS.get(str(data.get("fault_class", "")))
            if alarm is None or alarm.alid in self._set:
                return []
            text = f"{alarm.name}: {data.get('message', '')}"[:ALTX_MAX]
            change = AlarmChange(alarm, True, text, time, int(data.get("fault_id") or 0))
            self._set[alarm.alid] = change
            return [change]
        clears = ((kind == "state" and data.get("target") in CLEARING_STATES
                   and data.get("source") != data.get("target"))
                  or (kind == "unit" and data.get("result") == "placed"))
        if not clears:
            return []
        out = [AlarmChange(c.alarm, False, c.text, time, c.fault_id) for c in self.active]
        self._set.clear()
        return out
