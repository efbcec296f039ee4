"""The Kalman filter with an XGBoost correction: ``estimator = "kalman_xgb"`` (docs/method.md §5.4).

Role
    The default filter (:mod:`cosim.estimators.kalman`) moves only what the data inform and
    keeps the rest at its prior; where the closed-loop data are poor (the first blocks of an
    edge, the directions a tone or a ramp does not excite, a hysteretic plant whose rising and
    falling edges fit different linear models) its estimate lags or is biased.  Trees trained
    on closed-loop windows of drawn plants predict that error, ``log(true) - x``, from what the
    loop itself knows after each block: the filter's state (x relative to G0, its standard
    deviations and correlations) and excitation measures of the loop's own signals (y, v).  The
    estimate handed on is ``exp(x + blend * clip(correction))``, kept within the filter's
    envelope; the filter's own state is not touched (a learnt correction fed back as a
    measurement would be counted again at every block).  The estimate goes through the same
    guard as every other.

Files
    ``models/estimator_kalman.onnx`` (the filter, unchanged) and
    ``models/estimator_kalman_xgb.onnx``: the correction, ``features`` float32 ``[1, F]`` ->
    ``correction`` float32 ``[1, 4]`` (log units, b1, b0, a1, a0; already clipped and blended),
    metadata ``cosim.estimator`` = ``kalman_xgb``, ``features`` (the names of
    :data:`FEATURES`, in order), ``blend``, ``clip_log``, ``sample_time_s``, ``block_rows``.
    Trained by ``cosim train --kalman-xgb`` (:mod:`cosim.estimators.kalman_xgb_training`).
"""

from __future__ import annotations

import json
import math

import numpy as np

from cosim.errors import UserError
from cosim.estimators.kalman import KalmanEstimator, model_from_log

__all__ = [
    "CORRECTION_INPUT", "CORRECTION_OUTPUT", "EXCITATION_DECAY", "FEATURES", "KalmanXgbEstimator",
    "WindowFeatures", "build_correction_graph", "fused_correction", "load_correction_file",
]

CORRECTION_INPUT = "features"
CORRECTION_OUTPUT = "correction"
EXCITATION_DECAY = 0.9
"""Per-block forgetting factor of the excitation measures (about 10 blocks = 100 samples)."""
_FLOOR = 1e-12

FEATURES = (
    "dx_b1", "dx_b0", "dx_a1", "dx_a0",                       # x - log(G0)
    "log_std_b1", "log_std_b0", "log_std_a1", "log_std_a0",   # 0.5 log diag P
    "corr_b1_b0", "corr_b1_a1", "corr_b1_a0", "corr_b0_a1", "corr_b0_a0", "corr_a1_a0",
    "log10_v2", "log10_dv2", "log10_y2", "log10_dy2",         # excitation (EW means per block)
    "direction",                                              # EW sign of the block's y change
    "log10_step2",                                            # EW squared step of the filter
)
"""The correction's inputs, computed after every filter block (:class:`WindowFeatures`)."""


class WindowFeatures:
    """The features of :data:`FEATURES` from the filter state and the loop's raw block rows.

    Parameters
    ----------
    x0 : ndarray, shape (4,)
        ``log(G0)``.
    decay : float
        Per-block forgetting of the excitation measures.

    Units: y in um, v in V; the excitation measures are exponentially weighted means of the
    block's ``y^2`` (um^2), ``v^2`` (V^2) and of their sample-to-sample differences squared.
    """

    def __init__(self, x0: np.ndarray, decay: float = EXCITATION_DECAY) -> None:
        self.x0 = np.asarray(x0, float)
        self.decay = float(decay)
        self.reset()

    def reset(self) -> None:
        self._energy = np.zeros(4)  # v2, dv2, y2, dy2
        self._direction = 0.0
        self._step2 = 0.0
        self._last = None  # the previous block's last row (y, v)
        self._x_prev = self.x0.copy()
        self.vector = np.zeros((1, len(FEATURES)), np.float32)

    def update(self, state: np.ndarray, rows_yv: np.ndarray) -> np.ndarray:
        """Take the filter state after a block and the block's rows; returns ``[1, F]`` float32."""
        x = state[:4]
        p = state[4:20].reshape(4, 4)
        y, v = rows_yv[:, 0], rows_yv[:, 1]
        if self._last is None:
            dy, dv = np.diff(y), np.diff(v)
        else:
            dy, dv = np.diff(y, prepend=self._last[0]), np.diff(v, prepend=self._last[1])
        self._last = (float(y[-1]), float(v[-1]))
        block = np.array([np.mean(v * v), np.mean(dv * dv), np.mean(y * y), np.mean(dy * dy)])
        lam = self.decay
        self._energy = lam * self._energy + (1.0 - lam) * block
        change = float(y[-1] - y[0])
        self._direction = lam * self._direction + (1.0 - lam) * change / (abs(change) + 1e-3)
        step = x - self._x_prev
        self._x_prev = x.copy()
        self._step2 = lam * self._step2 + (1.0 - lam) * float(step @ step)
        std = np.sqrt(np.maximum(np.diag(p), _FLOOR))
        corr = p / np.outer(std, std)
        out = self.vector[0]
        out[0:4] = x - self.x0
        out[4:8] = np.log(std)
        out[8:14] = corr[np.triu_indices(4, 1)]
        out[14:18] = np.log10(self._energy + _FLOOR)
        out[18] = self._direction
        out[19] = math.log10(self._step2 + _FLOOR)
        return self.vector


