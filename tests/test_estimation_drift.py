"""Estimation that pays off: the Kalman estimator, the oracle, the guard, the registry, the suite.

The faulty-estimator tests hold the guard to its promise on drift-suite cases: whatever an
estimator returns (noise, a bias, stale models, the redraw's jumps, garbage;
:mod:`cosim.estimators.faults`), no update moves the controllers' model away from the true plant
(nu-gap) by more than a small tolerance, and the loop stays as good as C.S. within a bound.
Where the guard does not keep it, the case is a strict expected failure named in
docs/estimators.md; ``benchmarks/bench_guard.py`` measures the same over the whole suite.
"""

import functools
import math
from dataclasses import replace

import numpy as np
import pytest

from cosim.design.adaptation import adapt_pi
from cosim.design.gap import nugap
from cosim.drift import (case_verdict, load_suite, suite_scenario, true_loop_margins, true_model_at,
                         update_margins)
from cosim.errors import ArgumentValueError, UserError
from cosim.estimators import kalman as kf
from cosim.estimators.faults import FAULT_NAMES, FaultyEstimator, make_fault
from cosim.estimators.guard import (GuardSettings, ModelGuard, RecentData, bank_pole_radius,
                                   pi_stability_margin)
from cosim.estimators.registry import ESTIMATOR_NAMES, KALMAN_ONNX, REGISTRY, make_estimator
from cosim.loop import runner
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.loop.supervisor import discrete_arx
from cosim.paths import SCENARIOS_DIR
from cosim.plant.data import PlantModel, load_plant_set
from cosim.plant.interface import PlantConfig
from cosim.plant.lti import LtiPlant
from mutation_stats import in_mutmut_stats_run

T = 1e-3
PLANTS = load_plant_set()
G0 = PLANTS.nominal
KP = [0.0715, 0.0407, 0.0232]
KI = [24.2909, 7.2924, 2.9655]
COMPLEX = PlantModel("complex", 148.9 * 1.5, 3.2e5 * 1.5, 521.3 * 0.6, 4.5e4 * 1.5)


def scaled(model, b=1.0, a1=1.0, a0=1.0, name="scaled"):
    return PlantModel(name, model.b1 * b, model.b0 * b, model.a1 * a1, model.a0 * a0)


def open_loop_rows(model, v_volt, noise_std_um=0.0, seed=0):
    """Rows (y(t_k), v(t_k)) of ``model`` driven by ``v_volt`` (ZOH), noise added to y."""
    a1d, a2d, b1d, b2d = discrete_arx(model, T)
    y = np.zeros(v_volt.size)
    for k in range(2, v_volt.size):
        y[k] = -a1d * y[k - 1] - a2d * y[k - 2] + b1d * v_volt[k - 1] + b2d * v_volt[k - 2]
    y += noise_std_um * np.random.default_rng(seed).standard_normal(y.size)
    return np.column_stack([y, v_volt])


def feed(estimator, rows):
    """The master's convention: update(y(t_k), v(t_k-1))."""
    estimate = None
    v_prev = 0.0
    for y_um, v_volt in rows:
        estimate = estimator.update(float(y_um), v_prev)
        v_prev = float(v_volt)
    return estimate


def rel(model, truth):
    return np.abs(np.log([model.b1 / truth.b1, model.b0 / truth.b0, model.a1 / truth.a1,
                          model.a0 / truth.a0]))


# ----------------------------------------------------------------------------------------------
# The Kalman estimator


def test_coefficients_match_the_zoh_of_the_supervisor_for_real_and_complex_poles():
    for model in (G0, COMPLEX, scaled(G0, a1=1.4, a0=0.6)):
        c = kf.equation_error_coefficients(kf.log_coefficients(model), T)
        a1d, a2d, b1d, b2d = discrete_arx(model, T)
        np.testing.assert_allclose(c, [1.0, a1d, a2d, -b1d, -b2d], rtol=1e-10, atol=1e-14)


def test_the_shipped_graph_equals_the_float64_reference_block_by_block():
    rng = np.random.default_rng(5)
    v = np.repeat(rng.uniform(-1, 2, 60), 25) + 0.05 * rng.standard_normal(1500)
    rows = open_loop_rows(COMPLEX, v, noise_std_um=0.002).astype(np.float32).astype(float)
    onnx_est = make_estimator("kalman")
    reference = kf.KalmanReference(G0, noise_std_um=0.002)
    v_prev = 0.0
    for y_um, v_volt in rows:
        a, b = onnx_est.update(y_um, v_prev), reference.update(y_um, v_prev)
        v_prev = v_volt
        assert np.max(rel(a, b)) < 1e-5
    assert reference.blocks == 149


def test_the_filter_identifies_a_complex_pole_plant_from_steps():
    rng = np.random.default_rng(1)
    v = np.repeat(rng.uniform(-1, 2, 40), 50)
    estimate = feed(kf.KalmanReference(G0), open_loop_rows(COMPLEX, v))
    assert np.max(rel(estimate, COMPLEX)) < 0.01
    assert estimate.a1**2 < 4 * estimate.a0  # complex poles, represented as coefficients


def test_the_filter_keeps_what_a_single_tone_does_not_inform():
    """A 2 Hz tone on G0 itself: nothing to learn, the estimate stays at the prior."""
    t = np.arange(3000) * T
    v = 1.4 * np.sin(2 * math.pi * 2 * t)
    estimate = feed(kf.KalmanReference(G0), open_loop_rows(G0, v))
    assert np.max(rel(estimate, G0)) < 0.01


