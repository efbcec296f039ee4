"""The FMI 3.0 plant FMU: fmpy validation, the foreign-FMU gate, the same variables as FMI 2.0,
co-simulation equal to the FMI 2.0 FMU, fmpy CS and ME (CVode) against the exact response, FMU
state get/set/serialise, refused call sequences, and a rebuild from sources/ with fmpy's CMake
build.  Both FMUs are built once per session."""

import dataclasses
import math
import os
import zipfile

import control
import numpy as np
import pytest

from cosim.plant.interface import BoucWen, PlantConfig
from cosim.errors import UserError
from cosim.fmu.build import VARIABLES, build_plant_fmu, validate_fmu
from cosim.fmu.gate import inspect_plant_fmu
from cosim.fmu.plant import FmuPlant
from cosim.plant.lti import LtiPlant
from cosim.plant.data import load_plant_set

H_S = 1e-3
PLANTS = load_plant_set().identified
# every effect on: random redraw, noise, saturation, hysteresis, gain drift
REALS = {"switch_period": 0.05, "noise_std": 0.01, "v_min": -2.5, "v_max": 2.5,
         "bw_alpha": 0.2, "bw_beta": 0.05, "bw_gamma": 0.03, "gain_drift": 0.1}
INTS = {"switch_seed": 11, "noise_seed": 4}
FULL_CONFIG = PlantConfig(plants=PLANTS, switch_period_s=0.05, switch_seed=11, noise_std_um=0.01,
                          noise_seed=4, v_min_volt=-2.5, v_max_volt=2.5,
                          hysteresis=BoucWen(0.2, 0.05, 0.03), gain_drift_per_s=0.1)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def fmu3(tmp_path_factory):
    return build_plant_fmu(tmp_path_factory.mktemp("fmu3"), fmi_version=3)


@pytest.fixture(scope="session")
def fmu2(tmp_path_factory):
    return build_plant_fmu(tmp_path_factory.mktemp("fmu2"), fmi_version=2)


class RawSlave:
    """An fmpy FMU2Slave or FMU3Slave with its log, value references and typed get/set."""

    def __init__(self, fmu, unzip_dir, event_mode_used=False):
        from fmpy import extract, read_model_description

        self.md = read_model_description(str(fmu))
        self.fmi3 = self.md.fmiVersion.startswith("3")
        unzip = extract(str(fmu), str(unzip_dir))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.messages = []
        kwargs = dict(guid=self.md.guid, unzipDirectory=unzip, modelIdentifier="pzt_stage",
                      instanceName="plant")
        if self.fmi3:
            from fmpy.fmi3 import FMU3Slave

            self.slave = FMU3Slave(**kwargs)
            self.slave.instantiate(eventModeUsed=event_mode_used, logMessage=self._log3)
        else:
            from fmpy.fmi2 import FMU2Slave

            self.slave = FMU2Slave(**kwargs)
            self.slave.instantiate(callbacks=FmuPlant.__new__(FmuPlant)._callbacks())
        self.t = 0.0

    def _log3(self, env, status, category, message):
        self.messages.append(message.decode("utf-8", "replace"))

    def initialize(self, reals=None, ints=None):
        if self.fmi3:
            self.slave.enterInitializationMode(startTime=0.0)
        else:
            self.slave.setupExperiment(startTime=0.0)
            self.slave.enterInitializationMode()
        if reals:
            self.set_real(list(reals), list(reals.values()))
        if ints:
            self.set_int(list(ints), list(ints.values()))
        self.slave.exitInitializationMode()

    def set_real(self, names, values):
        vrs = [self.vr[n] for n in names]
        (self.slave.setFloat64 if self.fmi3 else self.slave.setReal)(vrs, values)

    def set_int(self, names, values):
        vrs = [self.vr[n] for n in names]
        (self.slave.setInt32 if self.fmi3 else self.slave.setInteger)(vrs, values)

    def read(self):
        get_real = self.slave.getFloat64 if self.fmi3 else self.slave.getReal
        get_int = self.slave.getInt32 if self.fmi3 else self.slave.getInteger
        y, y_true = get_real([self.vr["y"], self.vr["y_true"]])
        (index,) = get_int([self.vr["plant_index"]])
        return y, y_true, index

    def step(self, v):
        self.set_real(["v"], [float(v)])
        self.slave.doStep(self.t, H_S)
        self.t += H_S

    def run(self, v_volt):
        out = []
        for v in v_volt:
            out.append(self.read())
            self.step(v)
        return np.array(out)

    def free(self):
        self.slave.freeInstance()


def _rel_err(a, b):
    return np.max(np.abs(np.asarray(a) - b)) / np.max(np.abs(b))


def _swept_sine(n):
    t = np.arange(n) * H_S
    return 2.0 * np.sin(2 * np.pi * (1.0 + 100.0 * t) * t) + 1.0


def test_fmpy_validation_finds_nothing_and_the_archive_is_fmi3(fmu3):
    validate_fmu(fmu3)  # raises on any problem
    names = zipfile.ZipFile(fmu3).namelist()
    for required in ("modelDescription.xml", "binaries/x86_64-linux/pzt_stage.so",
                     "sources/buildDescription.xml", "sources/model.c",
                     "sources/fmi3Functions.c", "sources/fmi3Functions.h", "sources/config.h"):
        assert required in names
    assert not [n for n in names if "fmi2" in n or n.startswith("binaries/linux64")]
    build = zipfile.ZipFile(fmu3).read("sources/buildDescription.xml").decode()
    assert '<PreprocessorDefinition name="DISABLE_PREFIX"/>' in build
    assert '<SourceFile name="fmi3Functions.c"/>' in build


