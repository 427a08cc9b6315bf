"""World config: defaults, conversion, and clear errors naming the dotted key."""

from __future__ import annotations

import pytest

from sim.config_errors import SimConfigError
from sim.world_config import ImperfectionSpec, WorldConfig


def test_defaults_match_the_machine_picture() -> None:
    cfg = WorldConfig.default()
    assert (cfg.wafer.rows, cfg.wafer.cols, cfg.wafer.pitch) == (8, 8, 1.2)
    assert cfg.top_camera.offset == (-40.0, 0.0)
    assert (cfg.bottom_camera.width, cfg.bottom_camera.position) == (640, (150.0, 20.0))
    assert cfg.marks.fiducial == (20.0, 20.0)


def test_round_trip_through_to_dict() -> None:
    cfg = WorldConfig.from_mapping({"wafer": {"pitch": 1.5, "rows": 3},
                                    "imperfections": {"top_rotation": 0.2,
                                                      "gantry_skew": {"sigma": 0.1}}})
    again = WorldConfig.from_mapping(cfg.to_dict())
    assert again == cfg
    assert again.imperfections.top_rotation == ImperfectionSpec(value=0.2)
    assert again.wafer.pitch == 1.5


@pytest.mark.parametrize(
    ("mapping", "key"),
    [
        ({"wafer": {"pitch": 0}}, "world.wafer.pitch"),
        ({"wafer": {"pitch": "wide"}}, "world.wafer.pitch"),
        ({"wafer": {"colour": 1}}, "world.wafer.colour"),
        ({"lens": {}}, "world.lens"),
        ({"wafer": {"rows": 2.5}}, "world.wafer.rows"),
        ({"substrate": {"origin": [1.0]}}, "world.substrate.origin"),
        ({"top_camera": {"pixel_size": -1.0}}, "world.top_camera.pixel_size"),
        ({"lights": {"top": 300}}, "world.lights.top"),
        ({"vacuum": {"open_kpa": 70.0}}, "world.vacuum.open_kpa"),
        ({"nozzle": {"pick_z": 1.0}}, "world.nozzle.pick_z"),
        ({"imperfections": {"top_k1": {"sigma": -1}}}, "world.imperfections.top_k1.sigma"),
        ({"imperfections": {"top_k1": {"min": 1}}}, "world.imperfections.top_k1"),
        ({"imperfections": {"runout_radius": -0.01}}, "world.imperfections.runout_radius"),
        ({"imperfections": {"enabled": 1}}, "world.imperfections.enabled"),
        ({"wafer": 3}, "world.wafer"),
    ],
)
def test_bad_values_name_their_key(mapping: dict[str, object], key: str) -> None:
    with pytest.raises(SimConfigError) as err:
        WorldConfig.from_mapping(mapping)
    assert str(err.value).startswith(key + ":")


def test_defaults_round_trip_and_imperfection_forms() -> None:
    cfg = WorldConfig.default()
    assert WorldConfig.from_mapping(cfg.to_dict()) == cfg
    imp = WorldConfig.from_mapping({"imperfections": {
        "top_k1": 0.002, "gantry_skew": {"sigma": 0.1, "mean": 0.5},
        "runout_phase": {"min": 10, "max": 20}}}).imperfections
    assert imp.top_k1 == ImperfectionSpec(value=0.002)
    assert imp.gantry_skew == ImperfectionSpec(mean=0.5, sigma=0.1)
    assert imp.runout_phase == ImperfectionSpec(low=10.0, high=20.0)


@pytest.mark.parametrize(("mapping", "message"), [
    ({"wafer": {"die_size": 1.5}}, "world.wafer.die_size: must be < pitch (1.2), got 1.5"),
    ({"substrate": {"rows": 10, "cols": 10}}, "world.substrate.cols: rows * cols must be <= 99"),
    ({"marks": {"reticle_width": 0.7}}, "world.marks.reticle_width: must be < reticle_arm"),
    ({"imperfections": {"top_k1": {"sigma": 1, "min": 0}}},
     "world.imperfections.top_k1.min: unknown key (known: mean, sigma)"),
    ({"imperfections": {"top_k1": {"min": 2, "max": 1}}},
     "world.imperfections.top_k1.max: must be >= min (2), got 1"),
    ({"imperfections": {"top_k1": "big"}},
     "world.imperfections.top_k1: must be a number, {sigma = s} or {min = a, max = b}"),
    ({"imperfections": {"top_k1": float("nan")}}, "world.imperfections.top_k1: must be finite"),
    ({"imperfections": {"top_scale_y": 0.3}},
     "world.imperfections.top_scale_y: must be within +-0.2"),
    ({"substrate": {"origin": [1.0, "a"]}}, "world.substrate.origin: must be a pair [a, b]"),
])
def test_cross_field_rules_name_the_key(mapping: dict[str, object], message: str) -> None:
    with pytest.raises(SimConfigError) as err:
        WorldConfig.from_mapping(mapping)
    assert str(err.value).startswith(message), str(err.value)
