"""What the controller FMU is rendered with (``cosim.interop.controller_fmu``), checked without
a build (hand mutations the FMU tests let through): the design taken from a scenario (a ramp
without an end, the estimator's sample time, the update period, Cpre's extra delay, the
amplifier's range bound by bound), the kalman.* and guard.* start values against the Python
filter's and guard's own settings, the physical guard's nu-gap bound, the Booleans of the
parameter values, and the build's instantiation token, which must change with every
setting."""

import dataclasses
import math

import numpy as np
import pytest

from cosim.errors import UserError
from cosim.estimators.guard import GuardSettings, guard_threshold
from cosim.fmu.build import model_content_hash
from cosim.interop import controller_fmu as cf
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.paths import SCENARIOS_DIR


def _scenario(name, overrides=None):
    scenario = load_scenario(SCENARIOS_DIR / name)
    return with_overrides(scenario, overrides) if overrides else scenario


def test_a_ramp_without_an_end_is_rendered_as_an_infinite_final_value():
    design = cf.design_from_scenario(_scenario("ramp20_cs.toml"))
    assert design.reference_kind == "ramp"
    assert design.reference == {"ramp_slope": 20.0, "ramp_start": 0.0, "ramp_initial": 0.0,
                                "ramp_final": math.inf}
    variables = {v.name: v.start for v in cf.controller_variables(design)}
    assert variables["ramp_final"] == "INF" and variables["ramp_slope"] == "20.0"
    ended = cf.design_from_scenario(_scenario("ramp20_cs.toml", {"reference.final_um": 8.0}))
    assert ended.reference["ramp_final"] == 8.0


def test_an_estimating_scenario_at_another_sample_time_than_its_estimators_is_refused():
    """The scenario takes a sample time within 1e-9 relative of the estimator's; the C
    estimator, compiled for T, takes none but T itself (to 1e-15 s)."""
    scenario = _scenario("sine2_me_cs.toml", {"sample_time_s": 1e-3 * (1 + 1e-10)})
    with pytest.raises(UserError, match=r"sample_time_s = .*: the estimator 'kalman' was built "
                                        r"for T = 0\.001 s"):
        cf.design_from_scenario(scenario)


def test_the_scenarios_update_period_reaches_the_fmu():
    design = cf.design_from_scenario(_scenario("sine2_me_cs.toml",
                                               {"estimation.update_period_samples": 7}))
    assert design.update_period_samples == 7
    values = {name: value for name, _, value in cf.parameter_values(design)}
    assert values["update_period_samples"] == 7


@pytest.mark.parametrize("delay_compensation, extra", [(False, 1), (True, 0)])
def test_cpre_is_designed_for_the_delay_the_master_adds(delay_compensation, extra):
    design = cf.design_from_scenario(_scenario("sine2_me_cs_cpre.toml"),
                                     delay_compensation=delay_compensation)
    assert design.precompensator != "off"
    assert design.precompensator_delay_samples == extra
    assert cf._config_values(design)["DEFAULT_CPRE_DELAY"] == extra


def test_the_guard_parameters_are_the_python_guards_settings_by_name():
    design = dataclasses.replace(cf.design_from_scenario(_scenario("sine2_me_cs.toml")),
                                 estimation_noise_std_um=0.002)
    # an exported FMU without its delay compensation meets a master that applies v a step late
    settings = GuardSettings(noise_std_um=0.002, loop_delay_samples=1)
    limits = cf.guard_limits(design)
    assert limits == {f"guard.{name}": getattr(settings, name) for name in (
        "envelope_factor", "step_max_log", "step_max_log_b1", "window_rows",
        "closed_loop_radius_max", "min_change_log", "noise_std_um", "equation_error_std_um",
        "lowpass_rad_s", "loop_delay_samples")}
    assert settings.step_max_log != settings.step_max_log_b1  # a swap would show
    config = cf._config_values(design)
    assert config["DEFAULT_GD_STEP_MAX"] == repr(settings.step_max_log)
    assert config["DEFAULT_GD_STEP_MAX_B1"] == repr(settings.step_max_log_b1)


def test_the_kalman_filters_noise_is_the_float32_the_graph_holds():
    design = dataclasses.replace(cf.design_from_scenario(_scenario("sine2_me_cs.toml")),
                                 estimation_noise_std_um=0.002)
    noise = cf.kalman_tuning(design)["kalman.noise_std_um"]
    assert noise == float(np.float32(0.002)) and noise != 0.002
    assert cf._config_values(design)["DEFAULT_KF_NOISE_STD"] == repr(float(np.float32(0.002)))


