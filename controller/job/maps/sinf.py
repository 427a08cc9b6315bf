"""SINF text wafer maps (the simple prober format, a subset of KLA's INF): read and write.

Header lines are ``KEY:value``: ``DEVICE``, ``LOT``, ``WAFER`` (ids), ``FNLOC`` (flat at 0, 90,
180 or 270 deg), ``ROWCT`` / ``COLCT`` (rows, columns; required), ``BCEQU`` (good bin codes,
comma or space separated; default ``01``), ``REFPX`` / ``REFPY`` (a reference die's column and
row, 0-based in the listing), ``DUTMS`` (``mm`` or ``mil``), ``XDIES`` / ``YDIES`` (die step),
``DIECT`` (dies in the map, checked when given); other keys (``COMMENT``, ...) are kept out of
the way. Then one ``RowData:`` line per row, top row first: space-separated hex bin codes,
``__`` for no die, ``@@`` for an uninspected die. Without a bin table: ``BCEQU`` codes are
good, ``FF`` (reference die) and ``@@`` skip, every other code bad. Logical coordinates:
origin upper left, X right, Y down.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from pathlib import Path

from controller.job.maps.model import BinClass, DieMap, MapError

__all__ = ["read_sinf", "write_sinf"]

_HEX = re.compile(r"[0-9A-F]{2,4}")
_NO_DIE = "__"
_UNINSPECTED = "@@"
_REFERENCE = "FF"
_UNITS_MM = {"mm": 1.0, "mil": 0.0254, "mils": 0.0254, "um": 0.001}


def _number(value: str, src: Path, line: int, key: str, integer: bool) -> float:
    try:
        out = float(int(value)) if integer else float(value)
    except ValueError as exc:
        kind = "an integer" if integer else "a number"
        raise MapError(f"{src}: line {line}: {key} must be {kind}, got {value!r}") from exc
    if out != out or out in (float("inf"), float("-inf")) or out < 0:
        raise MapError(f"{src}: line {line}: {key} must be >= 0, got {value!r}")
    return out


def read_sinf(path: str | Path, bin_table: Mapping[str, BinClass] | None = None) -> DieMap:
    """Read SINF map ``path`` (see the module doc); :class:`MapError` naming the file, the
    line and the reason for anything unusable."""
    src = Path(path)
    try:
        text = src.read_text("utf-8", errors="strict")
    except UnicodeDecodeError as exc:
        raise MapError(f"{src}: not a text file (byte {exc.start} is not UTF-8)") from exc
    except OSError as exc:
        raise MapError(f"{src}: cannot read: {exc.strerror or exc}") from exc
    return parse_sinf(text, src, bin_table)


def parse_sinf(text: str, src: Path, bin_table: Mapping[str, BinClass] | None = None
               ) -> DieMap:
    """:func:`read_sinf` on the file's text (``src`` names it in errors)."""
    header: dict[str, tuple[str, int]] = {}
    rows: list[tuple[str | None, ...]] = []
    row_lines: list[int] = []
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise MapError(f"{src}: line {n}: not a KEY:value line: {line[:40]!r}")
        key = key.strip().upper()
        if key == "ROWDATA":
            cells: list[str | None] = []
            for tok in value.split():
                tok = tok.upper()
                if tok == _NO_DIE:
                    cells.append(None)
                elif tok == _UNINSPECTED or _HEX.fullmatch(tok):
                    cells.append(tok)
                else:
                    raise MapError(f"{src}: line {n}: bad bin code {tok!r} in RowData "
                                   "(hex digits, __ or @@)")
            rows.append(tuple(cells))
            row_lines.append(n)
        else:
            if rows:
                raise MapError(f"{src}: line {n}: header key {key} after the RowData lines")
            header[key] = (value.strip(), n)
    for key in ("ROWCT", "COLCT"):
        if key not in header:
            raise MapError(f"{src}: no {key} line (rows and columns are required)")
    n_rows = int(_number(header["ROWCT"][0], src, header["ROWCT"][1], "ROWCT", True))
    n_cols = int(_number(header["COLCT"][0], src, header["COLCT"][1], "COLCT", True))
    if n_rows < 1 or n_cols < 1:
        raise MapError(f"{src}: ROWCT and COLCT must be >= 1, got {n_rows} x {n_cols}")
    if len(rows) != n_rows:
        raise MapError(f"{src}: {len(rows)} RowData lines, ROWCT is {n_rows}")
    for row, n in zip(rows, row_lines, strict=True):
        if len(row) != n_cols:
            raise MapError(f"{src}: line {n}: RowData has {len(row)} bins, COLCT is {n_cols}")
    if "DIECT" in header:
        value, n = header["DIECT"]
        want = int(_number(value, src, n, "DIECT", True))
        have = sum(c is not None for row in rows for c in row)
        if want != have:
            raise MapError(f"{src}: line {n}: DIECT is {want}, the rows hold {have} dies")

    good = {t.upper() for t in re.split(r"[\s,]+", header.get("BCEQU", ("01", 0))[0]) if t}
    good = good or {"01"}
    classes: dict[str, BinClass] = {}
    for row, n in zip(rows, row_lines, strict=True):
        for j, code in enumerate(row):
            if code is None or code in classes:
                continue
            if bin_table is not None:
                cls = bin_table.get(code)
                if cls is None and code == _UNINSPECTED:
                    cls = BinClass.SKIP
                if cls is None:
                    raise MapError(f"{src}: line {n}, bin {j + 1}: bin code {code!r} is not in "
                                   "the bin table ([wafer] bins)")
            elif code in good:
                cls = BinClass.GOOD
            elif code in (_REFERENCE, _UNINSPECTED):
                cls = BinClass.SKIP
            else:
                cls = BinClass.BAD
            classes[code] = cls

    pitch = None
    if "XDIES" in header and "YDIES" in header:
        units, un = header.get("DUTMS", ("mm", 0))
        scale = _UNITS_MM.get(units.lower())
        if scale is None:
            raise MapError(f"{src}: line {un}: DUTMS must be mm or mil, got {units!r}")
        px = _number(header["XDIES"][0], src, header["XDIES"][1], "XDIES", False)
        py = _number(header["YDIES"][0], src, header["YDIES"][1], "YDIES", False)
        if px > 0 and py > 0:
            pitch = (px * scale, py * scale)
    refs: list[tuple[int, int]] = [(r, c) for r in range(n_rows) for c in range(n_cols)
                                   if rows[r][c] == _REFERENCE]
    if header.get("REFPX", ("", 0))[0] or header.get("REFPY", ("", 0))[0]:
        if "REFPX" not in header or "REFPY" not in header:
            raise MapError(f"{src}: REFPX and REFPY must be given together")
        x = int(_number(header["REFPX"][0], src, header["REFPX"][1], "REFPX", True))
        y = int(_number(header["REFPY"][0], src, header["REFPY"][1], "REFPY", True))
        if not (x < n_cols and y < n_rows):
            raise MapError(f"{src}: line {header['REFPX'][1]}: reference die ({x}, {y}) is "
                           f"outside the {n_cols} x {n_rows} map")
        if rows[y][x] is None:
            raise MapError(f"{src}: line {header['REFPX'][1]}: reference die ({x}, {y}) is a "
                           "cell without a die (__)")
        if (y, x) not in refs:
            refs.insert(0, (y, x))
    fnloc = header.get("FNLOC", ("0", 0))
    flat = int(_number(fnloc[0] or "0", src, fnloc[1], "FNLOC", True))
    if flat not in (0, 90, 180, 270):
        raise MapError(f"{src}: line {fnloc[1]}: FNLOC must be 0, 90, 180 or 270, got {flat}")
    return DieMap(source=src, format="sinf", wafer_id=header.get("WAFER", ("", 0))[0],
                  lot_id=header.get("LOT", ("", 0))[0], rows=n_rows, cols=n_cols,
                  bins=tuple(rows), classes=classes, reference_dies=tuple(refs),
                  pitch_mm=pitch, origin_location="UpperLeft", axis_direction="DownRight",
                  null_bin=_NO_DIE)


