"""A wafer map as read from a prober's file: the die grid, each die's bin code and class.

Grid cells are ``(row, col)`` in the map's own listing order: row 0 is the first row the file
lists (the top of the map as drawn), col 0 the first bin of a row (its left end). The file's
coordinate system (where logical die (0, 0) is and which way X and Y grow) is kept as
``origin_location`` / ``axis_direction`` so a die's logical coordinates can be given back
(:meth:`DieMap.logical` / :meth:`DieMap.cell`).

A bin table maps bin codes to a :class:`BinClass`: ``good`` (to pick), ``bad`` (never picked,
recorded ``skipped_bad``) or ``skip`` (no die, uninspected, reference-only: not picked,
recorded ``skipped``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

__all__ = [
    "AXIS_DIRECTIONS",
    "ORIGIN_LOCATIONS",
    "BinClass",
    "DieMap",
    "MapError",
    "parse_bin_table",
]

RowCol = tuple[int, int]

#: E142 ``OriginLocation`` values this reader takes, and the axis direction each implies
ORIGIN_LOCATIONS: Mapping[str, str] = {
    "UpperLeft": "DownRight",
    "UpperRight": "DownLeft",
    "LowerLeft": "UpRight",
    "LowerRight": "UpLeft",
}
#: E142 ``AxisDirection`` values: (Y grows down the listing, X grows along the row)
AXIS_DIRECTIONS: Mapping[str, tuple[bool, bool]] = {
    "DownRight": (True, True),
    "DownLeft": (True, False),
    "UpRight": (False, True),
    "UpLeft": (False, False),
}


class MapError(ValueError):
    """A wafer map file that cannot be used: unreadable, broken XML, a missing or bad element
    or key, a row of the wrong length, a bin code the bin table does not know. The message
    starts with the file, then the line or element, then the reason."""


class BinClass(StrEnum):
    """What the job does with a die of a bin."""

    GOOD = "good"  # pick it
    BAD = "bad"  # never pick it (recorded skipped_bad)
    SKIP = "skip"  # not a die to pick (no die, uninspected, reference only): recorded skipped


def parse_bin_table(raw: object, where: str) -> dict[str, BinClass]:
    """``{"01" = "good", "0B" = "bad", "FF" = "skip"}`` -> codes (upper-cased) to classes;
    :class:`MapError` (a ``ValueError``) naming ``where`` and the entry otherwise."""
    if not isinstance(raw, Mapping) or not raw:
        raise MapError(f"{where}: must be a non-empty table of bin code = good | bad | skip, "
                       f"got {raw!r}")
    out: dict[str, BinClass] = {}
    for code, cls in raw.items():
        if not isinstance(code, str) or not code.strip() or any(c.isspace() for c in code):
            raise MapError(f"{where}: bin code {code!r} must be a non-empty word")
        try:
            out[code.upper()] = BinClass(cls)
        except ValueError as exc:
            raise MapError(f"{where}.{code}: must be good, bad or skip, got {cls!r}") from exc
    return out


@dataclass(frozen=True)
class DieMap:
    """One wafer's map. ``bins[row][col]`` is the bin code of the cell (``None``: no die, the
    map's null bin); ``classes`` the class of every code that occurs; ``pitch_mm`` the die
    step (x, y) if the file gives it; ``reference_dies`` cells named as references."""

    source: Path
    format: str  # "e142" | "sinf"
    wafer_id: str
    lot_id: str
    rows: int
    cols: int
    bins: tuple[tuple[str | None, ...], ...]
    classes: Mapping[str, BinClass] = field(hash=False)
    reference_dies: tuple[RowCol, ...] = ()
    pitch_mm: tuple[float, float] | None = None
    origin_location: str = "UpperLeft"
    axis_direction: str = "DownRight"
    orientation_deg: int = 0
    null_bin: str = "FF"
    descriptions: Mapping[str, str] = field(default_factory=dict, hash=False)

    def bin_class(self, row: int, col: int) -> BinClass:
        """The class of cell (row, col); a cell without a die is ``skip``."""
        code = self.bins[row][col]
        return BinClass.SKIP if code is None else self.classes[code]

    def cells(self, cls: BinClass) -> frozenset[RowCol]:
        """Every cell of class ``cls``."""
        return frozenset((r, c) for r in range(self.rows) for c in range(self.cols)
                         if self.bin_class(r, c) is cls)

    def logical(self, row: int, col: int) -> tuple[int, int]:
        """The file's (X, Y) die coordinates of cell (row, col)."""
        down, right = AXIS_DIRECTIONS[self.axis_direction]
        x = col if right else self.cols - 1 - col
        y = row if down else self.rows - 1 - row
        return x, y

    def cell(self, x: int, y: int) -> RowCol:
        """Cell (row, col) of the file's die coordinates (X, Y)."""
        down, right = AXIS_DIRECTIONS[self.axis_direction]
        col = x if right else self.cols - 1 - x
        row = y if down else self.rows - 1 - y
        return row, col

    def counts(self) -> dict[str, int]:
        """Dies per class (cells without a die counted as ``skip``)."""
        out = {c.value: 0 for c in BinClass}
        for r in range(self.rows):
            for c in range(self.cols):
                out[self.bin_class(r, c).value] += 1
        return out
