"""The FMU adapters' hot path (:class:`cosim.fmu.plant.HotPathCalls`): the library's raw
functions, without ctypes argument types, bound once to arrays of the right C types.

Nothing converts or checks an argument on a call, so the binders check the arrays instead, and
the bound calls must give what fmpy's typed calls give, on FMI 2 and FMI 3."""

import ctypes

import numpy as np
import pytest

from cosim.fmu.plant import FMI_CALLS, FmuPlant, hot_path_calls
from cosim.plant.data import load_plant_set
from cosim.plant.interface import PlantConfig
from cosim.plant.lti import LtiPlant

H_S = 1e-3
CONFIG = PlantConfig(plants=tuple(load_plant_set().identified), switch_period_s=0.05,
                     switch_seed=3, noise_std_um=0.01, noise_seed=2)

pytestmark = pytest.mark.slow


@pytest.fixture(params=[2, 3], ids=["fmi2", "fmi3"])
def plant(request):
    with FmuPlant(CONFIG, fmi_version=request.param) as fmu_plant:
        yield fmu_plant


def _typed_reals(plant, names):
    """The reals ``names`` read through fmpy's typed slave methods."""
    slave = plant.slave
    get = slave.getFloat64 if plant.fmi_version == 3 else slave.getReal
    return list(get([plant._vr[name] for name in names]))  # noqa: SLF001


def test_the_bound_calls_step_as_the_in_process_plant_and_read_as_fmpy(plant):
    """200 steps (four redraws, noise): y, y_true and the active plant as the in-process plant
    gives them, and each read equal to fmpy's typed getter on the same instance."""
    reference = LtiPlant(CONFIG)
    v_volt = np.sin(np.arange(200) * 0.07) * 2.0
    indices = set()
    for v in v_volt:
        plant.step(float(v), H_S)
        reference.step(float(v), H_S)
        y_um, y_true_um, index = plant.read_values()
        assert [y_um, y_true_um] == _typed_reals(plant, ["y", "y_true"])
        expected = reference.read()
        assert y_um == pytest.approx(expected.y_um, abs=1e-9)
        assert y_true_um == pytest.approx(expected.y_true_um, abs=1e-9)
        assert index == expected.active_index
        indices.add(index)
    assert plant.time_s == pytest.approx(200 * H_S, abs=1e-12)
    assert len(indices) > 1  # the redraws were read


def test_the_step_is_bound_with_no_set_prior_state_true(plant):
    """fmi2DoStep's noSetFMUStatePriorToCurrentPoint is fmi2True (1); FMI 3's is a C bool true,
    followed by its four result pointers."""
    stepper = plant._do_step  # noqa: SLF001
    assert stepper.args[1] is plant._step_from_s and stepper.args[2] is plant._step_size_s  # noqa: SLF001
    flag = stepper.args[3]
    if plant.fmi_version == 3:
        assert type(flag) is ctypes.c_bool and flag.value is True
        assert len(stepper.args) == 8
    else:
        assert type(flag) is ctypes.c_int and flag.value == 1
        assert len(stepper.args) == 4


def test_fmpys_typed_functions_are_left_as_they_were(plant):
    """The hot path takes fresh function objects: the slave's own keep their argument types, so
    its typed methods (parameters, FMU state, the true model) still convert Python values."""
    calls = FMI_CALLS[plant.fmi_version]
    functions = plant.slave._functions  # noqa: SLF001
    for name in (calls.get_real, calls.set_real, calls.do_step):
        assert functions[name].argtypes, name
    hot = hot_path_calls(plant.slave, plant.fmi_version)
    assert hot.set_real is not functions[calls.set_real]
    assert hot.set_real.argtypes is None
    assert _typed_reals(plant, ["y"])  # a typed call still works


def _arrays(n_vrs=1, n_values=1, vr_type=ctypes.c_uint32, value_type=ctypes.c_double):
    return (vr_type * n_vrs)(*range(n_vrs)), (value_type * n_values)()


VRS_WORDS = "the value references must be an array of C uint32"


@pytest.mark.parametrize("binder, wrong, words", [
    ("getter_real", _arrays(vr_type=ctypes.c_int64), VRS_WORDS),
    ("getter_real", _arrays(value_type=ctypes.c_float), "the values must be an array of c_double"),
    ("getter_real", ([0], (ctypes.c_double * 1)()), VRS_WORDS),
    ("getter_real", _arrays(n_vrs=2, n_values=1), "2 value references for 1 values"),
    ("getter_integer", _arrays(value_type=ctypes.c_double), "the values must be an array of c_int"),
    ("setter_real", ((ctypes.c_uint32 * 1)(0), [0.0]), "the values must be an array of c_double"),
])
def test_a_binder_refuses_arrays_of_the_wrong_type_or_length(plant, binder, wrong, words):
    """A wrong array would be read or written as whatever the FMU takes it for: refused at
    binding, with what was expected."""
    hot = hot_path_calls(plant.slave, plant.fmi_version)
    with pytest.raises((TypeError, ValueError), match=f"^{words}$"):
        getattr(hot, binder)(*wrong)


def test_the_stepper_refuses_python_floats(plant):
    """Without argument types a Python float cannot be passed at all: the time and the step
    size are C doubles the caller sets."""
    hot = hot_path_calls(plant.slave, plant.fmi_version)
    words = r"^stepper\(\): the time and the step size must be ctypes\.c_double$"
    with pytest.raises(TypeError, match=words):
        hot.stepper(0.0, ctypes.c_double(H_S))
    with pytest.raises(TypeError, match=words):
        hot.stepper(ctypes.c_double(0.0), H_S)
