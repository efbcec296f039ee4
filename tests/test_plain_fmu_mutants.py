"""A plant FMU of its own interface (``plant.fmu_input`` / ``fmu_output``): the cases its
mutation groups (``benchmarks/mutation.py`` plain_fmu, plain_fmu_plant, plain_fmu_schema)
found untested, each against a value worked out by hand."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

import hostile
from cosim.errors import UserError
from cosim.loop.runner import simulate
from cosim.loop.scenario import (
    PlantSpec,
    _check_declared_units,
    _check_fmu_parameters,
    _listed,
    load_scenario,
)

#: what every refusal of an FMU of another interface than pzt_stage's on that path ends with
PLAIN_FMU_HINT = (" (a plant FMU of another interface runs as a plain plant: name its input "
                  "and output with plant.fmu_input and plant.fmu_output)")


def _scenario(tmp_path, text, duration=0.2, name="s.toml"):
    return hostile.square_scenario(tmp_path, text, duration, name)


def _refusal(path) -> str:
    with pytest.raises(UserError) as excinfo:
        load_scenario(path)
    return str(excinfo.value)


# --------------------------------------------------------------------------------------------
# _listed: the names a message lists


def test_listed_gives_none_for_no_names_and_at_most_twenty_then_the_count():
    names = [f"p{i}" for i in range(21)]
    assert _listed([]) == "none"
    assert _listed(["a"]) == "a"
    assert _listed(names[:20]) == ", ".join(f"p{i}" for i in range(20))  # 20: all, no count
    assert _listed(names) == ", ".join(f"p{i}" for i in range(20)) + ", ... (21 in all)"
    assert _listed(["a", "b", "c"], most=3) == "a, b, c"
    assert _listed(["a", "b", "c"], most=2) == "a, b, ... (3 in all)"


# --------------------------------------------------------------------------------------------
# _check_declared_units, on a stand-in of the gate's FmuInfo (its units: name -> (unit, SI
# base-unit exponents or None when not defined, factor))

_M = (0, 1, 0, 0, 0, 0, 0, 0)
_V = (1, 2, -3, -1, 0, 0, 0, 0)
_KG = (1, 0, 0, 0, 0, 0, 0, 0)


def _units(output_scale=None, input_scale=None, **units):
    spec = PlantSpec(fmu_path="p.fmu", fmu_input="u", fmu_output="x",
                     fmu_input_scale=input_scale, fmu_output_scale=output_scale)
    _check_declared_units(spec, SimpleNamespace(units=units), "here")


def test_the_input_is_checked_after_an_output_that_needs_nothing():
    """The output is looked at first; one without a unit, with its scale given, in um, or in a
    unit of another quantity says nothing of the input, which is still checked."""
    in_mv = ("mV", None, 1.0)
    refused = ("here: plant.fmu_input = 'u': the FMU declares it in 'mV', and the loop works "
               "with the command in V (expected plant.fmu_input_scale = 1000, mV per V)")
    for output in ({}, {"x": ("m", _M, 1.0)}, {"x": ("um", _M, 1e-6)},
                   {"x": ("kg_stage", _KG, 1.0)}, {"x": ("furlong", None, 1.0)}):
        scale = 1e6 if output and output["x"][0] == "m" else None
        with pytest.raises(UserError) as excinfo:
            _units(output_scale=scale, u=in_mv, **output)
        assert str(excinfo.value) == refused, output


def test_a_unit_neither_defined_nor_known_by_name_is_not_checked():
    """``furlong`` without a definition: not a unit of the loop's quantities as far as anyone
    can tell, so no scale is asked for (nor for its input)."""
    _units(x=("furlong", None, 1.0), u=("furlong", None, 1.0))
    _units(x=("um", None, 1.0), u=("V", None, 1.0))  # the loop's own, by name


def test_the_units_known_by_name_and_the_scales_they_take():
    """um per unit of the output, unit per V of the input: mm 1000, nm 0.001, cm 1e4, kV
    0.001; a defined unit by its factor (0.5 um: 0.5)."""
    for unit, factor, scale in (("mm", None, "1000"), ("nm", None, "0.001"), ("cm", None,
                                                                           "10000"),
                                ("half_um", 5e-7, "0.5")):
        declared = (unit, None, 1.0) if factor is None else (unit, _M, factor)
        with pytest.raises(UserError) as excinfo:
            _units(x=declared)
        assert f"(expected plant.fmu_output_scale = {scale}, um per {unit})" in \
            str(excinfo.value)
    with pytest.raises(UserError) as excinfo:
        _units(u=("kV", None, 1.0))
    assert "(expected plant.fmu_input_scale = 0.001, kV per V)" in str(excinfo.value)


# --------------------------------------------------------------------------------------------
# _check_fmu_parameters, on a stand-in of the gate's FmuInfo (variables: name -> (causality,
# type))

_VARIABLES = {"flag": ("parameter", "Boolean"), "count": ("parameter", "Integer"),
              "n32": ("parameter", "Int32"), "k": ("parameter", "Real"),
              "label": ("parameter", "String"), "u": ("input", "Real"),
              "x": ("output", "Real")}


def _parameters(**values):
    spec = PlantSpec(fmu_path="p.fmu", fmu_input="u", fmu_output="x",
                     fmu_parameters=tuple(values.items()))
    _check_fmu_parameters(spec, SimpleNamespace(variables=_VARIABLES), "here")


def _parameter_refusal(**values) -> str:
    with pytest.raises(UserError) as excinfo:
        _parameters(**values)
    return str(excinfo.value)


def test_a_boolean_parameter_takes_true_or_false_only():
    _parameters(flag=True)
    _parameters(flag=False)
    assert _parameter_refusal(flag=1) == (
        "here: plant.fmu_parameters: 'flag' is Boolean: expected true or false, got 1 "
        "(the FMU's parameters: count, flag, k, n32)")


@pytest.mark.parametrize("name", ["count", "n32"])
def test_an_integer_parameter_takes_a_32_bit_integer_to_its_limits(name):
    """-2^31 and 2^31 - 1 are the 32-bit integers' ends; one beyond either is refused."""
    _parameters(**{name: -2**31})
    _parameters(**{name: 2**31 - 1})
    _parameters(**{name: 63})  # beyond 2 * 31 (a mistake of the power for a product)
    _parameters(**{name: -63})
    kind = "Integer" if name == "count" else "Int32"
    for value in (2**31, -2**31 - 1):
        assert f"'{name}' is {kind}: expected a 32-bit integer, got {value}" in \
            _parameter_refusal(**{name: value})


