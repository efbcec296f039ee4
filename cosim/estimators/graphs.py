"""ONNX graphs of the model estimators: feature stages composed in front of converted trees.

Every graph has the estimator ONNX contract (docs/artifacts.md): input ``history`` float32 ``[N, L, 2]`` — the last
L samples of (y in um, v in V), newest last, row k being ``(y(t_k), v(t_k))`` with v(t_k) held
over ``[t_k, t_k+1]`` — and output ``params`` float32 ``[N, 4]`` = ``(p1, p2, z, k)`` of
``G(s) = k (s - z) / ((s - p1)(s - p2))``.  The LS-based graphs hold the sensor noise they
compensate as the constant ``noise_std_um`` (float32 ``[1]``, um; an initializer, not an input,
so that a plain onnxruntime session loads the file without a warning); cosim's runtime rewrites
that constant to run the file for another noise.  :func:`document_model` writes the doc strings
of every input and output and the ``doc.*`` metadata.

Three graphs:

- :func:`build_ls_graph` — the default estimator: a Gram matrix of lagged, centred samples
  (Slice, one Concat, ReduceMean, MatMul), a bias-compensated
  least-squares fit of the ARX(2,2) form (the known sensor-noise variance times (rows - 1)
  subtracted from the y-lag diagonal; Gaussian elimination in double, ONNX having no inverse op,
  on whole rows: five tensor ops per pivot), then the exact analytic map from the ZOH-discrete
  coefficients to (p1, p2, z, k), the two poles and residues as one lane pair (Log, Sqrt, Clip
  keep the output finite on poorly excited windows).  No learned parameters.  88 nodes (was
  102); outputs bit-identical to the previous graph (``tests/test_estimator_graph_lean.py``).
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

__all__ = [
    "DEFAULT_OPSET", "HYBRID_FEATURES", "IO_DOCS", "LAMBDA_MAX", "LAMBDA_MIN",
    "LS_FEATURE_TEXT", "ML_OPSET", "PAPER_FEATURES", "RIDGE_PER_ROW", "TARGETS",
    "base_metadata", "build_hybrid_graph", "build_ls_graph", "build_paper_graph",
    "convert_tree_models", "document_model",
]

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
    """Gaussian elimination without pivoting of ``[A | rhs]`` (``[N, >= n, n + 1]``, SPD ``A``).

    Only rows 0 .. n-1 of ``augmented`` are used.  Per pivot k, four tensor ops on the whole
    width of the rows below it: ``q = rest / top`` (elementwise, the pivot row broadcast), the
    factor column ``q[:, :, k]``, then ``rest - factor * top`` — so every element
    ``m[i][j]`` with i > k and j > k becomes ``m[i][j] - (m[i][k] / m[k][k]) m[k][j]``, exactly as
    in the scalar elimination; the columns j <= k of the new rows are never read again (they hold
    whatever the same formula gives there, possibly inf or NaN, and are ignored).  Back
    substitution in scalars, ``x[i] = (((rhs[i] - m[i][i+1] x[i+1]) - m[i][i+2] x[i+2]) - ...) /
    m[i][i]``, on the entries of the final rows taken by one Concat and one Split.  Every element
    sees the same operations in the same order as ``solveUnrolled`` in
    ``fmus/controller/model.c``, so the result is the same to the bit.  Returns the ``n``
    unknowns as ``[N, 1, 1]`` tensors.
    """
    width = n + 1
    rows = []
    top, rest, _ = b.split(augmented, [1, n - 1, 1], axis=1)  # the rows beyond n are dropped
    for k in range(n - 1):
        if k > 0:
            top, rest = b.split(rest, [1, n - 1 - k], axis=1)
        rows.append(top)
        factor = b.slice(b.op("Div", rest, top), [k], [k + 1], [2])
        rest = b.op("Sub", rest, b.op("Mul", factor, top))
    rows.append(rest)
    m = b.split(b.op("Concat", *rows, axis=2), [1] * (n * width), axis=2)
    x = [None] * n
    for i in reversed(range(n)):
        row = m[i * width:(i + 1) * width]  # row[j] = m[i][j], row[n] = rhs[i]
        acc = row[n]
        for j in range(i + 1, n):
            acc = b.op("Sub", acc, b.op("Mul", row[j], x[j]))
        x[i] = b.op("Div", acc, row[i])
    return x


def _ls_stage(b: _Builder, history: str, noise_std: str, window_length: int, sample_time_s: float):
    """Bias-compensated LS ARX(2,2) fit and analytic map; returns named double tensors.

    Returns a dict with ``params`` ([N, 4] double), ``h`` (the window as double), ``augmented``
    ([N, n, 5]: the regressor columns y(k-1), y(k-2), v(k-1), v(k-2), then y(k)) and ``theta``
    (a callable building the [N, 4, 1] coefficients, for the hybrid's features only).
    """
    L = window_length
    n_rows = L - 2
    h = b.op("Cast", history, to=11)  # DOUBLE
    y = b.slice(h, [0], [1], [2])
    v = b.slice(h, [1], [2], [2])
    columns = [b.slice(y, [1], [L - 1], [1]), b.slice(y, [0], [L - 2], [1]),
               b.slice(v, [1], [L - 1], [1]), b.slice(v, [0], [L - 2], [1]), b.slice(y, [2], [L], [1])]
    augmented = b.op("Concat", *columns, axis=2)
    # Centre every column (LS with an intercept): removes the DC offset that dominates the
    # Gram's condition and makes the fit insensitive to a sensor or amplifier offset.
    centred = b.op("Sub", augmented, b.op("ReduceMean", augmented, axes=[1], keepdims=1))
    gram = b.op("MatMul", b.op("Transpose", centred, perm=[0, 2, 1]), centred)
    sigma = b.op("Cast", noise_std, to=11)
    # (sigma^2 (n - 1)) * mask == sigma^2 * ((n - 1) mask) exactly: the mask is 0 or 1.
    mask = np.diag([1.0, 1.0, 0.0, 0.0, 1.0]) * float(n_rows - 1)
    compensation = b.op("Mul", b.op("Mul", sigma, sigma), b.const(mask, np.float64, "mask"))
    ridge = b.const(np.diag([1.0, 1.0, 1.0, 1.0, 0.0]) * RIDGE_PER_ROW * n_rows, np.float64, "ridge")
    gram = b.op("Add", b.op("Sub", gram, compensation), ridge)
    th = _solve_rows(b, gram, 4)  # rows 0..3: [A | rhs = column 4]
    params = _analytic_map(b, th, sample_time_s)

    def theta():
        return b.op("Reshape", b.op("Concat", *th, axis=1), b.const([-1, 4, 1], np.int64, "shape"))

    return {"params": params, "h": h, "augmented": augmented, "theta": theta}


def _analytic_map(b: _Builder, th: list[str], sample_time_s: float) -> str:
    """ARX ``(th0, th1, th2, th3)`` of ``(th2 q + th3)/(q^2 - th0 q - th1)`` -> (p1, p2, z, k).

    The two poles are computed as one ``[N, 1, 2]`` lane pair: ``th0 + (-1, +1) root`` is
    ``(th0 - root, th0 + root)`` exactly (IEEE subtraction is addition of the negation), then
    Clip, Log and the residues ``r = c p / (l - 1)`` per lane; ``z`` and ``k`` as before.
    """
    th0, th1, th2, th3 = th
    disc = b.op("Add", b.op("Mul", th0, th0), b.op("Mul", b.d(4.0), th1))
    root = b.op("Sqrt", b.op("Max", disc, b.d(0.0)))
    signs = b.const(np.array([[[-1.0, 1.0]]]), np.float64, "signs")
    lam_lo, lam_hi = b.d(LAMBDA_MIN), b.d(LAMBDA_MAX)
    lam = b.op("Clip", b.op("Mul", b.op("Add", th0, b.op("Mul", root, signs)), b.d(0.5)), lam_lo, lam_hi)
    poles = b.op("Mul", b.op("Log", lam), b.d(1.0 / sample_time_s), hint="poles")  # (p1, p2)
    l1, l2 = b.split(lam, [1, 1], axis=2)
    gap = b.op("Max", b.op("Sub", l2, l1), b.d(1e-9))
    c1 = b.op("Neg", b.op("Div", b.op("Add", th3, b.op("Mul", th2, l1)), gap))
    c = b.op("Concat", c1, b.op("Sub", th2, c1), axis=2)
    r = b.op("Div", b.op("Mul", c, poles), b.op("Sub", lam, b.d(1.0)))  # (r1, r2)
    swapped = b.op("Gather", poles, b.const([1, 0], np.int64, "swap"), axis=2)  # (p2, p1)
    # [[r1, r2], [r1 p2, r2 p1]] summed across lanes: (k, r1 p2 + r2 p1)
    pairs = b.op("Concat", r, b.op("Mul", r, swapped), axis=1)
    first, second = b.split(pairs, [1, 1], axis=2)
    k, numerator = b.split(b.op("Add", first, second), [1, 1], axis=1)
    tiny = b.d(1e-12)
    k_safe = b.op("Where", b.op("Less", b.op("Abs", k), tiny), tiny, k)
    z = b.op("Clip", b.op("Div", numerator, k_safe), b.d(-1e7), b.d(1e7), hint="z")
    stacked = b.op("Concat", poles, z, k, axis=2)
    return b.op("Reshape", stacked, b.const([-1, 4], np.int64, "shape"), hint="params_ls")


def _hybrid_features(b: _Builder, ls: dict) -> str:
    """The :data:`HYBRID_FEATURES` as float32 ``[N, 7]``."""

    def log10_std(x):
        centred = b.op("Sub", x, b.op("ReduceMean", x, axes=[1], keepdims=1))
        var = b.op("ReduceMean", b.op("Mul", centred, centred), axes=[1, 2], keepdims=0)
        return b.op("Mul", b.op("Log", b.op("Add", var, b.d(1e-30))), b.d(0.5 / np.log(10.0)))

    y = b.slice(ls["h"], [0], [1], [2])
    v = b.slice(ls["h"], [1], [2], [2])
    phi, target = b.split(ls["augmented"], [4, 1], axis=2)
    residual = b.op("Sub", target, b.op("MatMul", phi, ls["theta"]()))
    residual = b.op("Sub", residual, b.op("ReduceMean", residual, axes=[1], keepdims=1))
    ms = b.op("ReduceMean", b.op("Mul", residual, residual), axes=[1, 2], keepdims=0)
    log_rms = b.op("Mul", b.op("Log", b.op("Add", ms, b.d(1e-30))), b.d(0.5 / np.log(10.0)))
    extra = [b.op("Unsqueeze", t, b.const([1], np.int64, "ax")) for t in
             (log10_std(y), log10_std(v), log_rms)]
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
    from cosim.errors import import_optional

    onnxmltools = import_optional("onnxmltools", "train")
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

    if is_double:  # the Cast writes the output itself (no Identity node)
        b.nodes.append(helper.make_node("Cast", [params_double_or_float], ["params"], to=1))
    else:
        b.nodes.append(helper.make_node("Identity", [params_double_or_float], ["params"]))
    inputs = [helper.make_tensor_value_info("history", TensorProto.FLOAT, ["N", window_length, 2])]
    if noise_default_um is not None:
        # a constant of the graph, not an input: an initializer listed among the inputs makes
        # every plain onnxruntime session warn; cosim's runtime rewrites it to override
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
    document_model(model)
    checker.check_model(model)
    return model


#: What every estimator file says about itself (graph doc strings and metadata ``doc.*``).
IO_DOCS = {
    "history": "float32 [N, L, 2]: N windows of the last L samples, newest last; column 0 the "
               "measured displacement y in um, column 1 the amplifier voltage v in V; row k is "
               "(y(t_k), v(t_k)) with v(t_k) held over [t_k, t_k + T] (T: metadata "
               "sample_time_s, L: metadata window_length)",
    "params": "float32 [N, 4]: per window (p1, p2, z, k) of G(s) = k (s - z) / ((s - p1)(s - p2)),"
              " p1 <= p2 < 0 and z in rad/s, k in um/(V s); finite for a window of finite "
              "samples (a poorly excited window gives an implausible model, which a consumer "
              "should refuse); the least-squares graphs give NaN for a window with a NaN or "
              "infinite sample, and for a plant with complex poles a double real pole p1 = p2 "
              "with z at it (they cannot represent complex poles)",
    "noise_std_um": "float32 [1], a constant of the graph (not an input): the sensor noise std "
                    "in um that the least-squares fit compensates (its variance times (rows - 1)"
                    " is subtracted from the y-lag diagonal); metadata noise_std_um_default "
                    "holds the same value",
}


def document_model(model) -> None:
    """Write the doc strings of the model, its graph, inputs and outputs, and ``doc.*`` metadata.

    The same words for every estimator file, from :data:`IO_DOCS` and the file's own metadata
    (``cosim.estimator``, ``window_length``, ``sample_time_s``).  Idempotent.
    """
    meta = {p.key: p.value for p in model.metadata_props}
    kind = meta.get("cosim.estimator", "?")
    summary = (f"cosim model estimator ({kind}): raw samples in, the plant's poles, zero and gain "
               f"out. L = {meta.get('window_length')} samples at T = {meta.get('sample_time_s')}"
               " s. Feature computation is inside the graph: raw (y um, v V) samples are all a "
               "consumer needs.")
    model.doc_string = summary
    model.graph.doc_string = summary
    for value in [*model.graph.input, *model.graph.output]:
        if value.name in IO_DOCS:
            value.doc_string = IO_DOCS[value.name]
    has_noise = any(i.name == "noise_std_um" for i in model.graph.initializer)
    docs = {"doc.summary": summary, "doc.input.history": IO_DOCS["history"],
            "doc.output.params": IO_DOCS["params"]}
    if has_noise:
        docs["doc.constant.noise_std_um"] = IO_DOCS["noise_std_um"]
    existing = {p.key: p for p in model.metadata_props}
    for key, text in docs.items():
        if key in existing:
            existing[key].value = text
        else:
            entry = model.metadata_props.add()
            entry.key, entry.value = key, text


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
