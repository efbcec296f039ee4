"""The plant FMU as a :class:`cosim.plant.interface.Plant`, stepped through fmpy's slaves.

:class:`FmuPlant` runs an FMI 2.0 (``FMU2Slave``) or FMI 3.0 (``FMU3Slave``) co-simulation FMU:
the version is read from the model description and the calls come from :data:`FMI_CALLS`
(``fmi2GetReal`` / ``fmi3GetFloat64``, ...); both give the same numbers (the same C model).
It extracts the FMU once, looks its value references up once, sets the
parameters from a :class:`cosim.plant.interface.PlantConfig` and then only sets ``v``, calls
``fmi2DoStep`` and gets ``y``, ``y_true`` and ``plant_index`` per step.  Its semantics are
those of :class:`cosim.plant.lti.LtiPlant` (see that module), to rounding (~1e-12 relative).
A call the FMU refuses (``fmi2Error``) raises ``ValueError`` with the FMU's log message.
The FMU file passes :func:`cosim.fmu.gate.safe_extract_fmu` (the foreign-FMU gate) before any
of its code is loaded; a missing, malformed or hostile archive raises ``UserError`` from there.
FMU state: :meth:`FmuPlant.get_fmu_state`, :meth:`FmuPlant.set_fmu_state` (restores the time as
well), ``free_``, ``serialize_`` and ``deserialize_fmu_state``.

Hot path (:meth:`FmuPlant.read_values`, :meth:`FmuPlant.step`): the FMU library's raw
functions are called without ctypes argument conversion, bound once to value-reference and
value arrays allocated once (:class:`HotPathCalls`), and the returned status is checked inline
(an error status raises ``ValueError`` with the FMU's log message, as every other call).
``plant_index`` is read from the FMU only when it can have changed: at the first read, after
:meth:`FmuPlant.set_fmu_state`, and once the time comes within 1e-6 of a switch period of the
next redraw boundary (the schedule of :func:`cosim.plant.lti.switch_interval`, which the FMU
shares); with ``switch_period_s = 0`` the index is fixed after initialisation.
"""

from __future__ import annotations

import ctypes
import functools
import math
from pathlib import Path

from cosim.files import clean_stale_temp_folders, remove_temp_work_folder, temp_work_folder
from cosim.plant.data import PlantModel
from cosim.plant.interface import REDRAW_STATE_CODES, PlantConfig, PlantSample
from cosim.plant.lti import switch_interval, validate_config

from dataclasses import dataclass

__all__ = [
    "EXTRACTION_PREFIX", "FMI_CALLS", "FmiCalls", "FmuBinding", "FmuPlant", "HotPathCalls",
    "INDEX_RECHECK_FRACTION",
    "INTEGER_PARAMETERS", "REAL_PARAMETERS", "clean_stale_extractions", "extraction_folder",
    "fmu_parameters", "hot_path_calls", "interface_problem",
]

_PLANT_COEFFICIENTS = ("b1", "b0", "a1", "a0")
_FMI2_WARNING = 1
#: The FMI status codes by value (FMI 2: fmi2OK .. fmi2Pending; FMI 3 the same up to Fatal)
_STATUS_NAMES = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}


@dataclass(frozen=True)
class FmuBinding:
    """How a plant FMU of another interface than pzt_stage's is run (``plant.fmu_input`` ...).

    The FMU's real input ``input_name`` takes ``input_scale`` times the loop's command v (V);
    its real output ``output_name`` times ``output_scale`` is the measured displacement y (um),
    and also stands for y_true (such an FMU says nothing of a true displacement apart from what
    it outputs).  None of the pzt_stage parameters is set: the FMU runs with its own start
    values, but for ``parameters``; no redraw, so ``plant_index`` is 0 throughout.
    """

    input_name: str = "v"
    output_name: str = "y"
    input_scale: float = 1.0
    output_scale: float = 1.0
    #: ``(name, value)`` start values set on the FMU's parameters in its initialization mode
    #: (a float for a Real, an int for an Integer, a bool for a Boolean parameter)
    parameters: tuple = ()


