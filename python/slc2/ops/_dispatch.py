"""Backend choice as seen from traced code: the op modules resolve ``backend=`` through here."""

from __future__ import annotations

import torch

from .. import _backend


@torch.compiler.assume_constant_result
def resolve(family: str, requested: str | None, device: str) -> str:
    """:func:`slc2._backend.resolve`, as a constant for ``torch.compile``: traced code calls it once while
    tracing and bakes the answer into the graph (loading and probing the native module is host-side Python
    that cannot be traced). Eager calls are plain calls."""
    return _backend.resolve(family, requested, device)
