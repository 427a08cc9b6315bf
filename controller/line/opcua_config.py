"""``[opcua]`` of station.toml: the OPC UA PackML server (OPC 30050), off by default.

    [opcua]
    enabled = false
    endpoint = "opc.tcp://127.0.0.1:4840/chipcell/"   # loopback by default
"""

from __future__ import annotations

from drivers.config_model import ConfigModel


class OpcUaConfig(ConfigModel):
    """The OPC UA server: ``enabled``, ``endpoint`` URL."""

    enabled: bool = False
    endpoint: str = "opc.tcp://127.0.0.1:4840/chipcell/"
