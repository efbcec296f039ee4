"""The shipped estimator files describe themselves and run from the file alone."""

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

from cosim.errors import UserError
from cosim.estimators import runtime as es
from cosim.loop.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
#: The files of the estimator contract (history in, params out; estimator_kalman.onnx carries a
#: state in and out and has a contract of its own, cosim.estimators.kalman).
SHIPPED = [ROOT / "models" / name for name in ("estimator.onnx", "estimator_ls.onnx",
                                               "estimator_xgb.onnx", "estimator_paper.onnx")]
EXAMPLE = ROOT / "docs" / "examples" / "onnx_estimate.py"
KALMAN = ROOT / "models" / "estimator_kalman.onnx"
KALMAN_EXAMPLE = ROOT / "docs" / "examples" / "kalman_estimate.py"
EVERY_SHIPPED = sorted((ROOT / "models").glob("*.onnx"))

#: A plain session in a child process, onnxruntime's C++ log at "info" (severity 1), so that a
#: warning or an error would be written to the child's file descriptor 2, which the parent reads.
_PLAIN_SESSION = ("import sys, onnxruntime as ort; ort.set_default_logger_severity(1); "
                  "ort.InferenceSession(sys.argv[1]); print('loaded')")


def onnxruntime_complaints(path) -> list[str]:
    """The warning and error lines onnxruntime logs while a plain session loads ``path``."""
    proc = subprocess.run([sys.executable, "-c", _PLAIN_SESSION, str(path)], capture_output=True,
                          text=True, check=True)
    assert proc.stdout.strip() == "loaded"
    assert "[I:onnxruntime" in proc.stderr  # the log does reach the captured descriptor
    return [line for line in proc.stderr.splitlines()
            if "[W:onnxruntime" in line or "[E:onnxruntime" in line]


@pytest.mark.parametrize("path", EVERY_SHIPPED, ids=[p.name for p in EVERY_SHIPPED])
def test_onnxruntime_logs_no_warning_for_any_shipped_file(path):
    assert onnxruntime_complaints(path) == []


def _earlier_form(model):
    """The model with its constant noise_std_um listed among the graph inputs too (the form
    that made every plain session warn)."""
    from onnx import TensorProto, helper

    earlier = onnx.ModelProto()
    earlier.CopyFrom(model)
    earlier.graph.input.append(helper.make_tensor_value_info("noise_std_um", TensorProto.FLOAT, [1]))
    return earlier


def test_the_warning_check_sees_an_initializer_listed_among_the_inputs(tmp_path):
    path = tmp_path / "earlier.onnx"
    onnx.save(_earlier_form(onnx.load(str(KALMAN))), str(path))
    complaints = onnxruntime_complaints(path)
    assert len(complaints) == 1 and "Initializer noise_std_um appears in graph inputs" in complaints[0]


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_a_plain_inference_session_loads_the_file_without_a_warning(path):
    code = ("import onnxruntime as ort, sys; s = ort.InferenceSession(sys.argv[1]); "
            "print([i.name for i in s.get_inputs()])")
    proc = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                          text=True, check=True)
    assert proc.stdout.strip() == "['history']"
    assert proc.stderr.strip() == "", proc.stderr


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_every_input_output_and_constant_is_documented(path):
    model = onnx.load(str(path))
    meta = {p.key: p.value for p in model.metadata_props}
    assert model.doc_string and model.graph.doc_string
    for value in [*model.graph.input, *model.graph.output]:
        assert "float32" in value.doc_string and "[N, " in value.doc_string, value.name
    assert "um" in meta["doc.input.history"] and "rad/s" in meta["doc.output.params"]
    has_noise = any(t.name == "noise_std_um" for t in model.graph.initializer)
    assert has_noise == ("doc.constant.noise_std_um" in meta)
    assert has_noise == ("noise_std_um_default" in meta)