@dataclass(frozen=True)
class FmiCalls:
    """The names of the calls :class:`FmuPlant` makes, for one FMI version."""

    version: int
    get_real: str
    get_integer: str
    set_real: str
    set_integer: str
    do_step: str
    get_state: str
    set_state: str
    free_state: str
    serialize_state: str
    deserialize_state: str


FMI_CALLS = {
    2: FmiCalls(2, "fmi2GetReal", "fmi2GetInteger", "fmi2SetReal", "fmi2SetInteger",
                "fmi2DoStep", "getFMUstate", "setFMUstate", "freeFMUstate",
                "serializeFMUstate", "deSerializeFMUstate"),
    3: FmiCalls(3, "fmi3GetFloat64", "fmi3GetInt32", "fmi3SetFloat64", "fmi3SetInt32",
                "fmi3DoStep", "getFMUState", "setFMUState", "freeFMUState",
                "serializeFMUState", "deserializeFMUState"),
}
"""fmpy's raw function names (hot path) and slave method names (FMU state) per FMI version."""


@dataclass(frozen=True)
class HotPathCalls:
    """The raw FMI calls of one FMU instance (``get_real``, ``get_integer``, ``set_real``,
    ``do_step``: FMI 2's ``fmi2GetReal`` ... or FMI 3's ``fmi3GetFloat64`` ...), to be bound once
    to the arrays they read and write and then called with no argument, each returning the FMI
    status (``> 1``: error).

    The functions are the FMU library's own, fresh from it, without ctypes argument types: each
    argument is bound already in its C type (the instance pointer, ``size_t`` counts, the value
    reference and value arrays, FMI 3's result pointers), so a call converts nothing.  fmpy's
    typed functions convert every argument on every call, which on the reference machine cost
    about 1.4 us of a 2.4 us call.  The binders check the arrays' C types and lengths instead.
    """

    version: int
    component: object  # ctypes.c_void_p: the instance
    get_real: object
    get_integer: object
    set_real: object
    do_step: object

    def getter_real(self, vrs, out):
        """``() -> status``: the reals ``vrs`` into ``out`` (an array of C doubles)."""
        return self._bind_values(self.get_real, vrs, out, ctypes.c_double)

    def getter_integer(self, vrs, out):
        """``() -> status``: the integers ``vrs`` into ``out`` (an array of C int32)."""
        return self._bind_values(self.get_integer, vrs, out, ctypes.c_int32)

    def setter_real(self, vrs, values):
        """``() -> status``: the reals ``vrs`` from ``values`` (an array of C doubles)."""
        return self._bind_values(self.set_real, vrs, values, ctypes.c_double)

    def stepper(self, t_s, h_s):
        """``() -> status``: one step from ``t_s.value`` of ``h_s.value`` (both
        ``ctypes.c_double``, set by the caller before each call), the FMU told it will not be
        set back to before the step (``noSetFMUStatePriorToCurrentPoint`` true)."""
        if type(t_s) is not ctypes.c_double or type(h_s) is not ctypes.c_double:
            raise TypeError("stepper(): the time and the step size must be ctypes.c_double")
        if self.version == 3:
            results = (ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool(), ctypes.c_double())
            return functools.partial(self.do_step, self.component, t_s, h_s, ctypes.c_bool(True),
                                     *(ctypes.byref(r) for r in results))
        return functools.partial(self.do_step, self.component, t_s, h_s, ctypes.c_int(1))

    def _bind_values(self, function, vrs, values, value_type):
        if getattr(vrs, "_type_", None) is not ctypes.c_uint32:
            raise TypeError("the value references must be an array of C uint32")
        if getattr(values, "_type_", None) is not value_type:
            raise TypeError(f"the values must be an array of {value_type.__name__}")
        if len(vrs) != len(values):
            raise ValueError(f"{len(vrs)} value references for {len(values)} values")
        count = ctypes.c_size_t(len(vrs))
        if self.version == 3:  # FMI 3 takes the number of values as well
            return functools.partial(function, self.component, vrs, count, values, count)
        return functools.partial(function, self.component, vrs, count, values)


