"""The study's figures, pinned: every shipped scenario of ``cosim report`` (full runs, the plant
FMU, the seeds of the scenario files) and the fixed-PI square runs give the figures the README
quotes, to stated tolerances.

Where the numbers come from: ``cosim report`` (README, "Reproducing the study", and the table
of "Measured" under the metrics definitions), measured on main at 77bf853 (after the sampled Cpre,
the raw-reference scoring, the physical plant redraw and the Kalman estimator with the physical
guard landed); the M.E. rows re-measured when the guard began to test the newest samples of its
window.
Tolerances: times to 1e-5 s (a fraction of the 1 ms sample; settling times are whole samples),
overshoot to 0.005 percentage points (the README quotes two decimals: 6.41), RMSE and max error
to 1e-4 relative, lags to 0.005 deg, counts (switches, accepted / rejected estimates) exactly.

These move on purpose when the controllers, the pre-compensator, the supervisor's scoring or
the estimator change: then re-measure (``python -m cosim.cli report``) and re-pin here and in
the README together. Two tables of the docs are held to the runs cell by cell, at the
precision each cell shows: docs/study.md's ``cosim report`` table and docs/usage.md's
"Measured" table; a change that moves a figure fails here until the doc moves with it.
"""

from __future__ import annotations

import re

import pytest

from cosim.paths import SCENARIOS_DIR
from doc_tables import DOCS_DIR, number_matches, table_rows

STUDY_DOC = DOCS_DIR / "study.md"

TIME_TOL_S = 1e-5
OVERSHOOT_TOL_PCT = 0.005
ERROR_RTOL = 1e-4
LAG_TOL_DEG = 0.005

STEP = ("rise_time_s", "settling_time_s", "settling_time_from_zero_s", "overshoot_pct")
LAGS = ("phase_lag_fundamental_deg", "phase_lag_peak_delay_deg")

#: (input, configuration) -> the figures; None where a figure does not apply.
PINNED = {
    ("square", "cs"): dict(rise_time_s=0.0147233, settling_time_s=0.045,
                           settling_time_from_zero_s=1.545, overshoot_pct=6.41295,
                           rmse_um=0.596068, max_abs_error_um=10.0, switch_count=77,
                           model_updates=0, rejected_estimates=0),
    ("square", "me_cs"): dict(rise_time_s=0.0147233, settling_time_s=0.045,
                              settling_time_from_zero_s=1.545, overshoot_pct=6.41295,
                              rmse_um=0.595994, max_abs_error_um=10.0, switch_count=86,
                              model_updates=1, rejected_estimates=19),
    ("ramp20", "cs"): dict(rmse_um=0.155969, max_abs_error_um=1.267715, switch_count=2,
                           model_updates=0, rejected_estimates=0),
    ("ramp20", "me_cs"): dict(rmse_um=0.15672, max_abs_error_um=1.26151, switch_count=33,
                              model_updates=13, rejected_estimates=42),
    ("ramp50", "cs"): dict(rmse_um=0.298757, max_abs_error_um=0.975944, switch_count=0,
                           model_updates=0, rejected_estimates=0),
    ("ramp50", "me_cs"): dict(rmse_um=0.323512, max_abs_error_um=0.987417, switch_count=4,
                              model_updates=7, rejected_estimates=44),
    ("sine2", "cs"): dict(rmse_um=0.520250, max_abs_error_um=1.105995,
                          phase_lag_fundamental_deg=4.1728, phase_lag_peak_delay_deg=5.58,
                          switch_count=36, model_updates=0, rejected_estimates=0),
    ("sine2", "me_cs"): dict(rmse_um=0.522990, max_abs_error_um=1.105995,
                             phase_lag_fundamental_deg=4.2003, phase_lag_peak_delay_deg=5.76,
                             switch_count=36, model_updates=2, rejected_estimates=4),
    ("sine2", "me_cs_cpre"): dict(rmse_um=0.0359358, max_abs_error_um=0.561547,
                                  phase_lag_fundamental_deg=0.0,
                                  phase_lag_peak_delay_deg=0.0, switch_count=12,
                                  model_updates=3, rejected_estimates=4),
    ("sine5", "cs"): dict(rmse_um=1.387062, max_abs_error_um=2.643974,
                          phase_lag_fundamental_deg=10.9237, phase_lag_peak_delay_deg=15.3692,
                          switch_count=90, model_updates=0, rejected_estimates=0),
    ("sine5", "me_cs"): dict(rmse_um=1.39457, max_abs_error_um=2.64397,
                             phase_lag_fundamental_deg=10.9971,
                             phase_lag_peak_delay_deg=15.7846, switch_count=90,
                             model_updates=2, rejected_estimates=5),
    ("sine5", "me_cs_cpre"): dict(rmse_um=0.0884412, max_abs_error_um=1.40371,
                                  phase_lag_fundamental_deg=0.0,
                                  phase_lag_peak_delay_deg=0.0, switch_count=17,
                                  model_updates=3, rejected_estimates=10),
}

