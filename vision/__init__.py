"""chipcell vision: pure functions and small classes on numpy arrays.

Conventions (shared by every module here):

* pixel (0, 0)'s centre is (0.0, 0.0); x to the right, y down;
* image angles are degrees, counter-clockwise on screen positive (as ``cv2.getRotationMatrix2D``),
  reported in (-180, 180];
* images are 2-D ``uint8`` arrays unless a docstring says otherwise.

Bad input raises :class:`vision.VisionInputError`, a ``ValueError`` subclass.

Sub-pixel measurement API (issue 3, issue 12):

* ``refine_edge_points(image, points, method="zernike7", *, blur_model=True,
  support="contour")``: (N, 2) pixel edge points -> (N, 2) sub-pixel edge points (improved
  7x7 Zernike, re-centred, then a blur-aware step fit: on a band up to 24 px along the
  point's own contour, :mod:`vision.edge_contour`, weighted by a textured surface's
  estimated covariance, :mod:`vision.edge_texture`, or with ``support="point"`` on the pixels
  within 4 px, :mod:`vision.edge_fit`; where that step does not fit the pixels, as on a
  photographed edge, the Gaussian-smoothed gradient's peak, traced along the edge,
  :mod:`vision.edge_gradient`;
  or ``"ghosal5"``).
* ``refine_intersections(image, points, *, reach=40)``: (N, 2) points within ~2 px of
  L-corners or X-junctions -> (N, 2) sub-pixel apexes (both edge lines fitted at once as a
  blurred wedge over the arms' visible length, weighted by a textured surface's estimated
  covariance; :mod:`vision.intersections`).
* ``harris_corners(image, threshold=0.05)``: pixel-level corners, strongest first.
* ``measure_component(image, reference, method="register")``: ``ComponentPose(dx, dy,
  angle)`` of the component against its reference image.
* ``locate_cross(image, *, polarity="either")``: ``CrossMark(x, y, angle, score)`` or None;
  ``CrossModel.from_template(image).find(image)`` for a taught mark.
* ``LIGHT.from_template(template).find(image, max_matches=n)``: chip (or any taught mark)
  poses; one edge extraction and one voting pass serve all ``n`` instances.

Shading correction:

* ``FlatField.from_frames(frames, dark_frames=None, *, order=None)``: a camera's relative
  gain per pixel (vignetting and PRNU) from frames of a uniform target, or a smooth
  polynomial of degree ``order``; ``.correct(image)`` -> ``(image - dark) / gain``, float64;
  ``.correct_mono8(frame)`` the same rounded back to uint8 (:mod:`vision.flat_field`).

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
    "CrossModel": "vision.cross",
    "locate_cross": "vision.cross",
    "refine_intersections": "vision.intersections",
    # shading correction
    "FlatField": "vision.flat_field",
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
