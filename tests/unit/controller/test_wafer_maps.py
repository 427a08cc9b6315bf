"""E142 and SINF wafer maps: round trips of maps written here, and refusals of bad ones
(bad rows, unknown bins, the wrong size, broken XML), each naming the file and the place."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

import pytest

from controller.job.maps import (
    BinClass,
    DieMap,
    MapError,
    parse_bin_table,
    read_e142,
    read_map,
    read_sinf,
    write_e142,
    write_sinf,
)
from controller.job.recipe import Job, RecipeError, default_job_path, parse_job

G, B, S = BinClass.GOOD, BinClass.BAD, BinClass.SKIP


def sample_map(path: Path) -> DieMap:
    """4 x 5 map: a corner without a die, two bad dies, one skip bin, two reference dies."""
    bins = (
        (None, "01", "01", "01", "01"),
        ("01", "0B", "01", "01", "01"),
        ("01", "01", "01", "0C", "01"),
        ("01", "01", "FE", "01", "01"),
    )
    return DieMap(source=path, format="e142", wafer_id="W7", lot_id="LOT42", rows=4, cols=5,
                  bins=bins, classes={"01": G, "0B": B, "0C": B, "FE": S},
                  reference_dies=((1, 0), (3, 4)), pitch_mm=(1.2, 1.2),
                  origin_location="LowerLeft", axis_direction="UpRight",
                  descriptions={"01": "pass", "0B": "open", "0C": "short", "FE": "edge"})


E142_HEAD = """<?xml version="1.0" encoding="UTF-8"?>
<MapData xmlns="urn:semi-org:xsd.E142-1.V1005.SubstrateMap">
  <Layouts>
    <Layout LayoutId="Devices" DefaultUnits="um">
      <Dimension X="3" Y="2"/>
      <StepSize X="1200" Y="1300"/>
    </Layout>
  </Layouts>
  <SubstrateMaps>
    <SubstrateMap SubstrateType="Wafer" SubstrateId="W2" LayoutSpecifier="WaferLayout/Devices"
                  OriginLocation="UpperLeft" AxisDirection="DownRight">
      <Overlay MapName="SortGrade" MapVersion="1">
        <ReferenceDevices>
          <ReferenceDevice Name="A"><Coordinates X="2" Y="1"/></ReferenceDevice>
        </ReferenceDevices>
        <BinCodeMap BinType="{bin_type}" NullBin="{null}">
          <BinDefinitions>
            <BinDefinition BinCode="{good}" BinQuality="Pass" BinDescription="good"/>
            <BinDefinition BinCode="{bad}" BinQuality="Fail" BinDescription="bad"/>
          </BinDefinitions>
{rows}
        </BinCodeMap>
      </Overlay>
    </SubstrateMap>
  </SubstrateMaps>
