"""station.toml -> :class:`StationConfig`, checked when loaded (unknown keys rejected).

The tables are declarative models (:class:`drivers.config_model.ConfigModel`). Every error is a
:class:`ConfigError` (``ValueError``) whose message starts with the dotted key, e.g.
``cycle.timeouts.pick: must be > 0, got -1``. Relative paths are relative to the folder of the
station.toml file. The example for the simulator is ``controller/defaults/station.toml``
(:func:`default_station_path`). Lengths mm, angles deg, times s, pressures kPa below ambient.

Sections (all optional except ``[station]``; defaults shown)::

    [station]
    id = "sim-1"                      # station id (calibration files are bound to it)

    [drivers]                         # -> drivers.config.DriversConfig.from_mapping (see there);
    ...                               #    absent: None (e.g. filled from the sim's ready line)

    [geometry]                        # -> controller.geometry.NominalGeometry.from_mapping
    ...                               #    absent: the standard machine's nominal geometry

    [calibration]
    path = "calibration.json"         # StationCalibration file
    max_age_h = 168.0                 # refuse an older file; 0 = no age limit
    drift_tolerance_mm = 0.010        # fiducial drift beyond this: the calibration is stale

    [faults]                          # -> controller.fault_policy.FaultPolicy.from_mapping
    drive_alarm = "abort"             #    e.g. vacuum_not_reached = "retry 2 then skip_unit"

    [cycle]
    measure_on_nozzle = true          # bottom-camera measurement of the die on the nozzle
    verify_place = true               # look at the placed die (post-place offset)
    vacuum_sealed_kpa = 40.0          # nozzle vacuum above this: a die is on the nozzle
    vacuum_timeout_s = 1.0            # how long pick waits for the vacuum to seal
    blow_off_s = 0.05                 # blow-off pulse after release
    place_touchdown_mm = 0.2          # soft landing: the last 0.2 mm of Z's descent at place
    place_touchdown_speed = 10.0      #   at 10 mm/s at most (the place slip grows with the
                                      #   landing speed); 0 mm = one move at Z's limits
    place_tolerance_mm = 0.020        # post-place offset beyond this: place_verify fault
    place_tolerance_deg = 0.2
    camera_retries = 2                # grabs again after a lost or black frame
    grab_timeout_s = 2.0              # one camera grab
    search_radius_mm = 0.35           # die search radius around its mapped position
    light_top = 200                   # ring light levels (0..255) set at Reset
    light_bottom = 200
    max_nozzle_correction_mm = 0.15   # a larger die-on-nozzle correction is refused
    max_nozzle_correction_deg = 2.0
    index_timeout_s = 10.0            # substrate strip index
    wafer_exchange_timeout_s = 60.0   # a magazine wafer exchange (machine s, [wafer] magazine)
    [cycle.timeouts]                  # per-step timeout, s; "default" for steps not listed
    default = 5.0
    pick = 3.0

    [mapping]
    teach_search_radius_mm = 0.4      # search radius of the taught reference dies
    max_residual_mm = 0.030           # reference dies must fit the wafer map within this,
                                      #   else the station holds
    max_consecutive_not_found = 3     # that many die-not-found results in a row hold the
                                      #   station: the map or the teach is suspect
    max_map_mismatches = 5            # more dies than this that the wafer map calls good but
                                      #   vision finds inked or missing hold the station

    [compensation]                    # what a real die bonder compensates (issue 11)
    settle_confirm = false            # before a locate, grab until two frames agree (the
                                      #   stage has stopped ringing), as OpenPnP's settle
    settle_confirm_level = 3.0        #   methods: mean |grey difference| <= this (0..255)
    settle_confirm_max_grabs = 5      #   frames at most (the last one is used)
    backlash = { x = "one_sided", y = "one_sided", theta = "one_sided" }
                                      # per axis: "off" | "one_sided" (every move ends in +,
                                      #   from backlash_overshoot below the target) |
                                      #   "compensate" (the play measured by chipcell calibrate
                                      #   added in the direction of motion)
    backlash_overshoot_mm = 0.02      # one-sided approach distance (x, y)
    backlash_overshoot_deg = 0.1      # one-sided approach angle (theta)
    shaping = true                    # vibration-aware moves: each move of an axis whose
                                      #   structural mode chipcell calibrate measured gets the
                                      #   velocity / acceleration (within its limits) with the
                                      #   shortest profile + predicted ringing into its window
    still_window_um = 0.2             # before an exposure the placement depends on (the die
    still_window_deg = 0.002          #   on the nozzle, the site's cross, verify, the drift
                                      #   check's marks) and before a die's release, wait until
                                      #   the ringing predicted from the measured modes is
                                      #   inside this (x, y / theta; 0 = the in-position
                                      #   window only)
    drift_every_units = 25            # drift check every N units (0 = never by count)
    drift_every_s = 300.0             #   and every M machine s (0 = never by time)
    drift_temperature_k = 0.5         #   and when the IO board's TEMP_C moved this much (0 =
                                      #   not read); the fiducial (top camera) and the nozzle
                                      #   tip (up-looking camera) are re-measured and the
                                      #   model updated live, journaled (drift_update)
    drift_limit_mm = 0.080            # a drift beyond this since calibration: Hold "recalibrate"
    drift_scale = "xy"                # the axes' thermal scale: "xy" the check also sees the
                                      #   fiducial, takes the x scale from it and the reticle
                                      #   (130 mm apart in x) off the camera's shift, y taken
                                      #   to expand as x; "x" x only; "off" the reticle only
    local_alignment = true            # refine the wafer map from the recent dies' positions
    local_window = 8                  #   dies remembered
    local_radius_mm = 3.0             #   only dies this near count
    local_max_mm = 0.15               #   a residual beyond this is not learned from
    feedback = true                   # post-place feedback (needs verify_place): EWMA of the
                                      #   verify offsets, bounded, added to the place target,
    feedback_alpha = 0.2              #   weight of the newest one
    feedback_max_um = 15.0            #   bound of the x / y correction
    feedback_max_deg = 0.3            #   bound of the theta correction
    spc = true                        # x-bar chart per axis of the verify offsets; a Western
    spc_subgroup = 5                  #   Electric rule broken holds the station, rule named
    spc_baseline = 10                 #   subgroups that set sigma
    spc_rules = [1, 2, 3, 4]          #   rules checked (1..4)

    [interlocks]
    supply_min_kpa = 60.0             # vacuum supply below this: Hold
    debounce_s = 0.02                 # a condition must persist this long to act
    poll_s = 0.01                     # interlock polling period

    [api]                             # control API and HMI (controller.api)
    host = "127.0.0.1"                # bind address
    port = 8765                       # 0 = ephemeral
    port_env = ""                     # name of an environment variable that, when set and
                                      #   not empty, gives the port instead (0..65535)
    token = ""                        # all-access bearer token: when set, every request
                                      #   needs a token, even on loopback
    token_env = ""                    # or: name of an environment variable holding it
    operator_token = ""               # role token: read, PackML commands, fault acknowledge
    operator_token_env = ""           # or: its environment variable
    engineer_token = ""               # role token: also mode changes; once set, loopback
    engineer_token_env = ""           #   clients without a token are operators only
                                      # off loopback some token (any of the three) is required
    recipe_folder = ""                # folder of job.toml recipes the HMI lists ("" = none)
    body_limit_bytes = 65536          # larger request bodies get 413
    read_timeout_s = 5.0              # a request head / body must arrive within this, or
                                      #   the connection is closed (head) / gets 408 (body)
    camera_fps = 8.0                  # frame rate of the /camera/<name>.mjpg streams

    [journal]
    path = "journal.sqlite"           # job journal (SQLite)

    [flat_field]                      # shading correction per camera (controller.flat_fields)
    top = ""                          # the top camera's flat-field file ("" = none), written
    bottom = ""                       #   by `chipcell flat-field --camera top`; once set, every
                                      #   frame of that camera has it divided out (calibration,
                                      #   jobs, the HMI), and a missing file refuses the start
    frames = 16                       # frames `chipcell flat-field` averages
    # top_target_xy = [40.0, 20.0]    # machine (x, y) mm where the top camera sees a uniform
                                      #   white target (the simulator's white tile); absent:
                                      #   the camera stays where it is
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field, ValidationInfo, field_validator, model_validator

from controller.fault_policy import FaultPolicy, FaultPolicyError
from controller.job.drift import DriftScale
from controller.line.mqtt_config import MqttConfig
from controller.line.opcua_config import OpcUaConfig
from controller.line.secs_config import SecsConfig
from controller.netaddr import is_loopback
from drivers.config_model import ConfigModel, FieldError, FloatPair, NonEmptyStr, keyed, validate

if TYPE_CHECKING:
    from controller.geometry import NominalGeometry
    from drivers.config import DriversConfig

__all__ = [
    "ApiConfig",
    "CalibrationConfig",
    "CompensationConfig",
    "ConfigError",
    "CycleConfig",
    "InterlockConfig",
    "MappingConfig",
    "StationConfig",
    "TableReader",
    "default_station_path",
    "default_station_text",
    "load_default_station_config",
    "load_station_config",
    "parse_station_config",
    "with_recipe_folder",
]


class ConfigError(ValueError):
    """A station.toml key that is missing, unknown, of the wrong type or out of range; the
    message starts with the dotted key. Also raised for an unreadable or non-TOML file."""


_MISSING: Any = object()


class TableReader:
    """Typed reads from one TOML table (job.toml's reader, :mod:`controller.job.recipe`; the
    station.toml tables are models); remembers what was read so :meth:`finish` can reject
    unknown keys. ``prefix`` is the dotted path of the table (``"cycle"``); ``error`` the
    ``ValueError`` subclass raised (message starts with the dotted key)."""

    def __init__(self, table: Any, prefix: str, error: type[ValueError] = ConfigError) -> None:
        self.prefix = prefix
        self.error = error
        if not isinstance(table, Mapping):
            raise error(f"{prefix}: must be a table, got {type(table).__name__}")
        self._table: Mapping[str, Any] = table
        self._seen: set[str] = set()

    def key(self, name: str) -> str:
        """The dotted path of ``name`` in this table."""
        return f"{self.prefix}.{name}" if self.prefix else name

    def names(self) -> list[str]:
        """Every key in the table (read or not)."""
        return list(self._table)

    def has(self, name: str) -> bool:
        """Whether the table holds ``name``."""
        return name in self._table

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        """The raw value; missing and no default -> error naming the key."""
        self._seen.add(name)
        if name in self._table:
            return self._table[name]
        if default is _MISSING:
            raise self.error(f"{self.key(name)}: missing")
        return default

    def number(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
    ) -> float:
        """A finite float (ints accepted, bools not), optionally bounded."""
        value = self.raw(name, default)
        return self.check_number(value, self.key(name), gt=gt, ge=ge, le=le)

    def check_number(
        self,
        value: Any,
        where: str,
        *,
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
    ) -> float:
        """Check an already-read value as :meth:`number` would."""
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.error(f"{where}: must be a number, got {value!r}")
        out = float(value)
        if not math.isfinite(out):
            raise self.error(f"{where}: must be finite, got {value!r}")
        if gt is not None and not out > gt:
            raise self.error(f"{where}: must be > {gt}, got {value!r}")
        if ge is not None and not out >= ge:
            raise self.error(f"{where}: must be >= {ge}, got {value!r}")
        if le is not None and not out <= le:
            raise self.error(f"{where}: must be <= {le}, got {value!r}")
        return out

    def integer(
        self, name: str, default: Any = _MISSING, *, ge: int | None = None, le: int | None = None
    ) -> int:
        """An int (bools not accepted), optionally bounded."""
        value = self.raw(name, default)
        where = self.key(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(f"{where}: must be an integer, got {value!r}")
        if ge is not None and value < ge:
            raise self.error(f"{where}: must be >= {ge}, got {value!r}")
        if le is not None and value > le:
            raise self.error(f"{where}: must be <= {le}, got {value!r}")
        return value

    def boolean(self, name: str, default: Any = _MISSING) -> bool:
        """A TOML boolean."""
        value = self.raw(name, default)
        if not isinstance(value, bool):
            raise self.error(f"{self.key(name)}: must be true or false, got {value!r}")
        return value

    def string(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        choices: tuple[str, ...] | None = None,
        nonempty: bool = False,
    ) -> str:
        """A string, optionally one of ``choices`` or non-empty."""
        value = self.raw(name, default)
        where = self.key(name)
        if not isinstance(value, str):
            raise self.error(f"{where}: must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise self.error(f"{where}: must be one of {', '.join(choices)}, got {value!r}")
        if nonempty and not value.strip():
            raise self.error(f"{where}: must not be empty")
        return value

    def pair(self, name: str, default: Any = _MISSING) -> tuple[float, float]:
        """Two finite numbers ``[a, b]``."""
        value = self.raw(name, default)
        where = self.key(name)
        if isinstance(value, str | bytes) or not isinstance(value, list | tuple) or len(value) != 2:
            raise self.error(f"{where}: must be a pair [a, b], got {value!r}")
        a = self.check_number(value[0], f"{where}[0]")
        b = self.check_number(value[1], f"{where}[1]")
        return a, b

    def table(self, name: str, default: Any = _MISSING) -> TableReader:
        """A sub-table reader (missing with a default: that default, usually ``{}``)."""
        return TableReader(self.raw(name, default), self.key(name), self.error)

    def path(self, name: str, base: Path, default: Any = _MISSING) -> Path:
        """A path string, relative to ``base`` unless absolute (``~`` expanded)."""
        text = self.string(name, default, nonempty=True)
        p = Path(text).expanduser()
        return p if p.is_absolute() else base / p

    def finish(self) -> None:
        """Reject keys that were never read."""
        unknown = sorted(set(self._table) - self._seen)
        if unknown:
            known = ", ".join(sorted(self._seen)) or "none"
            raise self.error(f"{self.key(unknown[0])}: unknown key (known: {known})")

    @contextmanager
    def section(self, name: str, default: Any = _MISSING) -> Iterator[TableReader]:
        """``with reader.section("cycle") as cycle: ...`` then unknown keys are rejected."""
        sub = self.table(name, default)
        yield sub
        sub.finish()


Seconds = Annotated[float, Field(gt=0, le=3600)]
Level = Annotated[int, Field(ge=0, le=255)]


@dataclass(frozen=True)
class CalibrationConfig:
    """Where the station calibration lives, how old it may be (s, ``None``: no limit) and the
    fiducial drift (mm) beyond which it is stale."""

    path: Path
    max_age_s: float | None = 7 * 24 * 3600.0
    drift_tolerance_mm: float = 0.010


@dataclass(frozen=True)
class FlatFieldConfig:
    """Flat-field files by camera name (none: no correction), the frames `chipcell
    flat-field` averages, and where the top camera sees a uniform target (machine mm; None:
    where it is)."""

    paths: dict[str, Path] = field(default_factory=dict)
    frames: int = 16
    top_target_xy: tuple[float, float] | None = None


class CycleConfig(ConfigModel):
    """Options of the pick-place cycle ([cycle]); the module docstring gives units and
    meanings. Timeouts in s, per step name (``default`` for others)."""

    timeouts: dict[str, Seconds] = Field(default_factory=lambda: {"default": 5.0})
    measure_on_nozzle: bool = True
    verify_place: bool = True
    vacuum_sealed_kpa: Annotated[float, Field(gt=0, le=200)] = 40.0
    vacuum_timeout_s: Annotated[float, Field(gt=0, le=60)] = 1.0
    blow_off_s: Annotated[float, Field(ge=0, le=5)] = 0.05
    place_touchdown_mm: Annotated[float, Field(ge=0, le=5)] = 0.2
    place_touchdown_speed: Annotated[float, Field(gt=0, le=1000)] = 10.0
    place_tolerance_mm: Annotated[float, Field(gt=0, le=5)] = 0.020
    place_tolerance_deg: Annotated[float, Field(gt=0, le=45)] = 0.2
    camera_retries: Annotated[int, Field(ge=0, le=10)] = 2
    grab_timeout_s: Annotated[float, Field(gt=0, le=60)] = 2.0
    search_radius_mm: Annotated[float, Field(gt=0, le=5)] = 0.35
    light_top: Level = 200
    light_bottom: Level = 200
    max_nozzle_correction_mm: Annotated[float, Field(gt=0, le=5)] = 0.15
    max_nozzle_correction_deg: Annotated[float, Field(gt=0, le=45)] = 2.0
    index_timeout_s: Seconds = 10.0
    wafer_exchange_timeout_s: Annotated[float, Field(gt=0, le=3600)] = 60.0

    @field_validator("timeouts")
    @classmethod
    def _with_default(cls, value: dict[str, float]) -> dict[str, float]:
        return {"default": 5.0, **value}

    def timeout(self, step: str) -> float:
        """Timeout of ``step`` (s): its own entry, else ``default``."""
        return float(self.timeouts.get(step, self.timeouts["default"]))


BacklashMode = Literal["off", "one_sided", "compensate"]


def _one_sided() -> dict[str, BacklashMode]:
    return {"x": "one_sided", "y": "one_sided", "theta": "one_sided"}


class CompensationConfig(ConfigModel):
    """What the controller compensates ([compensation]); the module docstring gives units and
    meanings. Axis names of ``backlash`` are x, y, theta."""

    settle_confirm: bool = False
    settle_confirm_level: Annotated[float, Field(gt=0, le=255)] = 3.0
    settle_confirm_max_grabs: Annotated[int, Field(ge=2, le=50)] = 5
    backlash: dict[str, BacklashMode] = Field(default_factory=_one_sided)
    backlash_overshoot_mm: Annotated[float, Field(gt=0, le=1)] = 0.02
    backlash_overshoot_deg: Annotated[float, Field(gt=0, le=5)] = 0.1
    shaping: bool = True
    still_window_um: Annotated[float, Field(ge=0, le=100)] = 0.2
    still_window_deg: Annotated[float, Field(ge=0, le=1)] = 0.002
    drift_every_units: Annotated[int, Field(ge=0, le=1_000_000)] = 25
    drift_every_s: Annotated[float, Field(ge=0, le=86_400)] = 300.0
    drift_temperature_k: Annotated[float, Field(ge=0, le=50)] = 0.5
    drift_limit_mm: Annotated[float, Field(gt=0, le=5)] = 0.080
    drift_scale: DriftScale = "xy"
    local_alignment: bool = True
    local_window: Annotated[int, Field(ge=1, le=1000)] = 8
    local_radius_mm: Annotated[float, Field(gt=0, le=100)] = 3.0
    local_max_mm: Annotated[float, Field(gt=0, le=5)] = 0.15
    feedback: bool = True
    feedback_alpha: Annotated[float, Field(gt=0, le=1)] = 0.2
    feedback_max_um: Annotated[float, Field(ge=0, le=1000)] = 15.0
    feedback_max_deg: Annotated[float, Field(ge=0, le=10)] = 0.3
    spc: bool = True
    spc_subgroup: Annotated[int, Field(ge=2, le=50)] = 5
    spc_baseline: Annotated[int, Field(ge=1, le=1000)] = 10
    spc_rules: list[Annotated[int, Field(ge=1, le=4)]] = Field(
        default_factory=lambda: [1, 2, 3, 4])

    @field_validator("backlash")
    @classmethod
    def _axes(cls, value: dict[str, BacklashMode]) -> dict[str, BacklashMode]:
        unknown = sorted(set(value) - {"x", "y", "theta"})
        if unknown:
            raise ValueError(f"unknown axis {unknown[0]!r} (x, y, theta)")
        return value


class MappingConfig(ConfigModel):
    """Wafer mapping ([mapping]): teach search radius (mm), the largest residual (mm) of the
    reference dies against the map, how many die-not-found in a row hold the station, and how
    many disagreements with the prober's wafer map (``[wafer] map``) are tolerated."""

    teach_search_radius_mm: Annotated[float, Field(gt=0, le=5)] = 0.4
    max_residual_mm: Annotated[float, Field(gt=0, le=1)] = 0.030
    max_consecutive_not_found: Annotated[int, Field(ge=1, le=1000)] = 3
    max_map_mismatches: Annotated[int, Field(ge=0, le=1_000_000)] = 5


