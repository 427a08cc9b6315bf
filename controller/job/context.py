"""What every part of a running job shares: the station, its calibration, journal and state.

:func:`cycle_settings` and :func:`axis_profiles` derive the cycle's settings and the
motion-limited profiles from station.toml (the configured drives: the velocity and
acceleration the controller commands, capped by the safety limits), never from the simulator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller.config import StationConfig
from controller.cycle import Cycle, CycleSettings, UnitState
from controller.cycle.motion import AxisProfile, Motion
from controller.die_vision import DieModel
from controller.job.feedback import PlaceFeedback
from controller.job.local_alignment import LocalAlignment
from controller.job.recipe import Job
from controller.job.unit_journal import JournalObserver
from controller.job.wafer_map import WaferMapping
from controller.journal import Journal
from controller.station.states import StateMachine
from drivers.config import DriversConfig


@dataclass
class JobContext:
    """One job on one station. ``machine_s(t)`` turns machine seconds into wall seconds (the
    simulator's time scale; 1 on a real machine)."""

    config: StationConfig
    job: Job
    station: Any
    cal: Any
    journal: Journal
    sm: StateMachine
    motion: Motion
    settings: CycleSettings
    observer: JournalObserver
    say: Callable[[str], None]
    measure_on_nozzle: bool
    time_scale: float = 1.0
    die_model: DieModel | None = None
    mapping: WaferMapping | None = None
    cycle: Cycle | None = None
    current_unit: UnitState | None = None
    resume_from: str | None = None
    unit_extras: dict[str, dict[str, Any]] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    #: compensations (built by the job runner from [compensation]; None: off)
    feedback: PlaceFeedback | None = None
    local: LocalAlignment | None = None
    #: called between units (the job runner's drift check); None: nothing
    between_units: Callable[[], None] | None = None

    @property
    def workdir(self) -> Path:
        return Path(self.journal.path).parent

    def machine_s(self, seconds: float) -> float:
        """Wall seconds that ``seconds`` of machine time take."""
        return seconds / self.time_scale


def axis_profiles(drivers: DriversConfig) -> dict[str, AxisProfile]:
    """Trapezoid limits of each configured axis: its default (commanded) velocity and
    acceleration, capped by ``[drivers.safety.limits]``."""
    out = {}
    for name, axis in drivers.axes.items():
        v, a = axis.default_velocity, axis.default_accel
        limit = drivers.safety.limits.get(name)
        if limit is not None:
            v, a = min(v, limit.max_velocity), min(a, limit.max_accel)
        out[name] = AxisProfile(float(v), float(a))
    return out


def cycle_settings(config: StationConfig, job: Job, time_scale: float) -> CycleSettings:
    """The cycle's settings from station.toml and the job (timings of the machine: blow-off
    in machine seconds, turned into wall seconds with ``time_scale``)."""
    geo, cyc = config.geometry, config.cycle
    return CycleSettings(
        z_travel=max(geo.z_travel, geo.z_safe),
        z_pick=geo.z_pick,
        z_place=geo.z_place,
        vacuum_sealed_kpa=cyc.vacuum_sealed_kpa,
        vacuum_timeout=cyc.vacuum_timeout_s,
        blow_s=cyc.blow_off_s / time_scale,
        touchdown_mm=cyc.place_touchdown_mm,
        touchdown_speed=cyc.place_touchdown_speed,
        poll_s=0.002 / time_scale,
        camera_retries=cyc.camera_retries,
        grab_timeout=cyc.grab_timeout_s,
        search_radius_mm=cyc.search_radius_mm,
        pixel_mm=geo.top_pixel_mm,
        bottom_die_px=job.die.size_mm[0] / geo.bottom_pixel_mm,
        max_nozzle_correction_mm=cyc.max_nozzle_correction_mm,
        max_nozzle_correction_deg=cyc.max_nozzle_correction_deg,
        verify_place=cyc.verify_place,
        place_tolerance_mm=cyc.place_tolerance_mm,
        place_tolerance_deg=cyc.place_tolerance_deg,
        timeouts={k: v for k, v in cyc.timeouts.items() if k != "default"},
        default_timeout=float(cyc.timeouts.get("default", 5.0)),
    )
