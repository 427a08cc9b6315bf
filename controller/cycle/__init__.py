"""The pick-then-place cycle: unit model, step context, steps, runner, motion, fault classes.

Modules: :mod:`~controller.cycle.model` (unit, targets, settings, errors),
:mod:`~controller.cycle.context` (what the steps act on), :mod:`~controller.cycle.steps`,
:mod:`~controller.cycle.runner` (:class:`Cycle`), :mod:`~controller.cycle.motion`,
:mod:`~controller.cycle.faults` (exception -> fault class).
"""

from controller.cycle.context import CycleContext, Deadline
from controller.cycle.model import (
    STEP_NAMES,
    CycleError,
    CycleInterrupted,
    CycleSettings,
    DieTarget,
    NozzleReference,
    Pose,
    SiteTarget,
    StepTimeoutError,
    UnitState,
)
from controller.cycle.runner import Cycle

__all__ = [
    "STEP_NAMES",
    "Cycle",
    "CycleContext",
    "CycleError",
    "CycleInterrupted",
    "CycleSettings",
    "Deadline",
    "DieTarget",
    "NozzleReference",
    "Pose",
    "SiteTarget",
    "StepTimeoutError",
    "UnitState",
]
