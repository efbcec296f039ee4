"""The default model estimator: a Kalman filter on the logarithms of the plant's coefficients.

Why this form (docs/method.md §5.1)
    Under the study's references (one tone, a ramp, a square wave) the closed-loop data inform
    only some directions of the four coefficients of ``G(s) = (b1 s + b0) / (s^2 + a1 s + a0)``.
    A least-squares fit of a window must invent the others; a Kalman filter keeps them where
    they were (its prior) and moves only what the data support.

State
    ``x = log(b1, b0, a1, a0)``: every value of x is a stable, positive-gain, minimum-phase
    plant (complex poles allowed), so no estimate of the filter is unphysical.  Prior mean: the
    nominal G0; prior covariance: :data:`PRIOR_STD_LOG` on each coefficient (the ten identified
    plants lie within about 1 % of G0; the rest is the drift allowance of a stage that ages,
    heats or carries a load), plus :data:`GAIN_STD_LOG` along a common gain of b1 and b0 and
    :data:`POLE_STD_LOG` on a1 and a0: what drifts in a stage is its gain and its poles; the
    high-frequency gain b1 on its own, least identifiable under smooth references, is held
    closest to the common gain.  Between blocks the state follows a random walk of
    :data:`WALK_STD_LOG_PER_SQRT_S`.  The state is kept inside a physical envelope: each
    coefficient within a factor :data:`ENVELOPE_FACTOR` of G0's.
Data
    y (um) and v (V) are both low-pass filtered (first order, :data:`LOWPASS_RAD_S`; the same
    filter on both keeps the input-output relation and cuts sensor noise, which would bias the
    equation error).  Rows ``[yf(j), yf(j-1), yf(j-2), vf(j-1), vf(j-2)]`` of the ARX(2,2) form
    ``A(q) yf = B(q) vf`` (the exact ZOH of G at T) are summed into one 5x5 Gram block per
    :data:`BLOCK_ROWS` rows; a known sensor noise is subtracted from the y-lag block of the Gram
    (bias compensation, the filtered noise's autocovariance).
Update (one per block)
    With ``c(x) = [1, a1d, a2d, -b1d, -b2d]`` the equation-error coefficients, the block's
    squared equation error is ``c' G c``; one Gauss-Newton step in information form:
    ``P+ = (P^-1 + w H' G H / s2)^-1``, ``x+ = x - P+ w H' G c / s2``, ``H = dc/dx`` by central
    differences, ``s2`` the per-row equation-error variance (:data:`EQUATION_ERROR_STD_UM` and
    the filtered noise), ``w`` a Huber weight (:func:`robust_weight`) times the share that keeps
    the block's step within :data:`STEP_MAX_LOG` (a step far beyond the linearisation point
    would overshoot and collapse P).

:class:`KalmanReference` is the float64 reference; :func:`build_kalman_graph` writes the same
block update as an ONNX graph (state as an input and an output) and :class:`KalmanEstimator`
runs it in the loop.
"""

from __future__ import annotations

import math

import numpy as np

from cosim.errors import UserError
from cosim.plant.data import PlantModel

__all__ = [
    "BLOCK_ROWS", "COEFFICIENTS", "ENVELOPE_FACTOR", "EQUATION_ERROR_STD_UM", "EXCITATION_MIN",
    "FD_STEP", "GAIN_STD_LOG", "GRAPH_METADATA_OUTPUT", "KalmanEstimator", "KalmanReference",
    "KalmanSettings", "LOWPASS_RAD_S", "POLE_STD_LOG", "PRIOR_STD_LOG", "ROBUST_KAPPA",
    "STATE_SIZE", "STEP_MAX_LOG", "WALK_STD_LOG_PER_SQRT_S", "block_update",
    "build_kalman_graph", "equation_error_coefficients", "equation_error_coefficients_one",
    "excitation", "filter_block", "graph_metadata", "kalman_io_docs", "load_kalman_file", "log_coefficients", "model_from_log",
    "noise_gram_per_row", "robust_weight",
]

BLOCK_ROWS = 10
"""Rows per Gram block (one filter update, one estimate per block)."""
LOWPASS_RAD_S = 200.0
"""Corner of the first-order low-pass applied to y and v, rad/s."""
PRIOR_STD_LOG = 0.1
"""Prior standard deviation of each log-coefficient on its own (about +-10 %)."""
GAIN_STD_LOG = 0.3
"""Prior standard deviation of a common gain (b1 and b0 together, log): a stage's piezo
coefficient and amplifier gain drift with temperature and age."""
POLE_STD_LOG = 0.3
"""Prior standard deviation of a1 and a0 each (log), beyond :data:`PRIOR_STD_LOG`: a load or a
mount moves the poles."""
WALK_STD_LOG_PER_SQRT_S = 0.05
"""Random-walk standard deviation of each log-coefficient, per square root of a second."""
EQUATION_ERROR_STD_UM = 1e-4
"""Standard deviation of the equation error of one row without sensor noise, um."""
ENVELOPE_FACTOR = 2.5
"""Each coefficient stays within [G0 / this, G0 * this]."""
ROBUST_KAPPA = 3.0
"""Huber threshold of a block's normalised equation error: beyond it the block's information is
scaled down by ``kappa / z`` (a plant redraw's state jump, a hysteresis reversal: data that no
linear model of this form explains must not pull the unexcited directions far)."""
STEP_MAX_LOG = 0.05
"""Largest step of one block in any log-coefficient: a block asking for more (far from the
linearisation point, e.g. the first excited block on a plant 50 % off) is weighted down to it,
so that one Gauss-Newton step neither overshoots nor collapses the covariance."""
EXCITATION_MIN = 4.0
"""A block is used only when its filtered output increments carry this many times the energy the
known sensor noise gives them, ``sum (yf(j) - yf(j-1))^2 >= EXCITATION_MIN * B * 2 s^2 (1 -
alpha)`` (``s^2`` the filtered noise's variance; never refused without a known noise).  A block
of noise alone (a stage at rest) carries no information, but its noise-compensated Gram is
indefinite, not zero: used, its fluctuation moved a1 by up to 30 % in 3 s at rest
(``benchmarks/bench_kalman_rest.py``); skipped, the state only follows the random walk."""
FD_STEP = 1e-6
"""Central-difference step of the Jacobian, in log units."""
STATE_SIZE = 4 + 16 + 4
"""x (4), P (16, row-major), the filter tail yf(j-1), yf(j-2), vf(j-1), vf(j-2) (4)."""

