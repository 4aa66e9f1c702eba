"""The native ops as torch.library custom ops: schema/fake/autograd checks, and torch.compile(fullgraph=True)
through a tracking-style step (rays -> samples -> hash encoding -> loss) matching eager, gradients included.

The compile test uses backend="aot_eager": it traces with fake tensors and AOTAutograd exactly as inductor
does (what the registration has to support), without inductor's C++ code generation, which takes ~45 s on
2 cores (measured: inductor gives the same loss to 2e-7 relative and the same gradients; benchmarks/history/kernels.md).
"""

from __future__ import annotations

import pytest
import torch

from slc2 import _backend
from slc2.ops import raysample as rs
from slc2.ops.hashgrid import HashGrid, HashGridConfig, hash_encode, level_layout

pytestmark = pytest.mark.skipif(
    not (_backend.has_native("hashgrid") and _backend.has_native("raysample")),
    reason=f"native kernels not built ({_backend.native().error or 'module built without them'})",
)

CFG = HashGridConfig(n_levels=4, features_per_level=2, log2_hashmap_size=10, base_resolution=4, per_level_scale=2.0)
INTR = (90.0, 95.0, 32.0, 24.0)
SAMPLING = rs.DepthSampling(n_uniform=8, n_surface=5, near=0.1, far=3.0, surface_range=0.1, perturb=True)


def _inputs():
    gen = torch.Generator().manual_seed(4)
    pix = torch.rand(64, 2, generator=gen) * torch.tensor([64.0, 48.0])
    depth = torch.rand(64, generator=gen) * 2.5 + 0.2
    params = torch.rand(level_layout(CFG).n_entries, 2, generator=gen) - 0.5
    c2w = torch.eye(4)
    c2w[:3, 3] = torch.tensor([0.1, -0.2, 0.3])
    return pix, depth, params, c2w


def _step(c2w, params, pix, depth, seed: int):
    rays = rs.rays_and_samples(pix, INTR, c2w, depth, SAMPLING, seed=seed)
    x = (rays.points.reshape(-1, 3) + 3.0) / 6.0  # into [0, 1]^3
    feat = hash_encode(x, params, CFG)
    t = rs.depth_guided_samples(depth, SAMPLING, seed=seed)
    return feat.square().sum() + (t * 1e-3).sum()


def test_opcheck_hash_encode_and_rays():
    pix, depth, params, c2w = _inputs()
    x = torch.rand(50, 3, generator=torch.Generator().manual_seed(1), requires_grad=True)
    lay = level_layout(CFG)
    args = (x, params.requires_grad_(True), [float(v) for v in lay.scale], [int(v) for v in lay.resolution],
            [int(v) for v in lay.offset], [int(v) for v in lay.size])
    torch.library.opcheck(torch.ops.slc2.hash_encode.default, args)
    c2w = c2w[None, :3].clone().requires_grad_(True)  # the op takes [P, 3, 4] blocks
    torch.library.opcheck(torch.ops.slc2.rays_and_samples.default,
                          (pix, list(INTR), c2w, depth, 7, 8, 5, 0.1, 3.0, 0.1))
    torch.library.opcheck(torch.ops.slc2.depth_samples.default, (depth, -1, 8, 5, 0.1, 3.0, 0.1))


def test_compiled_fullgraph_matches_eager():
    pix, depth, params, c2w = _inputs()
    compiled = torch.compile(_step, fullgraph=True, backend="aot_eager")
    results = []
    for fn in (_step, compiled):
        c = c2w.clone().requires_grad_(True)
        p = params.clone().requires_grad_(True)
        loss = fn(c, p, pix, depth, 11)
        loss.backward()
        results.append((loss.detach(), c.grad, p.grad))
    for what, a, b in zip(("loss", "d/dc2w", "d/dparams"), *results):
        assert torch.equal(a, b), f"{what}: compiled differs from eager by {float((a - b).abs().max())}"
    # A new seed is a new input value, not a recompilation trigger that breaks the graph.
    c = c2w.clone().requires_grad_(True)
    assert torch.isfinite(compiled(c, params, pix, depth, 12))


def test_hashgrid_module_compiles_with_the_functional_path():
    """While compiling, HashGrid uses the functional op (the in-place .grad path is eager only): the table
    gradient arrives through autograd and equals the eager one."""
    torch.manual_seed(0)
    grid = HashGrid(CFG)
    x = torch.rand(300, 3, generator=torch.Generator().manual_seed(2))
    (grid(x).square().sum()).backward()
    eager = grid.params.grad.clone()
    grid.params.grad = None
    compiled = torch.compile(lambda xx: grid(xx).square().sum(), fullgraph=True, backend="aot_eager")
    compiled(x).backward()
    torch.testing.assert_close(grid.params.grad, eager, rtol=0, atol=0)


def test_constant_results_are_marked_as_dynamo_marks_them():
    """slc2.ops._dispatch.constant_result marks functions without importing torch._dynamo (start-up time);
    the mark must be the one dynamo's own decorator sets, or traced code would re-run the host-side lookups.
    A slc2 command's import leaves torch._dynamo unloaded."""
    import json
    import subprocess
    import sys

    code = ("import json, sys, slc2.app.pipeline, slc2.ops.hashgrid as h, slc2.ops._dispatch as d\n"
            "def g():\n    return 1\n"
            "print(json.dumps(['torch._dynamo' in sys.modules, h._cfg_levels._dynamo_marked_constant,\n"
            "    d.resolve._dynamo_marked_constant, sorted(vars(d.constant_result(g)).items())]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    loaded, cfg_levels, resolve, ours = json.loads(r.stdout)
    assert (loaded, cfg_levels, resolve) == (False, True, True)
    import torch._dynamo

    def f():
        return 1

    assert sorted(vars(torch._dynamo.assume_constant_result(f)).items()) == [tuple(kv) for kv in ours]
