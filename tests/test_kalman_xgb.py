"""The Kalman filter with the XGBoost correction (``kalman_xgb``): its file's contract, parity of
the ONNX correction with the in-process trees, the guard with a faulty correction, and training
determinism for a seed.  Training here is tiny (a few closed-loop runs, a few rounds)."""

import json

import numpy as np
import onnx
import pytest
from test_estimation_drift import G0, AcceptAll, feed, open_loop_rows, worst_update

from cosim.drift import load_suite, suite_scenario
from cosim.errors import UserError
from cosim.estimators import kalman_xgb as kx
from cosim.estimators import kalman_xgb_training as kt
from cosim.estimators.graphs import convert_tree_models
from cosim.estimators.kalman import model_from_log
from cosim.estimators.registry import (
    KALMAN_ONNX,
    KALMAN_XGB_ONNX,
    REGISTRY,
    make_estimator,
)
from cosim.loop import runner


@pytest.fixture(scope="module")
def tiny():
    """Four recorded closed-loop runs and the trees trained on them (seed 3)."""
    runs = kt.record_cases(kt.draw_cases(4, seed=3), progress=False)
    regressors, blend, report = kt.train_correction(runs, seed=3, max_rounds=20)
    return runs, regressors, blend, report


def _constant_trees(value: float, rows: np.ndarray):
    """Four regressors that predict about ``value`` everywhere (a faulty correction)."""
    regressors = []
    for j in range(4):
        reg = kt._regressor(j, 1, None)
        reg.set_params(learning_rate=1.0, base_score=value)
        reg.fit(rows, np.full(rows.shape[0], value), verbose=False)
        regressors.append(reg)
    return regressors


def _write(model, path):
    path.write_bytes(model.SerializeToString())
    return path


# ----------------------------------------------------------------------------------------------
# The file's contract


def test_the_shipped_correction_keeps_its_contract():
    session, meta = kx.load_correction_file(KALMAN_XGB_ONNX, 1e-3, 10)
    assert [i.name for i in session.get_inputs()] == ["features"]
    assert [o.name for o in session.get_outputs()] == ["correction"]
    assert meta["features"].split(",") == list(kx.FEATURES)
    clip, blend = float(meta["clip_log"]), float(meta["blend"])
    assert REGISTRY["kalman_xgb"].file == KALMAN_XGB_ONNX
    rng = np.random.default_rng(0)
    for _ in range(20):  # whatever the features, the correction stays within blend * clip
        features = rng.normal(0.0, 3.0, (1, len(kx.FEATURES))).astype(np.float32)
        (out,) = session.run(None, {"features": features})
        assert out.shape == (1, 4) and np.all(np.abs(out) <= blend * clip + 1e-6)


def test_files_that_break_the_contract_are_refused_with_their_name(tiny, tmp_path):
    _, regressors, _, _ = tiny
    trees = convert_tree_models(regressors, len(kx.FEATURES))
    with pytest.raises(UserError, match="estimator_kalman.onnx.*not a cosim kalman_xgb"):
        kx.load_correction_file(KALMAN_ONNX, 1e-3, 10)
    model = kx.build_correction_graph(trees, 1.0, 0.3, 1e-3, 10, {})
    other = onnx.ModelProto()
    other.CopyFrom(model)
    for prop in other.metadata_props:
        if prop.key == "features":
            prop.value = prop.value.replace("direction", "speed")
    with pytest.raises(UserError, match="other.onnx.*features"):
        kx.load_correction_file(_write(other, tmp_path / "other.onnx"), 1e-3, 10)
    slow = kx.build_correction_graph(trees, 1.0, 0.3, 2e-3, 10, {})
    with pytest.raises(UserError, match="slow.onnx.*sample_time_s = 0.002"):
        kx.load_correction_file(_write(slow, tmp_path / "slow.onnx"), 1e-3, 10)
    singular = kx.build_correction_graph(trees, 1.0, 0.3, 1e-3, 10, {}, np.zeros((4, 4)))
    with pytest.raises(UserError, match="singular.onnx.*residual_covariance"):
        kx.load_correction_file(_write(singular, tmp_path / "singular.onnx"), 1e-3, 10)
    with pytest.raises(UserError, match="missing.onnx: cannot read"):
        kx.load_correction_file(tmp_path / "missing.onnx", 1e-3, 10)


# ----------------------------------------------------------------------------------------------
# Parity with the in-process model


def test_the_onnx_correction_equals_the_native_trees(tiny):
    runs, regressors, _, _ = tiny
    trees = convert_tree_models(regressors, len(kx.FEATURES))
    model = kx.build_correction_graph(trees, 1.0, kt.CLIP_LOG, 1e-3, 10, {})
    features = np.concatenate([r["features"] for r in runs])[::7]
    assert kt._parity(model, regressors, 1.0, features) < 1e-5


