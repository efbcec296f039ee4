"""The in-process PZT stage: the same semantics as the plant FMU, stepped from Python.

:class:`LtiPlant` implements :class:`cosim.plant.interface.Plant` and matches the FMU built from
``fmus/pzt_stage`` (see :mod:`cosim.fmu.build`) to rounding, so the master can use either.

Semantics (shared with the FMU, ``fmus/pzt_stage/model.c``)
-----------------------------------------------------------
State realisation
    Each model ``(b1 s + b0) / (s^2 + a1 s + a0)`` is run in observer canonical form::

        dx1/dt = -a1 x1 + x2 + b1 u,   dx2/dt = -a0 x1 + b0 u,   y_true = x1

    so x1 is the true displacement (um) and ``dy/dt = -a1 x1 + x2 + b1 u``.  The initial state
    is zero.
Plant redraw (``redraw_state``)
    ``"physical"`` (default): the stage's position and velocity do not jump when its
    coefficients change, so at a redraw from (b1, b0, a1, a0) to (b1', b0', a1', a0') under the
    input u in effect from the redraw on, x1 is kept and
    ``x2' = x2 + (a1' - a1) x1 + (b1 - b1') u`` (:func:`physical_redraw_x2`): y and dy/dt are
    continuous.  ``"canonical"``: (x1, x2) is kept, y is continuous and dy/dt jumps by
    ``-(a1' - a1) y + (b1' - b1) u`` (a coefficient change of the realisation, not of a
    mechanism: at a high operating point the jump is large).
One communication step ``step(v, h)`` over ``[t, t + h]``
    1. ``v`` must be finite and ``h > 0`` (else ``ValueError``; the FMU returns ``fmi2Error``).
    2. Amplifier saturation: ``v_sat = min(max(v, v_min), v_max)``.
    3. Hysteresis (Bouc-Wen, off unless alpha, beta or gamma is non-zero): the input is held
       over the step, so dv/dt is zero inside a step and the whole change of v happens at the
       step's start.  Bouc-Wen is rate independent, ``dh/dv = alpha - beta sign(dv) h -
       gamma |h|``, and h is carried from the previous ``v_sat`` to the new one by classical RK4
       in v with :data:`HYSTERESIS_SUBSTEPS` equal sub-steps (accurate to ~1e-8 V for the sub-volt
       jumps of a 1 ms step; ~1e-4 V over a 15 V jump in which h changes sign, because of the
       |h| kink).  The plant is driven by
       ``u = v_sat - h``, held over the step.
    4. Gain drift: ``u`` is multiplied by ``1 + gain_drift_per_s * t`` (t = the step's start),
       held over the step.
    5. The linear part is integrated exactly: ``x <- Phi x + Gamma u`` with
       ``[Phi Gamma; 0 1] = expm([A B; 0 0] h)`` (zero-order hold), cached per (plant, h).
       A step that crosses a redraw time is split there, each piece exact for its own plant.
    6. If the new state is not finite (a huge v with no saturation) the step is refused and the
       state left as it was.
Random plant redraw (``switch_period_s = P > 0``)
    The active plant during ``[j P, (j + 1) P)`` is drawn from ``switch_seed`` by
    :func:`cosim.plant.counter_rng.redraw_index`; the index changes only at multiples of P (times
    within ``1e-9 P`` of a multiple count as on it).  With ``P = 0``, ``active_index`` is used.
Sensor noise
    ``y = y_true + noise_std_um * n_k``, where ``n_k`` is the k-th standard normal of
    ``noise_seed`` (:func:`cosim.plant.counter_rng.standard_normal`) and k is the number of completed
    communication steps (k = 0 before the first step).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from cosim.plant.interface import REDRAW_STATES, BoucWen, PlantConfig, PlantSample, drift_gain
from cosim.plant.counter_rng import (
    STREAM_NOISE,
    STREAM_REDRAW,
    check_seed,
    redraw_index,
    standard_normal,
    stream_key,
)
from cosim.plant.data import PlantModel

__all__ = [
    "HYSTERESIS_SUBSTEPS", "LtiPlant", "MAX_REDRAWS_PER_STEP", "MAX_REDRAW_INTERVAL",
    "MAX_NOISE_STD_UM", "MIN_SWITCH_PERIOD_S", "SWITCH_TIME_TOL", "ZOH_CACHE_ENTRIES",
    "bouc_wen_jump", "physical_redraw_x2", "switch_interval", "validate_config", "zoh_matrices",
]

HYSTERESIS_SUBSTEPS = 16
"""RK4 sub-steps (in voltage) over one change of the held input, FMU parameter ``bw_substeps``."""

SWITCH_TIME_TOL = 1e-9
"""Times within this fraction of the switch period of a multiple of it count as on it."""

ZOH_CACHE_ENTRIES = 256
"""The ZOH maps a plant keeps, one per (plant, step size): a fixed-step master needs one per
plant; a caller stepping with ever new sizes would otherwise grow the cache without end (it
is emptied when full)."""

MAX_REDRAWS_PER_STEP = 100_000.0
"""A step may span at most this many redraw periods (each one is a ZOH piece); the FMU alike."""

MIN_SWITCH_PERIOD_S = 1e-6
"""The shortest redraw period, s (0 = no redraw); the FMU alike.  In model exchange every redraw
is a time event: fmpy's simulate_fmu took 0.15 to 0.5 ms an event (two output rows each), so
1e-6 s costs minutes a simulated second, while 1e-9 s would take days and 1e-12 s years (it was
taken without a word: 1 ms of 1e-12 s was still running after 60 s); a co-simulation step takes
up to MAX_REDRAWS_PER_STEP pieces.  A plant redrawn faster than a microsecond means nothing for a
stage whose plants' time constants are milliseconds."""

