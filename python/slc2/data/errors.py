"""The one exception type of the dataset layer."""

from __future__ import annotations

from pathlib import Path


class DatasetError(ValueError):
    """A dataset file (or folder, or option) is missing, unreadable or inconsistent.

    The message always starts with the offending path, then says what is wrong, so a user can fix the file
    without reading a traceback.

    Attributes:
        path: the file or folder at fault.
        problem: what is wrong with it, in words.
    """

    def __init__(self, path: str | Path, problem: str):
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
