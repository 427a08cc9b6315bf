"""``[mqtt]`` of station.toml: unit records and state changes to an MQTT broker, off by default.

    [mqtt]
    enabled = false
    host = "127.0.0.1"
    port = 1883
    topic_prefix = "chipcell"      # topics <prefix>/<station id>/unit | unit_update | fault | state
    client_id = ""                 # "" = "chipcell-<station id>"
    qos = 1                        # 1 (at least once; receivers drop duplicates by "id") or 2
    keepalive_s = 30
    reconnect_max_s = 5.0          # longest wait between reconnect attempts
    username = ""                  # broker credentials: user name, and the name of the
    password_env = ""              #   environment variable holding the password
    tls = false                    # TLS to the broker (then ca_file, or the system CAs)
    ca_file = ""
"""

from __future__ import annotations

from typing import Annotated

from pydantic import Field, model_validator

from drivers.config_model import ConfigModel, FieldError


class MqttConfig(ConfigModel):
    """The broker, the topic prefix, the client's id, QoS, credentials and TLS."""

    enabled: bool = False
    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=1, le=65535)] = 1883
    topic_prefix: str = "chipcell"
    client_id: str = ""
    qos: Annotated[int, Field(ge=1, le=2)] = 1
    keepalive_s: Annotated[int, Field(ge=5, le=3600)] = 30
    reconnect_max_s: Annotated[float, Field(gt=0, le=600)] = 5.0
    username: str = ""
    password_env: str = ""
    tls: bool = False
    ca_file: str = ""

    @model_validator(mode="after")
    def _check(self) -> MqttConfig:
        prefix = self.topic_prefix
        if not prefix or any(ch in prefix for ch in "#+") or prefix.startswith("/") \
                or prefix.endswith("/"):
            raise FieldError("topic_prefix", "must be a non-empty topic without wildcards "
                             f"(+, #) or a leading / trailing '/', got {prefix!r}")
        if self.password_env and not self.username:
            raise FieldError("username", "password_env needs a username")
        if self.ca_file and not self.tls:
            raise FieldError("ca_file", "a CA file needs tls = true")
        return self
