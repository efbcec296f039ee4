"""The master: FMU == in-process plant, coupling orders, estimator faults, divergence."""

import numpy as np
import pytest

from cosim.plant.interface import PlantConfig
from cosim.loop.controllers import FixedPI, PIBank
from cosim.estimators.guard import EstimateGuard
from cosim.loop.master import run_master
from cosim.plant.lti import LtiPlant
from cosim.plant.data import PlantModel, load_plant_set
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.paths import SCENARIOS_DIR
from cosim.loop.runner import simulate
from cosim.loop.signals import Sine, Square
from cosim.loop.supervisor import Supervisor

KP = [0.0715, 0.0407, 0.0232]
KI = [24.2909, 7.2924, 2.9655]
T = 1e-3
PLANTS = load_plant_set()


def _config(**kw):
    return PlantConfig(plants=PLANTS.identified, switch_period_s=0.5, switch_seed=3, **kw)


def _reference(steps, lookahead=20):
    return Square().samples(np.arange(steps + lookahead) * T)


@pytest.mark.slow
def test_master_with_the_fmu_plant_equals_the_lti_plant():
    base = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"),
                          {"duration_s": 2.5, "plant.noise_std_um": 0.002})
    fmu = simulate(base)
    lti = simulate(with_overrides(base, {"plant.kind": "lti"}))
    assert fmu.complete and lti.complete
    for key in ("y_um", "y_true_um", "v_volt"):
        np.testing.assert_allclose(fmu.timeseries[key], lti.timeseries[key], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fmu.timeseries["controller"], lti.timeseries["controller"])
    np.testing.assert_array_equal(fmu.timeseries["plant_index"], lti.timeseries["plant_index"])


@pytest.mark.parametrize("coupling, lag", [("direct", 0), ("delayed", 1)])
def test_coupling_orders_against_a_hand_written_loop(coupling, lag):
    steps = 2500
    r = _reference(steps, 0)
    rec = run_master(LtiPlant(_config()), FixedPI(KP, KI, 0, T), r, sample_time_s=T,
                     steps=steps, model=PLANTS.nominal, coupling=coupling)
    plant, bank = LtiPlant(_config()), PIBank(KP, KI, T)
    queue = [0.0] * lag
    y = []
    for k in range(steps):
        y.append(plant.read().y_um)
        queue.append(bank.step(0, r[k] - y[-1]))
        plant.step(queue.pop(0), T)
    np.testing.assert_array_equal(rec.y_um, y)
    assert rec.complete and rec.steps_done == steps


class _FlakyEstimator:
    """Returns a plausible model, then raises from sample 200 on, then an unstable model."""

    def __init__(self):
        self.k = 0
        self.good = PlantModel("G_est", 149.4, 3.3e5, 524.5, 4.5e4)

    def update(self, y_um, v_volt):
        self.k += 1
        if self.k < 200:
            return self.good
        if self.k < 400:
            raise RuntimeError("estimator broke")
        return PlantModel("bad", 149.0, 3.2e5, -10.0, 4.5e4)

    def reset(self):
        self.k = 0


def test_estimator_faults_keep_the_last_good_model_and_are_counted():
    steps = 1000
    sup = Supervisor(KP, KI, T, PLANTS.nominal)
    guard = EstimateGuard(PLANTS.nominal, 0.3)
    rec = run_master(LtiPlant(_config()), sup, _reference(steps), sample_time_s=T, steps=steps,
                     model=PLANTS.nominal, estimator=_FlakyEstimator(), guard=guard,
                     update_period_samples=10)
    assert rec.complete and rec.steps_done == steps
    assert rec.estimator_failures == 200
    assert "estimator broke" in rec.first_estimator_error
    assert rec.rejected_estimates == guard.rejected_count == 60  # samples 400..999, every 10th
    assert sup.model.name == "G_est" and rec.model_updates == 19  # k = 10, 20, ..., 190
    # the recorded predictor model is the good estimate from its first update on
    p1, p2, z, k = PLANTS.nominal.poles_zero_gain()
    assert rec.model_columns[0, 3] == k
    np.testing.assert_allclose(rec.model_columns[-1, :4], sup.model.poles_zero_gain())
    assert tuple(rec.model_columns[-1, 4:]) == (sup.model.a1, sup.model.a0)


