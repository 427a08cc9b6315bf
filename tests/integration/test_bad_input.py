"""Bad input at start: a recipe with a missing or out-of-range key is refused naming the key
before anything moves; an unreachable drive makes the start report every unreachable part,
with the state left Stopped."""

from __future__ import annotations

import dataclasses
import json
import socket
import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np
import pytest

from controller.demo.ready import sim_mapping
from controller.job.run import JobStartError, run_job
from controller.station.states import State, StateMachine
from drivers.config import DriversConfig
from tests.integration.job_support import (
    TIME_SCALE,
    chipcell_run,
    job_data,
    job_with,
    station_config,
    toml_text,
    write_run_files,
)
from tests.support.simproc import SimProcess


def _positions(sim: SimProcess) -> dict[str, object]:
    axes = sim.control({"cmd": "status"})["axes"]
    return {name: (a["drive_position"], a["homed"]) for name, a in axes.items()}


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["wafer"].pop("rows"), "wafer.rows"),
        (lambda d: d["substrate"].__setitem__("pitch_mm", -4.0), "substrate.pitch_mm"),
        (lambda d: d["job"].__setitem__("die_count", 0), "job.die_count"),
    ],
    ids=["missing-wafer.rows", "negative-pitch", "zero-die-count"],
)
def test_a_bad_recipe_is_refused_naming_the_key_and_nothing_moves(tmp_path: Path, edit: object,
                                                                  key: str) -> None:
    with SimProcess("--seed", "1", "--time-scale", TIME_SCALE) as sim:
        station, _ = write_run_files(tmp_path, sim.ready, 3, 1)
        data = job_data(3)
        edit(data)  # type: ignore[operator]
        bad = tmp_path / "bad_job.toml"
        bad.write_text(toml_text(data))
        before = _positions(sim)
        proc = chipcell_run(station, bad)
        out, _ = proc.communicate(timeout=60)
        after = _positions(sim)
    text = out.decode(errors="replace")
    assert proc.returncode == 2, text
    assert key in text, text
    assert "Traceback" not in text
    assert before == after


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_unreachable_drives_and_camera_are_all_reported_and_the_state_stays_stopped(
        tmp_path: Path) -> None:
    with SimProcess("--seed", "1", "--time-scale", TIME_SCALE) as sim:
        mapping = sim_mapping(sim.ready)
        dead = _closed_port()
        for axis in ("x", "y"):
            mapping["axes"][axis]["port"] = dead
        for cam in mapping["cameras"].values():
            cam["port"] = dead
        config = dataclasses.replace(station_config(tmp_path, sim.ready),
                                     drivers=DriversConfig.from_mapping(mapping))
        machine = StateMachine()
        said: list[str] = []
        before = _positions(sim)
        with pytest.raises(JobStartError) as info:
            run_job(config, job_with(3), machine=machine, say=said.append, api=False,
                    progress=False)
        after = _positions(sim)
    message = str(info.value)
    for part in ("x", "y", "top", "bottom"):
        assert any(line.strip().startswith(f"{part}") or f" {part}:" in line
                   for line in message.splitlines()), f"{part} not reported: {message}"
    assert "z:" not in message and "io:" not in message
    assert machine.state is State.STOPPED
    assert before == after
    assert said and said[0] == message


def test_a_drifted_station_holds_with_a_message_to_recalibrate(tmp_path: Path) -> None:
    from controller.calibration_model import load_calibration, save_calibration
    from tests.integration.job_support import calibration_for

    path = calibration_for(1, tmp_path)
    cal = load_calibration(path, "sim-1", None)
    fx, fy = cal.fiducial
    save_calibration(dataclasses.replace(cal, fiducial=(fx + 0.050, fy)), path)
    machine = StateMachine()
    with SimProcess("--seed", "1", "--time-scale", TIME_SCALE) as sim:
        config = station_config(tmp_path, sim.ready)
        result = run_job(config, job_with(3), machine=machine, say=lambda line: None,
                         api=False, progress=False, operator_timeout_s=1.0)
    assert result.status == "held"
    drift = [f for f in result.faults if f["fault_class"] == "calibration_drift"]
    assert drift and "recalibrate" in drift[0]["message"]
    assert machine.state is State.HELD
    assert all(u["result"] != "placed" for u in result.units)


def test_a_camera_that_drifted_since_calibration_is_corrected_at_starting(tmp_path: Path
                                                                           ) -> None:
    """The top camera 30 um off its calibrated offset (as after a warm-up): the fiducial check
    sees it, the drift check at Starting measures the same shift on the reticle and applies
    it, the fiducial checks out against the corrected model and the job runs."""
    from controller.calibration_model import load_calibration, save_calibration
    from tests.integration.job_support import calibration_for

    path = calibration_for(1, tmp_path)
    cal = load_calibration(path, "sim-1", None)
    top = dataclasses.replace(cal.top, offset=cal.top.offset + np.array([0.030, 0.0]))
    save_calibration(dataclasses.replace(cal, top=top), path)
    with SimProcess("--seed", "1", "--time-scale", TIME_SCALE) as sim:
        config = station_config(tmp_path, sim.ready)
        result = run_job(config, job_with(2), say=lambda line: None, api=False,
                         progress=False, operator_timeout_s=1.0)
    assert result.status == "complete", result.faults
    assert [u["result"] for u in result.units] == ["placed", "placed"]
    with closing(sqlite3.connect(config.journal_path)) as db:
        events = [(kind, json.loads(data)) for kind, data in db.execute(
            "SELECT kind, data FROM events ORDER BY event_id")]
    checks = [data for kind, data in events if kind == "drift_check"]
    updates = [data for kind, data in events if kind == "drift_update"]
    assert [c["ok"] for c in checks][:2] == [False, True]
    assert checks[0]["error_mm"] == pytest.approx(0.030, abs=0.003)
    assert updates[0]["applied"]
    assert updates[0]["top_mm"][0] == pytest.approx(-0.030, abs=0.003)