COEFFICIENTS = ("b1", "b0", "a1", "a0")


def log_coefficients(model: PlantModel) -> np.ndarray:
    """``log(b1, b0, a1, a0)`` of a model (all positive)."""
    return np.log([model.b1, model.b0, model.a1, model.a0])


def model_from_log(x, name: str = "G_est") -> PlantModel:
    b1, b0, a1, a0 = (float(v) for v in np.exp(np.asarray(x, float)))
    return PlantModel(name=name, b1=b1, b0=b0, a1=a1, a0=a0)


def equation_error_coefficients(x: np.ndarray, sample_time_s: float) -> np.ndarray:
    """``c = [1, a1d, a2d, -b1d, -b2d]`` of the exact ZOH of ``exp(x)``, vectorised.

    Parameters
    ----------
    x : ndarray, shape (..., 4)
        ``log(b1, b0, a1, a0)``.
    sample_time_s : float
        T, s.

    Returns
    -------
    ndarray, shape (..., 5)
        ``yf(j) + a1d yf(j-1) + a2d yf(j-2) - b1d vf(j-1) - b2d vf(j-2) = 0`` for the model.

    The observer-canonical ``A = [[-a1, 1], [-a0, 0]]`` has ``expm(A T) = e^{-a1 T/2} (C I + S
    (A + a1/2 I))`` with ``C = cosh(w T)``, ``S = sinh(w T) / w`` for real poles
    (``w^2 = a1^2/4 - a0 >= 0``) and ``cos``, ``sin`` for complex ones; ``Gamma = A^-1 (Phi -
    I) B``.
    """
    b1, b0, a1, a0 = np.moveaxis(np.exp(np.asarray(x, float)), -1, 0)
    t = sample_time_s
    disc = a1 * a1 / 4.0 - a0
    w = np.sqrt(np.abs(disc))
    wt = w * t
    real = disc >= 0.0
    if real.all():  # the usual case: the selections below pick the hyperbolic forms everywhere
        cosine, sine = np.cosh(wt), np.sinh(wt)
    else:
        cosine = np.where(real, np.cosh(wt), np.cos(wt))
        sine = np.where(real, np.sinh(wt), np.sin(wt))
    if (wt > 1e-8).all():  # then w > 0 everywhere: the same quotient, no selection needed
        s_over_w = sine / w
    else:
        s_over_w = np.where(wt > 1e-8, sine / np.where(w > 0.0, w, 1.0), t)
    decay = np.exp(-a1 * t / 2.0)
    p11 = decay * (cosine - a1 / 2.0 * s_over_w)
    p12 = decay * s_over_w
    p21 = -a0 * decay * s_over_w
    p22 = decay * (cosine + a1 / 2.0 * s_over_w)
    q1 = (p11 - 1.0) * b1 + p12 * b0
    q2 = p21 * b1 + (p22 - 1.0) * b0
    g1 = -q2 / a0
    g2 = q1 - a1 / a0 * q2
    a1d = -(p11 + p22)
    a2d = p11 * p22 - p12 * p21
    return np.stack([np.ones_like(a1d), a1d, a2d, -g1, -(p12 * g2 - p22 * g1)], axis=-1)


def equation_error_coefficients_one(x, sample_time_s: float) -> np.ndarray:
    """:func:`equation_error_coefficients` of one x in scalar arithmetic (a few microseconds,
    for the guard's per-update test)."""
    b1, b0, a1, a0 = (math.exp(v) for v in x)
    t = sample_time_s
    disc = a1 * a1 / 4.0 - a0
    w = math.sqrt(abs(disc))
    wt = w * t
    if disc >= 0.0:
        cosine, sine = math.cosh(wt), math.sinh(wt)
    else:
        cosine, sine = math.cos(wt), math.sin(wt)
    s_over_w = sine / w if wt > 1e-8 else t
    decay = math.exp(-a1 * t / 2.0)
    p11 = decay * (cosine - a1 / 2.0 * s_over_w)
    p12 = decay * s_over_w
    p21 = -a0 * decay * s_over_w
    p22 = decay * (cosine + a1 / 2.0 * s_over_w)
    q1 = (p11 - 1.0) * b1 + p12 * b0
    q2 = p21 * b1 + (p22 - 1.0) * b0
    g1 = -q2 / a0
    g2 = q1 - a1 / a0 * q2
    return np.array([1.0, -(p11 + p22), p11 * p22 - p12 * p21, -g1, -(p12 * g2 - p22 * g1)])


