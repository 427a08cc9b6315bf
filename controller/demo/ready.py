"""A running simulator's ready line -> the station's ``[drivers]`` config and time scale.

``chipcell-sim`` prints one JSON line ``{"event": "ready", ...}`` naming every endpoint (save
it: ``chipcell-sim > ready.json``). :func:`read_ready` reads it back with a clear error for a
missing, empty or foreign file; :func:`sim_drivers` builds the drivers config of the
simulator's machine on those endpoints (Modbus TCP for X/Y, socketcand for Z/theta by default).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from drivers.config import DriversConfig


class ReadyFileError(ValueError):
    """The ready file is missing, empty, or not a simulator's ready line (message names it)."""


def read_ready(path: Path) -> dict[str, Any]:
    """The simulator's ready line (first line of ``path``, JSON) as a dict."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise ReadyFileError(f"--ready {path}: cannot read it ({exc.strerror})") from exc
    if not lines:
        raise ReadyFileError(f"--ready {path}: the file is empty (is chipcell-sim running?)")
    try:
        ready = json.loads(lines[0])
    except json.JSONDecodeError as exc:
        raise ReadyFileError(f"--ready {path}: first line is not JSON: {exc}") from exc
    if not isinstance(ready, dict) or ready.get("event") != "ready":
        raise ReadyFileError(f"--ready {path}: first line is not the simulator's ready line")
    return ready


def sim_drivers(ready: dict[str, Any], *, modbus: str = "tcp", can: str = "socketcand"
                ) -> DriversConfig:
    """The drivers config of the simulator whose ready line is ``ready``."""
    return DriversConfig.for_sim(ready, modbus=modbus, can=can)


def sim_time_scale(ready: dict[str, Any]) -> float:
    """The simulator's time scale (machine s per wall s) from its ready line."""
    scale = ready.get("time_scale", 1.0)
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not scale > 0:
        raise ReadyFileError(f"ready line: time_scale must be a number > 0, got {scale!r}")
    return float(scale)
