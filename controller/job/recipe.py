"""job.toml -> :class:`Job`: wafer map, substrate layout, die model and die count.

Checked when loaded, before anything moves: a missing, unknown or out-of-range key raises
:class:`RecipeError` (``ValueError``) whose message starts with the dotted key
(``wafer.rows: must be >= 1, got 0``). Lengths mm, angles deg, machine frame. The example
(24 dies on the simulator's default wafer and substrate) is ``controller/defaults/job.toml``
(:func:`default_job_path`)::

    [job]
    id = "demo-24"               # job id (journal key); non-empty
    die_count = 24               # good dies to place, 1 .. sites available

    [wafer]
    id = "W1"                    # die ids are "<id>-R<row:02>C<col:02>", e.g. "W1-R03C07"
    rows = 8
    cols = 8
    pitch_mm = 1.2               # die pitch, both directions
    origin_mm = [60.0, 140.0]    # nominal centre of die (row 0, col 0)
    row_direction = "-y"         # machine direction of increasing row: +x | -x | +y | -y
    col_direction = "+x"         # machine direction of increasing col (perpendicular to rows)
    reference_dies = [[0, 0], [0, 7], [7, 0]]   # [row, col] dies to map the wafer from (>= 2)
    bad = []                     # [row, col] dies known bad (e.g. prober map): never picked
    skip = []                    # [row, col] dies not to pick in this job
    order = "serpentine"         # pick order: "rows" or "serpentine"
    magazine = 1                 # wafers of this grid in the magazine (1..99): when a wafer's
    #                            #   dies run out the next slot is loaded through the IO board
    #                            #   and mapped; wafer ids count on from id (W1, W2, ...)
    first_slot = 1               # magazine slot of the wafer on the chuck at the start
    # map = "W1.xml"             # or: the prober's wafer map, E142 XML or SINF (told apart by
    #                            #   content; path relative to job.toml). It then gives rows,
    #                            #   cols, pitch (unless the file has none: pitch_mm), the row
    #                            #   and col directions (from its Orientation), the reference
    #                            #   dies (when it names >= 2; else reference_dies), bad and
    #                            #   skip dies; those keys are refused beside it, except skip
    #                            #   (added to the map's). origin_mm is then the nominal centre
    #                            #   of the map's logical origin die (X 0, Y 0); id defaults to
    #                            #   the map's wafer id and must match it when given.
    # maps = ["W1.xml", "W2.sinf"]   # or: one map per magazine slot from first_slot, each
    #                            #   giving its own wafer (id and grid); wafer.magazine and
    #                            #   wafer.id are then refused (the list sets both)
    # bins = { "01" = "good", "0B" = "bad", "FF" = "skip" }   # bin table (with map): every
    #                            #   bin code of the map, good | bad | skip; without it E142
    #                            #   BinQuality Pass/Fail, SINF BCEQU good, FF/@@ skip, else bad

    [substrate]
    rows = 2                     # sites per strip: rows x cols, ids "S<strip>-<index:02>",
    cols = 6                     #   index = row * cols + col
    pitch_mm = 4.0
    origin_mm = [200.0, 120.0]   # nominal cross of site (row 0, col 0) of the strip in place
    row_direction = "-y"
    col_direction = "+x"
    strips = 2                   # strips available to this job (indexed in one after another)
    first_strip = 1              # number of the strip in place at the start

    [die]
    size_mm = [0.9, 0.9]         # die outline (width, height)
    teach = { row = 0, col = 0 } # teach the model from this die at job start, or:
    # template = "die.png"       # a template image (path relative to job.toml)
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from controller.config import TableReader
from controller.job.maps import BinClass, DieMap, MapError, parse_bin_table, read_map

__all__ = [
    "DieModelSpec",
    "Job",
    "RecipeError",
    "SiteRef",
    "SubstrateLayout",
    "WaferMap",
    "default_job_path",
    "load_default_job",
    "load_job",
    "parse_job",
]

DIRECTIONS: Mapping[str, tuple[float, float]] = {
    "+x": (1.0, 0.0),
    "-x": (-1.0, 0.0),
    "+y": (0.0, 1.0),
    "-y": (0.0, -1.0),
}
_MAX_GRID = 1000
#: machine (row_direction, col_direction) of a map drawn at E142 Orientation 0/90/180/270
#: (deg, the map turned clockwise seen from above; at 0 its top is +y, its right +x)
MAP_DIRECTIONS: Mapping[int, tuple[str, str]] = {
    0: ("-y", "+x"), 90: ("-x", "-y"), 180: ("+y", "-x"), 270: ("+x", "+y")}
#: keys a wafer map gives, refused beside ``[wafer] map``
_MAP_KEYS = ("rows", "cols", "row_direction", "col_direction", "bad")
_MAX_DIES = 1_000_000


class RecipeError(ValueError):
    """A job.toml key that is missing, unknown, of the wrong type or out of range (message
    starts with the dotted key), or an unreadable / invalid file (message names the file)."""


RowCol = tuple[int, int]


def _grid_position(
    origin: tuple[float, float],
    pitch: float,
    row_direction: str,
    col_direction: str,
    row: int,
    col: int,
) -> tuple[float, float]:
    rx, ry = DIRECTIONS[row_direction]
    cx, cy = DIRECTIONS[col_direction]
    return (
        origin[0] + pitch * (row * rx + col * cx),
        origin[1] + pitch * (row * ry + col * cy),
    )


@dataclass(frozen=True)
class WaferMap:
    """The wafer's die grid and which dies to leave alone."""

    wafer_id: str
    rows: int
    cols: int
    pitch_mm: float
    origin_mm: tuple[float, float]
    row_direction: str
    col_direction: str
    reference_dies: tuple[RowCol, ...]
    bad: frozenset[RowCol]
    skip: frozenset[RowCol]
    order: str
    die_map: DieMap | None = None  # the prober's map the grid came from, if any

    def position(self, row: int, col: int) -> tuple[float, float]:
        """Nominal machine (x, y) mm of die (row, col) (before wafer mapping)."""
        return _grid_position(
            self.origin_mm, self.pitch_mm, self.row_direction, self.col_direction, row, col
        )

    def die_id(self, row: int, col: int) -> str:
        """Die id, e.g. ``"W1-R03C07"``."""
        return f"{self.wafer_id}-R{row:02d}C{col:02d}"

    def pick_order(self) -> list[RowCol]:
        """Every die (row, col) in pick order, bad and skipped ones included (the cycle
        records those as skipped so every die is accounted for)."""
        out: list[RowCol] = []
        for r in range(self.rows):
            cols: Iterable[int] = range(self.cols)
            if self.order == "serpentine" and r % 2 == 1:
                cols = reversed(range(self.cols))
            out.extend((r, c) for c in cols)
        return out


