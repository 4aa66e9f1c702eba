"""The package frame: native module loading, backend choice, the `slc2` command, fallbacks."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import slc2
from slc2 import _backend


def run_slc2(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "slc2", *args], capture_output=True, text=True, env=full_env, timeout=300
    )


def test_version_and_help():
    out = run_slc2("--version")
    assert out.returncode == 0
    assert out.stdout.strip() == f"slc2 {slc2.__version__}"
    helped = run_slc2("--help")
    assert helped.returncode == 0
    assert "info" in helped.stdout


def test_info_json_reports_native_module():
    out = run_slc2("info", "--json", env={"SLC2_BACKEND": ""})
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["version"] == slc2.__version__
    assert rep["native"]["loaded"] is True, rep["native"]
    assert rep["native"]["path"].endswith(".so")
    parts = rep["native"]["features"]["parts"]
    assert {"hashgrid", "raysample"} <= set(parts)
    for fam in ("hashgrid", "raysample"):
        assert rep["backends"][fam]["default"] == "cpu"
        assert rep["backends"][fam]["available"][:2] == ["torch", "cpu"]
    pg = rep["backends"]["posegraph"]
    assert ("ceres" in pg["available"]) == bool(rep["native"]["features"]["ceres"])
    assert pg["default"] == ("ceres" if rep["native"]["features"]["ceres"] else "torch")
    assert rep["threads"] == rep["torch"]["num_threads"] and rep["threads_source"] == "torch"


def test_info_reports_the_kernel_thread_budget():
    rep = json.loads(run_slc2("info", "--json", env={"SLC2_NUM_THREADS": "3"}).stdout)
    assert rep["threads"] == 3 and rep["threads_source"] == "SLC2_NUM_THREADS"
    rep = json.loads(run_slc2("info", "--json", env={"SLC2_NUM_THREADS": "", "OMP_NUM_THREADS": "1"}).stdout)
    assert rep["threads"] == 1 == rep["torch"]["num_threads"]
    bad = run_slc2("info", env={"SLC2_NUM_THREADS": "-2"})
    assert bad.returncode == 2, bad.stderr
    assert bad.stderr.strip().splitlines() == ["slc2 info: error: SLC2_NUM_THREADS: expected an integer >= 1, got '-2'"]


def test_unknown_slc2_backend_is_an_error_naming_the_variable():
    bad = run_slc2("info", "--json", env={"SLC2_BACKEND": "cuda-please"})
    assert bad.returncode == 2, bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "SLC2_BACKEND" in bad.stderr and "cuda-please" in bad.stderr
    assert bad.stdout == ""


def test_other_devices_use_the_torch_twin():
    for fam in ("hashgrid", "raysample"):
        assert _backend.default(fam, "mps") == "torch"
        assert _backend.default(fam, "xpu") == "torch"


def test_ceres_is_present_when_required():
    """CI sets SLC2_REQUIRE_CERES=1 (.ci/run): a build without Ceres must fail the suite there instead of the
    backend-comparison tests silently comparing torch with torch."""
    if os.environ.get("SLC2_REQUIRE_CERES") != "1":
        pytest.skip("SLC2_REQUIRE_CERES is not set")
    assert "ceres" in _backend.available("posegraph"), _backend.native().error or _backend.native().features


def test_info_text_mentions_every_family():
    out = run_slc2("info")
    assert out.returncode == 0, out.stderr
    for fam in _backend.FAMILIES:
        assert fam in out.stdout


def test_forced_torch_backend_hides_native():
    out = run_slc2("info", "--json", env={"SLC2_BACKEND": "torch"})
    assert out.returncode == 0, out.stderr
    rep = json.loads(out.stdout)
    assert rep["native"]["loaded"] is False
    assert "SLC2_BACKEND=torch" in rep["native"]["error"]
    for fam in ("hashgrid", "raysample"):
        assert rep["backends"][fam] == {"available": ["torch"], "default": "torch"}
    assert rep["backends"]["posegraph"]["default"] == "torch"
    assert "ceres" not in rep["backends"]["posegraph"]["available"]


def test_missing_native_warns_once_and_falls_back():
    code = (
        "import slc2._backend as b\n"
        "for _ in range(3):\n"
        "    b.native(); b.available('hashgrid'); b.default('raysample')\n"
        "print(b.default('hashgrid'), b.default('raysample'), b.default('posegraph'))\n"
    )
    env = dict(os.environ, SLC2_NATIVE_DIR="/nonexistent-slc2-build", SLC2_BACKEND="")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["torch", "torch", "torch"]
    assert out.stderr.count("native module unavailable") == 1, out.stderr
    assert "pure-torch fallbacks" in out.stderr


def test_resolve_rejects_unavailable_and_unknown():
    with pytest.raises(ValueError, match="unknown kernel family"):
        _backend.available("nope")
    with pytest.raises(ValueError, match="not available for hashgrid"):
        _backend.resolve("hashgrid", "tpu")
    assert _backend.resolve("hashgrid", None) == _backend.default("hashgrid")
    assert _backend.resolve("hashgrid", "torch") == "torch"


def test_cuda_usable_probes_the_module_and_falls_back_with_one_warning(monkeypatch):
    """A CUDA build whose kernels cannot launch (driver older than its runtime) is reported unusable, with
    one warning naming the reason, instead of every call raising later."""
    calls = []

    class FakeModule:
        def cuda_probe(self):
            calls.append(1)
            return "probe kernel: CUDA driver version is insufficient for CUDA runtime version"

    fake = _backend.NativeStatus(FakeModule(), "/fake/_native.so", None, {"cuda": True, "parts": ["hashgrid"]})
    monkeypatch.setattr(_backend, "native", lambda: fake)
    monkeypatch.setattr(_backend, "_torch_cuda", lambda: True)
    probe = _backend.cuda_usable.__wrapped__
    with pytest.warns(RuntimeWarning, match="driver version is insufficient"):
        assert probe() is False
    assert calls == [1]

    class GoodModule:
        def cuda_probe(self):
            return ""

    monkeypatch.setattr(_backend, "native", lambda: _backend.NativeStatus(GoodModule(), "/x", None, {"cuda": True}))
    assert probe() is True
