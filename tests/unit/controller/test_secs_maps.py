"""Stream 12 map conversions (controller/line/secs_maps.py), through secsgem's own codec:

- a DieMap -> S12F1 + S12F9 -> (the items a host would send back as S12F4 + S12F16) ->
  DieMap round trip for each origin corner, U1 and ASCII bins, with null cells, a reference
  die, the pitch and the flat;
- the process axis: hand-written bin orders for PRAXI 0-7 land in the right cells;
- every bad item gives an S12DataError naming the MID, the message and the item;
- the maps a recipe names for PP-SELECT with ``map_request`` (MID, path inside the recipe
  folder, bin table), written as E142 and put back on a refusal; the ``[secs]`` map keys.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest
import secsgem.secs.functions as fn

from controller.job.maps.model import ORIGIN_LOCATIONS, BinClass, DieMap, MapError
from controller.line.secs_maps import (
    S12DataError,
    die_map_from_s12,
    map_data_send,
    setup_request,
    setup_send,
)

GOOD, BAD, SKIP = BinClass.GOOD, BinClass.BAD, BinClass.SKIP
HEX_TABLE = {"01": GOOD, "02": GOOD, "0B": BAD, "FF": SKIP}
#: 3 rows x 4 columns as listed (top row first); None: no die
HEX_BINS = (("01", "02", "0B", None),
            ("FF", "01", "01", "0B"),
            (None, "02", "01", "01"))
F4_ITEMS = ("MID", "IDTYP", "FNLOC", "ORLOC", "RPSEL", "REFP", "DUTMS", "XDIES", "YDIES",
            "ROWCT", "COLCT", "PRDCT", "NULBC")


def wire(cls: type, items: Any) -> Any:
    """``items`` encoded by secsgem as message ``cls`` and decoded again (the ``get()``)."""
    out = cls()
    out.decode(cls(items).encode())
    return out.get()


def make_map(origin: str = "UpperLeft", bins: tuple[tuple[str | None, ...], ...] = HEX_BINS,
             null: str = "FF", classes: dict[str, BinClass] | None = None) -> DieMap:
    rows, cols = len(bins), len(bins[0])
    return DieMap(source=Path("w.xml"), format="e142", wafer_id="W7", lot_id="L1", rows=rows,
                  cols=cols, bins=bins, classes=classes or {"01": GOOD, "02": GOOD, "0B": BAD,
                                                            "FF": SKIP},
                  reference_dies=((1, 1),), pitch_mm=(0.625, 0.5), origin_location=origin,
                  axis_direction=ORIGIN_LOCATIONS[origin], orientation_deg=180, null_bin=null)


def host_reply(die_map: DieMap, mid: str = "W7") -> tuple[dict[str, Any], dict[str, Any], int]:
    """What a host that stored our S12F1 / S12F9 sends back: (S12F4, S12F16, PRAXI)."""
    f1 = wire(fn.SecsS12F01, setup_send(die_map, mid))
    f9 = wire(fn.SecsS12F09, map_data_send(die_map, mid))
    f4 = wire(fn.SecsS12F04, {**{k: f1[k] for k in F4_ITEMS}, "BCEQU": [1, 2], "MLCL": 0})
    return f4, wire(fn.SecsS12F16, f9), int(f1["PRAXI"])


@pytest.mark.parametrize("origin", sorted(ORIGIN_LOCATIONS))
def test_round_trip_keeps_every_cell_for_each_origin(origin: str) -> None:
    sent = make_map(origin)
    f4, f16, praxi = host_reply(sent)
    got = die_map_from_s12("W7", f4, f16, HEX_TABLE, praxi=praxi)
    assert got.bins == sent.bins
    assert (got.rows, got.cols) == (3, 4)
    assert got.classes == {"01": GOOD, "02": GOOD, "0B": BAD, "FF": SKIP}
    assert got.reference_dies == ((1, 1),)
    assert got.pitch_mm == pytest.approx((0.625, 0.5), abs=1e-12)
    assert (got.origin_location, got.axis_direction) == (origin, ORIGIN_LOCATIONS[origin])
    assert got.orientation_deg == 180
    assert got.wafer_id == "W7"
    assert got.cells(GOOD) == sent.cells(GOOD) and got.cells(BAD) == sent.cells(BAD)
    # the logical coordinates of the first bin sent are the origin's
    assert tuple(f16["STRP"]) == sent.logical(0, 0)


def test_orloc_praxi_and_strp_follow_the_origin() -> None:
    expect = {"UpperLeft": (2, 0, (0, 0)), "UpperRight": (1, 1, (3, 0)),
              "LowerLeft": (3, 0, (0, 2)), "LowerRight": (4, 1, (3, 2))}
    for origin, (orloc, praxi, strp) in expect.items():
        f1 = setup_send(make_map(origin), "W7")
        assert (f1["ORLOC"], f1["PRAXI"]) == (orloc, praxi), origin
        assert tuple(map_data_send(make_map(origin), "W7")["STRP"]) == strp, origin


def test_null_cells_get_a_free_null_code() -> None:
    # SINF style: "FF" is a reference die (a die), "__" the cells without one
    sinf_bins = (("01", "FF", None), (None, "0B", "01"))
    sent = make_map(bins=sinf_bins, null="__")
    f1, f9 = setup_send(sent, "W7"), map_data_send(sent, "W7")
    assert f1["NULBC"] == 0x00  # FF is taken by a die
    assert f9["BINLT"] == [0x01, 0xFF, 0x00, 0x00, 0x0B, 0x01]
    f4, f16, praxi = host_reply(sent)
    got = die_map_from_s12("W7", f4, f16, HEX_TABLE, praxi=praxi)
    assert got.bins == sinf_bins
    # the map's own null code when no die uses it
    plain = make_map(bins=(("01", None), ("0B", "01")), null="FF")
    assert setup_send(plain, "W7")["NULBC"] == 0xFF
    assert map_data_send(plain, "W7")["BINLT"] == [0x01, 0xFF, 0x0B, 0x01]


def test_ascii_bins_round_trip() -> None:
    bins = (("1", "X", None), ("R", "1", "1"))
    classes = {"1": GOOD, "X": BAD, "R": SKIP}
    sent = make_map("LowerLeft", bins=bins, null=".", classes=classes)
    f9 = map_data_send(sent, "W7")
    assert f9["BINLT"] == "1X.R11"
    f4, f16, praxi = host_reply(sent)
    got = die_map_from_s12("W7", f4, f16, classes, praxi=praxi)
    assert got.bins == bins
    assert got.null_bin == "."
    # a die whose code is the map's null code keeps it: another null code is chosen
    taken = make_map(bins=(("1", "."), (None, "1")), null=".", classes={"1": GOOD, ".": BAD})
    assert map_data_send(taken, "W7")["BINLT"] == "1.-1"


#: the 2 x 3 map A B C / D E F sent along each process axis, origin upper left (X right,
#: Y down): (PRAXI, BINLT, STRP)
ORDERS_UPPER_LEFT = [(0, "ABCDEF", (0, 0)), (1, "CBAFED", (2, 0)), (2, "DEFABC", (0, 1)),
                     (3, "FEDCBA", (2, 1)), (4, "ADBECF", (0, 0)), (5, "DAEBFC", (0, 1)),
                     (6, "CFBEAD", (2, 0)), (7, "FCEBDA", (2, 1))]
LETTERS = {c: GOOD for c in "ABCDEF"}


def letters_setup(orloc: int) -> dict[str, Any]:
    return {"MID": "W7", "IDTYP": 0, "FNLOC": 0, "ORLOC": orloc, "RPSEL": 0, "REFP": [],
            "DUTMS": "mm", "XDIES": 0, "YDIES": 0, "ROWCT": 2, "COLCT": 3, "PRDCT": 6,
            "BCEQU": "", "NULBC": ".", "MLCL": 0}


@pytest.mark.parametrize(("praxi", "binlt", "strp"), ORDERS_UPPER_LEFT)
def test_each_process_axis_lands_in_the_listed_cells(praxi: int, binlt: str,
                                                     strp: tuple[int, int]) -> None:
    data = {"MID": "W7", "IDTYP": 0, "STRP": list(strp), "BINLT": binlt}
    got = die_map_from_s12("W7", letters_setup(2), data, LETTERS, praxi=praxi)
    assert got.bins == (("A", "B", "C"), ("D", "E", "F"))


def test_increasing_is_along_the_origins_axis() -> None:
    # origin lower right: X grows to the left and Y up, so "rows, top, increasing" runs
    # right to left from the top right die, whose (X, Y) is (0, 1)
    data = {"MID": "W7", "IDTYP": 0, "STRP": [0, 1], "BINLT": "CBAFED"}
    got = die_map_from_s12("W7", letters_setup(4), data, LETTERS, praxi=0)
    assert got.bins == (("A", "B", "C"), ("D", "E", "F"))


# ---- bad data ----------------------------------------------------------------------------
def good_reply() -> tuple[dict[str, Any], dict[str, Any]]:
    f4, f16, _ = host_reply(make_map())
    return f4, f16


def bad(message: str, item: str, f4: dict[str, Any], f16: dict[str, Any], praxi: int = 0,
        table: dict[str, BinClass] | None = None) -> S12DataError:
    with pytest.raises(S12DataError) as info:
        die_map_from_s12("W7", f4, f16, table or HEX_TABLE, praxi=praxi)
    err = info.value
    assert isinstance(err, MapError) and isinstance(err, ValueError)
    assert (err.mid, err.message, err.item) == ("W7", message, item), str(err)
    assert str(err).startswith(f"{message} (MID 'W7'): {item}: "), str(err)
    return err


def test_binlt_of_the_wrong_length() -> None:
    f4, f16 = good_reply()
    err = bad("S12F16", "BINLT", f4, {**f16, "BINLT": f16["BINLT"][:-1]})
    assert "11 bins" in str(err) and "3 x 4 = 12" in str(err)
    bad("S12F16", "BINLT", f4, {**f16, "BINLT": [*f16["BINLT"], 1]})
    bad("S12F16", "BINLT", {**f4, "ROWCT": 4}, f16)


def test_unknown_bin_code() -> None:
    f4, f16 = good_reply()
    binlt = list(f16["BINLT"])
    binlt[5] = 0x3C
    err = bad("S12F16", "BINLT", f4, {**f16, "BINLT": binlt})
    assert "'3C'" in str(err) and "(X 1, Y 1)" in str(err)
    # a code the host sends that the station's table does not know
    bad("S12F16", "BINLT", f4, f16, table={"01": GOOD, "02": GOOD, "FF": SKIP})


@pytest.mark.parametrize(("orloc", "word"), [(0, "centre die"), (5, "reserved")])
def test_unsupported_orloc(orloc: int, word: str) -> None:
    f4, f16 = good_reply()
    assert word in str(bad("S12F4", "ORLOC", {**f4, "ORLOC": orloc}, f16))


def test_unsupported_praxi() -> None:
    f4, f16 = good_reply()
    bad("S12F16", "PRAXI", f4, f16, praxi=8)


def test_mid_mismatch_in_either_reply() -> None:
    f4, f16 = good_reply()
    assert bad("S12F4", "MID", {**f4, "MID": "W8"}, f16).maper == 0  # ID not found
    bad("S12F16", "MID", f4, {**f16, "MID": "W8"})


def test_strp_that_is_not_the_first_die() -> None:
    f4, f16 = good_reply()
    err = bad("S12F16", "STRP", f4, {**f16, "STRP": [1, 0]})
    assert "expected (0, 0)" in str(err)
    bad("S12F16", "STRP", f4, {**f16, "STRP": [0]})


def test_other_bad_items_are_named() -> None:
    f4, f16 = good_reply()
    bad("S12F4", "IDTYP", {**f4, "IDTYP": 2}, f16)  # film frame, not a wafer
    bad("S12F4", "ROWCT", {**f4, "ROWCT": 0}, f16)
    bad("S12F4", "FNLOC", {**f4, "FNLOC": 45}, f16)
    bad("S12F4", "DUTMS", {**f4, "DUTMS": "furlong"}, f16)
    bad("S12F4", "REFP", {**f4, "REFP": [[4, 0]]}, f16)  # outside the 4 x 3 map
    bad("S12F4", "REFP", {**f4, "REFP": [[3, 0]]}, f16)  # a cell without a die
    bad("S12F4", "NULBC", {**f4, "NULBC": "AB"}, f16)
    bad("S12F16", "BINLT", f4, {**f16, "BINLT": "ABCDEFGHIJKL"})  # ASCII, NULBC U1


def test_datlc_is_the_items_position() -> None:
    f4, f16 = good_reply()
    assert bad("S12F16", "BINLT", f4, {**f16, "BINLT": [1]}).datlc == 3
    assert bad("S12F4", "ORLOC", {**f4, "ORLOC": 0}, f16).datlc == 3


def test_maps_that_cannot_be_sent() -> None:
    wide = make_map(bins=(("0100", "01"),), classes={"0100": GOOD, "01": GOOD})
    with pytest.raises(S12DataError,
                       match=r"S12F1 \(MID 'W7'\): BINLT: bin code '0100' is neither"):
        setup_send(wide, "W7")
    mixed = make_map(bins=(("1", "01"),), classes={"1": GOOD, "01": GOOD})
    with pytest.raises(S12DataError, match="BINLT: the bin codes mix two hex digits"):
        map_data_send(mixed, "W7")
    skewed = DieMap(**{**make_map().__dict__, "axis_direction": "UpRight"})
    with pytest.raises(S12DataError, match=r"S12F9 .*ORLOC: axis direction UpRight"):
        map_data_send(skewed, "W7")
    for mid in ("", " W7", "W" * 81, "Wä"):
        with pytest.raises(MapError, match="MID: must be 1-80 printable ASCII"):
            setup_send(make_map(), mid)


def test_setup_request_asks_for_type_2_rows_from_the_top() -> None:
    f3 = wire(fn.SecsS12F03, setup_request("W7", HEX_TABLE))
    assert (f3["MID"], f3["IDTYP"], f3["MAPFT"], f3["ORLOC"], f3["PRAXI"]) == ("W7", 0, 1, 2, 0)
    assert f3["BCEQU"] == [1, 2]  # the table's good codes


# ---- the maps a recipe names, written for PP-SELECT (controller/line/secs_map_files.py) ----
def _hex_map(bins: tuple[tuple[str | None, ...], ...] = HEX_BINS, wafer: str = "W1") -> DieMap:
    return DieMap(source=Path("x"), format="s12", wafer_id=wafer, lot_id="", rows=len(bins),
                  cols=len(bins[0]), bins=bins, classes=HEX_TABLE, null_bin="EE")


def test_map_targets_name_mid_path_and_bin_table(tmp_path: Path) -> None:
    from controller.line.secs_map_files import map_targets

    bins = {"01": "good", "0b": "bad"}
    one, table = map_targets({"wafer": {"map": "maps/W1.xml", "id": "WX", "bins": bins}},
                             tmp_path)
    assert [(t.mid, t.path, t.key) for t in one] == [
        ("WX", (tmp_path / "maps" / "W1.xml").resolve(), "wafer.map")]
    assert table == {"01": GOOD, "0B": BAD}
    stem, _ = map_targets({"wafer": {"map": "W1.xml", "bins": bins}}, tmp_path)
    assert stem[0].mid == "W1"  # no [wafer] id: the file's stem
    many, _ = map_targets({"wafer": {"maps": ["A.xml", "B.sinf"], "bins": bins}}, tmp_path)
    assert [(t.mid, t.key) for t in many] == [("A", "wafer.maps[0]"), ("B", "wafer.maps[1]")]
    assert map_targets({"wafer": {"rows": 8}}, tmp_path) == ([], {})


@pytest.mark.parametrize(("wafer", "message"), [
    ({"map": "../W1.xml", "bins": {"01": "good"}}, r"wafer\.map: '\.\./W1\.xml' is outside"),
    ({"map": "/etc/W1.xml", "bins": {"01": "good"}}, r"wafer\.map: .* is outside"),
    ({"maps": ["A.xml", "sub/../../B.xml"], "bins": {"01": "good"}},
     r"wafer\.maps\[1\]: .* is outside"),
    ({"map": "W1.xml"}, r"^wafer\.bins: a map from the host .* needs the recipe's bin table"),
    ({"map": "W1.xml", "bins": {"01": "fine"}}, r"wafer\.bins\.01: must be good, bad or skip"),
    ({"map": "W1.xml", "maps": ["W2.xml"], "bins": {"01": "good"}}, "not both"),
    ({"maps": [], "bins": {"01": "good"}}, r"wafer\.maps: must be a list"),
])
def test_map_targets_refuse_what_cannot_be_fetched(tmp_path: Path, wafer: dict[str, Any],
                                                   message: str) -> None:
    from controller.line.secs_map_files import map_targets

    with pytest.raises(ValueError, match=message):
        map_targets({"wafer": wafer}, tmp_path)


def test_map_install_writes_e142_and_rolls_back(tmp_path: Path) -> None:
    from controller.job.maps import read_map
    from controller.line.secs_map_files import MapInstall, MapTarget

    old = tmp_path / "W1.xml"
    old.write_bytes(b"the map that was here")
    targets = [MapTarget("W1", old, "wafer.maps[0]"), MapTarget("W2", tmp_path / "W2.xml",
                                                                "wafer.maps[1]")]
    install = MapInstall()
    install.write([(targets[0], _hex_map()), (targets[1], _hex_map(wafer="W2"))])
    assert read_map(old, HEX_TABLE).bins == HEX_BINS
    assert read_map(tmp_path / "W2.xml", HEX_TABLE).wafer_id == "W2"
    install.rollback()
    assert old.read_bytes() == b"the map that was here"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["W1.xml"]

    install = MapInstall()
    install.write([(targets[0], _hex_map())])
    install.commit()
    assert read_map(old, HEX_TABLE).bins == HEX_BINS
    assert sorted(p.name for p in tmp_path.iterdir()) == ["W1.xml"]  # no .prev left


def test_map_install_refuses_a_map_e142_cannot_hold(tmp_path: Path) -> None:
    from controller.line.secs_map_files import MapInstall, MapTarget

    first = tmp_path / "A.xml"
    first.write_bytes(b"kept")
    ascii_map = dataclasses.replace(_hex_map(), bins=(("A", "B"),), rows=1, cols=2,
                                    classes={"A": GOOD, "B": BAD})
    with pytest.raises(MapError, match=r"wafer\.maps\[1\]: the host's map of 'B' cannot be "
                                       r"written as E142: .*not two hexadecimal digits"):
        MapInstall().write([(MapTarget("A", first, "wafer.maps[0]"), _hex_map()),
                            (MapTarget("B", tmp_path / "B.xml", "wafer.maps[1]"), ascii_map)])
    assert first.read_bytes() == b"kept"  # the first was put back
    assert sorted(p.name for p in tmp_path.iterdir()) == ["A.xml"]


def test_secs_config_map_keys(tmp_path: Path) -> None:
    """Checked when station.toml is loaded, the message naming the key."""
    from controller.config import ConfigError, parse_station_config
    from tests.integration.job_support import station_data

    def secs(**table: Any) -> Any:
        return parse_station_config({**station_data(None), "secs": table}, tmp_path).secs

    ok = secs(map_upload=True, map_request=True, recipes="r", map_timeout_s=10.0)
    assert (ok.map_upload, ok.map_request, ok.map_timeout_s) == (True, True, 10.0)
    assert (secs().map_upload, secs().map_request, secs().map_timeout_s) == (False, False, 30.0)
    with pytest.raises(ConfigError, match=r"^secs\.map_timeout_s: 45 s must be shorter than "
                                          r"reply_timeout_s \(45 s\) with map_request"):
        secs(map_request=True, recipes="r", map_timeout_s=45.0, reply_timeout_s=45.0)
    with pytest.raises(ConfigError, match=r"^secs\.map_request: needs .*secs\.recipes"):
        secs(map_request=True)
    with pytest.raises(ConfigError, match=r"^secs\.map_timeout_s: "):
        secs(map_timeout_s=0.5)
    with pytest.raises(ConfigError, match=r"^secs\.map_upload: "):
        secs(map_upload="yes")
