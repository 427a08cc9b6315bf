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


# --- keys added for issue 10 ------------------------------------------------------------------
NEW_KEYS = [
    # (section, key, default, out of bound, its message, a value of the wrong type)
    ("cycle", "vacuum_timeout_s", 1.0, 0, "must be > 0", "1s"),
    ("cycle", "camera_retries", 2, -1, "must be >= 0", 2.5),
    ("cycle", "grab_timeout_s", 2.0, -2.0, "must be > 0", True),
    ("cycle", "search_radius_mm", 0.35, 0, "must be > 0", [0.35]),
    ("cycle", "light_top", 200, 256, "must be <= 255", 200.0),
    ("cycle", "light_bottom", 200, -1, "must be >= 0", "200"),
    ("cycle", "max_nozzle_correction_mm", 0.15, 0, "must be > 0", "0.15"),
    ("cycle", "max_nozzle_correction_deg", 2.0, -2.0, "must be > 0", False),
    ("cycle", "index_timeout_s", 10.0, 0, "must be > 0", "10"),
    ("mapping", "teach_search_radius_mm", 0.4, 0, "must be > 0", "0.4"),
    ("mapping", "max_residual_mm", 0.030, -0.03, "must be > 0", "30um"),
    ("mapping", "max_consecutive_not_found", 3, 0, "must be >= 1", 3.0),
    ("calibration", "drift_tolerance_mm", 0.010, 0, "must be > 0", "0.01"),
]
ATTRIBUTE = {"cycle": "cycle", "mapping": "mapping", "calibration": "calibration"}


def toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return repr(value)


def with_key(section: str, key: str, value: object, extra: str = "") -> str:
    return f'[station]\nid = "s"\n[{section}]\n{key} = {toml_value(value)}\n{extra}'


@pytest.mark.parametrize(("section", "key", "default", "bad", "message", "wrong"), NEW_KEYS)
def test_new_key_default_and_value(
    section: str, key: str, default: object, bad: object, message: str, wrong: object
) -> None:
    cfg = parse('[station]\nid = "s"\n')
    assert getattr(getattr(cfg, ATTRIBUTE[section]), key) == default
    value = 17 if key.startswith("light_") else default * 2  # type: ignore[operator]
    cfg = parse(with_key(section, key, value))
    assert getattr(getattr(cfg, ATTRIBUTE[section]), key) == value


@pytest.mark.parametrize(("section", "key", "default", "bad", "message", "wrong"), NEW_KEYS)
def test_new_key_bound_type_and_unknown_neighbour(
    section: str, key: str, default: object, bad: object, message: str, wrong: object
) -> None:
    with pytest.raises(ConfigError) as info:
        parse(with_key(section, key, bad))
    assert str(info.value) == f"{section}.{key}: {message}, got {bad!r}"
    with pytest.raises(ConfigError) as info:
        parse(with_key(section, key, wrong))
    assert str(info.value).startswith(f"{section}.{key}: must be a"), str(info.value)
    with pytest.raises(ConfigError) as info:
        parse(with_key(section, key, default, extra=f"{key}x = 1\n"))
    assert str(info.value).startswith(f"{section}.{key}x: unknown key (known: "), str(info.value)
    assert key in str(info.value)


def test_mapping_section_is_its_own_table() -> None:
    cfg = parse('[station]\nid = "s"\n[mapping]\nmax_residual_mm = 0.05\n')
    assert cfg.mapping.max_residual_mm == 0.05
    assert cfg.mapping.teach_search_radius_mm == 0.4 and cfg.mapping.max_consecutive_not_found == 3
    with pytest.raises(ConfigError, match=r"^mapping: must be a table, got int"):
        parse('mapping = 3\n[station]\nid = "s"\n')


def test_every_key_of_the_packaged_station_toml_is_read_and_is_the_default(
    tmp_path: Path,
) -> None:
    """The shipped file documents the real defaults: each key it sets reaches the config
    with the value written there, and that value is the model's own default."""
    data = tomllib.loads(default_station_text())
    cfg = load_default_station_config(tmp_path)
    fresh = parse('[station]\nid = "x"\n')
    assert {"station", "calibration", "faults", "cycle", "mapping", "interlocks", "api",
            "journal"} <= set(data)
    special = {"station", "geometry", "calibration", "faults", "api", "journal"}
    for section in set(data) - special:  # sections that are models of their own
        for key, value in data[section].items():
            if isinstance(value, dict):
                continue
            assert getattr(getattr(cfg, section), key) == value, (section, key)
            assert getattr(getattr(fresh, section), key) == value, (section, key)
    for step, seconds in data["cycle"]["timeouts"].items():
        assert cfg.cycle.timeout(step) == seconds
    assert cfg.geometry.to_mapping() == {**fresh.geometry.to_mapping(), **data["geometry"]}
    assert cfg.calibration.drift_tolerance_mm == data["calibration"]["drift_tolerance_mm"]
    assert fresh.calibration.drift_tolerance_mm == data["calibration"]["drift_tolerance_mm"]
    assert cfg.calibration.max_age_s == data["calibration"]["max_age_h"] * 3600.0
    assert (cfg.api.host, cfg.api.port, cfg.api.token) == (
        data["api"]["host"], data["api"]["port"], data["api"]["token"])
    assert (fresh.api.host, fresh.api.port) == (data["api"]["host"], data["api"]["port"])
    assert {name: cfg.faults.to_mapping()[name] for name in data["faults"]} == data["faults"]


def test_several_problems_are_all_named_in_one_message() -> None:
    with pytest.raises(ConfigError) as info:
        parse('[station]\nid = "s"\n[cycle]\nlight_top = 300\nlight_bottom = -1\n')
    text = str(info.value)
    assert text.startswith("cycle.light_top: must be <= 255, got 300"), text
    assert "(and 1 more: cycle.light_bottom)" in text


def test_the_error_is_chained_from_pydantic_and_is_not_a_pydantic_error() -> None:
    import pydantic

    with pytest.raises(ConfigError) as info:
        parse('[station]\nid = "s"\n[cycle]\nblow_off_s = -1\n')
    assert not isinstance(info.value, pydantic.ValidationError)
    assert isinstance(info.value.__cause__, pydantic.ValidationError)