def test_every_problem_is_in_one_message():
    assert _parameter_refusal(gain=1.0, label=2, x=1.0) == (
        "here: plant.fmu_parameters: 'gain' is not a variable of the FMU; 'label' is parameter "
        "String, not a Real, Integer or Boolean parameter; 'x' is output Real, not a Real, "
        "Integer or Boolean parameter (the FMU's parameters: count, flag, k, n32)")


def test_an_fmu_without_parameters_lists_none():
    spec = PlantSpec(fmu_path="p.fmu", fmu_input="u", fmu_output="x",
                     fmu_parameters=(("k", 1.0),))
    with pytest.raises(UserError) as excinfo:
        _check_fmu_parameters(spec, SimpleNamespace(variables={"u": ("input", "Real")}), "here")
    assert str(excinfo.value) == ("here: plant.fmu_parameters: 'k' is not a variable of the "
                                  "FMU (the FMU's parameters: none)")


# --------------------------------------------------------------------------------------------
# [plant] as a scenario reads it


def test_a_saturation_of_no_width_is_refused(tmp_path):
    path = _scenario(tmp_path, '[plant]\nkind = "lti"\nv_min_volt = 1.5\nv_max_volt = 1.5\n')
    assert _refusal(path) == f"{path}: plant.v_min_volt must be below plant.v_max_volt"


def test_an_fmu_path_with_the_in_process_plant_is_refused(tmp_path):
    path = _scenario(tmp_path, '[plant]\nkind = "lti"\nfmu_path = "p.fmu"\n')
    assert _refusal(path) == f'{path}: plant.fmu_path is only allowed with plant.kind = "fmu"'


@pytest.mark.parametrize("key, value", [("fmu_input_scale", "2.0"), ("fmu_output_scale", "2.0"),
                                        ("fmu_parameters", "{ k = 1 }")])
