"""station.toml -> :class:`StationConfig`, checked when loaded (unknown keys rejected).

Every error is a :class:`ConfigError` (``ValueError``) whose message starts with the dotted key,
e.g. ``cycle.timeouts.pick: must be > 0, got -1``. Relative paths are relative to the folder
of the station.toml file. The example for the simulator is ``controller/defaults/station.toml``
(:func:`default_station_path`).

Sections (all optional except ``[station]``)::

    [station]
    id = "sim-1"                      # station id (calibration files are bound to it)

    [drivers]                         # -> drivers.config.DriversConfig.from_mapping (see there);
    ...                               #    absent: None (e.g. filled from the sim's ready line)

    [geometry]                        # -> controller.geometry.NominalGeometry.from_mapping
    ...                               #    absent: the standard machine's nominal geometry

    [calibration]
    path = "calibration.json"         # StationCalibration file (default shown)
    max_age_h = 168.0                 # refuse an older file; 0 = no age limit

    [faults]                          # -> controller.fault_policy.FaultPolicy.from_mapping
    drive_alarm = "abort"             #    e.g. vacuum_not_reached = "retry 2 then skip_unit"

    [cycle]
    measure_on_nozzle = true          # bottom-camera measurement of the die on the nozzle
    verify_place = true               # look at the placed die (post-place offset)
    vacuum_sealed_kpa = 40.0          # nozzle vacuum above this: a die is on the nozzle
    blow_off_s = 0.05                 # blow-off pulse after release, s
    place_tolerance_mm = 0.020        # post-place offset beyond this: place_verify fault
    place_tolerance_deg = 0.2
    [cycle.timeouts]                  # per-step timeout, s; "default" for steps not listed
    default = 5.0
    pick = 3.0

    [interlocks]
    supply_min_kpa = 60.0             # vacuum supply below this: Hold
    debounce_s = 0.05                 # a condition must persist this long to act
    poll_s = 0.05                     # interlock polling period

    [api]
    host = "127.0.0.1"                # control API bind address
    port = 8765                       # 0 = ephemeral
    token = ""                        # bearer token; required when host is not loopback
    token_env = ""                    # or: name of an environment variable holding it

    [journal]
    path = "journal.sqlite"           # job journal (SQLite)
"""

from __future__ import annotations

import ipaddress
import math
import os
import tomllib
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from controller.fault_policy import FaultPolicy, FaultPolicyError

if TYPE_CHECKING:
    from controller.geometry import NominalGeometry
    from drivers.config import DriversConfig

__all__ = [
    "ApiConfig",
    "CalibrationConfig",
    "ConfigError",
    "CycleConfig",
    "InterlockConfig",
    "StationConfig",
    "TableReader",
    "default_station_path",
    "default_station_text",
    "load_default_station_config",
    "load_station_config",
    "parse_station_config",
]


class ConfigError(ValueError):
    """A station.toml key that is missing, unknown, of the wrong type or out of range; the
    message starts with the dotted key. Also raised for an unreadable or non-TOML file."""


_MISSING: Any = object()