def test_under_a_single_tone_the_gain_moves_and_the_rest_stays():
    """A 2 Hz tone on G0 x 1.5: the response at 2 Hz (dominated by the DC gain) is learnt; the
    filter does not invent the high-frequency gain b1 the tone cannot see."""
    t = np.arange(3000) * T
    v = 1.4 * np.sin(2 * math.pi * 2 * t)
    truth = scaled(G0, b=1.5)
    estimate = feed(kf.KalmanReference(G0), open_loop_rows(truth, v))
    s = 2j * math.pi * 2

    def response(m):
        return (m.b1 * s + m.b0) / (s * s + m.a1 * s + m.a0)

    assert abs(response(estimate) / response(truth) - 1) < 0.01
    assert 0.6 < estimate.b1 / G0.b1 < 1.6  # b1 not driven to an absurd value


def test_the_envelope_holds_whatever_the_data():
    rows = np.column_stack([np.linspace(0, 50, 2000), np.zeros(2000)])  # y moves, v does not
    estimate = feed(kf.KalmanReference(G0), rows)
    assert np.all(rel(estimate, G0) <= math.log(kf.ENVELOPE_FACTOR) + 1e-12)


def test_a_non_kalman_file_is_refused_with_its_name(tmp_path):
    with pytest.raises(UserError, match="not a cosim Kalman estimator"):
        kf.KalmanEstimator(REGISTRY["onnx"].file)
    with pytest.raises(UserError, match="cannot read"):
        kf.KalmanEstimator(tmp_path / "missing.onnx")


# ----------------------------------------------------------------------------------------------
# The oracle and the registry


def test_the_oracle_reads_the_active_plant_with_its_drift_from_the_lti_plant():
    plants = tuple(scaled(m, b=1.3) for m in PLANTS.identified)
    config = PlantConfig(plants=plants, switch_period_s=0.05, switch_seed=2, gain_drift_per_s=0.1)
    plant = LtiPlant(config)
    oracle = make_estimator("oracle", plant=plant, update_period_samples=1)
    for k in range(300):
        truth = oracle.update(0.0, 0.0)
        index = plant.read().active_index
        gain = 1 + 0.1 * k * T
        assert truth.b1 == pytest.approx(plants[index - 1].b1 * gain, rel=1e-12)
        assert truth.a0 == plants[index - 1].a0
        plant.step(0.1, T)


@pytest.mark.slow
def test_the_oracle_reads_the_fmu_parameters():
    from cosim.fmu.plant import FmuPlant

    plants = tuple(scaled(m, b=0.6, a1=1.4) for m in PLANTS.identified)
    config = PlantConfig(plants=plants, switch_period_s=0.05, switch_seed=2, gain_drift_per_s=0.1)
    fmu, lti = FmuPlant(config), LtiPlant(config)
    try:
        for _ in range(200):
            a, b = fmu.true_model(), lti.true_model()
            assert (a.b1, a.b0, a.a1, a.a0) == pytest.approx((b.b1, b.b0, b.a1, b.a0), rel=1e-12)
            fmu.step(0.2, T)
            lti.step(0.2, T)
    finally:
        fmu.close()


def test_one_registry_feeds_the_schema_and_the_runner():
    from cosim.loop.scenario import parse_scenario

    assert ESTIMATOR_NAMES[0] == "kalman" and "oracle" in ESTIMATOR_NAMES
    doc = {"name": "x", "duration_s": 0.1, "reference": {"kind": "step", "final_um": 5.0},
           "estimation": {"enabled": True}}
    assert parse_scenario(doc, "t").estimation.estimator == "kalman"
    doc["estimation"]["estimator"] = "magic"
    with pytest.raises(UserError, match="kalman.*oracle"):
        parse_scenario(doc, "t")
    for name, item in REGISTRY.items():
        if item.file is not None and item.file.suffix == ".onnx":
            import onnx

            meta = {p.key: p.value for p in onnx.load(item.file).metadata_props}
            assert float(meta["sample_time_s"]) == item.sample_time_s, name
    with pytest.raises(UserError, match="oracle"):
        make_estimator("oracle")  # no plant outside a simulation


def test_an_estimator_built_for_another_sample_time_is_refused():
    doc = {"name": "x", "duration_s": 0.1, "sample_time_s": 5e-4, "reference": {"kind": "step", "final_um": 5.0},
           "plant": {"kind": "lti"}, "estimation": {"enabled": True}}
    from cosim.loop.scenario import parse_scenario

    with pytest.raises(UserError, match=r"t: sample_time_s = 0.0005 s, but estimation.estimator "
                       r"= 'kalman' was built for 0.001 s \(expected sample_time_s = 0.001, "):
        parse_scenario(doc, "t")  # refused with the scenario, before any run of a batch
    doc["estimation"]["estimator"] = "rls"  # built for any sample time
    assert parse_scenario(doc, "t").estimation.estimator == "rls"


# ----------------------------------------------------------------------------------------------
# The guard