@dataclass(frozen=True)
class SiteRef:
    """One substrate site: strip number (1-based), index in the strip, grid cell, id, nominal
    cross position (mm)."""

    strip: int
    index: int
    row: int
    col: int
    site_id: str
    x_mm: float
    y_mm: float


@dataclass(frozen=True)
class SubstrateLayout:
    """Sites of one strip, and how many strips the job may use."""

    rows: int
    cols: int
    pitch_mm: float
    origin_mm: tuple[float, float]
    row_direction: str
    col_direction: str
    strips: int
    first_strip: int

    @property
    def sites_per_strip(self) -> int:
        """Sites on one strip."""
        return self.rows * self.cols

    @property
    def site_total(self) -> int:
        """Sites on all the job's strips."""
        return self.sites_per_strip * self.strips

    @staticmethod
    def site_id(strip: int, index: int) -> str:
        """Site id, e.g. ``"S1-05"`` (strip 1, index 5)."""
        return f"S{strip}-{index:02d}"

    def position(self, row: int, col: int) -> tuple[float, float]:
        """Nominal machine (x, y) mm of site (row, col) of the strip in place."""
        return _grid_position(
            self.origin_mm, self.pitch_mm, self.row_direction, self.col_direction, row, col
        )

    def sites(self, strip: int) -> list[SiteRef]:
        """Sites of strip number ``strip`` in fill order (index order)."""
        out = []
        for index in range(self.sites_per_strip):
            row, col = divmod(index, self.cols)
            x, y = self.position(row, col)
            out.append(SiteRef(strip, index, row, col, self.site_id(strip, index), x, y))
        return out

    def strip_numbers(self) -> list[int]:
        """The job's strip numbers in use order."""
        return list(range(self.first_strip, self.first_strip + self.strips))


