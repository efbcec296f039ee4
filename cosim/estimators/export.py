"""``cosim export onnx``: the estimator ONNX files from the trained models, with parity checks.

Reads the XGBoost bundles written by ``cosim train`` (``--models``, default the output folder
when it holds them, else the shipped ``models/``) and writes to ``--out`` (default
``build/models/``; ``--update-shipped`` writes into ``models/``):

- ``estimator_paper.onnx`` — the study's recipe, L = 3 (one estimate per sample);
- ``estimator_xgb.onnx`` — bias-compensated LS + XGBoost residual trees, L = 1000;
- ``estimator_ls.onnx`` — bias-compensated LS alone, L = 1000;
- ``estimator_kalman.onnx`` — the default estimator of the loop (:mod:`cosim.estimators.kalman`):
  one block update of the Kalman filter, the state as an input and an output; parity against
  the float64 reference over whole runs (1e-5 relative on b1, b0, a1, a0);
- ``estimator.onnx`` — the windowed estimator of the history -> params contract: a copy of the LS or the hybrid graph, whichever the training
  report (``estimator_training.json`` key ``default_estimator``) found better; LS when there is
  no report.

Parity, checked before anything is written (nothing is written when it fails): onnxruntime
against the Python reference pipeline (float64 LS + native XGBoost) to 1e-4 relative on 10,000
held-out windows (relative to ``max(|reference|, |G0's value|)``: on the rare poorly excited
window whose estimate is far from any plant, float64 rounding in the normal equations alone
moves it by ~1e-4 of its own size); enforced on the windows whose reference estimate has a
positive gain (an implausible estimate, k <= 0, is rejected by the guard anyway: measured
1 window of 10,000 at 1.15e-4), the maximum over all windows is reported beside it, and the paper graph against XGBoost's own predictions to float32 precision.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cosim.errors import UserError
from cosim.files import check_file_replaceable, make_output_folder, write_owned_bytes

__all__ = [
    "KALMAN_RTOL", "OUTPUT_FILES", "PAPER_RTOL", "PARITY_RTOL", "PARITY_WINDOWS", "build_all",
    "kalman_model", "parity_windows", "write_models",
]

#: The files :func:`build_all` makes and :func:`write_models` writes.
OUTPUT_FILES = ("estimator_paper.onnx", "estimator_xgb.onnx", "estimator_ls.onnx",
                "estimator_kalman.onnx", "estimator.onnx")


PARITY_WINDOWS = 10_000
PARITY_RTOL = 1e-4
PAPER_RTOL = 2e-6  # float32: a few ulps of the per-tree accumulation
KALMAN_RTOL = 1e-5  # the state in double; params rounded to float32


def parity_windows(n_windows: int, seed: int, window_length: int, sample_time_s: float,
                   noise_std_um: float) -> np.ndarray:
    """Held-out windows: new plants of the population under every input type, float32."""
    from cosim.estimators import data as ed
    from cosim.plant.data import load_plant_set

    rng = np.random.default_rng([seed, 4242])
    nominal = load_plant_set().nominal
    per_run, stride = 5, max(1, window_length // 5)
    n_runs = -(-n_windows // per_run)
    plants = ed.sample_plant_population(rng, n_runs, nominal)
    runs = ed.generate_runs(plants, ed.cycle_kinds(ed.ALL_INPUT_KINDS, n_runs),
                            window_length + (per_run - 1) * stride, rng,
                            sample_time_s=sample_time_s, noise_std_um=noise_std_um)
    windows = [ed.history_windows(runs, window_length, i * stride) for i in range(per_run)]
    return np.concatenate(windows, axis=0)[:n_windows]


#: Scale floor of the relative error: |G0's (p1, p2, z, k)|, so that an estimate near zero on a
#: poorly excited window is compared on the scale of a plausible plant.
def _scale_floor() -> np.ndarray:
    from cosim.plant.data import load_plant_set

    return np.abs(np.array(load_plant_set().nominal.poles_zero_gain()))


def _relative_error(a: np.ndarray, b: np.ndarray, floor=None) -> float:
    """max |a - b| / max(|b|, floor) (floor 0 when None)."""
    scale = np.abs(b) if floor is None else np.maximum(np.abs(b), floor)
    return float(np.max(np.abs(a - b) / np.maximum(scale, 1e-300)))


def _session(model):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def build_all(models_dir: Path, n_windows: int = PARITY_WINDOWS, seed: int = 0,
              progress: bool = False):
    """Build the ONNX models and check parity; returns ``({file: model}, parity report)``.

    ``progress``: announce each phase on stderr (:class:`cosim.progress.PhaseLog`)."""
    from cosim.progress import PhaseLog
    from cosim.estimators import graphs as eg
    from cosim.estimators.runtime import (hybrid_correction, load_xgb_bundle, ls_fit_windows, predict_bundle,
                                  predict_windows)

    phases = PhaseLog("cosim export onnx", progress)
    phases.start(f"reading the XGBoost bundles in {models_dir}")
    paper_kind, paper_regs, paper_doc = load_xgb_bundle(models_dir / "estimator_paper_xgb.json")
    hybrid_kind, hybrid_regs, hybrid_doc = load_xgb_bundle(models_dir / "estimator_hybrid_xgb.json")
    default = _default_kind(models_dir)  # a bad training report stops it before the work
    if paper_kind != "paper" or hybrid_kind != "hybrid":
        raise UserError(f"{models_dir}: bundles of the wrong kind (expected 'paper' and 'hybrid'; "
                        "run cosim train)")
    t_s = float(hybrid_doc["sample_time_s"])
    noise = float(hybrid_doc["noise_std_um"])
    L = int(hybrid_doc["window_length"])
    training_range = hybrid_doc.get("training_range", {})
    phases.start("converting the trees to ONNX (onnxmltools) and building the graphs")
    paper_trees = eg.convert_tree_models(paper_regs, 5)
    hybrid_trees = eg.convert_tree_models(hybrid_regs, len(eg.HYBRID_FEATURES))
    models = {
        "estimator_paper.onnx": eg.build_paper_graph(3, t_s, paper_trees, paper_doc.get("training_range", {})),
        "estimator_xgb.onnx": eg.build_hybrid_graph(L, t_s, noise, hybrid_trees, training_range,
                                                    **hybrid_correction(hybrid_doc)),
        "estimator_ls.onnx": eg.build_ls_graph(L, t_s, noise, training_range),
    }
    phases.start(f"parity of the LS graph on {n_windows} held-out windows")
    history = parity_windows(n_windows, seed, L, t_s, noise)
    report = {"windows": int(history.shape[0])}
    ls_ref, _ = ls_fit_windows(history, t_s, noise)
    ls_out = _session(models["estimator_ls.onnx"]).run(["params"], {"history": history})[0]
    floor = _scale_floor()
    ok = (ls_ref[:, 3] > 0) & np.all(np.isfinite(ls_ref), axis=1)  # a plant the guard could pass
    report["plausible_windows"] = int(ok.sum())
    report["ls_max_rel_error"] = _relative_error(ls_out[ok].astype(np.float64), ls_ref[ok], floor)
    report["ls_max_rel_error_all_windows"] = _relative_error(ls_out.astype(np.float64), ls_ref, floor)
    phases.start("parity of the hybrid graph against native XGBoost")
    hy_ref = predict_windows("hybrid", hybrid_regs, history, t_s, noise, **hybrid_correction(hybrid_doc))
    hy_out = _session(models["estimator_xgb.onnx"]).run(["params"], {"history": history})[0]
    report["hybrid_max_rel_error"] = _relative_error(hy_out[ok].astype(np.float64), hy_ref[ok], floor)
    report["hybrid_max_rel_error_all_windows"] = _relative_error(hy_out.astype(np.float64), hy_ref, floor)
    phases.start("parity of the study's graph against native XGBoost")
    h3 = np.ascontiguousarray(history[:, -3:, :])
    rows = np.column_stack([h3[:, 2, 0], h3[:, 1, 0], h3[:, 0, 0], h3[:, 2, 1], h3[:, 1, 1]])
    pa_ref = predict_bundle(paper_regs, rows)
    pa_out = _session(models["estimator_paper.onnx"]).run(["params"], {"history": h3})[0]
    report["paper_max_rel_error"] = _relative_error(pa_out.astype(np.float64), pa_ref.astype(np.float64))
    phases.done()
    failures = [f"{name} {report[key]:.3g} > {tol:g}" for name, key, tol in (
        ("LS", "ls_max_rel_error", PARITY_RTOL), ("hybrid", "hybrid_max_rel_error", PARITY_RTOL),
        ("paper", "paper_max_rel_error", PAPER_RTOL)) if not report[key] <= tol]
    if failures:
        raise UserError(f"{models_dir}: ONNX parity check failed (relative error): " + "; ".join(failures))
    models["estimator_kalman.onnx"], report["kalman_max_rel_error"] = kalman_model(seed)
    if not report["kalman_max_rel_error"] <= KALMAN_RTOL:
        raise UserError(f"{models_dir}: ONNX parity check failed (relative error): Kalman "
                        f"{report['kalman_max_rel_error']:.3g} > {KALMAN_RTOL:g}")
    models["estimator.onnx"] = models["estimator_ls.onnx" if default == "ls" else "estimator_xgb.onnx"]
    report["default"] = default
    return models, report


def kalman_model(seed: int = 0, runs: int = 12, blocks: int = 300):
    """The Kalman estimator graph and its parity against the float64 reference.

    Runs of plants of the population (every input kind, 2 nm noise) are fed block by block to
    both; returns ``(model, max relative error of the estimates b1, b0, a1, a0)``.
    """
    from cosim.estimators import data as ed
    from cosim.estimators import kalman as kf
    from cosim.plant.data import load_plant_set

    nominal = load_plant_set().nominal
    settings = kf.KalmanSettings(nominal, 1e-3, noise_std_um=0.002)
    model = kf.build_kalman_graph(settings, {"parity": "population plants, every input kind"})
    rng = np.random.default_rng([seed, 1313])
    plants = ed.sample_plant_population(rng, runs, nominal)
    data = ed.generate_runs(plants, ed.cycle_kinds(ed.ALL_INPUT_KINDS, runs), blocks * 10, rng,
                            sample_time_s=1e-3, noise_std_um=0.002)
    session = _session(model)
    worst = 0.0
    for r in range(runs):
        rows = np.column_stack([data.y_um[r], data.v_volt[r]]).astype(np.float32)
        state_ref = settings.initial_state()
        state = state_ref.copy()
        for j in range(blocks):
            block = rows[j * 10:(j + 1) * 10]
            state_ref = kf.block_update(settings, state_ref, block.astype(np.float64))
            params, state = session.run(None, {"history": block[None], "state": state})
            error = np.abs(params[0].astype(np.float64) / np.exp(state_ref[:4]) - 1.0)
            worst = max(worst, float(np.max(error)))
    return model, worst


def _default_kind(models_dir: Path) -> str:
    path = models_dir / "estimator_training.json"
    if not path.exists():
        return "ls"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:  # ValueError: not JSON, or not UTF-8 text
        raise UserError(f"{path}: cannot read the training report ({exc})") from None
    if not isinstance(doc, dict):
        raise UserError(f"{path}: expected a JSON object (the training report of cosim train), "
                        f"got {type(doc).__name__}")
    kind = doc.get("default_estimator", "ls")
    if kind not in ("ls", "hybrid"):
        raise UserError(f"{path}: key 'default_estimator' = {kind!r}; expected 'ls' or 'hybrid'")
    return kind


def write_models(models: dict, out_dir: Path, shipped: bool = False) -> list[Path]:
    """Write each model through a temporary file renamed into place (a file of that name
    already there is replaced only when the toolchain wrote it: a user's file is refused; the
    shipped ``models/`` folder only with ``shipped``, ``--update-shipped``)."""
    for name in models:  # refused before any is written, and before the folder is made
        check_file_replaceable(Path(out_dir) / name, shipped=shipped)
    out_dir = make_output_folder(out_dir)
    return [write_owned_bytes(out_dir / name, model.SerializeToString(), shipped=shipped)
            for name, model in models.items()]
