"""Optics errors: defocus blur and illumination fall-off (vignetting).

Defocus: a surface ``dz`` mm from a camera's focal plane is blurred by an extra Gaussian of
``blur_px_per_mm * |dz|`` px, added in quadrature to the camera's own blur. The top camera's
focal plane is at the wafer surface (height 0); the substrate lies ``substrate_height`` mm
higher, each wafer in the magazine ``height`` mm off nominal (``sim.magazine``). The
up-looking camera is focused on a die bottom held with the Z reading ``bottom_focus_z``;
a tilted die is also blurred across itself by its height difference, half the die times
``sin(tilt)``.

Vignetting: the image is multiplied by ``1 - falloff * (r / r_corner)^2`` (``r`` from the
image centre, ``r_corner`` half the diagonal), so the corners get ``1 - falloff`` of the
light.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from drivers.config_model import ConfigModel


class OpticsConfig(ConfigModel):
    """``[world.optics]``: off unless ``enabled``."""

    enabled: bool = False
    blur_px_per_mm: Annotated[float, Field(ge=0, le=100)] = 0.0
    substrate_height: Annotated[float, Field(ge=-5, le=5)] = 0.0
    bottom_focus_z: Annotated[float, Field(ge=-20, le=5)] = 0.0
    top_falloff: Annotated[float, Field(ge=0, lt=1)] = 0.0
    bottom_falloff: Annotated[float, Field(ge=0, lt=1)] = 0.0


def defocus_px(config: OpticsConfig, dz: float) -> float:
    """Extra blur sigma (px) for a surface ``dz`` mm out of focus."""
    return config.blur_px_per_mm * abs(dz) if config.enabled else 0.0


def combine_blur(base: float, extra: float) -> float:
    """Two Gaussian blurs applied one after the other (sigmas add in quadrature)."""
    return math.hypot(base, extra) if extra else base


def vignette(shape: tuple[int, int], falloff: float) -> np.ndarray | None:
    """Float32 gain map (h, w) with ``1 - falloff`` in the corners; None for no fall-off."""
    if falloff <= 0.0:
        return None
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    cy, cx = (h - 1) / 2.0, (w - 1) / 2.0
    r2 = ((x - cx) ** 2 + (y - cy) ** 2) / np.float32(cx * cx + cy * cy)
    gain: np.ndarray = (1.0 - np.float32(falloff) * r2).astype(np.float32)
    return gain


def to_dict(config: OpticsConfig) -> dict[str, Any]:
    return {**config.model_dump(),
            "model": "extra blur sigma = blur_px_per_mm * |dz| px (quadrature with the "
                     "camera's blur); gain = 1 - falloff * (r / r_corner)^2"}