@dataclass(frozen=True)
class DieModelSpec:
    """How to get the die model: teach from die ``teach`` (row, col), or a ``template`` image."""

    size_mm: tuple[float, float]
    teach: RowCol | None
    template: Path | None


@dataclass(frozen=True)
class Job:
    """A checked recipe. ``digest`` is the SHA-256 of the recipe's canonical content (the
    journal refuses to resume a job whose recipe changed)."""

    job_id: str
    die_count: int
    wafer: WaferMap  # the wafer on the chuck (the first of ``wafers`` until a change)
    substrate: SubstrateLayout
    die: DieModelSpec
    digest: str
    source: Path | None = None
    #: every wafer of the magazine, in slot order (``first_slot`` first); one without a magazine
    wafers: tuple[WaferMap, ...] = ()
    first_slot: int = 1

    def slot_of(self, wafer_id: str) -> int:
        """Magazine slot of wafer ``wafer_id`` (KeyError for a wafer not in the job)."""
        for i, w in enumerate(self.wafers or (self.wafer,)):
            if w.wafer_id == wafer_id:
                return self.first_slot + i
        raise KeyError(wafer_id)

    def wafer_in_slot(self, slot: int) -> WaferMap | None:
        """The wafer of magazine ``slot``, or None when the job has none there."""
        wafers = self.wafers or (self.wafer,)
        i = slot - self.first_slot
        return wafers[i] if 0 <= i < len(wafers) else None

    def next_wafer(self) -> WaferMap | None:
        """The wafer after the one on the chuck, or None at the end of the magazine."""
        return self.wafer_in_slot(self.slot_of(self.wafer.wafer_id) + 1)


def magazine_ids(first: str, count: int) -> list[str]:
    """Ids of ``count`` wafers: ``first``, then its trailing number counted on (W1, W2, ...),
    or ``first-2``, ``first-3`` ... when it has none (the simulator's magazine does the same)."""
    m = re.match(r"^(.*?)(\d+)$", first)
    if m is None:
        return [first] + [f"{first}-{k}" for k in range(2, count + 1)]
    stem, number, width = m.group(1), int(m.group(2)), len(m.group(2))
    return [f"{stem}{number + k:0{width}d}" for k in range(count)]


def _cells(reader: TableReader, name: str, rows: int, cols: int, default: Any) -> list[RowCol]:
    raw = reader.raw(name, default)
    where = reader.key(name)
    if not isinstance(raw, list):
        raise RecipeError(f"{where}: must be a list of [row, col] pairs, got {raw!r}")
    out: list[RowCol] = []
    for i, item in enumerate(raw):
        if (
            not isinstance(item, list)
            or len(item) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in item)
        ):
            raise RecipeError(f"{where}[{i}]: must be [row, col] integers, got {item!r}")
        r, c = item
        if not (0 <= r < rows and 0 <= c < cols):
            raise RecipeError(f"{where}[{i}]: die [{r}, {c}] is outside the {rows} x {cols} wafer")
        out.append((r, c))
    return out


def _directions(reader: TableReader) -> tuple[str, str]:
    row_dir = reader.string("row_direction", "-y", choices=tuple(DIRECTIONS))
    col_dir = reader.string("col_direction", "+x", choices=tuple(DIRECTIONS))
    if row_dir[1] == col_dir[1]:
        raise RecipeError(
            f"{reader.key('col_direction')}: must be perpendicular to row_direction "
            f"({row_dir}), got {col_dir}"
        )
    return row_dir, col_dir


def _digest(data: Mapping[str, Any]) -> str:
    def canon(obj: Any) -> str:
        if isinstance(obj, Mapping):
            return "{" + ",".join(f"{k!r}:{canon(obj[k])}" for k in sorted(obj)) + "}"
        if isinstance(obj, list):
            return "[" + ",".join(canon(v) for v in obj) + "]"
        return repr(obj)

    return hashlib.sha256(canon(data).encode("utf-8")).hexdigest()


