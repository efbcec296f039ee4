"""ONNX graphs of the model estimators: feature stages composed in front of converted trees.

Every graph has the contract of ``DESIGN.md``: input ``history`` float32 ``[N, L, 2]`` — the last
L samples of (y in um, v in V), newest last, row k being ``(y(t_k), v(t_k))`` with v(t_k) held
over ``[t_k, t_k+1]`` — and output ``params`` float32 ``[N, 4]`` = ``(p1, p2, z, k)`` of
``G(s) = k (s - z) / ((s - p1)(s - p2))``.  The LS-based graphs also take an optional input
``noise_std_um`` (float32 ``[1]``, um) whose default, stored as an overridable initializer, is the
noise the estimator was built for; a consumer with only ``history`` gets that default.

Three graphs:

- :func:`build_ls_graph` — the default estimator: a Gram matrix of lagged, centred samples
  (Slice, Concat, ReduceMean, MatMul), a bias-compensated least-squares fit of the ARX(2,2) form (the known sensor-noise
  variance times (rows - 1) subtracted from the y-lag diagonal; Gaussian elimination in double,
  ONNX having no inverse op, row-vectorised: a few tensor ops per pivot), then the exact analytic map from the ZOH-discrete
  coefficients to (p1, p2, z, k) (Log, Sqrt, Clip keep the output finite on poorly excited
  windows).  No learned parameters.
- :func:`build_hybrid_graph` — the same LS stage, then XGBoost trees (one converted model per
  target) predicting the residual ``true - LS`` from :data:`HYBRID_FEATURES`, added on.
- :func:`build_paper_graph` — the study's recipe: trees on ``[y(t), y(t-1), y(t-2), v(t),
  v(t-1)]``, one prediction per row, averaged over the ``L - 2`` rows of the window (L = 3 gives
  the study's single-row prediction).

``onnxmltools`` converts a multi-output ``XGBRegressor`` into a wrong graph (every tree feeds
target 0), so each target is a separate single-output model here; the parity check of
``cosim export onnx`` would catch a wrong conversion.
"""

from __future__ import annotations

import json

import numpy as np

#: Opset of the default domain (onnxmltools 1.16 accepts at most 15) and of ai.onnx.ml.
DEFAULT_OPSET = 15
ML_OPSET = 1
TARGETS: tuple[str, ...] = ("p1", "p2", "z", "k")
#: Features of the hybrid's trees, computed in the graph from the window.
HYBRID_FEATURES: tuple[str, ...] = (
    "p1_ls", "p2_ls", "z_ls", "k_ls", "log10_std_y_um", "log10_std_v_volt", "log10_rms_residual_um",
)
PAPER_FEATURES: tuple[str, ...] = ("y(t)", "y(t-1)", "y(t-2)", "v(t)", "v(t-1)")

#: Clip range of the discrete poles (keeps Log finite; p <= ln(1 - 1e-9) / T < 0).
LAMBDA_MIN = 1e-6
LAMBDA_MAX = 1.0 - 1e-9
#: Ridge added to the normal equations, per row (um^2 or V^2): negligible on excited windows.
RIDGE_PER_ROW = 1e-9


class _Builder:
    """Accumulates nodes and initializers; every method returns the name of its output."""

    def __init__(self, prefix: str = "") -> None:
        self.nodes = []
        self.initializers = []
        self._count = 0
        self._prefix = prefix

    def name(self, hint: str) -> str:
        self._count += 1
        return f"{self._prefix}{hint}_{self._count}"

    def const(self, value, dtype, hint: str = "c") -> str:
        from onnx import numpy_helper

        name = self.name(hint)
        self.initializers.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type: str, *inputs: str, hint: str | None = None, domain: str = "", **attrs):
        from onnx import helper

        out = self.name(hint or op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], domain=domain, **attrs))
        return out

    # small conveniences (double precision scalars)
    def d(self, value: float) -> str:
        return self.const(np.array(value, np.float64), np.float64, "d")

    def split(self, data: str, sizes, axis: int) -> list[str]:
        """``Split`` of ``data`` along ``axis`` into pieces of ``sizes``; one node, many outputs."""
        from onnx import helper

        outs = [self.name("split") for _ in sizes]
        self.nodes.append(helper.make_node(
            "Split", [data, self.const(list(sizes), np.int64, "sizes")], outs, axis=axis))
        return outs

    def slice(self, data: str, starts, ends, axes) -> str:
        return self.op(
            "Slice", data, self.const(starts, np.int64, "s"), self.const(ends, np.int64, "e"),
            self.const(axes, np.int64, "a"),
        )


