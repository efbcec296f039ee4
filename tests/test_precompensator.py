"""The pre-compensator's defining equation Cpre(jw0) T(jw0) = 1, checked with python-control."""

import cmath
import math

import control
import numpy as np
import pytest

from cosim.design.inputs import CHARACTERS, load_design_inputs
from cosim.plant.data import load_plant_set
from cosim.design.precompensator import design_precompensator, precompensator_tf


def _closed_loop_tf(plant, kp, ki):
    return control.feedback(plant.tf() * control.tf([kp, ki], [1, 0]), 1)


@pytest.mark.parametrize("character", CHARACTERS)
@pytest.mark.parametrize("f_hz", [2.0, 5.0, 8.0, 0.3, 47.0])
def test_defining_equation_holds_to_1e9(character, f_hz):
    inputs = load_design_inputs()
    g0 = load_plant_set().nominal
    pi = inputs.published_pi[character]
    k, b = design_precompensator(g0, pi.kp, pi.ki, f_hz, inputs.precompensator_pole_rad_s)
    s0 = 2j * math.pi * f_hz
    pre = precompensator_tf(k, b, inputs.precompensator_pole_rad_s)
    product = complex(pre(s0)) * complex(_closed_loop_tf(g0, pi.kp, pi.ki)(s0))
    assert abs(product - 1.0) < 1e-9


def test_other_plants_and_poles_and_the_lead_it_adds():
    plants = load_plant_set()
    g7 = plants.by_index(7)
    k, b = design_precompensator(g7, 0.05, 10.0, 5.0, pole_rad_s=3000.0)
    s0 = 2j * math.pi * 5.0
    product = complex(precompensator_tf(k, b, 3000.0)(s0)) * complex(
        _closed_loop_tf(g7, 0.05, 10.0)(s0)
    )
    assert abs(product - 1.0) < 1e-9
    # The loop lags, so the pre-compensator must lead: zero below its pole, positive gain.
    assert k > 0 and 0 < b < 3000.0


def test_bad_frequency_is_refused():
    with pytest.raises(ValueError):
        design_precompensator(load_plant_set().nominal, 0.07, 24.0, 0.0)


# --------------------------------------------------------------------------------------------
# The sampled design: Cpre_d(z0) T_d(z0) = 1 on the loop as the master runs it

T_S = 1e-3


def _sampled_closed_loop_tf(plant, kp, ki, delay_samples):
    """python-control: ZOH plant, ZOH PI kp + ki T/(z - 1), z^-d on the plant input."""
    g_d = control.c2d(plant.tf(), T_S, "zoh") * control.tf([1], [1] + [0] * delay_samples,
                                                           T_S)
    c_d = control.tf([kp, ki * T_S - kp], [1, -1], T_S)
    return control.feedback(g_d * c_d, 1)


@pytest.mark.parametrize("character", CHARACTERS)
@pytest.mark.parametrize("f_hz", [2.0, 5.0, 8.0, 47.0])
@pytest.mark.parametrize("delay_samples", [0, 1])
def test_sampled_design_holds_on_the_discrete_loop_with_the_tustin_cpre(character, f_hz,
                                                                        delay_samples):
    inputs = load_design_inputs()
    g0 = load_plant_set().nominal
    pi = inputs.published_pi[character]
    pole = inputs.precompensator_pole_rad_s
    k, b = design_precompensator(g0, pi.kp, pi.ki, f_hz, pole, design="sampled",
                                 sample_time_s=T_S, delay_samples=delay_samples)
    w0 = 2 * math.pi * f_hz
    cpre_d = control.sample_system(precompensator_tf(k, b, pole), T_S, "tustin",
                                   prewarp_frequency=w0)
    z0 = cmath.exp(1j * w0 * T_S)
    product = complex(cpre_d(z0)) * complex(
        _sampled_closed_loop_tf(g0, pi.kp, pi.ki, delay_samples)(z0))
    assert abs(product - 1.0) < 1e-9
    # and it differs from the continuous design by more than round-off
    k_c, b_c = design_precompensator(g0, pi.kp, pi.ki, f_hz, pole)
    assert abs(k - k_c) > 1e-6 * abs(k_c)


