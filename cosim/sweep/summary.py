"""The sweep's tables and summary (``cases.csv``, ``summary.json``) and the writer of its results."""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from cosim.sweep.plan import Case
from cosim.files import interrupts_deferred, write_owned_set
from cosim.sweep.run import STATUS_OK
from cosim.schema import is_finite_number
from cosim.sweep.spec import SweepSpec

__all__ = [
    "NON_METRIC_KEYS", "PREFERRED_METRICS", "cases_table", "cell_label", "group_label",
    "metric_names", "statistics", "summarise", "summary_markdown", "write_results",
]



#: Metrics shown first in the tables (the metrics.json contract), then any others, sorted.
PREFERRED_METRICS = ("rise_time_s", "settling_time_s", "overshoot_pct", "rmse_um",
                     "max_abs_error_um", "phase_lag_deg")
#: Numbers of a run's metrics.json that are identifiers or sizes, not figures of merit.
NON_METRIC_KEYS = frozenset({"seed", "switch_seed", "noise_seed", "steps"})


def group_label(case: Case, several_bases: bool) -> str:
    """The summary group of a case: its configuration (prefixed by its base scenario when the
    sweep has several)."""
    return f"{case.scenario_name}: {case.configuration}" if several_bases else case.configuration


def metric_names(records: Sequence[dict]) -> list[str]:
    """Metric keys: the contract's (always, when any record has metrics), then every other key
    that is a number in some record, sorted.  Identifiers (:data:`NON_METRIC_KEYS`) are left
    out."""
    found = set()
    for record in records:
        metrics = record.get("metrics", {})
        if metrics:
            found.update(PREFERRED_METRICS)
        for key, value in metrics.items():
            if key not in NON_METRIC_KEYS and (is_finite_number(value) or isinstance(value, float)):
                found.add(key)
    preferred = [m for m in PREFERRED_METRICS if m in found]
    return preferred + sorted(found - set(preferred))


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return json.dumps(value, sort_keys=True, separators=(",", ":"))


def cases_table(cases: Sequence[Case], records: dict, varied_keys: Sequence[str]) -> str:
    """``cases.csv`` as text: one row a case, by case index; missing records have status
    ``missing``."""
    names = metric_names([records[c.case_hash] for c in cases if c.case_hash in records])
    header = (["case_index", "case_hash", "scenario", "configuration", *varied_keys, "status",
               "error"] + names)
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for case in sorted(cases, key=lambda c: c.index):
        record = records.get(case.case_hash, {"status": "missing", "error": "", "metrics": {}})
        metrics = record.get("metrics", {})
        writer.writerow([case.index, case.case_hash, case.scenario_name, case.configuration]
                        + [_cell(case.parameters.get(k)) for k in varied_keys]
                        + [record["status"], record.get("error", "")]
                        + [_cell(metrics.get(m)) for m in names])
    return buffer.getvalue()


def statistics(values: Sequence[float]) -> dict:
    """mean, p50, p95 (linear interpolation) and worst (the largest: every metric here is
    larger-is-worse) of the finite values, with their count ``n``."""
    finite = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if finite.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p95": None, "worst": None}
    return {
        "n": int(finite.size),
        "mean": float(np.mean(finite)),
        "p50": float(np.percentile(finite, 50)),
        "p95": float(np.percentile(finite, 95)),
        "worst": float(np.max(finite)),
    }


def summarise(spec: SweepSpec, cases: Sequence[Case], records: dict) -> dict:
    """``summary.json``: per configuration, case counts and statistics of each metric over the
    cases that finished ``ok`` (diverged and failed cases are counted, not averaged)."""
    several = len(spec.bases) > 1
    present = [records[c.case_hash] for c in cases if c.case_hash in records]
    names = metric_names(present)
    groups: dict = {}
    for case in sorted(cases, key=lambda c: c.index):
        groups.setdefault(group_label(case, several), []).append(case)
    out = {"sweep": spec.name, "n_cases": len(cases), "configurations": {}}
    totals = {"ok": 0, "failed": 0, "missing": 0}
    for label, members in groups.items():
        group = out["configurations"][label] = _group_summary(members, records, names)
        totals["ok"] += group["n_ok"]
        totals["failed"] += group["n_failed"]
        totals["missing"] += group["n_missing"]
    out.update({"n_ok": totals["ok"], "n_failed": totals["failed"],
                "n_missing": totals["missing"]})
    if spec.grid:
        out["grid_cells"] = _cell_summaries(spec, cases, records, names, several)
    return out


def cell_label(case: Case, grid_keys: Sequence[str], several_bases: bool) -> str:
    """The group of a case and its grid point: ``C.S. at plant.noise_std_um=0.001``."""
    point = ", ".join(f"{k}={_cell(case.parameters.get(k))}" for k in grid_keys)
    return f"{group_label(case, several_bases)} at {point}"


