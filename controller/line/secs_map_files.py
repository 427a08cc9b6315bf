"""The wafer maps a process program names, fetched from the host for PP-SELECT: where each
goes and its MID, and writing them so that a refused selection leaves the folder as it was.

:func:`map_targets` reads a recipe's ``[wafer]`` (``map = "W1.xml"`` or ``maps = [...]``,
paths relative to the recipe folder, see :mod:`controller.job.recipe`): the MID of a single
``map`` is ``[wafer] id`` when given, else (and for each of ``maps``) the file's stem; the
bin table is ``[wafer] bins`` (required: stream 12 data carries bin codes, not their
classes). :class:`MapInstall` writes the maps as E142 and can put back what was there.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.job.maps import BinClass, DieMap, MapError, parse_bin_table, write_e142

__all__ = ["MapInstall", "MapTarget", "map_targets"]


@dataclass(frozen=True)
class MapTarget:
    """One map to fetch: wafer ``mid``, written at ``path`` (inside the recipe folder);
    ``key`` names it in the recipe (``wafer.map``, ``wafer.maps[1]``)."""

    mid: str
    path: Path
    key: str


def _inside(folder: Path, name: Any, key: str) -> Path:
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"{key}: must be a map file name, got {name!r}")
    p = Path(name).expanduser()
    path = (p if p.is_absolute() else folder / p).resolve()
    if not path.is_relative_to(folder.resolve()) or path == folder.resolve():
        raise ValueError(f"{key}: {name!r} is outside the recipe folder {folder}: a map "
                         "from the host is written only inside it")
    return path


def map_targets(data: Mapping[str, Any], folder: Path
                ) -> tuple[list[MapTarget], dict[str, BinClass]]:
    """The maps recipe ``data`` (parsed TOML) names, and its bin table; ``([], {})`` for a
    recipe without maps. ValueError naming the key: a path outside ``folder``, no or a bad
    ``[wafer] bins``."""
    wafer = data.get("wafer")
    if not isinstance(wafer, Mapping) or not ("map" in wafer or "maps" in wafer):
        return [], {}
    if "map" in wafer and "maps" in wafer:
        raise ValueError("wafer.maps: give either wafer.map or wafer.maps, not both")
    if "bins" not in wafer:
        raise ValueError("wafer.bins: a map from the host (secs.map_request) needs the "
                         "recipe's bin table: stream 12 sends bin codes, not their classes")
    bins = parse_bin_table(wafer["bins"], "wafer.bins")
    if "map" in wafer:
        path = _inside(folder, wafer["map"], "wafer.map")
        wid = wafer.get("id")
        mid = wid if isinstance(wid, str) and wid else path.stem
        return [MapTarget(mid, path, "wafer.map")], bins
    names = wafer["maps"]
    if not isinstance(names, list) or not names:
        raise ValueError(f"wafer.maps: must be a list of map file names, got {names!r}")
    targets = [MapTarget(_inside(folder, n, f"wafer.maps[{i}]").stem,
                         _inside(folder, n, f"wafer.maps[{i}]"), f"wafer.maps[{i}]")
               for i, n in enumerate(names)]
    return targets, bins


class MapInstall:
    """Writes maps at their targets (each through a temporary file, renamed), keeping each
    file that was there; :meth:`rollback` puts them back, :meth:`commit` drops them."""

    def __init__(self) -> None:
        self._done: list[tuple[Path, Path | None]] = []  # (path, its kept previous file)

    def write(self, maps: Sequence[tuple[MapTarget, DieMap]]) -> None:
        """Write every map as E142; MapError naming the target (what was written so far
        is rolled back)."""
        try:
            for target, die_map in maps:
                tmp = target.path.with_name(target.path.name + ".part")
                try:
                    write_e142(die_map, tmp)
                except MapError as exc:
                    tmp.unlink(missing_ok=True)
                    raise MapError(f"{target.key}: the host's map of {target.mid!r} cannot be "
                                   f"written as E142: {exc}") from exc
                except OSError as exc:
                    tmp.unlink(missing_ok=True)
                    raise MapError(f"{target.key}: {target.path}: cannot write: "
                                   f"{exc.strerror or exc}") from exc
                kept: Path | None = None
                if target.path.exists():
                    kept = target.path.with_name(target.path.name + ".prev")
                    os.replace(target.path, kept)
                os.replace(tmp, target.path)
                self._done.append((target.path, kept))
        except BaseException:
            self.rollback()
            raise

    def rollback(self) -> None:
        """Put back the files that were there before (remove the new ones)."""
        for path, kept in reversed(self._done):
            with contextlib.suppress(FileNotFoundError):
                if kept is not None:
                    os.replace(kept, path)
                else:
                    path.unlink()
        self._done.clear()

    def commit(self) -> None:
        """Keep the new maps; drop the previous files."""
        for _path, kept in self._done:
            if kept is not None:
                with contextlib.suppress(FileNotFoundError):
                    kept.unlink()
        self._done.clear()
