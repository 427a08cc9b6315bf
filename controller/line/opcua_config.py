"""``[opcua]`` of station.toml: the OPC UA PackML server (OPC 30050), off by default.

    [opcua]
    enabled = false
    endpoint = "opc.tcp://127.0.0.1:4840/chipcell/"   # loopback by default
    certificate = ""            # server certificate (PEM or DER); required off loopback
    private_key = ""            # its private key (PEM); required off loopback
    allow_anonymous_read = true # anonymous sessions may browse, read and subscribe
    anonymous_commands_on_loopback = true
                                # on a loopback endpoint anonymous sessions may also call the
                                #   state methods (as the control API needs no token there);
                                #   off loopback anonymous sessions never write nor call
    manufacturer = "chipcell"   # Machinery identification (OPC 40001-1)
    model = "chipcell die-attach station"
    serial_number = ""          # "" = the station id
    [[opcua.users]]             # user name / password logins
    name = "line"
    password_env = "CHIPCELL_OPCUA_LINE"   # environment variable holding the password
    role = "operator"           # "operator": read and call the methods; "viewer": read only

Security: on a loopback endpoint the server offers no-security and, with a certificate, also
Basic256Sha256 Sign&Encrypt. Off loopback it offers only Basic256Sha256 Sign&Encrypt, and it
refuses to start without ``certificate``, ``private_key`` and at least one ``[[opcua.users]]``
entry (:class:`OpcUaConfigError`, naming the key). Relative paths are relative to the folder
of station.toml. Passwords never live in station.toml: each user names the environment
variable that holds it, checked when the server starts.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Literal
from urllib.parse import urlsplit

from pydantic import Field, model_validator

from controller.netaddr import is_loopback
from drivers.config_model import ConfigModel, FieldError, NonEmptyStr

__all__ = ["OpcUaConfig", "OpcUaConfigError", "OpcUaUser", "endpoint_host_port"]


class OpcUaConfigError(ValueError):
    """``[opcua]`` cannot be served as configured (message starts with the dotted key): a
    missing certificate or user off loopback, an unreadable file, an unset password variable."""


class OpcUaUser(ConfigModel):
    """One login: ``name``, ``password_env`` (variable holding the password), ``role``."""

    name: NonEmptyStr
    password_env: NonEmptyStr
    role: Literal["operator", "viewer"] = "operator"



def endpoint_host_port(url: str) -> tuple[str, int]:
    """(host, port) of an ``opc.tcp://host:port/path`` URL; ValueError naming what is wrong."""
    parts = urlsplit(url)
    if parts.scheme != "opc.tcp":
        raise ValueError(f"must be an opc.tcp:// URL, got {url!r}")
    if not parts.hostname:
        raise ValueError(f"has no host: {url!r}")
    try:
        port = parts.port
    except ValueError as exc:
        raise ValueError(f"bad port in {url!r}") from exc
    if port is None or not 1 <= port <= 65535:
        raise ValueError(f"needs a port 1..65535, got {url!r}")
    return parts.hostname, port


class OpcUaConfig(ConfigModel):
    """The OPC UA server; see the module doc for every key."""

    enabled: bool = False
    endpoint: str = "opc.tcp://127.0.0.1:4840/chipcell/"
    certificate: str = ""
    private_key: str = ""
    allow_anonymous_read: bool = True
    anonymous_commands_on_loopback: bool = True
    manufacturer: NonEmptyStr = "chipcell"
    model: NonEmptyStr = "chipcell die-attach station"
    serial_number: str = ""
    users: list[OpcUaUser] = Field(default_factory=list)

    @model_validator(mode="after")
    def _check(self) -> OpcUaConfig:
        try:
            host, _port = endpoint_host_port(self.endpoint)
        except ValueError as exc:
            raise FieldError("endpoint", str(exc)) from exc
        names = [u.name for u in self.users]
        for name in names:
            if names.count(name) > 1:
                raise FieldError("users", f"user {name!r} is listed twice")
        if bool(self.certificate) != bool(self.private_key):
            missing = "private_key" if self.certificate else "certificate"
            raise FieldError(missing, "certificate and private_key go together")
        if self.enabled and not is_loopback(host):
            for key in ("certificate", "private_key"):
                if not getattr(self, key):
                    raise FieldError(key, f"required when the endpoint ({host}) is not loopback "
                                          "(Basic256Sha256 Sign&Encrypt)")
            if not self.users:
                raise FieldError("users", f"at least one [[opcua.users]] login is required when "
                                          f"the endpoint ({host}) is not loopback")
        return self

    @property
    def loopback(self) -> bool:
        """Whether the endpoint's host is a loopback address."""
        return is_loopback(endpoint_host_port(self.endpoint)[0])

    def resolve_path(self, value: str, base: Path | None) -> Path:
        """``value`` as a path, relative ones under ``base`` (station.toml's folder)."""
        path = Path(value)
        return path if path.is_absolute() or base is None else base / path

    def passwords(self, environ: Mapping[str, str] | None = None) -> dict[str, str]:
        """user name -> password from each user's environment variable; OpcUaConfigError
        naming the user when a variable is not set or empty."""
        env = os.environ if environ is None else environ
        out: dict[str, str] = {}
        for i, user in enumerate(self.users):
            secret = env.get(user.password_env, "")
            if not secret:
                raise OpcUaConfigError(f"opcua.users[{i}].password_env: environment variable "
                                       f"{user.password_env} (password of {user.name!r}) is "
                                       "not set")
            out[user.name] = secret
        return out
