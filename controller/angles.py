"""Angle folding shared by the calibration model, die vision and the cycle (degrees)."""

from __future__ import annotations


def wrap180(angle: float) -> float:
    """Angle folded into (-180, 180]."""
    a = (angle + 180.0) % 360.0 - 180.0
    return 180.0 if a == -180.0 else a


def fold90(angle: float) -> float:
    """Angle of a 4-fold symmetric shape (a square, a cross) folded into (-45, 45]."""
    a = (angle + 45.0) % 90.0 - 45.0
    return 45.0 if a == -45.0 else a
