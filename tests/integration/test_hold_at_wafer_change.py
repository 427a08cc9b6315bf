"""A Hold while the next wafer of the magazine is being mapped (chipcell-sim, 10x).

The mapping's moves are cut short by the Hold like a unit's; before, the interrupted mapping
reached the Execute routine as an unexpected exception: a ``software`` fault and Abort
("CycleInterrupted: step wafer_mapping interrupted"). Now the station holds, maps the wafer
again after Unhold, and the job completes with every die accounted for.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

from benchmarks import e2e
from controller.job.run import run_job
from controller.station.states import Command, State, StateMachine
from tests.integration.job_support import (
    TIME_SCALE,
    calibration_for,
    check_accounting,
    journal_units,
    station_config,
)
from tests.support.simproc import SimProcess

SEED = 1


def _events(journal: Path, kind: str, ref: str) -> int:
    if not journal.exists():
        return 0
    with sqlite3.connect(f"file:{journal}?mode=ro", uri=True, timeout=1.0) as conn:
        try:
            return int(conn.execute("SELECT COUNT(*) FROM events WHERE kind=? AND ref=?",
                                    (kind, ref)).fetchone()[0])
        except sqlite3.OperationalError:  # not created yet
            return 0


def test_a_hold_while_the_next_wafer_is_mapped_maps_it_again_after_unhold(
        tmp_path: Path) -> None:
    calibration_for(SEED, tmp_path)
    conf = tmp_path / "sim.toml"
    conf.write_text(e2e.sim_config_text(3, 3, 2))
    machine = StateMachine()
    seen: dict[str, Any] = {"errors": []}

    def hold_during_mapping(journal: Path, stop: threading.Event) -> None:
        try:
            while not stop.is_set() and _events(journal, "wafer_loaded", "W2") == 0:
                time.sleep(0.01)
            if stop.is_set():
                return
            seen["mapped_before_hold"] = _events(journal, "wafer_mapped", "W2")
            machine.command(Command.HOLD, "test: hold while W2 is mapped")
            machine.wait_for(State.HELD, 30.0)
            seen["mapped_when_held"] = _events(journal, "wafer_mapped", "W2")
            time.sleep(0.3)
            machine.command(Command.UNHOLD, "test")
        except Exception as exc:  # reported by the test
            seen["errors"].append(exc)

    with SimProcess("--seed", str(SEED), "--time-scale", TIME_SCALE, "--config", str(conf),
                    truth=True) as sim:
        config = station_config(tmp_path, sim.ready)
        job = e2e.job_for(10, 3, 3, 2, "hold-at-wafer-change")  # ~8 good dies a wafer: W2
        stop = threading.Event()
        watcher = threading.Thread(target=hold_during_mapping,
                                   args=(config.journal_path, stop), daemon=True)
        watcher.start()
        try:
            result = run_job(config, job, time_scale=float(TIME_SCALE), machine=machine,
                             say=lambda line: None, operator_timeout_s=30.0, api=False,
                             progress=False)
        finally:
            stop.set()
            watcher.join(10.0)
        truth = sim.truth()
    assert seen["errors"] == [], (seen, result.message, result.faults)
    # the Hold landed while W2 was loaded and not yet mapped
    assert seen.get("mapped_before_hold") == 0 and seen.get("mapped_when_held") == 0, seen
    assert not [f for f in result.faults if f["fault_class"] == "software"], result.faults
    assert result.status == "complete", result.message
    assert _events(config.journal_path, "wafer_mapped", "W2") == 1
    units = journal_units(config.journal_path)
    assert check_accounting(units, truth) == []
    assert sum(u["result"] == "placed" for u in units) == 10
