"""What the up-looking camera sees: the nozzle (a dark body with a bright tip disc) and, when
carried, the die's backside, through the camera's true, mirrored model."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim import render, wafer
from sim.optics import CameraModel, densify
from sim.physics.slip import foreshorten
from sim.render_top import EDGE_STEP_PX
from sim.world_config import WorldConfig

SKY_LEVEL = 12.0
NOZZLE_BODY_LEVEL = 70.0
NOZZLE_TIP_LEVEL = 235.0


@dataclass(frozen=True)
class BottomScene:
    """Nozzle tip centre (mm) and, if a die is carried, its centre (mm) and angle (deg);
    the camera's optical axis (mm; None = its configured position) and the die's tilt
    (deg, azimuth deg in the die's own frame; None = flat)."""

    tip: tuple[float, float]
    die: tuple[float, float, float] | None
    camera: tuple[float, float] | None = None
    tilt: tuple[float, float] | None = None


class BottomRenderer:
    """Reflectance images (grey levels at full light, float64) of the up-looking camera."""

    def __init__(self, model: CameraModel, config: WorldConfig) -> None:
        self.model = model
        self._position = np.asarray(config.bottom_camera.position, dtype=np.float64)
        px = max(model.pixel_size_x, model.pixel_size_y)
        step = EDGE_STEP_PX * px
        nozzle = config.nozzle
        self._tip = self._disc(nozzle.tip_diameter / 2.0)
        self._body = self._disc(nozzle.body_diameter / 2.0)
        square = wafer.body_outline(config.wafer.die_size)
        self._die = densify(square, step) if model.k1 != 0.0 else square

    def _disc(self, radius: float) -> np.ndarray:
        radius_px = radius / min(self.model.pixel_size_x, self.model.pixel_size_y)
        n = int(min(max(64, 8 * math.ceil(math.sqrt(radius_px * 25.0))), 1024))
        return wafer.disc(radius, n)

    def render(self, scene: BottomScene, supersample: int = 1) -> np.ndarray:
        """Reflectance image (h, w) of ``scene`` (``supersample`` times finer: see
        :func:`sim.render.compose`)."""
        model = self.model
        shape = (model.height, model.width)
        tip = np.asarray(scene.tip, dtype=np.float64)
        position = self._position if scene.camera is None else np.asarray(scene.camera)
        base: list[render.Ring] = [
            (model.to_pixel(self._body + tip - position), NOZZLE_BODY_LEVEL - SKY_LEVEL),
            (model.to_pixel(self._tip + tip - position),
             NOZZLE_TIP_LEVEL - NOZZLE_BODY_LEVEL),
        ]
        masks: list[render.Ring] = []
        content: list[render.Ring] = []
        if scene.die is not None:
            x, y, angle = scene.die
            outline = self._die
            if scene.tilt is not None:
                # the tilt is about the die's own frame: foreshorten before posing it
                outline = foreshorten(outline, scene.tilt[0], scene.tilt[1])
            ring = render.posed(outline, np.array([[x, y]]), np.array([angle]))
            px = model.to_pixel(ring - position)
            masks.append((px, 1.0))
            content.append((px, wafer.BACK_LEVEL))
        return render.compose(shape, SKY_LEVEL, base, masks, content, supersample)
