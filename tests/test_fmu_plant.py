"""Co-simulation tests of the plant FMU: fmpy validation, fmpy CS and ME against the exact
discrete response, libcosim as a second master, parity with the in-process LtiPlant, FMU state
get/set/serialise, seeded noise and refused input.  The FMU is built once per session."""

import dataclasses
import hashlib
import math
import os

import control
import numpy as np
import pytest

from cosim.files import SCRATCH_MARKER_NAME
from cosim.plant.interface import PlantConfig
from cosim.fmu.build import build_plant_fmu, validate_fmu
from cosim.fmu.plant import FmuPlant
from cosim.plant.lti import LtiPlant
from cosim.plant.data import load_plant_set

H_S = 1e-3
PLANTS = load_plant_set().identified
NOISY_REDRAW = PlantConfig(plants=PLANTS, switch_period_s=0.05, switch_seed=11,
                           noise_std_um=0.01, noise_seed=4)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def fmu(tmp_path_factory):
    return build_plant_fmu(tmp_path_factory.mktemp("fmu"))


def _swept_sine(n):
    t = np.arange(n) * H_S
    return 2.0 * np.sin(2 * np.pi * (1.0 + 100.0 * t) * t) + 1.0


def _run(plant, v_volt):
    out = []
    for v in v_volt:
        s = plant.read()
        out.append((s.y_um, s.y_true_um, s.active_index))
        plant.step(v, H_S)
    return np.array(out)


def _rel_err(a, b):
    return np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b))


def test_fmpy_validation_finds_nothing(fmu):
    validate_fmu(fmu)  # raises on any problem
    import zipfile

    names = zipfile.ZipFile(fmu).namelist()
    for required in ("modelDescription.xml", "binaries/linux64/pzt_stage.so",
                     "sources/buildDescription.xml", "sources/model.c",
                     "sources/fmi2Functions.c", "sources/config.h"):
        assert required in names


@pytest.mark.parametrize("index", range(1, 11))
def test_cs_step_and_swept_sine_equal_exact_zoh_response(fmu, index):
    g_d = control.c2d(PLANTS[index - 1].tf(), H_S, "zoh")
    n = 500
    t = np.arange(n) * H_S
    with FmuPlant(PlantConfig(plants=PLANTS, active_index=index), fmu) as plant:
        got = _run(plant, np.concatenate([np.ones(n), _swept_sine(n)]))
    _, y_step = control.forced_response(g_d, T=t, U=np.ones(n))
    assert _rel_err(got[:n, 1], y_step) < 1e-9
    # the sine starts from the step's final state: simulate the whole input as the reference
    _, y_all = control.forced_response(g_d, T=np.arange(2 * n) * H_S,
                                       U=np.concatenate([np.ones(n), _swept_sine(n)]))
    assert _rel_err(got[:, 1], y_all) < 1e-9
    assert set(got[:, 2]) == {index}


def test_fmpy_simulate_fmu_cs_with_output_interval(fmu):
    import fmpy

    result = fmpy.simulate_fmu(str(fmu), stop_time=0.3, step_size=H_S, output_interval=H_S,
                               start_values={"v": 1.0, "active_index": 2}, output=["y_true"])
    g_d = control.c2d(PLANTS[1].tf(), H_S, "zoh")
    _, y_ref = control.forced_response(g_d, T=result["time"], U=np.ones(len(result)))
    assert _rel_err(result["y_true"], y_ref) < 1e-9