def guard_with_data(truth, settings=None, steps=600, seed=0):
    """A guard (default settings unless given) fed 600 open-loop rows of ``truth``."""
    guard = ModelGuard(G0, KP, KI, T, settings)
    rng = np.random.default_rng(seed)
    v = np.repeat(rng.uniform(0.5, 2.0, steps // 50 + 1), 50)[:steps]
    for y_um, v_volt in zip(*open_loop_rows(truth, v).T):
        guard.observe(float(y_um), float(v_volt))
    return guard


def test_the_guard_refuses_unphysical_and_out_of_envelope_models():
    guard = ModelGuard(G0, KP, KI, T)
    for bad in (replace(G0, b1=-1.0), replace(G0, a0=-5.0), replace(G0, b0=math.nan),
                replace(G0, a1=0.0)):
        assert guard.accept(bad) is None
    assert guard.refusals["physical"] == 4
    assert guard.accept(scaled(G0, b=3.0)) is None and guard.refusals["envelope"] == 1
    assert guard.last_good is G0


def test_the_trust_region_bounds_each_step_b1_most():
    truth = scaled(G0, b=2.0, a1=1.5)
    guard = guard_with_data(truth)
    accepted = guard.accept(truth)
    step = np.log([accepted.b1 / G0.b1, accepted.b0 / G0.b0, accepted.a1 / G0.a1])
    np.testing.assert_allclose(step, [0.05, 0.1, 0.1], rtol=1e-6)


def test_without_evidence_nothing_changes():
    guard = ModelGuard(G0, KP, KI, T)  # no data at all: no direction is informed
    assert guard.accept(scaled(G0, b=1.05)) is None and guard.accepted_count == 0
    for _ in range(300):  # at rest: y = 0, v = 0 tells nothing
        guard.observe(0.0, 0.0)
    assert guard.accept(scaled(G0, b=1.05)) is None and guard.last_good is G0


def test_the_guard_accepts_the_truth_and_refuses_what_the_data_contradict():
    truth = scaled(G0, b=1.05)
    guard = guard_with_data(truth)
    guard.last_good = truth  # the model in use is right
    assert guard.accept(scaled(truth, b=1.08)) is None and guard.refusals["data"] == 1
    guard.last_good = G0  # the model in use is 5 % off: the truth explains the data better
    accepted = guard.accept(truth)  # towards the truth, along what the steps inform
    assert np.max(rel(accepted, truth)) < np.max(rel(G0, truth))
    assert nugap(accepted.tf(), truth.tf()) < 0.5 * nugap(G0.tf(), truth.tf())


def test_a_tone_informs_two_directions_and_the_guard_moves_only_those():
    guard = ModelGuard(G0, KP, KI, T)
    t = np.arange(400) * T
    v = np.sin(2 * math.pi * 5 * t)
    for y_um, v_volt in open_loop_rows(G0, v):
        guard.observe(float(y_um), float(v_volt))
    gram = guard._window_gram()
    x0 = kf.log_coefficients(G0)
    change, informed = guard.informed_change(gram, x0, np.array([0.05, -0.05, 0.05, -0.05]),
                                             count=True)
    assert informed == 2 and 0 < np.linalg.norm(change) < 0.1
    # the change kept lies in the span of the two best-informed directions
    c = kf.equation_error_coefficients(x0[None] + np.vstack([np.eye(4), -np.eye(4)]) * 1e-6, T)
    jac = ((c[:4] - c[4:]) / 2e-6).T
    values, vectors = np.linalg.eigh(jac.T @ gram @ jac)
    top = vectors[:, -2:]
    assert np.linalg.norm(change - top @ (top.T @ change)) < 1e-6 * np.linalg.norm(change)
    # a change the tone cannot see is removed entirely
    assert np.linalg.norm(guard.informed_change(gram, x0, 0.05 * vectors[:, 0])) < 1e-9


def test_the_adapted_bank_on_the_nominal_is_within_the_stated_margin():
    assert bank_pole_radius(G0, KP, KI, T) < GuardSettings().closed_loop_radius_max
    assert bank_pole_radius(G0, KP, [k * 10 for k in KI], T) > 1.0  # a destabilising bank


def test_recent_data_keeps_the_last_window_only():
    """The Gram is that of the last 20 regression rows of the low-passed signals, built here
    from the inputs with scipy's filter, not that of every row seen."""
    from scipy import signal

    data = RecentData(window_rows=20)
    k = np.arange(100)
    y_um, v_volt = np.sin(0.3 * k) + 0.01 * k, np.cos(0.2 * k)
    for y, v in zip(y_um, v_volt):
        data.observe_row(float(y), float(v))
    assert data.ready
    a = data.alpha
    yf, vf = (signal.lfilter([1.0 - a], [1.0, -a], x) for x in (y_um, v_volt))

    def gram_of(yf, vf):
        rows = np.column_stack([yf[2:], yf[1:-1], yf[:-2], vf[1:-1], vf[:-2]])
        return rows.T @ rows

    np.testing.assert_allclose(data.gram(), gram_of(yf[-22:], vf[-22:]), rtol=1e-10)
    assert not np.allclose(data.gram(), gram_of(yf, vf), rtol=1e-3)
    np.testing.assert_allclose(data.gram(10), gram_of(yf[-12:], vf[-12:]), rtol=1e-10)


# ----------------------------------------------------------------------------------------------
# Faulty estimators on drift-suite cases


class AcceptAll:
    """No guard at all (to show the faulty-estimator test can fail)."""

    rejected_count = 0

    def accept(self, model):
        return model


def run_faulty(plant_case, ref, fault_name, monkeypatch, guarded=True):
    """The drift case's M.E. run with the faulty estimator ``fault_name`` (bound to the plant
    by the runner), judged by the scenario's guard, or by none (``guarded=False``)."""
    scenario = suite_scenario(load_suite(), plant_case, ref, "me", plant_kind="lti")
    estimator = FaultyEstimator(make_fault(fault_name, G0))
    if not guarded:
        monkeypatch.setattr(runner, "make_guard", lambda s, nominal: AcceptAll())
    return scenario, runner.simulate(scenario, estimator=estimator)


FAULT_CASES = (("gain_x1.5", "sine2"), ("study", "square"), ("redraw_up30", "ramp20"),
               ("poles_slow", "sine5"))
KNOWN_FAULT_GAPS = {
    ("jumps", "gain_x1.5", "sine2"): (
        "known gap, docs/estimators.md: in the run's first 30 ms, with G0 beyond the margin "
        "(nu-gap 0.20) and a jumped estimate with a low gain, the guard moves a0 down 4.9 %, away "
        "from the estimate's (a better fit of the window with the wrong gain): nu-gap 0.169 -> "
        "0.178"),
}


def _fault_params():
    for fault in FAULT_NAMES:
        for plant_case, ref in FAULT_CASES:
            gap = KNOWN_FAULT_GAPS.get((fault, plant_case, ref))
            marks = [pytest.mark.xfail(strict=True, raises=AssertionError, reason=gap)] if gap else []
            yield pytest.param(plant_case, ref, fault, marks=marks,
                               id=f"{fault}-{plant_case}-{ref}")


@pytest.mark.parametrize("plant_case,ref,fault", list(_fault_params()))
def test_a_faulty_estimator_never_gets_a_wrong_model_to_the_controllers(plant_case, ref, fault,
                                                                       monkeypatch):
    """Wrong = farther from the true plant (nu-gap) than the bank's smallest stability margin
    b_min (a controller with margin b on its model stabilises every plant within nu-gap b of
    it): no update may make the model wrong, nor a model already wrong (G0 on a drifted
    plant) more wrong.  First, what it matters for: every bank adapted to a model in use is
    stable on the true plant (on the known gaps, the next test)."""
    scenario, result = run_faulty(plant_case, ref, fault, monkeypatch)
    assert result.complete
    loops = true_loop_margins(scenario, result)
    if loops is None:  # nothing adopted: then the guard refused what the faulty estimator gave
        assert result.metrics["model_updates"] == 0 and result.metrics["rejected_estimates"] > 0
        # the guard, not the adaptation (which refuses a model it cannot use, garbage's
        # negative b0, when a guard lets it through): every rejection is one of the guard's
        assert sum(result.metrics["refusals"].values()) == result.metrics["rejected_estimates"]
        assert result.metrics["refusals"]["adaptation"] == 0
        assert result.metrics["first_adaptation_error"] is None
        assert result.metrics["first_estimator_error"] is None
    else:
        assert loops["worst_radius"] < 1.0, "an adapted loop unstable on the plant"
    assert worst_update(scenario, result) <= 1e-3, "an update got a model beyond the margin"


@pytest.mark.parametrize("fault,plant_case,ref", sorted(KNOWN_FAULT_GAPS))
def test_on_the_known_gaps_every_adapted_loop_stays_stable_on_the_true_plant(fault, plant_case,
                                                                             ref, monkeypatch):
    """Where an update does get a model beyond the margin (the strict expected failures
    above, which would hide a failing stability check), the banks adapted to the models in
    use are still stable on the true plant."""
    scenario, result = run_faulty(plant_case, ref, fault, monkeypatch)
    loops = true_loop_margins(scenario, result)
    assert result.complete and loops["updates"] > 0 and loops["worst_radius"] < 1.0


def test_without_the_guard_the_faulty_estimators_do_get_wrong_models_through(monkeypatch):
    scenario, result = run_faulty("study", "sine2", "gross_bias", monkeypatch, guarded=False)
    assert worst_update(scenario, result) > 0.02


def test_without_the_guard_the_redraws_jumps_get_wrong_models_through(monkeypatch):
    """The jumps fault is one the measure sees: unguarded, one of its +-30 % jumps takes the
    model in use beyond the margin (measured +0.020; most jumps stay within it)."""
    scenario, result = run_faulty("study", "square", "jumps", monkeypatch, guarded=False)
    assert result.metrics["model_updates"] >= 500
    assert worst_update(scenario, result) > 0.01


def test_the_faults_are_what_they_say():
    """Each fault of cosim.estimators.faults, held to the module docstring's definition: the
    guard's tests are only as strong as the faults are really faults."""
    truth = scaled(G0, b=1.2)

    def factors_of(models):
        return np.array([[m.b1 / truth.b1, m.b0 / truth.b0, m.a1 / truth.a1, m.a0 / truth.a0]
                         for m in models])

    for name, expected in (("bias", (1.3, 1.3, 1.0, 1.0)), ("gross_bias", (2.0, 2.0, 1.0, 1.0)),
                           ("pole_bias", (1.0, 1.0, 0.6, 1.6))):
        fault = make_fault(name, G0)
        np.testing.assert_allclose(factors_of([fault(truth, k) for k in (1, 2, 500)]),
                                   [expected] * 3, rtol=1e-12, err_msg=name)
    garbage = make_fault("garbage", G0)
    for k in (1, 7, 1000):
        model = garbage(truth, k)
        assert (model.b1, model.b0, model.a1, model.a0) == (k, -k, k, k)
    # noise: every coefficient times its own log-normal factor of 20 % std, drawn each sample
    noisy = make_fault("noise", G0)
    n = 4000
    logs = np.log(factors_of([noisy(truth, k) for k in range(1, n + 1)]))
    assert np.all(np.abs(logs.mean(axis=0)) < 4 * 0.2 / math.sqrt(n))
    np.testing.assert_allclose(logs.std(axis=0), 0.2, rtol=0.05)  # 4.5 sigma of the estimate
    assert np.all(np.abs(np.corrcoef(logs.T) - np.eye(4)) < 4 / math.sqrt(n))  # independent
    assert np.all(np.abs([np.corrcoef(logs[:-1, i], logs[1:, i])[0, 1] for i in range(4)])
                  < 4 / math.sqrt(n))  # drawn anew each sample
    # jumps: every 500 samples each coefficient scaled anew, uniformly in [0.7, 1.3], held
    jumps = make_fault("jumps", G0, seed=5)
    held = factors_of([jumps(truth, k) for k in range(1, 50 * 500 + 2)])
    assert np.all((held >= 0.7) & (held <= 1.3))
    segments = held[:-1].reshape(50, 500, 4)
    assert np.all(segments == segments[:, :1])
    draws = held[::500]  # the 51 draws, at k = 1, 501, ..., 25001
    assert not np.any(np.all(np.diff(draws, axis=0) == 0.0, axis=1))
    assert draws.min() < 0.72 and draws.max() > 1.28 and abs(draws.mean() - 1.0) < 0.05
    stale = make_fault("stale", G0)
    seen = [stale(scaled(G0, b=1.0 + k / 1e4), k) for k in range(1, 402)]
    assert seen[399] is G0 and seen[400].b1 == pytest.approx(G0.b1 * 1.0001)
    with pytest.raises(ArgumentValueError, match=r"make_fault\(name='drift'\): expected one of "
                                                 r"noise, bias, .*garbage"):
        make_fault("drift", G0)


def test_the_run_keeps_the_models_in_use_complex_poles_too():
    """``models_in_use`` carries every adopted model as coefficients (the measure reads it),
    where the p1, p2 columns cannot: on the complex-pole plant the oracle's models go complex
    and the columns are NaN there, while k and z still agree with the coefficients."""
    scenario = suite_scenario(load_suite(), "poles_complex", "sine2", "oracle", plant_kind="lti")
    result = runner.simulate(scenario)
    models = result.models_in_use
    assert models[0] == (0, G0) and len(models) == result.metrics["model_updates"] + 1
    ts = result.timeseries
    complex_ones = [(k, m) for k, m in models if m.a1**2 < 4 * m.a0]
    assert complex_ones, "no complex model adopted: the test shows nothing"
    for k, m in models:
        assert ts["k"][k] == m.b1 and ts["z_rad_s"][k] == pytest.approx(-m.b0 / m.b1)
        assert math.isnan(ts["p1_rad_s"][k]) == ((k, m) in complex_ones)
    assert update_margins(scenario, result)["updates"] == len(models) - 1


def test_true_loop_margins_close_the_adapted_bank_on_the_true_plant():
    """``true_loop_margins`` closes the bank adapted to each model in use on the true plant at
    the update.  The oracle's run on gain x1.5 / sine 2 Hz: every adapted loop stable.  One
    update to the true plant itself: its b is the exact model's (computed here from
    ``adapt_pi`` and ``pi_stability_margin``), and the shortfall is the smaller reference less
    it.  One update to a model with b1 / 200 (kp x 200): the sampled loop on the true plant is
    unstable (radius > 1.5), while the continuous-time b, a PI on a plant of relative degree
    one, stays above 0: the radius is what says it."""
    scenario = suite_scenario(load_suite(), "gain_x1.5", "sine2", "oracle", plant_kind="lti")
    result = runner.simulate(scenario)
    loops = true_loop_margins(scenario, result)
    assert loops["updates"] == len(result.models_in_use) - 1 > 0
    assert loops["worst_b"] > 0.05 and loops["worst_radius"] < 1.0
    k = result.models_in_use[1][0]
    truth = true_model_at(scenario, result.timeseries, k)
    exact_b = min(pi_stability_margin(truth, *adapt_pi(p, q, G0, truth)) for p, q in zip(KP, KI))
    published_b = min(pi_stability_margin(truth, p, q) for p, q in zip(KP, KI))
    assert exact_b != pytest.approx(published_b, abs=1e-3), "the two references agree here"
    exact = true_loop_margins(scenario, replace(result, models_in_use=((0, G0), (k, truth))))
    assert exact["worst_b"] == pytest.approx(exact_b, rel=1e-6)
    assert exact["exact_b"] == pytest.approx(exact_b, rel=1e-6)
    assert exact["published_b"] == pytest.approx(published_b, rel=1e-6)
    assert exact["worst_shortfall"] == pytest.approx(min(exact_b, published_b) - exact_b, abs=1e-9)
    low_b1 = PlantModel("low b1", truth.b1 * 0.005, truth.b0, truth.a1, truth.a0)
    wrong = true_loop_margins(scenario, replace(result, models_in_use=((0, G0), (k, low_b1))))
    assert wrong["worst_radius"] > 1.5  # kp x200: the sampled loop is unstable
    assert 0.0 < wrong["worst_b"] < exact_b  # the continuous-time loop is not: b misses it
    assert wrong["worst_shortfall"] == pytest.approx(min(exact_b, published_b)
                                                     - wrong["worst_b"], rel=1e-6)
    assert true_loop_margins(scenario, replace(result, models_in_use=((0, G0),))) is None


def worst_update(scenario, result):
    """Largest ``nugap(after, truth) - max(b_min, nugap(before, truth))`` over the updates."""
    return update_margins(scenario, result)["worst"]


def _run_study_lti(name: str):
    """``(scenario, result)`` of the shipped scenario ``name`` on the in-process plant."""
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / f"{name}.toml"), {"plant.kind": "lti"})
    return scenario, runner.simulate(scenario)