class InterlockConfig(ConfigModel):
    """Interlock thresholds (kPa) and timing (s)."""

    supply_min_kpa: Annotated[float, Field(ge=0, le=200)] = 60.0
    debounce_s: Annotated[float, Field(ge=0, le=10)] = 0.02
    poll_s: Annotated[float, Field(gt=0, le=10)] = 0.01


@dataclass(frozen=True)
class ApiConfig:
    """Control API bind address, tokens (``""``: none), recipe folder and limits (bytes, s)."""

    host: str = "127.0.0.1"
    port: int = 8765
    token: str = ""
    operator_token: str = ""
    engineer_token: str = ""
    recipe_folder: Path | None = None
    body_limit_bytes: int = 65536
    read_timeout_s: float = 5.0
    camera_fps: float = 8.0

    @property
    def loopback(self) -> bool:
        """Whether ``host`` is a loopback address (then no token is required)."""
        return is_loopback(self.host)



@dataclass(frozen=True)
class StationConfig:
    """Everything station.toml says. ``drivers`` is ``None`` when the file has no [drivers]
    (the caller supplies it, e.g. ``controller.demo.ready.sim_drivers(ready)``)."""

    station_id: str
    drivers: DriversConfig | None
    geometry: NominalGeometry
    calibration: CalibrationConfig
    faults: FaultPolicy
    cycle: CycleConfig
    mapping: MappingConfig
    interlocks: InterlockConfig
    api: ApiConfig
    journal_path: Path
    opcua: OpcUaConfig = field(default_factory=OpcUaConfig)
    secs: SecsConfig = field(default_factory=SecsConfig)
    mqtt: MqttConfig = field(default_factory=MqttConfig)
    compensation: CompensationConfig = field(default_factory=CompensationConfig)
    flat_field: FlatFieldConfig = field(default_factory=FlatFieldConfig)
    source: Path | None = None


