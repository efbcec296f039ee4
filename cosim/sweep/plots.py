"""The sweep's figures."""

from __future__ import annotations

import io
import math
import re
import textwrap
from collections.abc import Sequence

from cosim.sweep.plan import Case
from cosim.sweep.run import STATUS_OK
from cosim.schema import is_finite_number
from cosim.sweep.spec import SweepSpec
from cosim.sweep.summary import group_label

__all__ = [
    "METRIC_LABELS", "PLOTTED_METRICS", "is_numeric_parameter", "is_seed_key",
    "plot_distributions", "plot_file_name", "plot_metrics_vs_parameter",
]


#: Metrics plotted: the figures of merit of a tracking loop (a metric that does not apply to a
#: case, e.g. the overshoot of a sine, is null there and left out).
PLOTTED_METRICS = ("rmse_um", "overshoot_pct", "settling_time_s")
METRIC_LABELS = {"rmse_um": "RMSE (µm)", "overshoot_pct": "overshoot (%)",
                 "settling_time_s": "settling time (s)", "max_abs_error_um": "max |e| (µm)"}


def is_seed_key(key: str) -> bool:
    """A random seed (``plant.switch_seed``, ``seed``): an identifier, never an x axis."""
    return key.rsplit(".", 1)[-1].endswith("seed")


def is_numeric_parameter(cases: Sequence[Case], key: str) -> bool:
    return all(is_finite_number(c.parameters.get(key)) for c in cases)


def _png(figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110)
    return buffer.getvalue()


#: Why a metric can be null in a run that completed (metrics.json's definitions).
WHY_NULL = {"overshoot_pct": "defined for step and square references only",
            "settling_time_s": "defined for step and square references, once the response "
                               "settles within the run"}


#: Characters a line of a panel's words holds (the narrowest panel, at font size 8: the box
#: plots of a sweep of one configuration, whose panels 26 fill).
WHY_NULL_WIDTH = 24


def _say_no_value(ax, metric: str, any_ok: bool) -> None:
    """A panel with nothing to plot, said in words on it instead of empty axes: no case ran to
    completion, or none has this metric (the overshoot of a sine)."""
    ax.set_xticks([])
    ax.set_yticks([])
    label = METRIC_LABELS.get(metric, metric)
    if not any_ok:
        text = f"{label}:\nno case ran to completion"
    else:
        why = WHY_NULL.get(metric)
        # broken into lines that fit the panel: matplotlib's own wrap=True wraps at the
        # figure's edge, so the words ran across the neighbouring panels
        text = f"{label}:\nno case has a value" + (
            "\n" + textwrap.fill(f"({why})", WHY_NULL_WIDTH) if why else "")
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=8,
            color="0.35")


def _ok_cases(cases: Sequence[Case], records: dict) -> list[Case]:
    return [c for c in cases if c.case_hash in records
            and records[c.case_hash]["status"] == STATUS_OK]


#: The box plots' marks: the box from the first to the third quartile, whiskers to the farthest
#: value within this many interquartile ranges of the box, the values beyond it drawn one by one.
BOX_WHISKER_IQR = 1.5
MEDIAN_STYLE = {"color": "C1", "linewidth": 1.5}
MEAN_STYLE = {"marker": "^", "markerfacecolor": "C2", "markeredgecolor": "C2", "markersize": 6}
OUTLIER_STYLE = {"marker": "o", "markerfacecolor": "none", "markeredgecolor": "0.2",
                 "markersize": 5}