def test_a_diverged_runs_last_row_names_the_pi_in_use():
    """The row a divergence stops at (its y read, no command computed) carries the PI in use,
    not controller 0: a fixed medium PI that diverges makes no switch."""
    steps = 3000
    unstable = FixedPI([0, -0.5, 0], [0, -50.0, 0], 1, T)  # the medium one, positive feedback
    rec = run_master(LtiPlant(_config()), unstable, _reference(steps, 0), sample_time_s=T,
                     steps=steps, model=PLANTS.nominal, divergence_limit_um=200.0)
    assert not rec.complete and rec.steps_done < steps
    assert np.all(rec.controller == 1)


def test_diverging_run_stops_and_keeps_its_data():
    steps = 3000
    unstable = FixedPI([-0.5, 0, 0], [-50.0, 0, 0], 0, T)  # positive feedback
    rec = run_master(LtiPlant(_config()), unstable, _reference(steps, 0), sample_time_s=T,
                     steps=steps, model=PLANTS.nominal, divergence_limit_um=200.0)
    assert not rec.complete and "diverged" in rec.message
    assert 1500 < rec.steps_done < steps and rec.y_um.shape == (rec.steps_done,)
    assert abs(rec.y_um[-1]) > 200.0 and np.all(np.abs(rec.y_um[:-1]) <= 200.0)


class _RecordingEstimator:
    """Keeps every (y, v) it is fed; never has an estimate."""

    def __init__(self):
        self.rows = []

    def update(self, y_um, v_volt):
        self.rows.append((y_um, v_volt))
        return None

    def reset(self):
        self.rows = []


class _RecordingGuard:
    """Keeps every (y, v) it observes; refuses nothing (it is never asked)."""

    rejected_count = 0

    def __init__(self):
        self.rows = []

    def observe(self, y_um, v_volt):
        self.rows.append((y_um, v_volt))

    def accept(self, model):
        return model


@pytest.mark.parametrize("coupling", ["direct", "delayed"])
def test_the_estimator_and_the_guard_get_the_voltage_applied_over_the_last_step(coupling):
    """(y(k), v(k-1)) with v(k-1) the voltage the plant got over [t_k-1, t_k] (the recorded
    v_volt, 0 at k = 0): under the delayed coupling that is the command of k - 2, not the one
    of k - 1 the plant gets next."""
    steps = 60
    estimator, guard = _RecordingEstimator(), _RecordingGuard()
    r = Sine().samples(np.arange(steps) * T)
    rec = run_master(LtiPlant(_config()), FixedPI(KP, KI, 0, T), r, sample_time_s=T,
                     steps=steps, model=PLANTS.nominal, estimator=estimator, guard=guard,
                     coupling=coupling)
    assert rec.complete
    expected = list(zip(rec.y_um.tolist(), [0.0] + rec.v_volt[:-1].tolist()))
    assert estimator.rows == expected
    assert guard.rows == expected
    assert len(set(rec.v_volt[1:].tolist())) > 10  # the voltages differ from sample to sample


class _ConstantPlant:
    """Reads a fixed y (= y_true) whatever it is given."""

    def __init__(self, y_um):
        self.y_um = y_um

    def read_values(self):
        return self.y_um, self.y_um, 1

    def step(self, v_volt, dt_s):
        pass