def write_sinf(die_map: DieMap, path: str | Path, device: str = "") -> Path:
    """Write ``die_map`` as SINF (its good codes as ``BCEQU``, pitch in mm, the first
    reference die as ``REFPX`` / ``REFPY``). Returns the path."""
    good = sorted(c for c, k in die_map.classes.items() if k is BinClass.GOOD)
    lines = [f"DEVICE:{device}", f"LOT:{die_map.lot_id}", f"WAFER:{die_map.wafer_id}",
             "FNLOC:0", f"ROWCT:{die_map.rows}", f"COLCT:{die_map.cols}",
             f"BCEQU:{' '.join(good)}"]
    if die_map.reference_dies:
        r, c = die_map.reference_dies[0]
        lines += [f"REFPX:{c}", f"REFPY:{r}"]
    if die_map.pitch_mm is not None:
        lines += ["DUTMS:mm", f"XDIES:{die_map.pitch_mm[0]!r}", f"YDIES:{die_map.pitch_mm[1]!r}"]
    dies = sum(c is not None for row in die_map.bins for c in row)
    lines.append(f"DIECT:{dies}")
    for row in die_map.bins:
        lines.append("RowData:" + " ".join(_NO_DIE if c is None else c for c in row))
    out = Path(path)
    try:
        out.write_text("\n".join(lines) + "\n", "utf-8")
    except OSError as exc:
        raise MapError(f"{out}: cannot write: {exc.strerror or exc}") from exc
    return out
