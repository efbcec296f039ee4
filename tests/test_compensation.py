"""Delay compensation: a controller one sample ahead of a Jacobi master's exchange delay."""

import numpy as np
import pytest

from cosim.errors import UserError
from cosim.interop.controller_fmu import default_design
from cosim.loop.compensation import DelayCompensator
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.loop.signals import Sine, Square, Step
from cosim.loop.supervisor import Supervisor, discrete_arx
from cosim.paths import SCENARIOS_DIR

T_S = 1e-3
DESIGN = default_design()


def _loop(reference, steps, *, delayed, compensated, gain=1.0, pole=1.0, measure_first=False,
          **options):
    """The supervisor on an ARX plant (G0's ZOH form, b1d scaled by ``gain``, a1d by ``pole``);
    ``measure_first``: the master calls the compensator's ``measure`` before each ``command``
    (as ``run_master`` does), else ``command`` alone."""
    controller = Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal, **options)
    if compensated:
        controller = DelayCompensator(controller, T_S)
    span = controller.lookahead_samples + 1
    r = reference.samples(np.arange(steps + span) * T_S)
    a1d, a2d, b1d, b2d = discrete_arx(DESIGN.nominal, T_S)
    y = y1 = v1 = v_held = 0.0
    out_y, out_c = np.zeros(steps), np.zeros(steps, dtype=int)
    for k in range(steps):
        if k == 0 and compensated and delayed:  # v(0), over the first step (as run_master)
            v_held = controller.initial_voltage(r[:span], y)
        if measure_first:
            controller.measure(r[k: k + span], y)
        v_cmd = controller.command(r[k: k + span], y)
        v = v_held if delayed else v_cmd
        v_held = v_cmd
        out_y[k], out_c[k] = y, controller.active_controller
        y, y1, v1 = -pole * a1d * y - a2d * y1 + gain * b1d * v + b2d * v1, y, v
    return out_y, out_c


@pytest.mark.parametrize("reference", [Square(), Sine(), Step(), Sine(offset_um=20.0)],
                         ids=["square", "sine", "step_at_0", "sine_offset"])
@pytest.mark.parametrize("options", [{}, {"integrator": "velocity"},
                                     {"decision": "slot_boundary", "switch_hysteresis": 0.05}],
                         ids=["shared", "velocity", "slot_boundary"])
def test_compensated_delayed_loop_is_the_direct_loop_when_the_model_is_the_plant(reference,
                                                                                  options):
    steps = 3000
    y_direct, c_direct = _loop(reference, steps, delayed=False, compensated=False, **options)
    y_comp, c_comp = _loop(reference, steps, delayed=True, compensated=True, **options)
    assert np.max(np.abs(y_direct)) > 9.0
    assert np.max(np.abs(y_comp - y_direct)) <= 1e-9
    # at step k the compensated controller has decided sample k + 1
    np.testing.assert_array_equal(c_comp[:-1], c_direct[1:])


@pytest.mark.parametrize("reference", [Step(), Sine(offset_um=20.0)], ids=["step_at_0",
                                                                        "sine_offset"])
def test_a_loop_that_does_not_start_on_its_reference_gets_v0_over_the_first_step(reference):
    """r(0) != y(0): the direct loop's v(0) is not 0, and the compensator hands it on before
    the first step (without it the plant got 0 there and the whole response came a sample
    late); the state stays the one before sample 0, so its first command is v(1)."""
    steps = 40
    y_direct, _ = _loop(reference, steps, delayed=False, compensated=False)
    controller = DelayCompensator(Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal), T_S)
    direct = Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal)
    span = controller.lookahead_samples + 1
    r = reference.samples(np.arange(span + 1) * T_S)
    v0_direct = direct.command(r[:span - 1], 0.0)
    assert abs(v0_direct) > 0.5
    assert controller.initial_voltage(r[:span], 0.0) == v0_direct
    y_late, _ = _loop(reference, steps, delayed=True, compensated=False)
    assert np.max(np.abs(y_late - y_direct)) > 0.1


def test_compensation_with_an_off_nominal_plant_leaves_a_small_residual():
    steps = 3000
    kwargs = dict(gain=0.9, pole=1.001)
    y_direct, _ = _loop(Square(), steps, delayed=False, compensated=False, **kwargs)
    y_comp, _ = _loop(Square(), steps, delayed=True, compensated=True, **kwargs)
    y_delayed, _ = _loop(Square(), steps, delayed=True, compensated=False, **kwargs)
    assert np.max(np.abs(y_delayed - y_direct)) > 0.1
    assert np.max(np.abs(y_comp - y_direct)) < 0.01


