"""station.toml: the packaged example, defaults, delegation to [drivers] / [geometry], errors."""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest

from controller.config import (
    ConfigError,
    default_station_text,
    load_default_station_config,
    load_station_config,
    parse_station_config,
)
from controller.fault_policy import Fallback


def fake_drivers(d: Mapping[str, Any]) -> dict[str, Any]:
    if "bogus" in d:
        raise ValueError("drivers.bogus: unknown key")
    if "axes" in d and not isinstance(d["axes"], dict):
        raise ValueError("axes: must be a table")  # without the section prefix
    return {"parsed": dict(d)}


def parse(text: str, **kw: Any) -> Any:
    return parse_station_config(
        tomllib.loads(text), Path("/base"), drivers_parser=fake_drivers, **kw
    )


def test_packaged_example_loads_with_paths_under_base(tmp_path: Path) -> None:
    cfg = load_default_station_config(tmp_path)
    assert cfg.station_id == "sim-1"
    assert cfg.drivers is None  # demo fills it from the sim's ready line
    assert cfg.calibration.path == tmp_path / "calibration.json"
    assert cfg.calibration.max_age_s == pytest.approx(168 * 3600.0)
    assert cfg.journal_path == tmp_path / "journal.sqlite"
    assert cfg.cycle.timeout("pick") == 3.0 and cfg.cycle.timeout("unknown_step") == 5.0
    assert cfg.faults.decide("vacuum_not_reached", 3).action == Fallback.SKIP_UNIT.value
    assert cfg.api.host == "127.0.0.1" and cfg.api.loopback and cfg.api.token == ""
    assert cfg.interlocks.supply_min_kpa == 60.0
    assert cfg.geometry.top_camera_offset == (-40.0, 0.0)


def test_minimal_file_gets_defaults() -> None:
    cfg = parse('[station]\nid = "s2"\n')
    assert cfg.station_id == "s2" and cfg.drivers is None
    assert cfg.calibration.path == Path("/base/calibration.json")
    assert cfg.cycle.measure_on_nozzle and cfg.cycle.verify_place
    assert cfg.api.port == 8765


def test_drivers_section_is_delegated() -> None:
    cfg = parse('[station]\nid = "s"\n[drivers]\nfoo = 1\n')
    assert cfg.drivers == {"parsed": {"foo": 1}}


def test_file_relative_paths_and_max_age_zero(tmp_path: Path) -> None:
    path = tmp_path / "st.toml"
    path.write_text(
        '[station]\nid = "s"\n[calibration]\npath = "cal/c.json"\nmax_age_h = 0\n'
        '[journal]\npath = "/abs/j.sqlite"\n'
    )
    cfg = load_station_config(path, drivers_parser=fake_drivers)
    assert cfg.calibration.path == tmp_path / "cal" / "c.json"
    assert cfg.calibration.max_age_s is None
    assert cfg.journal_path == Path("/abs/j.sqlite")
    assert cfg.source == path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "station: missing"),
        ('[station]\nid = ""', "station.id: must not be empty"),
        ('[station]\nid = "s"\nname = "x"', "station.name: unknown key"),
        ('[station]\nid = "s"\n[stations]\nx = 1', "stations: unknown key"),
        ('[station]\nid = "s"\n[drivers]\nbogus = 1', "drivers.bogus: unknown key"),
        ('[station]\nid = "s"\n[drivers]\naxes = 3', "drivers.axes: must be a table"),
        ('[station]\nid = "s"\n[geometry]\ntop_pixel_um = -5', "geometry.top_pixel_um"),
        ('[station]\nid = "s"\n[geometry]\nlens = 1', "geometry.lens: unknown key"),
        ('[station]\nid = "s"\n[calibration]\nmax_age_h = -1', "calibration.max_age_h: must be >="),
        ('[station]\nid = "s"\n[faults]\ncrash = "ignore"', "faults.crash.then: unknown fallback"),
        ('[station]\nid = "s"\n[cycle]\nverify_place = 1', "cycle.verify_place: must be true or"),
        ('[station]\nid = "s"\n[cycle.timeouts]\npick = 0', "cycle.timeouts.pick: must be > 0"),
        ('[station]\nid = "s"\n[cycle.timeouts]\npick = "3"', "cycle.timeouts.pick: must be a"),
        ('[station]\nid = "s"\n[cycle]\nspeed = 3', "cycle.speed: unknown key"),
        ('[station]\nid = "s"\n[interlocks]\npoll_s = 0', "interlocks.poll_s: must be > 0"),
        ('[station]\nid = "s"\n[api]\nport = 70000', "api.port: must be <= 65535"),
        ('[station]\nid = "s"\n[api]\nhost = "0.0.0.0"', "api.token: required when api.host"),
        ('[station]\nid = "s"\n[api]\ntoken_env = "NOPE_TOKEN"', "api.token_env: environment"),
        ('[station]\nid = "s"\n[api]\ntoken = "a"\ntoken_env = "B"', "api.token_env: give either"),
        ('[station]\nid = "s"\n[journal]\npath = ""', "journal.path: must not be empty"),
    ],
)
def test_errors_name_the_dotted_key(text: str, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse(text, environ={})
    assert str(info.value).startswith(message), str(info.value)


def test_token_from_environment_allows_a_non_loopback_bind() -> None:
    cfg = parse(
        '[station]\nid = "s"\n[api]\nhost = "0.0.0.0"\ntoken_env = "CC_TOKEN"\n',
        environ={"CC_TOKEN": "s3cret"},
    )
    assert cfg.api.token == "s3cret" and not cfg.api.loopback


def test_unreadable_and_invalid_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_station_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[station\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_station_config(bad)


def test_default_text_documents_every_section() -> None:
    text = default_station_text()
    for section in ("[station]", "[calibration]", "[faults]", "[cycle]", "[api]", "[journal]"):
        assert section in text


def test_real_drivers_parser_when_available() -> None:
    pytest.importorskip("drivers.config")
    with pytest.raises(ConfigError) as info:
        parse_station_config(
            tomllib.loads('[station]\nid = "s"\n[drivers]\nno_such_key = 1\n'), Path("/b")
        )
    assert str(info.value).startswith("drivers")
