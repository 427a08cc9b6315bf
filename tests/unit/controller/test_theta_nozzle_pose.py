"""The die on the nozzle is measured by its outline, not by registering the whole frame (issue 11).

The up-looking camera sees the nozzle body around the die. A die picked off the nozzle's
centre (pick shift on ``realistic``: 10 um sigma plus the ejector's bias) sits elsewhere on
that body than the reference die did, and a whole-image registration against the reference
(``measure_component``) mixes the body's shift into the die's turn. Frames here are the
simulator's own up-looking camera on the ``realistic`` profile
(seed 1: its true rotation, scale, distortion and mirror, vignetting, the die 0.5 mm out of
focus and tilted as at pick), the truth from its world. On these 15 dies the registration
reads rms 0.0052 deg, max 0.0103 deg off; the outline rms 0.0040, max 0.0078 deg (0.0041 /
0.0084 before its plateau levels were judged row by row; with the simulator's cameras as they
were before they blurred on a finer grid: 0.0046 / 0.0080 and 0.0035 / 0.0066).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.cycle.model import NozzleReference
from controller.cycle.steps import nozzle_image_pose
from controller.die_vision import TeachError, square_pose
from sim.config import load_config
from tests.unit.sim.world_fakes import make_world
from vision import measure_component

DIE_PX = 180.0


class _Bottom:
    """The sim world's up-looking camera with a die carried at a chosen pose."""

    def __init__(self, profile: str = "realistic") -> None:
        self.world, self.axes, _, _ = make_world(load_config(None, profile).world, seed=1)
        self.die = self.world._dies[0]
        self.model = self.world.imperfections.bottom

    def frame(self, theta: float, rel: tuple[float, float, float]) -> tuple[np.ndarray, float]:
        """Frame with the tip over the camera, theta at ``theta`` and the die at ``rel``
        (mm, mm, deg: relative to the theta axis); and the die's true angle (deg)."""
        px, py = self.world.config.bottom_camera.position
        self.axes["theta"].value = theta
        self.axes["x"].value = self.axes["y"].value = 0.0
        tx, ty = self.world.tip(0.0)
        self.axes["x"].value, self.axes["y"].value = px - tx, py - ty
        self.die.rel = rel
        self.world._carried = self.die
        image, _ = self.world.grab("bottom")
        return image, self.world._carried_pose(self.die, 0.0)[2]

    def machine_angle(self, image_angle: float) -> float:
        """Machine angle (deg) of an image angle, by the camera's true model."""
        m = self.model
        a = math.radians(image_angle)
        cx = math.cos(a) * m.pixel_size_x
        cy = -math.sin(a) * m.pixel_size_y * (1.0 if m.mirror else -1.0)
        r = math.radians(m.rotation_deg)
        return math.degrees(math.atan2(math.sin(r) * cx + math.cos(r) * cy,
                                       math.cos(r) * cx - math.sin(r) * cy))


def _fold(a: float) -> float:
    return (a + 45.0) % 90.0 - 45.0


@pytest.fixture(scope="module")
def bottom() -> _Bottom:
    return _Bottom()


def _reference(bottom: _Bottom) -> NozzleReference:
    image, _ = bottom.frame(0.3, (0.0, 0.0, 0.0))
    u, v, angle = square_pose(image, DIE_PX)
    return NozzleReference(image, u, v, angle)


def _cases() -> list[tuple[float, tuple[float, float, float], tuple[float, float]]]:
    """(theta deg, die pose on the nozzle (mm, mm, deg), tilt (deg, azimuth deg)): the pick
    shift (10 um sigma plus the ejector's bias), turn and tilt of the realistic profile."""
    rng = np.random.default_rng(2)
    out = [(1.0, (0.0, 0.02, -0.3), (0.3, 20.0)), (-0.5, (0.01, 0.0, 0.2), (0.6, 100.0)),
           (0.0, (0.02, 0.02, 1.0), (0.2, 250.0))]
    for _ in range(12):
        out.append((float(rng.uniform(-2, 2)),
                    (float(rng.normal(0, 0.012)), float(rng.normal(0, 0.012)),
                     float(rng.normal(0, 0.3))),
                    (abs(float(rng.normal(0, 0.5))), float(rng.uniform(0, 360)))))
    return out