@pytest.mark.parametrize("y_um", [200.0, -200.0])
def test_a_reading_exactly_at_the_divergence_limit_is_not_a_divergence(y_um):
    """The run stops when |y| exceeds the limit: at the limit it goes on; a hair beyond, it
    stops at the first sample."""
    steps = 20
    rec = run_master(_ConstantPlant(y_um), FixedPI(KP, KI, 0, T), _reference(steps, 0),
                     sample_time_s=T, steps=steps, model=PLANTS.nominal,
                     divergence_limit_um=200.0)
    assert rec.complete and rec.steps_done == steps
    beyond = np.nextafter(y_um, 2.0 * y_um)
    rec = run_master(_ConstantPlant(beyond), FixedPI(KP, KI, 0, T), _reference(steps, 0),
                     sample_time_s=T, steps=steps, model=PLANTS.nominal,
                     divergence_limit_um=200.0)
    assert not rec.complete and rec.steps_done == 1


def test_a_diverged_runs_last_row_has_a_reference_but_no_filtered_reference():
    """The row a divergence stops at has its y and r, but no command was computed there: its
    r_filtered stays NaN (every earlier row's is r, no pre-compensator)."""
    steps = 3000
    unstable = FixedPI([-0.5, 0, 0], [-50.0, 0, 0], 0, T)  # positive feedback
    r = _reference(steps, 0)
    rec = run_master(LtiPlant(_config()), unstable, r, sample_time_s=T, steps=steps,
                     model=PLANTS.nominal, divergence_limit_um=200.0)
    n = rec.steps_done
    assert not rec.complete and 1 < n < steps
    np.testing.assert_array_equal(rec.r_um, r[:n])
    np.testing.assert_array_equal(rec.r_filtered_um[:-1], r[:n - 1])
    assert np.isnan(rec.r_filtered_um[-1])


class _Unadaptable:
    """Returns, every sample, a stable model with its zero in the right half plane
    (b0 < 0): the adaptation C G0 / G_est refuses it."""

    v_lag_samples = 1

    def update(self, y_um, v_volt):
        return PlantModel("rhp_zero", 149.0, -3.2e5, 521.3, 4.5e4)

    def reset(self):
        pass


class _EveryOtherGuard:
    """Accepts its 1st, 3rd, 5th ... estimate and refuses the others (counted)."""

    def __init__(self):
        self.calls = 0
        self.rejected_count = 0

    def accept(self, model):
        self.calls += 1
        if self.calls % 2:
            return model
        self.rejected_count += 1
        return None


def test_refusals_count_the_guards_and_the_adaptations_alike():
    """rejected_estimates = the guard's refusals + the accepted estimates the adaptation could
    not use (the model in use is kept through both)."""
    from cosim.design.adaptation import adapt_pi

    steps = 200
    sup = Supervisor(KP, KI, T, PLANTS.nominal, adapt=adapt_pi)
    guard = _EveryOtherGuard()
    rec = run_master(LtiPlant(_config()), sup, _reference(steps), sample_time_s=T, steps=steps,
                     model=PLANTS.nominal, estimator=_Unadaptable(), guard=guard,
                     update_period_samples=10)
    assert rec.complete and guard.calls == 19  # k = 10, 20, ..., 190
    assert guard.rejected_count == 9 and rec.model_updates == 0
    assert rec.rejected_estimates == 19  # 9 refused by the guard, 10 by the adaptation
    # the adaptation's failure is not the estimator's: the first is kept apart, with its time
    assert rec.first_adaptation_error.startswith("t = 0.01 s: adaptation to")
    assert rec.first_estimator_error == "" and rec.estimator_failures == 0
    assert sup.model is PLANTS.nominal


class _UnadaptableThenBroken(_Unadaptable):
    """An estimate the adaptation refuses up to sample 50, then a raise at every sample."""

    def __init__(self):
        self.k = 0

    def update(self, y_um, v_volt):
        self.k += 1
        if self.k > 50:
            raise RuntimeError("estimator broke")
        return super().update(y_um, v_volt)


