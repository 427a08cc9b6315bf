"""``[secs]`` of station.toml: the SECS/GEM equipment interface (HSMS passive), off by default.

    [secs]
    enabled = false
    host = "127.0.0.1"      # the address the equipment listens on (HSMS passive)
    port = 5000
    device_id = 0           # HSMS session id (device id) the host addresses
    mdln = "chipcell"       # MDLN in S1F2 / S1F14 (A, at most 20 characters)
    softrev = ""            # SOFTREV (at most 20 characters); "" = the software version
    initial_control_state = "host_offline"
                            # GEM control state at start: "equipment_offline",
                            #   "attempt_online", "host_offline" (the host sends S1F17) or
                            #   "online"
    online_substate = "remote"   # "remote" or "local": where ONLINE lands; remote commands
                                 #   (S2F41) are refused in local
    establish_communication_timeout_s = 10   # S1F13 retry interval (EC 1, 10..120 s)
    reply_timeout_s = 45.0  # T3: how long the equipment waits for a host reply (1..120 s)
    alarms_enabled = true   # S5F1 alarm reports enabled at start (the host changes it: S5F3)
    recipes = ""            # folder of process programs (job.toml files, PPID = file stem)
                            #   for S7F3 / S7F5 / S7F19; "" = no process program storage
    map_upload = false      # after each wafer, send its output map (the E142 export) to the
                            #   host over stream 12 (S12F1/F5/F9), while online
    map_request = false     # PP-SELECT of a recipe naming wafer maps ([wafer] map / maps)
                            #   first asks the host for each map (S12F3/F15) and writes it
                            #   as E142 where the recipe names it (needs [wafer] bins)
    map_timeout_s = 30.0    # one deadline per map transfer (1..600 s); with map_request it
                            #   must be shorter than reply_timeout_s: the host waits T3 for
                            #   the PP-SELECT reply, which comes after the maps

HSMS has no authentication or encryption: off loopback, bind it only on the line's own
network. The equipment accepts one host connection at a time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, model_validator

from drivers.config_model import ConfigModel, FieldError, NonEmptyStr

__all__ = ["SecsConfig"]


class SecsConfig(ConfigModel):
    """The HSMS passive endpoint, the GEM identity and behaviour; see the module doc."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 5000
    device_id: Annotated[int, Field(ge=0, le=32767)] = 0
    mdln: Annotated[NonEmptyStr, Field(max_length=20)] = "chipcell"
    softrev: Annotated[str, Field(max_length=20)] = ""
    initial_control_state: Literal["equipment_offline", "attempt_online", "host_offline",
                                   "online"] = "host_offline"
    online_substate: Literal["remote", "local"] = "remote"
    establish_communication_timeout_s: Annotated[int, Field(ge=10, le=120)] = 10
    reply_timeout_s: Annotated[float, Field(ge=1.0, le=120.0)] = 45.0
    alarms_enabled: bool = True
    recipes: str = ""
    map_upload: bool = False
    map_request: bool = False
    map_timeout_s: Annotated[float, Field(ge=1.0, le=600.0)] = 30.0

    @model_validator(mode="after")
    def _check(self) -> SecsConfig:
        if self.map_request and not self.recipes:
            raise FieldError("map_request", "needs a process program folder (secs.recipes): "
                             "the maps are fetched for PP-SELECT of its recipes")
        if self.map_request and self.map_timeout_s >= self.reply_timeout_s:
            raise FieldError("map_timeout_s", f"{self.map_timeout_s:g} s must be shorter "
                             f"than reply_timeout_s ({self.reply_timeout_s:g} s) with "
                             "map_request: the host waits T3 for the PP-SELECT reply, "
                             "which comes after the maps")
        return self

    def recipes_path(self, base: Path | None) -> Path | None:
        """The process program folder (relative to ``base``, station.toml's folder), or None."""
        if not self.recipes:
            return None
        path = Path(self.recipes)
        return path if path.is_absolute() or base is None else base / path
