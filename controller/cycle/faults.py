"""Which fault class an exception raised inside a step is (matched by class, never by name)."""

from __future__ import annotations

import logging
from typing import Any

from controller.cycle.model import CycleError, CycleInterrupted, StepTimeoutError, UnitState
from controller.journal import JournalError
from controller.vocabulary import FaultClass
from drivers.errors import (
    CameraError,
    CommunicationTimeout,
    DriveAlarm,
    DriverError,
    InterlockViolation,
    MotionCancelled,
    MotionTimeout,
    ProtocolError,
)

log = logging.getLogger(__name__)

#: drive alarm codes of a following error (AZ 0x10, CiA 402 EMCY 0x8611): the axis could not
#: follow its profile, i.e. it ran into something
FOLLOWING_ERROR_CODES = frozenset({0x10, 0x8611})

#: drive alarm codes of a communication watchdog (CiA 301 heartbeat lost 0x8130, AZ RS-485
#: communication timeout 0x85): the master fell silent; nothing is wrong with the axis itself
WATCHDOG_ALARM_CODES = frozenset({0x8130, 0x85})

#: driver exception class -> fault class, most specific first
DRIVER_FAULTS: tuple[tuple[type[BaseException], FaultClass], ...] = (
    (MotionTimeout, FaultClass.STEP_TIMEOUT),
    (CameraError, FaultClass.CAMERA_FRAME),
    (CommunicationTimeout, FaultClass.COMMUNICATION),
    (ProtocolError, FaultClass.COMMUNICATION),
    (InterlockViolation, FaultClass.INTERLOCK),
    (DriverError, FaultClass.DRIVER),
)


def classify(exc: BaseException, step: str, unit: UnitState) -> CycleError | CycleInterrupted:
    """The fault (or interruption) that ``exc``, raised in ``step`` of ``unit``, stands for.

    Every exception gets a class: an unexpected one is ``software`` (logged with its
    traceback), so nothing escapes the cycle unnamed.
    """
    if isinstance(exc, CycleError | CycleInterrupted):
        return exc
    if isinstance(exc, MotionCancelled):
        return CycleInterrupted(step)
    source: dict[str, Any] = {"die": unit.die.die_id, "site": unit.site.site_id}
    for attr in ("axis", "part", "camera"):
        value = getattr(exc, attr, None)
        if value:
            source[attr] = value
    text = f"{type(exc).__name__}: {exc}"
    if isinstance(exc, DriveAlarm):
        crash = exc.code in FOLLOWING_ERROR_CODES
        return CycleError(FaultClass.CRASH if crash else FaultClass.DRIVE_ALARM, text, step,
                          source)
    if isinstance(exc, StepTimeoutError):
        return CycleError(FaultClass.STEP_TIMEOUT, str(exc), step, source)
    for cls, fault_class in DRIVER_FAULTS:
        if isinstance(exc, cls):
            return CycleError(fault_class, text, step, source)
    if isinstance(exc, JournalError):
        return CycleError(FaultClass.JOURNAL, text, step, source)
    if isinstance(exc, TimeoutError):
        return CycleError(FaultClass.STEP_TIMEOUT, text, step, source)
    log.error("unexpected error in step %s of %s", step, unit.die.die_id, exc_info=exc)
    return CycleError(FaultClass.SOFTWARE, text, step, source)
