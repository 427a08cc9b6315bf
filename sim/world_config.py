"""Typed, checked configuration of the simulated world (``[world]`` table of the sim config).

Lengths are mm in the machine frame, angles degrees (CCW seen from above), times machine
seconds, pressures kPa below ambient, grey levels 0..255. Every key has a default; unknown keys
are rejected. The tables are declarative models (:class:`drivers.config_model.ConfigModel`);
errors are :class:`sim.config_errors.SimConfigError` with a message starting with the dotted
key, e.g. ``world.wafer.pitch: must be > 0, got 0``.

Imperfections (``[world.imperfections]``) each take one of:

- a number: that exact value;
- ``{sigma = s}`` (optionally ``mean = m``): drawn from a normal distribution by the seed;
- ``{min = a, max = b}``: drawn uniformly by the seed.

``enabled = false`` makes the machine perfect (every imperfection 0) whatever the entries say.

The time-varying and handling error models have tables of their own, each off unless
``enabled``: ``[world.thermal]`` (:mod:`sim.physics.thermal`), ``[world.pick]`` and
``[world.place]`` (:mod:`sim.physics.slip`), ``[world.tape]`` (:mod:`sim.physics.tape`),
``[world.optics]`` (:mod:`sim.physics.optics`); ``[world.magazine]`` (:mod:`sim.magazine`)
holds the wafers.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Any

from pydantic import BeforeValidator, Field, model_validator

from drivers.config_model import (
    ConfigModel,
    FieldError,
    FloatPair,
    NonEmptyStr,
    keyed,
    validate,
)
from sim.config_errors import SimConfigError
from sim.magazine import MagazineConfig
from sim.physics.optics import OpticsConfig
from sim.physics.slip import PickConfig, PlaceConfig
from sim.physics.tape import TapeConfig
from sim.physics.thermal import ThermalConfig

Point = tuple[float, float]
Positive = Annotated[float, Field(gt=0)]
NonNegative = Annotated[float, Field(ge=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]
Pixels = Annotated[int, Field(ge=16, le=4096)]
Level = Annotated[int, Field(ge=0, le=255)]


class ImperfectionSpec(ConfigModel):
    """How one imperfection is chosen: an exact ``value``, or a seeded draw."""

    value: float | None = None
    mean: float = 0.0
    sigma: float = 0.0
    low: float | None = None
    high: float | None = None

    def to_dict(self) -> float | dict[str, float]:
        if self.value is not None:
            return self.value
        if self.low is not None and self.high is not None:
            return {"min": self.low, "max": self.high}
        return {"mean": self.mean, "sigma": self.sigma}


class _Normal(ConfigModel):
    sigma: NonNegative
    mean: float = 0.0


class _Uniform(ConfigModel):
    min: float
    max: float

    @model_validator(mode="after")
    def _ordered(self) -> _Uniform:
        if not self.min <= self.max:
            raise FieldError("max", f"must be >= min ({self.min:g}), got {self.max:g}")
        return self


class _Exact(ConfigModel):
    value: float


def _spec(value: Any) -> Any:
    """The TOML forms of an imperfection -> :class:`ImperfectionSpec`."""
    if isinstance(value, ImperfectionSpec):
        return value
    if isinstance(value, int | float) and not isinstance(value, bool):
        exact = validate(_Exact, {"value": value}, error=lambda k, m: FieldError("", m))
        return ImperfectionSpec(value=exact.value)
    if isinstance(value, Mapping):
        if "sigma" in value:
            normal = validate(_Normal, value, error=FieldError)
            return ImperfectionSpec(mean=normal.mean, sigma=normal.sigma)
        if "min" in value or "max" in value:
            if "min" not in value or "max" not in value:
                raise FieldError("", "a uniform draw needs both min and max")
            uniform = validate(_Uniform, value, error=FieldError)
            return ImperfectionSpec(low=uniform.min, high=uniform.max)
    raise FieldError("", "must be a number, {sigma = s} or {min = a, max = b}")


Spec = Annotated[ImperfectionSpec, BeforeValidator(_spec)]


def _sigma(s: float) -> ImperfectionSpec:
    return ImperfectionSpec(sigma=s)


def _uniform(lo: float, hi: float) -> ImperfectionSpec:
    return ImperfectionSpec(low=lo, high=hi)


class WaferConfig(ConfigModel):
    """Grid of dies; die (0, 0) nominal centre at ``origin``, rows go -y, cols go +x."""

    id: NonEmptyStr = "W1"
    rows: Annotated[int, Field(ge=1, le=99)] = 8
    cols: Annotated[int, Field(ge=1, le=99)] = 8
    origin: FloatPair = (60.0, 140.0)
    pitch: Positive = 1.2
    die_size: Positive = 0.9
    offset_sigma: NonNegative = 0.020
    angle_sigma: NonNegative = 1.0
    bad_fraction: Fraction = 0.05
    missing_fraction: Fraction = 0.03

    @model_validator(mode="after")
    def _fits(self) -> WaferConfig:
        if not self.die_size < self.pitch:
            raise FieldError("die_size", f"must be < pitch ({self.pitch:g}), got "
                                         f"{self.die_size:g}")
        return self


class SubstrateConfig(ConfigModel):
    """Strips of rows x cols sites; site (0, 0) nominal at ``origin``, rows -y, cols +x."""

    rows: Annotated[int, Field(ge=1)] = 2
    cols: Annotated[int, Field(ge=1)] = 6
    pitch: Positive = 4.0
    origin: FloatPair = (200.0, 120.0)
    site_offset_sigma: NonNegative = 0.030
    site_angle_sigma: NonNegative = 0.5
    strip_offset_sigma: NonNegative = 0.050
    strip_angle_sigma: NonNegative = 0.02
    cross_arm: Positive = 0.6
    cross_width: Positive = 0.06
    margin: NonNegative = 2.0
    index_time: Positive = 1.5
    site_capture: Positive = 0.5

    @model_validator(mode="after")
    def _fits(self) -> SubstrateConfig:
        if self.rows * self.cols > 99:
            raise FieldError("cols", f"rows * cols must be <= 99, got {self.rows * self.cols}")
        if not self.cross_arm < self.pitch:
            raise FieldError("cross_arm", f"must be < pitch ({self.pitch:g}), got "
                                          f"{self.cross_arm:g}")
        if not self.cross_width < self.cross_arm:
            raise FieldError("cross_width", f"must be < cross_arm ({self.cross_arm:g}), got "
                                            f"{self.cross_width:g}")
        return self


class NozzleConfig(ConfigModel):
    """Heights (z, mm, 0 = up), capture radius and tip/body diameters (mm)."""

    pick_z: float = -8.0
    place_z: float = -8.0
    z_tolerance: Positive = 0.1
    safe_z: float = -1.0
    capture_radius: Positive = 0.15
    tip_diameter: Positive = 0.4
    body_diameter: Positive = 1.2

    @model_validator(mode="after")
    def _fits(self) -> NozzleConfig:
        if not self.body_diameter > self.tip_diameter:
            raise FieldError("body_diameter", f"must be > tip_diameter ({self.tip_diameter:g})"
                                              f", got {self.body_diameter:g}")
        for key in ("pick_z", "place_z"):
            if not getattr(self, key) < self.safe_z:
                raise FieldError(key, f"must be below safe_z ({self.safe_z:g}), got "
                                      f"{getattr(self, key):g}")
        return self


class VacuumConfig(ConfigModel):
    """Nozzle vacuum sensor model (kPa below ambient) and its first-order time constant (s)."""

    supply_kpa: NonNegative = 80.0
    sealed_kpa: NonNegative = 60.0
    open_kpa: NonNegative = 15.0
    noise_kpa: NonNegative = 0.3
    hold_kpa: NonNegative = 30.0
    time_constant: Positive = 0.02

    @model_validator(mode="after")
    def _ordered(self) -> VacuumConfig:
        if not self.open_kpa < self.sealed_kpa:
            raise FieldError("open_kpa", f"must be < sealed_kpa ({self.sealed_kpa:g}), got "
                                         f"{self.open_kpa:g}")
        if not self.hold_kpa <= self.sealed_kpa:
            raise FieldError("hold_kpa", f"must be <= sealed_kpa ({self.sealed_kpa:g}), got "
                                         f"{self.hold_kpa:g}")
        return self


class CameraConfig(ConfigModel):
    """Nominal camera: size (px), pixel size (mm/px), exposure (s), blur (px), noise (grey);
    ``supersample``: coverage grid per pixel side on which the optical blur is applied before
    the pixels integrate it (1: blur after sampling, see :func:`sim.render.finish`)."""

    width: Pixels = 800
    height: Pixels = 800
    pixel_size: Positive = 0.005
    exposure: Annotated[float, Field(gt=0, le=1)] = 0.002
    blur_sigma: Annotated[float, Field(ge=0, le=20)] = 0.6
    noise_sigma: NonNegative = 1.5
    gain: Positive = 1.0
    supersample: Annotated[int, Field(ge=1, le=4)] = 2


class TopCameraConfig(CameraConfig):
    """Down-looking camera on the head; ``offset`` = nominal camera axis - nozzle axis (mm)."""

    offset: FloatPair = (-40.0, 0.0)


class BottomCameraConfig(CameraConfig):
    """Up-looking camera fixed at ``position`` (mm), image mirrored."""

    width: Pixels = 640
    height: Pixels = 640
    position: FloatPair = (150.0, 20.0)


class MarksConfig(ConfigModel):
    """Machine fiducial cross and the bottom camera's reticle cross (arm length, width, mm);
    a uniform white tile on the bed (centre, side, mm) for the top camera's flat field."""

    fiducial: FloatPair = (20.0, 20.0)
    fiducial_arm: Positive = 1.0
    fiducial_width: Positive = 0.1
    reticle_arm: Positive = 0.6
    reticle_width: Positive = 0.04
    window_diameter: Positive = 5.0
    white_tile: FloatPair = (40.0, 20.0)
    white_tile_size: Positive = 10.0

    @model_validator(mode="after")
    def _fits(self) -> MarksConfig:
        if not self.fiducial_width < self.fiducial_arm:
            raise FieldError("fiducial_width", f"must be < fiducial_arm ({self.fiducial_arm:g})"
                                               f", got {self.fiducial_width:g}")
        if not self.reticle_width < self.reticle_arm:
            raise FieldError("reticle_width", f"must be < reticle_arm ({self.reticle_arm:g}), "
                                              f"got {self.reticle_width:g}")
        if not self.window_diameter > self.reticle_arm:
            raise FieldError("window_diameter", f"must be > reticle_arm ({self.reticle_arm:g})"
                                                f", got {self.window_diameter:g}")
        return self


