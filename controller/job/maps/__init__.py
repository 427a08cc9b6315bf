"""Wafer maps from the prober: SEMI E142 XML (:mod:`.e142`) and SINF text (:mod:`.sinf`).

:func:`read_map` tells the format by content (an XML document with a ``MapData`` root is
E142; ``KEY:value`` lines with ``RowData`` are SINF), falling back to the extension (``.xml``
E142; ``.sinf``, ``.txt``, ``.map`` SINF) only to word the error of a file that is neither.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from controller.job.maps.e142 import E142_NAMESPACE, parse_e142, read_e142, write_e142
from controller.job.maps.model import BinClass, DieMap, MapError, parse_bin_table
from controller.job.maps.sinf import parse_sinf, read_sinf, write_sinf

__all__ = [
    "E142_NAMESPACE",
    "BinClass",
    "DieMap",
    "MapError",
    "parse_bin_table",
    "read_e142",
    "read_map",
    "read_sinf",
    "write_e142",
    "write_sinf",
]


def read_map(path: str | Path, bin_table: Mapping[str, BinClass] | None = None,
             wafer_id: str | None = None) -> DieMap:
    """Read an E142 or SINF wafer map (format by content); :class:`MapError` naming the file,
    line or element and the reason. ``wafer_id`` chooses one of several E142 substrate maps."""
    src = Path(path)
    try:
        data = src.read_bytes()
    except OSError as exc:
        raise MapError(f"{src}: cannot read: {exc.strerror or exc}") from exc
    head = data.lstrip()[:200]
    if head.startswith(b"<"):
        return parse_e142(data, src, bin_table, wafer_id)
    if b"ROWCT" in data.upper() or b"ROWDATA" in data.upper():
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise MapError(f"{src}: not a text file (byte {exc.start} is not UTF-8)") from exc
        return parse_sinf(text, src, bin_table)
    kind = "E142 XML" if src.suffix.lower() == ".xml" else "SINF"
    raise MapError(f"{src}: neither an E142 XML map nor a SINF map (no <MapData> document, no "
                   f"ROWCT / RowData lines); by its name it should be {kind}")
