"""Camera views for the HMI: the latest frame of each camera with the last vision result.

:class:`CameraFeed` is a cycle observer (``frame``, ``step_started``, ``step_done``,
``unit_verified``). It keeps the newest usable frame of each camera (a reference, no copy) and
turns the step results of the unit into pixel overlays through the calibration's inverse:

- top camera, ``locate_die``: die outline (side from the job's die size), its angle, score;
- top camera, ``locate_site``: cross centre and angle;
- top camera, ``verify``: placed die outline and the post-place offset (um, deg);
- bottom camera, ``measure_on_nozzle``: die outline on the nozzle and the nozzle measurement
  (offset in the nozzle frame, um, and rotation, deg).

The head position a frame was grabbed at is the step's commanded camera position (the steps
grab in position), so overlays are as exact as the axes' in-position window. Frames are drawn
and JPEG-encoded on request (cv2) and cached until a newer frame or result arrives. The cycle
grabs only a few frames per unit: a view is as fresh as its ``grab_time`` says.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

__all__ = ["CAMERAS", "CameraFeed", "Snapshot"]

CAMERAS = ("top", "bottom")
_GREEN = (60, 220, 60)
_CYAN = (230, 200, 40)
_ORANGE = (0, 160, 255)


@dataclass
class _View:
    image: np.ndarray | None = None
    step: str = ""
    grab_time: float | None = None
    seq: int = 0
    vision: dict[str, Any] = field(default_factory=dict)
    version: int = 0
    jpeg: bytes | None = None
    jpeg_key: tuple[int, int] = (-1, -1)


@dataclass(frozen=True)
class Snapshot:
    """One encoded view: JPEG bytes, the frame's sequence number and grab time (wall s)."""

    jpeg: bytes
    seq: int
    grab_time: float
    step: str


def _wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _image_angle(to_machine: Callable[[float], float], machine_angle: float) -> float:
    """Image angle (deg CCW on screen) whose machine angle is ``machine_angle``."""
    zero = to_machine(0.0)
    sign = 1.0 if _wrap180(to_machine(10.0) - zero) > 0 else -1.0
    return _wrap180(sign * _wrap180(machine_angle - zero))