@pytest.mark.parametrize("redraw_state", ["physical", "canonical"])
def test_model_exchange_cvode_matches_exact_response(fmu, redraw_state):
    """ME with CVode across redraws against the in-process plant (itself held to an independent
    reference of each redraw rule in tests/test_plant_sim.py); the two rules differ here."""
    import fmpy

    period = 0.1
    code = {"physical": 1, "canonical": 0}[redraw_state]
    result = fmpy.simulate_fmu(
        str(fmu), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
        stop_time=0.5, output_interval=H_S,
        start_values={"v": 1.0, "switch_period": period, "switch_seed": 3, "redraw_state": code},
        output=["y_true", "plant_index"],
    )
    # fmpy records event times twice; keep the last row of each time
    times, last = np.unique(result["time"][::-1], return_index=True)
    rows = result[::-1][last]
    refs = {}
    for state in ("physical", "canonical"):
        with LtiPlant(PlantConfig(plants=PLANTS, switch_period_s=period, switch_seed=3,
                                  redraw_state=state)) as ref:
            refs[state] = _run(ref, np.ones(len(times)))
    ref_rows = refs[redraw_state]
    assert np.allclose(times, np.arange(len(times)) * H_S, atol=1e-12)
    assert np.array_equal(rows["plant_index"], ref_rows[:, 2])
    assert len(set(ref_rows[:, 2])) > 1
    assert _rel_err(rows["y_true"], ref_rows[:, 1]) < 1e-6
    assert _rel_err(refs["physical"][:, 1], refs["canonical"][:, 1]) > 1e-4


@pytest.mark.parametrize("redraw_state", ["physical", "canonical"])
def test_fmu_plant_equals_lti_plant_over_a_noisy_random_redraw_run(fmu, redraw_state):
    v = np.random.default_rng(1).normal(0.0, 1.0, 2000)
    config = dataclasses.replace(NOISY_REDRAW, redraw_state=redraw_state)
    with FmuPlant(config, fmu) as fmu_plant, LtiPlant(config) as lti:
        a, b = _run(fmu_plant, v), _run(lti, v)
    assert np.array_equal(a[:, 2], b[:, 2])
    assert len(set(a[:, 2])) > 3
    assert _rel_err(a[:, 1], b[:, 1]) < 1e-9
    assert np.max(np.abs(a[:, 0] - b[:, 0])) < 1e-9 * np.max(np.abs(b[:, 1]))
    assert np.std(a[:, 0] - a[:, 1]) == pytest.approx(0.01, rel=0.1)


def test_noise_reproducible_from_seed_and_seeds_differ(fmu):
    def noise(seed):
        cfg = PlantConfig(plants=PLANTS, noise_std_um=0.01, noise_seed=seed)
        with FmuPlant(cfg, fmu) as plant:
            got = _run(plant, np.ones(300))
        return got[:, 0] - got[:, 1]

    a, b, c = noise(7), noise(7), noise(8)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_fmu_state_get_set_and_serialize_reproduce_the_continuation(fmu):
    v = np.random.default_rng(2).normal(0.0, 1.0, 400)
    with FmuPlant(NOISY_REDRAW, fmu) as plant:
        _run(plant, v[:200])
        state = plant.get_fmu_state()
        blob = plant.serialize_fmu_state(state)
        t_saved = plant.time_s
        first = _run(plant, v[200:])
        assert plant.time_s > t_saved
        plant.set_fmu_state(state)
        assert plant.time_s == t_saved
        again = _run(plant, v[200:])
        restored = plant.deserialize_fmu_state(blob)
        plant.set_fmu_state(restored)
        assert plant.time_s == t_saved
        third = _run(plant, v[200:])
        plant.free_fmu_state(state)
        plant.free_fmu_state(restored)
        with pytest.raises(ValueError, match="not a state of this FMU build"):
            plant.deserialize_fmu_state(b"\0" * len(blob))
    assert np.array_equal(first, again)
    assert np.array_equal(first, third)
    with pytest.raises(ValueError, match="after close"):
        plant.get_fmu_state()


def test_fmu_plant_refuses_a_missing_or_foreign_file_through_the_gate(fmu, tmp_path):
    from cosim.errors import UserError

    with pytest.raises(UserError, match="no such FMU file"):
        FmuPlant(PlantConfig(plants=PLANTS), tmp_path / "missing.fmu")
    (tmp_path / "plain.fmu").write_bytes(b"not a zip\n" * 8)
    with pytest.raises(UserError, match="not a readable ZIP archive"):
        FmuPlant(PlantConfig(plants=PLANTS), tmp_path / "plain.fmu")


@pytest.mark.parametrize("v, dt, fragment", [
    (math.nan, H_S, "input v = nan"),
    (math.inf, H_S, "input v = inf"),
    (1.0, 0.0, "step size 0"),
    (1.0, -H_S, "step size -0.001"),
])
def test_bad_input_is_refused_with_a_log_message(fmu, v, dt, fragment):
    with FmuPlant(PlantConfig(plants=PLANTS), fmu) as plant:
        plant.step(1.0, H_S)
        before = plant.read()
        with pytest.raises(ValueError, match=fragment):
            plant.step(v, dt)
        assert plant.read() == before
        assert math.isfinite(plant.read().y_um)


