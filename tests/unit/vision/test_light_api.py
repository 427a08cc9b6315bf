"""LIGHT public API: contract, search controls, persistence and bad input."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

import vision
from tests.unit.vision import light_scenes as ls

LAYERS = ls.die_layers()


@pytest.fixture(scope="module")
def template() -> np.ndarray:
    return ls.template(LAYERS)


@pytest.fixture(scope="module")
def model(template: np.ndarray) -> vision.LIGHT:
    return vision.LIGHT.from_template(template)


def test_find_returns_matches_with_the_documented_fields(model: vision.LIGHT) -> None:
    img = ls.scene((400, 400), [(201.3, 188.6, -123.0)], LAYERS, noise=1.0)
    hits = model.find(img)
    assert len(hits) == 1
    hit = hits[0]
    assert isinstance(hit, vision.Match)
    assert abs(hit.x - 201.3) < 0.05 and abs(hit.y - 188.6) < 0.05
    assert ls.angle_error(hit.angle, -123.0) < 0.05
    assert -180.0 < hit.angle <= 180.0
    assert 0.9 < hit.score <= 1.0


def test_warp_affine_rotation_is_reported_as_positive_angle(template: np.ndarray) -> None:
    # the convention of the issue: cv2.getRotationMatrix2D(c, a, 1) -> angle +a
    canvas = np.full((420, 420), int(ls.BACKGROUND), np.uint8)
    canvas[100:320, 100:320] = template
    c, a = (210.0, 210.0), 37.0
    M = cv2.getRotationMatrix2D(c, a, 1.0)
    img = cv2.warpAffine(canvas, M, (420, 420), flags=cv2.INTER_CUBIC,
                         borderMode=cv2.BORDER_REPLICATE)
    origin = np.array([100 + 109.5, 100 + 109.5, 1.0])
    want = M @ origin
    hit = vision.LIGHT.from_template(template).find(img)[0]
    assert ls.angle_error(hit.angle, a) < 0.1
    assert np.hypot(hit.x - want[0], hit.y - want[1]) < 0.1


def test_origin_is_the_reported_point(template: np.ndarray) -> None:
    corner = (19.5, 19.5)  # top-left die corner in template px (die spans 19.5..199.5)
    m = vision.LIGHT.from_template(template, origin=corner)
    x, y, a = 205.2, 197.9, 60.0
    hit = m.find(ls.scene((400, 400), [(x, y, a)], LAYERS, noise=1.0))[0]
    want = ls.scenes.place(np.array([[-90.0, -90.0]]), x, y, a)[0]
    assert np.hypot(hit.x - want[0], hit.y - want[1]) < 0.05


def test_max_matches_returns_distinct_dies_best_first(model: vision.LIGHT) -> None:
    dies = [(150.0, 150.0, 10.0), (450.0, 160.0, -70.0), (300.0, 440.0, 170.0)]
    occ = [(ls.scenes.place(ls.scenes.rectangle(90, 90), 345.0, 485.0, 0.0), 40.0)]
    img = ls.scene((600, 600), dies, LAYERS, noise=1.0, occluders=occ)
    hits = model.find(img, max_matches=2)
    assert len(hits) == 2
    assert hits[0].score >= hits[1].score
    found = sorted((round(h.x), round(h.y)) for h in hits)
    assert found == [(150, 150), (450, 160)]  # the occluded die scores lowest


def test_min_score_filters(model: vision.LIGHT) -> None:
    occ = [(ls.scenes.place(ls.scenes.rectangle(184, 60), 200.0, 262.0, 0.0), 40.0)]
    img = ls.scene((400, 400), [(200.0, 200.0, 0.0)], LAYERS, noise=1.0, occluders=occ)
    hit = model.find(img, min_score=0.0)[0]
    assert np.hypot(hit.x - 200.0, hit.y - 200.0) < 0.1
    score = hit.score
    assert 0.3 < score < 0.8  # a third of the die is hidden
    assert model.find(img, min_score=score + 0.05) == []


def test_angle_range_limits_the_search(model: vision.LIGHT) -> None:
    img = ls.scene((400, 400), [(200.0, 200.0, 30.0)], LAYERS, noise=1.0)
    hit = model.find(img, angle_range=(0.0, 60.0))[0]
    assert ls.angle_error(hit.angle, 30.0) < 0.05
    assert model.find(img, angle_range=(90.0, 150.0)) == []
    wrap = ls.scene((400, 400), [(200.0, 200.0, 175.0)], LAYERS, noise=1.0)
    hit = model.find(wrap, angle_range=(170.0, -170.0))[0]  # across +-180
    assert ls.angle_error(hit.angle, 175.0) < 0.05


def test_roi_searches_only_inside_and_reports_full_image_coordinates(
    model: vision.LIGHT,
) -> None:
    img = ls.scene((400, 700), [(150.0, 200.0, 20.0), (520.3, 190.4, -40.0)], LAYERS, noise=1.0)
    hits = model.find(img, max_matches=2, roi=(330, 0, 370, 400))
    assert len(hits) == 1
    assert abs(hits[0].x - 520.3) < 0.05 and abs(hits[0].y - 190.4) < 0.05


def test_model_pickles_and_saves(model: vision.LIGHT, tmp_path: Path) -> None:
    img = ls.scene((400, 400), [(190.7, 210.2, 99.0)], LAYERS, noise=1.0)
    want = model.find(img)[0]
    clone = pickle.loads(pickle.dumps(model))
    assert clone.find(img)[0] == want
    path = tmp_path / "die.light"
    model.save(path)
    assert vision.LIGHT.load(path).find(img)[0] == want


def test_load_refuses_a_file_that_is_not_a_model(tmp_path: Path) -> None:
    path = tmp_path / "junk.pkl"
    path.write_bytes(pickle.dumps({"format": 1, "model": 3}))
    with pytest.raises(vision.VisionInputError):
        vision.LIGHT.load(path)


def test_blank_and_noise_frames_give_no_matches(model: vision.LIGHT) -> None:
    rng = np.random.default_rng(5)
    assert model.find(np.zeros((400, 400), np.uint8)) == []
    assert model.find(np.full((400, 400), 255, np.uint8)) == []
    noise = rng.integers(0, 256, (400, 400)).astype(np.uint8)
    assert model.find(noise) == []
    soft = ls.scenes.to_uint8(rng.normal(100.0, 20.0, (400, 400)))
    assert model.find(soft) == []


def test_contrast_inversion_matches_only_when_asked(template: np.ndarray) -> None:
    img = 255 - ls.scene((400, 400), [(200.0, 200.0, 45.0)], LAYERS, noise=1.0)
    assert vision.LIGHT.from_template(template).find(img) == []
    hit = vision.LIGHT.from_template(template, ignore_polarity=True).find(img)[0]
    assert abs(hit.x - 200.0) < 0.05 and ls.angle_error(hit.angle, 45.0) < 0.05


@pytest.mark.parametrize(
    "image",
    [
        np.zeros((400,), np.uint8),
        np.zeros((2, 400, 400), np.uint8),
        np.zeros((400, 400, 3), np.uint8),
        np.zeros((0, 400), np.uint8),
        np.zeros((400, 400), np.float64),
        [[0, 1], [2, 3]],
    ],
    ids=["1-D", "3-D", "colour", "empty", "float", "list"],
)
def test_bad_images_raise_a_vision_input_error(model: vision.LIGHT, image: object) -> None:
    with pytest.raises(vision.VisionInputError):
        model.find(image)


def test_colour_image_is_refused_with_advice(model: vision.LIGHT) -> None:
    with pytest.raises(ValueError, match="cvtColor"):
        model.find(np.zeros((400, 400, 3), np.uint8))


def test_template_larger_than_image_or_roi_raises(model: vision.LIGHT) -> None:
    with pytest.raises(vision.VisionInputError, match="larger"):
        model.find(np.zeros((200, 500), np.uint8))
    with pytest.raises(vision.VisionInputError, match="larger"):
        model.find(np.zeros((500, 500), np.uint8), roi=(0, 0, 100, 500))


@pytest.mark.parametrize(
    "template",
    [
        np.full((100, 100), 128, np.uint8),
        np.zeros((100, 100, 3), np.uint8),
        np.zeros((0, 0), np.uint8),
        np.zeros((4, 4), np.uint8),
    ],
    ids=["flat", "colour", "empty", "tiny"],
)
def test_bad_templates_raise_a_vision_input_error(template: np.ndarray) -> None:
    with pytest.raises(vision.VisionInputError):
        vision.LIGHT.from_template(template)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"max_matches": 0},
        {"max_matches": 1.5},
        {"min_score": 1.5},
        {"min_score": "high"},
        {"angle_range": (10.0,)},
        {"angle_range": (0.0, float("nan"))},
        {"roi": (1000, 1000, 10, 10)},
        {"roi": (0, 0, -5, 10)},
    ],
)
def test_bad_search_parameters_raise(model: vision.LIGHT, kwargs: dict[str, object]) -> None:
    with pytest.raises(vision.VisionInputError):
        model.find(np.zeros((400, 400), np.uint8), **kwargs)


def test_bad_origin_raises(template: np.ndarray) -> None:
    with pytest.raises(vision.VisionInputError):
        vision.LIGHT.from_template(template, origin=(1.0, "x"))


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [
        ({"lam": 0.0}, "lam must be in \\(0, 90\\]"),
        ({"lam": True}, "lam"),
        ({"beta_bin": float("nan")}, "beta_bin"),
        ({"beta_tol": -1.0}, "beta_tol must be in \\[0, 45\\]"),
        ({"phi_bin": "2"}, "phi_bin"),
    ],
)
def test_bad_model_options_raise_naming_the_option(template: np.ndarray,
                                                   kwargs: dict[str, object],
                                                   named: str) -> None:
    with pytest.raises(vision.VisionInputError, match=named):
        vision.LIGHT.from_template(template, **kwargs)


def test_a_tolerance_of_zero_is_accepted(template: np.ndarray) -> None:
    assert vision.LIGHT.from_template(template, beta_tol=0).beta_tol == 0.0
