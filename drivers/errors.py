"""The drivers' exception tree. Each class says when it is raised; causes are chained with ``from``.

Every error a driver raises is a :class:`DriverError` (or, for bad configuration, a
:class:`DriverConfigError`, which is a ``ValueError``), never a library's own exception.
"""

from __future__ import annotations

from collections.abc import Mapping


class DriverError(Exception):
    """Base of every error raised by a driver while talking to hardware."""


class CommunicationTimeout(DriverError, TimeoutError):  # noqa: N818 (names fixed by the contract)
    """No (valid) reply from ``part`` within the timeout, after the configured retries."""

    def __init__(self, message: str, part: str = "") -> None:
        super().__init__(message)
        self.part = part


class MotionTimeout(CommunicationTimeout):
    """The drive answers, but a move or homing of ``part`` did not finish within its timeout."""


class ProtocolError(DriverError):
    """A garbled or unexpected reply from ``part`` (wrong length, wrong echo, bad state)."""

    def __init__(self, message: str, part: str = "") -> None:
        super().__init__(message)
        self.part = part


class ModbusExceptionError(ProtocolError):
    """A Modbus exception reply. ``part`` is the drive name, ``register`` the role and hex
    address (e.g. ``"target_position@0x005C"``), ``code`` the Modbus exception code."""

    def __init__(self, message: str, part: str, register: str, code: int) -> None:
        super().__init__(message, part)
        self.register = register
        self.code = code


class DriveAlarm(DriverError):  # noqa: N818 (names fixed by the contract)
    """The drive of ``axis`` is in alarm / fault (a Modbus alarm code or a CANopen EMCY / fault
    state). ``code`` is the drive's alarm or error code, ``text`` its meaning."""

    def __init__(self, axis: str, code: int, text: str) -> None:
        super().__init__(f"axis {axis}: drive alarm 0x{code:04X} ({text})")
        self.axis = axis
        self.code = code
        self.text = text


class MotionCancelled(DriverError):  # noqa: N818 (names fixed by the contract)
    """A wait on ``axis`` (``wait_in_position``, ``home``, ``wait_all``) was cancelled: its
    ``cancel`` event was set. Raised at the next poll; the axis itself is not stopped (whoever
    set the event stops the drives). Also raised by a move being started on ``axis`` when a
    stop from another thread overtakes it (nothing more of that move is sent)."""

    def __init__(self, axis: str, message: str = "") -> None:
        super().__init__(message or f"axis {axis}: wait cancelled")
        self.axis = axis


class LimitViolation(DriverError, ValueError):  # noqa: N818 (names fixed by the contract)
    """A move of ``axis`` to ``target`` outside its soft ``limits`` (min, max); nothing was sent."""

    def __init__(self, axis: str, target: float, limits: tuple[float, float]) -> None:
        super().__init__(
            f"axis {axis}: target {target:g} is outside the soft limits "
            f"[{limits[0]:g}, {limits[1]:g}]; nothing sent"
        )
        self.axis = axis
        self.target = target
        self.limits = limits


class NotHomed(DriverError):  # noqa: N818 (names fixed by the contract)
    """A move of ``axis`` asked for before the axis was homed; nothing was sent."""

    def __init__(self, axis: str) -> None:
        super().__init__(f"axis {axis} is not homed: home it before moving; nothing sent")
        self.axis = axis


class InterlockViolation(DriverError):  # noqa: N818 (names fixed by the contract)
    """A move refused by an interlock (X/Y leaving the safe window while Z is down, Z going
    down while X/Y move); nothing was sent."""

    def __init__(self, message: str, axis: str = "") -> None:
        super().__init__(message)
        self.axis = axis


class IoBoardError(ProtocolError):
    """The IO board answered ERR (``code`` is its error code, e.g. ``"E06"``), or its replies
    stayed garbled (bad checksum: ``code`` ``"E01"``) after the retries."""

    def __init__(self, message: str, code: str, part: str = "io") -> None:
        super().__init__(message, part)
        self.code = code


class CameraError(DriverError):
    """``camera`` delivered no frame, or a frame that does not decode."""

    def __init__(self, message: str, camera: str) -> None:
        super().__init__(message)
        self.camera = camera


class CameraTimeout(CameraError, TimeoutError):  # noqa: N818 (a TimeoutError, like CommunicationTimeout)
    """``camera`` did not answer a trigger (or did not open) within the timeout."""


class StationConnectError(DriverError):
    """Connecting a station failed; ``failures`` maps every failed part name to its error."""

    def __init__(self, failures: Mapping[str, Exception]) -> None:
        self.failures: dict[str, Exception] = dict(failures)
        lines = "; ".join(f"{name}: {exc}" for name, exc in self.failures.items())
        super().__init__(f"{len(self.failures)} part(s) failed to connect: {lines}")


class DriverConfigError(ValueError):
    """Bad driver configuration; the message starts with the dotted key at fault."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
