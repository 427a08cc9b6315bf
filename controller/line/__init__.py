"""Interfaces to the factory line, each a thin adapter over
:class:`controller.station.access.StationAccess`: OPC UA PackML (:mod:`.opcua`), SECS/GEM
(:mod:`.secs`), MQTT fleet data (:mod:`.mqtt`). Each is optional in station.toml (its own
section, ``enabled = false`` by default) and started with the controller when enabled."""