def _solve_rows(b: _Builder, augmented: str, n: int) -> list[str]:
    """Gaussian elimination without pivoting of ``[A | rhs]`` (``[N, n, n + 1]``, SPD ``A``).

    Row-vectorised: per pivot k one Div, Mul and Sub over the whole block of rows below it
    (``m[i][j] - (m[i][k] / m[k][k]) m[k][j]`` for every i > k and j > k, the right-hand side
    being column n), then back substitution in scalars,
    ``x[i] = (((rhs[i] - m[i][i+1] x[i+1]) - m[i][i+2] x[i+2]) - ...) / m[i][i]``.  Every element
    sees the same operations in the same order as the scalar elimination (and as
    ``solveUnrolled`` in ``fmus/controller/model.c``), so the result is the same to the bit.
    Returns the ``n`` unknowns as ``[N, 1, 1]`` tensors.
    """
    rows = []  # per pivot row k: [m[k][k], m[k][k+1], ..., m[k][n-1], rhs[k]] as [N, 1, 1]
    work = augmented
    for k in range(n - 1):
        width = n - k  # columns k+1 .. n of the block
        top, rest = b.split(work, [1, n - k - 1], axis=1)
        pivot, pivot_row = b.split(top, [1, width], axis=2)
        column, rest_right = b.split(rest, [1, width], axis=2)
        factor = b.op("Div", column, pivot)
        work = b.op("Sub", rest_right, b.op("Mul", factor, pivot_row))
        rows.append([pivot] + b.split(pivot_row, [1] * width, axis=2))
    rows.append(b.split(work, [1, 1], axis=2))
    x = [None] * n
    for i in reversed(range(n)):
        row = rows[i]  # row[0] = m[i][i], row[1 + j - i - 1] = m[i][j] (j > i), row[-1] = rhs
        acc = row[-1]
        for j in range(i + 1, n):
            acc = b.op("Sub", acc, b.op("Mul", row[j - i], x[j]))
        x[i] = b.op("Div", acc, row[0])
    return x


def _ls_stage(b: _Builder, history: str, noise_std: str, window_length: int, sample_time_s: float):
    """Bias-compensated LS ARX(2,2) fit and analytic map; returns named double tensors.

    Returns a dict with ``params`` ([N, 4] double), ``y``/``v`` ([N, L, 1] double), ``phi``
    ([N, n, 4]), ``target`` ([N, n, 1]) and ``theta`` ([N, 4, 1]).
    """
    L = window_length
    n_rows = L - 2
    h = b.op("Cast", history, to=11)  # DOUBLE
    y = b.slice(h, [0], [1], [2])
    v = b.slice(h, [1], [2], [2])
    y_now = b.slice(y, [2], [L], [1])
    columns = [
        b.slice(y, [1], [L - 1], [1]),
        b.slice(y, [0], [L - 2], [1]),
        b.slice(v, [1], [L - 1], [1]),
        b.slice(v, [0], [L - 2], [1]),
    ]
    phi = b.op("Concat", *columns, axis=2)
    augmented = b.op("Concat", phi, y_now, axis=2)
    # Centre every column (LS with an intercept): removes the DC offset that dominates the
    # Gram's condition and makes the fit insensitive to a sensor or amplifier offset.
    centred = b.op("Sub", augmented, b.op("ReduceMean", augmented, axes=[1], keepdims=1))
    gram = b.op("MatMul", b.op("Transpose", centred, perm=[0, 2, 1]), centred)
    sigma = b.op("Cast", noise_std, to=11)
    variance_times_rows = b.op("Mul", b.op("Mul", sigma, sigma), b.d(float(n_rows - 1)))
    mask = np.diag([1.0, 1.0, 0.0, 0.0, 1.0])
    compensation = b.op("Mul", variance_times_rows, b.const(mask, np.float64, "mask"))
    ridge = b.const(np.diag([1.0, 1.0, 1.0, 1.0, 0.0]) * RIDGE_PER_ROW * n_rows, np.float64, "ridge")
    gram = b.op("Add", b.op("Sub", gram, compensation), ridge)
    th = _solve_rows(b, b.slice(gram, [0], [4], [1]), 4)  # rows 0..3: [A | rhs = column 4]
    params = _analytic_map(b, th, sample_time_s)
    theta = b.op("Reshape", b.op("Concat", *th, axis=1), b.const([-1, 4, 1], np.int64, "shape"))
    return {"params": params, "y": y, "v": v, "phi": phi, "target": y_now, "theta": theta}


