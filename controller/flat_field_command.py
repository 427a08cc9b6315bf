"""``chipcell flat-field``: measure one camera's flat field and write its file.

::

    chipcell flat-field --config station.toml --camera top [--ready READY.json]
                        [--frames N] [--order K] [--out FILE]

The camera must see a uniform, evenly lit target (a white tile, blank tape). With
``[flat_field] top_target_xy`` set, the top camera is moved over it first (Z to travel height,
then X/Y, by the nominal camera offset of ``[geometry]``: the target must be larger than the
field of view by that offset's uncertainty). The camera's light is set to ``[cycle]
light_top`` / ``light_bottom``. ``frames`` raw frames (``[flat_field] frames``, or
``--frames``) give a :class:`vision.flat_field.FlatField`, per pixel or with ``--order K`` a
polynomial of degree K (a target with a texture of its own), written to ``--out`` or
the camera's ``[flat_field]`` file (:mod:`controller.flat_fields`). Prints a JSON summary:
the file, the frames, their mean grey level and the gain's range and corners.

Exit codes: 0 written; 2 bad arguments or config; 3 a station or driver failure; 4 the frames
give no flat field (too dark, saturated, dead or shadowed pixels: the message says which).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vision.flat_field import MAX_ORDER, FlatField, FlatFieldError

#: each move of the capture (s)
MOVE_TIMEOUT_S = 30.0
#: each grab (s)
GRAB_TIMEOUT_S = 2.0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="chipcell flat-field",
                                description="Measure a camera's flat field (shading "
                                            "correction) from frames of a uniform target.")
    p.add_argument("--config", required=True, help="station.toml")
    p.add_argument("--camera", required=True, choices=("top", "bottom"))
    p.add_argument("--ready", help="file with a running chipcell-sim's ready line: its "
                   "endpoints replace station.toml's [drivers], and its time scale is used")
    p.add_argument("--frames", type=int, help="frames to average (default [flat_field] frames)")
    p.add_argument("--order", type=int, help="fit a 2-D polynomial of this degree (0-8) to the "
                   "mean frame: the fall-off only, for a target with a texture of its own "
                   "(default: per pixel, which also takes out the sensor's pixel response)")
    p.add_argument("--out", help="file to write (default: the camera's [flat_field] file)")
    return p


def _over_target(station: Any, config: Any) -> None:
    """The top camera over ``[flat_field] top_target_xy``, Z at travel height first."""
    from drivers.axis import move_together, wait_all

    geo = config.geometry
    z = station.axes["z"]
    move_together({z: geo.z_travel})
    wait_all([z], MOVE_TIMEOUT_S)
    tx, ty = config.flat_field.top_target_xy
    ox, oy = geo.top_camera_offset
    ax, ay = station.axes["x"], station.axes["y"]
    move_together({ax: tx - ox, ay: ty - oy})
    wait_all([ax, ay], MOVE_TIMEOUT_S)


def capture(station: Any, config: Any, camera: str, frames: int, order: int | None = None
            ) -> tuple[FlatField, float]:
    """Light ``camera``, move the top camera over its target if configured, and build the
    flat field from ``frames`` raw frames (any installed correction bypassed), per pixel or
    of degree ``order``; with the frames' mean grey level."""
    from controller.flat_fields import raw_camera

    level = config.cycle.light_top if camera == "top" else config.cycle.light_bottom
    station.io.set_light(camera, int(level))
    if camera == "top" and config.flat_field.top_target_xy is not None:
        _over_target(station, config)
    cam = raw_camera(station.cameras[camera])
    images = [np.asarray(cam.grab(timeout=GRAB_TIMEOUT_S).image) for _ in range(frames)]
    return FlatField.from_frames(images, order=order), float(np.mean(images))


def measure(station: Any, config: Any, camera: str, out: Path, frames: int,
            order: int | None = None) -> tuple[FlatField, float]:
    """:func:`capture` on a homed ``station``, then the file ``out`` written
    (:func:`controller.flat_fields.save_flat_field`); the flat field and its mean level."""
    from controller.flat_fields import save_flat_field

    flat, level = capture(station, config, camera, frames, order)
    save_flat_field(flat, out, camera=camera, frames=frames, level=level)
    return flat, level


def summary(flat: FlatField, out: Path, frames: int, level: float) -> dict[str, Any]:
    """What the capture printed: file, frames, mean level (grey), gain range and corners."""
    g = flat.gain
    return {"file": str(out), "frames": frames, "mean_level": round(level, 2),
            "gain_min": round(float(g.min()), 4), "gain_max": round(float(g.max()), 4),
            "gain_corners": [round(float(g[i, j]), 4) for i, j in
                             ((0, 0), (0, -1), (-1, 0), (-1, -1))]}


def main(argv: Sequence[str] | None = None) -> int:
    """`chipcell flat-field ...`; returns the exit code (see the module docstring)."""
    from controller.calibration import home_axes
    from controller.config import load_station_config
    from controller.demo.ready import connect_station, station_drivers
    from drivers.errors import DriverError

    args = _parser().parse_args(argv)

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    try:
        config = load_station_config(args.config)
        drivers, _ = station_drivers(config.drivers, args.ready, args.config)
        frames = config.flat_field.frames if args.frames is None else args.frames
        if not 1 <= frames <= 256:
            raise ValueError(f"--frames must be 1..256, got {frames}")
        if args.order is not None and not 0 <= args.order <= MAX_ORDER:
            raise ValueError(f"--order must be 0..{MAX_ORDER}, got {args.order}")
        path = config.flat_field.paths.get(args.camera)
        if args.out is None and path is None:
            raise ValueError(f"{args.config}: [flat_field] {args.camera} names no file; set "
                             "it or pass --out")
        out = Path(args.out) if args.out else Path(str(path))
    except (ValueError, OSError) as exc:
        print(f"chipcell flat-field: {exc}", file=sys.stderr)
        return 2
    station = connect_station(drivers, "chipcell flat-field")
    if station is None:
        return 3
    try:
        home_axes(station, log)
        flat, level = measure(station, config, args.camera, out, frames, args.order)
    except FlatFieldError as exc:
        print(f"chipcell flat-field: no flat field: {exc}", file=sys.stderr)
        return 4
    except (DriverError, ValueError) as exc:
        print(f"chipcell flat-field: failed: {exc}", file=sys.stderr)
        return 3
    except OSError as exc:
        print(f"chipcell flat-field: cannot write {out}: {exc}", file=sys.stderr)
        return 3
    finally:
        station.close()
    print(json.dumps(summary(flat, out, frames, level), indent=1))
    return 0
