"""The benchmarks' own code on short cases, so that a change that breaks a benchmark fails here
rather than when somebody next runs it by hand: every configuration ``bench_loop.py`` times,
and ``bench_drift.py``'s table of where a study scenario loses."""

from __future__ import annotations

import re

import pytest

from benchmark_modules import load_benchmark

pytestmark = pytest.mark.slow

# the study's M.E. + C.S. case needs the estimator file (build output of cosim export onnx)
CONFIGS = ("fixed", "cs", "me_drift", "me_drift_no_cpre", "me_drift_fmu", "me_drift_fmu_cpre")


@pytest.mark.parametrize("config", CONFIGS)
def test_every_loop_benchmark_configuration_runs(config):
    bench = load_benchmark("bench_loop")
    counts: dict = {}
    us_per_step = bench.time_master(1500, config, None, counts)
    assert us_per_step > 0.0
    if config.startswith("me_drift"):
        # the drift case accepts estimates once the Kalman filter has seen the sine: the path
        # the benchmark exists to time
        assert counts["updates"] >= 1, counts


def test_the_fmu_configurations_are_the_drift_case_with_and_without_cpre():
    bench = load_benchmark("bench_loop")
    with_cpre = bench.Loop(10, "me_drift_fmu_cpre", None)
    without = bench.Loop(10, "me_drift_fmu", None)
    try:
        assert with_cpre.scenario.precompensator.enabled
        assert not without.scenario.precompensator.enabled
        assert with_cpre.prefilter is None  # the FMU filters inside
    finally:
        for loop in (with_cpre, without):
            loop.plant.close()
            loop.controller.close()


def test_where_a_study_scenario_loses_is_found_span_by_span():
    """ramp50_me_cs (LTI plant) loses most right after its 1.0 s redraw, with the other PI."""
    bench = load_benchmark("bench_drift")
    rows = bench.loss_by_span("ramp50_me_cs", "lti")
    assert rows, "no span where M.E. is more than 2 % off C.S."
    worst = max(rows, key=lambda row: row[2] / row[1])
    from_s, cs, me, _oracle, other_pi = worst
    assert from_s == pytest.approx(1.0) and me > 1.2 * cs and other_pi > 0


def test_the_guard_benchmark_measures_every_estimator_on_a_case(capsys):
    """``bench_guard.py``'s runs on one case, one seed, called in this process: a row per
    estimator (the default, the oracle and each fault), and the known gap it exists to show
    (the jumps fault on gain x1.5 / sine 2 Hz, docs/estimators.md) counted as a failure."""
    from cosim.estimators.faults import FAULT_NAMES

    bench = load_benchmark("bench_guard")
    rows = [bench.run_cell("gain_x1.5", "sine2", name, 3)
            for name in ("cs", "default", "oracle", *FAULT_NAMES)]
    table = {row["estimator"]: row for row in bench.summary(bench.with_tracking_ratio(rows))}
    assert set(table) == {"default", "oracle", *FAULT_NAMES}
    assert table["jumps"]["held"] == 0 and table["jumps"]["worst"] > 1e-3
    assert table["gross_bias"]["held"] == 1 and table["oracle"]["updates"] >= 1
    # C.S. is the worse of the two here, and the oracle takes 99.98 % off its RMSE; the stale
    # model (G0 for 0.4 s, then the truth) takes most of it off too
    assert table["oracle"]["worst_vs_worse"] < -0.99 and table["stale"]["worst_vs_worse"] < -0.5
    # what the updates left the true stage with: every adapted loop stable on this case; no
    # update with the garbage fault (nothing adopted), so no figure
    assert all(table[name]["loops_unstable"] == 0 for name in table)
    assert table["oracle"]["largest_radius"] < 1.0 and table["oracle"]["weakest_b"] > 0.05
    assert table["garbage"]["weakest_b"] is None
    bench.print_summary(list(table.values()))
    out = capsys.readouterr().out
    assert "jumps: fails on 1" in out and "garbage      (no update)" in out
    # a run that stopped with no update measured is a failure the summary can still name
    stopped = {"case": "c/r", "seed": 3, "worst": -1.0, "worst_t_s": None, "complete": False}
    assert bench._failure(stopped) == "c/r (seed 3, stopped early)"


def test_the_study_ramps_loss_splits_into_adoption_latency_and_adaptation():
    """ramp50_me_cs (LTI plant), with the published bank kept: the true model at once, with no
    guard, tracks as C.S. does (the adapted bank with the same models is 0.8 % worse), while
    the guarded oracle, adopting each redraw late, is still over 5 % worse; the ablation
    leaves the runner as it found it."""
    import cosim.loop.runner as runner

    bench = load_benchmark("bench_drift")
    build, make = runner.make_controller, runner.make_estimator_and_guard
    exact, oracle, me = bench.unadapted_rows("ramp50_me_cs", "lti")
    assert runner.make_controller is build and runner.make_estimator_and_guard is make
    cs = 0.298757  # tests/test_study_figures.py pins C.S. on the FMU plant; the LTI plant agrees
    assert exact == pytest.approx(cs, rel=1e-3)
    adapted_exact = bench.delayed_truth_rows("ramp50_me_cs", "lti")[0]
    assert adapted_exact > 1.005 * exact
    assert oracle > 1.05 * cs and me > 1.05 * cs