def _zoh_response(b1, b0, a1, a0, v, sample_time_s):
    """y (um) of (b1 s + b0) / (s^2 + a1 s + a0) to v (V) held over each step, from rest."""
    from scipy.linalg import expm

    step = expm(np.array([[-a1, 1.0, b1], [-a0, 0.0, b0], [0.0, 0.0, 0.0]]) * sample_time_s)
    x, y = np.zeros(3), np.empty(v.size)
    for i in range(v.size):
        y[i], x = x[0], step @ np.r_[x[:2], v[i]]
    return y


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_the_params_doc_says_what_the_file_gives_for_a_bad_sample_and_for_complex_poles(path):
    """The file's own words about its output hold: finite for finite samples, and, where the
    graph gives NaN for a window with a NaN or infinite sample (the least-squares files; the
    paper's trees take NaN as missing), the doc says so; the least-squares files' double pole
    for a plant with complex poles is said too (the doc once called every output NaN-free)."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path))
    meta = session.get_modelmeta().custom_metadata_map
    doc = meta["doc.output.params"]
    length, sample_time_s = int(meta["window_length"]), float(meta["sample_time_s"])
    v = np.random.default_rng(3).uniform(-1.0, 2.0, length + 50)
    finite = np.stack([_zoh_response(148.9, 3.2e5, 200.0, 4.5e4, v, sample_time_s), v],
                      axis=-1)[-length:]  # poles -100 +- 187j rad/s
    windows = np.stack([finite] * 3).astype(np.float32)
    windows[1, length // 2, 0] = np.nan
    windows[2, length // 2, 1] = np.inf
    params = session.run(["params"], {"history": windows})[0]
    assert np.isfinite(params[0]).all() and "finite for a window of finite samples" in doc
    assert "NaN-free" not in doc
    if not np.isfinite(params[1:]).all():
        assert np.isnan(params[1:]).all()
        assert "NaN for a window with a NaN or infinite sample" in doc
    if meta["cosim.estimator"] != "paper":
        p1, p2, z, _ = params[0]
        assert p1 == pytest.approx(p2, rel=1e-5) and z == pytest.approx(p1, rel=1e-4)
        assert "a double real pole p1 = p2 with z at it" in doc


def test_the_shipped_windowed_files_carry_the_doc_strings_the_export_writes():
    from cosim.estimators.graphs import IO_DOCS

    for path in SHIPPED:
        model = onnx.load(str(path))
        meta = {p.key: p.value for p in model.metadata_props}
        assert model.graph.output[0].doc_string == meta["doc.output.params"] == IO_DOCS["params"]
        assert model.graph.input[0].doc_string == meta["doc.input.history"] == IO_DOCS["history"]


def test_the_kalman_file_documents_every_input_output_and_constant():
    from cosim.estimators.kalman import STATE_SIZE

    model = onnx.load(str(KALMAN))
    meta = {p.key: p.value for p in model.metadata_props}
    assert [i.name for i in model.graph.input] == ["history", "state"]
    assert [o.name for o in model.graph.output] == ["params", "state_out"]
    assert "noise_std_um" in [t.name for t in model.graph.initializer]
    assert model.doc_string and model.doc_string == model.graph.doc_string == meta["doc.summary"]
    shapes = {"history": "float32 [1, 10, 2]", "state": f"float64 [{STATE_SIZE}]",
              "params": "float32 [1, 4]", "state_out": f"float64 [{STATE_SIZE}]"}
    for kind, values in (("input", model.graph.input), ("output", model.graph.output)):
        for value in values:
            assert value.doc_string.startswith(shapes[value.name]), value.name
            assert meta[f"doc.{kind}.{value.name}"] == value.doc_string
    assert "um" in meta["doc.input.history"] and " V" in meta["doc.input.history"]
    assert "um/(V s)" in meta["doc.output.params"] and "1/s^2" in meta["doc.output.params"]
    assert meta["doc.constant.noise_std_um"].startswith("float32 [1], a constant")
    noise = [t for t in model.graph.initializer if t.name == "noise_std_um"][0]
    assert float(meta["noise_std_um_default"]) == pytest.approx(
        float(onnx.numpy_helper.to_array(noise)[0]), rel=1e-7)


@pytest.mark.parametrize("name", ["estimator.onnx", "estimator_xgb.onnx", "estimator_paper.onnx"])
def test_the_documented_onnxruntime_example_runs_from_the_file_alone(name, tmp_path):
    shutil.copy(ROOT / "models" / name, tmp_path / "estimator.onnx")
    proc = subprocess.run([sys.executable, str(EXAMPLE), "estimator.onnx"], cwd=tmp_path,
                          capture_output=True, text=True, check=True)
    assert proc.stderr == ""
    words = proc.stdout.replace(",", " ").split()
    p1, p2, z, k = (float(words[i]) for i in (1, 2, 5, 10))
    true_p1, true_p2 = sorted(np.roots([1.0, 521.3, 4.5e4]).real)
    assert p1 == pytest.approx(true_p1, rel=0.01) and p2 == pytest.approx(true_p2, rel=0.01)
    assert z == pytest.approx(-3.2e5 / 148.9, rel=0.01) and k == pytest.approx(148.9, rel=0.01)


@pytest.mark.parametrize("example", [EXAMPLE, KALMAN_EXAMPLE], ids=["onnx", "kalman"])
def test_the_example_is_about_a_dozen_lines_of_code(example):
    code = [line for line in example.read_text().splitlines()
            if line.strip() and not line.startswith(("#", '"""', "import", "from"))]
    assert len(code) <= 14, code


