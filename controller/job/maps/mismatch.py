"""Counting where the prober's wafer map and the station's vision disagree.

A die the map calls good that vision finds inked (``skipped_bad`` by the cycle) or does not
find at all (``missing``) is a mismatch. More than ``limit`` of them on a wafer mean the map
is not this wafer's, or is turned or shifted: the job holds (``wafer_map`` fault) rather than
write off good dies or pick bad ones. After the operator's Unhold the count starts again.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from controller.job.maps.model import BinClass, DieMap
from controller.vocabulary import UnitResult

__all__ = ["MISMATCH_RESULTS", "MapMismatches"]

#: unit results that contradict a map's "good"
MISMATCH_RESULTS = frozenset({UnitResult.SKIPPED_BAD, UnitResult.MISSING})


@dataclass
class MapMismatches:
    """Mismatches of ``die_map`` seen since the last :meth:`reset`; ``limit`` tolerated."""

    die_map: DieMap
    limit: int
    dies: list[str] = field(default_factory=list)

    def observe(self, die_id: str, row: int, col: int, result: UnitResult | str) -> bool:
        """Note die (row, col)'s final ``result``; True when the mismatches now exceed the
        limit (the caller holds, then :meth:`reset` s)."""
        if not (0 <= row < self.die_map.rows and 0 <= col < self.die_map.cols):
            return False
        if self.die_map.bin_class(row, col) is not BinClass.GOOD:
            return False
        if UnitResult(result) not in MISMATCH_RESULTS:
            return False
        self.dies.append(die_id)
        return len(self.dies) > self.limit

    def message(self) -> str:
        """The hold message naming the dies."""
        return (f"{len(self.dies)} dies good on the wafer map {self.die_map.source.name} were "
                f"found inked or missing ({', '.join(self.dies)}; at most {self.limit} "
                "tolerated, [mapping] max_map_mismatches): is it this wafer's map, and is the "
                "wafer turned as the map says? Check, then Unhold to go on")

    def reset(self) -> None:
        """Start counting again (after the hold)."""
        self.dies.clear()
