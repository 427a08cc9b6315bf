"""Nominal station geometry: the [geometry] table of station.toml, with the default machine.

These are design values (drawings, datasheets), never measurements: the calibration routine
measures the real ones. Lengths are mm in the machine frame (x right, y away from the operator,
z up, 0 = nozzle fully up), angles degrees CCW seen from above, pixel sizes um/px.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

#: allowed values of the ``*_image_y_axis`` keys: the machine direction of image y (down)
IMAGE_Y_AXES = ("+y", "-y")


class GeometryConfigError(ValueError):
    """A [geometry] value is unknown, of the wrong type or out of range; the message starts
    with the dotted key (``geometry.top_pixel_um: ...``)."""


@dataclass(frozen=True)
class NominalGeometry:
    """Nominal (design) geometry of one station; defaults are the standard machine."""

    # top (down-looking) camera, on the head
    top_camera_offset: tuple[float, float] = (-40.0, 0.0)  # camera axis - nozzle axis, mm
    top_pixel_um: float = 5.0
    top_image_size: tuple[int, int] = (800, 800)  # (width, height) px
    top_rotation_deg: float = 0.0  # machine angle of the image x axis
    top_image_y_axis: str = "-y"  # image y (down) runs along machine -y
    # bottom (up-looking) camera, fixed
    bottom_camera_xy: tuple[float, float] = (150.0, 20.0)  # optical axis, mm
    bottom_pixel_um: float = 5.0
    bottom_image_size: tuple[int, int] = (640, 640)
    bottom_rotation_deg: float = 0.0
    bottom_image_y_axis: str = "+y"  # looking up, the image is mirrored
    # marks
    fiducial_xy: tuple[float, float] = (20.0, 20.0)  # machine fiducial cross on the bed
    reticle_xy: tuple[float, float] = (150.0, 20.0)  # cross on the bottom camera window
    nozzle_tip_diameter_mm: float = 0.4
    # z heights, mm (0 = fully up)
    z_safe: float = -1.0  # XY motion allowed at or above this
    z_travel: float = 0.0  # height used for XY moves
    z_pick: float = -8.0
    z_place: float = -8.0
    z_tip_view: float = 0.0  # nozzle height when the bottom camera looks at the tip

    @property
    def top_pixel_mm(self) -> float:
        """Top camera pixel size, mm/px."""
        return self.top_pixel_um / 1000.0

    @property
    def bottom_pixel_mm(self) -> float:
        """Bottom camera pixel size, mm/px."""
        return self.bottom_pixel_um / 1000.0

    @classmethod
    def from_mapping(
        cls, d: Mapping[str, Any] | None, section: str = "geometry"
    ) -> NominalGeometry:
        """Build from the [geometry] table; missing keys keep their defaults.

        Raises :class:`GeometryConfigError` naming ``<section>.<key>`` for an unknown key, a
        wrong type or a value out of range.
        """
        if d is None:
            return cls()
        if not isinstance(d, Mapping):
            raise GeometryConfigError(f"{section}: must be a table, got {type(d).__name__}")
        known = {f.name: f for f in fields(cls)}
        values: dict[str, Any] = {}
        for key, raw in d.items():
            where = f"{section}.{key}"
            if key not in known:
                raise GeometryConfigError(
                    f"{where}: unknown key (known: {', '.join(sorted(known))})"
                )
            default = getattr(cls(), key)
            if isinstance(default, str):
                if raw not in IMAGE_Y_AXES:
                    raise GeometryConfigError(
                        f"{where}: must be one of {IMAGE_Y_AXES}, got {raw!r}"
                    )
                values[key] = raw
            elif isinstance(default, tuple):
                values[key] = _pair(raw, where, integer=isinstance(default[0], int))
            else:
                values[key] = _number(raw, where)
        geometry = cls(**values)
        geometry._check(section)
        return geometry

    def _check(self, section: str) -> None:
        for key in ("top_pixel_um", "bottom_pixel_um", "nozzle_tip_diameter_mm"):
            if getattr(self, key) <= 0:
                raise GeometryConfigError(f"{section}.{key}: must be > 0, got {getattr(self, key)}")
        for key in ("top_image_size", "bottom_image_size"):
            w, h = getattr(self, key)
            if w < 16 or h < 16:
                raise GeometryConfigError(f"{section}.{key}: must be at least 16 x 16 px")
        for key in ("z_safe", "z_travel", "z_pick", "z_place", "z_tip_view"):
            if getattr(self, key) > 0.5:
                raise GeometryConfigError(
                    f"{section}.{key}: z heights are <= 0 (0 = fully up), got {getattr(self, key)}"
                )
        for key in ("z_travel", "z_tip_view"):
            if getattr(self, key) < self.z_safe:
                raise GeometryConfigError(
                    f"{section}.{key}: must be at or above z_safe ({self.z_safe}), "
                    f"got {getattr(self, key)}"
                )

    def to_mapping(self) -> dict[str, Any]:
        """The [geometry] table that :meth:`from_mapping` reads back to an equal object."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out


def _number(raw: Any, where: str) -> float:
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise GeometryConfigError(f"{where}: must be a number, got {raw!r}")
    value = float(raw)
    if not math.isfinite(value):
        raise GeometryConfigError(f"{where}: must be finite, got {raw!r}")
    return value


def _pair(raw: Any, where: str, integer: bool) -> tuple[Any, Any]:
    if isinstance(raw, str | bytes) or not isinstance(raw, list | tuple) or len(raw) != 2:
        raise GeometryConfigError(f"{where}: must be a pair [a, b], got {raw!r}")
    if integer:
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in raw):
            raise GeometryConfigError(f"{where}: must be two integers, got {raw!r}")
        return int(raw[0]), int(raw[1])
    return _number(raw[0], where), _number(raw[1], where)
