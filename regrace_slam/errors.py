"""The one exception type users see for bad input: its message names the file and the problem."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad or missing input data. The CLI prints the message on one line and exits non-zero."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)

    def __reduce__(self):  # survives pickling (the front-end process sends its errors to the parent)
        return (type(self), (self.path, self.problem))


class InputWarning(UserWarning):
    """A recoverable problem (points dropped, a metric that cannot be computed): the CLI shows it as
    one warning line and carries on."""