def _cell_summaries(spec: SweepSpec, cases: Sequence[Case], records: dict, names, several):
    """Per configuration and grid point (over the random draws): counts and statistics."""
    cells: dict = {}
    for case in sorted(cases, key=lambda c: c.index):
        cells.setdefault(cell_label(case, list(spec.grid), several), []).append(case)
    return {label: _group_summary(members, records, names) for label, members in cells.items()}


def _group_summary(members: Sequence[Case], records: dict, names) -> dict:
    """One configuration's or grid cell's case counts (ok, failed, missing) and the statistics
    of each metric over its cases that finished ``ok``."""
    statuses = [records.get(c.case_hash, {}).get("status", "missing") for c in members]
    ok = [records[c.case_hash] for c, s in zip(members, statuses) if s == STATUS_OK]
    return {"n_cases": len(members), "n_ok": len(ok),
            "n_failed": sum(s not in (STATUS_OK, "missing") for s in statuses),
            "n_missing": statuses.count("missing"),
            "metrics": {m: statistics([r["metrics"].get(m) for r in ok]) for m in names}}


def summary_markdown(summary: dict, metrics: Sequence[str] = PREFERRED_METRICS) -> str:
    """A Markdown table of ``summary.json``: one row a configuration and metric present."""
    lines = ["| configuration | metric | n | mean | p50 | p95 | worst |",
             "|---|---|---|---|---|---|---|"]
    for label, group in summary["configurations"].items():
        lines += _group_rows(label, group, metrics)
    if summary.get("grid_cells"):
        lines += ["", "Per grid cell (configuration at grid point, over the random draws):", "",
                  "| cell | metric | n | mean | p50 | p95 | worst |",
                  "|---|---|---|---|---|---|---|"]
        for label, group in summary["grid_cells"].items():
            lines += _group_rows(label, group, metrics)
    return "\n".join(lines) + "\n"


def _group_rows(label: str, group: dict, metrics: Sequence[str]) -> list[str]:
    """The rows of one configuration or grid cell: one a metric present, or, with no figure
    at all, one row that says so (a group whose cases all failed is not left out)."""
    rows = []
    for metric in metrics:
        stats = group["metrics"].get(metric)
        if stats is None or stats["n"] == 0:
            continue
        cells = [f"{stats[k]:.4g}" for k in ("mean", "p50", "p95", "worst")]
        rows.append(f"| {label} | {metric} | {stats['n']} | " + " | ".join(cells) + " |")
    if not rows:
        what = ("no case ok" if not group.get("n_ok") else
                f"{group['n_ok']} ok without a value of these metrics")
        rows.append(f"| {label} | {what} ({group['n_failed']} failed, "
                    f"{group['n_missing']} missing) | 0 | – | – | – | – |")
    return rows


def _plotted_keys(spec: SweepSpec, cases: Sequence[Case]) -> list[str]:
    """The varied parameters that get a ``vs_<key>.png``: numeric ones, not the seeds."""
    from cosim.sweep.plots import is_numeric_parameter, is_seed_key

    return [key for key in spec.varied_keys
            if is_numeric_parameter(cases, key) and not is_seed_key(key)]


def result_files(spec: SweepSpec, cases: Sequence[Case]) -> list[str]:
    """The files :func:`write_results` writes into the sweep's folder (checked before the
    cases run: a user's file of one of these names is never replaced)."""
    from cosim.sweep.plots import plot_file_name

    return ["cases.csv", "summary.json", "distributions.png"] + [
        plot_file_name(key) for key in _plotted_keys(spec, cases)]


def write_results(spec: SweepSpec, cases: Sequence[Case], records: dict, out_dir: Path) -> dict:
    """Write ``cases.csv``, ``summary.json`` and the plots as one set (all new or all old, even
    with another sweep writing into the same folder, an interrupt or a full disk; an earlier
    sweep's plots this one does not make removed); return the summary."""
    from cosim.sweep.plots import (PLOT_PATTERN, plot_distributions, plot_file_name,
                                   plot_metrics_vs_parameter)

    summary = summarise(spec, cases, records)
    outputs = {"cases.csv": cases_table(cases, records, spec.varied_keys).encode("utf-8"),
               "summary.json": (json.dumps(summary, indent=2) + "\n").encode("utf-8"),
               "distributions.png": plot_distributions(spec, cases, records)}
    for key in _plotted_keys(spec, cases):
        outputs[plot_file_name(key)] = plot_metrics_vs_parameter(spec, cases, records, key)
    with interrupts_deferred():
        write_owned_set(out_dir, outputs, stale_pattern=PLOT_PATTERN)
    return summary