MAX_NOISE_STD_UM = 1e3
"""The largest sensor noise std, um; the FMU alike.  A millimetre on a stage of some ten
micrometres' stroke is a value in another unit (pm or nm given as um), and far enough beyond it
(above ~1e307 um) y = y_true + std n overflowed to inf without a word."""

MAX_REDRAW_INTERVAL = 2.0**52
"""A step is taken only while |t| / period stays below this (the redraw boundaries (j + 1) P
are then distinct doubles; beyond, stepping across them would not advance); the FMU alike."""


def zoh_matrices(model: PlantModel, h_s: float) -> tuple[tuple[float, float, float, float],
                                                         tuple[float, float]]:
    """Exact zero-order-hold discretisation of one model in observer canonical form.

    Parameters
    ----------
    model : PlantModel
        ``(b1 s + b0) / (s^2 + a1 s + a0)``, v in V to y in um.
    h_s : float
        Step size in s (> 0).

    Returns
    -------
    phi : tuple of 4 floats
        ``(Phi11, Phi12, Phi21, Phi22)`` of ``Phi = expm(A h)``.
    gamma : tuple of 2 floats
        ``Gamma = int_0^h expm(A s) ds B`` (um/V and um/(V s) for x1 and x2).
    """
    aug = np.array(
        [[-model.a1, 1.0, model.b1], [-model.a0, 0.0, model.b0], [0.0, 0.0, 0.0]], dtype=float
    )
    e = scipy.linalg.expm(aug * h_s)
    return (
        (float(e[0, 0]), float(e[0, 1]), float(e[1, 0]), float(e[1, 1])),
        (float(e[0, 2]), float(e[1, 2])),
    )


def physical_redraw_x2(old: PlantModel, new: PlantModel, x1_um: float, x2: float,
                       u_volt: float) -> float:
    """x2 after a redraw ``old -> new`` that keeps y = x1 and dy/dt continuous under ``u_volt``.

    ``dy/dt = -a1 x1 + x2 + b1 u`` before and ``-a1' x1 + x2' + b1' u`` after are equal.
    """
    return x2 + (new.a1 - old.a1) * x1_um + (old.b1 - new.b1) * u_volt