#: Run a script with every module but the standard library, numpy and onnxruntime refused at
#: import (a venv of another toolchain that holds onnxruntime and numpy alone).
_ONLY_ONNXRUNTIME_AND_NUMPY = """
import builtins, runpy, sys
real_import = builtins.__import__
def guarded(name, *args, **kwargs):
    top = name.split(".")[0]
    if top in ("scipy", "control", "cosim", "fmpy", "onnx", "matplotlib"):
        raise ModuleNotFoundError(f"No module named {name!r}", name=top)
    return real_import(name, *args, **kwargs)
builtins.__import__ = guarded
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.parametrize("example, model", [(EXAMPLE, "estimator.onnx"),
                                            (KALMAN_EXAMPLE, "estimator_kalman.onnx")],
                         ids=["onnx", "kalman"])
def test_the_example_needs_onnxruntime_and_numpy_alone(example, model, tmp_path):
    """The docs call the examples "onnxruntime alone (no cosim needed)": they ran only with scipy
    installed too (signal.lsim simulated the plant), ModuleNotFoundError in a venv of
    onnxruntime and numpy.  They print the figures the docs quote."""
    shutil.copy(ROOT / "models" / model, tmp_path / model)
    proc = subprocess.run([sys.executable, "-c", _ONLY_ONNXRUNTIME_AND_NUMPY, str(example), model],
                          cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    expected = {EXAMPLE: "poles -411.8, -109.2 rad/s; zero -2146.9 rad/s; gain k = 149.0 um/(V s)",
                KALMAN_EXAMPLE: "b1 223.5 um/(V s), b0 4.798e+05 um/(V s^2), a1 521.0 1/s, "
                                "a0 4.498e+04 1/s^2"}[example]
    assert proc.stdout.strip() == expected
    doc = " ".join((ROOT / "docs" / "artifacts.md").read_text(encoding="utf-8").split())
    assert f"`python docs/examples/{example.name}` prints `{expected}`" in doc


@pytest.mark.parametrize("example", [EXAMPLE, KALMAN_EXAMPLE], ids=["onnx", "kalman"])
def test_the_docs_show_the_example_as_it_is(example):
    doc = (ROOT / "docs" / "artifacts.md").read_text(encoding="utf-8")
    start = example.read_text().index("MODEL = ")
    assert example.read_text()[start:].strip() in doc


def test_the_kalman_example_runs_from_the_file_alone(tmp_path):
    """The example feeds G0 with its gain x 1.5 under random steps: the file alone, in an
    empty folder, finds the gain (b1 and b0 x 1.5) and keeps the poles."""
    shutil.copy(KALMAN, tmp_path / "estimator_kalman.onnx")
    proc = subprocess.run([sys.executable, str(KALMAN_EXAMPLE), "estimator_kalman.onnx"],
                          cwd=tmp_path, capture_output=True, text=True, check=True)
    assert proc.stderr == ""
    words = proc.stdout.replace(",", " ").split()
    b1, b0, a1, a0 = (float(words[words.index(name) + 1]) for name in ("b1", "b0", "a1", "a0"))
    assert b1 == pytest.approx(1.5 * 148.9, rel=0.01) and b0 == pytest.approx(1.5 * 3.2e5, rel=0.01)
    assert a1 == pytest.approx(521.3, rel=0.01) and a0 == pytest.approx(4.5e4, rel=0.01)


def _noisy_windows(length):
    rng = np.random.default_rng(4)
    v = rng.normal(0.0, 1.0, (3, length))
    y = np.cumsum(v, axis=1) * 0.01 + rng.normal(0.0, 0.01, (3, length))
    return np.stack([y, v], -1).astype(np.float32)


def test_the_noise_constant_is_overridden_by_rewriting_it():
    default = es.load_onnx_estimator(ROOT / "models" / "estimator.onnx")
    assert not default.noise_is_input and default.noise_std_um_default == pytest.approx(1e-3)
    history = _noisy_windows(default.window_length)
    other = es.load_onnx_estimator(ROOT / "models" / "estimator.onnx", noise_std_um=0.01)
    assert other.noise_std_um == 0.01 and other.noise_std_um_default == default.noise_std_um_default
    assert not np.array_equal(other.predict(history), default.predict(history))
    np.testing.assert_array_equal(default.predict(history, noise_std_um=0.01),
                                  other.predict(history))


def _kalman_run(estimator, rows):
    v_prev = 0.0
    for y_um, v_volt in rows:
        estimate = estimator.update(float(y_um), v_prev)
        v_prev = float(v_volt)
    return estimator.state.copy(), estimate


def test_the_kalman_noise_constant_is_overridden_by_rewriting_it(tmp_path):
    from cosim.estimators import kalman as kf

    rows = _noisy_windows(400)[0].astype(np.float64)
    session, meta, noise_is_input = kf.load_kalman_file(KALMAN)
    assert not noise_is_input and float(meta["noise_std_um_default"]) == pytest.approx(0.002)
    shipped, _ = _kalman_run(kf.KalmanEstimator(KALMAN), rows)
    default, _ = _kalman_run(kf.KalmanEstimator(KALMAN, noise_std_um=0.002), rows)
    other, _ = _kalman_run(kf.KalmanEstimator(KALMAN, noise_std_um=0.01), rows)
    np.testing.assert_array_equal(default, shipped)  # the file's value, rewritten to itself
    assert not np.array_equal(other, shipped)
    # a file of the earlier form (noise_std_um also an input) still loads: the noise is fed
    earlier = tmp_path / "earlier.onnx"
    onnx.save(_earlier_form(onnx.load(str(KALMAN))), str(earlier))
    assert kf.load_kalman_file(earlier)[2] is True
    fed, _ = _kalman_run(kf.KalmanEstimator(earlier, noise_std_um=0.01), rows)
    np.testing.assert_array_equal(fed, other)


def _scenario(tmp_path, estimation, sample_time_s=1e-3):
    path = tmp_path / "mine.toml"
    path.write_text(f'duration_s = 1.2\nsample_time_s = {sample_time_s}\n[reference]\n'
                    f'kind = "square"\nperiod_s = 0.6\nfirst_rise_s = 0.1\n[plant]\n'
                    f'kind = "lti"\n[estimation]\n{estimation}\n')
    return path


OWN_FILE_NOISE_UM = 0.003
"""The noise constant of the tests' own estimator file: the shipped graph otherwise, so that a
run of it differs from a run of the shipped file (1 nm) and shows which one was loaded."""


def _own_estimator_file(path):
    """The shipped LS file with its noise constant rewritten to :data:`OWN_FILE_NOISE_UM`."""
    from cosim.estimators.runtime import with_noise_constant

    model = onnx.load(str(ROOT / "models" / "estimator.onnx"))
    path.write_bytes(with_noise_constant(model, OWN_FILE_NOISE_UM))
    return path


def test_a_scenario_runs_its_own_estimator_file(tmp_path):
    """estimation.onnx_path runs that file: the run equals one with that file handed to the
    loop directly, and differs from the shipped file's."""
    from cosim.estimators.runtime import OnnxEstimator
    from cosim.loop.runner import simulate

    _own_estimator_file(tmp_path / "mine.onnx")
    own = load_scenario(_scenario(tmp_path, 'enabled = true\nestimator = "onnx"\nguard = "nugap"\n'
                                            'onnx_path = "mine.onnx"'))
    assert own.estimation.onnx_path == "mine.onnx"
    shipped = load_scenario(_scenario(tmp_path, 'enabled = true\nestimator = "onnx"\n'
                                                'guard = "nugap"'))
    a, b = simulate(own), simulate(shipped)
    direct = simulate(shipped, estimator=OnnxEstimator(tmp_path / "mine.onnx"))
    assert a.metrics["model_updates"] > 0 and b.metrics["model_updates"] > 0
    np.testing.assert_array_equal(a.timeseries["est_p1_rad_s"], direct.timeseries["est_p1_rad_s"])
    assert not np.array_equal(a.timeseries["est_p1_rad_s"], b.timeseries["est_p1_rad_s"],
                              equal_nan=True)