def test_the_gate_accepts_it_only_with_allow_fmi3(fmu2, fmu3):
    info = inspect_plant_fmu(fmu3, allow_fmi3=True, required_outputs=("y", "y_true"))
    assert info.fmi_version == "3.0"
    assert info.model_identifier == "pzt_stage"
    assert info.has_model_exchange
    assert info.binary_entry == "binaries/x86_64-linux/pzt_stage.so"
    info2 = inspect_plant_fmu(fmu2, required_outputs=("y", "y_true"))
    assert dict(info.value_references) == dict(info2.value_references) == {"v": 1, "y": 2,
                                                                            "y_true": 3}
    with pytest.raises(UserError, match="expected '2.0'"):
        inspect_plant_fmu(fmu3)


def test_same_variables_as_fmi2_with_fmi3_types(fmu2, fmu3):
    from fmpy import read_model_description

    md2, md3 = read_model_description(str(fmu2)), read_model_description(str(fmu3))
    types = {"Real": "Float64", "Integer": "Int32"}

    def table(md, mapping):
        return {v.name: (v.valueReference, v.causality, v.variability,
                         mapping.get(v.type, v.type), v.start, v.unit)
                for v in md.modelVariables if v.name != "time"}

    assert table(md3, {}) == table(md2, types)
    assert len(table(md3, {})) == len(VARIABLES) + 4 * len(PLANTS)
    (time,) = [v for v in md3.modelVariables if v.name == "time"]
    assert (time.valueReference, time.causality, time.type) == (0, "independent", "Float64")
    assert [u.variable.name for u in md3.outputs] == [u.variable.name for u in md2.outputs] == \
        ["y", "y_true", "plant_index"]
    assert [d.variable.name for d in md3.derivatives] == ["der(y_true)", "der(x2)"]
    assert [d.variable.derivative.name for d in md3.derivatives] == ["y_true", "x2"]
    assert md3.coSimulation.canGetAndSetFMUstate and md3.modelExchange.canSerializeFMUstate


@pytest.mark.parametrize("redraw_state", ["physical", "canonical"])
def test_cs_equals_the_fmi2_fmu_with_every_effect_on(fmu2, fmu3, tmp_path, redraw_state):
    v = 3.0 * np.random.default_rng(5).normal(0.0, 1.0, 2000)  # saturates often
    results = []
    ints = {**INTS, "redraw_state": {"physical": 1, "canonical": 0}[redraw_state]}
    for fmu, sub in ((fmu2, "two"), (fmu3, "three")):
        raw = RawSlave(fmu, tmp_path / sub)
        raw.initialize(REALS, ints)
        results.append(raw.run(v))
        raw.free()
    a2, a3 = results
    assert np.array_equal(a3[:, 2], a2[:, 2])
    assert len(set(a2[:, 2])) > 3
    scale = np.max(np.abs(a2[:, 1]))
    assert np.max(np.abs(a3[:, :2] - a2[:, :2])) <= 1e-12 * scale
    assert np.std(a3[:, 0] - a3[:, 1]) == pytest.approx(0.01, rel=0.1)
    # and both are the in-process plant (the FMI 2 FMU's reference semantics)
    with LtiPlant(dataclasses.replace(FULL_CONFIG, redraw_state=redraw_state)) as lti:
        ref = []
        for vk in v:
            s = lti.read()
            ref.append((s.y_um, s.y_true_um, s.active_index))
            lti.step(vk, H_S)
    assert _rel_err(a3[:, 1], np.array(ref)[:, 1]) < 1e-9


def test_fmpy_simulate_fmu_cs_with_output_interval(fmu3):
    import fmpy

    result = fmpy.simulate_fmu(str(fmu3), stop_time=0.3, step_size=H_S, output_interval=H_S,
                               start_values={"v": 1.0, "active_index": 2}, output=["y_true"])
    g_d = control.c2d(PLANTS[1].tf(), H_S, "zoh")
    _, y_ref = control.forced_response(g_d, T=result["time"], U=np.ones(len(result)))
    assert len(result) == 301
    assert _rel_err(result["y_true"], y_ref) < 1e-9


@pytest.mark.parametrize("redraw_state", ["physical", "canonical"])
def test_model_exchange_cvode_matches_the_exact_response_with_redraws(fmu3, redraw_state):
    import fmpy

    period = 0.1
    result = fmpy.simulate_fmu(
        str(fmu3), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
        stop_time=0.5, output_interval=H_S,
        start_values={"v": 1.0, "switch_period": period, "switch_seed": 3,
                      "redraw_state": {"physical": 1, "canonical": 0}[redraw_state]},
        output=["y_true", "plant_index"],
    )
    times, last = np.unique(result["time"][::-1], return_index=True)  # events recorded twice
    rows = result[::-1][last]
    with LtiPlant(PlantConfig(plants=PLANTS, switch_period_s=period, switch_seed=3,
                              redraw_state=redraw_state)) as ref:
        ref_rows = []
        for _ in times:
            s = ref.read()
            ref_rows.append((s.y_true_um, s.active_index))
            ref.step(1.0, H_S)
    ref_rows = np.array(ref_rows)
    assert np.allclose(times, np.arange(len(times)) * H_S, atol=1e-12)
    assert np.array_equal(rows["plant_index"], ref_rows[:, 1])
    assert len(set(ref_rows[:, 1])) > 1
    assert _rel_err(rows["y_true"], ref_rows[:, 0]) < 1e-6


def test_model_exchange_refuses_a_redraw_period_below_the_shortest(fmu3, capsys):
    """As the FMI 2.0 build: 1e-12 s (a time event every 1e-12 s: fmpy's model exchange ran for
    years a simulated second) is refused when initialization ends; 1 us runs."""
    import fmpy
    from fmpy.fmi1 import FMICallException

    run = dict(fmi_type="ModelExchange", output_interval=H_S, output=["plant_index"])
    with pytest.raises(FMICallException):
        fmpy.simulate_fmu(str(fmu3), stop_time=1e-8, **run,
                          start_values={"v": 1.0, "switch_period": 1e-12})
    assert "switch_period = 1e-12 s: expected 0 (no redraw) or a period >= 1e-06 s" in \
        capsys.readouterr().out
    result = fmpy.simulate_fmu(str(fmu3), stop_time=2 * H_S, **run,
                               start_values={"v": 1.0, "switch_period": 1e-6, "switch_seed": 3})
    assert len(set(result["plant_index"])) > 1