def test_the_keys_of_a_plain_plant_alone_are_refused(tmp_path, key, value):
    path = _scenario(tmp_path, f"[plant]\n{key} = {value}\n")
    assert _refusal(path) == (f"{path}: plant.{key} is only allowed with plant.fmu_input or "
                              "plant.fmu_output (a plant FMU of its own interface)")


def test_fmu_output_without_fmu_path_is_refused_by_its_name(tmp_path):
    path = _scenario(tmp_path, '[plant]\nfmu_output = "x"\n')
    assert _refusal(path) == (f"{path}: plant.fmu_output names a variable of plant.fmu_path, "
                              'which is not given (expected plant.fmu_path = "your.fmu")')


def test_a_missing_plain_plant_fmu_is_the_gates_message_alone(tmp_path):
    """An FMU the gate refuses as a whole (no file) gets no list of its variables."""
    missing = tmp_path / "absent.fmu"
    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{missing}"\nfmu_input = "u"\n')
    assert _refusal(path) == (f"{path}: plant.fmu_path = {str(missing)!r}: {missing}: no such "
                              "FMU file (expected a .fmu ZIP archive)")


@pytest.fixture(scope="module")
def fmi3_fmu():
    from cosim.fmu.build import ensure_plant_fmu

    return ensure_plant_fmu(fmi_version=3)


def test_an_fmi3_fmu_runs_as_a_plain_plant_with_its_parameters_set(tmp_path, fmi3_fmu):
    """The toolchain's FMI 3.0 plant as a plain plant (its Float64 input v, output y_true;
    fmu_parameters its Int32 active_index and Float64 gain_drift): the in-process plant G2 with
    a 5 %/s gain drift and no redraw, to rounding."""
    own = simulate(load_scenario(_scenario(
        tmp_path, f'[plant]\nfmu_path = "{fmi3_fmu}"\nfmu_input = "v"\nfmu_output = "y_true"\n'
                  "fmu_parameters = { active_index = 2, gain_drift = 0.05 }\n", duration=0.5)))
    lti = simulate(load_scenario(_scenario(
        tmp_path, '[plant]\nkind = "lti"\nswitch_period_s = 0\nactive_index = 2\n'
                  "gain_drift_per_s = 0.05\n", duration=0.5, name="lti.toml")))
    assert np.max(np.abs(lti.timeseries["y_um"])) > 10.0
    np.testing.assert_allclose(own.timeseries["y_um"], lti.timeseries["y_um"], rtol=0,
                               atol=1e-9)


def test_an_fmi3_fmus_variables_are_listed_when_a_name_is_wrong(tmp_path, fmi3_fmu):
    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{fmi3_fmu}"\nfmu_input = "u"\n'
                               'fmu_output = "y"\n')
    assert _refusal(path).endswith("variable 'u' is missing; expected a scalar Float64 variable "
                                   "with causality 'input' (its real inputs: v; real outputs: "
                                   "y, y_true)")


def test_only_fmu_output_given_takes_the_input_v(tmp_path):
    from cosim.fmu.build import ensure_plant_fmu

    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{ensure_plant_fmu()}"\n'
                               'fmu_output = "y_true"\n')
    plant = load_scenario(path).plant
    assert (plant.fmu_input, plant.fmu_output) == ("v", "y_true")


@pytest.fixture(scope="module")
def pzt_cut(tmp_path_factory):
    """The plant FMU cut down to some of its variables, each kept under its own name."""
    folder = tmp_path_factory.mktemp("pzt_cut")
    return {kept: hostile.fmu_with_only(folder, kept=kept)
            for kept in (("v", "y"), ("v", "y_true"), ("v", "y", "y_true"))}


@pytest.mark.parametrize("kept, missing", [(("v", "y"), "y_true"), (("v", "y_true"), "y")])
def test_the_pzt_stage_interface_needs_y_and_y_true(tmp_path, pzt_cut, kept, missing):
    fmu = pzt_cut[kept]
    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{fmu}"\n')
    assert _refusal(path) == (f"{path}: plant.fmu_path = {str(fmu)!r}: {fmu}: entry "
                              f"'modelDescription.xml': variable '{missing}' is missing; expected a scalar Real variable with "
                              f"causality 'output'{PLAIN_FMU_HINT}")


