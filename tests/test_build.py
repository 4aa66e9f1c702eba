"""The native build's switches: CUDA and Ceres are optional unless forced on, and CUDA code always compiles
where nvcc exists (so it cannot rot on machines without a GPU)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# CMake configures and builds: the full tier only (the unit tier runs no CMake).
pytestmark = pytest.mark.slow


def _pybind11_dir() -> str:
    return subprocess.check_output([sys.executable, "-m", "pybind11", "--cmakedir"], text=True).strip()


def _ninja() -> str | None:
    """Ninja from PATH or, on a machine that has only the venv's (scripts/run.sh installs it), from there."""
    venv_ninja = Path(sys.executable).parent / "ninja"
    return shutil.which("ninja") or (str(venv_ninja) if venv_ninja.exists() else None)


def cmake_configure(build: Path, *defines: str, env: dict | None = None) -> subprocess.CompletedProcess:
    cmd = [
        "cmake", "-S", str(ROOT), "-B", str(build),
        f"-DPython_EXECUTABLE={sys.executable}", f"-Dpybind11_DIR={_pybind11_dir()}",
        *defines,
    ]
    ninja = _ninja()
    if ninja:
        cmd += ["-G", "Ninja", f"-DCMAKE_MAKE_PROGRAM={ninja}"]
    full_env = {k: v for k, v in os.environ.items() if k not in ("SLC2_CUDA", "SLC2_CERES", "SLC2_REQUIRE_CERES")}
    full_env.update(env or {})
    return subprocess.run(cmd, capture_output=True, text=True, env=full_env, timeout=600)


def cmake_build(build: Path, *targets: str) -> subprocess.CompletedProcess:
    cmd = ["cmake", "--build", str(build), "-j", "2"]
    for t in targets:
        cmd += ["--target", t]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=1500)


NO_NVCC = {"CUDACXX": "/nonexistent/nvcc"}


def test_cuda_forced_on_without_nvcc_fails_clearly(tmp_path):
    out = cmake_configure(tmp_path / "b", "-DSLC2_CUDA=ON", "-DSLC2_PARTS=hashgrid", env=NO_NVCC)
    assert out.returncode != 0
    assert "SLC2_CUDA=ON but no CUDA compiler was found" in out.stderr


def test_cuda_auto_without_nvcc_configures_without_cuda(tmp_path):
    out = cmake_configure(tmp_path / "b", "-DSLC2_CUDA=AUTO", "-DSLC2_PARTS=hashgrid", env=NO_NVCC)
    assert out.returncode == 0, out.stderr
    assert "cuda=OFF" in out.stdout


def test_bad_switch_value_is_rejected(tmp_path):
    out = cmake_configure(tmp_path / "b", "-DSLC2_CUDA=maybe", "-DSLC2_PARTS=hashgrid")
    assert out.returncode != 0
    assert "SLC2_CUDA must be AUTO, ON or OFF" in out.stderr


def test_required_ceres_turns_auto_into_on(tmp_path):
    """SLC2_REQUIRE_CERES=1 (CI) makes a missing Ceres a configure error instead of a quiet torch fallback."""
    out = cmake_configure(tmp_path / "b", "-DSLC2_CUDA=OFF", "-DCMAKE_DISABLE_FIND_PACKAGE_Ceres=TRUE",
                          env={"SLC2_REQUIRE_CERES": "1"})
    assert out.returncode != 0
    assert "SLC2_CERES=ON but Ceres/Eigen were not found" in out.stderr


def test_ceres_forced_on_but_missing_fails_clearly(tmp_path):
    out = cmake_configure(
        tmp_path / "b", "-DSLC2_CUDA=OFF", "-DSLC2_CERES=ON", "-DCMAKE_DISABLE_FIND_PACKAGE_Ceres=TRUE"
    )
    assert out.returncode != 0
    assert "SLC2_CERES=ON but Ceres/Eigen were not found" in out.stderr


def test_module_without_ceres_builds_and_reports_it(tmp_path):
    """A machine without libceres-dev still gets the CPU kernels; `slc2 info` says the pose graph lacks Ceres."""
    build = tmp_path / "b"
    out = cmake_configure(build, "-DSLC2_CUDA=OFF", "-DCMAKE_DISABLE_FIND_PACKAGE_Ceres=TRUE")
    assert out.returncode == 0, out.stderr
    assert "ceres=OFF" in out.stdout
    built = cmake_build(build, "_native")
    assert built.returncode == 0, built.stdout[-4000:] + built.stderr[-4000:]
    env = dict(os.environ, SLC2_NATIVE_DIR=str(build), SLC2_BACKEND="")
    info = subprocess.run(
        [sys.executable, "-m", "slc2", "info", "--json"], capture_output=True, text=True, env=env, timeout=300
    )
    assert info.returncode == 0, info.stderr
    rep = json.loads(info.stdout)
    assert rep["native"]["loaded"] and rep["native"]["features"]["ceres"] is False
    assert rep["native"]["features"]["parts"] == ["hashgrid", "raysample", "field"]
    assert rep["backends"]["posegraph"]["default"] == "torch"
    assert "ceres" not in rep["backends"]["posegraph"]["available"]
    assert rep["backends"]["hashgrid"]["default"] == "cpu"
    text = subprocess.run(
        [sys.executable, "-m", "slc2", "info"], capture_output=True, text=True, env=env, timeout=300
    )
    assert "built without Ceres" in text.stdout


def _nvcc() -> str | None:
    for cand in (os.environ.get("CUDACXX"), shutil.which("nvcc"), "/usr/local/cuda/bin/nvcc", "/usr/local/bin/nvcc"):
        if cand and os.path.exists(cand):
            return cand
    return None


@pytest.mark.skipif(_nvcc() is None, reason="no nvcc on this machine: the CUDA kernels cannot be compile-checked")
def test_cuda_kernels_compile(tmp_path):
    """Compile-only: every CUDA kernel builds for one architecture (no GPU is needed to compile)."""
    build = tmp_path / "cuda"
    out = cmake_configure(build, "-DSLC2_CUDA=ON", "-DCMAKE_CUDA_ARCHITECTURES=75", "-DSLC2_CERES=OFF",
                          f"-DCMAKE_CUDA_COMPILER={_nvcc()}")
    assert out.returncode == 0, out.stderr
    assert "cuda=ON" in out.stdout
    built = cmake_build(build, "slc2_cuda")
    assert built.returncode == 0, built.stdout[-6000:] + built.stderr[-4000:]
    objs = list(build.rglob("*.cu.o"))
    names = {o.name for o in objs}
    assert "cuda_probe.cu.o" in names
    for family in ("hashgrid", "raysample"):
        for cu in (ROOT / "csrc" / family).glob("*.cu"):
            assert f"{cu.name}.o" in names, f"{cu.name} was not compiled: {sorted(names)}"