</MapData>
"""


def e142_text(rows: list[str], bin_type: str = "HexaDecimal", good: str = "01",
              bad: str = "0B", null: str = "FF") -> str:
    body = "\n".join(f"          <BinCode>{r}</BinCode>" for r in rows)
    return E142_HEAD.format(bin_type=bin_type, good=good, bad=bad, null=null, rows=body)


def test_e142_round_trip_keeps_grid_bins_classes_references_and_pitch(tmp_path: Path) -> None:
    original = sample_map(tmp_path / "W7.xml")
    write_e142(original, tmp_path / "W7.xml")
    back = read_map(tmp_path / "W7.xml")
    assert back.format == "e142"
    assert (back.wafer_id, back.lot_id, back.rows, back.cols) == ("W7", "LOT42", 4, 5)
    assert back.bins == original.bins
    assert dict(back.classes) == {"01": G, "0B": B, "0C": B, "FE": B}  # written Fail
    assert back.reference_dies == original.reference_dies
    assert back.pitch_mm == pytest.approx((1.2, 1.2))
    assert (back.origin_location, back.axis_direction) == ("LowerLeft", "UpRight")
    # logical coordinates: origin lower left, Y up -> listing row 3 is Y 0
    assert back.logical(3, 0) == (0, 0) and back.cell(4, 3) == (0, 4)
    assert back.cells(B) == {(1, 1), (2, 3), (3, 2)}
    assert back.bin_class(0, 0) is S  # no die


def test_e142_round_trip_with_a_bin_table_overrides_the_map_qualities(tmp_path: Path) -> None:
    write_e142(sample_map(tmp_path / "m.xml"), tmp_path / "m.xml")
    table = parse_bin_table({"01": "good", "0b": "bad", "0C": "bad", "FE": "skip"}, "wafer.bins")
    back = read_e142(tmp_path / "m.xml", table)
    assert back.cells(S) == {(0, 0), (3, 2)}
    assert back.counts() == {"good": 16, "bad": 2, "skip": 2}


def test_sinf_round_trip(tmp_path: Path) -> None:
    original = sample_map(tmp_path / "W7.sinf")
    original = DieMap(**{**original.__dict__, "origin_location": "UpperLeft",
                         "axis_direction": "DownRight", "reference_dies": ((1, 0),)})
    write_sinf(original, tmp_path / "W7.sinf", device="RFID-1")
    back = read_map(tmp_path / "W7.sinf")
    assert back.format == "sinf"
    assert (back.wafer_id, back.lot_id, back.rows, back.cols) == ("W7", "LOT42", 4, 5)
    assert back.bins == original.bins
    assert back.classes["01"] is G and back.classes["0B"] is B and back.classes["FE"] is B
    assert back.reference_dies == ((1, 0),)
    assert back.pitch_mm == pytest.approx((1.2, 1.2))


def test_sinf_reference_bin_uninspected_and_mil_units(tmp_path: Path) -> None:
    path = tmp_path / "p.txt"
    path.write_text("DEVICE:X\nLOT:L\nWAFER:W3\nFNLOC:180\nROWCT:2\nCOLCT:3\nBCEQU:01,02\n"
                    "DUTMS:mil\nXDIES:40\nYDIES:50\nRowData:FF 01 02\nRowData:__ @@ 0B\n")
    m = read_sinf(path)
    assert m.reference_dies == ((0, 0),)
    assert m.bin_class(0, 0) is S and m.bin_class(1, 1) is S and m.bin_class(1, 0) is S
    assert m.bin_class(0, 2) is G and m.bin_class(1, 2) is B
    assert m.pitch_mm == pytest.approx((1.016, 1.27))


def test_e142_ascii_and_decimal_bin_types(tmp_path: Path) -> None:
    p = tmp_path / "a.xml"
    p.write_text(e142_text(["PPF", ".PP"], "Ascii", "P", "F", "."))
    m = read_map(p)
    assert m.bins == (("P", "P", "F"), (None, "P", "P"))
    assert m.pitch_mm == pytest.approx((1.2, 1.3))
    assert m.reference_dies == ((1, 2),)
    p.write_text(e142_text(["1 1 7", "255, 1, 1"], "Decimal", "1", "7", "255"))
    assert read_map(p).bins == (("1", "1", "7"), (None, "1", "1"))


@pytest.mark.parametrize(
    ("rows", "needle"),
    [
        (["010101", "01010"], "BinCode[2]: not a row of 2-digit hexadecimal"),
        (["010101", "0101"], "BinCode[2]: 2 bins, the map has X=3"),
        (["010101"], "1 BinCode rows, the layout has Y=2"),
        (["010101", "01010101"], "BinCode[2]: 4 bins"),
        (["0101ZZ", "010101"], "BinCode[1]: not a row of 2-digit hexadecimal"),
        (["010101", "01AA01"], "BinCode[2], bin 2: unknown bin code 'AA'"),
    ],
)
def test_e142_bad_rows_wrong_size_and_unknown_bins_are_refused(
        tmp_path: Path, rows: list[str], needle: str) -> None:
    p = tmp_path / "bad.xml"
    p.write_text(e142_text(rows))
    with pytest.raises(MapError) as info:
        read_map(p)
    assert str(info.value).startswith(str(p)), info.value
    assert needle in str(info.value)


def test_e142_bin_not_in_the_bin_table(tmp_path: Path) -> None:
    p = tmp_path / "t.xml"
    p.write_text(e142_text(["01010B", "010101"]))
    with pytest.raises(MapError, match=r"BinCode\[1\], bin 3: bin code '0B' is not in the bin "
                                       r"table"):
        read_map(p, {"01": G})


def test_broken_xml_names_line_and_column(tmp_path: Path) -> None:
    p = tmp_path / "broken.xml"
    p.write_text(e142_text(["010101", "010101"]).replace("</BinCodeMap>", "</BinCodeMapp>"))
    with pytest.raises(MapError, match=r"broken.xml: line \d+, column \d+: broken XML"):
        read_map(p)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (("MapData", "Mapdata"), "root element is <Mapdata>"),
        (('AxisDirection="DownRight"', 'AxisDirection="UpRight"'), "points away from the map"),
        (('OriginLocation="UpperLeft"', 'OriginLocation="Centre"'), "OriginLocation 'Centre'"),
        (('BinType="HexaDecimal"', 'BinType="Octal"'), "BinType 'Octal'"),
        (('LayoutSpecifier="WaferLayout/Devices"', 'LayoutSpecifier="X/Chips"'),
         "no Layout with LayoutId 'Chips'"),
        (('<Coordinates X="2" Y="1"/>', '<Coordinates X="3" Y="1"/>'), "outside the 3 x 2 map"),
        (('<Coordinates X="2" Y="1"/>', '<Coordinates X="0" Y="1"/>'), "without a die"),
        (('BinQuality="Pass"', 'BinQuality="Maybe"'), "has no BinQuality Pass or Fail"),
        (('DefaultUnits="um"', 'DefaultUnits="furlong"'), "DefaultUnits 'furlong'"),
        (('<StepSize X="1200"', '<StepSize X="-3"'), "StepSize: attribute X must be > 0"),
    ],
)
def test_e142_bad_elements_are_named(tmp_path: Path, change: tuple[str, str],
                                     needle: str) -> None:
    p = tmp_path / "e.xml"
    text = e142_text(["010101", "FF0101"])
    assert change[0] in text
    p.write_text(text.replace(*change))
    with pytest.raises(MapError) as info:
        read_map(p)
    assert needle in str(info.value) and str(p) in str(info.value)


SINF_OK = "WAFER:W1\nROWCT:2\nCOLCT:3\nBCEQU:01\nRowData:01 01 01\nRowData:01 0B 01\n"


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        (SINF_OK.replace("RowData:01 0B 01", "RowData:01 0B"), "line 6: RowData has 2 bins"),
        (SINF_OK.replace("RowData:01 0B 01\n", ""), "1 RowData lines, ROWCT is 2"),
        (SINF_OK.replace("0B", "X!"), "line 6: bad bin code 'X!'"),
        (SINF_OK.replace("ROWCT:2", "ROWCT:two"), "line 2: ROWCT must be an integer"),
        (SINF_OK.replace("COLCT:3\n", ""), "no COLCT line"),
        (SINF_OK + "LOT:late\n", "line 7: header key LOT after the RowData"),
        (SINF_OK.replace("WAFER:W1", "WAFER W1"), "line 1: not a KEY:value line"),
        (SINF_OK + "", None),
        ("DIECT:5\n" + SINF_OK, "line 1: DIECT is 5, the rows hold 6 dies"),
        ("REFPX:7\nREFPY:0\n" + SINF_OK, "reference die (7, 0) is outside"),
    ],
)
def test_sinf_bad_rows_and_keys_name_the_line(tmp_path: Path, text: str,
                                              needle: str | None) -> None:
    p = tmp_path / "m.sinf"
    p.write_text(text)
    if needle is None:
        assert read_map(p).cells(B) == {(1, 1)}
        return
    with pytest.raises(MapError) as info:
        read_map(p)
    assert str(info.value).startswith(str(p)) and needle in str(info.value), info.value


def test_sinf_unknown_bin_with_a_bin_table(tmp_path: Path) -> None:
    p = tmp_path / "m.sinf"
    p.write_text(SINF_OK)
    with pytest.raises(MapError, match=r"line 6, bin 2: bin code '0B' is not in the bin table"):
        read_map(p, {"01": G})


def test_neither_format_missing_file_and_bad_bin_tables(tmp_path: Path) -> None:
    p = tmp_path / "W1.xml"
    p.write_text("hello\n")
    with pytest.raises(MapError, match="neither an E142 XML map nor a SINF map"):
        read_map(p)
    with pytest.raises(MapError, match="cannot read"):
        read_map(tmp_path / "nope.xml")
    with pytest.raises(MapError, match=r"wafer.bins.01: must be good, bad or skip"):
        parse_bin_table({"01": "fine"}, "wafer.bins")
    with pytest.raises(MapError, match="non-empty table"):
        parse_bin_table([], "wafer.bins")


def test_several_substrate_maps_need_the_wafer_id(tmp_path: Path) -> None:
    text = e142_text(["010101", "010101"])
    block = text[text.index("    <SubstrateMap "):text.index("  </SubstrateMaps>")]
    two = text.replace(block, block + block.replace('SubstrateId="W2"', 'SubstrateId="W3"'))
    p = tmp_path / "lot.xml"
    p.write_text(two)
    with pytest.raises(MapError, match=r"2 substrate maps \(W2, W3\)"):
        read_map(p)
    assert read_map(p, wafer_id="W3").wafer_id == "W3"
    with pytest.raises(MapError, match="no SubstrateMap of wafer 'W9'"):
        read_map(p, wafer_id="W9")


# ---- the job's wafer from a map (recipe) --------------------------------------------------

def _job_data(**wafer: Any) -> dict[str, Any]:
    data = tomllib.loads(default_job_path().read_text("utf-8"))
    data["job"]["die_count"] = 12
    data["wafer"] = {"map": "W7.xml", "origin_mm": [60.0, 140.0], **wafer}
    return data


def _parse(tmp_path: Path, **wafer: Any) -> Job:
    return parse_job(_job_data(**wafer), tmp_path)


def _eight_by_eight(path: Path, bad: set[tuple[int, int]], orientation: int = 0,
                    refs: tuple[tuple[int, int], ...] = ((0, 0), (0, 7), (7, 0))) -> DieMap:
    bins = tuple(tuple("0B" if (r, c) in bad else "01" for c in range(8)) for r in range(8))
    m = DieMap(source=path, format="e142", wafer_id="W7", lot_id="L", rows=8, cols=8,
               bins=bins, classes={"01": G, "0B": B}, reference_dies=refs,
               pitch_mm=(1.2, 1.2), origin_location="LowerLeft", axis_direction="UpRight",
               orientation_deg=orientation)
    write_e142(m, path)
    return m


def test_a_job_takes_grid_directions_references_and_bad_dies_from_the_map(
        tmp_path: Path) -> None:
    _eight_by_eight(tmp_path / "W7.xml", {(1, 1), (2, 3)})
    job = _parse(tmp_path, skip=[[5, 5]])
    w = job.wafer
    assert (w.wafer_id, w.rows, w.cols, w.pitch_mm) == ("W7", 8, 8, 1.2)
    assert (w.row_direction, w.col_direction) == ("-y", "+x")
    assert w.bad == {(1, 1), (2, 3)} and w.skip == {(5, 5)}
    assert w.reference_dies == ((0, 0), (0, 7), (7, 0))
    # origin_mm is the logical origin die's centre: lower left = listing row 7, col 0
    assert w.position(7, 0) == pytest.approx((60.0, 140.0))
    assert w.position(0, 0) == pytest.approx((60.0, 140.0 + 7 * 1.2))
    assert w.die_map is not None and w.die_map.format == "e142"


def test_the_map_orientation_turns_the_grid_on_the_machine(tmp_path: Path) -> None:
    _eight_by_eight(tmp_path / "W7.xml", set(), orientation=90)
    w = _parse(tmp_path).wafer
    assert (w.row_direction, w.col_direction) == ("-x", "-y")


def test_the_map_file_is_part_of_the_recipe_digest(tmp_path: Path) -> None:
    _eight_by_eight(tmp_path / "W7.xml", set())
    first = _parse(tmp_path).digest
    _eight_by_eight(tmp_path / "W7.xml", {(4, 4)})
    assert _parse(tmp_path).digest != first


@pytest.mark.parametrize(
    ("wafer", "needle"),
    [
        ({"rows": 8}, "wafer.rows: given by the wafer map"),
        ({"bad": [[0, 1]]}, "wafer.bad: given by the wafer map"),
        ({"reference_dies": [[0, 0], [7, 7]]}, "wafer.reference_dies: given by the wafer map"),
        ({"pitch_mm": 1.0}, "wafer.pitch_mm: 1.0, the map's die step is 1.2 mm"),
        ({"id": "W8"}, "no SubstrateMap of wafer 'W8'"),
        ({"bins": {"01": "good"}}, "bin code '0B' is not in the bin table"),
        ({"bins": {"01": "great"}}, "wafer.bins.01: must be good, bad or skip"),
        ({"map": "nope.xml"}, "wafer.map: "),
        ({"colour": "red"}, "wafer.colour: unknown key"),
    ],
)
def test_bad_map_recipes_are_refused_at_load(tmp_path: Path, wafer: dict[str, object],
                                             needle: str) -> None:
    _eight_by_eight(tmp_path / "W7.xml", {(3, 3)})
    with pytest.raises(RecipeError) as info:
        _parse(tmp_path, **wafer)
    assert needle in str(info.value), info.value


def test_a_broken_map_is_refused_at_load_with_the_file_and_the_reason(tmp_path: Path) -> None:
    (tmp_path / "W7.xml").write_text(e142_text(["010101", "01010"]))
    with pytest.raises(RecipeError) as info:
        _parse(tmp_path)
    text = str(info.value)
    assert text.startswith(f"wafer.map: {tmp_path / 'W7.xml'}: ") and "BinCode[2]" in text
    data = tomllib.loads(default_job_path().read_text("utf-8"))
    data["wafer"]["bins"] = {"01": "good"}
    with pytest.raises(RecipeError, match=r"wafer\.bins: a bin table needs a wafer map"):
        parse_job(data, tmp_path)


def test_a_map_with_too_few_reference_dies_needs_them_in_the_recipe(tmp_path: Path) -> None:
    _eight_by_eight(tmp_path / "W7.xml", set(), refs=((0, 0),))
    with pytest.raises(RecipeError, match="names 1 reference die"):
        _parse(tmp_path)
    w = _parse(tmp_path, reference_dies=[[0, 0], [7, 7]]).wafer
    assert w.reference_dies == ((0, 0), (7, 7))


# ---- map against vision ------------------------------------------------------------------

def test_map_mismatches_count_good_dies_found_inked_or_missing(tmp_path: Path) -> None:
    from controller.job.maps.mismatch import MapMismatches

    m = _eight_by_eight(tmp_path / "W7.xml", {(0, 3)})
    check = MapMismatches(m, limit=1)
    assert not check.observe("a", 0, 1, "placed")
    assert not check.observe("b", 0, 3, "skipped_bad")  # the map said bad: agreed
    assert not check.observe("c", 0, 4, "skipped_bad")  # 1 mismatch: tolerated
    assert not check.observe("d", 0, 5, "pick_failed")  # not a map question
    assert check.observe("e", 0, 6, "missing")  # 2 > 1: hold
    assert "c, e" in check.message() and "max_map_mismatches" in check.message()
    check.reset()
    assert not check.observe("f", 0, 7, "missing")


# ---- exports ---------------------------------------------------------------------------

def test_export_writes_the_output_map_and_one_csv_row_per_unit(tmp_path: Path) -> None:
    import csv

    from controller.job.exports import CSV_COLUMNS, export_wafer
    from controller.journal import Journal

    _eight_by_eight(tmp_path / "W7.xml", {(0, 1)})
    wafer = _parse(tmp_path).wafer
    with Journal.open(tmp_path / "j.sqlite") as journal:
        journal.start_job("J", "d", station_id="st", die_count=2)
        common = {"wafer_id": "W7"}
        u = journal.record_unit("W7-R00C00", wafer_row=0, wafer_col=0, result="pending",
                                **common)
        journal.update_unit(u, pick_x_mm=60.001, pick_y_mm=148.4, pick_theta_deg=0.1,
                            nozzle_dx_mm=0.002, nozzle_dy_mm=-0.001, nozzle_dtheta_deg=0.05,
                            site_id="S2-03", target_x_mm=212.0, target_y_mm=116.0,
                            target_theta_deg=0.0, post_dx_mm=0.0004, post_dy_mm=-0.0002,
                            post_dtheta_deg=0.01, result="placed")
        journal.record_unit("W7-R00C01", wafer_row=0, wafer_col=1, result="skipped_bad",
                            reason="wafer map", **common)
        journal.record_unit("W7-R00C02", wafer_row=0, wafer_col=2, result="missing", **common)
        out = export_wafer(journal, wafer, tmp_path / "exports", job_id="J", station_id="st",
                           calibration="st@2026-12-17T00:00:00")
    assert out.units == 3
    back = read_map(out.map_path)
    assert back.bins[0][:4] == ("01", "0B", "0C", "12")
    assert back.classes["01"] is G and back.classes["0B"] is B
    assert (back.origin_location, back.axis_direction) == ("LowerLeft", "UpRight")
    assert back.reference_dies == wafer.reference_dies
    with open(out.csv_path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS
    first = rows[0]
    assert (first["die_id"], first["site_id"], first["strip"]) == ("W7-R00C00", "S2-03", "2")
    assert (first["map_x"], first["map_y"], first["map_bin"]) == ("0", "7", "01")
    assert float(first["post_dx_um"]) == pytest.approx(0.4)
    assert float(first["nozzle_dx_mm"]) == pytest.approx(0.002)
    assert first["result"] == "placed" and first["calibration_id"] == "st@2026-12-17T00:00:00"
    assert first["finished_utc"].endswith("+00:00") and first["software_version"]
    assert rows[1]["reason"] == "wafer map" and rows[1]["map_bin"] == "0B"


def test_an_entity_expansion_bomb_is_refused_as_broken_xml(tmp_path: Path) -> None:
    levels = ['<!ENTITY l0 "lol">'] + [
        f'<!ENTITY l{i} "{"".join(f"&l{i - 1};" for _ in range(10))}">' for i in range(1, 10)]
    p = tmp_path / "bomb.xml"
    p.write_text(f'<?xml version="1.0"?>\n<!DOCTYPE m [{"".join(levels)}]>\n'
                 "<MapData>&l9;</MapData>\n")
    with pytest.raises(MapError, match=r"bomb.xml: line \d+, column \d+: broken XML"):
        read_map(p)


def test_export_of_a_job_without_a_map_uses_the_recipe_grid(tmp_path: Path) -> None:
    import csv

    from controller.job.exports import export_wafer
    from controller.journal import Journal

    data = tomllib.loads(default_job_path().read_text("utf-8"))
    wafer = parse_job(data, tmp_path).wafer
    with Journal.open(tmp_path / "j.sqlite") as journal:
        journal.start_job("J", "d")
        journal.record_unit("W1-R00C01", wafer_id="W1", wafer_row=0, wafer_col=1,
                            result="dropped")
        out = export_wafer(journal, wafer, tmp_path / "x", job_id="J", station_id="s",
                           calibration="nominal")
    back = read_map(out.map_path)
    assert (back.rows, back.cols, back.orientation_deg) == (8, 8, 0)
    assert back.bins[0][:3] == ("12", "0E", "12")
    assert back.pitch_mm == pytest.approx((1.2, 1.2))
    with open(out.csv_path, newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    assert (row["map_x"], row["map_y"], row["map_bin"], row["result"]) == ("1", "0", "",
                                                                          "dropped")


def test_the_teach_die_must_be_a_die_of_the_map(tmp_path: Path) -> None:
    m = _eight_by_eight(tmp_path / "W7.xml", set())
    bins = ((None, *m.bins[0][1:]), *m.bins[1:])
    write_e142(DieMap(**{**m.__dict__, "bins": bins, "reference_dies": ((0, 7), (7, 0))}),
               tmp_path / "W7.xml")
    with pytest.raises(RecipeError, match=r"die\.teach: \[0, 0\] is a cell without a die"):
        _parse(tmp_path)


# ---- one map per magazine wafer ------------------------------------------------------------

def _magazine_maps(tmp_path: Path) -> None:
    _eight_by_eight(tmp_path / "W7.xml", {(1, 1)})
    m = _eight_by_eight(tmp_path / "W8.xml", {(2, 2), (3, 3), (4, 4)})
    write_e142(DieMap(**{**m.__dict__, "wafer_id": "W8"}), tmp_path / "W8.xml")


def test_maps_give_each_magazine_wafer_its_own_grid_and_bad_dies(tmp_path: Path) -> None:
    _magazine_maps(tmp_path)
    data = _job_data(maps=["W7.xml", "W8.xml"], first_slot=3)
    del data["wafer"]["map"]
    data["job"]["die_count"] = 124  # 63 + 61 good dies on the two wafers
    data["substrate"]["strips"] = 11
    job = parse_job(data, tmp_path)
    assert [w.wafer_id for w in job.wafers] == ["W7", "W8"] and job.wafer.wafer_id == "W7"
    assert job.wafers[0].bad == {(1, 1)} and job.wafers[1].bad == {(2, 2), (3, 3), (4, 4)}
    assert job.slot_of("W8") == 4 and job.next_wafer() == job.wafers[1]
    data["job"]["die_count"] = 125
    with pytest.raises(RecipeError, match="exceeds the 124 dies not bad or skipped"):
        parse_job(data, tmp_path)


@pytest.mark.parametrize(
    ("wafer", "needle"),
    [
        ({"maps": ["W7.xml", "W8.xml"], "id": "W7"}, "wafer.id: given by wafer.maps"),
        ({"maps": ["W7.xml", "W8.xml"], "magazine": 2}, "wafer.magazine: given by wafer.maps"),
        ({"maps": ["W7.xml", "W7.xml"]}, "wafer 'W7' is already the wafer of an earlier map"),
        ({"maps": []}, "wafer.maps: must be a list of 1 to 99 map file names"),
        ({"maps": ["W7.xml", "nope.xml"]}, "wafer.maps[1]: "),
        ({"map": "W7.xml", "maps": ["W8.xml"]}, "give either wafer.map or wafer.maps"),
        ({"map": "W7.xml", "magazine": 2}, "a prober map (wafer.map) describes one wafer"),
    ],
)
def test_bad_magazine_map_recipes_are_refused(tmp_path: Path, wafer: dict[str, Any],
                                              needle: str) -> None:
    _magazine_maps(tmp_path)
    data = _job_data(**wafer)
    if "map" not in wafer:
        del data["wafer"]["map"]
    with pytest.raises(RecipeError) as info:
        parse_job(data, tmp_path)
    assert needle in str(info.value), info.value


def test_a_wafer_from_a_map_is_hashable_like_any_other(tmp_path: Path) -> None:
    _eight_by_eight(tmp_path / "W7.xml", {(1, 1)})
    wafer = _parse(tmp_path).wafer
    assert {wafer: 1}[wafer] == 1  # frozen dataclasses get used as keys
