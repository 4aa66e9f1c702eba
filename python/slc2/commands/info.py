"""``slc2 info``: version, torch, native module and the backend of each kernel family."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("info", help="show versions, the native module and the kernel backends")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.set_defaults(func=run)


def run(args) -> int:
    from .._backend import report
    from . import CLIError

    try:
        rep = report()
    except ValueError as exc:  # a bad SLC2_BACKEND / SLC2_NUM_THREADS value, named in the message
        raise CLIError(str(exc)) from None
    if args.json:
        print(json.dumps(rep, indent=2))
        return 0
    nat = rep["native"]
    print(f"slc2 {rep['version']} (Python {rep['python']})")
    t = rep["torch"]
    print(f"torch {t['version']} on {t['device']} ({t['num_threads']} threads)")
    print(f"CPU kernels: {rep['threads']} threads (from {rep['threads_source']})")
    if nat["loaded"]:
        f = nat["features"]
        print(f"native module: {nat['path']}")
        print(
            f"  parts: {', '.join(f.get('parts', [])) or 'none'}; openmp: {f.get('openmp')} "
            f"({f.get('omp_max_threads')} threads); cuda: {f.get('cuda')}; ceres: {f.get('ceres')}"
        )
        if not f.get("ceres"):
            print("  pose graph: built without Ceres (libceres-dev missing at build time)")
    else:
        print(f"native module: not loaded ({nat['error']}); pure-torch fallbacks in use")
    for fam, b in rep["backends"].items():
        print(f"{fam:10s} default {b['default']:7s} available: {', '.join(b['available'])}")
    fld = rep["field"]
    how = "the fused native op" if fld["backend"] == "cpu" else "the torch twin"
    isa = f", {fld['isa']} block kernels" if fld["isa"] and fld["backend"] == "cpu" else ""
    print(f"scene field on CPU: {how}{isa} (from {fld['source']}; SLC2_FIELD=torch|native)")
    return 0