@pytest.fixture(scope="session")
def study_run_lti():
    """:func:`_run_study_lti`, each scenario run once per test session for the tests that read
    it (they only read it).  The cache lives in the session, not the module, so that a forked
    mutant run never sees a result of the unmutated code; in mutmut's stats run every test runs
    its own, so that each is selected for the mutants it reaches (see ``shipped_export`` in
    conftest.py)."""
    if in_mutmut_stats_run():
        return _run_study_lti
    return functools.lru_cache(maxsize=None)(_run_study_lti)


def _largest_b1_error_over_updates(scenario, result) -> float:
    """Largest ``|log(b1 / true b1)|`` of the model in use at the updates of ``result``."""
    ts = result.timeseries
    updates = [(k, m) for k, m in result.models_in_use[1:] if k < ts["t_s"].shape[0]]
    assert updates, "no update to measure"
    return max(abs(math.log(m.b1 / true_model_at(scenario, ts, k).b1)) for k, m in updates)


@pytest.mark.parametrize("name", ["ramp20_me_cs", "ramp50_me_cs"])
def test_on_the_studys_ramps_the_guard_keeps_b1_which_alone_sets_kp(name, study_run_lti):
    """A ramp leaves b1 (the high-frequency gain, which alone sets kp in the adaptation) almost
    unseen, and the estimate wanders in it.  The guard keeps the model in use's b1 within 15 %
    of the true plant's at every update (measured 6.1 % and 3.4 %).  A guard that adopts whole
    estimates fitting the window adopted b1 up to +74 % off on the ramp 20 um/s
    (docs/estimators.md, the variants table)."""
    scenario, result = study_run_lti(name)
    assert result.complete and result.metrics["model_updates"] > 0
    assert _largest_b1_error_over_updates(scenario, result) <= math.log(1.15)


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="known gap, docs/estimators.md: on a ramp the default "
                   "estimator walks the model in use along what the ramp does not inform, and "
                   "the guard's projected steps follow it beyond the bank's margin")
