"""The windowed estimators' phase: the estimate the master hands on at sample k (k a multiple of
``update_period_samples``) is the estimator file's output for the rows k - L .. k - 1, whatever
the window length L, in Python and in the controller FMU's C least squares.

It was every period counted from the sample the window filled: with L not a multiple of the
period (``estimator_paper.onnx``, L = 3, or the shipped least squares, L = 1000, under an update
period of 7) the hand-on got a window up to a period old (7 samples for L = 3, 1 for L = 1000 at
a period of 7), so the estimate columns of ``timeseries.csv`` were not what the file gives for
the rows before them, which is what another toolchain reproduces with onnxruntime alone.
"""

import numpy as np
import onnxruntime as ort
import pytest

from cosim.estimators import runtime as es
from cosim.loop.runner import simulate
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.paths import MODELS_DIR, SCENARIOS_DIR

PAPER = MODELS_DIR / "estimator_paper.onnx"
LS = MODELS_DIR / "estimator.onnx"


def _rows(n, seed=0):
    rng = np.random.default_rng(seed)
    v = np.repeat(rng.uniform(-1.0, 2.0, n // 5 + 1), 5)[:n]
    y = np.cumsum(v) * 0.05 + rng.normal(0.0, 1e-3, n)
    return np.stack([y, v], -1)


def _file_params(path, windows):
    session = ort.InferenceSession(str(path))
    return session.run(["params"], {"history": np.asarray(windows, np.float32)})[0].astype(float)


@pytest.mark.parametrize("v_lag", [1, 0], ids=["lagged", "complete_rows"])
def test_the_estimate_at_a_hand_on_is_the_window_just_before_it(v_lag):
    """Fed as the master feeds it (v_lag 1: y(k) with v(k-1), k rows complete at sample k; v_lag
    0: complete rows, k + 1 at sample k, handed on at k + 1), the estimator returns at each
    hand-on the file's output for the rows just before it, for L = 3 with a period of 10."""
    rows = _rows(60)
    est = es.OnnxEstimator(PAPER, update_period_samples=10, v_lag_samples=v_lag)
    L = est.file.window_length
    assert L == 3
    handed = {}
    for k in range(len(rows)):
        v = rows[k - 1, 1] if v_lag == 1 else rows[k, 1]
        estimate = est.update(float(rows[k, 0]), float(v) if k or v_lag == 0 else 0.0)
        hand_on = k + (1 - v_lag)
        if hand_on % 10 == 0 and hand_on > 0:
            handed[hand_on] = estimate.poles_zero_gain()
    assert sorted(handed) == [10, 20, 30, 40, 50, 60][:len(handed)] and len(handed) >= 5
    expected = _file_params(PAPER, [rows[k - L:k] for k in sorted(handed)])
    np.testing.assert_allclose([handed[k] for k in sorted(handed)], expected, rtol=1e-6)


def _estimates_against_the_file(result, path, period):
    """The run's estimate columns at its hand-ons, and the file's output for the rows before."""
    ts = result.timeseries
    L = int(ort.InferenceSession(str(path)).get_modelmeta().custom_metadata_map["window_length"])
    rows = np.stack([ts["y_um"], ts["v_volt"]], -1)
    ks = [k for k in range(period, len(rows), period) if k >= L]
    recorded = np.stack([ts[c][ks] for c in ("est_p1_rad_s", "est_p2_rad_s", "est_z_rad_s",
                                             "est_k")], -1)
    return recorded, _file_params(path, [rows[k - L:k] for k in ks])


def test_timeseries_estimates_are_the_paper_file_s_output_for_the_rows_before():
    """What docs/artifacts.md tells another toolchain: the estimate columns of a run at row k are
    the file's output for rows k - L .. k - 1 of the same timeseries (they were rows k - 10 ..
    k - 8 with estimator_paper.onnx, 1e-3 relative off)."""
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"),
                              {"estimation.estimator": "onnx-paper", "estimation.guard": "nugap",
                               "plant.kind": "lti", "duration_s": 1.6})
    recorded, expected = _estimates_against_the_file(simulate(scenario), PAPER, 10)
    np.testing.assert_allclose(recorded, expected, rtol=1e-6)


def test_the_controller_fmu_fits_the_rows_before_each_hand_on_as_python():
    """The C least squares of the controller FMU under an update period of 7 (L = 1000): the
    estimates it hands on are the file's for the rows just before, and the Python loop's."""
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"),
                              {"estimation.estimator": "onnx", "estimation.guard": "nugap",
                               "estimation.update_period_samples": 7, "plant.kind": "lti",
                               "duration_s": 1.7})
    python = simulate(scenario)
    fmu = simulate(scenario, controller_kind="fmu")
    for result in (python, fmu):
        recorded, expected = _estimates_against_the_file(result, LS, 7)
        moving = expected[:, 3] > 0  # a window at rest gives k = 0 (z: the FMU's 0/0 is NaN)
        assert moving.sum() >= 25
        np.testing.assert_allclose(recorded[moving], expected[moving], rtol=1e-5)
    assert python.metrics["model_updates"] == fmu.metrics["model_updates"]
    np.testing.assert_allclose(fmu.timeseries["est_k"], python.timeseries["est_k"], rtol=1e-6)


