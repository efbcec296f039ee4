"""``cosim train --kalman-xgb``: the correction of the Kalman filter, trained on closed-loop windows.

Data (:func:`draw_cases`, :func:`record_case`)
    Closed-loop runs of M.E. + C.S. with the Kalman filter alone in the loop (the in-process
    plant), over drawn plants of the drift families: coefficient scales (a common gain
    0.55..1.6 with each of b1, b0 within +-5 % of it; a1 0.55..1.5, a0 0.5..1.6, so real and
    complex poles), the study's redraw (every 0.3..0.8 s) or a fixed plant, a gain drift
    (-4..+8 %/s), Bouc-Wen hysteresis (alpha 0.05..0.3), sensor noise (0.5..3 nm); under drawn
    references: squares (5..15 um, period 2..4 s), ramps (10..60 um/s), sines (5..12 um,
    1..8 Hz, with or without the pre-compensator).  After every filter block the features of
    :data:`cosim.estimators.kalman_xgb.FEATURES` are recorded with the target ``log(true) - x``
    (the true active plant's coefficients at the sample the estimate is handed on).
No leakage into the drift suite
    Every draw is continuous; a drawn case within 3 % of one of the suite's in all of its plant
    scales and reference parameters is drawn again (:func:`too_close_to_suite`); the scenario
    seeds are ``10_000 + i`` (the suite's is 1), so that no redraw sequence or noise sequence is
    shared either.  Training and validation split whole runs.
Model (:func:`train_correction`)
    One XGBoost regressor per coefficient (squared error on the target clipped to
    ``+-CLIP_LOG``), rounds by early stopping on the validation runs, then the blend ``b`` of
    ``x + b * correction`` chosen on the same validation runs (mean squared log error; smallest
    on ties).  Exported with onnxmltools into one graph
    (:func:`cosim.estimators.kalman_xgb.build_correction_graph`), checked against the native
    model on every validation row.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from cosim.files import (atomic_write_bytes, check_file_replaceable, refuse_shipped_models,
                         write_owned_bytes)
from cosim.progress import PhaseLog

__all__ = [
    "BLEND_GRID", "CLIP_LOG", "CORRECTION_FILE", "CORRECTION_REPORT", "PARAMS", "SEED_OFFSET",
    "draw_cases", "record_case", "record_cases", "too_close_to_suite", "train_correction",
    "train_kalman_xgb",
]

CORRECTION_FILE = "estimator_kalman_xgb.onnx"
CORRECTION_REPORT = "kalman_xgb_training.json"
#: What :func:`train_kalman_xgb` writes into its folder.
OUTPUT_FILES = (CORRECTION_FILE, CORRECTION_REPORT)
CLIP_LOG = 0.3
"""Targets and corrections are clipped to +-0.3 in log units (+-35 %)."""
BLEND_GRID = (0.0, 0.25, 0.5, 0.75, 1.0)
PARAMS = {"learning_rate": 0.05, "max_depth": 4, "min_child_weight": 20.0, "reg_lambda": 10.0,
          "subsample": 0.8, "colsample_bytree": 0.8}
MAX_ROUNDS = 600
EARLY_STOPPING = 30
SEED_OFFSET = 10_000
"""Scenario seeds of the training runs start here (the drift suite's seed is 1)."""
SEEDS_PER_DRAW = 100_000
"""Case i of a draw with ``seed`` gets the scenario seed ``SEED_OFFSET + SEEDS_PER_DRAW seed + i``
(the draws' seeds never overlap while a draw has fewer cases)."""
SEED_MAX = (2**31 - 1 - SEED_OFFSET - (SEEDS_PER_DRAW - 1)) // SEEDS_PER_DRAW
"""The largest draw seed whose scenario seeds all stay within a scenario's 0 .. 2^31 - 1."""
VALID_FRACTION = 0.2
SUITE_DISTANCE = 0.03


# ----------------------------------------------------------------------------------------------
# The cases


def _log_uniform(rng, low, high):
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _draw_plant(rng) -> dict:
    gain = _log_uniform(rng, 0.55, 1.6)
    plant = {"kind": "lti",
             "b1_scale": gain * _log_uniform(rng, 0.95, 1.05),
             "b0_scale": gain * _log_uniform(rng, 0.95, 1.05),
             "a1_scale": _log_uniform(rng, 0.55, 1.5), "a0_scale": _log_uniform(rng, 0.5, 1.6),
             "switch_period_s": float(rng.uniform(0.3, 0.8)) if rng.random() < 0.5 else 0.0}
    if rng.random() < 0.25:
        plant["gain_drift_per_s"] = float(rng.uniform(-0.04, 0.08))
    if rng.random() < 0.2:
        plant["hysteresis_alpha"] = float(rng.uniform(0.05, 0.3))
        plant["hysteresis_beta"] = plant["hysteresis_gamma"] = float(rng.uniform(0.01, 0.03))
    if rng.random() < 0.3:
        plant["noise_std_um"] = float(rng.uniform(0.5e-3, 3e-3))
    return plant


def _draw_reference(rng) -> tuple[dict, float, bool]:
    """(reference table, duration s, pre-compensator on)."""
    kind = ("square", "ramp", "sine")[int(rng.integers(3))]
    if kind == "square":
        period = float(rng.uniform(2.0, 4.0))
        first = float(rng.uniform(0.5, 1.5))
        ref = {"kind": "square", "low_um": 0.0, "high_um": float(rng.uniform(5.0, 15.0)),
               "period_s": period, "first_rise_s": first}
        return ref, min(first + 1.75 * period, 6.0), False
    if kind == "ramp":
        slope = float(rng.uniform(10.0, 60.0))
        return {"kind": "ramp", "slope_um_per_s": slope}, min(4.0, 95.0 / slope), False
    ref = {"kind": "sine", "amplitude_um": float(rng.uniform(5.0, 12.0)),
           "frequency_hz": float(rng.uniform(1.0, 8.0))}
    return ref, 3.0, bool(rng.random() < 0.5)


def _close(a: float, b: float) -> bool:
    return abs(a - b) <= SUITE_DISTANCE * max(abs(a), abs(b), 1e-12)


def too_close_to_suite(plant: dict, reference: dict, suite) -> bool:
    """True when a drawn case is within :data:`SUITE_DISTANCE` of a suite case in every plant
    scale, drift, hysteresis and noise figure and every reference parameter."""
    keys = ("b1_scale", "b0_scale", "a1_scale", "a0_scale", "gain_drift_per_s",
            "hysteresis_alpha", "noise_std_um")
    defaults = {"b1_scale": 1.0, "b0_scale": 1.0, "a1_scale": 1.0, "a0_scale": 1.0}
    for table in suite.plants.values():
        if not all(_close(plant.get(k, defaults.get(k, 0.0)), table.get(k, defaults.get(k, 0.0)))
                   for k in keys):
            continue
        for ref in suite.references.values():
            theirs = ref.reference
            if theirs["kind"] == reference["kind"] and all(
                    _close(float(reference[k]), float(theirs[k]))
                    for k in reference if k != "kind" and k in theirs):
                return True
    return False


def draw_cases(n_cases: int, seed: int, suite=None) -> list[dict]:
    """``n_cases`` scenario documents drawn with ``seed`` (none close to a drift-suite case)."""
    from cosim.drift import load_suite

    suite = suite or load_suite()
    rng = np.random.default_rng([seed, 5151])
    cases = []
    while len(cases) < n_cases:
        plant, (ref, duration_s, cpre) = _draw_plant(rng), _draw_reference(rng)
        if too_close_to_suite(plant, ref, suite):
            continue
        i = len(cases)
        cases.append({
            "name": f"kalman_xgb_training_{i}", "sample_time_s": 1e-3,
            "seed": SEED_OFFSET + seed * SEEDS_PER_DRAW + i, "duration_s": duration_s,
            "reference": ref, "plant": plant,
            "control": dict(suite.base["control"]),
            "estimation": {"enabled": True, "estimator": "kalman"},
            "precompensator": {"enabled": cpre}, "outputs": {"plot": False},
        })
    return cases


# ----------------------------------------------------------------------------------------------
# Recording


def _truth_log(scenario, ts, k_index: np.ndarray) -> np.ndarray:
    """``log(b1, b0, a1, a0)`` of the true active plant at the samples ``k_index``."""
    from cosim.loop.runner import plant_config
    from cosim.plant.data import load_plant_set

    config = plant_config(scenario, load_plant_set().identified)
    coeffs = np.array([[m.b1, m.b0, m.a1, m.a0] for m in config.plants])
    rows = coeffs[ts["plant_index"][k_index].astype(int) - 1].copy()
    gain = 1.0 + config.gain_drift_per_s * ts["t_s"][k_index]
    rows[:, :2] *= gain[:, None]
    return np.log(rows)


def record_case(doc: dict, kalman_path=None) -> dict:
    """Run one drawn case with the filter alone; its features, filter states and targets."""
    from cosim.estimators.kalman_xgb import KalmanXgbEstimator
    from cosim.estimators.registry import KALMAN_ONNX
    from cosim.loop.runner import estimation_noise_std_um, simulate
    from cosim.loop.scenario import parse_scenario

    scenario = parse_scenario(doc, doc["name"], Path("."))
    recorded: list = []
    estimator = KalmanXgbEstimator(kalman_path or KALMAN_ONNX, None,
                                   noise_std_um=estimation_noise_std_um(scenario),
                                   recorder=recorded)
    result = simulate(scenario, estimator=estimator)
    ts = result.timeseries
    n = len(ts["t_s"])
    kept = [(u - 1, f, st) for u, f, st in recorded if u - 1 < n]
    k_index = np.array([k for k, _, _ in kept], int)
    features = np.array([f for _, f, _ in kept], np.float32)
    states = np.array([st for _, _, st in kept], float)
    return {"features": features, "x": states[:, :4], "p": states[:, 4:20].reshape(-1, 4, 4),
            "truth": _truth_log(scenario, ts, k_index),
            "complete": bool(result.complete)}


def record_cases(docs, kalman_path=None, progress: bool = True) -> list[dict]:
    from cosim.progress import progress_bar

    return [record_case(doc, kalman_path)
            for doc in progress_bar(docs, desc="kalman_xgb: closed-loop runs", unit="run",
                                    disable=not progress)]


# ----------------------------------------------------------------------------------------------
# Training


def _regressor(seed: int, n_estimators: int, early_stopping: int | None):
    from cosim.estimators.training import _xgb

    xgb = _xgb()
    return xgb.XGBRegressor(tree_method="hist", nthread=1, random_state=seed,
                            objective="reg:squarederror", n_estimators=n_estimators,
                            early_stopping_rounds=early_stopping, **PARAMS)


def _stack(runs):
    features = np.concatenate([r["features"] for r in runs])
    x = np.concatenate([r["x"] for r in runs])
    target = np.clip(np.concatenate([r["truth"] for r in runs]) - x, -CLIP_LOG, CLIP_LOG)
    return features, x, target


def _msle(truth_minus_x: np.ndarray, correction: np.ndarray) -> np.ndarray:
    """Mean squared log error of ``x + correction`` per coefficient."""
    return np.mean((truth_minus_x - correction) ** 2, axis=0)


def train_correction(runs, seed: int, max_rounds: int = MAX_ROUNDS):
    """The four regressors, the blend and the validation figures from recorded runs.

    Returns ``(regressors, blend, report)``.
    """
    from cosim.estimators.training import fit_uninterrupted  # an interrupt waits for each fit

    rng = np.random.default_rng([seed, 7272])
    order = rng.permutation(len(runs))
    n_valid = max(1, round(VALID_FRACTION * len(runs)))
    valid = [runs[i] for i in sorted(order[:n_valid])]
    train = [runs[i] for i in sorted(order[n_valid:])]
    f_train, _, t_train = _stack(train)
    f_valid, x_valid, t_valid = _stack(valid)
    truth_valid = np.concatenate([r["truth"] for r in valid]) - x_valid
    regressors, rounds = [], []
    for j in range(4):
        reg = _regressor(seed + j, max_rounds, EARLY_STOPPING)
        fit_uninterrupted(reg, f_train, t_train[:, j], eval_set=[(f_valid, t_valid[:, j])],
                          verbose=False)
        best = int(reg.best_iteration) + 1
        final = _regressor(seed + j, best, None)  # refit with exactly the chosen rounds
        fit_uninterrupted(final, f_train, t_train[:, j], verbose=False)
        regressors.append(final)
        rounds.append(best)
    raw = np.clip(np.column_stack([r.predict(f_valid) for r in regressors]), -CLIP_LOG, CLIP_LOG)
    residual = np.cov((truth_valid - raw).T) + np.eye(4) * 1e-6
    p_valid = np.concatenate([r["p"] for r in valid])
    gain = p_valid @ np.linalg.inv(p_valid + residual)  # (rows, 4, 4): the fusion of each row
    fused = np.einsum("rij,rj->ri", gain, raw)
    scores = {b: float(np.mean(_msle(truth_valid, b * fused))) for b in BLEND_GRID}
    blend = min(BLEND_GRID, key=lambda b: (round(scores[b], 12), b))
    report = {
        "runs_train": len(train), "runs_valid": len(valid),
        "rows_train": int(f_train.shape[0]), "rows_valid": int(f_valid.shape[0]),
        "rounds": rounds, "blend": blend, "residual_covariance": residual.tolist(),
        "valid_msle_by_blend": {str(b): s for b, s in scores.items()},
        "valid_rms_log_error_filter": np.sqrt(_msle(truth_valid, 0.0 * raw)).tolist(),
        "valid_rms_log_error_trees_unfused": np.sqrt(_msle(truth_valid, raw)).tolist(),
        "valid_rms_log_error_corrected": np.sqrt(_msle(truth_valid, blend * fused)).tolist(),
    }
    return regressors, blend, report


def _parity(model, regressors, blend: float, features: np.ndarray) -> float:
    """Largest |ONNX - native| of the correction over ``features`` (log units)."""
    from cosim.estimators.kalman_xgb import CORRECTION_INPUT, _session

    session = _session(model.SerializeToString())
    native = blend * np.clip(np.column_stack([r.predict(features) for r in regressors]),
                             -CLIP_LOG, CLIP_LOG)
    graph = np.vstack([session.run(None, {CORRECTION_INPUT: features[i:i + 1]})[0]
                       for i in range(features.shape[0])])
    return float(np.max(np.abs(graph.astype(np.float64) - native)))


def _config(quick: bool) -> dict:
    return {"cases": 8, "max_rounds": 40} if quick else {"cases": 320, "max_rounds": MAX_ROUNDS}


def train_kalman_xgb(out_dir: Path, seed: int = 0, quick: bool = False, progress: bool = True,
                     cases: int | None = None, runs_cache: Path | None = None,
                     shipped: bool = False) -> dict:
    """Draw, record, train, export; writes :data:`CORRECTION_FILE` and :data:`CORRECTION_REPORT`
    into ``out_dir`` and returns the report.  ``runs_cache``: a pickle of the recorded runs,
    read when it exists (written otherwise), so that a retraining need not rerun the loops.
    A file of those names that the toolchain did not write, or an ``out_dir`` in the shipped
    ``models/`` folder without ``shipped`` (``--update-shipped``), is refused before any work."""
    from cosim.estimators.graphs import convert_tree_models
    from cosim.estimators.kalman_xgb import FEATURES, build_correction_graph

    for name in OUTPUT_FILES:
        check_file_replaceable(Path(out_dir) / name, shipped=shipped)
    if runs_cache is not None:
        refuse_shipped_models(Path(runs_cache))
    cfg = _config(quick)
    n_cases = int(cases or cfg["cases"])
    phases = PhaseLog("cosim train --kalman-xgb", enabled=progress)
    started = time.perf_counter()
    phases.start(f"drawing {n_cases} closed-loop cases (seed {seed})")
    docs = draw_cases(n_cases, seed)
    phases.start("recording the filter's closed loop")
    if runs_cache is not None and Path(runs_cache).exists():
        import pickle

        runs = pickle.loads(Path(runs_cache).read_bytes())
    else:
        runs = record_cases(docs, progress=progress)
        if runs_cache is not None:
            import pickle

            atomic_write_bytes(Path(runs_cache), pickle.dumps(runs))
    phases.start("training the trees (early stopping on the validation runs)")
    regressors, blend, report = train_correction(runs, seed, cfg["max_rounds"])
    phases.start("converting to ONNX and checking parity")
    training = {"seed": seed, "cases": n_cases, "quick": quick, "seed_offset": SEED_OFFSET,
                "clip_log": CLIP_LOG, "params": PARAMS, **{k: report[k] for k in (
                    "runs_train", "runs_valid", "rows_train", "rows_valid", "rounds", "blend")}}
    trees = convert_tree_models(regressors, len(FEATURES))
    model = build_correction_graph(trees, blend, CLIP_LOG, 1e-3, 10, training,
                                   report["residual_covariance"])
    valid_features = np.concatenate([r["features"] for r in runs])[-2000:]
    report["parity_max_abs_log"] = _parity(model, regressors, blend, valid_features)
    report.update({"seed": seed, "cases": n_cases, "quick": quick,
                   "incomplete_runs": sum(1 for r in runs if not r["complete"]),
                   "seconds": round(time.perf_counter() - started, 1)})
    phases.start(f"writing {out_dir}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_owned_bytes(out_dir / CORRECTION_FILE, model.SerializeToString(), shipped=shipped)
    write_owned_bytes(out_dir / CORRECTION_REPORT,
                      (json.dumps(report, indent=2, sort_keys=True) + "\n").encode("utf-8"),
                      shipped=shipped)
    phases.done()
    return report
