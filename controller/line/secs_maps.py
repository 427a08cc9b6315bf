"""Wafer maps over SECS-II stream 12 (SEMI E5), type 2 (array) map data: pure conversions.

A :class:`DieMap` goes out as S12F1 setup items (:func:`setup_send`) and S12F9 data
(:func:`map_data_send`); an S12F4 setup reply and an S12F16 data reply come back as a
:class:`DieMap` through a bin table (:func:`die_map_from_s12`). No I/O here: the link to the
host is :mod:`.secs_maps_link`.

Coordinates: ``ORLOC`` puts logical die (X 0, Y 0) in a corner of the map as drawn (1 upper
right, 2 upper left, 3 lower left, 4 lower right; 0, the centre die, is not supported); X
grows along a row and Y along a column away from that corner. ``STRP`` is the (X, Y) of the
first bin of ``BINLT``, which must be the first cell of the process axis ``PRAXI``: 0-3 rows
(0, 1 from the top row, 2, 3 from the bottom row; even: X increasing along each row, odd: X
decreasing), 4-7 columns (4, 5 from the left column, 6, 7 from the right; even: Y increasing
along each column, odd: Y decreasing). ``BINLT`` holds ``ROWCT * COLCT`` bins. A map goes out
in its listing order (top row first, left to right): PRAXI 0 when X grows to the right, 1
when it grows to the left; S12F3 asks for PRAXI 0.

Bins: a map whose codes are all two hex digits goes as ``U1`` values (``"0B"`` is 11); a map
of one-character codes as ASCII (``A``). ``NULBC`` marks cells without a die: the map's
``null_bin`` when it is free and encodable, else ``FF`` / ``.`` or the first free value.
Coming back, ``U1`` bins become two hex digits and ASCII bins one character each; the bin
table (codes upper-cased) gives each code's class; ``BCEQU``, ``PRDCT``, ``MLCL`` and
``RPSEL`` are not used to classify or check anything.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from secsgem.secs import variables as sv

from controller.job.maps.model import (
    AXIS_DIRECTIONS,
    ORIGIN_LOCATIONS,
    BinClass,
    DieMap,
    MapError,
)

__all__ = [
    "IDTYP_WAFER",
    "MAPFT_ARRAY",
    "ORLOC_CODES",
    "S12DataError",
    "check_mid",
    "die_map_from_s12",
    "map_data_send",
    "process_path",
    "setup_request",
    "setup_send",
]

#: ORLOC of each DieMap origin (E5: 0 centre die, not supported here)
ORLOC_CODES: Mapping[str, int] = {"UpperRight": 1, "UpperLeft": 2, "LowerLeft": 3,
                                  "LowerRight": 4}
_ORIGIN_OF = {v: k for k, v in ORLOC_CODES.items()}
IDTYP_WAFER = 0  # IDTYP: the MID is a wafer id
MAPFT_ARRAY = 1  # MAPFT: array format, type 2 map data (S12F9 / S12F15)
#: item positions in the messages read (DATLC of an S12F19 names the bad item by them)
ITEMS = {"S12F4": ("MID", "IDTYP", "FNLOC", "ORLOC", "RPSEL", "REFP", "DUTMS", "XDIES",
                   "YDIES", "ROWCT", "COLCT", "PRDCT", "BCEQU", "NULBC", "MLCL"),
         "S12F16": ("MID", "IDTYP", "STRP", "BINLT")}
_UNITS_MM = {"mm": 1.0, "um": 0.001, "micron": 0.001, "mil": 0.0254, "mils": 0.0254}
_HEX2 = re.compile(r"[0-9A-F]{2}")
_MID = re.compile(r"[\x21-\x7e](?:[\x20-\x7e]{0,78}[\x21-\x7e])?")
_ASCII_NULLS = ".-_*#@$%&+=~"
RowCol = tuple[int, int]


class S12DataError(MapError):
    """An S12 message whose data cannot be used as the map asked for: names the MID, the
    message and the item. ``maper`` is the E5 MAPER an S12F19 to the host would carry
    (0 ID not found, 1 invalid data, 2 format error); ``datlc`` the item's position."""

    def __init__(self, mid: str, message: str, item: str, reason: str, maper: int = 1) -> None:
        self.mid, self.message, self.item, self.maper = mid, message, item, maper
        names = ITEMS.get(message, ())
        self.datlc = names.index(item) if item in names else 0
        super().__init__(f"{message} (MID {mid!r}): {item}: {reason}")


