"""Die handling errors: shift, turn and tilt on the nozzle at pick; slip at place.

Pick (``[world.pick]``): the die's pose relative to the nozzle changes, when vacuum takes it,
by a random part (normal, ``shift_sigma`` mm per axis, ``rotation_sigma`` deg) plus the
ejector's bias (``ejector_bias`` mm, ``ejector_rotation`` deg: the needle pushes the die up
off its centre, the same way every time). It also tilts by ``|N(0, tilt_sigma)|`` deg about
a random horizontal direction (azimuth in the die's own frame); the up-looking camera sees
that as a foreshortening (``cos tilt``) along that direction and a defocus blur across the die
(``sim.physics.optics``).

Place (``[world.place]``): the released die lands off by a random part (``shift_sigma``,
``rotation_sigma``) plus a bias growing with the speed of Z's approach to the place height:
``speed_bias`` (mm per mm/s, x and y) and ``speed_rotation`` (deg per mm/s) times the peak
speed of the last Z move.

Every draw is kept (by die id) for the truth file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any

import numpy as np
from pydantic import Field

from drivers.config_model import ConfigModel, FloatPair

NonNegative = Annotated[float, Field(ge=0)]


class PickConfig(ConfigModel):
    """``[world.pick]``: off unless ``enabled``; mm and deg."""

    enabled: bool = False
    shift_sigma: Annotated[float, Field(ge=0, le=0.2)] = 0.0
    rotation_sigma: Annotated[float, Field(ge=0, le=10)] = 0.0
    ejector_bias: FloatPair = (0.0, 0.0)
    ejector_rotation: Annotated[float, Field(ge=-10, le=10)] = 0.0
    tilt_sigma: Annotated[float, Field(ge=0, le=10)] = 0.0


class PlaceConfig(ConfigModel):
    """``[world.place]``: off unless ``enabled``; mm, deg, mm/s."""

    enabled: bool = False
    shift_sigma: Annotated[float, Field(ge=0, le=0.2)] = 0.0
    rotation_sigma: Annotated[float, Field(ge=0, le=10)] = 0.0
    speed_bias: FloatPair = (0.0, 0.0)
    speed_rotation: Annotated[float, Field(ge=-1, le=1)] = 0.0


@dataclass(frozen=True)
class PickError:
    """What happened to one die at pick: shift (mm, machine frame), turn and tilt (deg)."""

    dx: float
    dy: float
    dtheta: float
    tilt_deg: float
    tilt_azimuth_deg: float


class DieHandling:
    """Seeded pick and place errors; ``pick``/``place`` return the error and keep it."""

    def __init__(self, pick: PickConfig, place: PlaceConfig, rng: np.random.Generator) -> None:
        self.pick_config = pick
        self.place_config = place
        self._rng = rng
        self.picks: dict[str, dict[str, float]] = {}
        self.places: dict[str, dict[str, float]] = {}

    def pick(self, die_id: str) -> PickError | None:
        """The error of picking ``die_id`` now, or None if the model is off."""
        c = self.pick_config
        if not c.enabled:
            return None
        n = self._rng.standard_normal(4)
        azimuth = float(self._rng.uniform(0.0, 360.0))
        err = PickError(c.ejector_bias[0] + c.shift_sigma * float(n[0]),
                        c.ejector_bias[1] + c.shift_sigma * float(n[1]),
                        c.ejector_rotation + c.rotation_sigma * float(n[2]),
                        abs(c.tilt_sigma * float(n[3])), azimuth)
        self.picks[die_id] = {"dx": err.dx, "dy": err.dy, "dtheta": err.dtheta,
                              "tilt_deg": err.tilt_deg, "tilt_azimuth_deg": err.tilt_azimuth_deg}
        return err

    def place(self, die_id: str, z_speed: float) -> tuple[float, float, float] | None:
        """(dx, dy mm, dtheta deg) of placing ``die_id`` after a Z approach at ``z_speed``
        mm/s, or None if the model is off."""
        c = self.place_config
        if not c.enabled:
            return None
        n = self._rng.standard_normal(3)
        v = abs(z_speed)
        slip = (c.speed_bias[0] * v + c.shift_sigma * float(n[0]),
                c.speed_bias[1] * v + c.shift_sigma * float(n[1]),
                c.speed_rotation * v + c.rotation_sigma * float(n[2]))
        self.places[die_id] = {"dx": slip[0], "dy": slip[1], "dtheta": slip[2],
                               "z_speed": v}
        return slip

    def to_dict(self) -> dict[str, Any]:
        pick = self.pick_config.model_dump()
        pick["ejector_bias"] = list(self.pick_config.ejector_bias)
        place = self.place_config.model_dump()
        place["speed_bias"] = list(self.place_config.speed_bias)
        return {
            "pick": {**pick, "draws": dict(self.picks),
                     "model": "pose on nozzle += ejector bias + N(0, sigma) (machine frame, "
                              "at pick); tilt |N(0, tilt_sigma)| about tilt_azimuth_deg"},
            "place": {**place, "draws": dict(self.places),
                      "model": "landed pose += speed_bias * z_speed + N(0, sigma); z_speed = "
                               "peak speed (mm/s) of the last Z move"},
        }


def foreshorten(points: np.ndarray, tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """Points (N, 2) about a die's centre as seen from below when the die is tilted by
    ``tilt_deg`` about the horizontal axis normal to ``azimuth_deg``: shortened by
    ``cos(tilt)`` along the azimuth direction."""
    if tilt_deg == 0.0:
        return points
    a = math.radians(azimuth_deg)
    u = np.array([math.cos(a), math.sin(a)])
    along = points @ u
    return points - np.outer(along * (1.0 - math.cos(math.radians(tilt_deg))), u)