def test_the_default_estimator_gets_no_model_beyond_the_margin_on_the_studys_ramp(study_run_lti):
    """The faulty-estimator measure applied to the default estimator itself on the study's
    ramp 20 um/s: measured, at 3.53 s the model in use is at nu-gap 0.178 from the true plant
    (b0 and a0 x0.58, a1 x0.67, b1 x0.94: the DC gain kept), beyond the bank's margin 0.157.
    Strict: the day the guard holds this, the test fails until the marker and the docs go."""
    scenario, result = study_run_lti("ramp20_me_cs")
    assert result.complete
    assert worst_update(scenario, result) <= 1e-3, "an update got a model beyond the margin"


@pytest.mark.parametrize("fault", ["bias", "pole_bias", "garbage"])
def test_a_faulty_estimator_on_the_nominal_plant_changes_nothing_that_matters(fault, monkeypatch):
    """On the study's plants the truth is G0 within 3 %: a biased estimator must leave the loop
    as C.S. leaves it (its first edge's overshoot within 1 point)."""
    scenario, result = run_faulty("study", "square", fault, monkeypatch)
    cs = runner.simulate(suite_scenario(load_suite(), "study", "square", "cs", plant_kind="lti"))
    assert abs(result.metrics["overshoot_pct"] - cs.metrics["overshoot_pct"]) < 1.0
    # and it is the guard that kept it so: every rejection is one of the guard's, and nothing
    # it let through failed in the adaptation (garbage's negative b0, let through, is refused
    # by the adaptation instead, and the loop is the same: the overshoot alone cannot tell a
    # guard that accepts anything)
    assert sum(result.metrics["refusals"].values()) == result.metrics["rejected_estimates"]
    assert result.metrics["refusals"]["adaptation"] == 0
    assert result.metrics["first_adaptation_error"] is None
    assert result.metrics["first_estimator_error"] is None