def test_the_estimators_first_error_is_its_own_not_the_adaptations():
    """A run whose adaptation fails (t = 0.01 s) before its estimator raises (t = 0.05 s):
    first_estimator_error names the raise, which the run's note quotes as the estimator's,
    and first_adaptation_error the adaptation's failure, each with its time."""
    from cosim.design.adaptation import adapt_pi

    steps = 100
    sup = Supervisor(KP, KI, T, PLANTS.nominal, adapt=adapt_pi)
    rec = run_master(LtiPlant(_config()), sup, _reference(steps), sample_time_s=T, steps=steps,
                     model=PLANTS.nominal, estimator=_UnadaptableThenBroken(),
                     guard=_EveryOtherGuard(), update_period_samples=10)
    assert rec.complete and rec.estimator_failures == steps - 50
    assert rec.first_estimator_error == "t = 0.05 s: RuntimeError: estimator broke"
    assert rec.first_adaptation_error.startswith("t = 0.01 s: adaptation to PlantModel(")
    assert "left half plane" in rec.first_adaptation_error


def model_guard_passing_all():
    """The default guard's bookkeeping (accept, refusals, the model in use) with its tests
    replaced by "every estimate passes": what reaches the adaptation is up to the test."""
    from cosim.estimators.guard import ModelGuard

    guard = ModelGuard(PLANTS.nominal, KP, KI, T)
    guard.check = lambda model: (model, "")
    return guard


def _refusing_adapt(kp, ki, nominal, model):
    raise ValueError(f"{model.name}: no PI for it")


def test_a_model_the_adaptation_refuses_is_not_the_guards_model_in_use():
    """The default guard accepts an estimate, and the controllers' adaptation cannot use it:
    the controllers keep G0, and so must the guard (the next estimate is judged against the
    model the controllers use), the refusal counted once, as the guard's adaptation."""
    from cosim.estimators.guard import log_coefficients

    steps = 100
    guard = model_guard_passing_all()
    sup = Supervisor(KP, KI, T, PLANTS.nominal, adapt=_refusing_adapt)
    estimator = _FlakyEstimator()  # G_est up to sample 200: a model in every way acceptable
    rec = run_master(LtiPlant(_config()), sup, _reference(steps), sample_time_s=T, steps=steps,
                     model=PLANTS.nominal, estimator=estimator, guard=guard,
                     update_period_samples=10)
    hand_ons = 9  # k = 10, 20, ..., 90
    assert rec.complete and rec.model_updates == 0 and sup.model is PLANTS.nominal
    assert guard.last_good is PLANTS.nominal and guard.accepted_count == 0
    np.testing.assert_array_equal(guard._model_in_use()[0], log_coefficients(PLANTS.nominal))
    assert guard.refusals["adaptation"] == hand_ons == guard.rejected_count
    assert rec.rejected_estimates == hand_ons  # once each, not by both the guard and the master
    assert rec.first_adaptation_error.startswith("t = 0.01 s: adaptation to PlantModel(")


def _refusing_cpre_set_up():
    """A passing guard, a supervisor adapting its PIs on G0, and a Cpre bank whose design
    refuses the estimate G_est (and takes G0); with G0's prediction to compare."""
    from cosim.design.adaptation import adapt_pi
    from cosim.loop.controllers import PrecompensatorBank, PrecompensatorDesign

    def design(model, kp, ki):
        if model.name == "G_est":
            raise ValueError("no pre-compensator with a real zero exists (k = 0)")
        return [PrecompensatorDesign(k=1.2, b_rad_s=100.0, a_rad_s=1e4)] * len(kp)

    sup = Supervisor(KP, KI, T, PLANTS.nominal, adapt=adapt_pi)
    cpre = PrecompensatorBank(design, 2.0, T, sup.lookahead_samples)
    cpre.set_model(PLANTS.nominal, *sup.gains)
    return model_guard_passing_all(), sup, cpre, sup._prediction.copy()


