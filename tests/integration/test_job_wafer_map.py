"""Jobs driven by a prober's wafer map against ``chipcell-sim`` (subprocess, 10x).

The map is written here the way a prober would write it: the dies the sim inked are bad, and
so are two dies the prober failed electrically (good-looking to vision). The job must skip
exactly the map's bad dies it comes to (never picking one), place the rest, and export the
output map and the traceability CSV. A map that calls every die good, against a wafer with
inked dies, holds the station once vision disagrees more often than allowed. The jobs run on
the seed's calibration (made once per session; nominal geometry trips place_verify).
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import Any

import pytest

from controller.config import MappingConfig, StationConfig
from controller.demo.ready import sim_mapping
from controller.job.maps import BinClass, DieMap, read_map, write_e142, write_sinf
from controller.job.recipe import parse_job
from controller.job.run import run_job
from drivers.config import DriversConfig
from tests.integration.job_support import (
    TIME_SCALE,
    calibration_for,
    check_accounting,
    job_data,
    journal_rows,
    journal_units,
    station_config,
)
from tests.support.simproc import SimProcess

SEED = 3  # its first rows hold inked dies
ROWS = COLS = 8
PITCH = 1.2
ORIGIN = (60.0, 140.0)  # nominal centre of die (row 0, col 0): rows go -y, cols go +x
ELECTRICAL_FAILS = {(0, 4), (1, 5)}  # good to vision, bad on the map; the job reaches both


def sim_config(folder: Path, ready: dict[str, Any]) -> StationConfig:
    """The station config for a running sim with the drives' communication watchdogs at 2 s
    (not 0.5 s): these tests are about maps and messages, and a loaded 2-core machine stalls
    the sim's replies long enough to trip the shorter watchdog now and then."""
    data = sim_mapping(ready)
    for axis in data["axes"].values():
        axis["watchdog_s"] = 2.0
    return dataclasses.replace(station_config(folder, ready),
                               drivers=DriversConfig.from_mapping(data))


def prober_map(path: Path, bad: set[tuple[int, int]], origin: str, axes: str) -> DieMap:
    bins = tuple(tuple("0B" if (r, c) in bad else "01" for c in range(COLS))
                 for r in range(ROWS))
    die_map = DieMap(source=path, format="e142", wafer_id="W1", lot_id="LOT-T", rows=ROWS,
                     cols=COLS, bins=bins, classes={"01": BinClass.GOOD, "0B": BinClass.BAD},
                     reference_dies=((0, 0), (0, 7), (7, 0), (7, 7)), pitch_mm=(PITCH, PITCH),
                     origin_location=origin, axis_direction=axes)
    return die_map


def map_job(folder: Path, map_name: str, dies: int, origin_mm: tuple[float, float],
            **wafer: Any) -> Any:
    data = job_data(dies)
    data["wafer"] = {"map": map_name, "origin_mm": list(origin_mm), "order": "serpentine",
                     **wafer}
    return parse_job(data, folder, source=folder / "job.toml")


def test_a_map_driven_job_skips_exactly_the_maps_bad_dies(tmp_path: Path) -> None:
    calibration_for(SEED, tmp_path)
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, truth=True) as sim:
        before = sim.truth()
        inked = {(d["row"], d["col"]) for d in before["dies"] if d["bad"]}
        missing = {(d["row"], d["col"]) for d in before["dies"] if d["missing"]}
        assert not ELECTRICAL_FAILS & (inked | missing)
        map_bad = inked | ELECTRICAL_FAILS
        # origin lower left, Y up: logical die (0, 0) is the listing's last row, first column
        write_e142(prober_map(tmp_path / "W1.xml", map_bad, "LowerLeft", "UpRight"),
                   tmp_path / "W1.xml")
        job = map_job(tmp_path, "W1.xml", 8, (ORIGIN[0], ORIGIN[1] - (ROWS - 1) * PITCH))
        assert job.wafer.bad == map_bad and job.wafer.origin_mm == ORIGIN
        config = sim_config(tmp_path, sim.ready)
        result = run_job(config, job, time_scale=float(TIME_SCALE), say=lambda line: None,
                         operator_timeout_s=5.0, api=False, progress=False)
        truth = sim.truth()
    assert result.status == "complete", result.message
    units = journal_units(config.journal_path)
    assert check_accounting(units, truth) == []
    assert sum(u["result"] == "placed" for u in units) == 8
    reached = {(u["wafer_row"], u["wafer_col"]) for u in units}
    assert reached >= ELECTRICAL_FAILS and inked & reached, "the job must reach map-bad dies"
    skipped_bad = {(u["wafer_row"], u["wafer_col"]): u for u in units
                   if u["result"] == "skipped_bad"}
    assert set(skipped_bad) == map_bad & reached
    assert {u["reason"] for u in skipped_bad.values()} == {"wafer map"}
    dies = {(d["row"], d["col"]): d for d in truth["dies"]}
    assert all(dies[cell]["state"] == "on_wafer" for cell in map_bad)
    # no step ever touched a map-bad die (it was never looked at, let alone picked)
    bad_ids = [u["unit_id"] for u in skipped_bad.values()]
    steps = journal_rows(config.journal_path, "SELECT unit_id FROM steps WHERE unit_id IN "
                         f"({','.join('?' * len(bad_ids))})", tuple(bad_ids))
    assert steps == []
    # the exports: the output map gives each die's result as a bin in the input map's frame
    out = read_map(tmp_path / "exports" / f"{job.job_id}-W1.xml")
    assert (out.origin_location, out.axis_direction) == ("LowerLeft", "UpRight")
    by_cell = {(u["wafer_row"], u["wafer_col"]): u for u in units}
    for r in range(ROWS):
        for c in range(COLS):
            u = by_cell.get((r, c))
            want = "12" if u is None else {"placed": "01", "skipped_bad": "0B",
                                           "missing": "0C"}[u["result"]]
            assert out.bins[r][c] == want, (r, c, u and u["result"])
    with open(tmp_path / "exports" / f"{job.job_id}-W1.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["die_id"] for r in rows] == [u["die_id"] for u in units]
    for row in rows:
        r, c = int(row["wafer_row"]), int(row["wafer_col"])
        assert (int(row["map_x"]), int(row["map_y"])) == (c, ROWS - 1 - r)
        assert row["calibration_id"].startswith(config.station_id + "@")
        assert row["software_version"] and row["started_utc"].endswith("+00:00")
        if row["result"] == "placed":
            assert row["site_id"] and row["strip"] == row["site_id"][1]
            assert row["pick_x_mm"] and row["target_x_mm"] and row["post_dx_um"]
            assert abs(float(row["post_dx_um"])) < 20.0 and row["finished_utc"]
            assert row["map_bin"] == "01"


def test_a_map_that_vision_contradicts_holds_the_station(tmp_path: Path) -> None:
    """A SINF map calling every die good; the wafer has inked dies where the job starts."""
    calibration_for(SEED, tmp_path)
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, truth=True) as sim:
        inked = {d["id"] for d in sim.truth()["dies"] if d["bad"]}
        write_sinf(prober_map(tmp_path / "W1.sinf", set(), "UpperLeft", "DownRight"),
                   tmp_path / "W1.sinf")
        # SINF names one reference die (REFPX / REFPY): the recipe gives the others
        job = map_job(tmp_path, "W1.sinf", 12, ORIGIN,
                      reference_dies=[[0, 0], [0, 7], [7, 0], [7, 7]])
        assert not job.wafer.bad
        config = sim_config(tmp_path, sim.ready)
        config = dataclasses.replace(config, mapping=MappingConfig(
            **{**config.mapping.model_dump(), "max_map_mismatches": 0}))
        result = run_job(config, job, time_scale=float(TIME_SCALE), say=lambda line: None,
                         operator_timeout_s=2.0, api=False, progress=False)
    assert result.status == "held", result.message
    faults = [f for f in result.faults if f["fault_class"] == "wafer_map"]
    assert len(faults) == 1 and faults[0]["action"] == "hold"
    assert faults[0]["die_id"] in inked, faults[0]
    assert "max_map_mismatches" in faults[0]["message"]
    units = journal_units(config.journal_path)
    assert [u["result"] for u in units if u["die_id"] == faults[0]["die_id"]] == ["skipped_bad"]


