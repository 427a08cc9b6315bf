"""Control API and operator HMI: FastAPI on uvicorn, in a thread of the controller process.

Endpoints (JSON; errors are ``{"ok": false, "error": "..."}``; the schema is at
``/openapi.json``):

- ``GET /status`` -> 200 the station status (state, mode, legal and allowed commands,
  interlocks, job, counters, UPH, current unit, last faults, software version);
- ``POST /command`` ``{"command": "hold"}`` (operator) -> 200 ``{"ok": true, "state": ...}``,
  409 refused by the state model (the reason names state and command), 400 unknown command;
- ``POST /mode`` ``{"mode": "manual"}`` (engineer) -> 200, 409 when the state forbids it;
- ``GET /events``: Server-Sent Events (:mod:`controller.api.events`);
- ``GET /faults``, ``POST /faults/{id}/ack`` (operator); ``GET /production``, ``/quality``,
  ``/wafer``, ``/calibration``, ``/recipes``, ``/vision``, ``/whoami``;
- ``GET /job``, ``POST /job/select`` ``{"recipe": "x.toml"}``, ``POST /job/start`` and
  ``POST /calibration/run`` (engineer) on a station that runs job after job
  (:mod:`controller.api.job_routes`; 409 with the reason when the state does not allow it);
- ``GET /camera/{top|bottom}.jpg`` and ``.mjpg``: the latest frame with the vision overlay;
- ``GET /``: the HMI (packaged HTML/CSS/JS, no CDN).

Bad input: 400 (bad JSON, wrong type, unknown or missing field), 401 (token), 403 (role,
cross-site), 404, 405, 408 (body too slow), 413 (body over the limit). Access rules:
:mod:`controller.api.auth`. Server: :class:`ControlApi` (:mod:`controller.api.server`).
"""

from controller.api.auth import AccessDenied, Role, TokenRoles
from controller.api.camera import CameraFeed
from controller.api.server import ApiConfigError, ControlApi, check_bind
from controller.station.access import journal_status

__all__ = ["AccessDenied", "ApiConfigError", "CameraFeed", "ControlApi", "Role",
           "TokenRoles", "check_bind", "journal_status"]
