"""FMI conformance of the plant and controller FMUs where an audit found them wanting: a failed
initialization reported as one, initial unknowns computed from the knowns in Initialization
Mode, all-or-nothing sets of several values, and redraws before t = 0 in model exchange."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    from cosim.fmu.build import build_plant_fmu
    from cosim.interop.controller_fmu import build_controller_fmu, default_design

    root = tmp_path_factory.mktemp("fmus")
    compensated = dataclasses.replace(default_design(), delay_compensation=True)
    return {
        "plant2": build_plant_fmu(root / "p2"),
        "plant3": build_plant_fmu(root / "p3", fmi_version=3),
        "controller2": build_controller_fmu(root / "c2", default_design()),
        "compensated3": build_controller_fmu(root / "c3", compensated, fmi_version=3),
    }


def _enter_initialization(instance, fmi3: bool, start_time_s: float = 0.0,
                          stop_time_s: float | None = None) -> None:
    """Into Initialization Mode, an FMI 2 instance by way of fmi2SetupExperiment (a slave or a
    model-exchange instance, instantiated or reset)."""
    if fmi3:
        instance.enterInitializationMode(startTime=start_time_s, stopTime=stop_time_s)
    else:
        instance.setupExperiment(startTime=start_time_s, stopTime=stop_time_s)
        instance.enterInitializationMode()


class _Instance:
    """An FMU instance in Initialization Mode (FMI 2 or 3, co-simulation), the variables by
    name, its log messages kept."""

    def __init__(self, path, tmp_path, start_time_s: float = 0.0,
                 stop_time_s: float | None = None):
        self.md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.fmi3 = self.md.fmiVersion.startswith("3")
        cls = FMU3Slave if self.fmi3 else FMU2Slave
        self.log: list[str] = []
        self.slave = cls(guid=self.md.guid, unzipDirectory=extract(str(path), str(tmp_path)),
                         modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="i")
        if self.fmi3:
            self.slave.instantiate(loggingOn=True,
                                   logMessage=lambda *a: self.log.append(str(a[-1])))
        else:
            self.slave.instantiate(loggingOn=True)
        _enter_initialization(self.slave, self.fmi3, start_time_s, stop_time_s)

    def real(self, *names):
        get = self.slave.getFloat64 if self.fmi3 else self.slave.getReal
        return get([self.vr[n] for n in names])

    def set_real(self, values: dict):
        put = self.slave.setFloat64 if self.fmi3 else self.slave.setReal
        put([self.vr[n] for n in values], list(values.values()))

    def integer(self, *names):
        get = self.slave.getInt32 if self.fmi3 else self.slave.getInteger
        return get([self.vr[n] for n in names])

    def set_integer(self, values: dict):
        put = self.slave.setInt32 if self.fmi3 else self.slave.setInteger
        put([self.vr[n] for n in values], list(values.values()))

    def exit_status(self) -> int:
        if self.fmi3:
            return self.slave.fmi3ExitInitializationMode(self.slave.component)
        return self.slave.fmi2ExitInitializationMode(self.slave.component)


def test_a_controller_whose_initialization_fails_says_so(fmus, tmp_path):
    """The model logged that no pre-compensator exists for these gains, yet its exit from
    Initialization Mode returned OK, and the instance then output v = 0 for a 10 um step."""
    c = _Instance(fmus["controller2"], tmp_path)
    c.set_integer({"precompensator": 1, "ref_kind": 2})
    c.set_real({"kp_f": 0.0, "ki_f": 0.0})
    with pytest.raises(Exception, match="status 3"):  # fmi2Error, raised by fmpy
        c.exit_status()


@pytest.mark.parametrize("name", ["plant2", "plant3"])
def test_the_plants_initial_unknowns_follow_the_parameters_set_in_initialization_mode(
        fmus, tmp_path, name):
    """plant_index and the derivatives were those of the start values until the exit."""
    p = _Instance(fmus[name], tmp_path)
    p.set_real({"switch_period": 0.5, "noise_std": 0.05, "v": 2.0})
    p.set_integer({"switch_seed": 3, "noise_seed": 7})
    before = p.integer("plant_index") + p.real("y", "der(y_true)", "der(x2)")
    assert p.exit_status() == 0
    after = p.integer("plant_index") + p.real("y", "der(y_true)", "der(x2)")
    assert before == after and before[0] != 4 and before[1] != 0.0


def test_a_compensating_controller_shows_v0_in_initialization_mode(fmus, tmp_path):
    """Its v after initialization is sample 0's from the inputs then; in Initialization Mode
    it read 0 and changed at the exit with no input changed."""
    c = _Instance(fmus["compensated3"], tmp_path)
    c.set_integer({"ref_kind": 2})
    c.set_real({"step_final": 10.0, "step_time": 0.0, "y": 0.5})
    v_init = c.real("v")[0]
    assert c.exit_status() == 0
    assert v_init == c.real("v")[0] and v_init > 0.1


@pytest.mark.parametrize("name", ["plant2", "controller2"])
def test_a_refused_set_of_several_values_writes_none_of_them(fmus, tmp_path, name):
    i = _Instance(fmus[name], tmp_path)
    first = "v" if name == "plant2" else "y"
    before = i.real(first)[0]
    put = i.slave.setReal
    with pytest.raises(Exception):
        put([i.vr[first], 9999], [3.0, 1.0])  # the second value reference does not exist
    assert i.real(first)[0] == before


@pytest.mark.parametrize("fmi_type", ["ModelExchange", "CoSimulation"])
def test_redraws_before_t_0_happen_in_both_interfaces(fmus, fmi_type):
    """A negative start time: the redraw interval was a negative double cast to an unsigned
    integer (undefined in C), and model exchange then scheduled its next event at 9.2e18 s."""
    rows = simulate_fmu(str(fmus["plant2"]), fmi_type=fmi_type, start_time=-1.0, stop_time=1.0,
                        output_interval=1e-3,
                        start_values={"switch_period": 0.5, "switch_seed": 3, "v": 1.0},
                        output=["plant_index"])
    index = np.asarray(rows["plant_index"])
    changes = rows["time"][1:][np.diff(index) != 0]
    assert len(changes) >= 2 and np.min(changes) < 0.0


@pytest.mark.parametrize("name", ["plant2", "plant3"])
def test_debug_logging_of_named_categories_logs_only_those(fmus, tmp_path, name):
    """With categories named, only those may be logged (FMI 2.0 / 3.0 setDebugLogging): the
    redraws' logEvents came through a call that asked for logStatusError alone."""
    messages = []
    md = read_model_description(str(fmus[name]))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmi3 = md.fmiVersion.startswith("3")
    cls = FMU3Slave if fmi3 else FMU2Slave
    slave = cls(guid=md.guid, unzipDirectory=extract(str(fmus[name]), str(tmp_path)),
                modelIdentifier=md.coSimulation.modelIdentifier, instanceName="i")
    if fmi3:
        slave.instantiate(loggingOn=True, logMessage=lambda *a: messages.append(a))
    else:
        import fmpy.fmi2 as fmi2

        def logger(environment, instance, status, category, message):
            messages.append((category.decode(), message.decode()))

        slave.callbacks = fmi2.fmi2CallbackFunctions()
        slave.callbacks.logger = fmi2.fmi2CallbackLoggerTYPE(logger)
        slave.callbacks.allocateMemory = fmi2.fmi2CallbackAllocateMemoryTYPE(fmi2.calloc)
        slave.callbacks.freeMemory = fmi2.fmi2CallbackFreeMemoryTYPE(fmi2.free)
        slave.instantiate(loggingOn=True, callbacks=slave.callbacks)
    slave.setDebugLogging(True, ["logStatusError"])
    put = slave.setFloat64 if fmi3 else slave.setReal
    put([vr["switch_period"]], [0.01])
    if fmi3:
        slave.enterInitializationMode(startTime=0.0)
    else:
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
    slave.exitInitializationMode()
    for k in range(5):
        slave.doStep(k * 0.01, 0.01)
    text = " ".join(str(m) for m in messages)
    assert "redraw" not in text
    slave.setDebugLogging(True, [])  # none named: every category
    for k in range(5, 10):
        slave.doStep(k * 0.01, 0.01)
    assert "redraw" in " ".join(str(m) for m in messages)
    # a name that is no category is refused, the settings kept (it turned every message off,
    # the errors too)
    with pytest.raises(Exception, match="status 3"):
        slave.setDebugLogging(True, ["logEvents", "bogusCategory"])
    assert 'category "bogusCategory" refused: expected logEvents or logStatusError' in str(
        messages[-1])
    count = len(messages)
    for k in range(10, 15):
        slave.doStep(k * 0.01, 0.01)
    assert any("redraw" in str(m) for m in messages[count:])


