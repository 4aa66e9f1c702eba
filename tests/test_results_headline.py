"""benchmarks/RESULTS.md's headline is what benchmarks/results.py makes of benchmarks/results/*.json: current in
the tree, and a JSON that changes without the headline is reported by name."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "results.py"


def _check(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--check", *args], capture_output=True, text=True, timeout=60)


def test_headline_is_current():
    r = _check()
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_changed_result_names_its_table(tmp_path):
    results = tmp_path / "results"
    shutil.copytree(ROOT / "benchmarks" / "results", results)
    suite = json.loads((results / "test_suite.json").read_text())
    suite["tiers"]["full"]["pytest_seconds"] = 3600.0  # an hour: the 12-minute target would read "missed"
    (results / "test_suite.json").write_text(json.dumps(suite))
    r = _check("--results-dir", str(results))
    assert r.returncode == 1
    out = r.stdout + r.stderr
    assert "Test suite" in out and "SLAM: accuracy" not in out, out