def _analytic_map(b: _Builder, th: list[str], sample_time_s: float) -> str:
    """ARX ``(th0, th1, th2, th3)`` of ``(th2 q + th3)/(q^2 - th0 q - th1)`` -> (p1, p2, z, k)."""
    th0, th1, th2, th3 = th
    disc = b.op("Add", b.op("Mul", th0, th0), b.op("Mul", b.d(4.0), th1))
    root = b.op("Sqrt", b.op("Max", disc, b.d(0.0)))
    half = b.d(0.5)
    lam_lo, lam_hi = b.d(LAMBDA_MIN), b.d(LAMBDA_MAX)
    l1 = b.op("Clip", b.op("Mul", b.op("Sub", th0, root), half), lam_lo, lam_hi)
    l2 = b.op("Clip", b.op("Mul", b.op("Add", th0, root), half), lam_lo, lam_hi)
    inv_t = b.d(1.0 / sample_time_s)
    p1 = b.op("Mul", b.op("Log", l1), inv_t, hint="p1")
    p2 = b.op("Mul", b.op("Log", l2), inv_t, hint="p2")
    gap = b.op("Max", b.op("Sub", l2, l1), b.d(1e-9))
    c1 = b.op("Neg", b.op("Div", b.op("Add", th3, b.op("Mul", th2, l1)), gap))
    c2 = b.op("Sub", th2, c1)
    one = b.d(1.0)
    r1 = b.op("Div", b.op("Mul", c1, p1), b.op("Sub", l1, one))
    r2 = b.op("Div", b.op("Mul", c2, p2), b.op("Sub", l2, one))
    k = b.op("Add", r1, r2, hint="k")
    tiny = b.d(1e-12)
    k_safe = b.op("Where", b.op("Less", b.op("Abs", k), tiny), tiny, k)
    z = b.op("Div", b.op("Add", b.op("Mul", r1, p2), b.op("Mul", r2, p1)), k_safe, hint="z")
    z = b.op("Clip", z, b.d(-1e7), b.d(1e7))
    stacked = b.op("Concat", p1, p2, z, k, axis=2)
    return b.op("Reshape", stacked, b.const([-1, 4], np.int64, "shape"), hint="params_ls")


def _hybrid_features(b: _Builder, ls: dict) -> str:
    """The :data:`HYBRID_FEATURES` as float32 ``[N, 7]``."""

    def log10_std(x):
        centred = b.op("Sub", x, b.op("ReduceMean", x, axes=[1], keepdims=1))
        var = b.op("ReduceMean", b.op("Mul", centred, centred), axes=[1, 2], keepdims=0)
        return b.op("Mul", b.op("Log", b.op("Add", var, b.d(1e-30))), b.d(0.5 / np.log(10.0)))

    residual = b.op("Sub", ls["target"], b.op("MatMul", ls["phi"], ls["theta"]))
    residual = b.op("Sub", residual, b.op("ReduceMean", residual, axes=[1], keepdims=1))
    ms = b.op("ReduceMean", b.op("Mul", residual, residual), axes=[1, 2], keepdims=0)
    log_rms = b.op("Mul", b.op("Log", b.op("Add", ms, b.d(1e-30))), b.d(0.5 / np.log(10.0)))
    extra = [b.op("Unsqueeze", t, b.const([1], np.int64, "ax")) for t in
             (log10_std(ls["y"]), log10_std(ls["v"]), log_rms)]
    features = b.op("Concat", ls["params"], *extra, axis=1)
    return b.op("Cast", features, to=1, hint="features")  # FLOAT


