"""Pseudo-terminal endpoints without socat.

A :class:`PtyEndpoint` opens one pty pair, puts it in raw mode and exposes a stable symlink to
the slave side: the path a client (a driver, ``pyserial``, python-can ``slcan``) opens as if it
were a serial port. The simulated device reads and writes the master side.

The slave fd stays open on our side, so reads on the master do not fail with EIO while no
client is attached. A pty ignores baud rate: :meth:`PtyEndpoint.write` can add the wire time a
real line would take (``baudrate`` 10 bits per byte), when asked.
"""

from __future__ import annotations

import contextlib
import os
import select
import time
import tty


class PtyEndpoint:
    """The device side of a pseudo-terminal; ``path`` is what clients open."""

    def __init__(self, link_path: str | None = None, baudrate: int | None = None) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._master)
        tty.setraw(self._slave)
        os.set_blocking(self._master, False)
        self._slave_name = os.ttyname(self._slave)
        self._link = link_path
        if link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(link_path)
            os.symlink(self._slave_name, link_path)
        self.baudrate = baudrate
        self._closed = False

    @property
    def path(self) -> str:
        """Path a client opens: the symlink if one was asked for, else the slave tty name."""
        return self._link or self._slave_name

    @property
    def master_fd(self) -> int:
        return self._master

    def read(self, timeout: float) -> bytes:
        """Bytes the client wrote, waiting at most ``timeout`` s; b"" if none arrived."""
        if self._closed:
            return b""
        try:
            ready, _, _ = select.select([self._master], [], [], timeout)
        except (OSError, ValueError):  # closed under a reader thread that outlived close()
            return b""
        if not ready:
            return b""
        try:
            return os.read(self._master, 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return b""

    def write(self, data: bytes) -> None:
        """Send bytes to the client, paced like a real line if ``baudrate`` is set."""
        if self._closed:
            return
        if self.baudrate:
            time.sleep(len(data) * 10.0 / self.baudrate)
        view = memoryview(data)
        deadline = time.monotonic() + 1.0
        while view and time.monotonic() < deadline:
            try:
                n = os.write(self._master, view)
                view = view[n:]
            except BlockingIOError:
                select.select([], [self._master], [], 0.05)
            except OSError:
                return

    def close(self) -> None:
        """Close both sides and remove the symlink. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self._link is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self._link)

    def __enter__(self) -> PtyEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
