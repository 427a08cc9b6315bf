"""The station calibration: what the calibration routine measured, and its file.

Frame: every position here is in the frame of the axis readings ("machine" frame as the
controller knows it): mm, x right, y away from the operator; angles degrees CCW seen from
above. Measuring everything in that frame makes a linear gantry non-squareness cancel out of
camera -> nozzle moves (see ``controller/calibration.py``).

Model:

* top camera: machine (x, y) of pixel (u, v) = head (x, y) + ``top.apply((u, v))``; ``top`` maps
  pixels to positions relative to the nozzle (theta) axis, so ``top.offset`` (the stage position
  of its centre pixel, the image centre) is the nozzle -> camera offset;
* bottom camera: machine (x, y) of pixel (u, v) = ``bottom.apply((u, v))``;
* nozzle tip: head (x, y) + R(theta - theta_ref) @ ``runout`` (run-out of the tip off the theta
  axis, measured at theta_ref).

File: JSON, ``{"format": "chipcell-calibration", "version": 1, ..., "checksum": sha256}``, the
checksum over the canonical JSON of every other key, so a damaged or hand-edited file is refused.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from controller.angles import fold90, wrap180
from controller.atomic_file import write_atomically
from controller.geometry import NominalGeometry
from controller.version import software_version
from vision.calibration import PixelToStage, PointSetError

FILE_FORMAT = "chipcell-calibration"
#: version of the file layout and of the model; files of another version are refused
CALIBRATION_VERSION = 1
#: tolerated clock skew for a file "created in the future", s
FUTURE_TOLERANCE_S = 300.0


class CalibrationFileError(ValueError):
    """The calibration file is missing, unreadable, corrupt, of another version, for another
    station, stale, or a nominal (uncalibrated) placeholder. The message says which and what
    to do (usually: run ``chipcell calibrate``)."""


def utc_now_iso() -> str:
    """Current UTC time, ISO 8601 with a Z suffix and second resolution."""
    return datetime.now(UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


def _rot(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def _direction_angle(matrix: np.ndarray, image_angle: float) -> float:
    """Machine angle of the image direction at ``image_angle`` (deg CCW on screen, y down)."""
    a = math.radians(image_angle)
    vec = matrix @ np.array([math.cos(a), -math.sin(a)])
    return wrap180(math.degrees(math.atan2(vec[1], vec[0])))


def _square_image_angle(inverse: np.ndarray, machine_deg: float) -> float:
    """Image angle (deg CCW on screen, y down) an outline fit reads for a machine square at
    ``machine_deg``: the mean of its two edge families' image angles, taken at the first."""
    seen = []
    for k in (0.0, 90.0):
        a = math.radians(machine_deg + k)
        u, v = inverse @ np.array([math.cos(a), math.sin(a)])
        seen.append(math.degrees(math.atan2(-v, u)))
    return seen[0] + fold90(seen[1] - seen[0]) / 2.0


def _shape_angle(matrix: np.ndarray, image_angle: float) -> float:
    """Machine angle of a shape (a die outline, a cross, a die found by its template) whose
    fitted image angle is ``image_angle``: the machine angle whose square the camera shows at
    that image angle (Newton from the direction's own angle, mod 90 near it).

    With pixels not square (x and y sizes differing by ``d``), a shape's two edge families
    turn opposite ways in the image and a fit reads their mean; mapping that one direction as
    a direction read ``d`` times the shape's angle off (0.8 % pixels: 16 mdeg at 2 deg, the
    up-looking camera's die on a tape-rotated pick, seed 33)."""
    inverse = np.linalg.inv(matrix)
    machine = _direction_angle(matrix, image_angle)
    step = 1e-3  # deg, for the slope (about +-1: the mirror decides the sign)
    for _ in range(4):
        here = _square_image_angle(inverse, machine)
        slope = fold90(_square_image_angle(inverse, machine + step) - here) / step
        miss = fold90(here - image_angle)
        machine -= miss / slope
        if abs(miss) < 1e-10:
            break
    return wrap180(machine)


