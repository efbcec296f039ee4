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
