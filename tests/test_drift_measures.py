"""The drift suite's measures on synthetic runs, against figures computed here by hand: the
square's overshoot per edge and the one scored, the RMSE after the scoring time, the verdict of
the targets, and the guard's promise (the nu-gap excess of each update)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from cosim.design.gap import nugap
from cosim.drift import (IMPROVEMENT_MIN, RECOVERY_MIN, WORSE_MAX, case_scores, case_verdict,
                         load_suite, rising_edges_s, suite_scenario, true_model_at,
                         update_margins)
from cosim.errors import UserError
from cosim.loop.signals import Ramp, Square
from cosim.plant.data import PlantModel, load_plant_set

T = 1e-3


def _run(reference, y_true_um, sample_time_s=T, metrics=None):
    t = np.arange(y_true_um.size) * sample_time_s
    scenario = SimpleNamespace(reference=reference, sample_time_s=sample_time_s)
    return SimpleNamespace(
        timeseries={"t_s": t, "r_um": reference.samples(t), "y_true_um": np.asarray(y_true_um)},
        scenario=scenario, complete=True,
        metrics=metrics or {"model_updates": 3, "rejected_estimates": 4, "refusals": {"data": 4}})


def test_rising_edges_are_every_period_from_the_first_rise_before_the_end():
    square = Square(0.0, 10.0, 2.0, 0.5)
    assert rising_edges_s(square, 4.5) == [0.5, 2.5]
    assert rising_edges_s(square, 4.5 + 1e-6) == [0.5, 2.5, 4.5]
    assert rising_edges_s(square, 0.5) == []


def test_the_square_is_scored_by_the_overshoot_of_the_first_edge_from_the_scoring_time():
    """y follows r exactly but for a bump after each rising edge, 1, 2 and 3 um above the
    high level of a 10 um span: 10, 20 and 30 %; scored from 2.0 s, the second edge's 20 %."""
    square = Square(0.0, 10.0, 2.0, 0.5)
    t = np.arange(6000) * T
    y = square.samples(t).astype(float)
    for edge, bump in zip((0.5, 2.5, 4.5), (1.0, 2.0, 3.0)):
        y[int(round((edge + 0.1) / T))] += bump
    y[int(round(1.0 / T))] -= 0.5  # below the high level: no overshoot, an error
    scores = case_scores(_run(square, y), 2.0)
    assert scores["overshoot_per_edge_pct"] == pytest.approx([10.0, 20.0, 30.0])
    assert scores["overshoot_steady_pct"] == scores["figure"] == pytest.approx(20.0)
    assert scores["figure_name"] == "overshoot_steady_pct"
    error = square.samples(t) - y
    assert scores["rmse_um"] == pytest.approx(np.sqrt(np.mean(error**2)), rel=1e-12)
    assert scores["rmse_steady_um"] == pytest.approx(np.sqrt(np.mean(error[2000:] ** 2)), rel=1e-12)
    assert scores["max_abs_error_steady_um"] == pytest.approx(3.0)
    assert (scores["model_updates"], scores["refused_estimates"], scores["refusals"],
            scores["complete"]) == (3, 4, {"data": 4}, True)


def test_an_edge_that_falls_back_below_the_high_level_has_no_overshoot():
    square = Square(0.0, 10.0, 2.0, 0.5)
    y = 0.9 * square.samples(np.arange(3000) * T)
    scores = case_scores(_run(square, y), 0.0)
    assert scores["overshoot_per_edge_pct"] == [0.0, 0.0]


def test_an_edge_that_diverged_on_a_nan_reading_has_no_overshoot():
    """A run that read NaN 0.2 s after its second edge (its last row) after rising 30 % over
    the high level: that edge's overshoot was 0 (max(0.0, nan)), the M.E. run scored best."""
    square = Square(0.0, 10.0, 2.0, 0.5)
    y = square.samples(np.arange(2701) * T).astype(float)
    y[2600] = 13.0
    y[-1] = np.nan
    scores = case_scores(_run(square, y), 2.0)
    assert scores["overshoot_per_edge_pct"][0] == 0.0
    assert np.isnan(scores["overshoot_per_edge_pct"][1]) and np.isnan(scores["figure"])
    assert case_verdict(5.0, scores["figure"], 4.0)["worse_met"] is False


