"""``cosim report``: the study's five inputs in every configuration, one Markdown + PNG report.

Runs ``scenarios/<input>_<configuration>.toml`` for the inputs ``square``, ``ramp20``,
``ramp50``, ``sine2``, ``sine5`` and the configurations ``cs`` (C.S.), ``me_cs`` (M.E. + C.S.)
and, for the sines, ``me_cs_cpre`` (M.E. + C.S. + Cpre), each seeded by its file, through
:func:`cosim.loop.runner.simulate`, and writes into ``--out`` (default ``report/``):

- ``report.md``: the metrics table in the study's layout (a "study" column only where the
  study publishes the figure), the response plots, the 2 Hz sine's estimation figures, the design
  summary (``models/design.json``), and how the report was made;
- ``response_<input>.png``: r and y of every configuration overlaid, and the errors;
- ``estimation_sine2.png``: the predictor's model against the true plant (p1, p2, z, k), the
  nu-gaps delta(G_est, G_i) and delta(G0, G_i) with their means, and the adapted PI gains;
- ``table2.json``: ``{input: {configuration: metrics}}`` with the keys of ``metrics.json``
  (its ``scenario`` document left out).

``--quick`` (CI) shortens every run and uses the in-process LTI plant.  The folder is written
to a temporary sibling and renamed into place: it is either complete or the previous one.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim import schema
from cosim.design.inputs import CHARACTERS
from cosim.errors import UserError
from cosim.paths import MODELS_DIR, SCENARIOS_DIR

__all__ = [
    "CONFIGURATIONS", "CONFIGURATION_LABELS", "GAP_STRIDE", "INPUTS", "INPUT_LABELS",
    "MAX_DESIGN_JSON_BYTES", "QUICK_DURATION_S", "ReportRun", "SINES", "STEADY_ROWS",
    "STUDY_CITATION", "STUDY_VALUES", "TABLE_ROWS", "adapted_gains_over_time",
    "coefficients_over_time", "configurations_of", "design_document", "design_markdown", "design_plant_names", "estimation_summary",
    "load_report_scenario", "metrics_table_markdown", "nugaps_over_time",
    "params_to_coefficients", "plot_estimation", "plot_responses", "report_markdown",
    "run_all", "scenario_path", "switching_table_markdown", "table2", "write_report",
]


INPUTS = ("square", "ramp20", "ramp50", "sine2", "sine5")
CONFIGURATIONS = ("cs", "me_cs", "me_cs_cpre")
CONFIGURATION_LABELS = {"cs": "C.S.", "me_cs": "M.E. + C.S.", "me_cs_cpre": "M.E. + C.S. + Cpre"}
INPUT_LABELS = {"square": "square wave", "ramp20": "ramp 20 µm/s", "ramp50": "ramp 50 µm/s",
                "sine2": "sine 2 Hz", "sine5": "sine 5 Hz"}
SINES = ("sine2", "sine5")

#: Rows of the study's table: (metric key, label, unit, format).
TABLE_ROWS = {
    "square": (("rise_time_s", "rise time", "s", "{:.4f}"),
               ("settling_time_s", "settling time (from the edge)", "s", "{:.4f}"),
               ("settling_time_from_zero_s", "settling time (from t = 0, the study's)", "s",
                "{:.4f}"),
               ("overshoot_pct", "overshoot", "%", "{:.2f}"),
               ("rmse_um", "RMSE", "µm", "{:.4f}")),
    "ramp": (("max_abs_error_um", "max abs error (the study's MAE)", "µm", "{:.4f}"),
             ("rmse_um", "RMSE", "µm", "{:.4f}")),
    "sine": (("phase_lag_deg", "phase lag (fundamental, sine fit)", "°", "{:.2f}"),
             ("phase_lag_peak_delay_deg", "phase lag (peak delay, the study's reading)", "°",
              "{:.2f}"),
             ("max_abs_error_um", "max abs error (the study's MAE)", "µm", "{:.4f}"),
             ("rmse_um", "RMSE", "µm", "{:.4f}")),
}

#: Rows every input gets after its own: the steady-state figures (t >= metrics.steady_start_s,
#: 1 s in the shipped scenarios) and the same without the 50 ms after each plant redraw, which
#: separates the error the redraws cause from the tracking error of the loop.
STEADY_ROWS = (
    ("rmse_steady_um", "RMSE, steady state (t ≥ {start})", "µm", "{:.4f}"),
    ("max_abs_error_steady_um", "max abs error, steady state (t ≥ {start})", "µm", "{:.4f}"),
    ("rmse_steady_no_redraw_um", "RMSE, steady state without the {exclusion} after each redraw",
     "µm", "{:.4f}"),
    ("max_abs_error_steady_no_redraw_um",
     "max abs error, steady state without the {exclusion} after each redraw", "µm", "{:.4f}"),
)
#: The steady-state window of the shipped scenarios: (metrics.steady_start_s, redraw_exclusion_s)
SHIPPED_STEADY_WINDOW = (1.0, 0.05)
#: The only figures the study publishes as numbers: (input, metric key) -> (value, note).
STUDY_VALUES = {
    ("square", "overshoot_pct"): (6.46, "published, square wave"),
    ("sine2", "phase_lag_peak_delay_deg"): (360.0 * 2.0 * 1e-3 * 9, "9 samples, published"),
    ("sine5", "phase_lag_peak_delay_deg"): (360.0 * 5.0 * 1e-3 * 9, "9 samples, published"),
}

#: Durations (s) of ``--quick``: the square keeps its first edge and settling window.
QUICK_DURATION_S = {"square": 3.0, "ramp20": 1.0, "ramp50": 1.0, "sine2": 1.5, "sine5": 1.5}
#: Every this many samples the estimation figures evaluate the nu-gaps.
GAP_STRIDE = 10


@dataclass
class ReportRun:
    """One simulated (input, configuration): the runner's result and its wall time (s)."""

    input_name: str
    configuration: str
    path: Path
    result: object
    wall_s: float


