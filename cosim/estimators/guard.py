"""The estimate guard: what may reach the controllers, founded on physics and on the data.

Two guards behind one small interface (``accept(model) -> model | None``, ``rejected_count``,
``accepted_count``, and ``observe(y_um, v_volt)`` fed every sample by the master):

:class:`ModelGuard` (the default; docs/method.md §5.2)
    An estimate reaches the controllers only after these tests, in this order (each refusal is
    counted under its reason in ``refusals``):

    1. *physical*: finite, b1, b0, a1, a0 > 0 — stable, positive gain, minimum phase (complex
       poles allowed);
    2. *envelope*: every coefficient within a factor ``envelope_factor`` (2.5) of the nominal's
       (a PZT stage does not change its coefficients by more; the scenario schema's plant
       scales stay within 0.5..2);
    3. *informed directions only*: the change from the model in use is projected onto the
       directions of log(b1, b0, a1, a0) that the recent window informs (the eigenvectors of
       the window's information ``J' G J``, see :meth:`ModelGuard.informed_change`); under a
       single tone or a ramp that is two of the four, and the others stay where they are;
       then the *trust region*: the change is bounded per update, in log units:
       ``step_max_log`` (0.1) for b0, a1, a0 and ``step_max_log_b1`` (0.05) for b1, the
       high-frequency gain that alone sets kp in the adaptation and the least identifiable
       parameter under smooth references.  A larger change is not refused: the candidate is
       moved onto the trust region's boundary (towards the estimate) and tested on;
    4. *supported by the recent data*: over the same ``window_rows`` samples (low-passed as
       the default estimator does, a known sensor noise compensated), the candidate's squared
       equation error must be below the model in use's by more than a floor, the equation-error
       energy the data carry anyway (``window_rows`` times the per-row variance of the noise
       and of ``equation_error_std_um``).  Where the data cannot tell the candidate from the
       model in use (a reference at rest, a direction the reference does not excite), the model
       in use stays: a change needs evidence.  Refused on the whole window, the same test
       (with the newest rows' own informed directions, trust region and floor) is tried on the
       window's newest half, then quarter (``recent_halvings``), once the window is full and
       only while (a) the newest rows inform as many directions as the whole window (not at
       rest after a motion) and (b) the model in use fits the newest rows ``change_ratio`` (30)
       times worse per unit of y energy than the older rows: the trace of a plant that has
       just changed.  After a redraw the whole window is half old data for ``window_rows / 2``
       samples, during which no model, the true one included, explains it better than the one
       in use (``benchmarks/bench_fidelity.py``: the 2 Hz sine with Cpre on redraw seed 7
       at 3.3 % of C.S.'s steady RMSE with the whole window only, 0.9 % with the newest
       rows).  On a plant that has not changed, under a steady excitation, (b) leaves the
       verdict to the whole window; a change of excitation (the fall after a rest at the high
       level of a square) or of a hysteresis branch can pass it too;
    5. *stable adapted bank with a margin*: each PI adapted to the candidate must give closed-loop
       poles within ``|z| <= closed_loop_radius_max`` (0.99) on the candidate *and* on the model
       in use (so that a wrong candidate cannot destabilise the loop around the plant the data
       support now); the nominal design's poles lie within 0.977.  The poles are those of the
       loop the master runs: with ``loop_delay_samples`` (1 under ``coupling = "delayed"``
       without ``delay_compensation``, :attr:`cosim.loop.scenario.Scenario.loop_delay_samples`)
       one more sample of delay, a quartic.  The direct loop's cubic understates the delayed
       loop's radius by as much as 0.05 on lightly damped candidates (G0 with b1, a1 x0.41 and b0, a0
       x2.44: the fast PI adapted to it 0.962 direct, 1.015 delayed);
    6. optionally (``max_nugap``, off by default), a nu-gap to G0 within a bound.

    A candidate that differs from the model in use by less than ``min_change_log`` (0.002) in
    every log-coefficient (before or after the projection) is no update and no refusal: each
    update costs an adaptation and a predictor rebuild, and 0.2 % is far below the 1-3 % by
    which the identified plants differ.  (A dead band at the identified plants' spread, 3.5 %,
    was measured and rejected: it makes updates rare but large, and on ramps under the
    study's redraw M.E. + C.S. got 126 % worse than C.S. where 0.2 % gives +24 %, the oracle's
    +23 %.)

:class:`EstimateGuard`
    The earlier guard: real negative poles, positive gain, left-half-plane zero and a nu-gap to
    G0 within the smallest stability margin of the published PIs (:func:`guard_threshold`).
    Kept for comparison; the controller FMU implements it in C (as it does :class:`ModelGuard`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.errors import UserError
from cosim.paths import MODELS_DIR
from cosim.plant.data import PlantModel

__all__ = [
    "DESIGN_JSON", "EstimateGuard", "GuardSettings", "LOOP_DELAYS", "ModelGuard",
    "REFUSAL_REASONS", "RecentData", "bank_pole_radius", "bank_within_radius",
    "cubic_roots_within", "discrete_char_poly", "guard_threshold", "log_coefficients",
    "pi_stability_margin", "quartic_roots_within",
]

DESIGN_JSON = MODELS_DIR / "design.json"
REFUSAL_REASONS = ("physical", "envelope", "data", "bank", "nugap", "adaptation")


# ----------------------------------------------------------------------------------------------
# Recent data


class RecentData:
    """The last ``window_rows`` rows of low-passed (y um, v V), for the consistency test.

    Fed in the master's convention, ``observe(y(t_k), v(t_k-1))``, or a complete row at once,
    ``observe_row(y(t_k), v(t_k))`` (the voltage applied over [t_k, t_k+1]: the master's
    estimation one sample ahead under delay compensation); both signals go through the
    same first-order low-pass (``lowpass_rad_s``) as the default estimator's.  Preallocated
    double buffer (``buf[i : i + n]`` is always the window, oldest first).
    """

    def __init__(self, window_rows: int = 200, lowpass_rad_s: float = 200.0,
                 sample_time_s: float = 1e-3) -> None:
        self.window_rows = int(window_rows)
        self.alpha = math.exp(-float(lowpass_rad_s) * float(sample_time_s))
        self._size = self.window_rows + 2
        self._buffer = np.zeros((2 * self._size, 2))
        self._flat = self._buffer.reshape(-1)
        self._regressions: dict[int, np.ndarray] = {}  # per row count, filled by gram(), reused
        self.reset()

    def reset(self) -> None:
        self._buffer[:] = 0.0
        self.rows = 0
        self._yf = 0.0
        self._vf = 0.0
        self._pending = None

    def observe(self, y_um: float, v_volt: float) -> None:
        """Take (y(t_k), v(t_k-1)); completes the row (y(t_k-1), v(t_k-1))."""
        pending = self._pending
        self._pending = y_um
        if pending is not None:
            self.observe_row(pending, v_volt)

    def observe_row(self, y_um: float, v_volt: float) -> None:
        """Take the complete row (y(t_j), the voltage applied over [t_j, t_j+1])."""
        a = self.alpha
        self._yf = yf = a * self._yf + (1.0 - a) * y_um
        self._vf = vf = a * self._vf + (1.0 - a) * v_volt
        i = 2 * (self.rows % self._size)
        flat, off = self._flat, 2 * self._size
        flat[i] = flat[i + off] = yf
        flat[i + 1] = flat[i + 1 + off] = vf
        self.rows += 1

    @property
    def ready(self) -> bool:
        return self.rows >= self._size

    def gram(self, rows: int | None = None) -> np.ndarray:
        """Gram (5, 5) of the rows ``[yf(j), yf(j-1), yf(j-2), vf(j-1), vf(j-2)]`` of the window,
        or of its newest ``rows`` rows (before they have come, the missing ones are zeros: no
        evidence)."""
        start = self.rows % self._size
        w = self._buffer[start: start + self._size]
        if rows is not None and rows < self.window_rows:
            w = w[self.window_rows - int(rows):]
        y, v = w[:, 0], w[:, 1]
        n = w.shape[0] - 2
        regression = self._regressions.get(n)  # the column_stack of the five lags, reused
        if regression is None:
            regression = self._regressions[n] = np.empty((n, 5))
        regression[:, 0] = y[2:]
        regression[:, 1] = y[1:-1]
        regression[:, 2] = y[:-2]
        regression[:, 3] = v[1:-1]
        regression[:, 4] = v[:-2]
        return regression.T @ regression


# ----------------------------------------------------------------------------------------------
# Closed-loop check


LOOP_DELAYS = (0, 1)
"""The loop delays the bank check knows, samples beyond the direct loop: 0 (``coupling =
"direct"``, or ``"delayed"`` with ``delay_compensation``), 1 (``"delayed"`` without it)."""


def discrete_char_poly(model: PlantModel, kp: float, ki: float, sample_time_s: float,
                       arx=None, delay_samples: int = 0):
    """Characteristic polynomial of the sampled loop: ZOH model, discrete PI ``kp +
    ki T / (z - 1)``, y read before v is computed (the master's ordering); a cubic, or with
    ``delay_samples`` = 1 (the plant gets v a sample late) a quartic.  ``arx``: the model's
    :func:`cosim.loop.supervisor.discrete_arx`, if already known."""
    from cosim.loop.supervisor import discrete_arx

    return np.array(_loop_coefficients(
        discrete_arx(model, sample_time_s) if arx is None else arx, kp, ki, sample_time_s,
        delay_samples))


def _char_coefficients(arx, kp: float, ki: float, sample_time_s: float
                       ) -> tuple[float, float, float, float]:
    """The coefficients of the direct loop's cubic as a tuple of floats (no array)."""
    a1d, a2d, b1d, b2d = arx
    ki_t = ki * sample_time_s
    # (z^2 + a1d z + a2d)(z - 1) + (b1d z + b2d)(kp z + ki T - kp), expanded
    return (1.0,
            a1d - 1.0 + b1d * kp,
            a2d - a1d + b1d * (ki_t - kp) + b2d * kp,
            -a2d + b2d * (ki_t - kp))


def _delayed_char_coefficients(arx, kp: float, ki: float, sample_time_s: float
                               ) -> tuple[float, float, float, float, float]:
    """The quartic of the loop with one more sample of delay (v(k) applied over [t_k+1,
    t_k+2], ``coupling = "delayed"``): the cubic's plant-and-integrator part times z."""
    a1d, a2d, b1d, b2d = arx
    ki_t = ki * sample_time_s
    # z (z^2 + a1d z + a2d)(z - 1) + (b1d z + b2d)(kp z + ki T - kp), expanded
    return (1.0,
            a1d - 1.0,
            a2d - a1d + b1d * kp,
            -a2d + b1d * (ki_t - kp) + b2d * kp,
            b2d * (ki_t - kp))


def _loop_coefficients(arx, kp: float, ki: float, sample_time_s: float, delay_samples: int):
    """The characteristic coefficients of the loop with ``delay_samples`` (0 or 1) more."""
    if delay_samples == 0:
        return _char_coefficients(arx, kp, ki, sample_time_s)
    if delay_samples == 1:
        return _delayed_char_coefficients(arx, kp, ki, sample_time_s)
    raise ValueError(f"delay_samples = {delay_samples!r}: expected one of {LOOP_DELAYS}")


def cubic_roots_within(char, radius: float) -> bool:
    """Jury's test: every root of the cubic ``char`` (highest power first, leading > 0) lies
    strictly inside ``|z| < radius`` (four inequalities on ``char(radius w)``)."""
    c3, c2, c1, c0 = (float(char[0]) * radius**3, float(char[1]) * radius**2,
                      float(char[2]) * radius, float(char[3]))
    if not c3 > 0.0:
        return False
    at_one = c3 + c2 + c1 + c0
    at_minus_one = -c3 + c2 - c1 + c0
    return (at_one > 0.0 and -at_minus_one > 0.0 and abs(c0) < c3
            and abs(c0 * c0 - c3 * c3) > abs(c0 * c2 - c3 * c1))


def quartic_roots_within(char, radius: float) -> bool:
    """Every root of the quartic ``char`` (highest power first, leading > 0) strictly inside
    ``|z| < radius``: the Schur-Cohn reduction of ``char(radius w)`` to the cubic
    ``c4 p(w) - c0 p*(w)`` (over w), whose roots lie inside the unit circle exactly when the
    quartic's do and ``|c0| < c4``; the cubic then goes to :func:`cubic_roots_within`."""
    c = [float(char[j]) * radius ** (4 - j) for j in range(5)]
    if not (c[0] > 0.0 and abs(c[4]) < c[0]):
        return False
    return cubic_roots_within([c[0] * c[j] - c[4] * c[4 - j] for j in range(4)], 1.0)


def _loop_roots_within(char, radius: float) -> bool:
    return (cubic_roots_within if len(char) == 4 else quartic_roots_within)(char, radius)


def bank_within_radius(model: PlantModel, kp, ki, sample_time_s: float, radius: float,
                       arx=None, delay_samples: int = 0) -> bool:
    """Every closed-loop pole of every PI ``(kp[i], ki[i])`` on ``model`` within ``radius``,
    on the loop with ``delay_samples`` (0 or 1) more samples of delay than the direct one.
    ``arx``: the model's :func:`cosim.loop.supervisor.discrete_arx`, if already known."""
    from cosim.loop.supervisor import discrete_arx

    if arx is None:
        arx = discrete_arx(model, sample_time_s)
    return all(_loop_roots_within(_loop_coefficients(arx, p, i, sample_time_s, delay_samples),
                                  radius)
               for p, i in zip(kp, ki))


def bank_pole_radius(model: PlantModel, kp, ki, sample_time_s: float,
                     delay_samples: int = 0) -> float:
    """Largest closed-loop pole magnitude of the PIs ``(kp[i], ki[i])`` on ``model`` (the loop
    with ``delay_samples`` more samples of delay than the direct one)."""
    radius = 0.0
    for p, i in zip(kp, ki):
        char = discrete_char_poly(model, float(p), float(i), sample_time_s,
                                  delay_samples=delay_samples)
        radius = max(radius, float(np.max(np.abs(np.roots(char)))))
    return radius


# ----------------------------------------------------------------------------------------------
# The default guard


@dataclass(frozen=True)
class GuardSettings:
    """The limits of :class:`ModelGuard` (see the module docstring)."""

    envelope_factor: float = 2.5
    step_max_log: float = 0.1
    step_max_log_b1: float = 0.05
    window_rows: int = 200
    closed_loop_radius_max: float = 0.99
    max_nugap: float | None = None
    min_change_log: float = 0.002
    noise_std_um: float = 0.0
    equation_error_std_um: float = 1e-4
    lowpass_rad_s: float = 200.0
    recent_halvings: int = 2
    change_ratio: float = 30.0
    loop_delay_samples: int = 0
    """Samples of loop delay beyond the direct loop in the loop the master runs (the bank
    check's poles are that loop's): :attr:`cosim.loop.scenario.Scenario.loop_delay_samples`."""

    def __post_init__(self) -> None:
        if self.loop_delay_samples not in LOOP_DELAYS or isinstance(self.loop_delay_samples, bool):
            raise ValueError(f"GuardSettings.loop_delay_samples = {self.loop_delay_samples!r}: "
                             f"expected one of {LOOP_DELAYS}")
        for name in _GUARD_REALS:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"GuardSettings.{name} = {value!r}: expected a finite number >= 0")
        for name, low in (("window_rows", 1), ("recent_halvings", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"GuardSettings.{name} = {value!r}: expected an integer >= {low}")
        self._check_envelope()
        self._check_steps()
        if not 0.0 < self.closed_loop_radius_max <= 1.0:
            raise ValueError(f"GuardSettings.closed_loop_radius_max = "
                             f"{self.closed_loop_radius_max!r}: expected 0 < radius <= 1 (above "
                             "1 an adapted bank with closed-loop poles outside the unit circle "
                             "would pass: an unstable loop; 0 passes none)")
        if not self.lowpass_rad_s > 0.0:
            raise ValueError("GuardSettings.lowpass_rad_s = 0: expected > 0 (a low-pass of corner "
                             "0 passes none of y and v to the recent-data window, which then "
                             "informs no direction: no estimate would ever be taken)")

    def _check_envelope(self) -> None:
        """envelope_factor > 1 and ln f > min_change_log (an estimate inside the envelope differs
        from G0 by at most ln f in each log-coefficient)."""
        f = self.envelope_factor
        if not f > 1.0:
            raise ValueError(f"GuardSettings.envelope_factor = {f!r}: expected > 1 (each "
                             "coefficient within G0 / f .. G0 f)")
        if not math.log(f) > self.min_change_log:
            raise ValueError(f"GuardSettings.envelope_factor = {f!r} with min_change_log = "
                             f"{self.min_change_log!r}: an estimate inside the envelope differs "
                             f"from G0 by at most ln f = {math.log(f):.6g} in every "
                             "log-coefficient, below the change that counts as an update, so "
                             "none is ever taken (expected ln(envelope_factor) > min_change_log)")

    def _check_steps(self) -> None:
        """The trust region: each step > 0, min_change_log below the larger one."""
        for name in ("step_max_log", "step_max_log_b1"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"GuardSettings.{name} = 0: expected > 0 (a trust region of 0 "
                                 "informs no direction of the change: no estimate would ever be "
                                 "taken)")
        larger = max(self.step_max_log, self.step_max_log_b1)
        if not self.min_change_log < larger:
            raise ValueError(f"GuardSettings.min_change_log = {self.min_change_log!r} with "
                             f"step_max_log = {self.step_max_log!r}, step_max_log_b1 = "
                             f"{self.step_max_log_b1!r}: a change clipped to the trust region is "
                             f"at most {larger:g} in every log-coefficient, never more than the "
                             "change that counts as an update (expected min_change_log < "
                             f"{larger:g})")


_GUARD_REALS = ("envelope_factor", "step_max_log", "step_max_log_b1", "closed_loop_radius_max",
                "min_change_log", "noise_std_um", "equation_error_std_um", "lowpass_rad_s",
                "change_ratio")


_FD = 1e-6
_OFFSETS = np.vstack([np.eye(4), -np.eye(4)]) * _FD
_OFFSETS_AND_ZERO = np.vstack([_OFFSETS, np.zeros((1, 4))])


def log_coefficients(model: PlantModel) -> np.ndarray:
    return np.log([model.b1, model.b0, model.a1, model.a0])


def _from_log(x: np.ndarray, name: str) -> PlantModel:
    b1, b0, a1, a0 = (float(v) for v in np.exp(x))
    return PlantModel(name=name, b1=b1, b0=b0, a1=a1, a0=a0)


class ModelGuard:
    """The default guard (module docstring): physics, trust region, data, a stable bank.

    Parameters
    ----------
    nominal : PlantModel
        G0: the first model in use and the centre of the envelope.
    kp, ki : sequence of float
        The published bank (V/um, V/(um s)), adapted to each candidate as the controllers are.
    sample_time_s : float
        T, s.
    settings : GuardSettings
    adapt : callable, optional
        ``adapt(kp, ki, nominal, estimate)`` (default :func:`cosim.design.adaptation.adapt_pi`).
    """

    def __init__(self, nominal: PlantModel, kp, ki, sample_time_s: float = 1e-3,
                 settings: GuardSettings | None = None, adapt=None) -> None:
        from cosim.design.adaptation import adapt_pi
        from cosim.estimators.kalman import (equation_error_coefficients,
                                             equation_error_coefficients_one, noise_gram_per_row)

        self.nominal = nominal
        self.settings = settings or GuardSettings()
        self.sample_time_s = float(sample_time_s)
        self._kp0 = [float(x) for x in kp]
        self._ki0 = [float(x) for x in ki]
        self._adapt = adapt or adapt_pi
        self._coefficients = equation_error_coefficients
        self._coefficients_one = equation_error_coefficients_one
        s = self.settings
        self._x0 = log_coefficients(nominal)
        self._envelope = math.log(s.envelope_factor)
        self._steps = np.array([s.step_max_log_b1, s.step_max_log, s.step_max_log, s.step_max_log])
        self._step_min = float(np.min(self._steps))
        noise_gram, noise_var = noise_gram_per_row(s.noise_std_um, s.lowpass_rad_s, sample_time_s)
        self._noise_gram_row = noise_gram
        self._floor_row = s.equation_error_std_um**2 + 4.0 * noise_var
        if not self._floor_row > 0.0:
            raise ValueError(
                f"GuardSettings.equation_error_std_um = {s.equation_error_std_um!r} um with "
                f"noise_std_um = {s.noise_std_um!r} um: the evidence floor window_rows x "
                "(equation_error_std_um^2 + 4 x the filtered noise's variance) is 0, so an "
                "estimate that fits the window better by any amount, the noise's fit included, "
                "would be taken (expected an equation_error_std_um whose square is > 0, or "
                "noise_std_um > 0)")
        self._floor = s.window_rows * self._floor_row
        self.recent = RecentData(s.window_rows, s.lowpass_rad_s, sample_time_s)
        self.observe = self.recent.observe
        self.observe_row = self.recent.observe_row
        self.last_good = nominal
        self._before_accept = nominal  # the model in use before the last accepted one
        self._used = None  # the model whose quantities below are cached (see _model_in_use)
        self.accepted_count = 0
        self.refusals = dict.fromkeys(REFUSAL_REASONS, 0)

    @property
    def rejected_count(self) -> int:
        return sum(self.refusals.values())

    def _refuse(self, reason: str) -> None:
        self.refusals[reason] += 1

    def _physical(self, model: PlantModel) -> np.ndarray | None:
        values = (model.b1, model.b0, model.a1, model.a0)
        if not all(math.isfinite(v) and v > 0.0 for v in values):
            return None
        return np.log(values)

    @staticmethod
    def _largest_change(x: np.ndarray, reference: np.ndarray) -> float:
        """``np.max(np.abs(x - reference))`` (log units) in scalar arithmetic: the same IEEE
        differences, without three array calls (this runs at every check); NaN if any is."""
        changes = [abs(a - b) for a, b in zip(x.tolist(), reference.tolist())]
        return math.nan if math.isnan(sum(changes)) else max(changes)

    def _model_in_use(self):
        """``(x_used, jac, c_used, arx_used)`` of ``last_good``: its log-coefficients, the
        Jacobian dc/dx there (central differences), its equation-error coefficients and its ZOH
        ARX.  They change only when the model in use does, so they are computed once per model
        (not at every check): the same calls on the same values as before, equal to the bit."""
        model = self.last_good
        if self._used is not model:
            from cosim.loop.supervisor import discrete_arx

            x_used = log_coefficients(model)
            c = self._coefficients(x_used + _OFFSETS_AND_ZERO, self.sample_time_s)
            jac = ((c[:4] - c[4:8]) / (2 * _FD)).T
            self._cache = (x_used, jac, c[8], discrete_arx(model, self.sample_time_s))
            self._used = model
        return self._cache

    def _bank_ok(self, candidate: PlantModel) -> bool:
        radius_max = self.settings.closed_loop_radius_max
        try:
            gains = [self._adapt(p, i, self.nominal, candidate) for p, i in zip(self._kp0, self._ki0)]
        except (ArithmeticError, ValueError):
            return False
        kp = [g[0] for g in gains]
        ki = [g[1] for g in gains]
        if not all(math.isfinite(v) and v > 0.0 for v in kp + ki):
            return False
        delay = self.settings.loop_delay_samples  # the loop the master runs, not the design's
        return (bank_within_radius(candidate, kp, ki, self.sample_time_s, radius_max,
                                   delay_samples=delay)
                and bank_within_radius(self.last_good, kp, ki, self.sample_time_s, radius_max,
                                       self._model_in_use()[3], delay))

    def _window_gram(self, rows: int | None = None) -> np.ndarray:
        """The Gram of the window (or of its newest ``rows`` rows) less the noise's share."""
        rows = self.settings.window_rows if rows is None else int(rows)
        gram = self.recent.gram(rows)
        gram[:3, :3] -= self._noise_gram_row * rows
        return gram

    def _recent_rows(self) -> list[int]:
        """The evidence windows tried, longest first: the whole window, then its newest half,
        quarter, ... (``recent_halvings`` of them)."""
        n = self.settings.window_rows
        if not self.recent.ready:
            return [n]  # the older rows are not there yet: nothing to compare the newest with
        return [n] + [n >> h for h in range(1, self.settings.recent_halvings + 1) if n >> h >= 10]

    def _error(self, gram: np.ndarray, x: np.ndarray) -> float:
        c = self._coefficients_one(x, self.sample_time_s)
        return float(c @ gram @ c)

    def informed_change(self, gram: np.ndarray, x_used: np.ndarray, change: np.ndarray,
                        jac=None, floor: float | None = None, count: bool = False):
        """``change`` (log units) projected onto the directions the window informs.

        The window's information about x at the model in use is ``J' G J`` (J = dc/dx); a
        direction counts as informed when a change of one trust-region step along it moves
        the window's equation error by more than the floor (and by more than 1e-6 of the best
        informed direction).  Along the other directions the model in use stays.
        """
        if jac is None:
            c = self._coefficients(x_used + _OFFSETS, self.sample_time_s)
            jac = ((c[:4] - c[4:]) / (2 * _FD)).T
        info = jac.T @ gram @ jac
        values, vectors = np.linalg.eigh(0.5 * (info + info.T))
        step = self._step_min
        floor = self._floor if floor is None else floor
        informed = values * step * step > max(floor, 1e-6 * max(float(values[-1]), 0.0)
                                              * step * step)
        kept = vectors[:, informed]
        if count:
            return kept @ (kept.T @ change), int(np.count_nonzero(informed))
        return kept @ (kept.T @ change)

    def _supported(self, x, x_used, jac, c_used):
        """The candidate the data support (log units), ``x_used`` when nothing the window
        informs changes, or None (no evidence; module docstring, test 4).

        First on the whole window; refused there, on its newest half, then quarter
        (:meth:`_recent_rows`), each with its own informed directions and its own floor, but
        only while the newest rows inform every direction the window does and the model in
        use fits them ``change_ratio`` times worse (per unit of y energy) than the older rows:
        the trace of a plant that has just changed, which the whole window, half old data,
        cannot confirm yet.
        """
        full = self.settings.window_rows
        error_full = gram_full = informed_full = None
        for rows in self._recent_rows():
            gram = self._window_gram(rows)
            floor = self._floor if rows == full else rows * self._floor_row
            error_used = float(c_used @ gram @ c_used)
            change, informed = self.informed_change(gram, x_used, x - x_used, jac, floor,
                                                    count=True)
            if rows == full:
                error_full, gram_full, informed_full = error_used, gram, informed
            elif informed < informed_full:
                return None  # the newest rows inform less than the window (e.g. at rest)
            elif not (error_used * (gram_full[0, 0] - gram[0, 0]) > self.settings.change_ratio
                      * gram[0, 0] * max(error_full - error_used, 0.0)):
                return None  # the model in use fits the newest rows as it fits the older
            x_new = x_used + np.clip(change, -self._steps, self._steps)
            if self._largest_change(x_new, x_used) < self.settings.min_change_log:
                if rows == full:
                    return x_used
                continue
            # evidence: the candidate must explain the rows better than the model in use by
            # more than the equation error the data carry anyway
            if self._error(gram, x_new) + floor <= error_used:
                return x_new
        return None

    def check(self, model: PlantModel) -> tuple[PlantModel | None, str]:
        """The model that would reach the controllers (or None) and the refusal reason ("")."""
        x = self._physical(model)
        if x is None:
            return None, "physical"
        if self._largest_change(x, self._x0) > self._envelope:
            return None, "envelope"
        x_used, jac, c_used, _ = self._model_in_use()
        if self._largest_change(x, x_used) < self.settings.min_change_log:
            return self.last_good, ""  # no change worth an update
        x_new = self._supported(x, x_used, jac, c_used)
        if x_new is None:
            return None, "data"
        if x_new is x_used:
            return self.last_good, ""  # nothing the window informs changes
        x = x_new
        candidate = _from_log(x, model.name)
        if not self._bank_ok(candidate):
            return None, "bank"
        if self.settings.max_nugap is not None:
            from cosim.design.gap import nugap_second_order

            try:
                gap = float(nugap_second_order(candidate.b1, candidate.b0, candidate.a1,
                                               candidate.a0, self.nominal))
            except (ArithmeticError, ValueError, np.linalg.LinAlgError):
                gap = math.inf
            if not gap <= self.settings.max_nugap:
                return None, "nugap"
        return candidate, ""

    def accept(self, model: PlantModel | None) -> PlantModel | None:
        """The guarded model for the controllers, or None (counted under its reason)."""
        if model is None:
            return None
        candidate, reason = self.check(model)
        if candidate is None:
            self._refuse(reason)
            return None
        if candidate is self.last_good:
            return None  # nothing new worth an update: no update, no refusal
        self._before_accept = self.last_good
        self.last_good = candidate
        self.accepted_count += 1
        return candidate

    def refuse_after_accept(self) -> None:
        """The controllers could not use the model just accepted (the master calls this when
        their adaptation raised): the model in use is again the one before it, which the
        controllers kept, and the estimate counts as an ``adaptation`` refusal."""
        self.last_good = self._before_accept
        self.accepted_count -= 1
        self._refuse("adaptation")




def pi_stability_margin(plant: PlantModel, kp: float, ki: float) -> float:
    """``b(G, C)`` of a PI ``C = kp + ki/s`` on a plant (negative feedback), by frequency sweep.

    For SISO, ``b = min_w |1 + G C| / (sqrt(1 + |G|^2) sqrt(1 + |C|^2))`` (the closed loop must
    be stable; that is checked from the characteristic polynomial, 0 is returned otherwise).
    """
    char = np.polyadd(np.polymul([1.0, 0.0], plant.den), np.polymul([kp, ki], plant.num))
    if np.any(np.roots(char).real >= 0):
        return 0.0
    w = np.logspace(-2, 7, 20001)
    s = 1j * w
    g = (plant.b1 * s + plant.b0) / (s * s + plant.a1 * s + plant.a0)
    c = kp + ki / s
    return float(np.min(np.abs(1 + g * c) / np.sqrt((1 + np.abs(g) ** 2) * (1 + np.abs(c) ** 2))))


def guard_threshold(design_json=DESIGN_JSON, nominal: PlantModel | None = None) -> float:
    """The smallest stability margin of the published PIs on G0 (the guard's nu-gap limit).

    Read from ``models/design.json`` key ``pi_margin`` (written by ``cosim design``) when the
    file is there; otherwise computed from the published PIs of ``models/design.toml`` with
    :func:`pi_stability_margin`.
    """
    path = Path(design_json)
    if path.exists():
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"{path}: cannot read design summary ({exc})") from None
        margins = doc.get("pi_margin") if isinstance(doc, dict) else None
        if isinstance(margins, dict) and margins:
            values = [float(v) for v in margins.values() if isinstance(v, (int, float))]
            if values:
                return min(values)
    from cosim.design.inputs import load_design_inputs
    from cosim.plant.data import load_plant_set

    nominal = nominal or load_plant_set().nominal
    inputs = load_design_inputs()
    return min(pi_stability_margin(nominal, pi.kp, pi.ki) for pi in inputs.published_pi.values())


