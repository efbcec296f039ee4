"""An amplifier that saturates: the controllers clamp v to its range, with anti-windup.

The scenario's ``plant.v_min_volt`` / ``plant.v_max_volt`` are the amplifier's range.  Before
the bank knew it, the PI integrated the error the amplifier could not act on: on the study's
square with +-1 V the command reached 247 V, the stage stayed at 7.11 um for 0.5 s after the
reference fell to 0, and the estimator, fed the command instead of the applied voltage, had
16 models adopted whose DC gain fell from 7.11 to 2.66 um/V on a plant that did not change.
"""

import math

import numpy as np
import pytest

from cosim.loop.runner import simulate
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.paths import SCENARIOS_DIR

LIMITS = {"plant.v_min_volt": -1.0, "plant.v_max_volt": 1.0}
FIXED_PLANT = {"plant.kind": "lti", "plant.switch_period_s": 0.0}


def _square(integrator: str, **more):
    return with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"),
                          {**FIXED_PLANT, **LIMITS, "control.integrator": integrator, **more})


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_a_saturating_amplifier_neither_winds_up_nor_misleads_the_estimator(integrator):
    """+-1 V on a 10 um square (the plant's DC gain 7.11 um/V: the stage tops out at 7.11 um):
    the recorded v, the voltage the plant gets, stays in the range; 0.1 s after the reference
    falls to 0 at 3 s the stage is back at 0 (measured within 2e-3 um; wound up, it stayed
    at 7.11 um to 3.5 s); every model in use keeps the plant's DC gain (within 1e-4: measured
    7.11165 against G0's 7.11111; wound up it fell to 2.66)."""
    run = simulate(_square(integrator))
    ts = run.timeseries
    v, y, t = ts["v_volt"], ts["y_um"], ts["t_s"]
    assert np.max(v) == pytest.approx(1.0) and np.min(v) >= -1.0
    assert np.max(y) == pytest.approx(7.111, abs=0.01)  # the range, not the PI, limits y
    assert abs(y[np.searchsorted(t, 3.1)]) < 0.01
    dc_gains = [m.b0 / m.a0 for _, m in run.models_in_use]
    assert len(dc_gains) >= 2  # the estimator did hand on a model
    np.testing.assert_allclose(dc_gains, 7.1111, rtol=1e-3)


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_the_lower_bound_is_known_to_the_controllers_as_the_upper_one_is(integrator):
    """The same square mirrored, -10 um <-> 0 (low first, the rise to 0 at 1.5 s): the command
    stays at -1 V, not below, and 0.1 s after the rise the stage is back at 0 (measured within
    2e-3 um); the bank told only the upper bound wound down to -246 V, the stage stayed at
    -7.11 um, and the models adopted lost the plant's DC gain (7.11 -> 3.35 um/V)."""
    run = simulate(_square(integrator, **{"reference.low_um": -10.0, "reference.high_um": 0.0}))
    ts = run.timeseries
    v, y, t = ts["v_volt"], ts["y_um"], ts["t_s"]
    assert np.min(v) == pytest.approx(-1.0) and np.max(v) <= 1.0
    assert np.min(y) == pytest.approx(-7.111, abs=0.01)
    assert abs(y[np.searchsorted(t, 1.6)]) < 0.01
    dc_gains = [m.b0 / m.a0 for _, m in run.models_in_use]
    assert len(dc_gains) >= 2
    np.testing.assert_allclose(dc_gains, 7.1111, rtol=1e-3)


def test_without_limits_the_loop_is_the_one_without_saturation():
    """No range given: the bank is the unlimited one (v reaches 1.69 V on the same square)."""
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"), FIXED_PLANT)
    assert np.max(simulate(scenario).timeseries["v_volt"]) > 1.6


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
@pytest.mark.parametrize("limits", [(-math.inf, 0.5), (-0.5, math.inf)],
                         ids=["upper only", "lower only"])
