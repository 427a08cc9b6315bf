"""Fault policy: for each fault class, retry N times, then a fallback (skip the unit, Hold, Abort).

The ``[faults]`` table of station.toml overrides the defaults per class. Each entry is either a
table or a short string::

    [faults]
    vacuum_not_reached = { retries = 2, then = "skip_unit" }   # no vacuum after pick
    drive_alarm = "abort"                                      # = { retries = 0, then = "abort" }
    camera_frame = "retry 3 then hold"
    default = "hold"                                           # any class not listed

Fallbacks: ``skip_unit`` (give up this die, record it, go on with the next), ``hold`` (PackML
Hold: the operator looks, then Unhold), ``stop`` (PackML Stop), ``abort`` (PackML Abort).

Fault classes (:class:`controller.vocabulary.FaultClass`), with the default rule:

==================  ============================================  =====================
class               meaning                                       default
==================  ============================================  =====================
vacuum_not_reached  no vacuum after pick (die did not seal)       retry 2, skip_unit
vacuum_lost         vacuum lost with a die in the air             retry 0, skip_unit
die_not_found       no die at its mapped wafer position           retry 1, skip_unit
die_on_nozzle       die still on the nozzle after release, or     retry 0, hold
                    its nozzle correction beyond the bound
cross_not_found     no cross mark at the site                     retry 2, hold
place_verify        placed die not found, or out of tolerance     retry 0, hold
camera_frame        no frame / bad frame after the step's grabs   retry 3, hold
vision              a vision function failed on a frame           retry 1, hold
wafer_map           the map does not fit its reference dies, or   retry 0, hold
                    too many dies in a row not found
calibration_drift   fiducial drifted beyond the tolerance         retry 0, hold
step_timeout        a cycle step exceeded its timeout             retry 0, hold
index               substrate strip index not done in time        retry 1, hold
interlock           an interlock tripped during a step            retry 0, hold
sequence            a step found no result of an earlier step     retry 0, hold
journal             the journal could not be written              retry 0, abort
software            an unexpected controller error (a bug)        retry 0, abort
communication       no reply from a part after driver retries     retry 2, abort
driver              any other driver error                        retry 0, abort
drive_alarm         a drive in alarm (EMCY, watchdog)             retry 0, abort
crash               a drive's following error (obstruction)       retry 0, abort
==================  ============================================  =====================

Whatever the rule, the cycle first leaves the machine in a known state: the axes stopped and
Z at travel height; the vacuum is left as it is, so a held die stays held.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

from controller.vocabulary import FaultClass

__all__ = [
    "DEFAULT_RULES",
    "Decision",
    "Fallback",
    "FaultClass",
    "FaultPolicy",
    "FaultPolicyError",
    "FaultRule",
]


class FaultPolicyError(ValueError):
    """A bad ``[faults]`` entry; the message starts with the dotted key (``faults.crash: ...``)."""


class Fallback(StrEnum):
    """What to do once the retries are used up."""

    SKIP_UNIT = "skip_unit"
    HOLD = "hold"
    STOP = "stop"
    ABORT = "abort"


@dataclass(frozen=True)
class FaultRule:
    """Retry ``retries`` times (0 = never), then ``then``."""

    retries: int
    then: Fallback

    def __str__(self) -> str:
        return f"retry {self.retries} then {self.then.value}" if self.retries else self.then.value


@dataclass(frozen=True)
class Decision:
    """The policy's answer for one fault occurrence.

    ``action`` is ``"retry"`` or a :class:`Fallback` value; ``attempt`` the 1-based count of this
    fault for this unit; ``retries`` the rule's retry budget. ``str(decision)`` is a short
    text for the journal (``"retry 1/2"``, ``"skip_unit after 2 retries"``, ``"abort"``).
    """

    fault_class: str
    action: str
    attempt: int
    retries: int

    @property
    def retry(self) -> bool:
        """Whether to try the step again."""
        return self.action == "retry"

    def __str__(self) -> str:
        if self.retry:
            return f"retry {self.attempt}/{self.retries}"
        if self.retries:
            return f"{self.action} after {self.retries} retries"
        return self.action


_FC, _FB = FaultClass, Fallback

#: Default rule of every class (see the module table).
DEFAULT_RULES: Mapping[FaultClass, FaultRule] = {
    _FC.VACUUM_NOT_REACHED: FaultRule(2, _FB.SKIP_UNIT),
    _FC.VACUUM_LOST: FaultRule(0, _FB.SKIP_UNIT),
    _FC.DIE_NOT_FOUND: FaultRule(1, _FB.SKIP_UNIT),
    _FC.DIE_ON_NOZZLE: FaultRule(0, _FB.HOLD),
    _FC.CROSS_NOT_FOUND: FaultRule(2, _FB.HOLD),
    _FC.PLACE_VERIFY: FaultRule(0, _FB.HOLD),
    _FC.CAMERA_FRAME: FaultRule(3, _FB.HOLD),
    _FC.VISION: FaultRule(1, _FB.HOLD),
    _FC.WAFER_MAP: FaultRule(0, _FB.HOLD),
    _FC.CALIBRATION_DRIFT: FaultRule(0, _FB.HOLD),
    _FC.STEP_TIMEOUT: FaultRule(0, _FB.HOLD),
    _FC.INDEX: FaultRule(1, _FB.HOLD),
    _FC.INTERLOCK: FaultRule(0, _FB.HOLD),
    _FC.SEQUENCE: FaultRule(0, _FB.HOLD),
    _FC.JOURNAL: FaultRule(0, _FB.ABORT),
    _FC.SOFTWARE: FaultRule(0, _FB.ABORT),
    _FC.COMMUNICATION: FaultRule(2, _FB.ABORT),
    _FC.DRIVER: FaultRule(0, _FB.ABORT),
    _FC.DRIVE_ALARM: FaultRule(0, _FB.ABORT),
    _FC.CRASH: FaultRule(0, _FB.ABORT),
}
#: Rule for a class the policy does not know.
DEFAULT_UNKNOWN = FaultRule(0, _FB.HOLD)

_MAX_RETRIES = 20
_TEXT_RULE = re.compile(r"^\s*(?:retry\s+(\d+)\s+then\s+)?([a-z_]+)\s*$")


def canonical(fault_class: str | FaultClass) -> FaultClass | None:
    """The :class:`FaultClass` named ``fault_class``, or ``None`` if unknown."""
    name = str(fault_class).strip().lower()
    try:
        return FaultClass(name)
    except ValueError:
        return None


def _parse_rule(raw: Any, key: str) -> FaultRule:
    if isinstance(raw, str):
        match = _TEXT_RULE.match(raw.lower())
        if match is None:
            raise FaultPolicyError(
                f"{key}: expected 'FALLBACK' or 'retry N then FALLBACK', got {raw!r}"
            )
        retries, then = int(match.group(1) or 0), match.group(2)
    elif isinstance(raw, Mapping):
        unknown = sorted(set(raw) - {"retries", "then"})
        if unknown:
            raise FaultPolicyError(f"{key}.{unknown[0]}: unknown key (keys: retries, then)")
        if "then" not in raw:
            raise FaultPolicyError(f"{key}.then: missing (one of {_fallback_names()})")
        retries_raw = raw.get("retries", 0)
        if isinstance(retries_raw, bool) or not isinstance(retries_raw, int):
            raise FaultPolicyError(f"{key}.retries: must be an integer, got {retries_raw!r}")
        retries, then = retries_raw, raw["then"]
        if not isinstance(then, str):
            raise FaultPolicyError(f"{key}.then: must be one of {_fallback_names()}")
    else:
        raise FaultPolicyError(f"{key}: must be a string or a table, got {type(raw).__name__}")
    if not 0 <= retries <= _MAX_RETRIES:
        raise FaultPolicyError(f"{key}.retries: must be 0..{_MAX_RETRIES}, got {retries}")
    try:
        fallback = Fallback(then.strip().lower())
    except ValueError:
        raise FaultPolicyError(
            f"{key}.then: unknown fallback {then!r} (one of {_fallback_names()})"
        ) from None
    return FaultRule(retries, fallback)


def _fallback_names() -> str:
    return ", ".join(f.value for f in Fallback)


class FaultPolicy:
    """Fault class -> :class:`FaultRule`; immutable once built."""

    def __init__(
        self,
        rules: Mapping[FaultClass, FaultRule] | None = None,
        default: FaultRule = DEFAULT_UNKNOWN,
    ) -> None:
        self._rules: dict[FaultClass, FaultRule] = dict(DEFAULT_RULES)
        self._rules.update(rules or {})
        self._default = default

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any] | None, section: str = "faults") -> FaultPolicy:
        """Build from the ``[faults]`` table (``None`` or empty: the defaults).

        Unknown class names are rejected (:class:`FaultPolicyError` naming ``faults.<name>``).
        """
        rules: dict[FaultClass, FaultRule] = {}
        default = DEFAULT_UNKNOWN
        for name, raw in (d or {}).items():
            key = f"{section}.{name}"
            if name == "default":
                default = _parse_rule(raw, key)
                continue
            fault_class = canonical(name)
            if fault_class is None:
                known = ", ".join(["default", *(c.value for c in FaultClass)])
                raise FaultPolicyError(f"{key}: unknown fault class (known: {known})")
            rules[fault_class] = _parse_rule(raw, key)
        return cls(rules, default)

    def rule(self, fault_class: str | FaultClass) -> FaultRule:
        """The rule for ``fault_class`` ; unknown classes get the default rule."""
        known = canonical(fault_class)
        return self._default if known is None else self._rules[known]

    def decide(self, fault_class: str | FaultClass, attempt: int) -> Decision:
        """What to do about the ``attempt``-th (1-based) fault of this class for one unit.

        ``retry`` while ``attempt <= retries``, else the rule's fallback.
        """
        if attempt < 1:
            raise ValueError(f"attempt: must be >= 1, got {attempt}")
        rule = self.rule(fault_class)
        action = "retry" if attempt <= rule.retries else rule.then.value
        return Decision(str(fault_class), action, attempt, rule.retries)

    def to_mapping(self) -> dict[str, str]:
        """The whole policy as station.toml strings (for reports)."""
        out = {c.value: str(r) for c, r in self._rules.items()}
        out["default"] = str(self._default)
        return out
