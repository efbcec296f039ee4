"""The master, the PI bank and the references, tested for their mutants (benchmarks/mutation.py,
groups ``master``, ``controllers``, ``signals``): each test holds a figure, a call or a message
worked out in it, with scripted components where the master is driven."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cosim.errors import ArgumentTypeError, UserError
from cosim.loop import master, signals
from cosim.loop.controllers import (FixedPI, PIBank, PrecompensatorBank, PrecompensatorDesign,
                                    adapt_bank, pi_state_space, tustin_prewarped)
from cosim.loop.master import model_columns, record_estimation, run_master
from cosim.plant.data import PlantModel, load_plant_set

T_S = 1e-3
G0 = load_plant_set().nominal


# --------------------------------------------------------------------------------------------
# The master, with scripted components whose every call is recorded


class _ScriptedPlant:
    """Reads y(k) = y_um[k] (y_true = y + 0.5, plant index 10 + k); keeps the voltages it is
    stepped with; raises ValueError at step ``refuse_at``."""

    def __init__(self, y_um, refuse_at=None):
        self.y_um = list(y_um)
        self.stepped_volt = []
        self.refuse_at = refuse_at

    def read_values(self):
        k = len(self.stepped_volt)
        return self.y_um[k], self.y_um[k] + 0.5, 10 + k

    def step(self, v_volt, dt_s):
        assert dt_s == T_S
        if len(self.stepped_volt) == self.refuse_at:
            raise ValueError("a voltage past the stage's rating")
        self.stepped_volt.append(v_volt)


class _ReadOnlyPlant(_ScriptedPlant):
    """The same plant read through ``read()`` only (a PlantSample), as LtiPlant is."""

    read_values = None

    def read(self):
        from cosim.plant.interface import PlantSample

        y_um, y_true_um, index = _ScriptedPlant.read_values(self)
        return PlantSample(y_um=y_um, y_true_um=y_true_um, active_index=index)


class _ScriptedController:
    """v(k) = 100 r(k) + y(k) (V), the PI index k % 3; keeps what it is given."""

    def __init__(self, lookahead_samples=0, v_volt=None):
        self.lookahead_samples = lookahead_samples
        self.v_volt = v_volt  # a voltage to give instead, by sample
        self.calls = []
        self.models = []
        self.gains = (np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0]))
        self.active_controller = 0

    def command(self, r_future_um, y_um, r_score_um=None):
        k = len(self.calls)
        self.calls.append((np.array(r_future_um), y_um,
                           None if r_score_um is None else np.array(r_score_um)))
        self.active_controller = k % 3
        if self.v_volt is not None and k in self.v_volt:
            return self.v_volt[k]
        return 100.0 * float(r_future_um[0]) + y_um

    def set_model(self, model):
        self.models.append((len(self.calls), model))


class _PlusOneFilter:
    """A reference filter of Cpre r = r + 1 (+ the selected index / 10): keeps its calls."""

    def __init__(self):
        self.selected = [0]
        self.designed = []

    def filter_ahead(self, r_future_um):
        return np.asarray(r_future_um) + 1.0 + self.selected[-1] / 10.0

    def select(self, index):
        self.selected.append(index)

    def set_model(self, model, kp, ki):
        self.designed.append((model, tuple(kp), tuple(ki)))


def _model(k: int) -> PlantModel:
    """A stable model told apart by its gain, named for the sample it was estimated at."""
    return dataclasses.replace(G0, name=f"at {k}", b1=G0.b1 * (1.0 + k / 1000.0))


class _CountingEstimator:
    """Returns at its call k (from 0) the model ``models(k)``; keeps its rows."""

    def __init__(self, models=_model, v_lag_samples=1):
        self.models = models
        self.v_lag_samples = v_lag_samples
        self.rows = []

    def update(self, y_um, v_volt):
        self.rows.append((y_um, v_volt))
        return self.models(len(self.rows) - 1)

    def reset(self):
        self.rows = []


def _run(plant, controller, steps, reference=None, **options):
    if reference is None:
        reference = np.arange(steps + controller.lookahead_samples) * 0.01
    return run_master(plant, controller, reference, sample_time_s=T_S, steps=steps, model=G0,
                      **options)


@pytest.mark.parametrize("plant_kind", [_ScriptedPlant, _ReadOnlyPlant])
def test_each_sample_records_the_reading_the_command_and_the_pi_in_use(plant_kind):
    """y, y_true, the plant index, r, r_filtered (= r without a filter) and v = the command at
    every sample; the controller gets r(k) .. r(k + lookahead) and y(k); the plant gets v(k)."""
    steps = 6
    y = [0.25 * k for k in range(steps)]
    plant, controller = plant_kind(y), _ScriptedController(lookahead_samples=2)
    r = np.arange(steps + 2) * 0.01
    rec = _run(plant, controller, steps, r)
    assert rec.complete and rec.message == "" and rec.steps_done == steps
    np.testing.assert_array_equal(rec.t_s, np.arange(steps) * T_S)
    np.testing.assert_array_equal(rec.y_um, y)
    np.testing.assert_array_equal(rec.y_true_um, np.array(y) + 0.5)
    np.testing.assert_array_equal(rec.plant_index, 10 + np.arange(steps))
    assert rec.plant_index.dtype == rec.controller.dtype == np.int64  # indices, not floats
    np.testing.assert_array_equal(rec.r_um, r[:steps])
    np.testing.assert_array_equal(rec.r_filtered_um, r[:steps])
    v = 100.0 * r[:steps] + np.array(y)
    np.testing.assert_array_equal(rec.v_volt, v)
    assert plant.stepped_volt == v.tolist()
    np.testing.assert_array_equal(rec.controller, np.arange(steps) % 3)
    for k, (r_future, y_um, r_score) in enumerate(controller.calls):
        np.testing.assert_array_equal(r_future, r[k:k + 3])
        assert y_um == y[k] and r_score is None
    assert rec.model_updates == rec.rejected_estimates == rec.estimator_failures == 0
    assert rec.models_in_use == [(0, G0)] and rec.extra == {}
    np.testing.assert_array_equal(rec.model_columns, np.tile(model_columns(G0), (steps, 1)))
    assert np.isnan(rec.estimate_columns).all() and rec.estimate_columns.shape == (steps, 6)


def test_the_delayed_coupling_applies_and_records_the_previous_command():
    steps = 5
    plant, controller = _ScriptedPlant([1.0] * steps), _ScriptedController()
    rec = _run(plant, controller, steps, coupling="delayed")
    commands = 100.0 * np.arange(steps) * 0.01 + 1.0
    assert plant.stepped_volt == [0.0, *commands[:-1]]
    np.testing.assert_array_equal(rec.v_volt, plant.stepped_volt)


def test_a_reference_filter_drives_the_controller_which_is_scored_against_r():
    """With a filter: r_filtered = Cpre r(k), the controller gets Cpre r(k..k+L) to drive and
    r(k..k+L) to score; the filter follows the PI chosen at the sample before (select)."""
    steps = 5
    plant, controller, prefilter = (_ScriptedPlant([0.0] * steps),
                                    _ScriptedController(lookahead_samples=1), _PlusOneFilter())
    r = np.arange(steps + 1) * 0.01
    rec = _run(plant, controller, steps, r, prefilter=prefilter)
    assert prefilter.selected == [0, 0, 1, 2, 0, 1]
    shift = 1.0 + np.array(prefilter.selected[:-1]) / 10.0
    np.testing.assert_allclose(rec.r_filtered_um, r[:steps] + shift, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(rec.r_um, r[:steps])
    for k, (r_drive, _, r_score) in enumerate(controller.calls):
        np.testing.assert_allclose(r_drive, r[k:k + 2] + shift[k], rtol=0, atol=1e-15)
        np.testing.assert_array_equal(r_score, r[k:k + 2])


def test_a_reference_shorter_than_the_run_and_its_lookahead_is_refused():
    controller = _ScriptedController(lookahead_samples=3)
    with pytest.raises(ValueError, match=r"^reference has 12 samples, need 13$"):
        _run(_ScriptedPlant([0.0] * 10), controller, 10, np.zeros(12))
    rec = _run(_ScriptedPlant([0.0] * 10), _ScriptedController(lookahead_samples=3), 10,
               np.zeros(13))
    assert rec.complete


def test_a_coupling_other_than_the_two_is_refused():
    with pytest.raises(ValueError, match=r"^coupling must be one of \('direct', 'delayed'\), "
                                         r"got 'late'$"):
        _run(_ScriptedPlant([0.0]), _ScriptedController(), 1, coupling="late")


@pytest.mark.parametrize("y_um, y_true_um", [(250.0, 0.0), (0.0, -250.0), (math.nan, 0.0),
                                             (0.0, math.inf)])
def test_a_reading_beyond_the_limit_stops_the_run_with_its_time_and_reading(y_um, y_true_um):
    """y or y_true beyond the limit or not finite, at sample 3: the rows 0..3 are kept, the
    last with its reading and r but no command (v and r_filtered NaN) and the PI in use."""

    class Plant(_ScriptedPlant):
        def read_values(self):
            k = len(self.stepped_volt)
            return (y_um, y_true_um, 7) if k == 3 else (1.0, 1.0, 7)

    plant, controller = Plant([]), _ScriptedController()
    rec = _run(plant, controller, 10, divergence_limit_um=200.0)
    assert rec.complete is False and rec.steps_done == 4 and len(plant.stepped_volt) == 3
    assert rec.message == (f"run diverged at t = 0.003 s: y = {y_um:.6g} um (limit |y| <= 200 "
                           "um); data kept up to this sample")
    assert rec.y_um.shape == rec.v_volt.shape == rec.controller.shape == (4,)
    np.testing.assert_array_equal(rec.r_um, np.arange(4) * 0.01)
    np.testing.assert_array_equal(rec.r_filtered_um[:3], np.arange(3) * 0.01)
    assert np.isnan(rec.r_filtered_um[3]) and np.isnan(rec.v_volt[3])
    assert rec.controller.tolist() == [0, 1, 2, 2]  # the PI chosen at sample 2, still in use


def test_a_command_that_is_not_finite_stops_the_run_before_the_plant_gets_it():
    plant = _ScriptedPlant([0.0] * 10)
    controller = _ScriptedController(v_volt={4: math.nan})
    rec = _run(plant, controller, 10)
    assert rec.complete is False and rec.steps_done == 5 and len(plant.stepped_volt) == 4
    assert rec.message == ("run diverged at t = 0.004 s: the controller gave v = nan V; data "
                           "kept up to this sample")
    assert np.isnan(rec.v_volt[4]) and rec.r_filtered_um[4] == rec.r_um[4] == 0.04
    assert rec.controller[4] == 1


def test_a_step_the_plant_refuses_stops_the_run_keeping_that_sample():
    plant = _ScriptedPlant([0.0] * 10, refuse_at=2)
    rec = _run(plant, _ScriptedController(), 10)
    assert rec.complete is False and rec.steps_done == 3 and len(plant.stepped_volt) == 2
    assert rec.message == ("run stopped at t = 0.002 s: plant refused a step (a voltage past the "
                           "stage's rating)")
    assert rec.v_volt[2] == 2.0 and rec.r_filtered_um[2] == 0.02


def test_estimates_are_handed_on_every_period_from_its_first_multiple_on():
    """update_period_samples = 4 over 11 samples: the estimates of samples 4 and 8 go to the
    controller and to the reference filter (with the controller's gains), recorded from their
    sample on; the estimate columns hold each handed-on estimate, NaN before the first."""
    steps = 11
    controller, prefilter, estimator = _ScriptedController(), _PlusOneFilter(), _CountingEstimator()
    rec = _run(_ScriptedPlant([0.0] * steps), controller, steps, estimator=estimator,
               prefilter=prefilter, update_period_samples=4)
    assert rec.complete and rec.model_updates == 2 and rec.rejected_estimates == 0
    assert controller.models == [(4, _model(4)), (8, _model(8))]  # before sample k's command
    gains = tuple(tuple(g) for g in controller.gains)
    assert prefilter.designed == [(_model(4), *gains), (_model(8), *gains)]
    assert rec.models_in_use == [(0, G0), (4, _model(4)), (8, _model(8))]
    for rows, model in ((slice(0, 4), G0), (slice(4, 8), _model(4)), (slice(8, 11), _model(8))):
        np.testing.assert_array_equal(rec.model_columns[rows],
                                      np.tile(model_columns(model), (rows.stop - rows.start, 1)))
    assert np.isnan(rec.estimate_columns[:4]).all()
    np.testing.assert_array_equal(rec.estimate_columns[4:8], np.tile(model_columns(_model(4)),
                                                                     (4, 1)))
    np.testing.assert_array_equal(rec.estimate_columns[8:], np.tile(model_columns(_model(8)),
                                                                    (3, 1)))
    assert len(estimator.rows) == steps


def test_without_a_guard_an_unstable_estimate_is_refused_and_counted():
    """No guard: a stable estimate is adopted, one with a pole in the right half plane (a1 < 0)
    or on the axis (a0 = 0) is refused and counted; its estimate columns are recorded still."""
    unstable = {5: dataclasses.replace(G0, name="rhp", a1=-10.0),
                10: dataclasses.replace(G0, name="axis", a0=0.0)}
    estimator = _CountingEstimator(lambda k: unstable.get(k, _model(k)))
    controller = _ScriptedController()
    rec = _run(_ScriptedPlant([0.0] * 16), controller, 16, estimator=estimator,
               update_period_samples=5)
    assert rec.rejected_estimates == 2 and rec.model_updates == 1
    assert controller.models == [(15, _model(15))]
    assert rec.models_in_use == [(0, G0), (15, _model(15))]
    np.testing.assert_array_equal(rec.estimate_columns[5], model_columns(unstable[5]))


class _RefusingGuard:
    """Refuses every estimate, counted by reason; observes nothing."""

    def __init__(self):
        self.rejected_count = 0
        self.refusals = {}

    def accept(self, model):
        self.rejected_count += 1
        self.refusals["never"] = self.rejected_count
        return None


def test_the_guards_refusals_are_counted_and_kept_only_with_an_estimator():
    guard = _RefusingGuard()
    rec = _run(_ScriptedPlant([0.0] * 25), _ScriptedController(), 25,
               estimator=_CountingEstimator(), guard=guard, update_period_samples=10)
    assert rec.rejected_estimates == 2 and rec.extra["refusals"] == {"never": 2}
    assert rec.model_updates == 0 and rec.models_in_use == [(0, G0)]
    guard.rejected_count, guard.refusals = 5, {"old": 5}
    rec = _run(_ScriptedPlant([0.0] * 25), _ScriptedController(), 25, guard=guard)
    assert rec.rejected_estimates == 0 and rec.extra == {}
    watching = _RowGuard()  # without an estimator the guard is not fed either
    _run(_ScriptedPlant([0.0] * 5), _ScriptedController(), 5, guard=watching)
    assert watching.lagged == watching.complete == []


class _FailingAdaptation(_ScriptedController):
    """A controller whose adaptation refuses the models it is given with ``error``."""

    def __init__(self, error):
        super().__init__()
        self.error = error

    def set_model(self, model):
        raise self.error


@pytest.mark.parametrize("error", [ZeroDivisionError("x"), ValueError("x"),
                                   np.linalg.LinAlgError("x")])
def test_an_adaptation_that_fails_keeps_the_model_and_names_the_estimate(error):
    rec = _run(_ScriptedPlant([0.0] * 25), _FailingAdaptation(error), 25,
               estimator=_CountingEstimator(), update_period_samples=10)
    assert rec.complete and rec.rejected_estimates == 2 and rec.model_updates == 0
    assert rec.first_adaptation_error == f"t = 0.01 s: adaptation to {_model(10)}: x"
    assert rec.first_estimator_error == ""  # the estimator itself never raised
    assert rec.models_in_use == [(0, G0)]


def test_an_estimator_fault_is_counted_and_the_first_named_with_its_time():
    def models(k):
        if k in (3, 7):
            raise KeyError(f"row {k}")
        return None

    rec = _run(_ScriptedPlant([0.0] * 10), _ScriptedController(), 10,
               estimator=_CountingEstimator(models))
    assert rec.complete and rec.estimator_failures == 2
    assert rec.first_estimator_error == "t = 0.003 s: KeyError: 'row 3'"


class _TupleEstimator(_CountingEstimator):
    v_lag_samples = 1

    def __init__(self):
        super().__init__(lambda k: (1.0, 2.0))


def test_an_estimate_that_is_not_a_model_stops_the_run_at_its_first_hand_on():
    with pytest.raises(ArgumentTypeError) as info:
        _run(_ScriptedPlant([0.0] * 25), _ScriptedController(), 25, estimator=_TupleEstimator(),
             update_period_samples=10)
    assert str(info.value) == (
        "estimator _TupleEstimator: update() returned tuple (1.0, 2.0) at t = 0.01 s; expected "
        "a cosim.plant.data.PlantModel (or None while it has no estimate: "
        "cosim.loop.interfaces.Estimator)")


@pytest.mark.parametrize("name, value, kind", [
    ("b1", True, "bool"), ("b0", "3e5", "str"), ("a1", np.array([500.0]), "ndarray"),
    ("a0", None, "NoneType"),
])
def test_a_model_of_coefficients_not_real_numbers_stops_the_run_naming_each(name, value, kind):
    estimator = _CountingEstimator(lambda k: dataclasses.replace(G0, **{name: value}))
    with pytest.raises(ArgumentTypeError) as info:
        _run(_ScriptedPlant([0.0] * 25), _ScriptedController(), 25, estimator=estimator,
             update_period_samples=10)
    kinds = {"b1": "float", "b0": "float", "a1": "float", "a0": "float", name: kind}
    assert str(info.value) == (
        "estimator _CountingEstimator: update() returned a PlantModel at t = 0.01 s whose "
        "coefficients are not all real numbers: expected b1, b0, a1, a0 each a float, got "
        + ", ".join(f"{n} {t}" for n, t in kinds.items()))


@pytest.mark.parametrize("value", [np.array(148.9), np.float32(148.9), np.int64(149), 149])
def test_numpy_scalars_and_integers_are_real_coefficients(value):
    estimator = _CountingEstimator(lambda k: dataclasses.replace(G0, b1=value))
    rec = _run(_ScriptedPlant([0.0] * 15), _ScriptedController(), 15, estimator=estimator,
               update_period_samples=10)
    assert rec.complete and rec.model_updates == 1


# --------------------------------------------------------------------------------------------
# The M.E. columns of a controller that estimates inside (the controller FMU)


def _record(steps: int, steps_done: int) -> master.MasterRecord:
    return master._truncate(master._allocate(steps, T_S), steps_done)


def test_record_estimation_fills_the_columns_as_the_master_does():
    """The model from sample 0 and each change from its sample on (one at steps_done itself
    counted, one beyond left out); each estimate held until the next, NaN before the first,
    one at steps_done or beyond left out; the counts."""
    rec = _record(20, 12)
    changes = [(3, _model(3)), (7, _model(7)), (12, _model(12)), (13, _model(13))]
    estimates = [(2, _model(2)), (3, _model(3)), (9, _model(9)), (12, _model(12))]
    record_estimation(rec, G0, changes, estimates, np.int64(4))
    assert rec.models_in_use == [(0, G0), (3, _model(3)), (7, _model(7)), (12, _model(12))]
    assert rec.model_updates == 3
    assert rec.rejected_estimates == 4 and type(rec.rejected_estimates) is int
    expected_models = [G0] * 3 + [_model(3)] * 4 + [_model(7)] * 5
    np.testing.assert_array_equal(rec.model_columns,
                                  [model_columns(m) for m in expected_models])
    assert np.isnan(rec.estimate_columns[:2]).all()
    expected_estimates = [_model(2)] + [_model(3)] * 6 + [_model(9)] * 3
    np.testing.assert_array_equal(rec.estimate_columns[2:],
                                  [model_columns(m) for m in expected_estimates])


def test_model_columns_are_the_poles_the_zero_the_gain_and_the_denominator():
    model = PlantModel("m", 2.0, 6.0, 5.0, 6.0)  # 2 (s + 3) / ((s + 2)(s + 3))
    p1, p2, z, k, a1, a0 = model_columns(model)
    assert sorted((p1, p2)) == [-3.0, -2.0] and (z, k, a1, a0) == (-3.0, 2.0, 5.0, 6.0)
    complex_poles = model_columns(PlantModel("c", 1.0, 0.0, 1.0, 4.0))
    assert np.isnan(complex_poles[:2]).all() and complex_poles[2:] == (-0.0, 1.0, 1.0, 4.0)


# --------------------------------------------------------------------------------------------
# The PI bank, the fixed PI and the pre-compensator bank

KP = [0.5, 0.25, 0.125]
KI = [200.0, 100.0, 50.0]


def test_the_velocity_state_space_is_the_incremental_form_by_hand():
    """x = [v(k-1), e(k-1)]: v = v(k-1) + (ki T - kp) e(k-1) + kp e; x+ = [v, e]."""
    ac, bc, cc, dc = pi_state_space(KP, KI, T_S, "velocity")
    ki_t = np.array(KI) * T_S
    for i in range(3):
        np.testing.assert_array_equal(ac[i], [[1.0, ki_t[i] - KP[i]], [0.0, 0.0]])
        np.testing.assert_array_equal(bc[i], [KP[i], 1.0])
        np.testing.assert_array_equal(cc[i], [1.0, ki_t[i] - KP[i]])
    np.testing.assert_array_equal(dc, KP)
    ac, bc, cc, dc = pi_state_space(KP, KI, T_S)
    assert ac.shape == (3, 1, 1) and (ac == 1.0).all() and (cc == 1.0).all()
    np.testing.assert_array_equal(bc[:, 0], ki_t)


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
@pytest.mark.parametrize("kp, ki", [(np.float32(KP), np.float32([200.1, 100.3, 50.7])),
                                    ([1, 0, 2], [300, 100, 7])])
def test_the_state_space_of_float32_or_integer_gains_is_the_banks(integrator, kp, ki):
    """The bank reads its gains as Python floats (ki T in float64): the supervisor's matrices
    of the same gains, given as float32 (an ONNX graph's) or as integers, are the same float64
    figures, not ki T rounded to float32."""
    ac, bc, cc, dc = pi_state_space(kp, ki, T_S, integrator)
    reference = pi_state_space([float(x) for x in kp], [float(x) for x in ki], T_S, integrator)
    for got, expected in zip((ac, bc, cc, dc), reference):
        assert got.dtype == np.float64
        np.testing.assert_array_equal(got, expected)
    bank = PIBank(kp, ki, T_S, integrator)
    x = bank.state()
    for i, e_um in ((0, 1.5), (2, -0.25), (1, 3.0)):
        assert bank.step(i, e_um) == pytest.approx(cc[i] @ x + dc[i] * e_um, rel=1e-15)
        x = ac[i] @ x + bc[i] * e_um
        np.testing.assert_allclose(bank.state(), x, rtol=1e-15)


@pytest.mark.parametrize("build", [lambda: pi_state_space(KP, KI, T_S, "leaky"),
                                   lambda: PIBank(KP, KI, T_S, "leaky")])
def test_an_integrator_form_other_than_the_two_is_refused(build):
    with pytest.raises(ValueError, match=r"^integrator must be one of \('shared', 'velocity'\), "
                                         r"got 'leaky'$"):
        build()


def test_a_voltage_range_refusal_names_the_range():
    with pytest.raises(ValueError, match=r"^v_limits_volt = \(2\.0, -2\.0\): expected v_min < "
                                         r"v_max \(V\)$"):
        PIBank(KP, KI, T_S, v_limits_volt=(2, -2))


@pytest.mark.parametrize("integrator, size", [("shared", 1), ("velocity", 2)])
def test_the_banks_state_is_written_read_saved_and_restored(integrator, size):
    """e = 2 then 4 with kp = 0.5, ki T = 0.2, by hand: shared v = 0.5 e + I = 1, 2.4 (I 0.4,
    then 1.2); velocity v = v(k-1) + 0.5 (e - e(k-1)) + 0.2 e(k-1) = 1, 2.4 (state [2.4, 4])."""
    bank = PIBank([0.5], [200.0], T_S, integrator)
    assert bank.size == 1
    saved = bank.control_state()
    assert saved == (0.0, 0.0, 0.0)
    v = [bank.step(0, 2.0), bank.step(0, 4.0)]
    if integrator == "shared":
        assert v == pytest.approx([1.0, 2.4]) and bank.state() == pytest.approx([1.2])
    else:
        assert v == pytest.approx([1.0, 2.4]) and bank.state() == pytest.approx([2.4, 4.0])
    out = np.full(size, np.nan)
    bank.write_state(out)
    np.testing.assert_array_equal(out, bank.state())
    after = bank.control_state()
    bank.restore_control_state(saved)
    assert bank.step(0, 2.0) == pytest.approx(1.0)  # from rest again
    bank.restore_control_state(after)
    np.testing.assert_array_equal(bank.state(), out)


def test_new_gains_keep_the_state_and_are_read_back():
    bank = PIBank([0.5], [200.0], T_S)
    bank.step(0, 2.0)  # I = 0.4
    bank.set_gains([1.0], [1000.0])
    kp, ki = bank.gains
    np.testing.assert_array_equal(kp, [1.0])
    np.testing.assert_allclose(ki, [1000.0], rtol=1e-15)
    assert bank.step(0, 1.0) == pytest.approx(1.0 * 1.0 + 0.4)  # kp e + the kept I
    assert bank.state() == pytest.approx([0.4 + 1.0])  # ki T e = 1


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_a_voltage_exactly_at_a_limit_is_not_clamped_and_still_integrates(integrator):
    """A v exactly on a limit of [-1, 2] V is the amplifier's own voltage (not beyond it), so the
    shared integrator keeps integrating: kp = 1, ki T = 0.5, e = 2 gives v = 2 and I 0 -> 1;
    e = -1 gives v = -1 and I 0 -> -0.5."""
    bank = PIBank([1.0], [500.0], T_S, integrator, v_limits_volt=(-1.0, 2.0))
    assert bank.step(0, 2.0) == 2.0
    if integrator == "shared":
        assert bank.state()[0] == 1.0
    low = PIBank([1.0], [500.0], T_S, integrator, v_limits_volt=(-1.0, 2.0))
    assert low.step(0, -1.0) == -1.0
    if integrator == "shared":
        assert low.state()[0] == -0.5


@pytest.mark.parametrize("limits, e_um, v_volt", [((-math.inf, 1.0), 3.0, 1.0),
                                                   ((-math.inf, 1.0), -30.0, -30.0),
                                                   ((-1.0, math.inf), -3.0, -1.0),
                                                   ((-1.0, math.inf), 30.0, 30.0)])
def test_a_range_limited_on_one_side_clamps_that_side(limits, e_um, v_volt):
    for integrator in ("shared", "velocity"):
        bank = PIBank([1.0], [500.0], T_S, integrator, v_limits_volt=limits)
        assert bank.step(0, e_um) == v_volt


def test_the_fixed_pi_commands_its_pi_on_the_first_reference_sample():
    pi = FixedPI(KP, KI, 2, T_S)
    assert pi.lookahead_samples == 0 and pi.active_controller == 2 and pi.model is None
    assert FixedPI(KP, KI, 2, T_S, nominal=G0).model is G0  # the nominal until an estimate
    # kp e + I with e = r(0) - y = 3 - 1 (the further samples unused), I 0 then 50 T 2
    assert pi.command(np.array([3.0, 100.0]), 1.0) == 0.125 * 2.0
    saved = pi.control_state()
    assert saved == pytest.approx((50.0 * T_S * 2.0, 0.0, 0.0))
    assert pi.command(np.array([3.0]), 1.0) == pytest.approx(0.25 + 0.1)
    pi.restore_control_state(saved)
    assert pi.control_state() == saved
    pi.set_applied_voltage(5.0)  # does nothing: no prediction
    assert pi.command(np.array([3.0]), 1.0) == pytest.approx(0.25 + 0.1)
    clamped = FixedPI(KP, KI, 0, T_S, v_limits_volt=(-0.1, 0.1))
    assert clamped.command(np.array([3.0]), 1.0) == 0.1


def test_an_adapted_bank_is_a_list_of_floats_in_the_published_order():
    def adapt(kp, ki, nominal, model):
        return np.float32(kp * 2), np.array(ki + 1)

    kp, ki = adapt_bank(KP, KI, G0, _model(1), adapt)
    assert kp == [1.0, 0.5, 0.25] and ki == [201.0, 101.0, 51.0]
    assert all(type(x) is float for x in kp + ki)
    pi = FixedPI(KP, KI, 0, T_S, nominal=G0, adapt=adapt)
    pi.set_model(_model(1))
    pi.set_model(_model(2))  # from the published gains each time, not the adapted ones
    np.testing.assert_allclose(pi.gains[0], [1.0, 0.5, 0.25])
    np.testing.assert_allclose(pi.gains[1], [201.0, 101.0, 51.0])
    unadapted = FixedPI(KP, KI, 0, T_S, adapt=adapt)  # no nominal: nothing to adapt from
    unadapted.set_model(_model(1))
    assert unadapted.model == _model(1)
    np.testing.assert_allclose(unadapted.gains[0], KP)


_DESIGNS = [PrecompensatorDesign(1.2, 300.0, 1e4), PrecompensatorDesign(1.5, 200.0, 1e4),
            PrecompensatorDesign(2.0, 100.0, 1e4)]


def _cpre_bank(offset_um=0.0, lookahead=3):
    bank = PrecompensatorBank(lambda model, kp, ki: _DESIGNS, 2.0, T_S, lookahead,
                              offset_um=offset_um)
    bank.set_model(G0, np.array(KP), np.array(KI))
    return bank


def _lfilter(design, r_um, r_prev_um=0.0, out_prev_um=0.0):
    """y(j) = n0 r(j) + n1 r(j-1) - d1 y(j-1) by hand, from r(-1), y(-1)."""
    n0, n1, d1 = tustin_prewarped(design.k, design.b_rad_s, design.a_rad_s, 2 * math.pi * 2.0,
                                  T_S)
    out = []
    for r in r_um:
        out.append(n0 * r + n1 * r_prev_um - d1 * out_prev_um)
        r_prev_um, out_prev_um = r, out[-1]
    return np.array(out)


def test_the_cpre_bank_is_designed_for_the_model_and_the_gains_it_is_given():
    seen = []

    def design(model, kp, ki):
        seen.append((model, list(kp), list(ki)))
        return _DESIGNS

    bank = PrecompensatorBank(design, 2.0, T_S, 3)
    assert bank.designs == [] and seen == []  # none until a model is given
    bank.set_model(G0, np.array(KP), np.array(KI))
    assert seen == [(G0, KP, KI)] and bank.designs == _DESIGNS
    assert bank.filter_state() == (0.0, 0.0, 0)


@pytest.mark.parametrize("offset_um", [20.0, 1.0])
def test_an_offset_passes_by_the_cpre_which_filters_the_deviation_from_it(offset_um):
    """r = offset + a tone: Cpre r = offset + Cpre (r - offset), the state kept in deviations."""
    r = offset_um + np.sin(np.arange(12) * 0.3)
    bank = _cpre_bank(offset_um=offset_um)
    bank.select(1)
    out = [bank.filter_ahead(r[k:k + 4]).copy() for k in range(8)]
    expected = offset_um + _lfilter(_DESIGNS[1], r - offset_um)
    np.testing.assert_allclose([o[0] for o in out], expected[:8], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out[7], expected[7:11], rtol=0, atol=1e-12)
    r_prev_um, out_prev_um, active = bank.filter_state()
    assert active == 1 and r_prev_um == pytest.approx(r[7] - offset_um, abs=1e-15)
    assert out_prev_um == pytest.approx(expected[7] - offset_um, abs=1e-12)
    np.testing.assert_array_equal(r, offset_um + np.sin(np.arange(12) * 0.3))  # r as it was


def test_a_settled_cpre_starts_at_its_steady_state_for_the_level_held_before():
    """settle(5): r(-1) = 5 - offset, Cpre r(-1) = Cpre(1) (5 - offset) for the active Cpre; a
    reference held at 5 then stays at Cpre(1) 5 (+ offset), from the first sample."""
    for offset_um in (0.0, 2.0):
        bank = _cpre_bank(offset_um=offset_um)
        bank.select(2)
        bank.settle(5.0)
        n0, n1, d1 = bank._coefficients[2]  # noqa: SLF001
        dc_gain = (n0 + n1) / (1.0 + d1)
        assert bank.filter_state() == pytest.approx((5.0 - offset_um,
                                                     dc_gain * (5.0 - offset_um), 2), abs=1e-12)
        held = bank.filter_ahead(np.full(4, 5.0))
        np.testing.assert_allclose(held, offset_um + dc_gain * (5.0 - offset_um), rtol=1e-12)


def test_a_restored_cpre_state_filters_as_from_the_state_saved():
    r = np.sin(np.arange(20) * 0.4)
    bank = _cpre_bank()
    bank.select(1)
    for k in range(5):
        bank.filter_ahead(r[k:k + 4])
    saved = bank.filter_state()
    first = bank.filter_ahead(r[5:9]).copy()
    bank.select(0)
    bank.filter_ahead(r[6:10])
    bank.restore_filter_state(saved)
    assert bank.filter_state() == saved
    np.testing.assert_array_equal(bank.filter_ahead(r[5:9]), first)


# --------------------------------------------------------------------------------------------
# The references


@pytest.mark.parametrize("duration_s, edges_s", [(1.5, []), (1.0, []), (1.5001, [1.5]),
                                                 (4.5, [1.5]), (4.6, [1.5, 4.5])])
def test_a_squares_rising_edges_are_those_before_the_duration(duration_s, edges_s):
    edges = signals.Square().rising_edges_s(duration_s)
    np.testing.assert_allclose(edges, edges_s)
    assert edges.shape == (len(edges_s),)


def test_a_square_and_a_step_take_times_as_lists_and_edges_on_their_sample():
    """An edge at a time that rounds a hair low (0.7 - 0.4 < 0.3) still falls on its sample, a
    time 1e-6 s before it does not; a list of times is an array."""
    step = signals.Step(1.0, 4.0, 0.3)
    assert step.samples([0.0, 0.7 - 0.4, 0.3 - 1e-6]).tolist() == [1.0, 4.0, 1.0]
    square = signals.Square(low_um=-1.0, high_um=2.0, period_s=0.2, first_rise_s=0.3)
    assert square.samples([0.7 - 0.4, 0.3 - 1e-6, 0.39, 0.6 - 0.2, 0.45]).tolist() == [
        2.0, -1.0, 2.0, -1.0, -1.0]
    # before a first rise later than half a period the phase alone would say high (0.15 s is
    # 0.05 s into a period that "began" at -0.1 s): low until the first rise
    assert square.samples([0.05, 0.15, 0.25]).tolist() == [-1.0, -1.0, -1.0]
    assert signals.Ramp(2.0).samples([1.0]).tolist() == [2.0]
    assert signals.Sine(1.0, 0.25).samples([1.0]).tolist() == [1.0]
    assert signals.Chirp(1.0, 0.25, 0.25, 1.0).samples([1.0]).tolist() == [1.0]


def test_a_rising_ramp_stops_at_its_final_value_and_a_falling_one_at_its_own():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    np.testing.assert_array_equal(signals.Ramp(2.0, initial_um=1.0, final_um=4.0).samples(t),
                                  [1.0, 3.0, 4.0, 4.0])
    np.testing.assert_array_equal(signals.Ramp(0.0, initial_um=1.0, final_um=4.0).samples(t),
                                  [1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(signals.Ramp(-2.0, initial_um=1.0, final_um=-2.0).samples(t),
                                  [1.0, -1.0, -2.0, -2.0])
    np.testing.assert_array_equal(signals.Ramp(0.5, initial_um=1.0, final_um=1.5).samples(t),
                                  [1.0, 1.5, 1.5, 1.5])  # a slope below 1 um/s rises too


def test_the_frequency_and_the_offset_a_precompensator_is_designed_for():
    sine = signals.Sine(2.0, 3.5, offset_um=4.0)
    assert signals.reference_frequency_hz(sine) == 3.5
    assert signals.reference_frequency_hz(signals.Chirp()) is None
    assert signals.reference_frequency_hz(signals.Square()) is None
    assert signals.reference_offset_um(sine) == 4.0
    assert signals.reference_offset_um(signals.Chirp(offset_um=-1.5)) == -1.5
    assert signals.reference_offset_um(signals.Step(2.0, 3.0)) == 0.0
    assert type(signals.reference_offset_um(signals.Sine(offset_um=1))) is float


def test_the_level_held_before_the_start_is_a_steps_or_a_squares_low_else_r_at_0():
    assert signals.level_before_start_um(signals.Step(2.0, 5.0, 0.0)) == 2.0
    assert signals.level_before_start_um(signals.Square(low_um=-1.0, first_rise_s=0.0)) == -1.0
    assert signals.level_before_start_um(signals.Sine(2.0, 1.0, offset_um=3.0,
                                                      phase_deg=90.0)) == pytest.approx(5.0)
    assert signals.level_before_start_um(signals.Ramp(1.0, initial_um=-4.0)) == -4.0
    level = signals.level_before_start_um(signals.Step(np.float32(2.0), 5.0))
    assert type(level) is float


def test_a_csv_reference_skips_blank_rows_and_counts_them_in_no_row_number(tmp_path):
    path = tmp_path / "ref.csv"
    path.write_text("t_s,r_um\n\n0, 1\n ,\n0.5,2\n0.25,3\n", encoding="utf-8")
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "s.toml")
    assert str(info.value) == f"{path}: times must increase strictly; row 4 does not (s.toml)"
    path.write_text("0,1\n\n0.5, 2\n", encoding="utf-8")
    assert signals.read_reference_csv(path, "s.toml") == ((0.0, 0.5), (1.0, 2.0))


@pytest.mark.parametrize("text, refused", [
    ("t_s,r_um\n0,0\n", "expected at least 2 rows of t_s, r_um"),
    ("0.5,0\n1,1\n", "the first time is 0.5 s, expected 0"),
    ("t_s,r_um\n0,0\n1,inf\n", "row 3: 'inf' is not a finite number (gap or bad value; "
     "expected t_s, r_um)"),
    ("t_s,r_um\n0,0\n1, x \n", "row 3: 'x' is not a finite number (gap or bad value; "
     "expected t_s, r_um)"),
    ('t_s,r_um\n0,"0\n', "not a readable CSV table (unexpected end of data; expected rows of "
     "t_s, r_um)"),
])
def test_a_bad_csv_is_refused_with_the_whole_message(tmp_path, text, refused):
    path = tmp_path / "ref.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "s.toml")
    assert str(info.value) == f"{path}: {refused} (s.toml)"


def test_a_csv_reference_too_large_is_refused_naming_where(tmp_path, monkeypatch):
    path = tmp_path / "ref.csv"
    path.write_text("0,0\n1,1\n", encoding="utf-8")
    monkeypatch.setattr(signals, "MAX_REFERENCE_CSV_BYTES", 4)
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "s.toml: reference.path")
    assert str(info.value) == (f"s.toml: reference.path: {path}: reference CSV has 8 bytes; "
                               "expected at most 4")


def test_a_header_of_units_other_than_the_tables_names_the_columns_unit(tmp_path):
    path = tmp_path / "ref.csv"
    path.write_text("Time (MS),r\n0,0\n1,1\n", encoding="utf-8")
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "s.toml")
    assert str(info.value) == (f"{path}: row 1 names column 1 'Time (MS)', in ms; expected t_s "
                               "(the table is read in seconds and micrometres: convert the "
                               "column) (s.toml)")


@pytest.mark.parametrize("reference", [
    signals.Sine(3.0, 7.0, offset_um=1.0, phase_deg=10.0),
    signals.Chirp(2.0, 1.0, 9.0, 0.7, offset_um=0.5),
    signals.Ramp(3.7, start_s=0.1, initial_um=0.3),
    # an edge 2e-9 s after a time that float32 holds exactly (0.5 s): low at 0.5 s in float64,
    # within float32's rounding of the edge
    signals.Step(0.0, 1.0, 0.5 + 2e-9),
    signals.Square(0.0, 1.0, period_s=0.25, first_rise_s=0.5 + 2e-9),
])
def test_times_of_any_float_type_are_evaluated_in_float64(reference):
    """Times given as float32 give the reference at those times, computed in float64 (the
    figures and the dtype of the same times given as float64)."""
    t32 = np.array([0.0, 0.1, 0.33, 0.5, 0.61, 0.9], dtype=np.float32)
    values = reference.samples(t32)
    expected = reference.samples(t32.astype(np.float64))
    assert values.dtype == np.float64
    np.testing.assert_array_equal(values, expected)


# --------------------------------------------------------------------------------------------
# The master's delayed coupling with a controller a sample ahead, and M.E. one sample ahead


class _AheadController(_ScriptedController):
    """A delay compensator's interface: v(0) before the first step (``initial_voltage``), the
    sample computed again from y(k) (``measure``); with ``filtered``, its own Cpre r(k)."""

    def __init__(self, lookahead_samples=1, filtered=False):
        super().__init__(lookahead_samples)
        self.initial = []
        self.measured = []
        if filtered:
            self.prefilter = object()
            self.r_filtered_um = math.nan

    def initial_voltage(self, r_future_um, y_um):
        self.initial.append((np.array(r_future_um), y_um))
        return 7.0

    def measure(self, r_future_um, y_um):
        self.measured.append((len(self.calls), np.array(r_future_um), y_um))

    def command(self, r_future_um, y_um, r_score_um=None):
        if hasattr(self, "prefilter"):
            self.r_filtered_um = 1000.0 + len(self.calls)
        return super().command(r_future_um, y_um, r_score_um)


class _RowGuard:
    """Keeps the rows it observes, lagged (observe) and complete (observe_row); accepts all."""

    rejected_count = 0

    def __init__(self):
        self.lagged, self.complete = [], []

    def observe(self, y_um, v_volt):
        self.lagged.append((y_um, v_volt))

    def observe_row(self, y_um, v_volt):
        self.complete.append((y_um, v_volt))

    def accept(self, model):
        return model


@pytest.mark.parametrize("steps", [1, 4])
def test_a_delayed_master_gives_the_plant_v0_of_a_controller_a_sample_ahead(steps):
    """Delayed coupling, a controller with initial_voltage: the plant gets v(0) from
    r(0 .. L) and y(0) over the first step, then the command of the step before; measure is
    not called without M.E. ahead."""
    y = [0.25 * (k + 1) for k in range(steps)]
    plant, controller = _ScriptedPlant(y), _AheadController(lookahead_samples=2)
    rec = _run(plant, controller, steps, coupling="delayed")
    assert len(controller.initial) == 1
    r_future, y_um = controller.initial[0]
    np.testing.assert_array_equal(r_future, [0.0, 0.01, 0.02])
    assert y_um == 0.25  # y(0), not y_true(0)
    commands = [100.0 * 0.01 * k + y[k] for k in range(steps)]
    assert plant.stepped_volt == [7.0, *commands[:-1]]
    np.testing.assert_array_equal(rec.v_volt, plant.stepped_volt)
    assert controller.measured == []


def test_v0_is_asked_for_only_of_a_delayed_run_that_takes_a_step():
    controller = _AheadController()
    rec = _run(_ScriptedPlant([]), controller, 0, coupling="delayed")
    assert rec.steps_done == 0 and controller.initial == []
    plant = _ScriptedPlant([1.0, 1.0])
    _run(plant, controller, 2)  # direct: the plant gets each command at once, no v(0)
    assert controller.initial == [] and plant.stepped_volt == [1.0, 2.0]


def test_estimation_ahead_feeds_complete_rows_and_hands_on_for_the_next_sample():
    """M.E. ahead (update period 10, 30 steps): at step k measure(r(k..k+L), y(k)) comes first;
    the estimator and the guard's observe_row get (y(k), the voltage over [t_k, t_k+1]) (the
    recorded v(k)); the estimate of step k goes to the controller before its command of step
    k, which computes sample k + 1: the ones of steps 9 and 19, adopted from samples 10 and
    20 (step 29 would serve sample 30, beyond the run)."""
    steps = 30
    y = [0.1 * k for k in range(steps)]
    controller, guard = _AheadController(), _RowGuard()
    estimator = _CountingEstimator(v_lag_samples=0)
    rec = _run(_ScriptedPlant(y), controller, steps, coupling="delayed", estimator=estimator,
               guard=guard, estimation_ahead=True, update_period_samples=10)
    assert rec.complete
    assert [(k, y_um) for k, _, y_um in controller.measured] == list(enumerate(y))
    for k, r_future, _ in controller.measured:
        np.testing.assert_array_equal(r_future, [0.01 * k, 0.01 * (k + 1)])
    rows = list(zip(y, rec.v_volt.tolist()))
    assert estimator.rows == rows and guard.complete == rows and guard.lagged == []
    assert rec.v_volt[0] == 7.0  # v(0) over the first step
    assert controller.models == [(9, _model(9)), (19, _model(19))]
    assert rec.models_in_use == [(0, G0), (10, _model(9)), (20, _model(19))]
    assert np.isnan(rec.estimate_columns[:10]).all()
    np.testing.assert_array_equal(rec.estimate_columns[10:20],
                                  np.tile(model_columns(_model(9)), (10, 1)))
    np.testing.assert_array_equal(rec.estimate_columns[20:],
                                  np.tile(model_columns(_model(19)), (10, 1)))


def test_a_controller_running_its_own_cpre_records_its_filtered_reference():
    controller = _AheadController(filtered=True)
    rec = _run(_ScriptedPlant([0.0] * 3), controller, 3, coupling="delayed")
    np.testing.assert_array_equal(rec.r_filtered_um, [1000.0, 1001.0, 1002.0])
    with pytest.raises(ValueError) as info:
        _run(_ScriptedPlant([0.0] * 3), _AheadController(filtered=True), 3, coupling="delayed",
             prefilter=_PlusOneFilter())
    assert str(info.value) == ("the controller runs its own pre-compensator (its prefilter): "
                               "the master's prefilter must be None, or r would be filtered "
                               "twice")


class _LaggedGuard:
    """A guard that observes lagged rows only."""

    rejected_count = 0

    def observe(self, y_um, v_volt):
        pass

    def accept(self, model):
        return model


class _NoLagEstimator:
    """An estimator that does not say how its voltage lags (no v_lag_samples)."""

    def update(self, y_um, v_volt):
        return None

    def reset(self):
        pass


@pytest.mark.parametrize("controller, guard, estimator, coupling, refused", [
    (_AheadController(), None, _CountingEstimator(v_lag_samples=0), "direct",
     "estimation_ahead needs coupling 'delayed', got 'direct'"),
    (_ScriptedController(), None, _CountingEstimator(v_lag_samples=0), "delayed",
     "estimation_ahead needs a controller that answers a sample ahead (with measure()); "
     "_ScriptedController has none"),
    (_AheadController(), _LaggedGuard(), _CountingEstimator(v_lag_samples=0), "delayed",
     "estimation_ahead feeds the guard complete rows: _LaggedGuard has observe() but no "
     "observe_row()"),
    (_AheadController(), None, _NoLagEstimator(), "delayed",
     "with estimation_ahead the master feeds the estimator complete rows (y(t_k), the voltage "
     "over [t_k, t_k+1]) one sample ahead: expected an estimator with v_lag_samples = 0, "
     "_NoLagEstimator has none"),
    (_AheadController(), None, _CountingEstimator(v_lag_samples=1), "delayed",
     "with estimation_ahead the master feeds the estimator complete rows (y(t_k), the voltage "
     "over [t_k, t_k+1]) one sample ahead: expected an estimator with v_lag_samples = 0, "
     "_CountingEstimator has 1"),
])
def test_estimation_ahead_it_cannot_run_is_refused_naming_what_is_missing(controller, guard,
                                                                          estimator, coupling,
                                                                          refused):
    with pytest.raises(ValueError) as info:
        _run(_ScriptedPlant([0.0] * 5), controller, 5, coupling=coupling, guard=guard,
             estimator=estimator, estimation_ahead=True)
    assert str(info.value) == refused


def test_estimation_ahead_runs_with_a_guard_of_both_feeds_or_of_none():
    for guard in (_RowGuard(), _RefusingGuard(), None):
        rec = _run(_ScriptedPlant([0.0] * 12), _AheadController(), 12, coupling="delayed",
                   guard=guard, estimator=_CountingEstimator(v_lag_samples=0),
                   estimation_ahead=True)
        assert rec.complete


def test_an_estimator_without_v_lag_samples_is_fed_lagged_rows():
    rec = _run(_ScriptedPlant([0.0] * 12), _ScriptedController(), 12, estimator=_NoLagEstimator())
    assert rec.complete


def test_the_masters_defaults_hand_on_every_10_samples_and_stop_beyond_200_um():
    rec = run_master(_ScriptedPlant([0.0] * 25), _ScriptedController(), np.zeros(25),
                     sample_time_s=T_S, steps=25, model=G0, estimator=_CountingEstimator())
    assert rec.models_in_use == [(0, G0), (10, _model(10)), (20, _model(20))]
    rec = run_master(_ScriptedPlant([199.0, 200.25]), _ScriptedController(), np.zeros(2),
                     sample_time_s=T_S, steps=2, model=G0)  # y_true 199.5, then 200.75 um
    assert rec.complete is False and rec.steps_done == 2
    assert rec.message.startswith("run diverged at t = 0.001 s: y = 200.25 um (limit |y| <= 200 ")


def test_the_run_holds_blas_to_one_thread_and_frees_it_after():
    from threadpoolctl import threadpool_info

    def blas_threads():
        return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]

    seen = []

    class Controller(_ScriptedController):
        def command(self, r_future_um, y_um, r_score_um=None):
            seen.append(blas_threads())
            return 0.0

    before = blas_threads()
    _run(_ScriptedPlant([0.0] * 2), Controller(), 2)
    assert seen and all(threads == [1] * len(before) for threads in seen)
    assert blas_threads() == before


@pytest.mark.parametrize("estimates, expected", [
    ([(0, 1), (2, 2)], [1, 1, 2]),  # written from row 0: held from it
    ([(1, 1), (4, 2)], [None, 1, 1, 1, 2]),  # NaN before the first, the last row written
])
def test_each_estimate_is_held_until_the_next_and_nan_before_the_first(estimates, expected):
    steps = len(expected)
    rec = _record(steps, steps)
    record_estimation(rec, G0, [], [(k, _model(m)) for k, m in estimates], 0)
    for row, m in zip(rec.estimate_columns, expected):
        if m is None:
            assert np.isnan(row).all()
        else:
            np.testing.assert_array_equal(row, model_columns(_model(m)))