def test_the_physical_guard_has_no_nugap_bound_unless_the_scenario_sets_one():
    design = cf.design_from_scenario(_scenario("sine2_me_cs.toml"))
    assert design.guard == "physical" and design.max_nugap is None
    assert cf._max_nugap(design) == 1.0
    values = {name: value for name, _, value in cf.parameter_values(design)}
    assert values["max_nugap"] == 1.0
    nugap = dataclasses.replace(design, guard="nugap")
    assert cf._max_nugap(nugap) == guard_threshold() < 1.0
    assert cf._max_nugap(dataclasses.replace(design, max_nugap=0.3)) == 0.3


@pytest.mark.parametrize("change", [dict(horizon_samples=10), dict(switch_hysteresis=0.1),
                                    dict(ki=(1.0, 2.0, 3.0)), dict(delay_compensation=True),
                                    dict(v_max_volt=50.0)])
def test_every_setting_of_a_design_changes_the_fmus_token(change):
    """The instantiation token is the hash of the sources and the model's data: two FMUs of
    different settings with one token would let an importer take one for the other."""
    design = cf.default_design()
    other = dataclasses.replace(design, **change)
    assert model_content_hash(cf.controller_model(design), 2, False) != model_content_hash(
        cf.controller_model(other), 2, False)
    assert model_content_hash(cf.controller_model(design), 2, False) == model_content_hash(
        cf.controller_model(cf.default_design()), 2, False)


def test_a_default_the_fmu_compiles_in_changes_its_token(monkeypatch):
    """A guard default (a parameter's start value) or a description the FMU is built with
    changes the content hash, and so the cached build's key: the key held only the design, the
    estimator's constants and the ONNX files, so a changed GuardSettings default (an upgrade)
    got the FMU built before it from the cache."""
    design = cf.default_design()
    before = model_content_hash(cf.controller_model(design), 2, False)
    limits = cf.guard_limits
    monkeypatch.setattr(cf, "guard_limits",
                        lambda d: {**limits(d), "guard.step_max_log": 0.2})
    assert model_content_hash(cf.controller_model(design), 2, False) != before
    monkeypatch.undo()
    model = cf.controller_model(design)
    assert model_content_hash(model, 2, False) == before
    for changed in (dataclasses.replace(model, description={**model.description,
                                                            "DESCRIPTION": "another"}),
                    dataclasses.replace(model, config={**model.config, "DEFAULT_SLOTS": 4}),
                    dataclasses.replace(model, initial_dependencies="")):
        assert model_content_hash(changed, 2, False) != before


def test_the_amplifiers_range_is_compiled_in_bound_by_bound():
    design = cf.design_from_scenario(_scenario("sine2_cs.toml", {"plant.v_min_volt": -5.0,
                                                                 "plant.v_max_volt": 20.0}))
    assert (design.v_min_volt, design.v_max_volt) == (-5.0, 20.0)
    config = cf._config_values(design)
    assert (config["DEFAULT_V_MIN"], config["DEFAULT_V_MAX"]) == ("-5.0", "20.0")
    starts = {v.name: v.start for v in cf.controller_variables(design)}
    assert (starts["v_min"], starts["v_max"]) == ("-5.0", "20.0")
    unlimited = cf._config_values(cf.design_from_scenario(_scenario("sine2_cs.toml")))
    assert (unlimited["DEFAULT_V_MIN"], unlimited["DEFAULT_V_MAX"]) == ("-INFINITY", "INFINITY")


@pytest.mark.parametrize("delay_compensation", [True, False])
def test_the_parameter_values_carry_the_booleans_of_the_design(delay_compensation):
    design = cf.design_from_scenario(_scenario("sine2_me_cs.toml"),
                                     delay_compensation=delay_compensation)
    values = {name: (kind, value) for name, kind, value in cf.parameter_values(design)}
    assert values["delay_compensation"] == ("Boolean", delay_compensation)
    assert values["estimation"] == ("Boolean", True)
    assert values["ramp_final"] == ("Real", math.inf)  # the default of a kind not in use
    assert values["horizon_samples"] == ("Integer", design.horizon_samples)
