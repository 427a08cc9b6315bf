"""``[mqtt]`` of station.toml: unit records and state changes to an MQTT broker, off by default.

    [mqtt]
    enabled = false
    host = "127.0.0.1"
    port = 1883
    topic_prefix = "chipcell"
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from drivers.config_model import ConfigModel


class MqttConfig(ConfigModel):
    """The broker and the topic prefix of this station's messages."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 1883
    topic_prefix: str = "chipcell"