def _raw_slave(fmu, tmp_path):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    md = read_model_description(str(fmu))
    unzip = extract(str(fmu), str(tmp_path / "x"))
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzip, modelIdentifier="pzt_stage")
    return slave, {v.name: v.valueReference for v in md.modelVariables}


@pytest.mark.parametrize("ints, reals, fragment", [
    ({"active_index": 11}, {}, "active_index = 11 is out of range"),
    ({"active_index": 0}, {}, "active_index = 0 is out of range"),
    ({}, {"v_min": 2.0, "v_max": 1.0}, "expected v_min <= v_max"),
    # unbounded, 2^31 - 1 RK4 sub-steps ran at each change of v: tens of seconds a step
    ({"bw_substeps": 2**31 - 1}, {}, "bw_substeps = 2147483647 is out of range: expected 1..65536"),
    ({"bw_substeps": 65537}, {}, "bw_substeps = 65537 is out of range: expected 1..65536"),
    ({"bw_substeps": 0}, {}, "bw_substeps = 0 is out of range: expected 1..65536"),
    # taken, 1e-12 s was a time event every 1e-12 s in model exchange (years a simulated second)
    ({}, {"switch_period": 1e-12}, "switch_period = 1e-12 s: expected 0 (no redraw) or a period "
     ">= 1e-06 s"),
    ({}, {"switch_period": 9.99e-7}, "switch_period = 9.99e-07 s: expected 0"),
    # taken, 1.7e308 um gave y = inf (a sensor noise std in pm or nm given as um: a millimetre)
    ({}, {"noise_std": 1.7e308}, "noise_std = 1.7e+308 um: expected at most 1000 um"),
    ({}, {"noise_std": 1000.5}, "noise_std = 1000.5 um: expected at most 1000 um"),
])
def test_bad_parameters_are_refused_at_exit_initialization(fmu, tmp_path, ints, reals, fragment):
    from fmpy.fmi1 import FMICallException

    cfg_messages = []
    slave, vr = _raw_slave(fmu, tmp_path)
    plant = FmuPlant.__new__(FmuPlant)
    plant._messages = cfg_messages
    slave.instantiate(callbacks=plant._callbacks())
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    if ints:
        slave.setInteger([vr[k] for k in ints], list(ints.values()))
    if reals:
        slave.setReal([vr[k] for k in reals], list(reals.values()))
    with pytest.raises(FMICallException):
        slave.exitInitializationMode()
    assert any(fragment in m for m in cfg_messages)
    slave.freeInstance()


@pytest.mark.parametrize("fmi_type", ["ModelExchange", "CoSimulation"])
def test_a_redraw_period_below_the_shortest_is_refused_and_the_shortest_runs(fmu, fmi_type,
                                                                              capsys):
    """A switch_period of 1e-12 s is refused when initialization ends, with the bound in the
    message, under fmpy's model exchange and co-simulation: taken, model exchange had a time
    event every 1e-12 s (fmpy's simulate_fmu 0.15 ms an event or more: years a simulated second;
    10 ns of it took 3 s here), co-simulation refused each step of 1 ms (beyond 100,000
    redraws).  The
    bound itself, cosim.plant.lti.MIN_SWITCH_PERIOD_S = 1 us (the model description says it),
    runs: 2 ms in model exchange, 2,000 redraws."""
    from fmpy import read_model_description, simulate_fmu
    from fmpy.fmi1 import FMICallException

    from cosim.plant.lti import MIN_SWITCH_PERIOD_S

    description = {v.name: v.description for v in read_model_description(str(fmu)).modelVariables}
    assert f">= {MIN_SWITCH_PERIOD_S:g} s" in description["switch_period"]
    run = dict(fmi_type=fmi_type, output=["plant_index"], start_values={"v": 1.0,
               "switch_seed": 3}, output_interval=H_S)
    if fmi_type == "CoSimulation":
        run["step_size"] = H_S
    with pytest.raises(FMICallException, match="ExitInitializationMode"):
        simulate_fmu(str(fmu), stop_time=1e-8, **{**run, "start_values": {
            **run["start_values"], "switch_period": 1e-12}})
    assert "switch_period = 1e-12 s: expected 0 (no redraw) or a period >= 1e-06 s" in \
        capsys.readouterr().out
    res = simulate_fmu(str(fmu), stop_time=2 * H_S, **{**run, "start_values": {
        **run["start_values"], "switch_period": MIN_SWITCH_PERIOD_S}})
    assert res["time"][-1] == pytest.approx(2 * H_S) and len(set(res["plant_index"])) > 1