def test_the_pzt_stage_interface_needs_every_variable_the_run_sets(tmp_path, pzt_cut):
    """v, y and y_true are there, the 54 others not: plant_index, the 8 Real and 5 Integer
    parameters, and G1..G10's four coefficients (the ten identified plants' slots)."""
    fmu = pzt_cut[("v", "y", "y_true")]
    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{fmu}"\n')
    assert _refusal(path) == (
        f"{path}: plant.fmu_path = {str(fmu)!r}: {fmu} lacks 54 variable(s) the run sets or "
        "reads (plant_index, switch_period, noise_std, v_min, v_max, bw_alpha, ...); expected "
        f"the pzt_stage interface with 10 plant slots{PLAIN_FMU_HINT}")


# --------------------------------------------------------------------------------------------
# FmuPlant, on stand-ins of fmpy's slave and model description


class _RecordingSlave:
    """Records each setter called: (setter, value references, values)."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, setter):
        if setter not in ("setReal", "setFloat64", "setInteger", "setInt32", "setBoolean"):
            raise AttributeError(setter)
        return lambda vrs, values: self.calls.append((setter, list(vrs), list(values)))


def test_start_values_are_set_by_the_variables_type():
    """A Real (FMI 2) or Float64 (FMI 3) parameter is set as a float, even from a TOML integer;
    an Integer / Int32 as the integer, a Boolean as the boolean; each by its value reference,
    in the table's order."""
    from cosim.fmu.plant import FMI_CALLS, FmuPlant

    types = {"k": "Real", "k3": "Float64", "n": "Integer", "n3": "Int32", "on": "Boolean"}
    md = SimpleNamespace(modelVariables=[SimpleNamespace(name=name, type=kind)
                                         for name, kind in types.items()])
    plant = FmuPlant.__new__(FmuPlant)
    plant._messages, plant._log_count = [], 0
    plant._slave = slave = _RecordingSlave()
    plant._vr = {"k": 10, "k3": 11, "n": 12, "n3": 13, "on": 14}
    plant._set_start_values(md, (("on", True), ("k", 2), ("n", 7), ("k3", 1.5), ("n3", -3)))
    assert slave.calls == [("setBoolean", [14], [True]), ("setReal", [10], [2.0]),
                           ("setInteger", [12], [7]), ("setFloat64", [11], [1.5]),
                           ("setInt32", [13], [-3])]
    assert type(slave.calls[1][2][0]) is float and type(slave.calls[2][2][0]) is int


class _HotPath:
    """Stand-ins of the bound raw FMI calls of :meth:`FmuPlant.read_values` and
    :meth:`FmuPlant.step`: each returns its status from ``statuses`` (0 by default) and records
    what it was bound to read or write; a call in ``logs`` logs that message first, as an FMU's
    logger callback would."""

    def __init__(self, plant, statuses=None, logs=None):
        self.plant, self.statuses, self.logs, self.calls = plant, statuses or {}, logs or {}, []

    def _status(self, name):
        if name in self.logs:
            self.plant._messages.append(self.logs[name])
            self.plant._log_count += 1
        return self.statuses.get(name, 0)

    def get_real(self):
        out = self.plant._real_out
        self.calls.append(("get_real", len(out)))
        out[0], out[1] = 1.5, 2.5
        return self._status("get_real")

    def get_integer(self):
        self.calls.append(("get_integer", len(self.plant._int_out)))
        self.plant._int_out[0] = 3
        return self._status("get_integer")

    def set_real(self):
        self.calls.append(("set_real", len(self.plant._v_arr), self.plant._v_arr[0]))
        return self._status("set_real")

    def do_step(self):
        plant = self.plant
        self.calls.append(("do_step", plant._step_from_s.value, plant._step_size_s.value))
        return self._status("do_step")