def check_mid(mid: object) -> str:
    """``mid`` if it is a usable MID (1-80 printable ASCII characters, no edge spaces)."""
    if not isinstance(mid, str) or not _MID.fullmatch(mid):
        raise MapError(f"MID: must be 1-80 printable ASCII characters without leading or "
                       f"trailing spaces, got {mid!r}")
    return mid


def _axes(origin: str) -> tuple[bool, bool]:
    """(Y grows down the listing, X grows to the right) for an ORLOC corner."""
    return AXIS_DIRECTIONS[ORIGIN_LOCATIONS[origin]]


def _xy(cell: RowCol, rows: int, cols: int, origin: str) -> tuple[int, int]:
    down, right = _axes(origin)
    row, col = cell
    return (col if right else cols - 1 - col), (row if down else rows - 1 - row)


def process_path(rows: int, cols: int, origin: str, praxi: int) -> list[RowCol]:
    """The cells (row, col of the listing) in the order of process axis ``praxi`` (0-7, see
    the module doc) for a map with its origin at ``origin``."""
    down, right = _axes(origin)
    if not 0 <= praxi <= 7:
        raise ValueError(f"PRAXI {praxi} is not 0-7")
    if praxi < 4:
        outer = range(rows) if praxi < 2 else range(rows - 1, -1, -1)
        inner = list(range(cols)) if right == (praxi % 2 == 0) else list(range(cols - 1, -1, -1))
        return [(r, c) for r in outer for c in inner]
    outer = range(cols) if praxi < 6 else range(cols - 1, -1, -1)
    inner = list(range(rows)) if down == (praxi % 2 == 0) else list(range(rows - 1, -1, -1))
    return [(r, c) for c in outer for r in inner]


# ---- DieMap -> S12 -----------------------------------------------------------------------
def _origin(die_map: DieMap, mid: str, message: str) -> str:
    origin = die_map.origin_location
    if origin not in ORLOC_CODES:
        raise S12DataError(mid, message, "ORLOC", f"origin {origin!r} is not one of "
                           f"{', '.join(ORLOC_CODES)}")
    if die_map.axis_direction != ORIGIN_LOCATIONS[origin]:
        raise S12DataError(mid, message, "ORLOC", f"axis direction {die_map.axis_direction} "
                           f"does not point into the map from {origin} (S12 has no axis item)")
    return origin


def _encode_bins(die_map: DieMap, mid: str, message: str) -> tuple[list[int] | str, int | str]:
    """(BINLT values in listing order, NULBC) of ``die_map``."""
    codes = {c for row in die_map.bins for c in row if c is not None}
    null = die_map.null_bin or ""
    if all(_HEX2.fullmatch(c.upper()) for c in codes):
        used = {int(c, 16) for c in codes}
        wish = [int(null, 16)] if _HEX2.fullmatch(null.upper()) else []
        free = [v for v in [*wish, 0xFF, *range(0xFF)] if v not in used]
        if not free:
            raise S12DataError(mid, message, "NULBC", "all 256 U1 bin codes are in use")
        nul = free[0]
        return [nul if c is None else int(c, 16) for row in die_map.bins for c in row], nul
    if all(len(c) == 1 and 0x20 < ord(c) < 0x7F for c in codes):
        wish_a = [null] if len(null) == 1 and 0x20 < ord(null) < 0x7F else []
        ascii_free = [v for v in [*wish_a, *_ASCII_NULLS, *map(chr, range(0x21, 0x7F))]
                      if v not in codes]
        if not ascii_free:
            raise S12DataError(mid, message, "NULBC", "every printable character is a bin code")
        nul = ascii_free[0]
        return "".join(nul if c is None else c for row in die_map.bins for c in row), nul
    odd = sorted(c for c in codes if not (_HEX2.fullmatch(c.upper()) or len(c) == 1))
    what = (f"bin code {odd[0]!r} is neither two hex digits (U1) nor one character (ASCII)"
            if odd else "the bin codes mix two hex digits and single characters")
    raise S12DataError(mid, message, "BINLT", what)