def test_die_picked_off_centre_reads_its_true_angle(bottom: _Bottom) -> None:
    ref = _reference(bottom)
    errors, by_registration = [], []
    bottom.axes["z"].value = -0.5  # the travel height, out of the camera's focal plane
    for theta, rel, tilt in _cases():
        bottom.die.tilt = tilt
        image, truth = bottom.frame(theta, rel)
        _, _, angle = nozzle_image_pose(image, DIE_PX, ref, measure_component)
        errors.append(_fold(bottom.machine_angle(angle) - truth))
        registered = measure_component(image, ref.image)
        by_registration.append(_fold(bottom.machine_angle(ref.angle + float(registered.angle))
                                     - truth))
    bottom.die.tilt = None
    bottom.axes["z"].value = 0.0
    err, reg = np.array(errors), np.array(by_registration)
    rms, reg_rms = float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(reg**2)))
    assert rms < 0.0045 and float(np.abs(err).max()) < 0.009, errors
    # the registration of the whole frame, on the same frames, reads worse
    assert rms < 0.85 * reg_rms and float(np.abs(err).max()) < float(np.abs(reg).max()), (
        errors, by_registration)


def _harsh_cases(n: int) -> list[tuple[float, tuple[float, float, float], tuple[float, float]]]:
    """The ``harsh`` profile's pick: 25 um sigma plus the ejector's (15, -10) um, 0.8 deg plus
    0.3 deg, tilt 1.5 deg sigma. Many such dies sit far enough off the nozzle's centre that the
    rim of the nozzle body crosses their sides."""
    rng = np.random.default_rng(5)
    out = []
    for _ in range(n):
        theta = float(rng.uniform(-2.5, 2.5))
        rel = (0.015 + float(rng.normal(0, 0.025)), -0.010 + float(rng.normal(0, 0.025)),
               0.3 + float(rng.normal(0, 0.8)))
        out.append((theta, rel, (abs(float(rng.normal(0, 1.5))), float(rng.uniform(0, 360)))))
    return out


def test_a_side_crossed_by_the_nozzle_bodys_rim_reads_its_true_angle() -> None:
    """Beyond a die picked far off centre the background changes along a side, from the
    nozzle body's grey to black. Measured against one level for the whole side (a line along
    it), that side turned by up to 0.6 deg and the die by up to 0.1 deg: on ``harsh`` rms
    0.025 deg, max 0.10 deg over 40 such dies (these 16: 0.020 rms), and two of the three
    worst dies of a 30-unit job landed 0.057 and 0.070 deg off. Each row's level is now
    checked against the side's: 0.0032 rms, 0.0078 max on these 16."""
    bottom = _Bottom("harsh")
    errors = []
    for theta, rel, tilt in _harsh_cases(16):
        bottom.die.tilt = tilt
        image, truth = bottom.frame(theta, rel)  # z at 0: the measuring height
        _, _, angle = square_pose(image, DIE_PX)
        errors.append(_fold(bottom.machine_angle(angle) - truth))
    err = np.array(errors)
    assert float(np.sqrt(np.mean(err**2))) < 0.006 and float(np.abs(err).max()) < 0.012, errors


def test_without_an_outline_the_reference_registration_is_used(bottom: _Bottom) -> None:
    ref = _reference(bottom)
    image, _ = bottom.frame(0.3, (0.0, 0.0, 0.0))
    calls = []

    def measure(img: np.ndarray, reference: np.ndarray) -> object:
        calls.append(reference is ref.image)
        return measure_component(img, reference)

    u, v, angle = nozzle_image_pose(image, 400.0, ref, measure)  # no 400 px outline there
    assert calls == [True]
    assert abs(u - ref.u) < 0.05 and abs(v - ref.v) < 0.05 and abs(angle - ref.angle) < 0.01
    with pytest.raises(TeachError):
        nozzle_image_pose(image, 400.0, None, measure)
