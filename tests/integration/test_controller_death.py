"""The drives stop when the controller dies: a ``chipcell run`` subprocess sent SIGTERM, SIGKILL
or SIGSTOP (a stalled controller) in the middle of a long X move, with a die on the nozzle.

The sim runs at time scale 1; its drives' communication watchdogs count wall time: the
AZ-style communication timeout on X and Y, the CiA 402 heartbeat consumer on Z and theta,
both ``[drivers.axes.*] watchdog_s`` = 0.5 s (written by the controller's drivers). X and Y
are commanded at 100 mm/s here, so a 90 mm move lasts ~0.9 s and is still under way when a
watchdog trips. Everything is read off the wire: the sim's motion log and status, and its
truth file for the nozzle.

- SIGTERM: the controller stops the drives itself (its make-safe: a quick stop, not a
  watchdog), raises Z to travel height, leaves the vacuum on (the die stays held), and exits.
- SIGKILL and SIGSTOP: nothing is sent any more; X stops by its watchdog within the watchdog
  time (plus a margin for the signal and a loaded machine), and every drive, Z and theta
  included, is in its communication alarm.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from benchmarks.stop_reaction import ProcessTrial, run_process_trial
from controller.config import load_station_config
from drivers.protocol.az_map import ALARM_COMM_TIMEOUT
from tests.integration.job_support import DEFAULT_STATION

WATCHDOG_MS = 500.0  # [drivers.axes.*] watchdog_s these trials run with (a real station's default)
MARGIN_MS = 250.0  # the signal's delivery and a loaded 2-core machine
XY_MM_S = 100.0


def _stop_kinds(trial: ProcessTrial, axis: str) -> list[str]:
    return [e["kind"] for e in trial.logs[axis] if e["event"] == "stop"]


def _z_travel() -> float:
    geo = load_station_config(DEFAULT_STATION).geometry
    return max(geo.z_travel, geo.z_safe)


def _check_die_held(trial: ProcessTrial) -> None:
    assert trial.nozzle_before["carrying"] is not None
    assert trial.nozzle_after["carrying"] == trial.nozzle_before["carrying"], trial.nozzle_after
    assert trial.nozzle_after["vacuum"] is True


def test_sigterm_mid_move_the_controller_stops_the_drives_raises_z_and_keeps_the_die(
        tmp_path: Path) -> None:
    trial = run_process_trial(tmp_path, signal.SIGTERM, xy_mm_s=XY_MM_S,
                              watchdog_s=WATCHDOG_MS / 1000.0)
    r = trial.reaction
    print(r.describe())
    assert trial.returncode == 128 + signal.SIGTERM, trial.output[-3000:]
    assert r.stop_ms is not None, f"X never stopped after SIGTERM:\n{trial.output[-3000:]}"
    assert r.kind == "stop" or r.kind == "quick_stop", r.describe()  # by the controller
    assert r.stop_ms <= WATCHDOG_MS, r.describe()
    for axis in ("x", "y"):  # the watchdogs did not have to act while it was making safe
        kinds = _stop_kinds(trial, axis)
        assert kinds[:1] != ["watchdog"], (axis, kinds)
    z = trial.axes["z"]
    assert z["position"] >= _z_travel() - 0.05, z
    assert not z["moving"] and not trial.axes["x"]["moving"] and not trial.axes["y"]["moving"]
    _check_die_held(trial)


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGSTOP], ids=["sigkill", "sigstop"])
def test_a_killed_or_stalled_controller_is_stopped_by_the_drive_watchdogs(
        tmp_path: Path, sig: signal.Signals) -> None:
    trial = run_process_trial(tmp_path, sig, xy_mm_s=XY_MM_S, watchdog_s=WATCHDOG_MS / 1000.0)
    r = trial.reaction
    print(r.describe())
    if sig is signal.SIGSTOP:
        assert trial.returncode is None  # stalled, not dead, while the drives were checked
    assert r.stop_ms is not None, f"X ran on after {sig.name}:\n{trial.output[-3000:]}"
    assert r.kind == "watchdog", r.describe()
    assert 0.0 < r.stop_ms <= WATCHDOG_MS + MARGIN_MS, r.describe()
    assert _stop_kinds(trial, "y") in ([], ["watchdog"]), trial.logs["y"]
    for axis in ("x", "y"):
        status = trial.axes[axis]
        assert status["alarm"] == ALARM_COMM_TIMEOUT and not status["moving"], (axis, status)
    for axis in ("z", "theta"):
        status = trial.axes[axis]
        assert status["heartbeat_consumer"]["tripped"], (axis, status)
        assert status["alarm"] and not status["moving"], (axis, status)
    _check_die_held(trial)


def test_sigterm_during_a_z_descent_with_a_die_stops_z_raises_it_and_keeps_the_die(
        tmp_path: Path) -> None:
    # Z at 10 mm/s so its descent with the die (to the bottom camera or the site) lasts long
    # enough to be caught mid-way; the make-safe must stop it, take it up, keep the vacuum
    trial = run_process_trial(tmp_path, signal.SIGTERM, axis="z", min_mm=0.5,
                              descending=True, z_mm_s=10.0)
    r = trial.reaction
    print(r.describe())
    assert trial.returncode == 128 + signal.SIGTERM, trial.output[-3000:]
    assert r.stop_ms is not None, f"Z never stopped after SIGTERM:\n{trial.output[-3000:]}"
    assert r.kind in ("stop", "quick_stop") and r.stop_ms <= WATCHDOG_MS, r.describe()
    ups = [e for e in trial.logs["z"] if e["event"] == "move" and e["target"] > e["from"]]
    assert ups, f"Z was not raised after the stop: {trial.logs['z']}"
    assert trial.axes["z"]["position"] >= _z_travel() - 0.05, trial.axes["z"]
    _check_die_held(trial)
