"""Typed, checked configuration of the simulated world (``[world]`` table of the sim config).

Lengths are mm in the machine frame, angles degrees (CCW seen from above), times machine
seconds, pressures kPa below ambient, grey levels 0..255. Every key has a default; unknown keys
are rejected. Errors are :class:`sim.config_errors.SimConfigError` with a message starting with
the dotted key, e.g. ``world.wafer.pitch: must be > 0``.

Imperfections (``[world.imperfections]``) each take one of:

- a number: that exact value;
- ``{sigma = s}`` (optionally ``mean = m``): drawn from a normal distribution by the seed;
- ``{min = a, max = b}``: drawn uniformly by the seed.

``enabled = false`` makes the machine perfect (every imperfection 0) whatever the entries say.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from sim.config_errors import SimConfigError

Point = tuple[float, float]


@dataclass(frozen=True)
class ImperfectionSpec:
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


def _sigma(s: float) -> ImperfectionSpec:
    return ImperfectionSpec(sigma=s)


def _uniform(lo: float, hi: float) -> ImperfectionSpec:
    return ImperfectionSpec(low=lo, high=hi)


@dataclass(frozen=True)
class WaferConfig:
    """Grid of dies; die (0, 0) nominal centre at ``origin``, rows go -y, cols go +x."""

    id: str = "W1"
    rows: int = 8
    cols: int = 8
    origin: Point = (60.0, 140.0)
    pitch: float = 1.2
    die_size: float = 0.9
    offset_sigma: float = 0.020
    angle_sigma: float = 1.0
    bad_fraction: float = 0.05
    missing_fraction: float = 0.03


@dataclass(frozen=True)
class SubstrateConfig:
    """Strips of rows x cols sites; site (0, 0) nominal at ``origin``, rows -y, cols +x."""

    rows: int = 2
    cols: int = 6
    pitch: float = 4.0
    origin: Point = (200.0, 120.0)
    site_offset_sigma: float = 0.030
    site_angle_sigma: float = 0.5
    strip_offset_sigma: float = 0.050
    strip_angle_sigma: float = 0.02
    cross_arm: float = 0.6
    cross_width: float = 0.06
    margin: float = 2.0
    index_time: float = 1.5
    site_capture: float = 0.5


@dataclass(frozen=True)
class NozzleConfig:
    """Heights (z, mm, 0 = up), capture radius and tip/body diameters (mm)."""

    pick_z: float = -8.0
    place_z: float = -8.0
    z_tolerance: float = 0.1
    safe_z: float = -1.0
    capture_radius: float = 0.15
    tip_diameter: float = 0.4
    body_diameter: float = 1.2


@dataclass(frozen=True)
class VacuumConfig:
    """Nozzle vacuum sensor model (kPa below ambient) and its first-order time constant (s)."""

    supply_kpa: float = 80.0
    sealed_kpa: float = 60.0
    open_kpa: float = 15.0
    noise_kpa: float = 0.3
    hold_kpa: float = 30.0
    time_constant: float = 0.02


@dataclass(frozen=True)
class CameraConfig:
    """Nominal camera: size (px), pixel size (mm/px), exposure (s), blur (px), noise (grey)."""

    width: int = 800
    height: int = 800
    pixel_size: float = 0.005
    exposure: float = 0.002
    blur_sigma: float = 0.6
    noise_sigma: float = 1.5
    gain: float = 1.0


@dataclass(frozen=True)
class TopCameraConfig(CameraConfig):
    """Down-looking camera on the head; ``offset`` = nominal camera axis - nozzle axis (mm)."""

    offset: Point = (-40.0, 0.0)


@dataclass(frozen=True)
class BottomCameraConfig(CameraConfig):
    """Up-looking camera fixed at ``position`` (mm), image mirrored."""

    width: int = 640
    height: int = 640
    position: Point = (150.0, 20.0)


@dataclass(frozen=True)
class MarksConfig:
    """Machine fiducial cross and the bottom camera's reticle cross (arm length, width, mm)."""

    fiducial: Point = (20.0, 20.0)
    fiducial_arm: float = 1.0
    fiducial_width: float = 0.1
    reticle_arm: float = 0.6
    reticle_width: float = 0.04
    window_diameter: float = 5.0