# --- the station.toml tables ----------------------------------------------------------------
class _StationTable(ConfigModel):
    id: NonEmptyStr


class _CalibrationTable(ConfigModel):
    path: NonEmptyStr = "calibration.json"
    max_age_h: Annotated[float, Field(ge=0)] = 168.0
    drift_tolerance_mm: Annotated[float, Field(gt=0, le=1)] = 0.010


class _ApiTable(ConfigModel):
    host: NonEmptyStr = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8765
    port_env: str = ""
    token: str = ""
    token_env: str = ""
    operator_token: str = ""
    operator_token_env: str = ""
    engineer_token: str = ""
    engineer_token_env: str = ""
    recipe_folder: str = ""
    body_limit_bytes: Annotated[int, Field(ge=1, le=64 * 1024 * 1024)] = 65536
    read_timeout_s: Annotated[float, Field(gt=0, le=600)] = 5.0
    camera_fps: Annotated[float, Field(gt=0, le=60)] = 8.0

    @model_validator(mode="after")
    def _token_rules(self, info: ValidationInfo) -> _ApiTable:
        env = _environ(info)
        for name in ("token", "operator_token", "engineer_token"):
            value, var = getattr(self, name), getattr(self, f"{name}_env")
            if value and var:
                raise FieldError(f"{name}_env",
                                 f"give either api.{name} or api.{name}_env, not both")
            if var and not env.get(var):
                raise FieldError(f"{name}_env", f"environment variable {var} is not set")
        tokens = {self.token_of(env, n) for n in ("token", "operator_token", "engineer_token")}
        if not is_loopback(self.host) and not any(tokens):
            raise FieldError(
                "token", f"required when api.host ({self.host}) is not a loopback address "
                "(api.token, api.operator_token or api.engineer_token)"
            )
        op, eng = self.token_of(env, "operator_token"), self.token_of(env, "engineer_token")
        if op and op == eng:
            raise FieldError("engineer_token", "must differ from api.operator_token")
        self.port_of(env)
        return self

    def token_of(self, environ: Mapping[str, str], name: str = "token") -> str:
        var = getattr(self, f"{name}_env")
        return str(environ.get(var, "") if var else getattr(self, name))

    def port_of(self, environ: Mapping[str, str]) -> int:
        text = environ.get(self.port_env, "").strip() if self.port_env else ""
        if not text:
            return self.port
        try:
            port = int(text)
        except ValueError:
            port = -1
        if not 0 <= port <= 65535:
            raise FieldError("port_env", f"environment variable {self.port_env}={text!r} is "
                             "not a port (0..65535)")
        return port


