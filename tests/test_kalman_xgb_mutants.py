"""The XGBoost correction's pieces against figures worked out by hand (hand mutations the other
tests let through): the features after each filter block
(:class:`cosim.estimators.kalman_xgb.WindowFeatures`), the fusion with the filter's covariance
for an R that does not commute with P, the correction graph's clip and blend, a correction file
of another block length, the envelope the estimate handed on is clipped to, and the recorder's
update count after a reset.  The trees are stand-ins (constant regressors), so the tests run in
seconds."""

import json

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from cosim.errors import UserError
from cosim.estimators import kalman_xgb as kx

X0 = np.array([1.0, 2.0, 3.0, 4.0])
# an SPD covariance with distinct entries (no two correlations equal)
P = np.array([[4.0, 0.4, -0.6, 1.2],
              [0.4, 1.0, 0.15, -0.9],
              [-0.6, 0.15, 0.25, 0.3],
              [1.2, -0.9, 0.3, 9.0]])


def _state(x, p=P):
    return np.concatenate([x, p.reshape(-1), np.zeros(4)])


def _expected_static(x, p):
    std = np.sqrt(np.diag(p))
    corr = [p[i, j] / (std[i] * std[j]) for i in range(4) for j in range(i + 1, 4)]
    return np.concatenate([x - X0, np.log(std), corr])


def test_the_features_of_two_blocks_are_the_figures_worked_out_by_hand():
    features = kx.WindowFeatures(X0)
    lam = 0.9  # EXCITATION_DECAY
    assert kx.EXCITATION_DECAY == lam
    x1 = np.array([1.1, 1.8, 3.3, 4.0])
    rows1 = np.array([[1.0, 0.5], [2.0, 0.5], [4.0, 1.5]])  # (y um, v V)
    out = features.update(_state(x1), rows1)
    assert out.shape == (1, len(kx.FEATURES)) and out.dtype == np.float32
    # first block: the differences within the block only
    energy1 = (1 - lam) * np.array([(0.25 + 0.25 + 2.25) / 3, (0 + 1) / 2, (1 + 4 + 16) / 3,
                                    (1 + 4) / 2])  # v2, dv2, y2, dy2
    direction1 = (1 - lam) * 3.0 / (3.0 + 1e-3)
    step1 = (1 - lam) * np.sum((x1 - X0) ** 2)
    expected1 = np.concatenate([_expected_static(x1, P), np.log10(energy1 + 1e-12),
                                [direction1, np.log10(step1 + 1e-12)]])
    np.testing.assert_allclose(out[0], expected1, rtol=2e-6, atol=1e-7)
    first = out[0].copy()

    # second block: its first differences from the previous block's last row (4 um, 1.5 V)
    x2 = np.array([1.0, 1.9, 3.2, 4.5])
    p2 = P * 0.5
    rows2 = np.array([[3.0, 1.0], [3.0, 0.0]])
    out = features.update(_state(x2, p2), rows2)
    block2 = np.array([(1 + 0) / 2, (0.25 + 1) / 2, 9.0, (1 + 0) / 2])
    energy2 = lam * energy1 + (1 - lam) * block2
    direction2 = lam * direction1  # no change of y over the block
    step2 = lam * step1 + (1 - lam) * np.sum((x2 - x1) ** 2)
    expected2 = np.concatenate([_expected_static(x2, p2), np.log10(energy2 + 1e-12),
                                [direction2, np.log10(step2 + 1e-12)]])
    np.testing.assert_allclose(out[0], expected2, rtol=2e-6, atol=1e-7)

    # a falling block turns the direction negative
    out = features.update(_state(x2, p2), np.array([[3.0, 0.0], [1.0, 0.0]]))
    assert out[0, 18] == pytest.approx(lam * direction2 + (1 - lam) * -2.0 / 2.001, rel=1e-6)

    # reset: the next block is a first block again
    features.reset()
    assert not features.vector.any()
    np.testing.assert_allclose(features.update(_state(x1), rows1)[0], first, rtol=1e-7)


def test_the_fusion_is_the_information_form_of_the_two_estimates():
    """P (P + R)^-1 c equals (P^-1 + R^-1)^-1 R^-1 c: the trees' c with covariance R fused with
    the filter's N(0, P); with P and R that do not commute, so the order of the factors shows."""
    r = np.array([[0.5, 0.1, 0.0, 0.0], [0.1, 0.2, 0.05, 0.0], [0.0, 0.05, 1.5, -0.2],
                  [0.0, 0.0, -0.2, 0.3]])
    assert not np.allclose(P @ r, r @ P)
    c = np.array([0.3, -0.1, 0.2, 0.05])
    expected = np.linalg.inv(np.linalg.inv(P) + np.linalg.inv(r)) @ np.linalg.inv(r) @ c
    np.testing.assert_allclose(kx.fused_correction(P, c, r), expected, rtol=1e-12, atol=1e-15)


