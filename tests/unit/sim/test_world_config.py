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