def _stand_in(statuses=None, logs=None, recheck_s=math.inf, fmi_version=2):
    """An FmuPlant of the model identifier "stage" on stand-in calls: input scale 2, output
    scale 3 (a plain plant's binding), at t = 0.25 s."""
    import ctypes

    from cosim.fmu.plant import FMI_CALLS, FmuPlant

    plant = FmuPlant.__new__(FmuPlant)
    plant._messages, plant._log_count, plant._identifier = [], 0, "stage"
    plant._closed, plant._t_s = False, 0.25
    plant._input_scale, plant._output_scale = 2.0, 3.0
    plant._v_arr, plant._real_out, plant._int_out = [0.0], [0.0, 0.0], [0]
    plant._step_from_s, plant._step_size_s = ctypes.c_double(), ctypes.c_double()
    plant._index, plant._index_recheck_s, plant._switch_period_s = 0, recheck_s, 0.0
    plant._calls = FMI_CALLS[fmi_version]  # the refusals name the FMU version's calls
    calls = _HotPath(plant, statuses, logs)
    plant._get_real, plant._get_integer = calls.get_real, calls.get_integer
    plant._set_real, plant._do_step = calls.set_real, calls.do_step
    return plant, calls


def test_the_hot_path_scales_the_command_and_the_output():
    """The FMU's input gets 2 x v; y and y_true are 3 x its two reals; the step is one doStep
    from the plant's time, of dt; a warning (status 1) is no refusal."""
    plant, calls = _stand_in(statuses={"get_real": 1, "set_real": 1, "do_step": 1})
    assert plant.read_values() == (4.5, 7.5, 0)
    plant.step(0.75, 1e-3)
    assert calls.calls == [("get_real", 2), ("set_real", 1, 1.5), ("do_step", 0.25, 1e-3)]
    assert plant.time_s == 0.25 + 1e-3


def test_the_index_is_read_once_its_time_has_come():
    """At exactly the recheck time plant_index is read (then, without redraws, never again)."""
    plant, calls = _stand_in(recheck_s=0.25)
    assert plant.read_values() == (4.5, 7.5, 3)
    assert plant.read_values() == (4.5, 7.5, 3)
    assert [c[0] for c in calls.calls] == ["get_real", "get_integer", "get_real"]


@pytest.mark.parametrize("call, status, name, words", [
    ("get_real", 2, "fmi2GetReal", "Discard"), ("set_real", 3, "fmi2SetReal", "Error"),
    ("do_step", 4, "fmi2DoStep", "Fatal"), ("do_step", 7, "fmi2DoStep", "unknown")])
def test_a_refused_hot_path_call_is_named_with_its_status(call, status, name, words):
    plant, _ = _stand_in(statuses={call: status})
    with pytest.raises(ValueError) as excinfo:
        plant.read_values() if call == "get_real" else plant.step(0.5, 1e-3)
    assert str(excinfo.value) == (f"stage FMU refused the call: {name} failed with status "
                                  f"{status} ({words})")


@pytest.mark.parametrize("status, words", [(2, "Discard"), (4, "Fatal")])
def test_a_refused_index_read_is_named_with_its_status(status, words):
    """plant_index is read with fmi2GetInteger when its time has come: a refusal there is named
    as the other calls' are; a warning (status 1) is none."""
    plant, _ = _stand_in(statuses={"get_integer": status}, recheck_s=0.25)
    with pytest.raises(ValueError, match=rf"^stage FMU refused the call: fmi2GetInteger failed "
                                         rf"with status {status} \({words}\)$"):
        plant.read_values()
    plant, _ = _stand_in(statuses={"get_integer": 1}, recheck_s=0.25)
    assert plant.read_values() == (4.5, 7.5, 3)
    plant, _ = _stand_in(statuses={"get_integer": 3}, recheck_s=0.25,
                         logs={"get_integer": "stage: no such variable"})
    with pytest.raises(ValueError, match=r"^stage FMU refused the call: stage: no such "
                                         r"variable$"):
        plant.read_values()


def test_with_redraws_the_index_is_read_again_only_near_the_next_boundary():
    """Switch period 0.5 s, at t = 0.25 s: the read schedules the next one just before 0.5 s,
    so reads at 0.25 s and at 0.4999 s do not call the FMU again, one at 0.5 s - 1e-7 s does."""
    plant, calls = _stand_in(recheck_s=-math.inf)
    plant._switch_period_s = 0.5
    plant.read_values()
    assert plant._index_recheck_s == pytest.approx(0.5 * (1 - 1e-6), abs=1e-15)
    plant.read_values()
    plant._t_s = 0.4999
    plant.read_values()
    plant._t_s = 0.5 - 1e-7
    plant.read_values()
    assert [c[0] for c in calls.calls].count("get_integer") == 2


