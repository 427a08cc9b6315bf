"""Durable job journal in SQLite (WAL, ``synchronous=FULL``): write-ahead of every physical step.

One file holds one or more jobs; a :class:`Journal` works on one *current* job, chosen by
:meth:`Journal.start_job` (new or resumed) or :meth:`Journal.resume_job`.

Tables (all rows carry ``job_id``):

- ``jobs``: job id, recipe digest, station id, planned die count, status
  (``running`` | ``complete`` | ``stopped`` | ``aborted``), start/end time, free JSON data.
- ``units``: one row per die the job touched (unique per job and die id): wafer id, wafer row and
  column, expected position, measured pick pose, nozzle measurement, site, target pose, post-place
  offset, :class:`UnitResult`, reason, attempts, per-step times (JSON ``{step: seconds}``).
  Positions mm, angles deg, machine frame.
- ``steps``: the write-ahead log. :meth:`Journal.begin_step` writes and COMMITS a ``begun`` row
  before the caller acts; :meth:`Journal.end_step` marks it ``done`` / ``failed`` / ``abandoned``.
  A step may name the substrate site it can put a die on (``site_id``).
- ``faults``: fault class, source (axis, die, site, unit), message, action taken, time.
- ``events``: wafer and strip events (``wafer_loaded``, ``wafer_done``, ``strip_indexed``, ...)
  and anything else worth a time line (``resume``, ``state``).
- ``outbox``: messages for the line (MQTT fleet data, :mod:`controller.line.mqtt`) waiting
  to be delivered, across jobs and restarts: a unique message id, topic, JSON payload,
  created and sent times (:meth:`Journal.outbox_add`, :meth:`Journal.outbox_pending`,
  :meth:`Journal.outbox_mark_sent`).

Crash safety: every public write is one transaction committed before the method returns (WAL
with ``synchronous=FULL`` fsyncs the log at commit), so a process killed at any instant leaves
the journal at the last committed call. On resume, :meth:`Journal.pending_steps` lists steps that
began but never ended: the physical action may or may not have happened, and the caller must ask
the hardware (vacuum, die on nozzle) and then resolve each with :meth:`Journal.end_step`.

Never placing twice: :meth:`Journal.site_used` is true for a site with a placed unit or with any
site step that is ``begun`` (unresolved) or ``done``; :meth:`Journal.begin_step` with a
``site_id`` that is already used raises :class:`SiteUsedError` inside the same transaction.

Times come from ``clock`` (s, default ``time.time`` so they order across restarts); step
durations are ``ended - begun`` of that clock and are added to the unit's ``step_times``.
Thread-safe (one connection behind a lock): the API thread may read while the cycle writes.
"""

from __future__ import annotations

import json
import logging
import math
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from types import TracebackType
from typing import Any

from controller.vocabulary import UnitResult

__all__ = [
    "SCHEMA_VERSION",
    "UNIT_FIELDS",
    "Counters",
    "EventRecord",
    "FaultRecord",
    "JobRecord",
    "Journal",
    "JournalError",
    "JournalMismatchError",
    "OutboxRecord",
    "SiteUsedError",
    "StepRecord",
    "StepStatus",
    "UnitRecord",
    "UnitResult",
]

SCHEMA_VERSION = 1

log = logging.getLogger(__name__)

#: ``listener(kind, row)``: kind "unit" | "fault" | "event"; see :meth:`Journal.add_listener`
JournalListener = Callable[[str, Any], None]


class JournalError(Exception):
    """The journal cannot be used: unreadable file, other schema version, no current job, ..."""


class JournalMismatchError(JournalError, ValueError):
    """A call that contradicts the journal: a job id resumed with another recipe digest, an
    unknown unit or step id, an unknown unit field or result, a step ended twice differently."""


class SiteUsedError(JournalMismatchError):
    """A site step was begun for a site that already holds (or may hold) a die."""


class StepStatus(StrEnum):
    """Status of a write-ahead step row."""

    BEGUN = "begun"  # committed before the action; still open
    DONE = "done"  # the action happened
    FAILED = "failed"  # the action was tried and did not happen (e.g. die not released)
    ABANDONED = "abandoned"  # resolved on resume without knowing it happened (not replayed)


