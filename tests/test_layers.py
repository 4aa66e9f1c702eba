"""The layering is a contract (pyproject.toml's [tool.importlinter], README "Layers"): imports point down
geometry < data < ops < model < loop < slam < eval < app < commands < cli, loop/ never imports the system, and
no subpackage imports in a circle. import-linter (``lint-imports``) checks it on the source tree."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _lint(src: Path, config: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not os.path.exists(exe):
        pytest.fail("lint-imports not found: install the test extra (pip install '.[test]')")
    env = dict(os.environ, PYTHONPATH=str(src))
    return subprocess.run([exe, "--config", str(config), "--no-cache"], cwd=src, env=env,
                          capture_output=True, text=True, timeout=120)


def test_layer_contracts_hold():
    r = _lint(ROOT / "python", ROOT / "pyproject.toml")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


@pytest.mark.parametrize("module, line, contract", [
    # the system reaching up into its judge (the cycle this contract removed)
    ("slam/tracker.py", "from ..eval.trajectory import evaluate_trajectory", "layers"),
    # the method reaching into the system
    ("loop/vlad.py", "from ..slam.keyframes import KeyframeHierarchy", "loop-closure method"),
])
def test_an_upward_import_breaks_a_contract(tmp_path, module, line, contract):
    """The contracts can fail: one import added against the layering in a copy of the tree is reported."""
    src = tmp_path / "python"
    shutil.copytree(ROOT / "python" / "slc2", src / "slc2", ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    path = src / "slc2" / module
    path.write_text(path.read_text() + f"\n\ndef _upward():\n    {line}\n")
    r = _lint(src, ROOT / "pyproject.toml")
    assert r.returncode == 1, r.stdout[-3000:]
    assert "BROKEN" in r.stdout and contract in r.stdout.replace("\n", " "), r.stdout[-3000:]
