"""The fused native field (slc2.ops.field, csrc/field) against its torch twin (SceneField's torch path): forward and
backward on random inputs for every architecture the presets use and odd ones, the three call paths (mapping's
in-place table gradient, tracking's frozen map through the forward's Jacobian, the functional op), thread-count
independence, the two instruction-set builds, the torch.library registration, backend selection, and a trained map.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from slc2 import _backend
from slc2.model.field import FieldConfig, SceneField

needs_field = pytest.mark.skipif(
    "cpu" not in _backend.available("field"),
    reason=f"native fused field not built ({_backend.native().error or 'module built without the field part'})",
)

BOUNDS = np.array([[-1.0, -0.5, 0.0], [1.0, 1.5, 2.0]])
ARCHS = {
    "cpu-preset": FieldConfig(),  # ColorNet 2 hidden layers
    "paper": FieldConfig(color_layers=1),
    "semantic": FieldConfig(n_classes=7),
    "odd": FieldConfig(n_levels=5, features_per_level=4, log2_hashmap_size=10, base_resolution=4, oneblob_bins=5,
                       hidden=24, geo_feature=7, geo_layers=2, color_layers=0, sem_layers=1, n_classes=3),
}


def _field(cfg: FieldConfig, seed: int = 0) -> SceneField:
    torch.manual_seed(seed)
    f = SceneField(cfg, BOUNDS)
    with torch.no_grad():  # codes well away from tcnn's 1e-4 start, so the table matters
        f.grid.params.uniform_(-0.3, 0.3)
    return f


def _points(n: int, seed: int) -> torch.Tensor:
    """World points, a tenth of them outside the bounds (the clamp and its zero gradient)."""
    gen = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(BOUNDS[0], dtype=torch.float32), torch.tensor(BOUNDS[1], dtype=torch.float32)
    u = torch.rand(n, 3, generator=gen)
    u[: n // 10] = u[: n // 10] * 1.4 - 0.2
    return lo + u * (hi - lo)


def _step(field: SceneField, backend: str, x: torch.Tensor, path: str, seed: int = 1) -> dict:
    """Outputs and every gradient of one forward + backward along ``path``: mapping (table, weights and x),
    tracking (x only, map frozen) or functional (mapping through the functional op's dense table gradient)."""
    train = path != "tracking"
    field.grid.accumulate_grad = path != "functional"
    for p in field.parameters():
        p.requires_grad_(train)
        p.grad = None
    field.grid.touched.zero_()
    xi = x.detach().clone().requires_grad_(True)
    out = field(xi, semantics=True, backend=backend)
    gen = torch.Generator().manual_seed(seed)
    loss = sum((v * torch.randn(v.shape, generator=gen)).sum() for v in out.values())
    loss.backward()
    res = {f"out_{k}": v.detach().clone() for k, v in out.items()}
    res["grad_x"] = xi.grad.clone()
    for n, p in field.named_parameters():
        if p.grad is not None:
            res[f"grad_{n}"] = p.grad.clone()
    if path == "mapping":
        res["touched"] = field.grid.touched.clone()
    for p in field.parameters():
        p.requires_grad_(True)
        p.grad = None
    field.grid.accumulate_grad = True
    return res


def _assert_close(a: dict, b: dict, rtol: float) -> None:
    assert set(a) == set(b)
    for k in a:
        if a[k].dtype == torch.uint8:
            assert torch.equal(a[k], b[k]), k
            continue
        scale = float(b[k].abs().max().clamp_min(1e-12))
        err = float((a[k] - b[k]).abs().max())
        assert err <= rtol * scale, f"{k}: max |native - twin| {err:.3g} > {rtol} x {scale:.3g}"


@needs_field
@pytest.mark.parametrize("arch", list(ARCHS))
@pytest.mark.parametrize("path", ["mapping", "tracking", "functional"])
@pytest.mark.parametrize("kept", [False, True], ids=["recompute", "kept"])
def test_fused_matches_twin_forward_and_backward(arch, path, kept, monkeypatch):
    # kept: the forward keeps the activations and (tracking) the codes' Jacobian for the backward
    from slc2.ops import field as fused

    monkeypatch.setattr(fused, "KEEP_ACTIVATIONS", kept)
    monkeypatch.setattr(fused, "TRACKING_JACOBIAN", kept)
    field = _field(ARCHS[arch])
    x = _points(3000, seed=3)
    nat, twin = _step(field, "cpu", x, path), _step(field, "torch", x, path)
    assert "grad_x" in nat and ("grad_grid.params" in nat) == (path != "tracking")
    _assert_close(nat, twin, rtol=2e-5)
    # Outside the bounds the clamp passes no gradient along the clamped axis.
    u = field.normalise(x)
    out = (u < 0) | (u > 1)
    assert out.any() and torch.all(nat["grad_x"][out] == 0)


@needs_field
def test_fused_gradients_are_not_trivially_equal():
    # The comparison above could pass with both sides wrong in the same way only if they shared code: they share
    # the hash-grid kernel, so check the MLP part against a finite difference of the fused op itself.
    field = _field(ARCHS["paper"])
    x = _points(64, seed=5)
    w = field.color[0].weight
    with torch.no_grad():
        base = field(x, backend="cpu")["rgb"].double().sum()
        w[3, 7] += 1e-2
        up = field(x, backend="cpu")["rgb"].double().sum()
        w[3, 7] -= 1e-2
    field(x, backend="cpu")["rgb"].sum().backward()
    assert abs(float(w.grad[3, 7]) - float(up - base) / 1e-2) < 2e-2 * max(1.0, abs(float(w.grad[3, 7])))


@needs_field
def test_fused_results_do_not_depend_on_the_thread_count():
    field = _field(ARCHS["semantic"])
    x = _points(9000, seed=7)  # several weight-gradient groups and blocks per thread
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = {p: _step(field, "cpu", x, p) for p in ("mapping", "tracking")}
        torch.set_num_threads(2)
        two = {p: _step(field, "cpu", x, p) for p in ("mapping", "tracking")}
    finally:
        torch.set_num_threads(threads)
    for path in one:
        for k in one[path]:
            if k == "grad_x":
                # the hash grid's dL/dx sums its levels' partials per thread (hashgrid.h); the rest is fixed-order
                torch.testing.assert_close(one[path][k], two[path][k], rtol=1e-6, atol=1e-6)
            else:
                assert torch.equal(one[path][k], two[path][k]), (path, k)


@needs_field
def test_baseline_and_avx2_builds_agree():
    script = (
        "import torch, sys, json; sys.path.insert(0, %r); import test_field_native as t;"
        "r = t._step(t._field(t.ARCHS['semantic']), 'cpu', t._points(2000, 3), 'mapping');"
        "torch.save(r, sys.argv[1]); from slc2 import _backend; print(_backend.native_module().field_isa())"
    ) % os.path.dirname(__file__)
    out = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"slc2-field-isa-{os.getpid()}.pt")
    env = {**os.environ, "SLC2_FIELD_ISA": "baseline"}
    proc = subprocess.run([sys.executable, "-c", script, out], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "baseline"
    base = torch.load(out)
    os.unlink(out)
    here = _step(_field(ARCHS["semantic"]), "cpu", _points(2000, 3), "mapping")
    _assert_close(here, base, rtol=2e-5)


@needs_field
def test_torch_library_registration():
    from slc2.ops.field import field_arch, pack_weights
    from slc2.ops.hashgrid import _Levels

    for name, combos in (("semantic", ((False, False), (True, True))), ("odd", ((False, True),))):
        _opcheck(_field(ARCHS[name]), combos, field_arch, pack_weights, _Levels)


def _opcheck(field, combos, field_arch, pack_weights, _Levels):
    c = field.cfg
    arch = field_arch(field.grid.n_output_dims, c.oneblob_bins, c.geo_feature, c.hidden, c.geo_layers,
                      c.color_layers, c.sem_layers, c.n_classes)
    lv = _Levels.of(field.grid.layout)
    u = field.normalise(_points(40, seed=2)).detach().requires_grad_(True)
    weights = pack_weights([field.geo, field.color, field.sem]).detach().requires_grad_(True)
    layout = [list(lv.scale), list(lv.resolution), list(lv.offset), list(lv.size)]
    for want_jac, keep_acts in combos:
        table = field.grid.params.detach().clone().requires_grad_(not want_jac)
        torch.library.opcheck(torch.ops.slc2.field.default,
                              (u, table, weights, *layout, arch, True, want_jac, keep_acts))


@needs_field
def test_backend_selection(monkeypatch):
    field = _field(ARCHS["cpu-preset"])
    x = _points(500, seed=4)
    monkeypatch.setenv("SLC2_FIELD", "torch")
    assert _backend.field_backend("cpu") == "torch"
    with torch.no_grad():
        forced = field(x)["sdf"]
        assert torch.equal(forced, field(x, backend="torch")["sdf"])
    monkeypatch.setenv("SLC2_FIELD", "native")
    assert _backend.field_backend("cpu") == "cpu"
    assert _backend.field_backend("cuda") == "torch"  # no CUDA field kernel: the twin (on the hash grid's CUDA op)
    monkeypatch.setenv("SLC2_FIELD", "fast")
    with pytest.raises(ValueError, match="SLC2_FIELD"):
        _backend.field_backend("cpu")
    monkeypatch.delenv("SLC2_FIELD")
    with pytest.raises(ValueError, match="backend"):
        field(x, backend="cuda")
    rep = _backend.report()
    assert rep["field"]["backend"] == "cpu" and rep["field"]["isa"] in ("avx2+fma", "baseline")
    assert rep["backends"]["field"]["default"] == "cpu"


def test_native_request_without_the_kernel_warns_once_and_runs_the_twin():
    code = ("import warnings, torch, numpy as np; warnings.simplefilter('always');"
            "from slc2.model.field import SceneField, FieldConfig; from slc2 import _backend;"
            "f = SceneField(FieldConfig(), np.array([[0.,0,0],[1,1,1]]));"
            "print(_backend.field_backend('cpu'), _backend.field_backend('cpu'))")
    env = {**os.environ, "SLC2_BACKEND": "torch", "SLC2_FIELD": "native"}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["torch", "torch"]
    assert proc.stderr.count("SLC2_FIELD=native") == 1, proc.stderr


@needs_field
@pytest.mark.slow
def test_fused_matches_twin_on_a_trained_map_and_in_a_run(tmp_path):
    """A short cpu-preset run with each backend: the same accuracy (float rounding, amplified by 12 frames of
    optimisation, moves the poses by up to ~2 cm, as another seed does: ATE 0.87 / 0.78 cm with the twin / the
    fused op, 1.48 cm with the twin at seed 1), and on the trained map the fused op and the twin agree on outputs
    and gradients."""
    from slc2.app.pipeline import RunOptions, load_run, run_slam
    from slc2.data.synth import SynthConfig, synthesize

    seq = synthesize(tmp_path / "seq", SynthConfig(seed=1, frames=12, width=160, height=120))
    threads = torch.get_num_threads()
    runs = {}
    try:
        for be in ("torch", "native"):
            os.environ["SLC2_FIELD"] = be
            out = tmp_path / f"run-{be}"
            run_slam(RunOptions(dataset=str(seq), out=str(out), quiet=True, mesh=False, views=0, loop=False))
            runs[be] = out
    finally:
        os.environ.pop("SLC2_FIELD", None)
        torch.set_num_threads(threads)
    ate = {be: json.loads((runs[be] / "metrics.json").read_text())["ate_rmse_cm"] for be in runs}
    assert max(ate.values()) < 2.0 and abs(ate["torch"] - ate["native"]) < 0.5, ate
    slam, _ = load_run(runs["native"], str(seq))
    field = slam.field
    lo, hi = field.bounds  # the run's box is the first frame's plus a margin: its middle holds the room
    x = torch.as_tensor(lo + (hi - lo) * (0.4 + 0.2 * np.random.default_rng(0).random((4000, 3))),
                        dtype=torch.float32)
    for path in ("mapping", "tracking"):
        _assert_close(_step(field, "cpu", x, path), _step(field, "torch", x, path), rtol=5e-5)


def test_run_names_a_bad_slc2_field_and_exits_2(tmp_path):
    env = {**os.environ, "SLC2_FIELD": "fastest"}
    proc = subprocess.run([sys.executable, "-m", "slc2", "run", str(tmp_path), "--out", str(tmp_path / "out")],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1] == (
        "slc2 run: error: SLC2_FIELD: unknown value 'fastest' (allowed: torch, native, auto, or unset)")
    assert "Traceback" not in proc.stderr and not (tmp_path / "out").exists()
