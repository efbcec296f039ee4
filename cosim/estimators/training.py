"""``cosim train``: data, the study's grid-searched XGBoost estimator, the hybrid, and the report.

Writes to ``--out`` (default ``build/models/``; ``--update-shipped``: ``models/``):

- ``estimator_paper_xgb.json`` — the study's recipe (docs/method.md §5): one XGBoost model per
  target on ``[y(t), y(t-1), y(t-2), v(t), v(t-1)]``, 100,000 rows of the ten identified plants
  under swept sines, 2/3 train, grid search on the remaining third;
- ``estimator_hybrid_xgb.json`` — XGBoost residual models on top of the in-graph
  bias-compensated least squares, trained on the augmented plant population;
- ``estimator_training.json`` and ``estimator_training.png`` — the evaluation: mean nu-gap to the
  true plant on held-out plants and on held-out input types for every estimator, after one
  sample, 0.1 s and 1 s of data; its degradation with noise and window length; training times;
  single-window latencies.

XGBoost runs single-threaded (``nthread=1``; ``OMP_WAIT_POLICY=PASSIVE`` is set before it is
imported) so that results are reproducible and a busy second core does not stall it.
"""

from __future__ import annotations

import io
import itertools
import json
import os
import time
from pathlib import Path

import numpy as np

from cosim.files import check_file_replaceable, interrupts_deferred, write_owned_bytes
from cosim.progress import PhaseLog

__all__ = [
    "BLEND_GRID", "HYBRID_EARLY_STOPPING", "HYBRID_GRID", "HYBRID_MAX_ROUNDS", "HYBRID_PARAMS",
    "HYBRID_VALID_FRACTION", "NOISE_LEVELS_UM", "PAPER_GRID", "RELATIVE_CLIP", "REPORT_JSON",
    "REPORT_PNG", "WINDOW_LENGTH", "WINDOW_LENGTHS", "evaluate", "evaluate_set",
    "format_table", "hybrid_training_set", "latencies", "mean_nugap", "noise_sweep",
    "plot_report", "relative_target", "train_all", "train_hybrid", "train_paper",
    "window_sweep",
]


PAPER_GRID = {"learning_rate": (0.1, 0.2, 0.4), "n_estimators": (50, 100), "max_leaves": (8, 16)}
#: Hybrid trees: shallow, strongly regularised, subsampled; rounds by early stopping on the
#: validation runs; the grid below is searched on those runs (never on the held-out sets).
HYBRID_PARAMS = {"learning_rate": 0.05, "max_depth": 3, "reg_lambda": 10.0, "subsample": 0.8}
HYBRID_GRID = {"min_child_weight": (20.0, 200.0), "max_depth": (2, 3)}
HYBRID_MAX_ROUNDS = 2000
HYBRID_EARLY_STOPPING = 50
#: Residual target: relative error (true - LS) / |LS| clipped to +-RELATIVE_CLIP (the raw
#: residual is heavy-tailed: a poorly excited window's LS estimate is off by orders of magnitude,
#: and squared loss on those rows put large leaf values on well-estimated windows).
RELATIVE_CLIP = 0.05
#: Shrinkage of the correction, fitted on the validation runs (mean nu-gap), smallest on ties.
BLEND_GRID = tuple(np.round(np.linspace(0.0, 1.0, 11), 2))
#: Fraction of the training runs (whole runs) kept aside for validation.
HYBRID_VALID_FRACTION = 0.2
WINDOW_LENGTH = 1000
NOISE_LEVELS_UM = (1e-4, 1e-3, 1e-2)
WINDOW_LENGTHS = (50, 100, 200, 500, 1000)
REPORT_JSON = "estimator_training.json"
REPORT_PNG = "estimator_training.png"
PAPER_BUNDLE = "estimator_paper_xgb.json"
HYBRID_BUNDLE = "estimator_hybrid_xgb.json"
#: What :func:`train_all` writes into its folder.
OUTPUT_FILES = (PAPER_BUNDLE, HYBRID_BUNDLE, REPORT_JSON, REPORT_PNG)


def _xgb():
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from cosim.errors import import_optional

    import_optional("sklearn", "train")  # XGBRegressor is scikit-learn's estimator API
    return import_optional("xgboost", "train")


