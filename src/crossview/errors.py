"""Error types that decide the exit code.

`InputError` is the user's problem (bad file, bad config): exit code 2 with one
line naming the file and the problem. Anything else is ours: exit code 1.
"""
from __future__ import annotations

from pathlib import Path


class InputError(Exception):
    """Bad input or configuration. `path` is the file at fault, when there is one."""

    def __init__(self, message: str, path: str | Path | None = None):
        self.path = Path(path) if path is not None else None
        self.message = message
        super().__init__(self.line())

    def line(self) -> str:
        return f"{self.path}: {self.message}" if self.path is not None else self.message


class StageNotBuilt(InputError):
    """A pipeline verb whose implementation has not landed yet."""

    def __init__(self, stage: str):
        super().__init__(f"stage not built: {stage}")
        self.stage = stage