class CameraFeed:
    """Latest frame and vision result per camera. ``calibration`` maps machine <-> pixels
    (``top_pixel``, ``bottom_pixel``, ``top_angle``, ``bottom_angle``,
    ``head_for_camera_at``); ``die_px`` is the die side in (top, bottom) pixels."""

    def __init__(self, calibration: Any, die_px: tuple[float, float],
                 bottom_axis: tuple[float, float] | None = None, *,
                 clock: Callable[[], float] = time.time, jpeg_quality: int = 80) -> None:
        self.cal = calibration
        self.die_px = die_px
        self.bottom_axis = bottom_axis
        self.clock = clock
        self.jpeg_quality = int(jpeg_quality)
        self._views = {name: _View() for name in CAMERAS}
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)

    # ---- observer hooks (cycle thread) ----------------------------------------------------
    def frame(self, camera: str, step: str, image: np.ndarray) -> None:
        view = self._views.get(camera)
        if view is None:
            return
        with self._lock:
            view.image, view.step, view.grab_time = image, step, self.clock()
            view.seq += 1
            view.vision = {"step": step, "status": "analysing"}
            view.version += 1
            self._changed.notify_all()

    def step_started(self, unit: Any, step: str) -> None:
        pass

    def step_done(self, unit: Any, step: str, seconds: float) -> None:
        try:
            if step == "locate_die" and unit.die_pose is not None:
                self._set("top", self._die_on_top(unit, step))
            elif step == "locate_site" and unit.site_pose is not None:
                self._set("top", self._cross(unit))
            elif step == "move_to_site" and unit.nozzle_measured:
                self._set("bottom", self._on_nozzle(unit))
        except Exception as exc:  # an overlay must never fail the cycle
            self._set("top" if step != "move_to_site" else "bottom",
                      {"step": step, "status": f"no overlay: {type(exc).__name__}: {exc}"})

    def unit_verified(self, unit: Any) -> None:
        try:
            if unit.post_place is not None and unit.site_pose is not None:
                self._set("top", self._verified(unit))
        except Exception as exc:
            self._set("top", {"step": "verify", "status": f"no overlay: {exc}"})

    # ---- results in pixels ----------------------------------------------------------------
    def _top_uv(self, x: float, y: float, at: tuple[float, float]) -> tuple[float, float]:
        hx, hy = self.cal.head_for_camera_at(*at)
        u, v = self.cal.top_pixel(x, y, hx, hy)
        return float(u), float(v)

    def _die_on_top(self, unit: Any, step: str) -> dict[str, Any]:
        pose = unit.die_pose
        u, v = self._top_uv(pose.x, pose.y, (unit.die.x, unit.die.y))
        return {"step": step, "status": "found", "kind": "die", "die_id": unit.die.die_id,
                "u": u, "v": v, "angle": _image_angle(self.cal.top_angle, pose.angle),
                "side_px": self.die_px[0], "score": unit.score,
                "machine": {"x_mm": pose.x, "y_mm": pose.y, "angle_deg": pose.angle}}

    def _cross(self, unit: Any) -> dict[str, Any]:
        pose = unit.site_pose
        u, v = self._top_uv(pose.x, pose.y, (unit.site.x, unit.site.y))
        return {"step": "locate_site", "status": "found", "kind": "cross",
                "site_id": unit.site.site_id, "die_id": unit.die.die_id, "u": u, "v": v,
                "angle": _image_angle(self.cal.top_angle, pose.angle),
                "machine": {"x_mm": pose.x, "y_mm": pose.y, "angle_deg": pose.angle}}

    def _verified(self, unit: Any) -> dict[str, Any]:
        site = unit.site_pose
        dx, dy, da = unit.post_place
        x, y = site.x + dx / 1000.0, site.y + dy / 1000.0
        u, v = self._top_uv(x, y, (site.x, site.y))
        return {"step": "verify", "status": "found", "kind": "placed",
                "die_id": unit.die.die_id, "site_id": unit.site.site_id, "u": u, "v": v,
                "angle": _image_angle(self.cal.top_angle, site.angle + da),
                "side_px": self.die_px[0],
                "post_place": {"dx_um": dx, "dy_um": dy, "dtheta_deg": da}}

    def _on_nozzle(self, unit: Any) -> dict[str, Any]:
        ox, oy, r = unit.nozzle_offset
        theta = float(unit.pick_theta or 0.0)
        out: dict[str, Any] = {"step": "measure_on_nozzle", "status": "measured",
                               "kind": "nozzle", "die_id": unit.die.die_id,
                               "nozzle": {"dx_um": ox * 1000.0, "dy_um": oy * 1000.0,
                                          "dtheta_deg": r}}
        if self.bottom_axis is not None:
            c, s = math.cos(math.radians(theta)), math.sin(math.radians(theta))
            x = self.bottom_axis[0] + c * ox - s * oy
            y = self.bottom_axis[1] + s * ox + c * oy
            u, v = self.cal.bottom_pixel(x, y)
            au, av = self.cal.bottom_pixel(*self.bottom_axis)
            out.update(u=float(u), v=float(v), axis_u=float(au), axis_v=float(av),
                       angle=_image_angle(self.cal.bottom_angle, theta + r),
                       side_px=self.die_px[1])
        return out

    def _set(self, camera: str, vision: dict[str, Any]) -> None:
        view = self._views[camera]
        with self._lock:
            view.vision = {**vision, "frame_seq": view.seq, "time": self.clock()}
            view.version += 1
            self._changed.notify_all()

    # ---- readers (API threads) -------------------------------------------------------------
    def vision(self) -> dict[str, dict[str, Any]]:
        """Per camera: frame seq, grab time, step and the last vision result (JSON-able)."""
        with self._lock:
            return {name: {"seq": v.seq, "grab_time": v.grab_time, "step": v.step,
                           "shape": None if v.image is None else list(v.image.shape[:2]),
                           "vision": dict(v.vision)} for name, v in self._views.items()}

    def version(self, camera: str) -> int:
        """A number that changes with every new frame or result of ``camera``."""
        with self._lock:
            return self._views[camera].version

    def snapshot(self, camera: str) -> Snapshot | None:
        """The latest frame of ``camera`` with its overlay as JPEG, or None before the first
        frame. KeyError for an unknown camera."""
        view = self._views[camera]
        with self._lock:
            image, key = view.image, (view.seq, view.version)
            vision, seq, grab_time, step = dict(view.vision), view.seq, view.grab_time, view.step
            if view.jpeg is not None and view.jpeg_key == key:
                return Snapshot(view.jpeg, seq, grab_time or 0.0, step)
        if image is None or grab_time is None:
            return None
        jpeg = encode_view(image, vision, camera, grab_time, self.jpeg_quality)
        with self._lock:
            if (view.seq, view.version) == key:
                view.jpeg, view.jpeg_key = jpeg, key
        return Snapshot(jpeg, seq, grab_time, step)


