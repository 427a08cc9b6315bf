"""chipcell vision: pure functions and small classes on numpy arrays.

Conventions (shared by every module here):

* pixel (0, 0)'s centre is (0.0, 0.0); x to the right, y down;
* image angles are degrees, counter-clockwise on screen positive (as ``cv2.getRotationMatrix2D``),
  reported in (-180, 180];
* images are 2-D ``uint8`` arrays unless a docstring says otherwise.

Bad input raises :class:`vision.VisionInputError`, a ``ValueError`` subclass.

Public names are loaded lazily, so importing ``vision`` stays cheap and each submodule only
pulls in what it needs.
"""

from __future__ import annotations

import importlib
from typing import Any

from vision.errors import VisionInputError

# public name -> submodule that defines it
_PUBLIC: dict[str, str] = {
    # issue 2: chip locators
    "Match": "vision.match",
    "LIGHT": "vision.light",
    "GHT": "vision.ght",
    # issue 3: sub-pixel edges, corners, component pose, cross marks
    "refine_edge_points": "vision.zernike",
    "harris_corners": "vision.harris",
    "ComponentPose": "vision.component",
    "measure_component": "vision.component",
    "CrossMark": "vision.cross",
    "locate_cross": "vision.cross",
    # calibration fitting (issue 7)
    "PixelToStage": "vision.calibration",
    "fit_pixel_to_stage": "vision.calibration",
    "fit_circle": "vision.calibration",
}

__all__ = ["VisionInputError", *_PUBLIC]


def __getattr__(name: str) -> Any:
    module_name = _PUBLIC.get(name)
    if module_name is None:
        raise AttributeError(f"module 'vision' has no attribute {name!r}")
    value = getattr(importlib.import_module(module_name), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