def switch_interval(t_s: float, period_s: float) -> int:
    """Index j of the redraw interval ``[j P, (j + 1) P)`` that contains ``t_s`` (P > 0).

    The boundaries are the doubles ``(j + 1) * P`` that a step walks over, less
    ``SWITCH_TIME_TOL * P``: from ~2^23 intervals on, the rounding of ``t_s / P`` exceeds the
    tolerance and the quotient at a boundary could floor to the interval before it (t = 32768.005
    s, P = 1 ms), where the walk over the boundaries stayed for ever (the FMU alike).
    """
    j = int(math.floor(t_s / period_s + SWITCH_TIME_TOL))
    tol = SWITCH_TIME_TOL * period_s
    if t_s >= (j + 1) * period_s - tol:
        j += 1
    elif t_s < j * period_s - tol:
        j -= 1
    return j


def bouc_wen_jump(h_volt: float, v_from_volt: float, v_to_volt: float, bw: BoucWen,
                  substeps: int = HYSTERESIS_SUBSTEPS) -> float:
    """Carry the Bouc-Wen state h (V) along a change of voltage by RK4 in v.

    Parameters
    ----------
    h_volt : float
        Hysteresis state before the change, V.
    v_from_volt, v_to_volt : float
        Voltage before and after the change, V.
    bw : BoucWen
        ``dh/dv = alpha - beta sign(dv) h - gamma |h|``.
    substeps : int
        Number of equal RK4 sub-steps in v.

    Returns
    -------
    float
        h after the change, V.
    """
    dv = (v_to_volt - v_from_volt) / substeps
    sign = 1.0 if dv > 0.0 else -1.0
    alpha, beta_s, gamma = bw.alpha, bw.beta * sign, bw.gamma
    h = h_volt
    for _ in range(substeps):
        k1 = alpha - beta_s * h - gamma * abs(h)
        h2 = h + 0.5 * dv * k1
        k2 = alpha - beta_s * h2 - gamma * abs(h2)
        h3 = h + 0.5 * dv * k2
        k3 = alpha - beta_s * h3 - gamma * abs(h3)
        h4 = h + dv * k3
        k4 = alpha - beta_s * h4 - gamma * abs(h4)
        h = h + dv * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
    return h


def validate_config(config: PlantConfig) -> None:
    """Raise ``ValueError`` naming the field when a :class:`PlantConfig` cannot be simulated."""
    n = len(config.plants)
    if n == 0:
        raise ValueError("PlantConfig.plants is empty: expected at least one model")
    if isinstance(config.active_index, bool) or not isinstance(config.active_index, int):
        raise ValueError(f"PlantConfig.active_index = {config.active_index!r}: expected 1..{n}")
    _finite_nonneg(config.switch_period_s, "switch_period_s")
    if 0.0 < config.switch_period_s < MIN_SWITCH_PERIOD_S:
        raise ValueError(f"PlantConfig.switch_period_s = {config.switch_period_s!r} s: expected 0 "
                         f"(no redraw) or a period >= {MIN_SWITCH_PERIOD_S:g} s")
    # the active plant is active_index only without redraws (as the FMU checks it)
    if config.switch_period_s == 0.0 and not 1 <= config.active_index <= n:
        raise ValueError(f"PlantConfig.active_index = {config.active_index!r}: expected 1..{n}")
    _finite_nonneg(config.noise_std_um, "noise_std_um")
    if config.noise_std_um > MAX_NOISE_STD_UM:
        raise ValueError(f"PlantConfig.noise_std_um = {config.noise_std_um!r} um: expected at most "
                         f"{MAX_NOISE_STD_UM:g} um (a sensor noise std in um, not pm or nm)")
    if config.redraw_state not in REDRAW_STATES:
        raise ValueError(f"PlantConfig.redraw_state = {config.redraw_state!r}: expected one of "
                         f"{', '.join(REDRAW_STATES)}")
    check_seed(config.switch_seed, "PlantConfig.switch_seed")
    check_seed(config.noise_seed, "PlantConfig.noise_seed")
    if math.isnan(config.v_min_volt) or math.isnan(config.v_max_volt):
        raise ValueError("PlantConfig.v_min_volt/v_max_volt: NaN is not a saturation limit")
    if config.v_min_volt > config.v_max_volt:
        raise ValueError(
            f"PlantConfig saturation: v_min_volt = {config.v_min_volt} > v_max_volt = "
            f"{config.v_max_volt}: expected v_min_volt <= v_max_volt"
        )
    if not math.isfinite(config.gain_drift_per_s):
        raise ValueError(f"PlantConfig.gain_drift_per_s = {config.gain_drift_per_s}: not finite")
    for name in ("alpha", "beta", "gamma"):
        value = getattr(config.hysteresis, name)
        if not math.isfinite(value):
            raise ValueError(f"PlantConfig.hysteresis.{name} = {value}: not finite")


