"""One error type for bad input: it names the file and the problem."""

from __future__ import annotations

import os

__all__ = ["BTFFormatError"]


class BTFFormatError(ValueError):
    """Raised for unreadable or inconsistent input data.  ``str(err)`` is ``"<path>: <problem>"``."""

    def __init__(self, path, problem: str):
        self.path = os.fspath(path) if path is not None else None
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path else problem)
