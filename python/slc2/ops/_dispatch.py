"""Backend choice as seen from traced code: the op modules resolve ``backend=`` through here."""

from __future__ import annotations

import sys

import torch

from .. import _backend


def constant_result(fn):
    """:func:`torch.compiler.assume_constant_result` without importing ``torch._dynamo`` at start-up (2.2 s of
    the 6 s a ``slc2`` command spent importing, measured 2026-12-21): the decorator only marks ``fn`` with the
    attribute dynamo reads when it traces a call (torch 2.1 to 2.13; tests/test_torch_library.py checks that
    dynamo's own decorator sets the same mark). Once dynamo is loaded, its decorator is used."""
    if "torch._dynamo" in sys.modules:
        return torch.compiler.assume_constant_result(fn)
    fn._dynamo_marked_constant = True
    return fn


@constant_result
def resolve(family: str, requested: str | None, device: str) -> str:
    """:func:`slc2._backend.resolve`, as a constant for ``torch.compile``: traced code calls it once while
    tracing and bakes the answer into the graph (loading and probing the native module is host-side Python
    that cannot be traced). Eager calls are plain calls."""
    return _backend.resolve(family, requested, device)
