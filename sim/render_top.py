"""What the down-looking camera sees: the bed under it, drawn as exact polygons in pixels.

Scene content (machine frame, mm): the bed; the wafer tape with its face-up dies (pattern,
ink dot on bad ones); the substrate strip with a cross per site; dies placed or dropped; the
machine fiducial cross; the up-looking camera's window with its reticle cross; a uniform white
tile (the top camera's flat-field target). Each polygon is
mapped vertex by vertex through the true :class:`~sim.optics.CameraModel` (edges densified
first when there is distortion, so straight edges curve as they do through a real lens).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim import render, wafer
from sim.optics import CameraModel, densify
from sim.render import Ring
from sim.substrate import CROSS_LEVEL, STRIP_LEVEL, cross_outline
from sim.world_config import WorldConfig

BED_LEVEL = 55.0
WINDOW_LEVEL = 22.0
FIDUCIAL_LEVEL = 235.0
RETICLE_LEVEL = 215.0
WHITE_TILE_LEVEL = 200.0
EDGE_STEP_PX = 16.0  # longest straight edge mapped through a distorting lens


@dataclass(frozen=True)
class FaceUpDies:
    """Dies lying face up: centres (N, 2) mm, angles (N,) deg, inked flags (N,), and whether
    each still lies on the wafer tape (N,) (then nothing but tape is under it)."""

    xy: np.ndarray
    angle: np.ndarray
    bad: np.ndarray
    on_tape: np.ndarray

    @classmethod
    def none(cls) -> FaceUpDies:
        return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=bool),
                   np.zeros(0, dtype=bool))


@dataclass(frozen=True)
class TopScene:
    """The bed at one instant: camera axis ``centre`` (mm) and what lies around it."""

    centre: tuple[float, float]
    dies: FaceUpDies
    strip_outline: np.ndarray | None
    cross_xy: np.ndarray
    cross_angle: np.ndarray


class TopRenderer:
    """Reflectance images (grey levels at full light, float64) for one camera model."""

    def __init__(self, model: CameraModel, config: WorldConfig) -> None:
        self.model = model
        self._cfg = config
        px = max(model.pixel_size_x, model.pixel_size_y)
        self._step = EDGE_STEP_PX * px if model.k1 != 0.0 else math.inf
        half = 0.5 * math.hypot(model.width, model.height) * px
        self.view_radius = half * (1.05 + 3.0 * abs(model.k1)) + 0.05
        size = config.wafer.die_size
        self._die_body = self._dense(wafer.body_outline(size))
        self._die_features = [(self._dense(p), level - wafer.BODY_LEVEL)
                              for p, level in wafer.pattern(size)]
        self._ink = self._disc(wafer.ink_radius(size))
        self._die_radius = size / math.sqrt(2.0)
        sub = config.substrate
        self._cross = self._dense(cross_outline(sub.cross_arm, sub.cross_width))
        self._cross_radius = sub.cross_arm / math.sqrt(2.0)
        marks = config.marks
        self._fiducial = self._dense(cross_outline(marks.fiducial_arm, marks.fiducial_width))
        self._reticle = self._dense(cross_outline(marks.reticle_arm, marks.reticle_width))
        self._window = self._disc(marks.window_diameter / 2.0)
        (tx, ty), half = marks.white_tile, marks.white_tile_size / 2.0
        self._white_tile = np.array([[tx - half, ty + half], [tx + half, ty + half],
                                     [tx + half, ty - half], [tx - half, ty - half]])
        w = config.wafer
        margin = 0.75 * w.pitch
        x0, y0 = w.origin
        self._tape = np.array([
            [x0 - margin, y0 + margin], [x0 + (w.cols - 1) * w.pitch + margin, y0 + margin],
            [x0 + (w.cols - 1) * w.pitch + margin, y0 - (w.rows - 1) * w.pitch - margin],
            [x0 - margin, y0 - (w.rows - 1) * w.pitch - margin]])

    def _dense(self, polygon: np.ndarray) -> np.ndarray:
        return densify(polygon, self._step) if math.isfinite(self._step) else polygon

    def _disc(self, radius: float) -> np.ndarray:
        radius_px = radius / min(self.model.pixel_size_x, self.model.pixel_size_y)
        n = int(min(max(64, 8 * math.ceil(math.sqrt(radius_px * 25.0))), 1024))
        return wafer.disc(radius, n)

    def _px(self, pts_mm: np.ndarray, centre: np.ndarray) -> np.ndarray:
        return self.model.to_pixel(pts_mm - centre)

    def _near(self, xy: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
        if len(xy) == 0:
            return np.zeros(0, dtype=bool)
        d = np.hypot(xy[:, 0] - centre[0], xy[:, 1] - centre[1])
        return d <= self.view_radius + radius

    def _region(self, outline: np.ndarray, centre: np.ndarray) -> np.ndarray | None:
        r = self.view_radius
        clipped = render.clip_to_box(outline, (centre[0] - r, centre[1] - r),
                                     (centre[0] + r, centre[1] + r))
        if clipped is None:
            return None
        return self._px(self._dense(clipped), centre)

    def render(self, scene: TopScene, supersample: int = 1) -> np.ndarray:
        """Reflectance image (h, w) of ``scene`` (``supersample`` times finer: see
        :func:`sim.render.compose`)."""
        model, cfg = self.model, self._cfg
        shape = (model.height, model.width)
        centre = np.asarray(scene.centre, dtype=np.float64)
        base: list[render.Ring] = []
        tape = self._region(self._tape, centre)
        if tape is not None:
            base.append((tape, wafer.TAPE_LEVEL - BED_LEVEL))
        if scene.strip_outline is not None:
            strip = self._region(scene.strip_outline, centre)
            if strip is not None:
                base.append((strip, STRIP_LEVEL - BED_LEVEL))
            near = self._near(scene.cross_xy, centre, self._cross_radius)
            if near.any():
                rings = render.posed(self._cross, scene.cross_xy[near], scene.cross_angle[near])
                base.append((self._px(rings, centre), CROSS_LEVEL - STRIP_LEVEL))
        tile = self._region(self._white_tile, centre)
        if tile is not None:
            base.append((tile, WHITE_TILE_LEVEL - BED_LEVEL))
        marks = cfg.marks
        fid = np.array([marks.fiducial])
        if self._near(fid, centre, marks.fiducial_arm)[0]:
            base.append((self._px(self._fiducial + fid, centre), FIDUCIAL_LEVEL - BED_LEVEL))
        ret = np.array([cfg.bottom_camera.position])
        if self._near(ret, centre, marks.window_diameter / 2.0)[0]:
            base.append((self._px(self._window + ret, centre), WINDOW_LEVEL - BED_LEVEL))
            base.append((self._px(self._reticle + ret, centre), RETICLE_LEVEL - WINDOW_LEVEL))
        masks: list[render.Ring] = []
        content: list[render.Ring] = []
        dies = scene.dies
        near = self._near(dies.xy, centre, self._die_radius)
        # dies on the uniform tape add their level difference; others hide what is below
        self._dies(dies, near & dies.on_tape, centre, base, wafer.BODY_LEVEL - wafer.TAPE_LEVEL)
        if self._dies(dies, near & ~dies.on_tape, centre, content, wafer.BODY_LEVEL):
            masks.append((content[0][0], 1.0))
        return render.compose(shape, BED_LEVEL, base, masks, content, supersample)

    def _dies(self, dies: FaceUpDies, which: np.ndarray, centre: np.ndarray,
              out: list[Ring], body_weight: float) -> bool:
        """Append the rings of the selected dies (body first) to ``out``; False if none."""
        if not which.any():
            return False
        xy, angle, bad = dies.xy[which], dies.angle[which], dies.bad[which]
        out.append((self._px(render.posed(self._die_body, xy, angle), centre), body_weight))
        for template, weight in self._die_features:
            out.append((self._px(render.posed(template, xy, angle), centre), weight))
        if bad.any():
            ink = render.posed(self._ink, xy[bad], angle[bad])
            out.append((self._px(ink, centre), wafer.INK_LEVEL - wafer.BODY_LEVEL))
        return True
