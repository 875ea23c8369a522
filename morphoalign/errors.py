"""Exceptions for user-facing problems (bad files, bad options, stale results)."""


class MorphoalignError(Exception):
    """A problem the user can fix; the CLI prints it as one line, no traceback."""


class MeshError(MorphoalignError):
    """A mesh file that cannot be used; the message names the file and the reason."""

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


class PointFileError(MorphoalignError):
    """A point-set file (TPS, CSV, text) that cannot be used; the message names the file and the reason."""

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")