@dataclass(frozen=True)
class LightsConfig:
    """Power-on light levels (0..255) of the top and bottom ring lights."""

    top: int = 200
    bottom: int = 200


@dataclass(frozen=True)
class ImperfectionsConfig:
    """Seeded machine imperfections (see the module docstring for the forms)."""

    enabled: bool = True
    top_rotation: ImperfectionSpec = field(default_factory=lambda: _sigma(0.5))
    top_scale_x: ImperfectionSpec = field(default_factory=lambda: _sigma(0.003))
    top_scale_y: ImperfectionSpec = field(default_factory=lambda: _sigma(0.003))
    top_k1: ImperfectionSpec = field(default_factory=lambda: _sigma(0.001))
    bottom_rotation: ImperfectionSpec = field(default_factory=lambda: _sigma(0.5))
    bottom_scale_x: ImperfectionSpec = field(default_factory=lambda: _sigma(0.003))
    bottom_scale_y: ImperfectionSpec = field(default_factory=lambda: _sigma(0.003))
    bottom_k1: ImperfectionSpec = field(default_factory=lambda: _sigma(0.001))
    gantry_skew: ImperfectionSpec = field(default_factory=lambda: _sigma(0.01))
    camera_offset_x: ImperfectionSpec = field(default_factory=lambda: _sigma(0.07))
    camera_offset_y: ImperfectionSpec = field(default_factory=lambda: _sigma(0.07))
    runout_radius: ImperfectionSpec = field(default_factory=lambda: _uniform(0.002, 0.008))
    runout_phase: ImperfectionSpec = field(default_factory=lambda: _uniform(0.0, 360.0))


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