def test_a_range_limited_on_one_side_clamps_that_side_alone(integrator, limits):
    """The bank's own range may be one-sided (the controller FMU takes -INF or INF for
    either bound): v is clamped on the limited side, and on the other it is the unlimited
    bank's, step for step, as long as neither has been clamped yet; once clamped, the
    anti-windup keeps the integrator from running on and v comes off the limit at once."""
    from cosim.loop.controllers import PIBank

    kp, ki = [0.07, 0.04], [24.0, 7.0]
    limited = PIBank(kp, ki, 1e-3, integrator, limits)
    free = PIBank(kp, ki, 1e-3, integrator)
    sign = 1.0 if math.isfinite(limits[1]) else -1.0  # the limited side's direction
    # away from the limit first: no clamp, the same v as the unlimited bank
    away = [limited.step(k % 2, -sign * 2.0) for k in range(50)]
    assert away == [free.step(k % 2, -sign * 2.0) for k in range(50)]
    assert max(-sign * v for v in away) > 0.5  # past where a two-sided +-0.5 would clamp
    # toward it: clamped at the limit, where the unlimited bank goes on
    toward = [limited.step(0, sign * 20.0) for _ in range(200)]
    beyond = [free.step(0, sign * 20.0) for _ in range(200)]
    bound = limits[1] if sign > 0 else limits[0]
    assert toward[-1] == bound and sign * beyond[-1] > 10.0
    assert all(sign * v <= sign * bound for v in toward)
    # the error reversed: the clamped bank leaves the limit on the first step
    assert sign * limited.step(0, -sign * 1.0) < sign * bound


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_the_controller_fmu_clamps_as_the_python_loop(integrator):
    """The controller FMU's parameters ``v_min``, ``v_max`` (from the scenario) and its C
    bank: the same clamped v, PIs and updates as the Python loop (measured: y within 2e-11
    um), directly and under the delay compensation."""
    for coupling in ({}, {"coupling": "delayed", "delay_compensation": True}):
        scenario = _square(integrator, duration_s=4.0, **coupling)
        python, fmu = simulate(scenario), simulate(scenario, controller_kind="fmu")
        a, b = python.timeseries, fmu.timeseries
        assert np.max(a["v_volt"]) == pytest.approx(1.0)
        assert np.max(np.abs(a["v_volt"] - b["v_volt"])) <= 1e-9
        assert np.max(np.abs(a["y_um"] - b["y_um"])) <= 1e-9
        np.testing.assert_array_equal(a["controller"], b["controller"])
        assert fmu.metrics["model_updates"] == python.metrics["model_updates"]


@pytest.mark.slow
def test_the_controller_fmu_refuses_a_range_that_is_not_one(tmp_path):
    """``v_min`` at or above ``v_max`` is refused when initialisation ends, naming both; the
    default is no range (-INF, INF), and a finite one is then taken."""
    from fmpy.fmi1 import FMICallException

    from hostile import controller_fmu3_slave

    slave, variables, messages = controller_fmu3_slave(tmp_path)
    assert (variables["v_min"].start, variables["v_max"].start) == ("-INF", "INF")
    vrs = [variables["v_min"].valueReference, variables["v_max"].valueReference]
    slave.setFloat64(vrs, [1.0, 1.0])
    with pytest.raises(FMICallException):
        slave.exitInitializationMode()
    assert any("v_min, v_max: expected v_min < v_max" in m for m in messages)
    slave.setFloat64(vrs, [-1.0, 1.0])
    slave.exitInitializationMode()
    assert slave.getFloat64(vrs) == [-1.0, 1.0]
    slave.terminate()
    slave.freeInstance()


@pytest.mark.slow
def test_the_controller_fmu_takes_no_limit_back(tmp_path):
    """-INF and INF, the start values that say "no limit", may be set again (an FMU exported
    with a scenario's range compiled in can be run without it); NaN and the wrong infinity
    are refused."""
    from fmpy.fmi1 import FMICallException

    from hostile import controller_fmu3_slave

    slave, variables, _ = controller_fmu3_slave(tmp_path)
    vrs = [variables["v_min"].valueReference, variables["v_max"].valueReference]
    slave.setFloat64(vrs, [-1.0, 1.0])
    slave.setFloat64(vrs, [-math.inf, math.inf])
    for wrong in ([math.inf, 1.0], [-1.0, -math.inf], [math.nan, 1.0]):
        with pytest.raises(FMICallException):
            slave.setFloat64(vrs, wrong)
    slave.exitInitializationMode()
    assert slave.getFloat64(vrs) == [-math.inf, math.inf]
    slave.terminate()
    slave.freeInstance()