class EstimateGuard:
    """Lets through only plausible plants; keeps the last good one and counts rejections.

    Parameters
    ----------
    nominal : PlantModel
        G0 (also the ``last_good`` model until an estimate passes).
    max_nugap : float
        Largest admitted nu-gap to G0 (e.g. :func:`guard_threshold`).
    """

    def __init__(self, nominal: PlantModel, max_nugap: float) -> None:
        self.nominal = nominal
        self.max_nugap = float(max_nugap)
        self.last_good = nominal
        self._before_accept = nominal
        self.rejected_count = 0
        self.accepted_count = 0

    def plausible(self, model: PlantModel) -> bool:
        """Real, strictly negative poles, positive gain, a zero in the open left half plane,
        finite coefficients, nu-gap to G0 within the limit.

        The zero is checked because the controllers are adapted through ``C G0 / G_est``: a
        zero at or right of the origin would become an unstable (or integrating) controller
        pole.  Coefficients so large that their products overflow are refused, not computed.
        """
        from cosim.design.gap import nugap_second_order

        values = (model.b1, model.b0, model.a1, model.a0)
        if not all(math.isfinite(x) for x in values):
            return False
        discriminant = model.a1 * model.a1 - 4 * model.a0
        if not math.isfinite(discriminant) or discriminant < 0:
            return False  # complex poles, or coefficients beyond float range
        if model.b1 <= 0 or model.b0 <= 0 or model.a1 <= 0 or model.a0 <= 0:
            return False  # gain k = b1 <= 0, a zero z = -b0/b1 >= 0, or a pole >= 0
        try:
            gap = float(nugap_second_order(model.b1, model.b0, model.a1, model.a0, self.nominal))
        except (ArithmeticError, ValueError, np.linalg.LinAlgError):
            return False
        return math.isfinite(gap) and gap <= self.max_nugap

    def accept(self, model: PlantModel | None) -> PlantModel | None:
        """``model`` if plausible (it becomes ``last_good``), else None (counted as rejected)."""
        if model is None:
            return None
        if self.plausible(model):
            self._before_accept = self.last_good
            self.last_good = model
            self.accepted_count += 1
            return model
        self.rejected_count += 1
        return None

    def refuse_after_accept(self) -> None:
        """The controllers could not use the model just accepted: the one before it is again
        ``last_good``, and the estimate counts as rejected."""
        self.last_good = self._before_accept
        self.accepted_count -= 1
        self.rejected_count += 1


