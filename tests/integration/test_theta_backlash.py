"""`chipcell calibrate --theta-die X,Y` measures theta's backlash with a borrowed die (issue 11).

The realistic profile's theta has 0.02 deg of play. An empty nozzle cannot show it (a round tip;
its 5 um run-out moves it 2 nm per 0.02 deg), so the routine picks the die, turns it over the
up-looking camera to one angle from below and from above, and puts it back. Judged by the
simulator's truth: the play of its theta axis, the die back on the wafer where it was.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from controller.calibration import main
from controller.calibration_model import load_calibration
from controller.config import default_station_path
from tests.support.simproc import SimProcess


@pytest.mark.slow  # a realistic calibration plus the theta step: ~2 min on 2 busy cores
def test_theta_backlash_is_measured_and_the_die_put_back(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "calibration.json"
    with SimProcess("--profile", "realistic", "--seed", "1", "--time-scale", "10",
                    truth=True, start_timeout=60.0) as sim:
        before = {d["id"]: d for d in sim.truth()["dies"]}
        die = next(d for d in before.values()
                   if d["state"] == "on_wafer" and not d["bad"] and not d["missing"])
        ready = tmp_path / "ready.json"
        ready.write_text(json.dumps(sim.ready) + "\n")
        code = main(["--config", str(default_station_path()), "--ready", str(ready),
                     "--out", str(out), "--theta-die", f"{die['x']},{die['y']}"])
        truth = sim.truth()
    err = capsys.readouterr().err
    assert code == 0, err
    play = load_calibration(out, "sim-1", max_age_s=3600.0).details["backlash"]["theta"]
    true_play = truth["imperfections"]["axes"]["theta"]["backlash"]["play"]
    assert true_play == 0.02
    assert abs(play - true_play) < 0.006, (play, err)
    after = {d["id"]: d for d in truth["dies"]}[die["id"]]
    assert after["state"] != "dropped" and truth["nozzle"]["carrying"] is None
    assert math.hypot(after["x"] - die["x"], after["y"] - die["y"]) < 0.05
    assert "backlash: theta" in err
