"""The lean Kalman graph against the 272-node graph it replaced: outputs identical to the bit
(both with the excitation test added since, 9 nodes each).

``_legacy_kalman_model`` below is the previous ``build_kalman_graph`` (Gauss-Jordan with one-hot
masks and MatMul per pivot, Slice and Concat for the regression rows and the tail, the filters of
y and v one at a time), kept here verbatim as the fixture's generator.  The test runs both
graphs block by block over whole runs -- plants of the population under every input kind with
2 nm noise (the parity runs of ``cosim export onnx``), noise-free runs, a complex-pole plant,
a stage at rest (all zeros), a saturating drift -- and requires every element of ``state_out`` and
``params`` of the new graph to have the same bit pattern as the old one.
"""

from __future__ import annotations

import numpy as np
import pytest

from cosim.estimators import data as ed
from cosim.estimators import kalman as kf
from cosim.estimators.kalman import FD_STEP, ROBUST_KAPPA, STATE_SIZE, STEP_MAX_LOG
from cosim.plant.data import PlantModel, load_plant_set


def _legacy_gauss_jordan(b, matrix: str, n: int, width: int) -> str:
    """Gauss-Jordan elimination without pivoting of ``[A | R]`` (``[n, width]``, A SPD): the
    result's columns n.. hold ``A^-1 R``.  Per pivot: normalise row k, subtract its multiples
    from the other rows (one-hot masks keep row k)."""
    m = matrix
    for k in range(n):
        one_hot = np.zeros((n, 1))
        one_hot[k, 0] = 1.0
        pivot_row = b.slice(m, [k], [k + 1], [0])
        pivot = b.op("Div", pivot_row, b.slice(pivot_row, [k], [k + 1], [1]))
        column = b.slice(m, [k], [k + 1], [1])  # (n, 1)
        others = b.op("Mul", column, b.const(1.0 - one_hot, np.float64, "others"))
        m = b.op("Sub", m, b.op("MatMul", others, pivot))
        keep = b.op("Mul", m, b.const(1.0 - one_hot, np.float64, "keep"))
        m = b.op("Add", keep, b.op("MatMul", b.const(one_hot, np.float64, "row"), pivot))
    return b.slice(m, [n], [width], [1])




def _legacy_coefficients_graph(b, x: str, sample_time_s: float) -> str:
    """:func:`equation_error_coefficients` of ``x`` ([R, 4] double) -> [R, 5]."""
    t = sample_time_s
    b1, b0, a1, a0 = b.split(b.op("Exp", x), [1, 1, 1, 1], axis=1)
    half_a1 = b.op("Mul", a1, b.d(0.5))
    disc = b.op("Sub", b.op("Mul", half_a1, half_a1), a0)
    w = b.op("Sqrt", b.op("Abs", disc))
    wt = b.op("Mul", w, b.d(t))
    real = b.op("GreaterOrEqual", disc, b.d(0.0))
    grow, shrink = b.op("Exp", wt), b.op("Exp", b.op("Neg", wt))  # Cosh, Sinh: no double kernels
    cosh = b.op("Mul", b.op("Add", grow, shrink), b.d(0.5))
    sinh = b.op("Mul", b.op("Sub", grow, shrink), b.d(0.5))
    cosine = b.op("Where", real, cosh, b.op("Cos", wt))
    sine = b.op("Where", real, sinh, b.op("Sin", wt))
    w_safe = b.op("Where", b.op("Greater", w, b.d(0.0)), w, b.d(1.0))
    s_over_w = b.op("Where", b.op("Greater", wt, b.d(1e-8)), b.op("Div", sine, w_safe), b.d(t))
    decay = b.op("Exp", b.op("Mul", a1, b.d(-t / 2.0)))
    p11 = b.op("Mul", decay, b.op("Sub", cosine, b.op("Mul", half_a1, s_over_w)))
    p12 = b.op("Mul", decay, s_over_w)
    p21 = b.op("Neg", b.op("Mul", a0, p12))
    p22 = b.op("Mul", decay, b.op("Add", cosine, b.op("Mul", half_a1, s_over_w)))
    one = b.d(1.0)
    q1 = b.op("Add", b.op("Mul", b.op("Sub", p11, one), b1), b.op("Mul", p12, b0))
    q2 = b.op("Add", b.op("Mul", p21, b1), b.op("Mul", b.op("Sub", p22, one), b0))
    g1 = b.op("Neg", b.op("Div", q2, a0))
    g2 = b.op("Sub", q1, b.op("Mul", b.op("Div", a1, a0), q2))
    a1d = b.op("Neg", b.op("Add", p11, p22))
    a2d = b.op("Sub", b.op("Mul", p11, p22), b.op("Mul", p12, p21))
    b2d = b.op("Sub", b.op("Mul", p12, g2), b.op("Mul", p22, g1))
    ones = b.op("Add", b.op("Mul", a1d, b.d(0.0)), one)
    return b.op("Concat", ones, a1d, a2d, b.op("Neg", g1), b.op("Neg", b2d), axis=1)