def _listing_praxi(origin: str) -> int:
    """The PRAXI of the listing order (top row first, left to right in each row)."""
    return 0 if _axes(origin)[1] else 1


def setup_send(die_map: DieMap, mid: str) -> dict[str, Any]:
    """The S12F1 items of ``die_map`` sent as MID ``mid`` (die pitch in mm as F8)."""
    check_mid(mid)
    origin = _origin(die_map, mid, "S12F1")
    _binlt, nulbc = _encode_bins(die_map, mid, "S12F1")
    refp = [list(_xy(rc, die_map.rows, die_map.cols, origin)) for rc in die_map.reference_dies]
    px, py = die_map.pitch_mm or (0.0, 0.0)
    dies = sum(c is not None for row in die_map.bins for c in row)
    return {"MID": mid, "IDTYP": IDTYP_WAFER, "FNLOC": die_map.orientation_deg, "FFROT": 0,
            "ORLOC": ORLOC_CODES[origin], "RPSEL": 0, "REFP": refp, "DUTMS": "mm",
            "XDIES": sv.F8(px), "YDIES": sv.F8(py), "ROWCT": sv.U4(die_map.rows),
            "COLCT": sv.U4(die_map.cols), "NULBC": nulbc, "PRDCT": sv.U4(dies),
            "PRAXI": _listing_praxi(origin)}


def map_data_send(die_map: DieMap, mid: str) -> dict[str, Any]:
    """The S12F9 items of ``die_map``: every bin in listing order from STRP."""
    check_mid(mid)
    origin = _origin(die_map, mid, "S12F9")
    binlt, _nulbc = _encode_bins(die_map, mid, "S12F9")
    first = process_path(die_map.rows, die_map.cols, origin, _listing_praxi(origin))[0]
    return {"MID": mid, "IDTYP": IDTYP_WAFER,
            "STRP": list(_xy(first, die_map.rows, die_map.cols, origin)), "BINLT": binlt}


def setup_request(mid: str, bin_table: Mapping[str, BinClass]) -> dict[str, Any]:
    """The S12F3 items asking for MID ``mid`` as type 2 data, rows from the top (PRAXI 0),
    origin upper left preferred; BCEQU the bin table's good codes when they encode."""
    check_mid(mid)
    good = sorted(c for c, k in bin_table.items() if k is BinClass.GOOD)
    bcequ: list[int] | str = []
    if good and all(_HEX2.fullmatch(c.upper()) for c in good):
        bcequ = [int(c, 16) for c in good]
    elif good and all(len(c) == 1 for c in good):
        bcequ = "".join(good)
    return {"MID": mid, "IDTYP": IDTYP_WAFER, "MAPFT": MAPFT_ARRAY, "FNLOC": [], "FFROT": [],
            "ORLOC": ORLOC_CODES["UpperLeft"], "PRAXI": 0, "BCEQU": bcequ, "NULBC": []}


# ---- S12 -> DieMap -----------------------------------------------------------------------
def _one(value: Any) -> Any:
    return value[0] if isinstance(value, list | tuple) and len(value) == 1 else value