@dataclass(frozen=True)
class StationCalibration:
    """Calibrated station geometry (see the module docstring for the model and frames).

    ``residuals`` are fit residual summaries in um (keys like ``top_rms_um``); ``fiducial`` is
    the machine fiducial's measured (x, y) mm; ``reticle`` the bottom-window reticle's;
    ``gantry_skew_deg`` an estimate of the XY non-squareness (None if not estimated);
    ``nominal`` marks a placeholder built from design values (never loaded from a file unless
    asked); ``details`` holds informational extras (per-step numbers) kept in the file.
    """

    version: int
    station_id: str
    created: str
    software_version: str
    residuals: dict[str, float]
    fiducial: tuple[float, float]
    top: PixelToStage
    bottom: PixelToStage
    runout: tuple[float, float] = (0.0, 0.0)
    theta_ref_deg: float = 0.0
    reticle: tuple[float, float] | None = None
    gantry_skew_deg: float | None = None
    nominal: bool = False
    details: dict[str, Any] = field(default_factory=dict)

    # --- cameras -----------------------------------------------------------------------------
    @property
    def camera_offset(self) -> tuple[float, float]:
        """Top camera centre pixel relative to the nozzle axis, mm."""
        return float(self.top.offset[0]), float(self.top.offset[1])

    def top_point(self, u: float, v: float, head_x: float, head_y: float) -> tuple[float, float]:
        """Machine (x, y) mm of top-camera pixel (u, v) when the axes read (head_x, head_y)."""
        p = self.top.apply(np.array([[u, v]]))[0]
        return float(head_x + p[0]), float(head_y + p[1])

    def top_angle(self, image_angle: float) -> float:
        """Machine angle (deg CCW from above) of a shape at a top-camera image angle (deg CCW
        on screen): see :func:`_shape_angle`."""
        return _shape_angle(self.top.matrix, image_angle)

    def bottom_point(self, u: float, v: float) -> tuple[float, float]:
        """Machine (x, y) mm of bottom-camera pixel (u, v)."""
        p = self.bottom.apply(np.array([[u, v]]))[0]
        return float(p[0]), float(p[1])

    def bottom_angle(self, image_angle: float) -> float:
        """Machine angle (deg CCW from above) of a shape at a bottom-camera image angle (deg
        CCW on screen): see :func:`_shape_angle`."""
        return _shape_angle(self.bottom.matrix, image_angle)

    def top_pixel(self, x: float, y: float, head_x: float, head_y: float) -> tuple[float, float]:
        """Top-camera pixel (u, v) imaging machine (x, y) with the axes at (head_x, head_y)."""
        uv = self.top.inverse(np.array([[x - head_x, y - head_y]]))[0]
        return float(uv[0]), float(uv[1])

    def bottom_pixel(self, x: float, y: float) -> tuple[float, float]:
        """Bottom-camera pixel (u, v) imaging machine (x, y)."""
        uv = self.bottom.inverse(np.array([[x, y]]))[0]
        return float(uv[0]), float(uv[1])

    # --- head and nozzle ---------------------------------------------------------------------
    def head_for_camera_at(self, x: float, y: float) -> tuple[float, float]:
        """Axis (x, y) putting the top camera's centre pixel over machine (x, y)."""
        ox, oy = self.camera_offset
        return float(x - ox), float(y - oy)

    def runout_at(self, theta: float) -> tuple[float, float]:
        """Tip position relative to the theta axis (mm) with theta at ``theta`` deg."""
        r = _rot(theta - self.theta_ref_deg) @ np.asarray(self.runout, dtype=np.float64)
        return float(r[0]), float(r[1])

    def head_for_tip_at(self, x: float, y: float, theta: float) -> tuple[float, float]:
        """Axis (x, y) putting the nozzle tip over machine (x, y) with theta at ``theta``.

        Run-out is compensated; a linear gantry skew needs no term here because every position
        is measured in the axis frame.
        """
        rx, ry = self.runout_at(theta)
        return float(x - rx), float(y - ry)

    def tip_position(self, head_x: float, head_y: float, theta: float) -> tuple[float, float]:
        """Machine (x, y) of the nozzle tip with the axes at (head_x, head_y, theta)."""
        rx, ry = self.runout_at(theta)
        return float(head_x + rx), float(head_y + ry)

    # --- serialisation -----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict including ``format`` and a ``checksum`` of the other keys."""
        body: dict[str, Any] = {
            "format": FILE_FORMAT,
            "version": self.version,
            "station_id": self.station_id,
            "created": self.created,
            "software_version": self.software_version,
            "nominal": self.nominal,
            "residuals": {k: float(v) for k, v in self.residuals.items()},
            "fiducial": [float(self.fiducial[0]), float(self.fiducial[1])],
            "reticle": None if self.reticle is None else [float(v) for v in self.reticle],
            "top": self.top.to_dict(),
            "bottom": self.bottom.to_dict(),
            "theta": {
                "ref_deg": float(self.theta_ref_deg),
                "runout_mm": [float(self.runout[0]), float(self.runout[1])],
            },
            "gantry_skew_deg": self.gantry_skew_deg,
            "details": self.details,
        }
        body["checksum"] = _checksum(body)
        return body

    @classmethod
    def from_dict(cls, d: Any) -> StationCalibration:
        """Inverse of :meth:`to_dict`; raises :class:`CalibrationFileError` on anything wrong
        (including a checksum that does not match, if one is present)."""
        if not isinstance(d, dict):
            raise CalibrationFileError(f"calibration must be a JSON object, got {type(d).__name__}")
        if d.get("format") != FILE_FORMAT:
            raise CalibrationFileError(
                f"not a chipcell calibration (format is {d.get('format')!r}, "
                f"expected {FILE_FORMAT!r})"
            )
        version = d.get("version")
        if version != CALIBRATION_VERSION:
            raise CalibrationFileError(
                f"calibration version {version!r} is not supported (this software reads "
                f"version {CALIBRATION_VERSION}); run chipcell calibrate again"
            )
        if "checksum" in d and d["checksum"] != _checksum(
            {k: v for k, v in d.items() if k != "checksum"}
        ):
            raise CalibrationFileError("calibration checksum does not match: file is corrupt")
        try:
            theta = d["theta"]
            reticle = d.get("reticle")
            skew = d.get("gantry_skew_deg")
            cal = cls(
                version=int(version),
                station_id=_text(d["station_id"], "station_id"),
                created=_text(d["created"], "created"),
                software_version=_text(d["software_version"], "software_version"),
                residuals={str(k): _finite(v, f"residuals.{k}") for k, v in
                           _table(d["residuals"], "residuals").items()},
                fiducial=_pair(d["fiducial"], "fiducial"),
                top=PixelToStage.from_dict(d["top"]),
                bottom=PixelToStage.from_dict(d["bottom"]),
                runout=_pair(_table(theta, "theta")["runout_mm"], "theta.runout_mm"),
                theta_ref_deg=_finite(theta["ref_deg"], "theta.ref_deg"),
                reticle=None if reticle is None else _pair(reticle, "reticle"),
                gantry_skew_deg=None if skew is None else _finite(skew, "gantry_skew_deg"),
                nominal=bool(d.get("nominal", False)),
                details=_table(d.get("details", {}), "details"),
            )
        except KeyError as exc:
            raise CalibrationFileError(f"calibration lacks key {exc.args[0]!r}") from exc
        except PointSetError as exc:
            raise CalibrationFileError(f"calibration camera model is invalid: {exc}") from exc
        parse_created(cal.created)
        return cal