def _finite_nonneg(value: float, name: str) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"PlantConfig.{name} = {value!r}: expected a finite number >= 0")


class LtiPlant:
    """The PZT stage simulated in process, with the plant FMU's semantics (module docstring).

    Parameters
    ----------
    config : PlantConfig
        The models, redraw schedule, noise, saturation, hysteresis and drift.

    Raises
    ------
    ValueError
        For a configuration the FMU would refuse (see :func:`validate_config`), a non-finite
        input, a step size that is not positive, or a call after :meth:`close`.
    """

    def __init__(self, config: PlantConfig):
        validate_config(config)
        self._config = config
        self._plants = config.plants
        self._n_plants = len(config.plants)
        self._period_s = float(config.switch_period_s)
        self._redraw_key = stream_key(config.switch_seed, STREAM_REDRAW)
        self._noise_key = stream_key(config.noise_seed, STREAM_NOISE)
        self._noise_std_um = float(config.noise_std_um)
        self._v_min_volt = float(config.v_min_volt)
        self._v_max_volt = float(config.v_max_volt)
        self._bw = config.hysteresis
        self._bw_on = config.hysteresis.enabled
        self._drift_per_s = float(config.gain_drift_per_s)
        self._zoh_cache: dict[tuple[int, float], tuple] = {}
        self._closed = False
        self._t_s = 0.0
        self._x1_um = 0.0
        self._x2 = 0.0
        self._h_volt = 0.0
        self._v_applied_volt = 0.0
        self._k = 0
        self._index = self._index_at(0.0)
        self._physical = config.redraw_state == "physical"
        self._state_index = self._index  # the plant whose coefficients the state (x1, x2) has
        self._y_um = self._measure()

    # -- public API -------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Current time, s (the sum of the step sizes taken)."""
        return self._t_s

    def read(self) -> PlantSample:
        """Measured and true displacement (um) and the active plant (1-based) at the current time."""
        if self._closed:
            raise ValueError("LtiPlant.read() after close()")
        return PlantSample(y_um=self._y_um, y_true_um=self._x1_um, active_index=self._index)

    def true_model(self) -> PlantModel:
        """The linear part of the active plant now: its coefficients, b1 and b0 scaled by the
        gain drift ``1 + gain_drift_per_s t`` (hysteresis and saturation are not linear and
        are left out)."""
        model = self._plants[self._index - 1]
        gain = drift_gain(self._drift_per_s, self._t_s)
        if gain == 1.0:
            return model
        return PlantModel(name=model.name, b1=model.b1 * gain, b0=model.b0 * gain, a1=model.a1,
                          a0=model.a0)

    def step(self, v_volt: float, dt_s: float) -> None:
        """Hold ``v_volt`` (V) over ``[t, t + dt_s]`` (s) and advance; see the module docstring."""
        if self._closed:
            raise ValueError("LtiPlant.step() after close()")
        v = float(v_volt)
        dt = float(dt_s)
        if not math.isfinite(v):
            raise ValueError(f"LtiPlant.step: v_volt = {v_volt!r} is not finite")
        if not (math.isfinite(dt) and dt > 0.0 and math.isfinite(self._t_s + dt)):
            raise ValueError(f"LtiPlant.step: dt_s = {dt_s!r}: expected a finite step > 0")
        if self._period_s > 0.0 and dt > MAX_REDRAWS_PER_STEP * self._period_s:
            raise ValueError(
                f"LtiPlant.step: dt_s = {dt_s!r} spans more than {MAX_REDRAWS_PER_STEP:g} plant "
                f"redraw periods of {self._period_s:g} s; use shorter steps"
            )
        if self._period_s > 0.0 and not (
                abs(self._t_s) / self._period_s < MAX_REDRAW_INTERVAL
                and abs(self._t_s + dt) / self._period_s < MAX_REDRAW_INTERVAL):
            raise ValueError(
                f"LtiPlant.step: from t = {self._t_s:g} s: the time is beyond 2^52 plant redraw "
                f"periods of {self._period_s:g} s from 0, where the redraw schedule cannot be "
                "resolved")
        v_sat = min(max(v, self._v_min_volt), self._v_max_volt)
        h = self._h_volt
        if self._bw_on and v_sat != self._v_applied_volt:
            h = bouc_wen_jump(h, self._v_applied_volt, v_sat, self._bw)
        u = v_sat - h
        if self._drift_per_s != 0.0:
            u *= 1.0 + self._drift_per_s * self._t_s
        x1, x2, t_end, state_index = self._advance(u, dt)
        if not (math.isfinite(x1) and math.isfinite(x2) and math.isfinite(h)):
            raise ValueError(
                f"LtiPlant.step: v_volt = {v!r} drives the state to a non-finite value; refused "
                "(set saturation limits)"
            )
        self._x1_um, self._x2, self._h_volt, self._v_applied_volt = x1, x2, h, v_sat
        self._state_index = state_index
        self._t_s = t_end
        self._k += 1
        self._index = self._index_at(t_end)
        self._y_um = self._measure()

    def close(self) -> None:
        """Mark the plant closed; later calls raise ``ValueError``."""
        self._closed = True

    def __enter__(self) -> "LtiPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals --------------------------------------------------------------------------
    def _index_at(self, t_s: float) -> int:
        if self._period_s > 0.0:
            return redraw_index(self._redraw_key, switch_interval(t_s, self._period_s),
                                self._n_plants)
        return self._config.active_index

    def _measure(self) -> float:
        if self._noise_std_um == 0.0:
            return self._x1_um
        return self._x1_um + self._noise_std_um * standard_normal(self._noise_key, self._k)

    def _zoh(self, index: int, h_s: float, cache: bool):
        key = (index, h_s)
        found = self._zoh_cache.get(key)
        if found is None:
            found = zoh_matrices(self._plants[index - 1], h_s)
            if cache:
                if len(self._zoh_cache) >= ZOH_CACHE_ENTRIES:
                    self._zoh_cache.clear()
                self._zoh_cache[key] = found
        return found

    def _advance(self, u: float, dt: float) -> tuple[float, float, float, int]:
        """Exact ZOH over ``[t, t + dt]``, split at redraw times; (x1, x2, t_end, state plant).

        Each piece starts by carrying the state over to its plant when that differs from the
        plant the state was last advanced with (``redraw_state = "physical"``).
        """
        x1, x2 = self._x1_um, self._x2
        state_index = self._state_index
        t0 = self._t_s
        t_end = t0 + dt
        period = self._period_s
        piece = dt
        cache = True
        if period > 0.0:
            while True:
                j = switch_interval(t0, period)
                boundary = (j + 1) * period
                if t_end <= boundary + SWITCH_TIME_TOL * period:
                    break
                index = redraw_index(self._redraw_key, j, self._n_plants)
                x2 = self._carry_over(state_index, index, x1, x2, u)
                state_index = index
                (p11, p12, p21, p22), (g1, g2) = self._zoh(index, boundary - t0, cache=False)
                x1, x2 = p11 * x1 + p12 * x2 + g1 * u, p21 * x1 + p22 * x2 + g2 * u
                t0 = boundary
                piece = t_end - t0
                cache = False
            index = redraw_index(self._redraw_key, j, self._n_plants)
        else:
            index = self._config.active_index
        x2 = self._carry_over(state_index, index, x1, x2, u)
        (p11, p12, p21, p22), (g1, g2) = self._zoh(index, piece, cache=cache)
        x1, x2 = p11 * x1 + p12 * x2 + g1 * u, p21 * x1 + p22 * x2 + g2 * u
        return x1, x2, t_end, index

    def _carry_over(self, old_index: int, new_index: int, x1: float, x2: float,
                    u: float) -> float:
        """x2 for plant ``new_index`` from the state of ``old_index`` (module docstring)."""
        if old_index == new_index or not self._physical:
            return x2
        return physical_redraw_x2(self._plants[old_index - 1], self._plants[new_index - 1], x1,
                                  x2, u)