def test_a_refused_hot_path_call_passes_on_the_message_it_logged_not_an_older_one():
    plant, _ = _stand_in(statuses={"do_step": 3}, logs={"do_step": "stage: h must be > 0"})
    with pytest.raises(ValueError, match=r"^stage FMU refused the call: stage: h must be > 0$"):
        plant.step(0.5, 1e-3)
    plant, _ = _stand_in(statuses={"set_real": 3})
    plant._messages, plant._log_count = ["stage: an old message"], 1  # before the call
    with pytest.raises(ValueError, match=r"^stage FMU refused the call: fmi2SetReal failed with "
                                         r"status 3 \(Error\)$"):
        plant.step(0.5, 1e-3)


def test_reading_or_stepping_a_closed_plant_is_refused():
    plant, _ = _stand_in()
    plant._closed = True
    with pytest.raises(ValueError, match=r"^FmuPlant\.read\(\) after close\(\)$"):
        plant.read_values()
    with pytest.raises(ValueError, match=r"^FmuPlant\.step\(\) after close\(\)$"):
        plant.step(0.5, 1e-3)


def test_the_label_of_a_plant_without_its_fmus_identifier_is_pzt_stage():
    from cosim.fmu.plant import FmuPlant

    plant = FmuPlant.__new__(FmuPlant)
    assert plant._label() == "pzt_stage"
    plant._identifier = None
    assert plant._label() == "pzt_stage"
    plant._identifier = "stage"
    assert plant._label() == "stage"


# --------------------------------------------------------------------------------------------
# FmuPlant run in this process through a binding (a scenario runs it in a child process,
# cosim.fmu.isolated, whose calls mutmut's per-test selection does not see)

_V_SEQUENCE = [0.1, 0.25, -0.2, 0.0, 0.4, 0.4, -0.1, 0.3] * 5


def _zoh_response(model, v_volt, dt_s):
    """y (um) after each sample of (b1 s + b0) / (s^2 + a1 s + a0) held at v (exact ZOH of its
    observer-canonical form x1' = -a1 x1 + x2 + b1 u, x2' = -a0 x1 + b0 u, y = x1)."""
    from scipy.linalg import expm

    m = np.zeros((3, 3))
    m[:2, :2] = [[-model.a1, 1.0], [-model.a0, 0.0]]
    m[:2, 2] = [model.b1, model.b0]
    e = expm(m * dt_s)
    state, out = np.zeros(2), []
    for v in v_volt:
        state = e[:2, :2] @ state + e[:2, 2] * v
        out.append(state[0])
    return np.array(out)


def _stepped(plant, v_volt, dt_s=1e-3):
    values = []
    for v in v_volt:
        plant.step(v, dt_s)
        values.append(plant.read_values())
    return values


@pytest.fixture(scope="module")
def own_interface_fmu(tmp_path_factory):
    return hostile.fmu_with_only(tmp_path_factory.mktemp("own_inproc"), kept=("v", "y"),
                                 renamed={"v": "u", "y": "x"})


def _plants():
    from cosim.plant.data import load_plant_set

    return load_plant_set().identified


def test_a_bound_fmu_in_process_is_its_plant_scaled_in_and_out(own_interface_fmu):
    """The FMU of input u and output x (G4, its start values): with input scale 2 and output
    scale 3 each read is (6 G4 v, the same, 0); it has no true model."""
    from cosim.fmu.plant import FmuBinding, FmuPlant
    from cosim.plant.interface import PlantConfig

    plants = _plants()
    g4 = plants[3]
    expected = 6.0 * _zoh_response(g4, _V_SEQUENCE, 1e-3)
    with FmuPlant(PlantConfig(plants=plants), own_interface_fmu,
                  binding=FmuBinding("u", "x", 2.0, 3.0)) as plant:
        assert plant.fmi_version == 2
        values = _stepped(plant, _V_SEQUENCE)
        with pytest.raises(ValueError) as excinfo:
            plant.true_model()
    assert np.max(np.abs(expected)) > 0.1
    np.testing.assert_allclose([y for y, _, _ in values], expected, rtol=1e-9, atol=1e-12)
    assert all(y_true == y and index == 0 for y, y_true, index in values)
    assert str(excinfo.value) == ("true_model(): a plant FMU run through plant.fmu_input / "
                                  "fmu_output has no known linear model (only the pzt_stage "
                                  "interface gives one)")