@pytest.mark.parametrize("options", [{}, {"integrator": "velocity"}], ids=["shared", "velocity"])
def test_command_alone_is_measure_then_command_on_a_plant_the_model_misses(options):
    """``command`` without the master's ``measure`` first samples k again itself, at every
    step: off nominal (where the prediction of y(k) misses, so sampling again matters) the two
    ways give the same run, bit for bit."""
    kwargs = dict(gain=1.3, pole=0.999, delayed=True, compensated=True, **options)
    y_alone, c_alone = _loop(Square(), 3000, **kwargs)
    y_measured, c_measured = _loop(Square(), 3000, measure_first=True, **kwargs)
    assert np.max(np.abs(y_alone)) > 9.0
    np.testing.assert_array_equal(y_alone, y_measured)
    np.testing.assert_array_equal(c_alone, c_measured)
    # and sampling again does matter here: a compensator that skipped it would differ
    skipped = DelayCompensator(Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal, **options),
                               T_S)
    skipped.measure = lambda r, y: None
    skipped._measured = True
    span = skipped.lookahead_samples + 1
    r = Square().samples(np.arange(3000 + span) * T_S)
    a1d, a2d, b1d, b2d = discrete_arx(DESIGN.nominal, T_S)
    y = y1 = v1 = v_held = 0.0
    y_skipped = np.zeros(3000)
    for k in range(3000):
        if k == 0:
            v_held = skipped.initial_voltage(r[:span], y)
        v_cmd = skipped.command(r[k: k + span], y)
        skipped._measured = True
        v, v_held = v_held, v_cmd
        y_skipped[k] = y
        y, y1, v1 = -0.999 * a1d * y - a2d * y1 + 1.3 * b1d * v + b2d * v1, y, v
    assert np.max(np.abs(y_skipped - y_alone)) > 1e-3


def test_a_fresh_compensator_predicts_with_nothing_applied_and_then_with_v0():
    """The one-sample prediction y(k+1) from y(k), y(k-1) and the voltages over the last two
    steps: before anything is applied those are 0 V (a master that hands on no v(0)); after
    :meth:`initial_voltage`, v(0) over the first step."""
    a1d, a2d, b1d, b2d = discrete_arx(DESIGN.nominal, T_S)
    fresh = DelayCompensator(Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal), T_S)
    assert fresh.predict_um(2.0) == -a1d * 2.0
    assert fresh.predict_um(3.0) == -a1d * 3.0 - a2d * 2.0 + (3.0 - (-a1d * 2.0))
    started = DelayCompensator(Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal), T_S)
    span = started.lookahead_samples + 1
    v0 = started.initial_voltage(Step(final_um=5.0).samples(np.arange(span) * T_S), 0.0)
    assert v0 > 0.1
    assert started.predict_um(0.0) == b1d * v0


def test_scenario_delay_compensation_needs_the_delayed_coupling():
    scenario = load_scenario(SCENARIOS_DIR / "square_cs.toml")
    assert with_overrides(scenario, {"coupling": "delayed",
                                     "delay_compensation": True}).delay_compensation
    with pytest.raises(UserError, match="delay_compensation = true with coupling = 'direct'"):
        with_overrides(scenario, {"delay_compensation": True})
    # the loop delay Cpre's sampled design is made for: the compensated loop is the direct one
    assert scenario.loop_delay_samples == 0
    assert with_overrides(scenario, {"coupling": "delayed"}).loop_delay_samples == 1
    assert with_overrides(scenario, {"coupling": "delayed",
                                     "delay_compensation": True}).loop_delay_samples == 0
    with pytest.raises(UserError, match="expected true or false"):
        with_overrides(scenario, {"coupling": "delayed", "delay_compensation": 1})


def test_the_compensator_is_a_controller_one_sample_further_ahead():
    from cosim.loop import interfaces

    inner = Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal)
    compensator = DelayCompensator(inner, T_S)
    assert isinstance(compensator, interfaces.Controller)
    assert compensator.lookahead_samples == inner.lookahead_samples + 1


# --- M.E. under the compensation: the estimation one sample ahead --------------------------

def _drift_case(plant_case, ref, configuration="me", **overrides):
    from cosim.drift import load_suite, suite_scenario

    return with_overrides(suite_scenario(load_suite(), plant_case, ref, configuration,
                                         plant_kind="lti"),
                          {"precompensator.enabled": False, "duration_s": 2.5, **overrides})


