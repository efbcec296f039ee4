"""``[control] predictor``: the supervisor's prediction from the level state (default) or from
the incremental one (cosim.loop.supervisor).  The cost recursion is held against a brute
force in tests/test_supervisor.py, the controller FMU's C against the Python loop in
tests/test_fmu3.py; here the scenario key, the FMU's parameter and what the option does in the
closed loop."""

import pytest

from cosim.drift import case_scores, load_suite, suite_scenario
from cosim.errors import UserError
from cosim.estimators.faults import FaultyEstimator, make_fault
from cosim.interop.controller_fmu import controller_variables, design_from_scenario
from cosim.loop.runner import simulate
from cosim.loop.scenario import load_scenario, parse_scenario, scenario_to_dict, with_overrides
from cosim.paths import SCENARIOS_DIR
from cosim.plant.data import load_plant_set

INCREMENTAL = {"control.predictor": "incremental"}


def test_the_key_defaults_to_level_and_takes_incremental():
    shipped = load_scenario(SCENARIOS_DIR / "square_cs.toml")
    assert shipped.control.predictor == "level"
    assert with_overrides(shipped, INCREMENTAL).control.predictor == "incremental"
    with pytest.raises(UserError, match=r"control\.predictor"):
        with_overrides(shipped, {"control.predictor": "offset-free"})


def test_the_level_default_is_left_out_of_the_written_scenario():
    """metrics.json's scenario and the sweep's case hashes stay as they were before the key
    existed: ``predictor`` is written only when incremental, and reads back."""
    shipped = load_scenario(SCENARIOS_DIR / "ramp20_cs.toml")
    assert "predictor" not in scenario_to_dict(shipped)["control"]
    doc = scenario_to_dict(with_overrides(shipped, INCREMENTAL))
    assert doc["control"]["predictor"] == "incremental"
    assert parse_scenario(doc, "round trip").control.predictor == "incremental"


def test_the_controller_fmu_takes_the_predictor_as_a_parameter():
    """The controller FMU's ``predictor`` parameter (0 level, 1 incremental) starts at the
    scenario's; tests/test_fmu3.py runs it against the Python loop."""
    shipped = load_scenario(SCENARIOS_DIR / "square_me_cs.toml")
    for scenario, code in ((shipped, "0"), (with_overrides(shipped, INCREMENTAL), "1")):
        design = design_from_scenario(scenario)
        assert design.predictor == scenario.control.predictor
        variable = {v.name: v for v in controller_variables(design)}["predictor"]
        assert variable.start == code and variable.vr == 116


def _figure(plant, reference, configuration, fault=None, control=None):
    suite = load_suite()
    scenario = suite_scenario(suite, plant, reference, configuration, plant_kind="lti",
                              control=control)
    nominal = load_plant_set().nominal
    estimator = None if fault is None else FaultyEstimator(make_fault(fault, nominal))
    result = simulate(scenario, estimator=estimator)
    assert result.complete
    return case_scores(result, suite.references[reference].score_from_s)["figure"]


def test_with_a_biased_model_the_incremental_predictor_keeps_the_loop_tracking():
    """A 30 % gain bias on poles_apart / ramp 20 um/s: the guard's model in use ends 7 % high in
    static gain.  Predicting from the level state, the supervisor sees the output drifting up
    towards the model's gain and settles on the smooth PI (measured RMSE 0.976 um); from the
    incremental state it keeps tracking (measured 0.1245 um; the oracle 0.1158)."""
    level = _figure("poles_apart", "ramp20", "me", fault="bias")
    incremental = _figure("poles_apart", "ramp20", "me", fault="bias",
                          control={"predictor": "incremental"})
    assert level > 0.8 and incremental < 0.15


def test_the_incremental_predictor_makes_cs_robust_to_a_gain_error():
    """C.S. (predicting with G0) on the plant 50 % stronger, square: the overshoot at the scored
    edge is 28.8 % from the level state, 5.9 % from the incremental one."""
    assert _figure("gain_x1.5", "square", "cs") > 25.0
    assert _figure("gain_x1.5", "square", "cs", control={"predictor": "incremental"}) < 7.0