def test_bw_substeps_at_its_bound_is_taken(fmu):
    """65536 sub-steps, the documented bound, initialise and step (the refusal is above it)."""
    from fmpy import simulate_fmu

    res = simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=5 * H_S,
                       output_interval=H_S, output=["y_true"],
                       start_values={"bw_substeps": 65536, "bw_alpha": 0.2, "v": 1.0})
    assert len(res) == 6 and res["y_true"][-1] > 0.0


def test_the_largest_sensor_noise_is_taken_in_the_fmu_and_in_process_alike(fmu):
    """noise_std = 1000 um, the documented bound, initialises and steps in the FMU as in the
    in-process plant (the refusal is above it)."""
    from fmpy import simulate_fmu

    from cosim.plant.lti import MAX_NOISE_STD_UM

    res = simulate_fmu(str(fmu), fmi_type="CoSimulation", stop_time=5 * H_S, output_interval=H_S,
                       output=["y"], start_values={"noise_std": MAX_NOISE_STD_UM,
                                                   "noise_seed": 2})
    plant = LtiPlant(PlantConfig(plants=tuple(load_plant_set().identified),
                                 noise_std_um=MAX_NOISE_STD_UM, noise_seed=2))
    y_um = []
    for _ in range(6):
        y_um.append(plant.read().y_um)
        plant.step(0.0, H_S)
    assert np.all(np.abs(res["y"]) > 1.0)  # noise of a millimetre's std, taken
    np.testing.assert_allclose(res["y"], y_um, rtol=1e-12)


def test_call_out_of_sequence_is_refused_and_logged(fmu, tmp_path):
    from fmpy.fmi1 import FMICallException

    messages = []
    slave, vr = _raw_slave(fmu, tmp_path)
    plant = FmuPlant.__new__(FmuPlant)
    plant._messages = messages
    slave.instantiate(callbacks=plant._callbacks())
    with pytest.raises(FMICallException):
        slave.doStep(0.0, H_S)  # before initialisation
    assert any("fmi2DoStep: illegal call sequence" in m for m in messages)
    slave.setupExperiment(startTime=0.0)
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    with pytest.raises(FMICallException):
        slave.setInteger([vr["active_index"]], [2])  # fixed parameter after initialisation
    assert any("is not an input: it can be set only before" in m for m in messages)
    slave.doStep(0.0, H_S)
    slave.terminate()
    with pytest.raises(FMICallException):
        slave.doStep(H_S, H_S)  # after terminate
    slave.freeInstance()


def test_libcosim_steps_the_same_fmu_to_the_same_y_as_fmpy(fmu):
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    assert os.path.isfile(fmu)  # a bad path makes add_local_slave segfault
    log_output_level(CosimLogLevel.WARNING)
    step_ns = 1_000_000
    execution = CosimExecution.from_step_size(step_size=step_ns)
    slave = CosimLocalSlave(fmu_path=str(fmu), instance_name="plant")
    index = execution.add_local_slave(local_slave=slave)
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer=observer)
    manipulator = CosimManipulator.create_override()
    execution.add_manipulator(manipulator=manipulator)
    from cosim.fmu.build import VARIABLES

    vr = {v.name: v.vr for v in VARIABLES}
    execution.real_initial_value(index, vr["switch_period"], 0.05)
    execution.integer_initial_value(index, vr["switch_seed"], 11)
    execution.real_initial_value(index, vr["noise_std"], 0.01)
    execution.integer_initial_value(index, vr["noise_seed"], 4)
    v = _swept_sine(600)
    y_cosim = []
    for k, vk in enumerate(v):
        manipulator.slave_real_values(index, [vr["v"]], [float(vk)])
        assert execution.step()
        y_cosim.append(observer.last_real_values(index, [vr["y"]])[0])
    with FmuPlant(NOISY_REDRAW, fmu) as plant:
        y_fmpy = []
        for vk in v:
            plant.step(vk, H_S)
            y_fmpy.append(plant.read().y_um)
    assert _rel_err(y_cosim, np.array(y_fmpy)) < 1e-12
    del execution, slave, observer, manipulator