def test_the_drift_bench_lists_where_me_is_worse_than_cs_alone_and_whether_the_oracle_is():
    """Beside the targets (judged against the worse of C.S. and the oracle), the cases where
    M.E. + C.S. is more than 2 % worse than C.S. alone, and which of them the oracle is not."""
    bench = load_benchmark("bench_drift")

    def case(cs, me, oracle):
        return {"cs": {"figure": cs}, "me": {"figure": me}, "oracle": {"figure": oracle}}

    doc = {"cases": {"a/ramp20": case(1.0, 1.5, 1.5), "b/square": case(1.0, 4.0, 1.0),
                     "c/sine2": case(1.0, 0.1, 0.1), "d/ramp50": case(1.0, 1.019, 1.5)}}
    line = bench.worse_than_cs_line(doc)
    assert line.splitlines() == [
        "M.E. + C.S. more than 2 % worse than C.S. alone: 2 of 4 cases, the oracle too on 1 of "
        "them (the exact model restores the nominal design; C.S. on the drifted plant is a "
        "detuned loop); M.E. but not the oracle: b/square", "  a/ramp20, b/square"]


def test_the_interop_figures_compare_the_controller_fmu_with_the_python_loop():
    """The third table's row on a shortened case: both loops' updates and refusals, the same
    PI at every sample and y within the tests' bound."""
    from cosim.loop.scenario import with_overrides

    from test_fmu3 import LONG_RUN, ME_CASES

    bench = load_benchmark("interop_figures")
    # the table's cases are the tests' (tests/test_fmu3.py), its long case the tests' too
    assert [(p, r, o) for p, r, _, o in bench.FMU_CONTROLLER_CASES] == ME_CASES
    assert bench.LONG_RUN == LONG_RUN
    labels = [label for label, _ in bench._controller_fmu_scenarios()]
    assert len(labels) == len(bench.FMU_CONTROLLER_CASES) + 1 == len(set(labels))
    label, scenario = next(bench._controller_fmu_scenarios())
    updates, refused, dy, same_pi, model_rel = bench.compare_controller_fmu(
        with_overrides(scenario, {"duration_s": 1.0}))
    assert label == "gain_x1.5/sine2" and updates[0] == updates[1] >= 1
    assert refused[0] == refused[1] and same_pi and dy <= 1e-6 and model_rel <= 1e-4


def test_a_one_percent_b1_error_brackets_the_exact_models_square_overshoot():
    """The resolution columns of the missed cases: on redraw_down30 / square the overshoot
    grows with the model's b1 (measured: 7.604 / 7.660 / 7.716 % at b1 x0.99 / x1 / x1.01), so
    the exact model's figure lies between the two."""
    from cosim.drift import case_scores, load_suite, suite_scenario

    bench = load_benchmark("bench_drift")
    suite = load_suite()
    scenario = suite_scenario(suite, "redraw_down30", "square", "oracle", plant_kind="lti")
    score_from_s = suite.references["square"].score_from_s

    def figure(factor):
        result = bench.simulate_with(scenario, lambda s, nominal, plant, build:
                                     (bench._ScaledTruth(plant, b1=factor), bench._Unguarded()))
        return case_scores(result, score_from_s)["figure"]

    low, exact, high = (figure(f) for f in (0.99, 1.0, 1.01))
    assert low < exact < high
    assert exact == pytest.approx(7.660, abs=0.005)


def test_a_benchmark_scripts_user_error_is_one_message_and_status_2(capsys):
    """A missing optional package or a bad option in a benchmark script ends as the CLI ends:
    `script: error: message` and status 2, no traceback; every script's entry point does so."""
    from pathlib import Path

    from cosim.errors import UserError, exit_status_of

    def main():
        raise UserError("running SSP archives with libcosim needs the optional package")

    assert exit_status_of(main, "interop_figures.py") == 2
    err = capsys.readouterr().err
    assert err.startswith("interop_figures.py: error: running SSP") and "Traceback" not in err
    assert exit_status_of(lambda: 0, "x") == 0
    scripts = sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py"))
    assert len(scripts) >= 10
    for script in scripts:
        assert f'exit_status_of(main, "{script.name}")' in script.read_text(), script.name


def test_the_rest_benchmark_prints_every_case_and_the_matched_noise_moves_nothing(capsys):
    bench = load_benchmark("bench_kalman_rest")
    assert bench.main(["--seeds", "1", "--duration", "0.5"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if " 0.5s " in line]
    assert [row[:24].strip() for row in rows] == [case[0] for case in bench.CASES]
    matched = [row for row in rows if row.startswith("matched")]
    figures = [float(f) for row in matched for f in re.findall(r"[+-]\d+\.\d", row[32:])]
    assert len(matched) == 2 and len(figures) == 16 and not any(figures)
    uncompensated = bench.wander(0.0, 0.001, 1, 500, (500,))[0]
    assert abs(uncompensated[2]) > 50.0  # without a known noise the test refuses nothing


def test_the_isolation_benchmark_runs_both_ways_to_the_same_y(capsys):
    bench = load_benchmark("bench_isolated")
    assert bench.main(["--steps", "200", "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "| in process (FmuPlant) |" in out and "| own process (IsolatedFmuPlant) |" in out
    assert out.rstrip().endswith("largest |Δy| between the two: 0 µm"), out
