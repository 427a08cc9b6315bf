"""Who may do what: token roles and the same-origin rule for state-changing requests.

Roles, weakest first: ``viewer`` (read) < ``operator`` (read, PackML commands, fault
acknowledge) < ``engineer`` (also mode changes). A request's role:

- ``Authorization: Bearer <token>`` matching the engineer token (or the all-access ``token``)
  -> engineer; matching the operator token -> operator; any other token -> 401;
- no token, from a loopback client, and no all-access ``token`` configured -> operator, and
  also engineer while no engineer token is configured (a role with no token is not protected
  on loopback); otherwise -> 401 (off loopback a token is always required).

Same origin: a state-changing request without a bearer token must not come from another
site's page. It is refused (403) when its ``Sec-Fetch-Site`` is neither ``same-origin`` nor
``none``, when its ``Origin`` is not this server's own (``http://<Host>``), or when its
``Host`` names neither a loopback address nor the bind address (a DNS-rebinding page). Non-browser
clients (the CLI, curl) send neither header and pass. A bearer token is never sent by a
browser on its own (it lives in the HMI's ``sessionStorage``), so a request carrying one is
not a cross-site forgery.
"""

from __future__ import annotations

import hmac
from collections.abc import Mapping
from dataclasses import dataclass
from enum import IntEnum

from controller.config import is_loopback

__all__ = ["AccessDenied", "Role", "TokenRoles", "check_same_origin"]


class Role(IntEnum):
    """Access levels, ordered: a higher role may do everything a lower one may."""

    VIEWER = 0
    OPERATOR = 1
    ENGINEER = 2

    @property
    def label(self) -> str:
        """Lower-case name (``"operator"``)."""
        return self.name.lower()


class AccessDenied(PermissionError):  # noqa: N818 (a refusal, carried to the HTTP status)
    """A request without the needed role (``status`` 401) or from another origin (403)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class TokenRoles:
    """The configured tokens (``""``: none). ``token`` is the all-access token of the first
    API version: when set, every request needs a token, even on loopback."""

    token: str = ""
    operator_token: str = ""
    engineer_token: str = ""

    @property
    def any_token(self) -> bool:
        """Whether any token is configured (required to bind off loopback)."""
        return bool(self.token or self.operator_token or self.engineer_token)

    def role_of(self, authorization: str | None, client_host: str | None) -> Role:
        """The role of a request with this ``Authorization`` header from ``client_host``;
        :class:`AccessDenied` (401) for a wrong token or a token-less request not allowed."""
        if authorization:
            scheme, _, value = authorization.partition(" ")
            given = value.strip()
            if scheme.lower() != "bearer" or not given:
                raise AccessDenied(401, "Authorization must be 'Bearer <token>'")
            for token, role in ((self.engineer_token, Role.ENGINEER),
                                (self.token, Role.ENGINEER),
                                (self.operator_token, Role.OPERATOR)):
                if token and hmac.compare_digest(given.encode(), token.encode()):
                    return role
            raise AccessDenied(401, "missing or wrong bearer token")
        if self.token:
            raise AccessDenied(401, "missing or wrong bearer token (api.token is set)")
        if client_host is None or not is_loopback(client_host):
            raise AccessDenied(401, "missing or wrong bearer token: off loopback a token "
                               "is required")
        return Role.OPERATOR if self.engineer_token else Role.ENGINEER


def _host_name(host: str) -> str:
    """The name part of a ``Host`` header (``[::1]:8765`` -> ``::1``)."""
    if host.startswith("["):
        return host[1:].split("]", 1)[0]
    return host.rsplit(":", 1)[0] if host.count(":") == 1 else host


def check_same_origin(headers: Mapping[str, str], has_token: bool,
                      bind_host: str | None = None) -> None:
    """Refuse (403) a token-less state-changing request from another site's page, or one
    whose ``Host`` is neither a loopback name nor ``bind_host`` (a DNS-rebinding page)."""
    if has_token:
        return
    host_name = _host_name(headers.get("host", ""))
    if host_name and not is_loopback(host_name) and host_name != bind_host:
        raise AccessDenied(403, f"request for host {host_name!r} refused: not this server's "
                           "address (send the bearer token)")
    site = headers.get("sec-fetch-site")
    if site is not None and site not in ("same-origin", "none"):
        raise AccessDenied(403, f"cross-site request refused (Sec-Fetch-Site: {site}); "
                           "send the bearer token or use the HMI on this server")
    origin = headers.get("origin")
    if origin is not None:
        host = headers.get("host", "")
        if origin.rstrip("/") not in (f"http://{host}", f"https://{host}"):
            raise AccessDenied(403, f"request from origin {origin!r} refused: not this "
                               f"server's origin (http://{host})")