def test_the_estimator_hands_on_the_filter_plus_the_correction(tiny, tmp_path):
    """In the loop: the estimate is exp(clip(x + correction)) with the correction the native
    trees give on the features the estimator computed; without a file it is the filter."""
    _, regressors, _, _ = tiny
    model = kx.build_correction_graph(convert_tree_models(regressors, len(kx.FEATURES)), 1.0,
                                      kt.CLIP_LOG, 1e-3, 10, {})
    path = _write(model, tmp_path / "c.onnx")
    recorded, plain_recorded = [], []
    estimator = kx.KalmanXgbEstimator(KALMAN_ONNX, path, recorder=recorded)
    plain = kx.KalmanXgbEstimator(KALMAN_ONNX, None, recorder=plain_recorded)
    rng = np.random.default_rng(1)
    rows = open_loop_rows(G0, np.repeat(rng.uniform(0.5, 2.0, 8), 50), noise_std_um=1e-3)
    last = feed(estimator, rows)
    assert feed(plain, rows) == model_from_log(plain.state[:4])
    _, features, state = recorded[-1]
    native = np.clip([r.predict(features[None])[0] for r in regressors], -kt.CLIP_LOG, kt.CLIP_LOG)
    p = state[4:20].reshape(4, 4)
    residual = np.eye(4) * kt.CLIP_LOG**2  # the graph's default
    fused = p @ np.linalg.solve(p + residual, native)
    assert np.all(np.abs(fused) < np.abs(native) + 1e-12)  # the filter's confidence weighs in
    s = estimator.settings
    expected = np.exp(np.clip(state[:4] + fused, s.x_low, s.x_high))
    assert np.allclose([last.b1, last.b0, last.a1, last.a0], expected, rtol=1e-5)
    assert np.allclose(plain.state, estimator.state)  # the correction never feeds the filter
    assert len(recorded) == len(plain_recorded) == (rows.shape[0] - 1) // 10  # one per block


# ----------------------------------------------------------------------------------------------
# The guard holds with it


def _run_with(correction_path, monkeypatch, guarded=True):
    scenario = suite_scenario(load_suite(), "study", "sine2", "me", plant_kind="lti")

    def make(s, nominal, plant=None):
        estimator = kx.KalmanXgbEstimator(KALMAN_ONNX, correction_path,
                                          noise_std_um=runner.estimation_noise_std_um(s))
        return estimator, (runner.make_guard(s, nominal) if guarded else AcceptAll())

    monkeypatch.setattr(runner, "make_estimator_and_guard", make)
    return scenario, runner.simulate(scenario)


def test_a_faulty_correction_never_gets_a_wrong_model_to_the_controllers(tiny, tmp_path,
                                                                          monkeypatch):
    """A correction that doubles the gain (log +0.7 on every coefficient, clip widened and a
    residual covariance of 1e-6 claimed so that the fusion lets it out in full): without the
    guard it reaches the controllers, with the guard no update gets the model beyond the bank's
    margin from the true plant."""
    runs, _, _, _ = tiny
    rows = np.concatenate([r["features"] for r in runs])
    trees = convert_tree_models(_constant_trees(0.7, rows), len(kx.FEATURES))
    path = _write(kx.build_correction_graph(trees, 1.0, 1.0, 1e-3, 10, {"faulty": True},
                                            np.eye(4) * 1e-6), tmp_path / "faulty.onnx")
    session, _ = kx.load_correction_file(path, 1e-3, 10)
    (out,) = session.run(None, {"features": rows[:1]})
    assert np.allclose(out, 0.7, atol=1e-3)
    scenario, unguarded = _run_with(path, monkeypatch, guarded=False)
    assert worst_update(scenario, unguarded) > 0.02
    scenario, guarded = _run_with(path, monkeypatch)
    assert guarded.complete
    assert worst_update(scenario, guarded) <= 1e-3


def test_the_shipped_estimator_runs_from_the_registry_in_a_scenario():
    scenario = suite_scenario(load_suite(), "gain_x1.5", "sine2", "me", estimator="kalman_xgb",
                              plant_kind="lti")
    result = runner.simulate(scenario)
    assert result.complete and result.metrics["model_updates"] > 0
    assert type(make_estimator("kalman_xgb")).__name__ == "KalmanXgbEstimator"


# ----------------------------------------------------------------------------------------------
# Training


def test_training_is_deterministic_for_a_seed(tmp_path):
    reports = [kt.train_kalman_xgb(tmp_path / name, seed, quick=True, progress=False, cases=3)
               for name, seed in (("a", 5), ("b", 5), ("c", 6))]
    files = [(tmp_path / name / kt.CORRECTION_FILE).read_bytes() for name in "abc"]
    assert files[0] == files[1] and files[0] != files[2]
    assert reports[0]["valid_rms_log_error_corrected"] == reports[1]["valid_rms_log_error_corrected"]


def test_no_training_case_is_a_drift_suite_case():
    suite = load_suite()
    docs = kt.draw_cases(60, seed=0, suite=suite)
    assert all(doc["seed"] >= kt.SEED_OFFSET for doc in docs)
    assert not any(kt.too_close_to_suite(d["plant"], d["reference"], suite) for d in docs)
    gain = dict(suite.plants["gain_x1.5"], kind="lti")
    sine2 = suite.references["sine2"].reference
    assert kt.too_close_to_suite(gain, sine2, suite)  # the check can fail
    assert kt.too_close_to_suite(dict(gain, b1_scale=1.51), dict(sine2, frequency_hz=2.02), suite)


def test_the_project_command_trains_with_progress_and_writes_a_loadable_file(tmp_path, capsys):
    from cosim.cli import main

    assert main(["train", "--kalman-xgb", "--quick", "--seed", "2", "--out", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "validation RMS log error, filter alone" in captured.out
    for phase in ("drawing 8 closed-loop cases", "recording the filter's closed loop",
                  "training the trees", "converting to ONNX and checking parity"):
        assert f"cosim train --kalman-xgb: {phase}" in captured.err  # no silent phase
    _, meta = kx.load_correction_file(tmp_path / kt.CORRECTION_FILE, 1e-3, 10)
    assert json.loads(meta["training"])["seed"] == 2
    report = json.loads((tmp_path / kt.CORRECTION_REPORT).read_text())
    assert report["parity_max_abs_log"] < 1e-5 and report["incomplete_runs"] == 0