# ----------------------------------------------------------------------------------------------
# The suite


def test_the_suite_builds_every_cell_and_judges_cases():
    suite = load_suite()
    assert {"square", "ramp20", "ramp50", "sine2", "sine5"} <= set(suite.references)
    assert len(suite.plants) >= 10
    s = suite_scenario(suite, "poles_complex", "sine2", "oracle")
    assert s.estimation.estimator == "oracle" and s.precompensator.enabled
    assert s.plant.a1_scale == 0.6
    verdict = case_verdict(cs=10.0, me=3.0, oracle=2.0)
    assert verdict["recovery_met"] and verdict["recovered"] == pytest.approx(7 / 8)
    assert case_verdict(cs=1.0, me=1.05, oracle=0.99)["worse_met"] is False


@pytest.mark.parametrize("score_from_s, says", [
    ("6.0", "expected a time from 0 s to the run's last sample, 5.999 s (duration_s = 6 s)"),
    ("5.9999", "expected a time from 0 s to the run's last sample"),
    ("nan", "expected a finite number of seconds"),
    ("-1.0", "expected a time from 0 s"),
    ("5.0", "the square has no rising edge from then to duration_s = 6 s"),
])
def test_a_scored_span_with_nothing_to_score_is_refused_naming_the_key(score_from_s, says,
                                                                       tmp_path, capsys):
    """Refused when the suite file is read (it used to end in a traceback after the runs)."""
    from cosim.cli import main

    text = load_suite().path.read_text()
    head = text[: text.index("# The plants.")]
    square = head.index("[references.square]")
    changed = (head[:square] + head[square:].replace("score_from_s = 4.5",
                                                     f"score_from_s = {score_from_s}", 1))
    assert changed != head
    suite = tmp_path / "suite.toml"
    suite.write_text(changed + '[plants.study]\n')
    assert main(["report", "--suite", "drift", "--suite-file", str(suite),
                 "--out", str(tmp_path / "drift")]) == 2
    err = capsys.readouterr().err
    assert f"references.square.score_from_s = {float(score_from_s)!r}: {says}" in err
    assert "Traceback" not in err and not (tmp_path / "drift").exists()


@pytest.mark.parametrize("edit, says", [
    (lambda head: head + "[plants]\nstudy = 0.5\n",
     "plants.study = 0.5: expected a table of [plant] keys"),
    (lambda head: head.replace('plant = { kind = "fmu", switch_period_s = 0.0 }',
                               'plant = "fmu"', 1) + "[plants.study]\n",
     "base.plant = 'fmu': expected a table of [plant] keys"),
    # a typo in [base]'s plant was blamed on the first cell, "plants.study x references.square"
    (lambda head: head.replace('switch_period_s = 0.0 }', 'swich_period_s = 0.0 }', 1)
     + "[plants.study]\n",
     "suite.toml: base.plant: unknown key(s) ['swich_period_s'] (expected keys of a scenario's "
     "[plant] table: "),
    (lambda head: head + "[plants.study]\nswitch_period_s = 0.5\n[plants.mine]\nb1_scael = 2\n",
     "suite.toml: plants.mine: unknown key(s) ['b1_scael']"),
], ids=["plant_not_a_table", "base_section_not_a_table", "base_plant_typo", "plant_typo"])
def test_a_malformed_suite_file_is_refused_naming_the_key(edit, says, tmp_path, capsys):
    from cosim.cli import main

    text = load_suite().path.read_text()
    head = text[: text.index("# The plants.")]
    suite = tmp_path / "suite.toml"
    suite.write_text(edit(head))
    assert main(["report", "--suite", "drift", "--suite-file", str(suite),
                 "--out", str(tmp_path / "drift")]) == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err and not (tmp_path / "drift").exists()


