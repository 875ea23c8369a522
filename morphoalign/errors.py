"""Exceptions and warnings for user-facing problems (bad files, bad values, stale results).

Library messages name the parameters of the function the caller called
(``points``, ``reference``), never command-line flags: the CLI renders
:class:`ParameterError` and :class:`StoredResultsMismatch` with its own
flags (``--points``, ``--reference``) through their ``parameter`` field.
"""

from __future__ import annotations

from typing import Any


class MorphoalignError(Exception):
    """A problem the user can fix; the CLI prints it as one line, no traceback."""


class ParameterError(MorphoalignError, ValueError):
    """A bad value of one parameter.

    Also a :class:`ValueError`, what numpy and scipy raise for a bad
    argument, so library callers can catch it as one.

    ``str()`` reads ``"<parameter>: <problem>"``; :meth:`render` puts another
    name (a command-line flag) in the parameter's place.

    Attributes
    ----------
    parameter : str
        The parameter's name as the function takes it, e.g. ``"points"``.
    problem : str
        What is wrong with the value, e.g. ``"must be at least 4, not 2"``.
    usage : bool
        The value itself is wrong (a usage error, exit code 2 on the command
        line); False for a value that is well formed but does not work here
        (a scheduler that does not answer; exit code 1).
    """

    def __init__(self, parameter: str, problem: str, *, usage: bool = True):
        self.parameter = parameter
        self.problem = problem
        self.usage = usage
        super().__init__(self.render(parameter))

    def render(self, name: str) -> str:
        """The message with ``name`` for the parameter."""
        return f"{name}: {self.problem}"


#: The next steps an :class:`AdvisedError` may advise, in the library's words (the CLI has its own for each).
ADVICE = {
    "align first": "align a collection into this folder first (align_collection)",
    "align again": "align the collection again (align_collection with the same folders)",
    "align to finish": "align the collection again to finish it (align_collection with the same folders)",
    "recursive": "recursive=True reads sub-folders",
}


class AdvisedError(MorphoalignError):
    """A problem with a known next step: ``reason`` says what is wrong, ``advice`` names the step.

    ``str()`` reads ``"<reason>; <step><end>"`` with the step in the
    library's words (:data:`ADVICE`); :meth:`render` puts another wording of
    it (a command to run, a flag to give) in its place.

    Attributes
    ----------
    reason : str
        What is wrong, e.g. ``"OUT: no results store (results.sqlite)"``.
    advice : str
        A key of :data:`ADVICE`.
    end : str
        What follows the step (a closing parenthesis).
    """

    def __init__(self, reason: str, advice: str, *, end: str = ""):
        if advice not in ADVICE:
            raise ValueError(f"advice must be one of {', '.join(ADVICE)}, not {advice!r}")
        self.reason = reason
        self.advice = advice
        self.end = end
        super().__init__(self.render(ADVICE[advice]))

    def render(self, step: str) -> str:
        """The message with ``step`` for the advice."""
        return f"{self.reason}; {step}{self.end}"


class StoredResultsMismatch(MorphoalignError):
    """An output folder holds results that the requested run cannot continue.

    Attributes
    ----------
    out : str
        The output folder.
    reason : str
        What differs, in words (when ``parameter`` is None).
    parameter : str, optional
        The result-changing parameter that differs.
    stored, requested
        Its stored and requested values.
    """

    ADVICE = "use another output folder or overwrite=True"

    def __init__(self, out, reason: str = "", *, parameter: str | None = None, stored: Any = None,
                 requested: Any = None):
        self.out = str(out)
        self.reason = reason
        self.parameter = parameter
        self.stored = stored
        self.requested = requested
        if parameter is not None:
            reason = f"existing results were computed with {parameter}={stored!r}, not {parameter}={requested!r}"
        super().__init__(f"{self.out}: {reason}; {self.ADVICE}")


class Interrupted(MorphoalignError):
    """A run stopped by the user (Ctrl-C); what it finished is kept.

    Attributes
    ----------
    saved, total : int
        Pairs stored so far, and all pairs of the run.
    out : str
        The output folder holding them.
    """

    def __init__(self, saved: int, total: int, out):
        self.saved, self.total, self.out = int(saved), int(total), str(out)
        super().__init__(f"interrupted: {self.saved} of {self.total} pairs saved in {self.out}; "
                         "run the same command to resume")


class MorphoalignWarning(UserWarning):
    """A result that may be unreliable; the CLI prints it as one ``warning:`` line."""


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