def _assert_undone_to_g0(rec, guard, sup, prediction_g0):
    """Nine hand-ons refused by Cpre's design, each undone: nothing adopted, the guard and the
    PIs (G0's gains exactly: adapt_pi to G0 itself gives them) and the predictor on G0."""
    assert rec.complete and rec.model_updates == 0 and rec.rejected_estimates == 9
    assert guard.last_good is PLANTS.nominal and guard.refusals["adaptation"] == 9
    assert sup.model is PLANTS.nominal
    kp, ki = sup.gains
    assert list(kp) == KP and list(ki) == KI
    np.testing.assert_array_equal(sup._prediction, prediction_g0)
    assert "no pre-compensator" in rec.first_adaptation_error


def test_a_model_cpre_cannot_be_designed_for_leaves_the_pis_on_the_model_in_use():
    """The PIs adapt to the accepted estimate, then Cpre's design refuses it: the hand-on is
    undone whole, the PIs back on G0's gains and predictor (not adapted to a model the record
    says was refused), the guard's model in use G0 again."""
    guard, sup, cpre, prediction_g0 = _refusing_cpre_set_up()
    rec = run_master(LtiPlant(_config()), sup, _reference(100), sample_time_s=T, steps=100,
                     model=PLANTS.nominal, estimator=_FlakyEstimator(), guard=guard,
                     prefilter=cpre, update_period_samples=10)
    _assert_undone_to_g0(rec, guard, sup, prediction_g0)


class _CompleteRowsEstimator(_FlakyEstimator):
    """:class:`_FlakyEstimator` fed complete rows (one sample ahead, under delay compensation)."""

    v_lag_samples = 0


def test_a_model_cpre_cannot_be_designed_for_is_undone_under_delay_compensation_too():
    """The same under delay compensation, where the compensator runs Cpre itself (its own
    set_model adapts the PIs, then redesigns Cpre): Cpre's design refuses the estimate, and
    the PIs and the predictor are back on G0 as the guard is."""
    from cosim.loop.compensation import DelayCompensator

    guard, sup, cpre, prediction_g0 = _refusing_cpre_set_up()
    compensator = DelayCompensator(sup, T, cpre)
    rec = run_master(LtiPlant(_config()), compensator, _reference(100, 21), sample_time_s=T,
                     steps=100, model=PLANTS.nominal, estimator=_CompleteRowsEstimator(),
                     guard=guard, coupling="delayed", estimation_ahead=True,
                     update_period_samples=10)
    _assert_undone_to_g0(rec, guard, sup, prediction_g0)
    assert compensator.model is PLANTS.nominal


def test_the_nugap_guard_hears_of_an_adaptation_failure_too():
    """The same with the nu-gap guard: its last good model is G0 again, the refusal counted."""
    guard = EstimateGuard(PLANTS.nominal, 0.3)
    good = PlantModel("G_est", 149.4, 3.3e5, 524.5, 4.5e4)
    assert guard.accept(good) is good and guard.last_good is good
    guard.refuse_after_accept()
    assert guard.last_good is PLANTS.nominal
    assert (guard.accepted_count, guard.rejected_count) == (0, 1)


class _SteppedLti(LtiPlant):
    """An LtiPlant that counts its steps."""

    steps_taken = 0

    def step(self, v_volt, dt_s):
        self.steps_taken += 1
        return super().step(v_volt, dt_s)


def test_progress_is_reported_once_each_chunk_of_steps_is_done():
    """update(PROGRESS_CHUNK) each time another PROGRESS_CHUNK steps have been taken: never
    ahead of the run (2500 steps: at 1000 and 2000 steps; the rest is the bar's close)."""
    from cosim.loop.master import PROGRESS_CHUNK

    steps = 2500
    plant = _SteppedLti(_config())

    class Progress:
        seen = []

        def update(self, n):
            self.seen.append((n, plant.steps_taken))

    progress = Progress()
    rec = run_master(plant, FixedPI(KP, KI, 0, T), _reference(steps, 0), sample_time_s=T,
                     steps=steps, model=PLANTS.nominal, progress=progress)
    assert rec.complete and PROGRESS_CHUNK == 1000
    assert progress.seen == [(1000, 1000), (1000, 2000)]