def test_report_suite_drift_writes_estimation_json(tmp_path, monkeypatch):
    """Into drift/ by default, so that it does not replace the study's report/."""
    from cosim.cli import main

    suite = tmp_path / "suite.toml"
    text = (load_suite().path).read_text()
    head = text[: text.index("# The plants.")]
    suite.write_text(head.replace('kind = "fmu"', 'kind = "lti"')
                     .replace("duration_s = 6.0", "duration_s = 5.0")
                     + '[plants."gain_x1.5"]\nb1_scale = 1.5\nb0_scale = 1.5\n')
    out = tmp_path / "drift"
    monkeypatch.chdir(tmp_path)
    assert main(["report", "--suite", "drift", "--suite-file", str(suite)]) == 0
    assert not (tmp_path / "report").exists()
    import json

    doc = json.loads((out / "estimation.json").read_text())
    case = doc["cases"]["gain_x1.5/sine2"]
    assert case["me"]["model_updates"] > 0 and case["recovery_met"]
    assert len(doc["cases"]["gain_x1.5/square"]["cs"]["overshoot_per_edge_pct"]) == 2  # edges at 1.5 and 4.5 s
    assert (out / "estimation.png").stat().st_size > 0


def test_the_suite_figure_keeps_its_labels_inside_the_picture(tmp_path, monkeypatch):
    """estimation.png of the whole suite (11 plants x 5 references): the y label, the title and
    the legend are drawn whole; the label on one line ran past the figure's top and bottom."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from cosim.drift import plot_suite

    drawn = []
    save = Figure.savefig

    def keep(figure, *args, **kwargs):
        save(figure, *args, **kwargs)
        drawn.append(figure)

    monkeypatch.setattr(Figure, "savefig", keep)
    plants = ["study", "gain_x0.6", "gain_x1.5", "poles_apart", "poles_complex", "poles_slow",
              "gain_drift", "hysteresis", "noise_2nm", "redraw_up30", "redraw_down30"]
    cases = {f"{p}/{r}": {"cs": {"figure": 1.0}, "me": {"figure": 0.5}, "oracle": {"figure": 0.4}}
             for p in plants for r in ("square", "ramp20", "ramp50", "sine2", "sine5")}
    plot_suite({"cases": cases, "estimator": "default"}, tmp_path / "estimation.png")
    (figure,) = drawn
    canvas = FigureCanvasAgg(figure)
    canvas.draw()
    renderer = canvas.get_renderer()
    (ax,) = figure.axes
    texts = [ax.yaxis.label, ax.title, *ax.get_legend().get_texts()]
    for text in texts:
        box = text.get_window_extent(renderer)
        assert (box.x0 >= 0 and box.y0 >= 0 and box.x1 <= figure.bbox.width
                and box.y1 <= figure.bbox.height), (text.get_text(), box.bounds)


def test_jury_agrees_with_the_roots_on_random_banks():
    from cosim.estimators.guard import bank_within_radius

    rng = np.random.default_rng(0)
    for _ in range(500):
        f = np.exp(rng.normal(0, 1.0, 4))
        model = PlantModel("x", G0.b1 * f[0], G0.b0 * f[1], G0.a1 * f[2], G0.a0 * f[3])
        kp = [k * math.exp(rng.normal(0, 1)) for k in KP]
        ki = [k * math.exp(rng.normal(0, 1.5)) for k in KI]
        for radius in (0.99, 1.0):
            assert bank_within_radius(model, kp, ki, T, radius) == (
                bank_pole_radius(model, kp, ki, T) < radius)


def test_the_scalar_coefficients_equal_the_vectorised_ones():
    for model in (G0, COMPLEX, scaled(G0, a1=1.4, a0=0.6)):
        x = kf.log_coefficients(model)
        np.testing.assert_allclose(kf.equation_error_coefficients_one(x, T),
                                   kf.equation_error_coefficients(x, T), rtol=1e-13, atol=1e-16)


# ----------------------------------------------------------------------------------------------
# Evidence on the newest rows after a plant change


def switched_plant_samples(before, after, switch_at, steps, seed=0):
    """(y, v) of a ZOH plant that changes from ``before`` to ``after`` at ``switch_at`` (the
    ARX recursion carries on with the new coefficients), driven by a sine plus noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * T
    v = 1.0 + 0.8 * np.sin(2 * math.pi * 3 * t) + 0.1 * rng.standard_normal(steps)
    y = np.zeros(steps)
    for k in range(2, steps):
        a1d, a2d, b1d, b2d = discrete_arx(before if k < switch_at else after, T)
        y[k] = -a1d * y[k - 1] - a2d * y[k - 2] + b1d * v[k - 1] + b2d * v[k - 2]
    return y, v


def samples_to_adopt(settings, before, after, switch_at=600, steps=900):
    """Samples after the change until the guard (model in use: ``before``, exact) first accepts
    ``after`` offered every 10 samples, or None."""
    guard = ModelGuard(G0, KP, KI, T, settings)
    guard.last_good = before
    y, v = switched_plant_samples(before, after, switch_at, steps)
    for k in range(1, steps):
        guard.observe(float(y[k]), float(v[k - 1]))
        if k > switch_at and k % 10 == 0 and guard.accept(after) is not None:
            return k - switch_at
    return None


