"""cosim report: the study's table layout, the estimation figures' arithmetic, the quick run."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from cosim import report
from cosim.cli import main
from cosim.estimators.runtime import DEFAULT_ONNX
from cosim.files import write_manifest
from cosim.design.gap import nugap
from cosim.paths import SCENARIOS_DIR
from cosim.plant.data import load_plant_set

METRIC_KEYS = ("rise_time_s", "settling_time_s", "overshoot_pct", "rmse_um", "max_abs_error_um",
               "phase_lag_deg")


def _quick_args(out) -> list[str]:
    args = ["report", "--quick", "--out", str(out)]
    if not DEFAULT_ONNX.is_file():  # the estimator file is build output of cosim export onnx
        args += ["--estimator", "rls"]
    return args


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "report"
    status = main(_quick_args(out))
    return status, out


def test_quick_report_writes_every_file(quick_report):
    status, out = quick_report
    assert status == 0
    names = {p.name for p in out.iterdir()}
    expected = {"report.md", "table2.json", "estimation_sine2.png"}
    expected |= {f"response_{i}.png" for i in report.INPUTS}
    assert expected <= names
    assert not any(n.startswith(".") for n in names)
    assert not list(out.parent.glob(".report.*")), "temporary folder left behind"


def test_table2_has_the_study_layout(quick_report):
    _, out = quick_report
    table = json.loads((out / "table2.json").read_text())
    assert sorted(table) == sorted(report.INPUTS)
    for input_name, by_config in table.items():
        expected = ["cs", "me_cs", "me_cs_cpre"] if input_name.startswith("sine") else ["cs", "me_cs"]
        assert sorted(by_config) == sorted(expected), input_name
        for configuration, metrics in by_config.items():
            assert set(METRIC_KEYS) <= set(metrics)
            assert "scenario" not in metrics
            assert metrics["rmse_um"] is not None and metrics["rmse_um"] > 0
    assert table["square"]["cs"]["overshoot_pct"] is not None
    assert table["ramp20"]["cs"]["overshoot_pct"] is None
    assert table["sine2"]["me_cs_cpre"]["phase_lag_deg"] is not None
    # Cpre is there to remove the lag: the pre-compensated loop lags less than the plain one.
    assert abs(table["sine2"]["me_cs_cpre"]["phase_lag_deg"]) < table["sine2"]["me_cs"]["phase_lag_deg"]


def test_report_markdown_links_its_images_and_quotes_only_spec_values(quick_report):
    _, out = quick_report
    text = (out / "report.md").read_text()
    assert "Micromachines" in text and "https://doi.org/10.3390/mi16121305" in text  # cited
    for input_name in report.INPUTS:
        assert f"(response_{input_name}.png)" in text
    assert "(estimation_sine2.png)" in text
    assert "| input | figure | unit | C.S. | M.E. + C.S. | M.E. + C.S. + Cpre | study (published) |" in text
    assert "6.46 (published, square wave)" in text
    assert "quick" in text
    # what reproduces the study and what does not is said in one place, which the report names
    assert "by how much and why: the project's docs/study.md." in text
    assert "Nominal selection" in text and "G4" in text
    # every number of the study column is one of the three published figures
    metrics_section = text.split("## Metrics", 1)[1].split("Switching and estimation", 1)[0]
    study_cells = [line.rsplit("|", 2)[1].strip() for line in metrics_section.splitlines()
                   if line.startswith("| ")]
    quoted = [c for c in study_cells[1:] if c]
    assert len(quoted) == 3, quoted


def test_the_estimation_section_says_which_raw_estimates_the_figure_leaves_out(quick_report):
    """The figure leaves out a raw estimate off its panel's scale (the true plant's and the
    predictor's range, widened by that range each side: a few per cent on the study's plants);
    the text said "beyond ten times the true value's scale", a rule the figure no longer has."""
    _, out = quick_report
    section = (out / "report.md").read_text().split("## Estimation on the 2 Hz sine", 1)[1]
    section = section.split("\n## ", 1)[0]
    assert "ten times" not in section
    assert ("those off the panel's scale, the range of the true plant and the predictor's "
            "model widened by that range on each side, are counted in the legend") in section


def test_the_metrics_section_says_what_its_empty_cells_mean(quick_report):
    """The table has two marks for a missing figure, "n/a" and "—"; the text says which is which
    (the quick ramps, 1 s long, have a "—" in every steady-state row)."""
    _, out = quick_report
    section = (out / "report.md").read_text().split("## Metrics", 1)[1]
    section = section.split("Switching and estimation", 1)[0]
    assert "| — |" in section and "| n/a |" in section
    assert 'A cell "n/a": the configuration is not run on that input' in section
    assert '"—": the run has no such figure (null in table2.json' in section


def test_metrics_table_rows_and_missing_columns():
    table = {"square": {"cs": {"rise_time_s": 0.01, "settling_time_s": None,
                               "settling_time_from_zero_s": None, "overshoot_pct": 6.4,
                               "rmse_um": 0.5}},
             "sine5": {"me_cs_cpre": {"phase_lag_deg": -0.3, "phase_lag_peak_delay_deg": 1.0,
                                      "max_abs_error_um": 1.2, "rmse_um": 0.2}}}
    lines = report.metrics_table_markdown(table).splitlines()
    rows = lines[2:]
    assert len(rows) == 5 + 4 + 2 * len(report.STEADY_ROWS)  # + the steady-state rows
    steady = [r for r in rows if "steady state" in r]
    assert len(steady) == 2 * len(report.STEADY_ROWS) and all("| — |" in r for r in steady[:4])
    overshoot = next(r for r in rows if "overshoot" in r)
    assert "| 6.40 | n/a | n/a | 6.46 (published, square wave) |" in overshoot
    settling = next(r for r in rows if "from the edge" in r)
    assert "| — |" in settling
    lag = next(r for r in rows if "peak delay" in r)
    assert "| n/a | n/a | 1.00 | 16.20 (9 samples, published) |" in lag


def test_params_to_coefficients_round_trip():
    plants = load_plant_set().identified
    pzk = np.array([g.poles_zero_gain() for g in plants])
    coeffs = report.params_to_coefficients(pzk)
    expected = np.array([[g.b1, g.b0, g.a1, g.a0] for g in plants])
    np.testing.assert_allclose(coeffs, expected, rtol=1e-12)


def test_nugaps_over_time_zero_for_the_true_plant_and_nominal_otherwise():
    plant_set = load_plant_set()
    plants, nominal = plant_set.identified, plant_set.nominal
    index = np.array([1, 1, 7, 7, 3])
    true = np.array([[plants[i - 1].b1, plants[i - 1].b0, plants[i - 1].a1, plants[i - 1].a0]
                     for i in index])
    gap_est, gap_nominal = report.nugaps_over_time(true, index, plants, nominal)
    np.testing.assert_allclose(gap_est, 0.0, atol=1e-6)
    for i, g in zip(index, gap_nominal):
        assert g == pytest.approx(nugap(nominal, plants[i - 1]), rel=1e-9)
    nominal_rows = np.tile([nominal.b1, nominal.b0, nominal.a1, nominal.a0], (index.size, 1))
    gap_est, gap_nominal = report.nugaps_over_time(nominal_rows, index, plants, nominal)
    np.testing.assert_allclose(gap_est, gap_nominal, rtol=1e-3, atol=1e-5)
    assert np.all(gap_nominal > 0)


def test_adapted_gains_follow_the_model_segments():
    from cosim.design.adaptation import adapt_pi

    plant_set = load_plant_set()
    nominal, g7 = plant_set.nominal, plant_set.identified[6]
    kp0, ki0 = [0.0715, 0.0407, 0.0232], [24.2909, 7.2924, 2.9655]
    kp, ki = report.adapted_gains_over_time(((0, nominal), (3, g7)), 5, nominal, kp0, ki0)
    np.testing.assert_allclose(kp[:3], np.tile(kp0, (3, 1)), rtol=1e-12)
    np.testing.assert_allclose(ki[:3], np.tile(ki0, (3, 1)), rtol=1e-12)
    for i in range(3):
        kp_i, ki_i = adapt_pi(kp0[i], ki0[i], nominal, g7)
        assert kp[4, i] == pytest.approx(kp_i) and ki[4, i] == pytest.approx(ki_i)
    assert not np.allclose(ki[4], ki0)  # G7 differs from G0: the gains must move


def test_the_estimation_figures_carry_a_model_in_use_with_complex_poles():
    """A drifted plant's model may have complex poles, whose (p1, p2, z, k) columns are NaN:
    the report's gains and nu-gaps come from the run's models in use (coefficients), finite."""
    from types import SimpleNamespace

    from cosim.plant.data import PlantModel

    plant_set = load_plant_set()
    plants, nominal = plant_set.identified, plant_set.nominal
    complex_poles = PlantModel("G_c", b1=1.5 * nominal.b1, b0=1.5 * nominal.b0, a1=60.0,
                               a0=nominal.a0)
    assert complex_poles.a1 ** 2 < 4 * complex_poles.a0  # complex poles indeed
    n = 40
    nan = np.full(n, np.nan)
    timeseries = {"t_s": np.arange(n) * 1e-3, "plant_index": np.ones(n, int),
                  "p1_rad_s": nan, "p2_rad_s": nan, "z_rad_s": nan, "k": nan,
                  "est_p1_rad_s": nan, "est_p2_rad_s": nan, "est_z_rad_s": nan, "est_k": nan}
    result = SimpleNamespace(timeseries=timeseries,
                             models_in_use=((0, nominal), (20, complex_poles)))
    kp0, ki0 = [0.0715, 0.0407, 0.0232], [24.2909, 7.2924, 2.9655]
    summary = report.estimation_summary(result, plants, nominal, kp0, ki0)
    assert np.all(np.isfinite(summary["kp"])) and np.all(np.isfinite(summary["ki"]))
    assert not np.allclose(summary["ki"][-1], summary["ki"][0])
    assert np.all(np.isfinite(summary["gap_est"]))
    assert summary["first_update_s"] == pytest.approx(0.020)


def test_missing_scenario_file_is_a_user_error_and_keeps_the_old_report(tmp_path, capsys):
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    for path in SCENARIOS_DIR.glob("*.toml"):
        shutil.copy(path, scenarios / path.name)
    (scenarios / "ramp50_me_cs.toml").unlink()
    out = tmp_path / "report"
    out.mkdir()
    (out / "report.md").write_text("previous report\n")
    write_manifest(out)  # as a previous cosim report
    status = main(["report", "--quick", "--scenarios", str(scenarios), "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 2
    assert f"{scenarios / 'ramp50_me_cs.toml'}: missing scenario file (expected the 12 files " \
        "square_cs.toml, square_me_cs.toml, ramp20_cs.toml" in err, err
    assert err.count("_cpre.toml") == 2  # only the sines have a Cpre configuration
    assert "Traceback" not in err
    assert (out / "report.md").read_text() == "previous report\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report", "scenarios"]


@pytest.mark.parametrize("argv, needle", [
    (["--scenarios", "no/such/folder"], "no such scenario folder"),
    (["--estimator", "magic"], "--estimator 'magic'"),
])
def test_bad_options_exit_2(tmp_path, capsys, argv, needle):
    status = main(["report", "--quick", "--out", str(tmp_path / "r")] + argv)
    assert status == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_quick_shortens_and_uses_the_lti_plant():
    path = report.scenario_path(SCENARIOS_DIR, "square", "cs")
    scenario = report.load_report_scenario(path, "square", quick=True, estimator=None)
    assert scenario.plant.kind == "lti"
    assert scenario.duration_s == report.QUICK_DURATION_S["square"]
    assert scenario.outputs.plot is False
    full = report.load_report_scenario(path, "square", quick=False, estimator=None)
    assert full.plant.kind == "fmu" and full.duration_s == 6.0
    me = report.load_report_scenario(report.scenario_path(SCENARIOS_DIR, "sine2", "me_cs"),
                                     "sine2", quick=True, estimator="rls")
    assert me.estimation.estimator == "rls"


def test_a_quick_report_over_a_full_one_says_it_will_replace_it(tmp_path, capsys,
                                                                  monkeypatch):
    """The toolchain replaces its own report, but a quick one about to be written over a full
    one (minutes of runs) says so before its runs, while a Ctrl-C still keeps the full one; over
    a quick one it says nothing.  The full report is the text report_markdown writes."""
    full = report.report_markdown([], {}, None, "", quick=False, estimator=None,
                                  total_wall_s=60.0)
    out = tmp_path / "report"
    out.mkdir()
    (out / "report.md").write_text(full)
    write_manifest(out)  # as a previous cosim report
    assert report.is_full_report(out / "report.md")
    said_before_the_runs = []
    real_run_all = report.run_all
    monkeypatch.setattr(report, "run_all", lambda *a, **k: (
        said_before_the_runs.append(capsys.readouterr().err), real_run_all(*a, **k))[1])
    assert main(_quick_args(out)) == 0
    assert (f"cosim: note: the quick report will replace the full one in {out} (give --out "
            "another folder to keep both)") in said_before_the_runs[0]
    assert not report.is_full_report(out / "report.md")
    assert main(_quick_args(out)) == 0
    assert "will replace" not in said_before_the_runs[1] + capsys.readouterr().err


def test_a_report_of_another_folder_names_it_and_does_not_claim_the_shipped_files(tmp_path):
    """``--scenarios DIR``: the mode line, the command and the files are DIR's, and the report
    is still a full one (a quick report over it says so); the shipped folder given explicitly
    is the shipped mode."""
    own = report.report_markdown([], {}, None, "", quick=False, estimator=None,
                                 total_wall_s=1.0, scenarios_dir=tmp_path / "mine")
    assert report.FULL_MODE not in own
    assert f"Mode: full (the scenario files of `{tmp_path / 'mine'}`, not the shipped ones)" in own
    assert f"Command: `cosim report --scenarios {tmp_path / 'mine'}`." in own
    (tmp_path / "report.md").write_text(own)
    assert report.is_full_report(tmp_path / "report.md")
    shipped = report.report_markdown([], {}, None, "", quick=False, estimator=None,
                                     total_wall_s=1.0, scenarios_dir=SCENARIOS_DIR)
    assert f"Mode: {report.FULL_MODE}" in shipped and "Command: `cosim report`." in shipped


def _three_plant_design(tmp_path):
    """The design.json of a user's 3-plant file named A1..A3 with a nominal N0 (the design's
    own keys, as cosim design writes them, with every figure made up but the names)."""
    doc = json.loads((report.MODELS_DIR / "design.json").read_text())
    doc["nominal_index"] = 2
    doc["nugap_max"] = doc["nugap_max"][:3]
    doc["plants"] = {"file": "mine.toml", "sha256": "ab" * 32, "nominal": "N0",
                     "identified": ["A1", "A2", "A3"]}
    by_plant = doc["robust_stability"]["by_plant"]
    doc["robust_stability"]["by_plant"] = {new: by_plant[old] for new, old in
                                           (("N0", "G0"), ("A1", "G1"), ("A2", "G2"), ("A3", "G3"))}
    doc["robust_stability"]["stable"] = False
    doc["robust_stability"]["unstable"] = [{"plant": "A3", "controllers": ["f"]}]
    path = tmp_path / "design.json"
    path.write_text(json.dumps(doc))
    return path


def test_the_design_section_names_a_users_plants_and_counts_them(tmp_path):
    doc, source = report.design_document(_three_plant_design(tmp_path))
    text = report.design_markdown(doc, source)
    assert "max nu-gap to the three plants): A2." in text
    assert "| candidate | A1 | A2 | A3 |" in text and "G1" not in text and "ten" not in text
    assert f"Plants: `mine.toml` (sha256 `{'ab' * 32}`)." in text
    assert "| controller | eps_max (shaped) | b(Gs, Kbar) | b(N0, K) |" in text
    assert "b(N0, C published)" in text and "(published PIs on N0)" in text
    assert "| A3 | " in text and "nu-gap to N0" in text
    assert "**The published bank is unstable on: A3 (f).**" in text
    assert "G0" not in text


def test_a_design_json_without_plant_names_reads_as_before(tmp_path):
    doc = json.loads((report.MODELS_DIR / "design.json").read_text())
    for key in ("plants", "robust_stability"):
        del doc[key]
    path = tmp_path / "design.json"
    path.write_text(json.dumps(doc))
    text = report.design_markdown(*report.design_document(path))
    assert "max nu-gap to the ten plants): G4." in text
    assert "| candidate | " + " | ".join(f"G{i}" for i in range(1, 11)) + " |" in text
    assert "b(G0, K)" in text and "Robust stability" not in text and "Plants:" not in text


@pytest.mark.parametrize("plants, fragment", [
    ([], "'plants' must be a table"),
    ({"identified": ["A1"]}, "'plants.identified' names 1 plants and 'nugap_max' has 10"),
    ({"identified": "A1"}, "'plants.identified' must be a list of plant names"),
    ({"nominal": 3, "identified": [f"G{i}" for i in range(1, 11)]}, "'plants.nominal' must be"),
])
def test_a_design_json_with_a_bad_plants_key_is_refused(tmp_path, plants, fragment):
    doc = json.loads((report.MODELS_DIR / "design.json").read_text())
    doc["plants"] = plants
    path = tmp_path / "design.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(report.UserError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        report.design_document(path)


def test_the_design_section_explains_its_columns_and_their_units():
    """The design tables' columns were named and not explained ("eps_max (shaped)", "b(Gs,
    Kbar)"), the gains, the pre-compensators' corners and the poles' real parts had no unit."""
    doc, source = report.design_document(report.MODELS_DIR / "design.json")
    text = report.design_markdown(doc, source)
    nominal = report.design_plant_names(doc)[0]
    assert f"eps_max (shaped): the largest generalized stability margin of the shaped plant " \
           f"Gs = {nominal} W" in text
    assert "kp in V/µm and ki in V/(µm s)" in text
    assert "Hz: k, b (rad/s), a (rad/s)" in text
    assert "max Re pole (rad/s)" in text