def _checksum(body: dict[str, Any]) -> str:
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _text(v: Any, key: str) -> str:
    if not isinstance(v, str) or not v:
        raise CalibrationFileError(f"calibration {key} must be a non-empty string, got {v!r}")
    return v


def _table(v: Any, key: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise CalibrationFileError(f"calibration {key} must be an object, got {v!r}")
    return v


def _finite(v: Any, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise CalibrationFileError(f"calibration {key} must be a finite number, got {v!r}")
    return float(v)


def _pair(v: Any, key: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise CalibrationFileError(f"calibration {key} must be [x, y], got {v!r}")
    return _finite(v[0], key), _finite(v[1], key)


def parse_created(created: str) -> datetime:
    """The ``created`` timestamp as an aware UTC datetime; CalibrationFileError if malformed."""
    try:
        when = datetime.fromisoformat(created.replace("Z", "+00:00"))
    except ValueError as exc:
        raise CalibrationFileError(f"calibration created {created!r} is not ISO 8601") from exc
    if when.tzinfo is None:
        raise CalibrationFileError(f"calibration created {created!r} has no time zone")
    return when.astimezone(UTC)


def nominal_calibration(
    nominal: NominalGeometry, station_id: str = "nominal"
) -> StationCalibration:
    """A calibration made of design values. ONLY for explicit ``--nominal`` runs (the benchmark
    baseline); :func:`load_calibration` refuses to load one unless told to."""
    tw, th = nominal.top_image_size
    bw, bh = nominal.bottom_image_size
    top_sy = nominal.top_pixel_mm * (-1.0 if nominal.top_image_y_axis == "-y" else 1.0)
    bot_sy = nominal.bottom_pixel_mm * (-1.0 if nominal.bottom_image_y_axis == "-y" else 1.0)
    top = PixelToStage.from_parameters(
        nominal.top_rotation_deg, nominal.top_pixel_mm, top_sy, nominal.top_camera_offset,
        ((tw - 1) / 2.0, (th - 1) / 2.0), norm_px=max(tw, th) / 2.0,
    )
    bottom = PixelToStage.from_parameters(
        nominal.bottom_rotation_deg, nominal.bottom_pixel_mm, bot_sy, nominal.bottom_camera_xy,
        ((bw - 1) / 2.0, (bh - 1) / 2.0), norm_px=max(bw, bh) / 2.0,
    )
    return StationCalibration(
        version=CALIBRATION_VERSION, station_id=station_id, created=utc_now_iso(),
        software_version=software_version(), residuals={}, fiducial=nominal.fiducial_xy,
        top=top, bottom=bottom, reticle=nominal.reticle_xy, nominal=True,
    )


def load_calibration(
    path: str | os.PathLike[str],
    station_id: str,
    max_age_s: float | None,
    now: datetime | None = None,
    allow_nominal: bool = False,
) -> StationCalibration:
    """Read and check a calibration file. Never falls back to nominal values.

    Raises :class:`CalibrationFileError` if the file is missing, unreadable, not JSON, corrupt
    (checksum), of another version, for another station than ``station_id``, older than
    ``max_age_s`` seconds (None = no age limit) relative to ``now`` (default: the UTC clock),
    created in the future, or a nominal placeholder (unless ``allow_nominal``).
    """
    p = Path(path)
    hint = "run `chipcell calibrate --config station.toml`"
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise CalibrationFileError(f"calibration file {p} does not exist; {hint}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationFileError(f"calibration file {p} cannot be read: {exc}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CalibrationFileError(
            f"calibration file {p} is corrupt (not JSON: {exc}); {hint}"
        ) from exc
    if isinstance(data, dict) and "checksum" not in data:
        raise CalibrationFileError(f"calibration file {p} has no checksum: corrupt; {hint}")
    try:
        cal = StationCalibration.from_dict(data)
    except CalibrationFileError as exc:
        raise CalibrationFileError(f"calibration file {p}: {exc}; {hint}") from exc
    if cal.station_id != station_id:
        raise CalibrationFileError(
            f"calibration file {p} is for station {cal.station_id!r}, not {station_id!r}; {hint}"
        )
    if cal.nominal and not allow_nominal:
        raise CalibrationFileError(
            f"calibration file {p} holds nominal (uncalibrated) values; {hint}"
        )
    current = (now or datetime.now(UTC)).astimezone(UTC)
    age = (current - parse_created(cal.created)).total_seconds()
    if age < -FUTURE_TOLERANCE_S:
        raise CalibrationFileError(
            f"calibration file {p} was created in the future ({cal.created}); check the clock"
        )
    if max_age_s is not None and age > max_age_s:
        raise CalibrationFileError(
            f"calibration file {p} is stale: created {cal.created}, {age / 3600.0:.1f} h ago, "
            f"limit {max_age_s / 3600.0:.1f} h; {hint}"
        )
    return cal


def save_calibration(cal: StationCalibration, path: str | os.PathLike[str]) -> None:
    """Write ``cal`` as JSON atomically: temp file in the same directory, fsync, os.replace."""
    text = json.dumps(cal.to_dict(), indent=1, allow_nan=False) + "\n"
    write_atomically(path, text.encode("utf-8"))
