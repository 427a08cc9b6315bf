"""The sim's TOML config: embedded defaults, checked keys, errors naming the dotted key."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim.config import SimConfig, load_config
from sim.config_errors import SimConfigError


def test_defaults_follow_the_machine_picture() -> None:
    c = SimConfig.default()
    x, z, theta = c.axes["x"], c.axes["z"], c.axes["theta"]
    assert (x.soft_min, x.soft_max, x.hard_min, x.hard_max) == (0.0, 300.0, -2.0, 302.0)
    assert (z.soft_min, z.soft_max, z.hard_min, z.hard_max) == (-10.0, 0.0, -11.0, 0.5)
    assert (theta.max_speed, theta.max_accel, theta.unit) == (720.0, 7200.0, "deg")
    assert x.jerk is None
    assert {n: d.address for n, d in c.drives.items()} == {"x": 1, "y": 2, "z": 3, "theta": 4}
    assert c.drives["theta"].counts_per_unit == 1000.0
    assert c.endpoints.host == "127.0.0.1" and c.sim.time_scale == 1.0


def test_values_are_read_and_overridden(tmp_path: Path) -> None:
    path = tmp_path / "sim.toml"
    path.write_text('[sim]\nseed = 4\n[axes.x]\njerk = 50000.0\nstart = 10\n'
                    '[drives.y]\naddress = 7\n[[faults.scheduled]]\nat = 2\nkind = "estop"\n'
                    'on = true\n')
    c = load_config(path).with_overrides(time_scale=5.0)
    assert c.sim.seed == 4 and c.sim.time_scale == 5.0
    assert c.axes["x"].jerk == 50000.0 and c.axes["x"].start == 10.0
    assert c.drives["y"].address == 7
    assert c.scheduled_faults == [{"at": 2, "kind": "estop", "on": True}]


@pytest.mark.parametrize(("doc", "key"), [
    ({"bogus": {}}, "bogus"),
    ({"sim": {"time_scale": 0}}, "sim.time_scale"),
    ({"sim": {"seed": 1.5}}, "sim.seed"),
    ({"endpoints": {"host": "0.0.0.0"}}, "endpoints.host"),
    ({"endpoints": {"camera_port": 70000}}, "endpoints.camera_port"),
    ({"endpoints": {"can_bitrate": 123}}, "endpoints.can_bitrate"),
    ({"axes": {"w": {}}}, "axes.w"),
    ({"axes": {"x": {"bogus": 1}}}, "axes.x.bogus"),
    ({"axes": {"z": {"soft_min": 1.0, "soft_max": 0.0}}}, "axes.z.soft_max"),
    ({"axes": {"y": {"max_speed": -1.0}}}, "axes.y.max_speed"),
    ({"axes": {"x": {"start": 400.0}}}, "axes.x.start"),
    ({"axes": {"x": {"unit": "inch"}}}, "axes.x.unit"),
    ({"drives": {"x": {"address": 0}}}, "drives.x.address"),
    ({"drives": {"theta": {"address": 3}}}, "drives.theta.address"),
    ({"drives": {"z": {"counts_per_unit": "many"}}}, "drives.z.counts_per_unit"),
    ({"faults": {"scheduled": [{"kind": "estop", "on": True}]}}, "faults.scheduled[0]"),
    ({"faults": {"scheduled": [{"at": 1.0, "kind": "drive_alarm", "axis": "q"}]}},
     "faults.scheduled[0]"),
    ({"faults": {"other": 1}}, "faults.other"),
    ({"world": {"bogus": 1}}, "world.bogus"),
])
def test_bad_values_name_their_key(doc: dict[str, object], key: str) -> None:
    with pytest.raises(SimConfigError) as err:
        SimConfig.from_mapping(doc)
    assert str(err.value).startswith(key), str(err.value)


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(SimConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\n")
    with pytest.raises(SimConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(SimConfigError, match="--time-scale"):
        SimConfig.default().with_overrides(time_scale=-1.0)


def test_a_partial_axis_table_keeps_the_other_defaults() -> None:
    c = SimConfig.from_mapping({"axes": {"y": {"soft_max": 150.0}},
                                "drives": {"z": {"address": 9}}})
    y = c.axes["y"]
    assert y.soft_max == 150.0 and (y.hard_max, y.max_speed, y.start) == (202.0, 400.0, 100.0)
    assert c.axes["x"] == SimConfig.default().axes["x"]
    assert c.drives["z"].address == 9 and c.drives["z"].counts_per_unit == 10000.0


@pytest.mark.parametrize(("doc", "message"), [
    ({"drives": {"z": {"address": 200}}}, "drives.z.address: must be <= 127 (CANopen), got 200"),
    ({"drives": {"y": {"address": 1}}}, "drives.y.address: same address as x"),
    ({"endpoints": {"camera_port": 4000, "control_port": 4000}},
     "endpoints: two endpoints share one fixed port"),
    ({"axes": {"x": {"hard_min": 1.0, "soft_min": 2.0}}},
     "axes.x.hard_min: the home switch (0) must lie within the hard limits"),
    ({"axes": {"x": {"jerk": -1.0}}}, "axes.x.jerk: must be >= 0, got -1.0"),
    ({"axes": {"x": {"max_accel": True}}}, "axes.x.max_accel: must be a number, got True"),
    ({"axes": {"x": 3}}, "axes.x: must be a table, got int"),
    ({"sim": {"tick_ms": 500.0}}, "sim.tick_ms: must be <= 100, got 500.0"),
    ({"faults": {"scheduled": [3]}}, "faults.scheduled[0]: must be a table, got int"),
    ({"faults": {"scheduled": "estop"}}, "faults.scheduled: must be an array"),
    ({"world": {"wafer": {"pitch": 0}}}, "world.wafer.pitch: must be > 0, got 0"),
])
def test_messages_name_the_key_and_the_rule(doc: dict[str, object], message: str) -> None:
    with pytest.raises(SimConfigError) as err:
        SimConfig.from_mapping(doc)
    assert str(err.value).startswith(message), str(err.value)