#: Unit columns a caller may set via :meth:`Journal.record_unit` / :meth:`Journal.update_unit`,
#: with their SQL type. Positions mm, angles deg (machine frame, CCW from above).
UNIT_FIELDS: Mapping[str, str] = {
    "wafer_id": "TEXT",
    "wafer_row": "INTEGER",
    "wafer_col": "INTEGER",
    "expected_x_mm": "REAL",  # approximate die position from the wafer map
    "expected_y_mm": "REAL",
    "pick_x_mm": "REAL",  # measured die pose on the wafer (top camera)
    "pick_y_mm": "REAL",
    "pick_theta_deg": "REAL",
    "nozzle_dx_mm": "REAL",  # die centre offset from the nozzle tip (bottom camera)
    "nozzle_dy_mm": "REAL",
    "nozzle_dtheta_deg": "REAL",
    "site_id": "TEXT",
    "target_x_mm": "REAL",  # the cross mark pose the die is placed at
    "target_y_mm": "REAL",
    "target_theta_deg": "REAL",
    "post_dx_mm": "REAL",  # placed die minus cross (post-place inspection)
    "post_dy_mm": "REAL",
    "post_dtheta_deg": "REAL",
    "result": "TEXT",
    "reason": "TEXT",
    "attempts": "INTEGER",
}

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    job_id TEXT PRIMARY KEY,
    recipe_digest TEXT NOT NULL,
    station_id TEXT NOT NULL DEFAULT '',
    die_count INTEGER NOT NULL DEFAULT 0,
    status TEXT NOT NULL DEFAULT 'running',
    started REAL NOT NULL,
    ended REAL,
    data TEXT NOT NULL DEFAULT '{{}}'
);
CREATE TABLE IF NOT EXISTS units (
    unit_id INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs(job_id),
    die_id TEXT NOT NULL,
    {", ".join(f"{name} {kind}" for name, kind in UNIT_FIELDS.items() if name != "result")},
    result TEXT NOT NULL DEFAULT 'pending',
    step_times TEXT NOT NULL DEFAULT '{{}}',
    created REAL NOT NULL,
    updated REAL NOT NULL,
    finished REAL,
    UNIQUE (job_id, die_id)
);
CREATE TABLE IF NOT EXISTS steps (
    step_id INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs(job_id),
    unit_id INTEGER REFERENCES units(unit_id),
    step TEXT NOT NULL,
    site_id TEXT,
    status TEXT NOT NULL DEFAULT 'begun',
    data TEXT NOT NULL DEFAULT '{{}}',
    result_data TEXT NOT NULL DEFAULT '{{}}',
    begun REAL NOT NULL,
    ended REAL
);
CREATE INDEX IF NOT EXISTS steps_open ON steps (job_id, status);
CREATE INDEX IF NOT EXISTS steps_site ON steps (job_id, site_id);
CREATE TABLE IF NOT EXISTS faults (
    fault_id INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs(job_id),
    unit_id INTEGER REFERENCES units(unit_id),
    fault_class TEXT NOT NULL,
    message TEXT NOT NULL,
    axis TEXT,
    die_id TEXT,
    site_id TEXT,
    action TEXT,
    time REAL NOT NULL,
    data TEXT NOT NULL DEFAULT '{{}}'
);
CREATE TABLE IF NOT EXISTS outbox (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    msg_id TEXT NOT NULL UNIQUE,
    topic TEXT NOT NULL,
    payload TEXT NOT NULL,
    created REAL NOT NULL,
    sent REAL
);
CREATE INDEX IF NOT EXISTS outbox_unsent ON outbox (sent, seq);
CREATE TABLE IF NOT EXISTS events (
    event_id INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id TEXT NOT NULL REFERENCES jobs(job_id),
    kind TEXT NOT NULL,
    ref TEXT NOT NULL DEFAULT '',
    time REAL NOT NULL,
    data TEXT NOT NULL DEFAULT '{{}}'
);
"""


@dataclass(frozen=True)
class JobRecord:
    """A job row. ``resumed`` is true when :meth:`Journal.start_job` found it already there."""

    job_id: str
    recipe_digest: str
    station_id: str
    die_count: int
    status: str
    started: float
    ended: float | None
    data: dict[str, Any]
    resumed: bool = False


@dataclass(frozen=True)
class UnitRecord:
    """A unit (die) row; see :data:`UNIT_FIELDS` for units of the pose fields."""

    unit_id: int
    job_id: str
    die_id: str
    result: UnitResult
    created: float
    updated: float
    finished: float | None
    step_times: dict[str, float] = field(default_factory=dict)
    wafer_id: str | None = None
    wafer_row: int | None = None
    wafer_col: int | None = None
    expected_x_mm: float | None = None
    expected_y_mm: float | None = None
    pick_x_mm: float | None = None
    pick_y_mm: float | None = None
    pick_theta_deg: float | None = None
    nozzle_dx_mm: float | None = None
    nozzle_dy_mm: float | None = None
    nozzle_dtheta_deg: float | None = None
    site_id: str | None = None
    target_x_mm: float | None = None
    target_y_mm: float | None = None
    target_theta_deg: float | None = None
    post_dx_mm: float | None = None
    post_dy_mm: float | None = None
    post_dtheta_deg: float | None = None
    reason: str | None = None
    attempts: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every field."""
        out = dict(self.__dict__)
        out["result"] = self.result.value
        return out


@dataclass(frozen=True)
class StepRecord:
    """A write-ahead step row. ``data`` was given at begin, ``result_data`` at end."""

    step_id: int
    job_id: str
    unit_id: int | None
    step: str
    site_id: str | None
    status: StepStatus
    data: dict[str, Any]
    result_data: dict[str, Any]
    begun: float
    ended: float | None

    @property
    def duration(self) -> float | None:
        """Seconds from begin to end (journal clock), or ``None`` while open."""
        return None if self.ended is None else self.ended - self.begun


