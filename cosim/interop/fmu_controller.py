"""The controller FMU in the toolchain's own master (``cosim run --controller fmu``).

:class:`FmuController` is a :class:`cosim.loop.interfaces.Controller` that steps
``pzt_controller.fmu`` (FMI 2.0 through fmpy's ``FMU2Slave`` or FMI 3.0 through ``FMU3Slave``)
once per sample: it sets the input y(k), calls ``doStep`` over [t_k, t_k + T] and returns the
output v, which the master applies as it applies the Python supervisor's.  The FMU generates
the reference from its parameters, so ``r_future_um`` is not used (the master records it).

Under the default coupling the FMU runs without delay compensation (its v(k) is applied over
[t_k, t_k+1]); with ``coupling = "delayed"`` the scenario's ``delay_compensation`` is the FMU's
parameter of that name, so the toolchain's master runs the FMU's own compensation.  With M.E.
the FMU's estimator then pairs y(k) with its own v(k-2) (the voltage the delayed master applied
over the last step; v(k-1) under the direct coupling), and with the compensation it estimates a
sample ahead, as the toolchain's master does its own.

M.E. + C.S. runs inside the FMU (the Kalman filter or the windowed least squares, the guard, the
adaptation and the predictor rebuild, all in C): the master then runs no estimator of its own,
and the controller keeps what the record needs from the FMU's outputs: the model in use
(``model.*``, read when ``model_updates`` moves), the estimate handed to the guard every
``update_period_samples`` samples (``estimate.*``) and the refusal count
(:meth:`FmuController.write_estimation`).  With the pre-compensator the FMU filters the
reference inside (the master then runs no Cpre of its own) and the controller keeps the FMU's
``r_filtered`` of every sample for the record (:meth:`FmuController.write_filtered_reference`).
What the C model does not do (other estimators, dither;
:func:`cosim.interop.controller_fmu.design_from_scenario`) is refused naming the key.
"""

from __future__ import annotations

import collections
import dataclasses

import numpy as np

from cosim.errors import UserError
from cosim.files import remove_temp_work_folder, temp_work_folder
from cosim.fmu.build import PLANT_COEFFICIENTS
from cosim.plant.data import PlantModel

__all__ = [
    "FmuController", "controller_fmu_model", "make_fmu_controller",
]