#: The fixed-PI square runs (``cosim run scenarios/square_pi_*.toml --plant lti``; README table
#: "Measured"): rise s, settling s, overshoot %, RMSE um.
PINNED_PI = {
    "square_pi_f": (0.0106, 0.061, 25.8, 0.613),
    "square_pi_m": (0.0322, 0.049, 0.83, 0.796),
    "square_pi_s": (0.0952, 0.171, 0.0, 1.135),
}


@pytest.fixture(scope="module")
def study_table():
    from cosim.report import run_all, table2

    return table2(run_all(SCENARIOS_DIR, quick=False, estimator=None, log=lambda *_: None))


def _check(metrics: dict, pinned: dict, where: str) -> None:
    for key, expected in pinned.items():
        got = metrics[key]
        if key in ("switch_count", "model_updates", "rejected_estimates"):
            assert got == expected, (where, key, got)
        elif key == "overshoot_pct":
            assert got == pytest.approx(expected, abs=OVERSHOOT_TOL_PCT), (where, key, got)
        elif key.endswith("_s"):
            assert got == pytest.approx(expected, abs=TIME_TOL_S), (where, key, got)
        elif key.endswith("_deg"):
            assert got == pytest.approx(expected, abs=LAG_TOL_DEG), (where, key, got)
        else:
            assert got == pytest.approx(expected, rel=ERROR_RTOL), (where, key, got)


@pytest.mark.slow
@pytest.mark.parametrize("input_name, configuration", sorted(PINNED))
def test_the_report_reproduces_the_pinned_figures(study_table, input_name, configuration):
    metrics = study_table[input_name][configuration]
    pinned = PINNED[(input_name, configuration)]
    _check(metrics, pinned, f"{input_name}/{configuration}")
    for key in STEP:  # figures that do not apply are None, not a number
        assert (metrics[key] is not None) == (input_name == "square"), key
    for key in LAGS:
        assert (metrics[key] is not None) == input_name.startswith("sine"), key


def test_the_square_cs_overshoot_is_the_papers_6_41_pct(study_table):
    """The headline figure (published 6.46 %): 6.41 % with decisions every sample."""
    assert f"{study_table['square']['cs']['overshoot_pct']:.2f}" == "6.41"


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(PINNED_PI))
def test_the_fixed_pi_square_runs_give_the_readme_figures(name):
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides

    rise_s, settle_s, overshoot_pct, rmse_um = PINNED_PI[name]
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / f"{name}.toml"), {"plant.kind": "lti"})
    metrics = simulate(scenario).metrics
    # the README quotes three significant figures: hold each to half a unit of its last digit
    assert metrics["rise_time_s"] == pytest.approx(rise_s, abs=5e-5)
    assert metrics["settling_time_s"] == pytest.approx(settle_s, abs=5e-4)
    assert metrics["overshoot_pct"] == pytest.approx(overshoot_pct,
                                                     abs=0.05 if overshoot_pct > 10 else 0.005)
    assert metrics["rmse_um"] == pytest.approx(rmse_um, abs=5e-4)
    assert metrics["switch_count"] == 0 and metrics["model_updates"] == 0


#: docs/study.md's table of ``cosim report`` figures: its input labels and, for each figure
#: label, the metrics keys of its cell ("a / b" holds two).
DOC_INPUTS = {"square": "square", "ramp 20 µm/s": "ramp20", "ramp 50 µm/s": "ramp50",
              "sine 2 Hz": "sine2", "sine 5 Hz": "sine5"}
DOC_FIGURES = {
    "rise time (s)": ("rise_time_s",),
    "settling time from the edge / from t = 0 (s)": ("settling_time_s",
                                                     "settling_time_from_zero_s"),
    "overshoot (%)": ("overshoot_pct",),
    "max abs error / RMSE (µm)": ("max_abs_error_um", "rmse_um"),
    "RMSE t ≥ 1 s / without the 50 ms after redraws (µm)": ("rmse_steady_um",
                                                            "rmse_steady_no_redraw_um"),
    "max abs error t ≥ 1 s / without redraws (µm)": ("max_abs_error_steady_um",
                                                     "max_abs_error_steady_no_redraw_um"),
    "RMSE t ≥ 1 s / without redraws (µm)": ("rmse_steady_um", "rmse_steady_no_redraw_um"),
    "phase lag, fundamental / peak delay (°)": ("phase_lag_fundamental_deg",
                                                "phase_lag_peak_delay_deg"),
    "max abs error / RMSE, t ≥ 1 s (µm)": ("max_abs_error_steady_um", "rmse_steady_um"),
}
DOC_CONFIGURATIONS = ("cs", "me_cs", "me_cs_cpre")


def study_doc_cells() -> list[tuple[str, str, str, str]]:
    """(input, figure label, configuration, cell text) of every figure cell of docs/study.md's
    table of ``cosim report`` figures (the one headed "| input | figure | C.S. |")."""
    cells = []
    header = "| input | figure | C.S. | M.E. + C.S. | M.E. + C.S. + Cpre | study |"
    for label, figure, *values in table_rows(STUDY_DOC, header):
        for configuration, text in zip(DOC_CONFIGURATIONS, values):
            if text:
                cells.append((DOC_INPUTS[label], figure, configuration, text))
    return cells