def fit_uninterrupted(regressor, *args, **kwargs):
    """``regressor.fit(*args, **kwargs)`` with Ctrl-C and SIGTERM held until it returns.

    XGBoost builds its training matrix through ctypes callbacks into Python; a signal handler
    that raises inside one is ignored by ctypes and leaves XGBoost's native state broken (the
    process then died of a heap corruption or a segmentation fault instead of stopping with
    ``cosim: interrupted``).  Held, the interrupt waits for the fit in progress and is raised
    after it (:func:`cosim.files.interrupts_deferred`).
    """
    with interrupts_deferred():
        regressor.fit(*args, **kwargs)
    return regressor


def _regressor(seed: int, **params):
    xgb = _xgb()
    return xgb.XGBRegressor(
        tree_method="hist", grow_policy="lossguide", max_depth=0, nthread=1, random_state=seed,
        objective="reg:squarederror", **params,
    )


def _bundle(kind: str, regressors, features, window_length, sample_time_s, noise_std_um, extra):
    models = [json.loads(bytes(r.get_booster().save_raw("json"))) for r in regressors]
    doc = {
        "format": "cosim-xgb-bundle", "kind": kind, "targets": ["p1", "p2", "z", "k"],
        "features": list(features), "window_length": window_length,
        "sample_time_s": sample_time_s, "noise_std_um": noise_std_um, "models": models,
    }
    doc.update(extra)
    return doc


# ----------------------------------------------------------------------------------------------
# The study's estimator


def train_paper(data, seed: int, grid: dict, progress: bool = True):
    """Grid search of one XGBoost model per target on the study's rows.

    Score: mean over targets of validation MSE / validation variance (lower is better).

    Returns
    -------
    best_params : dict
    regressors : list of XGBRegressor (trained on the train rows with ``best_params``)
    scores : list of (params, score)
    """
    from cosim.progress import progress_bar

    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())]
    x_tr = np.ascontiguousarray(data.x_train, np.float32)
    x_va = np.ascontiguousarray(data.x_valid, np.float32)
    best, scores = None, []
    for params in progress_bar(combos, desc="paper grid search", disable=not progress,
                               unit="fit"):
        regs, score = [], 0.0
        for t in range(4):
            reg = _regressor(seed, **params)
            fit_uninterrupted(reg, x_tr, data.y_train[:, t])
            err = reg.predict(x_va) - data.y_valid[:, t]
            score += float(np.mean(err**2) / max(np.var(data.y_valid[:, t]), 1e-300)) / 4.0
            regs.append(reg)
        scores.append((params, score))
        if best is None or score < best[1]:
            best = (params, score, regs)
    return best[0], best[2], scores


# ----------------------------------------------------------------------------------------------
# The hybrid


def hybrid_training_set(runs, window_length: int, starts, noise_std_um: float):
    """Windows at the given starts of each run: features, LS estimates, true params, coeffs."""
    from cosim.estimators.runtime import hybrid_features

    from cosim.estimators.data import history_windows

    feats, ls, true, coeffs = [], [], [], []
    for start in starts:
        history = history_windows(runs, window_length, start)
        f, params_ls = hybrid_features(history, runs.sample_time_s, noise_std_um)
        feats.append(f)
        ls.append(params_ls)
        true.append(runs.params)
        coeffs.append(runs.coeffs)
    return (np.vstack(feats).astype(np.float32), np.vstack(ls), np.vstack(true), np.vstack(coeffs))


def relative_target(true: np.ndarray, ls: np.ndarray) -> np.ndarray:
    """The trees' target: ``(true - ls) / |ls|`` clipped to +-:data:`RELATIVE_CLIP`."""
    scale = np.maximum(np.abs(ls), 1e-300)
    return np.clip((true - ls) / scale, -RELATIVE_CLIP, RELATIVE_CLIP)


def _hybrid_regressor(seed: int, n_estimators: int, early_stopping: int | None, **params):
    xgb = _xgb()
    return xgb.XGBRegressor(
        tree_method="hist", grow_policy="depthwise", nthread=1, random_state=seed,
        objective="reg:squarederror", n_estimators=n_estimators, early_stopping_rounds=early_stopping,
        **params,
    )


