"""YAML errors as one line a user can act on (a ``--config`` file, a folder layout's ``intrinsics.yaml``)."""

from __future__ import annotations

__all__ = ["yaml_error_text"]


def yaml_error_text(exc: Exception) -> str:
    """``line L, column C: not valid YAML (problem)`` for a ``yaml.YAMLError``, 1-based like an editor's status
    bar, where the parser gives a position (``yaml.MarkedYAMLError.problem_mark``, 0-based); without one,
    ``not valid YAML (first line of the message)``. The caller puts the file name in front."""
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or (str(exc).splitlines() or [type(exc).__name__])[0]
    context = getattr(exc, "context", None)
    what = f"{context}: {problem}" if context else problem
    if mark is None:
        return f"not valid YAML ({what})"
    return f"line {mark.line + 1}, column {mark.column + 1}: not valid YAML ({what})"