def _direct_and_compensated(scenario, least_updates: int):
    """The direct run and the compensated delayed run of ``scenario``: the direct one makes at
    least ``least_updates`` model updates, and both make the same updates and refusals."""
    from cosim.loop.runner import simulate

    direct = simulate(scenario)
    compensated = simulate(with_overrides(scenario, {"coupling": "delayed",
                                                     "delay_compensation": True}))
    assert direct.metrics["model_updates"] >= least_updates
    for key in ("model_updates", "rejected_estimates"):
        assert compensated.metrics[key] == direct.metrics[key], key
    return direct, compensated


@pytest.mark.parametrize("plant_case,ref,tolerance_um", [("poles_complex", "square", 0.1),
                                                        ("gain_x1.5", "sine2", 0.01)])
def test_compensated_me_loop_is_the_direct_me_loop(plant_case, ref, tolerance_um):
    """The master feeds the estimator and the guard a sample ahead, and hands an accepted estimate
    on between the compensator's sample k and sample k + 1: the same updates and refusals as the
    direct loop (none for the sample after the run), and y within 0.1 um on a drift case far
    from G0 (measured 0.038 um; 0.19 um when the estimator took its rows at the usual sample, a
    step behind the direct loop), 0.01 um on one with 207 refusals (measured 0.001 um)."""
    from cosim.loop.runner import simulate

    scenario = _drift_case(plant_case, ref)
    direct, compensated = _direct_and_compensated(scenario, least_updates=3)
    a, b = direct.timeseries, compensated.timeseries
    # the model in use changes at the same samples
    np.testing.assert_array_equal(np.flatnonzero(np.diff(a["k"])), np.flatnonzero(np.diff(b["k"])))
    assert np.max(np.abs(a["y_um"] - b["y_um"])) <= tolerance_um
    uncompensated = simulate(with_overrides(scenario, {"coupling": "delayed"})).timeseries
    assert np.max(np.abs(uncompensated["y_um"] - a["y_um"])) > 5 * tolerance_um


def test_on_the_studys_ramp_the_compensated_loop_parts_only_at_a_flipped_decision():
    """ramp20_me_cs as shipped (LTI plant): the compensated loop follows the direct one to
    1e-3 um (measured 6.9e-4 um) until the two first run another PI: at 1.021 s, 21 samples
    after the redraw at 1.0 s and one after the second model update since, with the model in
    use still off the new plant (the compensator predicts y(k + 1) with it). From there they
    part, by up to 0.2 um (docs/artifacts.md; measured 0.205 um), with whole-run RMSEs within
    2 % of each other (measured 0.1550 / 0.1567 um)."""
    from cosim.loop.runner import simulate

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "ramp20_me_cs.toml"),
                              {"plant.kind": "lti"})
    direct, compensated = _direct_and_compensated(scenario, least_updates=3)
    a, b = direct.timeseries, compensated.timeseries
    # the compensated master records sample k + 1's PI at step k
    other_pi = np.flatnonzero(b["controller"][:-1] != a["controller"][1:]) + 1
    assert other_pi.size, "the loops never run another PI"
    parted = int(other_pi[0])
    assert parted == 1021, parted  # the sample docs/artifacts.md names
    redraws = np.flatnonzero(np.diff(a["plant_index"])) + 1
    assert 1000 in redraws and not np.any((redraws > 1000) & (redraws <= parted))
    dy = np.abs(a["y_um"] - b["y_um"])
    assert dy[:parted].max() <= 1e-3
    assert dy.max() > 0.1  # the figure docs/artifacts.md gives: the day it shrinks, re-measure
    assert compensated.metrics["rmse_um"] == pytest.approx(direct.metrics["rmse_um"], rel=0.02)


CPRE_CASES = {"study-sine2": ("study", "sine2", {}, 5e-4),
              "gain_x1.5-sine2": ("gain_x1.5", "sine2", {}, 0.005),
              "per-controller": ("poles_apart", "sine2", {"precompensator.bank": "per_controller"},
                                 2e-3)}