def _legacy_kalman_model(settings):
    from onnx import TensorProto, helper, numpy_helper

    from cosim.estimators.graphs import DEFAULT_OPSET, _Builder

    n = settings.block_rows
    a = settings.alpha
    t = settings.sample_time_s
    b = _Builder("kf_")
    h = b.op("Reshape", b.op("Cast", "history", to=11), b.const([n, 2], np.int64, "shape"))
    y, v = b.split(h, [1, 1], axis=1)  # (n, 1) each
    x, p_flat, tail = b.split("state", [4, 16, 4], axis=0)
    yf1, yf2, vf1, vf2 = b.split(b.op("Reshape", tail, b.const([4, 1], np.int64, "shape")),
                                 [1, 1, 1, 1], axis=0)
    lag = np.subtract.outer(np.arange(n), np.arange(n))
    smoother = np.where(lag >= 0, (1.0 - a) * a ** np.maximum(lag, 0), 0.0)
    carry = (a ** (np.arange(n) + 1.0)).reshape(n, 1)
    smoother_c = b.const(smoother, np.float64, "lowpass")
    carry_c = b.const(carry, np.float64, "carry")
    yf = b.op("Add", b.op("MatMul", smoother_c, y), b.op("Mul", carry_c, yf1))
    vf = b.op("Add", b.op("MatMul", smoother_c, v), b.op("Mul", carry_c, vf1))
    y_ext = b.op("Concat", yf2, yf1, yf, axis=0)  # (n + 2, 1)
    v_ext = b.op("Concat", vf2, vf1, vf, axis=0)
    regression = b.op("Concat", b.slice(y_ext, [2], [n + 2], [0]), b.slice(y_ext, [1], [n + 1], [0]),
                      b.slice(y_ext, [0], [n], [0]), b.slice(v_ext, [1], [n + 1], [0]),
                      b.slice(v_ext, [0], [n], [0]), axis=1)  # (n, 5)
    gram = b.op("MatMul", b.op("Transpose", regression, perm=[1, 0]), regression)
    sigma = b.op("Cast", "noise_std_um", to=11)
    variance = b.op("Mul", b.op("Mul", sigma, sigma), b.d((1.0 - a) / (1.0 + a)))
    # the excitation test, added to the filter after the lean rewrite (the same nodes as the
    # lean graph's, so that the comparison stays one of the rewrite alone)
    steps = b.op("Sub", b.slice(regression, [0], [1], [1]), b.slice(regression, [1], [2], [1]))
    increments = b.op("ReduceSum", b.op("Mul", steps, steps), keepdims=1)
    excited = b.op("GreaterOrEqual", increments, b.op("Mul", variance, b.d(
        kf.EXCITATION_MIN * (n * 2.0 * (1.0 - a)))))
    lag3 = np.abs(np.subtract.outer(np.arange(3), np.arange(3)))
    pattern = np.zeros((5, 5))
    pattern[:3, :3] = n * a**lag3
    gram = b.op("Sub", gram, b.op("Mul", variance, b.const(pattern, np.float64, "noise")))
    s2 = b.op("Add", b.d(settings.s2 - 4.0 * settings.noise_gram[0, 0]),
              b.op("Mul", variance, b.d(4.0)))
    x_row = b.op("Reshape", x, b.const([1, 4], np.int64, "shape"))
    offsets = np.vstack([np.zeros((1, 4)), np.eye(4), -np.eye(4)]) * FD_STEP
    c9 = _legacy_coefficients_graph(b, b.op("Add", x_row, b.const(offsets, np.float64, "offsets")), t)
    c0 = b.slice(c9, [0], [1], [0])  # (1, 5)
    jac_t = b.op("Div", b.op("Sub", b.slice(c9, [1], [5], [0]), b.slice(c9, [5], [9], [0])),
                 b.d(2.0 * FD_STEP))  # (4, 5) = dc/dx transposed
    c0_t = b.op("Transpose", c0, perm=[1, 0])
    block_error = b.op("Max", b.op("MatMul", b.op("MatMul", c0, gram), c0_t), b.d(0.0))  # (1, 1)
    z = b.op("Sqrt", b.op("Div", block_error, b.op("Mul", s2, b.d(float(n)))))
    kappa = b.d(ROBUST_KAPPA)
    weight = b.op("Where", b.op("Greater", z, kappa), b.op("Div", kappa, b.op("Max", z, kappa)),
                  b.d(1.0))
    scale = b.op("Div", weight, s2)
    jg = b.op("MatMul", jac_t, gram)
    info = b.op("Mul", b.op("MatMul", jg, b.op("Transpose", jac_t, perm=[1, 0])), scale)
    grad = b.op("Mul", b.op("MatMul", jg, c0_t), scale)  # (4, 1)
    p_pred = b.op("Add", b.op("Reshape", p_flat, b.const([4, 4], np.int64, "shape")),
                  b.const(settings.q, np.float64, "walk"))
    eye = b.const(np.eye(4), np.float64, "eye")
    p_inv = _legacy_gauss_jordan(b, b.op("Concat", p_pred, eye, axis=1), 4, 8)
    first = _legacy_gauss_jordan(b, b.op("Concat", b.op("Add", p_inv, info), grad, axis=1), 4, 5)
    largest = b.op("Max", b.op("ReduceMax", b.op("Abs", first), keepdims=1), b.d(1e-300))
    share = b.op("Min", b.op("Div", b.d(STEP_MAX_LOG), largest), b.d(1.0))  # (1, 1)
    solved = _legacy_gauss_jordan(b, b.op("Concat", b.op("Add", p_inv, b.op("Mul", share, info)), eye,
                                   b.op("Mul", share, grad), axis=1), 4, 9)
    p_new, step = b.split(solved, [4, 1], axis=1)
    p_new = b.op("Mul", b.op("Add", p_new, b.op("Transpose", p_new, perm=[1, 0])), b.d(0.5))
    p_new = b.op("Where", excited, p_new, p_pred)
    x_new = b.op("Min", b.op("Max", b.op("Sub", x_row, b.op("Transpose", step, perm=[1, 0])),
                             b.const(settings.x_low.reshape(1, 4), np.float64, "low")),
                 b.const(settings.x_high.reshape(1, 4), np.float64, "high"))
    x_new = b.op("Where", excited, x_new, x_row)
    new_tail = b.op("Concat", b.slice(yf, [n - 1], [n], [0]), b.slice(yf, [n - 2], [n - 1], [0]),
                    b.slice(vf, [n - 1], [n], [0]), b.slice(vf, [n - 2], [n - 1], [0]), axis=0)
    flat = b.const([-1], np.int64, "flat")
    b.nodes.append(helper.make_node(
        "Concat", [b.op("Reshape", x_new, flat), b.op("Reshape", p_new, flat),
                   b.op("Reshape", new_tail, flat)], ["state_out"], axis=0))
    b.nodes.append(helper.make_node("Cast", [b.op("Exp", x_new)], ["params"], to=1))
    b.initializers.append(numpy_helper.from_array(np.array([settings.noise_std_um], np.float32),
                                                  "noise_std_um"))
    inputs = [helper.make_tensor_value_info("history", TensorProto.FLOAT, [1, n, 2]),
              helper.make_tensor_value_info("state", TensorProto.DOUBLE, [STATE_SIZE])]
    outputs = [helper.make_tensor_value_info("params", TensorProto.FLOAT, [1, 4]),
               helper.make_tensor_value_info("state_out", TensorProto.DOUBLE, [STATE_SIZE])]
    graph = helper.make_graph(b.nodes, "legacy_kalman", inputs, outputs, b.initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", DEFAULT_OPSET)])
    model.ir_version = 8
    return model


def _session(model):
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.log_severity_level = 3
    return ort.InferenceSession(model.SerializeToString(), options,
                                providers=["CPUExecutionProvider"])


def _runs():
    """Rows (float32, (n, 2)) of whole runs: see the module docstring."""
    nominal = load_plant_set().nominal
    out = []
    for seed, noise in ((0, 0.002), (3, 0.0)):
        rng = np.random.default_rng([seed, 1313])
        plants = ed.sample_plant_population(rng, 6, nominal)
        data = ed.generate_runs(plants, ed.cycle_kinds(ed.ALL_INPUT_KINDS, 6), 2000, rng,
                                sample_time_s=1e-3, noise_std_um=noise)
        out += [np.column_stack([data.y_um[r], data.v_volt[r]]) for r in range(6)]
    complex_poles = PlantModel("complex", b1=148.9, b0=3.2e5, a1=300.0, a0=9.0e4)
    rng = np.random.default_rng(5)
    v = np.repeat(rng.uniform(-1.0, 2.0, 80), 25)
    out.append(np.column_stack([_zoh(complex_poles, v), v]))
    out.append(np.zeros((600, 2)))  # at rest: no information, the prior stays
    out.append(np.column_stack([np.linspace(0.0, 80.0, 1500), np.zeros(1500)]))  # y without v
    return [rows.astype(np.float32) for rows in out]


def _zoh(model, v_volt, sample_time_s=1e-3):
    from scipy import signal

    t = np.arange(v_volt.size) * sample_time_s
    return signal.lsim(signal.lti([model.b1, model.b0], [1.0, model.a1, model.a0]), v_volt, t,
                       interp=False)[1]


def _trajectory(session, settings, rows_list):
    out = []
    for rows in rows_list:
        state = settings.initial_state()
        for j in range(rows.shape[0] // settings.block_rows):
            block = rows[j * settings.block_rows:(j + 1) * settings.block_rows][None]
            params, state = session.run(None, {"history": block, "state": state})
            out.append(np.concatenate([state, params[0].astype(np.float64)]))
    return np.array(out)


@pytest.mark.parametrize("noise_std_um", [0.002, 0.0])
def test_the_lean_graph_equals_the_legacy_graph_to_the_bit(noise_std_um):
    settings = kf.KalmanSettings(load_plant_set().nominal, 1e-3, noise_std_um=noise_std_um)
    lean = kf.build_kalman_graph(settings)
    legacy = _legacy_kalman_model(settings)
    gate = 9  # the excitation test's nodes, in both graphs
    finite = 5  # the test that every sample is finite, in the lean graph alone
    assert len(lean.graph.node) <= 216 + gate + finite < 272 + gate == len(legacy.graph.node)
    rows = _runs()
    new = _trajectory(_session(lean), settings, rows)
    old = _trajectory(_session(legacy), settings, rows)
    assert new.shape == old.shape and new.shape[0] > 1500
    assert np.all(np.isfinite(old))
    np.testing.assert_array_equal(new.view(np.uint64), old.view(np.uint64))
    # the runs do move the filter (an equality of two constant trajectories would prove nothing)
    assert np.ptp(old[:, 0]) > 0.1 and np.ptp(old[:, 3]) > 0.05


@pytest.mark.parametrize("column", [0, 1], ids=["y", "v"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_the_built_graph_leaves_out_a_block_with_a_sample_that_is_not_finite(bad, column):
    """The graph as build_kalman_graph makes it (the shipped file's test runs that file, not
    the builder): a block with a NaN or an infinite y or v keeps x and the filter tail and
    takes P + Q, as the float64 reference does, and the blocks after it are used again."""
    settings = kf.KalmanSettings(load_plant_set().nominal, 1e-3, noise_std_um=0.002)
    session = _session(kf.build_kalman_graph(settings))
    n = settings.block_rows
    v = np.repeat(np.random.default_rng(7).uniform(-1.0, 2.0, 12), 2 * n)
    rows = np.column_stack([_zoh(PlantModel("g", 1.5 * 148.9, 1.5 * 3.2e5, 521.3, 4.5e4), v),
                            v]).astype(np.float32)
    faulty = rows.copy()
    faulty[3 * n + n // 2, column] = bad
    state, states = settings.initial_state(), []
    for j in range(rows.shape[0] // n):
        _, state = session.run(None, {"history": faulty[j * n:(j + 1) * n][None], "state": state})
        states.append(state)
    before, after = states[2], states[3]
    np.testing.assert_array_equal(after[:4], before[:4])
    np.testing.assert_array_equal(after[20:24], before[20:24])
    reference = kf.block_update(settings, before, faulty[3 * n:4 * n].astype(np.float64))
    np.testing.assert_allclose(after, reference, rtol=1e-12, atol=0)
    np.testing.assert_allclose(after[4:20], before[4:20] + settings.q.reshape(-1), rtol=1e-12)
    assert np.all(np.isfinite(np.concatenate(states)))
    assert np.any(states[4][:4] != after[:4])  # the next block is used