def hot_path_calls(slave, fmi_version: int) -> HotPathCalls:
    """The raw calls of ``slave`` (fmpy's ``FMU2Slave`` or ``FMU3Slave``, instantiated), fresh
    from its library without argument types (:class:`HotPathCalls`)."""
    calls = FMI_CALLS[fmi_version]
    library = slave.dll
    functions = []
    for name in (calls.get_real, calls.get_integer, calls.set_real, calls.do_step):
        function = library[name]  # a new function object: fmpy's typed one is left as it is
        function.restype = ctypes.c_int
        functions.append(function)
    return HotPathCalls(fmi_version, ctypes.c_void_p(slave.component), *functions)


_TIME_VR_FMI3 = 0  # the FMI 3 plant's independent variable
INDEX_RECHECK_FRACTION = 1e-6
"""``plant_index`` is read again once t >= (j + 1 - this) P, j the interval of the last read."""


#: Prefix of the folders (in the system temp folder) that plant FMUs are extracted into.
EXTRACTION_PREFIX = "pzt_stage-"


def clean_stale_extractions(temp_dir: Path | str | None = None) -> list[Path]:
    """Remove the extraction folders (plant and controller FMUs) of processes that no longer
    exist: a SIGKILLed or crashed run cannot remove its own; the next FMU made cleans them.
    Returns the folders removed."""
    return [folder for prefix in (EXTRACTION_PREFIX, "pzt_controller-")
            for folder in clean_stale_temp_folders(prefix, temp_dir)]


def extraction_folder() -> str:
    """A fresh ``pzt_stage-<pid>-XXXX`` folder in the system temp folder (stale ones removed)."""
    return temp_work_folder(EXTRACTION_PREFIX)


#: Real parameters the plant FMU must have (besides ``G<i>.b1`` ... ``G<i>.a0`` a plant slot).
REAL_PARAMETERS = ("switch_period", "noise_std", "v_min", "v_max", "bw_alpha", "bw_beta",
                   "bw_gamma", "gain_drift")
#: Integer parameters the plant FMU must have (every one set by :func:`fmu_parameters`, so a
#: foreign FMU without one is refused when the scenario loads, not at its start).
INTEGER_PARAMETERS = ("n_plants", "active_index", "switch_seed", "noise_seed", "redraw_state")


def interface_problem(variables, n_plants: int) -> str | None:
    """What a plant FMU's interface lacks for a run with ``n_plants`` plants (None: nothing).

    Parameters
    ----------
    variables : Mapping[str, tuple[str, str]]
        ``(causality, type)`` by variable name (:attr:`cosim.fmu.gate.FmuInfo.variables`).
    n_plants : int
        Plants the run's configuration sets (one slot ``G<i>.b1/b0/a1/a0`` each).
    """
    wanted = {"v": ("input", "Real"), "y": ("output", "Real"), "y_true": ("output", "Real"),
              "plant_index": ("output", "Integer")}
    wanted.update({name: ("parameter", "Real") for name in REAL_PARAMETERS})
    wanted.update({name: ("parameter", "Integer") for name in INTEGER_PARAMETERS})
    for i in range(1, n_plants + 1):
        wanted.update({f"G{i}.{c}": ("parameter", "Real") for c in _PLANT_COEFFICIENTS})
    missing = [name for name in wanted if name not in variables]
    if missing:
        shown = ", ".join(missing[:6]) + (", ..." if len(missing) > 6 else "")
        return (f"lacks {len(missing)} variable(s) the run sets or reads ({shown}); expected "
                f"the pzt_stage interface with {n_plants} plant slots")
    same_type = {"Float64": "Real", "Int32": "Integer"}  # FMI 3 names of the FMI 2 types
    for name, (causality, kind) in wanted.items():
        found_kind = same_type.get(variables[name][1], variables[name][1])
        if found_kind != kind or (causality != "parameter" and variables[name][0] != causality):
            return (f"variable '{name}' is {variables[name][0]} {variables[name][1]}; "
                    f"expected {causality} {kind}")
    return None