LOGGER_LIFETIME_SCRIPT = r"""
import gc, math, sys
from fmpy import extract, read_model_description
from fmpy.fmi2 import FMU2Slave
from cosim.plant.interface import PlantConfig
from cosim.fmu.plant import FmuPlant
from cosim.plant.data import load_plant_set

fmu = sys.argv[1]
plant = FmuPlant(PlantConfig(plants=load_plant_set().identified), fmu_path=fmu)
try:
    plant.step(math.nan, 1e-3)
except ValueError as exc:
    print("plant message:", exc)
plant.close()
del plant
gc.collect()
# another FMU instance with fmpy's default callbacks logs after the plant is gone
md = read_model_description(fmu)
s = FMU2Slave(guid=md.guid, unzipDirectory=extract(fmu), modelIdentifier="pzt_stage",
              instanceName="other")
s.instantiate(); s.setupExperiment(startTime=0.0)
s.enterInitializationMode(); s.exitInitializationMode()
v_ref = next(v.valueReference for v in md.modelVariables if v.name == "v")
try:
    s.setReal([v_ref], [math.inf])  # refused, logged through fmpy's default (proxy) logger
except Exception:
    print("other refused")
"""


@pytest.mark.slow
def test_a_closed_plant_leaves_fmpy_logging_intact(fmu):
    """FmuPlant keeps its logger to itself: no process-wide logger that dangles once it is gone
    (fmpy's addLoggerProxy holds one logger for the whole process)."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-c", LOGGER_LIFETIME_SCRIPT, str(fmu)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    lines = done.stdout.splitlines()
    assert any(line.startswith("plant message:") and "input v = nan refused" in line
               for line in lines), lines
    assert any(line.startswith("[ERROR]") and "inf" in line for line in lines), lines
    assert lines[-1] == "other refused", lines


@pytest.mark.parametrize("fmi_type", ["CoSimulation", "ModelExchange"])
def test_the_states_start_values_set_before_initialization_are_the_initial_state(fmu, fmi_type):
    """y_true and x2 are declared initial = "exact" with start 0: an importer may set them
    before initialization, and the free response (v = 0) then starts there:
    x(t) = exp(A t) x0 in the observer canonical form of the active plant (G2)."""
    import fmpy
    import scipy.linalg

    x0 = np.array([5.0, -300.0])
    result = fmpy.simulate_fmu(
        str(fmu), fmi_type=fmi_type, solver="CVode", relative_tolerance=1e-10, stop_time=0.05,
        step_size=H_S, output_interval=H_S,
        start_values={"active_index": 2, "y_true": x0[0], "x2": x0[1]}, output=["y_true", "x2"])
    g = PLANTS[1]
    a = np.array([[-g.a1, 1.0], [-g.a0, 0.0]])
    expected = np.array([scipy.linalg.expm(a * t) @ x0 for t in result["time"]])
    assert result["y_true"][0] == x0[0] and result["x2"][0] == x0[1]
    tolerance = 1e-9 if fmi_type == "CoSimulation" else 1e-6
    assert _rel_err(result["y_true"], expected[:, 0]) < tolerance
    assert _rel_err(result["x2"], expected[:, 1]) < tolerance


def test_a_state_start_value_that_is_not_finite_is_refused(fmu):
    import fmpy
    from fmpy.fmi1 import FMICallException

    with pytest.raises(FMICallException):
        fmpy.simulate_fmu(str(fmu), stop_time=0.01, step_size=H_S,
                          start_values={"y_true": float("nan")})


def test_fewer_than_four_plants_with_redraws_need_no_active_index(fmu):
    """active_index (default 4) names the plant only without redraws: with switch_period > 0
    and n_plants = 3 it is not checked; without redraws it still is."""
    import fmpy
    from fmpy.fmi1 import FMICallException

    result = fmpy.simulate_fmu(str(fmu), stop_time=0.5, step_size=H_S, output_interval=H_S,
                               start_values={"v": 1.0, "n_plants": 3, "switch_period": 0.1},
                               output=["plant_index"])
    assert set(result["plant_index"]) <= {1, 2, 3} and len(set(result["plant_index"])) > 1
    with pytest.raises(FMICallException):
        fmpy.simulate_fmu(str(fmu), stop_time=0.01, step_size=H_S,
                          start_values={"n_plants": 3})


def test_the_coefficients_carry_their_units(fmu):
    import fmpy

    md = fmpy.read_model_description(str(fmu))
    units = {v.name: v.unit for v in md.modelVariables}
    defined = {u.name for u in md.unitDefinitions}
    for i in range(1, len(PLANTS) + 1):
        assert (units[f"G{i}.b1"], units[f"G{i}.b0"], units[f"G{i}.a1"], units[f"G{i}.a0"]) == (
            "um/(V.s)", "um/(V.s2)", "1/s", "1/s2")
    assert {"um/(V.s)", "um/(V.s2)", "1/s", "1/s2"} <= defined


def test_the_python_plants_take_three_plants_with_redraws_as_the_fmu_does(fmu):
    """active_index (default 4) is unused with redraws: LtiPlant and FmuPlant take n = 3 with
    switch_period_s > 0, redraw the same plants, and still refuse it without redraws."""
    config = PlantConfig(plants=PLANTS[:3], switch_period_s=0.1, switch_seed=2)
    with FmuPlant(config, fmu) as fmu_plant:
        got_fmu = _run(fmu_plant, np.ones(500))
    got_lti = _run(LtiPlant(config), np.ones(500))
    assert set(got_fmu[:, 2]) <= {1, 2, 3} and len(set(got_fmu[:, 2])) > 1
    np.testing.assert_array_equal(got_fmu[:, 2], got_lti[:, 2])
    assert _rel_err(got_fmu[:, 1], got_lti[:, 1]) < 1e-9
    with pytest.raises(ValueError, match=r"active_index = 4: expected 1\.\.3"):
        LtiPlant(dataclasses.replace(config, switch_period_s=0.0))


@pytest.mark.parametrize("damage", ["truncated", "altered", "no_digest", "missing"])
def test_a_damaged_cached_build_is_rebuilt_not_reported_forever(tmp_path, damage):
    """The build cache keeps each FMU's SHA-256 beside it; a cached FMU whose bytes are not the
    ones it was built with (truncated, altered, or from a build that kept no digest) is
    discarded and built again, instead of every later run failing on "not a readable ZIP
    archive".  An intact entry is returned as it is (same bytes, no rebuild)."""
    from cosim.fmu.build import ensure_fmu, plant_model

    model = plant_model(None)
    first = ensure_fmu(model, tmp_path, fmi_version=2)
    good = first.read_bytes()
    digest = first.with_name(first.name + ".sha256")
    assert digest.read_text().strip() == hashlib.sha256(good).hexdigest()
    mtime = first.stat().st_mtime_ns
    assert ensure_fmu(model, tmp_path, fmi_version=2) == first
    assert first.stat().st_mtime_ns == mtime  # intact: not rebuilt
    if damage == "truncated":
        first.write_bytes(good[: len(good) // 3])
    elif damage == "altered":
        first.write_bytes(good[:-1] + bytes([good[-1] ^ 0xFF]))
    elif damage == "no_digest":
        digest.unlink()
    else:
        first.unlink()
    again = ensure_fmu(model, tmp_path, fmi_version=2)
    assert again == first and again.read_bytes() != b""
    validate_fmu(again)
    assert digest.read_text().strip() == hashlib.sha256(again.read_bytes()).hexdigest()
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.parent.name]  # nothing left over


def test_the_model_exchange_example_gives_the_figures_plant_md_quotes(fmu):
    """docs/examples/me_held_input.py on the plant FMU: a sampled input as one row a sample is
    another, interpolated, signal (0.81 µm from the ZOH response at rtol 1e-6) and CVode refuses
    it at 1e-8; as held samples the run is the ZOH response to 1e-5 µm at 1e-8 and 2.4e-7 µm at
    1e-10.  docs/plant.md quotes these lines."""
    import re
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, str(root / "docs" / "examples" / "me_held_input.py"),
                           str(fmu)], capture_output=True, text=True, timeout=300,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    figures = {}
    for line in proc.stdout.splitlines():
        match = re.match(r"(.+?)\s{2,}(fmpy's default|rtol \S+)\s*: (.*)$", line)
        assert match, line
        figures[(match[1].strip(), match[2])] = match[3]
    interpolated, held = "one row a sample (interpolated)", "held samples"
    quoted = {(interpolated, "fmpy's default"): "0.83", (interpolated, "rtol 1e-06"): "0.81",
              (interpolated, "rtol 1e-07"): "0.82", (held, "rtol 1e-08"): "1e-05",
              (held, "rtol 1e-10"): "2.4e-07"}
    for key, um in quoted.items():
        assert figures[key] == f"max |y - y_zoh| = {um} um", (key, figures[key])
    assert figures[(interpolated, "rtol 1e-08")].startswith("fails (CVode error")
    text = (root / "docs" / "plant.md").read_text()
    assert "python docs/examples/me_held_input.py" in text
    for phrase in ("0.81 µm from the ZOH response", "`rtol = 1e-6`; 0.82 µm at 1e-7, 0.83 µm at "
                   "fmpy's default", "`rtol = 1e-8`: \"the error", "1.0e-5 µm at `rtol = 1e-8`",
                   "2.4e-7 µm\nat `rtol = 1e-10`"):
        assert phrase in text, phrase