def fused_correction(p: np.ndarray, correction: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """The trees' correction weighed against the filter's own confidence, log units.

    The trees' output is taken as a measurement of ``log(true) - x`` with the covariance of
    their validation residuals ``R``; fused with the filter's ``N(0, P)``:
    ``P (P + R)^-1 correction``.  Where the filter is sure (``P`` << ``R``: the directions the
    data inform) the correction vanishes; where it holds only its prior it passes in part.

    Parameters
    ----------
    p : ndarray, shape (4, 4)
        The filter's covariance of x after the block.
    correction : ndarray, shape (4,)
        The trees' (clipped, blended) output.
    residual : ndarray, shape (4, 4)
        ``R``.
    """
    return p @ np.linalg.solve(p + residual, correction)


# ----------------------------------------------------------------------------------------------
# The correction file


def build_correction_graph(tree_models, blend: float, clip_log: float, sample_time_s: float,
                           block_rows: int, training: dict, residual_covariance=None):
    """One ONNX graph of the four converted tree models: ``features`` -> ``correction``.

    ``correction = blend * clip(trees(features), -clip_log, clip_log)``, float32 ``[1, 4]``.
    """
    from onnx import TensorProto, checker, helper

    from cosim.estimators.graphs import DEFAULT_OPSET, ML_OPSET, _Builder, _tree_outputs

    if len(tree_models) != 4:
        raise ValueError("one tree model per coefficient (b1, b0, a1, a0) expected")
    b = _Builder("kx_")
    columns = _tree_outputs(b, tree_models, CORRECTION_INPUT)
    stacked = b.op("Concat", *columns, axis=1)
    low = b.const(np.array(-clip_log, np.float32), np.float32, "low")
    high = b.const(np.array(clip_log, np.float32), np.float32, "high")
    clipped = b.op("Clip", stacked, low, high)
    b.nodes.append(helper.make_node(
        "Mul", [clipped, b.const(np.array(blend, np.float32), np.float32, "blend")],
        [CORRECTION_OUTPUT]))
    inputs = [helper.make_tensor_value_info(CORRECTION_INPUT, TensorProto.FLOAT, [1, len(FEATURES)])]
    outputs = [helper.make_tensor_value_info(CORRECTION_OUTPUT, TensorProto.FLOAT, [1, 4])]
    graph = helper.make_graph(b.nodes, "cosim_kalman_xgb_correction", inputs, outputs,
                              b.initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", DEFAULT_OPSET),
                                                    helper.make_opsetid("ai.onnx.ml", ML_OPSET)],
                              producer_name="cosim")
    model.ir_version = 8
    metadata = {
        "cosim.estimator": "kalman_xgb",
        "base": "estimator_kalman.onnx",
        "features": ",".join(FEATURES),
        "targets": "b1,b0,a1,a0",
        "input": f"{CORRECTION_INPUT} float32 [1, {len(FEATURES)}]: after each filter block, the "
                 "features named in 'features' (cosim.estimators.kalman_xgb.WindowFeatures)",
        "output": f"{CORRECTION_OUTPUT} float32 [1, 4]: log(true) - x of b1, b0, a1, a0 to add "
                  "to the filter's x (already clipped to +-clip_log and multiplied by blend)",
        "blend": repr(float(blend)),
        "clip_log": repr(float(clip_log)),
        "sample_time_s": repr(float(sample_time_s)),
        "block_rows": str(int(block_rows)),
        "residual_covariance": json.dumps(np.asarray(
            np.eye(4) * clip_log**2 if residual_covariance is None else residual_covariance,
            float).tolist()),
        "fusion": "the runtime adds P (P + R)^-1 correction to the filter's x, P the filter's "
                  "covariance after the block (state[4:20]), R = residual_covariance (the "
                  "trees' validation residuals, log units squared)",
        "training": json.dumps(training, sort_keys=True),
    }
    helper.set_model_props(model, metadata)
    checker.check_model(model)
    return model


def _session(data: bytes):
    import onnxruntime as ort

    from cosim.estimators.runtime import loop_session_options

    return ort.InferenceSession(data, loop_session_options(), providers=["CPUExecutionProvider"])