def plot_distributions(spec: SweepSpec, cases: Sequence[Case], records: dict) -> bytes:
    """Box plots of RMSE, overshoot and settling time per configuration, ok cases only (PNG)."""
    from matplotlib.figure import Figure

    several = len(spec.bases) > 1
    labels = list(dict.fromkeys(group_label(c, several) for c in sorted(cases, key=lambda c: c.index)))
    figure = Figure(figsize=(5.0 + 1.2 * len(labels), 4.2))
    axes = figure.subplots(1, len(PLOTTED_METRICS), squeeze=False)[0]
    ok = _ok_cases(cases, records)
    boxes = False
    for ax, metric in zip(axes, PLOTTED_METRICS):
        data = []
        for label in labels:
            values = [records[c.case_hash]["metrics"].get(metric) for c in ok
                      if group_label(c, several) == label]
            data.append([v for v in values if v is not None and math.isfinite(v)] or [math.nan])
        ax.set_title(f"{METRIC_LABELS.get(metric, metric)}, {spec.name}", fontsize=9)
        if all(math.isnan(group[0]) for group in data):
            _say_no_value(ax, metric, bool(ok))
            continue
        ax.boxplot(data, showmeans=True, whis=BOX_WHISKER_IQR, medianprops=MEDIAN_STYLE,
                   meanprops=MEAN_STYLE, flierprops=OUTLIER_STYLE)
        boxes = True
        counts = [sum(1 for v in group if not math.isnan(v)) for group in data]
        ax.set_xticks(range(1, len(labels) + 1),
                      [f"{label} (n = {n})" for label, n in zip(labels, counts)],
                      rotation=20, ha="right", fontsize=8)
        ax.set_ylabel(METRIC_LABELS.get(metric, metric))
        ax.grid(True, alpha=0.3)
    if boxes:  # else every panel says in words why it has none: no marks to name
        figure.legend(handles=_box_legend_handles(), loc="lower center", ncol=4, fontsize=7,
                      frameon=False)
    figure.tight_layout(rect=(0.0, 0.07 if boxes else 0.0, 1.0, 1.0))
    return _png(figure)


def _box_legend_handles() -> list:
    """What each mark of the box plots is (n: the cases of the group with a value)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [Patch(facecolor="none", edgecolor="black", label="quartiles (box)"),
            Line2D([], [], label="median", **MEDIAN_STYLE),
            Line2D([], [], linestyle="none", label="mean", **MEAN_STYLE),
            Line2D([], [], linestyle="none",
                   label=f"beyond {BOX_WHISKER_IQR:g} IQR (whiskers: within)", **OUTLIER_STYLE)]


def plot_metrics_vs_parameter(spec: SweepSpec, cases: Sequence[Case], records: dict,
                              key: str) -> bytes:
    """RMSE, overshoot and settling time against one varied parameter (never a seed), one colour
    a configuration (PNG)."""
    from matplotlib.figure import Figure

    several = len(spec.bases) > 1
    labels = list(dict.fromkeys(group_label(c, several) for c in sorted(cases, key=lambda c: c.index)))
    figure = Figure(figsize=(4.0 * len(PLOTTED_METRICS), 4.2))
    axes = figure.subplots(1, len(PLOTTED_METRICS), squeeze=False)[0]
    ok = _ok_cases(cases, records)
    for ax, metric in zip(axes, PLOTTED_METRICS):
        for label in labels:
            pairs = [(c.parameters[key], records[c.case_hash]["metrics"].get(metric))
                     for c in ok if group_label(c, several) == label]
            pairs = [(x, y) for x, y in pairs if y is not None and math.isfinite(y)]
            if pairs:
                xs, ys = zip(*pairs)
                ax.plot(xs, ys, "o", markersize=3, alpha=0.7, label=label)
        if not ax.has_data():
            _say_no_value(ax, metric, bool(ok))
            continue
        ax.set_xlabel(key)
        # small or large values (a noise of 0 .. 0.002 um) in powers of ten: written out, at
        # 0.00025 a tick, their labels ran into each other
        ax.ticklabel_format(axis="x", style="sci", scilimits=(-2, 4), useMathText=True)
        ax.set_ylabel(METRIC_LABELS.get(metric, metric))
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    figure.tight_layout()
    return _png(figure)


PLOT_PATTERN = "vs_*.png"
"""The files of :func:`plot_file_name`."""


def plot_file_name(key: str) -> str:
    """``vs_<key>.png`` with the key's characters made safe for a file name."""
    return "vs_" + re.sub(r"[^A-Za-z0-9_.-]+", "_", key) + ".png"