def configurations_of(input_name: str) -> tuple[str, ...]:
    """``cs``, ``me_cs`` and, for a sine, ``me_cs_cpre``."""
    return CONFIGURATIONS if input_name in SINES else CONFIGURATIONS[:2]


def scenario_path(scenarios_dir: Path, input_name: str, configuration: str) -> Path:
    return Path(scenarios_dir) / f"{input_name}_{configuration}.toml"


def load_report_scenario(path: Path, input_name: str, quick: bool, estimator: str | None):
    """The shipped scenario with the report's overrides (quick: shorter, LTI; no plot)."""
    from cosim.loop.scenario import load_scenario, with_overrides

    if not path.is_file():
        wanted = [scenario_path(Path(), name, c).name for name in INPUTS
                  for c in configurations_of(name)]
        raise UserError(f"{path}: missing scenario file (expected the {len(wanted)} files "
                        f"{', '.join(wanted)})")
    scenario = load_scenario(path)
    overrides = {"outputs.plot": False}
    if quick:
        overrides.update({"duration_s": min(scenario.duration_s, QUICK_DURATION_S[input_name]),
                          "plant.kind": "lti"})
        if scenario.plant.fmu_path is not None:
            raise UserError(f"{path}: plant.fmu_path is set; --quick uses the LTI plant "
                            "(run without --quick)")
    if estimator is not None and scenario.estimation.enabled:
        overrides["estimation.estimator"] = estimator
    return with_overrides(scenario, overrides)


def run_all(scenarios_dir: Path, quick: bool, estimator: str | None, log=print) -> list[ReportRun]:
    """Simulate every (input, configuration) of the report, in the table's order."""
    from cosim.loop.runner import simulate

    scenarios = [(i, c, scenario_path(scenarios_dir, i, c)) for i in INPUTS
                 for c in configurations_of(i)]
    loaded = [(i, c, p, load_report_scenario(p, i, quick, estimator)) for i, c, p in scenarios]
    runs = []
    for input_name, configuration, path, scenario in loaded:
        start = time.perf_counter()
        result = simulate(scenario, warn_failures=False)  # its table has estimator_failures
        wall_s = time.perf_counter() - start
        if not result.complete:
            log(f"cosim report: {scenario.name}: {result.message}")
        runs.append(ReportRun(input_name, configuration, path, result, wall_s))
        log(f"{scenario.name}: {scenario.duration_s:g} s simulated in {wall_s:.2f} s")
    return runs


# --------------------------------------------------------------------------------------------
# Tables


def table2(runs: list[ReportRun]) -> dict:
    """``{input: {configuration: metrics}}`` (metrics.json without its ``scenario`` document)."""
    out: dict[str, dict] = {}
    for run in runs:
        metrics = {k: v for k, v in run.result.metrics.items() if k != "scenario"}
        out.setdefault(run.input_name, {})[run.configuration] = metrics
    return out


def _row_group(input_name: str) -> str:
    return "square" if input_name == "square" else input_name[:4]


def _cell(value, fmt: str) -> str:
    return "—" if value is None else fmt.format(value)


def steady_windows(runs: list[ReportRun]) -> dict[str, tuple[float, float] | None]:
    """``{input: (steady_start_s, redraw_exclusion_s)}`` of the runs' scenarios (their
    ``[metrics]``), None for an input whose runs differ: the steady-state rows' labels say
    the window the figures were taken over, which a scenarios folder of one's own may set."""
    windows: dict[str, set] = {}
    for run in runs:
        keys = (run.result.metrics.get("scenario") or {}).get("metrics") or {}
        window = (float(keys.get("steady_start_s", SHIPPED_STEADY_WINDOW[0])),
                  float(keys.get("redraw_exclusion_s", SHIPPED_STEADY_WINDOW[1])))
        windows.setdefault(run.input_name, set()).add(window)
    return {name: next(iter(found)) if len(found) == 1 else None
            for name, found in windows.items()}


def _steady_label(label: str, window: tuple[float, float] | None) -> str:
    if window is None:  # the input's runs were scored over different windows
        return label.format(start="each run's metrics.steady_start_s",
                            exclusion="redraw_exclusion_s")
    start_s, exclusion_s = window
    return label.format(start=f"{start_s:g} s", exclusion=f"{1e3 * exclusion_s:g} ms")