def _split_runs(runs, fraction: float, seed: int):
    """(train, validation) by whole runs, a seeded permutation."""
    from cosim.estimators.data import RunSet

    order = np.random.default_rng([seed, 31]).permutation(runs.n_runs)
    n_va = max(1, int(round(fraction * runs.n_runs)))

    def take(idx):
        idx = np.sort(idx)
        return RunSet(runs.y_um[idx], runs.v_volt[idx], runs.coeffs[idx], runs.kinds[idx],
                      runs.noise_std_um, runs.sample_time_s)

    return take(order[n_va:]), take(order[:n_va])


def train_hybrid(runs, window_length, starts, noise_std_um, seed, params, grid=None,
                 max_rounds=HYBRID_MAX_ROUNDS, valid_starts=None):
    """One XGBoost model per target on the clipped relative residual of the LS fit.

    The training runs are split by whole runs into train and validation (
    :data:`HYBRID_VALID_FRACTION`).  On the validation runs: the rounds of each target (early
    stopping), the grid point (mean nu-gap of ``ls + |ls| * trees``) and the blend factor
    (:data:`BLEND_GRID`, smallest on ties).  The final models are refitted on the train part with
    the chosen rounds (no early-stopping state in the shipped models).

    Returns
    -------
    regressors : list of 4 XGBRegressor
    n_rows : int
        Training windows.
    info : dict
        ``blend``, ``params``, ``rounds``, ``grid_scores``, ``validation`` (mean nu-gaps of LS,
        full correction and blended correction on the validation windows), ``validation_windows``.
    """
    grid = HYBRID_GRID if grid is None else grid
    tr, va = _split_runs(runs, HYBRID_VALID_FRACTION, seed)
    x, ls, true, _ = hybrid_training_set(tr, window_length, starts, noise_std_um)
    xv, lsv, truev, cv = hybrid_training_set(va, window_length, valid_starts or starts, noise_std_um)
    r, rv = relative_target(true, ls), relative_target(truev, lsv)

    def corrected(pred, blend):
        return lsv + blend * np.abs(lsv) * pred

    combos = [dict(zip(grid, values)) for values in itertools.product(*grid.values())]
    best, grid_scores = None, []
    for combo in combos:
        p = {**params, **combo}
        rounds, pred = [], []
        for t in range(4):
            reg = _hybrid_regressor(seed, max_rounds, HYBRID_EARLY_STOPPING, **p)
            fit_uninterrupted(reg, x, r[:, t], eval_set=[(xv, rv[:, t])], verbose=False)
            rounds.append(int(reg.best_iteration) + 1)
            pred.append(reg.predict(xv, iteration_range=(0, rounds[-1])))
        pred = np.column_stack(pred).astype(np.float64)
        score = mean_nugap(corrected(pred, 1.0), cv)
        grid_scores.append({"params": combo, "rounds": rounds, "validation_nugap_full": score})
        if best is None or score < best[0]:
            best = (score, p, rounds, pred)
    score, p, rounds, pred = best
    blend_scores = {float(a): mean_nugap(corrected(pred, a), cv) for a in BLEND_GRID}
    blend = min(blend_scores, key=lambda a: (blend_scores[a], a))
    regs = []
    for t in range(4):
        reg = _hybrid_regressor(seed, rounds[t], None, **p)
        fit_uninterrupted(reg, x, r[:, t])
        regs.append(reg)
    info = {"blend": blend, "params": p, "rounds": rounds, "grid_scores": grid_scores,
            "blend_scores": {f"{a:g}": g for a, g in blend_scores.items()},
            "validation": {"ls": blend_scores[0.0], "full": blend_scores[1.0], "blended": blend_scores[blend]},
            "train_windows": int(x.shape[0]), "validation_windows": int(xv.shape[0]),
            "validation_runs": int(va.n_runs), "relative_clip": RELATIVE_CLIP}
    return regs, x.shape[0], info


# ----------------------------------------------------------------------------------------------
# Evaluation


