"""Reliability under estimator faults (issue 7, item 4), with the real components.

- an ONNX file that breaks the estimator contract (input name, shape, dtype, output, metadata;
  files built with ``onnx.helper``) is refused at load with a UserError naming the file and
  what was expected;
- an estimator (ONNX or a small real :class:`cosim.loop.interfaces.Estimator`) that returns NaN or
  implausible plants, or raises mid-run: the run goes on with the last good model (or the
  nominal), and the count of rejected estimates is in the run's metrics.json.

The master takes an estimator object (``cosim.loop.master.run_master(estimator=...)``), and so does
``cosim.loop.runner.simulate(..., estimator=...)`` (tested below); the runs through ``simulate`` and
``write_results`` swap ``cosim.loop.runner.make_estimator_and_guard`` for one that returns the test's
estimator and a real :class:`~cosim.estimators.guard.EstimateGuard` the test keeps, to check its counts
against metrics.json.
"""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from cosim.loop import runner
from cosim.loop.interfaces import Estimator
from cosim.errors import UserError
from cosim.estimators.guard import EstimateGuard, guard_threshold
from cosim.estimators.runtime import (MAX_WINDOW_LENGTH, OnnxEstimator, load_onnx_estimator,
                                     make_estimator)
from cosim.plant.data import PlantModel, load_plant_set
from cosim.loop.notes import EstimatorFailureWarning, estimator_failure_note
from cosim.loop.scenario import load_scenario

L = 50
PLANTS = load_plant_set()
G0 = PLANTS.nominal
G7 = PLANTS.identified[6]  # a plausible plant other than G0: passes the guard
STEPS = 1500
PERIOD = 10


# --------------------------------------------------------------------------------------------
# ONNX files of (and against) the contract