def test_a_build_renamed_into_place_after_a_failed_check_is_not_discarded(tmp_path):
    """The interleaving of two processes on a cold cache: B finds no intact entry, A's build
    then lands, B goes on to discard what is there.  B must leave A's fresh build alone (A may
    already have handed out its path); only a damaged entry is moved away."""
    from cosim.fmu import build

    model = build.plant_model(None)
    fmu = build.ensure_fmu(model, tmp_path, fmi_version=2)  # A's build, in place
    good = fmu.read_bytes()
    build._discard_damaged_build(tmp_path, fmu.parent, fmu, fmu.parent.name)  # B, late
    assert fmu.read_bytes() == good
    fmu.write_bytes(good[:100])  # now damaged: B's discard moves it away, leaving nothing
    build._discard_damaged_build(tmp_path, fmu.parent, fmu, fmu.parent.name)
    assert not fmu.parent.exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("killed", ["after_rename", "before_rename"])
def test_a_discard_killed_midway_leaves_nothing_after_the_next_use_of_its_entry(tmp_path, killed):
    """A process killed while discarding a damaged entry leaves, after its rename, its hidden
    ``.<key>.damaged.partial-<pid>-<token>`` folder with the marker it put into the entry
    (the entry missing), before it the damaged entry with that marker.  The next run that needs
    the entry removes that leftover of the dead process and builds the entry, with no marker in
    it; a live discarder's folder (this process's pid) is left alone."""
    import subprocess
    import sys

    from cosim.fmu.build import ensure_fmu, plant_model

    model = plant_model(None)
    fmu = ensure_fmu(model, tmp_path, fmi_version=2)
    good = fmu.read_bytes()
    key = fmu.parent.name
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    leftover = tmp_path / f".{key}.damaged.partial-{int(dead.stdout)}-0123abcd"
    live = tmp_path / f".{key}.damaged.partial-{os.getpid()}-4567cdef"
    live.mkdir()
    fmu.write_bytes(good[:100])
    (fmu.parent / SCRATCH_MARKER_NAME).write_text(f"cosim partial folder of process "
                                                  f"{int(dead.stdout)}\n")
    if killed == "after_rename":
        os.rename(fmu.parent, leftover)  # the kill fell between the rename and the removal
    again = ensure_fmu(model, tmp_path, fmi_version=2)
    assert again == fmu
    validate_fmu(again)
    digest = again.with_name(again.name + ".sha256").read_text().strip()
    assert digest == hashlib.sha256(again.read_bytes()).hexdigest()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([key, live.name])
    assert sorted(p.name for p in fmu.parent.iterdir()) == sorted([fmu.name, fmu.name + ".sha256"])