def test_fmu_state_get_set_and_serialize_reproduce_the_continuation(fmu3, tmp_path):
    from fmpy.fmi1 import FMICallException

    v = np.random.default_rng(2).normal(0.0, 1.0, 400)
    raw = RawSlave(fmu3, tmp_path / "x")
    raw.initialize(REALS, INTS)
    raw.run(v[:200])
    slave = raw.slave
    state = slave.getFMUState()
    blob = slave.serializeFMUState(state)
    t_saved = raw.t
    first = raw.run(v[200:])
    slave.setFMUState(state)
    raw.t = t_saved
    again = raw.run(v[200:])
    restored = slave.deserializeFMUState(blob)
    slave.setFMUState(restored)
    raw.t = t_saved
    third = raw.run(v[200:])
    with pytest.raises(FMICallException):
        slave.deserializeFMUState(b"\0" * len(blob))
    assert any("not a state of this FMU build" in m for m in raw.messages)
    slave.freeFMUState(state)
    slave.freeFMUState(restored)
    raw.free()
    assert np.array_equal(first, again)
    assert np.array_equal(first, third)


@pytest.mark.parametrize("v, fragment", [(math.nan, "input v = nan"), (math.inf, "input v = inf")])
def test_bad_input_is_refused_with_a_log_message(fmu3, tmp_path, v, fragment):
    from fmpy.fmi1 import FMICallException

    raw = RawSlave(fmu3, tmp_path / "x")
    raw.initialize()
    raw.step(1.0)
    before = raw.read()
    with pytest.raises(FMICallException):
        raw.set_real(["v"], [v])
    assert any(fragment in m for m in raw.messages)
    assert raw.read() == before
    raw.free()


def test_bw_substeps_beyond_its_bound_is_refused_at_exit_initialization(fmu3, tmp_path):
    """Unbounded, 2^31 - 1 RK4 sub-steps ran at each change of v (tens of seconds a step)."""
    from fmpy.fmi1 import FMICallException

    raw = RawSlave(fmu3, tmp_path / "x")
    raw.slave.enterInitializationMode(startTime=0.0)
    raw.set_int(["bw_substeps"], [2**31 - 1])
    with pytest.raises(FMICallException):
        raw.slave.exitInitializationMode()
    assert any("bw_substeps = 2147483647 is out of range: expected 1..65536" in m
               for m in raw.messages)
    raw.set_int(["bw_substeps"], [65536])
    raw.slave.exitInitializationMode()
    raw.step(1.0)
    raw.free()


def test_call_sequence_and_unsupported_functions_are_refused_and_logged(fmu3, tmp_path):
    from fmpy.fmi1 import FMICallException

    raw = RawSlave(fmu3, tmp_path / "x")
    with pytest.raises(FMICallException):
        raw.slave.doStep(0.0, H_S)  # before initialisation
    assert any("fmi3DoStep: illegal call sequence" in m for m in raw.messages)
    raw.slave.enterInitializationMode(startTime=0.0)
    raw.set_int(["active_index"], [11])
    with pytest.raises(FMICallException):
        raw.slave.exitInitializationMode()
    assert any("active_index = 11 is out of range" in m for m in raw.messages)
    raw.set_int(["active_index"], [2])
    raw.slave.exitInitializationMode()
    with pytest.raises(FMICallException):
        raw.set_int(["active_index"], [3])  # fixed parameter after initialisation
    assert any("is not an input: it can be set only before" in m for m in raw.messages)
    with pytest.raises(FMICallException):
        raw.slave.getDirectionalDerivative([2], [1], [1.0])
    assert any("fmi3GetDirectionalDerivative: not provided" in m for m in raw.messages)
    with pytest.raises(FMICallException):
        raw.slave.fmi3EnterContinuousTimeMode(raw.slave.component)  # CS instance
    raw.step(1.0)
    raw.slave.terminate()
    with pytest.raises(FMICallException):
        raw.step(1.0)  # after terminate
    raw.free()
    with pytest.raises(Exception, match="Failed to instantiate"):
        RawSlave(fmu3, tmp_path / "y", event_mode_used=True)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_fmpy_cmake_build_of_the_shipped_sources_steps_like_the_shipped_binary(
        fmi_version, fmu2, fmu3, tmp_path):
    """``fmpy compile``'s build (CMake, sources and definitions from buildDescription.xml)."""
    import shutil

    if shutil.which("cmake") is None:
        pytest.skip("cmake is not installed")
    from fmpy import extract
    from fmpy.build import build_platform_binary
    from fmpy.util import create_zip_archive

    fmu = fmu3 if fmi_version == 3 else fmu2
    unzip = tmp_path / "unzipped"
    extract(str(fmu), str(unzip))
    shutil.rmtree(unzip / "binaries")
    build_platform_binary(unzipdir=str(unzip), build_dir=None)
    rebuilt = tmp_path / "rebuilt.fmu"
    create_zip_archive(str(rebuilt), str(unzip))
    validate_fmu(rebuilt)
    v = _swept_sine(300)
    runs = []
    for which, sub in ((fmu, "shipped"), (rebuilt, "rebuilt")):
        raw = RawSlave(which, tmp_path / sub)
        raw.initialize(REALS, INTS)
        runs.append(raw.run(v))
        raw.free()
    assert os.path.getsize(rebuilt) > 0
    assert np.max(np.abs(runs[1] - runs[0])) <= 1e-12 * np.max(np.abs(runs[0][:, 1]))
    assert len(set(runs[0][:, 2])) > 1


def test_cli_exports_the_fmi3_fmu(tmp_path, capsys):
    from cosim.cli import main

    assert main(["export", "fmu", "--fmi-version", "3", "--out", str(tmp_path)]) == 0
    assert "FMI 3.0" in capsys.readouterr().out
    info = inspect_plant_fmu(tmp_path / "pzt_stage.fmu", allow_fmi3=True)
    assert info.fmi_version == "3.0"


