"""SEMI E142 substrate maps (XML): read a wafer's bin code map, write one.

Read (:func:`read_e142`): ``MapData`` > ``SubstrateMaps`` > ``SubstrateMap`` (the one of the
wafer asked for, or the only one) > the first ``Overlay`` holding a ``BinCodeMap``. Its
``BinCode`` elements are the rows of the map as listed (``MapType="2DArray"``), decoded by the
``BinType``: ``Ascii`` (one character per die), ``HexaDecimal`` (two hex digits),
``Integer2`` (four hex digits), ``Decimal`` (numbers separated by spaces or commas). The
``NullBin`` code marks cells without a die. The layout named by the map's
``LayoutSpecifier`` (its last part, a ``Layout`` ``LayoutId`` under ``Layouts``) gives the
``Dimension`` the rows must have, and its ``StepSize`` (else ``DeviceSize``) in
``DefaultUnits`` (mm, um or mil) the die pitch. ``OriginLocation`` / ``AxisDirection``
(defaults ``LowerLeft`` / ``UpRight``) place logical die (0, 0); ``ReferenceDevices`` >
``ReferenceDevice`` > ``Coordinates X Y`` are in those logical coordinates. Bin classes come
from the bin table if one is given, else from each ``BinDefinition``'s ``BinQuality``
(``Pass`` good, ``Fail`` bad).

Parsing is the standard library's ``xml.etree.ElementTree`` (expat: entity expansion is
bounded since Python 3.11 with expat >= 2.4). Element names are matched without their
namespace, so any E142 schema version's ``xmlns`` is accepted.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path

from controller.job.maps.model import (
    AXIS_DIRECTIONS,
    ORIGIN_LOCATIONS,
    BinClass,
    DieMap,
    MapError,
)

__all__ = ["E142_NAMESPACE", "read_e142", "write_e142"]

#: the namespace written (read: any)
E142_NAMESPACE = "urn:semi-org:xsd.E142-1.V1005.SubstrateMap"
_UNITS_MM = {"mm": 1.0, "um": 0.001, "micron": 0.001, "mil": 0.0254, "mils": 0.0254}
_QUALITY = {"pass": BinClass.GOOD, "fail": BinClass.BAD}
_HEX = re.compile(r"[0-9A-Fa-f]+")


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _children(elem: ET.Element, name: str) -> list[ET.Element]:
    return [c for c in elem if _local(c.tag) == name]


def _child(elem: ET.Element, name: str, src: Path, where: str, required: bool = True
           ) -> ET.Element | None:
    found = _children(elem, name)
    if not found and required:
        raise MapError(f"{src}: {where}: no <{name}> element")
    return found[0] if found else None


def _need(elem: ET.Element, name: str, src: Path, where: str) -> ET.Element:
    found = _children(elem, name)
    if not found:
        raise MapError(f"{src}: {where}: no <{name}> element")
    return found[0]


def _int_attr(elem: ET.Element, name: str, src: Path, where: str, ge: int = 0) -> int:
    text = elem.get(name)
    try:
        value = int(str(text).strip())
    except ValueError as exc:
        raise MapError(f"{src}: {where}: attribute {name} must be an integer, got "
                       f"{text!r}") from exc
    if value < ge:
        raise MapError(f"{src}: {where}: attribute {name} must be >= {ge}, got {value}")
    return value


def _float_attr(elem: ET.Element, name: str, src: Path, where: str) -> float:
    text = elem.get(name)
    try:
        value = float(str(text).strip())
    except ValueError as exc:
        raise MapError(f"{src}: {where}: attribute {name} must be a number, got "
                       f"{text!r}") from exc
    if not value > 0 or value != value or value == float("inf"):
        raise MapError(f"{src}: {where}: attribute {name} must be > 0, got {text!r}")
    return value


def _tokens(text: str, bin_type: str, src: Path, where: str) -> list[str]:
    text = text.strip()
    if bin_type == "ascii":
        return list(text)
    if bin_type == "decimal":
        parts = [p for p in re.split(r"[\s,]+", text) if p]
        for p in parts:
            if not p.isdigit():
                raise MapError(f"{src}: {where}: {p!r} is not a decimal bin code")
        return parts
    width = 2 if bin_type == "hexadecimal" else 4
    compact = "".join(text.split())
    if len(compact) % width or (compact and not _HEX.fullmatch(compact)):
        raise MapError(f"{src}: {where}: not a row of {width}-digit hexadecimal bin codes: "
                       f"{compact[:40]!r}")
    return [compact[i:i + width].upper() for i in range(0, len(compact), width)]


def _norm(code: str, bin_type: str) -> str:
    code = code.strip()
    return code.upper() if bin_type in ("hexadecimal", "integer2") else code


def _pick_map(root: ET.Element, src: Path, wafer_id: str | None) -> ET.Element:
    maps_elem = _need(root, "SubstrateMaps", src, "MapData")
    maps = _children(maps_elem, "SubstrateMap")
    if not maps:
        raise MapError(f"{src}: MapData/SubstrateMaps: no <SubstrateMap> element")
    if wafer_id is not None:
        chosen = [m for m in maps if m.get("SubstrateId") == wafer_id]
        if not chosen:
            ids = ", ".join(str(m.get("SubstrateId")) for m in maps)
            raise MapError(f"{src}: MapData/SubstrateMaps: no SubstrateMap of wafer "
                           f"{wafer_id!r} (maps of: {ids})")
        return chosen[0]
    if len(maps) > 1:
        ids = ", ".join(str(m.get("SubstrateId")) for m in maps)
        raise MapError(f"{src}: MapData/SubstrateMaps: {len(maps)} substrate maps ({ids}); "
                       "name the wafer ([wafer] id) to choose one")
    return maps[0]


def _layout(root: ET.Element, spec: str, src: Path) -> ET.Element | None:
    layouts = _child(root, "Layouts", src, "MapData", required=False)
    if layouts is None or not spec.strip():
        return None
    layout_id = spec.strip().split("/")[-1]
    for layout in _children(layouts, "Layout"):
        if layout.get("LayoutId") == layout_id:
            return layout
    raise MapError(f"{src}: SubstrateMap LayoutSpecifier {spec!r}: no Layout with LayoutId "
                   f"{layout_id!r} under MapData/Layouts")


def _pitch(layout: ET.Element, src: Path) -> tuple[float, float] | None:
    where = f"Layout {layout.get('LayoutId')!r}"
    units = (layout.get("DefaultUnits") or "mm").strip().lower()
    if units not in _UNITS_MM:
        raise MapError(f"{src}: {where}: DefaultUnits {units!r} not one of "
                       f"{', '.join(_UNITS_MM)}")
    for name in ("StepSize", "DeviceSize"):
        elem = _child(layout, name, src, where, required=False)
        if elem is not None and elem.get("X", "").strip() and elem.get("Y", "").strip():
            scale = _UNITS_MM[units]
            return (_float_attr(elem, "X", src, f"{where}/{name}") * scale,
                    _float_attr(elem, "Y", src, f"{where}/{name}") * scale)
    return None


def read_e142(path: str | Path, bin_table: Mapping[str, BinClass] | None = None,
              wafer_id: str | None = None) -> DieMap:
    """Read E142 map ``path`` (see the module doc); :class:`MapError` naming the file, the
    element and the reason for anything unusable."""
    src = Path(path)
    try:
        data = src.read_bytes()
    except OSError as exc:
        raise MapError(f"{src}: cannot read: {exc.strerror or exc}") from exc
    return parse_e142(data, src, bin_table, wafer_id)


def parse_e142(data: bytes, src: Path, bin_table: Mapping[str, BinClass] | None = None,
               wafer_id: str | None = None) -> DieMap:
    """:func:`read_e142` on the file's bytes ``data`` (``src`` names it in errors)."""
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        line, col = exc.position
        raise MapError(f"{src}: line {line}, column {col}: broken XML: {exc}") from exc
    if _local(root.tag) != "MapData":
        raise MapError(f"{src}: root element is <{_local(root.tag)}>, not an E142 <MapData>")
    smap = _pick_map(root, src, wafer_id)
    sub_id = (smap.get("SubstrateId") or "").strip()
    where = f"SubstrateMap {sub_id!r}"
    origin = smap.get("OriginLocation", "LowerLeft")
    axes = smap.get("AxisDirection", ORIGIN_LOCATIONS.get(origin, "UpRight"))
    if origin not in ORIGIN_LOCATIONS:
        raise MapError(f"{src}: {where}: OriginLocation {origin!r} not one of "
                       f"{', '.join(ORIGIN_LOCATIONS)}")
    if axes not in AXIS_DIRECTIONS:
        raise MapError(f"{src}: {where}: AxisDirection {axes!r} not one of "
                       f"{', '.join(AXIS_DIRECTIONS)}")
    if ORIGIN_LOCATIONS[origin] != axes:
        raise MapError(f"{src}: {where}: AxisDirection {axes} points away from the map from "
                       f"OriginLocation {origin} (expected {ORIGIN_LOCATIONS[origin]})")
    orientation = _int_attr(smap, "Orientation", src, where) if smap.get("Orientation") else 0
    if orientation not in (0, 90, 180, 270):
        raise MapError(f"{src}: {where}: Orientation must be 0, 90, 180 or 270, got "
                       f"{orientation}")
    overlay = next((o for o in _children(smap, "Overlay") if _children(o, "BinCodeMap")), None)
    if overlay is None:
        raise MapError(f"{src}: {where}: no <Overlay> with a <BinCodeMap>")
    bcm = _children(overlay, "BinCodeMap")[0]
    bwhere = f"{where}/Overlay {overlay.get('MapName')!r}/BinCodeMap"
    bin_type = (bcm.get("BinType") or "").strip().lower()
    if bin_type not in ("ascii", "hexadecimal", "integer2", "decimal"):
        raise MapError(f"{src}: {bwhere}: BinType {bcm.get('BinType')!r} not one of Ascii, "
                       "HexaDecimal, Integer2, Decimal")
    null_bin = _norm(bcm.get("NullBin") or "", bin_type) or None

    defined: dict[str, BinClass | None] = {}
    descriptions: dict[str, str] = {}
    defs = _child(bcm, "BinDefinitions", src, bwhere, required=False)
    for i, d in enumerate(_children(defs, "BinDefinition") if defs is not None else []):
        code = _norm(d.get("BinCode") or "", bin_type)
        if not code:
            raise MapError(f"{src}: {bwhere}/BinDefinitions/BinDefinition[{i + 1}]: no BinCode")
        quality = (d.get("BinQuality") or "").strip().lower()
        defined[code] = _QUALITY.get(quality)
        descriptions[code] = d.get("BinDescription") or ""

    rows: list[tuple[str | None, ...]] = []
    for i, elem in enumerate(_children(bcm, "BinCode")):
        tokens = _tokens(elem.text or "", bin_type, src, f"{bwhere}/BinCode[{i + 1}]")
        rows.append(tuple(None if t == null_bin else t for t in tokens))
    if not rows:
        raise MapError(f"{src}: {bwhere}: no <BinCode> rows")
    layout = _layout(root, smap.get("LayoutSpecifier", ""), src)
    pitch = None
    if layout is not None:
        dim = _need(layout, "Dimension", src, f"Layout {layout.get('LayoutId')!r}")
        lw = f"Layout {layout.get('LayoutId')!r}/Dimension"
        n_cols, n_rows = _int_attr(dim, "X", src, lw, 1), _int_attr(dim, "Y", src, lw, 1)
        pitch = _pitch(layout, src)
    else:
        n_rows, n_cols = len(rows), len(rows[0])
    if len(rows) != n_rows:
        raise MapError(f"{src}: {bwhere}: {len(rows)} BinCode rows, the layout has Y={n_rows}")
    for i, row in enumerate(rows):
        if len(row) != n_cols:
            raise MapError(f"{src}: {bwhere}/BinCode[{i + 1}]: {len(row)} bins, the map has "
                           f"X={n_cols}")

    classes: dict[str, BinClass] = {}
    for i, row in enumerate(rows):
        for j, cell in enumerate(row):
            if cell is None or cell in classes:
                continue
            if bin_table is not None:
                cls = bin_table.get(cell.upper())
                if cls is None:
                    raise MapError(f"{src}: {bwhere}/BinCode[{i + 1}], bin {j + 1}: bin code "
                                   f"{cell!r} is not in the bin table ([wafer] bins)")
            else:
                if cell not in defined:
                    raise MapError(f"{src}: {bwhere}/BinCode[{i + 1}], bin {j + 1}: unknown "
                                   f"bin code {cell!r} (no BinDefinition, no bin table)")
                found = defined[cell]
                if found is None:
                    raise MapError(f"{src}: {bwhere}/BinDefinitions: bin {cell!r} has no "
                                   "BinQuality Pass or Fail; give a bin table ([wafer] bins)")
                cls = found
            classes[cell] = cls

    die_map = DieMap(source=src, format="e142", wafer_id=sub_id, lot_id="",
                     rows=n_rows, cols=n_cols, bins=tuple(rows), classes=classes,
                     pitch_mm=pitch, origin_location=origin, axis_direction=axes,
                     orientation_deg=orientation, null_bin=null_bin or "",
                     descriptions=descriptions)
    refs: list[tuple[int, int]] = []
    ref_root = _child(overlay, "ReferenceDevices", src, bwhere, required=False)
    for k, ref in enumerate(_children(ref_root, "ReferenceDevice") if ref_root is not None
                            else []):
        rw = f"{where}/Overlay/ReferenceDevices/ReferenceDevice[{k + 1}]"
        coords = _need(ref, "Coordinates", src, rw)
        x, y = _int_attr(coords, "X", src, rw), _int_attr(coords, "Y", src, rw)
        if x >= n_cols or y >= n_rows:
            raise MapError(f"{src}: {rw}: ({x}, {y}) is outside the {n_cols} x {n_rows} map")
        rc = die_map.cell(x, y)
        if rows[rc[0]][rc[1]] is None:
            raise MapError(f"{src}: {rw}: ({x}, {y}) is a cell without a die (NullBin)")
        refs.append(rc)
    lot = ""
    subs = _child(root, "Substrates", src, "MapData", required=False)
    for sub in _children(subs, "Substrate") if subs is not None else []:
        if (sub.get("SubstrateId") or "").strip() == sub_id:
            lot_elem = _child(sub, "LotId", src, "Substrate", required=False)
            lot = (lot_elem.text or "").strip() if lot_elem is not None else ""
    return DieMap(**{**die_map.__dict__, "reference_dies": tuple(refs), "lot_id": lot})


