"""Rendering: exact coverage, sub-pixel geometry against the truth, light, noise, motion blur."""

from __future__ import annotations

import math
import threading
from typing import Any

import cv2
import numpy as np
import pytest

from sim import raster, render, wafer
from sim.optics import densify
from sim.render_top import BED_LEVEL
from sim.substrate import cross_outline
from sim.world import World
from sim.world_config import WorldConfig
from tests.unit.sim.world_fakes import FakeAxis, make_world

QUIET = {"top_camera": {"noise_sigma": 0.0}, "bottom_camera": {"noise_sigma": 0.0}}


def _config(**imperfections: Any) -> WorldConfig:
    mapping: dict[str, Any] = {k: dict(v) for k, v in QUIET.items()}
    mapping["imperfections"] = imperfections
    return WorldConfig.from_mapping(mapping)


def _centroid(image: np.ndarray, background: float, rows: slice, cols: slice) -> np.ndarray:
    patch = image[rows, cols].astype(np.float64) - background
    ys, xs = np.mgrid[rows, cols]
    return np.array([(patch * xs).sum(), (patch * ys).sum()]) / patch.sum()


def _window(centre: np.ndarray, half: int) -> tuple[slice, slice]:
    cx, cy = (round(float(v)) for v in centre)
    return slice(cy - half, cy + half + 1), slice(cx - half, cx + half + 1)


def _look_at(world: World, axes: dict[str, FakeAxis], x: float, y: float) -> None:
    """Put the top camera's true axis on (x, y)."""
    ox, oy = world.imperfections.camera_offset
    skew = math.tan(math.radians(world.imperfections.skew_deg))
    axes["y"].value = y - oy
    axes["x"].value = x - ox - axes["y"].value * skew


@pytest.mark.parametrize("seed", [1, 2])
def test_rendered_die_centroid_matches_truth_within_a_hundredth_pixel(seed: int) -> None:
    # rotation, anisotropic pixel size, skew and camera offset on; no distortion, no noise
    world, axes, clock, _ = make_world(config=_config(top_k1=0.0), seed=seed)
    die = next(d for d in world.truth()["dies"] if not d["missing"] and not d["bad"]
               and 0 < d["row"] < 7 and 0 < d["col"] < 7)
    _look_at(world, axes, die["x"] + 0.3, die["y"] - 0.2)  # die off the image centre
    image, _ = world.grab("top")
    model = world.imperfections.top
    camera = np.array(world.top_camera_axis(clock.now()))
    gain = world.light("top") / 255.0

    def mapped(poly: np.ndarray) -> np.ndarray:
        a = math.radians(die["angle"])
        rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        return model.to_pixel(poly @ rot.T + [die["x"], die["y"]] - camera)

    # expected: level-weighted centroid of the die's polygons, from their exact pixel outlines
    layers = [(wafer.body_outline(0.9), wafer.BODY_LEVEL - wafer.TAPE_LEVEL)]
    layers += [(p, level - wafer.BODY_LEVEL) for p, level in wafer.pattern(0.9)]
    mass, moment = 0.0, np.zeros(2)
    for poly, weight in layers:
        px = mapped(poly)
        x, y = px[:, 0], px[:, 1]
        xn, yn = np.roll(x, -1), np.roll(y, -1)
        cross = x * yn - xn * y
        area = cross.sum() / 2.0
        c = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6.0 * area)
        mass += abs(area) * weight
        moment += abs(area) * weight * c
    expected = moment / mass
    rows, cols = _window(mapped(np.zeros((1, 2)))[0], 118)
    found = _centroid(image, wafer.TAPE_LEVEL * gain, rows, cols)
    assert np.hypot(*(found - expected)) < 0.01
    # and the die centre itself lands where the model puts the truth
    centre = mapped(np.zeros((1, 2)))[0]
    assert np.hypot(*(centre - model.to_pixel(np.array([die["x"], die["y"]]) - camera))) < 1e-9