def test_exporting_the_other_fmi_version_into_the_same_folder_says_it_replaced_one(tmp_path,
                                                                                   capsys):
    """Both FMI versions of an FMU have one file name: exporting both into one folder keeps
    the second only, and said nothing but "wrote"."""
    from cosim.cli import main

    for command in (["export", "fmu"], ["export", "controller-fmu"]):
        out = tmp_path / command[-1]
        name = "pzt_stage.fmu" if command[-1] == "fmu" else "pzt_controller.fmu"
        assert main([*command, "--out", str(out)]) == 0
        assert "note:" not in capsys.readouterr().out
        assert main([*command, "--out", str(out), "--fmi-version", "3"]) == 0
        printed = capsys.readouterr().out
        assert f"note: this replaced the FMI 2.0 {name} that was there" in printed
        assert main([*command, "--out", str(out), "--fmi-version", "3"]) == 0
        assert "note:" not in capsys.readouterr().out  # the same version: nothing to say
        assert main([*command, "--out", str(out), "--fmi-version", "2"]) == 0
        assert f"replaced the FMI 3.0 {name}" in capsys.readouterr().out


def test_unknown_fmi_version_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="expected 2 or 3"):
        build_plant_fmu(tmp_path, fmi_version=1)


def test_a_binary_with_prefixed_names_is_refused_at_build(tmp_path, monkeypatch):
    """Without DISABLE_PREFIX the names are pzt_stage_fmi3...: no importer could load it."""
    import cosim.fmu.build as fmu_build

    import dataclasses

    monkeypatch.setitem(fmu_build.WRITERS, 3, dataclasses.replace(fmu_build.WRITERS[3],
                                                                  preprocessor_definitions=()))
    with pytest.raises(UserError, match="cannot load 'fmi3GetVersion'.*standard FMI function"):
        build_plant_fmu(tmp_path, fmi_version=3)
    assert not (tmp_path / "pzt_stage.fmu").exists()


# --------------------------------------------------------------------------------------------
# FMI 3 in the loop


def test_fmu_plant_runs_the_fmi3_fmu_like_the_fmi2_fmu(fmu2, fmu3):
    """FmuPlant on both versions, every effect on, with an FMU state saved and restored."""
    v = np.random.default_rng(5).normal(0.0, 1.0, 600)
    runs = {}
    for name, fmu in (("fmi2", fmu2), ("fmi3", fmu3)):
        with FmuPlant(FULL_CONFIG, fmu_path=fmu) as plant:
            assert plant.fmi_version == int(name[-1])
            rows = []
            for k, v_k in enumerate(v):
                if k == 300:
                    state = plant.get_fmu_state()
                    blob = plant.serialize_fmu_state(state)
                rows.append(plant.read_values())
                plant.step(float(v_k), H_S)
            plant.set_fmu_state(state)
            assert plant.time_s == pytest.approx(300 * H_S, abs=1e-12)
            again = [plant.read_values()]
            plant.free_fmu_state(state)
            restored = plant.deserialize_fmu_state(blob)
            plant.set_fmu_state(restored)
            plant.free_fmu_state(restored)
            runs[name] = np.array(rows, dtype=float)
            assert np.array_equal(np.array(again[0], dtype=float), runs[name][300])
    assert len(set(runs["fmi3"][:, 2].tolist())) > 1  # the plant was redrawn
    np.testing.assert_array_equal(runs["fmi2"], runs["fmi3"])


def test_the_true_model_of_the_fmi3_plant_is_the_fmi2_plants_and_the_oracle_reads_it(fmu2,
                                                                                      fmu3):
    """``FmuPlant.true_model()`` (what the oracle estimator reads) on the FMI 3.0 FMU: the active
    slot's coefficients with the gain drift, as on the FMI 2.0 FMU and the in-process plant.
    It called the FMI 2.0 getters, which fmpy's FMU3Slave lacks (AttributeError), so an
    oracle run with ``--fmi-version 3`` counted an estimator failure at every sample and ran
    on G0."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    v = np.random.default_rng(6).normal(0.0, 1.0, 200)
    models = {}
    plants = {"fmi2": FmuPlant(FULL_CONFIG, fmu_path=fmu2),
              "fmi3": FmuPlant(FULL_CONFIG, fmu_path=fmu3), "lti": LtiPlant(FULL_CONFIG)}
    try:
        for name, plant in plants.items():
            models[name] = []
            for k, v_k in enumerate(v):
                if k % 40 == 0:
                    models[name].append(dataclasses.astuple(plant.true_model()))
                plant.step(float(v_k), H_S)
    finally:
        for plant in plants.values():
            plant.close()
    assert len({row[0] for row in models["fmi3"]}) > 1  # redrawn between the reads
    assert models["fmi3"] == models["fmi2"]
    for fmu_row, lti_row in zip(models["fmi3"], models["lti"]):
        np.testing.assert_allclose(fmu_row[1:], lti_row[1:], rtol=1e-15)
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                              {"estimation.estimator": "oracle", "estimation.guard": "nugap",
                               "duration_s": 0.5})  # nugap: the oracle's models adopted at once
    runs = {version: simulate(scenario, fmi_version=version) for version in (2, 3)}
    assert runs[3].metrics["estimator_failures"] == 0
    assert runs[3].metrics["model_updates"] == runs[2].metrics["model_updates"] > 0
    np.testing.assert_array_equal(runs[3].timeseries["est_k"], runs[2].timeseries["est_k"])


def _timeseries(folder):
    import csv

    with open(folder / "timeseries.csv", newline="") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    numeric = [i for i, name in enumerate(header) if name != "controller"]
    labels = [row[header.index("controller")] for row in body]
    return [header[i] for i in numeric] + labels, np.array(
        [[float(row[i]) for i in numeric] for row in body])


@pytest.mark.parametrize("controller", ["python", "fmu"])
def test_cosim_run_on_fmi3_fmus_equals_fmi2(tmp_path, capsys, controller):
    """`cosim run --fmi-version 3` (plant FMU, and with --controller fmu the controller FMU,
    both FMI 3.0) gives the FMI 2.0 run's outputs to 1e-12 (measured: identical)."""
    from cosim.cli import main
    from cosim.paths import SCENARIOS_DIR

    outputs = {}
    for version in (2, 3):
        out = tmp_path / f"fmi{version}"
        assert main(["run", str(SCENARIOS_DIR / "sine2_cs.toml"), "--duration", "1.0",
                     "--out", str(out), "--fmi-version", str(version),
                     "--controller", controller]) == 0
        outputs[version] = _timeseries(out / "sine2_cs")
    capsys.readouterr()
    header, fmi2 = outputs[2]
    assert outputs[3][0] == header
    assert np.nanmax(np.abs(fmi2[:, header.index("y_um")])) > 5.0
    np.testing.assert_allclose(outputs[3][1], fmi2, rtol=0, atol=1e-12)


