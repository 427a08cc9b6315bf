"""What a wafer leaves behind for the line: its output map and its traceability file.

After each wafer and at the end of the job (:func:`export_wafer`), into ``exports/`` beside
the journal (``OUT/exports/`` for ``chipcell demo``):

- ``<job>-<wafer>.xml``: the output map, SEMI E142 (:func:`controller.job.maps.write_e142`),
  the wafer's grid with each die's result as a bin (:data:`RESULT_BINS`); cells the input map
  had without a die stay the null bin ``FF``; its layout, origin, axis direction, orientation
  and reference dies are the input map's (without one: the recipe's grid, origin upper left);
- ``<job>-<wafer>.csv``: one row per unit (:data:`CSV_COLUMNS`): die id, wafer, grid cell and
  its (X, Y) in the output map, the input map's bin (empty without one), site and strip, pick
  pose, nozzle correction, target, post-place offsets (um, deg), result and reason,
  timestamps (UTC, ISO 8601), calibration id and software version.

Both are written to a temporary name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import csv
import datetime as dt
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.job.maps import BinClass, DieMap, MapError, write_e142
from controller.job.recipe import MAP_DIRECTIONS, WaferMap
from controller.journal import Journal, UnitRecord
from controller.version import software_version
from controller.vocabulary import UnitResult

__all__ = ["CSV_COLUMNS", "NOT_PROCESSED_BIN", "RESULT_BINS", "ExportError", "WaferExport",
           "calibration_id", "export_wafer"]

#: output-map bin of each unit result, and its description
RESULT_BINS: Mapping[UnitResult, tuple[str, str]] = {
    UnitResult.PLACED: ("01", "placed"),
    UnitResult.SKIPPED_BAD: ("0B", "bad: map or ink, left on the wafer"),
    UnitResult.MISSING: ("0C", "missing: no die found"),
    UnitResult.PICK_FAILED: ("0D", "pick failed, left on the wafer"),
    UnitResult.DROPPED: ("0E", "dropped"),
    UnitResult.FAILED: ("0F", "failed"),
    UnitResult.SKIPPED: ("10", "skipped"),
    UnitResult.PENDING: ("11", "pending (job interrupted)"),
}
#: bin of a die the job never came to
NOT_PROCESSED_BIN = ("12", "not processed")

CSV_COLUMNS = (
    "die_id", "job_id", "station_id", "wafer_id", "wafer_row", "wafer_col", "map_x", "map_y",
    "map_bin", "site_id", "strip", "pick_x_mm", "pick_y_mm", "pick_theta_deg",
    "nozzle_dx_mm", "nozzle_dy_mm", "nozzle_dtheta_deg", "target_x_mm", "target_y_mm",
    "target_theta_deg", "post_dx_um", "post_dy_um", "post_dtheta_deg", "result", "reason",
    "started_utc", "finished_utc", "calibration_id", "software_version",
)
_SITE = re.compile(r"S(\d+)-\d+")


class ExportError(RuntimeError):
    """An export file could not be written (message names the file and the reason)."""


@dataclass(frozen=True)
class WaferExport:
    """The files written for one wafer, and how many units the CSV holds."""

    map_path: Path
    csv_path: Path
    units: int


def calibration_id(cal: Any) -> str:
    """``"<station>@<created>"`` of a calibration file, ``"nominal"`` for the design values."""
    if getattr(cal, "nominal", False):
        return "nominal"
    return f"{getattr(cal, 'station_id', '?')}@{getattr(cal, 'created', '?')}"


def _utc(t: float | None) -> str:
    if t is None:
        return ""
    return dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="milliseconds")


def _um(v: float | None) -> str:
    return "" if v is None else f"{v * 1000.0:.4f}"


def _num(v: float | None, digits: int = 6) -> str:
    return "" if v is None else f"{v:.{digits}f}"


def _grid(wafer: WaferMap) -> DieMap:
    """The wafer's input map, or one standing for the recipe's plain grid."""
    if wafer.die_map is not None:
        return wafer.die_map
    orientation = next((o for o, d in MAP_DIRECTIONS.items()
                        if d == (wafer.row_direction, wafer.col_direction)), 0)
    return DieMap(source=Path(), format="recipe", wafer_id=wafer.wafer_id, lot_id="",
                  rows=wafer.rows, cols=wafer.cols,
                  bins=tuple(tuple("01" for _ in range(wafer.cols)) for _ in range(wafer.rows)),
                  classes={"01": BinClass.GOOD}, reference_dies=wafer.reference_dies,
                  pitch_mm=(wafer.pitch_mm, wafer.pitch_mm), orientation_deg=orientation)


def export_wafer(journal: Journal, wafer: WaferMap, folder: Path, *, job_id: str,
                 station_id: str, calibration: str) -> WaferExport:
    """Write the output map and the traceability CSV of ``wafer`` from ``journal``'s current
    job into ``folder`` (see the module doc); :class:`ExportError` if a file cannot be
    written."""
    units = [u for u in journal.units() if u.wafer_id == wafer.wafer_id]
    by_cell: dict[tuple[int, int], UnitRecord] = {}
    for u in units:
        if u.wafer_row is not None and u.wafer_col is not None:
            by_cell[(u.wafer_row, u.wafer_col)] = u
    grid = _grid(wafer)
    bins: list[tuple[str | None, ...]] = []
    for r in range(grid.rows):
        row: list[str | None] = []
        for c in range(grid.cols):
            if grid.bins[r][c] is None:
                row.append(None)
                continue
            rec = by_cell.get((r, c))
            row.append(NOT_PROCESSED_BIN[0] if rec is None else RESULT_BINS[rec.result][0])
        bins.append(tuple(row))
    descriptions = {code: text for code, text in (*RESULT_BINS.values(), NOT_PROCESSED_BIN)}
    classes = {code: BinClass.GOOD if code == RESULT_BINS[UnitResult.PLACED][0]
               else BinClass.BAD for code in descriptions}
    out_map = DieMap(source=Path(), format="e142", wafer_id=wafer.wafer_id,
                     lot_id=grid.lot_id, rows=grid.rows, cols=grid.cols, bins=tuple(bins),
                     classes=classes, reference_dies=wafer.reference_dies,
                     pitch_mm=(wafer.pitch_mm, wafer.pitch_mm),
                     origin_location=grid.origin_location, axis_direction=grid.axis_direction,
                     orientation_deg=grid.orientation_deg, null_bin="FF",
                     descriptions=descriptions)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"{folder}: cannot create: {exc.strerror or exc}") from exc
    stem = f"{job_id}-{wafer.wafer_id}"
    map_path = folder / f"{stem}.xml"
    try:
        write_e142(out_map, map_path, map_name="PlaceResult")
    except MapError as exc:
        raise ExportError(str(exc)) from exc
    csv_path = folder / f"{stem}.csv"
    tmp = csv_path.with_name(csv_path.name + ".tmp")
    version = software_version()
    try:
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            writer = csv.writer(fh)
            writer.writerow(CSV_COLUMNS)
            for u in units:
                writer.writerow(_csv_row(u, grid, job_id, station_id, calibration, version))
        tmp.replace(csv_path)
    except OSError as exc:
        raise ExportError(f"{csv_path}: cannot write: {exc.strerror or exc}") from exc
    return WaferExport(map_path, csv_path, len(units))


def _csv_row(u: UnitRecord, grid: DieMap, job_id: str, station_id: str, calibration: str,
             version: str) -> list[str]:
    row, col = u.wafer_row, u.wafer_col
    in_grid = row is not None and col is not None and 0 <= row < grid.rows \
        and 0 <= col < grid.cols
    mx, my = grid.logical(row, col) if in_grid and row is not None and col is not None \
        else ("", "")
    map_bin = (grid.bins[row][col] or "") if in_grid and row is not None and col is not None \
        and grid.format != "recipe" else ""  # no input map: no input bin
    match = _SITE.fullmatch(u.site_id or "")
    return [
        u.die_id, job_id, station_id, u.wafer_id or "", "" if row is None else str(row),
        "" if col is None else str(col), str(mx), str(my), map_bin, u.site_id or "",
        match.group(1) if match else "", _num(u.pick_x_mm), _num(u.pick_y_mm),
        _num(u.pick_theta_deg, 4), _num(u.nozzle_dx_mm), _num(u.nozzle_dy_mm),
        _num(u.nozzle_dtheta_deg, 4), _num(u.target_x_mm), _num(u.target_y_mm),
        _num(u.target_theta_deg, 4), _um(u.post_dx_mm), _um(u.post_dy_mm),
        _num(u.post_dtheta_deg, 4), u.result.value, u.reason or "", _utc(u.created),
        _utc(u.finished), calibration, version,
    ]
