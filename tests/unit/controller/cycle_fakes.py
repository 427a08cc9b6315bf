"""Fakes of the driver interfaces (axes, IO board, cameras) over a tiny fake world, for cycle tests.

The world knows the true die and cross poses and a true nozzle geometry (camera offset and
theta run-out); the fake calibration is exact for that geometry, so a correct cycle places every
die exactly on its cross. Moves finish at once; the clock is a manual one advanced by moves.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.cycle import (
    STEP_NAMES,
    CycleContext,
    CycleSettings,
    DieTarget,
    Pose,
    SiteTarget,
    UnitState,
)
from controller.cycle.motion import AxisProfile, Motion
from controller.die_vision import DieModel, DieSighting, TemplateZero
from drivers.errors import CameraError, MotionCancelled

CAMERA_OFFSET = (-40.0, 0.0)
RUNOUT_MM = 0.006
PIXEL_MM = 0.005
CENTRE_PX = 399.5


def rot(angle: float, x: float, y: float) -> tuple[float, float]:
    a = math.radians(angle)
    return math.cos(a) * x - math.sin(a) * y, math.sin(a) * x + math.cos(a) * y


def runout(theta: float) -> tuple[float, float]:
    return rot(theta, RUNOUT_MM, 0.0)


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += seconds


@dataclass
class FakeDie:
    pose: Pose
    inked: bool = False
    missing: bool = False  # not visible at all
    gone_at_pick: bool = False  # visible, but not there when picked
    state: str = "on_wafer"
    on_nozzle: tuple[float, float, float] | None = None  # offset in nozzle frame, rel angle
    placed: Pose | None = None


@dataclass
class World:
    clock: Clock
    dies: dict[str, FakeDie] = field(default_factory=dict)
    crosses: dict[str, Pose] = field(default_factory=dict)
    pos: dict[str, float] = field(default_factory=lambda: {"x": 0.0, "y": 0.0, "z": 0.0,
                                                           "theta": 0.0})
    vacuum: bool = False
    blow: bool = False
    leak: bool = False
    held: str | None = None
    events: list[str] = field(default_factory=list)
    violations: list[str] = field(default_factory=list)
    frame_loss: int = 0
    # camera axis at exposure of each frame handed out (by id of its image array)
    frames: dict[int, tuple[tuple[float, float], np.ndarray]] = field(default_factory=dict)
    move_seconds: float = 0.01

    def tip(self) -> tuple[float, float]:
        rx, ry = runout(self.pos["theta"])
        return self.pos["x"] + rx, self.pos["y"] + ry

    def camera_axis(self) -> tuple[float, float]:
        return self.pos["x"] + CAMERA_OFFSET[0], self.pos["y"] + CAMERA_OFFSET[1]

    def move(self, name: str, target: float) -> None:
        if name in ("x", "y") and self.pos["z"] < -1.0 and abs(target - self.pos[name]) > 1e-9:
            self.violations.append(f"XY move with z at {self.pos['z']}")
        self.pos[name] = target
        self.clock.t += self.move_seconds
        self.events.append(f"move {name}")
        if name == "z" and self.vacuum:
            self._try_pick()

    def set_vacuum(self, on: bool) -> None:
        self.vacuum = on
        self.events.append(f"vacuum {int(on)}")
        if on:
            self._try_pick()
        elif self.held is not None:
            die = self.dies[self.held]
            self.held = None
            assert die.on_nozzle is not None
            ox, oy, r = die.on_nozzle
            tx, ty = self.tip()
            dx, dy = rot(self.pos["theta"], ox, oy)
            pose = Pose(tx + dx, ty + dy, self.pos["theta"] + r)
            if self.pos["z"] <= -7.9:
                die.state, die.placed = "placed", pose
            else:
                die.state = "dropped"

    def _try_pick(self) -> None:
        if self.held is not None or self.pos["z"] > -7.9:
            return
        tx, ty = self.tip()
        for die_id, die in self.dies.items():
            if die.state != "on_wafer" or die.missing or die.gone_at_pick:
                continue
            if math.hypot(die.pose.x - tx, die.pose.y - ty) < 0.15:
                th = self.pos["theta"]
                ox, oy = rot(-th, die.pose.x - tx, die.pose.y - ty)
                die.on_nozzle = (ox, oy, die.pose.angle - th)
                die.state = "on_nozzle"
                self.held = die_id
                return

    def vacuum_kpa(self) -> float:
        if not self.vacuum:
            return 0.0
        if self.held is not None and not self.leak:
            return 60.0
        return 15.0

    def exposed_at(self, image: np.ndarray) -> tuple[float, float]:
        """Camera axis when ``image`` (or the array it is a window of) was grabbed."""
        for arr in (image, image.base):
            if arr is not None and id(arr) in self.frames:
                return self.frames[id(arr)][0]
        raise KeyError("image was not grabbed from the fake camera")

    def pixel_of(self, x: float, y: float, camera_at: tuple[float, float] | None = None
                 ) -> tuple[float, float]:
        cx, cy = camera_at if camera_at is not None else self.camera_axis()
        return CENTRE_PX + (x - cx) / PIXEL_MM, CENTRE_PX - (y - cy) / PIXEL_MM


class FakeAxis:
    def __init__(self, world: World, name: str) -> None:
        self.world = world
        self.name = name

    def move_to(
        self, position: float, velocity: float | None = None, accel: float | None = None
    ) -> None:
        self.world.move(self.name, position)

    def wait_in_position(self, timeout: float, cancel: threading.Event | None = None) -> None:
        if cancel is not None and cancel.is_set():
            raise MotionCancelled(self.name)

    def quick_stop(self) -> None:
        self.world.events.append(f"quick_stop {self.name}")

    @property
    def position(self) -> float:
        return self.world.pos[self.name]


class PlainAxis:
    """An axis alone, outside any world: it is where it was last told to go, at once."""

    def __init__(self, name: str, position: float = 0.0) -> None:
        self.name, self._position = name, position

    def move_to(self, position: float, velocity: float | None = None,
                accel: float | None = None) -> None:
        self._position = position

    def wait_in_position(self, timeout: float, cancel: threading.Event | None = None) -> None:
        pass

    def quick_stop(self) -> None:
        pass

    @property
    def position(self) -> float:
        return self._position


def move_together(targets: Mapping[Any, float], rates: Any = None) -> None:
    for axis, target in targets.items():
        axis.move_to(target)


def wait_all(axes: Iterable[Any], timeout: float, cancel: threading.Event | None = None) -> None:
    for axis in axes:
        axis.wait_in_position(timeout, cancel)


#: the standard machine's trapezoid limits (x, y 400 mm/s, 4000 mm/s^2; z 100, 2000; theta 720,
#: 7200)
PROFILES = {"x": AxisProfile(400.0, 4000.0), "y": AxisProfile(400.0, 4000.0),
            "z": AxisProfile(100.0, 2000.0), "theta": AxisProfile(720.0, 7200.0)}


class FakeIo:
    def __init__(self, world: World) -> None:
        self.world = world

    def set_vacuum(self, on: bool) -> None:
        self.world.set_vacuum(on)

    def set_blow(self, on: bool) -> None:
        self.world.blow = on
        self.world.events.append(f"blow {int(on)}")

    def vacuum_kpa(self) -> float:
        return self.world.vacuum_kpa()


@dataclass
class Frame:
    image: np.ndarray
    camera_at: tuple[float, float]


class FakeCamera:
    def __init__(self, world: World) -> None:
        self.world = world
        self.grabs = 0

    def grab(self, timeout: float = 2.0) -> Frame:
        self.grabs += 1
        self.world.events.append("grab")
        if self.world.frame_loss > 0:
            self.world.frame_loss -= 1
            raise CameraError("no frame", "top")
        image = np.full((800, 800), 100, np.uint8)
        self.world.frames[id(image)] = (self.world.camera_axis(), image)
        return Frame(image, self.world.camera_axis())


class FakeCalibration:
    """Exact for the fake world's geometry."""

    def top_point(self, u: float, v: float, head_x: float, head_y: float) -> tuple[float, float]:
        return (head_x + CAMERA_OFFSET[0] + (u - CENTRE_PX) * PIXEL_MM,
                head_y + CAMERA_OFFSET[1] - (v - CENTRE_PX) * PIXEL_MM)

    def top_angle(self, image_angle: float) -> float:
        return image_angle

    def bottom_point(self, u: float, v: float) -> tuple[float, float]:
        return u, v

    def bottom_angle(self, image_angle: float) -> float:
        return -image_angle

    def head_for_camera_at(self, x: float, y: float) -> tuple[float, float]:
        return x - CAMERA_OFFSET[0], y - CAMERA_OFFSET[1]

    def head_for_tip_at(self, x: float, y: float, theta: float) -> tuple[float, float]:
        rx, ry = runout(theta)
        return x - rx, y - ry

    def tip_position(self, head_x: float, head_y: float, theta: float) -> tuple[float, float]:
        rx, ry = runout(theta)
        return head_x + rx, head_y + ry


