"""Opt-in checks against a real station: ``CHIPCELL_STATION_TOML=/path/station.toml pytest -m
hardware tests/integration/test_drivers_hardware.py``. Read-only unless
``CHIPCELL_HW_MOTION=1`` (then it enables, homes Z first, and moves each axis 1 unit and back
within its soft limits)."""

from __future__ import annotations

import os
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.config import DriversConfig
from drivers.station import Station

pytestmark = pytest.mark.hardware

STATION_TOML = os.environ.get("CHIPCELL_STATION_TOML")


@pytest.fixture(scope="module")
def station() -> Iterator[Station]:
    if not STATION_TOML:
        pytest.skip("set CHIPCELL_STATION_TOML to a station.toml to run hardware checks")
    data = tomllib.loads(Path(STATION_TOML).read_text())
    st = Station.connect(DriversConfig.from_mapping(data["drivers"]))
    try:
        yield st
    finally:
        st.close()


def test_every_part_answers(station: Station) -> None:
    for axis in station.axes.values():
        status = axis.status
        assert status.alarm_code == 0, f"{axis.name}: {status.alarm_text}"
    assert station.io.ping().startswith("CHIPCELL-IO")
    station.io.status()
    for cam in station.cameras.values():
        frame = cam.grab(timeout=5.0)
        assert frame.image.ndim == 2 and frame.image.size > 0


@pytest.mark.skipif(os.environ.get("CHIPCELL_HW_MOTION") != "1",
                    reason="set CHIPCELL_HW_MOTION=1 to allow motion")
def test_small_moves(station: Station) -> None:
    station.enable_all()
    station.home_all(timeout=60.0)
    for name, axis in station.axes.items():
        if name == station.guard.z_axis:
            continue
        limits = station.guard.limits[name]
        start = axis.position
        target = start + 1.0 if start + 1.0 <= limits.maximum else start - 1.0
        axis.move_to(target, velocity=limits.max_velocity / 10)
        axis.wait_in_position(30.0)
        assert axis.position == pytest.approx(target, abs=max(axis.tolerance, 0.01))
        axis.move_to(start, velocity=limits.max_velocity / 10)
        axis.wait_in_position(30.0)