def noise_gram_per_row(noise_std_um: float, lowpass_rad_s: float, sample_time_s: float):
    """Autocovariance of the low-passed sensor noise over the y lags, (3, 3) um^2."""
    alpha = math.exp(-lowpass_rad_s * sample_time_s)
    variance = noise_std_um**2 * (1.0 - alpha) / (1.0 + alpha)
    lag = np.abs(np.subtract.outer(np.arange(3), np.arange(3)))
    return variance * alpha**lag, variance


class KalmanSettings:
    """The tuning of the filter (see the module docstring for each quantity)."""

    def __init__(self, nominal: PlantModel, sample_time_s: float = 1e-3, *,
                 block_rows: int = BLOCK_ROWS, lowpass_rad_s: float = LOWPASS_RAD_S,
                 prior_std_log: float = PRIOR_STD_LOG, gain_std_log: float = GAIN_STD_LOG,
                 pole_std_log: float = POLE_STD_LOG,
                 walk_std_log_per_sqrt_s: float = WALK_STD_LOG_PER_SQRT_S,
                 equation_error_std_um: float = EQUATION_ERROR_STD_UM,
                 envelope_factor: float = ENVELOPE_FACTOR, noise_std_um: float = 0.0):
        self.nominal = nominal
        self.sample_time_s = float(sample_time_s)
        self.block_rows = int(block_rows)
        self.lowpass_rad_s = float(lowpass_rad_s)
        self.alpha = math.exp(-self.lowpass_rad_s * self.sample_time_s)
        self.x0 = log_coefficients(nominal)
        gain = np.array([1.0, 1.0, 0.0, 0.0])
        self.p0 = (np.eye(4) * prior_std_log**2 + gain_std_log**2 * np.outer(gain, gain)
                   + np.diag([0.0, 0.0, 1.0, 1.0]) * pole_std_log**2)
        self.q = np.eye(4) * walk_std_log_per_sqrt_s**2 * self.block_rows * self.sample_time_s
        from cosim.estimators.runtime import checked_noise_std_um

        self.noise_std_um = checked_noise_std_um(noise_std_um, "KalmanSettings")
        self.noise_gram, noise_var = noise_gram_per_row(noise_std_um, lowpass_rad_s, sample_time_s)
        self.s2 = equation_error_std_um**2 + 4.0 * noise_var
        # the least sum (yf(j) - yf(j-1))^2 of a block used: EXCITATION_MIN times the noise's
        # share, 0 without a noise.  The graph and the C filter compute it in the same order
        # from sigma^2 (1 - alpha) / (1 + alpha) grouped as sigma sigma ((1 - alpha) / (1 +
        # alpha)), which can differ from noise_var by an ulp, and the graph's noise constant is
        # float32 (~1e-7 relative): only a block at the bound itself can be decided apart
        self.excitation_min_um2 = noise_var * (
            EXCITATION_MIN * (self.block_rows * 2.0 * (1.0 - self.alpha)))
        self.envelope = math.log(envelope_factor)
        self.x_low, self.x_high = self.x0 - self.envelope, self.x0 + self.envelope

    def initial_state(self) -> np.ndarray:
        state = np.zeros(STATE_SIZE)
        state[:4] = self.x0
        state[4:20] = self.p0.reshape(-1)
        return state


def filter_block(settings: KalmanSettings, rows_yv: np.ndarray, tail: np.ndarray):
    """Low-pass a block of raw rows; the regression rows and the new tail.

    Parameters
    ----------
    rows_yv : ndarray, shape (B, 2)
        Raw rows (y(t_j) um, v(t_j) V), oldest first.
    tail : ndarray, shape (4,)
        ``yf(j-1), yf(j-2), vf(j-1), vf(j-2)`` before the block.
    """
    a = settings.alpha
    n = rows_yv.shape[0]
    yf = np.empty(n + 2)
    vf = np.empty(n + 2)
    yf[0], yf[1], vf[0], vf[1] = tail[1], tail[0], tail[3], tail[2]
    for j in range(n):
        yf[j + 2] = a * yf[j + 1] + (1.0 - a) * rows_yv[j, 0]
        vf[j + 2] = a * vf[j + 1] + (1.0 - a) * rows_yv[j, 1]
    regression = np.column_stack([yf[2:], yf[1:-1], yf[:-2], vf[1:-1], vf[:-2]])
    new_tail = np.array([yf[-1], yf[-2], vf[-1], vf[-2]])
    return regression, new_tail


def excitation(regression: np.ndarray) -> float:
    """``sum (yf(j) - yf(j-1))^2`` over a block's regression rows, um^2: what
    :data:`EXCITATION_MIN` compares with the noise's share.  A sum of squares, never negative
    (the same figure from the Gram, ``G00 + G11 - 2 G01``, cancels to about -1e-13 on a stage
    held still at 10 um)."""
    increments = regression[:, 0] - regression[:, 1]
    return float(np.sum(increments * increments))


def robust_weight(block_error_um2: float, expected_um2: float) -> float:
    """Huber weight of a block: 1 while its equation error under the prior is within
    :data:`ROBUST_KAPPA` standard deviations of what the noise explains, ``kappa / z`` beyond."""
    z = math.sqrt(max(block_error_um2, 0.0) / expected_um2)
    return 1.0 if z <= ROBUST_KAPPA else ROBUST_KAPPA / z


def _walked(state: np.ndarray, p_pred: np.ndarray, tail: np.ndarray) -> np.ndarray:
    """The state after a block that is not used: x kept, P = P + Q (the random walk), the new
    filter tail."""
    out = np.empty(STATE_SIZE)
    out[:4] = state[:4]
    out[4:20] = p_pred.reshape(-1)
    out[20:24] = tail
    return out