def _environ(info: ValidationInfo) -> Mapping[str, str]:
    env: Mapping[str, str] = (info.context or {}).get("environ", os.environ)
    return env


class _JournalTable(ConfigModel):
    path: NonEmptyStr = "journal.sqlite"


class _FlatFieldTable(ConfigModel):
    top: str = ""
    bottom: str = ""
    frames: Annotated[int, Field(ge=1, le=256)] = 16
    top_target_xy: FloatPair | None = None


class _StationToml(ConfigModel):
    """The whole file; [drivers], [geometry] and [faults] are checked by their own readers."""

    station: _StationTable
    drivers: dict[str, Any] | None = None
    geometry: dict[str, Any] = Field(default_factory=dict)
    calibration: _CalibrationTable = _CalibrationTable()
    faults: dict[str, Any] = Field(default_factory=dict)
    cycle: CycleConfig = CycleConfig()
    mapping: MappingConfig = MappingConfig()
    interlocks: InterlockConfig = InterlockConfig()
    api: _ApiTable = _ApiTable()
    journal: _JournalTable = _JournalTable()
    flat_field: _FlatFieldTable = _FlatFieldTable()
    opcua: OpcUaConfig = OpcUaConfig()
    secs: SecsConfig = SecsConfig()
    mqtt: MqttConfig = MqttConfig()
    compensation: CompensationConfig = CompensationConfig()