def _int(items: Mapping[str, Any], item: str, mid: str, message: str, lo: int = 0) -> int:
    value = _one(items.get(item))
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise S12DataError(mid, message, item, f"must be an integer >= {lo}, got "
                           f"{items.get(item)!r}", maper=2)
    return value


def _number(items: Mapping[str, Any], item: str, mid: str) -> float:
    value = _one(items.get(item))
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise S12DataError(mid, "S12F4", item, f"must be a number >= 0, got "
                           f"{items.get(item)!r}", maper=2)
    return float(value)


def _check_id(items: Mapping[str, Any], mid: str, message: str) -> None:
    got = items.get("MID")
    got = got.decode("ascii", "replace") if isinstance(got, bytes | bytearray) else got
    if got != mid:
        raise S12DataError(mid, message, "MID", f"is {got!r}, the map asked for is {mid!r}",
                           maper=0)
    if _int(items, "IDTYP", mid, message) != IDTYP_WAFER:
        raise S12DataError(mid, message, "IDTYP", f"is {items.get('IDTYP')!r}, not 0 (wafer)")


def _null_code(value: Any, mid: str) -> str | None:
    """NULBC as a map code (U1 -> two hex digits); ``None``: no null code."""
    value = _one(value)
    if value in ([], "", None):
        return None
    if isinstance(value, str) and len(value) == 1:
        return value
    if isinstance(value, int) and not isinstance(value, bool) and 0 <= value <= 0xFF:
        return f"{value:02X}"
    raise S12DataError(mid, "S12F4", "NULBC", f"must be one U1 or one character, got "
                       f"{value!r}", maper=2)


def _bins(value: Any, null: str | None, mid: str) -> list[str]:
    if isinstance(value, str):
        if null is not None and len(null) != 1:
            raise S12DataError(mid, "S12F16", "BINLT", f"ASCII bins, but S12F4 NULBC is U1 "
                               f"{null}", maper=2)
        return list(value)
    values = [value] if isinstance(value, int) else value
    if not isinstance(values, list) or not all(
            isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 0xFF for v in values):
        raise S12DataError(mid, "S12F16", "BINLT", "must be U1 values or ASCII, got "
                           f"{str(value)[:40]}", maper=2)
    if null is not None and len(null) != 2:
        raise S12DataError(mid, "S12F16", "BINLT", f"U1 bins, but S12F4 NULBC is ASCII "
                           f"{null!r}", maper=2)
    return [f"{v:02X}" for v in values]


def _pitch(setup: Mapping[str, Any], mid: str) -> tuple[float, float] | None:
    px, py = _number(setup, "XDIES", mid), _number(setup, "YDIES", mid)
    if px == 0 or py == 0:
        return None
    units = str(_one(setup.get("DUTMS")) or "").strip().lower()
    if units not in _UNITS_MM:
        raise S12DataError(mid, "S12F4", "DUTMS", f"unit {setup.get('DUTMS')!r} is not one of "
                           f"{', '.join(_UNITS_MM)}")
    return px * _UNITS_MM[units], py * _UNITS_MM[units]


def _references(setup: Mapping[str, Any], rows: int, cols: int, origin: str, mid: str
                ) -> list[tuple[int, int]]:
    raw = setup.get("REFP") or []
    points = raw if isinstance(raw, list) else [raw]
    if points and all(isinstance(p, int) for p in points):
        points = [points]  # a single point (X, Y)
    out = []
    for k, p in enumerate(points):
        if (not isinstance(p, list | tuple) or len(p) != 2
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in p)):
            raise S12DataError(mid, "S12F4", "REFP", f"point {k + 1} must be (X, Y), got {p!r}",
                               maper=2)
        x, y = p
        if not (0 <= x < cols and 0 <= y < rows):
            raise S12DataError(mid, "S12F4", "REFP", f"point {k + 1} ({x}, {y}) is outside "
                               f"the {cols} x {rows} map")
        down, right = _axes(origin)
        out.append(((y if down else rows - 1 - y), (x if right else cols - 1 - x)))
    return out