@pytest.mark.parametrize("case", list(CPRE_CASES))
def test_compensated_cpre_loop_is_the_direct_cpre_loop(case):
    """With Cpre the compensator runs the pre-compensator as part of the state it computes again
    (sample k filters r(k) from Cpre's state after sample k-1, with the Cpre of the PI active
    then; sample k + 1 from the state after k, with the design of an estimate just handed on):
    the direct loop's updates and refusals, Cpre r within 1e-4 um and y within the case's
    tolerance (measured 1.9e-4, 1.3e-3 and 6.0e-4 um against 5e-4, 5e-3 and 2e-3; the
    uncompensated delayed loop is 0.11 to 0.39 um off, and a compensator that drops its
    correction by the last prediction error 1.1e-3, 7.2e-3 and 8.5e-2 um: each case fails it);
    the record's Cpre r is the compensator's, not r; the sampled design is made for the direct
    loop, not the delayed one."""
    from cosim.loop.runner import simulate

    plant_case, ref, overrides, tolerance_um = CPRE_CASES[case]
    scenario = _drift_case(plant_case, ref, **{"precompensator.enabled": True, "duration_s": 1.5,
                                               **overrides})
    direct, compensated = _direct_and_compensated(scenario, least_updates=2)
    a, b = direct.timeseries, compensated.timeseries
    assert np.max(np.abs(a["r_filtered_um"] - a["r_um"])) > 0.1  # Cpre acts
    assert np.max(np.abs(a["r_filtered_um"] - b["r_filtered_um"])) <= 1e-4
    assert np.max(np.abs(a["y_um"] - b["y_um"])) <= tolerance_um
    assert compensated.metrics["rmse_um"] == pytest.approx(direct.metrics["rmse_um"], rel=0.02)
    uncompensated = simulate(with_overrides(scenario, {"coupling": "delayed"})).timeseries
    assert np.max(np.abs(uncompensated["y_um"] - a["y_um"])) > 20 * tolerance_um


class _DriftingEstimate:
    """Complete rows (v_lag_samples 0); call n returns G0 with b1 scaled by 1 + 1e-4 n, so
    each estimate names the sample it was made at."""

    v_lag_samples = 0

    def __init__(self):
        self.calls = 0

    def update(self, y_um, v_volt):
        self.calls += 1
        g0 = DESIGN.nominal
        return g0.__class__("drift", g0.b1 * (1.0 + 1e-4 * self.calls), g0.b0, g0.a1, g0.a0)

    def reset(self):
        self.calls = 0


def test_an_estimate_made_ahead_is_recorded_at_the_sample_it_is_handed_on_for():
    """M.E. one sample ahead: the estimate of step k serves sample k + 1, where the model in use
    changes; its columns are recorded from that sample too (every 10th, first at 10), so the
    estimate and the model in use agree at every hand-on, as in the direct loop."""
    from cosim.loop.master import run_master
    from cosim.plant.interface import PlantConfig
    from cosim.plant.lti import LtiPlant

    steps = 100
    controller = DelayCompensator(Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal), T_S)
    r = Square().samples(np.arange(steps + controller.lookahead_samples) * T_S)
    plant = LtiPlant(PlantConfig(plants=(DESIGN.nominal,), active_index=1))
    rec = run_master(plant, controller, r, sample_time_s=T_S, steps=steps,
                     model=DESIGN.nominal, estimator=_DriftingEstimate(), coupling="delayed",
                     estimation_ahead=True, update_period_samples=10)
    assert rec.complete and rec.model_updates == 9  # samples 10, 20, ..., 90
    est_k, model_k = rec.estimate_columns[:, 3], rec.model_columns[:, 3]
    assert np.all(np.isnan(est_k[:10])) and not np.isnan(est_k[10])
    np.testing.assert_array_equal(est_k[10:], model_k[10:])
    assert [k for k, _ in rec.models_in_use] == list(range(0, 100, 10))


def test_the_master_refuses_a_second_prefilter_beside_the_compensators():
    from cosim.loop.controllers import PrecompensatorBank
    from cosim.loop.master import run_master
    from cosim.plant.lti import LtiPlant

    def bank(lookahead):
        return PrecompensatorBank(lambda model, kp, ki: [], 2.0, T_S, lookahead)

    inner = Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal)
    compensator = DelayCompensator(inner, T_S, bank(inner.lookahead_samples))
    with pytest.raises(ValueError, match="filtered twice"):
        run_master(LtiPlant.__new__(LtiPlant), compensator, np.zeros(50), sample_time_s=T_S,
                   steps=10, model=DESIGN.nominal, prefilter=bank(compensator.lookahead_samples),
                   coupling="delayed")