def test_an_exported_fmi3_plant_runs_as_plant_fmu_path_like_the_built_in_plant(fmu3, tmp_path,
                                                                                capsys):
    """A plant FMU of FMI 3.0 given as `plant.fmu_path` (a user's exported copy) is accepted
    when the scenario is read, and run (in its own process) like the built-in FMU: the same
    timeseries to 1e-12.  It used to be refused when the file was read ("fmiVersion is '3.0';
    expected '2.0'") although the plant runs FMI 3.0."""
    import shutil

    from cosim.cli import main
    from cosim.paths import SCENARIOS_DIR

    shutil.copy(fmu3, tmp_path / "stage3.fmu")
    text = (SCENARIOS_DIR / "sine2_cs.toml").read_text()
    assert "[plant]\n" in text and 'name = "sine2_cs"' in text
    (tmp_path / "mine.toml").write_text(
        text.replace('name = "sine2_cs"', 'name = "mine"', 1)
        .replace("[plant]\n", '[plant]\nfmu_path = "stage3.fmu"\n', 1))
    assert main(["run", str(tmp_path / "mine.toml"), "--duration", "0.5",
                 "--out", str(tmp_path / "foreign")]) == 0
    assert main(["run", str(SCENARIOS_DIR / "sine2_cs.toml"), "--duration", "0.5",
                 "--out", str(tmp_path / "built_in")]) == 0
    capsys.readouterr()
    header, built_in = _timeseries(tmp_path / "built_in" / "sine2_cs")
    foreign_header, foreign = _timeseries(tmp_path / "foreign" / "mine")
    assert foreign_header == header
    assert np.nanmax(np.abs(built_in[:, header.index("y_um")])) > 5.0
    np.testing.assert_allclose(foreign, built_in, rtol=0, atol=1e-12)


def test_controller_fmu_in_the_master_equals_the_python_supervisor():
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"),
                              {"duration_s": 2.0, "plant.kind": "lti"})
    python = simulate(scenario).timeseries
    fmu = simulate(scenario, controller_kind="fmu", fmi_version=3).timeseries
    assert np.max(np.abs(python["y_um"])) > 9.0
    assert np.max(np.abs(fmu["v_volt"] - python["v_volt"])) <= 1e-6
    np.testing.assert_array_equal(fmu["controller"], python["controller"])
    # the FMU's own delay compensation in the delayed master equals the Python one
    delayed = with_overrides(scenario, {"coupling": "delayed", "delay_compensation": True})
    fmu_comp = simulate(delayed, controller_kind="fmu").timeseries
    python_comp = simulate(delayed).timeseries
    assert np.max(np.abs(fmu_comp["y_um"] - python_comp["y_um"])) <= 1e-6
    assert np.max(np.abs(fmu_comp["y_um"] - python["y_um"])) <= 0.01