def test_machine_fiducial_appears_where_the_truth_says() -> None:
    world, axes, _clock, _ = make_world(config=_config(top_k1=0.0), seed=3)
    _look_at(world, axes, 20.4, 19.7)
    image, meta = world.grab("top")
    assert not meta["moving"]
    model = world.imperfections.top
    truth = model.to_pixel(np.array([20.0, 20.0]) - np.array(world.top_camera_axis(0.0)))
    rows, cols = _window(truth, 125)
    found = _centroid(image, BED_LEVEL * world.light("top") / 255.0, rows, cols)
    assert np.hypot(*(found - truth)) < 0.01
    assert truth[0] < model.principal_point[0] - 50  # the mark is left of centre, as it lies


def test_distortion_moves_marks_near_the_corner() -> None:
    k1 = 0.004
    world, axes, _, _ = make_world(config=_config(top_k1=k1, top_rotation=0.0, top_scale_x=0.0,
                                                  top_scale_y=0.0), seed=3)
    _look_at(world, axes, 20.0 + 1.3, 20.0 + 1.3)  # fiducial towards the top-left corner
    image, _ = world.grab("top")
    model = world.imperfections.top
    truth = model.to_pixel(np.array([20.0, 20.0]) - np.array(world.top_camera_axis(0.0)))
    undistorted = np.array(model.principal_point) + np.array([-260.0, -260.0])
    assert np.hypot(*(truth - undistorted)) > 2.0  # a visible effect
    # expected: centroid of the cross outline mapped through the lens in 0.5 px steps
    outline = densify(cross_outline(1.0, 0.1), 0.0025) + np.array([20.0, 20.0])
    px = model.to_pixel(outline - np.array(world.top_camera_axis(0.0)))
    x, y = px[:, 0], px[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    expected = np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (3 * cross.sum())
    assert np.hypot(*(expected - truth)) > 0.1  # straight arms really come out curved
    rows, cols = _window(truth, 125)
    found = _centroid(image, BED_LEVEL * world.light("top") / 255.0, rows, cols)
    assert np.hypot(*(found - expected)) < 0.01


def test_bottom_camera_sees_the_tip_mirrored() -> None:
    world, axes, clock, _ = make_world(config=_config(bottom_k1=0.0), seed=4)
    sky = 12.0 * world.light("bottom") / 255.0
    model = world.imperfections.bottom
    found = []
    for dx, dy in ((0.0, 0.0), (0.3, 0.0), (0.0, 0.3)):
        axes["x"].value, axes["y"].value = 150.0 + dx, 20.0 + dy
        image, _ = world.grab("bottom")
        tip = np.array(world.tip(clock.now()))
        truth = model.to_pixel(tip - np.array([150.0, 20.0]))
        rows, cols = _window(truth, 150)
        centre = _centroid(image, sky, rows, cols)
        assert np.hypot(*(centre - truth)) < 0.01
        found.append(centre)
    assert found[1][0] - found[0][0] > 55  # +x machine -> +x image
    assert found[2][1] - found[0][1] > 55  # +y machine -> +y image (mirrored)


def test_bottom_camera_shows_the_carried_die() -> None:
    world, axes, _clock, _ = make_world(config=_config(), seed=5)
    die = next(d for d in world.truth()["dies"] if not d["missing"])
    axes["x"].value, axes["y"].value, axes["z"].value = die["x"], die["y"], -8.0
    world.set_vacuum(True)
    assert world.truth()["nozzle"]["carrying"] == die["id"]
    empty, _ = make_world(config=_config(), seed=5)[0].grab("bottom")
    axes["z"].value = -2.0
    axes["x"].value, axes["y"].value = 150.0, 20.0
    image, _ = world.grab("bottom")
    level = wafer.BACK_LEVEL * world.light("bottom") / 255.0
    centre = image[300:340, 300:340].astype(float)
    assert abs(centre.mean() - level) < 2.0  # the die's back covers the tip
    assert image.astype(float).sum() > empty.astype(float).sum()


def test_light_level_scales_the_image() -> None:
    world, axes, _, _ = make_world(config=_config(), seed=6)
    _look_at(world, axes, 20.0, 20.0)
    full, _ = world.grab("top")
    world.set_light("top", 100)
    dim, _ = world.grab("top")
    world.set_light("top", 0)
    dark, _ = world.grab("top")
    assert dark.max() == 0
    ratio = dim.astype(float).sum() / full.astype(float).sum()
    assert ratio == pytest.approx(100 / 200, abs=0.5 / float(full.mean()))  # rounding only


def test_noise_is_there_and_differs_between_frames() -> None:
    world, axes, _, _ = make_world(seed=7)  # default noise 1.5 grey levels
    axes["x"].value, axes["y"].value = 150.0, 150.0  # bare bed
    a, _ = world.grab("top")
    b, _ = world.grab("top")
    diff = a.astype(float) - b.astype(float)
    assert 1.5 < diff.std() < 2.8  # sqrt(2) * 1.5 plus rounding
    assert abs(diff.mean()) < 0.05


def test_motion_blur_when_the_stage_moves_during_exposure() -> None:
    world, axes, clock, _ = make_world(config=_config(top_k1=0.0), seed=8)
    _look_at(world, axes, 20.0, 20.0)
    still, meta = world.grab("top")
    assert not meta["moving"]
    x0 = axes["x"].value
    # 100 mm/s through the exposure: 0.2 mm = 40 px of smear along x
    axes["x"].move_linear(clock.now() - 0.1, x0 - 10.0 - 0.1, x0 + 10.0 - 0.1, 0.2)
    moving, meta = world.grab("top")
    assert meta["moving"]
    model = world.imperfections.top
    mid = clock.now() + meta["exposure"] / 2.0
    truth = model.to_pixel(np.array([20.0, 20.0]) - np.array(world.top_camera_axis(mid)))
    rows, cols = _window(truth, 150)
    found = _centroid(moving, BED_LEVEL * world.light("top") / 255.0, rows, cols)
    assert np.hypot(*(found - truth)) < 0.05
    # the vertical bar's edges smear over ~40 px
    row = moving[round(truth[1]) + 60, :].astype(float)
    bright = np.count_nonzero(row > row.min() + 0.1 * (row.max() - row.min()))
    still_row = still[round(truth[1]) + 60, :].astype(float)
    still_bright = np.count_nonzero(still_row > still_row.min() + 0.1 * (still_row.max()
                                                                         - still_row.min()))
    assert bright > still_bright + 30


def test_batched_coverage_equals_the_reference_rasteriser() -> None:
    rng = np.random.default_rng(9)
    shape = (48, 64)
    canvas = render.Coverage(shape, channels=2)
    expected = [np.zeros(shape), np.zeros(shape)]
    for i in range(6):
        t = np.linspace(0, 2 * np.pi, 9, endpoint=False) + rng.uniform(0, 0.5, 9)  # simple
        r = rng.uniform(3, 12, 9)
        poly = np.stack([rng.uniform(-5, 70) + r * np.cos(t), rng.uniform(-5, 50) + r * np.sin(t)],
                        axis=1)
        if i % 2:
            poly = poly[::-1]  # orientation must not matter
        weight = float(rng.uniform(-2, 3))
        canvas.add(poly, weight, channel=i % 2)
        expected[i % 2] += weight * raster.coverage(shape, poly)
    for channel in (0, 1):
        assert np.allclose(canvas.image(channel), expected[channel], atol=1e-12)


def test_opaque_dies_hide_what_lies_below() -> None:
    shape = (40, 40)
    square = np.array([[5.2, 5.2], [30.7, 5.2], [30.7, 30.7], [5.2, 30.7]])
    cross = np.array([[15.0, 0.0], [20.0, 0.0], [20.0, 40.0], [15.0, 40.0]])
    image = render.compose(shape, 50.0, [(cross, 30.0)], [(square, 1.0)], [(square, 200.0)])
    assert image[20, 18] == pytest.approx(200.0)  # die over the cross
    assert image[2, 18] == pytest.approx(80.0)  # cross outside the die
    assert image[2, 2] == pytest.approx(50.0)
    cov = raster.coverage(shape, square)
    assert image[5, 10] == pytest.approx(50.0 * (1 - cov[5, 10]) + 200.0 * cov[5, 10])


def _screen_angle_mod_90(mask: np.ndarray) -> float:
    """CCW-on-screen angle (deg, mod 90) of the biggest square in a boolean ``mask``."""
    mask = mask.astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    box = cv2.boxPoints(cv2.minAreaRect(max(contours, key=cv2.contourArea)))
    v = box[1] - box[0]
    return math.degrees(math.atan2(-v[1], v[0])) % 90.0


def _close_mod_90(a: float, b: float) -> float:
    d = (a - b) % 90.0
    return min(d, 90.0 - d)


def test_placed_die_seen_from_above_ccw_and_from_below_cw() -> None:
    world, axes, _, _ = make_world(config=WorldConfig.from_mapping(
        {**QUIET, "imperfections": {"enabled": False}}), seed=10)
    die = next(d for d in world.truth()["dies"] if not d["missing"] and not d["bad"])
    axes["x"].value, axes["y"].value, axes["z"].value = die["x"], die["y"], -8.0
    world.set_vacuum(True)
    axes["z"].value, axes["theta"].value = -2.0, 25.0
    axes["x"].value, axes["y"].value = 150.0, 20.0
    below, _ = world.grab("bottom")
    angle = die["angle"] + 25.0
    assert _close_mod_90(_screen_angle_mod_90(below > 150), -angle) < 0.3  # mirrored: CW
    site = world.truth()["sites"][0]
    axes["x"].value, axes["y"].value, axes["z"].value = site["x"], site["y"], -8.0
    world.set_vacuum(False)
    placed = next(d for d in world.truth()["dies"] if d["id"] == die["id"])
    assert placed["site"] == site["id"]
    axes["z"].value = 0.0
    _look_at(world, axes, site["x"], site["y"])
    above, _ = world.grab("top")
    assert _close_mod_90(_screen_angle_mod_90(above > 100), angle) < 0.3  # CCW from above
    gain = world.light("top") / 255.0
    centre = above[390:410, 390:410].astype(float)
    assert abs(centre.mean() - wafer.BODY_LEVEL * gain) < 2.0  # the die hides the cross


def test_a_die_placed_on_a_strip_that_was_indexed_away_is_no_longer_seen() -> None:
    world, axes, clock, _ = make_world(config=WorldConfig.from_mapping(
        {**QUIET, "imperfections": {"enabled": False}}), seed=10)
    die = next(d for d in world.truth()["dies"] if not d["missing"] and not d["bad"])
    axes["x"].value, axes["y"].value, axes["z"].value = die["x"], die["y"], -8.0
    world.set_vacuum(True)
    axes["z"].value = -2.0
    site = world.truth()["sites"][0]
    axes["x"].value, axes["y"].value, axes["z"].value = site["x"], site["y"], -8.0
    world.set_vacuum(False)
    axes["z"].value = 0.0
    _look_at(world, axes, site["x"], site["y"])
    gain = world.light("top") / 255.0
    with_die, _ = world.grab("top")
    assert abs(with_die[390:410, 390:410].mean() - wafer.BODY_LEVEL * gain) < 2.0
    world.start_index()
    gone, _ = world.grab("top")  # the strip has left with its die
    assert abs(gone[390:410, 390:410].mean() - wafer.BODY_LEVEL * gain) > 20.0
    clock.advance(world.config.substrate.index_time + 0.1)
    world.tick()
    assert world.index_done
    fresh, _ = world.grab("top")  # the new strip's cross is not hidden by the old die
    assert abs(fresh[390:410, 390:410].mean() - wafer.BODY_LEVEL * gain) > 20.0
    assert next(d for d in world.truth()["dies"] if d["id"] == die["id"])["state"] == "placed"


def test_concurrent_grabs_do_not_share_buffers() -> None:
    world, axes, _, _ = make_world(config=_config(), seed=11)
    _look_at(world, axes, 20.0, 20.0)
    top_ref, _ = world.grab("top")
    bottom_ref, _ = world.grab("bottom")
    mismatches: list[str] = []

    def grab_many(camera: str, reference: np.ndarray) -> None:
        for _ in range(6):
            image, _ = world.grab(camera)
            if not np.array_equal(image, reference):
                mismatches.append(camera)

    threads = [threading.Thread(target=grab_many, args=args)
               for args in (("top", top_ref), ("bottom", bottom_ref), ("top", top_ref))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=30.0)
    assert mismatches == []