def test_a_bound_fmi3_fmu_in_process_takes_its_parameters(fmi3_fmu):
    """The FMI 3.0 plant bound to v and y_true, its Int32 active_index set to 2 and its Float64
    v_max to 1e3 (no saturation reached): G2's exact ZOH response."""
    from cosim.fmu.plant import FmuBinding, FmuPlant
    from cosim.plant.interface import PlantConfig

    plants = _plants()
    binding = FmuBinding("v", "y_true", parameters=(("active_index", 2), ("v_max", 1e3)))
    with FmuPlant(PlantConfig(plants=plants), fmi3_fmu, binding=binding) as plant:
        assert plant.fmi_version == 3
        values = _stepped(plant, _V_SEQUENCE)
    np.testing.assert_allclose([y for y, _, _ in values],
                               _zoh_response(plants[1], _V_SEQUENCE, 1e-3), rtol=1e-9,
                               atol=1e-12)


def test_the_default_fmu_is_the_fmi2_build():
    from cosim.fmu.plant import FmuPlant
    from cosim.plant.interface import PlantConfig

    with FmuPlant(PlantConfig(plants=_plants())) as plant:
        assert plant.fmi_version == 2


def test_an_fmu_with_fewer_plant_slots_than_the_configuration_is_refused(tmp_path):
    from cosim.fmu.plant import FmuPlant
    from cosim.plant.interface import PlantConfig

    fmu = hostile.fmu_with_only(tmp_path, kept=("v", "y", "y_true", "G1.b1"))
    with pytest.raises(ValueError) as excinfo:
        FmuPlant(PlantConfig(plants=_plants()[:2], active_index=1), fmu)
    assert str(excinfo.value) == (f"{fmu}: the FMU has 1 plant slots, the configuration 2 "
                                  "plants (build it with plants=...)")


@pytest.fixture(scope="module")
def stage_fmus(tmp_path_factory):
    """The foreign stage FMU (tests/test_plain_fmu_foreign.py) with a GUID not its binary's,
    and with an initialization it refuses."""
    from test_plain_fmu_foreign import build_stage_fmu

    folder = tmp_path_factory.mktemp("stages")
    return {"guid": build_stage_fmu(folder, "guid", guid="{00000000-0000-0000-0000-0000000000"
                                                         "00}"),
            "init": build_stage_fmu(folder, "init", defines=("FAIL_INIT",))}


def test_an_fmu_that_will_not_instantiate_is_named_by_its_identifier_with_its_log(stage_fmus):
    from cosim.fmu.plant import FmuBinding, FmuPlant
    from cosim.plant.interface import PlantConfig

    with pytest.raises(ValueError) as excinfo:
        FmuPlant(PlantConfig(plants=_plants()), stage_fmus["guid"], binding=FmuBinding("u", "x"))
    message = str(excinfo.value)
    assert message.startswith("stage FMU could not be instantiated and initialized: ")
    assert message.endswith(" (the FMU's log: stage: GUID does not match the binary)")
    with pytest.raises(ValueError, match=r"^stage FMU refused the call: stage: the calibration "
                                         r"table is missing$"):
        FmuPlant(PlantConfig(plants=_plants()), stage_fmus["init"], binding=FmuBinding("u", "x"))


def test_the_true_model_of_the_pzt_stage_interface_is_its_active_plant_drifted():
    """G3 with a gain drift of 0.1 /s at t = 0.5 s: b1 and b0 times 1.05, a1 and a0 as they
    are, named G3."""
    from cosim.fmu.plant import FmuPlant
    from cosim.plant.interface import PlantConfig

    plants = _plants()
    with FmuPlant(PlantConfig(plants=plants, active_index=3, gain_drift_per_s=0.1)) as plant:
        for _ in range(500):
            plant.step(0.0, 1e-3)
        model = plant.true_model()
    g3 = plants[2]
    assert model.name == "G3"
    assert model.b1 == pytest.approx(g3.b1 * 1.05, rel=1e-12)
    assert model.b0 == pytest.approx(g3.b0 * 1.05, rel=1e-12)
    assert (model.a1, model.a0) == (g3.a1, g3.a0)