SectionParser = Callable[[Mapping[str, Any]], Any]


def _drivers_parser() -> SectionParser:
    try:
        from drivers.config import DriversConfig
    except ImportError as exc:
        raise ConfigError(
            f"drivers: cannot read [drivers]: drivers.config unavailable ({exc})"
        ) from exc
    return DriversConfig.from_mapping


def _geometry_parser() -> SectionParser:
    try:
        from controller.geometry import NominalGeometry
    except ImportError as exc:
        raise ConfigError(
            f"geometry: cannot read [geometry]: controller.geometry unavailable ({exc})"
        ) from exc
    return NominalGeometry.from_mapping


def parse_station_config(
    data: Mapping[str, Any],
    base: Path,
    *,
    drivers_parser: SectionParser | None = None,
    geometry_parser: SectionParser | None = None,
    environ: Mapping[str, str] | None = None,
    source: Path | None = None,
) -> StationConfig:
    """Check a parsed station.toml mapping; ``base`` resolves relative paths.

    ``drivers_parser`` / ``geometry_parser`` default to ``DriversConfig.from_mapping`` and
    ``NominalGeometry.from_mapping`` (imported here, lazily); their ``ValueError`` s become
    :class:`ConfigError` prefixed with the section name unless they already start with it.
    """
    env = os.environ if environ is None else environ
    t = validate(_StationToml, data, error=keyed(ConfigError), context={"environ": env})
    drivers = None
    if t.drivers is not None:
        drivers = _delegate(drivers_parser or _drivers_parser(), t.drivers, "drivers")
    geometry = _delegate(geometry_parser or _geometry_parser(), t.geometry, "geometry")
    try:
        faults = FaultPolicy.from_mapping(t.faults)
    except FaultPolicyError as exc:
        raise ConfigError(str(exc)) from exc
    cal = t.calibration
    return StationConfig(
        station_id=t.station.id,
        drivers=drivers,
        geometry=geometry,
        calibration=CalibrationConfig(
            path=_resolve(base, cal.path),
            max_age_s=cal.max_age_h * 3600.0 if cal.max_age_h > 0 else None,
            drift_tolerance_mm=cal.drift_tolerance_mm,
        ),
        faults=faults,
        cycle=t.cycle,
        mapping=t.mapping,
        interlocks=t.interlocks,
        api=ApiConfig(
            host=t.api.host, port=t.api.port_of(env), token=t.api.token_of(env),
            operator_token=t.api.token_of(env, "operator_token"),
            engineer_token=t.api.token_of(env, "engineer_token"),
            recipe_folder=_resolve(base, t.api.recipe_folder) if t.api.recipe_folder else None,
            body_limit_bytes=t.api.body_limit_bytes, read_timeout_s=t.api.read_timeout_s,
            camera_fps=t.api.camera_fps),
        journal_path=_resolve(base, t.journal.path),
        opcua=t.opcua,
        secs=t.secs,
        mqtt=t.mqtt,
        compensation=t.compensation,
        flat_field=FlatFieldConfig(
            paths={name: _resolve(base, text) for name in ("top", "bottom")
                   if (text := getattr(t.flat_field, name))},
            frames=t.flat_field.frames, top_target_xy=t.flat_field.top_target_xy),
        source=source,
    )