def contract_model(*, params=(-412.1, -109.2, -2149.1, 148.9), input_name="history",
                   input_shape=("N", L, 2), input_type=TensorProto.FLOAT,
                   output_name="params", output_shape=("N", 4), output_type=TensorProto.FLOAT,
                   computed_columns=4, metadata=None, extra_input=False,
                   fail_at_run=False) -> onnx.ModelProto:
    """A graph ``params = reshape(history) @ 0 + bias``: a constant estimate of the contract."""
    width = int(np.prod([d for d in input_shape[1:] if isinstance(d, int)])) or 2 * L
    np_type = np.float64 if input_type == TensorProto.DOUBLE else np.float32
    weights = numpy_helper.from_array(np.zeros((width, computed_columns), np_type), "W")
    bias = numpy_helper.from_array(np.asarray(params[:computed_columns], np_type), "B")
    shape = numpy_helper.from_array(np.array([-1, width], np.int64), "S")
    nodes = [helper.make_node("Reshape", [input_name, "S"], ["flat"]),
             helper.make_node("MatMul", ["flat", "W"], ["mm"]),
             helper.make_node("Add", ["mm", "B"], ["sum" if fail_at_run else output_name])]
    initializers = [weights, bias, shape]
    if fail_at_run:  # computes 3 columns, reshaped to [-1, 4]: loads, fails at run time
        initializers.append(numpy_helper.from_array(np.array([-1, 4], np.int64), "S4"))
        nodes.append(helper.make_node("Reshape", ["sum", "S4"], [output_name]))
    inputs = [helper.make_tensor_value_info(input_name, input_type, list(input_shape))]
    if extra_input:
        inputs.append(helper.make_tensor_value_info("temperature", TensorProto.FLOAT, [1]))
    graph = helper.make_graph(
        nodes, "estimator", inputs,
        [helper.make_tensor_value_info(output_name, output_type, list(output_shape))],
        initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    meta = {"window_length": str(L), "sample_time_s": "0.001", "targets": "p1,p2,z,k"}
    meta.update(metadata or {})
    for key, value in meta.items():
        if value is not None:
            prop = model.metadata_props.add()
            prop.key, prop.value = key, value
    return model


def save(model: onnx.ModelProto, path: Path) -> Path:
    onnx.save(model, str(path))
    return path


def test_a_file_of_the_contract_loads_and_estimates(tmp_path):
    """The positive control: the builder makes files the loader accepts."""
    path = save(contract_model(params=G7.poles_zero_gain()), tmp_path / "ok.onnx")
    loaded = load_onnx_estimator(path)
    assert loaded.window_length == L and loaded.sample_time_s == 1e-3
    estimator = OnnxEstimator(path, update_period_samples=1)
    assert isinstance(estimator, Estimator)
    estimate = None
    for k in range(L + 2):
        estimate = estimator.update(math.sin(k), math.cos(k))
    assert estimate is not None
    np.testing.assert_allclose(estimate.poles_zero_gain(), G7.poles_zero_gain(), rtol=1e-6)


BROKEN = {
    "wrong input name": (dict(input_name="x"), ["'history'"]),
    "extra required input": (dict(extra_input=True), ["'history'", "temperature"]),
    "wrong dtype": (dict(input_type=TensorProto.DOUBLE), ["tensor(float)"]),
    "last axis 3": (dict(input_shape=("N", L // 2, 4)), ["[N, L, 2]"]),
    "rank 2": (dict(input_shape=("N", 2 * L)), ["[N, L, 2]"]),
    "symbolic window": (dict(input_shape=("N", "L", 2)), ["[N, L, 2]"]),
    "window below 3": (dict(input_shape=("N", 2, 2), metadata={"window_length": "2"}),
                       ["L >= 3"]),
    "wrong output name": (dict(output_name="theta"), ["'params'"]),
    "three outputs columns": (dict(output_shape=("N", 3), computed_columns=3), ["[N, 4]"]),
    "double output": (dict(input_type=TensorProto.DOUBLE, output_type=TensorProto.DOUBLE),
                      ["tensor(float)"]),
    "missing window_length": (dict(metadata={"window_length": None}), ["window_length"]),
    "wrong window_length": (dict(metadata={"window_length": "20"}), ["window_length", f"{L}"]),
    "missing sample_time_s": (dict(metadata={"sample_time_s": None}), ["sample_time_s",
                                                                         "positive"]),
    "bad sample_time_s": (dict(metadata={"sample_time_s": "1 ms"}), ["sample_time_s"]),
    "negative sample_time_s": (dict(metadata={"sample_time_s": "-0.001"}), ["sample_time_s"]),
    "zero sample_time_s": (dict(metadata={"sample_time_s": "0"}), ["sample_time_s", "positive"]),
    "window above the largest": (dict(input_shape=("N", MAX_WINDOW_LENGTH + 1, 2),
                                      metadata={"window_length": str(MAX_WINDOW_LENGTH + 1)}),
                                 [f"L = {MAX_WINDOW_LENGTH + 1}", f"at most {MAX_WINDOW_LENGTH}"]),
    "missing targets": (dict(metadata={"targets": None}), ["targets", "p1,p2,z,k"]),
    "targets reordered": (dict(metadata={"targets": "k,z,p1,p2"}), ["targets", "p1,p2,z,k"]),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_onnx_file_breaking_the_contract_is_refused_at_load(tmp_path, case):
    options, expected = BROKEN[case]
    path = save(contract_model(**options), tmp_path / "broken.onnx")
    for load in (load_onnx_estimator, OnnxEstimator,
                 lambda p: make_estimator("onnx", path=p)):
        with pytest.raises(UserError) as info:
            load(path)
        message = str(info.value)
        assert str(path) in message
        for text in expected:
            assert text in message, (case, message)
        assert "expected" in message


def test_a_file_of_the_largest_window_loads(tmp_path):
    """The window limit is inclusive: L = MAX_WINDOW_LENGTH (20 000 samples) is taken."""
    assert MAX_WINDOW_LENGTH == 20_000
    path = save(contract_model(input_shape=("N", MAX_WINDOW_LENGTH, 2),
                               metadata={"window_length": str(MAX_WINDOW_LENGTH)}),
                tmp_path / "long.onnx")
    assert load_onnx_estimator(path).window_length == MAX_WINDOW_LENGTH


@pytest.mark.parametrize("content", [b"", b"not a protobuf \x00\xff" * 10, "truncated"])
def test_a_file_that_is_not_onnx_is_refused_at_load(tmp_path, content):
    path = tmp_path / "garbage.onnx"
    if content == "truncated":
        content = contract_model().SerializeToString()[:-40]
    path.write_bytes(content)
    with pytest.raises(UserError, match="not a valid ONNX model") as info:
        OnnxEstimator(path)
    assert str(path) in str(info.value)


def test_a_missing_onnx_file_is_refused(tmp_path):
    with pytest.raises(UserError, match="cannot read"):
        OnnxEstimator(tmp_path / "nowhere.onnx")


# --------------------------------------------------------------------------------------------
# Faulty estimators in a run


class ConstantEstimator:
    """Returns the same model at every sample (after ``start`` samples)."""

    def __init__(self, model: PlantModel, start: int = 0) -> None:
        self.model, self.start, self.calls = model, start, 0

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        self.calls += 1
        return self.model if self.calls > self.start else None

    def reset(self) -> None:
        self.calls = 0


IMPLAUSIBLE = [
    PlantModel("nan", math.nan, math.nan, math.nan, math.nan),
    PlantModel.from_poles_zero_gain(math.nan, -100.0, -2000.0, 148.9),
    PlantModel.from_poles_zero_gain(-400.0, 50.0, -2000.0, 148.9),  # unstable pole
    PlantModel.from_poles_zero_gain(-400.0, 0.0, -2000.0, 148.9),  # pole at 0
    PlantModel.from_poles_zero_gain(-400.0, -110.0, -2000.0, -148.9),  # negative gain
    PlantModel.from_poles_zero_gain(-400.0, -110.0, -2000.0, 0.0),  # zero gain
    PlantModel("complex", 148.9, 3.2e5, 10.0, 4.5e4),  # complex poles
    PlantModel.from_poles_zero_gain(-4e4, -1e4, -2000.0, 148.9),  # far from G0 (nu-gap)
    PlantModel("inf", math.inf, 3.2e5, 521.3, 4.5e4),
    PlantModel("big", 1e154, 1e154, 1e154, 1e154),
]
# finite coefficients whose a1^2 overflows: the guard's nu-gap computation raises on it
HUGE = PlantModel("huge", 1e308, 1e308, 1e308, 1e308)


class CyclingEstimator:
    """Returns the implausible models in turn."""

    def __init__(self, models) -> None:
        self.models, self.calls = list(models), 0

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        self.calls += 1
        return self.models[self.calls % len(self.models)]

    def reset(self) -> None:
        self.calls = 0


class FailingEstimator:
    """A good estimate (G7) until sample ``fail_at``, then raises at every call."""

    def __init__(self, fail_at: int, exc=RuntimeError("estimator process lost")) -> None:
        self.fail_at, self.exc, self.calls = fail_at, exc, 0

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        self.calls += 1
        if self.calls > self.fail_at:
            raise self.exc
        return G7

    def reset(self) -> None:
        self.calls = 0


class GoodThenNan:
    """G7 until ``switch_at`` samples, then NaN plants."""

    def __init__(self, switch_at: int) -> None:
        self.switch_at, self.calls = switch_at, 0

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        self.calls += 1
        return G7 if self.calls <= self.switch_at else IMPLAUSIBLE[0]

    def reset(self) -> None:
        self.calls = 0


SCENARIO = """
name = "{name}"
duration_s = {duration}
seed = 2
[reference]
kind = "square"
period_s = 1.0
first_rise_s = 0.2
[plant]
kind = "{plant}"
switch_period_s = 0.5
[control]
mode = "switching"
[estimation]
enabled = {enabled}
estimator = "rls"
update_period_samples = {period}
[outputs]
plot = false
"""


def scenario(tmp_path, enabled=True, plant="lti", name="faulty"):
    path = tmp_path / f"{name}.toml"
    path.write_text(SCENARIO.format(name=name, duration=STEPS / 1000, plant=plant,
                                    enabled=str(enabled).lower(), period=PERIOD))
    return load_scenario(path)


def run_with(tmp_path, monkeypatch, estimator, plant="lti"):
    """simulate + write_results with ``estimator`` and the real guard; (result, metrics.json)."""
    guard = EstimateGuard(G0, guard_threshold())
    monkeypatch.setattr(runner, "make_estimator_and_guard", lambda s, nominal, plant=None: (estimator,
                                                                                guard))
    result = runner.simulate(scenario(tmp_path, plant=plant))
    folder = runner.write_results(result, tmp_path / "out")
    metrics = json.loads((folder / "metrics.json").read_text())
    return result, metrics, guard


UPDATES = (STEPS - 1) // PERIOD  # the guard sees an estimate at k = PERIOD, 2 PERIOD, ...


MAKE_ESTIMATOR_AND_GUARD = runner.make_estimator_and_guard


def nominal_run(tmp_path):
    """The C.S. run on G0: estimation off, and the toolchain's own estimator set-up (a test's
    patched one would still hand its estimator to the master)."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(runner, "make_estimator_and_guard", MAKE_ESTIMATOR_AND_GUARD)
        return runner.simulate(scenario(tmp_path, enabled=False, name="nominal"))


@pytest.mark.parametrize("plant", ["lti", "fmu"])
def test_nan_and_implausible_estimates_are_rejected_counted_and_never_used(tmp_path,
                                                                          monkeypatch, plant):
    guard_check = EstimateGuard(G0, guard_threshold())
    assert not any(guard_check.plausible(m) for m in IMPLAUSIBLE)  # each is really implausible
    result, metrics, guard = run_with(tmp_path, monkeypatch, CyclingEstimator(IMPLAUSIBLE),
                                      plant=plant)
    assert result.complete and metrics["complete"] is True
    assert metrics["steps"] == STEPS
    assert metrics["rejected_estimates"] == UPDATES == guard.rejected_count
    assert metrics["model_updates"] == 0 and metrics["estimator_failures"] == 0
    np.testing.assert_array_equal(  # the predictor kept the nominal model throughout
        np.column_stack([result.timeseries[c] for c in ("p1_rad_s", "p2_rad_s", "z_rad_s",
                                                        "k")]),
        np.tile(G0.poles_zero_gain(), (STEPS, 1)))
    if plant == "lti":  # the loop is exactly the C.S. loop on G0: nothing reached the PIs
        np.testing.assert_array_equal(result.timeseries["v_volt"],
                                      nominal_run(tmp_path).timeseries["v_volt"])


def test_estimate_with_overflowing_coefficients_is_rejected_not_a_crash(tmp_path, monkeypatch):
    assert EstimateGuard(G0, guard_threshold()).plausible(HUGE) is False
    result, metrics, _ = run_with(tmp_path, monkeypatch, CyclingEstimator([HUGE]))
    assert result.complete and metrics["rejected_estimates"] == UPDATES


def test_onnx_estimator_returning_nan_is_rejected_and_counted(tmp_path, monkeypatch):
    path = save(contract_model(params=(math.nan, -100.0, -2000.0, 148.9)), tmp_path / "n.onnx")
    estimator = OnnxEstimator(path, update_period_samples=PERIOD)
    result, metrics, _ = run_with(tmp_path, monkeypatch, estimator)
    assert result.complete
    # estimates exist once L rows are in (the first row completes at the second sample)
    expected = sum(1 for k in range(PERIOD, STEPS, PERIOD) if k >= L)
    assert metrics["rejected_estimates"] == expected > 0
    assert metrics["model_updates"] == 0


def test_onnx_graph_declaring_4_columns_but_computing_3_is_refused_at_load(tmp_path):
    """onnxruntime's inferred output shape is what the loader checks, not only the label."""
    path = save(contract_model(computed_columns=3), tmp_path / "liar.onnx")
    with pytest.raises(UserError, match=r"expected \[N, 4\]"):
        OnnxEstimator(path)


def test_onnx_graph_failing_at_run_time_counts_as_failure_and_the_run_goes_on(tmp_path,
                                                                              monkeypatch):
    path = save(contract_model(computed_columns=3, fail_at_run=True), tmp_path / "bad.onnx")
    estimator = OnnxEstimator(path, update_period_samples=PERIOD)  # passes the load checks
    with pytest.warns(EstimatorFailureWarning, match=r"the first at t = 0\.05 s: Fail: "):
        result, metrics, _ = run_with(tmp_path, monkeypatch, estimator)
    assert result.complete and metrics["steps"] == STEPS
    assert metrics["estimator_failures"] > 0 and metrics["model_updates"] == 0
    assert metrics["first_estimator_error"]


def test_estimator_raising_mid_run_keeps_the_last_good_model(tmp_path, monkeypatch):
    fail_at = 600
    with pytest.warns(EstimatorFailureWarning, match=(
            r"^faulty: the estimator raised at 900 of the run's 1500 samples \(the first "
            r"at t = 0\.6 s: "
            r"RuntimeError: estimator process lost\); the run went on with the model in use "
            r"there \(G0 until an estimate is adopted\); metrics")):
        result, metrics, _ = run_with(tmp_path, monkeypatch, FailingEstimator(fail_at))
    assert result.complete and metrics["complete"] is True and metrics["steps"] == STEPS
    assert metrics["estimator_failures"] == STEPS - fail_at
    assert "RuntimeError: estimator process lost" in metrics["first_estimator_error"]
    assert "t = 0.6 s" in metrics["first_estimator_error"]
    assert metrics["model_updates"] == (fail_at - 1) // PERIOD
    assert metrics["rejected_estimates"] == 0
    pzk = np.column_stack([result.timeseries[c] for c in ("p1_rad_s", "p2_rad_s", "z_rad_s",
                                                          "k")])
    np.testing.assert_array_equal(pzk[:PERIOD], np.tile(G0.poles_zero_gain(), (PERIOD, 1)))
    np.testing.assert_allclose(pzk[fail_at:], np.tile(G7.poles_zero_gain(),
                                                      (STEPS - fail_at, 1)))
    assert np.all(np.isfinite(result.timeseries["y_um"]))


def test_nan_after_good_estimates_keeps_the_last_good_model(tmp_path, monkeypatch):
    switch_at = 700
    result, metrics, _ = run_with(tmp_path, monkeypatch, GoodThenNan(switch_at))
    assert result.complete
    assert metrics["model_updates"] == (switch_at - 1) // PERIOD
    assert metrics["rejected_estimates"] == UPDATES - metrics["model_updates"]
    np.testing.assert_allclose(result.timeseries["p1_rad_s"][switch_at:], G7.poles_zero_gain()[0])
    # the loop tracks: the square's last plateau is reached
    e = result.timeseries["r_um"][-100:] - result.timeseries["y_true_um"][-100:]
    assert np.max(np.abs(e)) < 0.5


def test_estimator_raising_from_the_first_sample_runs_on_the_nominal(tmp_path, monkeypatch):
    with pytest.warns(EstimatorFailureWarning,
                      match=r"raised at every one of the run's samples \(the first "
                            r"at t = 0 s: ValueError: bad window\).*, so it was C\.S\. with G0;"
                      ) as caught:
        result, metrics, _ = run_with(tmp_path, monkeypatch,
                                      FailingEstimator(0, ValueError("bad window")))
    assert len(caught) == 1 and caught[0].filename == __file__  # at the caller of simulate
    assert result.complete and metrics["estimator_failures"] == STEPS
    assert metrics["model_updates"] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # estimation off: no estimator, nothing to warn of
        nominal = nominal_run(tmp_path)
    assert nominal.metrics["estimator_failures"] == 0
    np.testing.assert_array_equal(result.timeseries["v_volt"], nominal.timeseries["v_volt"])


def cosim_run_broken_onnx(tmp_path, top_keys: str = "") -> tuple[int, str, list]:
    """`cosim run` of a scenario whose ONNX estimator raises at every update (``top_keys``: more
    top-level keys); (exit code, stderr, the EstimatorFailureWarnings given)."""
    import contextlib
    import io

    from cosim.cli import main

    save(contract_model(computed_columns=3, fail_at_run=True), tmp_path / "bad.onnx")
    path = tmp_path / "broken.toml"
    path.write_text(SCENARIO.format(name="broken", duration=0.3, plant="lti", enabled="true",
                                    period=PERIOD).replace(
        'estimator = "rls"', 'estimator = "onnx"\nonnx_path = "bad.onnx"').replace(
        "seed = 2\n", f"seed = 2\n{top_keys}"))
    stdout, stderr = io.StringIO(), io.StringIO()
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(stdout), \
            contextlib.redirect_stderr(stderr):
        warnings.simplefilter("always")
        code = main(["run", str(path), "--out", str(tmp_path / "out")])
    return code, stderr.getvalue(), [w for w in caught
                                     if issubclass(w.category, EstimatorFailureWarning)]


def test_cosim_run_notes_an_estimator_that_fails_once_and_warns_nothing_besides(tmp_path):
    """The CLI names the failures among its notes (one line), not as a Python warning too."""
    code, stderr, warned = cosim_run_broken_onnx(tmp_path)
    assert code == 0, stderr
    assert not warned
    notes = [line for line in stderr.splitlines() if "the estimator raised" in line]
    assert len(notes) == 1 and notes[0].startswith("cosim: note: broken: the estimator raised at ")
    assert "so it was C.S. with G0" in notes[0]
    metrics = json.loads((tmp_path / "out" / "broken" / "metrics.json").read_text())
    assert metrics["estimator_failures"] > 0 and metrics["model_updates"] == 0


def test_cosim_run_notes_the_estimators_failures_of_a_run_that_diverged(tmp_path):
    """An incomplete run prints no notes, but the warning of its estimator's failures is held
    all the same: without this note they were said nowhere but in metrics.json."""
    code, stderr, warned = cosim_run_broken_onnx(tmp_path, "divergence_limit_um = 5.0\n")
    assert code == 1 and "broken: run diverged at t = " in stderr, stderr
    assert not warned
    notes = [line for line in stderr.splitlines() if "the estimator raised" in line]
    assert len(notes) == 1 and notes[0].startswith("cosim: note: broken: the estimator raised at ")
    metrics = json.loads((tmp_path / "out" / "broken" / "metrics.json").read_text())
    assert metrics["complete"] is False and metrics["estimator_failures"] > 0


def test_a_caller_that_reports_the_failures_itself_gets_no_warning(tmp_path, monkeypatch):
    """``warn_failures=False`` (what ``cosim run``, sweeps and reports pass): the same run and
    metrics, no warning; nothing process-wide is changed for it (the next run warns again)."""
    guard = EstimateGuard(G0, guard_threshold())
    monkeypatch.setattr(runner, "make_estimator_and_guard",
                        lambda s, nominal, plant=None: (FailingEstimator(0), guard))
    with warnings.catch_warnings():
        warnings.simplefilter("error", EstimatorFailureWarning)
        quiet = runner.simulate(scenario(tmp_path), warn_failures=False)
    assert quiet.metrics["estimator_failures"] == STEPS
    with pytest.warns(EstimatorFailureWarning):
        loud = runner.simulate(scenario(tmp_path))
    np.testing.assert_array_equal(quiet.timeseries["v_volt"], loud.timeseries["v_volt"])


def test_a_sweep_case_whose_estimator_fails_is_recorded_without_a_warning(tmp_path, monkeypatch):
    """The sweep's record keeps the failures (estimator_failures, first_estimator_error)."""
    from cosim.loop.scenario import scenario_to_dict
    from cosim.sweep import run as sweep_run

    guard = EstimateGuard(G0, guard_threshold())
    monkeypatch.setattr(runner, "make_estimator_and_guard",
                        lambda s, nominal, plant=None: (FailingEstimator(0), guard))
    task = {"case_hash": "h1", "scenario": scenario_to_dict(scenario(tmp_path)),
            "base_dir": str(tmp_path), "file_digests": {}}
    with warnings.catch_warnings():
        warnings.simplefilter("error", EstimatorFailureWarning)
        record = sweep_run.run_case(task)
    assert record["status"] == sweep_run.STATUS_OK, record["error"]
    assert record["metrics"]["estimator_failures"] == STEPS
    assert "RuntimeError: estimator process lost" in record["metrics"]["first_estimator_error"]


def test_a_run_whose_estimator_never_fails_warns_nothing(tmp_path, monkeypatch):
    with warnings.catch_warnings():
        warnings.simplefilter("error", EstimatorFailureWarning)
        result, metrics, _ = run_with(tmp_path, monkeypatch, CyclingEstimator([G7]))
    assert metrics["estimator_failures"] == 0 and metrics["model_updates"] > 0
    assert estimator_failure_note(result) is None


def test_simulate_takes_any_estimator_object_and_guards_it(tmp_path):
    """The public way in: ``simulate(scenario, estimator=...)`` with the scenario's own guard."""
    result = runner.simulate(scenario(tmp_path), estimator=CyclingEstimator(IMPLAUSIBLE))
    assert result.complete
    assert result.metrics["rejected_estimates"] == UPDATES
    assert result.metrics["model_updates"] == 0
    with pytest.raises(UserError, match="estimation.enabled is false"):
        runner.simulate(scenario(tmp_path, enabled=False, name="off"),
                        estimator=CyclingEstimator(IMPLAUSIBLE))


def test_estimate_with_a_right_half_plane_zero_is_rejected_before_adaptation(tmp_path,
                                                                             monkeypatch):
    """C_est = C G0 / G_est would put G_est's zero among the controller's poles."""
    rhp_zero = PlantModel(name="rhp zero", b1=148.9, b0=-3.2e5, a1=521.3, a0=4.5e4)
    assert rhp_zero.is_stable()
    assert EstimateGuard(G0, 10.0).plausible(rhp_zero) is False  # even with no gap limit
    result, metrics, _ = run_with(tmp_path, monkeypatch, CyclingEstimator([rhp_zero]))
    assert result.complete and metrics["rejected_estimates"] == UPDATES
    assert metrics["model_updates"] == 0


def test_a_dropped_interruptible_session_ends_its_helper_thread():
    """The helper thread of a slow estimator's session holds the session, not its wrapper: a
    run's estimator, once dropped, leaves no thread behind (sweep workers run thousands)."""
    import gc
    import threading
    import time

    import onnxruntime as ort

    from cosim.estimators.runtime import InterruptibleSession
    from cosim.paths import MODELS_DIR

    def helpers() -> int:
        return sum(thread.name == "onnx-estimator" for thread in threading.enumerate())

    before = helpers()
    session = ort.InferenceSession(str(MODELS_DIR / "estimator.onnx"),
                                   providers=["CPUExecutionProvider"])
    for _ in range(3):
        wrapper = InterruptibleSession(session)
        wrapper.run(["params"], {"history": np.zeros((1, 1000, 2), np.float32)})
        assert helpers() == before + 1
        del wrapper
        gc.collect()
        for _ in range(100):  # the thread ends once it takes the stop request
            if helpers() == before:
                break
            time.sleep(0.01)
        assert helpers() == before
