"""The sweep's summary: every cell's status and metrics, mean +- std tables, and their Markdown rendering.

Statistics: ``mean`` and the *sample* standard deviation (ddof = 1, None for a single value) over the seeds
of one dataset and config, ``n`` the number of ``ok`` cells that have the metric. The average row is, as
papers report it, the mean over datasets of the per-dataset means (``n``: datasets that have the metric).
"""

from __future__ import annotations

import math

from .cell import flatten_metrics

__all__ = ["summarize", "stats", "average_row", "render_markdown", "COLUMNS"]

#: Summary.md columns: (title, metric-name predicate). A column appears when some cell has such a metric.
COLUMNS = (
    ("ATE [cm]", lambda m: m == "ate_rmse_cm"),
    ("acc [cm]", lambda m: m == "mesh.accuracy_cm"),
    ("comp [cm]", lambda m: m == "mesh.completion_cm"),
    ("comp ratio [%]", lambda m: m == "mesh.completion_ratio_pct"),
    ("loop F1", lambda m: m.startswith("loops.") and m.endswith(".f1")),
    ("loop R@1", lambda m: m.startswith("loops.") and m.endswith(".recall_at_1")),
    ("mIoU", lambda m: "miou" in m.lower()),
    ("fps", lambda m: m == "fps"),
    ("peak RSS [MB]", lambda m: m == "peak_rss_mb"),
    ("peak GPU [MB]", lambda m: m == "peak_gpu_mb"),
)


def stats(values: list[float]) -> dict:
    """``{"mean", "std", "n"}`` of ``values`` (std: sample, ddof = 1; None when n < 2)."""
    n = len(values)
    mean = sum(values) / n
    std = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else None
    return {"mean": mean, "std": std, "n": n}


def summarize(cells: list[dict]) -> dict:
    """``{"cells": [...], "table": {dataset: {config: {metric: stats}}}, "average": {config: {metric:
    {"mean", "n"}}}}`` from status records (``dataset``, ``config``, ``seed``, ``status``, ``metrics``)."""
    rows = [{"dataset": c["dataset"], "config": c["config"], "seed": c["seed"], "status": c["status"],
             "metrics": flatten_metrics(c.get("metrics") or {}), **({"error": c["error"]} if c.get("error") else {})}
            for c in cells]
    groups: dict = {}
    for r in rows:
        if r["status"] != "ok":
            continue
        per = groups.setdefault(r["dataset"], {}).setdefault(r["config"], {})
        for m, v in r["metrics"].items():
            if math.isfinite(v):
                per.setdefault(m, []).append(v)
    table = {d: {c: {m: stats(v) for m, v in sorted(ms.items())} for c, ms in cs.items()} for d, cs in groups.items()}
    return {"cells": rows, "table": table, "average": average_row(table)}


def average_row(table: dict) -> dict:
    """Per config and metric, the mean over datasets of their means, and how many datasets had it."""
    acc: dict = {}
    for cs in table.values():
        for c, ms in cs.items():
            for m, s in ms.items():
                acc.setdefault(c, {}).setdefault(m, []).append(s["mean"])
    return {c: {m: {"mean": sum(v) / len(v), "n": len(v)} for m, v in ms.items()} for c, ms in acc.items()}


def _fmt(v: float) -> str:
    return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"


def _cell_text(s: dict | None, with_std: bool = True) -> str:
    if s is None:
        return "-"
    if not with_std:
        return f"{_fmt(s['mean'])} ({s['n']})"
    std = "-" if s.get("std") is None else _fmt(s["std"])
    return f"{_fmt(s['mean'])} ± {std} ({s['n']})"


def render_markdown(summary: dict) -> str:
    """summary.md: one table row per dataset and config (mean ± sample std (n) over seeds), then the average
    rows over datasets (mean of the dataset means (datasets)), then the failed cells."""
    table, avg = summary["table"], summary["average"]
    metrics = sorted({m for cs in table.values() for ms in cs.values() for m in ms})
    cols = []
    for title, pred in COLUMNS:
        for m in (m for m in metrics if pred(m)):
            sub = m.split(".")[1] if m.startswith("loops.") else ""
            cols.append((f"{title} {sub}".strip(), m))
    lines = ["# Sweep summary", "",
             "mean ± std (n) over seeds; std is the sample standard deviation (ddof = 1). The average rows give "
             "the mean over datasets of the per-dataset means (number of datasets).", "",
             "| dataset | config | " + " | ".join(t for t, _ in cols) + " |",
             "|---|---|" + "---|" * len(cols)]
    for d, cs in table.items():
        for c, ms in cs.items():
            lines.append(f"| {d} | {c} | " + " | ".join(_cell_text(ms.get(m)) for _, m in cols) + " |")
    for c, ms in avg.items():
        lines.append(f"| **average** | {c} | " + " | ".join(_cell_text(ms.get(m), False) for _, m in cols) + " |")
    failed = [r for r in summary["cells"] if r["status"] != "ok"]
    ok = len(summary["cells"]) - len(failed)
    lines += ["", f"{ok} of {len(summary['cells'])} cells ok."]
    if failed:
        lines += ["", "Failed cells:", ""]
        lines += [f"- {r['dataset']} / {r['config']} / seed {r['seed']}: {r.get('error') or r['status']}" for r in failed]
    return "\n".join(lines) + "\n"
