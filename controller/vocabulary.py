"""The station's one vocabulary: fault classes and unit results.

Every fault the controller raises, journals or shows has a :class:`FaultClass` (the keys of the
``[faults]`` policy table in station.toml); every unit ends with a :class:`UnitResult`. Both are
``StrEnum`` s, so their values are the strings stored in the journal and shown in reports.
"""

from __future__ import annotations

from enum import StrEnum

__all__ = ["FINAL_RESULTS", "FaultClass", "UnitResult"]


class FaultClass(StrEnum):
    """A named fault; the value is the station.toml ``[faults]`` key."""

    VACUUM_NOT_REACHED = "vacuum_not_reached"  # no vacuum after pick: the die did not seal
    VACUUM_LOST = "vacuum_lost"  # vacuum lost with a die in the air: dropped
    DIE_NOT_FOUND = "die_not_found"  # no die at its mapped wafer position
    DIE_ON_NOZZLE = "die_on_nozzle"  # die still on the nozzle after release, or its
    #                                  measured correction on the nozzle is out of bounds
    CROSS_NOT_FOUND = "cross_not_found"  # no cross mark at the site
    PLACE_VERIFY = "place_verify"  # placed die not found at its site, or out of tolerance
    CAMERA_FRAME = "camera_frame"  # no frame / black frame after the in-step retries
    VISION = "vision"  # a vision function failed on a frame (error, not "not found")
    WAFER_MAP = "wafer_map"  # reference dies do not fit the map; consecutive not-found dies
    CALIBRATION_DRIFT = "calibration_drift"  # fiducial drifted beyond the tolerance
    STEP_TIMEOUT = "step_timeout"  # a cycle step exceeded its timeout
    INDEX = "index"  # substrate strip index not done in time
    INTERLOCK = "interlock"  # door, e-stop, supply, IO lost
    SEQUENCE = "sequence"  # a step found no result of an earlier step
    JOURNAL = "journal"  # the journal could not be written
    SOFTWARE = "software"  # an unexpected error in the controller (a bug)
    COMMUNICATION = "communication"  # no reply from a part after the driver's retries
    DRIVER = "driver"  # any other driver error
    DRIVE_ALARM = "drive_alarm"  # a drive in alarm (incl. CANopen EMCY, watchdog)
    CRASH = "crash"  # a drive's following error: the axis was obstructed (collision)


class UnitResult(StrEnum):
    """What became of a die. ``pending`` until the cycle decides; every other value is final."""

    PENDING = "pending"
    PLACED = "placed"  # on its site
    SKIPPED_BAD = "skipped_bad"  # inked die (or on the recipe's bad list), left on the wafer
    MISSING = "missing"  # no die found at its wafer position (after the policy's retries)
    SKIPPED = "skipped"  # skipped by the recipe skip list or by fault policy (left on the wafer)
    PICK_FAILED = "pick_failed"  # no vacuum after the pick retries; die left on the wafer
    DROPPED = "dropped"  # lost from the nozzle (vacuum lost in the air)
    FAILED = "failed"  # gave up on it for another reason (see ``reason``)


FINAL_RESULTS = frozenset(UnitResult) - {UnitResult.PENDING}