def _usable(truth: dict[str, Any], wafer: str) -> list[tuple[int, int]]:
    """Cells of ``wafer`` neither inked nor missing in the sim, in serpentine order."""
    fine = {(d["row"], d["col"]) for d in truth["dies"]
            if d.get("wafer", "W1") == wafer and not d["bad"] and not d["missing"]}
    order = [(r, c) for r in range(ROWS)
             for c in (range(COLS) if r % 2 == 0 else reversed(range(COLS)))]
    return [cell for cell in order if cell in fine]


@pytest.mark.slow
def test_a_magazine_job_takes_each_wafers_own_map(tmp_path: Path) -> None:
    """Two wafers in the sim's magazine, one E142 map each (``[wafer] maps``): each map
    leaves 3 good dies; a 5-die job places W1's 3, loads W2 and places 2 of its 3."""
    calibration_for(SEED, tmp_path)
    conf = tmp_path / "sim.toml"
    conf.write_text("[world.magazine]\nwafers = 2\nload_time = 1.0\nunload_time = 1.0\n")
    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, "--config", str(conf),
                    truth=True) as sim:
        before = sim.truth()
        good = {w: set(_usable(before, w)[1:4]) for w in ("W1", "W2")}  # (0, 0) is taught
        for w in ("W1", "W2"):
            m = prober_map(tmp_path / f"{w}.xml", set(), "UpperLeft", "DownRight")
            bins = tuple(tuple("01" if (r, c) in good[w] else "0B" for c in range(COLS))
                         for r in range(ROWS))
            write_e142(dataclasses.replace(m, wafer_id=w, bins=bins), tmp_path / f"{w}.xml")
        data = job_data(5)
        data["wafer"] = {"maps": ["W1.xml", "W2.xml"], "origin_mm": list(ORIGIN)}
        job = parse_job(data, tmp_path, source=tmp_path / "job.toml")
        assert [w.wafer_id for w in job.wafers] == ["W1", "W2"]
        config = sim_config(tmp_path, sim.ready)
        result = run_job(config, job, time_scale=float(TIME_SCALE), say=lambda line: None,
                         operator_timeout_s=5.0, api=False, progress=False)
        truth = sim.truth()
    assert result.status == "complete", result.message
    units = journal_units(config.journal_path)
    placed = {(u["wafer_id"], u["wafer_row"], u["wafer_col"]) for u in units
              if u["result"] == "placed"}
    assert {(w, r, c) for w, r, c in placed if w == "W1"} == {("W1", *c) for c in good["W1"]}
    assert len([p for p in placed if p[0] == "W2"]) == 2
    assert all((r, c) in good[w] for w, r, c in placed)
    moved = {(d["wafer"], d["row"], d["col"]) for d in truth["dies"] if d["state"] != "on_wafer"}
    assert moved == placed  # no die a map called bad left its wafer
    for w in ("W1", "W2"):
        out = read_map(tmp_path / "exports" / f"{job.job_id}-{w}.xml")
        assert sum(code == "01" for row in out.bins for code in row) == (3 if w == "W1" else 2)