def block_update(settings: KalmanSettings, state: np.ndarray, rows_yv: np.ndarray) -> np.ndarray:
    """One filter update from a block of raw rows; returns the new state (float64 reference)."""
    x, p = state[:4], state[4:20].reshape(4, 4) + settings.q
    if not np.all(np.isfinite(rows_yv)):
        return _walked(state, p, state[20:24])  # a NaN or infinite sample: the block not used
    regression, tail = filter_block(settings, rows_yv, state[20:24])
    if not excitation(regression) >= settings.excitation_min_um2:
        return _walked(state, p, tail)  # noise alone: the random walk only
    gram = regression.T @ regression
    gram[:3, :3] -= regression.shape[0] * settings.noise_gram
    t = settings.sample_time_s
    c0 = equation_error_coefficients(x, t)
    offsets = np.vstack([np.eye(4), -np.eye(4)]) * FD_STEP
    c = equation_error_coefficients(x + offsets, t)
    jac = ((c[:4] - c[4:]) / (2.0 * FD_STEP)).T  # (5, 4)
    weight = robust_weight(float(c0 @ gram @ c0), regression.shape[0] * settings.s2)
    info = weight * (jac.T @ gram @ jac) / settings.s2
    grad = weight * (jac.T @ gram @ c0) / settings.s2
    # information form: P+ = (P^-1 + info)^-1, x+ = x - P+ grad
    p_inv = np.linalg.inv(p)
    step = np.linalg.solve(p_inv + info, grad)
    # a block whose step would leave the linearisation's reach counts only in part
    share = min(1.0, STEP_MAX_LOG / float(np.max(np.abs(step))) if np.any(step) else 1.0)
    solved = np.linalg.solve(p_inv + share * info, np.column_stack([np.eye(4), share * grad]))
    p_new = solved[:, :4]
    x_new = np.clip(x - solved[:, 4], settings.x_low, settings.x_high)
    out = np.empty(STATE_SIZE)
    out[:4] = x_new
    out[4:20] = (0.5 * (p_new + p_new.T)).reshape(-1)
    out[20:24] = tail
    return out


class KalmanReference:
    """The filter in float64 numpy, behind the estimator interface (a reference for the graph).

    Feeding convention as every estimator (:mod:`cosim.estimation`): ``update(y(t_k), v(t_k-1))``.
    """

    def __init__(self, nominal: PlantModel, sample_time_s: float = 1e-3, v_lag_samples: int = 1,
                 **tuning) -> None:
        self.settings = KalmanSettings(nominal, sample_time_s, **tuning)
        self.v_lag_samples = int(v_lag_samples)
        self.reset()

    def reset(self) -> None:
        self.state = self.settings.initial_state()
        self._rows = np.zeros((self.settings.block_rows, 2))
        self._count = 0
        self._pending_y = None
        self._estimate = model_from_log(self.state[:4])
        self.blocks = 0

    def update(self, y_um: float, v_volt: float) -> PlantModel:
        if not (math.isfinite(y_um) and math.isfinite(v_volt)):
            raise ValueError(f"estimator: non-finite sample (y_um={y_um!r}, v_volt={v_volt!r})")
        if self.v_lag_samples == 1:
            if self._pending_y is not None:
                self._push(self._pending_y, v_volt)
            self._pending_y = y_um
        else:
            self._push(y_um, v_volt)
        return self._estimate

    def _push(self, y_um: float, v_volt: float) -> None:
        self._rows[self._count] = (y_um, v_volt)
        self._count += 1
        if self._count == self.settings.block_rows:
            self._count = 0
            self.state = self._run_block(self._rows)
            self._estimate = model_from_log(self.state[:4])
            self.blocks += 1

    def _run_block(self, rows: np.ndarray) -> np.ndarray:
        return block_update(self.settings, self.state, rows)


# ----------------------------------------------------------------------------------------------
# The ONNX graph of one block update

GRAPH_METADATA_OUTPUT = (
    "params float32 [1, 4] = b1, b0, a1, a0 of (b1 s + b0) / (s^2 + a1 s + a0) (complex poles "
    "allowed); state_out float64 [24] = the filter state after the block"
)


def _gauss_jordan(b, matrix: str, n: int, width: int) -> str:
    """Gauss-Jordan elimination without pivoting of ``[A | R]`` (``[n, width]``, A SPD): the
    result's columns n.. hold ``A^-1 R``.  Per pivot k: the pivot row ``m[k] / m[k, k]``, every
    row less its multiple ``m[i, k] * pivot`` (the outer product of column k and the pivot row,
    one rounding per element), then row k replaced by the pivot row (Where): seven nodes."""
    m = matrix
    for k in range(n):
        pivot_row = b.slice(m, [k], [k + 1], [0])
        pivot = b.op("Div", pivot_row, b.slice(pivot_row, [k], [k + 1], [1]))
        column = b.slice(m, [k], [k + 1], [1])  # (n, 1)
        reduced = b.op("Sub", m, b.op("Mul", column, pivot))
        m = b.op("Where", b.const(np.arange(n).reshape(n, 1) == k, np.bool_, "is_pivot_row"),
                 pivot, reduced)
    return b.slice(m, [n], [width], [1])