class TableReader:
    """Typed reads from one TOML table; remembers what was read so :meth:`finish` can reject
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


@dataclass(frozen=True)
class CalibrationConfig:
    """Where the station calibration lives and how old it may be (``None``: no limit)."""

    path: Path
    max_age_s: float | None = 7 * 24 * 3600.0


@dataclass(frozen=True)
class CycleConfig:
    """Options of the pick-place cycle. Timeouts in s, per step name (``default`` for others)."""

    timeouts: Mapping[str, float] = field(default_factory=lambda: {"default": 5.0})
    measure_on_nozzle: bool = True
    verify_place: bool = True
    vacuum_sealed_kpa: float = 40.0
    blow_off_s: float = 0.05
    place_tolerance_mm: float = 0.020
    place_tolerance_deg: float = 0.2

    def timeout(self, step: str) -> float:
        """Timeout of ``step`` (s): its own entry, else ``default``."""
        return float(self.timeouts.get(step, self.timeouts["default"]))


@dataclass(frozen=True)
class InterlockConfig:
    """Interlock thresholds (kPa) and timing (s)."""

    supply_min_kpa: float = 60.0
    debounce_s: float = 0.05
    poll_s: float = 0.05


@dataclass(frozen=True)
class ApiConfig:
    """Control API bind address and bearer token (``""``: none)."""

    host: str = "127.0.0.1"
    port: int = 8765
    token: str = ""

    @property
    def loopback(self) -> bool:
        """Whether ``host`` is a loopback address (then no token is required)."""
        return is_loopback(self.host)


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback IPv4/IPv6 literals."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class StationConfig:
    """Everything station.toml says. ``drivers`` is ``None`` when the file has no [drivers]
    (the caller supplies it, e.g. ``DriversConfig.for_sim(ready)``)."""

    station_id: str
    drivers: DriversConfig | None
    geometry: NominalGeometry
    calibration: CalibrationConfig
    faults: FaultPolicy
    cycle: CycleConfig
    interlocks: InterlockConfig
    api: ApiConfig
    journal_path: Path
    source: Path | None = None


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
    top = TableReader(data, "")
    with top.section("station") as st:
        station_id = st.string("id", nonempty=True)

    drivers = None
    if top.has("drivers"):
        raw = top.raw("drivers")
        drivers = _delegate(drivers_parser or _drivers_parser(), raw, "drivers")
    geometry = _delegate(geometry_parser or _geometry_parser(), top.raw("geometry", {}), "geometry")

    with top.section("calibration", {}) as cal:
        max_age_h = cal.number("max_age_h", 168.0, ge=0.0)
        calibration = CalibrationConfig(
            path=cal.path("path", base, "calibration.json"),
            max_age_s=max_age_h * 3600.0 if max_age_h > 0 else None,
        )

    try:
        faults = FaultPolicy.from_mapping(top.raw("faults", {}))
    except FaultPolicyError as exc:
        raise ConfigError(str(exc)) from exc

    with top.section("cycle", {}) as cy:
        timeouts: dict[str, float] = {"default": 5.0}
        with cy.section("timeouts", {}) as to:
            for name in to.names():
                timeouts[name] = to.number(name, gt=0.0, le=3600.0)
        cycle = CycleConfig(
            timeouts=timeouts,
            measure_on_nozzle=cy.boolean("measure_on_nozzle", True),
            verify_place=cy.boolean("verify_place", True),
            vacuum_sealed_kpa=cy.number("vacuum_sealed_kpa", 40.0, gt=0.0, le=200.0),
            blow_off_s=cy.number("blow_off_s", 0.05, ge=0.0, le=5.0),
            place_tolerance_mm=cy.number("place_tolerance_mm", 0.020, gt=0.0, le=5.0),
            place_tolerance_deg=cy.number("place_tolerance_deg", 0.2, gt=0.0, le=45.0),
        )

    with top.section("interlocks", {}) as il:
        interlocks = InterlockConfig(
            supply_min_kpa=il.number("supply_min_kpa", 60.0, ge=0.0, le=200.0),
            debounce_s=il.number("debounce_s", 0.05, ge=0.0, le=10.0),
            poll_s=il.number("poll_s", 0.05, gt=0.0, le=10.0),
        )

    with top.section("api", {}) as ap:
        host = ap.string("host", "127.0.0.1", nonempty=True)
        port = ap.integer("port", 8765, ge=0, le=65535)
        token = ap.string("token", "")
        token_env = ap.string("token_env", "")
        if token and token_env:
            raise ConfigError("api.token_env: give either api.token or api.token_env, not both")
        if token_env:
            token = env.get(token_env, "")
            if not token:
                raise ConfigError(f"api.token_env: environment variable {token_env} is not set")
        if not is_loopback(host) and not token:
            raise ConfigError(
                f"api.token: required when api.host ({host}) is not a loopback address"
            )
        api = ApiConfig(host=host, port=port, token=token)

    with top.section("journal", {}) as jr:
        journal_path = jr.path("path", base, "journal.sqlite")

    top.finish()
    return StationConfig(
        station_id=station_id,
        drivers=drivers,
        geometry=geometry,
        calibration=calibration,
        faults=faults,
        cycle=cycle,
        interlocks=interlocks,
        api=api,
        journal_path=journal_path,
        source=source,
    )


def _delegate(parser: SectionParser, raw: Any, section: str) -> Any:
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{section}: must be a table, got {type(raw).__name__}")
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