def parse_job(data: Mapping[str, Any], base: Path, source: Path | None = None) -> Job:
    """Check a parsed job.toml mapping; ``base`` resolves a relative template path."""
    top = TableReader(data, "", RecipeError)

    map_digest = ""
    map_wafers: tuple[WaferMap, ...] = ()
    with top.section("wafer") as w:
        if w.has("map") and w.has("maps"):
            raise RecipeError("wafer.maps: give either wafer.map or wafer.maps, not both")
        if w.has("map") or w.has("maps"):
            map_wafers, map_digest = _wafers_from_maps(w, base)
            wafer = map_wafers[0]
            rows, cols, pitch = wafer.rows, wafer.cols, min(m.pitch_mm for m in map_wafers)
        else:
            if w.has("bins"):
                raise RecipeError("wafer.bins: a bin table needs a wafer map (wafer.map)")
            wafer_id = _wafer_id(w.string("id", nonempty=True))
            rows = w.integer("rows", ge=1, le=_MAX_GRID)
            cols = w.integer("cols", ge=1, le=_MAX_GRID)
            pitch = w.number("pitch_mm", gt=0.0, le=100.0)
            origin = w.pair("origin_mm")
            row_dir, col_dir = _directions(w)
            refs = _cells(w, "reference_dies", rows, cols, _default_refs(rows, cols))
            if len(set(refs)) < 2 and rows * cols > 1:
                raise RecipeError("wafer.reference_dies: need at least 2 distinct dies")
            bad = frozenset(_cells(w, "bad", rows, cols, []))
            skip = frozenset(_cells(w, "skip", rows, cols, []))
            order = w.string("order", "serpentine", choices=("rows", "serpentine"))
            wafer = WaferMap(wafer_id, rows, cols, pitch, origin, row_dir, col_dir, tuple(refs),
                             bad, skip, order)
        magazine = len(map_wafers) if w.has("maps") else w.integer("magazine", 1, ge=1, le=99)
        first_slot = w.integer("first_slot", 1, ge=1, le=99)
        if first_slot + magazine - 1 > 99:
            raise RecipeError(f"wafer.magazine: {magazine} wafers from slot {first_slot} "
                              "go past slot 99")
        if magazine > 1 and w.has("map"):
            raise RecipeError("wafer.magazine: a prober map (wafer.map) describes one wafer; "
                              "give one map per slot (wafer.maps) or the grid keys")
        wafers = map_wafers or tuple(dataclasses.replace(wafer, wafer_id=i)
                                     for i in magazine_ids(wafer.wafer_id, magazine))

    with top.section("substrate") as s:
        s_rows = s.integer("rows", ge=1, le=_MAX_GRID)
        s_cols = s.integer("cols", ge=1, le=_MAX_GRID)
        s_pitch = s.number("pitch_mm", gt=0.0, le=500.0)
        s_origin = s.pair("origin_mm")
        s_row_dir, s_col_dir = _directions(s)
        strips = s.integer("strips", 1, ge=1, le=10_000)
        first_strip = s.integer("first_strip", 1, ge=1, le=10_000)
    substrate = SubstrateLayout(
        s_rows, s_cols, s_pitch, s_origin, s_row_dir, s_col_dir, strips, first_strip
    )

    with top.section("die") as d:
        size = d.pair("size_mm")
        for i, v in enumerate(size):
            if not 0.0 < v <= 50.0:
                raise RecipeError(f"die.size_mm[{i}]: must be in (0, 50] mm, got {v}")
        if min(size) >= pitch:
            raise RecipeError(
                f"die.size_mm: die ({min(size)} mm) must be smaller than wafer.pitch_mm ({pitch})"
            )
        teach: RowCol | None = None
        template: Path | None = None
        if d.has("teach") and d.has("template"):
            raise RecipeError("die.template: give either die.teach or die.template, not both")
        if d.has("template"):
            template = d.path("template", base)
        else:
            with d.section("teach") as t:
                tr = t.integer("row", ge=0, le=rows - 1)
                tc = t.integer("col", ge=0, le=cols - 1)
            teach = (tr, tc)
            for m in map_wafers:
                if m.die_map is None:
                    continue
                if not (tr < m.rows and tc < m.cols) or m.die_map.bins[tr][tc] is None:
                    raise RecipeError(f"die.teach: [{tr}, {tc}] is a cell without a die in the "
                                      f"wafer map {m.die_map.source}")
    die = DieModelSpec(size, teach, template)

    with top.section("job") as j:
        job_id = j.string("id", nonempty=True)
        pickable = sum(wf.rows * wf.cols - len(wf.bad | wf.skip) for wf in wafers)
        die_count = j.integer("die_count", ge=1, le=_MAX_DIES)
        if die_count > substrate.site_total:
            raise RecipeError(
                f"job.die_count: {die_count} dies need more sites than the "
                f"{substrate.site_total} on {strips} strip(s) of {substrate.sites_per_strip}"
            )
        if die_count > pickable:
            raise RecipeError(
                f"job.die_count: {die_count} exceeds the {pickable} dies not bad or skipped"
                f" on {magazine} wafer(s) (wafer.magazine)"
            )

    top.finish()
    digest = _digest({**data, "_map_sha256": map_digest} if map_digest else data)
    return Job(job_id, die_count, wafers[0], substrate, die, digest, source, wafers, first_slot)


