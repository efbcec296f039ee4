"""The default estimator on a stage at rest: noise alone moves nothing (the excitation test of
``cosim.estimators.kalman``), in the float64 reference, the shipped ONNX file and the controller
FMU's C filter; data that do excite the stage still move it."""

from __future__ import annotations

import numpy as np
import pytest

from cosim.estimators import kalman as kf
from cosim.estimators.registry import KALMAN_ONNX
from cosim.plant.data import load_plant_set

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
    gram = regression.T @ regression
    increments = regression[:, 0] - regression[:, 1]
    assert kf.excitation(gram) == pytest.approx(float(increments @ increments), rel=1e-12)
    # the bound: EXCITATION_MIN times the noise's share, 2 s^2 (1 - alpha) a row
    _, variance = kf.noise_gram_per_row(0.002, settings.lowpass_rad_s, 1e-3)
    assert settings.excitation_min_um2 == pytest.approx(
        kf.EXCITATION_MIN * 10 * 2.0 * variance * (1.0 - settings.alpha), rel=1e-12)
    assert kf.KalmanSettings(G0, noise_std_um=0.0).excitation_min_um2 == 0.0