@pytest.mark.parametrize("control", [
    {"control.slots": 1, "control.horizon_samples": 10},
    {"control.slots": 2, "control.horizon_samples": 15, "control.decision": "slot_boundary"},
    {"control.slots": 4, "control.horizon_samples": 21, "control.integrator": "velocity"},
    {"control.slots": 5, "control.horizon_samples": 7, "control.predictor": "incremental"},
    {"control.slots": 6, "control.horizon_samples": 12},
], ids=["sp1", "sp2_slot_boundary", "sp4_velocity", "sp5_uneven_incremental", "sp6"])
def test_controller_fmu_selects_as_the_python_supervisor_for_every_slot_layout(control):
    """The C selector (sequences sharing their first slots' prediction, the PIs advanced
    together) against the Python supervisor, over slot counts 1-6, uneven slot lengths, both
    decision modes, both integrators and both predictors: the same PI at every sample."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"),
                              {"duration_s": 2.0, "plant.kind": "lti", **control})
    python = simulate(scenario).timeseries
    fmu = simulate(scenario, controller_kind="fmu").timeseries
    switches = int(np.count_nonzero(np.diff(python["controller"].astype(int))))
    assert switches >= 2, f"the case must switch to test the selection: {switches} switches"
    np.testing.assert_array_equal(fmu["controller"], python["controller"])
    assert np.max(np.abs(fmu["v_volt"] - python["v_volt"])) <= 1e-6


MODEL_COLUMNS = ("p1_rad_s", "p2_rad_s", "z_rad_s", "k",
                 "est_p1_rad_s", "est_p2_rad_s", "est_z_rad_s", "est_k",
                 "a1_per_s", "a0_per_s2", "est_a1_per_s", "est_a0_per_s2")


DELAYED = {"coupling": "delayed"}
COMPENSATED = {"coupling": "delayed", "delay_compensation": True}
INCREMENTAL = {"control.predictor": "incremental"}


#: the drift cases the controller FMU runs as the Python loop (benchmarks/interop_figures.py
#: prints their figures, FMU_CONTROLLER_CASES, kept the same by tests/test_benchmark_smoke.py)
ME_CASES = [
    ("gain_x1.5", "sine2", {}), ("poles_complex", "square", {}),
    ("poles_complex", "square", DELAYED), ("gain_x1.5", "sine2", COMPENSATED),
    ("redraw_down30", "ramp20", COMPENSATED), ("gain_x1.5", "square", INCREMENTAL),
    ("redraw_down30", "ramp20", {**COMPENSATED, **INCREMENTAL}),
    ("poles_complex", "square", {**INCREMENTAL, "control.integrator": "velocity"})]


@pytest.mark.parametrize("plant_case,ref,coupling", ME_CASES,
    ids=["gain_x1.5-sine2", "poles_complex-square", "delayed", "compensated",
         "compensated-redraw", "incremental", "incremental-compensated-redraw",
         "incremental-velocity"])
def test_controller_fmu_in_the_master_runs_me_as_the_python_loop(plant_case, ref, coupling):
    """M.E. + C.S. with the estimator, guard and adaptation inside the controller FMU, on drift
    cases where estimates are accepted (one with complex poles), under each coupling (delayed:
    the FMU pairs y(k) with its own v(k-2); with the compensation both estimate a sample ahead,
    and the FMU's hand-on made at the last step for the sample after the run, a refusal here,
    is left out as the master leaves it out; and across a redraw): the same updates and
    refusals, the same output, the same model in use and estimates in the record as the Python
    loop (measured: y within 3.6e-8 um, model columns within 2.6e-5 relative); with the
    incremental predictor too (across the redraw under the compensation: y within 2.2e-7 um,
    model columns within 6.5e-5 relative)."""
    from cosim.drift import load_suite, suite_scenario
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import with_overrides

    scenario = with_overrides(suite_scenario(load_suite(), plant_case, ref, "me", plant_kind="lti"),
                              {"precompensator.enabled": False, "duration_s": 2.5, **coupling})
    python, fmu = simulate(scenario), simulate(scenario, controller_kind="fmu")
    assert python.metrics["model_updates"] >= 3
    for key in ("model_updates", "rejected_estimates"):
        assert fmu.metrics[key] == python.metrics[key], key
    a, b = python.timeseries, fmu.timeseries
    assert np.max(np.abs(a["y_um"] - b["y_um"])) <= 1e-6
    np.testing.assert_array_equal(a["controller"], b["controller"])
    for column in MODEL_COLUMNS:
        np.testing.assert_array_equal(np.isnan(a[column]), np.isnan(b[column]), err_msg=column)
        np.testing.assert_allclose(b[column], a[column], rtol=1e-4, err_msg=column)
    # the model in use did move: the record is not G0 throughout
    assert np.nanmax(np.abs(np.diff(b["k"]))) > 0.01 * abs(b["k"][0])
    # and the run keeps the same models in use as coefficients (complex poles included)
    assert [k for k, _ in fmu.models_in_use] == [k for k, _ in python.models_in_use]
    np.testing.assert_allclose([[m.b1, m.b0, m.a1, m.a0] for _, m in fmu.models_in_use],
                               [[m.b1, m.b0, m.a1, m.a0] for _, m in python.models_in_use],
                               rtol=1e-4)


#: sine5_me_cs made 6 s of a 5 Hz sine of 20 +- 20 um, b0 x1.3 and a 5 %/s gain drift
LONG_RUN = {"duration_s": 6.0, "reference": {"kind": "sine", "amplitude_um": 20.0,
                                             "offset_um": 20.0, "frequency_hz": 5.0},
            "plant": {"kind": "lti", "b0_scale": 1.3, "gain_drift_per_s": 0.05}}


def test_controller_fmu_on_a_long_run_with_many_updates_parts_by_rounding_only():
    """A user's kind of case, sine5_me_cs made 6 s of a 5 Hz sine of 20 +- 20 um on a plant
    with b0 x1.3 and a 5 %/s gain drift: the same 51 updates at the same samples and the same
    PIs as the Python loop, but the filter's estimates in C and through the ONNX graph part by
    rounding, and each update carries it on (measured: models in use 1.5e-5 relative, y 1.2e-5
    um apart; the shorter drift cases above stay within 1e-6 um)."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine5_me_cs.toml"), LONG_RUN)
    python, fmu = simulate(scenario), simulate(scenario, controller_kind="fmu")
    assert len(python.models_in_use) >= 30
    assert [k for k, _ in fmu.models_in_use] == [k for k, _ in python.models_in_use]
    np.testing.assert_array_equal(python.timeseries["controller"], fmu.timeseries["controller"])
    dy = np.max(np.abs(python.timeseries["y_um"] - fmu.timeseries["y_um"]))
    assert 1e-7 < dy <= 2e-5  # rounding, accumulated: above the short cases', bounded
    np.testing.assert_allclose([[m.b1, m.b0, m.a1, m.a0] for _, m in fmu.models_in_use],
                               [[m.b1, m.b0, m.a1, m.a0] for _, m in python.models_in_use],
                               rtol=1e-4)