@pytest.mark.parametrize("own_file", [False, True], ids=["shipped_file", "onnx_path"])
@pytest.mark.parametrize("keys,expected_um", [
    ({}, None),                                                 # the file's own constant
    ({"plant.noise_std_um": 0.002}, None),                      # a plant's noise: still the file's
    ({"plant.noise_std_um": 0.002, "estimation.noise_std_um": 0.005}, 0.005),  # the key's
    ({"estimation.noise_std_um": 0.0}, 0.0),                    # declared noise-free
], ids=["plant_none", "plant_2nm", "estimation_key", "estimation_key_zero"])
def test_the_least_squares_file_compensates_the_scenarios_declared_noise(tmp_path, own_file, keys,
                                                                          expected_um):
    """A declared estimation.noise_std_um is the noise the least-squares files compensate: their
    float32 constant is rewritten to it; undeclared, they keep the file's own (1 nm), as every
    figure of them was measured (the Kalman filter and the guard take the plant's then)."""
    from cosim.loop.runner import make_estimator_and_guard
    from cosim.loop.scenario import with_overrides
    from cosim.plant.data import load_plant_set

    _own_estimator_file(tmp_path / "mine.onnx")
    estimation = 'enabled = true\nestimator = "onnx"\nguard = "nugap"'
    if own_file:
        estimation += '\nonnx_path = "mine.onnx"'
    scenario = with_overrides(load_scenario(_scenario(tmp_path, estimation)), keys)
    estimator, _guard = make_estimator_and_guard(scenario, load_plant_set().nominal)
    file_default = OWN_FILE_NOISE_UM if own_file else 1e-3  # which file was loaded
    assert estimator.file.noise_std_um_default == pytest.approx(file_default, rel=1e-6)
    expected = file_default if expected_um is None else expected_um
    assert estimator.file.noise_std_um == pytest.approx(float(np.float32(expected)), rel=1e-6)