def test_a_link_at_a_cache_entry_is_replaced_and_what_it_points_to_is_left_alone(tmp_path):
    """A symbolic link where a cached build belongs (to a user's folder holding a file of the
    FMU's name) is not a build the toolchain made: the link is moved away and the FMU built in
    its place; the folder it pointed to and the file in it are untouched."""
    from cosim.fmu.build import ensure_fmu, model_content_hash, plant_model

    model = plant_model(None)
    key = model_content_hash(model, 2, False)[:16]
    users = tmp_path / "users"
    users.mkdir()
    (users / model.fmu_name).write_bytes(b"the user's own file")
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / key).symlink_to(users, target_is_directory=True)
    fmu = ensure_fmu(model, cache, fmi_version=2)
    assert fmu == cache / key / model.fmu_name and not (cache / key).is_symlink()
    validate_fmu(fmu)
    assert sorted(p.name for p in users.iterdir()) == [model.fmu_name]
    assert (users / model.fmu_name).read_bytes() == b"the user's own file"


def test_a_refused_hot_path_call_without_a_log_message_names_the_status():
    """An FMU that refuses a step without logging why: the message names the call and the
    status by its FMI name (a plain plant FMU returning fmi2Discard, say)."""
    plant = FmuPlant.__new__(FmuPlant)
    plant._messages, plant._log_count = [], 0
    with pytest.raises(ValueError, match=r"^stage FMU refused the call: fmi2DoStep failed with "
                                         r"status 2 \(Discard\)$"):
        plant._identifier = "stage"
        plant._raise_refused("fmi2DoStep", 2, 0)


