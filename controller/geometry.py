"""Nominal station geometry: the [geometry] table of station.toml, with the default machine.

These are design values (drawings, datasheets), never measurements: the calibration routine
measures the real ones. Lengths are mm in the machine frame (x right, y away from the operator,
z up, 0 = nozzle fully up), angles degrees CCW seen from above, pixel sizes um/px. Every key is
optional (defaults: the standard machine, below); unknown keys are rejected.

Field bounds hold for every :class:`NominalGeometry`; the height order (``z_travel`` and
``z_tip_view`` at or above ``z_safe``) is a rule of the config file, checked by
:meth:`NominalGeometry.from_mapping`, so code may still build an unsafe geometry on purpose
(e.g. to test the calibration routine's own guard).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, Field, model_validator

from drivers.config_model import ConfigModel, FieldError, FloatPair, IntPair, keyed, validate

#: allowed values of the ``*_image_y_axis`` keys: the machine direction of image y (down)
IMAGE_Y_AXES = ("+y", "-y")
ImageYAxis = Literal["+y", "-y"]


class GeometryConfigError(ValueError):
    """A [geometry] value is unknown, of the wrong type or out of range; the message starts
    with the dotted key (``geometry.top_pixel_um: ...``)."""


def _image_size(value: tuple[int, int]) -> tuple[int, int]:
    if value[0] < 16 or value[1] < 16:
        raise ValueError("must be at least 16 x 16 px")
    return value


def _z_height(value: float) -> float:
    if value > 0.5:
        raise ValueError(f"z heights are <= 0 (0 = fully up), got {value:g}")
    return value


ImageSize = Annotated[IntPair, AfterValidator(_image_size)]
ZHeight = Annotated[float, AfterValidator(_z_height)]
Positive = Annotated[float, Field(gt=0)]


class NominalGeometry(ConfigModel):
    """Nominal (design) geometry of one station; defaults are the standard machine."""

    # top (down-looking) camera, on the head
    top_camera_offset: FloatPair = (-40.0, 0.0)  # camera axis - nozzle axis, mm
    top_pixel_um: Positive = 5.0
    top_image_size: ImageSize = (800, 800)  # (width, height) px
    top_rotation_deg: float = 0.0  # machine angle of the image x axis
    top_image_y_axis: ImageYAxis = "-y"  # image y (down) runs along machine -y
    # bottom (up-looking) camera, fixed
    bottom_camera_xy: FloatPair = (150.0, 20.0)  # optical axis, mm
    bottom_pixel_um: Positive = 5.0
    bottom_image_size: ImageSize = (640, 640)
    bottom_rotation_deg: float = 0.0
    bottom_image_y_axis: ImageYAxis = "+y"  # looking up, the image is mirrored
    # marks
    fiducial_xy: FloatPair = (20.0, 20.0)  # machine fiducial cross on the bed
    reticle_xy: FloatPair = (150.0, 20.0)  # cross on the bottom camera window
    nozzle_tip_diameter_mm: Positive = 0.4
    # z heights, mm (0 = fully up)
    z_safe: ZHeight = -1.0  # XY motion allowed at or above this
    z_travel: ZHeight = 0.0  # height used for XY moves
    z_pick: ZHeight = -8.0
    z_place: ZHeight = -8.0
    z_tip_view: ZHeight = 0.0  # nozzle height when the bottom camera looks at the tip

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
        table = validate(_GeometryTable, d, error=keyed(GeometryConfigError), prefix=section)
        return cls(**{name: getattr(table, name) for name in cls.model_fields})

    def to_mapping(self) -> dict[str, Any]:
        """The [geometry] table that :meth:`from_mapping` reads back to an equal object."""
        return {name: list(v) if isinstance(v, tuple) else v for name, v in self}


class _GeometryTable(NominalGeometry):
    """The [geometry] table: the fields plus the height order a config must keep."""

    @model_validator(mode="after")
    def _heights_ordered(self) -> _GeometryTable:
        for key in ("z_travel", "z_tip_view"):
            if getattr(self, key) < self.z_safe:
                raise FieldError(key, f"must be at or above z_safe ({self.z_safe:g}), "
                                      f"got {getattr(self, key):g}")
        return self