def mean_nugap(estimates: np.ndarray, true_coeffs: np.ndarray) -> float:
    """Mean nu-gap between estimates ``(p1, p2, z, k)`` and the true plants, per run rows.

    ``estimates`` has shape (R, 4) or (R, m, 4) (m estimates per run); implausible or
    non-finite estimates count as 1 (the nu-gap's maximum).
    """
    from cosim.estimators.data import params_to_coeffs
    from cosim.design.gap import nugap_second_order
    from cosim.plant.data import PlantModel

    est = np.asarray(estimates, float)
    if est.ndim == 2:
        est = est[:, None, :]
    total = 0.0
    for r in range(est.shape[0]):
        c = params_to_coeffs(est[r])
        finite = np.all(np.isfinite(c), axis=1)
        g = np.ones(c.shape[0])
        if np.any(finite):
            true = PlantModel("true", *true_coeffs[r])
            g[finite] = nugap_second_order(*c[finite].T, true)
        total += float(np.mean(g))
    return total / est.shape[0]


def _session(model):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def _run_graph(session, history):
    feeds = {"history": np.ascontiguousarray(history, np.float32)}
    return session.run(["params"], feeds)[0].astype(np.float64)


class _Graphs:
    """ONNX graphs of every estimator at any window length (built on demand, cached)."""

    def __init__(self, paper_regs, hybrid_regs, sample_time_s, noise_std_um, training_range, correction=None):
        from cosim.estimators import graphs as eg

        self.correction = dict(correction or {})

        self.eg = eg
        self.paper_trees = eg.convert_tree_models(paper_regs, 5)
        self.hybrid_trees = eg.convert_tree_models(hybrid_regs, len(eg.HYBRID_FEATURES))
        self.sample_time_s = sample_time_s
        self.noise_std_um = noise_std_um
        self.training_range = training_range
        self._cache = {}

    def model(self, kind: str, window_length: int, noise_std_um: float | None = None):
        """The graph and its session; ``noise_std_um`` (the LS stage's constant) defaults to the
        training noise."""
        noise = self.noise_std_um if noise_std_um is None or kind == "paper" else noise_std_um
        eg, key = self.eg, (kind, window_length, noise)
        if key not in self._cache:
            if kind == "ls":
                m = eg.build_ls_graph(window_length, self.sample_time_s, noise, self.training_range)
            elif kind == "hybrid":
                m = eg.build_hybrid_graph(window_length, self.sample_time_s, noise,
                                          self.hybrid_trees, self.training_range, **self.correction)
            else:
                m = eg.build_paper_graph(window_length, self.sample_time_s, self.paper_trees,
                                         self.training_range)
            self._cache[key] = (m, _session(m))
        return self._cache[key]

    def predict(self, kind, history, noise_std_um=None):
        _, session = self.model(kind, history.shape[1], noise_std_um)
        return _run_graph(session, history)


def _recursive_final(runs, n_rows, instrumental, forgetting=0.999):
    from cosim.estimators.runtime import arx_to_params
    from cosim.estimators.runtime import recursive_arx

    history = np.stack([runs.y_um[:, :n_rows], runs.v_volt[:, :n_rows]], axis=2)
    theta = recursive_arx(history, forgetting, instrumental)[:, -1]
    return arx_to_params(theta, runs.sample_time_s)


def evaluate_set(runs, graphs, nominal_params, average_params, paper_row_stride=10):
    """Table rows ``{estimator: {"1 sample": .., "0.1 s": .., "1 s": ..}}`` for one run set."""
    from cosim.estimators.data import history_windows

    n01, n1 = int(round(0.1 / runs.sample_time_s)), int(round(1.0 / runs.sample_time_s))
    h01, h1 = history_windows(runs, n01), history_windows(runs, n1)
    coeffs = runs.coeffs
    table = {}
    # paper, one sample: windows of the three newest rows at several times of each run
    starts = range(0, n1 - 3, 10 * paper_row_stride)
    single = np.stack([graphs.predict("paper", history_windows(runs, 3, s)) for s in starts], axis=1)
    table["paper"] = {
        "1 sample": mean_nugap(single, coeffs),
        "0.1 s": mean_nugap(graphs.predict("paper", h01), coeffs),
        "1 s": mean_nugap(graphs.predict("paper", h1), coeffs),
    }
    for kind, label in (("ls", "default (LS)"), ("hybrid", "xgb hybrid")):
        table[label] = {
            "1 sample": None,
            "0.1 s": mean_nugap(graphs.predict(kind, h01, runs.noise_std_um), coeffs),
            "1 s": mean_nugap(graphs.predict(kind, h1, runs.noise_std_um), coeffs),
        }
    for instrumental, label in ((False, "RLS"), (True, "IV")):
        table[label] = {
            "1 sample": None,
            "0.1 s": mean_nugap(_recursive_final(runs, n01, instrumental), coeffs),
            "1 s": mean_nugap(_recursive_final(runs, n1, instrumental), coeffs),
        }
    for label, params in (("nominal", nominal_params), ("constant-average", average_params)):
        g = mean_nugap(np.tile(params, (runs.n_runs, 1)), coeffs)
        table[label] = {"1 sample": g, "0.1 s": g, "1 s": g}
    return table