def fmu_parameters(config: PlantConfig) -> tuple[dict[str, float], dict[str, int]]:
    """The plant FMU's parameters that carry ``config``, ``(reals, integers)`` by variable
    name: what :class:`FmuPlant` sets, and what an SSP archive binds."""
    reals = {
        "switch_period": float(config.switch_period_s),
        "noise_std": float(config.noise_std_um),
        "v_min": float(config.v_min_volt),
        "v_max": float(config.v_max_volt),
        "bw_alpha": float(config.hysteresis.alpha),
        "bw_beta": float(config.hysteresis.beta),
        "bw_gamma": float(config.hysteresis.gamma),
        "gain_drift": float(config.gain_drift_per_s),
    }
    for i, model in enumerate(config.plants):
        for c in _PLANT_COEFFICIENTS:
            reals[f"G{i + 1}.{c}"] = float(getattr(model, c))
    ints = {
        "n_plants": len(config.plants),
        "active_index": int(config.active_index),
        "switch_seed": int(config.switch_seed),
        "noise_seed": int(config.noise_seed),
        "redraw_state": REDRAW_STATE_CODES[config.redraw_state],
    }
    return reals, ints


class FmuPlant:
    """The PZT stage FMU (``pzt_stage.fmu``) driven by fmpy, as a Plant.

    Parameters
    ----------
    config : PlantConfig
        Models, redraw schedule, noise, saturation, hysteresis and drift; the FMU must have been
        built with at least ``len(config.plants)`` plant slots.
    fmu_path : Path, optional
        The FMU (FMI 2.0 or 3.0); default: :func:`cosim.fmu.build.ensure_plant_fmu` of
        ``fmi_version`` (built on first use).
    fmi_version : int
        The default FMU's FMI version (2 or 3); a given ``fmu_path`` says its own.
    binding : FmuBinding, optional
        Run a given ``fmu_path`` as a plain plant of one input and one output
        (:class:`FmuBinding`) instead of through the pzt_stage interface; ``config`` then
        contributes nothing to the FMU (its redraw, noise, hysteresis and drift must be off: a
        scenario with them is refused when it loads; an amplifier range there is the
        controllers' to clamp v to, not the FMU's).
    """

    def __init__(self, config: PlantConfig, fmu_path: Path | str | None = None,
                 fmi_version: int = 2, binding: FmuBinding | None = None):
        from fmpy import read_model_description

        from cosim.fmu.gate import safe_extract_fmu

        validate_config(config)
        if fmu_path is None:
            from cosim.fmu.build import ensure_plant_fmu

            fmu_path = ensure_plant_fmu(fmi_version=fmi_version)
        fmu_path = Path(fmu_path)
        self._messages: list[str] = []
        self._log_count = 0
        self._slave = None
        self._unzip_dir = extraction_folder()
        self._binding = binding
        own = binding or FmuBinding()
        self._input_scale, self._output_scale = float(own.input_scale), float(own.output_scale)
        try:
            # the foreign-FMU gate: inspected before anything is extracted or loaded
            outputs = ("y", "y_true") if binding is None else (own.output_name,)
            safe_extract_fmu(fmu_path, self._unzip_dir, required_inputs=(own.input_name,),
                             required_outputs=outputs, allow_fmi3=True)
            md = read_model_description(self._unzip_dir)
            self._identifier = md.coSimulation.modelIdentifier
            self._calls = FMI_CALLS[3 if md.fmiVersion.startswith("3") else 2]
            self._vr = {v.name: v.valueReference for v in md.modelVariables}
            if binding is None:
                n_slots = sum(1 for name in self._vr if name.endswith(".b1"))
                if len(config.plants) > n_slots:
                    raise ValueError(
                        f"{fmu_path}: the FMU has {n_slots} plant slots, the configuration "
                        f"{len(config.plants)} plants (build it with plants=...)"
                    )
            try:
                self._slave = self._instantiate(md)
            except ValueError:
                raise
            except Exception as exc:  # noqa: BLE001 - fmpy's "Failed to instantiate": say why
                said = f" (the FMU's log: {self._messages[-1]})" if self._messages else ""
                raise ValueError(f"{self._label()} FMU could not be instantiated and "
                                 f"initialized: {exc}{said}") from None
            if binding is None:
                self._set_parameters(config)
            else:
                self._set_start_values(md, binding.parameters)
            self._call(self._slave.exitInitializationMode)
        except BaseException:
            self.close()
            raise
        self._vr_in = [self._vr[own.input_name]]
        if binding is None:
            self._vr_real_out = [self._vr["y"], self._vr["y_true"]]
            self._vr_int_out = [self._vr["plant_index"]]
        else:  # the one output read twice: y and, for want of another, y_true
            self._vr_real_out = [self._vr[own.output_name]] * 2
            self._vr_int_out = []
        self._prepare_hot_path(config)
        if binding is not None:
            self._index_recheck_s = math.inf  # no plant_index: 0 throughout
        self._t_s = 0.0
        self._closed = False

    # -- public API -------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Current time, s."""
        return self._t_s

    @property
    def slave(self):
        """The underlying fmpy slave (prefer :meth:`get_fmu_state` and friends)."""
        return self._slave

    @property
    def fmi_version(self) -> int:
        """2 or 3: the FMU's FMI version."""
        return self._calls.version

    def get_fmu_state(self):
        """Save the FMU state (``fmiNGetFMUState``); it holds the time, so it restores it too.

        Free the returned handle with :meth:`free_fmu_state` when it is no longer needed.
        """
        self._require_open("get_fmu_state")
        return self._call(getattr(self._slave, self._calls.get_state))

    def set_fmu_state(self, fmu_state) -> None:
        """Restore a state from :meth:`get_fmu_state` or :meth:`deserialize_fmu_state`.

        The plant's time becomes the state's time, read back from the FMU (FMI 2:
        ``fmi2GetRealStatus(fmi2LastSuccessfulTime)``; FMI 3: the variable ``time``), so
        stepping goes on from there.
        """
        self._require_open("set_fmu_state")
        self._index_recheck_s = -math.inf  # the restored state may have another active plant
        self._call(getattr(self._slave, self._calls.set_state), fmu_state)
        if self._calls.version == 3:
            self._t_s = float(self._call(self._slave.getFloat64, [_TIME_VR_FMI3])[0])
        else:
            from fmpy.fmi2 import fmi2LastSuccessfulTime

            self._t_s = float(self._call(self._slave.getRealStatus, fmi2LastSuccessfulTime))

    def free_fmu_state(self, fmu_state) -> None:
        """Release a state handle from :meth:`get_fmu_state` or :meth:`deserialize_fmu_state`."""
        self._require_open("free_fmu_state")
        self._call(getattr(self._slave, self._calls.free_state), fmu_state)

    def serialize_fmu_state(self, fmu_state) -> bytes:
        """The bytes of a state (``fmiNSerializeFMUState``), for this FMU build only."""
        self._require_open("serialize_fmu_state")
        return bytes(self._call(getattr(self._slave, self._calls.serialize_state), fmu_state))

    def deserialize_fmu_state(self, blob: bytes):
        """A state handle from :meth:`serialize_fmu_state` bytes; refused if not this build's."""
        self._require_open("deserialize_fmu_state")
        return self._call(getattr(self._slave, self._calls.deserialize_state), bytes(blob))

    def read(self) -> PlantSample:
        """Measured and true displacement (um) and the active plant (1-based)."""
        y_um, y_true_um, index = self.read_values()
        return PlantSample(y_um=y_um, y_true_um=y_true_um, active_index=index)

    def read_values(self) -> tuple[float, float, int]:
        """``(y_um, y_true_um, active_index)`` as :meth:`read`, without building a PlantSample."""
        if self._closed:
            raise ValueError("FmuPlant.read() after close()")
        mark = self._log_count
        status = self._get_real()
        if status > _FMI2_WARNING:
            self._raise_refused(self._calls.get_real, status, mark)
        if self._t_s >= self._index_recheck_s:
            self._read_index()
        out, scale = self._real_out, self._output_scale
        return out[0] * scale, out[1] * scale, self._index

    def true_model(self) -> PlantModel:
        """The linear part of the active plant now, read from the FMU: ``plant_index``, that
        slot's parameters ``G<i>.b1 .. G<i>.a0`` and ``gain_drift`` (b1 and b0 scaled by
        ``1 + gain_drift t``, as the FMU scales its input)."""
        self._require_open("true_model")
        if self._binding is not None:
            raise ValueError("true_model(): a plant FMU run through plant.fmu_input / "
                             "fmu_output has no known linear model (only the pzt_stage "
                             "interface gives one)")
        # the getters of the FMU's version (fmpy's FMU3Slave has no getInteger / getReal)
        get_integer, get_real = ((self._slave.getInt32, self._slave.getFloat64)
                                 if self._calls.version == 3 else
                                 (self._slave.getInteger, self._slave.getReal))
        index = int(self._call(get_integer, [self._vr["plant_index"]])[0])
        names = [f"G{index}.{c}" for c in _PLANT_COEFFICIENTS] + ["gain_drift"]
        values = self._call(get_real, [self._vr[n] for n in names])
        coefficients = dict(zip(_PLANT_COEFFICIENTS, values[:4]))
        gain = 1.0 + values[4] * self._t_s
        return PlantModel(name=f"G{index}", b1=coefficients["b1"] * gain,
                          b0=coefficients["b0"] * gain, a1=coefficients["a1"], a0=coefficients["a0"])

    def step(self, v_volt: float, dt_s: float) -> None:
        """Hold ``v_volt`` (V) over ``[t, t + dt_s]`` and advance (``fmi2DoStep``)."""
        if self._closed:
            raise ValueError("FmuPlant.step() after close()")
        self._v_arr[0] = v_volt * self._input_scale
        mark = self._log_count
        status = self._set_real()
        if status > _FMI2_WARNING:
            self._raise_refused(self._calls.set_real, status, mark)
        t_s = self._t_s
        dt_s = float(dt_s)
        self._step_from_s.value = t_s
        self._step_size_s.value = dt_s
        status = self._do_step()
        if status > _FMI2_WARNING:
            self._raise_refused(self._calls.do_step, status, mark)
        self._t_s = t_s + dt_s

    def close(self) -> None:
        """Terminate and free the FMU instance and delete the extracted files."""
        slave, self._slave = getattr(self, "_slave", None), None
        self._closed = True
        if slave is not None:
            try:
                slave.terminate()
            except Exception:  # noqa: BLE001 - terminate is refused after an error; free anyway
                pass
            slave.freeInstance()
        remove_temp_work_folder(self._unzip_dir)

    def __enter__(self) -> "FmuPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------
    def _instantiate(self, md):
        """The slave of the FMU's version, instantiated and in initialization mode."""
        if self._calls.version == 3:
            from fmpy.fmi3 import FMU3Slave

            slave = FMU3Slave(guid=md.guid, unzipDirectory=self._unzip_dir,
                              modelIdentifier=md.coSimulation.modelIdentifier,
                              instanceName="plant")
            slave.instantiate(logMessage=self._log_message3())
            self._slave = slave  # held from here on: close() frees it whatever fails next
            slave.enterInitializationMode(startTime=0.0)
            return slave
        from fmpy.fmi2 import FMU2Slave

        slave = FMU2Slave(guid=md.guid, unzipDirectory=self._unzip_dir,
                          modelIdentifier=md.coSimulation.modelIdentifier, instanceName="plant")
        slave.instantiate(callbacks=self._callbacks())
        self._slave = slave
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        return slave

    def _prepare_hot_path(self, config: PlantConfig) -> None:
        """The arrays of :meth:`read_values` and :meth:`step` and the FMU's raw calls bound to
        them (:class:`HotPathCalls`: FMI 3's counts and result pointers included)."""
        from fmpy.fmi2 import fmi2Integer, fmi2Real, fmi2ValueReference

        raw = hot_path_calls(self._slave, self._calls.version)
        self._vr_in_arr = (fmi2ValueReference * 1)(*self._vr_in)
        self._vr_real_arr = (fmi2ValueReference * 2)(*self._vr_real_out)
        self._vr_int_arr = (fmi2ValueReference * 1)(*self._vr_int_out)
        self._v_arr = (fmi2Real * 1)()
        self._real_out = (fmi2Real * 2)()
        self._int_out = (fmi2Integer * 1)()
        self._step_from_s, self._step_size_s = ctypes.c_double(), ctypes.c_double()
        self._get_real = raw.getter_real(self._vr_real_arr, self._real_out)
        self._get_integer = raw.getter_integer(self._vr_int_arr, self._int_out)
        self._set_real = raw.setter_real(self._vr_in_arr, self._v_arr)
        self._do_step = raw.stepper(self._step_from_s, self._step_size_s)
        self._switch_period_s = float(config.switch_period_s)
        self._index = 0
        self._index_recheck_s = -math.inf

    def _read_index(self) -> None:
        """Read ``plant_index``; schedule the next read just before the next redraw boundary."""
        mark = self._log_count
        status = self._get_integer()
        if status > _FMI2_WARNING:
            self._raise_refused(self._calls.get_integer, status, mark)
        self._index = int(self._int_out[0])
        period = self._switch_period_s
        if period > 0.0:
            interval = switch_interval(self._t_s, period)
            self._index_recheck_s = (interval + 1 - INDEX_RECHECK_FRACTION) * period
        else:
            self._index_recheck_s = math.inf

    def _raise_refused(self, function: str, status: int, mark: int) -> None:
        """Raise as :meth:`_call` does for a refused hot-path call: the message it logged."""
        fresh = self._log_count > mark
        detail = self._messages[-1] if (fresh and self._messages) else \
            f"{function} failed with status {status} ({_STATUS_NAMES.get(status, 'unknown')})"
        raise ValueError(f"{self._label()} FMU refused the call: {detail}")

    def _label(self) -> str:
        """The FMU's model identifier, for messages (pzt_stage for the toolchain's plant)."""
        return getattr(self, "_identifier", None) or "pzt_stage"

    def _require_open(self, method: str) -> None:
        if self._closed:
            raise ValueError(f"FmuPlant.{method}() after close()")

    def _callbacks(self):
        """FMI callbacks with this plant's own logger, kept alive with the plant.

        fmpy's ``addLoggerProxy`` is not used: it keeps ONE logger for the whole process, so a
        plant's logger installed there would receive every other FMU's messages and, once the
        plant is gone, leave fmpy calling freed memory.  Our FMU passes its message as the
        format with '%' doubled (fmus/common/fmi2Functions.c), so a plain callback gets the text;
        a foreign FMU's arguments are not expanded (its format string is what is kept).
        """
        from fmpy.fmi2 import (
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )
        from fmpy import calloc, free

        self.__dict__.setdefault("_log_count", 0)  # also for instances made by __new__ (tests)

        def logger(env, instance_name, status, category, message):
            self._messages.append(message.decode("utf-8", "replace").replace("%%", "%"))
            del self._messages[:-20]
            self._log_count += 1

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(logger)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        self._callbacks_ref = callbacks  # keep the ctypes objects alive
        return callbacks

    def _log_message3(self):
        """The FMI 3 log callback: this plant's messages only (see :meth:`_callbacks`)."""
        self.__dict__.setdefault("_log_count", 0)

        def log_message(env, status, category, message):
            self._messages.append(message.decode("utf-8", "replace"))
            del self._messages[:-20]
            self._log_count += 1

        return log_message

    def _call(self, function, *args):
        from fmpy.fmi1 import FMICallException

        self._messages.clear()
        try:
            return function(*args)
        except FMICallException as exc:
            detail = self._messages[-1] if self._messages else str(exc)
            raise ValueError(f"{self._label()} FMU refused the call: {detail}") from None

    def _set_start_values(self, md, parameters) -> None:
        """A plain plant FMU's ``parameters`` (name, value), each by its variable's type."""
        types = {v.name: str(v.type) for v in md.modelVariables}
        slave = self._slave
        setters = {"Real": lambda vr, x: slave.setReal(vr, [float(x)]),
                   "Float64": lambda vr, x: slave.setFloat64(vr, [float(x)]),
                   "Integer": lambda vr, x: slave.setInteger(vr, [x]),
                   "Int32": lambda vr, x: slave.setInt32(vr, [x]),
                   "Boolean": lambda vr, x: slave.setBoolean(vr, [x])}
        for name, value in parameters:  # types checked when the scenario loaded
            self._call(setters[types[name]], [self._vr[name]], value)

    def _set_parameters(self, config: PlantConfig) -> None:
        reals, ints = fmu_parameters(config)
        set_real, set_integer = ((self._slave.setFloat64, self._slave.setInt32)
                                 if self._calls.version == 3 else
                                 (self._slave.setReal, self._slave.setInteger))
        self._call(set_real, [self._vr[k] for k in reals], [float(v) for v in reals.values()])
        self._call(set_integer, [self._vr[k] for k in ints], list(ints.values()))