class FakeDieModel(DieModel):
    """Sees the world's dies (wafer or placed) in the current top-camera view."""

    def __init__(self, world: World) -> None:
        self.world = world
        self.size_px = 180.0
        self.bias = (0.0, 0.0, 0.0)
        self.placed_zero = TemplateZero()

    def locate(
        self, image: np.ndarray, expect: tuple[float, float], radius_px: float
    ) -> DieSighting | None:
        self.world.events.append("locate die")
        best = None
        for die in self.world.dies.values():
            pose = die.placed if die.state == "placed" else die.pose
            if pose is None or die.missing or die.state in ("on_nozzle", "dropped"):
                continue
            if die.state == "on_wafer" and die.gone_at_pick and die.placed is not None:
                continue
            u, v = self.world.pixel_of(pose.x, pose.y, self.world.exposed_at(image))
            d = math.hypot(u - expect[0], v - expect[1])
            if d <= radius_px and (best is None or d < best[0]):
                best = (d, DieSighting(u, v, pose.angle, 0.95, die.inked))
        return best[1] if best else None


@dataclass
class Cross:
    x: float
    y: float
    angle: float
    score: float = 1.0


def make_locate_cross(world: World) -> Any:
    def locate(image: np.ndarray) -> Cross | None:
        cx, cy = world.exposed_at(image)
        for pose in world.crosses.values():
            if abs(pose.x - cx) < 2.0 and abs(pose.y - cy) < 2.0:
                u, v = world.pixel_of(pose.x, pose.y, (cx, cy))
                # the cycle searches a window around the image centre (default reach)
                reach = CycleSettings().cross_reach_mm / PIXEL_MM
                x0 = int(CENTRE_PX - reach)
                return Cross(u - x0, v - x0, pose.angle)
        return None

    return locate