class FmuController:
    """``pzt_controller.fmu`` as a Controller.

    Parameters
    ----------
    fmu_path : Path
        A controller FMU (:func:`cosim.interop.controller_fmu.build_controller_fmu`).
    sample_time_s : float
        T, s (the FMU refuses any other step).
    kp, ki : array_like
        The bank's gains (``gains``).
    update_period_samples : int, optional
        With M.E. inside: the FMU's update period (the record's model and estimate columns).
    estimation_ahead : bool
        The FMU runs its delay compensation: its step k estimates for sample k + 1 (the
        toolchain's master does the same, :mod:`cosim.loop.master`), so what it reports at step
        k is noted at sample k + 1.
    precompensator : bool
        The FMU's pre-compensator is on: its ``r_filtered`` is read with v at every step.
    initial_y_um : float
        The measurement y(0) (um), set as the FMU's input y before it leaves initialization
        mode: with its delay compensation the FMU then publishes v(0), computed from it
        (:meth:`initial_voltage`).
    """

    lookahead_samples = 0

    def __init__(self, fmu_path, sample_time_s: float, kp, ki,
                 update_period_samples: int | None = None, estimation_ahead: bool = False,
                 precompensator: bool = False, initial_y_um: float = 0.0):
        from fmpy import extract, read_model_description

        md = read_model_description(str(fmu_path))
        self.fmi_version = 3 if md.fmiVersion.startswith("3") else 2
        self._vr = {v.name: v.valueReference for v in md.modelVariables}
        self._slave = self._raw = None
        self._dir = extract(str(fmu_path), temp_work_folder("pzt_controller-"))
        self._kp, self._ki = np.asarray(kp, float), np.asarray(ki, float)
        self.sample_time_s = float(sample_time_s)
        self._t_s = 0.0
        self._active = 0
        self._initial_y_um = float(initial_y_um)
        try:
            self._instantiate(md)
            self._set_real = (self._slave.setFloat64 if self.fmi_version == 3
                              else self._slave.setReal)
            self._set_real([self._vr["y"]], [self._initial_y_um])
            self._slave.exitInitializationMode()
            # M.E. inside the FMU: the model updates and refusals are read with the active PI
            # (one call a step), the estimate every update period
            integers = (["controller"] if update_period_samples is None
                        else ["controller", "model_updates", "rejected_estimates"])
            self._prepare_hot_path(integers, update_period_samples is not None, precompensator)
        except BaseException:
            self.close()  # the instance, if made, and the extracted files go
            raise
        self.r_filtered_um: list[float] = []  # the FMU's Cpre r(k), k = 0, 1, ... (with Cpre)
        self.update_period_samples = update_period_samples
        # with its delay compensation the FMU's step k does the estimation of sample k + 1
        self._k = 1 if estimation_ahead else 0
        self._updates = 0
        self.model_changes: list[tuple[int, PlantModel]] = []
        self.estimates: list[tuple[int, PlantModel]] = []
        # the FMU's count after each of the last two hand-ons (the last may be beyond the run)
        self.refusals_by_sample: collections.deque[tuple[int, int]] = collections.deque(maxlen=2)
        if update_period_samples is not None:
            self._vr_model = [self._vr[f"model.{c}"] for c in PLANT_COEFFICIENTS]

    @property
    def active_controller(self) -> int:
        return self._active

    @property
    def gains(self):
        return self._kp.copy(), self._ki.copy()

    def _prepare_hot_path(self, integer_outputs: list[str], estimation: bool,
                          precompensator: bool = False) -> None:
        """The arrays of :meth:`command` (v, with ``precompensator`` also r_filtered; with
        ``estimation`` the estimate read every update period), allocated once, and the FMU's
        raw calls bound to them (as the plant FMU's adapter: :class:`cosim.fmu.plant.HotPathCalls`)."""
        import ctypes

        from fmpy.fmi2 import fmi2Integer, fmi2Real, fmi2ValueReference

        from cosim.fmu.plant import hot_path_calls

        raw = hot_path_calls(self._slave, self.fmi_version)
        vr_y = (fmi2ValueReference * 1)(self._vr["y"])
        reals = ["v", "r_filtered"] if precompensator else ["v"]
        self._n_real = len(reals)
        vr_reals = (fmi2ValueReference * len(reals))(*(self._vr[name] for name in reals))
        vr_integers = (fmi2ValueReference * len(integer_outputs))(
            *(self._vr[name] for name in integer_outputs))
        self._y_arr, self._v_out = (fmi2Real * 1)(), (fmi2Real * len(reals))()
        self._int_out = (fmi2Integer * len(integer_outputs))()
        self._step_from_s = ctypes.c_double()
        hot = {"set_y": raw.setter_real(vr_y, self._y_arr),
               "do_step": raw.stepper(self._step_from_s, ctypes.c_double(self.sample_time_s)),
               "get_integers": raw.getter_integer(vr_integers, self._int_out),
               "get_reals": raw.getter_real(vr_reals, self._v_out)}
        if estimation:
            vr_estimate = (fmi2ValueReference * 4)(
                *(self._vr[f"estimate.{c}"] for c in PLANT_COEFFICIENTS))
            self._estimate_out = (fmi2Real * 4)()
            hot["get_estimate"] = raw.getter_real(vr_estimate, self._estimate_out)
        self._raw = hot

    def _refused(self, function: str, status: int):
        raise ValueError(f"pzt_controller FMU refused the call: {function} returned status "
                         f"{status} at t = {self._t_s:.6g} s")

    def initial_voltage(self, r_future_um: np.ndarray, y_um: float) -> float:
        """The FMU's output v after initialization (V): with its delay compensation v(0),
        computed from r(0) and the y it was given then (``initial_y_um``, which must be
        ``y_um``); 0 without it.  ``r_future_um`` is the FMU's own (it computes r inside)."""
        if y_um != self._initial_y_um:
            raise ValueError(f"the controller FMU was initialised with y = {self._initial_y_um!r}"
                             f" um, the master measured y(0) = {y_um!r} um")
        return float(self._get_real([self._vr["v"]])[0])

    def command(self, r_future_um: np.ndarray, y_um: float) -> float:
        """Set y(k), step the FMU over [t_k, t_k + T] and return its output v (V)."""
        raw = self._raw
        if raw is None:
            raise ValueError("FmuController.command() after close()")
        self._y_arr[0] = y_um
        status = raw["set_y"]()
        if status > 1:
            self._refused("setReal y", status)
        self._step_from_s.value = self._t_s
        status = raw["do_step"]()
        if status > 1:
            self._refused("doStep", status)
        self._t_s += self.sample_time_s
        status = raw["get_integers"]()
        if status > 1:
            self._refused("getInteger", status)
        integers = self._int_out
        self._active = integers[0]
        if self.update_period_samples is not None:
            k = self._k
            if integers[1] != self._updates:
                self._model_changed(k, int(integers[1]))
            if k and k % self.update_period_samples == 0:
                self._estimate_handed(k, integers[2])
        self._k += 1
        status = raw["get_reals"]()
        if status > 1:
            self._refused("getReal v", status)
        if self._n_real > 1:
            self.r_filtered_um.append(self._v_out[1])
        return self._v_out[0]

    def _model_changed(self, k: int, updates: int) -> None:
        """The FMU accepted an estimate at sample k: note the model it now uses."""
        self._updates = updates
        self.model_changes.append((k, PlantModel("G_fmu", *self._get_real(self._vr_model))))

    def _estimate_handed(self, k: int, refused: int) -> None:
        """Every update period (k > 0, as the master does): the estimate the FMU's guard was
        handed (an estimator without an estimate yet reports zeros: none is noted) and the
        refusals so far."""
        self.refusals_by_sample.append((k, refused))
        status = self._raw["get_estimate"]()
        if status > 1:
            self._refused("getReal estimate", status)
        values = list(self._estimate_out)
        if any(v != 0.0 for v in values):
            self.estimates.append((k, PlantModel("estimate", *values)))

    def write_estimation(self, record, nominal: PlantModel, planned_steps: int) -> None:
        """Fill the record's M.E. columns and counts from what the FMU reported (the model in
        use from G0 on, the estimates held until the next, the updates and refusals), leaving
        out a hand-on for a sample beyond the ``planned_steps`` of the run (estimating ahead,
        the FMU's last step makes one; the toolchain's master does not)."""
        from cosim.loop.master import record_estimation

        changes = [(k, model) for k, model in self.model_changes if k < planned_steps]
        counts = [refused for k, refused in self.refusals_by_sample if k < planned_steps]
        record_estimation(record, nominal, changes, self.estimates, counts[-1] if counts else 0)

    def write_filtered_reference(self, record) -> None:
        """The record's ``r_filtered_um``: the FMU's Cpre r(k) of every sample it computed."""
        n = min(len(self.r_filtered_um), record.r_filtered_um.shape[0])
        record.r_filtered_um[:n] = self.r_filtered_um[:n]

    def set_model(self, model) -> None:
        raise UserError("the controller FMU estimates and adapts inside; the master has no "
                        "estimator to hand it a model")

    def _instantiate(self, md) -> None:
        """The slave of the FMU's version, instantiated (held from then on, so that
        :meth:`close` frees it whatever fails next) and in initialization mode."""
        if self.fmi_version == 3:
            from fmpy.fmi3 import FMU3Slave as Slave
        else:
            from fmpy.fmi2 import FMU2Slave as Slave
        slave = Slave(guid=md.guid, unzipDirectory=self._dir,
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="controller")
        slave.instantiate()
        self._slave = slave
        if self.fmi_version == 3:
            slave.enterInitializationMode(startTime=0.0)
            self._get_real = slave.getFloat64
        else:
            slave.setupExperiment(startTime=0.0)
            slave.enterInitializationMode()
            self._get_real = slave.getReal

    def close(self) -> None:
        """Terminate and free the FMU instance (terminate may be refused after an error: it is
        freed anyway) and delete the extracted files; a second call does nothing."""
        slave, self._slave = self._slave, None
        self._raw = None  # its function pointers go with the instance and the library
        if slave is not None:
            try:
                slave.terminate()
            except Exception:  # noqa: BLE001 - refused after an error; free the instance anyway
                pass
            slave.freeInstance()
        remove_temp_work_folder(self._dir)


