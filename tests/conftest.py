"""Project-wide fixtures: every test fails if it leaks a thread, a socket or a child process.

The default run uses two pytest-xdist workers (``-n 2 --dist loadgroup`` in pyproject.toml):
the tests under ``tests/integration`` (simulators, brokers, browsers as subprocesses, several
timed over the wire) run one at a time on one worker, the rest on the other, which lowers its
own priority (nice 10) so that it takes only what the machine's tests leave of the CPU.
``-n 0`` runs everything in one process.
"""

from __future__ import annotations

import gc
import os
import threading
import time
from collections.abc import Iterator

import pytest

#: xdist groups: what starts subprocesses and times them, and what runs in-process
MACHINE_GROUP, IN_PROCESS_GROUP = "machine", "in-process"
#: niceness the in-process worker takes (it then runs nothing of the machine group)
IN_PROCESS_NICE = 10


@pytest.hookimpl(tryfirst=True)  # before xdist's own hook reads the groups
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Put every test in one of the two xdist groups (module doc)."""
    for item in items:
        machine = "integration" in item.path.parts
        item.add_marker(pytest.mark.xdist_group(MACHINE_GROUP if machine else IN_PROCESS_GROUP))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """On a worker of two or more, an in-process test lowers its worker's priority once: the
    two groups then run on different workers, so the machine group never runs niced."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers >= 2 and "integration" not in item.path.parts and os.nice(0) < IN_PROCESS_NICE:
        os.nice(IN_PROCESS_NICE - os.nice(0))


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