def test_a_square_with_no_edge_from_the_scoring_time_has_no_figure():
    square = Square(0.0, 10.0, 2.0, 0.5)
    scores = case_scores(_run(square, square.samples(np.arange(2000) * T)), 1.5)
    assert scores["overshoot_per_edge_pct"] == [0.0] and scores["figure"] is None


def test_a_ramp_is_scored_by_its_rmse_from_the_scoring_time():
    ramp = Ramp(20.0)
    t = np.arange(2000) * T
    y = ramp.samples(t) - np.where(t >= 1.0, 0.3, 0.1)
    scores = case_scores(_run(ramp, y), 1.0)
    assert scores["figure_name"] == "rmse_steady_um" and "overshoot_per_edge_pct" not in scores
    assert scores["figure"] == pytest.approx(0.3, rel=1e-12)
    assert scores["rmse_um"] == pytest.approx(np.sqrt(0.5 * 0.01 + 0.5 * 0.09), rel=1e-9)
    assert case_scores(_run(ramp, y), 2.5)["figure"] is None  # nothing from there on


@pytest.mark.parametrize("cs, me, oracle, improvement, recovered, versus_worse", [
    (10.0, 3.0, 2.0, 0.8, 7 / 8, 3.0 / 10.0 - 1.0),
    (1.0, 1.05, 0.99, 0.01, -5.0, 0.05),
    (1.0, 1.0, 1.0, 0.0, None, 0.0),
    (2.0, 1.0, 4.0, -1.0, -0.5, 1.0 / 4.0 - 1.0),
])
def test_the_verdict_is_the_share_recovered_and_the_distance_to_the_worse(cs, me, oracle,
                                                                          improvement, recovered,
                                                                          versus_worse):
    verdict = case_verdict(cs, me, oracle)
    assert verdict["oracle_improvement"] == pytest.approx(improvement)
    assert (verdict["recovered"] is None) if recovered is None else \
        verdict["recovered"] == pytest.approx(recovered)
    assert verdict["me_vs_worse_of_cs_and_oracle"] == pytest.approx(versus_worse)
    applies = improvement >= IMPROVEMENT_MIN
    assert verdict["recovery_target_applies"] is applies
    assert verdict["recovery_met"] == ((recovered >= RECOVERY_MIN) if applies else None)
    assert verdict["worse_met"] is (versus_worse <= WORSE_MAX)


def test_the_verdict_bounds_are_inclusive():
    at_recovery = case_verdict(1.0, 1.0 - RECOVERY_MIN * 0.5, 0.5)
    assert at_recovery["recovered"] == pytest.approx(RECOVERY_MIN)
    assert case_verdict(1.0, 1.0 - 0.5 * (RECOVERY_MIN - 1e-9), 0.5)["recovery_met"] is False
    assert case_verdict(1.0, 1.0 + WORSE_MAX - 1e-12, 1.0)["worse_met"] is True
    assert case_verdict(1.0, 1.0 + WORSE_MAX + 1e-9, 1.0)["worse_met"] is False
    assert case_verdict(10.0, 9.5, 9.0)["recovery_target_applies"] is True  # (10 - 9) / 10 = 0.1
    assert case_verdict(10.0, 9.5, 9.0 + 1e-9)["recovery_target_applies"] is False
    assert case_verdict(0.0, 0.0, 0.0)["oracle_improvement"] == 0.0


def _scaled(model, gain, name):
    return PlantModel(name, model.b1 * gain, model.b0 * gain, model.a1, model.a0)