# --------------------------------------------------------------------------------------------
# plant.fmu_parameters as cosim.schema reads and writes it


def test_toml_value_writes_tables_strings_and_keys_as_toml_does():
    from cosim.schema import toml_value

    assert toml_value({}) == "{}"
    assert toml_value({"k": 1.4, "Spring-2_c": 2, "on": True, "spring.c": 0.5, "a b": False}) \
        == '{ k = 1.4, Spring-2_c = 2, on = true, "spring.c" = 0.5, "a b" = false }'
    assert toml_value({"K": 1}) == "{ K = 1 }"  # upper case is bare too
    assert toml_value('C:\\a "b"') == '"C:\\\\a \\"b\\""'
    import tomllib

    assert tomllib.loads("x = " + toml_value('C:\\a "b"'))["x"] == 'C:\\a "b"'


def test_value_table_names_a_nested_entry_by_its_dotted_name():
    from cosim.schema import value_table

    assert value_table({"spring": {"c": 2, "d": {"on": True}}, "k": 1.5}, "here", "p") == \
        {"spring.c": 2, "spring.d.on": True, "k": 1.5}
    with pytest.raises(UserError) as excinfo:
        value_table({"spring": {"c": "stiff"}}, "here", "plant.fmu_parameters")
    assert str(excinfo.value) == ("here: plant.fmu_parameters.spring.c = 'stiff': expected a "
                                  "number, got str")
    with pytest.raises(UserError) as excinfo:
        value_table([1], "here", "plant.fmu_parameters")
    assert str(excinfo.value) == ("here: plant.fmu_parameters = [1]: expected a table of names "
                                  "to numbers or booleans, got list")


def test_the_pzt_stage_interface_in_process_needs_y_true(pzt_cut):
    """Without a binding the gate asks for y and y_true (before the plant slots are counted)."""
    from cosim.fmu.plant import FmuPlant
    from cosim.plant.interface import PlantConfig

    with pytest.raises(UserError, match=r"variable 'y_true' is missing; expected a scalar Real "
                                        r"variable with causality 'output'$"):
        FmuPlant(PlantConfig(plants=_plants()), pzt_cut[("v", "y")])


def test_an_instantiation_that_fails_without_a_log_message_says_only_why(monkeypatch):
    """fmpy's exception, nothing more, when the FMU logged nothing."""
    from cosim.fmu.build import ensure_plant_fmu
    from cosim.fmu.plant import FmuBinding, FmuPlant
    from cosim.plant.interface import PlantConfig

    def refuse(self, md):
        raise RuntimeError("Failed to instantiate model")

    monkeypatch.setattr(FmuPlant, "_instantiate", refuse)
    with pytest.raises(ValueError) as excinfo:
        FmuPlant(PlantConfig(plants=_plants()), ensure_plant_fmu(), binding=FmuBinding())
    assert str(excinfo.value) == ("pzt_stage FMU could not be instantiated and initialized: "
                                  "Failed to instantiate model")


def test_the_true_model_of_a_closed_plant_is_refused():
    from cosim.fmu.plant import FmuPlant
    from cosim.plant.interface import PlantConfig

    plant = FmuPlant(PlantConfig(plants=_plants()))
    plant.close()
    with pytest.raises(ValueError, match=r"^FmuPlant\.true_model\(\) after close\(\)$"):
        plant.true_model()


@pytest.mark.parametrize("call, name", [("do_step", "fmi3DoStep"), ("set_real", "fmi3SetFloat64"),
                                        ("get_real", "fmi3GetFloat64")])
def test_an_fmi3_fmus_refused_call_names_the_fmi3_call(call, name):
    """A hot-path refusal names the call of the FMU's own FMI version (fmi3DoStep for an FMI 3
    FMU, not fmi2DoStep), through step() and read_values() themselves."""
    plant, _ = _stand_in(statuses={call: 3}, fmi_version=3)
    with pytest.raises(ValueError) as excinfo:
        plant.read_values() if call == "get_real" else plant.step(0.5, 1e-3)
    assert str(excinfo.value) == f"stage FMU refused the call: {name} failed with status 3 (Error)"