def _wafer_id(wafer_id: str, where: str = "wafer.id") -> str:
    if not wafer_id.strip() or any(ch.isspace() for ch in wafer_id):
        raise RecipeError(f"{where}: must be non-empty without spaces, got {wafer_id!r}")
    return wafer_id


def _wafers_from_maps(w: TableReader, base: Path) -> tuple[tuple[WaferMap, ...], str]:
    """``[wafer]`` with ``map`` (one wafer) or ``maps`` (one map per magazine slot from
    ``first_slot``): the wafers and the SHA-256 over the map files (part of the digest)."""
    for key in _MAP_KEYS:
        if w.has(key):
            raise RecipeError(f"{w.key(key)}: given by the wafer map (wafer.map); remove it")
    bins: dict[str, BinClass] | None = None
    if w.has("bins"):
        try:
            bins = parse_bin_table(w.raw("bins"), w.key("bins"))
        except MapError as exc:
            raise RecipeError(str(exc)) from exc
    if not w.has("maps"):
        wanted = w.string("id", "") or None
        wafer, digest = _wafer_from_map(w, w.path("map", base), bins, wanted, "wafer.map")
        return (wafer,), digest
    for key in ("id", "magazine"):
        if w.has(key):
            raise RecipeError(f"{w.key(key)}: given by wafer.maps (one map per magazine slot, "
                              "each naming its wafer); remove it")
    raw = w.raw("maps")
    if (not isinstance(raw, list) or not raw or len(raw) > 99
            or not all(isinstance(p, str) and p.strip() for p in raw)):
        raise RecipeError(f"wafer.maps: must be a list of 1 to 99 map file names (one per "
                          f"magazine slot from first_slot), got {raw!r}")
    wafers: list[WaferMap] = []
    digests: list[str] = []
    for i, name in enumerate(raw):
        p = Path(name).expanduser()
        wafer, digest = _wafer_from_map(w, p if p.is_absolute() else base / p, bins, None,
                                        f"wafer.maps[{i}]")
        if any(o.wafer_id == wafer.wafer_id for o in wafers):
            raise RecipeError(f"wafer.maps[{i}]: {p}: wafer {wafer.wafer_id!r} is already the "
                              "wafer of an earlier map")
        wafers.append(wafer)
        digests.append(digest)
    return tuple(wafers), hashlib.sha256(",".join(digests).encode()).hexdigest()


