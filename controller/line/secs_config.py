"""``[secs]`` of station.toml: the SECS/GEM equipment interface (HSMS passive), off by default.

    [secs]
    enabled = false
    host = "127.0.0.1"      # the address the equipment listens on
    port = 5000
    device_id = 0
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from drivers.config_model import ConfigModel


class SecsConfig(ConfigModel):
    """The HSMS passive endpoint and the GEM device id."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 5000
    device_id: Annotated[int, Field(ge=0, le=32767)] = 0