def _constant_correction(values, blend, clip_log, tmp_path, block_rows=10, name="c.onnx",
                         residual=None):
    """A correction file whose four trees predict ``values`` (one per coefficient) everywhere."""
    from cosim.estimators import kalman_xgb_training as kt
    from cosim.estimators.graphs import convert_tree_models

    rows = np.random.default_rng(0).normal(size=(32, len(kx.FEATURES))).astype(np.float32)
    regressors = []
    for j, value in enumerate(values):
        reg = kt._regressor(j, 1, None)
        reg.set_params(learning_rate=1.0, base_score=value)
        reg.fit(rows, np.full(rows.shape[0], value), verbose=False)
        regressors.append(reg)
    model = kx.build_correction_graph(convert_tree_models(regressors, len(kx.FEATURES)), blend,
                                      clip_log, 1e-3, block_rows, {"test": True}, residual)
    path = tmp_path / name
    path.write_bytes(model.SerializeToString())
    return path, model


def test_the_correction_graph_clips_each_tree_to_plus_minus_clip_log_then_blends(tmp_path):
    path, model = _constant_correction([0.7, -0.7, 0.3, -0.2], 0.4, 0.5, tmp_path)
    session, meta = kx.load_correction_file(path, 1e-3, 10)
    features = np.ones((1, len(kx.FEATURES)), np.float32)
    (out,) = session.run(None, {kx.CORRECTION_INPUT: features})
    np.testing.assert_allclose(out[0], [0.4 * 0.5, -0.4 * 0.5, 0.4 * 0.3, -0.4 * 0.2], rtol=1e-5)
    assert float(meta["blend"]) == 0.4 and float(meta["clip_log"]) == 0.5
    assert meta["targets"] == "b1,b0,a1,a0" and meta["block_rows"] == "10"
    # without a residual covariance given, R = clip_log^2 I (the trees trusted as far as the clip)
    np.testing.assert_array_equal(json.loads(meta["residual_covariance"]), np.eye(4) * 0.25)


def test_a_correction_built_for_another_block_length_is_refused(tmp_path):
    path, _ = _constant_correction([0.1] * 4, 1.0, 0.5, tmp_path, block_rows=20, name="b20.onnx")
    with pytest.raises(UserError, match=r"b20\.onnx: built for sample_time_s = 0\.001, "
                                        r"block_rows = 20; the filter has 0\.001, 10"):
        kx.load_correction_file(path, 1e-3, 10)
    kx.load_correction_file(path, 1e-3, 20)  # the same file for a filter of 20 rows


def test_a_correction_beyond_the_envelope_hands_on_the_envelopes_edge(tmp_path):
    """Trees that say +-2 in log (clip 2, trusted in full: R = 1e-9 I) push every coefficient
    past the filter's envelope G0 / 2.5 .. G0 * 2.5; the estimate handed on is the envelope's
    edge, while the filter's own state stays inside it, untouched by the correction."""
    from cosim.estimators.kalman import model_from_log
    from cosim.estimators.registry import KALMAN_ONNX

    path, _ = _constant_correction([2.0, -2.0, 2.0, -2.0], 1.0, 2.0, tmp_path,
                                   residual=np.eye(4) * 1e-9)
    estimator = kx.KalmanXgbEstimator(KALMAN_ONNX, path)
    plain = kx.KalmanXgbEstimator(KALMAN_ONNX, None)
    v = np.sin(np.arange(11) * 0.7)
    for k in range(11):  # one block of 10 rows
        estimate = estimator.update(0.1 * k, float(v[k]))
        plain.update(0.1 * k, float(v[k]))
    assert estimator.blocks == 1
    s = estimator.settings
    np.testing.assert_allclose(estimator.correction, [2.0, -2.0, 2.0, -2.0], rtol=1e-6)
    edge = np.where([True, False, True, False], s.x_high, s.x_low)
    assert estimate == model_from_log(edge)
    np.testing.assert_array_equal(estimator.state, plain.state)
    assert np.all(estimator.state[:4] < s.x_high) and np.all(estimator.state[:4] > s.x_low)


def test_the_recorder_counts_the_updates_of_the_run_since_its_reset():
    """``update_index`` is the number of update calls so far (training pairs each record with
    the sample its estimate is handed on at); a reset starts the count and the features over."""
    from cosim.estimators.registry import KALMAN_ONNX

    recorded = []
    estimator = kx.KalmanXgbEstimator(KALMAN_ONNX, None, recorder=recorded)
    v = np.sin(np.arange(21) * 0.7)
    for k in range(21):  # two blocks of 10 rows (the first update completes no row)
        estimator.update(0.1 * k, float(v[k]))
    assert [r[0] for r in recorded] == [11, 21]
    estimator.reset()
    for k in range(11):
        estimator.update(0.1 * k, float(v[k]))
    assert [r[0] for r in recorded] == [11, 21, 11]
    np.testing.assert_array_equal(recorded[2][1], recorded[0][1])  # the same first block
    np.testing.assert_array_equal(recorded[2][2], recorded[0][2])
