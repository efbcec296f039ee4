"""Runtime model estimators behind :class:`cosim.loop.interfaces.Estimator` (the guard is in
:mod:`cosim.estimators.guard`, the default Kalman estimator in :mod:`cosim.estimators.kalman`).

Feeding convention: the master calls ``update(y_um, v_volt)`` every sample with the measurement
y(t_k) and the amplifier voltage most recently *applied*, i.e. v(t_k-1), the value held over
``[t_k-1, t_k]`` (the master asks the controller for v(t_k) only after feeding the estimator).
With ``v_lag_samples=0`` the estimators instead take v(t_k) as the simultaneous sample (recorded
data).  Internally every estimator keeps rows ``(y(t_j), v(t_j))`` and estimates from complete
rows only.

Estimators:

- :class:`OnnxEstimator` — any file of the ONNX contract (``models/estimator.onnx``, the in-graph
  bias-compensated least squares; ``estimator_xgb.onnx``, the XGBoost hybrid;
  ``estimator_paper.onnx``, the study's recipe), run every ``update_period_samples``.
- :class:`XgbEstimator` — the same models through native XGBoost (a reference and a benchmark).
- :class:`RlsEstimator` — recursive least squares with forgetting on the ARX(2,2) form.
- :class:`IvEstimator` — recursive instrumental variables (delayed inputs as instruments),
  unbiased under white sensor noise where RLS is not.
- :class:`NominalEstimator` — always G0.

:func:`make_estimator` builds any of them by name (the table is
:mod:`cosim.estimators.registry`).

The module also holds the float64 *reference pipeline* the ONNX graphs are checked against:
:func:`ls_fit_windows`, :func:`arx_to_params`, :func:`hybrid_features`.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path

import numpy as np

from cosim.errors import UserError
from cosim.paths import MODELS_DIR
from cosim.plant.data import PlantModel

__all__ = [
    "ALLOWED_OPERATORS", "DEFAULT_ONNX", "DESIGN_JSON", "HYBRID_JSON", "INTERRUPTIBLE_ABOVE_S",
    "InterruptibleSession", "IvEstimator", "LAMBDA_MAX", "LAMBDA_MIN", "MAX_ONNX_BYTES",
    "MAX_WINDOW_LENGTH", "NominalEstimator", "OnnxEstimator", "OnnxEstimatorFile",
    "PAPER_JSON", "PAPER_ONNX", "RIDGE_PER_ROW", "RlsEstimator", "XGB_ONNX", "XgbEstimator",
    "arx_to_params", "checked_noise_std_um", "estimator_file_facts", "hybrid_correction",
    "hybrid_features",
    "load_onnx_estimator", "load_xgb_bundle", "loop_session_options", "ls_fit_windows",
    "make_estimator", "predict_bundle", "predict_windows", "recursive_arx", "with_noise_constant",
]

DEFAULT_ONNX = MODELS_DIR / "estimator.onnx"
XGB_ONNX = MODELS_DIR / "estimator_xgb.onnx"
PAPER_ONNX = MODELS_DIR / "estimator_paper.onnx"
HYBRID_JSON = MODELS_DIR / "estimator_hybrid_xgb.json"
PAPER_JSON = MODELS_DIR / "estimator_paper_xgb.json"
DESIGN_JSON = MODELS_DIR / "design.json"

LAMBDA_MIN = 1e-6
LAMBDA_MAX = 1.0 - 1e-9
RIDGE_PER_ROW = 1e-9


# ----------------------------------------------------------------------------------------------
# Reference pipeline (float64, vectorised over windows)


def arx_to_params(theta: np.ndarray, sample_time_s: float) -> np.ndarray:
    """Exact inverse ZOH map of ARX(2,2) coefficients to ``(p1, p2, z, k)``.

    Parameters
    ----------
    theta : ndarray, shape (N, 4)
        ``(th0, th1, th2, th3)`` of ``y(k) = th0 y(k-1) + th1 y(k-2) + th2 v(k-1) + th3 v(k-2)``,
        i.e. ``Gd(q) = (th2 q + th3) / (q^2 - th0 q - th1)``.
    sample_time_s : float
        T, s.

    Returns
    -------
    ndarray, shape (N, 4)
        p1 <= p2 < 0 (rad/s), z (rad/s), k (um/(V s)); discrete poles are clipped to
        ``[1e-6, 1 - 1e-9]`` so that the result stays finite on poorly excited windows.
    """
    th0, th1, th2, th3 = np.atleast_2d(np.asarray(theta, float)).T
    root = np.sqrt(np.maximum(th0 * th0 + 4.0 * th1, 0.0))
    l1 = np.clip((th0 - root) * 0.5, LAMBDA_MIN, LAMBDA_MAX)
    l2 = np.clip((th0 + root) * 0.5, LAMBDA_MIN, LAMBDA_MAX)
    p1, p2 = np.log(l1) / sample_time_s, np.log(l2) / sample_time_s
    c1 = -(th3 + th2 * l1) / np.maximum(l2 - l1, 1e-9)
    c2 = th2 - c1
    r1, r2 = c1 * p1 / (l1 - 1.0), c2 * p2 / (l2 - 1.0)
    k = r1 + r2
    k_safe = np.where(np.abs(k) < 1e-12, 1e-12, k)
    z = np.clip((r1 * p2 + r2 * p1) / k_safe, -1e7, 1e7)
    return np.stack([p1, p2, z, k], axis=1)


def _regression(history: np.ndarray):
    h = np.asarray(history, float)
    y, v = h[:, :, 0], h[:, :, 1]
    phi = np.stack([y[:, 1:-1], y[:, :-2], v[:, 1:-1], v[:, :-2]], axis=2)
    return phi, y[:, 2:]


def ls_fit_windows(history: np.ndarray, sample_time_s: float, noise_std_um: float):
    """Bias-compensated LS ARX(2,2) fit (with an intercept) of each window, float64 reference.

    Parameters
    ----------
    history : ndarray, shape (N, L, 2)
        Windows of (y um, v V), newest last (rows ``(y(t_k), v(t_k))``).
    sample_time_s : float
        T, s.
    noise_std_um : float
        Known sensor-noise standard deviation, um (its variance times (rows - 1) is subtracted
        from the y-lag diagonal of the centred normal equations).

    Returns
    -------
    params : ndarray, shape (N, 4)
        ``(p1, p2, z, k)``.
    theta : ndarray, shape (N, 4)
        The ARX coefficients.
    """
    phi, target = _regression(history)
    n_rows = phi.shape[1]
    phi_c = phi - phi.mean(axis=1, keepdims=True)  # centred columns: LS with an intercept
    target_c = target - target.mean(axis=1, keepdims=True)
    gram = np.einsum("nri,nrj->nij", phi_c, phi_c)
    rhs = np.einsum("nri,nr->ni", phi_c, target_c)
    gram[:, 0, 0] -= (n_rows - 1) * noise_std_um**2
    gram[:, 1, 1] -= (n_rows - 1) * noise_std_um**2
    gram += RIDGE_PER_ROW * n_rows * np.eye(4)
    theta = np.linalg.solve(gram, rhs[:, :, None])[:, :, 0]
    return arx_to_params(theta, sample_time_s), theta


def hybrid_features(history: np.ndarray, sample_time_s: float, noise_std_um: float):
    """Features of the hybrid's trees (``estimator_graph.HYBRID_FEATURES``) and the LS fit.

    Returns
    -------
    features : ndarray, shape (N, 7), float64
    params_ls : ndarray, shape (N, 4)
    """
    params, theta = ls_fit_windows(history, sample_time_s, noise_std_um)
    phi, target = _regression(history)
    residual = target - np.einsum("nri,ni->nr", phi, theta)
    h = np.asarray(history, float)
    log_std = [0.5 * np.log10(np.var(h[:, :, c], axis=1) + 1e-30) for c in (0, 1)]
    log_rms = 0.5 * np.log10(np.var(residual, axis=1) + 1e-30)  # intercept removed
    return np.column_stack([params, *log_std, log_rms]), params


# ----------------------------------------------------------------------------------------------
# History buffer


class _History:
    """Preallocated double buffer of the last L complete rows (y um, v V), contiguous view.

    Row j is written at ``j % L`` and ``j % L + L`` of a ``[2L, 2]`` array so that
    ``buf[i + 1 : i + 1 + L]`` is always the window, newest last, without copying.
    """

    def __init__(self, window_length: int, v_lag_samples: int, dtype=np.float64) -> None:
        if v_lag_samples not in (0, 1):
            raise ValueError("v_lag_samples must be 0 (simultaneous) or 1 (last applied)")
        self.window_length = window_length
        self.v_lag_samples = v_lag_samples
        self.buffer = np.zeros((2 * window_length, 2), dtype)
        self._flat = self.buffer.reshape(-1)  # a view: one-index writes are cheaper
        self.reset()

    def reset(self) -> None:
        self.buffer[:] = 0.0
        self.complete_rows = 0
        self._pending_y = math.nan
        self._have_pending = False

    def push(self, y_um: float, v_volt: float) -> None:
        """Take one sample in the feeding convention; completes at most one row."""
        if not (math.isfinite(y_um) and math.isfinite(v_volt)):
            raise ValueError(
                f"estimator: non-finite sample (y_um={y_um!r}, v_volt={v_volt!r}); expected finite "
                "y in um and v in V"
            )
        if self.v_lag_samples == 0:
            self._write(y_um, v_volt)
            return
        if self._have_pending:
            self._write(self._pending_y, v_volt)
        self._pending_y = y_um
        self._have_pending = True

    def _write(self, y_um: float, v_volt: float) -> None:
        L = self.window_length
        i = 2 * (self.complete_rows % L)
        flat = self._flat
        flat[i] = flat[i + 2 * L] = y_um
        flat[i + 1] = flat[i + 1 + 2 * L] = v_volt
        self.complete_rows += 1

    @property
    def full(self) -> bool:
        return self.complete_rows >= self.window_length

    def window(self) -> np.ndarray:
        """The last L complete rows, oldest first, as a view ``[L, 2]``."""
        start = self.complete_rows % self.window_length
        return self.buffer[start : start + self.window_length]


# ----------------------------------------------------------------------------------------------
# ONNX estimator


class OnnxEstimatorFile:
    """A validated estimator ONNX file: its session and the contract values read from it.

    Attributes
    ----------
    path : Path
    session : onnxruntime.InferenceSession
        Single-threaded (``intra_op_num_threads=1``).
    window_length : int
        L, samples.
    sample_time_s : float
        T, s.
    noise_std_um_default : float or None
        The file's ``noise_std_um`` (None: the graph has none).
    noise_std_um : float or None
        The noise this session runs with (the default unless overridden at load).
    noise_is_input : bool
        True for files of the earlier form, where ``noise_std_um`` is an overridable input
        (fed per run); False where it is a constant of the graph (rewritten at load).
    metadata : dict
        All metadata_props.
    """

    def __init__(self, path, session, window_length, sample_time_s, noise_default, metadata,
                 noise_std_um=None, noise_is_input=False):
        self.path = path
        self.session = session
        self.window_length = window_length
        self.sample_time_s = sample_time_s
        self.noise_std_um_default = noise_default
        self.noise_std_um = noise_default if noise_std_um is None else noise_std_um
        self.noise_is_input = noise_is_input
        self.metadata = metadata
        self._other_noise: dict[float, OnnxEstimatorFile] = {}

    def predict(self, history: np.ndarray, noise_std_um: float | None = None) -> np.ndarray:
        """``params`` float32 ``[N, 4]`` of float32 windows ``[N, L, 2]`` (NaN refused)."""
        history = np.ascontiguousarray(history, dtype=np.float32)
        if history.ndim != 3 or history.shape[1:] != (self.window_length, 2):
            raise UserError(
                f"{self.path}: history of shape {history.shape}; expected [N, {self.window_length}, 2]"
            )
        if not np.all(np.isfinite(history)):
            raise UserError(f"{self.path}: history contains NaN or inf; expected finite (y um, v V)")
        feeds = {"history": history}
        if noise_std_um is not None and self.noise_std_um_default is not None:
            if self.noise_is_input:
                feeds["noise_std_um"] = np.array([noise_std_um], np.float32)
            elif float(noise_std_um) != self.noise_std_um:
                key = float(noise_std_um)
                if key not in self._other_noise:
                    self._other_noise[key] = load_onnx_estimator(self.path, noise_std_um=key)
                return self._other_noise[key].predict(history)
        return self.session.run(["params"], feeds)[0]


#: Largest estimator ONNX file read, bytes.
MAX_ONNX_BYTES = 256 * 1024 * 1024
#: Largest window length L an estimator may declare, samples.
MAX_WINDOW_LENGTH = 20_000
#: The operators an estimator graph may use: bounded-time, bounded-memory arithmetic on its
#: window (no loops, conditionals, scans, or operators that allocate by a computed shape).
ALLOWED_OPERATORS = {
    "": frozenset({
        "Abs", "Add", "And", "ArgMax", "ArgMin", "Cast", "Ceil", "Clip", "Concat", "Constant",
        "Div", "Equal", "Exp", "Flatten", "Floor", "Gather", "Gemm", "Greater",
        "GreaterOrEqual", "Identity", "IsInf", "IsNaN", "Less", "LessOrEqual", "Log", "MatMul",
        "Max", "Mean", "Min", "Mul", "Neg", "Not", "Or", "Pow", "Reciprocal", "ReduceL2",
        "ReduceMax", "ReduceMean", "ReduceMin", "ReduceProd", "ReduceSum", "Relu", "Reshape",
        "Sigmoid", "Sign", "Slice", "Softmax", "Split", "Sqrt", "Squeeze", "Sub", "Sum", "Tanh",
        "Transpose", "Unsqueeze", "Where", "Xor"}),
    "ai.onnx.ml": frozenset({"TreeEnsembleRegressor"}),
}


def _graph_problem(model) -> str | None:
    """An operator outside :data:`ALLOWED_OPERATORS`, a sub-graph or a local function."""
    if len(model.functions):
        return f"it defines {len(model.functions)} local function(s); expected none"
    for node in model.graph.node:
        domain = "" if node.domain in ("", "ai.onnx") else node.domain
        if node.op_type not in ALLOWED_OPERATORS.get(domain, ()):
            return (f"operator {node.domain + '.' if node.domain else ''}{node.op_type} (node "
                    f"{node.name!r}) is not one an estimator needs; allowed: the element-wise, "
                    "reduction and shape operators and ai.onnx.ml.TreeEnsembleRegressor")
        if any(attribute.g.node or attribute.graphs for attribute in node.attribute):
            return f"node {node.name!r} carries a sub-graph; expected none"
    return None


def _serve_session(session, requests) -> None:
    """The helper thread of :class:`InterruptibleSession`: run each request on ``session``
    until a None arrives."""
    while True:
        request = requests.get()
        if request is None:
            return
        outputs, feeds, options, box, done = request
        try:
            box.append(("ok", session.run(outputs, feeds, options)))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            box.append(("error", exc))
        done.set()


class InterruptibleSession:
    """An ``onnxruntime.InferenceSession`` whose ``run`` lets Ctrl-C and SIGTERM through.

    Python runs signal handlers only between bytecodes of the main thread, never inside a C
    call, so a long ``session.run`` on the main thread would hold a Ctrl-C until it returns.
    Here the call runs on one helper thread while the main thread waits on a lock (which a
    signal interrupts, so that its handler runs); a
    KeyboardInterrupt (SIGTERM is one in the CLI) sets onnxruntime's ``terminate`` flag, which
    ends the call, and is raised again.  Results are those of the session itself.
    """

    def __init__(self, session):
        import queue
        import threading

        self._session = session
        self._requests: "queue.SimpleQueue" = queue.SimpleQueue()
        # the thread holds the session and the queue, not this wrapper: once the wrapper is
        # dropped, __del__ (stop) ends the thread
        self._thread = threading.Thread(target=_serve_session, args=(session, self._requests),
                                        name="onnx-estimator", daemon=True)
        self._thread.start()

    def __getattr__(self, name):
        return getattr(self._session, name)

    def run(self, outputs, feeds, run_options=None):
        import threading

        import onnxruntime as ort

        options = run_options if run_options is not None else ort.RunOptions()
        box: list = []
        done = threading.Event()
        self._requests.put((outputs, feeds, options, box, done))
        try:
            done.wait()  # a lock wait: interrupted by signals on POSIX, so handlers run
        except BaseException:
            options.terminate = True
            done.wait()
            raise
        kind, value = box[0]
        if kind == "error":
            raise value
        return value

    def stop(self) -> None:
        """End the helper thread (the session stays usable directly)."""
        requests = self.__dict__.get("_requests")
        if requests is not None:
            requests.put(None)

    __del__ = stop


#: An estimator whose call on one window takes longer than this (measured at load, s) is run
#: on a helper thread (:class:`InterruptibleSession`); a faster one runs on the caller's thread,
#: where a Ctrl-C waits at most that long.
INTERRUPTIBLE_ABOVE_S = 0.02


def _off_the_main_thread(make):
    """``make()`` on a daemon thread while the main thread waits on an event.

    Building a session optimises the whole graph inside one C call, which would hold a Ctrl-C
    or SIGTERM until it returns (seconds for a large hostile graph); waiting on an event lets
    the signal's handler run at once.  An interrupted build is abandoned to its daemon thread.
    """
    import threading

    box: list = []
    done = threading.Event()

    def build():
        try:
            box.append(("ok", make()))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            box.append(("error", exc))
        done.set()

    threading.Thread(target=build, name="onnx-session-build", daemon=True).start()
    done.wait()
    kind, value = box[0]
    if kind == "error":
        raise value
    return value


def _probed_session(session, window_length: int):
    """Time one call on a window of zeros (on the helper thread, so that even this first call
    can be interrupted); keep the helper thread only for a slow graph (or one that fails: its
    failures are then counted by the run like any estimator's)."""
    import time

    threaded = InterruptibleSession(session)
    probe = {"history": np.zeros((1, window_length, 2), np.float32)}
    start = time.perf_counter()
    try:
        threaded.run(["params"], probe)
    except (KeyboardInterrupt, SystemExit):
        raise
    except Exception:  # noqa: BLE001 - a graph failing at run time is the run's to count
        return threaded
    if time.perf_counter() - start > INTERRUPTIBLE_ABOVE_S:
        return threaded
    threaded.stop()
    return session


def _contract_error(path, what: str) -> UserError:
    return UserError(f"{path}: not an estimator of the cosim ONNX contract: {what}")


def loop_session_options():
    """onnxruntime options of an estimator graph run in the control loop: one small graph run
    per update on the loop's thread, so no thread pools, nodes in order, all graph
    optimisations (measured: the fastest of the levels for these graphs), warnings not logged
    (the file's contract is checked by the loader instead)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    return options


def with_noise_constant(model, noise_std_um: float | None) -> bytes | None:
    """The serialised ``model`` with its ``noise_std_um`` graph constant set to
    ``noise_std_um`` (um), or None when there is nothing to rewrite (no value asked, no such
    constant, or a file of the earlier form that takes the noise as an input)."""
    import onnx

    noise_init = [t for t in model.graph.initializer if t.name == "noise_std_um"]
    noise_is_input = any(i.name == "noise_std_um" for i in model.graph.input)
    if noise_std_um is None or not noise_init or noise_is_input:
        return None
    shape = onnx.numpy_helper.to_array(noise_init[0]).shape
    noise_init[0].CopyFrom(onnx.numpy_helper.from_array(
        np.array([noise_std_um], np.float32).reshape(shape), "noise_std_um"))
    return model.SerializeToString()


def checked_noise_std_um(noise_std_um, where: str) -> float | None:
    """An estimator's assumed sensor noise ``noise_std_um`` (um) as a float, None kept; a
    negative, NaN or infinite one (or not a number) is a :class:`~cosim.errors.UserError` naming
    ``where``: a negative std would subtract the wrong sign of noise from the data, NaN would
    make every estimate NaN."""
    if noise_std_um is None:
        return None
    from cosim import schema

    return schema.number(noise_std_um, where, "noise_std_um", low=0.0)


def load_onnx_estimator(path, noise_std_um: float | None = None) -> OnnxEstimatorFile:
    """Open an estimator ONNX file and check its contract.

    Expected: one input ``history`` float32 ``[N, L, 2]`` (L an integer >= 3), one output
    ``params`` float32 ``[N, 4]``, metadata ``window_length`` = L, ``sample_time_s`` > 0 and
    ``targets`` = ``p1,p2,z,k``.  A least-squares graph holds the sensor noise it compensates as
    the float32 ``[1]`` constant ``noise_std_um`` (files of an earlier form list it as an
    overridable input, which is accepted too).

    Parameters
    ----------
    path : path-like
    noise_std_um : float, optional
        Run with this sensor noise std, um, instead of the file's: the constant is rewritten
        before the session is made (ignored by graphs without one).  Finite and >= 0.

    Raises
    ------
    UserError
        Naming the file and what was expected (missing, unreadable, corrupt, contract broken;
        a negative or non-finite ``noise_std_um``).
    """
    import onnx
    import onnxruntime as ort

    from cosim.files import read_bytes_bounded

    path = Path(path)
    noise_std_um = checked_noise_std_um(noise_std_um, str(path))
    data = read_bytes_bounded(path, MAX_ONNX_BYTES, "estimator file")
    try:
        model = onnx.load_from_string(data)
        onnx.checker.check_model(model)
    except Exception as exc:  # noqa: BLE001 - protobuf and checker raise several types
        raise UserError(f"{path}: not a valid ONNX model ({type(exc).__name__}: {exc})") from None
    if {i.name for i in model.graph.input} == {"history", "state"}:
        raise UserError(
            f"{path}: a Kalman filter file (inputs history and state: one block a call, its state "
            "carried from call to call), not a windowed estimator of the onnx* estimators "
            "(expected one input, history [N, L, 2]); the loop runs the Kalman contract as "
            "estimation.estimator = \"kalman\" (docs/artifacts.md)")
    problem = _graph_problem(model)
    if problem is not None:
        raise _contract_error(path, problem)
    metadata = {p.key: p.value for p in model.metadata_props}
    noise_init = [t for t in model.graph.initializer if t.name == "noise_std_um"]
    noise_is_input = any(i.name == "noise_std_um" for i in model.graph.input)
    noise_default = (float(onnx.numpy_helper.to_array(noise_init[0]).reshape(-1)[0])
                     if noise_init else None)
    data = with_noise_constant(model, noise_std_um) or data
    options = loop_session_options()
    try:
        session = _off_the_main_thread(
            lambda: ort.InferenceSession(data, options, providers=["CPUExecutionProvider"]))
    except Exception as exc:  # noqa: BLE001
        raise UserError(f"{path}: onnxruntime cannot load the model ({exc})") from None
    inputs = session.get_inputs()
    if len(inputs) != 1 or inputs[0].name != "history":
        names = [i.name for i in inputs]
        raise _contract_error(path, f"required inputs {names}; expected exactly ['history']")
    hist = inputs[0]
    if hist.type != "tensor(float)":
        raise _contract_error(path, f"input 'history' has type {hist.type}; expected tensor(float)")
    shape = hist.shape
    if len(shape) != 3 or not isinstance(shape[1], int) or shape[1] < 3 or shape[2] != 2:
        raise _contract_error(path, f"input 'history' has shape {shape}; expected [N, L, 2], L >= 3")
    window_length = shape[1]
    if window_length > MAX_WINDOW_LENGTH:
        raise _contract_error(path, f"input 'history' has L = {window_length}; expected at most "
                                    f"{MAX_WINDOW_LENGTH} samples")
    optional = {i.name: i for i in session.get_overridable_initializers()}
    for name, info in optional.items():
        if name != "noise_std_um":
            raise _contract_error(path, f"unexpected optional input '{name}'; allowed: noise_std_um")
        if info.type != "tensor(float)":
            raise _contract_error(path, f"input 'noise_std_um' has type {info.type}; expected tensor(float)")
    outputs = session.get_outputs()
    if len(outputs) != 1 or outputs[0].name != "params":
        raise _contract_error(path, f"outputs {[o.name for o in outputs]}; expected ['params']")
    if outputs[0].type != "tensor(float)":
        raise _contract_error(path, f"output 'params' has type {outputs[0].type}; expected tensor(float)")
    out_shape = outputs[0].shape
    if len(out_shape) != 2 or out_shape[1] != 4:
        raise _contract_error(path, f"output 'params' has shape {out_shape}; expected [N, 4]")
    if metadata.get("window_length") != str(window_length):
        raise _contract_error(
            path, f"metadata window_length = {metadata.get('window_length')!r}; expected '{window_length}'"
        )
    try:
        sample_time_s = float(metadata.get("sample_time_s", "nan"))
    except ValueError:
        sample_time_s = math.nan
    if not (math.isfinite(sample_time_s) and sample_time_s > 0):
        raise _contract_error(
            path, f"metadata sample_time_s = {metadata.get('sample_time_s')!r}; expected a positive number"
        )
    if metadata.get("targets") != "p1,p2,z,k":
        raise _contract_error(path, f"metadata targets = {metadata.get('targets')!r}; expected 'p1,p2,z,k'")
    return OnnxEstimatorFile(path, _probed_session(session, window_length), window_length,
                             sample_time_s, noise_default, metadata,
                             noise_std_um=noise_std_um if noise_init else None,
                             noise_is_input=noise_is_input)


def _model_from_params(params, name: str) -> PlantModel:
    p1, p2, z, k = (float(x) for x in params)
    return PlantModel.from_poles_zero_gain(p1, p2, z, k, name=name)


@functools.lru_cache(maxsize=64)
def _checked_file_facts(resolved: str, size: int, mtime_ns: int) -> tuple[int, float]:
    """:func:`estimator_file_facts` of one version of a file (its size and modification time
    are part of the key: an edited file is checked again)."""
    file = load_onnx_estimator(resolved)
    return file.window_length, file.sample_time_s


def estimator_file_facts(path) -> tuple[int, float]:
    """``(window_length, sample_time_s)`` of an estimator file, after its contract check.

    Memoised by the file's path, size and modification time (sweeps check the same file for
    every case).

    Raises
    ------
    UserError
        As :func:`load_onnx_estimator`.
    """
    path = Path(path)
    try:
        stat = path.stat()
    except (OSError, ValueError):  # ValueError: a name no file can have (a NUL character)
        file = load_onnx_estimator(path)  # the contract check names what is wrong
        return file.window_length, file.sample_time_s
    return _checked_file_facts(str(path.resolve()), stat.st_size, stat.st_mtime_ns)


class _WindowedEstimator:
    """The update rule of the ``history -> params`` estimators: the window of the last L
    complete rows (y, v), an estimate of it whenever the count of complete rows is a multiple
    of ``update_period_samples`` and the window is full, the last estimate returned in between.
    The master hands an estimate on at the samples k that are multiples of the period, where
    k rows are complete (k + 1 rows, and sample k + 1, ahead): so the estimate it hands on at k
    is that of rows k - L .. k - 1, whatever L.  (It was every period counted from the sample the
    window filled: with L not a multiple of the period, estimator_paper.onnx's L = 3 or an
    update period of 7, the master handed on a window up to a period old, 7 samples for L = 3.)
    A subclass sets ``_history`` and ``update_period_samples`` and gives ``_params_of(window)``
    (``[1, L, 2]`` -> 4 params)."""

    def reset(self) -> None:
        self._history.reset()
        self._estimate = None

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        hist = self._history
        before = hist.complete_rows
        hist.push(y_um, v_volt)
        rows = hist.complete_rows
        if rows == before or not hist.full or rows % self.update_period_samples:
            return self._estimate
        self._estimate = _model_from_params(self._params_of(hist.window()[None]), "G_est")
        return self._estimate


class OnnxEstimator(_WindowedEstimator):
    """Estimator running an ONNX file of the contract every ``update_period_samples``.

    Parameters
    ----------
    path : path-like
        The estimator file (validated by :func:`load_onnx_estimator`).
    noise_std_um : float, optional
        Sensor noise std, um, the least-squares stage compensates (default: the file's).
    update_period_samples : int
        Run the graph when the count of complete rows is a multiple of this, once L rows are in
        (the samples the master hands an estimate on; between runs the last estimate is
        returned).
    v_lag_samples : {1, 0}
        1: ``update`` gets v(t_k-1), the last applied voltage (master convention); 0: v(t_k).
    """

    def __init__(self, path=DEFAULT_ONNX, noise_std_um: float | None = None,
                 update_period_samples: int = 10, v_lag_samples: int = 1) -> None:
        if int(update_period_samples) < 1:
            raise UserError(f"update_period_samples = {update_period_samples}; expected an integer >= 1")
        self.file = load_onnx_estimator(path, noise_std_um=noise_std_um)
        self.noise_std_um = noise_std_um
        self.update_period_samples = int(update_period_samples)
        self._history = _History(self.file.window_length, v_lag_samples, np.float32)
        self.v_lag_samples = self._history.v_lag_samples
        self._feeds = {}
        if self.file.noise_is_input:  # a file of the earlier form: the noise is fed per run
            noise = self.file.noise_std_um_default if noise_std_um is None else noise_std_um
            self._feeds["noise_std_um"] = np.array([noise], np.float32)
        self._run = self.file.session.run
        self.reset()

    def _params_of(self, window: np.ndarray) -> np.ndarray:
        self._feeds["history"] = window  # contiguous view of the double buffer
        return self._run(["params"], self._feeds)[0][0]


# ----------------------------------------------------------------------------------------------
# Native XGBoost


def load_xgb_bundle(path):
    """Read a bundle written by ``cosim train``: ``(kind, boosters, meta)``.

    The bundle is JSON ``{"format": "cosim-xgb-bundle", "kind": "paper"|"hybrid", "targets":
    [...], "features": [...], "window_length": L, "sample_time_s": T, "noise_std_um": sigma,
    "models": [<XGBoost JSON model per target>]}``.
    """
    from cosim.errors import import_optional

    xgb = import_optional("xgboost", "train")
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"{path}: cannot read XGBoost bundle ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != "cosim-xgb-bundle":
        raise UserError(f"{path}: key 'format' must be 'cosim-xgb-bundle' (a file of cosim train)")
    models = doc.get("models")
    if not isinstance(models, list) or len(models) != 4:
        raise UserError(f"{path}: key 'models' must list 4 XGBoost models (p1, p2, z, k)")
    regressors = []
    for i, m in enumerate(models):
        reg = xgb.XGBRegressor(nthread=1)
        try:
            reg.load_model(bytearray(json.dumps(m).encode()))
        except Exception as exc:  # noqa: BLE001 - xgboost raises XGBoostError / ValueError
            raise UserError(f"{path}: 'models[{i}]' is not an XGBoost model ({exc})") from None
        regressors.append(reg)
    return doc.get("kind"), regressors, doc


def hybrid_correction(doc: dict) -> dict:
    """``{"blend": .., "relative": ..}`` of a hybrid bundle (old bundles: absolute, blend 1)."""
    residual = doc.get("residual", "absolute")
    if residual not in ("absolute", "relative"):
        raise UserError(f"hybrid bundle: key 'residual' = {residual!r}; expected 'absolute' or 'relative'")
    return {"blend": float(doc.get("blend", 1.0)), "relative": residual == "relative"}


def predict_bundle(regressors, features: np.ndarray) -> np.ndarray:
    """Stack the per-target predictions of float32 features, shape (rows, 4)."""
    x = np.ascontiguousarray(features, dtype=np.float32)
    return np.column_stack([r.get_booster().inplace_predict(x) for r in regressors])


class XgbEstimator(_WindowedEstimator):
    """The hybrid or paper estimator through native XGBoost (same features as the ONNX graph)."""

    def __init__(self, path=HYBRID_JSON, noise_std_um: float | None = None,
                 update_period_samples: int = 10, v_lag_samples: int = 1) -> None:
        self.kind, self.regressors, meta = load_xgb_bundle(path)
        if self.kind not in ("hybrid", "paper"):
            raise UserError(f"{path}: key 'kind' = {self.kind!r}; expected 'hybrid' or 'paper'")
        self._correction = hybrid_correction(meta) if self.kind == "hybrid" else {}
        self.window_length = int(meta["window_length"])
        self.sample_time_s = float(meta["sample_time_s"])
        self.noise_std_um = float(meta.get("noise_std_um", 1e-3) if noise_std_um is None else noise_std_um)
        self.update_period_samples = int(update_period_samples)
        self._history = _History(self.window_length, v_lag_samples)
        self.v_lag_samples = self._history.v_lag_samples
        self.reset()

    def predict(self, history: np.ndarray) -> np.ndarray:
        """Estimates of windows ``[N, L, 2]``, shape (N, 4)."""
        return predict_windows(self.kind, self.regressors, history, self.sample_time_s, self.noise_std_um,
                               **self._correction)

    def _params_of(self, window: np.ndarray) -> np.ndarray:
        return self.predict(window)[0]


def predict_windows(kind: str, regressors, history, sample_time_s: float, noise_std_um: float,
                    blend: float = 1.0, relative: bool = False):
    """Reference prediction of the hybrid (LS + trees) or paper (mean of row predictions).

    Hybrid: ``ls + blend * trees`` or, ``relative``, ``ls + blend * |ls| * trees`` (the bundle's
    keys ``blend`` and ``residual``; see :func:`hybrid_correction`).
    """
    history = np.asarray(history)
    if kind == "hybrid":
        features, params_ls = hybrid_features(history, sample_time_s, noise_std_um)
        trees = predict_bundle(regressors, features.astype(np.float32)).astype(np.float64)
        if relative:
            trees = trees * np.abs(params_ls)
        return params_ls + trees * float(blend)
    from cosim.estimators.data import paper_features

    h32 = np.asarray(history, np.float32)
    rows = paper_features(h32[:, :, 0], h32[:, :, 1])
    pred = predict_bundle(regressors, rows.reshape(-1, 5)).reshape(rows.shape[0], rows.shape[1], 4)
    return pred.astype(np.float64).mean(axis=1)


# ----------------------------------------------------------------------------------------------
# Recursive estimators


def recursive_arx(history: np.ndarray, forgetting: float, instrumental: bool,
                  initial_covariance: float = 1e3) -> np.ndarray:
    """RLS (or recursive IV) on the ARX(2,2) form over whole runs, vectorised over runs.

    Parameters
    ----------
    history : ndarray, shape (R, n, 2)
        Runs of rows (y um, v V).
    forgetting : float
        Forgetting factor lambda in (0, 1] (memory about 1 / (1 - lambda) samples).
    instrumental : bool
        Use instruments ``[v(k-3), v(k-4), v(k-1), v(k-2)]`` (IV) instead of the regressors.
    initial_covariance : float
        P(0) = this times the identity.

    Returns
    -------
    ndarray, shape (R, n, 4)
        theta after each row (rows before the first regression row hold the initial zeros).
    """
    h = np.asarray(history, float)
    n_runs, n, _ = h.shape
    theta = np.zeros((n_runs, 4))
    cov = np.tile(np.eye(4) * initial_covariance, (n_runs, 1, 1))
    out = np.zeros((n_runs, n, 4))
    first = 4 if instrumental else 2
    for k in range(first, n):
        phi = np.stack([h[:, k - 1, 0], h[:, k - 2, 0], h[:, k - 1, 1], h[:, k - 2, 1]], axis=1)
        zeta = (np.stack([h[:, k - 3, 1], h[:, k - 4, 1], h[:, k - 1, 1], h[:, k - 2, 1]], axis=1)
                if instrumental else phi)
        p_zeta = np.einsum("rij,rj->ri", cov, zeta)
        phi_p = np.einsum("ri,rij->rj", phi, cov)
        denom = forgetting + np.einsum("ri,ri->r", phi, p_zeta)
        gain = p_zeta / denom[:, None]
        error = h[:, k, 0] - np.einsum("ri,ri->r", phi, theta)
        theta = theta + gain * error[:, None]
        cov = (cov - gain[:, :, None] * phi_p[:, None, :]) / forgetting
        out[:, k] = theta
    return out


class RlsEstimator:
    """Recursive least squares with forgetting on the ARX(2,2) form (one sample at a time).

    Parameters
    ----------
    forgetting : float
        Forgetting factor (default 0.999: memory about 1 s at 1 kHz).
    sample_time_s : float
        T, s.
    update_period_samples : int
        Map theta to a plant model whenever the count of complete rows is a multiple of this
        (theta itself is updated every sample): the estimate the master hands on at a sample k
        that is a multiple of the period is theta of the rows before k, as with the windowed
        estimators.
    min_rows : int
        No estimate before this many rows.
    v_lag_samples : {1, 0}
        As for :class:`OnnxEstimator`.
    """

    instrumental = False

    def __init__(self, forgetting: float = 0.999, sample_time_s: float = 1e-3,
                 update_period_samples: int = 10, min_rows: int = 50,
                 initial_covariance: float = 1e3, v_lag_samples: int = 1) -> None:
        if not 0.0 < forgetting <= 1.0:
            raise UserError(f"forgetting = {forgetting}; expected a number in (0, 1]")
        if int(update_period_samples) < 1:
            raise UserError(f"update_period_samples = {update_period_samples}; expected an integer >= 1")
        self.forgetting = float(forgetting)
        self.sample_time_s = float(sample_time_s)
        self.update_period_samples = int(update_period_samples)
        self.min_rows = int(min_rows)
        self.initial_covariance = float(initial_covariance)
        self._history = _History(8, v_lag_samples)
        self.v_lag_samples = self._history.v_lag_samples
        self.reset()

    def reset(self) -> None:
        self._history.reset()
        self.theta = np.zeros(4)
        self.covariance = np.eye(4) * self.initial_covariance
        self._estimate = None

    def _row(self, back: int) -> np.ndarray:
        h = self._history
        return h.buffer[(h.complete_rows - 1 - back) % h.window_length]

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        h = self._history
        before = h.complete_rows
        h.push(y_um, v_volt)
        rows = h.complete_rows
        first = 5 if self.instrumental else 3
        if rows == before or rows < first:
            return self._estimate
        r0, r1, r2 = self._row(0), self._row(1), self._row(2)
        phi = np.array([r1[0], r2[0], r1[1], r2[1]])
        zeta = np.array([self._row(3)[1], self._row(4)[1], r1[1], r2[1]]) if self.instrumental else phi
        p_zeta = self.covariance @ zeta
        gain = p_zeta / (self.forgetting + phi @ p_zeta)
        self.theta = self.theta + gain * (r0[0] - phi @ self.theta)
        self.covariance = (self.covariance - np.outer(gain, phi @ self.covariance)) / self.forgetting
        if rows >= self.min_rows and rows % self.update_period_samples == 0:
            params = arx_to_params(self.theta[None], self.sample_time_s)[0]
            self._estimate = _model_from_params(params, "G_est")
        return self._estimate


class IvEstimator(RlsEstimator):
    """Recursive instrumental variables: instruments ``[v(k-3), v(k-4), v(k-1), v(k-2)]``."""

    instrumental = True


class NominalEstimator:
    """Always the nominal model (the C.S. configuration); ``v_lag_samples`` is the feeding
    convention it declares (its samples are not used)."""

    def __init__(self, nominal: PlantModel | None = None, v_lag_samples: int = 1) -> None:
        self.v_lag_samples = int(v_lag_samples)
        if nominal is None:
            from cosim.plant.data import load_plant_set

            nominal = load_plant_set().nominal
        self.nominal = nominal

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        return self.nominal

    def reset(self) -> None:
        pass


# ----------------------------------------------------------------------------------------------
# Factory


def make_estimator(name: str, **options):
    """Build an estimator by name: see :func:`cosim.estimators.registry.make_estimator`."""
    from cosim.estimators.registry import make_estimator as make

    return make(name, **options)