def _coefficients_graph(b, x: str, sample_time_s: float, rows: int) -> str:
    """:func:`equation_error_coefficients` of ``x`` ([rows, 4] double) -> [rows, 5]."""
    t = sample_time_s
    b1, b0, a1, a0 = b.split(b.op("Exp", x), [1, 1, 1, 1], axis=1)
    half_a1 = b.op("Mul", a1, b.d(0.5))
    disc = b.op("Sub", b.op("Mul", half_a1, half_a1), a0)
    w = b.op("Sqrt", b.op("Abs", disc))
    wt = b.op("Mul", w, b.d(t))
    real = b.op("GreaterOrEqual", disc, b.d(0.0))
    grow, shrink = b.op("Exp", wt), b.op("Exp", b.op("Neg", wt))  # Cosh, Sinh: no double kernels
    cosh = b.op("Mul", b.op("Add", grow, shrink), b.d(0.5))
    sinh = b.op("Mul", b.op("Sub", grow, shrink), b.d(0.5))
    cosine = b.op("Where", real, cosh, b.op("Cos", wt))
    sine = b.op("Where", real, sinh, b.op("Sin", wt))
    # where wt <= 1e-8 (w may be 0: sine / w is then NaN, never selected) S / w is T
    s_over_w = b.op("Where", b.op("Greater", wt, b.d(1e-8)), b.op("Div", sine, w), b.d(t))
    decay = b.op("Exp", b.op("Mul", a1, b.d(-t / 2.0)))
    p11 = b.op("Mul", decay, b.op("Sub", cosine, b.op("Mul", half_a1, s_over_w)))
    p12 = b.op("Mul", decay, s_over_w)
    p21 = b.op("Neg", b.op("Mul", a0, p12))
    p22 = b.op("Mul", decay, b.op("Add", cosine, b.op("Mul", half_a1, s_over_w)))
    one = b.d(1.0)
    q1 = b.op("Add", b.op("Mul", b.op("Sub", p11, one), b1), b.op("Mul", p12, b0))
    q2 = b.op("Add", b.op("Mul", p21, b1), b.op("Mul", b.op("Sub", p22, one), b0))
    g1 = b.op("Neg", b.op("Div", q2, a0))
    g2 = b.op("Sub", q1, b.op("Mul", b.op("Div", a1, a0), q2))
    a1d = b.op("Neg", b.op("Add", p11, p22))
    a2d = b.op("Sub", b.op("Mul", p11, p22), b.op("Mul", p12, p21))
    b2d = b.op("Sub", b.op("Mul", p12, g2), b.op("Mul", p22, g1))
    ones = b.const(np.ones((rows, 1)), np.float64, "ones")
    return b.op("Concat", ones, a1d, a2d, b.op("Neg", g1), b.op("Neg", b2d), axis=1)