def _fixed_pi_sine_error_um(design, coupling):
    """Steady-state max |r - y| of a fixed fast PI + Cpre on the plant it is designed for."""
    from cosim.plant.interface import PlantConfig
    from cosim.loop.controllers import FixedPI, PrecompensatorBank, PrecompensatorDesign
    from cosim.loop.master import run_master
    from cosim.plant.lti import LtiPlant

    g0 = load_plant_set().nominal
    pi = load_design_inputs().published_pi["f"]
    f_hz, steps = 5.0, 3000
    delay = 1 if coupling == "delayed" else 0

    def designs(model, kp, ki):
        k, b = design_precompensator(model, float(kp[0]), float(ki[0]), f_hz, 1e4,
                                     design=design, sample_time_s=T_S, delay_samples=delay)
        return [PrecompensatorDesign(k, b, 1e4)] * 3

    controller = FixedPI([pi.kp] * 3, [pi.ki] * 3, 0, T_S)
    prefilter = PrecompensatorBank(designs, f_hz, T_S, controller.lookahead_samples)
    prefilter.set_model(g0, *controller.gains)
    r_um = 10.0 * np.sin(2 * math.pi * f_hz * np.arange(steps) * T_S)
    plant = LtiPlant(PlantConfig(plants=(g0,), active_index=1))
    record = run_master(plant, controller, r_um, sample_time_s=T_S, steps=steps, model=g0,
                        prefilter=prefilter, coupling=coupling)
    steady = record.t_s >= 2.0
    return float(np.max(np.abs(record.r_um[steady] - record.y_true_um[steady])))


@pytest.mark.parametrize("coupling", ["direct", "delayed"])
def test_sampled_cpre_makes_a_fixed_pi_loop_exact_on_its_design_plant(coupling):
    sampled = _fixed_pi_sine_error_um("sampled", coupling)
    continuous = _fixed_pi_sine_error_um("continuous", coupling)
    assert sampled < 1e-6  # 10 um sine at 5 Hz: only the start transient's decaying tail
    assert continuous > 1e-2


def test_sampled_design_refuses_a_frequency_at_or_above_nyquist():
    with pytest.raises(ValueError, match="Nyquist"):
        design_precompensator(load_plant_set().nominal, 0.07, 24.0, 500.0, design="sampled",
                              sample_time_s=T_S)
    with pytest.raises(ValueError, match="sample time"):
        design_precompensator(load_plant_set().nominal, 0.07, 24.0, 5.0, design="sampled")


class _ConstantEstimator:
    """Always estimates the same model (the true plant of the test)."""

    def __init__(self, model):
        self._model = model

    def update(self, y_um, v_volt):  # noqa: ARG002
        return self._model

    def reset(self):
        pass


