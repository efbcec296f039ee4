"""The discrete PI bank (ZOH at T), one fixed PI, and the discrete phase pre-compensator.

PI discretisation
-----------------
Each controller is ``C_i(s) = kp_i + ki_i / s``.  Its zero-order-hold equivalent at sample time T
is ``C_i(z) = kp_i + ki_i T / (z - 1)`` (the ZOH equivalent of ``1/s`` is ``T / (z - 1)``):
the integrator is a forward-Euler sum.  Two integrator forms (docs/method.md §4):

shared (default)
    one integrator state I common to the three PIs:
    ``v(k) = kp_i e(k) + I(k)``, ``I(k+1) = I(k) + ki_i T e(k)``.
    A switch from i to j makes v jump by ``(kp_j - kp_i) e(k)``.
velocity (bumpless)
    the incremental form with state ``(v(k-1), e(k-1))``:
    ``v(k) = v(k-1) + kp_i (e(k) - e(k-1)) + ki_i T e(k-1)``.
    For a fixed i both forms give the same v; at a switch the velocity form continues from
    the previous voltage (no proportional jump).

Amplifier limits (anti-windup)
    With the amplifier's range ``[v_min, v_max]`` given (the scenario's ``plant.v_min_volt``,
    ``plant.v_max_volt``), v(k) is clamped to it, so the voltage the bank puts out, records and
    remembers is the one the amplifier applies.  The velocity form then continues from the
    clamped v(k-1) (its natural anti-windup); the shared form integrates only while the
    output is not saturated or the error drives it back into the range (conditional
    integration).  Without limits (the default, infinite) nothing changes.

Both are written as one linear state space per controller (used by the supervisor's
predictor): ``x(k+1) = Ac_i x(k) + Bc_i e(k)``, ``v(k) = Cc_i x(k) + Dc_i e(k)``.

Phase pre-compensator
---------------------
``Cpre(s) = k (s + b) / (s + a)`` is discretised by the bilinear (Tustin) transform prewarped at
the design frequency w0, ``s = c (1 - z^-1) / (1 + z^-1)`` with ``c = w0 / tan(w0 T / 2)``, so
the discrete filter's response at w0 equals the continuous design's exactly (the design
condition ``Cpre(j w0) T(j w0) = 1`` is a condition at w0).  ZOH would shift the phase at w0
by about w0 T / 2 and is not used.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from cosim.plant.data import PlantModel

__all__ = [
    "AdaptFunction", "FixedPI", "INTEGRATOR_FORMS", "PIBank", "PrecompensatorBank",
    "PrecompensatorDesign", "adapt_bank", "check_voltage_limits", "pi_state_space",
    "tustin_prewarped",
]

AdaptFunction = Callable[[float, float, PlantModel, PlantModel], tuple[float, float]]
"""``adapt(kp, ki, nominal, estimate) -> (kp_est, ki_est)`` (docs/method.md §6)."""

INTEGRATOR_FORMS = ("shared", "velocity")


def pi_state_space(kp: np.ndarray, ki: np.ndarray, sample_time_s: float,
                   integrator: str = "shared") -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                        np.ndarray]:
    """State-space matrices of the discrete PI bank in either integrator form.

    Parameters
    ----------
    kp, ki : array of shape (M,)
        Proportional gain (V/um) and integral gain (V/(um s)) of each controller.
    sample_time_s : float
        T, s.
    integrator : {"shared", "velocity"}

    Returns
    -------
    Ac : (M, nc, nc), Bc : (M, nc), Cc : (M, nc), Dc : (M,)
        ``x(k+1) = Ac[i] x + Bc[i] e``, ``v = Cc[i] . x + Dc[i] e`` (nc = 1 shared, 2 velocity).
    """
    kp = np.asarray(kp, dtype=float)
    ki_t = np.asarray(ki, dtype=float) * sample_time_s
    m = kp.size
    if integrator == "shared":
        ac = np.ones((m, 1, 1))
        bc = ki_t.reshape(m, 1)
        cc = np.ones((m, 1))
    elif integrator == "velocity":
        ac = np.zeros((m, 2, 2))
        ac[:, 0, 0] = 1.0
        ac[:, 0, 1] = ki_t - kp
        bc = np.stack([kp, np.ones(m)], axis=1)
        cc = np.stack([np.ones(m), ki_t - kp], axis=1)
    else:
        raise ValueError(f"integrator must be one of {INTEGRATOR_FORMS}, got {integrator!r}")
    return ac, bc, cc, kp.copy()


def check_voltage_limits(v_limits_volt) -> tuple[float, float]:
    """``(v_min, v_max)`` in V as floats; refused (ValueError) unless v_min < v_max, no NaN."""
    v_min_volt, v_max_volt = (float(v) for v in v_limits_volt)
    if not v_min_volt < v_max_volt:  # also NaN
        raise ValueError(f"v_limits_volt = ({v_min_volt!r}, {v_max_volt!r}): expected "
                         "v_min < v_max (V)")
    return v_min_volt, v_max_volt


class PIBank:
    """M discrete PIs sharing one controller state (either integrator form).

    Parameters
    ----------
    kp, ki : sequence of float
        Gains of each controller (V/um, V/(um s)).
    sample_time_s : float
        T, s.
    integrator : {"shared", "velocity"}
    v_limits_volt : (float, float)
        The amplifier's range ``(v_min, v_max)``, V: v is clamped to it, with anti-windup
        (module docstring).  Default unlimited.
    """

    def __init__(self, kp, ki, sample_time_s: float, integrator: str = "shared",
                 v_limits_volt: tuple[float, float] = (-math.inf, math.inf)):
        if integrator not in INTEGRATOR_FORMS:
            raise ValueError(f"integrator must be one of {INTEGRATOR_FORMS}, got {integrator!r}")
        self.sample_time_s = float(sample_time_s)
        self.integrator = integrator
        self.v_min_volt, self.v_max_volt = check_voltage_limits(v_limits_volt)
        self._limited = math.isfinite(self.v_min_volt) or math.isfinite(self.v_max_volt)
        self._kp = [float(x) for x in kp]
        self._ki_t = [float(x) * self.sample_time_s for x in ki]
        self._integral_volt = 0.0
        self._v_prev_volt = 0.0
        self._e_prev_um = 0.0

    @property
    def size(self) -> int:
        return len(self._kp)

    @property
    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        """``(kp, ki)`` arrays (V/um, V/(um s))."""
        return np.array(self._kp), np.array(self._ki_t) / self.sample_time_s

    def set_gains(self, kp, ki) -> None:
        """Replace the gains; the controller state is kept."""
        self._kp = [float(x) for x in kp]
        self._ki_t = [float(x) * self.sample_time_s for x in ki]

    def state(self) -> np.ndarray:
        """The state vector of :func:`pi_state_space`: ``[I]`` or ``[v(k-1), e(k-1)]``."""
        if self.integrator == "shared":
            return np.array([self._integral_volt])
        return np.array([self._v_prev_volt, self._e_prev_um])

    def write_state(self, out: np.ndarray) -> None:
        """Write :meth:`state` into ``out`` (no allocation)."""
        if self.integrator == "shared":
            out[0] = self._integral_volt
        else:
            out[0] = self._v_prev_volt
            out[1] = self._e_prev_um

    def control_state(self) -> tuple[float, float, float]:
        """The state that :meth:`step` advances (for :meth:`restore_control_state`)."""
        return self._integral_volt, self._v_prev_volt, self._e_prev_um

    def restore_control_state(self, state: tuple[float, float, float]) -> None:
        """Return to a state of :meth:`control_state` (the gains are not part of it)."""
        self._integral_volt, self._v_prev_volt, self._e_prev_um = state

    def step(self, index: int, e_um: float) -> float:
        """Apply controller ``index`` to the error ``e_um``: return v (V) and advance the state
        (v clamped to the amplifier's range, with anti-windup, when one is given)."""
        kp = self._kp[index]
        if self.integrator == "shared":
            v_volt = kp * e_um + self._integral_volt
            increment_volt = self._ki_t[index] * e_um
            if self._limited:
                v_volt, increment_volt = self._clamp_shared(v_volt, increment_volt)
            self._integral_volt += increment_volt
        else:
            v_volt = (self._v_prev_volt + kp * (e_um - self._e_prev_um)
                      + self._ki_t[index] * self._e_prev_um)
            if self._limited:
                v_volt = min(max(v_volt, self.v_min_volt), self.v_max_volt)
            self._v_prev_volt = v_volt
            self._e_prev_um = e_um
        return v_volt

    def _clamp_shared(self, v_volt: float, increment_volt: float) -> tuple[float, float]:
        """The clamped v and the integrator's increment under conditional integration: none
        while v is beyond a limit and the increment would push it further."""
        if v_volt > self.v_max_volt:
            return self.v_max_volt, min(increment_volt, 0.0)
        if v_volt < self.v_min_volt:
            return self.v_min_volt, max(increment_volt, 0.0)
        return v_volt, increment_volt


class FixedPI:
    """One PI of the bank, always applied: the fixed-controller mode (a :class:`cosim.loop.interfaces.Controller`).

    With ``adapt`` given, :meth:`set_model` adapts the gains to the new model (docs/method.md §6);
    without it the gains stay the published ones.
    """

    lookahead_samples = 0

    def __init__(self, kp, ki, index: int, sample_time_s: float, integrator: str = "shared",
                 nominal: PlantModel | None = None, adapt: AdaptFunction | None = None,
                 v_limits_volt: tuple[float, float] = (-math.inf, math.inf)):
        self._kp0 = [float(x) for x in kp]
        self._ki0 = [float(x) for x in ki]
        self._bank = PIBank(kp, ki, sample_time_s, integrator, v_limits_volt)
        self._index = int(index)
        self._nominal = nominal
        self._adapt = adapt
        self.model = nominal

    @property
    def active_controller(self) -> int:
        return self._index

    def control_state(self):
        """What :meth:`command` advances (the bank's state), for :meth:`restore_control_state`."""
        return self._bank.control_state()

    def restore_control_state(self, state) -> None:
        self._bank.restore_control_state(state)

    def set_applied_voltage(self, v_volt: float) -> None:
        """The voltage the plant got for the last sample (a fixed PI does not predict: unused)."""

    @property
    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        return self._bank.gains

    def command(self, r_future_um: np.ndarray, y_um: float,
                r_score_um: np.ndarray | None = None) -> float:  # noqa: ARG002 - no scoring
        return self._bank.step(self._index, float(r_future_um[0]) - y_um)

    def set_model(self, model: PlantModel) -> None:
        self.model = model
        if self._adapt is None or self._nominal is None:
            return
        kp, ki = adapt_bank(self._kp0, self._ki0, self._nominal, model, self._adapt)
        self._bank.set_gains(kp, ki)


def adapt_bank(kp0, ki0, nominal: PlantModel, model: PlantModel,
               adapt: AdaptFunction) -> tuple[list[float], list[float]]:
    """Adapt every PI of the bank to ``model``: ``C_est ~ C G0 / G_est`` (docs/method.md §6)."""
    kp, ki = [], []
    for kp_i, ki_i in zip(kp0, ki0):
        kp_est, ki_est = adapt(kp_i, ki_i, nominal, model)
        kp.append(float(kp_est))
        ki.append(float(ki_est))
    return kp, ki


# --------------------------------------------------------------------------------------------
# Phase pre-compensator on the reference path


def tustin_prewarped(k: float, b_rad_s: float, a_rad_s: float, w0_rad_s: float,
                     sample_time_s: float) -> tuple[float, float, float]:
    """Discretise ``k (s + b) / (s + a)`` by Tustin prewarped at ``w0_rad_s``.

    Returns
    -------
    (n0, n1, d1) : floats
        ``Cpre(z) = (n0 + n1 z^-1) / (1 + d1 z^-1)``.
    """
    c = w0_rad_s / math.tan(w0_rad_s * sample_time_s / 2.0)
    den0 = c + a_rad_s
    return k * (c + b_rad_s) / den0, k * (b_rad_s - c) / den0, (a_rad_s - c) / den0


@dataclass(frozen=True)
class PrecompensatorDesign:
    """``Cpre(s) = k (s + b) / (s + a)`` for one controller (a, b in rad/s)."""

    k: float
    b_rad_s: float
    a_rad_s: float


class PrecompensatorBank:
    """One discrete Cpre per controller on the reference path, following the active controller.

    ``design(model, kp, ki) -> list[PrecompensatorDesign]`` gives the continuous designs for a
    plant model and the bank's gains (it wraps ``cosim.design.precompensator.design_precompensator``).
    r(k) is filtered with the Cpre of the controller active at the previous sample (the
    supervisor decides after the filter).  :meth:`filter_ahead` also returns the filtered
    future reference the supervisor predicts with: the current filter continued over the
    known future samples (one precomputed matrix product).

    ``offset_um`` (a sine's offset) passes by the filter, which sees ``r - offset_um`` only:
    Cpre is designed for the tone, and its DC gain (0.99 for the shipped design) on an offset
    would be a steady error the supervisor then fights (0.11 um and 229 switches in 1 s on a 20
    um offset, where a zero offset gives 2).  The state is kept in those deviations.
    """

    def __init__(self, design: Callable[[PlantModel, np.ndarray, np.ndarray],
                                        list[PrecompensatorDesign]],
                 frequency_hz: float, sample_time_s: float, lookahead_samples: int,
                 offset_um: float = 0.0):
        self._design = design
        self._offset_um = float(offset_um)
        self._w0_rad_s = 2.0 * math.pi * frequency_hz
        self._sample_time_s = sample_time_s
        self._length = lookahead_samples + 1
        self._r_prev_um = 0.0
        self._out_prev_um = 0.0
        self._active = 0
        self._state = np.zeros(2)
        self._out = np.zeros(self._length)
        self._tmp = np.zeros(self._length)
        self._deviation = np.zeros(self._length)
        self._input_maps: list[np.ndarray] = []
        self._state_maps: list[np.ndarray] = []
        self._coefficients: list[tuple[float, float, float]] = []
        self.designs: list[PrecompensatorDesign] = []

    def set_model(self, model: PlantModel, kp: np.ndarray, ki: np.ndarray) -> None:
        """Redesign the Cpre of every controller for ``model`` and gains ``kp``, ``ki``."""
        self.designs = list(self._design(model, kp, ki))
        # A shared bank repeats one design object: discretise it and build its maps once.
        done: dict[int, tuple] = {}
        self._coefficients, self._input_maps, self._state_maps = [], [], []
        for d in self.designs:
            if id(d) not in done:
                coefficients = tustin_prewarped(d.k, d.b_rad_s, d.a_rad_s, self._w0_rad_s,
                                                self._sample_time_s)
                done[id(d)] = (coefficients, *_first_order_maps(*coefficients, self._length))
            coefficients, input_map, state_map = done[id(d)]
            self._coefficients.append(coefficients)
            self._input_maps.append(input_map)
            self._state_maps.append(state_map)

    def select(self, index: int) -> None:
        """Use the Cpre of controller ``index`` from the next sample on."""
        self._active = index

    def settle(self, r_um: float) -> None:
        """Start the filter at its steady state for a reference held at ``r_um`` before t = 0
        (:func:`cosim.loop.signals.level_before_start_um`): r(-1) = r_um and Cpre r(-1) =
        Cpre(1) r_um (the active Cpre's DC gain; both as deviations from the offset).  From
        rest a reference that does not start there (a sine's offset) would be a step into the
        lead filter, whose high-frequency gain (~10 at T = 1 ms) kicks the filtered reference
        far beyond the stage's travel."""
        n0, n1, d1 = self._coefficients[self._active]
        deviation_um = float(r_um) - self._offset_um
        self._r_prev_um = deviation_um
        self._out_prev_um = (n0 + n1) / (1.0 + d1) * deviation_um

    def filter_state(self) -> tuple[float, float, int]:
        """What :meth:`filter_ahead` and :meth:`select` advance: r(k-1), Cpre r(k-1) and the
        controller whose Cpre filters next (for :meth:`restore_filter_state`; the designs are
        not part of it)."""
        return self._r_prev_um, self._out_prev_um, self._active

    def restore_filter_state(self, state: tuple[float, float, int]) -> None:
        self._r_prev_um, self._out_prev_um, self._active = state

    def filter_ahead(self, r_future_um: np.ndarray) -> np.ndarray:
        """Filter r(k) (advancing the state) and predict the filtered r(k+1..k+L).

        Returns a view of an internal buffer, valid until the next call.
        """
        self._state[0] = self._r_prev_um
        self._state[1] = self._out_prev_um
        if self._offset_um != 0.0:  # (without one, the arithmetic of r itself, to the bit)
            r_future_um = np.subtract(r_future_um, self._offset_um, out=self._deviation)
        np.dot(self._input_maps[self._active], r_future_um, out=self._out)
        np.dot(self._state_maps[self._active], self._state, out=self._tmp)
        self._out += self._tmp
        self._r_prev_um = float(r_future_um[0])
        self._out_prev_um = float(self._out[0])
        if self._offset_um != 0.0:
            self._out += self._offset_um
        return self._out


def _first_order_maps(n0: float, n1: float, d1: float, length: int) -> tuple[np.ndarray,
                                                                          np.ndarray]:
    """Matrices of ``y(j) = n0 r(j) + n1 r(j-1) - d1 y(j-1)``, j = 0..length-1.

    ``y = input_map @ r + state_map @ [r(-1), y(-1)]``.  The Toeplitz ``input_map[j, i] =
    h(j - i)`` (i <= j) is gathered in one indexing from the impulse response (the same values
    as :func:`_first_order_maps_reference`'s row-by-row copy).
    """
    state_map = np.empty((length, 2))
    # impulse response h(0) = n0, h(j) = (n1 - d1 n0) (-d1)^(j-1); h(length) = 0 pads the
    # upper triangle
    h = np.zeros(length + 1)
    h[0] = n0
    if length > 1:
        h[1:length] = (n1 - d1 * n0) * (-d1) ** np.arange(length - 1)
    input_map = h[_lower_lags(length)]
    powers = (-d1) ** np.arange(length)
    state_map[:, 0] = n1 * powers
    state_map[:, 1] = -d1 * powers
    return input_map, state_map


@functools.lru_cache(maxsize=8)
def _lower_lags(length: int) -> np.ndarray:
    """``j - i`` where ``i <= j``, else ``length`` (the index of a zero), shape (length, length)."""
    lag = np.subtract.outer(np.arange(length), np.arange(length))
    lag = np.where(lag >= 0, lag, length)
    lag.setflags(write=False)
    return lag


def _first_order_maps_reference(n0: float, n1: float, d1: float, length: int
                                ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_first_order_maps` row by row (the reference form, for tests)."""
    input_map = np.zeros((length, length))
    state_map = np.zeros((length, 2))
    h = np.zeros(length)
    h[0] = n0
    if length > 1:
        h[1:] = (n1 - d1 * n0) * (-d1) ** np.arange(length - 1)
    for j in range(length):
        input_map[j, : j + 1] = h[j::-1]
    powers = (-d1) ** np.arange(length)
    state_map[:, 0] = n1 * powers
    state_map[:, 1] = -d1 * powers
    return input_map, state_map