def build_kalman_graph(settings: KalmanSettings, training_range: dict | None = None):
    """The block update of :func:`block_update` as an ONNX model.

    Inputs: ``history`` float32 ``[1, B, 2]`` (the block's raw rows (y um, v V), oldest first),
    ``state`` float64 ``[24]`` (:data:`STATE_SIZE`).  Outputs: ``params`` float32 ``[1, 4]`` =
    ``b1, b0, a1, a0``; ``state_out`` float64 ``[24]``.  The sensor noise the filter compensates
    is the constant ``noise_std_um`` (float32 ``[1]``, um; an initializer, not an input, so that
    a plain onnxruntime session loads the file without a warning); :func:`load_kalman_file`
    rewrites it to run the file for another noise.  Every input and output carries its doc
    string (:func:`kalman_io_docs`), and the metadata its ``doc.*`` copy.
    """
    from onnx import TensorProto, checker, helper, numpy_helper

    from cosim.estimators.graphs import DEFAULT_OPSET, _Builder

    n = settings.block_rows
    a = settings.alpha
    t = settings.sample_time_s
    b = _Builder("kf_")
    h = b.op("Reshape", b.op("Cast", "history", to=11), b.const([n, 2], np.int64, "shape"))
    # a block with a NaN or an infinite sample is not used and leaves the tail as it was
    # (sum of h * 0: NaN exactly when a sample is not finite)
    finite = b.op("Equal", b.op("ReduceSum", b.op("Mul", h, b.d(0.0)), keepdims=0), b.d(0.0))
    x, p_flat, tail = b.split("state", [4, 16, 4], axis=0)
    # tail = [yf(-1), yf(-2), vf(-1), vf(-2)] as (y, v) pairs: [[yf(-2), vf(-2)], [yf(-1), vf(-1)]]
    before = b.op("Gather", tail, b.const([[1, 3], [0, 2]], np.int64, "pairs"), axis=0)
    last = b.op("Gather", tail, b.const([[0, 2]], np.int64, "last"), axis=0)  # (1, 2)
    lag = np.subtract.outer(np.arange(n), np.arange(n))
    smoother = np.where(lag >= 0, (1.0 - a) * a ** np.maximum(lag, 0), 0.0)
    carry = (a ** (np.arange(n) + 1.0)).reshape(n, 1)
    filtered = b.op("Add", b.op("MatMul", b.const(smoother, np.float64, "lowpass"), h),
                    b.op("Mul", b.const(carry, np.float64, "carry"), last))  # (n, 2): yf, vf
    # ext = (yf, vf) of samples -2 .. n-1, flattened: ext[2 (j + 2) + c]; the rows [yf(j),
    # yf(j-1), yf(j-2), vf(j-1), vf(j-2)] and the new tail are gathers of it
    ext = b.op("Reshape", b.op("Concat", before, filtered, axis=0), b.const([-1], np.int64, "flat"))
    j = np.arange(n)
    rows_index = np.stack([2 * (j + 2), 2 * (j + 1), 2 * j, 2 * (j + 1) + 1, 2 * j + 1], axis=1)
    regression = b.op("Gather", ext, b.const(rows_index, np.int64, "rows"), axis=0)  # (n, 5)
    gram = b.op("MatMul", b.op("Transpose", regression, perm=[1, 0]), regression)
    sigma = b.op("Cast", "noise_std_um", to=11)
    variance = b.op("Mul", b.op("Mul", sigma, sigma), b.d((1.0 - a) / (1.0 + a)))
    # the excitation test (EXCITATION_MIN): sum (yf(j) - yf(j-1))^2 against the noise's share
    steps = b.op("Sub", b.slice(regression, [0], [1], [1]), b.slice(regression, [1], [2], [1]))
    increments = b.op("ReduceSum", b.op("Mul", steps, steps), keepdims=1)  # (1, 1)
    excited = b.op("And", b.op("GreaterOrEqual", increments, b.op("Mul", variance, b.d(
        EXCITATION_MIN * (n * 2.0 * (1.0 - a))))), finite)
    lag3 = np.abs(np.subtract.outer(np.arange(3), np.arange(3)))
    pattern = np.zeros((5, 5))
    pattern[:3, :3] = n * a**lag3
    gram = b.op("Sub", gram, b.op("Mul", variance, b.const(pattern, np.float64, "noise")))
    s2 = b.op("Add", b.d(settings.s2 - 4.0 * settings.noise_gram[0, 0]),
              b.op("Mul", variance, b.d(4.0)))
    x_row = b.op("Reshape", x, b.const([1, 4], np.int64, "shape"))
    offsets = np.vstack([np.zeros((1, 4)), np.eye(4), -np.eye(4)]) * FD_STEP
    c9 = _coefficients_graph(b, b.op("Add", x_row, b.const(offsets, np.float64, "offsets")), t, 9)
    c0, c_plus, c_minus = b.split(c9, [1, 4, 4], axis=0)  # (1, 5), (4, 5), (4, 5)
    jac_t = b.op("Div", b.op("Sub", c_plus, c_minus), b.d(2.0 * FD_STEP))  # (4, 5) = dc/dx transposed
    c0_t = b.op("Transpose", c0, perm=[1, 0])
    block_error = b.op("Max", b.op("MatMul", b.op("MatMul", c0, gram), c0_t), b.d(0.0))  # (1, 1)
    z = b.op("Sqrt", b.op("Div", block_error, b.op("Mul", s2, b.d(float(n)))))
    kappa = b.d(ROBUST_KAPPA)
    weight = b.op("Where", b.op("Greater", z, kappa), b.op("Div", kappa, b.op("Max", z, kappa)),
                  b.d(1.0))
    scale = b.op("Div", weight, s2)
    jg = b.op("MatMul", jac_t, gram)
    info = b.op("Mul", b.op("MatMul", jg, b.op("Transpose", jac_t, perm=[1, 0])), scale)
    grad = b.op("Mul", b.op("MatMul", jg, c0_t), scale)  # (4, 1)
    p_pred = b.op("Add", b.op("Reshape", p_flat, b.const([4, 4], np.int64, "shape")),
                  b.const(settings.q, np.float64, "walk"))
    eye = b.const(np.eye(4), np.float64, "eye")
    p_inv = _gauss_jordan(b, b.op("Concat", p_pred, eye, axis=1), 4, 8)
    first = _gauss_jordan(b, b.op("Concat", b.op("Add", p_inv, info), grad, axis=1), 4, 5)
    largest = b.op("Max", b.op("ReduceMax", b.op("Abs", first), keepdims=1), b.d(1e-300))
    share = b.op("Min", b.op("Div", b.d(STEP_MAX_LOG), largest), b.d(1.0))  # (1, 1)
    solved = _gauss_jordan(b, b.op("Concat", b.op("Add", p_inv, b.op("Mul", share, info)), eye,
                                   b.op("Mul", share, grad), axis=1), 4, 9)
    p_new, step = b.split(solved, [4, 1], axis=1)
    p_new = b.op("Mul", b.op("Add", p_new, b.op("Transpose", p_new, perm=[1, 0])), b.d(0.5))
    p_new = b.op("Where", excited, p_new, p_pred)  # a block not used: the random walk only
    x_new = b.op("Min", b.op("Max", b.op("Sub", x_row, b.op("Transpose", step, perm=[1, 0])),
                             b.const(settings.x_low.reshape(1, 4), np.float64, "low")),
                 b.const(settings.x_high.reshape(1, 4), np.float64, "high"))
    x_new = b.op("Where", excited, x_new, x_row)
    new_tail = b.op("Gather", ext, b.const([2 * (n + 1), 2 * n, 2 * (n + 1) + 1, 2 * n + 1],
                                           np.int64, "tail"), axis=0)  # yf(n-1), yf(n-2), vf(n-1), vf(n-2)
    new_tail = b.op("Where", finite, new_tail, tail)
    flat = b.const([-1], np.int64, "flat")
    b.nodes.append(helper.make_node(
        "Concat", [b.op("Reshape", x_new, flat), b.op("Reshape", p_new, flat),
                   new_tail], ["state_out"], axis=0))
    b.nodes.append(helper.make_node("Cast", [b.op("Exp", x_new)], ["params"], to=1))
    b.initializers.append(numpy_helper.from_array(np.array([settings.noise_std_um], np.float32),
                                                  "noise_std_um"))
    # a constant of the graph, not an input: an initializer listed among the inputs makes every
    # plain onnxruntime session warn; load_kalman_file rewrites it to run for another noise
    docs = kalman_io_docs(n)
    inputs = [helper.make_tensor_value_info("history", TensorProto.FLOAT, [1, n, 2],
                                            doc_string=docs["history"]),
              helper.make_tensor_value_info("state", TensorProto.DOUBLE, [STATE_SIZE],
                                            doc_string=docs["state"])]
    outputs = [helper.make_tensor_value_info("params", TensorProto.FLOAT, [1, 4],
                                             doc_string=docs["params"]),
               helper.make_tensor_value_info("state_out", TensorProto.DOUBLE, [STATE_SIZE],
                                             doc_string=docs["state_out"])]
    summary = _graph_summary(settings)
    graph = helper.make_graph(b.nodes, "cosim_kalman_estimator", inputs, outputs, b.initializers,
                              doc_string=summary)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", DEFAULT_OPSET)],
                              producer_name="cosim", doc_string=summary)
    model.ir_version = 8
    helper.set_model_props(model, {k: str(v) for k, v in graph_metadata(settings, training_range).items()})
    checker.check_model(model)
    return model


