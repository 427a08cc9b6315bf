"""Project-wide fixtures: every test fails if it leaks a thread, a socket or a child process."""

from __future__ import annotations

import gc
import os
import threading
import time
from collections.abc import Iterator

import pytest


def _open_sockets() -> set[str]:
    """Inode names of sockets this process holds open (Linux /proc)."""
    found: set[str] = set()
    fd_dir = "/proc/self/fd"
    for name in os.listdir(fd_dir):
        try:
            target = os.readlink(os.path.join(fd_dir, name))
        except OSError:
            continue
        if target.startswith("socket:"):
            found.add(target)
    return found


def _children() -> set[int]:
    """PIDs of live (non-zombie) child processes of this process."""
    pids: set[int] = set()
    me = os.getpid()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        state, ppid = fields[0], int(fields[1])
        if ppid == me and state != "Z":
            pids.add(int(entry))
    return pids


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Fail the test if it leaves a thread, socket or child process behind (2 s grace)."""
    threads_before = set(threading.enumerate())
    sockets_before = _open_sockets()
    children_before = _children()
    yield
    deadline = time.monotonic() + 2.0
    gc.collect()  # an unreferenced socket object is closed by the collector: not a leak
    while True:
        threads = {t for t in threading.enumerate() if t not in threads_before and t.is_alive()}
        sockets = _open_sockets() - sockets_before
        children = _children() - children_before
        if not (threads or sockets or children) or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    problems = []
    if threads:
        problems.append(f"leaked threads: {sorted(t.name for t in threads)}")
    if sockets:
        problems.append(f"leaked sockets: {len(sockets)}")
    if children:
        problems.append(f"leaked child processes: {sorted(children)}")
    if problems:
        pytest.fail("; ".join(problems), pytrace=False)