def controller_fmu_model(scenario):
    """The controller FMU's model (:class:`cosim.fmu.build.FmuModel`) for ``scenario`` in the
    toolchain's master: its design, its coupling's compensation and estimator voltage."""
    from cosim.interop.controller_fmu import controller_model, design_from_scenario

    design = design_from_scenario(scenario, delay_compensation=scenario.delay_compensation)
    # the voltage applied over the last step: the FMU's v(k-1) in the direct loop, its v(k-2)
    # when the master applies each output a step late (with or without the compensation); Cpre
    # designed, and the guard's bank checked, on the loop the scenario runs (the compensated
    # one is the direct loop)
    return controller_model(dataclasses.replace(
        design, estimator_v_source=1 if scenario.coupling == "delayed" else 0,
        precompensator_delay_samples=scenario.loop_delay_samples,
        guard_loop_delay_samples=scenario.loop_delay_samples))


def make_fmu_controller(scenario, fmi_version: int, kp, ki,
                        initial_y_um: float = 0.0) -> FmuController:
    """The controller FMU of ``scenario`` (built under ``build/controller_fmu/<hash>/``, ``build/``
    being :func:`cosim.paths.build_root`), initialised with the measurement ``initial_y_um``."""
    from cosim.fmu.build import ensure_fmu
    from cosim.paths import build_root

    fmu = ensure_fmu(controller_fmu_model(scenario), build_root() / "controller_fmu", fmi_version)
    period = scenario.estimation.update_period_samples if scenario.estimation.enabled else None
    return FmuController(fmu, scenario.sample_time_s, kp, ki, update_period_samples=period,
                         estimation_ahead=scenario.delay_compensation,
                         precompensator=scenario.precompensator.enabled,
                         initial_y_um=initial_y_um)