def make_context(
    world: World, settings: CycleSettings | None = None, observer: Any = None
) -> CycleContext:
    axes = {n: FakeAxis(world, n) for n in ("x", "y", "z", "theta")}
    motion = Motion(axes, PROFILES, move_together=move_together, wait_all=wait_all)
    kwargs: dict[str, Any] = {}
    if observer is not None:
        kwargs["observer"] = observer
    return CycleContext(
        motion=motion,
        io=FakeIo(world),
        top=FakeCamera(world),
        calibration=FakeCalibration(),
        die_model=FakeDieModel(world),
        settings=settings or CycleSettings(),
        locate_cross=make_locate_cross(world),
        clock=world.clock.now,
        sleep=world.clock.sleep,
        **kwargs,
    )


def standard_world() -> World:
    """Three dies (one inked) on a wafer near (60, 140) and three crosses near (200, 120)."""
    world = World(Clock())
    world.dies["W1-R00C00"] = FakeDie(Pose(60.012, 139.991, 0.8))
    world.dies["W1-R00C01"] = FakeDie(Pose(61.195, 140.017, -1.3), inked=True)
    world.dies["W1-R00C02"] = FakeDie(Pose(62.389, 139.984, 2.1))
    world.crosses["S1-00"] = Pose(200.021, 119.973, 0.4)
    world.crosses["S1-01"] = Pose(204.004, 120.030, -0.6)
    world.crosses["S1-02"] = Pose(207.987, 120.011, 0.2)
    world.pos.update({"x": 100.0, "y": 140.0})
    return world


def unit_for(die_id: str, site_id: str, nominal: tuple[float, float],
             site_nominal: tuple[float, float]) -> UnitState:
    return UnitState(
        DieTarget(die_id, 0, int(die_id[-2:]), *nominal),
        SiteTarget(site_id, 1, int(site_id[-2:]), *site_nominal),
    )


__all__ = ["STEP_NAMES"]