def test_the_steady_state_rows_say_the_window_the_runs_were_scored_over():
    """A scenarios folder of one's own may set ``[metrics] steady_start_s`` and
    ``redraw_exclusion_s``: the rows' labels follow the runs' (they said "t ≥ 1 s" and "50 ms"
    whatever the runs had used), and an input whose runs differ says so."""
    from types import SimpleNamespace

    def run(input_name, configuration, start_s, exclusion_s):
        scenario = {"metrics": {"steady_start_s": start_s, "redraw_exclusion_s": exclusion_s}}
        return report.ReportRun(input_name, configuration, None,
                                SimpleNamespace(metrics={"scenario": scenario}), 0.0)

    runs = [run("square", "cs", 0.5, 0.02), run("square", "me_cs", 0.5, 0.02),
            run("ramp20", "cs", 1.0, 0.05), run("ramp20", "me_cs", 2.0, 0.05)]
    windows = report.steady_windows(runs)
    assert windows == {"square": (0.5, 0.02), "ramp20": None}
    table = {"square": {"cs": {}}, "ramp20": {"cs": {}}, "sine2": {"cs": {}}}
    rows = report.metrics_table_markdown(table, windows).splitlines()
    square = [r for r in rows if r.startswith("| square") and "steady state" in r]
    assert "RMSE, steady state (t ≥ 0.5 s)" in square[0]
    assert "without the 20 ms after each redraw" in square[2]
    ramp = [r for r in rows if "20 µm/s" in r and "steady state" in r] or [
        r for r in rows if "ramp" in r.lower() and "steady state" in r]
    assert ramp and "each run's metrics.steady_start_s" in ramp[0]
    sine = [r for r in rows if "steady state" in r and "2 Hz" in r] or [
        r for r in rows if "sine" in r.lower() and "steady state" in r]
    assert sine and "(t ≥ 1 s)" in sine[0] and "50 ms" in sine[2]  # not named: the shipped one
