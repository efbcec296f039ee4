"""The Python API as a first-time user meets it: shipped names, reused estimators, overrides of
every kind, scenarios built by hand, and wrong argument types (each refused with a message
naming the argument, never a traceback from deep inside)."""

from __future__ import annotations

import dataclasses

import pytest

from cosim import load_scenario, load_sweep, simulate, with_overrides
from cosim.errors import UserError
from cosim.paths import SCENARIOS_DIR


# --------------------------------------------------------------------------------------------
# Shipped scenarios and sweeps by name, from any folder


def test_load_scenario_takes_a_shipped_name_or_repository_path_from_another_folder(
        tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    by_name = load_scenario("square_cs")
    by_path = load_scenario("scenarios/square_cs.toml")
    assert by_name == by_path
    assert by_name.base_dir == SCENARIOS_DIR
    assert load_sweep("monte_carlo").name == "monte_carlo"


def test_a_path_that_exists_wins_over_the_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    own = (SCENARIOS_DIR / "square_cs.toml").read_text().replace(
        "duration_s = ", "duration_s = 1.0\n# was: duration_s = ", 1)
    (tmp_path / "square_cs.toml").write_text(own)
    assert load_scenario("square_cs.toml").duration_s == 1.0
    assert load_scenario("square_cs").duration_s != 1.0  # the bare name: the shipped one, as cosim run


def test_a_name_that_matches_nothing_lists_the_shipped_ones(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError, match=r"no_such: no such scenario file .*shipped: .*square_cs"):
        load_scenario("no_such")
    with pytest.raises(UserError, match=r"no such sweep file .*shipped: .*monte_carlo"):
        load_sweep("no_such")


# --------------------------------------------------------------------------------------------
# One estimator object, two runs


def _short_estimating_scenario(**overrides):
    scenario = load_scenario("sine2_me_cs")
    return with_overrides(scenario, {"plant.kind": "lti", "duration_s": 1.5,
                                     "plant.b1_scale": 1.4, "plant.b0_scale": 1.4, **overrides})


def _same_runs(first, second) -> None:
    assert first.metrics == second.metrics
    for name, values in first.timeseries.items():
        assert values.tobytes() == second.timeseries[name].tobytes(), name


def test_one_kalman_estimator_given_to_two_runs_gives_the_same_results():
    from cosim import make_estimator
    from cosim.plant.data import load_plant_set

    scenario = _short_estimating_scenario()
    estimator = make_estimator("kalman", nominal=load_plant_set().nominal)
    first = simulate(scenario, estimator=estimator)
    second = simulate(scenario, estimator=estimator)
    _same_runs(first, second)
    _same_runs(first, simulate(scenario, estimator=make_estimator(
        "kalman", nominal=load_plant_set().nominal)))


@pytest.mark.parametrize("fault", ["noise", "stale", "jumps"])
def test_one_faulty_estimator_given_to_two_runs_gives_the_same_results(fault):
    from cosim.estimators.faults import FaultyEstimator, make_fault
    from cosim.plant.data import load_plant_set

    scenario = _short_estimating_scenario()
    estimator = FaultyEstimator(make_fault(fault, load_plant_set().nominal))
    first = simulate(scenario, estimator=estimator)
    _same_runs(first, simulate(scenario, estimator=estimator))


def test_a_fault_s_reset_rebuilds_it():
    from cosim.estimators.faults import make_fault
    from cosim.plant.data import load_plant_set

    nominal, truth = load_plant_set().nominal, load_plant_set().identified[0]
    noisy = make_fault("noise", nominal)
    drawn = [noisy(truth, k) for k in (1, 2)]
    noisy.reset()
    assert [noisy(truth, k) for k in (1, 2)] == drawn
    stale = make_fault("stale", nominal)
    for k in range(1, 402):
        stale(truth, k)
    stale.reset()
    assert stale(truth, 401) == nominal  # its past is gone: G0 again