def test_a_plant_change_is_adopted_on_the_newest_rows_not_after_half_the_window():
    """Two identified plants 3 % apart: the whole 200-row window, old and new data, confirms
    the new plant only once half of it is new; its newest quarter confirms it within ~50."""
    before, after = PLANTS.identified[1], PLANTS.identified[5]
    fast = samples_to_adopt(GuardSettings(), before, after)
    whole_window_only = samples_to_adopt(GuardSettings(recent_halvings=0), before, after)
    assert fast is not None and fast <= 60
    assert whole_window_only is not None and whole_window_only >= 90


def test_the_newest_rows_are_no_back_door_on_a_plant_that_has_not_changed():
    """Constant plant, models in use and candidates up to 10 % off: the newest rows fit a model
    in use as the older rows do, so the shorter windows never change a verdict (every check
    equals the whole-window-only one), refusals included."""
    rng = np.random.default_rng(21)
    truth = PLANTS.identified[3]
    y, v = switched_plant_samples(truth, truth, 0, 600)
    guards = [ModelGuard(G0, KP, KI, T, GuardSettings(recent_halvings=h)) for h in (2, 0)]
    for guard in guards:
        for k in range(1, 600):
            guard.observe(float(y[k]), float(v[k - 1]))
    reasons = []
    for _ in range(40):
        in_use, candidate = (PlantModel("m", *(np.array([truth.b1, truth.b0, truth.a1, truth.a0])
                                               * np.exp(rng.uniform(-0.1, 0.1, 4))))
                             for _ in range(2))
        verdicts = []
        for guard in guards:
            guard.last_good = in_use
            verdicts.append(guard.check(candidate))
        (model, reason), (model0, reason0) = verdicts
        assert reason == reason0 and (model is None) == (model0 is None)
        if model is not None:
            assert kf.log_coefficients(model) == pytest.approx(kf.log_coefficients(model0), abs=0)
        reasons.append(reason)
    assert "data" in reasons and "" in reasons  # both outcomes occur


def test_the_precompensated_sine_keeps_within_one_percent_of_cs_on_a_redraw_seed():
    """Issue 14's target on the seed that missed it most (7, 2 Hz; 3.3 % when the whole window
    had to confirm each redraw): M.E. + C.S. + Cpre steady RMSE <= 1 % of C.S.'s."""
    base = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_cs.toml"),
                          {"plant.kind": "lti", "plant.switch_seed": 7, "outputs.plot": False})
    cs = runner.simulate(base).metrics["rmse_steady_um"]
    me = runner.simulate(with_overrides(base, {"precompensator.enabled": True,
                                               "estimation.enabled": True}))
    assert me.metrics["rmse_steady_um"] <= 0.01 * cs


def test_the_physical_guards_optional_nugap_bound_holds_at_the_candidates_own_gap():
    """``max_nugap`` on the physical guard: the candidate it would accept passes a bound just
    above its nu-gap to G0 (computed here by the exact routine) and is refused, as "nugap",
    just below; the accepted model is the one the guard without the bound accepts."""
    truth = scaled(G0, b=1.05)
    free = guard_with_data(truth, GuardSettings())
    candidate = free.accept(truth)
    assert candidate is not None and free.accepted_count == 1
    gap = float(nugap(candidate.tf(), G0.tf()))
    assert gap > 0.01
    above = guard_with_data(truth, GuardSettings(max_nugap=gap * 1.001))
    bounded = above.accept(truth)
    assert bounded is not None
    np.testing.assert_allclose([bounded.b1, bounded.b0, bounded.a1, bounded.a0],
                               [candidate.b1, candidate.b0, candidate.a1, candidate.a0],
                               rtol=1e-12)
    below = guard_with_data(truth, GuardSettings(max_nugap=gap * 0.999))
    assert below.accept(truth) is None
    assert below.refusals["nugap"] == 1 and below.rejected_count == 1


def test_the_guard_counts_what_it_accepts_and_what_it_passes_on():
    truth = scaled(G0, b=1.05)
    guard = guard_with_data(truth, GuardSettings())
    accepted = guard.accept(truth)
    assert accepted is not None and accepted.name == truth.name
    assert guard.accepted_count == 1 and guard.rejected_count == 0
    assert guard.check(accepted) == (accepted, "")  # no change worth an update: no reason
    assert guard.accept(accepted) is None  # nothing new: neither an update nor a refusal
    assert guard.accepted_count == 1 and guard.rejected_count == 0
    guard.refuse_after_accept()  # the adaptation could not use it
    assert guard.refusals["adaptation"] == 1 and guard.rejected_count == 1


def test_a_candidate_whose_bank_is_unstable_on_the_model_in_use_is_refused_as_bank():
    slow = PlantModel("slow", G0.b1, G0.b0, G0.a1, G0.a0 * 0.3)
    guard = guard_with_data(slow, GuardSettings(envelope_factor=4.0, step_max_log=2.0))
    assert guard.check(slow) == (None, "bank")


def test_a_rising_edge_past_the_last_sample_is_not_scored():
    """duration_s = 0.2504 s at T = 1 ms holds samples to 0.249 s: the edge at 0.25 s has none,
    so the figures list only the edge the run reaches (it used to raise on an empty window)."""
    from cosim.drift import case_scores
    from cosim.loop.scenario import parse_scenario

    scenario = parse_scenario({
        "name": "late_edge", "duration_s": 0.2504,
        "reference": {"kind": "square", "period_s": 0.2, "first_rise_s": 0.05},
        "plant": {"kind": "lti", "switch_period_s": 0.0}}, "late_edge.toml")
    result = runner.simulate(scenario)
    assert result.timeseries["t_s"][-1] == pytest.approx(0.249)
    scores = case_scores(result, 0.0)
    assert len(scores["overshoot_per_edge_pct"]) == 1
    assert scores["overshoot_steady_pct"] == scores["overshoot_per_edge_pct"][0] > 0.0