def noise_sweep(runs, graphs, nominal_params, seed):
    """Mean nu-gap after 1 s versus sensor noise (um), graphs told the true noise level."""
    from cosim.estimators.data import history_windows, with_noise

    n1 = int(round(1.0 / runs.sample_time_s))
    out = {}
    for i, noise in enumerate(NOISE_LEVELS_UM):
        r = with_noise(runs, noise, np.random.default_rng([seed, 7, i]))
        h = history_windows(r, n1)
        out[f"{noise * 1e3:g} nm"] = {
            "default (LS)": mean_nugap(graphs.predict("ls", h, noise), r.coeffs),
            "xgb hybrid": mean_nugap(graphs.predict("hybrid", h, noise), r.coeffs),
            "RLS": mean_nugap(_recursive_final(r, n1, False), r.coeffs),
            "IV": mean_nugap(_recursive_final(r, n1, True), r.coeffs),
            "nominal": mean_nugap(np.tile(nominal_params, (r.n_runs, 1)), r.coeffs),
        }
    return out


def window_sweep(runs, graphs):
    """Mean nu-gap of the LS and hybrid graphs versus window length L (samples)."""
    from cosim.estimators.data import history_windows

    out = {}
    for L in WINDOW_LENGTHS:
        if L > runs.n_samples:
            continue
        h = history_windows(runs, L)
        out[str(L)] = {
            "default (LS)": mean_nugap(graphs.predict("ls", h, runs.noise_std_um), runs.coeffs),
            "xgb hybrid": mean_nugap(graphs.predict("hybrid", h, runs.noise_std_um), runs.coeffs),
        }
    return out


