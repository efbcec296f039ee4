"""The default estimator on a stage at rest: noise alone moves nothing (the excitation test of
``cosim.estimators.kalman``), in the float64 reference and the shipped ONNX file (the controller
FMU's C filter: tests/test_interop.py); data that do excite the stage still move it, and a
noiseless run is never refused a block."""

from __future__ import annotations

import numpy as np
import pytest

from cosim.estimators import kalman as kf
from cosim.estimators.registry import KALMAN_ONNX
from cosim.plant.data import PlantModel, load_plant_set

G0 = load_plant_set().nominal
G0_COEFFICIENTS = np.array([G0.b1, G0.b0, G0.a1, G0.a0])


def _coefficients(model):
    return np.array([model.b1, model.b0, model.a1, model.a0])


def _feed(estimator, y_um, v_volt):
    model = None
    for y, v in zip(y_um, v_volt):
        model = estimator.update(float(y), float(v))
    return _coefficients(model)


def _at_rest(noise_um, samples, seed):
    return noise_um * np.random.default_rng(seed).standard_normal(samples), np.zeros(samples)


@pytest.mark.parametrize("make", [
    lambda noise: kf.KalmanReference(G0, noise_std_um=noise),
    lambda noise: kf.KalmanEstimator(KALMAN_ONNX, noise_std_um=noise),
], ids=["reference", "onnx"])
@pytest.mark.parametrize("noise_um", [0.001, 0.002])
def test_three_seconds_of_sensor_noise_leave_the_estimate_at_g0(make, noise_um):
    """Measured before the test existed: a1 moved by up to 30 % (bench_kalman_rest.py)."""
    for seed in (1, 2, 3):
        got = _feed(make(noise_um), *_at_rest(noise_um, 3000, seed))
        np.testing.assert_allclose(got, G0_COEFFICIENTS, rtol=1e-6)


def test_a_declared_noise_on_noiseless_data_at_rest_moves_nothing_either():
    got = _feed(kf.KalmanEstimator(KALMAN_ONNX, noise_std_um=0.001), np.zeros(1000), np.zeros(1000))
    np.testing.assert_allclose(got, G0_COEFFICIENTS, rtol=1e-6)


def test_a_stage_that_moves_still_moves_the_estimate():
    """A plant with 1.5 times G0's gain under a voltage step and 2 nm of noise: the excited
    blocks pass the test and the filter's gain rises towards the plant's."""
    import control

    plant = control.c2d(control.tf([1.5 * G0.b1, 1.5 * G0.b0], [1.0, G0.a1, G0.a0]), 1e-3, "zoh")
    t = np.arange(600) * 1e-3
    v = np.where(t >= 0.1, 0.5, 0.0)
    _, y = control.forced_response(plant, T=t, U=v)
    y = y + 0.002 * np.random.default_rng(4).standard_normal(t.size)
    v_lagged = np.concatenate([[0.0], v[:-1]])  # update(y(t_k), v(t_k-1))
    got = _feed(kf.KalmanEstimator(KALMAN_ONNX, noise_std_um=0.002), y, v_lagged)
    dc_gain = got[1] / got[3]
    assert dc_gain / (G0.b0 / G0.a0) > 1.2


def test_the_excitation_is_the_energy_of_the_filtered_output_increments():
    settings = kf.KalmanSettings(G0, noise_std_um=0.002)
    rows = np.column_stack([np.sin(np.arange(10) * 0.3), np.zeros(10)])
    regression, _ = kf.filter_block(settings, rows, np.array([0.1, 0.05, 0.0, 0.0]))
    yf = np.concatenate([[0.1], regression[:, 0]])  # yf(-1), yf(0) .. yf(9)
    assert kf.excitation(regression) == pytest.approx(float(np.sum(np.diff(yf) ** 2)), rel=1e-12)
    assert kf.KalmanSettings(G0, noise_std_um=0.0).excitation_min_um2 == 0.0
    # the bound: EXCITATION_MIN times the noise's share, 2 s^2 (1 - alpha) a row
    _, variance = kf.noise_gram_per_row(0.002, settings.lowpass_rad_s, 1e-3)
    assert settings.excitation_min_um2 == pytest.approx(
        kf.EXCITATION_MIN * 10 * 2.0 * variance * (1.0 - settings.alpha), rel=1e-12)


def test_without_a_known_noise_no_block_is_skipped():
    """A stage held still at 10 um, no noise declared: every block is used (each one's
    increments are a sum of squares >= the bound 0), so the filter equals a filter without the
    test: the same state as a run whose bound is forced below any figure."""
    settings = kf.KalmanSettings(G0, noise_std_um=0.0)
    rows = np.column_stack([np.full(10, 10.0), np.full(10, 10.0 * G0.a0 / G0.b0)])
    state = forced = settings.initial_state()
    forced_settings = kf.KalmanSettings(G0, noise_std_um=0.0)
    forced_settings.excitation_min_um2 = -np.inf
    for _ in range(50):
        state = kf.block_update(settings, state, rows)
        forced = kf.block_update(forced_settings, forced, rows)
    np.testing.assert_array_equal(state, forced)