@dataclass(frozen=True)
class WorldConfig:
    """Everything the world model needs; build with :meth:`from_mapping` or :meth:`default`."""

    wafer: WaferConfig = field(default_factory=WaferConfig)
    substrate: SubstrateConfig = field(default_factory=SubstrateConfig)
    nozzle: NozzleConfig = field(default_factory=NozzleConfig)
    vacuum: VacuumConfig = field(default_factory=VacuumConfig)
    top_camera: TopCameraConfig = field(default_factory=TopCameraConfig)
    bottom_camera: BottomCameraConfig = field(default_factory=BottomCameraConfig)
    marks: MarksConfig = field(default_factory=MarksConfig)
    lights: LightsConfig = field(default_factory=LightsConfig)
    imperfections: ImperfectionsConfig = field(default_factory=ImperfectionsConfig)

    @classmethod
    def default(cls) -> WorldConfig:
        return cls()

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], prefix: str = "world") -> WorldConfig:
        """Check and convert a mapping (the ``[world]`` table); raises SimConfigError."""
        if not isinstance(d, Mapping):
            raise SimConfigError(f"{prefix}: must be a table")
        sections: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            sub = d.get(f.name, {})
            key = f"{prefix}.{f.name}"
            if not isinstance(sub, Mapping):
                raise SimConfigError(f"{key}: must be a table")
            default = getattr(WorldConfig(), f.name)
            sections[f.name] = _section(type(default), sub, key)
        _reject_unknown(d, {f.name for f in dataclasses.fields(cls)}, prefix)
        config = cls(**sections)
        _check(config, prefix)
        return config

    def to_dict(self) -> dict[str, Any]:
        """Plain data (lists for points, imperfection specs in their config form)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            section = getattr(self, f.name)
            values: dict[str, Any] = {}
            for sf in dataclasses.fields(section):
                v = getattr(section, sf.name)
                if isinstance(v, ImperfectionSpec):
                    values[sf.name] = v.to_dict()
                elif isinstance(v, tuple):
                    values[sf.name] = list(v)
                else:
                    values[sf.name] = v
            out[f.name] = values
        return out


def _reject_unknown(d: Mapping[str, Any], known: set[str], prefix: str) -> None:
    for key in d:
        if key not in known:
            raise SimConfigError(
                f"{prefix}.{key}: unknown key (known: {', '.join(sorted(known))})"
            )


def _section(kind: type, d: Mapping[str, Any], prefix: str) -> Any:
    defaults = kind()
    values: dict[str, Any] = {}
    names = {f.name for f in dataclasses.fields(kind)}
    _reject_unknown(d, names, prefix)
    for f in dataclasses.fields(kind):
        if f.name not in d:
            continue
        key = f"{prefix}.{f.name}"
        values[f.name] = _convert(getattr(defaults, f.name), d[f.name], key)
    return dataclasses.replace(defaults, **values)


def _convert(default: Any, value: Any, key: str) -> Any:
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise SimConfigError(f"{key}: must be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise SimConfigError(f"{key}: must be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        return _number(value, key)
    if isinstance(default, str):
        if not isinstance(value, str) or not value:
            raise SimConfigError(f"{key}: must be a non-empty string, got {value!r}")
        return value
    if isinstance(default, tuple):
        if not isinstance(value, list | tuple) or len(value) != 2:
            raise SimConfigError(f"{key}: must be a pair [x, y] in mm, got {value!r}")
        return (_number(value[0], f"{key}[0]"), _number(value[1], f"{key}[1]"))
    if isinstance(default, ImperfectionSpec):
        return _imperfection(value, key)
    raise SimConfigError(f"{key}: unsupported value {value!r}")  # pragma: no cover


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise SimConfigError(f"{key}: must be a number, got {value!r}")
    number = float(value)
    if number != number or number in (float("inf"), float("-inf")):
        raise SimConfigError(f"{key}: must be finite, got {value!r}")
    return number


def _imperfection(value: Any, key: str) -> ImperfectionSpec:
    if not isinstance(value, Mapping):
        return ImperfectionSpec(value=_number(value, key))
    if "sigma" in value:
        _reject_unknown(value, {"sigma", "mean"}, key)
        sigma = _number(value["sigma"], f"{key}.sigma")
        if sigma < 0:
            raise SimConfigError(f"{key}.sigma: must be >= 0, got {sigma}")
        return ImperfectionSpec(mean=_number(value.get("mean", 0.0), f"{key}.mean"), sigma=sigma)
    if "min" in value or "max" in value:
        _reject_unknown(value, {"min", "max"}, key)
        if "min" not in value or "max" not in value:
            raise SimConfigError(f"{key}: a uniform draw needs both min and max")
        lo, hi = _number(value["min"], f"{key}.min"), _number(value["max"], f"{key}.max")
        if not lo <= hi:
            raise SimConfigError(f"{key}.max: must be >= min ({lo}), got {hi}")
        return ImperfectionSpec(low=lo, high=hi)
    raise SimConfigError(f"{key}: must be a number, {{sigma = s}} or {{min = a, max = b}}")


def _require(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise SimConfigError(f"{key}: {message}")


def _check(c: WorldConfig, p: str) -> None:
    w, s, n, v = c.wafer, c.substrate, c.nozzle, c.vacuum
    _require(w.rows >= 1, f"{p}.wafer.rows", "must be >= 1")
    _require(w.cols >= 1, f"{p}.wafer.cols", "must be >= 1")
    _require(w.rows <= 99 and w.cols <= 99, f"{p}.wafer.rows", "rows and cols must be <= 99")
    _require(w.pitch > 0, f"{p}.wafer.pitch", "must be > 0")
    _require(0 < w.die_size < w.pitch, f"{p}.wafer.die_size", "must be > 0 and < pitch")
    _require(w.offset_sigma >= 0, f"{p}.wafer.offset_sigma", "must be >= 0")
    _require(w.angle_sigma >= 0, f"{p}.wafer.angle_sigma", "must be >= 0")
    for name in ("bad_fraction", "missing_fraction"):
        _require(0 <= getattr(w, name) <= 1, f"{p}.wafer.{name}", "must be in 0..1")
    _require(s.rows >= 1, f"{p}.substrate.rows", "must be >= 1")
    _require(s.cols >= 1, f"{p}.substrate.cols", "must be >= 1")
    _require(s.rows * s.cols <= 99, f"{p}.substrate.cols", "rows * cols must be <= 99")
    _require(s.pitch > 0, f"{p}.substrate.pitch", "must be > 0")
    _require(0 < s.cross_arm < s.pitch, f"{p}.substrate.cross_arm", "must be > 0 and < pitch")
    _require(0 < s.cross_width < s.cross_arm, f"{p}.substrate.cross_width",
             "must be > 0 and < cross_arm")
    for name in ("site_offset_sigma", "site_angle_sigma", "strip_offset_sigma",
                 "strip_angle_sigma", "margin"):
        _require(getattr(s, name) >= 0, f"{p}.substrate.{name}", "must be >= 0")
    _require(s.index_time > 0, f"{p}.substrate.index_time", "must be > 0")
    _require(s.site_capture > 0, f"{p}.substrate.site_capture", "must be > 0")
    _require(n.z_tolerance > 0, f"{p}.nozzle.z_tolerance", "must be > 0")
    _require(n.capture_radius > 0, f"{p}.nozzle.capture_radius", "must be > 0")
    _require(n.tip_diameter > 0, f"{p}.nozzle.tip_diameter", "must be > 0")
    _require(n.body_diameter > n.tip_diameter, f"{p}.nozzle.body_diameter",
             "must be > tip_diameter")
    _require(n.pick_z < n.safe_z, f"{p}.nozzle.pick_z", "must be below safe_z")
    _require(n.place_z < n.safe_z, f"{p}.nozzle.place_z", "must be below safe_z")
    for name in ("supply_kpa", "sealed_kpa", "open_kpa", "noise_kpa", "hold_kpa"):
        _require(getattr(v, name) >= 0, f"{p}.vacuum.{name}", "must be >= 0")
    _require(v.open_kpa < v.sealed_kpa, f"{p}.vacuum.open_kpa", "must be < sealed_kpa")
    _require(v.hold_kpa <= v.sealed_kpa, f"{p}.vacuum.hold_kpa", "must be <= sealed_kpa")
    _require(v.time_constant > 0, f"{p}.vacuum.time_constant", "must be > 0")
    for cam_name in ("top_camera", "bottom_camera"):
        cam: CameraConfig = getattr(c, cam_name)
        key = f"{p}.{cam_name}"
        _require(16 <= cam.width <= 4096, f"{key}.width", "must be 16..4096")
        _require(16 <= cam.height <= 4096, f"{key}.height", "must be 16..4096")
        _require(cam.pixel_size > 0, f"{key}.pixel_size", "must be > 0")
        _require(0 < cam.exposure <= 1.0, f"{key}.exposure", "must be in (0, 1] s")
        _require(0 <= cam.blur_sigma <= 20, f"{key}.blur_sigma", "must be 0..20 px")
        _require(cam.noise_sigma >= 0, f"{key}.noise_sigma", "must be >= 0")
        _require(cam.gain > 0, f"{key}.gain", "must be > 0")
    m = c.marks
    _require(m.fiducial_arm > m.fiducial_width > 0, f"{p}.marks.fiducial_width",
             "must be > 0 and < fiducial_arm")
    _require(m.reticle_arm > m.reticle_width > 0, f"{p}.marks.reticle_width",
             "must be > 0 and < reticle_arm")
    _require(m.window_diameter > m.reticle_arm, f"{p}.marks.window_diameter",
             "must be > reticle_arm")
    for name in ("top", "bottom"):
        _require(0 <= getattr(c.lights, name) <= 255, f"{p}.lights.{name}", "must be 0..255")
    imp = c.imperfections
    radius = imp.runout_radius
    _require(radius.value is None or radius.value >= 0, f"{p}.imperfections.runout_radius",
             "must be >= 0")
    _require(radius.low is None or radius.low >= 0, f"{p}.imperfections.runout_radius.min",
             "must be >= 0")
    for name in ("top_scale_x", "top_scale_y", "bottom_scale_x", "bottom_scale_y"):
        spec: ImperfectionSpec = getattr(imp, name)
        _require(spec.value is None or abs(spec.value) < 0.2, f"{p}.imperfections.{name}",
                 "must be within +-0.2")
