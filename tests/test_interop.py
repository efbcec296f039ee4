"""The loop outside the toolchain: the controller FMU against the Python supervisor, the SSP
archive, and libcosim running the closed loop against the toolchain's own master."""

import math
import zipfile

import numpy as np
import pytest

from cosim.cli import main
from cosim.interop.controller_fmu import (DECISIONS, INTEGRATORS, REF_KINDS, build_controller_fmu,
                                  default_design, design_from_scenario)
from cosim.errors import UserError
from cosim.paths import SCENARIOS_DIR
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.loop.signals import Ramp, Sine, Square, Step
from cosim.loop.supervisor import Supervisor, discrete_arx

pytestmark = pytest.mark.slow

T_S = 1e-3
DESIGN = default_design()
C_ESTIMATION = {"estimation.estimator": "onnx", "estimation.guard": "nugap"}
"""The earlier estimator and guard, which the controller FMU also implements in C (the loop's
default, the Kalman estimator with the physical guard, is the shipped scenarios')."""


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    return build_controller_fmu(tmp_path_factory.mktemp("controller"))


class ControllerSlave:
    """The controller FMU through fmpy's FMU2Slave, stepped one sample at a time."""

    def __init__(self, fmu, integers=None, reals=None, booleans=None, log=None):
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        md = read_model_description(str(fmu))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self._dir = extract(str(fmu))
        self.slave = FMU2Slave(guid=md.guid, unzipDirectory=self._dir,
                               modelIdentifier=md.coSimulation.modelIdentifier,
                               instanceName="controller")
        if log is None:
            self.slave.instantiate()
        else:  # the FMU's messages, decoded, to ``log``
            from fmpy import calloc, free
            from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                                   fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

            def logger(env, instance, status, category, message):
                log(message.decode("utf-8", "replace"))

            self._callbacks = fmi2CallbackFunctions()  # kept alive with the instance
            self._callbacks.logger = fmi2CallbackLoggerTYPE(logger)
            self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
            self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
            self.slave.instantiate(callbacks=self._callbacks)
        try:
            self.slave.setupExperiment(startTime=0.0)
            self.slave.enterInitializationMode()
            for name, value in (integers or {}).items():
                self.slave.setInteger([self.vr[name]], [int(value)])
            for name, value in (reals or {}).items():
                self.slave.setReal([self.vr[name]], [float(value)])
            for name, value in (booleans or {}).items():
                self.slave.setBoolean([self.vr[name]], [bool(value)])
            self.slave.exitInitializationMode()
        except Exception:
            self.close(terminate=False)
            raise
        self.time_s = 0.0

    def step(self, y_um, r_um=0.0, step_s=T_S):
        self.slave.setReal([self.vr["y"], self.vr["r"]], [y_um, r_um])
        self.slave.doStep(self.time_s, step_s)
        self.time_s += step_s
        return (self.slave.getReal([self.vr["v"]])[0],
                self.slave.getInteger([self.vr["controller"]])[0])

    def close(self, terminate=True):
        import shutil

        if terminate:
            self.slave.terminate()
        self.slave.freeInstance()
        shutil.rmtree(self._dir, ignore_errors=True)


def _python_loop(reference, steps, integrator, decision, hysteresis, held_reference=False):
    """The Python supervisor in a loop with an exact ARX plant that is not the nominal."""
    sup = Supervisor(DESIGN.kp, DESIGN.ki, T_S, DESIGN.nominal, integrator=integrator,
                     decision=decision, switch_hysteresis=hysteresis)
    r = reference.samples(np.arange(steps + sup.lookahead_samples) * T_S)
    a1d, a2d, b1d, b2d = discrete_arx(DESIGN.nominal, T_S)
    y = y1 = v1 = 0.0
    out_r, out_y, out_v, out_c = [], [], [], []
    for k in range(steps):
        ahead = np.full(sup.lookahead_samples + 1, r[k]) if held_reference else \
            r[k: k + sup.lookahead_samples + 1]
        v = sup.command(ahead, y)
        out_r.append(r[k])
        out_y.append(y)
        out_v.append(v)
        out_c.append(sup.active_controller)
        y, y1, v1 = -1.02 * a1d * y - a2d * y1 + 0.95 * b1d * v + b2d * v1, y, v
    return np.array(out_r), np.array(out_y), np.array(out_v), np.array(out_c)


CASES = [
    ("square", Square(), {"square_low": 0, "square_high": 10, "square_period": 3,
                          "square_first_rise": 1.5}, "shared", "every_sample", 0.0),
    ("sine", Sine(10.0, 2.0, 1.0, 30.0), {"sine_amplitude": 10, "sine_frequency": 2,
                                          "sine_offset": 1, "sine_phase_deg": 30},
     "shared", "every_sample", 0.0),
    ("square", Square(), {}, "velocity", "every_sample", 0.0),
    ("square", Square(), {}, "shared", "slot_boundary", 0.05),
    ("step", Step(0.0, 5.0, 0.2), {"step_initial": 0, "step_final": 5, "step_time": 0.2},
     "velocity", "slot_boundary", 0.0),
    ("ramp", Ramp(20.0, 0.5, 1.0, 30.0), {"ramp_slope": 20, "ramp_start": 0.5,
                                          "ramp_initial": 1, "ramp_final": 30},
     "shared", "every_sample", 0.1),
]


@pytest.mark.parametrize("kind, reference, params, integrator, decision, hysteresis", CASES)
def test_controller_fmu_reproduces_the_python_supervisor(controller_fmu, kind, reference,
                                                          params, integrator, decision,
                                                          hysteresis):
    steps = 4000
    _, y, v_py, c_py = _python_loop(reference, steps, integrator, decision, hysteresis)
    assert np.count_nonzero(np.diff(c_py)) > 3  # the supervisor does switch in this case
    slave = ControllerSlave(controller_fmu, integers={
        "ref_kind": REF_KINDS[kind], "integrator": INTEGRATORS[integrator],
        "decision": DECISIONS[decision]}, reals={"switch_hysteresis": hysteresis, **params})
    try:
        out = np.array([slave.step(yk) for yk in y])
    finally:
        slave.close()
    assert np.max(np.abs(out[:, 0] - v_py)) <= 1e-9
    np.testing.assert_array_equal(out[:, 1].astype(int), c_py)


def test_controller_fmu_with_the_reference_as_input_holds_it_over_the_horizon(controller_fmu):
    r, y, v_py, c_py = _python_loop(Sine(), 1500, "shared", "every_sample", 0.0,
                                    held_reference=True)
    slave = ControllerSlave(controller_fmu)  # ref_kind = 0 (input) by default
    try:
        out = np.array([slave.step(yk, rk) for yk, rk in zip(y, r)])
    finally:
        slave.close()
    assert np.max(np.abs(out[:, 0] - v_py)) <= 1e-9
    np.testing.assert_array_equal(out[:, 1].astype(int), c_py)


def test_controller_fmu_refuses_a_step_not_a_multiple_of_T_and_a_bad_parameter(controller_fmu):
    from fmpy.fmi1 import FMICallException

    slave = ControllerSlave(controller_fmu)
    try:
        for step_s in (1.5e-3, 0.4e-3, 0.0):
            with pytest.raises(FMICallException):
                slave.step(0.0, 0.0, step_s=step_s)
    finally:
        slave.close()
    with pytest.raises(FMICallException):
        ControllerSlave(controller_fmu, integers={"slots": 7})


def test_a_communication_step_of_n_samples_runs_n_samples_with_the_inputs_held(controller_fmu):
    """dt = 5 T equals five steps of T with the same inputs; fmpy's default interval runs."""
    from fmpy import simulate_fmu

    y = np.sin(np.arange(40) * 0.3) * 5.0
    coarse, fine = ControllerSlave(controller_fmu), ControllerSlave(controller_fmu)
    try:
        for y_k in y:
            v_coarse = coarse.step(float(y_k), 10.0, step_s=5 * T_S)
            for _ in range(5):
                v_fine = fine.step(float(y_k), 10.0)
            assert v_coarse == v_fine
    finally:
        coarse.close()
        fine.close()
    # fmpy's default output interval (its communication step) is a multiple of T here
    result = simulate_fmu(str(controller_fmu), stop_time=4.0, output=["v", "controller"])
    step_s = float(np.diff(result["time"])[0])
    assert step_s > T_S and step_s == pytest.approx(round(step_s / T_S) * T_S)
    assert result["time"][-1] == pytest.approx(4.0) and np.all(np.isfinite(result["v"]))


def test_controller_fmu_archive_has_sources_and_validates(controller_fmu):
    from cosim.fmu.build import validate_fmu

    validate_fmu(controller_fmu)
    names = zipfile.ZipFile(controller_fmu).namelist()
    for required in ("modelDescription.xml", "binaries/linux64/pzt_controller.so",
                     "sources/buildDescription.xml", "sources/model.c",
                     "sources/fmi2Functions.c", "sources/config.h", "sources/model.h"):
        assert required in names


def test_scenarios_the_c_model_cannot_run_are_refused():
    shipped = load_scenario(SCENARIOS_DIR / "square_me_cs.toml")
    design = design_from_scenario(shipped)  # the loop's default estimator and guard are in C
    assert (design.estimator, design.guard, design.max_nugap) == ("kalman", "physical", None)
    me = with_overrides(shipped, C_ESTIMATION)
    design = design_from_scenario(me)  # the earlier estimator and guard: accepted too
    assert design.estimation and design.update_period_samples == 10
    assert (design.estimator, design.guard) == ("onnx", "nugap")
    with pytest.raises(UserError, match="estimation.estimator"):
        design_from_scenario(with_overrides(me, {"estimation.estimator": "rls"}))
    with pytest.raises(UserError, match="control.mode"):
        design_from_scenario(load_scenario(SCENARIOS_DIR / "square_pi_f.toml"))