def metrics_table_markdown(table: dict, windows: dict | None = None) -> str:
    """The study's layout: one row per (input, figure), columns C.S., M.E. + C.S., + Cpre.
    ``windows``: :func:`steady_windows` of the runs (the shipped scenarios' 1 s and 50 ms for an
    input it does not name)."""
    windows = windows or {}
    header = ["input", "figure", "unit"] + [CONFIGURATION_LABELS[c] for c in CONFIGURATIONS]
    header.append("study (published)")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for input_name in INPUTS:
        if input_name not in table:
            continue
        steady = tuple((key, _steady_label(label, windows.get(input_name, SHIPPED_STEADY_WINDOW)),
                        unit, fmt) for key, label, unit, fmt in STEADY_ROWS)
        for key, label, unit, fmt in TABLE_ROWS[_row_group(input_name)] + steady:
            cells = [_cell(table[input_name].get(c, {}).get(key), fmt) if c in table[input_name]
                     else "n/a" for c in CONFIGURATIONS]
            study = STUDY_VALUES.get((input_name, key))
            study_cell = "" if study is None else f"{fmt.format(study[0])} ({study[1]})"
            lines.append(f"| {INPUT_LABELS[input_name]} | {label} | {unit} | "
                         + " | ".join(cells) + f" | {study_cell} |")
    return "\n".join(lines) + "\n"


def switching_table_markdown(table: dict) -> str:
    """Switch counts, controller shares and estimator counts of every run."""
    header = ["run", "switches", "share f / m / s", "model updates", "rejected estimates",
              "estimator failures", "complete"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for input_name, by_config in table.items():
        for configuration, m in by_config.items():
            share = m.get("controller_share") or {}
            shares = " / ".join(f"{share.get(c, 0.0):.2f}" for c in CHARACTERS)
            lines.append(f"| {input_name}_{configuration} | {m.get('switch_count')} | {shares} | "
                         f"{m.get('model_updates')} | {m.get('rejected_estimates')} | "
                         f"{m.get('estimator_failures')} | {m.get('complete')} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# Estimation figures of the 2 Hz sine


def params_to_coefficients(pzk: np.ndarray) -> np.ndarray:
    """``(b1, b0, a1, a0)`` columns of ``(p1, p2, z, k)`` rows: ``k (s - z) / ((s-p1)(s-p2))``."""
    p1, p2, z, k = np.asarray(pzk, float).T
    return np.stack([k, -k * z, -(p1 + p2), p1 * p2], axis=1)


def coefficients_over_time(models_in_use, n_samples: int) -> np.ndarray:
    """(b1, b0, a1, a0) of the model in use at each of ``n_samples`` samples, from the run's
    ``models_in_use`` ((first sample, PlantModel) pairs, G0 at 0): coefficients, so that a
    model with complex poles is carried as it is (its (p1, p2, z, k) columns are NaN)."""
    coefficients = np.full((n_samples, 4), np.nan)
    for start, model in models_in_use:
        if start < n_samples:
            coefficients[start:] = (model.b1, model.b0, model.a1, model.a0)
    return coefficients


def nugaps_over_time(model_coefficients: np.ndarray, plant_index: np.ndarray, plants,
                     nominal) -> tuple[np.ndarray, np.ndarray]:
    """delta(G_model(t), G_i(t)) and delta(G0, G_i(t)) at every given sample.

    Parameters
    ----------
    model_coefficients : ndarray, shape (N, 4)
        The predictor's model (b1, b0, a1, a0) at each sample (:func:`coefficients_over_time`).
    plant_index : ndarray, shape (N,)
        The active true plant, 1-based.
    plants : sequence of PlantModel
        G1..Gn.
    nominal : PlantModel
        G0.
    """
    from cosim.design.gap import nugap, nugap_second_order

    coeffs = np.asarray(model_coefficients, float)
    est = np.full(plant_index.shape, np.nan)
    nominal_gap = np.full(plant_index.shape, np.nan)
    for index in np.unique(plant_index):
        if not 1 <= int(index) <= len(plants):
            raise ValueError(f"plant_index {int(index)}: expected 1..{len(plants)} (a run whose "
                             "true plant is one of those plants)")
        rows = plant_index == index
        true = plants[int(index) - 1]
        finite = rows & np.all(np.isfinite(coeffs), axis=1)
        if np.any(finite):
            b1, b0, a1, a0 = coeffs[finite].T
            est[finite] = nugap_second_order(b1, b0, a1, a0, true)
        nominal_gap[rows] = nugap(nominal, true)
    return est, nominal_gap


def adapted_gains_over_time(models_in_use, n_samples: int, nominal, kp0, ki0
                            ) -> tuple[np.ndarray, np.ndarray]:
    """The bank's (kp, ki) at each of ``n_samples`` samples, as :meth:`Supervisor.set_model`
    adapts them to each model of the run's ``models_in_use`` ((first sample, PlantModel)
    pairs; ``adapt_bank`` with ``adapt_pi``); before the first, the published gains."""
    from cosim.design.adaptation import adapt_pi
    from cosim.loop.controllers import adapt_bank

    kp = np.tile(np.asarray(kp0, float), (n_samples, 1))
    ki = np.tile(np.asarray(ki0, float), (n_samples, 1))
    for start, model in models_in_use:
        if start < n_samples:
            kp[start:], ki[start:] = adapt_bank(kp0, ki0, nominal, model, adapt_pi)
    return kp, ki


def estimation_summary(result, plants, nominal, kp0, ki0) -> dict:
    """Arrays and means of the estimation figures of one M.E. run (every GAP_STRIDE samples)."""
    ts = result.timeseries
    model = np.column_stack([ts["p1_rad_s"], ts["p2_rad_s"], ts["z_rad_s"], ts["k"]])
    n = model.shape[0]
    models_in_use = tuple(result.models_in_use) or ((0, nominal),)
    coefficients = coefficients_over_time(models_in_use, n)
    picks = np.arange(0, n, GAP_STRIDE)
    gap_est, gap_nominal = nugaps_over_time(coefficients[picks], ts["plant_index"][picks], plants,
                                            nominal)
    kp, ki = adapted_gains_over_time(models_in_use, n, nominal, kp0, ki0)
    updates = [k for k, _model in models_in_use if 0 < k < n]
    start = int(updates[0]) if updates else None
    after = picks >= start if start is not None else np.zeros(picks.shape, bool)
    estimate = np.column_stack([ts["est_p1_rad_s"], ts["est_p2_rad_s"], ts["est_z_rad_s"],
                                ts["est_k"]])
    return {
        "t_s": ts["t_s"], "model": model, "estimate": estimate, "t_gap_s": ts["t_s"][picks],
        "gap_est": gap_est, "gap_nominal": gap_nominal, "kp": kp, "ki": ki,
        "mean_gap_est": float(np.nanmean(gap_est)), "mean_gap_nominal": float(np.nanmean(gap_nominal)),
        "first_update_s": None if start is None else float(ts["t_s"][start]),
        "mean_gap_est_after": float(np.nanmean(gap_est[after])) if np.any(after) else None,
        "mean_gap_nominal_after": float(np.nanmean(gap_nominal[after])) if np.any(after) else None,
    }


# --------------------------------------------------------------------------------------------
# Plots


def _figure(rows: int, height_in: float):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, height_in), constrained_layout=True)
    return fig, fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]