def _resolve(base: Path, text: str) -> Path:
    """``text`` as a path, relative to ``base`` unless absolute (``~`` expanded)."""
    p = Path(text).expanduser()
    return p if p.is_absolute() else base / p


def _delegate(parser: SectionParser, raw: Mapping[str, Any], section: str) -> Any:
    try:
        return parser(raw)
    except ConfigError:
        raise
    except ValueError as exc:
        text = str(exc)
        raise ConfigError(text if text.startswith(section) else f"{section}.{text}") from exc


def read_toml(path: Path, error: type[ValueError] = ConfigError) -> dict[str, Any]:
    """Parse a TOML file; unreadable or invalid -> ``error`` naming the file."""
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError as exc:
        raise error(f"{path}: no such file") from exc
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from exc


def load_station_config(
    path: str | Path,
    *,
    drivers_parser: SectionParser | None = None,
    geometry_parser: SectionParser | None = None,
    environ: Mapping[str, str] | None = None,
) -> StationConfig:
    """Read and check station.toml at ``path`` (see the module doc for the format)."""
    p = Path(path)
    return parse_station_config(
        read_toml(p),
        p.resolve().parent,
        drivers_parser=drivers_parser,
        geometry_parser=geometry_parser,
        environ=environ,
        source=p,
    )