def test_the_promise_is_the_nugap_excess_of_each_update_over_the_margin_or_before():
    """gain x1.5: G0 is 0.20 from the plant.  Three updates: to gain x1.2 (closer: the excess
    is the new gap less G0's), to the plant itself, then to gain x3 (beyond the margin from a
    right model: 'made wrong').  Each excess computed here with nugap directly."""
    scenario = suite_scenario(load_suite(), "gain_x1.5", "sine2", "me", plant_kind="lti")
    g0 = load_plant_set().nominal
    steps = 1000
    ts = {"t_s": np.arange(steps) * T, "plant_index": np.full(steps, 4)}
    truth = true_model_at(scenario, ts, 100)
    identified = load_plant_set().identified[3]
    assert (truth.b1, truth.a1) == pytest.approx((1.5 * identified.b1, identified.a1))
    closer, exact, far = _scaled(g0, 1.2, "closer"), truth, _scaled(truth, 3.0, "far")
    result = SimpleNamespace(timeseries=ts,
                             models_in_use=[(0, g0), (100, closer), (200, exact), (300, far),
                                            (steps, g0)])
    b_min = 0.157
    got = update_margins(scenario, result, margin=b_min)
    t_tf = truth.tf()
    gaps = [nugap(m.tf(), t_tf) for m in (g0, closer, exact, far)]
    excess = [gaps[i + 1] - max(b_min, gaps[i]) for i in range(3)]
    assert gaps[0] > b_min and gaps[2] == pytest.approx(0.0, abs=1e-9) and gaps[3] > b_min
    assert got["updates"] == 3  # the change at the run's end has no sample of its own
    assert got["worst"] == pytest.approx(max(excess)) == pytest.approx(excess[2])
    assert got["worst_t_s"] == pytest.approx(0.3)
    assert got["worst_more_wrong"] == pytest.approx(excess[0])  # from G0, beyond the margin
    assert got["worst_made_wrong"] == pytest.approx(max(excess[1], excess[2]))
    none = update_margins(scenario, SimpleNamespace(timeseries=ts, models_in_use=[(0, g0)]))
    assert none == {"worst": -1.0, "worst_t_s": None, "updates": 0, "worst_made_wrong": -1.0,
                    "worst_more_wrong": -1.0}


@pytest.mark.parametrize("arguments, message", [
    # each was a bare KeyError of the name ('gain_x2'), or an AttributeError for the suite
    ({"plant": "gain_x2"}, r"suite_scenario\(plant='gain_x2'\): expected one of study, .*gain_x1\.5"),
    ({"reference": "sine3"}, r"suite_scenario\(reference='sine3'\): expected one of square, "),
    ({"configuration": "orcale"},
     r"suite_scenario\(configuration='orcale'\): expected one of cs, me, oracle"),
    ({"configuration": None}, r"suite_scenario\(configuration=None\): expected one of cs, me"),
    ({"suite": "suite.toml"}, r"suite_scenario\(suite='suite.toml'\): expected a Suite"),
])
def test_suite_scenario_names_an_unknown_cell(arguments, message):
    given = {"suite": load_suite(), "plant": "gain_x1.5", "reference": "sine2",
             "configuration": "me", **arguments}
    with pytest.raises(UserError, match=message):
        suite_scenario(**given)


def test_the_true_model_carries_the_gain_drift_at_its_sample():
    scenario = suite_scenario(load_suite(), "gain_drift", "ramp20", "me", plant_kind="lti")
    ts = {"t_s": np.arange(3000) * T, "plant_index": np.full(3000, 2)}
    model = true_model_at(scenario, ts, 2000)
    slot = load_plant_set().identified[1]
    gain = 1.0 + scenario.plant.gain_drift_per_s * 2.0
    assert gain > 1.05
    assert (model.b1, model.b0, model.a1, model.a0) == pytest.approx(
        (slot.b1 * gain, slot.b0 * gain, slot.a1, slot.a0), rel=1e-12)


def test_an_edges_window_is_its_first_half_period_exactly():
    """Spikes 5 um above a 2..12 um square (span 10: 50 %) placed at an edge's own sample, at
    0.4 P after it and just outside its window (2 samples before it, at P / 2 after it): only
    the first two count, and the overshoot is a share of the span, not of the high level."""
    square = Square(2.0, 12.0, 2.0, 0.5)
    t = np.arange(4000) * T
    y = square.samples(t).astype(float)
    for at_s, size in ((0.5, 5.0), (2.5 + 0.8, 3.0), (2.5 - 2 * T, 9.0), (2.5 + 1.0, 9.0)):
        y[int(round(at_s / T))] = 12.0 + size
    scores = case_scores(_run(square, y), 0.0)
    assert scores["overshoot_per_edge_pct"] == pytest.approx([50.0, 30.0])