def test_a_build_killed_before_its_rename_into_the_cache_is_cleaned_by_the_next(tmp_path):
    """The partial build folder keeps its marker until it is the cache entry: a build killed
    just before that rename (a child that SIGKILLs itself there) leaves a folder that the next
    build of the entry removes; the entry then holds the FMU and its digest alone."""
    import subprocess
    import sys

    from cosim.fmu.build import ensure_fmu, plant_model

    child = (
        "import os, signal, sys\n"
        "import cosim.fmu.build as build\n"
        "real = build.os.rename\n"
        "def rename(src, dst):\n"
        "    if '.partial-' in str(src):\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return real(src, dst)\n"
        "build.os.rename = rename\n"
        "from pathlib import Path\n"
        "build.ensure_fmu(build.plant_model(None), Path(sys.argv[1]), fmi_version=2)\n")
    done = subprocess.run([sys.executable, "-c", child, str(tmp_path)], capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == -9, done.stderr[-2000:]
    left = [p.name for p in tmp_path.iterdir()]
    assert len(left) == 1 and ".partial-" in left[0], left
    fmu = ensure_fmu(plant_model(None), tmp_path, fmi_version=2)
    assert [p.name for p in tmp_path.iterdir()] == [fmu.parent.name]
    assert sorted(p.name for p in fmu.parent.iterdir()) == sorted([fmu.name, fmu.name + ".sha256"])


def test_plant_md_lists_the_fmu_s_variables_as_the_model_description_declares_them():
    """docs/plant.md's table of the plant FMU's variables (a first try with fmpy alone found
    the parameters' names, starts and units only by dumping the model description): every
    variable of the builder's list, with its value reference, causality, type, start and unit."""
    from doc_tables import DOCS_DIR, table_rows

    from cosim.fmu.build import VARIABLES

    header = ("| variable | value reference | causality | type (FMI 2.0) | start | unit | "
              "meaning |")
    rows = table_rows(DOCS_DIR / "plant.md", header)
    n_plants = str(len(load_plant_set().identified))
    expected = [[f"`{v.name}`", str(v.vr), v.causality, v.type,
                 (v.start or "—").replace("{N_PLANTS}", n_plants), v.unit or "—"]
                for v in VARIABLES]
    assert [row[:6] for row in rows[:len(VARIABLES)]] == expected
    (coefficients,) = rows[len(VARIABLES):]
    assert coefficients[0].startswith("`G<i>.b1`") and f"i = 1 … {n_plants}" in coefficients[0]
