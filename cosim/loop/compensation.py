"""Delay compensation: a controller that runs one sample ahead of a master's exchange delay.

A master that hands values between components only after all of them have stepped (a Jacobi
master: libcosim, fmpy's ``simulate_ssp``, the toolchain's ``coupling = "delayed"``) applies the
controller's output of step k over [t_k+1, t_k+2]: one sample of loop delay the design does not
have.  :class:`DelayCompensator` removes it.  At step k, with the measurement y(k):

1. it returns to the controller state saved before sample k and computes sample k again from
   the measured y(k) (the voltage of that run is the one the direct loop would have applied;
   the plant already has the one computed from the prediction, so only the state is kept),
   and tells the predictor the voltage the plant actually got;
2. it predicts ``y(k+1) = -a1d y(k) - a2d y(k-1) + b1d v(k) + b2d v(k-1) + d(k)`` with the
   ZOH discretisation of the controller's current model (the one an accepted estimate has put
   in, else G0), the voltages the plant got over the last two steps and the last prediction's
   error ``d(k) = y(k) - y_pred(k)`` held as an output disturbance (0 at k = 0): a model whose
   gain or poles are off then predicts the next sample with the error of the last one only
   (measured on square_cs: max |dy| 0.016 um without d, 0.0003 um with it);
3. it computes sample k+1 from r(k+1 ..) and that prediction and returns its voltage, which
   the master applies over [t_k+1, t_k+2], when the direct loop applies its v(k+1).

With a pre-compensator (``prefilter``, a :class:`cosim.loop.controllers.PrecompensatorBank`
of the inner controller's look-ahead) the compensator runs Cpre itself, as part of the state it
saves and restores: step 1 filters r(k) from Cpre's state after sample k-1 with the Cpre of the
PI active then, as the direct loop does, and saves that state; step 3 filters r(k+1) from it
(with the design of an estimate just handed on, as the direct loop's next sample would).  Cpre
r(k) of step 1 is :attr:`DelayCompensator.r_filtered_um`, the record's; :meth:`set_model`
redesigns Cpre for the new model and gains.

With M.E. the master hands an accepted estimate on between steps 1 and 2 (it calls
:meth:`DelayCompensator.measure` for step 1 first, then feeds its estimator the row the direct
loop's next step would, :mod:`cosim.loop.master`): sample k is computed again with the model
the direct loop computed it with, and sample k + 1 with the new one, as in the direct loop.

With a model equal to the plant and no sensor noise the prediction is exact and the loop is the
direct-coupling loop to round-off; otherwise the difference is the change of the one-step
prediction error from one sample to the next, times the proportional gain, corrected at the
next sample (docs/method.md §10).  The C controller FMU (``delay_compensation = true``) does
the same.
"""

from __future__ import annotations

import numpy as np

from cosim.loop.interfaces import Controller
from cosim.loop.supervisor import discrete_arx
from cosim.plant.data import PlantModel

__all__ = [
    "DelayCompensator",
]