def test_cpre_is_redesigned_when_the_model_reaching_the_controllers_changes():
    """Fixed true plant G7, C.S. + Cpre: with G7 handed to the supervisor the PIs are adapted
    and Cpre is redesigned on (G7, adapted gains): the steady error vanishes to round-off
    (measured 2e-14 um, against 0.044 um with Cpre designed on G0)."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    g7 = load_plant_set().by_index(7)
    base = with_overrides(load_scenario(SCENARIOS_DIR / "sine5_me_cs_cpre.toml"), {
        "plant.kind": "lti", "plant.switch_period_s": 0.0, "plant.active_index": 7,
        "outputs.plot": False, "duration_s": 2.0})
    nominal_only = with_overrides(base, {"estimation.enabled": False})
    g0_error = simulate(nominal_only).metrics["rmse_steady_um"]
    # the earlier nu-gap guard passes G7 itself at every update period
    result = simulate(with_overrides(base, {"estimation.guard": "nugap"}),
                      estimator=_ConstantEstimator(g7))
    assert result.metrics["model_updates"] > 100
    assert g0_error > 0.01
    assert result.metrics["rmse_steady_um"] < 1e-9
    # the default guard moves the model only along what the 5 Hz tone informs (through its
    # trust region), then has nothing new to pass on: Cpre redesigned on that model
    guarded = simulate(base, estimator=_ConstantEstimator(g7))
    assert 1 <= guarded.metrics["model_updates"] <= 10
    assert guarded.metrics["rmse_steady_um"] < 1e-3 * g0_error


@pytest.mark.parametrize("mode, fixed, designed_for", [("switching", "s", "f"),
                                                      ("fixed", "s", "s"), ("fixed", "m", "m")])
def test_the_shared_cpre_is_designed_for_the_pi_in_use(mode, fixed, designed_for):
    from cosim.loop.runner import make_controller, make_prefilter
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine5_me_cs_cpre.toml"), {
        "control.mode": mode, "control.fixed_controller": fixed, "estimation.enabled": False})
    inputs = load_design_inputs()
    g0 = load_plant_set().nominal
    controller = make_controller(scenario, g0, *inputs.published_bank())
    bank = make_prefilter(scenario, controller, g0)
    pi = inputs.published_pi[designed_for]
    k, b = design_precompensator(g0, pi.kp, pi.ki, 5.0, 1e4, design="sampled", sample_time_s=T_S)
    assert all((d.k, d.b_rad_s) == (k, b) for d in bank.designs)


def test_default_pole_is_the_studys_10000_rad_s():
    """Without a pole the design and the transfer function use a = 10,000 rad/s (the study's):
    Cpre = k (s + b) / (s + 1e4) built by hand meets Cpre(j w0) T(j w0) = 1 at 5 Hz."""
    g0 = load_plant_set().nominal
    pi = load_design_inputs().published_pi["m"]
    k, b = design_precompensator(g0, pi.kp, pi.ki, 5.0)
    s0 = 2j * math.pi * 5.0
    by_hand = k * (s0 + b) / (s0 + 1e4)
    assert abs(by_hand * complex(_closed_loop_tf(g0, pi.kp, pi.ki)(s0)) - 1.0) < 1e-9
    np.testing.assert_allclose(precompensator_tf(k, b).poles(), [-1e4], rtol=1e-15)


def test_sampled_closed_loop_defaults_to_no_extra_delay():
    """sampled_closed_loop_at without delay_samples is the loop with d = 0: python-control's
    ZOH plant and discrete PI closed at z0 = e^{j w0 T} (7 Hz, T = 1 ms, the fast PI)."""
    from cosim.design.precompensator import sampled_closed_loop_at

    g0 = load_plant_set().nominal
    pi = load_design_inputs().published_pi["f"]
    w0 = 2 * math.pi * 7.0
    z0 = cmath.exp(1j * w0 * T_S)
    expected = complex(_sampled_closed_loop_tf(g0, pi.kp, pi.ki, 0)(z0))
    assert abs(sampled_closed_loop_at(g0, pi.kp, pi.ki, w0, T_S) - expected) < 1e-12


def test_refusals_say_what_was_expected(monkeypatch):
    """Each refusal names its reason: a frequency not above 0 Hz, a sample time not above 0 s
    (0 included), a frequency at the Nyquist frequency (both figures in Hz), an unknown design,
    and a closed loop in phase with (j w0 + a) at w0, where k = Im(q) / w0 = 0 leaves no real
    zero (made here by a closed loop of exactly j with a = 0: q = w0 exactly)."""
    import cosim.design.precompensator as pre

    g0 = load_plant_set().nominal
    with pytest.raises(ValueError, match=r"^pre-compensator frequency must be > 0 Hz, got -1\.0$"):
        design_precompensator(g0, 0.07, 24.0, -1.0)
    with pytest.raises(ValueError, match=r"^the sampled design needs a sample time > 0 s, got 0\.0$"):
        design_precompensator(g0, 0.07, 24.0, 5.0, design="sampled", sample_time_s=0.0)
    with pytest.raises(ValueError, match=r"^pre-compensator frequency 500 Hz is not below the "
                                         r"Nyquist frequency 500 Hz$"):
        design_precompensator(g0, 0.07, 24.0, 500.0, design="sampled", sample_time_s=T_S)
    with pytest.raises(ValueError, match=r"^design must be one of \('sampled', 'continuous'\), "
                                         r"got 'tustin'$"):
        design_precompensator(g0, 0.07, 24.0, 5.0, design="tustin")
    monkeypatch.setattr(pre, "closed_loop_at", lambda *args: 1j)
    with pytest.raises(ValueError, match=r"^no pre-compensator with a real zero exists at 5 Hz "
                                         r"\(k = 0\)$"):
        design_precompensator(g0, 0.07, 24.0, 5.0, pole_rad_s=0.0)