def test_export_ssp_of_an_me_scenario_with_another_estimator_exits_2(tmp_path, capsys):
    text = (SCENARIOS_DIR / "sine2_me_cs.toml").read_text()
    assert 'estimator = "kalman"' in text
    path = tmp_path / "sine2_me_rls.toml"
    path.write_text(text.replace('estimator = "kalman"', 'estimator = "rls"'))
    assert main(["export", "ssp", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "estimation.estimator" in capsys.readouterr().err
    assert not (tmp_path / "out" / "pzt_controller.fmu").exists()


def test_an_ssp_export_is_the_same_file_each_time_and_says_when_its_loop_is_not_the_files(
        tmp_path, capsys):
    """Two exports of one scenario are the same bytes (every entry stamped with one fixed time;
    before, the export's clock made each file differ), and a scenario whose own loop is not the
    one the archive reproduces (``coupling = "delayed"`` exported compensated, the default)
    gets a note naming the option for its own loop; the matching option gets none."""
    text = (SCENARIOS_DIR / "square_cs.toml").read_text()
    path = tmp_path / "delayed.toml"
    path.write_text(text.replace('name = "square_cs"', 'name = "delayed"\ncoupling = "delayed"'))
    assert load_scenario(path).coupling == "delayed"
    assert main(["export", "ssp", str(path), "--out", str(tmp_path / "a")]) == 0
    out = capsys.readouterr().out
    assert 'note: ' in out and 'sets coupling = "delayed"' in out
    assert "export with --no-delay-compensation" in out
    assert main(["export", "ssp", str(path), "--out", str(tmp_path / "b")]) == 0
    capsys.readouterr()
    first, second = (tmp_path / d / "delayed.ssp" for d in "ab")
    assert first.read_bytes() == second.read_bytes()
    with zipfile.ZipFile(first) as zf:
        assert {info.date_time for info in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
        with zipfile.ZipFile(zf.open("resources/pzt_stage.fmu")) as plant:
            assert {info.date_time for info in plant.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    assert main(["export", "ssp", str(path), "--out", str(tmp_path / "c"),
                 "--no-delay-compensation"]) == 0
    assert "note: " not in capsys.readouterr().out


def test_an_ssp_export_of_a_plant_fmu_of_your_own_names_the_ways_to_do_it(tmp_path, capsys):
    text = (SCENARIOS_DIR / "square_cs.toml").read_text()
    path = tmp_path / "mine.toml"
    from cosim.fmu.build import build_plant_fmu

    fmu = build_plant_fmu(tmp_path / "fmu")  # the toolchain's, run as a plant of its own
    assert "switch_period_s = 0.5" in text
    path.write_text(text.replace("switch_period_s = 0.5", 'switch_period_s = 0.0\n'
                                 f'fmu_path = "{fmu.as_posix()}"\nfmu_input = "v"\n'
                                 'fmu_output = "y"'))
    assert main(["export", "ssp", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "plant.fmu_path" in err and "cosim export controller-fmu --scenario" in err
    assert "plant.plants_file" in err and "plant.b1_scale" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("words", [["run", "--controller", "fmu"],
                                   ["export", "controller-fmu", "--scenario"], ["export", "ssp"]],
                         ids=["run", "controller-fmu", "ssp"])
def test_a_scenario_with_its_own_estimator_file_is_refused_by_the_controller_fmu(
        tmp_path, capsys, words):
    """The C estimator is compiled from the shipped file: a scenario naming its own file
    (estimation.onnx_path) would silently run the shipped one in C, so it is refused."""
    import shutil

    from cosim.paths import MODELS_DIR

    shutil.copy(MODELS_DIR / "estimator.onnx", tmp_path / "own.onnx")
    text = (SCENARIOS_DIR / "sine2_me_cs.toml").read_text()
    path = tmp_path / "sine2_own.toml"
    path.write_text(text.replace('estimator = "kalman"',
                                 'estimator = "onnx"\nonnx_path = "own.onnx"'))
    load_scenario(path)  # a valid scenario: the Python loop runs it
    out = tmp_path / "out"
    assert main([*words, str(path), "--out", str(out), *(["--duration", "0.05"]
                                                         if words[0] == "run" else [])]) == 2
    err = capsys.readouterr().err
    assert "estimation.onnx_path" in err and "Traceback" not in err
    assert not out.exists() or not any(out.rglob("*.fmu"))


def test_a_batch_with_one_scenario_the_controller_fmu_cannot_run_runs_none(tmp_path, capsys):
    """``cosim run a.toml b.toml --controller fmu`` with b a fixed-PI scenario: refused before
    the first run, so that a's results are not written either (they were, then b failed)."""
    out = tmp_path / "out"
    code = main(["run", str(SCENARIOS_DIR / "square_cs.toml"),
                 str(SCENARIOS_DIR / "square_pi_f.toml"), "--controller", "fmu",
                 "--duration", "0.05", "--plant", "lti", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "control.mode = 'fixed'" in err and "Traceback" not in err
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# The default estimator in C


@pytest.fixture(scope="module")
def estimating_fmu(tmp_path_factory):
    """Estimation on, an estimate every row, the estimator fed from the input v_applied."""
    import dataclasses

    design = dataclasses.replace(DESIGN, estimation=True, update_period_samples=1,
                                 estimator_v_source=2)
    return build_controller_fmu(tmp_path_factory.mktemp("estimating"), design)


def test_c_estimator_matches_the_onnx_file_on_held_out_windows(estimating_fmu):
    """1,000 windows (20 held-out plants and inputs, 50 consecutive windows each) through doStep
    against models/estimator.onnx in onnxruntime: p1, p2, z, k to 1e-4 relative."""
    from cosim.estimators import data as ed
    from cosim.estimators.runtime import DEFAULT_ONNX, load_onnx_estimator

    onnx_file = load_onnx_estimator(DEFAULT_ONNX)
    L, per_run, n_runs = onnx_file.window_length, 50, 20
    rng = np.random.default_rng(20240901)  # not a training or validation seed
    plants = ed.sample_plant_population(rng, n_runs, DESIGN.nominal)
    kinds = ed.cycle_kinds(("sweep", "steps", "noise", "prbs", "multisine"), n_runs)
    runs = ed.generate_runs(plants, kinds, L + per_run, rng, noise_std_um=1e-3)
    got, ref = [], []
    for r in range(n_runs):
        slave = ControllerSlave(estimating_fmu)
        vr = slave.vr
        est = [vr[f"estimate.{n}"] for n in ("p1", "p2", "z", "k")]
        try:
            for j in range(L + per_run):
                # y(t_j) and the voltage held over [t_j-1, t_j]: completes row j - 1
                slave.slave.setReal([vr["y"], vr["v_applied"]],
                                    [float(runs.y_um[r, j]), float(runs.v_volt[r, j - 1]) if j else 0.0])
                slave.slave.doStep(slave.time_s, T_S)
                slave.time_s += T_S
                if j >= L:  # rows 0 .. j - 1 complete: the window [j - L, j)
                    got.append(slave.slave.getReal(est))
        finally:
            slave.close()
        windows = np.stack([ed.history_windows(runs, L, start)[r] for start in range(per_run)])
        ref.append(onnx_file.predict(windows))
    got, ref = np.array(got), np.concatenate(ref)
    assert got.shape == ref.shape == (1000, 4)
    assert np.all(np.isfinite(ref)) and np.all(ref[:, 1] < 0)
    np.testing.assert_allclose(got, ref, rtol=1e-4)
    # measured: identical floats for >= 99.7 % of the windows, 1 float32 ulp otherwise
    assert np.max(np.abs(got - ref) / np.abs(ref)) < 1e-6


OFF_NOMINAL = {"plant.kind": "lti", "plant.b0_scale": 1.3, "plant.a1_scale": 0.8,
               "plant.noise_std_um": 2e-3}
"""A plant off G0 with sensor noise: the default guard accepts several estimates and refuses
many."""


def _me_master(estimation):
    from cosim.loop.runner import simulate

    overrides = {"plant.kind": "lti", "coupling": "delayed", **estimation}
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"), overrides)
    return scenario, simulate(scenario)


@pytest.mark.parametrize("estimation, least_updates, v_tolerance",
                         [(C_ESTIMATION, 100, 1e-10), (OFF_NOMINAL, 4, 1e-9)],
                         ids=["onnx_nugap", "kalman_physical"])
def test_controller_fmu_with_estimation_reproduces_the_master(tmp_path, estimation,
                                                              least_updates, v_tolerance):
    """square_me_cs, LTI plant, delayed coupling: the FMU fed the master's y(k) commands the v the
    master applies at k + 1, picks the same controllers and accepts the same estimates (the
    earlier least squares + nu-gap guard, and the default Kalman filter + physical guard)."""
    scenario, result = _me_master(estimation)
    ts = result.timeseries
    assert result.metrics["model_updates"] >= least_updates
    assert result.metrics["rejected_estimates"] > 0
    fmu = build_controller_fmu(tmp_path, design_from_scenario(scenario))
    slave = ControllerSlave(fmu)
    n = len(ts["y_um"])
    v, c, models = np.zeros(n), np.zeros(n, int), np.zeros((n, 4))
    vr = slave.vr
    try:
        for k in range(n):
            v[k], c[k] = slave.step(float(ts["y_um"][k]))
            models[k] = slave.slave.getReal([vr["p1"], vr["p2"], vr["z"], vr["k"]])
        rejected, updates = slave.slave.getInteger([vr["rejected_estimates"], vr["model_updates"]])
    finally:
        slave.close()
    # measured 2.2e-11 V (onnx + nugap) and 1.7e-10 V (Kalman + physical: the filter's step
    # amplifies rounding, the more with the covariance grown over the rest before the first edge)
    assert np.max(np.abs(v[:-1] - ts["v_volt"][1:])) <= v_tolerance
    np.testing.assert_array_equal(c, ts["controller"])
    assert (rejected, updates) == (result.metrics["rejected_estimates"],
                                   result.metrics["model_updates"])
    master_models = np.stack([ts["p1_rad_s"], ts["p2_rad_s"], ts["z_rad_s"], ts["k"]], axis=1)
    np.testing.assert_allclose(models, master_models, rtol=1e-6)
    assert np.ptp(models[:, 3]) > 0  # the model did change


def test_c_kalman_and_physical_guard_equal_the_python_ones_on_recorded_data(tmp_path):
    """The rows of an off-nominal noisy run fed to the FMU (estimator_v_source = 2) and to the
    loop's KalmanEstimator (models/estimator_kalman.onnx in onnxruntime) and ModelGuard in the
    master's order: the same estimates accepted and refused, the raw estimates and the accepted
    models equal to 1e-7 relative (measured 5.2e-9 and 2.9e-10)."""
    import dataclasses

    from cosim.loop.runner import make_estimator_and_guard, simulate

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"), OFF_NOMINAL)
    ts = simulate(scenario).timeseries
    y_um, v_volt = ts["y_um"], ts["v_volt"]
    estimator, guard = make_estimator_and_guard(scenario, DESIGN.nominal)
    design = dataclasses.replace(design_from_scenario(scenario), estimator_v_source=2)
    assert (design.estimator, design.guard) == ("kalman", "physical")
    slave = ControllerSlave(build_controller_fmu(tmp_path, design))
    vr = slave.vr
    raw_vr = [vr[f"estimate.{c}"] for c in ("b1", "b0", "a1", "a0")]
    model_vr = [vr[f"model.{c}"] for c in ("b1", "b0", "a1", "a0")]
    in_use = DESIGN.nominal
    got_raw, got_model, ref_raw, ref_model = [], [], [], []
    v_last = 0.0
    try:
        for k in range(y_um.size):
            slave.slave.setReal([vr["y"], vr["v_applied"]], [float(y_um[k]), v_last])
            slave.slave.doStep(slave.time_s, T_S)
            slave.time_s += T_S
            guard.observe(float(y_um[k]), v_last)
            estimate = estimator.update(float(y_um[k]), v_last)
            if k and k % design.update_period_samples == 0:
                accepted = guard.accept(estimate)
                in_use = accepted if accepted is not None else in_use
                got_raw.append(slave.slave.getReal(raw_vr))
                got_model.append(slave.slave.getReal(model_vr))
                ref_raw.append([estimate.b1, estimate.b0, estimate.a1, estimate.a0])
                ref_model.append([in_use.b1, in_use.b0, in_use.a1, in_use.a0])
            v_last = float(v_volt[k])
        counts = tuple(slave.slave.getInteger([vr["rejected_estimates"], vr["model_updates"]]))
    finally:
        slave.close()
    assert counts == (guard.rejected_count, guard.accepted_count)
    assert guard.accepted_count >= 4 and guard.refusals["data"] > 0
    ref_model = np.array(ref_model)
    assert len(np.unique(ref_model[:, 0])) == guard.accepted_count + 1
    np.testing.assert_allclose(got_model, ref_model, rtol=1e-7)
    np.testing.assert_allclose(got_raw, ref_raw, rtol=1e-7)


# --------------------------------------------------------------------------------------------
# SSP and libcosim


@pytest.fixture(scope="module")
def ssp_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("ssp")


def _ssd_text(archive):
    return zipfile.ZipFile(archive).read("SystemStructure.ssd").decode()


SSP_CASES = {"square_cs": {}, "sine2_cs": {}, "square_me_cs": {},
             "square_me_cs-onnx": C_ESTIMATION}
"""The compensated SSP's cases: the shipped files (square_me_cs with the default Kalman
estimator and physical guard) and square_me_cs with the earlier least squares + nu-gap guard."""


def _ssp_case(case):
    return with_overrides(load_scenario(SCENARIOS_DIR / f"{case.split('-')[0]}.toml"),
                          SSP_CASES[case])


@pytest.mark.parametrize("name", ["square_cs", "sine2_cs"])
@pytest.mark.parametrize("redraw", [None, "physical", "canonical"],
                         ids=["fixed_plant", "physical_redraw", "canonical_redraw"])
def test_uncompensated_ssp_in_libcosim_is_the_delayed_master(ssp_dir, name, redraw):
    from cosim.loop.runner import simulate
    from cosim.interop.ssp import export_ssp, run_with_libcosim

    scenario = load_scenario(SCENARIOS_DIR / f"{name}.toml")
    if redraw is None:
        scenario = with_overrides(scenario, {"plant.switch_period_s": 0.0})
    else:
        scenario = with_overrides(scenario, {"plant.redraw_state": redraw})
    archive = export_ssp(scenario, ssp_dir / f"{name}-{redraw}", delay_compensation=False)
    ssd = _ssd_text(archive)
    assert 'numWorkerThreads="1"' in ssd and ssd.count("<ssd:Connector ") == 8
    assert 'delayCompensation="false" reproduces="delayed"' in ssd
    record = run_with_libcosim(archive, scenario.step_count, scenario.sample_time_s)
    master = simulate(with_overrides(scenario, {"coupling": "delayed"})).timeseries
    assert np.max(np.abs(master["y_um"])) > 9.0  # the loop tracks the 10 um reference
    # the README's claim: libcosim matches the master to 1e-10 um (measured <= 1.6e-12 here)
    assert np.max(np.abs(record.y_um - master["y_um"])) <= 1e-10
    np.testing.assert_array_equal(record.controller, master["controller"])
    np.testing.assert_array_equal(record.plant_index, master["plant_index"])
    if redraw is not None:
        assert len(set(record.plant_index.tolist())) > 1
        # the redraw rule reaches the SSP's plant: the other rule's master differs
        other = {"physical": "canonical", "canonical": "physical"}[redraw]
        other_y = simulate(with_overrides(scenario, {"coupling": "delayed",
                                                     "plant.redraw_state": other})).timeseries
        assert np.max(np.abs(record.y_um - other_y["y_um"])) > 1e-4
    # and the coupling matters: the direct master differs by far more than the tolerance
    direct = simulate(scenario).timeseries
    assert np.max(np.abs(record.y_um - direct["y_um"])) > 1e-3


def test_an_ssp_of_a_scaled_plant_runs_that_plant_in_libcosim(ssp_dir):
    """[plant] coefficient scales (here gain x1.5, the drift suite's) reach the archive's plant
    FMU as its slots' coefficients: libcosim runs the plant `cosim run` runs, not the nominal
    one."""
    from cosim.interop.ssp import export_ssp, run_with_libcosim
    from cosim.loop.runner import simulate

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"),
                              {"plant.b1_scale": 1.5, "plant.b0_scale": 1.5, "duration_s": 2.0})
    archive = export_ssp(scenario, ssp_dir / "scaled", delay_compensation=False)
    assert 'name="G10.b0"' in _ssd_text(archive)
    record = run_with_libcosim(archive, scenario.step_count, scenario.sample_time_s)
    delayed = {"coupling": "delayed"}
    master = simulate(with_overrides(scenario, delayed)).timeseries
    assert np.max(np.abs(record.y_um - master["y_um"])) <= 1e-10
    unscaled = simulate(with_overrides(scenario, {**delayed, "plant.b1_scale": 1.0,
                                                  "plant.b0_scale": 1.0})).timeseries
    assert np.max(np.abs(record.y_um - unscaled["y_um"])) > 0.1  # the scales matter here


def _overshoot_pct(scenario, record_or_series, direct_r_um):
    from cosim.loop.metrics import compute_metrics

    y_true = getattr(record_or_series, "y_true_um", None)
    if y_true is None:
        y_true = record_or_series["y_true_um"]
    t_s = np.arange(y_true.size) * scenario.sample_time_s
    return compute_metrics(scenario.reference, t_s, direct_r_um, y_true,
                           scenario.sample_time_s).get("overshoot_pct")


@pytest.fixture(scope="module")
def compensated_archives(ssp_dir):
    from cosim.interop.ssp import export_ssp

    return {name: export_ssp(_ssp_case(name), ssp_dir / f"{name}-compensated")
            for name in SSP_CASES}


@pytest.mark.parametrize("master", ["libcosim", "fmpy"])
@pytest.mark.parametrize("name", list(SSP_CASES))
def test_compensated_ssp_reproduces_cosim_run(compensated_archives, name, master):
    """The exported SSP (delay compensation on) under a Jacobi master against the direct loop:
    within 0.01 um and 0.1 percentage point of overshoot (measured: 5.8e-4, 3.4e-5 um on the
    C.S. files, 5.8e-4 um on square_me_cs as shipped, 1.5e-3 um with the least squares;
    overshoot within 6e-4 point); and the toolchain's own compensated master within 1e-6 um, M.E.
    included (measured 7.5e-13 .. 2.2e-12 um, 1.1e-8 with the least squares' float32)."""
    from cosim.interop.ssp import run_with_fmpy, run_with_libcosim
    from cosim.loop.runner import simulate

    scenario = _ssp_case(name)
    archive = compensated_archives[name]
    ssd = _ssd_text(archive)
    assert 'delayCompensation="true" reproduces="direct"' in ssd
    assert '<ssv:Parameter name="delay_compensation"><ssv:Boolean value="true"/>' in ssd
    run = run_with_libcosim if master == "libcosim" else run_with_fmpy
    record = run(archive, scenario.step_count, scenario.sample_time_s)
    direct = simulate(scenario)
    ts = direct.timeseries
    assert np.max(np.abs(ts["y_um"])) > 9.0
    assert np.max(np.abs(record.y_um - ts["y_um"])) <= 0.01
    overshoot = _overshoot_pct(scenario, record, ts["r_um"])
    if direct.metrics.get("overshoot_pct") is not None:
        assert abs(overshoot - direct.metrics["overshoot_pct"]) <= 0.1
    if scenario.estimation.enabled:
        # the FMU's estimator and guard act: the loop without estimation is farther off
        fixed = simulate(with_overrides(scenario, {"estimation.enabled": False})).timeseries
        assert np.max(np.abs(record.y_um - fixed["y_um"])) > 1.5 * np.max(
            np.abs(record.y_um - ts["y_um"]))
    # without the compensation the same master is far off (0.69 um on the squares)
    delayed = simulate(with_overrides(scenario, {"coupling": "delayed"})).timeseries
    assert np.max(np.abs(delayed["y_um"] - ts["y_um"])) > 0.05
    # the C compensation is the toolchain's: the delayed master with delay_compensation, with
    # M.E. too (both estimate a sample ahead: at step k the row of sample k for sample k + 1)
    compensated = simulate(with_overrides(scenario, {"coupling": "delayed",
                                                     "delay_compensation": True}))
    cts = compensated.timeseries
    assert np.max(np.abs(record.y_um - cts["y_um"])) <= 1e-6
    # the master records sample k + 1's PI at step k; the record sample k's
    np.testing.assert_array_equal(record.controller[1:], cts["controller"][:-1])


def test_a_noisy_plant_read_in_initialization_mode_gives_its_y0(tmp_path):
    """A master hands the plant's y to the controller during initialization (libcosim does),
    and the compensating controller computes v(0) from it: the plant's y then was drawn from a
    noise stream not derived yet (its key is made as initialization ends), so the controller got
    a y(0) no later step would show."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    from cosim.fmu.build import ensure_plant_fmu

    fmu = ensure_plant_fmu()
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(str(fmu), str(tmp_path / "x")),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plant")
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slave.setReal([vr["noise_std"]], [0.05])
    slave.setInteger([vr["noise_seed"]], [7])
    slave.enterInitializationMode()
    y_init = slave.getReal([vr["y"]])[0]
    slave.exitInitializationMode()
    y_after = slave.getReal([vr["y"]])[0]
    slave.terminate()
    slave.freeInstance()
    assert y_init != 0.0 and y_init == y_after


def test_a_noisy_compensated_ssp_in_libcosim_is_the_compensated_master(ssp_dir):
    """With sensor noise y(0) is not 0, and v(0) comes from it: libcosim's controller (given the
    plant's y in initialization mode) and the master's compensator agree (measured 3.8e-12 um
    on y_true; 1.5e-5 um before the plant's initialization-mode y was fixed)."""
    from cosim.interop.ssp import export_ssp, run_with_libcosim
    from cosim.loop.runner import simulate

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"), {
        "duration_s": 1.0, "plant.noise_std_um": 0.002,
        "reference": {"kind": "step", "initial_um": 0.0, "final_um": 10.0, "time_s": 0.0}})
    master = simulate(with_overrides(scenario, {"coupling": "delayed",
                                                "delay_compensation": True})).timeseries
    record = run_with_libcosim(export_ssp(scenario, ssp_dir / "noisy"), scenario.step_count,
                               scenario.sample_time_s)
    assert master["y_um"][0] != 0.0
    assert np.max(np.abs(record.y_true_um - master["y_true_um"])) <= 1e-10
    assert np.max(np.abs(record.y_um[1:] - master["y_um"][1:])) <= 1e-10


def test_the_controller_fmu_declares_its_initial_unknowns_dependent_on_the_knowns():
    """The initial unknowns follow the parameters set in Initialization Mode (G0.a1 moves p1
    and the model) and, with the delay compensation, the inputs (v is sample 0's, from y):
    no `dependencies=""` on them (which said: on nothing), FMI's default, every known."""
    import dataclasses

    from cosim.interop.controller_fmu import controller_model, default_design
    from cosim.fmu.build import render_model_description

    for compensated in (False, True):
        design = dataclasses.replace(default_design(), delay_compensation=compensated)
        text = render_model_description(controller_model(design), "token", 2)
        initial = text.split("<InitialUnknowns>")[1].split("</InitialUnknowns>")[0]
        assert "<Unknown index=" in initial and "dependencies" not in initial


def test_the_controller_fmus_description_says_which_model_it_predicts_with():
    """A build with estimation predicts with the accepted estimates, not with G0 alone: the
    modelDescription said "predicting with G0" on every build."""
    import dataclasses

    from cosim.interop.controller_fmu import controller_model, default_design
    from cosim.fmu.build import render_model_description

    def description(design):
        text = render_model_description(controller_model(design), "token", 2)
        return text.split('description="')[1].split('"')[0]

    fixed = dataclasses.replace(default_design(), estimation=False)
    assert "predicting with G0 (" in description(fixed)
    for estimator, guard in (("kalman", "physical"), ("onnx", "nugap")):
        adapted = dataclasses.replace(fixed, estimation=True, estimator=estimator, guard=guard)
        text = description(adapted)
        assert "predicting with G0 (" not in text
        assert f"the {estimator} estimator's estimates that the {guard} guard accepts" in text


def test_fmpy_simulate_ssp_on_the_archive_alone_runs_the_scenarios_plant(ssp_dir):
    """fmpy's simulate_ssp applies no SSD binding unless passed a parameter set: it ran the
    plant FMU's defaults (one fixed plant, no noise; 0.75 um off on square_cs). The archive's
    plant FMU now has the scenario's values compiled in as start values: the same run as with
    the bindings applied (run_with_fmpy), to the bit, redraws and noise included."""
    from fmpy import read_model_description
    from fmpy.ssp.simulation import simulate_ssp

    from cosim.interop.ssp import export_ssp, run_with_fmpy
    from cosim.plant.data import load_plant_set

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"),
                              {"duration_s": 1.5, "plant.noise_std_um": 0.002,
                               "plant.b1_scale": 1.2})
    archive = export_ssp(scenario, ssp_dir / "plain")
    steps = scenario.step_count
    rows = simulate_ssp(str(archive), stop_time=(steps + 0.5) * scenario.sample_time_s,
                        step_size=scenario.sample_time_s)
    bound = run_with_fmpy(archive, steps, scenario.sample_time_s)
    y = np.concatenate([[0.0], rows["plant.y"]])[:steps]
    np.testing.assert_array_equal(y, bound.y_um)
    assert len(set(rows["plant.plant_index"].tolist())) > 1  # the redraw is on
    with zipfile.ZipFile(archive) as zf:
        zf.extract("resources/pzt_stage.fmu", ssp_dir / "plain")
    md = read_model_description(str(ssp_dir / "plain" / "resources" / "pzt_stage.fmu"))
    start = {v.name: v.start for v in md.modelVariables}
    assert start["switch_period"] == repr(scenario.plant.switch_period_s)
    assert start["noise_std"] == "0.002"
    assert float(start["G1.b1"]) == pytest.approx(1.2 * load_plant_set().identified[0].b1)


def test_an_archive_declares_the_units_of_its_fmus_and_defines_each_in_its_scope(ssp_dir):
    """Every real connector and parameter value of the SSD carries its FMU variable's unit; the
    system's units are defined in ssd:Units and each parameter set's in its own ssv:Units, with
    the base units the FMUs define; and the file still passes the SSP 1.0 schema (fmpy)."""
    import io
    import xml.etree.ElementTree as ET

    from fmpy import read_model_description
    from fmpy.ssp.ssd import read_ssd

    from cosim.interop.ssp import CONTROLLER, PLANT, SSD_NAMESPACES, export_ssp

    archive = export_ssp(load_scenario(SCENARIOS_DIR / "sine2_me_cs_cpre.toml"),
                         ssp_dir / "units")
    read_ssd(str(archive), validate=True)
    with zipfile.ZipFile(archive) as zf:
        root = ET.fromstring(zf.read("SystemStructure.ssd"))
        fmus = {name: read_model_description(io.BytesIO(zf.read(f"resources/{file}")))
                for name, file in ((PLANT, "pzt_stage.fmu"), (CONTROLLER, "pzt_controller.fmu"))}
    ns = SSD_NAMESPACES

    def definitions(element):
        return {u.get("name"): {k: float(v) for k, v in u.find("ssc:BaseUnit", ns).attrib.items()}
                for u in element.findall("ssc:Unit", ns)}

    fmu_definitions = {}
    for md in fmus.values():
        for u in md.unitDefinitions:
            fmu_definitions[u.name] = {k: float(getattr(u.baseUnit, k)) for k in
                                       ("kg", "m", "s", "A", "K", "mol", "cd", "rad", "factor",
                                        "offset")}
    system_units = definitions(root.find("ssd:Units", ns))
    assert set(system_units) == {"V", "um"}
    checked = 0
    for component in root.iter(f"{{{ns['ssd']}}}Component"):
        units = {v.name: v.unit for v in fmus[component.get("name")].modelVariables}
        for connector in component.iter(f"{{{ns['ssd']}}}Connector"):
            real = connector.find("ssc:Real", ns)
            if real is not None:
                assert real.get("unit") == units[connector.get("name")] is not None
                assert real.get("unit") in system_units
                checked += 1
        parameter_set = component.find(".//ssv:ParameterSet", ns)
        set_units = definitions(parameter_set.find("ssv:Units", ns))
        for parameter in parameter_set.iter(f"{{{ns['ssv']}}}Parameter"):
            real = parameter.find("ssv:Real", ns)
            if real is not None:
                assert real.get("unit") == units[parameter.get("name")], parameter.get("name")
                assert real.get("unit") is None or real.get("unit") in set_units
                checked += 1
        for name, base in {**system_units, **set_units}.items():
            expected = {k: v for k, v in fmu_definitions[name].items()
                        if v != (1.0 if k == "factor" else 0.0)}
            assert {k: v for k, v in base.items() if v != (1.0 if k == "factor" else 0.0)} \
                == pytest.approx(expected), name
    assert checked > 50  # the connectors and the coefficients, gains and settings


def test_an_archive_refuses_a_unit_it_cannot_define():
    """A unit outside the FMUs' definitions (cosim.fmu.build.UNITS) was left out of ssd:Units
    while its connector still declared it: an SSD naming a unit nothing in it defines."""
    from cosim.errors import ArgumentValueError
    from cosim.interop.ssp import CONTROLLER, PLANT, render_ssd

    scenario = load_scenario(SCENARIOS_DIR / "square_cs.toml")
    with pytest.raises(ArgumentValueError, match=r"render_ssd\(units=\.\.\.\): units without a "
                       r"definition in cosim\.fmu\.build\.UNITS: plant\.y \('mm'\)$"):
        render_ssd(scenario, [], units={PLANT: {"v": "V", "y": "mm"}, CONTROLLER: {"v": "V"}})


def test_every_plant_parameter_of_a_scenario_is_compiled_into_its_archive(ssp_dir):
    """Hysteresis, drift and saturation too (the scenario above has none of them, so its run
    could not show them), in the model description and in the C code the FMU runs."""
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    from cosim.fmu.build import _literal
    from cosim.fmu.plant import fmu_parameters
    from cosim.interop.ssp import export_ssp
    from cosim.loop.runner import plant_config
    from cosim.plant.data import load_plant_set

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "robust_square_me_cs.toml"), {
        "plant.gain_drift_per_s": 0.01, "plant.v_min_volt": -5.0, "plant.v_max_volt": 20.0})
    reals, ints = fmu_parameters(plant_config(scenario, load_plant_set().identified))
    expected = {k: v for k, v in {**reals, **ints}.items() if not k.startswith("G")}
    assert expected["bw_alpha"] > 0 and expected["gain_drift"] == 0.01
    archive = export_ssp(scenario, ssp_dir / "every")
    with zipfile.ZipFile(archive) as zf:
        zf.extract("resources/pzt_stage.fmu", ssp_dir / "every")
    fmu = str(ssp_dir / "every" / "resources" / "pzt_stage.fmu")
    md = read_model_description(fmu)
    variables = {v.name: v for v in md.modelVariables}
    slave = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu, str(ssp_dir / "every" / "x")),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="p")
    slave.instantiate()
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    for name, value in expected.items():
        assert variables[name].start == _literal(value), name
        get = slave.getInteger if isinstance(value, int) else slave.getReal
        assert get([variables[name].valueReference])[0] == value, name  # the C defaults
    slave.exitInitializationMode()
    slave.terminate()
    slave.freeInstance()


def test_a_compensated_loop_that_starts_off_its_reference_gets_v0_in_every_master(ssp_dir):
    """A step at t = 0 (r(0) = 10 um, y(0) = 0: the direct loop's v(0) = 0.715 V): the
    compensators publish v(0) before the first step, the Python one to the master and the C
    one as the FMU's output after initialization, which libcosim hands to the plant. Measured:
    the compensated loops 9.7e-6 um from the direct one (the redraws' model mismatch), C = Python
    to the bit, libcosim 2.2e-13 um from the Python master; before, all gave 0 V over the
    first step and came 0.32 um off. fmpy's simulate_ssp starts every connection at 0, not at
    the FMUs' outputs after initialization, so it still gives 0 there (the docs say so)."""
    from cosim.interop.ssp import export_ssp, run_with_fmpy, run_with_libcosim
    from cosim.loop.runner import simulate

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"), {
        "reference": {"kind": "step", "initial_um": 0.0, "final_um": 10.0, "time_s": 0.0},
        "duration_s": 0.5, "name": "step_at_0"})
    direct = simulate(scenario).timeseries
    compensated = with_overrides(scenario, {"coupling": "delayed", "delay_compensation": True})
    python = simulate(compensated).timeseries
    fmu = simulate(compensated, controller_kind="fmu").timeseries
    assert direct["v_volt"][0] > 0.5
    assert python["v_volt"][0] == direct["v_volt"][0] == fmu["v_volt"][0]
    assert np.max(np.abs(python["y_um"] - direct["y_um"])) <= 1e-4
    np.testing.assert_allclose(fmu["y_um"], python["y_um"], rtol=0, atol=1e-10)
    archive = export_ssp(scenario, ssp_dir / "step_at_0")
    record = run_with_libcosim(archive, scenario.step_count, scenario.sample_time_s)
    assert np.max(np.abs(record.y_um - python["y_um"])) <= 1e-10
    late = run_with_fmpy(archive, scenario.step_count, scenario.sample_time_s)
    assert late.y_um[1] == 0.0 and np.max(np.abs(late.y_um - direct["y_um"])) > 0.1