def write_e142(die_map: DieMap, path: str | Path, *, map_name: str = "BinCodeMap",
               qualities: Mapping[str, str] | None = None) -> Path:
    """Write ``die_map`` as an E142 XML file at ``path`` (HexaDecimal bins: every code must be
    two hex digits; ``None`` cells get the null bin). ``qualities`` gives each code's
    ``BinQuality`` (default: Pass for good codes, Fail otherwise). Returns the path."""
    for row in die_map.bins:
        for code in row:
            if code is not None and not (len(code) == 2 and _HEX.fullmatch(code)):
                raise MapError(f"{path}: bin code {code!r} is not two hexadecimal digits")
    null = die_map.null_bin or "FF"
    ns = E142_NAMESPACE
    root = ET.Element(f"{{{ns}}}MapData")
    layouts = ET.SubElement(root, f"{{{ns}}}Layouts")
    top = ET.SubElement(layouts, f"{{{ns}}}Layout", LayoutId="WaferLayout", DefaultUnits="mm")
    ET.SubElement(top, f"{{{ns}}}Dimension", X="1", Y="1")
    kids = ET.SubElement(top, f"{{{ns}}}ChildLayouts")
    ET.SubElement(kids, f"{{{ns}}}ChildLayout", LayoutId="Devices")
    dev = ET.SubElement(layouts, f"{{{ns}}}Layout", LayoutId="Devices", DefaultUnits="mm")
    ET.SubElement(dev, f"{{{ns}}}Dimension", X=str(die_map.cols), Y=str(die_map.rows))
    if die_map.pitch_mm is not None:
        ET.SubElement(dev, f"{{{ns}}}StepSize", X=repr(die_map.pitch_mm[0]),
                      Y=repr(die_map.pitch_mm[1]))
    subs = ET.SubElement(root, f"{{{ns}}}Substrates")
    sub = ET.SubElement(subs, f"{{{ns}}}Substrate", SubstrateType="Wafer",
                        SubstrateId=die_map.wafer_id)
    if die_map.lot_id:
        ET.SubElement(sub, f"{{{ns}}}LotId").text = die_map.lot_id
    smaps = ET.SubElement(root, f"{{{ns}}}SubstrateMaps")
    smap = ET.SubElement(smaps, f"{{{ns}}}SubstrateMap", SubstrateType="Wafer",
                         SubstrateId=die_map.wafer_id, LayoutSpecifier="WaferLayout/Devices",
                         SubstrateSide="TopSide", Orientation=str(die_map.orientation_deg),
                         OriginLocation=die_map.origin_location,
                         AxisDirection=die_map.axis_direction)
    overlay = ET.SubElement(smap, f"{{{ns}}}Overlay", MapName=map_name, MapVersion="1")
    if die_map.reference_dies:
        refs = ET.SubElement(overlay, f"{{{ns}}}ReferenceDevices")
        for k, (r, c) in enumerate(die_map.reference_dies):
            ref = ET.SubElement(refs, f"{{{ns}}}ReferenceDevice", Name=f"R{k + 1}")
            x, y = die_map.logical(r, c)
            ET.SubElement(ref, f"{{{ns}}}Coordinates", X=str(x), Y=str(y))
    bcm = ET.SubElement(overlay, f"{{{ns}}}BinCodeMap", BinType="HexaDecimal", NullBin=null,
                        MapType="2DArray")
    defs = ET.SubElement(bcm, f"{{{ns}}}BinDefinitions")
    counts: dict[str, int] = {}
    for row in die_map.bins:
        for code in row:
            if code is not None:
                counts[code] = counts.get(code, 0) + 1
    for code in sorted(set(counts) | set(die_map.classes)):
        quality = (qualities or {}).get(code) or (
            "Pass" if die_map.classes.get(code) is BinClass.GOOD else "Fail")
        ET.SubElement(defs, f"{{{ns}}}BinDefinition", BinCode=code,
                      BinCount=str(counts.get(code, 0)), BinQuality=quality,
                      BinDescription=die_map.descriptions.get(code, ""))
    for row in die_map.bins:
        ET.SubElement(bcm, f"{{{ns}}}BinCode").text = "".join(null if c is None else c
                                                              for c in row)
    ET.register_namespace("", ns)
    tree = ET.ElementTree(root)
    ET.indent(tree)
    out = Path(path)
    tmp = out.with_name(out.name + ".tmp")
    try:
        tree.write(tmp, encoding="UTF-8", xml_declaration=True)
        tmp.replace(out)
    except OSError as exc:
        raise MapError(f"{out}: cannot write: {exc.strerror or exc}") from exc
    return out