class DelayCompensator:
    """A :class:`cosim.loop.interfaces.Controller` that answers one sample ahead.

    Parameters
    ----------
    controller : Controller
        A controller with ``control_state`` / ``restore_control_state`` /
        ``set_applied_voltage`` and a ``model`` attribute
        (:class:`cosim.loop.supervisor.Supervisor`, :class:`cosim.loop.controllers.FixedPI`).
    sample_time_s : float
        T, s.
    prefilter : PrecompensatorBank, optional
        Cpre on the reference path, run by the compensator (module docstring); its length is
        the inner controller's look-ahead plus one sample.
    """

    def __init__(self, controller: Controller, sample_time_s: float, prefilter=None):
        self.inner = controller
        self.sample_time_s = float(sample_time_s)
        self.lookahead_samples = int(controller.lookahead_samples) + 1
        self.prefilter = prefilter
        self.r_filtered_um = 0.0  # Cpre r(k) of the last measure() (with a prefilter)
        self._saved = controller.control_state()
        self._saved_filter = prefilter.filter_state() if prefilter is not None else None
        self._y_prev_um = 0.0
        self._v_now_volt = 0.0     # applied over [t_k, t_k+1]: returned at step k - 1
        self._v_before_volt = 0.0  # applied over [t_k-1, t_k]
        self._y_pred_um: float | None = None  # the prediction of y(k) made at step k - 1
        self._model: PlantModel | None = None
        self._arx = (0.0, 0.0, 0.0, 0.0)
        self._measured = False  # measure() has run for this step

    @property
    def active_controller(self) -> int:
        return self.inner.active_controller

    @property
    def gains(self):
        return self.inner.gains

    @property
    def model(self) -> PlantModel:
        return self.inner.model

    def set_model(self, model: PlantModel) -> None:
        """The inner controller's model and Cpre's design for it, both or neither: when Cpre's
        design raises, the inner controller goes back to the model it had (as
        :func:`cosim.loop.master.run_master` undoes a hand-on with its own Cpre) and the error
        goes on to the master, which counts the refusal."""
        previous = self.inner.model
        self.inner.set_model(model)
        if self.prefilter is not None:
            try:
                self.prefilter.set_model(model, *self.inner.gains)
            except Exception:
                self.inner.set_model(previous)
                raise

    def predict_um(self, y_um: float) -> float:
        """y(k+1) (um) from y(k), y(k-1), the voltages applied over the last two steps and the
        last prediction's error; advances the predictor by one sample."""
        model = self.inner.model
        if model is not self._model:
            self._model = model
            self._arx = discrete_arx(model, self.sample_time_s)
        a1d, a2d, b1d, b2d = self._arx
        error_um = 0.0 if self._y_pred_um is None else y_um - self._y_pred_um
        y_model_um = (-a1d * y_um - a2d * self._y_prev_um + b1d * self._v_now_volt
                      + b2d * self._v_before_volt)
        self._y_pred_um = y_model_um
        self._y_prev_um = y_um
        return y_model_um + error_um

    def _sample_again(self, r_future_um: np.ndarray, y_um: float) -> float:
        """Sample k computed from the state saved before it and the measured y(k); returns its
        voltage (V).  With Cpre, Cpre r(k) is :attr:`r_filtered_um` and Cpre's state after
        sample k is saved."""
        inner = self.inner
        inner.restore_control_state(self._saved)
        prefilter = self.prefilter
        if prefilter is None:
            return inner.command(r_future_um[:-1], y_um)
        prefilter.restore_filter_state(self._saved_filter)
        r_drive_um = prefilter.filter_ahead(r_future_um[:-1])
        self.r_filtered_um = float(r_drive_um[0])
        v_volt = inner.command(r_drive_um, y_um, r_future_um[:-1])
        prefilter.select(inner.active_controller)
        return v_volt

    def initial_voltage(self, r_future_um: np.ndarray, y_um: float) -> float:
        """v(0) (V): the voltage the plant gets over [t_0, t_1], before the first step.

        The direct loop's first sample, computed from r(0 ..) and y(0) when the loop starts
        (the controller FMU computes it when it leaves initialization mode): without it a
        Jacobi master would apply 0 over the first step, the direct loop's v(0) only when
        r(0) = y(0) = 0.  The controller's state stays the one before sample 0, which step 0
        computes again (:meth:`measure`); the predictor takes v(0) as applied.
        """
        v_volt = self._sample_again(r_future_um, y_um)
        self.inner.restore_control_state(self._saved)
        if self.prefilter is not None:
            self.prefilter.restore_filter_state(self._saved_filter)
        self._v_now_volt = v_volt
        return v_volt

    def measure(self, r_future_um: np.ndarray, y_um: float) -> None:
        """Step 1 for step k: sample k again from the measured y(k), for the controller's state
        only (:meth:`command` does it itself when the master has not called this first)."""
        self._sample_again(r_future_um, y_um)
        inner = self.inner
        if self.prefilter is not None:
            self._saved_filter = self.prefilter.filter_state()
        inner.set_applied_voltage(self._v_now_volt)
        self._saved = inner.control_state()
        self._measured = True

    def command(self, r_future_um: np.ndarray, y_um: float) -> float:
        """The voltage of sample k+1 (V) from ``r_future_um`` = r(k) .. r(k+1+HP) and y(k)."""
        if not self._measured:
            self.measure(r_future_um, y_um)
        self._measured = False
        inner = self.inner
        y_next_um = self.predict_um(y_um)
        prefilter = self.prefilter
        if prefilter is None:
            v_volt = inner.command(r_future_um[1:], y_next_um)
        else:  # from Cpre's state after sample k, which the next measure restores: what the
            # filter and its selection do here is thrown away there
            r_next_um = r_future_um[1:]
            v_volt = inner.command(prefilter.filter_ahead(r_next_um), y_next_um, r_next_um)
        self._v_before_volt = self._v_now_volt
        self._v_now_volt = v_volt
        return v_volt
