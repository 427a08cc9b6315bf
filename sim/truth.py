"""Atomic JSON ground-truth file: written to a temporary file beside it, then ``os.replace``d.

A reader never sees a half-written file: it gets either the previous or the new content.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import threading
from collections.abc import Mapping
from typing import Any


class TruthWriter:
    """Writes ground-truth snapshots to ``path`` atomically; thread-safe."""

    def __init__(self, path: str) -> None:
        directory = os.path.dirname(os.path.abspath(path))
        if not os.path.isdir(directory):
            raise FileNotFoundError(f"truth file directory {directory!r} does not exist")
        self.path = os.path.abspath(path)
        self._dir = directory
        self._lock = threading.Lock()
        self.writes = 0

    def write(self, truth: Mapping[str, Any]) -> None:
        """Replace the file with ``truth`` as JSON."""
        text = json.dumps(truth, indent=1, sort_keys=False)
        with self._lock:
            fd, tmp = tempfile.mkstemp(prefix=".truth-", suffix=".json", dir=self._dir)
            try:
                with os.fdopen(fd, "w", encoding="utf-8") as fh:
                    fh.write(text)
                    fh.write("\n")
                os.replace(tmp, self.path)
            except BaseException:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(tmp)
                raise
            self.writes += 1