@dataclass(frozen=True)
class FaultRecord:
    """A recorded fault with its source."""

    fault_id: int
    job_id: str
    unit_id: int | None
    fault_class: str
    message: str
    axis: str | None
    die_id: str | None
    site_id: str | None
    action: str | None
    time: float
    data: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of every field."""
        return dict(self.__dict__)


@dataclass(frozen=True)
class EventRecord:
    """A wafer / strip / other event."""

    event_id: int
    job_id: str
    kind: str
    ref: str
    time: float
    data: dict[str, Any]


@dataclass(frozen=True)
class OutboxRecord:
    """A message waiting in (or delivered from) the outbox; ``sent`` None until delivered."""

    seq: int
    msg_id: str
    topic: str
    payload: str
    created: float
    sent: float | None


@dataclass(frozen=True)
class Counters:
    """Unit counts of the current job. ``planned`` is the job's die count."""

    planned: int
    pending: int
    placed: int
    skipped_bad: int
    missing: int
    skipped: int
    pick_failed: int
    dropped: int
    failed: int
    faults: int

    @property
    def good(self) -> int:
        """Dies placed."""
        return self.placed

    @property
    def skipped_total(self) -> int:
        """Dies left on the wafer on purpose: skipped_bad + missing + skipped."""
        return self.skipped_bad + self.missing + self.skipped

    @property
    def failed_total(self) -> int:
        """Dies lost or given up: pick_failed + dropped + failed."""
        return self.pick_failed + self.dropped + self.failed

    @property
    def finished(self) -> int:
        """Units with a final result."""
        return self.placed + self.skipped_total + self.failed_total

    def to_dict(self) -> dict[str, int]:
        """Every count, including the derived ones."""
        out = dict(self.__dict__)
        out.update(
            good=self.good,
            skipped_total=self.skipped_total,
            failed_total=self.failed_total,
            finished=self.finished,
        )
        return out


def _json_default(obj: object) -> Any:
    """Numpy scalars/arrays and other number-likes to plain JSON."""
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    if isinstance(obj, StrEnum):
        return obj.value
    raise TypeError(f"not JSON-serialisable: {type(obj).__name__}")


def _dumps(data: Mapping[str, Any] | None, what: str) -> str:
    try:
        return json.dumps(dict(data or {}), default=_json_default, allow_nan=True)
    except (TypeError, ValueError) as exc:
        raise JournalMismatchError(f"{what}: {exc}") from exc


def _loads(text: str | None) -> dict[str, Any]:
    if not text:
        return {}
    loaded = json.loads(text)
    return loaded if isinstance(loaded, dict) else {}