def default_station_path() -> Path:
    """The packaged example station.toml for the simulator (``controller/defaults``)."""
    return Path(str(resources.files("controller.defaults") / "station.toml"))


def default_station_text() -> str:
    """The packaged example station.toml, as text."""
    return (resources.files("controller.defaults") / "station.toml").read_text("utf-8")


def load_default_station_config(
    base: str | Path,
    *,
    drivers_parser: SectionParser | None = None,
    geometry_parser: SectionParser | None = None,
) -> StationConfig:
    """The packaged station.toml, with relative paths (calibration, journal) under ``base``
    (e.g. the demo's output folder) instead of the package folder."""
    try:
        data = tomllib.loads(default_station_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{default_station_path()}: not valid TOML: {exc}") from exc
    return parse_station_config(
        data,
        Path(base),
        drivers_parser=drivers_parser,
        geometry_parser=geometry_parser,
        source=default_station_path(),
    )


def with_recipe_folder(config: StationConfig, folder: str | Path) -> StationConfig:
    """``config`` with ``folder`` as the HMI's recipe folder (``[api] recipe_folder``) and as
    SECS/GEM's process program folder unless ``[secs] recipes`` is set; ConfigError when
    ``folder`` is not a folder."""
    path = Path(folder).resolve()
    if not path.is_dir():
        raise ConfigError(f"recipes: no such folder {folder}")
    config = dataclasses.replace(config, api=dataclasses.replace(config.api,
                                                                 recipe_folder=path))
    if not config.secs.recipes:
        config = dataclasses.replace(config, secs=config.secs.model_copy(
            update={"recipes": str(path)}))
    return config