def _median_us(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def latencies(graphs, paper_regs, hybrid_regs, runs, window_length, repeats=300):
    """Single-window latency, us (median): onnxruntime with a reused buffer, native XGBoost."""
    from cosim.estimators.runtime import predict_bundle, predict_windows
    from cosim.estimators.data import history_windows

    out = {}
    h = np.ascontiguousarray(history_windows(runs, window_length)[:1])
    h3 = np.ascontiguousarray(history_windows(runs, 3)[:1])
    for kind, label, hist in (("ls", "onnx default (LS)", h), ("hybrid", "onnx xgb hybrid", h),
                              ("paper", "onnx paper", h3)):
        _, session = graphs.model(kind, hist.shape[1])
        feeds = {"history": hist}
        session.run(["params"], feeds)
        out[label] = _median_us(lambda: session.run(["params"], feeds), repeats)
    out["native xgb hybrid (numpy features + 4 boosters)"] = _median_us(
        lambda: predict_windows("hybrid", hybrid_regs, h, runs.sample_time_s, runs.noise_std_um,
                                **graphs.correction), repeats)
    row = np.ascontiguousarray(h3[0, :, 0][::-1].tolist() + h3[0, 1:, 1][::-1].tolist(), np.float32)[None]
    out["native xgb paper (one row, 4 boosters)"] = _median_us(lambda: predict_bundle(paper_regs, row), repeats)
    return out


# ----------------------------------------------------------------------------------------------
# The command


def _config(quick: bool) -> dict:
    if quick:
        return dict(paper_rows=6000, grid={"learning_rate": (0.4,), "n_estimators": (20,), "max_leaves": (16,)},
                    n_train_runs=120, n_eval_runs=30, hybrid_starts=(0, 500), train_samples=1500,
                    hybrid_params=HYBRID_PARAMS, hybrid_grid={"min_child_weight": (20.0,), "max_depth": (3,)},
                    hybrid_max_rounds=100)
    return dict(paper_rows=100_000, grid=PAPER_GRID, n_train_runs=1500, n_eval_runs=150,
                hybrid_starts=(0, 250, 500, 750, 1000), train_samples=2000, hybrid_params=HYBRID_PARAMS,
                hybrid_grid=HYBRID_GRID, hybrid_max_rounds=HYBRID_MAX_ROUNDS)


def train_all(out_dir: Path, seed: int, quick: bool = False, progress: bool = True,
              report: bool = True, shipped: bool = False) -> dict:
    """Generate data, train both XGBoost estimators, evaluate; write bundles and report.

    A file of :data:`OUTPUT_FILES` in ``out_dir`` that the toolchain did not write, or an
    ``out_dir`` in the shipped ``models/`` folder without ``shipped`` (``--update-shipped``),
    is refused before any work (:func:`cosim.files.check_file_replaceable`)."""
    from cosim.estimators import data as ed
    from cosim.design.inputs import load_design_inputs
    from cosim.plant.data import load_plant_set

    out_dir = Path(out_dir)
    for name in OUTPUT_FILES if report else (PAPER_BUNDLE, HYBRID_BUNDLE):
        check_file_replaceable(out_dir / name, shipped=shipped)
    cfg = _config(quick)
    plants = load_plant_set()
    nominal = plants.nominal
    sample_time_s = load_design_inputs().sample_time_s
    noise = ed.DEFAULT_NOISE_STD_UM
    identified = ed.plant_coeffs(plants.identified)
    streams = np.random.SeedSequence(seed).spawn(3)

    phases = PhaseLog("cosim train", progress)
    t0 = time.perf_counter()
    phases.start("generating the study's data set")
    paper_data = ed.paper_dataset(identified, np.random.default_rng(streams[0]), total_rows=cfg["paper_rows"],
                                  sample_time_s=sample_time_s, noise_std_um=noise)
    phases.done()  # the grid search has its own bar
    best, paper_regs, scores = train_paper(paper_data, seed, cfg["grid"], progress)
    paper_time_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    rng_h = np.random.default_rng(streams[1])
    phases.start("generating the hybrid estimator's training runs")
    train_plants = ed.sample_plant_population(rng_h, cfg["n_train_runs"], nominal)
    train_runs = ed.generate_runs(train_plants, ed.cycle_kinds(ed.TRAIN_INPUT_KINDS, cfg["n_train_runs"]),
                                  cfg["train_samples"], rng_h, sample_time_s=sample_time_s, noise_std_um=noise)
    phases.start("training the hybrid estimator (XGBoost on the LS residual)")
    hybrid_regs, hybrid_rows, hybrid_info = train_hybrid(
        train_runs, WINDOW_LENGTH, cfg["hybrid_starts"], noise, seed, cfg["hybrid_params"],
        cfg["hybrid_grid"], cfg["hybrid_max_rounds"])
    correction = {"blend": hybrid_info["blend"], "relative": True}
    hybrid_time_s = time.perf_counter() - t0

    spread = ed.DEFAULT_SPREAD
    training_range = {
        "plants": f"ten identified plants and G0 +-{spread:.0%} per coefficient (b1, b0, a1, a0), real poles",
        "b1": [nominal.b1 * (1 - spread), nominal.b1 * (1 + spread)],
        "b0": [nominal.b0 * (1 - spread), nominal.b0 * (1 + spread)],
        "a1": [nominal.a1 * (1 - spread), nominal.a1 * (1 + spread)],
        "a0": [nominal.a0 * (1 - spread), nominal.a0 * (1 + spread)],
        "inputs": list(ed.TRAIN_INPUT_KINDS), "validated_inputs": list(ed.ALL_INPUT_KINDS),
        "noise_std_um": noise, "v_volt": [0.0, 9.0],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    paper_doc = _bundle("paper", paper_regs, ("y(t)", "y(t-1)", "y(t-2)", "v(t)", "v(t-1)"), 3, sample_time_s,
                        noise, {"grid": {k: list(v) for k, v in cfg["grid"].items()}, "best": best,
                                "seed": seed, "training_range": training_range})
    from cosim.estimators.graphs import HYBRID_FEATURES

    hybrid_doc = _bundle("hybrid", hybrid_regs, HYBRID_FEATURES, WINDOW_LENGTH, sample_time_s, noise,
                         {"params": hybrid_info["params"], "rounds": hybrid_info["rounds"], "seed": seed,
                          "training_range": training_range, "residual": "relative",
                          "relative_clip": RELATIVE_CLIP, "blend": hybrid_info["blend"]})
    summary = {"seed": seed, "quick": quick, "paper_best": best,
               "paper_grid_scores": [{"params": p, "score": s} for p, s in scores],
               "training_time_s": {"paper_grid_search": paper_time_s, "hybrid": hybrid_time_s},
               "hybrid_training_windows": hybrid_rows, "hybrid_selection": hybrid_info,
               "training_range": training_range}
    if report:
        phases.start("evaluating every estimator on the held-out sets")
        summary.update(evaluate(seed, cfg, nominal, identified, paper_regs, hybrid_regs, paper_data,
                                sample_time_s, noise, training_range, correction))
    from cosim.files import interrupts_deferred

    with interrupts_deferred():  # the set of files is left whole: all new, or all old
        _write_json(out_dir / PAPER_BUNDLE, paper_doc, shipped)
        _write_json(out_dir / HYBRID_BUNDLE, hybrid_doc, shipped)
        if report:
            phases.start("writing the report and its figure")
            _write_json(out_dir / REPORT_JSON, summary, shipped)
            plot_report(summary, out_dir / REPORT_PNG, shipped)
    phases.done()
    return summary


def evaluate(seed, cfg, nominal, identified, paper_regs, hybrid_regs, paper_data, sample_time_s, noise,
             training_range, correction=None) -> dict:
    """Every estimator on the held-out sets; noise and window sweeps; latencies."""
    from cosim.estimators import data as ed

    splits = ed.make_splits(seed + 1, nominal, identified, n_train_runs=1, n_eval_runs=cfg["n_eval_runs"],
                            n_samples=1000, sample_time_s=sample_time_s, noise_std_um=noise)
    graphs = _Graphs(paper_regs, hybrid_regs, sample_time_s, noise, training_range, correction)
    nominal_params = np.array(nominal.poles_zero_gain())
    average_params = paper_data.y_train.mean(axis=0)
    tables = {
        "heldout_plants": evaluate_set(splits.heldout_plants, graphs, nominal_params, average_params),
        "heldout_inputs": evaluate_set(splits.heldout_inputs, graphs, nominal_params, average_params),
        "identified_sweep": evaluate_set(splits.identified, graphs, nominal_params, average_params),
    }
    return {
        "tables": tables,
        "default_estimator": "ls",
        "hybrid_better_on_both_heldout_sets": _hybrid_better_on_both(tables),
        "noise_sweep": {"heldout_plants": noise_sweep(splits.heldout_plants, graphs, nominal_params, seed),
                        "heldout_inputs": noise_sweep(splits.heldout_inputs, graphs, nominal_params, seed)},
        "window_sweep": {"heldout_plants": window_sweep(splits.heldout_plants, graphs),
                         "heldout_inputs": window_sweep(splits.heldout_inputs, graphs)},
        "latency_us": latencies(graphs, paper_regs, hybrid_regs, splits.heldout_inputs, WINDOW_LENGTH),
        "per_kind_1s": _per_kind(splits, graphs),
    }


def _per_kind(splits, graphs) -> dict:
    from cosim.estimators.data import history_windows

    out = {}
    for runs in (splits.heldout_plants, splits.heldout_inputs):
        h = history_windows(runs, 1000)
        ls = graphs.predict("ls", h, runs.noise_std_um)
        hy = graphs.predict("hybrid", h, runs.noise_std_um)
        for kind in sorted(set(runs.kinds.tolist())):
            m = runs.kinds == kind
            out[kind] = {"default (LS)": mean_nugap(ls[m], runs.coeffs[m]),
                         "xgb hybrid": mean_nugap(hy[m], runs.coeffs[m])}
    return out


def _hybrid_better_on_both(tables) -> bool:
    """Whether the hybrid beats the LS after 1 s on both held-out sets.

    Recorded only: the default stays the LS graph (the C controller FMU mirrors it); switching
    it is a separate decision.
    """
    return bool(all(tables[s]["xgb hybrid"]["1 s"] < tables[s]["default (LS)"]["1 s"]
                    for s in ("heldout_plants", "heldout_inputs")))


def _write_json(path: Path, doc, shipped: bool = False) -> None:
    text = json.dumps(doc, indent=1, sort_keys=True, default=float) + "\n"
    write_owned_bytes(path, text.encode("utf-8"), shipped=shipped)


def format_table(summary: dict) -> str:
    """The printed table of mean nu-gaps (and the timing lines)."""
    lines = []
    for name, table in summary["tables"].items():
        lines.append(f"\nmean nu-gap to the true plant, {name.replace('_', ' ')}")
        lines.append(f"{'estimator':<18}{'1 sample':>12}{'0.1 s':>12}{'1 s':>12}")
        for est, row in table.items():
            cells = "".join(f"{'-' if row[c] is None else format(row[c], '.6f'):>12}"
                            for c in ("1 sample", "0.1 s", "1 s"))
            lines.append(f"{est:<18}{cells}")
    lines.append("\nmean nu-gap after 1 s versus sensor noise (held-out inputs)")
    for noise, row in summary["noise_sweep"]["heldout_inputs"].items():
        lines.append(f"  {noise:>7}: " + ", ".join(f"{k} {v:.6f}" for k, v in row.items()))
    lines.append("mean nu-gap versus window length L (held-out inputs)")
    for L, row in summary["window_sweep"]["heldout_inputs"].items():
        lines.append(f"  L={L:>5}: " + ", ".join(f"{k} {v:.6f}" for k, v in row.items()))
    t = summary["training_time_s"]
    lines.append(f"\ntraining time: paper grid search {t['paper_grid_search']:.1f} s, hybrid {t['hybrid']:.1f} s")
    lines.append(f"paper grid picks {summary['paper_best']}")
    lines.append("single-window latency (median, us): " +
                 ", ".join(f"{k} {v:.1f}" for k, v in summary["latency_us"].items()))
    sel = summary.get("hybrid_selection", {})
    if sel:
        v = sel["validation"]
        lines.append(f"hybrid (chosen on {sel['validation_runs']} validation runs): {sel['params']}, rounds "
                     f"{sel['rounds']}, blend {sel['blend']:g}; validation nu-gap LS {v['ls']:.6f}, "
                     f"full correction {v['full']:.6f}, blended {v['blended']:.6f}")
    lines.append(f"estimator.onnx, the windowed estimator of the history -> params contract: "
                 f"{summary['default_estimator']} (hybrid better on both held-out sets: "
                 f"{summary.get('hybrid_better_on_both_heldout_sets')})")
    return "\n".join(lines)


def plot_report(summary: dict, path: Path, shipped: bool = False) -> None:
    """Bar chart of the 1 s nu-gaps per set, and the noise and window-length curves."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5))
    names = list(next(iter(summary["tables"].values())).keys())
    width = 0.8 / len(summary["tables"])
    for i, (set_name, table) in enumerate(summary["tables"].items()):
        axes[0].bar(np.arange(len(names)) + i * width, [table[n]["1 s"] for n in names], width, label=set_name)
    axes[0].set_xticks(np.arange(len(names)) + 0.4 - width / 2, names, rotation=35, ha="right")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("mean nu-gap to true plant after 1 s")
    axes[0].legend(fontsize=8)
    sweep = summary["noise_sweep"]["heldout_inputs"]
    levels = [float(k.split()[0]) for k in sweep]
    for est in next(iter(sweep.values())):
        axes[1].loglog(levels, [sweep[k][est] for k in sweep], "o-", label=est)
    axes[1].set_xlabel("sensor noise std, nm")
    axes[1].set_ylabel("mean nu-gap (held-out inputs, 1 s)")
    axes[1].legend(fontsize=8)
    ws = summary["window_sweep"]["heldout_inputs"]
    for est in next(iter(ws.values())):
        axes[2].loglog([int(k) for k in ws], [ws[k][est] for k in ws], "o-", label=est)
    axes[2].set_xlabel("window length L, samples")
    axes[2].set_ylabel("mean nu-gap (held-out inputs, 1 nm)")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    write_owned_bytes(path, buffer.getvalue(), shipped=shipped)