@pytest.mark.parametrize("keys,expected_um", [
    ({"plant.noise_std_um": 0.002}, None),                      # a plant's noise: the bundle's
    ({"plant.noise_std_um": 0.002, "estimation.noise_std_um": 0.005}, 0.005),  # the key's
    ({"estimation.noise_std_um": 0.0}, 0.0),                    # declared noise-free
], ids=["plant_2nm", "estimation_key", "estimation_key_zero"])
def test_the_native_xgboost_hybrid_compensates_the_declared_noise_as_its_onnx_file(
        tmp_path, keys, expected_um):
    """``xgb`` runs the hybrid whose ONNX export is ``onnx-xgb``: its least-squares stage
    compensates a declared estimation.noise_std_um as the file's does, and its bundle's own
    noise (1 nm) when none is declared.  The registry built it with the bundle's noise
    whatever the scenario declared, so ``xgb`` and ``onnx-xgb`` gave other estimates of the
    same rows (k 32748 against 5246 um/(V s) on sine2_me_cs with 5 nm declared)."""
    pytest.importorskip("xgboost")
    from cosim.loop.runner import make_estimator_and_guard
    from cosim.loop.scenario import with_overrides
    from cosim.plant.data import load_plant_set

    estimation = 'enabled = true\nestimator = "xgb"\nguard = "nugap"'
    scenario = with_overrides(load_scenario(_scenario(tmp_path, estimation)), keys)
    estimator, _guard = make_estimator_and_guard(scenario, load_plant_set().nominal)
    expected = 1e-3 if expected_um is None else expected_um
    assert estimator.noise_std_um == pytest.approx(expected, rel=1e-12)


