"""The discrete PI bank and the discrete pre-compensator against independent computations."""

import math

import control
import numpy as np
import pytest
import scipy.signal

from cosim.loop.controllers import FixedPI, PIBank, PrecompensatorBank, PrecompensatorDesign, \
    pi_state_space, tustin_prewarped

KP = [0.0715, 0.0407, 0.0232]
KI = [24.2909, 7.2924, 2.9655]
T = 1e-3


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_fixed_pi_equals_the_zoh_discretisation_by_python_control(integrator):
    rng = np.random.default_rng(3)
    e = rng.normal(size=200)
    bank = PIBank(KP, KI, T, integrator)
    v = np.array([bank.step(0, x) for x in e])
    pid = control.c2d(control.tf([KP[0], KI[0]], [1.0, 0.0]), T, method="zoh")
    _, expected = control.forced_response(pid, T=np.arange(200) * T, U=e)
    np.testing.assert_allclose(v, expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_state_space_form_reproduces_the_bank(integrator):
    rng = np.random.default_rng(4)
    ac, bc, cc, dc = pi_state_space(np.array(KP), np.array(KI), T, integrator)
    bank = PIBank(KP, KI, T, integrator)
    x = bank.state()
    for _ in range(50):
        i, e = int(rng.integers(3)), float(rng.normal())
        v_ss = cc[i] @ x + dc[i] * e
        x = ac[i] @ x + bc[i] * e
        assert bank.step(i, e) == pytest.approx(v_ss, abs=1e-12)
        np.testing.assert_allclose(bank.state(), x, atol=1e-12)


def test_velocity_form_is_bumpless_and_shared_form_jumps():
    e_um = 2.0  # a constant error held across a switch from f to s at sample 10
    jumps = {}
    for integrator in ("shared", "velocity"):
        bank = PIBank(KP, KI, T, integrator)
        v = [bank.step(0 if k < 10 else 2, e_um) for k in range(20)]
        jumps[integrator] = v[10] - v[9]
    # velocity: the change is the integral increment of the new controller only
    assert jumps["velocity"] == pytest.approx(KI[2] * T * e_um, rel=1e-12)
    # shared: the proportional part jumps by (kp_s - kp_f) e on top of the increment
    assert jumps["shared"] == pytest.approx((KP[2] - KP[0]) * e_um + KI[0] * T * e_um,
                                            rel=1e-12)
    assert abs(jumps["velocity"]) < 0.2 * abs(jumps["shared"])


def test_the_shared_integrator_clamps_v_and_stops_integrating_into_the_limit():
    """Conditional integration, worked by hand with kp = 1, ki T = 0.5 and the range [-1, 2]
    V: e = 1.5 gives v = 1.5 (I 0 -> 0.75), then 2.25 clamped to 2 (I held at 0.75: its
    increment would push further), again 2 (I held); e = -1 gives v = -0.25 (I 0.75 -> 0.25,
    back into the range); e = -4 gives v = -3.75 clamped to -1 (I held at 0.25); e = 1 with I
    below the limit's side integrates again (v = 1.25, I 0.25 -> 0.75)."""
    bank = PIBank([1.0], [500.0], T, "shared", v_limits_volt=(-1.0, 2.0))
    seen = []
    for e_um in (1.5, 1.5, 1.5, -1.0, -4.0, 1.0):
        seen.append((bank.step(0, e_um), bank.state()[0]))
    assert seen == [(1.5, 0.75), (2.0, 0.75), (2.0, 0.75), (-0.25, 0.25), (-1.0, 0.25),
                    (1.25, 0.75)]


def test_the_velocity_form_continues_from_the_clamped_voltage():
    """v(k) = v(k-1) + kp (e - e(k-1)) + ki T e(k-1), clamped, and v(k-1) is the clamped v:
    with kp = 1, ki T = 0.5, range [-1, 2] V and e = 3, 3, 3, 0: v = 2 (3 clamped), 2 (3.5
    clamped), 2, then 2 - 3 + 1.5 = 0.5 (not 3.5 - 3 + 1.5 + ... of an unclamped state)."""
    bank = PIBank([1.0], [500.0], T, "velocity", v_limits_volt=(-1.0, 2.0))
    assert [bank.step(0, e) for e in (3.0, 3.0, 3.0, 0.0)] == [2.0, 2.0, 2.0, 0.5]
    free = PIBank([1.0], [500.0], T, "velocity")
    assert [free.step(0, e) for e in (3.0, 3.0, 3.0, 0.0)] == [3.0, 4.5, 6.0, 4.5]


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_infinite_limits_leave_the_bank_unchanged(integrator):
    rng = np.random.default_rng(5)
    free, limited = PIBank(KP, KI, T, integrator), PIBank(KP, KI, T, integrator,
                                                          v_limits_volt=(-math.inf, math.inf))
    for _ in range(100):
        i, e = int(rng.integers(3)), float(rng.normal())
        assert limited.step(i, e) == free.step(i, e)


@pytest.mark.parametrize("limits", [(1.0, 1.0), (2.0, -2.0), (math.nan, 1.0)])
def test_a_voltage_range_that_is_not_one_is_refused(limits):
    with pytest.raises(ValueError, match="expected v_min < v_max"):
        PIBank(KP, KI, T, v_limits_volt=limits)


def test_fixed_pi_adapts_only_with_an_adapt_function():
    calls = []

    def adapt(kp, ki, nominal, model):
        calls.append((kp, ki, nominal, model))
        return 2 * kp, 3 * ki

    nominal, model = object(), object()
    pi = FixedPI(KP, KI, 1, T, nominal=nominal, adapt=adapt)
    pi.set_model(model)
    kp, ki = pi.gains
    np.testing.assert_allclose(kp, 2 * np.array(KP))
    np.testing.assert_allclose(ki, 3 * np.array(KI))
    assert len(calls) == 3 and pi.active_controller == 1 and pi.model is model
    # each published PI adapted from the nominal to the new model, in that order
    assert [(c[0], c[1]) for c in calls] == list(zip(KP, KI))
    assert all(c[2] is nominal and c[3] is model for c in calls)
    # without an adapt function the model is recorded and the gains stay the published ones
    from cosim.plant.data import load_plant_set

    plants = load_plant_set()
    fixed = FixedPI(KP, KI, 1, T, nominal=plants.nominal)
    fixed.set_model(plants.identified[6])
    assert fixed.model is plants.identified[6]
    np.testing.assert_array_equal(fixed.gains[0], KP)
    np.testing.assert_array_equal(fixed.gains[1], KI)


def test_tustin_prewarped_matches_python_control_and_the_continuous_response():
    k, b, a, f_hz = 1.3, 400.0, 1e4, 5.0
    w0 = 2 * math.pi * f_hz
    n0, n1, d1 = tustin_prewarped(k, b, a, w0, T)
    sysd = control.sample_system(control.tf([k, k * b], [1, a]), T, method="bilinear",
                                 prewarp_frequency=w0)
    num, den = np.array(sysd.num[0][0]), np.array(sysd.den[0][0])
    np.testing.assert_allclose([n0, n1], num / den[0], rtol=1e-10)
    np.testing.assert_allclose(d1, den[1] / den[0], rtol=1e-10)
    z = np.exp(1j * w0 * T)
    discrete = (n0 + n1 / z) / (1 + d1 / z)
    continuous = k * (1j * w0 + b) / (1j * w0 + a)
    assert abs(discrete - continuous) < 1e-12


def test_filter_ahead_equals_lfilter_continuation():
    design = [PrecompensatorDesign(1.2, 300.0, 1e4), PrecompensatorDesign(1.5, 200.0, 1e4),
              PrecompensatorDesign(2.0, 100.0, 1e4)]
    bank = PrecompensatorBank(lambda model, kp, ki: design, 2.0, T, lookahead_samples=20)
    bank.set_model(None, None, None)
    r = 10 * np.sin(2 * math.pi * 2.0 * np.arange(200) * T)
    n0, n1, d1 = tustin_prewarped(2.0, 100.0, 1e4, 2 * math.pi * 2.0, T)
    bank.select(2)
    outputs = [float(bank.filter_ahead(r[k:k + 21])[0]) for k in range(100)]
    expected_all = scipy.signal.lfilter([n0, n1], [1.0, d1], r)
    np.testing.assert_allclose(outputs, expected_all[:100], atol=1e-12)
    # the look-ahead continues the same filter over the future samples
    ahead = bank.filter_ahead(r[100:121]).copy()
    np.testing.assert_allclose(ahead, expected_all[100:121], atol=1e-12)