def test_controller_fmu_compensates_the_declared_noise_in_its_least_squares_as_python():
    """A declared estimation.noise_std_um reaches the C least squares as it reaches the file in
    the Python loop (2 nm on a 2 nm stage): the same estimates and outputs, and not those of
    the file's own 1 nm."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    base = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"),
                          {"estimation.estimator": "onnx", "estimation.guard": "nugap",
                           "plant.kind": "lti", "plant.noise_std_um": 0.002,
                           "duration_s": 3.0})
    declared = with_overrides(base, {"estimation.noise_std_um": 0.002})
    python, fmu = simulate(declared), simulate(declared, controller_kind="fmu")
    assert python.metrics["model_updates"] == fmu.metrics["model_updates"] > 50
    assert np.max(np.abs(python.timeseries["y_um"] - fmu.timeseries["y_um"])) <= 1e-6
    np.testing.assert_allclose(fmu.timeseries["est_k"], python.timeseries["est_k"], rtol=1e-4)
    undeclared = simulate(base).timeseries
    assert np.nanmax(np.abs(undeclared["est_k"] - python.timeseries["est_k"])
                     / np.abs(python.timeseries["est_k"])) > 1e-3


@pytest.mark.parametrize("cpre", [False, True], ids=["no_cpre", "cpre"])
def test_controller_fmu3_runs_me_as_fmu2_bit_for_bit(cpre):
    """M.E. inside the FMI 3.0 controller FMU, with its delay compensation in the delayed master,
    with and without Cpre, equals the FMI 2.0 one bit for bit: output, Cpre r, model in use,
    estimates, updates, refusals."""
    from cosim.drift import load_suite, suite_scenario
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import with_overrides

    scenario = with_overrides(suite_scenario(load_suite(), "gain_x1.5", "sine2", "me",
                                             plant_kind="lti"),
                              {"precompensator.enabled": cpre, "duration_s": 1.5, **COMPENSATED})
    fmi2 = simulate(scenario, controller_kind="fmu", fmi_version=2)
    fmi3 = simulate(scenario, controller_kind="fmu", fmi_version=3)
    assert fmi2.metrics["model_updates"] >= 1
    for key in ("model_updates", "rejected_estimates"):
        assert fmi3.metrics[key] == fmi2.metrics[key], key
    for column in ("y_um", "v_volt", "controller", "r_filtered_um") + MODEL_COLUMNS:
        np.testing.assert_array_equal(fmi3.timeseries[column], fmi2.timeseries[column], column)


CPRE_CASES = {
    "drift-sampled-shared": ("gain_x1.5", "sine2", {}),
    "drift-complex-sine5": ("poles_complex", "sine5", {}),
    "continuous-per-controller": ("gain_x0.6", "sine2", {"precompensator.design": "continuous",
                                                          "precompensator.bank": "per_controller"}),
    "sampled-per-controller-delayed": ("poles_apart", "sine2",
                                       {"precompensator.bank": "per_controller", **DELAYED}),
    "sampled-shared-delayed": ("gain_x1.5", "sine2", DELAYED),
    "compensated": ("gain_x1.5", "sine2", COMPENSATED),
    "compensated-per-controller": ("poles_apart", "sine2",
                                   {"precompensator.bank": "per_controller", **COMPENSATED}),
}


@pytest.mark.parametrize("case", list(CPRE_CASES))
def test_controller_fmu_runs_the_precompensator_as_the_python_loop(case):
    """Cpre inside the controller FMU (designed in C on the model in use, redesigned at every
    accepted estimate, following the active PI; the candidates scored against the raw r) gives
    the Python loop's Cpre r, output, switching and M.E. record: the sampled design with a shared
    bank and one Cpre per PI, the continuous one per PI, under the direct and the delayed
    coupling and with the delay compensation, in which Cpre's state is part of what the FMU
    computes again (measured over these cases: y within 2.0e-8 um, Cpre r within 2.3e-8 um)."""
    from cosim.drift import load_suite, suite_scenario
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import with_overrides

    plant_case, ref, overrides = CPRE_CASES[case]
    scenario = with_overrides(suite_scenario(load_suite(), plant_case, ref, "me", plant_kind="lti"),
                              {"duration_s": 1.5, **overrides})
    assert scenario.precompensator.enabled
    python, fmu = simulate(scenario), simulate(scenario, controller_kind="fmu")
    assert python.metrics["model_updates"] >= 1
    for key in ("model_updates", "rejected_estimates"):
        assert fmu.metrics[key] == python.metrics[key], key
    a, b = python.timeseries, fmu.timeseries
    # Cpre did act: the filtered reference is not the reference
    assert np.max(np.abs(a["r_filtered_um"] - a["r_um"])) > 0.1
    for column in ("y_um", "r_filtered_um"):
        assert np.max(np.abs(a[column] - b[column])) <= 1e-6, column
    np.testing.assert_array_equal(a["controller"], b["controller"])
    for column in MODEL_COLUMNS:
        np.testing.assert_allclose(b[column], a[column], rtol=1e-4, err_msg=column)
    assert fmu.metrics["rmse_um"] == pytest.approx(python.metrics["rmse_um"], rel=1e-6)


def test_controller_fmu_design_of_cpre_follows_the_loop_an_exported_fmu_meets():
    """An exported FMU meets a master that applies v a step late: Cpre is designed for that
    delay (as the estimator pairs y with v(k-2)), unless the FMU's compensation removes it."""
    from cosim.interop.controller_fmu import design_from_scenario
    from cosim.loop.scenario import load_scenario
    from cosim.paths import SCENARIOS_DIR

    path = SCENARIOS_DIR / "sine2_me_cs_cpre.toml"
    design = design_from_scenario(load_scenario(path))
    assert (design.precompensator, design.precompensator_design) == ("shared", "sampled")
    assert design.precompensator_frequency_hz == 2.0
    assert design.precompensator_delay_samples == 1 and design.estimator_v_source == 1
    compensated = design_from_scenario(load_scenario(path), delay_compensation=True)
    assert compensated.precompensator_delay_samples == 0 and compensated.delay_compensation


@pytest.mark.parametrize("override,key", [({"estimation.estimator": "oracle"}, "estimator"),
                                          ({"estimation.dither_um": 0.01}, "dither")])
def test_controller_fmu_in_the_master_refuses_what_the_c_model_lacks(override, key):
    from cosim.drift import load_suite, suite_scenario
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import with_overrides

    scenario = with_overrides(suite_scenario(load_suite(), "gain_x1.5", "sine2", "me",
                                             plant_kind="lti"),
                              {"precompensator.enabled": False, **override})
    with pytest.raises(UserError, match=key):
        simulate(scenario, controller_kind="fmu")


def test_controller_fmu_in_the_master_takes_no_estimator_from_outside():
    from cosim.estimators.runtime import NominalEstimator
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_me_cs.toml"),
                              {"plant.kind": "lti", "duration_s": 0.1})
    with pytest.raises(UserError, match="estimator was given with the controller FMU"):
        simulate(scenario, controller_kind="fmu", estimator=NominalEstimator())