def kalman_io_docs(block_rows: int) -> dict[str, str]:
    """Doc strings of the Kalman file's inputs, outputs and its constant ``noise_std_um``."""
    return {
        "history": f"float32 [1, {block_rows}, 2]: the block's {block_rows} raw samples, oldest "
                   "first; column 0 the measured displacement y in um, column 1 the amplifier "
                   "voltage v in V; row k is (y(t_k), v(t_k)) with v(t_k) held over [t_k, t_k "
                   "+ T] (T: metadata sample_time_s; consecutive calls take consecutive blocks); "
                   "a block with a NaN or infinite sample is not used (x kept, P + Q, the tail "
                   "kept)",
        "state": f"float64 [{STATE_SIZE}]: the filter state before the block, the previous "
                 "call's state_out (first call: metadata initial_state); [0:4] x = log(b1, b0, "
                 "a1, a0), [4:20] the covariance P of x row-major (log units squared), [20:24] "
                 "the low-pass tail yf(j-1), yf(j-2) in um and vf(j-1), vf(j-2) in V",
        "params": "float32 [1, 4]: the estimate after the block, (b1, b0, a1, a0) of G(s) = (b1 "
                  "s + b0) / (s^2 + a1 s + a0), all positive (complex poles allowed); b1 in "
                  "um/(V s), b0 in um/(V s^2), a1 in 1/s, a0 in 1/s^2",
        "state_out": f"float64 [{STATE_SIZE}]: the filter state after the block (same layout "
                     "as state); feed it as state with the next block",
        "noise_std_um": "float32 [1], a constant of the graph (not an input): the sensor noise "
                        "std in um that the filter compensates (the low-passed noise's "
                        "autocovariance is subtracted from the y-lag block of the Gram and added "
                        "to the equation-error variance); metadata noise_std_um_default holds "
                        "the same value",
    }


def _graph_summary(settings: KalmanSettings) -> str:
    return ("cosim model estimator (kalman): one block update of a Kalman filter on log(b1, b0, "
            f"a1, a0) of G(s) = (b1 s + b0) / (s^2 + a1 s + a0). B = {settings.block_rows} raw "
            f"(y um, v V) samples at T = {settings.sample_time_s!r} s and the state in; the "
            "estimate (b1, b0, a1, a0) and the new state out. Feature computation is inside the "
            "graph: raw samples and the previous state are all a consumer needs.")


def graph_metadata(settings: KalmanSettings, training_range: dict | None = None) -> dict:
    """metadata_props of the Kalman estimator file (values are strings)."""
    import json

    return {
        "cosim.estimator": "kalman",
        "window_length": str(settings.block_rows),
        "block_rows": str(settings.block_rows),
        "sample_time_s": repr(settings.sample_time_s),
        "input": "history float32 [1, B, 2]: the block's B rows of (y um, v V), oldest first; row k "
                 "= (y(t_k), v(t_k)), v(t_k) held over [t_k, t_k+1]; state float64 [24] (the "
                 "previous call's state_out, or the initial state below)",
        "output": GRAPH_METADATA_OUTPUT,
        "targets": "b1,b0,a1,a0",
        "units": "y um; v V; b1 um/(V s); b0 um/(V s^2); a1 1/s; a0 1/s^2; time s",
        "state": "x = log(b1, b0, a1, a0) [0:4], P row-major [4:20], yf(j-1), yf(j-2), vf(j-1), "
                 "vf(j-2) [20:24]",
        "initial_state": json.dumps([float(v) for v in settings.initial_state()]),
        "features": (
            "y and v low-passed (first order, %g rad/s); Gram of rows [yf(j), yf(j-1), yf(j-2), "
            "vf(j-1), vf(j-2)] minus the filtered noise's autocovariance; one Gauss-Newton step "
            "in information form on the equation error c(x)' G c(x) of the exact ZOH (Huber-weighted "
            "beyond %g sigma, steps beyond %g weighted down to it), random walk "
            "on x, x kept within a factor %g of the nominal; a block whose sum of "
            "(yf(j) - yf(j-1))^2 is below %g times the noise's share of it is not used (x kept, "
            "P + Q)" % (settings.lowpass_rad_s, ROBUST_KAPPA, STEP_MAX_LOG,
                        math.exp(settings.envelope), EXCITATION_MIN)
        ),
        "nominal": json.dumps([settings.nominal.b1, settings.nominal.b0, settings.nominal.a1,
                               settings.nominal.a0]),
        "training_range": json.dumps(training_range or {}, sort_keys=True),
        "noise_std_um_default": repr(settings.noise_std_um),
        "doc.summary": _graph_summary(settings),
        **{f"doc.{kind}.{name}": text for (kind, name), text in zip(
            (("input", "history"), ("input", "state"), ("output", "params"),
             ("output", "state_out"), ("constant", "noise_std_um")),
            kalman_io_docs(settings.block_rows).values())},
    }