def _wafer_from_map(w: TableReader, path: Path, bins: Mapping[str, BinClass] | None,
                    wanted_id: str | None, key: str) -> tuple[WaferMap, str]:
    """One wafer from the map file ``path`` (``key`` names it in errors); returns the wafer
    and the SHA-256 of the file."""
    try:
        die_map = read_map(path, bins, wafer_id=wanted_id)
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except MapError as exc:
        raise RecipeError(f"{key}: {exc}") from exc
    except OSError as exc:
        raise RecipeError(f"{key}: {path}: cannot read: {exc.strerror or exc}") from exc
    where = f"{key}: {path}"
    wafer_id = wanted_id or _wafer_id(die_map.wafer_id, f"{where}: wafer id")
    if wanted_id is not None and die_map.wafer_id and die_map.wafer_id != wanted_id:
        raise RecipeError(f"wafer.id: {wanted_id!r}, the map is of wafer {die_map.wafer_id!r}")
    _wafer_id(wafer_id)
    rows, cols = die_map.rows, die_map.cols
    if rows > _MAX_GRID or cols > _MAX_GRID:
        raise RecipeError(f"{where}: {rows} x {cols} dies, at most {_MAX_GRID} x {_MAX_GRID}")
    if die_map.pitch_mm is not None:
        px, py = die_map.pitch_mm
        if abs(px - py) > 1e-6 * max(px, py):
            raise RecipeError(f"{where}: die step {px:g} x {py:g} mm: only a square pitch is "
                              "supported")
        if w.has("pitch_mm") and abs(w.number("pitch_mm") - px) > 1e-6 * px:
            raise RecipeError(f"wafer.pitch_mm: {w.number('pitch_mm')}, the map's die step is "
                              f"{px:g} mm; remove the key or correct the map")
        pitch = px
        if not 0.0 < pitch <= 100.0:
            raise RecipeError(f"{where}: die step {pitch:g} mm is outside (0, 100]")
    else:
        pitch = w.number("pitch_mm", gt=0.0, le=100.0)
    row_dir, col_dir = MAP_DIRECTIONS[die_map.orientation_deg]
    ox, oy = w.pair("origin_mm")
    r0, c0 = die_map.cell(0, 0)
    rx, ry = DIRECTIONS[row_dir]
    cx, cy = DIRECTIONS[col_dir]
    origin = (ox - pitch * (r0 * rx + c0 * cx), oy - pitch * (r0 * ry + c0 * cy))
    if len(set(die_map.reference_dies)) >= 2:
        if w.has("reference_dies"):
            raise RecipeError(f"wafer.reference_dies: given by the wafer map ({where}), which "
                              f"names {len(die_map.reference_dies)}; remove the key")
        refs = list(dict.fromkeys(die_map.reference_dies))
    elif rows * cols > 1:
        if not w.has("reference_dies"):
            raise RecipeError(f"wafer.reference_dies: {where} names "
                              f"{len(die_map.reference_dies)} reference die(s); give at least "
                              "2 here")
        refs = _cells(w, "reference_dies", rows, cols, [])
        if len(set(refs)) < 2:
            raise RecipeError("wafer.reference_dies: need at least 2 distinct dies")
    else:
        refs = [(0, 0)]
    for r, c in refs:
        if die_map.bins[r][c] is None:
            raise RecipeError(f"wafer.reference_dies: die [{r}, {c}] is a cell without a die "
                              f"in {path}")
    bad = die_map.cells(BinClass.BAD)
    skip = die_map.cells(BinClass.SKIP) | frozenset(_cells(w, "skip", rows, cols, []))
    order = w.string("order", "serpentine", choices=("rows", "serpentine"))
    return WaferMap(wafer_id, rows, cols, pitch, origin, row_dir, col_dir, tuple(refs),
                    bad, skip, order, die_map), digest


def _default_refs(rows: int, cols: int) -> list[list[int]]:
    cells = [[0, 0], [0, cols - 1], [rows - 1, 0]]
    unique: list[list[int]] = []
    for c in cells:
        if c not in unique:
            unique.append(c)
    return unique


def load_job(path: str | Path) -> Job:
    """Read and check job.toml at ``path`` (format: see the module doc)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError as exc:
        raise RecipeError(f"{p}: no such file") from exc
    except OSError as exc:
        raise RecipeError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"{p}: not valid TOML: {exc}") from exc
    return parse_job(data, p.resolve().parent, source=p)


def default_job_path() -> Path:
    """The packaged example job.toml (24 dies on the simulator's default wafer/substrate)."""
    return Path(str(resources.files("controller.defaults") / "job.toml"))


def load_default_job(die_count: int | None = None) -> Job:
    """The packaged example job, optionally with another ``die_count`` (checked the same way;
    the strip count grows to hold that many dies; more dies than one wafer holds take the
    magazine of the realistic simulator profile, 4 wafers)."""
    text = (resources.files("controller.defaults") / "job.toml").read_text("utf-8")
    data = tomllib.loads(text)
    if die_count is not None:
        data["job"]["die_count"] = die_count
        sub = data["substrate"]
        per_strip = int(sub["rows"]) * int(sub["cols"])
        if isinstance(die_count, int) and per_strip > 0:
            sub["strips"] = max(int(sub.get("strips", 1)), -(-die_count // per_strip))
        w = data["wafer"]
        if isinstance(die_count, int) and die_count > int(w["rows"]) * int(w["cols"]):
            w["magazine"] = max(int(w.get("magazine", 1)), 4)
    return parse_job(data, default_job_path().parent, source=default_job_path())