def test_the_controller_fmu_is_a_controller(tmp_path):
    from cosim.interop.fmu_controller import make_fmu_controller
    from cosim.loop import interfaces
    from cosim.loop.scenario import load_scenario
    from cosim.paths import SCENARIOS_DIR

    design = load_scenario(SCENARIOS_DIR / "sine2_cs.toml")
    controller = make_fmu_controller(design, 3, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    try:
        assert isinstance(controller, interfaces.Controller)
        assert controller.fmi_version == 3
    finally:
        controller.close()


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_the_controller_fmu_steps_through_raw_calls_and_says_what_it_refused(fmi_version):
    """The hot path calls fmpy's ctypes functions directly: the same v as fmpy's own calls, and a
    refused call (a non-finite y) raises naming the call and the time."""
    from cosim.interop.fmu_controller import make_fmu_controller
    from cosim.loop.scenario import load_scenario
    from cosim.paths import SCENARIOS_DIR

    design = load_scenario(SCENARIOS_DIR / "square_cs.toml")
    controller = make_fmu_controller(design, fmi_version, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    try:
        v = [controller.command(np.zeros(1), y) for y in (0.0, 0.5, 1.0)]
        get_real = controller._slave.getFloat64 if fmi_version == 3 else controller._slave.getReal
        assert v[-1] == get_real([controller._vr["v"]])[0]
        assert v[-1] != 0.0 and controller.active_controller in (0, 1, 2)
        with pytest.raises(ValueError, match=r"refused the call: setReal y returned status 3 at "
                                             r"t = 0\.003 s"):
            controller.command(np.zeros(1), float("nan"))
    finally:
        controller.close()
    with pytest.raises(ValueError, match="after close"):
        controller.command(np.zeros(1), 0.0)


def test_the_controller_fmu_refuses_an_unknown_predictor_and_says_so(tmp_path):
    """``predictor`` takes 0 (level) or 1 (incremental): 2 is refused when initialisation
    ends, with a log message naming the parameter; then 1 is taken."""
    from fmpy.fmi1 import FMICallException

    from hostile import controller_fmu3_slave

    slave, variables, messages = controller_fmu3_slave(tmp_path)
    vr = variables["predictor"].valueReference
    slave.setInt32([vr], [2])
    with pytest.raises(FMICallException):
        slave.exitInitializationMode()
    assert any("predictor: expected 0 (level) or 1 (incremental)" in m for m in messages)
    slave.setInt32([vr], [1])
    slave.exitInitializationMode()
    assert slave.getInt32([vr]) == [1]
    slave.terminate()
    slave.freeInstance()


def test_the_fmi3_controller_fmu_refuses_a_singular_kalman_prior_and_says_so(tmp_path):
    """The FMI 3.0 build refuses a prior and a walk std of 0 (P0 + Q singular) when
    initialisation ends, naming both and their values, as the FMI 2.0 one; the prior restored,
    it initializes."""
    from fmpy.fmi1 import FMICallException

    from hostile import controller_fmu3_slave

    slave, variables, messages = controller_fmu3_slave(tmp_path)
    prior, walk = (variables[f"kalman.{n}"].valueReference
                   for n in ("prior_std_log", "walk_std_log_per_sqrt_s"))
    slave.setFloat64([prior, walk], [0.0, 0.0])
    with pytest.raises(FMICallException):
        slave.exitInitializationMode()
    assert any("kalman.prior_std_log = 0, kalman.walk_std_log_per_sqrt_s = 0 /sqrt(s): the "
               "filter's first covariance P0 + Q is singular" in m for m in messages), messages
    slave.setFloat64([prior], [0.1])
    slave.exitInitializationMode()
    slave.terminate()
    slave.freeInstance()


@pytest.mark.parametrize("reals,message,restore", [
    ({"guard.equation_error_std_um": 0.0, "guard.noise_std_um": 0.0},
     "guard.equation_error_std_um = 0 um with guard.noise_std_um = 0 um: the evidence floor",
     {"guard.equation_error_std_um": 1e-4}),
    ({"guard.closed_loop_radius_max": 1.5}, "guard.closed_loop_radius_max = 1.5: expected 0 < "
     "radius <= 1", {"guard.closed_loop_radius_max": 0.99})])
def test_the_fmi3_controller_fmu_refuses_a_guard_tuning_that_leaves_no_guard(tmp_path, reals,
                                                                             message, restore):
    """The FMI 3.0 build refuses an evidence floor of 0 and a bank radius above 1 when
    initialisation ends, naming the parameters and their values, as the FMI 2.0 one; the value
    restored, it initializes."""
    from fmpy.fmi1 import FMICallException

    from hostile import controller_fmu3_slave

    slave, variables, messages = controller_fmu3_slave(tmp_path)
    slave.setFloat64([variables[n].valueReference for n in reals], list(reals.values()))
    with pytest.raises(FMICallException):
        slave.exitInitializationMode()
    assert any(message in m for m in messages), messages
    slave.setFloat64([variables[n].valueReference for n in restore], list(restore.values()))
    slave.exitInitializationMode()
    slave.terminate()
    slave.freeInstance()


def test_controller_fmu_as_fmi3_validates_and_has_boolean_switches(tmp_path):
    from fmpy import read_model_description

    from cosim.interop.controller_fmu import build_controller_fmu

    fmu = build_controller_fmu(tmp_path, fmi_version=3)
    validate_fmu(fmu)
    md = read_model_description(str(fmu))
    assert md.fmiVersion == "3.0"
    types = {v.name: v.type for v in md.modelVariables}
    assert types["estimation"] == types["delay_compensation"] == "Boolean"
    assert types["v"] == "Float64" and types["controller"] == "Int32"
    with zipfile.ZipFile(fmu) as zf:
        names = zf.namelist()
    assert "sources/fmi3Functions.c" in names and "sources/fmi2Functions.c" not in names