def test_the_reference_skips_a_block_of_infinite_output():
    """(Non-finite samples never reach the filter in the loop: the estimators refuse them.)"""
    settings = kf.KalmanSettings(G0, noise_std_um=0.002)
    state = settings.initial_state()
    rows = np.column_stack([np.full(10, np.inf), np.zeros(10)])
    with np.errstate(invalid="ignore"):
        out = kf.block_update(settings, state, rows)
    np.testing.assert_array_equal(out[:4], state[:4])
    np.testing.assert_array_equal(out[4:20], (state[4:20].reshape(4, 4) + settings.q).reshape(-1))


# ----------------------------------------------------------------------------------------------
# the float64 reference, piece by piece (from a mutation run of cosim/estimators/kalman.py)

_MODELS = [
    G0,
    PlantModel("complex", 150.0, 3.0e5, 300.0, 6.0e4),           # a1^2/4 - a0 < 0
    PlantModel("near critical +", 150.0, 3.0e5, 2 * np.sqrt(4.0e4 + 0.5), 4.0e4),  # disc 0.5
    PlantModel("near critical -", 150.0, 3.0e5, 2 * np.sqrt(4.0e4 - 0.5), 4.0e4),  # disc -0.5
]


@pytest.mark.parametrize("model", _MODELS, ids=lambda m: m.name)
def test_the_equation_error_coefficients_are_the_zoh_arx_of_the_model(model):
    """Both forms (vectorised, and the guard's scalar one) against python-control's ZOH of the
    model: [1, a1d, a2d, -b1d, -b2d] of A(q) y = B(q) v; near critical damping (a1^2/4 - a0 =
    +-0.5, where the real and complex branches meet) as well as far from it."""
    import control

    discrete = control.c2d(control.tf([model.b1, model.b0], [1.0, model.a1, model.a0]), 1e-3, "zoh")
    den = np.asarray(discrete.den[0][0], float)
    num = np.asarray(discrete.num[0][0], float)
    num = np.concatenate([np.zeros(3 - num.size), num])
    expected = np.array([1.0, den[1] / den[0], den[2] / den[0], -num[1] / den[0], -num[2] / den[0]])
    x = kf.log_coefficients(model)
    np.testing.assert_allclose(kf.equation_error_coefficients(x, 1e-3), expected, rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(kf.equation_error_coefficients_one(x, 1e-3), expected, rtol=1e-9,
                               atol=1e-12)


def test_model_from_log_names_its_model():
    x = kf.log_coefficients(G0)
    assert kf.model_from_log(x).name == "G_est"
    assert kf.model_from_log(x, "mine").name == "mine"
    np.testing.assert_allclose(_coefficients(kf.model_from_log(x)), G0_COEFFICIENTS, rtol=1e-15)


def test_the_reference_takes_its_sample_time_and_keeps_its_settings():
    reference = kf.KalmanReference(G0, 2e-3, noise_std_um=0.003)
    settings = reference.settings
    assert settings.sample_time_s == 2e-3 and settings.nominal is G0
    assert settings.noise_std_um == 0.003 and settings.alpha == pytest.approx(np.exp(-0.4))


def test_a_sample_that_is_not_finite_is_refused_naming_both_values():
    reference = kf.KalmanReference(G0)
    for y, v in ((float("nan"), 0.0), (0.0, float("inf"))):
        with pytest.raises(ValueError) as caught:
            reference.update(y, v)
        assert str(caught.value) == f"estimator: non-finite sample (y_um={y!r}, v_volt={v!r})"


def test_complete_rows_equal_the_lagged_feed_one_sample_later():
    """v_lag_samples = 0 takes (y(t_k), v(t_k)); 1 takes (y(t_k), v(t_k-1)): fed the same rows,
    the two filters hold the same state once the lagged one has its row."""
    rng = np.random.default_rng(6)
    y, v = np.cumsum(rng.standard_normal(301)) * 0.01, rng.standard_normal(301)
    complete = kf.KalmanReference(G0, v_lag_samples=0)
    lagged = kf.KalmanReference(G0, v_lag_samples=1)
    for k in range(300):
        complete.update(float(y[k]), float(v[k]))
        lagged.update(float(y[k]), float(v[k - 1]) if k else 0.0)
    lagged.update(float(y[300]), float(v[299]))
    assert complete.blocks == lagged.blocks == 30
    np.testing.assert_array_equal(complete.state, lagged.state)
    assert not np.allclose(complete.state[:4], kf.log_coefficients(G0))


def test_a_block_not_used_still_carries_the_filter_tail_on():
    """The skipped block's low-pass tail is the one filter_block leaves, so the next block
    starts from the filtered signal, not from a stale or empty tail."""
    settings = kf.KalmanSettings(G0, noise_std_um=0.002)
    state = settings.initial_state()
    rows = np.column_stack([0.002 * np.random.default_rng(7).standard_normal(10), np.zeros(10)])
    out = kf.block_update(settings, state, rows)
    _, tail = kf.filter_block(settings, rows, state[20:24])
    np.testing.assert_array_equal(out[:4], state[:4])  # the block was skipped
    np.testing.assert_array_equal(out[20:24], tail)
    assert np.any(tail != 0.0)


def test_a_block_of_zeros_without_a_known_noise_leaves_the_state_unmoved():
    """No noise declared, y = v = 0: the block passes the test (its bound is 0), its gradient is
    zero, and so is the step: the share of a zero step is 1 (not a division by zero), x stays."""
    settings = kf.KalmanSettings(G0, noise_std_um=0.0)
    state = settings.initial_state()
    out = kf.block_update(settings, state, np.zeros((10, 2)))
    np.testing.assert_array_equal(out[:4], state[:4])
    assert np.all(np.isfinite(out))


def test_a_batch_holding_a_critically_damped_model_gives_each_row_its_own_coefficients():
    """The vectorised form takes its general path (a w T below 1e-8 in the batch): each row
    must still equal that model alone, the near-critical one (w = 0.71 rad/s) included."""
    near = kf.log_coefficients(_MODELS[2])
    critical = np.log([150.0, 3.0e5, 400.0, 4.0e4])  # a1^2 / 4 - a0 = 0 to rounding
    batch = kf.equation_error_coefficients(np.vstack([near, critical, kf.log_coefficients(G0)]),
                                           1e-3)
    for row, x in zip(batch, (near, critical, kf.log_coefficients(G0))):
        np.testing.assert_allclose(row, kf.equation_error_coefficients_one(x, 1e-3), rtol=1e-12,
                                   atol=1e-15)


def test_a_critically_damped_model_has_finite_coefficients_in_both_forms():
    """x = (0, 0, 0, log 0.25): a1^2 / 4 = a0 exactly, w = 0 (the limit T of sin(wT) / w is
    taken, not a division by zero), in the scalar form and in a batch through the general
    path, both equal to python-control's ZOH of (s + 1) / (s + 0.5)^2 and of dtype float64."""
    import control

    x = np.array([0.0, 0.0, 0.0, np.log(0.25)])
    assert np.exp(x[2]) ** 2 / 4.0 == np.exp(x[3])
    discrete = control.c2d(control.tf([1.0, 1.0], [1.0, 1.0, 0.25]), 1e-3, "zoh")
    den, num = np.asarray(discrete.den[0][0], float), np.asarray(discrete.num[0][0], float)
    expected = np.array([1.0, den[1] / den[0], den[2] / den[0], -num[0] / den[0],
                         -num[1] / den[0]])
    one = kf.equation_error_coefficients_one(x, 1e-3)
    batch = kf.equation_error_coefficients(np.vstack([x, kf.log_coefficients(G0)]), 1e-3)
    assert batch.dtype == np.float64 and np.all(np.isfinite(batch)) and np.all(np.isfinite(one))
    np.testing.assert_allclose(one, expected, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(batch[0], expected, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("make", [
    lambda: kf.KalmanReference(G0),
    lambda: kf.KalmanEstimator(KALMAN_ONNX),
], ids=["reference", "onnx"])
def test_the_estimate_returned_is_the_state_of_the_block_just_completed(make):
    """The sample that completes a block returns the model of the state that block left, not
    the one before it: an estimate taken before the block is run would reach the controllers
    one block (10 ms) late, and the first excited block would return G0 unchanged."""
    rng = np.random.default_rng(8)
    y, v = np.cumsum(rng.standard_normal(40)) * 0.01, rng.standard_normal(40)
    estimator = make()
    moved = 0
    for k in range(40):
        before = estimator.blocks
        model = estimator.update(float(y[k]), float(v[k]))
        np.testing.assert_array_equal(kf.log_coefficients(model),
                                      kf.log_coefficients(kf.model_from_log(estimator.state[:4])))
        if estimator.blocks > before:
            moved += int(not np.allclose(_coefficients(model), G0_COEFFICIENTS, rtol=1e-9))
    assert estimator.blocks == 3 and moved >= 1  # 39 complete rows: blocks at rows 10, 20, 30


def test_a_negative_block_error_weighs_as_none():
    """The noise-compensated Gram is indefinite, so a block's squared equation error c' G c can
    come out below 0: it is read as 0 (full weight), not by its magnitude (which would weigh a
    block down for an error it does not have)."""
    assert kf.robust_weight(-100.0, 1.0) == 1.0
    assert kf.robust_weight(9.0, 1.0) == 1.0  # z = 3, the threshold itself
    assert kf.robust_weight(36.0, 1.0) == pytest.approx(kf.ROBUST_KAPPA / 6.0)