class Journal:
    """The job journal; open with :meth:`Journal.open`, then :meth:`start_job` or
    :meth:`resume_job`. Usable as a context manager (closes on exit)."""

    def __init__(self, conn: sqlite3.Connection, path: Path, clock: Callable[[], float]) -> None:
        self._conn = conn
        self._path = path
        self._clock = clock
        self._lock = threading.RLock()
        self._job_id: str | None = None
        self._listeners: list[JournalListener] = []

    # ---- listeners -----------------------------------------------------------------------

    def add_listener(self, listener: JournalListener) -> Callable[[], None]:
        """Call ``listener(kind, row)`` after every committed unit change (``"unit"``, the
        :class:`UnitRecord`), fault (``"fault"``, the :class:`FaultRecord`) and event
        (``"event"``, the :class:`EventRecord`), in the writing thread; returns the remover.
        A listener that raises is logged and never fails the write."""
        with self._lock:
            self._listeners.append(listener)

        def remove() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return remove

    def _tell(self, kind: str, row: Any) -> None:
        for listener in list(self._listeners):
            try:
                listener(kind, row)
            except Exception:
                log.exception("journal listener failed on %s", kind)

    # ---- opening -------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | Path, clock: Callable[[], float] = time.time) -> Journal:
        """Open (creating it and its folder if needed) the journal at ``path``.

        Raises :class:`JournalError` for an unreadable / non-journal file or another schema.
        """
        p = Path(path)
        try:
            p.parent.mkdir(parents=True, exist_ok=True)
            conn = sqlite3.connect(
                str(p), isolation_level=None, check_same_thread=False, timeout=10.0
            )
        except (OSError, sqlite3.Error) as exc:
            raise JournalError(f"cannot open journal {p}: {exc}") from exc
        try:
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(mode).lower() != "wal":
                raise JournalError(f"journal {p}: cannot switch to WAL (mode {mode})")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("BEGIN IMMEDIATE")
            for statement in _SCHEMA.split(";"):
                if statement.strip():
                    conn.execute(statement)
            row = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                conn.execute(
                    "INSERT INTO meta (key, value) VALUES ('schema_version', ?)",
                    (str(SCHEMA_VERSION),),
                )
            elif row[0] != str(SCHEMA_VERSION):
                conn.execute("ROLLBACK")
                raise JournalError(
                    f"journal {p}: schema version {row[0]}, this software reads {SCHEMA_VERSION}"
                )
            conn.execute("COMMIT")
        except sqlite3.Error as exc:
            conn.close()
            raise JournalError(f"journal {p}: not a usable journal: {exc}") from exc
        except JournalError:
            conn.close()
            raise
        return cls(conn, p, clock)

    @property
    def path(self) -> Path:
        """The journal file."""
        return self._path

    def close(self) -> None:
        """Close the connection (idempotent)."""
        with self._lock:
            self._conn.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One committed transaction (rolled back on error)."""
        with self._lock:
            try:
                self._conn.execute("BEGIN IMMEDIATE")
            except sqlite3.Error as exc:
                raise JournalError(f"journal {self._path}: {exc}") from exc
            try:
                yield self._conn
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            try:
                self._conn.execute("COMMIT")
            except sqlite3.Error as exc:
                raise JournalError(f"journal {self._path}: commit failed: {exc}") from exc

    def _read(self, sql: str, args: tuple[Any, ...] = ()) -> list[dict[str, Any]]:
        with self._lock:
            try:
                cur = self._conn.execute(sql, args)
            except sqlite3.Error as exc:
                raise JournalError(f"journal {self._path}: {exc}") from exc
            cols = [d[0] for d in cur.description]
            return [dict(zip(cols, row, strict=True)) for row in cur.fetchall()]

    # ---- jobs ----------------------------------------------------------------------------

    def start_job(
        self,
        job_id: str,
        recipe_digest: str,
        *,
        station_id: str = "",
        die_count: int = 0,
        data: Mapping[str, Any] | None = None,
    ) -> JobRecord:
        """Create job ``job_id`` and make it current; idempotent.

        If the job already exists with the same ``recipe_digest`` it becomes current and is
        returned with ``resumed=True`` (status set back to ``running``); another digest raises
        :class:`JournalMismatchError` (the recipe changed under a half-done job).
        """
        if not job_id:
            raise JournalMismatchError("job_id: must be a non-empty string")
        with self._write() as conn:
            row = conn.execute(
                "SELECT recipe_digest FROM jobs WHERE job_id=?", (job_id,)
            ).fetchone()
            if row is None:
                conn.execute(
                    "INSERT INTO jobs (job_id, recipe_digest, station_id, die_count, started,"
                    " data) VALUES (?, ?, ?, ?, ?, ?)",
                    (
                        job_id,
                        recipe_digest,
                        station_id,
                        int(die_count),
                        self._clock(),
                        _dumps(data, "job data"),
                    ),
                )
                resumed = False
            elif row[0] != recipe_digest:
                raise JournalMismatchError(
                    f"job {job_id}: journal has recipe digest {row[0]}, got {recipe_digest}"
                )
            else:
                conn.execute(
                    "UPDATE jobs SET status='running', ended=NULL WHERE job_id=?", (job_id,)
                )
                resumed = True
        self._job_id = job_id
        job = self.job
        return JobRecord(**{**job.__dict__, "resumed": resumed})

    def resume_job(self, job_id: str | None = None) -> JobRecord:
        """Make ``job_id`` (default: the latest started job) current, without changing it.

        Raises :class:`JournalError` when there is no such job.
        """
        if job_id is None:
            latest = self.latest_job()
            if latest is None:
                raise JournalError(f"journal {self._path}: no job to resume")
            job_id = latest.job_id
        rows = self._read("SELECT * FROM jobs WHERE job_id=?", (job_id,))
        if not rows:
            raise JournalError(f"journal {self._path}: no job {job_id!r}")
        self._job_id = job_id
        return JobRecord(**{**self._job_from(rows[0]).__dict__, "resumed": True})

    def find_job(self, job_id: str) -> JobRecord | None:
        """The row of ``job_id`` (``None`` when the journal has no such job), without making
        it current."""
        rows = self._read("SELECT * FROM jobs WHERE job_id=?", (job_id,))
        return self._job_from(rows[0]) if rows else None

    def latest_job(self) -> JobRecord | None:
        """The most recently started job, or ``None`` in an empty journal."""
        rows = self._read("SELECT * FROM jobs ORDER BY started DESC, rowid DESC LIMIT 1")
        return self._job_from(rows[0]) if rows else None

    @property
    def job_id(self) -> str:
        """The current job id (:class:`JournalError` if none was started or resumed)."""
        if self._job_id is None:
            raise JournalError("no current job: call start_job() or resume_job() first")
        return self._job_id

    @property
    def job(self) -> JobRecord:
        """The current job row."""
        return self._job_from(self._read("SELECT * FROM jobs WHERE job_id=?", (self.job_id,))[0])

    def finish_job(self, status: str = "complete", data: Mapping[str, Any] | None = None) -> None:
        """Mark the current job ``complete`` | ``stopped`` | ``aborted`` and stamp its end.

        ``data`` keys are merged into the job's data.
        """
        if status not in ("complete", "stopped", "aborted", "running"):
            raise JournalMismatchError(f"job status: unknown {status!r}")
        job_id = self.job_id
        with self._write() as conn:
            merged = {**self.job.data, **dict(data or {})}
            conn.execute(
                "UPDATE jobs SET status=?, ended=?, data=? WHERE job_id=?",
                (status, self._clock(), _dumps(merged, "job data"), job_id),
            )

    @staticmethod
    def _job_from(row: Mapping[str, Any]) -> JobRecord:
        return JobRecord(
            job_id=row["job_id"],
            recipe_digest=row["recipe_digest"],
            station_id=row["station_id"],
            die_count=row["die_count"],
            status=row["status"],
            started=row["started"],
            ended=row["ended"],
            data=_loads(row["data"]),
        )

    # ---- units ---------------------------------------------------------------------------

    def record_unit(self, die_id: str, **fields: Any) -> int:
        """Create or update the unit of ``die_id`` in the current job; return its ``unit_id``.

        ``fields`` are columns of :data:`UNIT_FIELDS` (``result`` a :class:`UnitResult` or its
        value). Unknown fields raise :class:`JournalMismatchError`. Idempotent: recording the
        same values again changes nothing but ``updated``.
        """
        job_id = self.job_id
        values = self._unit_values(fields)
        now = self._clock()
        with self._write() as conn:
            row = conn.execute(
                "SELECT unit_id FROM units WHERE job_id=? AND die_id=?", (job_id, die_id)
            ).fetchone()
            if row is None:
                cur = conn.execute(
                    "INSERT INTO units (job_id, die_id, created, updated) VALUES (?, ?, ?, ?)",
                    (job_id, die_id, now, now),
                )
                unit_id = int(cur.lastrowid or 0)
            else:
                unit_id = int(row[0])
            self._set_unit(conn, unit_id, values, now)
        if self._listeners:
            self._tell("unit", self.unit(unit_id))
        return unit_id

    def update_unit(self, unit_id: int, **fields: Any) -> None:
        """Set ``fields`` (see :meth:`record_unit`) on an existing unit."""
        values = self._unit_values(fields)
        with self._write() as conn:
            if conn.execute("SELECT 1 FROM units WHERE unit_id=?", (unit_id,)).fetchone() is None:
                raise JournalMismatchError(f"unit_id {unit_id}: no such unit")
            self._set_unit(conn, unit_id, values, self._clock())
        if self._listeners:
            self._tell("unit", self.unit(unit_id))

    def _unit_values(self, fields: Mapping[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(fields) - set(UNIT_FIELDS))
        if unknown:
            raise JournalMismatchError(
                f"unknown unit field(s) {', '.join(unknown)}; fields: {', '.join(UNIT_FIELDS)}"
            )
        values: dict[str, Any] = {}
        for name, value in fields.items():
            if name == "result":
                try:
                    value = UnitResult(value).value
                except ValueError as exc:
                    raise JournalMismatchError(
                        f"result: unknown {value!r}; results: "
                        f"{', '.join(r.value for r in UnitResult)}"
                    ) from exc
            elif value is not None and UNIT_FIELDS[name] == "REAL":
                value = float(value)
                if not math.isfinite(value):
                    raise JournalMismatchError(f"{name}: must be finite, got {value}")
            elif value is not None and UNIT_FIELDS[name] == "INTEGER":
                value = int(value)
            elif value is not None:
                value = str(value)
            values[name] = value
        return values

    @staticmethod
    def _set_unit(
        conn: sqlite3.Connection, unit_id: int, values: Mapping[str, Any], now: float
    ) -> None:
        sets = [f"{name}=?" for name in values] + ["updated=?"]
        args: list[Any] = [*values.values(), now]
        if "result" in values:
            final = values["result"] != UnitResult.PENDING.value
            sets.append("finished=?")
            args.append(now if final else None)
        conn.execute(f"UPDATE units SET {', '.join(sets)} WHERE unit_id=?", (*args, unit_id))

    def unit(self, unit_id: int) -> UnitRecord:
        """The unit ``unit_id`` (:class:`JournalMismatchError` if unknown)."""
        rows = self._read("SELECT * FROM units WHERE unit_id=?", (unit_id,))
        if not rows:
            raise JournalMismatchError(f"unit_id {unit_id}: no such unit")
        return self._unit_from(rows[0])

    def unit_for_die(self, die_id: str) -> UnitRecord | None:
        """The current job's unit of ``die_id``, or ``None`` if the die was never recorded."""
        rows = self._read("SELECT * FROM units WHERE job_id=? AND die_id=?", (self.job_id, die_id))
        return self._unit_from(rows[0]) if rows else None

    def units(self, result: UnitResult | str | None = None) -> list[UnitRecord]:
        """The current job's units in creation order, optionally only those with ``result``."""
        if result is None:
            rows = self._read("SELECT * FROM units WHERE job_id=? ORDER BY unit_id", (self.job_id,))
        else:
            rows = self._read(
                "SELECT * FROM units WHERE job_id=? AND result=? ORDER BY unit_id",
                (self.job_id, UnitResult(result).value),
            )
        return [self._unit_from(r) for r in rows]

    def current_unit(self) -> UnitRecord | None:
        """The most recently touched ``pending`` unit (the one in the cycle), or ``None``."""
        rows = self._read(
            "SELECT * FROM units WHERE job_id=? AND result='pending'"
            " ORDER BY updated DESC, unit_id DESC LIMIT 1",
            (self.job_id,),
        )
        return self._unit_from(rows[0]) if rows else None

    @staticmethod
    def _unit_from(row: Mapping[str, Any]) -> UnitRecord:
        kwargs = {name: row[name] for name in UNIT_FIELDS if name != "result"}
        return UnitRecord(
            unit_id=row["unit_id"],
            job_id=row["job_id"],
            die_id=row["die_id"],
            result=UnitResult(row["result"]),
            created=row["created"],
            updated=row["updated"],
            finished=row["finished"],
            step_times={k: float(v) for k, v in _loads(row["step_times"]).items()},
            **kwargs,
        )

    # ---- steps (write-ahead) -------------------------------------------------------------

    def begin_step(
        self,
        unit_id: int | None,
        step: str,
        data: Mapping[str, Any] | None = None,
        *,
        site_id: str | None = None,
    ) -> int:
        """Write and commit a ``begun`` step row BEFORE acting; return its ``step_id``.

        ``unit_id`` is ``None`` for job-level steps (wafer mapping, strip index). ``data`` is
        what the action will do (targets, poses). Give ``site_id`` for a step that may leave a
        die on that site (the release); it raises :class:`SiteUsedError` if the site is used.
        """
        if not step:
            raise JournalMismatchError("step: must be a non-empty name")
        job_id = self.job_id
        payload = _dumps(data, f"step {step} data")
        with self._write() as conn:
            if unit_id is not None and (
                conn.execute("SELECT 1 FROM units WHERE unit_id=?", (unit_id,)).fetchone() is None
            ):
                raise JournalMismatchError(f"unit_id {unit_id}: no such unit")
            if site_id is not None and self._site_used(conn, job_id, site_id):
                raise SiteUsedError(f"site {site_id}: already holds (or may hold) a die")
            cur = conn.execute(
                "INSERT INTO steps (job_id, unit_id, step, site_id, data, begun)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                (job_id, unit_id, step, site_id, payload, self._clock()),
            )
            return int(cur.lastrowid or 0)

    def end_step(
        self,
        step_id: int,
        result: StepStatus | str = StepStatus.DONE,
        data: Mapping[str, Any] | None = None,
    ) -> None:
        """Close step ``step_id`` as ``done`` | ``failed`` | ``abandoned``, committing at once.

        The duration is added to the unit's ``step_times[step]``. Idempotent: ending a step again
        with the same status is a no-op; with another status raises
        :class:`JournalMismatchError`.
        """
        try:
            status = StepStatus(result)
        except ValueError as exc:
            raise JournalMismatchError(f"step result: unknown {result!r}") from exc
        if status is StepStatus.BEGUN:
            raise JournalMismatchError("step result: a step cannot be ended as 'begun'")
        payload = _dumps(data, f"step {step_id} result data")
        with self._write() as conn:
            row = conn.execute(
                "SELECT unit_id, step, status, begun FROM steps WHERE step_id=?", (step_id,)
            ).fetchone()
            if row is None:
                raise JournalMismatchError(f"step_id {step_id}: no such step")
            unit_id, step, old, begun = row
            if old != StepStatus.BEGUN.value:
                if old == status.value:
                    return
                raise JournalMismatchError(f"step_id {step_id} ({step}): already {old}")
            now = self._clock()
            conn.execute(
                "UPDATE steps SET status=?, result_data=?, ended=? WHERE step_id=?",
                (status.value, payload, now, step_id),
            )
            if unit_id is not None:
                times_row = conn.execute(
                    "SELECT step_times FROM units WHERE unit_id=?", (unit_id,)
                ).fetchone()
                times = _loads(times_row[0])
                times[step] = float(times.get(step, 0.0)) + max(now - begun, 0.0)
                conn.execute(
                    "UPDATE units SET step_times=?, updated=? WHERE unit_id=?",
                    (json.dumps(times), now, unit_id),
                )

    def step(self, step_id: int) -> StepRecord:
        """The step ``step_id``."""
        rows = self._read("SELECT * FROM steps WHERE step_id=?", (step_id,))
        if not rows:
            raise JournalMismatchError(f"step_id {step_id}: no such step")
        return self._step_from(rows[0])

    def steps(self, unit_id: int | None = None) -> list[StepRecord]:
        """The current job's steps in order (of one unit if ``unit_id`` is given)."""
        if unit_id is None:
            rows = self._read("SELECT * FROM steps WHERE job_id=? ORDER BY step_id", (self.job_id,))
        else:
            rows = self._read(
                "SELECT * FROM steps WHERE job_id=? AND unit_id=? ORDER BY step_id",
                (self.job_id, unit_id),
            )
        return [self._step_from(r) for r in rows]

    def pending_steps(self) -> list[StepRecord]:
        """Steps of the current job that began and never ended, oldest first.

        After a crash these are the actions that may or may not have happened.
        """
        rows = self._read(
            "SELECT * FROM steps WHERE job_id=? AND status='begun' ORDER BY step_id",
            (self.job_id,),
        )
        return [self._step_from(r) for r in rows]

    def last_incomplete_step(self) -> StepRecord | None:
        """The newest step that began and never ended, or ``None``."""
        pending = self.pending_steps()
        return pending[-1] if pending else None

    @staticmethod
    def _step_from(row: Mapping[str, Any]) -> StepRecord:
        return StepRecord(
            step_id=row["step_id"],
            job_id=row["job_id"],
            unit_id=row["unit_id"],
            step=row["step"],
            site_id=row["site_id"],
            status=StepStatus(row["status"]),
            data=_loads(row["data"]),
            result_data=_loads(row["result_data"]),
            begun=row["begun"],
            ended=row["ended"],
        )

    # ---- sites ---------------------------------------------------------------------------

    @staticmethod
    def _site_used(conn: sqlite3.Connection, job_id: str, site_id: str) -> bool:
        placed = conn.execute(
            "SELECT 1 FROM units WHERE job_id=? AND site_id=? AND result='placed' LIMIT 1",
            (job_id, site_id),
        ).fetchone()
        if placed is not None:
            return True
        touched = conn.execute(
            "SELECT 1 FROM steps WHERE job_id=? AND site_id=? AND status IN ('begun', 'done')"
            " LIMIT 1",
            (job_id, site_id),
        ).fetchone()
        return touched is not None

    def site_used(self, site_id: str) -> bool:
        """Whether ``site_id`` holds, or may hold, a die in the current job.

        True for a site of a ``placed`` unit and for a site step that is ``begun`` (unresolved
        after a crash) or ``done``. A site step ended ``failed`` (die not released) frees it.
        """
        with self._lock:
            return self._site_used(self._conn, self.job_id, site_id)

    def sites_used(self) -> set[str]:
        """Every site id for which :meth:`site_used` is true."""
        job_id = self.job_id
        rows = self._read(
            "SELECT site_id FROM units WHERE job_id=? AND site_id IS NOT NULL AND result='placed'"
            " UNION SELECT site_id FROM steps WHERE job_id=? AND site_id IS NOT NULL"
            " AND status IN ('begun', 'done')",
            (job_id, job_id),
        )
        return {str(r["site_id"]) for r in rows}

    # ---- faults and events ---------------------------------------------------------------

    def record_fault(
        self,
        fault_class: str,
        message: str,
        *,
        unit_id: int | None = None,
        axis: str | None = None,
        die_id: str | None = None,
        site_id: str | None = None,
        action: str | None = None,
        data: Mapping[str, Any] | None = None,
    ) -> int:
        """Record a fault of ``fault_class`` (see :mod:`controller.fault_policy`) with its source
        and the ``action`` taken (e.g. ``"retry 1/2"``, ``"skip_unit"``); return its id."""
        job_id = self.job_id
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO faults (job_id, unit_id, fault_class, message, axis, die_id, site_id,"
                " action, time, data) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    job_id,
                    unit_id,
                    str(fault_class),
                    str(message),
                    axis,
                    die_id,
                    site_id,
                    action,
                    self._clock(),
                    _dumps(data, "fault data"),
                ),
            )
            fault_id = int(cur.lastrowid or 0)
        if self._listeners:
            rows = self._read("SELECT * FROM faults WHERE fault_id=?", (fault_id,))
            self._tell("fault", FaultRecord(**{**rows[0], "data": _loads(rows[0]["data"])}))
        return fault_id

    def faults(self, limit: int | None = None) -> list[FaultRecord]:
        """The current job's faults, oldest first; with ``limit``, only the last ``limit``."""
        rows = self._read(
            "SELECT * FROM faults WHERE job_id=? ORDER BY fault_id DESC LIMIT ?",
            (self.job_id, -1 if limit is None else int(limit)),
        )
        return [FaultRecord(**{**r, "data": _loads(r["data"])}) for r in reversed(rows)]

    def record_event(self, kind: str, ref: str = "", data: Mapping[str, Any] | None = None) -> int:
        """Record an event (``wafer_loaded`` W1, ``strip_indexed`` S2, ``resume``, ...)."""
        job_id = self.job_id
        with self._write() as conn:
            now = self._clock()
            cur = conn.execute(
                "INSERT INTO events (job_id, kind, ref, time, data) VALUES (?, ?, ?, ?, ?)",
                (job_id, kind, ref, now, _dumps(data, f"event {kind} data")),
            )
            event_id = int(cur.lastrowid or 0)
        if self._listeners:
            self._tell("event", EventRecord(event_id=event_id, job_id=job_id, kind=kind, ref=ref,
                                            time=now, data=dict(data or {})))
        return event_id

    def events(self, kind: str | None = None) -> list[EventRecord]:
        """The current job's events in order (only of ``kind`` if given)."""
        if kind is None:
            rows = self._read(
                "SELECT * FROM events WHERE job_id=? ORDER BY event_id", (self.job_id,)
            )
        else:
            rows = self._read(
                "SELECT * FROM events WHERE job_id=? AND kind=? ORDER BY event_id",
                (self.job_id, kind),
            )
        return [EventRecord(**{**r, "data": _loads(r["data"])}) for r in rows]

    # ---- summaries -----------------------------------------------------------------------

    def counters(self) -> Counters:
        """Unit counts by result and the fault count of the current job."""
        job = self.job
        counts = {r.value: 0 for r in UnitResult}
        for row in self._read(
            "SELECT result, COUNT(*) AS n FROM units WHERE job_id=? GROUP BY result",
            (job.job_id,),
        ):
            counts[row["result"]] = int(row["n"])
        n_faults = self._read("SELECT COUNT(*) AS n FROM faults WHERE job_id=?", (job.job_id,))
        return Counters(
            planned=job.die_count,
            pending=counts["pending"],
            placed=counts["placed"],
            skipped_bad=counts["skipped_bad"],
            missing=counts["missing"],
            skipped=counts["skipped"],
            pick_failed=counts["pick_failed"],
            dropped=counts["dropped"],
            failed=counts["failed"],
            faults=int(n_faults[0]["n"]),
        )

    def uph(self) -> float:
        """Placed units per hour: placed / (last placement - job start), journal clock."""
        job = self.job
        rows = self._read(
            "SELECT COUNT(*) AS n, MAX(finished) AS last FROM units"
            " WHERE job_id=? AND result='placed'",
            (job.job_id,),
        )
        n, last = int(rows[0]["n"]), rows[0]["last"]
        if n == 0 or last is None or last <= job.started:
            return 0.0
        return 3600.0 * n / (float(last) - job.started)

    def settings(self) -> dict[str, Any]:
        """The durability settings in force: ``journal_mode`` (``"wal"``) and ``synchronous``
        (2 = FULL)."""
        with self._lock:
            mode = self._conn.execute("PRAGMA journal_mode").fetchone()[0]
            sync = self._conn.execute("PRAGMA synchronous").fetchone()[0]
        return {"journal_mode": str(mode), "synchronous": int(sync)}

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` answer (``"ok"`` for a sound file)."""
        with self._lock:
            rows = self._conn.execute("PRAGMA integrity_check").fetchall()
        return "; ".join(str(r[0]) for r in rows)

    # ---- outbox (messages for the line) --------------------------------------------------

    def outbox_add(self, msg_id: str, topic: str, payload: str) -> bool:
        """Store a message to deliver, committed before returning; a ``msg_id`` already in
        the outbox (sent or not) is left as it is. Returns whether the message is new. Needs
        no current job."""
        if not msg_id or not topic:
            raise JournalMismatchError("outbox: a message needs an id and a topic")
        with self._write() as conn:
            cur = conn.execute(
                "INSERT OR IGNORE INTO outbox (msg_id, topic, payload, created)"
                " VALUES (?, ?, ?, ?)",
                (msg_id, topic, payload, self._clock()),
            )
            return cur.rowcount == 1

    def outbox_pending(self, limit: int = 100, after: int = 0) -> list[OutboxRecord]:
        """Up to ``limit`` undelivered messages with ``seq > after``, oldest first."""
        rows = self._read(
            "SELECT * FROM outbox WHERE sent IS NULL AND seq > ? ORDER BY seq LIMIT ?",
            (int(after), int(limit)),
        )
        return [OutboxRecord(**r) for r in rows]

    def outbox_mark_sent(self, seqs: list[int]) -> None:
        """Mark the messages ``seqs`` delivered (idempotent)."""
        if not seqs:
            return
        with self._write() as conn:
            now = self._clock()
            conn.executemany(
                "UPDATE outbox SET sent=? WHERE seq=? AND sent IS NULL", [(now, s) for s in seqs]
            )

    def outbox_counts(self) -> dict[str, int]:
        """``{"pending": n, "sent": m}`` over the whole outbox."""
        rows = self._read(
            "SELECT SUM(sent IS NULL) AS pending, SUM(sent IS NOT NULL) AS sent FROM outbox"
        )
        return {"pending": int(rows[0]["pending"] or 0), "sent": int(rows[0]["sent"] or 0)}

    def outbox_prune(self, older_than_s: float) -> int:
        """Delete delivered messages sent more than ``older_than_s`` s ago (undelivered ones
        always stay); returns how many went."""
        with self._write() as conn:
            cur = conn.execute("DELETE FROM outbox WHERE sent IS NOT NULL AND sent < ?",
                               (self._clock() - float(older_than_s),))
            return int(cur.rowcount)

    def outbox_has(self, msg_id: str) -> bool:
        """Whether ``msg_id`` is in the outbox (sent or not)."""
        return bool(self._read("SELECT 1 FROM outbox WHERE msg_id=? LIMIT 1", (msg_id,)))