def load_correction_file(path, sample_time_s: float, block_rows: int):
    """Open a correction file and check its contract; returns ``(session, metadata)``.

    Raises
    ------
    UserError
        Missing or unreadable; not a ``kalman_xgb`` correction (input ``features`` float32
        ``[1, F]`` with F = len(FEATURES) and the same feature names, output ``correction``
        float32 ``[1, 4]``); built for another sample time or block length than the filter.
    """
    from pathlib import Path

    from cosim.estimators.runtime import MAX_ONNX_BYTES
    from cosim.files import read_bytes_bounded

    path = Path(path)
    data = read_bytes_bounded(path, MAX_ONNX_BYTES, "estimator file")
    try:
        session = _session(data)
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises several types
        raise UserError(f"{path}: onnxruntime cannot load the model ({exc})") from None
    meta = session.get_modelmeta().custom_metadata_map
    ins, outs = session.get_inputs(), session.get_outputs()
    found = (f"found inputs {[(i.name, i.type, i.shape) for i in ins]}, outputs "
             f"{[(o.name, o.type, o.shape) for o in outs]}, cosim.estimator = "
             f"{meta.get('cosim.estimator')!r}")
    if (meta.get("cosim.estimator") != "kalman_xgb" or len(ins) != 1 or len(outs) != 1
            or ins[0].name != CORRECTION_INPUT or ins[0].type != "tensor(float)"
            or list(ins[0].shape) != [1, len(FEATURES)] or outs[0].name != CORRECTION_OUTPUT
            or outs[0].type != "tensor(float)" or list(outs[0].shape) != [1, 4]):
        raise UserError(f"{path}: not a cosim kalman_xgb correction (expected input "
                        f"{CORRECTION_INPUT} float32 [1, {len(FEATURES)}], output "
                        f"{CORRECTION_OUTPUT} float32 [1, 4], metadata cosim.estimator = "
                        f"'kalman_xgb'; {found})")
    if meta.get("features") != ",".join(FEATURES):
        raise UserError(f"{path}: metadata 'features' = {meta.get('features')!r}; expected "
                        f"{','.join(FEATURES)!r} (a correction trained on other features)")
    try:
        t_file, rows_file = float(meta["sample_time_s"]), int(meta["block_rows"])
    except (KeyError, ValueError):
        raise UserError(f"{path}: metadata 'sample_time_s' and 'block_rows' expected") from None
    try:
        residual = np.array(json.loads(meta["residual_covariance"]), float)
    except (KeyError, ValueError, TypeError):
        residual = None
    if residual is None or residual.shape != (4, 4) or not np.all(np.isfinite(residual)) or \
            np.any(np.linalg.eigvalsh(0.5 * (residual + residual.T)) <= 0.0):
        raise UserError(f"{path}: metadata 'residual_covariance' must be a positive definite "
                        "4 x 4 matrix (the trees' residual covariance, log units squared)")
    if abs(t_file - sample_time_s) > 1e-15 or rows_file != block_rows:
        raise UserError(f"{path}: built for sample_time_s = {t_file:g}, block_rows = {rows_file};"
                        f" the filter has {sample_time_s:g}, {block_rows}")
    return session, meta


# ----------------------------------------------------------------------------------------------
# The estimator in the loop


class KalmanXgbEstimator(KalmanEstimator):
    """The Kalman filter (its ONNX file) plus the tree correction after every block.

    Parameters
    ----------
    path : path-like
        The filter's ONNX file (``models/estimator_kalman.onnx``).
    correction_path : path-like or None
        The correction's ONNX file; None runs the filter alone (the training runs use that to
        record features on the filter's own closed loop).
    noise_std_um : float, optional
        As :class:`~cosim.estimators.kalman.KalmanEstimator`.
    v_lag_samples : {1, 0}
    recorder : list, optional
        When given, ``(update_index, features, state[:20])`` is appended after every block
        (training): ``update_index`` is the number of ``update`` calls so far (the master's
        sample k at which this block's estimate is handed on is ``update_index - 1``),
        ``state[:20]`` the filter's x and P after the block.
    """

    def __init__(self, path, correction_path=None, noise_std_um: float | None = None,
                 v_lag_samples: int = 1, recorder: list | None = None) -> None:
        super().__init__(path, noise_std_um=noise_std_um, v_lag_samples=v_lag_samples)
        self.correction_path = correction_path
        self.recorder = recorder
        self._features = WindowFeatures(self.settings.x0)
        if correction_path is None:
            self.correction_session, self.correction_metadata = None, {}
        else:
            self.correction_session, self.correction_metadata = load_correction_file(
                correction_path, self.sample_time_s, self.settings.block_rows)
            self._residual = np.array(json.loads(self.correction_metadata["residual_covariance"]))
        self.correction = np.zeros(4)
        self._updates = 0

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "_features"):
            self._features.reset()
            self.correction = np.zeros(4)
            self._updates = 0

    def update(self, y_um: float, v_volt: float):
        self._updates += 1
        return super().update(y_um, v_volt)

    def _push(self, y_um: float, v_volt: float) -> None:
        blocks = self.blocks
        super()._push(y_um, v_volt)
        if self.blocks == blocks:
            return
        x = self.state[:4]
        features = self._features.update(self.state, self._rows)
        if self.recorder is not None:
            self.recorder.append((self._updates, features[0].copy(), self.state[:20].copy()))
        if self.correction_session is None:
            return
        (correction,) = self.correction_session.run(None, {CORRECTION_INPUT: features})
        self.correction = fused_correction(self.state[4:20].reshape(4, 4),
                                           correction[0].astype(np.float64), self._residual)
        settings = self.settings
        self._estimate = model_from_log(np.clip(x + self.correction, settings.x_low,
                                                settings.x_high))