def _tree_outputs(b: _Builder, tree_models, features: str) -> list[str]:
    """Embed one converted single-output tree model per target; returns ``[M, 1]`` float names."""
    from onnx import helper

    outputs = []
    for t, model in enumerate(tree_models):
        graph = model.graph
        if len(graph.input) != 1 or len(graph.output) != 1:
            raise ValueError("a converted tree model must have one input and one output")
        src_in, src_out = graph.input[0].name, graph.output[0].name
        rename = {src_in: features}
        for node in graph.node:
            for name in node.output:
                rename.setdefault(name, b.name(f"tree{t}_{name}"))
        for init in graph.initializer:
            rename.setdefault(init.name, b.name(f"tree{t}_{init.name}"))
            copy = type(init)()
            copy.CopyFrom(init)
            copy.name = rename[init.name]
            b.initializers.append(copy)
        for node in graph.node:
            new = helper.make_node(
                node.op_type, [rename.get(i, i) for i in node.input],
                [rename[o] for o in node.output], domain=node.domain,
            )
            new.attribute.extend(node.attribute)
            b.nodes.append(new)
        out = rename[src_out]
        outputs.append(b.op("Reshape", out, b.const([-1, 1], np.int64, "shape")))
    return outputs


def convert_tree_models(regressors, n_features: int):
    """Convert single-output ``XGBRegressor`` models with onnxmltools (opset 15)."""
    import onnxmltools
    from onnxmltools.convert.common.data_types import FloatTensorType

    return [
        onnxmltools.convert_xgboost(
            reg, initial_types=[("input", FloatTensorType([None, n_features]))],
            target_opset=DEFAULT_OPSET,
        )
        for reg in regressors
    ]


def _finish(b: _Builder, window_length: int, params_double_or_float: str, is_double: bool,
            metadata: dict, noise_default_um: float | None):
    from onnx import TensorProto, checker, helper, numpy_helper

    out = params_double_or_float
    if is_double:
        out = b.op("Cast", out, to=1)
    b.nodes.append(helper.make_node("Identity", [out], ["params"]))
    inputs = [helper.make_tensor_value_info("history", TensorProto.FLOAT, ["N", window_length, 2])]
    if noise_default_um is not None:
        inputs.append(helper.make_tensor_value_info("noise_std_um", TensorProto.FLOAT, [1]))
        b.initializers.append(
            numpy_helper.from_array(np.array([noise_default_um], np.float32), "noise_std_um")
        )
    outputs = [helper.make_tensor_value_info("params", TensorProto.FLOAT, ["N", 4])]
    graph = helper.make_graph(b.nodes, "cosim_estimator", inputs, outputs, b.initializers)
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", DEFAULT_OPSET), helper.make_opsetid("ai.onnx.ml", ML_OPSET)],
        producer_name="cosim",
    )
    model.ir_version = 8
    helper.set_model_props(model, {k: str(v) for k, v in metadata.items()})
    checker.check_model(model)
    return model


def base_metadata(kind: str, window_length: int, sample_time_s: float, features: str,
                  training_range: dict, extra: dict | None = None) -> dict:
    """The metadata_props every estimator file carries (values are strings)."""
    meta = {
        "cosim.estimator": kind,
        "window_length": str(window_length),
        "sample_time_s": repr(float(sample_time_s)),
        "input": "history float32 [N, L, 2]: last L samples of (y um, v V), newest last; "
                 "row k = (y(t_k), v(t_k)), v(t_k) held over [t_k, t_k+1]",
        "output": "params float32 [N, 4] = p1, p2, z, k of k (s - z) / ((s - p1)(s - p2))",
        "targets": ",".join(TARGETS),
        "units": "y um; v V; p1, p2, z rad/s; k um/(V s); time s",
        "features": features,
        "training_range": json.dumps(training_range, sort_keys=True),
    }
    meta.update({k: str(v) for k, v in (extra or {}).items()})
    return meta


LS_FEATURE_TEXT = (
    "bias-compensated least squares of y(k) = th0 y(k-1) + th1 y(k-2) + th2 v(k-1) + th3 v(k-2) "
    "over rows 2..L-1, columns centred (an intercept), (noise variance (n - 1) sigma^2 subtracted from the y-lag diagonal), then the "
    "exact ZOH map of th to p1, p2, z, k"
)