def test_an_edge_on_the_last_sample_is_scored_and_one_past_it_is_not():
    square = Square(0.0, 10.0, 1.0, 0.5)
    y = square.samples(np.arange(1501) * T).astype(float)  # the last sample, 1.5 s, an edge
    assert case_scores(_run(square, y), 0.0)["overshoot_per_edge_pct"] == [0.0, 0.0]
    y = square.samples(np.arange(1500) * T).astype(float)  # the edge at 1.5 s has no sample
    assert case_scores(_run(square, y), 0.0)["overshoot_per_edge_pct"] == [0.0]


def test_an_edge_at_the_scoring_time_is_the_one_scored():
    square = Square(0.0, 10.0, 2.0, 0.5)
    t = np.arange(6000) * T
    y = square.samples(t).astype(float)
    y[int(round(2.6 / T))] += 2.0
    y[int(round(4.6 / T))] += 3.0
    assert case_scores(_run(square, y), 2.5)["figure"] == pytest.approx(20.0)


def test_the_verdict_on_figures_of_zero_and_at_the_recovery_bound():
    zero = case_verdict(0.0, 0.0, 0.0)
    assert (zero["oracle_improvement"], zero["me_vs_worse_of_cs_and_oracle"]) == (0.0, 0.0)
    assert zero["worse_met"] is True and zero["recovered"] is None
    at_bound = case_verdict(1.0, 0.6, 0.5)  # recovers 0.4 / 0.5 = 0.8, the bound itself
    assert at_bound["recovered"] >= RECOVERY_MIN and at_bound["recovery_met"] is True


def test_me_above_a_worse_figure_of_zero_misses_the_worse_target():
    """C.S. and the oracle overshoot 0 %, M.E. 5 %: M.E. is not within 2 % of the worse (the
    verdict said 0 % worse, met; with the oracle at 1e-9 % it said missed)."""
    verdict = case_verdict(0.0, 5.0, 0.0)
    assert verdict["worse_met"] is False
    assert verdict["me_vs_worse_of_cs_and_oracle"] == math.inf
    assert case_verdict(0.0, 5.0, 1e-9)["worse_met"] is False
    assert case_verdict(0.0, 0.0, 0.0)["worse_met"] is True


def test_the_true_model_keeps_its_slots_name():
    scenario = suite_scenario(load_suite(), "gain_x1.5", "sine2", "me", plant_kind="lti")
    ts = {"t_s": np.arange(10) * T, "plant_index": np.full(10, 7)}
    assert true_model_at(scenario, ts, 5).name == load_plant_set().identified[6].name


def test_the_worst_update_is_the_first_of_equal_ones():
    """The same wrong model adopted twice from G0 under a constant plant: two equal excesses;
    the worst's time is the first's (0.1 s), not the second's (0.3 s)."""
    scenario = suite_scenario(load_suite(), "gain_x1.5", "sine2", "me", plant_kind="lti")
    g0 = load_plant_set().nominal
    far = _scaled(g0, 3.0, "far")
    ts = {"t_s": np.arange(1000) * T, "plant_index": np.full(1000, 4)}
    result = SimpleNamespace(timeseries=ts,
                             models_in_use=[(0, g0), (100, far), (200, g0), (300, far)])
    got = update_margins(scenario, result, margin=0.157)
    assert got["updates"] == 3 and got["worst"] > 0.0
    assert got["worst_t_s"] == pytest.approx(0.1)


