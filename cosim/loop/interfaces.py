"""The interfaces the master composes besides the plant: estimator, controller, reference filter.

The master (:mod:`cosim.loop.master`) knows only these and :class:`cosim.plant.interface.Plant`.
Any implementation can be swapped in: the ONNX, native XGBoost, least-squares or nominal
estimator; the switching supervisor or one fixed PI; a phase pre-compensator or none.

Timing convention of one master step k (t = k T): the master reads the plant's outputs at t,
feeds the estimator, asks the controller for v(k), then steps the plant over [t, t + T] with v(k)
held constant (zero-order hold).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from cosim.plant.data import PlantModel
from cosim.plant.interface import Plant, PlantSample

__all__ = ["Plant", "PlantSample", "Estimator", "Guard", "Controller", "ReferenceFilter"]


@runtime_checkable
class Estimator(Protocol):
    """An on-line plant estimator fed one sample at a time; it keeps its own history.

    The master calls ``update(y(t_k), v(t_k-1))`` (the voltage applied over the last step); under
    delay compensation it feeds complete rows ``update(y(t_k), v(t_k))`` one sample ahead and
    needs ``v_lag_samples = 0`` on the estimator (the registry's all take it).
    """

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        """Take the newest sample; return the current estimate, or None while it has none."""

    def reset(self) -> None:
        """Forget the history."""


@runtime_checkable
class Guard(Protocol):
    """Decides whether an estimate may reach the controllers.

    A guard that judges estimates against the recent data may also offer
    ``observe(y_um, v_volt)``: the master then feeds it every sample, as it feeds the estimator
    (looked up once per run; the nu-gap guard has none), and ``observe_row(y_um, v_volt)`` for
    the complete rows of M.E. one sample ahead under delay compensation (:mod:`cosim.loop.master`).
    And it may offer ``refuse_after_accept()``: the master calls it when the controllers could
    not use the model the guard has just accepted (their adaptation raised), so that the guard's
    model in use is again the one the controllers kept; the guard then counts the refusal in
    ``rejected_count`` (without the method, the master counts it).
    """

    rejected_count: int
    """Estimates refused so far."""

    def accept(self, model: PlantModel | None) -> PlantModel | None:
        """The model to use (``model`` or a safe substitute), or None to keep the current one."""


@runtime_checkable
class Controller(Protocol):
    """Computes the amplifier voltage from the reference (now and ahead) and the measurement.

    The switching supervisor and one fixed PI both implement it.
    """

    lookahead_samples: int
    """How many future reference samples ``command`` wants after r(k)."""

    @property
    def active_controller(self) -> int:
        """0-based index of the PI applied at the last ``command`` (0 = f, 1 = m, 2 = s)."""

    @property
    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        """``(kp, ki)`` of the bank as used now (adapted to the current model)."""

    def command(self, r_future_um: np.ndarray, y_um: float,
                r_score_um: np.ndarray | None = None) -> float:
        """``r_future_um[0]`` is r(k); further entries are the known future reference samples.

        With a pre-compensator ``r_future_um`` is the filtered reference (the loop acts on it)
        and ``r_score_um`` the raw one, which a predictive controller scores against."""

    def set_model(self, model: PlantModel) -> None:
        """Use ``model`` as the predictor's plant model (adapting the controllers to it)."""


@runtime_checkable
class ReferenceFilter(Protocol):
    """A causal filter on the reference path (the phase pre-compensator bank)."""

    def filter_ahead(self, r_future_um: np.ndarray) -> np.ndarray:
        """Filter r(k), advancing the state, and return the filtered r(k .. k + lookahead)."""

    def select(self, index: int) -> None:
        """Follow controller ``index`` (0-based) from the next sample on."""

    def set_model(self, model: PlantModel, kp: np.ndarray, ki: np.ndarray) -> None:
        """Redesign for ``model`` and the bank's current gains."""