def die_map_from_s12(mid: str, setup: Mapping[str, Any], data: Mapping[str, Any],
                     bin_table: Mapping[str, BinClass], praxi: int = 0) -> DieMap:
    """The map of an S12F4 reply ``setup`` and an S12F16 reply ``data`` (secsgem ``get()``
    dicts) for MID ``mid``, sent along process axis ``praxi`` (the one S12F3 asked for);
    :class:`S12DataError` naming the message and item of anything unusable."""
    check_mid(mid)
    _check_id(setup, mid, "S12F4")
    orloc = _int(setup, "ORLOC", mid, "S12F4")
    if orloc not in _ORIGIN_OF:
        what = "the centre die" if orloc == 0 else "reserved"
        raise S12DataError(mid, "S12F4", "ORLOC", f"{orloc} ({what}) is not supported: only the "
                           "corners 1-4")
    origin = _ORIGIN_OF[orloc]
    if not 0 <= praxi <= 7:
        raise S12DataError(mid, "S12F16", "PRAXI", f"{praxi} is not supported: only 0-7")
    rows, cols = _int(setup, "ROWCT", mid, "S12F4", 1), _int(setup, "COLCT", mid, "S12F4", 1)
    fnloc = _one(setup.get("FNLOC"))
    fnloc = 0 if fnloc in ([], None) else _int(setup, "FNLOC", mid, "S12F4")
    if fnloc not in (0, 90, 180, 270):
        raise S12DataError(mid, "S12F4", "FNLOC", f"must be 0, 90, 180 or 270, got {fnloc}")
    null = _null_code(setup.get("NULBC"), mid)
    pitch = _pitch(setup, mid)
    refs = _references(setup, rows, cols, origin, mid)

    _check_id(data, mid, "S12F16")
    strp = data.get("STRP")
    if (not isinstance(strp, list) or len(strp) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in strp)):
        raise S12DataError(mid, "S12F16", "STRP", f"must be (X, Y), got {strp!r}", maper=2)
    bins = _bins(data.get("BINLT"), null, mid)
    if len(bins) != rows * cols:
        raise S12DataError(mid, "S12F16", "BINLT", f"{len(bins)} bins, but ROWCT x COLCT from "
                           f"STRP ({strp[0]}, {strp[1]}) is {rows} x {cols} = {rows * cols}")
    path = process_path(rows, cols, origin, praxi)
    first = _xy(path[0], rows, cols, origin)
    if tuple(strp) != first:
        raise S12DataError(mid, "S12F16", "STRP", f"({strp[0]}, {strp[1]}) is not the first die "
                           f"of PRAXI {praxi} from ORLOC {orloc}: expected {first}")
    grid: list[list[str | None]] = [[None] * cols for _ in range(rows)]
    classes: dict[str, BinClass] = {}
    for (r, c), code in zip(path, bins, strict=True):
        if code == null:
            continue
        grid[r][c] = code
        if code not in classes:
            cls = bin_table.get(code.upper())
            if cls is None:
                x, y = _xy((r, c), rows, cols, origin)
                raise S12DataError(mid, "S12F16", "BINLT", f"bin code {code!r} at (X {x}, Y {y})"
                                   " is not in the bin table")
            classes[code] = cls
    for k, (r, c) in enumerate(refs):
        if grid[r][c] is None:
            raise S12DataError(mid, "S12F4", "REFP", f"point {k + 1} is a cell without a die "
                               "(NULBC)")
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", mid)
    return DieMap(source=Path(f"S12F16-{safe}"), format="s12", wafer_id=mid, lot_id="",
                  rows=rows, cols=cols, bins=tuple(tuple(r) for r in grid), classes=classes,
                  reference_dies=tuple(refs), pitch_mm=pitch, origin_location=origin,
                  axis_direction=ORIGIN_LOCATIONS[origin], orientation_deg=fnloc,
                  null_bin=null or "")