def test_an_estimator_given_under_the_compensation_must_take_complete_rows():
    from cosim.estimators.runtime import NominalEstimator
    from cosim.loop.runner import simulate

    scenario = _drift_case("gain_x1.5", "sine2", coupling="delayed", delay_compensation=True,
                           duration_s=0.1)
    with pytest.raises(UserError, match="v_lag_samples = 0, NominalEstimator has 1"):
        simulate(scenario, estimator=NominalEstimator())
    assert simulate(scenario, estimator=NominalEstimator(v_lag_samples=0)).metrics[
        "model_updates"] == 0  # G0 itself: no change worth an update
    # and without the compensation, the usual feed only
    direct = with_overrides(scenario, {"delay_compensation": False, "coupling": "direct"})
    with pytest.raises(UserError, match="complete rows .v_lag_samples = 0., which the master "
                                        "feeds only with delay_compensation"):
        simulate(direct, estimator=NominalEstimator(v_lag_samples=0))


def test_the_master_refuses_estimation_ahead_it_cannot_run():
    from cosim.estimators.runtime import NominalEstimator
    from cosim.loop.master import run_master

    supervisor = Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal)
    compensator = DelayCompensator(Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal), T_S)
    rows = NominalEstimator(DESIGN.nominal, v_lag_samples=0)
    lagged = NominalEstimator(DESIGN.nominal)
    reference = np.zeros(20)
    cases = [(compensator, rows, "direct", "coupling 'delayed'"),
             (supervisor, rows, "delayed", "with measure"),
             (compensator, lagged, "delayed", "v_lag_samples = 0")]
    for controller, estimator, coupling, message in cases:
        with pytest.raises(ValueError, match=message):
            run_master(None, controller, reference, sample_time_s=T_S, steps=10,
                       model=DESIGN.nominal, estimator=estimator, coupling=coupling,
                       estimation_ahead=True)
    with pytest.raises(ValueError, match="only with estimation_ahead"):
        run_master(None, supervisor, reference, sample_time_s=T_S, steps=10,
                   model=DESIGN.nominal, estimator=rows)


class Plant:
    """A plant the oracle reads: the nominal model, its reads counted."""

    reads = 0

    def true_model(self):
        Plant.reads += 1
        return DESIGN.nominal


def test_the_oracle_ahead_reads_the_plant_for_the_next_hand_on():
    from cosim.estimators.oracle import OracleEstimator

    for lag, read_at in ((1, [0, 5, 10]), (0, [4, 9])):
        oracle, seen = OracleEstimator(Plant(), 5, v_lag_samples=lag), []
        for k in range(12):
            before = Plant.reads
            oracle.update(0.0, 0.0)
            if Plant.reads > before:
                seen.append(k)
        assert seen == read_at, lag


def test_the_oracle_reads_every_ten_samples_by_default_and_refuses_what_it_cannot_use():
    from cosim.estimators.oracle import OracleEstimator

    oracle, seen = OracleEstimator(Plant()), []
    for k in range(25):
        before = Plant.reads
        assert oracle.update(0.0, 0.0) is DESIGN.nominal  # read at the first call (lag 1)
        if Plant.reads > before:
            seen.append(k)
    assert seen == [0, 10, 20]
    ahead = OracleEstimator(Plant(), 5, v_lag_samples=0)
    assert [ahead.update(0.0, 0.0) for _ in range(4)] == [None] * 4  # nothing read yet
    assert ahead.update(0.0, 0.0) is DESIGN.nominal
    ahead.reset()
    assert ahead.update(0.0, 0.0) is None
    with pytest.raises(ValueError, match=r"^v_lag_samples must be 0 \(simultaneous\) or 1 "
                                         r"\(last applied\)$"):
        OracleEstimator(Plant(), 5, v_lag_samples=2)
    with pytest.raises(UserError, match=r"^the oracle estimator needs a plant with "
                                        r"true_model\(\); object has none$"):
        OracleEstimator(object())


def test_a_complete_row_is_the_row_the_lagged_feed_completes_a_sample_later():
    from cosim.estimators.guard import RecentData

    rng = np.random.default_rng(3)
    y, v = rng.normal(size=60), rng.normal(size=60)
    lagged, rows = RecentData(window_rows=20), RecentData(window_rows=20)
    for k in range(60):
        lagged.observe(y[k], v[k - 1] if k else 0.0)
        rows.observe_row(y[k], v[k])
    lagged.observe(0.0, v[59])  # the lagged feed's row 59 completes at the next sample
    assert lagged.rows == rows.rows == 60
    np.testing.assert_array_equal(lagged.gram(), rows.gram())