class LightsConfig(ConfigModel):
    """Power-on light levels (0..255) of the top and bottom ring lights."""

    top: Level = 200
    bottom: Level = 200


class ImperfectionsConfig(ConfigModel):
    """Seeded machine imperfections (see the module docstring for the forms)."""

    enabled: bool = True
    top_rotation: Spec = _sigma(0.5)
    top_scale_x: Spec = _sigma(0.003)
    top_scale_y: Spec = _sigma(0.003)
    top_k1: Spec = _sigma(0.001)
    bottom_rotation: Spec = _sigma(0.5)
    bottom_scale_x: Spec = _sigma(0.003)
    bottom_scale_y: Spec = _sigma(0.003)
    bottom_k1: Spec = _sigma(0.001)
    gantry_skew: Spec = _sigma(0.01)
    camera_offset_x: Spec = _sigma(0.07)
    camera_offset_y: Spec = _sigma(0.07)
    runout_radius: Spec = _uniform(0.002, 0.008)
    runout_phase: Spec = _uniform(0.0, 360.0)

    @model_validator(mode="after")
    def _in_range(self) -> ImperfectionsConfig:
        radius = self.runout_radius
        if radius.value is not None and radius.value < 0:
            raise FieldError("runout_radius", f"must be >= 0, got {radius.value:g}")
        if radius.low is not None and radius.low < 0:
            raise FieldError("runout_radius.min", f"must be >= 0, got {radius.low:g}")
        for name in ("top_scale_x", "top_scale_y", "bottom_scale_x", "bottom_scale_y"):
            spec: ImperfectionSpec = getattr(self, name)
            if spec.value is not None and not abs(spec.value) < 0.2:
                raise FieldError(name, f"must be within +-0.2, got {spec.value:g}")
        return self