@pytest.mark.parametrize("compensated", [False, True])
def test_cpre_filters_a_sines_oscillation_and_passes_its_offset_in_python_and_in_c(compensated):
    """A sine with an offset (r(0) = 20 um) through Cpre.  The filter starts at its steady
    state for r(0), not from rest, whose step into the lead filter (high-frequency gain ~10 at
    T = 1 ms) sent the filtered reference to 212.8 um and -107.5 um and v to 15.2 V.  And it
    filters r - offset only: its DC gain (0.99) on the offset left a steady error of 0.11 um,
    which the supervisor fought with 229 switches in 1 s.  Measured over 0.4 s: r_filtered
    within 10.06 .. 29.94 um, |v| <= 4.23 V, 3 switches, the error after 0.2 s 2.8e-4 um rms
    (a zero offset: 2 switches, 2.7e-4 um); the controller FMU's C filter does the same (y to
    1e-9 um)."""
    from cosim.loop.runner import simulate

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs_cpre.toml"), {
        "reference.offset_um": 20.0, "duration_s": 0.4, "estimation.enabled": False,
        "plant.switch_period_s": 0.0, "name": "offset_sine_cpre"})
    if compensated:
        scenario = with_overrides(scenario, {"coupling": "delayed", "delay_compensation": True})
    python = simulate(scenario).timeseries
    fmu = simulate(scenario, controller_kind="fmu").timeseries
    assert python["r_um"][0] == 20.0
    assert 9.0 < np.min(python["r_filtered_um"]) and np.max(python["r_filtered_um"]) < 31.0
    assert np.max(np.abs(python["v_volt"])) < 5.0
    steady = python["t_s"] >= 0.2
    error_um = python["r_um"][steady] - python["y_true_um"][steady]
    assert np.sqrt(np.mean(error_um ** 2)) < 1e-3
    assert np.count_nonzero(np.diff(python["controller"])) <= 5
    np.testing.assert_allclose(fmu["y_um"], python["y_um"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(fmu["r_filtered_um"], python["r_filtered_um"], rtol=0, atol=1e-9)


@pytest.mark.parametrize("reference", [
    {"kind": "step", "initial_um": 0.0, "final_um": 10.0, "time_s": 0.0},
    {"kind": "step", "initial_um": 5.0, "final_um": 10.0, "time_s": 0.0},
    {"kind": "square", "low_um": 2.0, "high_um": 10.0, "period_s": 0.2, "first_rise_s": 0.0},
], ids=["step-from-0", "step-from-5", "square-rising-at-0"])
def test_cpre_sees_a_step_at_t0_from_the_level_before_it(reference):
    """A step (or a square's first rise) at t = 0 is a step Cpre must see: the filter starts
    at rest at the level before it (the step's initial, the square's low level), not at r(0),
    where it would be settled already and the lead filter would do nothing (measured on the
    step to 10 um: overshoot 6.15 % instead of 23.49 %).  Python and the controller FMU alike."""
    from cosim.loop.runner import simulate

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs_cpre.toml"), {
        "reference": reference, "precompensator.frequency_hz": 2.0, "duration_s": 0.2,
        "estimation.enabled": False, "plant.switch_period_s": 0.0, "name": "step_cpre"})
    python = simulate(scenario).timeseries
    fmu = simulate(scenario, controller_kind="fmu").timeseries
    before = reference.get("initial_um", reference.get("low_um"))
    step = python["r_um"][0] - before
    assert step > 0
    # the lead filter's kick on the step (its high-frequency gain is ~10): settled at r(0),
    # the first filtered sample would be 0.99 r(0)
    assert python["r_filtered_um"][0] > before + 5.0 * step
    np.testing.assert_allclose(fmu["r_filtered_um"], python["r_filtered_um"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(fmu["y_um"], python["y_um"], rtol=0, atol=1e-9)


@pytest.mark.parametrize("case, least_updates", [("square_me_cs", 1), ("square_me_cs-onnx", 100)])
def test_uncompensated_me_ssp_in_libcosim_is_the_delayed_master(ssp_dir, case, least_updates):
    """M.E. + C.S. in libcosim: estimator, guard and adaptation in the controller FMU."""
    from cosim.loop.runner import simulate
    from cosim.interop.ssp import export_ssp, run_with_libcosim

    scenario = _ssp_case(case)
    archive = export_ssp(scenario, ssp_dir / case, delay_compensation=False)
    assert '<ssv:Parameter name="estimation"><ssv:Boolean value="true"/>' in _ssd_text(archive)
    record = run_with_libcosim(archive, scenario.step_count, scenario.sample_time_s)
    master = simulate(with_overrides(scenario, {"coupling": "delayed"}))
    assert master.metrics["model_updates"] >= least_updates
    assert master.metrics["rejected_estimates"] > 0
    without = simulate(with_overrides(scenario, {"coupling": "delayed",
                                                 "estimation.enabled": False})).timeseries
    assert np.max(np.abs(record.y_um - without["y_um"])) > 1e-4  # the estimates reach the loop
    # the README's claim, 1e-10 um (measured 9.2e-11 with onnx: the estimator's float32
    # rounding; 2.5e-12 with the Kalman filter)
    assert np.max(np.abs(record.y_um - master.timeseries["y_um"])) <= 1e-10
    np.testing.assert_array_equal(record.controller, master.timeseries["controller"])
    np.testing.assert_array_equal(record.plant_index, master.timeseries["plant_index"])


@pytest.mark.parametrize("compensated", [False, True], ids=["uncompensated", "compensated"])
def test_cpre_ssp_in_libcosim_is_the_toolchains_master(ssp_dir, compensated):
    """The study's 2 Hz sine with M.E. and Cpre in libcosim, Cpre in the controller FMU.
    Uncompensated: designed for the step of delay such a master adds, as the toolchain's delayed
    master designs it, and equal to that master.  Compensated (the export's default): Cpre's
    state computed again with the rest, designed for the direct loop, equal to the toolchain's
    compensated master and close to the direct loop (measured: 2.6e-4 um)."""
    from cosim.interop.ssp import export_ssp, run_with_libcosim
    from cosim.loop.runner import simulate

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs_cpre.toml"),
                              {"duration_s": 1.5})
    archive = export_ssp(scenario, ssp_dir / f"cpre-{compensated}", delay_compensation=compensated)
    ssd = _ssd_text(archive)
    assert '<ssv:Parameter name="precompensator"><ssv:Integer value="1"/>' in ssd
    delay = 0 if compensated else 1
    assert (f'<ssv:Parameter name="precompensator_delay_samples"><ssv:Integer value="{delay}"/>'
            in ssd)
    record = run_with_libcosim(archive, scenario.step_count, scenario.sample_time_s)
    loop = {"coupling": "delayed", "delay_compensation": compensated}
    master = simulate(with_overrides(scenario, loop))
    assert master.metrics["model_updates"] >= 1
    ts = master.timeseries
    assert np.max(np.abs(ts["r_filtered_um"] - ts["r_um"])) > 0.1  # Cpre acts
    assert np.max(np.abs(record.y_um - ts["y_um"])) <= 1e-6
    if compensated:  # the master records sample k + 1's PI at step k; the record sample k's
        np.testing.assert_array_equal(record.controller[1:], ts["controller"][:-1])
        direct = simulate(scenario).timeseries
        assert np.max(np.abs(record.y_um - direct["y_um"])) <= 0.01
    else:
        np.testing.assert_array_equal(record.controller, ts["controller"])
    # and Cpre matters: the same master without it is far off
    without = simulate(with_overrides(scenario, {**loop, "precompensator.enabled": False}))
    assert np.max(np.abs(record.y_um - without.timeseries["y_um"])) > 0.01


def test_export_ssp_prints_the_simulate_ssp_call_with_the_archives_own_step(tmp_path, capsys):
    """The printed call gave the step to 6 digits (:g): T = 1/3000 s printed as 0.000333333,
    which the controller FMU refuses (not a multiple of its T), so the call failed in fmpy."""
    import re

    text = (SCENARIOS_DIR / "sine2_cs.toml").read_text(encoding="utf-8")
    text = re.sub(r"(?m)^duration_s = .*$", "duration_s = 1.0", text)
    text = re.sub(r"(?m)^sample_time_s = .*$", f"sample_time_s = {1 / 3000!r}", text)
    (tmp_path / "odd.toml").write_text(text, encoding="utf-8")
    assert main(["export", "ssp", str(tmp_path / "odd.toml"), "--out", str(tmp_path / "o")]) == 0
    printed = capsys.readouterr().out
    call = re.search(r"simulate_ssp\(archive, stop_time=(\S+), step_size=([^)]+)\)", printed)
    assert float(call[1]) == 1.0 and float(call[2]) == 1 / 3000
    (archive,) = (tmp_path / "o").glob("*.ssp")
    ssd = zipfile.ZipFile(archive).read("SystemStructure.ssd").decode()
    assert f'baseStepSize="{call[2]}"' in ssd


def test_export_ssp_prints_the_expected_master_behaviour(tmp_path, capsys):
    out = tmp_path / "ssp"
    assert main(["export", "ssp", str(SCENARIOS_DIR / "sine2_cs.toml"), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "expected master behaviour" in printed and 'coupling = "direct"' in printed
    # fmpy's simulate_ssp defaults (1 s, 10 ms steps) run another loop: the step is printed
    assert "simulate_ssp(archive, stop_time=3.0, step_size=0.001)" in printed
    from fmpy import read_model_description

    with zipfile.ZipFile(out / "sine2_cs.ssp") as zf:
        zf.extract("resources/pzt_controller.fmu", tmp_path / "compensated")
    md = read_model_description(str(tmp_path / "compensated" / "resources" / "pzt_controller.fmu"))
    assert "delay_compensation = true" in md.description
    assert 'reproduces the direct coupling of cosim run (coupling = "direct")' in md.description
    assert main(["export", "ssp", str(SCENARIOS_DIR / "sine2_cs.toml"), "--out", str(out),
                 "--no-delay-compensation"]) == 0
    assert 'reproduces `cosim run` with coupling = "delayed"' in capsys.readouterr().out
    with zipfile.ZipFile(out / "sine2_cs.ssp") as zf:
        zf.extract("resources/pzt_controller.fmu", tmp_path)
    md = read_model_description(str(tmp_path / "resources" / "pzt_controller.fmu"))
    assert 'coupling = "delayed"' in md.description
    assert {v.name: v.type for v in md.modelVariables}["delay_compensation"] == "Boolean"


def test_compiled_defaults_equal_the_model_description_start_values(tmp_path):
    """An importer that sets no parameter gets the scenario's settings (built with --scenario)."""
    import math

    from fmpy import read_model_description

    design = design_from_scenario(load_scenario(SCENARIOS_DIR / "sine2_cs.toml"))
    fmu = build_controller_fmu(tmp_path, design)
    md = read_model_description(str(fmu))
    slave = ControllerSlave(fmu)
    try:
        for var in md.modelVariables:
            if var.causality != "parameter":
                continue
            if var.type == "Integer":
                got = slave.slave.getInteger([var.valueReference])[0]
                assert got == int(var.start), var.name
            elif var.type == "Boolean":
                got = slave.slave.getBoolean([var.valueReference])[0]
                assert bool(got) == (var.start in ("true", True)), var.name
            else:
                got = slave.slave.getReal([var.valueReference])[0]
                start = float(var.start.replace("INF", "inf"))
                assert got == start or (math.isinf(got) and got == start), var.name
        assert slave.slave.getInteger([slave.vr["ref_kind"]])[0] == REF_KINDS["sine"]
        r_used = [slave.step(0.0) and slave.slave.getReal([slave.vr["r_used"]])[0]
                  for _ in range(200)]
    finally:
        slave.close()
    expected = Sine().samples(np.arange(200) * T_S)
    assert np.max(np.abs(np.array(r_used) - expected)) <= 1e-12


GLOBAL_LOAD_SCRIPT = r"""
import ctypes, sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
plant_dir, controller_fmu = sys.argv[1], sys.argv[2]
# a master that loads one FMU's library with RTLD_GLOBAL (as C++ masters may) ...
ctypes.CDLL(plant_dir + "/binaries/linux64/pzt_stage.so", mode=ctypes.RTLD_GLOBAL)
md = read_model_description(controller_fmu)
s = FMU2Slave(guid=md.guid, unzipDirectory=extract(controller_fmu),
              modelIdentifier="pzt_controller", instanceName="c")
s.instantiate(); s.setupExperiment(startTime=0.0)
s.enterInitializationMode(); s.exitInitializationMode()
s.doStep(0.0, 1e-3)
try:
    s.doStep(1e-3, 1.5e-3)  # ... must still reach the controller's own doStep, which refuses it
except Exception:
    print("refused")
else:
    print("accepted")
"""


@pytest.mark.slow
def test_fmus_do_not_call_into_each_other_when_one_is_loaded_globally(tmp_path, controller_fmu):
    """Both FMUs define doStep, logError, ...; only the fmi2* entry points may be exported, and
    the library's own calls must bind to its own code (-fvisibility=hidden, -Bsymbolic)."""
    import subprocess
    import sys

    from fmpy import extract

    from cosim.fmu.build import build_plant_fmu

    plant_dir = extract(str(build_plant_fmu(tmp_path / "plant")), str(tmp_path / "plant_x"))
    for so in (tmp_path / "plant_x" / "binaries" / "linux64" / "pzt_stage.so",):
        exported = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True,
                                  text=True, check=True).stdout.split()
        names = [word for word in exported[2::3]]
        assert names and all(name.startswith("fmi2") for name in names), names
    done = subprocess.run([sys.executable, "-c", GLOBAL_LOAD_SCRIPT, plant_dir,
                           str(controller_fmu)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "refused", done.stdout


def test_the_boolean_switches_go_through_the_fmi2_boolean_calls(controller_fmu):
    """estimation and delay_compensation are FMI 2 Booleans: set and read with fmi2SetBoolean /
    fmi2GetBoolean before initialization ends, refused as Integers and once running."""
    from fmpy.fmi1 import FMICallException

    slave = ControllerSlave(controller_fmu)
    try:
        s, vr = slave.slave, slave.vr
        assert list(s.getBoolean([vr["estimation"], vr["delay_compensation"]])) == [False, False]
        with pytest.raises(FMICallException):
            s.getInteger([vr["estimation"]])
        with pytest.raises(FMICallException):  # a fixed parameter once initialised
            s.setBoolean([vr["delay_compensation"]], [True])
    finally:
        slave.close()
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(controller_fmu))
    unzipped = extract(str(controller_fmu))
    s = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier="pzt_controller",
                  instanceName="c")
    s.instantiate()
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.setBoolean([vr["estimation"], vr["delay_compensation"]], [True, True])
    s.exitInitializationMode()
    assert list(s.getBoolean([vr["estimation"], vr["delay_compensation"]])) == [True, True]
    s.terminate()
    s.freeInstance()


@pytest.mark.parametrize("integers,reals,message", [
    ({"precompensator": 3}, {}, "precompensator: expected 0"),
    ({"precompensator": 1}, {"precompensator_frequency": 600.0}, "Nyquist"),
    ({"precompensator": 1, "precompensator_delay_samples": 2}, {}, "delay_samples"),
    ({"precompensator": 1}, {"precompensator_pole": 0.0}, "precompensator_pole")])
def test_the_controller_fmu_refuses_a_wrong_precompensator(controller_fmu, integers, reals,
                                                           message):
    """Cpre's parameters are checked when initialization ends, naming the parameter."""
    from fmpy.fmi1 import FMICallException

    messages = []
    with pytest.raises(FMICallException):
        ControllerSlave(controller_fmu, integers=integers, reals=reals, log=messages.append)
    assert any(message in m for m in messages), messages


@pytest.mark.parametrize("coefficient,value", [("G0.b1", -148.9), ("G0.b0", 0.0),
                                               ("G0.b0", -3.2e5)])
def test_the_controller_fmu_refuses_a_predictor_model_of_no_positive_gain_or_zero(
        controller_fmu, coefficient, value):
    """A G0 with b1 <= 0 or b0 <= 0 is refused when initialization ends, as a plants file's
    model is: it was accepted (only b1 != 0 was checked), and with estimation on the Kalman
    filter and the physical guard took its logarithm, so every estimate was NaN and refused
    and the run went on as C.S. with no word; the shipped G0 still initializes."""
    from fmpy.fmi1 import FMICallException

    kalman = {"integers": {"estimator": 1, "guard": 1}, "booleans": {"estimation": True}}
    messages = []
    with pytest.raises(FMICallException):
        ControllerSlave(controller_fmu, reals={coefficient: value}, log=messages.append, **kalman)
    assert any("G0.* = (" in m and "expected finite b1 > 0, b0 > 0" in m for m in messages), \
        messages
    ControllerSlave(controller_fmu, **kalman).close()


KALMAN_ON = {"integers": {"estimator": 1, "guard": 1}, "booleans": {"estimation": True}}


@pytest.mark.parametrize("reals,message", [
    ({"kalman.prior_std_log": 0.0, "kalman.walk_std_log_per_sqrt_s": 0.0},
     "kalman.prior_std_log = 0, kalman.walk_std_log_per_sqrt_s = 0 /sqrt(s): the filter's first "
     "covariance P0 + Q is singular to working precision (condition number inf"),
    ({"kalman.prior_std_log": 1e-9, "kalman.walk_std_log_per_sqrt_s": 0.0},
     "kalman.prior_std_log = 1e-09, kalman.walk_std_log_per_sqrt_s = 0 /sqrt(s): the filter's "
     "first covariance P0 + Q is singular to working precision (condition number 1.8e+17"),
    ({"kalman.prior_std_log": 0.0, "kalman.walk_std_log_per_sqrt_s": 0.0,
      "kalman.gain_std_log": 0.0, "kalman.pole_std_log": 0.0},
     "kalman.prior_std_log = 0, kalman.walk_std_log_per_sqrt_s = 0 /sqrt(s): the filter's first "
     "covariance P0 + Q is singular to working precision (condition number inf"),
    ({"kalman.equation_error_std_um": 0.0, "kalman.noise_std_um": 0.0},
     "kalman.equation_error_std_um = 0 um with kalman.noise_std_um = 0 um: the per-row "
     "equation-error variance s2"),
    ({"kalman.lowpass_rad_s": 0.0}, "kalman.lowpass_rad_s = 0 rad/s: expected > 0"),
    ({"kalman.gain_std_log": -0.3}, "kalman.gain_std_log = -0.3: expected >= 0"),
    ({"kalman.noise_std_um": -1e-3}, "kalman.noise_std_um = -0.001 um: expected >= 0"),
    ({"kalman.envelope_factor": 1.0}, "kalman.envelope_factor = 1: expected > 1"),
])
def test_the_controller_fmu_refuses_a_kalman_tuning_the_filter_cannot_run(controller_fmu, reals,
                                                                          message):
    """A tuning of the Kalman filter it cannot run is refused when initialization ends, naming
    the parameters and their values: a prior and a walk std of 0 (or of 1e-9 and 0) leave P0 + Q,
    which every block inverts without pivoting, singular, and an equation-error and noise std of
    0 give s2 = 0, which divides every block's information; both were taken, the state went NaN,
    clipped to the envelope's lower corner (G0 / 2.5), and on square_me_cs off-nominal every
    estimate was refused (449 and 599 refused, 0 accepted) with no word.  A low-pass corner of
    0 passes no data (the estimate stayed G0); negative values were refused under one message
    for all of kalman.*."""
    log = _refused_initialization_log(controller_fmu, reals)
    assert any(message in m for m in log), log


NOMINAL_COEFFICIENTS = [DESIGN.nominal.b1, DESIGN.nominal.b0, DESIGN.nominal.a1, DESIGN.nominal.a0]


def _coefficients_after_one_step(controller_fmu, prefix: str, **slave_settings) -> list[float]:
    """``prefix.b1 .. .a0`` (``estimate`` or ``model``) after one step of a controller FMU
    instantiated with ``slave_settings`` (which initialization must take)."""
    slave = ControllerSlave(controller_fmu, **slave_settings)
    try:
        slave.step(0.0)
        return slave.slave.getReal([slave.vr[f"{prefix}.{c}"] for c in ("b1", "b0", "a1", "a0")])
    finally:
        slave.close()


def _refused_initialization_log(controller_fmu, reals) -> list[str]:
    """The FMU's log of an instantiation with ``reals`` that leaving initialization refuses
    (Kalman filter and physical guard on)."""
    from fmpy.fmi1 import FMICallException

    messages = []
    with pytest.raises(FMICallException):
        ControllerSlave(controller_fmu, reals=reals, log=messages.append, **KALMAN_ON)
    return messages


@pytest.mark.parametrize("reals", [
    {}, {"kalman.prior_std_log": 0.0}, {"kalman.walk_std_log_per_sqrt_s": 0.0},
    {"kalman.prior_std_log": 1e-6, "kalman.walk_std_log_per_sqrt_s": 0.0},
    {"kalman.gain_std_log": 0.0, "kalman.pole_std_log": 0.0},
    {"kalman.equation_error_std_um": 0.0, "kalman.noise_std_um": 2e-3},
    {"kalman.noise_std_um": 0.0}])
def test_the_controller_fmu_takes_a_kalman_tuning_with_zeros_the_filter_runs_with(
        controller_fmu, reals):
    """Each of prior, walk, gain, pole and noise std may be 0 on its own, and the equation error
    std with a noise: P0 + Q stays invertible and s2 > 0 (on square_me_cs off-nominal each ran,
    with 4 to 10 estimates accepted and a finite state)."""
    estimate = _coefficients_after_one_step(controller_fmu, "estimate", reals=reals, **KALMAN_ON)
    np.testing.assert_allclose(estimate, NOMINAL_COEFFICIENTS, rtol=1e-12)


@pytest.mark.parametrize("reals,message", [
    ({"guard.lowpass_rad_s": 0.0}, "guard.lowpass_rad_s = 0 rad/s: expected > 0 (a low-pass of "
     "corner 0 passes none of y and v to the recent-data window"),
    ({"guard.equation_error_std_um": 0.0, "guard.noise_std_um": 0.0},
     "guard.equation_error_std_um = 0 um with guard.noise_std_um = 0 um: the evidence floor "
     "window_rows x (equation_error_std_um^2 + 4 x the filtered noise's variance) is 0"),
    ({"guard.step_max_log": 0.0}, "guard.step_max_log = 0: expected > 0 (a trust region of 0"),
    ({"guard.step_max_log_b1": 0.0}, "guard.step_max_log_b1 = 0: expected > 0"),
    ({"guard.min_change_log": 0.1}, "guard.min_change_log = 0.1 with guard.step_max_log = 0.1, "
     "guard.step_max_log_b1 = 0.05: a change clipped to the trust region is at most 0.1"),
    ({"guard.envelope_factor": 1.001}, "guard.envelope_factor = 1.001 with guard.min_change_log "
     "= 0.002: an estimate inside the envelope differs from G0 by at most ln f = 0.0009995"),
    ({"guard.closed_loop_radius_max": 1.5}, "guard.closed_loop_radius_max = 1.5: expected 0 < "
     "radius <= 1 (a radius above 1 passes an adapted bank with closed-loop poles outside"),
    ({"guard.closed_loop_radius_max": 0.0}, "guard.closed_loop_radius_max = 0: expected 0 < "
     "radius <= 1"),
    ({"guard.closed_loop_radius_max": 0.97}, "guard.closed_loop_radius_max = 0.97: the "
     "published bank's closed-loop poles on G0 reach |z| = 0.975995 (guard.loop_delay_samples = "
     "1), so every estimate near G0 would be refused"),
    ({"guard.noise_std_um": -1e-3}, "guard.noise_std_um = -0.001 um: expected >= 0"),
    ({"guard.envelope_factor": 1.0}, "guard.envelope_factor = 1: expected > 1"),
])
def test_the_controller_fmu_refuses_a_guard_tuning_that_leaves_no_guard(controller_fmu, reals,
                                                                        message):
    """guard.* values that leave the physical guard no guard are refused when initialization
    ends, naming the parameters and their values; all were taken (negative values and an
    envelope of 1 under one message for all of guard.*).  Measured on square_me_cs through the
    FMU: a low-pass corner of 0, a trust-region step of 0, a min_change_log of the larger step
    and an envelope with ln f below min_change_log took no estimate, ever (0 accepted, 0 or 449
    refused); a radius of 0 or below the published bank's own on G0 (0.976 on the direct loop)
    refused all 320; above 1 the bank check passes a loop with poles outside the unit circle (G0
    with b1, a1 x0.41 and b0, a0 x2.44, inside the envelope: 1.015 with the bank adapted to it on
    the delayed loop); and an evidence floor of 0 (equation error and noise std 0) took 7 wrong
    models with G0 as the plant (a1 -5 %, a0 -6 %) where the default takes 1 (a0 -1.6 %)."""
    log = _refused_initialization_log(controller_fmu, reals)
    assert any(message in m for m in log), log


@pytest.mark.parametrize("reals", [
    {}, {"guard.min_change_log": 0.0}, {"guard.min_change_log": 0.05},
    {"guard.closed_loop_radius_max": 1.0}, {"guard.closed_loop_radius_max": 0.98},
    {"guard.step_max_log": 10.0, "guard.step_max_log_b1": 10.0},
    {"guard.envelope_factor": 1.003}, {"guard.envelope_factor": 1e6},
    {"guard.equation_error_std_um": 0.0, "guard.noise_std_um": 2e-3},
    {"guard.noise_std_um": 0.0}, {"guard.lowpass_rad_s": 1.0}, {"guard.window_rows": 1}])
def test_the_controller_fmu_takes_a_guard_tuning_that_leaves_a_guard(controller_fmu, reals):
    """Limits that leave a guard stay accepted (on square_me_cs off-nominal through the FMU each
    ran: min_change_log 0, 594 refused and the 5 updates of the default; window_rows 1, 11
    updates; steps of 10, 53 refused and 5 accepted; radius 1 and an envelope of 1e6, the
    default's 15 refused and 5 accepted)."""
    integers = {**KALMAN_ON["integers"], **{k: v for k, v in reals.items() if k.endswith("_rows")}}
    reals = {k: v for k, v in reals.items() if not k.endswith("_rows")}
    model = _coefficients_after_one_step(controller_fmu, "model", integers=integers, reals=reals,
                                         booleans=KALMAN_ON["booleans"])
    np.testing.assert_allclose(model, NOMINAL_COEFFICIENTS, rtol=1e-12)


def test_the_controller_fmu_checks_the_radius_against_g0_only_with_the_physical_guard_on(
        controller_fmu):
    """A radius below the published bank's own on G0 refuses every estimate of the physical
    guard, so it is refused only when that guard runs: without estimation it is taken."""
    ControllerSlave(controller_fmu, reals={"guard.closed_loop_radius_max": 0.5},
                    booleans={"estimation": False}).close()


@pytest.mark.parametrize("kind,reals,message", [
    ("sine", {"sine_frequency": 1e6}, "sine_frequency = 1e+06 Hz: expected 0 < f at most the "
     "Nyquist frequency, half the sample rate (500 Hz)"),
    ("sine", {"sine_frequency": 0.0}, "sine_frequency = 0 Hz: expected 0 < f"),
    ("sine", {"sine_frequency": float("nan")}, "value reference 53 = nan refused: expected a "
     "finite number"),  # refused as it is set
    ("square", {"square_period": 0.0015}, "square_period = 0.0015 s: expected at least two "
     "samples a period (>= 2 x sample_time = 0.002 s)"),
])
def test_the_controller_fmu_refuses_a_reference_its_samples_cannot_represent(
        controller_fmu, kind, reals, message):
    """The scenario's own checks, in the FMU: a sine above the Nyquist frequency or a square
    of less than two samples a period is refused when initialization ends, naming the
    parameter; at the limits (500 Hz, 2 ms) it runs."""
    from fmpy.fmi1 import FMICallException

    messages = []
    with pytest.raises(FMICallException):
        ControllerSlave(controller_fmu, integers={"ref_kind": REF_KINDS[kind]}, reals=reals,
                        log=messages.append)
    assert any(message in m for m in messages), messages
    limit = {"sine_frequency": 500.0} if kind == "sine" else {"square_period": 0.002}
    ControllerSlave(controller_fmu, integers={"ref_kind": REF_KINDS[kind]}, reals=limit).close()


@pytest.mark.parametrize("kind,reals,message", [
    ("square", {"square_low": 10.0, "square_high": 0.0},
     "square_high = 0 um: expected above square_low = 10 um"),
    ("square", {"square_low": 5.0, "square_high": 5.0}, "square_high = 5 um: expected above"),
    ("ramp", {"ramp_initial": 0.0, "ramp_slope": 20.0, "ramp_final": -5.0},
     "ramp_final = -5 um is never reached by a ramp from ramp_initial = 0 um at ramp_slope = "
     "20 um/s"),
    ("ramp", {"ramp_slope": 0.0, "ramp_final": 5.0}, "ramp_final = 5 um is never reached"),
])
def test_the_controller_fmu_refuses_reference_levels_a_scenario_refuses(controller_fmu, kind,
                                                                          reals, message):
    """A square whose high level is not above its low one, or a ramp that never reaches its
    final level, is refused when initialization ends, as the scenario refuses it: the FMU ran
    them, the ramp publishing its final level from t = 0 (r_used -5 um throughout) and the
    square its levels swapped.  A ramp's final level in the slope's direction, or none (INF,
    -INF), still runs."""
    from fmpy.fmi1 import FMICallException

    messages = []
    with pytest.raises(FMICallException):
        ControllerSlave(controller_fmu, integers={"ref_kind": REF_KINDS[kind]}, reals=reals,
                        log=messages.append)
    assert any(message in m for m in messages), messages
    for final_um in (5.0, math.inf, -math.inf):
        ControllerSlave(controller_fmu, integers={"ref_kind": REF_KINDS["ramp"]},
                        reals={"ramp_slope": 20.0, "ramp_final": final_um}).close()


@pytest.mark.parametrize("delay_samples", [1, 0])
def test_the_controller_fmu_filters_an_input_reference_when_cpre_is_set(controller_fmu,
                                                                        delay_samples):
    """On the default FMU (reference from the input r), precompensator = 1 filters r with the
    fast PI's Cpre designed on G0 (2 Hz, a = 1e4 rad/s, sampled; for a master that applies v a
    step late by default, as the estimator's voltage): a unit step of r gives n0 at the first
    sample and Cpre's DC gain k b / a once settled (Tustin keeps it), while r_used stays r."""
    from cosim.design.precompensator import design_precompensator
    from cosim.loop.controllers import tustin_prewarped

    design = default_design()
    assert design.precompensator_delay_samples == 1
    k, b = design_precompensator(design.nominal, design.kp[0], design.ki[0], 2.0, 1e4,
                                 design="sampled", sample_time_s=T_S,
                                 delay_samples=delay_samples)
    n0, _, _ = tustin_prewarped(k, b, 1e4, 2 * np.pi * 2.0, T_S)
    slave = ControllerSlave(controller_fmu, integers={
        "precompensator": 1, "precompensator_delay_samples": delay_samples})
    try:
        filtered = []
        for _ in range(400):
            slave.step(0.0, r_um=1.0)
            filtered.append(slave.slave.getReal([slave.vr["r_filtered"]])[0])
        used = slave.slave.getReal([slave.vr["r_used"]])[0]
    finally:
        slave.close()
    assert used == 1.0
    assert filtered[0] == pytest.approx(n0, rel=1e-9) and abs(n0 - 1.0) > 0.1
    assert filtered[-1] == pytest.approx(k * b / 1e4, rel=1e-9)


def test_export_controller_fmu_cli_builds_fmi3_with_compensation_and_says_so(tmp_path, capsys):
    from fmpy import read_model_description

    assert main(["export", "controller-fmu", "--out", str(tmp_path), "--fmi-version", "3",
                 "--delay-compensation", "--scenario", str(SCENARIOS_DIR / "sine2_cs.toml")]) == 0
    printed = capsys.readouterr().out
    assert "FMI 3.0 co-simulation" in printed and "coupling: delay_compensation = true" in printed
    md = read_model_description(str(tmp_path / "pzt_controller.fmu"))
    starts = {v.name: v.start for v in md.modelVariables}
    assert md.fmiVersion == "3.0" and starts["delay_compensation"] in ("true", True)


@pytest.mark.parametrize("words, name", [
    (["export", "fmu"], "pzt_stage.fmu"),
    (["export", "controller-fmu"], "pzt_controller.fmu"),
    (["export", "ssp", str(SCENARIOS_DIR / "square_cs.toml")], "square_cs.ssp"),
])
def test_an_export_never_replaces_a_users_file(words, name, tmp_path, capsys, monkeypatch):
    """Refused before anything is compiled: the user's file and the folder stay as they were."""
    import cosim.fmu.build

    def no_compile(*args, **kwargs):
        raise AssertionError("a compile started before the user's file was refused")

    monkeypatch.setattr(cosim.fmu.build, "compile_binary", no_compile)
    mine = tmp_path / name
    mine.write_text("mine")
    (tmp_path / "notes.txt").write_text("the user's")
    assert main([*words, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"{mine}: exists and is not listed in its folder's cosim-manifest.json" in err
    assert mine.read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, "notes.txt"])


def test_an_export_replaces_its_own_file_but_not_once_it_was_changed(tmp_path, capsys):
    from cosim.files import MANIFEST_NAME

    assert main(["export", "fmu", "--out", str(tmp_path)]) == 0
    assert main(["export", "fmu", "--out", str(tmp_path)]) == 0  # its own: replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == [MANIFEST_NAME, "pzt_stage.fmu"]
    with open(tmp_path / "pzt_stage.fmu", "ab") as handle:
        handle.write(b"edited")
    capsys.readouterr()
    assert main(["export", "fmu", "--out", str(tmp_path)]) == 2
    assert "pzt_stage.fmu: changed since cosim wrote it" in capsys.readouterr().err


def _controller_folders() -> set[str]:
    """This process's controller FMU extraction folders in the system temp folder."""
    import os
    import tempfile
    from pathlib import Path

    pattern = f"pzt_controller-{os.getpid()}-*"
    return {p.name for p in Path(tempfile.gettempdir()).glob(pattern)}


def test_a_run_whose_plant_cannot_start_frees_the_controller_fmu(monkeypatch):
    """The controller FMU is made before the plant: a plant that fails to start (a bad FMU,
    say) must not leave the controller's instance and extracted files behind."""
    from cosim.loop import runner

    def failing_plant(*args, **kwargs):
        raise UserError("plant: this FMU does not start")

    monkeypatch.setattr(runner, "make_plant", failing_plant)
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"),
                              {"duration_s": 0.1})
    before = _controller_folders()
    with pytest.raises(UserError, match="does not start"):
        runner.simulate(scenario, controller_kind="fmu")
    assert _controller_folders() == before


def test_a_controller_fmu_failing_at_initialization_is_freed(monkeypatch):
    """An instance made and then refused (here at exitInitializationMode) is freed and its
    extracted files removed; a working controller's close() may be called twice."""
    from fmpy.fmi2 import FMU2Slave

    from cosim.interop.fmu_controller import make_fmu_controller

    freed = []
    real_free = FMU2Slave.freeInstance

    def refuse(self):
        raise RuntimeError("fmi2ExitInitializationMode failed with status 3 (error)")

    def free(self):
        freed.append(self)
        real_free(self)

    monkeypatch.setattr(FMU2Slave, "exitInitializationMode", refuse)
    monkeypatch.setattr(FMU2Slave, "freeInstance", free)
    scenario = load_scenario(SCENARIOS_DIR / "square_cs.toml")
    before = _controller_folders()
    with pytest.raises(RuntimeError, match="ExitInitializationMode"):
        make_fmu_controller(scenario, 2, [1.0, 1.0, 1.0], [1.0, 1.0, 1.0])
    assert len(freed) == 1
    assert _controller_folders() == before
    monkeypatch.undo()
    controller = make_fmu_controller(scenario, 2, [1.0, 1.0, 1.0], [1.0, 1.0, 1.0])
    assert _controller_folders() != before
    controller.close()
    controller.close()  # nothing left to free: no error
    assert _controller_folders() == before


def test_the_controller_fmus_outputs_are_calculated_and_the_coefficients_carry_units():
    """Outputs declared with a start value (initial = "exact") may be set by an importer
    before initialization, which the FMU does not take: every output is calculated, with no
    start; the model coefficients and the gain k have their units."""
    from cosim.interop.controller_fmu import controller_variables, default_design

    variables = {v.name: v for v in controller_variables(default_design())}
    outputs = [v for v in variables.values() if v.causality == "output"]
    assert outputs and all(v.initial == "calculated" and v.start is None for v in outputs)
    for prefix in ("estimate.", "model.", "G0."):
        assert tuple(variables[f"{prefix}{c}"].unit for c in ("b1", "b0", "a1", "a0")) == (
            "um/(V.s)", "um/(V.s2)", "1/s", "1/s2")
    assert variables["k"].unit == variables["estimate.k"].unit == "um/(V.s)"
    assert {variables[f"estimate.{n}"].unit for n in ("p1", "p2", "z")} == {"rad/s"}


def test_the_c_kalman_filter_keeps_g0_on_a_stage_at_rest(tmp_path):
    """The controller FMU's filter on 2 nm of sensor noise and no voltage (estimator_v_source =
    2, v_applied = 0) for 1 s: every block fails the excitation test and the raw estimate stays
    G0's, as the ONNX file's does (tests/test_kalman_rest.py)."""
    import dataclasses

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"), OFF_NOMINAL)
    design = dataclasses.replace(design_from_scenario(scenario), estimator_v_source=2)
    assert design.estimator == "kalman" and design.estimation_noise_std_um == 2e-3
    slave = ControllerSlave(build_controller_fmu(tmp_path, design))
    vr = slave.vr
    raw_vr = [vr[f"estimate.{c}"] for c in ("b1", "b0", "a1", "a0")]
    noise = 2e-3 * np.random.default_rng(5).standard_normal(1000)
    try:
        for y in noise:
            slave.slave.setReal([vr["y"], vr["v_applied"]], [float(y), 0.0])
            slave.slave.doStep(slave.time_s, T_S)
            slave.time_s += T_S
        raw = slave.slave.getReal(raw_vr)
    finally:
        slave.close()
    nominal = [DESIGN.nominal.b1, DESIGN.nominal.b0, DESIGN.nominal.a1, DESIGN.nominal.a0]
    np.testing.assert_allclose(raw, nominal, rtol=1e-12)
