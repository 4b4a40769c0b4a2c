"""Exceptions that carry a clear, user-facing message."""


class TorchtrackError(Exception):
    """Base class for errors a user can act on (bad file, bad input)."""


class DataFileError(TorchtrackError):
    """A data file is missing, truncated, corrupted or of the wrong version."""

    def __init__(self, path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")
