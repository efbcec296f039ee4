"""What defines a simulated PZT stage (:class:`PlantConfig`) and the plant interface the master steps.

Two implementations: the plant FMU stepped by fmpy (:class:`cosim.fmu.plant.FmuPlant`) and the
in-process LTI plant (:class:`cosim.plant.lti.LtiPlant`); they agree to rounding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from cosim.plant.data import PlantModel

__all__ = ["BoucWen", "PlantConfig", "PlantSample", "Plant", "drift_gain"]


def drift_gain(gain_drift_per_s: float, t_s):
    """The factor ``1 + gain_drift_per_s t`` by which the gain drift scales the plant's b1 and
    b0 at time ``t_s`` (s; a float or an array of them), ``t`` the step's start: what the
    plants run (the in-process plant's step inlines it)."""
    return 1.0 + gain_drift_per_s * t_s


@dataclass(frozen=True)
class BoucWen:
    """Bouc-Wen hysteresis on the amplifier voltage (docs/method.md §9; off when alpha == 0).

    The plant is driven by ``v - h`` with ``dh/dt = alpha dv/dt - beta |dv/dt| h - gamma dv/dt |h|``
    (h in V).  Typical PZT values are alpha ~ 0.1-0.4, beta ~ gamma ~ 0.005-0.05 1/V.
    """

    alpha: float = 0.0
    beta: float = 0.0
    gamma: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.alpha != 0.0 or self.beta != 0.0 or self.gamma != 0.0


@dataclass(frozen=True)
class PlantConfig:
    """Everything that defines a simulated PZT stage, for the FMU and the in-process plant alike.

    ``plants`` are the candidate true models (default: the ten identified ones).  With
    ``switch_period_s == 0`` the plant ``active_index`` (1-based) is used throughout; with a
    positive period the active plant is redrawn at random every ``switch_period_s`` seconds from
    ``switch_seed``.  Sensor noise is Gaussian, ``noise_std_um`` standard deviation, from
    ``noise_seed``.  ``v_min_volt``/``v_max_volt`` saturate the amplifier (infinite = off).
    ``gain_drift_per_s`` scales the plant gain by ``1 + gain_drift_per_s * t`` (0 = off).
    ``redraw_state`` says what a redraw does to the state: ``"physical"`` (default) keeps the
    position y and the velocity dy/dt continuous under the input in effect, ``"canonical"``
    keeps the observer-canonical state (x1, x2), so y is continuous and dy/dt jumps by
    ``-(a1' - a1) y + (b1' - b1) u``.
    """

    plants: tuple[PlantModel, ...]
    active_index: int = 4
    switch_period_s: float = 0.0
    switch_seed: int = 0
    noise_std_um: float = 0.0
    noise_seed: int = 0
    v_min_volt: float = -math.inf
    v_max_volt: float = math.inf
    hysteresis: BoucWen = field(default_factory=BoucWen)
    gain_drift_per_s: float = 0.0
    redraw_state: str = "physical"


REDRAW_STATES = ("physical", "canonical")
"""What a plant redraw keeps: position and velocity, or the observer-canonical state."""
REDRAW_STATE_CODES = {"physical": 1, "canonical": 0}
"""The plant FMU's Integer parameter ``redraw_state`` for each choice."""


@dataclass(frozen=True)
class PlantSample:
    """The plant's outputs at the current communication point."""

    y_um: float
    y_true_um: float
    active_index: int


@runtime_checkable
class Plant(Protocol):
    """A plant stepped at the master's communication points."""

    def read(self) -> PlantSample:
        """Outputs at the current time."""

    def step(self, v_volt: float, dt_s: float) -> None:
        """Hold ``v_volt`` over ``[t, t + dt_s]`` and advance to ``t + dt_s``."""

    def close(self) -> None:
        """Release resources (an FMU instance, a temporary folder)."""