def test_the_suite_report_explains_its_columns_and_shows_recovery_only_where_it_is_judged(
        tmp_path):
    """estimation.md had no legend, and printed "recovered 98 %" on a case where the oracle
    loses 388 % (the target does not apply there): a reader could not tell."""
    from cosim.drift import SUITE_LEGEND, suite_table, write_suite_report

    def case(cs, me, oracle):
        scores = {name: {"figure": value, "model_updates": 1, "refused_estimates": 0}
                  for name, value in (("cs", cs), ("me", me), ("oracle", oracle))}
        return {"figure_name": "rmse_steady_um", **scores, **case_verdict(cs, me, oracle)}

    doc = {"estimator": "default", "plant_kind": "lti",
           "summary": {"recovery_met": 1, "recovery_cases": 1, "worse_met": 2, "cases": 2},
           "cases": {"a/ramp20": case(1.0, 0.55, 0.5), "b/square": case(1.0, 4.8, 4.88)}}
    rows = {line.split(" | ")[0].lstrip("| "): line for line in suite_table(doc).splitlines()}
    assert " | 90 % | " in rows["a/ramp20"]
    assert " | -388.0 % | — | " in rows["b/square"]  # the oracle loses: not judged, not shown
    write_suite_report(doc, tmp_path / "drift")
    text = (tmp_path / "drift" / "estimation.md").read_text(encoding="utf-8")
    assert SUITE_LEGEND in text and text.index(SUITE_LEGEND) < text.index("| case |")
    assert "docs/estimators.md" in SUITE_LEGEND and "at least 10 %" in SUITE_LEGEND


def test_the_suite_summary_counts_each_target_and_names_the_cases_missed(monkeypatch):
    """run_suite's summary, on figures given here (the runs and their scores replaced): the
    recovery target is counted over the cases where it applies only, the worse-of target over
    every case, and a case is a failure when it misses either target, the recovery one
    included."""
    import cosim.drift as drift
    import cosim.loop.runner as runner

    figures = {  # (cs, me, oracle) per plant on the one reference
        "gain_x1.5": (1.0, 0.55, 0.5),    # applies (50 %), recovers 90 %: met, worse met
        "poles_complex": (1.0, 0.9, 0.5),  # applies, recovers 20 %: missed, worse met
        "study": (1.0, 1.1, 1.0),          # does not apply; M.E. 10 % worse: missed
        "poles_slow": (1.0, 1.0, 1.05),    # does not apply (the oracle loses); worse met
    }
    suite = load_suite()
    assert set(figures) <= set(suite.plants)
    monkeypatch.setattr(runner, "simulate", lambda scenario: scenario.name)

    def scores(name, score_from_s):
        plant, configuration = name.rsplit("_ramp20_", 1)
        value = figures[plant][drift.CONFIGURATIONS.index(configuration)]
        return {"figure": value, "figure_name": "rmse_steady_um"}

    monkeypatch.setattr(drift, "case_scores", scores)
    doc = drift.run_suite(suite, plants=list(figures), references=["ramp20"])
    assert doc["summary"] == {"cases": 4, "recovery_cases": 2, "recovery_met": 1, "worse_met": 3,
                              "failures": ["poles_complex/ramp20", "study/ramp20"]}


def test_an_update_from_a_model_exactly_at_the_margin_is_one_that_made_it_wrong():
    """The kinds part at the margin itself (within b_min: 'made wrong'; beyond: 'more
    wrong'): with b_min set to G0's own gap to the plant, the update from G0 to gain x3 counts
    as made wrong, and no update is left for the other kind."""
    scenario = suite_scenario(load_suite(), "gain_x1.5", "sine2", "me", plant_kind="lti")
    g0 = load_plant_set().nominal
    ts = {"t_s": np.arange(1000) * T, "plant_index": np.full(1000, 4)}
    truth = true_model_at(scenario, ts, 100).tf()
    b_min = float(nugap(g0.tf(), truth))
    far = _scaled(g0, 3.0, "far")
    result = SimpleNamespace(timeseries=ts, models_in_use=[(0, g0), (100, far)])
    got = update_margins(scenario, result, margin=b_min)
    assert got["updates"] == 1 and got["worst_more_wrong"] == -1.0
    assert got["worst_made_wrong"] == pytest.approx(float(nugap(far.tf(), truth)) - b_min)
    assert got["worst_made_wrong"] > 0.0