# ----------------------------------------------------------------------------------------------
# The estimator in the loop


def load_kalman_file(path, noise_std_um: float | None = None):
    """Open a Kalman estimator ONNX file; returns ``(session, metadata, noise_is_input)``.

    Parameters
    ----------
    path : path-like
    noise_std_um : float, optional
        Run with this sensor noise std, um, instead of the file's: the constant ``noise_std_um``
        is rewritten before the session is made.  (Files of an earlier form list it among the
        graph inputs, ``noise_is_input`` True: the caller feeds it per call instead.)

    Raises
    ------
    UserError
        Missing, unreadable or not a Kalman estimator (inputs ``history``, ``state``; the
        float32 ``[1]`` constant ``noise_std_um``; outputs ``params``, ``state_out``; metadata
        ``cosim.estimator`` = ``kalman``).
    """
    import onnx
    import onnxruntime as ort

    from pathlib import Path

    from cosim.estimators.runtime import (MAX_ONNX_BYTES, checked_noise_std_um,
                                          loop_session_options, with_noise_constant)
    from cosim.files import read_bytes_bounded

    path = Path(path)
    noise_std_um = checked_noise_std_um(noise_std_um, str(path))
    data = read_bytes_bounded(path, MAX_ONNX_BYTES, "estimator file")
    try:
        model = onnx.load_from_string(data)
    except Exception as exc:  # noqa: BLE001 - protobuf raises several types
        raise UserError(f"{path}: not a valid ONNX model ({type(exc).__name__}: {exc})") from None
    noise_init = [t for t in model.graph.initializer if t.name == "noise_std_um"]
    noise_is_input = any(i.name == "noise_std_um" for i in model.graph.input)
    data = with_noise_constant(model, noise_std_um) or data
    try:
        session = ort.InferenceSession(data, loop_session_options(),
                                       providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - onnxruntime raises several types
        raise UserError(f"{path}: onnxruntime cannot load the model ({exc})") from None
    metadata = session.get_modelmeta().custom_metadata_map
    names_in = sorted([i.name for i in session.get_inputs()]
                      + [i.name for i in session.get_overridable_initializers()])
    names_out = sorted(o.name for o in session.get_outputs())
    expected_in = ["history", "noise_std_um", "state"] if noise_is_input else ["history", "state"]
    if (metadata.get("cosim.estimator") != "kalman" or names_in != expected_in or not noise_init
            or names_out != ["params", "state_out"]):
        raise UserError(f"{path}: not a cosim Kalman estimator (expected inputs history, state, "
                        "the constant noise_std_um, outputs params, state_out, metadata "
                        f"cosim.estimator = 'kalman'; found {names_in} -> {names_out}, "
                        f"{metadata.get('cosim.estimator')!r})")
    return session, metadata, noise_is_input


class KalmanEstimator(KalmanReference):
    """The default estimator: the block update run by onnxruntime from ``models/estimator_kalman.onnx``.

    Parameters
    ----------
    path : path-like
        The ONNX file (built by ``cosim export onnx``).
    noise_std_um : float, optional
        Sensor noise std the graph compensates, um (default: the file's constant; another
        value is written into the graph's constant when the session is made).
    v_lag_samples : {1, 0}
        As every estimator.
    """

    def __init__(self, path, noise_std_um: float | None = None, v_lag_samples: int = 1) -> None:
        import json

        self.path = path
        self.session, self.metadata, noise_is_input = load_kalman_file(path, noise_std_um)
        nominal = PlantModel("G0", *json.loads(self.metadata["nominal"]))
        self.sample_time_s = float(self.metadata["sample_time_s"])
        self._initial = np.array(json.loads(self.metadata["initial_state"]), np.float64)
        rows = int(self.metadata["block_rows"])
        super().__init__(nominal, self.sample_time_s, v_lag_samples, block_rows=rows)
        self._bind(rows, noise_std_um if noise_is_input else None)
        self.reset()

    def _bind(self, rows: int, fed_noise_std_um: float | None) -> None:
        """Bind the inputs and outputs once to buffers of this object (onnxruntime reads and
        writes them in place: no feed dictionary, no output arrays allocated per call)."""
        import onnxruntime as ort

        self._history = np.zeros((1, rows, 2), np.float32)
        self._state_in = self._initial.copy()
        self._params_out = np.zeros((1, 4), np.float32)
        self._state_out = np.zeros_like(self._initial)
        self._values = [ort.OrtValue.ortvalue_from_numpy(a) for a in
                        (self._history, self._state_in, self._params_out, self._state_out)]
        binding = self.session.io_binding()
        binding.bind_ortvalue_input("history", self._values[0])
        binding.bind_ortvalue_input("state", self._values[1])
        if fed_noise_std_um is not None:  # a file of the earlier form: the noise is an input
            self._noise = np.array([fed_noise_std_um], np.float32)
            self._values.append(ort.OrtValue.ortvalue_from_numpy(self._noise))
            binding.bind_ortvalue_input("noise_std_um", self._values[-1])
        binding.bind_ortvalue_output("params", self._values[2])
        binding.bind_ortvalue_output("state_out", self._values[3])
        self._binding = binding

    def reset(self) -> None:
        super().reset()
        if hasattr(self, "_initial"):
            self.state = self._initial.copy()

    def _run_block(self, rows: np.ndarray) -> np.ndarray:
        self._history[0] = rows
        self._state_in[:] = self.state
        self.session.run_with_iobinding(self._binding)
        return self._state_out.copy()
