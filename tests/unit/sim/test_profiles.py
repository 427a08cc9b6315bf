"""Profiles ideal / realistic / harsh: ideal is the embedded default, the others switch every
error model on, harsh harder than realistic; a config file lays over a profile; bad keys and
profiles are named."""

from __future__ import annotations

import pytest

from sim.config import SimConfig, load_config, merge_tables, profiles
from sim.config_errors import SimConfigError
from sim.main import main
from sim.physics_report import main as report_main


def test_the_three_profiles_are_packaged_and_ideal_is_the_default() -> None:
    assert profiles() == ["harsh", "ideal", "realistic"]
    ideal = load_config(None)
    default = SimConfig.default()
    assert ideal.profile == "ideal"
    assert (ideal.world, ideal.physics, ideal.axes) == (default.world, default.physics,
                                                        default.axes)
    assert not any(p.any for p in ideal.physics.values())


@pytest.mark.parametrize("name", ["realistic", "harsh"])
def test_realistic_and_harsh_switch_every_model_on(name: str) -> None:
    c = load_config(None, name)
    w = c.world
    assert all((w.thermal.enabled, w.pick.enabled, w.place.enabled, w.tape.enabled,
                w.optics.enabled))
    assert w.magazine.wafers >= 3
    for axis in ("x", "y", "theta"):
        assert c.physics[axis].excitation > 0 and c.physics[axis].backlash > 0
        assert c.axes[axis].in_position_time > 0


def test_harsh_is_harder_than_realistic() -> None:
    r, h = load_config(None, "realistic"), load_config(None, "harsh")
    for axis in ("x", "y", "theta"):
        assert h.physics[axis].backlash > r.physics[axis].backlash
        assert h.physics[axis].excitation > r.physics[axis].excitation
    assert h.world.thermal.warmup_k > r.world.thermal.warmup_k
    assert h.world.pick.shift_sigma > r.world.pick.shift_sigma
    assert h.world.tape.edge_shift > r.world.tape.edge_shift
    assert h.world.tape.rotation_max == 2.0  # the issue's +-2 deg


def test_realistic_random_place_slip_fits_inside_a_5_um_3_sigma_machine() -> None:
    # a machine specified at <= 5 um @ 3 sigma cannot slip 2 um sigma at place (6 um alone):
    # realistic keeps its irreducible slip inside that budget, harsh keeps the larger one
    r, h = load_config(None, "realistic"), load_config(None, "harsh")
    assert 3.0 * r.world.place.shift_sigma * 1000.0 <= 2.5
    assert h.world.place.shift_sigma > 2.0 * r.world.place.shift_sigma


def test_a_config_file_lays_over_the_profile(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "over.toml"
    path.write_text("[physics.x]\nbacklash = 0.01\n[world.magazine]\nwafers = 2\n")
    c = load_config(path, "realistic")
    assert c.physics["x"].backlash == 0.01
    assert c.physics["x"].excitation == 0.12  # the rest of the profile's table stays
    assert c.world.magazine.wafers == 2 and c.world.thermal.enabled
    assert merge_tables({"a": {"b": 1, "c": 2}}, {"a": {"c": 3}}) == {"a": {"b": 1, "c": 3}}


@pytest.mark.parametrize(("text", "message"), [
    ("[physics.x]\nwobble = 1\n", "physics.x.wobble: unknown key"),
    ("[physics.y]\ndamping_ratio = 1.0\n", "physics.y.damping_ratio: must be < 1"),
    ("[world.thermal]\nwarmup_k = -1\n", "world.thermal.warmup_k: must be >= 0"),
    ("[world.magazine]\nwafers = 0\n", "world.magazine.wafers: must be >= 1"),
    ("[world.pick]\nejector_bias = [1]\n", "world.pick.ejector_bias: must be a pair"),
    ("[axes.z]\nin_position_time = -0.1\n", "axes.z.in_position_time: must be >= 0"),
])
def test_bad_keys_are_named(tmp_path, text: str, message: str) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(SimConfigError, match="^" + message.replace(".", r"\.")):
        load_config(path, "realistic")


def test_unknown_profile_is_a_config_error_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SimConfigError, match=r"unknown profile 'gentle' \(known: harsh, ideal, "):
        load_config(None, "gentle")
    assert main(["--profile", "gentle"]) == 2
    assert "unknown profile 'gentle'" in capsys.readouterr().err


def test_physics_report_prints_every_model_and_names_a_bad_profile(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert report_main(["realistic"]) == 0
    out = capsys.readouterr().out
    assert "ringing peak 5.21 um, in position 136.7 ms" in out  # x, as in the README
    assert "first hour 27.4 um" in out and "best affine map off by up to 10.4 um" in out
    assert report_main(["gentle"]) == 2
