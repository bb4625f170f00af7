"""The one error type of the input stages: a bad input file, reported as one line."""
from __future__ import annotations

from pathlib import Path


class ScanError(ValueError):
    """A problem with one input file; ``str()`` is one line naming the file and the problem."""

    def __init__(self, path, reason: str):
        self.path = Path(path)
        self.reason = " ".join(str(reason).split())  # one line, whatever the cause said
        super().__init__(f"{self.path}: {self.reason}")