def encode_view(image: np.ndarray, vision: dict[str, Any], camera: str, grab_time: float,
                quality: int = 80) -> bytes:
    """``image`` (grey or BGR) with the overlay of ``vision`` drawn, as JPEG bytes."""
    img = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    img = np.ascontiguousarray(img, dtype=np.uint8).copy()
    _h, w = img.shape[:2]
    scale = max(1.0, w / 640.0)
    thick = max(1, round(1.5 * scale))
    u, v = vision.get("u"), vision.get("v")
    if u is not None and v is not None:
        a = math.radians(float(vision.get("angle", 0.0)))
        ex, ey = math.cos(a), -math.sin(a)  # image direction, y down
        kind = vision.get("kind")
        side = vision.get("side_px")
        if side:
            half = float(side) / 2.0
            pts = [(u + half * (sx * ex - sy * ey), v + half * (sx * ey + sy * ex))
                   for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            poly = np.round(np.array(pts) * 16).astype(np.int32)
            cv2.polylines(img, [poly], True, _GREEN, thick, cv2.LINE_AA, shift=4)
        arm = float(side) * 0.7 if side else 60.0 * scale
        c = (round(u * 16), round(v * 16))
        tip = (round((u + arm * ex) * 16), round((v + arm * ey) * 16))
        colour = _CYAN if kind == "cross" else _ORANGE
        cv2.line(img, c, tip, colour, thick, cv2.LINE_AA, shift=4)
        size = 12 * scale
        for dx, dy in ((size, 0), (0, size)):
            cv2.line(img, (round((u - dx) * 16), round((v - dy) * 16)),
                     (round((u + dx) * 16), round((v + dy) * 16)), colour, thick,
                     cv2.LINE_AA, shift=4)
        if "axis_u" in vision:
            au, av = float(vision["axis_u"]), float(vision["axis_v"])
            cv2.circle(img, (round(au), round(av)), round(8 * scale), _CYAN, thick, cv2.LINE_AA)
    for i, line in enumerate(overlay_text(vision, camera, grab_time)):
        org = (round(8 * scale), round((22 + 22 * i) * scale))
        cv2.putText(img, line, org, cv2.FONT_HERSHEY_SIMPLEX, 0.55 * scale, (0, 0, 0),
                    thick + 2, cv2.LINE_AA)
        cv2.putText(img, line, org, cv2.FONT_HERSHEY_SIMPLEX, 0.55 * scale, (255, 255, 255),
                    thick, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def overlay_text(vision: dict[str, Any], camera: str, grab_time: float) -> list[str]:
    """The text lines drawn on a view."""
    stamp = time.strftime("%H:%M:%S", time.localtime(grab_time))
    lines = [f"{camera} | {vision.get('step', '')} | grabbed {stamp}"
             f".{int((grab_time % 1) * 10)}"]
    kind = vision.get("kind")
    if kind == "die":
        score = vision.get("score")
        lines.append(f"die {vision.get('die_id')}  u {vision['u']:.2f} v {vision['v']:.2f} px  "
                     f"angle {vision['angle']:.3f} deg"
                     + ("" if score is None else f"  score {score:.3f}"))
    elif kind == "cross":
        lines.append(f"cross {vision.get('site_id')}  u {vision['u']:.2f} v {vision['v']:.2f} "
                     f"px  angle {vision['angle']:.3f} deg")
    elif kind == "placed":
        pp = vision["post_place"]
        lines.append(f"placed {vision.get('die_id')} on {vision.get('site_id')}: dx "
                     f"{pp['dx_um']:.2f} um dy {pp['dy_um']:.2f} um dtheta "
                     f"{pp['dtheta_deg']:.3f} deg")
    elif kind == "nozzle":
        nz = vision["nozzle"]
        lines.append(f"on nozzle {vision.get('die_id')}: dx {nz['dx_um']:.1f} um dy "
                     f"{nz['dy_um']:.1f} um dtheta {nz['dtheta_deg']:.3f} deg")
    elif vision.get("status"):
        lines.append(str(vision["status"]))
    return lines
