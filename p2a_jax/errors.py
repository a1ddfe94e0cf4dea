"""Exceptions a user can cause. The CLI prints each as one line and exits with status 2."""

from __future__ import annotations


class P2AError(Exception):
    """Base of every error a user can cause by their input (map, problem, settings)."""


class MapError(P2AError):
    """A map file that cannot be used, with the place and what to change.

    Attributes:
      source: file name (or `<string>`) the text came from.
      line: 1-based line number, or None when the problem is the file as a whole.
      reason: what is wrong and how to fix it.
    """

    def __init__(self, source: str, line: int | None, reason: str):
        self.source, self.line, self.reason = source, line, reason
        where = source if line is None else f"{source}:{line}"
        super().__init__(f"{where}: {reason}")


class InfeasibleProblem(P2AError):
    """A start or goal that is not in free space (inside an inflated block or the boundary)."""


class PlanningFailed(P2AError):
    """No collision-free path or trajectory was found within the budget."""


class InputError(P2AError):
    """Any other bad user input (a file that cannot be read, a malformed CSV or gains file)."""


def missing_file(path) -> InputError:
    """The error for an input file that does not exist (one message wherever it is found)."""
    return InputError(f"{path}: no such file; check the path")