IMPERFECTION_DOCS: dict[str, str] = {
    "top_rotation": "top camera rotation, deg CCW from above",
    "top_scale_x": "top camera relative pixel-size error along image x (0.001 = +0.1 %)",
    "top_scale_y": "top camera relative pixel-size error along image y",
    "top_k1": "top camera radial distortion k1 (r normalised by half the image width)",
    "bottom_rotation": "bottom camera rotation, deg CCW from above",
    "bottom_scale_x": "bottom camera relative pixel-size error along image x",
    "bottom_scale_y": "bottom camera relative pixel-size error along image y",
    "bottom_k1": "bottom camera radial distortion k1",
    "gantry_skew": "gantry non-squareness, deg: x_true = x + y * tan(skew)",
    "camera_offset_x": "true minus nominal top-camera offset from the nozzle axis, x (mm)",
    "camera_offset_y": "true minus nominal top-camera offset from the nozzle axis, y (mm)",
    "runout_radius": "nozzle tip distance from the theta axis (mm)",
    "runout_phase": "direction of the tip offset at theta = 0, deg CCW",
}


class WorldConfig(ConfigModel):
    """Everything the world model needs; build with :meth:`from_mapping` or :meth:`default`."""

    wafer: WaferConfig = WaferConfig()
    substrate: SubstrateConfig = SubstrateConfig()
    nozzle: NozzleConfig = NozzleConfig()
    vacuum: VacuumConfig = VacuumConfig()
    top_camera: TopCameraConfig = TopCameraConfig()
    bottom_camera: BottomCameraConfig = BottomCameraConfig()
    marks: MarksConfig = MarksConfig()
    lights: LightsConfig = LightsConfig()
    imperfections: ImperfectionsConfig = ImperfectionsConfig()
    thermal: ThermalConfig = ThermalConfig()
    pick: PickConfig = PickConfig()
    place: PlaceConfig = PlaceConfig()
    tape: TapeConfig = TapeConfig()
    optics: OpticsConfig = OpticsConfig()
    magazine: MagazineConfig = MagazineConfig()

    @classmethod
    def default(cls) -> WorldConfig:
        return cls()

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], prefix: str = "world") -> WorldConfig:
        """Check and convert a mapping (the ``[world]`` table); raises SimConfigError."""
        return validate(cls, d, error=keyed(SimConfigError), prefix=prefix)

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists for points, imperfection specs in their config form)."""
        out: dict[str, Any] = {}
        for name, section in self:
            values: dict[str, Any] = {}
            for key, v in section:
                if isinstance(v, ImperfectionSpec):
                    values[key] = v.to_dict()
                elif isinstance(v, tuple):
                    values[key] = list(v)
                else:
                    values[key] = v
            out[name] = values
        return out
