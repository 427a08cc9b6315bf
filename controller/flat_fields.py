"""Shading correction on the station: flat-field files, and cameras that divide them out.

A camera's flat field (:class:`vision.flat_field.FlatField`) is measured by ``chipcell
flat-field`` (:mod:`controller.flat_field_command`) and kept in one ``.npz`` file per camera,
named in station.toml's ``[flat_field]``. :func:`install_flat_fields` puts a
:class:`FlatFieldCamera` in place of each such camera of a connected station, so that every
consumer (the calibration, the cycle, the drift checks, the HMI's live view) gets corrected
frames. Frames stay mono8: the corrected grey levels are rounded and clipped to 0..255.

File: ``np.savez`` of ``gain`` and ``dark`` (float32, (h, w)) and ``meta`` (a JSON string:
format, version, camera, created, frames, mean level), read with ``allow_pickle=False``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from controller.atomic_file import write_atomically
from controller.calibration_model import utc_now_iso
from controller.config import StationConfig
from drivers.camera import Frame
from drivers.errors import CameraError
from vision.errors import VisionInputError
from vision.flat_field import FlatField

FILE_FORMAT = "chipcell-flat-field"
FILE_VERSION = 1
_HINT = "run `chipcell flat-field --config station.toml --camera {camera}`"


class FlatFieldFileError(ValueError):
    """A flat-field file is missing, unreadable, not one, of another version, for another
    camera or of another image size; the message names the file and what to do."""


def save_flat_field(flat: FlatField, path: str | os.PathLike[str], *, camera: str,
                    frames: int, level: float) -> None:
    """Write ``flat`` for ``camera`` atomically (:func:`controller.atomic_file.write_atomically`);
    ``frames`` averaged at a mean ``level`` grey (kept as information)."""
    meta = {"format": FILE_FORMAT, "version": FILE_VERSION, "camera": camera,
            "created": utc_now_iso(), "frames": int(frames), "level": float(level)}
    buffer = io.BytesIO()
    np.savez(buffer, gain=flat.gain.astype(np.float32), dark=flat.dark.astype(np.float32),
             meta=np.array(json.dumps(meta)))
    write_atomically(path, buffer.getvalue())


def load_flat_field(path: str | os.PathLike[str], camera: str,
                    size: tuple[int, int] | None = None) -> FlatField:
    """The flat field of ``camera`` in ``path``; ``size`` (width, height) px, if given, must
    be its image size. :class:`FlatFieldFileError` otherwise."""
    p = Path(path)
    hint = _HINT.format(camera=camera)
    try:
        with np.load(p, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            gain = np.asarray(data["gain"], dtype=np.float64)
            dark = np.asarray(data["dark"], dtype=np.float64)
    except FileNotFoundError as exc:
        raise FlatFieldFileError(f"flat field {p} does not exist; {hint}") from exc
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise FlatFieldFileError(f"flat field {p} cannot be read ({exc}); {hint}") from exc
    if not isinstance(meta, dict) or meta.get("format") != FILE_FORMAT:
        raise FlatFieldFileError(f"{p} is not a chipcell flat-field file; {hint}")
    if meta.get("version") != FILE_VERSION:
        raise FlatFieldFileError(f"flat field {p} has version {meta.get('version')!r}, this "
                                 f"chipcell reads {FILE_VERSION}; {hint}")
    if meta.get("camera") != camera:
        raise FlatFieldFileError(f"flat field {p} is for camera {meta.get('camera')!r}, not "
                                 f"{camera!r}; {hint}")
    if gain.ndim != 2 or gain.shape != dark.shape or not np.all(np.isfinite(gain)) \
            or not np.all(gain > 0) or not np.all(np.isfinite(dark)):
        raise FlatFieldFileError(f"flat field {p} holds no usable gain; {hint}")
    if size is not None and (gain.shape[1], gain.shape[0]) != tuple(size):
        raise FlatFieldFileError(f"flat field {p} is {gain.shape[1]} x {gain.shape[0]} px, "
                                 f"camera {camera} {size[0]} x {size[1]}; {hint}")
    return FlatField(gain, dark)


def flat_field_id(flat: FlatField) -> str:
    """A fingerprint of ``flat``: 16 hex digits of the SHA-256 of its gain and dark as a file
    holds them (float32), so the same measurement gives the same id, and a new one another."""
    digest = hashlib.sha256(flat.gain.astype(np.float32).tobytes())
    digest.update(flat.dark.astype(np.float32).tobytes())
    return digest.hexdigest()[:16]


class FlatFieldCamera:
    """``camera`` with ``flat`` divided out of every frame (mono8 kept); ``raw`` is the
    camera itself, ``flat_id`` the flat field's :func:`flat_field_id`. A frame of another
    size raises CameraError naming both sizes."""

    def __init__(self, camera: Any, flat: FlatField) -> None:
        self.raw = camera
        self.flat = flat
        self.flat_id = flat_field_id(flat)
        self.name = camera.name

    def grab(self, timeout: float = 2.0) -> Frame:
        frame = self.raw.grab(timeout=timeout)
        try:
            image = self.flat.correct_mono8(frame.image)
        except VisionInputError as exc:
            raise CameraError(f"camera {self.name}: {exc}", self.name) from exc
        return dataclasses.replace(frame, image=image)

    def close(self) -> None:
        self.raw.close()


def raw_camera(camera: Any) -> Any:
    """The camera under any :class:`FlatFieldCamera`."""
    return camera.raw if isinstance(camera, FlatFieldCamera) else camera


def flat_field_cameras(station: Any) -> list[str]:
    """The cameras of ``station`` that have a flat field divided out, sorted."""
    return sorted(flat_field_ids(station))


def flat_field_ids(station: Any) -> dict[str, str]:
    """Camera name -> :func:`flat_field_id` of the flat field divided out of it, for the
    cameras of ``station`` that have one."""
    return {n: c.flat_id for n, c in sorted(station.cameras.items())
            if isinstance(c, FlatFieldCamera)}


def configured_flat_field_ids(config: StationConfig) -> dict[str, str]:
    """Camera name -> :func:`flat_field_id` of the flat field each file of ``config``'s
    ``[flat_field]`` holds. Raises :class:`FlatFieldFileError` for an unusable file."""
    return {name: flat_field_id(load_flat_field(path, name))
            for name, path in sorted(config.flat_field.paths.items())}


def calibration_mismatch(cal: Any, divided: Mapping[str, str]) -> str | None:
    """Why ``cal`` was measured on other frames than those with the flat fields ``divided``
    (camera name -> :func:`flat_field_id`: :func:`flat_field_ids` of a station, or
    :func:`configured_flat_field_ids`) divided out, or None.

    The cameras are compared by ``details["flat_fields"]`` (a file without it had none), and
    each flat field by ``details["flat_field_ids"]`` (a calibration from before the ids is
    compared by camera only)."""
    used = sorted(cal.details.get("flat_fields", []))
    now = sorted(divided)
    if used != now:
        return (f"the calibration was measured with the flat field of "
                f"{', '.join(used) or 'no camera'}, the station divides out that of "
                f"{', '.join(now) or 'no camera'}: run chipcell calibrate again")
    recorded = cal.details.get("flat_field_ids", {})
    for name in now:
        if name in recorded and recorded[name] != divided[name]:
            return (f"the flat field divided out of camera {name} ({divided[name]}) is not the "
                    f"one the calibration was measured with ({recorded[name]}; measured again "
                    f"since): run chipcell calibrate again")
    return None


def install_flat_fields(station: Any, config: StationConfig) -> list[str]:
    """Give each camera of ``station`` named in ``config``'s ``[flat_field]`` its flat field
    (and every other camera none), checked against the image sizes of ``[geometry]``.
    Returns the cameras corrected. Raises :class:`FlatFieldFileError` (nothing changed)
    when a file is unusable or names a camera the station lacks."""
    geo = config.geometry
    sizes = {"top": geo.top_image_size, "bottom": geo.bottom_image_size}
    flats = {}
    for name, path in config.flat_field.paths.items():
        if name not in station.cameras:
            raise FlatFieldFileError(f"flat_field.{name}: the station has no camera {name!r}")
        flats[name] = load_flat_field(path, name, sizes.get(name))
    for name, camera in list(station.cameras.items()):
        raw = raw_camera(camera)
        station.cameras[name] = FlatFieldCamera(raw, flats[name]) if name in flats else raw
    return sorted(flats)