@pytest.mark.parametrize("instrumental", [False, True], ids=["rls", "iv"])
def test_the_recursive_estimators_map_theta_at_multiples_of_the_period(instrumental):
    """RLS and IV map theta to a model when the count of complete rows is a multiple of the
    update period (min_rows 50, period 7: first at 56, then 63, 70, ...); they counted from
    min_rows (50, 57, 64, ...), so the master, handing on at multiples of 7, got an estimate up
    to 6 samples old."""
    kind = es.IvEstimator if instrumental else es.RlsEstimator
    est = kind(update_period_samples=7, min_rows=50)
    rows = _rows(120, seed=1)
    changed_at = []
    last = None
    for k in range(len(rows)):
        estimate = est.update(float(rows[k, 0]), float(rows[k - 1, 1]) if k else 0.0)
        if estimate is not last:
            changed_at.append(k)  # k rows complete at sample k
            last = estimate
    assert changed_at == list(range(56, 120, 7))


@pytest.mark.parametrize("name", ["rls", "iv", "kalman-numpy"])
def test_an_estimator_built_for_any_sample_time_runs_at_the_scenario_s(name):
    """The table's estimators that take any T are built with the scenario's: they were built
    with 1 ms whatever the scenario said (and the recursive ones with an update period of 10),
    so at T = 0.5 ms the Kalman filter's estimate had about half the plant's gain and a0."""
    from cosim.loop.runner import make_estimator_and_guard
    from cosim.plant.data import load_plant_set

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                              {"estimation.estimator": name, "sample_time_s": 5e-4,
                               "estimation.update_period_samples": 7})
    estimator, _ = make_estimator_and_guard(scenario, load_plant_set().nominal)
    if name == "kalman-numpy":
        assert estimator.settings.sample_time_s == 5e-4
    else:
        assert (estimator.sample_time_s, estimator.update_period_samples) == (5e-4, 7)


def test_the_numpy_kalman_filter_at_half_a_millisecond_estimates_the_plant():
    """Run at T = 0.5 ms on a fixed plant (the study's nominal), the float64 filter ends within
    3 % of its gain and a0 (it ended at 0.40 and 0.41 of them, mapping with T = 1 ms)."""
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                              {"estimation.estimator": "kalman-numpy", "sample_time_s": 5e-4,
                               "duration_s": 2.0, "plant.kind": "lti"})
    ts = simulate(scenario).timeseries
    truth = simulate(with_overrides(scenario, {"estimation.estimator": "oracle"})).timeseries
    for column in ("est_k", "est_a0_per_s2"):
        assert abs(ts[column][-1] / truth[column][-1] - 1.0) < 0.03, column