def test_a_scenario_estimator_file_goes_through_the_contract_checks(tmp_path):
    (tmp_path / "junk.onnx").write_bytes(b"not onnx")
    with pytest.raises(UserError, match=r"estimation\.onnx_path = 'junk.onnx'.*not a valid ONNX"):
        load_scenario(_scenario(tmp_path, 'enabled = true\nestimator = "onnx"\n'
                                       'onnx_path = "junk.onnx"'))
    with pytest.raises(UserError, match=r"estimation\.onnx_path = 'gone.onnx'.*cannot read"):
        load_scenario(_scenario(tmp_path, 'estimator = "onnx"\nonnx_path = "gone.onnx"'))


def test_a_sample_time_other_than_the_estimators_is_refused(tmp_path):
    with pytest.raises(UserError, match=r"sample_time_s = 0.01 s, but the estimator.*0.001 s"):
        load_scenario(_scenario(tmp_path, 'enabled = true\nestimator = "onnx"',
                                sample_time_s=0.01))
    # estimation off, or an estimator that follows the scenario's T: accepted
    assert load_scenario(_scenario(tmp_path, "enabled = false", sample_time_s=0.01))
    assert load_scenario(_scenario(tmp_path, 'enabled = true\nestimator = "rls"',
                                   sample_time_s=0.01))


def _kalman_blocks(session, rows, state, block_rows):
    states = []
    for block in rows.reshape(-1, 1, block_rows, 2):
        params, state = session.run(None, {"history": block, "state": state})
        states.append(state)
    return params[0].astype(np.float64), states


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_kalman_block_with_a_sample_that_is_not_finite_is_not_used(bad):
    """A block holding a NaN or an infinite sample leaves x, takes the random walk (P + Q) and
    keeps the filter's tail, as the float64 reference does; the blocks after it go on learning.
    (Before, the tail became NaN for good: the filter froze at a plausible, wrong model.)"""
    import json

    import onnxruntime as ort
    from scipy import signal

    from cosim.estimators import kalman as kf
    from cosim.plant.data import load_plant_set

    session = ort.InferenceSession(str(KALMAN))
    meta = session.get_modelmeta().custom_metadata_map
    block_rows, initial = int(meta["block_rows"]), np.array(json.loads(meta["initial_state"]))
    v = np.repeat(np.random.default_rng(0).uniform(-1.0, 2.0, 60), 5 * block_rows)
    _, y, _ = signal.lsim(signal.lti([1.5 * 148.9, 1.5 * 3.2e5], [1.0, 521.3, 4.5e4]), v,
                          np.arange(v.size) * 1e-3, interp=False)
    clean = np.stack([y, v], axis=-1).astype(np.float32)
    faulty = clean.copy()
    faulty[3 * block_rows + 4, 0] = bad
    params_clean, _ = _kalman_blocks(session, clean, initial, block_rows)
    params, states = _kalman_blocks(session, faulty, initial, block_rows)
    before, after = states[2], states[3]
    np.testing.assert_array_equal(after[:4], before[:4])
    np.testing.assert_array_equal(after[20:24], before[20:24])
    settings = kf.KalmanSettings(load_plant_set().nominal, 1e-3, noise_std_um=0.002)
    reference = kf.block_update(settings, before, faulty[30:40].astype(np.float64))
    np.testing.assert_allclose(after, reference, rtol=1e-12, atol=0)
    assert np.all(np.isfinite(np.concatenate(states)))
    np.testing.assert_allclose(params, params_clean, rtol=1e-4)  # measured: equal in float32
    assert abs(params[0] / (1.5 * 148.9) - 1.0) < 0.01