def _legend_outside(ax) -> None:
    """The legend to the right of the axes: it never covers data."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)


def plot_responses(input_name: str, runs: list[ReportRun], path: Path) -> None:
    """r and y_true of every configuration overlaid, and r - y_true."""
    fig, axes = _figure(2, 6.5)
    colours = {"cs": "tab:blue", "me_cs": "tab:orange", "me_cs_cpre": "tab:green"}
    first = runs[0].result.timeseries
    axes[0].plot(first["t_s"], first["r_um"], "k--", lw=1, label="r")
    for run in runs:
        ts = run.result.timeseries
        label = CONFIGURATION_LABELS[run.configuration]
        axes[0].plot(ts["t_s"], ts["y_true_um"], color=colours[run.configuration], lw=1,
                     label=label)
        axes[1].plot(ts["t_s"], ts["r_um"] - ts["y_true_um"], color=colours[run.configuration],
                     lw=1, label=label)
    fig.suptitle(f"{INPUT_LABELS[input_name]}: response of every configuration")
    axes[0].set_ylabel("y true (µm)")
    _legend_outside(axes[0])
    axes[1].set_ylabel("error r - y (µm)")
    axes[1].set_xlabel("t (s)")
    fig.savefig(path, dpi=90)


def plot_estimation(summary: dict, plant_index: np.ndarray, path: Path, plants=None) -> None:
    """Model vs true (p1, p2, z, k, one panel each on its own scale), nu-gaps with means,
    adapted gains: a seven-panel PNG, legends beside the panels (``plants``: the run's true
    plants, default the shipped table)."""
    from cosim.loop.plots import _robust_limits, true_model_pzk

    true = true_model_pzk(plant_index, plants)
    t = summary["t_s"]
    fig, axes = _figure(7, 16.0)
    for ax, column, name, unit in ((axes[0], 0, "p1", "rad/s"), (axes[1], 1, "p2", "rad/s"),
                                   (axes[2], 2, "z", "rad/s"), (axes[3], 3, "k", "µm/(V s)")):
        ax.plot(t, true[:, column], lw=1, label=f"{name} true")
        ax.plot(t, summary["model"][:, column], lw=1, ls="--", label=f"{name} in the predictor")
        low, high = _robust_limits(true[:, column], summary["model"][:, column])
        pad = max(high - low, 1e-6 * abs(high))
        low, high = low - pad, high + pad
        raw = summary["estimate"][:, column]
        shown = np.isfinite(raw) & (raw >= low) & (raw <= high)
        ax.plot(t[shown], raw[shown], ".", ms=1.5, alpha=0.5,
                label=f"{name} estimated (raw; off scale at\n"
                      f"{int(np.count_nonzero(np.isfinite(raw) & ~shown))} of "
                      f"{int(np.count_nonzero(np.isfinite(raw)))} samples)")
        ax.set_ylim(low, high)
        ax.set_ylabel(f"{name} ({unit})")
        _legend_outside(ax)
    fig.suptitle("sine 2 Hz, M.E. + C.S.: the predictor's model (dashed: accepted estimates),\n"
                 "raw estimates (dots) and the true plant")
    tg = summary["t_gap_s"]
    axes[4].plot(tg, summary["gap_est"], lw=1,
                 label=f"δ(G_est, G_i), mean {summary['mean_gap_est']:.4f}")
    axes[4].plot(tg, summary["gap_nominal"], lw=1,
                 label=f"δ(G0, G_i), mean {summary['mean_gap_nominal']:.4f}")
    axes[4].set_ylabel("nu-gap")
    _legend_outside(axes[4])
    for i, (name, colour) in enumerate(zip(CHARACTERS, ("tab:red", "tab:blue", "tab:green"))):
        axes[5].plot(t, summary["kp"][:, i], color=colour, lw=1, label=f"kp {name}")
        axes[6].plot(t, summary["ki"][:, i], color=colour, lw=1, label=f"ki {name}")
    axes[5].set_ylabel("kp (V/µm)")
    axes[6].set_ylabel("ki (V/(µm s))")
    _legend_outside(axes[5])
    _legend_outside(axes[6])
    axes[6].set_xlabel("t (s)")
    fig.savefig(path, dpi=90)


# --------------------------------------------------------------------------------------------
# Design summary


#: Largest design summary read, bytes.
MAX_DESIGN_JSON_BYTES = 16 * 1024 * 1024


#: The keys of a design summary (``cosim design --json``) that the report reads; its
#: ``precompensators`` table is shown when present.
DESIGN_KEYS_READ = ("nominal_index", "nugap_max", "margins", "pi", "pi_published", "pi_margin")


def _design_shape_problem(doc) -> str | None:
    """What is wrong with the shape of a design summary (None when it has the expected one)."""
    if not isinstance(doc, dict):
        return "expected a JSON object"
    missing = [key for key in DESIGN_KEYS_READ if key not in doc]
    if missing:
        return f"no key {', '.join(repr(k) for k in missing)}"
    if isinstance(doc["nominal_index"], bool) or not isinstance(doc["nominal_index"], int):
        return "'nominal_index' must be an integer"
    nugap_max = doc["nugap_max"]
    if not isinstance(nugap_max, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in nugap_max):
        return "'nugap_max' must be a list of numbers"
    for key in ("margins", "pi", "pi_published", "pi_margin", "precompensators"):
        if key in doc and not isinstance(doc[key], dict):  # precompensators is optional
            return f"'{key}' must be a table by controller (f, m, s)"
    for key in ("margins", "pi", "pi_published"):
        for character, entry in doc[key].items():
            if not isinstance(entry, dict):
                return f"'{key}.{character}' must be a table of numbers"
    for character, by_frequency in doc.get("precompensators", {}).items():
        if not isinstance(by_frequency, dict) or not all(
                isinstance(entry, dict) for entry in by_frequency.values()):
            return f"'precompensators.{character}' must be a table of frequency -> {{k, b, a}}"
        for frequency in by_frequency:  # report.md sorts the frequencies as numbers
            if not _is_number_text(frequency):
                return (f"'precompensators.{character}' has the frequency {frequency!r}; "
                        "expected a number of Hz, such as \"2\"")
    return _plants_shape_problem(doc)


def _is_number_text(text: str) -> bool:
    """Whether ``text`` (a JSON object's key) reads as a finite number."""
    try:
        return math.isfinite(float(text))
    except ValueError:
        return False


def _plants_shape_problem(doc: dict) -> str | None:
    """The optional ``plants`` and ``robust_stability`` keys (a design.json written before them
    has neither)."""
    plants = doc.get("plants", {})
    if not isinstance(plants, dict):
        return "'plants' must be a table {file, sha256, nominal, identified}"
    names = plants.get("identified", [None] * len(doc["nugap_max"]))
    if "identified" in plants and (not isinstance(names, list) or not all(
            isinstance(n, str) for n in names)):
        return "'plants.identified' must be a list of plant names"
    if len(names) != len(doc["nugap_max"]):
        return (f"'plants.identified' names {len(names)} plants and 'nugap_max' has "
                f"{len(doc['nugap_max'])} (expected one gap per plant)")
    if "nominal" in plants and not isinstance(plants["nominal"], str):
        return "'plants.nominal' must be a plant name"
    robust = doc.get("robust_stability", {})
    if not isinstance(robust, dict) or not isinstance(robust.get("by_plant", {}), dict) or not all(
            isinstance(entry, dict) for entry in robust.get("by_plant", {}).values()):
        return "'robust_stability' must be a table with 'by_plant' a table by plant name"
    for key in ("unstable", "outside_guarantee"):  # report.md lists them: plant (controllers)
        entries = robust.get(key)
        if isinstance(entries, list) and not all(
                isinstance(entry.get("controllers") or [], list)
                for entry in entries if isinstance(entry, dict)):
            return (f"'robust_stability.{key}' must be a list of {{plant, controllers}} with "
                    "'controllers' a list of controller names")
    return None


def _float_sized_int(text: str) -> int:
    """A JSON integer, refused (ValueError) beyond the largest float: the report prints every
    number as a float, and one of 400 digits ended in an OverflowError after all the runs."""
    value = int(text)
    if not schema.is_finite_number(value):
        raise ValueError(schema.shown_number(value))
    return value


def design_document(design_json: Path | None) -> tuple[dict, str]:
    """The design summary document and where it came from.

    ``design_json`` None: ``models/design.json``, computed now when that file is absent.  A
    given path must be a readable design summary of the expected shape.
    """
    from cosim.files import read_bytes_bounded

    if design_json is None:
        default = MODELS_DIR / "design.json"
        design_json = default if default.is_file() else None
    if design_json is not None:
        data = read_bytes_bounded(design_json, MAX_DESIGN_JSON_BYTES, "design summary")
        try:
            doc = json.loads(data, parse_int=_float_sized_int)
        except (ValueError, RecursionError) as exc:
            raise UserError(f"{design_json}: cannot read the design summary ({exc})") from None
        problem = _design_shape_problem(doc)
        if problem is not None:
            raise UserError(f"{design_json}: not a design summary of cosim design --json "
                            f"({problem})")
        return doc, Path(design_json).name
    from cosim.design.inputs import load_design_inputs
    from cosim.design.summary import compute_design_summary, summary_document
    from cosim.plant.data import load_plant_set

    summary = compute_design_summary(load_plant_set(), load_design_inputs())
    return summary_document(summary), "computed by cosim.design.summary (no models/design.json)"


def _get(doc: dict, *keys):
    for key in keys:
        if not isinstance(doc, dict) or key not in doc:
            return None
        doc = doc[key]
    return doc


def _num(value, fmt: str = "{:.4g}") -> str:
    return "—" if not isinstance(value, (int, float)) else fmt.format(value)


#: Numbers written as words in the report's text (the shipped file has ten plants).
_COUNT_WORDS = ("no", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine",
                "ten", "eleven", "twelve")


def _count_words(n: int) -> str:
    return _COUNT_WORDS[n] if 0 <= n < len(_COUNT_WORDS) else str(n)


def design_plant_names(doc: dict) -> tuple[str, list[str]]:
    """``(nominal, identified)`` names of a design summary: its ``plants`` key, or G0 and
    G1..Gn (n = the length of ``nugap_max``) for a summary written before that key."""
    plants = doc.get("plants") if isinstance(doc.get("plants"), dict) else {}
    count = len(doc.get("nugap_max") or [])
    names = plants.get("identified")
    if not (isinstance(names, list) and len(names) == count):
        names = [f"G{i + 1}" for i in range(count)]
    nominal = plants.get("nominal")
    return (nominal if isinstance(nominal, str) else "G0"), [str(n) for n in names]


def _plants_source_markdown(doc: dict) -> list[str]:
    plants = doc.get("plants")
    if not isinstance(plants, dict) or not isinstance(plants.get("file"), str):
        return []
    digest = plants.get("sha256")
    return [f"Plants: `{plants['file']}`" + (f" (sha256 `{digest}`)" if isinstance(digest, str)
                                             else "") + ".", ""]


def _robust_stability_markdown(doc: dict, nominal: str) -> list[str]:
    robust = doc.get("robust_stability")
    if not isinstance(robust, dict) or not isinstance(robust.get("by_plant"), dict):
        return []
    lines = ["", f"Robust stability of the published PIs on each plant (guaranteed where "
             f"nu-gap({nominal}, G) < b({nominal}, C); closed-loop poles continuous and sampled at "
             f"T = {_num(robust.get('sample_time_s'), '{:g}')} s):", "",
             f"| plant | nu-gap to {nominal} | " + " | ".join(
                 f"{c}: guarantee, b(G, C), max Re pole (rad/s), max \\|z\\|, stable"
                 for c in CHARACTERS)
             + " |", "|---|---|" + "---|" * len(CHARACTERS)]
    for name, entry in robust["by_plant"].items():
        cells = []
        for c in CHARACTERS:
            loop = entry.get(c) if isinstance(entry.get(c), dict) else {}
            cells.append(f"{_yes_no(loop.get('covered'), 'holds', 'NO')}, {_num(loop.get('b'))}, "
                         f"{_num(loop.get('max_real_pole_rad_s'))}, "
                         f"{_num(loop.get('max_pole_radius_sampled'))}, "
                         f"{_yes_no(loop.get('stable'), 'yes', 'NO')}")
        lines.append(f"| {name} | {_num(entry.get('nugap_to_nominal'))} | " + " | ".join(cells)
                     + " |")
    outside = _plants_and_controllers(robust.get("outside_guarantee"))
    if outside:
        lines += ["", f"Outside the nu-gap guarantee: {outside}."]
    if robust.get("stable") is False:
        lines += ["", f"**The published bank is unstable on: "
                      f"{_plants_and_controllers(robust.get('unstable'))}.**"]
    return lines


def _plants_and_controllers(entries) -> str:
    """``A1 (f, m); A2 (s)`` of a list of ``{plant, controllers}``."""
    if not isinstance(entries, list):
        return ""
    return "; ".join(f"{e.get('plant')} ({', '.join(map(str, e.get('controllers') or []))})"
                     for e in entries if isinstance(e, dict))


def _yes_no(value, yes: str, no: str) -> str:
    return "—" if not isinstance(value, bool) else (yes if value else no)


def design_markdown(doc: dict, source: str) -> str:
    """Nominal selection, margins, PIs (reduced and published), pre-compensators and the bank's
    robust stability on each plant (named as ``plants`` names them)."""
    lines = [f"Source: `{source}`.", "", *_plants_source_markdown(doc)]
    nugap_max = doc.get("nugap_max") or []
    nominal, names = design_plant_names(doc)
    index = doc.get("nominal_index")
    chosen = (names[index - 1] if isinstance(index, int) and 1 <= index <= len(names)
              else f"candidate {index}")
    plants = "the one plant" if len(names) == 1 else f"the {_count_words(len(names))} plants"
    lines.append(f"Nominal selection (min over candidates of the max nu-gap to {plants}): "
                 f"{chosen}.")
    lines.append("")
    lines.append("| candidate | " + " | ".join(names) + " |")
    lines.append("|---|" + "---|" * len(nugap_max))
    lines.append("| max nu-gap | " + " | ".join(_num(v) for v in nugap_max) + " |")
    lines.append("")
    lines.append(f"| controller | eps_max (shaped) | b(Gs, Kbar) | b({nominal}, K) | kp reduced | "
                 f"ki reduced | kp published | ki published | b({nominal}, C published) |")
    lines.append("|---|---|---|---|---|---|---|---|---|")
    for c in CHARACTERS:
        lines.append(
            f"| {c} | {_num(_get(doc, 'margins', c, 'eps_max'))} | "
            f"{_num(_get(doc, 'margins', c, 'b_shaped'))} | {_num(_get(doc, 'margins', c, 'b'))} | "
            f"{_num(_get(doc, 'pi', c, 'kp'))} | {_num(_get(doc, 'pi', c, 'ki'))} | "
            f"{_num(_get(doc, 'pi_published', c, 'kp'))} | "
            f"{_num(_get(doc, 'pi_published', c, 'ki'))} | {_num(_get(doc, 'pi_margin', c))} |")
    lines += ["", f"eps_max (shaped): the largest generalized stability margin of the shaped "
              f"plant Gs = {nominal} W (1/gamma_min of the Glover–McFarlane synthesis); "
              f"b(Gs, Kbar): the margin of its central controller Kbar (at the design's "
              f"gamma, 1.001 gamma_min by default); "
              f"b({nominal}, K): that of the loop-shaping controller K = W Kbar on the nominal; "
              f"kp, ki: the PI reduced from K and the published one, kp in V/µm and ki in "
              f"V/(µm s); b({nominal}, C published): the published PI's margin on the nominal. "
              f"A margin b is between 0 and 1: C stabilises every plant within nu-gap b of "
              f"the plant it is computed on."]
    pre = doc.get("precompensators") or {}
    freqs = sorted({f for by_f in pre.values() for f in by_f}, key=float)
    if freqs:
        lines.append("")
        lines.append(f"Pre-compensators `Cpre(s) = k (s + b) / (s + a)` (published PIs on "
                     f"{nominal}):")
        lines.append("")
        lines.append("| controller | " + " | ".join(f"{f} Hz: k, b (rad/s), a (rad/s)"
                                                   for f in freqs) + " |")
        lines.append("|---|" + "---|" * len(freqs))
        for c in CHARACTERS:
            cells = []
            for f in freqs:
                entry = _get(pre, c, f) or {}
                cells.append(f"{_num(entry.get('k'))}, {_num(entry.get('b'))}, "
                             f"{_num(entry.get('a'), '{:g}')}")
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
    lines += _robust_stability_markdown(doc, nominal)
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# The report


#: The study the report reproduces (as cited in README.md and docs/method.md).
STUDY_CITATION = ("*AI-Based Model Estimation for a Precision Positioning Stage Employing Multiple "
                  "Control Switching*, Micromachines **16**(12), 1305 (2025), "
                  "<https://doi.org/10.3390/mi16121305>")


#: What the estimation section says of a run on a plant FMU of its own interface.
NO_TRUE_PLANT = ("The sine2 M.E. + C.S. run's plant is a plant FMU of its own interface "
                 "(`plant.fmu_input` / `fmu_output`), which gives no true model: the ν-gaps "
                 "of the estimates to the true plant are not computed, and there is no figure.")

#: report.md's mode line starts with MODE_PREFIX; a full report's goes on with FULL_MODE
#: (the shipped files) or FULL_MODE_OF (the files of another folder, ``--scenarios DIR``).
MODE_PREFIX = "Mode: "
FULL_MODE = "full (the shipped scenario files as they are)"
FULL_MODE_OF = "full (the scenario files of {folder}, not the shipped ones)"


def is_full_report(report_md: Path) -> bool:
    """Whether ``report_md`` is a full (not quick) report of :func:`report_markdown`."""
    try:
        with open(report_md, encoding="utf-8") as handle:
            head = handle.read(4096)
    except (OSError, UnicodeDecodeError):
        return False
    return f"\n{MODE_PREFIX}full (" in head


def report_markdown(runs: list[ReportRun], table: dict, estimation: dict | str | None,
                    design_md: str, quick: bool, estimator: str | None, total_wall_s: float,
                    scenarios_dir: Path | None = None) -> str:
    """The whole ``report.md`` text; ``scenarios_dir``: the folder the runs' files came from,
    None for the shipped one (named, with each file and plant FMU, when it is another)."""
    sections = ["# cosim: reproduction of the study", "",
                f"The study: {STUDY_CITATION}", ""]
    own = scenarios_dir is not None and not _same_folder(scenarios_dir, SCENARIOS_DIR)
    if quick:
        mode = "**quick** (shortened runs on the in-process LTI plant; not the study's figures)"
    else:
        mode = FULL_MODE_OF.format(folder=f"`{scenarios_dir}`") if own else FULL_MODE
    sections += [f"{MODE_PREFIX}{mode}. {len(runs)} runs, {total_wall_s:.1f} s of wall time.", ""]
    sections += ["## Metrics (the study's table)", "",
                 "All figures on the true displacement y_true against the raw reference r "
                 "(definitions: `cosim/loop/metrics.py` and docs/usage.md). The \"study\" column holds "
                 "only the figures the study publishes as numbers; it does not say in which "
                 "configuration they were measured. A cell \"n/a\": the configuration is not "
                 "run on that input (Cpre only on the sines); \"—\": the run has no such figure "
                 "(null in table2.json: a steady-state figure of a run that ends before "
                 "its steady-state window starts, a settling time the run does not reach). "
                 "The study's phase lags are 9 whole samples "
                 "at both frequencies, which fits the peak-delay reading better than the "
                 "fundamental's lag. Which of the study's figures this reproduces, which it "
                 "does not, by how much and why: the project's docs/study.md.", "",
                 metrics_table_markdown(table, steady_windows(runs)), "",
                 "Switching and estimation counts:", "", switching_table_markdown(table), ""]
    sections += ["## Responses", ""]
    for input_name in INPUTS:
        sections += [f"### {INPUT_LABELS[input_name]}", "",
                     f"![{input_name}](response_{input_name}.png)", ""]
    sections += ["## Estimation on the 2 Hz sine (M.E. + C.S.)", ""]
    if estimation is None:
        sections += ["No sine2 M.E. + C.S. run.", ""]
    elif estimation is NO_TRUE_PLANT:
        sections += [NO_TRUE_PLANT, ""]
    else:
        first = estimation["first_update_s"]
        sections += [
            "The dashed curves are the model in the predictor, i.e. the last estimate the "
            "guard accepted (G0 until one is); the dots are the estimator's raw estimates, "
            "accepted or not (those off the panel's scale, the range of the true plant and "
            "the predictor's model widened by that range on each side, are counted in the "
            "legend, not drawn); the gains are the bank's adapted PIs, recomputed from the "
            "predictor's model with the function the supervisor uses (`adapt_bank` with "
            "`adapt_pi`).", "",
            f"- mean δ(G_est, G_i) over the run: {estimation['mean_gap_est']:.4f}; "
            f"mean δ(G0, G_i): {estimation['mean_gap_nominal']:.4f} "
            f"(every {GAP_STRIDE} samples);",
            (f"- first model update at t = {first:.3f} s; means from then on: δ(G_est, G_i) "
             f"{estimation['mean_gap_est_after']:.4f}, δ(G0, G_i) "
             f"{estimation['mean_gap_nominal_after']:.4f};") if first is not None else
            "- no estimate passed the guard in this run: the predictor kept G0 throughout, so "
            "δ(G_est, G_i) equals δ(G0, G_i);",
            "", "![estimation](estimation_sine2.png)", ""]
    sections += ["## Design summary", "", design_md, ""]
    sections += ["## How this report was made", "",
                 "| run | scenario file | plant | estimator | duration (s) | seed | wall (s) |",
                 "|---|---|---|---|---|---|---|"]
    for run in runs:
        s = run.result.scenario
        est = s.estimation.estimator if s.estimation.enabled else "—"
        file = f"`{run.path}`" if own else f"`scenarios/{run.path.name}`"
        plant = s.plant.kind + (f" (`{s.plant.fmu_path}`)" if s.plant.fmu_path else "")
        sections.append(f"| {s.name} | {file} | {plant} | {est} | "
                        f"{s.duration_s:g} | {s.seed} | {run.wall_s:.2f} |")
    command = "cosim report" + (" --quick" if quick else "")
    if own:
        command += f" --scenarios {scenarios_dir}"
    if estimator is not None:
        command += f" --estimator {estimator}"
    sections += ["", f"Command: `{command}`.", ""]
    return "\n".join(sections)


def _same_folder(a: Path, b: Path) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except OSError:
        return False


def write_report(runs: list[ReportRun], out_dir: Path, design_json: Path, quick: bool,
                 estimator: str | None, total_wall_s: float,
                 scenarios_dir: Path | None = None) -> Path:
    """Write the report folder atomically (temporary sibling, renamed into place)."""
    from cosim.design.inputs import load_design_inputs
    from cosim.files import atomic_folder
    from cosim.plant.data import load_plant_set

    out_dir = Path(out_dir)
    plant_set = load_plant_set()
    kp0, ki0 = load_design_inputs().published_bank()
    table = table2(runs)
    doc, source = design_document(design_json)
    with atomic_folder(out_dir) as temp:
        for input_name in INPUTS:
            mine = [r for r in runs if r.input_name == input_name]
            if mine:
                plot_responses(input_name, mine, temp / f"response_{input_name}.png")
        estimation = None
        sine2 = [r for r in runs if r.input_name == "sine2" and r.configuration == "me_cs"]
        if sine2:
            from cosim.loop.plots import true_plants

            plants = true_plants(sine2[0].result.scenario)
            if plants is None:
                estimation = NO_TRUE_PLANT
            else:
                estimation = estimation_summary(sine2[0].result, plants, plant_set.nominal,
                                                kp0, ki0)
                plot_estimation(estimation, sine2[0].result.timeseries["plant_index"],
                                temp / "estimation_sine2.png", plants)
        (temp / "table2.json").write_text(
            json.dumps(table, indent=2, sort_keys=True, allow_nan=False) + "\n", encoding="utf-8")
        text = report_markdown(runs, table, estimation, design_markdown(doc, source), quick,
                               estimator, total_wall_s, scenarios_dir)
        (temp / "report.md").write_text(text, encoding="utf-8")
    return out_dir