def _stepping(instance) -> None:
    assert instance.exit_status() == 0
    step = instance.slave.doStep
    if instance.fmi3:
        step(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
    else:
        step(currentCommunicationPoint=0.0, communicationStepSize=1e-3)


@pytest.mark.parametrize("name", ["plant2", "plant3", "controller2", "compensated3"])
def test_a_corrupted_fmu_state_is_refused_and_the_instance_left_as_it_was(fmus, tmp_path, name):
    """A deserialized state was copied in as it came: a plant index of 1000000 then indexed the
    plant table out of bounds (an address-sanitizer SEGV in the step).  Every int32 of the
    state equal to the plant's active index (or the controller's 1, its active controller
    after a switch, and counters) is set to 1000000, then the mode to an unknown one: both are
    refused by the deserialization, and a state taken before still restores."""
    import struct

    i = _Instance(fmus[name], tmp_path)
    if name.startswith("plant"):  # redrawn: the active index parameter is then unused
        i.set_real({"switch_period": 0.5})
        i.set_integer({"switch_seed": 5})
    _stepping(i)
    value = i.integer("plant_index")[0] if name.startswith("plant") else 1
    if name.startswith("plant"):
        assert value not in (1, 4, 10, 16)  # n_plants, active_index, bw_substeps, redraw_state
    s = i.slave
    state = s.getFMUState() if i.fmi3 else s.getFMUstate()
    blob = bytearray(s.serializeFMUState(state) if i.fmi3 else s.serializeFMUstate(state))
    header = 8
    corrupted = bytearray(blob)
    hits = 0
    for offset in range(header + 24, len(blob) - 3, 4):
        if struct.unpack_from("<i", blob, offset)[0] == value:
            struct.pack_into("<i", corrupted, offset, 1000000)
            hits += 1
    assert hits > 0
    unknown_mode = bytearray(blob)
    struct.pack_into("<I", unknown_mode, header + 8, 3)  # two modes at once
    deserialize = s.deserializeFMUState if i.fmi3 else s.deSerializeFMUstate
    for bad in (corrupted, unknown_mode):
        with pytest.raises(Exception, match="status 3"):
            deserialize(bytes(bad))
    if i.fmi3:  # (fmpy keeps an FMI 2 instance's messages to itself)
        why = "a plant index out of range" if name.startswith("plant") else "not a state"
        assert sum("not a state of this FMU" in m for m in i.log) == 2
        assert any(why in m for m in i.log)
    restored = deserialize(bytes(blob))
    (s.setFMUState if i.fmi3 else s.setFMUstate)(restored)


@pytest.mark.parametrize("name", ["plant2", "plant3"])
def test_a_step_far_beyond_the_redraw_schedules_reach_is_refused_not_hung(fmus, tmp_path, name):
    """At t = 1e17 s with a 1 ms redraw period, t / period (1e20) overflowed the interval's
    int64 (undefined in C) and the step's walk over the boundaries never advanced: a hang.  It
    is now refused with a message (run in a child process: a hang must fail the test, not hold
    it)."""
    import subprocess
    import sys

    code = f"""
import sys
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_fmu_conformance import _Instance
i = _Instance({str(fmus[name])!r}, {str(tmp_path)!r}, start_time_s=1e17)
s = i.slave
i.set_real({{"switch_period": 1e-3}})
assert i.exit_status() == 0
try:
    s.doStep(currentCommunicationPoint=1e17, communicationStepSize=1e-3)
except Exception as exc:
    print("refused", exc, i.log[-1:] if i.fmi3 else "")
else:
    print("stepped")
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)
    assert "refused" in result.stdout, result.stdout + result.stderr
    if name == "plant3":
        assert "beyond 2^52 plant redraw periods of 0.001 s" in result.stdout


@pytest.mark.parametrize("name", ["plant2", "plant3"])
def test_a_redraw_boundary_whose_quotient_rounds_below_it_is_crossed_not_hung(fmus, tmp_path,
                                                                              name):
    """At t = 32768.005 s with a 1 ms redraw period (interval 32768005, within 2^52), the
    boundary's t / period rounds to 32768004.999999996, which the 1e-9 tolerance does not
    reach: the step's walk over the boundaries stayed on it for ever (co-simulation), and model
    exchange scheduled its next time event at the current time (CVode: "tout too close to t0").
    Both now cross it, the redraw there at t = 32768.005 s (run in a child process: a hang must
    fail the test, not hold it)."""
    import subprocess
    import sys

    code = f"""
from fmpy import simulate_fmu
t0 = 32768.0045
for kind in ("CoSimulation", "ModelExchange"):
    r = simulate_fmu({str(fmus[name])!r}, fmi_type=kind, start_time=t0, stop_time=t0 + 0.002,
                     step_size=1e-3, output_interval=1e-3, output=["plant_index"],
                     start_values={{"v": 1.0, "switch_period": 1e-3, "switch_seed": 0}})
    print(kind, r["time"][-1], [int(i) for i in r["plant_index"]])
"""
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120, cwd=tmp_path)
    lines = result.stdout.splitlines()
    assert len(lines) == 2, result.stdout + result.stderr
    from cosim.plant.counter_rng import STREAM_REDRAW, redraw_index, stream_key

    key = stream_key(0, STREAM_REDRAW)
    expected = [redraw_index(key, j, 10) for j in (32768004, 32768005, 32768006)]
    assert expected[0] != expected[1]  # a redraw at the boundary
    assert lines[0] == f"CoSimulation 32768.0065 {expected}"
    assert lines[1].startswith("ModelExchange 32768.0065")


@pytest.mark.parametrize("name", ["plant2", "plant3"])
def test_reading_a_derivative_changes_nothing(fmus, tmp_path, name):
    """A get of der(y_true) carried the Bouc-Wen state h to the voltage set then: a master that
    reads every variable while it iterates on the input (v = 15 V tried, then 5 V stepped)
    changed the run (after 20 steps y_true 25.078 against 24.922)."""
    runs = []
    for reads in (False, True):
        i = _Instance(fmus[name], tmp_path / f"{name}{reads}")
        i.set_real({"bw_alpha": 0.2, "bw_beta": 0.02, "bw_gamma": 0.02})
        assert i.exit_status() == 0
        t = 0.0
        for k in range(20):
            if reads:
                i.set_real({"v": 15.0 if k % 2 else -15.0})
                i.real("der(y_true)", "der(x2)")
            i.set_real({"v": 5.0})
            i.slave.doStep(currentCommunicationPoint=t, communicationStepSize=1e-3)
            t += 1e-3
        runs.append(i.real("y_true", "hysteresis"))
    assert runs[0] == runs[1] and runs[0][1] != 0.0


def test_the_fmi3_controller_answers_its_declared_time(fmus, tmp_path):
    """Its model description declares `time` (value reference 0), as the plant's does; a get
    of it was refused as an unknown value reference."""
    c = _Instance(fmus["compensated3"], tmp_path)
    assert c.exit_status() == 0
    c.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)
    assert c.slave.getFloat64([0]) == [1e-3]


@pytest.mark.parametrize("name", ["controller2", "compensated3"])
def test_the_co_simulation_controller_refuses_to_be_model_exchange(fmus, tmp_path, name):
    """Its model description declares co-simulation alone; instantiated as model exchange it
    returned an instance whose calls did nothing."""
    from fmpy.fmi2 import FMU2Model
    from fmpy.fmi3 import FMU3Model

    md = read_model_description(str(fmus[name]))
    cls = FMU3Model if md.fmiVersion.startswith("3") else FMU2Model
    model = cls(guid=md.guid, unzipDirectory=extract(str(fmus[name]), str(tmp_path)),
                modelIdentifier=md.coSimulation.modelIdentifier, instanceName="me")
    with pytest.raises(Exception, match="instantiate|NULL|failed"):
        model.instantiate()


@pytest.mark.parametrize("name", ["controller2", "compensated3"])
def test_the_controllers_reference_starts_at_the_experiments_start_time(fmus, name):
    """A step at 0.5 s, the experiment started at 0.5 s: the reference was computed at k T from
    0 whatever the start time, so it rose at 1.0 s (and a loop started at t0 != 0 fell out of
    step with the plant's redraws and drift, which use absolute time)."""
    rows = simulate_fmu(str(fmus[name]), start_time=0.5, stop_time=0.6, output_interval=1e-3,
                        start_values={"ref_kind": 2, "step_time": 0.55, "step_final": 10.0},
                        output=["r_used"])
    risen = rows["time"][np.asarray(rows["r_used"]) == 10.0]
    assert risen.size and 0.549 < risen[0] < 0.553


@pytest.mark.parametrize("name", ["plant2", "plant3", "controller2", "compensated3"])
def test_the_outputs_declare_no_direct_feedthrough(fmus, name):
    """No output depends on an input at a communication point (the plant's on its state x1,
    the controller's are computed in its step); undeclared, they read as depending on every
    known, which made the closed loop v -> y -> v look like an algebraic loop to masters that
    read dependencies."""
    md = read_model_description(str(fmus[name]))
    by_name = {v.name: v for v in md.modelVariables}
    inputs = {v.name for v in md.modelVariables if v.causality == "input"}
    assert md.outputs
    for unknown in md.outputs:
        assert unknown.dependencies is not None, unknown.variable.name
        names = {d.name for d in unknown.dependencies}
        assert not names & inputs, unknown.variable.name
    if name.startswith("plant"):
        y = next(u for u in md.outputs if u.variable.name == "y")
        assert [d.name for d in y.dependencies] == ["y_true"] and by_name["y_true"]


@pytest.mark.parametrize("name", ["plant3", "compensated3"])
def test_a_state_taken_while_parameters_are_being_set_restores(fmus, tmp_path, name):
    """Before initialization the parameters may pass through an invalid combination (FMI lets
    them be set in any order): a state taken then (n_plants 2 below the default active index,
    a horizon of 2 below the default 3 slots) is a legitimate one and restores; the check of
    the parameters comes at the exit from Initialization Mode."""
    i = _Instance(fmus[name], tmp_path)
    if name.startswith("plant"):
        i.set_integer({"n_plants": 2})
    else:
        i.set_integer({"horizon_samples": 2})
    s = i.slave
    state = s.getFMUState()
    s.setFMUState(state)
    s.setFMUState(s.deserializeFMUState(s.serializeFMUState(state)))
    if name.startswith("plant"):
        i.set_integer({"active_index": 1})
    else:
        i.set_integer({"slots": 2})
    assert i.exit_status() == 0


def test_the_fmi3_state_derivatives_in_initialization_mode_follow_the_knowns_set_there(
        fmus, tmp_path):
    """fmi3GetContinuousStateDerivatives, which FMI 3 allows in Initialization Mode, read the
    instance as it was before its initialization: the derivatives of the start values' plant
    (G4), not of the plant the parameters set there select (active_index 7, or the redraw
    schedule's first plant), while a get of der(y_true) and der(x2) gave the selected one's."""
    import ctypes

    from fmpy.fmi3 import FMU3Model

    path = fmus["plant3"]
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    for case, (reals, integers) in enumerate([({"v": 1.0}, {"active_index": 7}),
                                              ({"v": 1.0, "switch_period": 0.5},
                                               {"switch_seed": 3})]):
        model = FMU3Model(guid=md.guid, unzipDirectory=extract(str(path), str(tmp_path / str(case))),
                          modelIdentifier=md.modelExchange.modelIdentifier, instanceName="me")
        model.instantiate()
        model.enterInitializationMode(startTime=0.0)
        model.setFloat64([vr[n] for n in reals], list(reals.values()))
        model.setInt32([vr[n] for n in integers], list(integers.values()))
        dx = np.zeros(2)
        pointer = dx.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        model.getContinuousStateDerivatives(pointer, 2)
        in_initialization = dx.copy()
        declared = model.getFloat64([vr["der(y_true)"], vr["der(x2)"]])
        model.exitInitializationMode()
        model.getContinuousStateDerivatives(pointer, 2)
        assert list(in_initialization) == declared == list(dx), case
        # not G4's (b1 = 148.9, b0 = 3.2e5 at v = 1 V from rest)
        assert in_initialization[0] != 148.9, case
        model.terminate()
        model.freeInstance()


@pytest.mark.parametrize("name", ["plant2", "plant3"])
def test_a_state_of_the_other_interface_is_refused(fmus, tmp_path, name):
    """A state taken by a model-exchange instance (in Event Mode) was set into a co-simulation
    instance of the same FMU, and one taken in Step Mode into a model-exchange instance: each
    was accepted, and the instance was then in a mode its interface never leaves (the
    co-simulation one refused every step after, as an illegal call sequence)."""
    from fmpy.fmi2 import FMU2Model
    from fmpy.fmi3 import FMU3Model

    path = fmus[name]
    md = read_model_description(str(path))
    fmi3 = md.fmiVersion.startswith("3")
    cs = _Instance(path, tmp_path / "cs")
    assert cs.exit_status() == 0
    model = (FMU3Model if fmi3 else FMU2Model)(
        guid=md.guid, unzipDirectory=extract(str(path), str(tmp_path / "me")),
        modelIdentifier=md.modelExchange.modelIdentifier, instanceName="me")
    model.instantiate()
    _enter_initialization(model, fmi3)
    model.exitInitializationMode()

    def state_of(instance):
        s = instance.getFMUState() if fmi3 else instance.getFMUstate()
        return s, bytes(instance.serializeFMUState(s) if fmi3 else instance.serializeFMUstate(s))

    me_state, me_bytes = state_of(model)
    cs_state, cs_bytes = state_of(cs.slave)
    for target, state, blob in ((cs.slave, me_state, me_bytes), (model, cs_state, cs_bytes)):
        with pytest.raises(Exception, match="status 3"):
            (target.setFMUState if fmi3 else target.setFMUstate)(state)
        with pytest.raises(Exception, match="status 3"):
            (target.deserializeFMUState if fmi3 else target.deSerializeFMUstate)(blob)
    if fmi3:
        assert any("other interface" in m for m in cs.log)
    cs.slave.doStep(currentCommunicationPoint=0.0, communicationStepSize=1e-3)  # as it was


@pytest.mark.parametrize("name", ["plant2", "plant3", "controller2", "compensated3"])
def test_a_step_past_the_defined_stop_time_is_refused(fmus, tmp_path, name):
    """With a stop time defined (fmi2SetupExperiment, fmi3EnterInitializationMode) FMI has the
    FMU return an error when the importer computes past it, as the Modelica Association's
    Reference FMUs do; these FMUs ignored the stop time and stepped on.  Steps up to it (their
    sum rounded) are taken, the one past it refused with a message, the instance as it was."""
    instance = _Instance(fmus[name], tmp_path, start_time_s=0.5, stop_time_s=0.51)
    slave, log, fmi3 = instance.slave, instance.log, instance.fmi3
    slave.exitInitializationMode()
    t = 0.5
    for _ in range(10):  # t accumulates the steps' rounding, as a master's does
        slave.doStep(currentCommunicationPoint=t, communicationStepSize=1e-3)
        t += 1e-3
    with pytest.raises(Exception, match="status 3"):
        slave.doStep(currentCommunicationPoint=t, communicationStepSize=1e-3)
    if fmi3:
        assert any("past the stop time 0.51" in m for m in log)
        assert slave.getFloat64([0]) == pytest.approx([0.51])
    # without a stop time the same steps go on (fmpy's simulate_fmu defines one: its run ends
    # there)
    rows = simulate_fmu(str(fmus[name]), start_time=0.5, stop_time=0.51, output_interval=1e-3)
    assert rows["time"][-1] == pytest.approx(0.51)
    slave.reset()
    _enter_initialization(slave, fmi3, start_time_s=0.5)
    slave.exitInitializationMode()
    for k in range(12):
        slave.doStep(currentCommunicationPoint=0.5 + k * 1e-3, communicationStepSize=1e-3)


@pytest.mark.parametrize("name", ["plant2", "plant3"])
def test_a_step_ending_less_than_half_a_step_past_the_stop_time_is_taken(fmus, tmp_path, name):
    """A master that sums its time (t += h) drifts from k h: over 7.2e7 steps of 50 us it ends
    5e-6 s past a stop time of 3600 s, a tenth of its step, where a tolerance of 1e-9 of the
    stop time (3.6e-6 s) refused its last step.  Past the stop time by less than half the step
    is rounding and taken; by a whole step, refused (the test above)."""
    instance = _Instance(fmus[name], tmp_path, start_time_s=0.5, stop_time_s=0.51)
    instance.slave.exitInitializationMode()
    for k in range(9):
        instance.slave.doStep(currentCommunicationPoint=0.5 + k * 1e-3, communicationStepSize=1e-3)
    t = 0.5 + 9e-3
    instance.slave.doStep(currentCommunicationPoint=t, communicationStepSize=1.4e-3)  # 0.4 ms past
    with pytest.raises(Exception, match="status 3"):
        instance.slave.doStep(currentCommunicationPoint=t + 1.4e-3, communicationStepSize=1e-4)
