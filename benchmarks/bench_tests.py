"""The test suite's wall time in both tiers, as CI runs it: `bash scripts/run.sh test` (the full suite) and
`bash scripts/run.sh test -m "not slow"` (the unit tier), with CI's environment (.ci/run), in a fresh clone by
default (what CI starts from: the clone installs its own .venv, which is timed separately).

    python benchmarks/bench_tests.py [--here] [--only full|unit] [--json P]

Targets (issue "the house in order"): full suite under 12 minutes, unit tier under 3 on a 2-core machine.
Timings are the machine's: take them while nothing else runs (the load is recorded before and after).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import ROOT, load_average, result_path, run_metadata, write_result  # noqa: E402

TIERS = {"full": [], "unit": ["-m", "not slow"]}
TARGET_S = {"full": 12 * 60, "unit": 3 * 60}
# pytest's closing line, e.g. "== 500 passed, 31 skipped, 7 warnings in 182.78s (0:03:02) =="
_SUMMARY = re.compile(r"(\d+ (?:passed|failed|skipped|errors?|deselected)[^\n]*?) in ([\d.]+)s")


def ci_env() -> dict:
    """The environment .ci/run gives the suite (shared data required, Ceres required, the browser test on)."""
    env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE", SLC2_REQUIRE_CERES="1", SLC2_REQUIRE_BROWSER="1")
    if (ROOT.parent / "shared" / "data").is_dir():
        env["SLC2_REQUIRE_SHARED_DATA"] = "1"
        env.setdefault("SLC2_SHARED_DATA", str(ROOT.parent / "shared" / "data"))
    return env


def parse_summary(text: str) -> dict:
    """Counts and pytest's own seconds from its closing line: ``{"passed", "failed", "skipped", ...,
    "pytest_seconds"}``; empty when the line is missing (a crash before the summary)."""
    found = _SUMMARY.findall(text)
    if not found:
        return {}
    counts, seconds = found[-1]
    out = {k: int(n) for n, k in re.findall(r"(\d+) (passed|failed|skipped|errors?|deselected)", counts)}
    out["pytest_seconds"] = float(seconds)
    return out


def run_tier(checkout: Path, tier: str, env: dict) -> dict:
    cmd = ["bash", "scripts/run.sh", "test", *TIERS[tier], "-p", "no:cacheprovider"]
    load = load_average()
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=checkout, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    res = {"command": " ".join(cmd), "returncode": r.returncode, "wall_seconds": round(wall, 1),
           "load_before": load, "load_after": load_average(), **parse_summary(r.stdout + r.stderr)}
    res["target_seconds"] = TARGET_S[tier]
    res["met"] = r.returncode == 0 and res.get("pytest_seconds", wall) < TARGET_S[tier]
    print(f"{tier}: exit {r.returncode}, {res.get('passed', '?')} passed, {res.get('failed', 0)} failed, "
          f"{res.get('pytest_seconds', wall):.0f} s of tests ({wall:.0f} s with setup)", file=sys.stderr)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--here", action="store_true", help="time this checkout instead of a fresh clone of HEAD")
    ap.add_argument("--only", choices=sorted(TIERS), action="append", help="one tier (repeatable; default both)")
    ap.add_argument("--json", type=Path, default=result_path("test_suite"), help="output (benchmarks/results/)")
    args = ap.parse_args(argv)
    meta = run_metadata("test_suite")
    env = ci_env()
    tmp = None
    checkout = ROOT
    setup = None
    if not args.here:
        tmp = Path(tempfile.mkdtemp(prefix="slc2-tests-"))
        checkout = tmp / "slc2"
        subprocess.run(["git", "clone", "-q", str(ROOT), str(checkout)], check=True)
        t0 = time.perf_counter()
        r = subprocess.run(["bash", "scripts/run.sh", "setup"], cwd=checkout, env=env, capture_output=True, text=True)
        setup = round(time.perf_counter() - t0, 1)
        if r.returncode != 0:
            print(r.stderr[-3000:], file=sys.stderr)
            return 1
    try:
        tiers = {t: run_tier(checkout, t, env) for t in (args.only or ["full", "unit"])}
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    write_result(args.json, meta, {"fresh_clone": not args.here, "setup_seconds": setup, "tiers": tiers})
    return 0 if all(t["returncode"] == 0 for t in tiers.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