def build_ls_graph(window_length: int, sample_time_s: float, noise_std_um: float,
                   training_range: dict):
    """The default estimator: in-graph bias-compensated LS ARX(2,2) and analytic map.

    Parameters
    ----------
    window_length : int
        L, samples (>= 8).
    sample_time_s : float
        T, s.
    noise_std_um : float
        Default of the optional ``noise_std_um`` input, um.
    training_range : dict
        Recorded in the metadata (plants and inputs the estimator was validated on).
    """
    if window_length < 8:
        raise ValueError("window_length must be at least 8 samples")
    b = _Builder()
    ls = _ls_stage(b, "history", "noise_std_um", window_length, sample_time_s)
    meta = base_metadata("ls", window_length, sample_time_s, LS_FEATURE_TEXT, training_range,
                         {"noise_std_um_default": noise_std_um})
    return _finish(b, window_length, ls["params"], True, meta, noise_std_um)


def build_hybrid_graph(window_length: int, sample_time_s: float, noise_std_um: float,
                       tree_models, training_range: dict, blend: float = 1.0, relative: bool = False):
    """LS stage, then per-target converted trees predicting the residual, added to the LS fit.

    ``relative=False``: ``params = ls + blend * trees`` (trees predict ``true - ls``);
    ``relative=True``: ``params = ls + blend * |ls| * trees`` (trees predict the clipped relative
    error ``(true - ls) / |ls|``).  ``blend`` is the shrinkage fitted on the validation runs.
    """
    b = _Builder()
    ls = _ls_stage(b, "history", "noise_std_um", window_length, sample_time_s)
    features = _hybrid_features(b, ls)
    residual = b.op("Cast", b.op("Concat", *_tree_outputs(b, tree_models, features), axis=1), to=11)
    if relative:
        residual = b.op("Mul", residual, b.op("Abs", ls["params"]))
    residual = b.op("Mul", residual, b.d(float(blend)))
    params = b.op("Add", ls["params"], residual)
    form = "blend * |LS| * relative" if relative else "blend * absolute"
    text = LS_FEATURE_TEXT + f"; plus {form} XGBoost residual (one model per target, blend {float(blend):g}) " \
        "on features " + ", ".join(HYBRID_FEATURES)
    meta = base_metadata("xgb-hybrid", window_length, sample_time_s, text, training_range,
                         {"noise_std_um_default": noise_std_um, "hybrid_blend": repr(float(blend)),
                          "hybrid_residual": "relative" if relative else "absolute"})
    return _finish(b, window_length, params, True, meta, noise_std_um)


def build_paper_graph(window_length: int, sample_time_s: float, tree_models, training_range: dict):
    """The study's estimator: trees on ``[y(t), y(t-1), y(t-2), v(t), v(t-1)]``, averaged.

    With ``window_length = 3`` the output is the single-row prediction of the study.
    """
    if window_length < 3:
        raise ValueError("the paper estimator needs at least 3 samples")
    L = window_length
    b = _Builder()
    y = b.slice("history", [0], [1], [2])
    v = b.slice("history", [1], [2], [2])
    columns = [b.slice(y, [2], [L], [1]), b.slice(y, [1], [L - 1], [1]), b.slice(y, [0], [L - 2], [1]),
               b.slice(v, [2], [L], [1]), b.slice(v, [1], [L - 1], [1])]
    rows = b.op("Reshape", b.op("Concat", *columns, axis=2), b.const([-1, 5], np.int64, "shape"))
    per_row = b.op("Concat", *_tree_outputs(b, tree_models, rows), axis=1)
    per_window = b.op("Reshape", per_row, b.const([-1, L - 2, 4], np.int64, "shape"))
    params = b.op("ReduceMean", per_window, axes=[1], keepdims=0)
    text = "XGBoost (one model per target) on rows [" + ", ".join(PAPER_FEATURES) + \
        "] of the window, predictions averaged over its L - 2 rows (L = 3: the study's per-row estimate)"
    meta = base_metadata("paper", window_length, sample_time_s, text, training_range)
    return _finish(b, window_length, params, False, meta, None)
