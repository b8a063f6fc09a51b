"""The one error type of the recording format: it names the file and, where known, the line."""
from __future__ import annotations

from pathlib import Path


class RecordingError(ValueError):
    """A recording that breaks the v1 contract.

    ``file`` is the offending file (path or name inside the recording), ``line`` its
    1-based line number for line-oriented files (frames.jsonl, poses.jsonl).
    """

    def __init__(self, message: str, file: str | Path | None = None, line: int | None = None):
        self.message = message
        self.file = str(file) if file is not None else None
        self.line = line
        where = self.file or "recording"
        if line is not None:
            where = f"{where} line {line}"
        super().__init__(f"{where}: {message}")
