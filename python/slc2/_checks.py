"""Ranges of configuration fields, declared next to the field they check.

A field's range is dataclass metadata: ``iters: int = ranged(10, at_least(0))``. The YAML loader
(:func:`slc2.slam.config.load_config`) reads it and refuses a value outside with ``"<key>: must be <text>,
got <value>"``; the text is the one a user reads, so each helper writes it the way the docs do.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

__all__ = ["Check", "at_least", "check_of", "greater_than", "one_of", "ranged", "satisfies", "within"]


class Check(NamedTuple):
    """A predicate over a field's value and the range it accepts, as text (``">= 0"``, ``"in (0, 1]"``)."""

    ok: Callable[[Any], bool]
    text: str


def _note(text: str, note: str) -> str:
    return f"{text} ({note})" if note else text


def at_least(low, note: str = "") -> Check:
    """``value >= low``."""
    return Check(lambda v: v >= low, _note(f">= {low}", note))


def greater_than(low, note: str = "") -> Check:
    """``value > low``."""
    return Check(lambda v: v > low, _note(f"> {low}", note))


def within(interval: str, note: str = "") -> Check:
    """``value`` in an interval written as in maths: ``"[0, 1)"``, ``"(0, 180]"``."""
    lo_open, hi_open = interval[0] == "(", interval[-1] == ")"
    lo, hi = (float(x) for x in interval[1:-1].split(","))

    def ok(v) -> bool:
        return (lo < v if lo_open else lo <= v) and (v < hi if hi_open else v <= hi)

    return Check(ok, _note(f"in {interval}", note))


def one_of(*choices) -> Check:
    """``value`` is one of ``choices`` (written ``"a, b or c"``)."""
    names = [str(c) for c in choices]
    text = names[0] if len(names) == 1 else ", ".join(names[:-1]) + " or " + names[-1]
    return Check(lambda v: v in choices, text)


def satisfies(ok: Callable[[Any], bool], text: str) -> Check:
    """Any other rule, with the text that states it."""
    return Check(ok, text)


def ranged(default, check: Check, **field_kwargs):
    """A dataclass field with ``default`` whose values must pass ``check``."""
    return dataclasses.field(default=default, metadata={"check": check}, **field_kwargs)


def check_of(f: dataclasses.Field) -> Check | None:
    """The range a field declared with :func:`ranged`, or None."""
    return f.metadata.get("check")