def test_the_study_doc_table_names_known_rows_only():
    """Every row of the table is read (a stray line would cut it short) and every cell that
    applies holds a figure: C.S. and M.E. on every input, Cpre on the sines."""
    cells = study_doc_cells()
    rows = {(input_name, figure) for input_name, figure, _, _ in cells}
    assert len(rows) == 17 and len(cells) == 40
    for input_name, figure in rows:
        configurations = {c for i, f, c, _ in cells if (i, f) == (input_name, figure)}
        expected = {"cs", "me_cs"} | ({"me_cs_cpre"} if input_name.startswith("sine") else set())
        assert configurations == expected, (input_name, figure, configurations)
    assert all(figure in DOC_FIGURES for _, figure, _, _ in cells)
    assert all(re.fullmatch(r"[\u2212-]?[0-9.]+( / [\u2212-]?[0-9.]+)?", text)
               for *_, text in cells)


@pytest.mark.slow
def test_the_study_doc_table_is_what_cosim_report_gives(study_table):
    """Every figure cell of docs/study.md's report table, held to a full run at the precision
    the table shows: the table moves with the code or this fails."""
    wrong = []
    for input_name, figure, configuration, text in study_doc_cells():
        metrics = study_table[input_name][configuration]
        keys = DOC_FIGURES[figure]
        parts = text.split(" / ")
        assert len(parts) == len(keys), (input_name, figure, text)
        for key, part in zip(keys, parts):
            if not number_matches(metrics[key], part):
                wrong.append(f"{input_name} / {figure} / {configuration}: the doc says {part}, "
                             f"the run gives {key} = {metrics[key]:.6g}")
    assert not wrong, "\n".join(wrong)


USAGE_DOC = DOCS_DIR / "usage.md"
USAGE_HEADER = ("| scenario | config | rise s | settle s | settle from 0 s | OS % | RMSE µm "
                "| max err µm | RMSE t ≥ 1 s | max err t ≥ 1 s | lag fund. ° | lag peak ° "
                "| switches |")
USAGE_KEYS = ("rise_time_s", "settling_time_s", "settling_time_from_zero_s", "overshoot_pct",
              "rmse_um", "max_abs_error_um", "rmse_steady_um", "max_abs_error_steady_um",
              "phase_lag_fundamental_deg", "phase_lag_peak_delay_deg", "switch_count")
"""docs/usage.md's "Measured" table: its figure columns, in order, as metrics keys."""


def _usage_scenarios(label: str) -> list[str]:
    """``"ramp20_cs / _me_cs"`` -> ``["ramp20_cs", "ramp20_me_cs"]``; ``"square_pi_f / _m /
    _s"`` -> the three fixed-PI files."""
    first, *suffixes = (part.strip() for part in label.split(" / "))
    stem = first[: first.rindex("_")]  # each suffix replaces the first name's last "_..." part
    return [first] + [stem + suffix for suffix in suffixes]


def usage_doc_cells() -> list[tuple[str, str, str]]:
    """(scenario, metrics key, cell text) of every figure of docs/usage.md's "Measured" table;
    a cell of "a / b" gives each of the row's scenarios its own, a single figure all of them."""
    cells = []
    for label, _config, *values in table_rows(USAGE_DOC, USAGE_HEADER):
        names = _usage_scenarios(label)
        for key, text in zip(USAGE_KEYS, values, strict=True):
            if text in ("", "–"):
                continue
            parts = text.split(" / ")
            assert len(parts) in (1, len(names)), (label, key, text)
            for name, part in zip(names, parts * len(names) if len(parts) == 1 else parts):
                cells.append((name, key, part))
    return cells


def test_the_usage_doc_table_parses_into_shipped_scenarios():
    cells = usage_doc_cells()
    names = {name for name, _, _ in cells}
    assert {"square_pi_m", "ramp20_me_cs", "sine5_me_cs", "robust_sine2_me_cs_cpre"} <= names
    assert all((SCENARIOS_DIR / f"{name}.toml").is_file() for name in names)
    assert len(names) == 21 and len(cells) == 141  # every shipped scenario


@pytest.mark.slow
def test_the_usage_doc_table_is_what_the_runs_give(study_table):
    """docs/usage.md's "Measured" table (``cosim run scenarios/*.toml --plant lti``), every
    figure held to a run at the precision it shows: the report's runs for the study's files
    (the FMU plant, equal to the LTI plant to 1e-9), LTI runs for the others."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides

    by_name = {metrics["scenario_name"]: metrics
               for configurations in study_table.values() for metrics in configurations.values()}
    wrong = []
    for name, key, text in usage_doc_cells():
        if name not in by_name:
            scenario = with_overrides(load_scenario(SCENARIOS_DIR / f"{name}.toml"),
                                      {"plant.kind": "lti"})
            by_name[name] = simulate(scenario).metrics
        value = by_name[name][key]
        if key == "switch_count":
            matches = value == int(text)
        else:
            matches = value is not None and number_matches(float(value), text)
        if not matches:
            wrong.append(f"{name} / {key}: the doc says {text}, the run gives {value}")
    assert not wrong, "\n".join(wrong)
