"""The switching supervisor (docs/method.md §4): an M^SP-sequence receding-horizon predictor.

At every decision time kT the supervisor predicts the closed loop (plant model + PI bank) over
the horizon ``k+1 .. k+HP`` for each of the M^SP candidate sequences (slot lengths as equal as
possible, the first ones longer: 20 = 7 + 7 + 6) and applies the sequence with the smallest
predicted tracking cost ``J = sqrt(mean_j (r(k+j) - y(k+j))^2)``, j = 1..HP (the sampled form
of the cost integral of docs/method.md §4; y(k) is measured and common to all sequences).
With a pre-compensator the loop is driven (and predicted) with the filtered reference, but J
is scored against the raw r.

Prediction state (ours)
    The plant model, discretised by ZOH at T, is written as the difference equation
    ``y(k+1) = -a1d y(k) - a2d y(k-1) + b1d v(k) + b2d v(k-1)``; its state at k is the measured
    ``[y(k), y(k-1), v(k-1)]`` (a dead-beat observer: the prediction restarts from the
    measurements each sample, so a model change needs no state transfer).  The controller
    state is the bank's own (shared integrator or velocity form, :mod:`cosim.loop.controllers`).
Incremental prediction (``predictor = "incremental"``, an option; ours)
    The same model in its incremental form, ``A(q)(1 - q^-1) y = B(q)(1 - q^-1) v``, from the
    measured ``[y(k), y(k-1), y(k-2), v(k-1), v(k-2)]``: the prediction follows the model's
    increments from the measured level, so a model whose static gain is off (by a drift, or an
    estimate's bias) no longer predicts the output drifting away from where it is.  From the
    level state, a model off by a fraction x in DC gain predicts the output moving towards
    (1 + x) times the level it holds: at 50 um a 7 % error points the prediction at a level
    3.5 um away, which swamps the candidates' differences (docs/method.md §4).
Vectorised
    The predicted errors of all sequences are linear in ``w = [state; r(k..k+HP)]``:
    ``E = P w`` with P of shape (M^SP HP, n_state + HP + 1), built once per model (batched
    over sequences) and applied with one matrix-vector product per decision into
    preallocated buffers.
Decision period
    ``"every_sample"`` (default): re-decide every sample and apply the first sample of the best
    sequence; ``"slot_boundary"``: decide, then apply the first slot's controller for the
    whole first slot.
Switching hysteresis (off by default) and ties
    With ``switch_hysteresis = h > 0`` the active controller changes only when the best cost
    is below ``(1 - h)`` times the best cost among sequences that start with the active one.
    Always (h = 0 too): a change needs the best squared cost to be lower than the best one
    that keeps the active controller by more than a relative 1e-9 plus (1e-9 um)^2 per sample,
    so round-off never decides; otherwise the lowest-index sequence of least cost wins.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import scipy.linalg

from cosim.loop.controllers import AdaptFunction, PIBank, adapt_bank, pi_state_space
from cosim.plant.data import PlantModel

__all__ = [
    "PLANT_STATES", "PLANT_STATES_BY_PREDICTOR", "PREDICTORS", "Supervisor", "TIE_ABS_UM2",
    "TIE_REL", "candidate_sequences", "closed_loop_matrices", "closed_loop_matrices_incremental",
    "closed_loop_matrices_reference", "discrete_arx", "incremental_plant", "prediction_matrix",
    "slot_lengths",
]

PLANT_STATES = 3  # [y(k), y(k-1), v(k-1)]
PREDICTORS = ("level", "incremental")
PLANT_STATES_BY_PREDICTOR = {"level": PLANT_STATES, "incremental": 5}
"""Plant states of each predictor: level [y(k), y(k-1), v(k-1)]; incremental [y(k), y(k-1),
y(k-2), v(k-1), v(k-2)]."""
TIE_REL = 1e-9
"""Relative cost difference below which two sequences tie (the active controller is kept)."""
TIE_ABS_UM2 = 1e-18
"""Per-sample squared error (um^2) below which costs tie: (1e-9 um)^2, far below resolution."""


def slot_lengths(horizon_samples: int, slots: int) -> tuple[int, ...]:
    """Split HP samples into SP near-equal consecutive slots, longer ones first (20, 3 -> 7, 7, 6)."""
    if slots < 1 or horizon_samples < slots:
        raise ValueError(f"need 1 <= slots <= horizon_samples, got {slots}, {horizon_samples}")
    base, extra = divmod(horizon_samples, slots)
    return tuple(base + 1 if i < extra else base for i in range(slots))


def candidate_sequences(controller_count: int, slots: int) -> np.ndarray:
    """All M^SP sequences, lexicographic (0 = first controller), shape (M^SP, SP)."""
    return np.array(list(itertools.product(range(controller_count), repeat=slots)), dtype=int)


def discrete_arx(model: PlantModel, sample_time_s: float) -> tuple[float, float, float, float]:
    """ZOH discretisation of ``model`` as ``(a1d, a2d, b1d, b2d)``.

    ``y(k+1) + a1d y(k) + a2d y(k-1) = b1d v(k) + b2d v(k-1)`` (y in um, v in V).

    Distinct real poles (every plausible PZT model) in closed form: with residues
    ``r_i = (b1 p_i + b0) / (p_i - p_j)`` and ``l_i = exp(p_i T)``, the ZOH of ``r_i / (s - p_i)``
    is ``c_i / (z - l_i)``, ``c_i = r_i (l_i - 1) / p_i``.  Otherwise by the matrix
    exponential of the augmented observer-canonical system.
    """
    disc = model.a1 * model.a1 - 4.0 * model.a0
    root = math.sqrt(disc) if disc > 0.0 else 0.0
    p1, p2 = (-model.a1 - root) / 2.0, (-model.a1 + root) / 2.0
    if disc > 0.0 and root > 1e-6 * abs(model.a1) and p1 != 0.0 and p2 != 0.0:
        l1, l2 = math.exp(p1 * sample_time_s), math.exp(p2 * sample_time_s)
        c1 = (model.b1 * p1 + model.b0) / (p1 - p2) * (l1 - 1.0) / p1
        c2 = (model.b1 * p2 + model.b0) / (p2 - p1) * (l2 - 1.0) / p2
        return -(l1 + l2), l1 * l2, c1 + c2, -(c1 * l2 + c2 * l1)
    augmented = np.array([[-model.a1, 1.0, model.b1], [-model.a0, 0.0, model.b0],
                          [0.0, 0.0, 0.0]]) * sample_time_s
    exp = scipy.linalg.expm(augmented)
    phi, gamma = exp[:2, :2], exp[:2, 2]
    a1d = -(phi[0, 0] + phi[1, 1])
    a2d = phi[0, 0] * phi[1, 1] - phi[0, 1] * phi[1, 0]
    return (float(a1d), float(a2d), float(gamma[0]),
            float(phi[0, 1] * gamma[1] - phi[1, 1] * gamma[0]))


def closed_loop_matrices(arx: tuple[float, float, float, float], ac: np.ndarray,
                         bc: np.ndarray, cc: np.ndarray, dc: np.ndarray) -> tuple[np.ndarray,
                                                                                 np.ndarray]:
    """One-step closed-loop maps of each controller: ``z' = F[i] z + G[i] r``.

    ``z = [y(k), y(k-1), v(k-1), x_c]``, ``e = r - y(k)``, ``v = Cc x_c + Dc e``.  Filled for
    all controllers at once (the same products as :func:`closed_loop_matrices_reference`, one
    controller at a time, so the entries are equal to the bit).
    """
    a1d, a2d, b1d, b2d = arx
    b_plant = np.array([b1d, 0.0, 1.0])
    m, nc = bc.shape
    nz = PLANT_STATES + nc
    f = np.zeros((m, nz, nz))
    g = np.empty((m, nz))
    f[:, 0, 0] = -a1d
    f[:, 0, 1] = -a2d
    f[:, 0, 2] = b2d
    f[:, 1, 0] = 1.0
    b_dc = np.multiply.outer(dc, b_plant)  # (m, 3): b_plant * dc[i]
    f[:, :PLANT_STATES, 0] -= b_dc
    np.multiply(b_plant[None, :, None], cc[:, None, :], out=f[:, :PLANT_STATES, PLANT_STATES:])
    f[:, PLANT_STATES:, 0] = -bc
    f[:, PLANT_STATES:, PLANT_STATES:] = ac
    g[:, :PLANT_STATES] = b_dc
    g[:, PLANT_STATES:] = bc
    return f, g


def incremental_plant(arx: tuple[float, float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The ZOH ARX ``arx`` in incremental form, ``(A_p, b_p)`` with ``x' = A_p x + b_p v(k)``
    on ``x = [y(k), y(k-1), y(k-2), v(k-1), v(k-2)]``: ``(1 - q^-1)`` times both sides of
    ``y(k+1) + a1d y(k) + a2d y(k-1) = b1d v(k) + b2d v(k-1)``."""
    a1d, a2d, b1d, b2d = arx
    a_plant = np.zeros((5, 5))
    a_plant[0] = [1.0 - a1d, a1d - a2d, a2d, b2d - b1d, -b2d]
    a_plant[1, 0] = 1.0
    a_plant[2, 1] = 1.0
    a_plant[4, 3] = 1.0
    return a_plant, np.array([b1d, 0.0, 0.0, 1.0, 0.0])


def _closed_loop_from_plant(a_plant, b_plant, ac, bc, cc, dc):
    """``z' = F[i] z + G[i] r`` of each controller on a plant ``x' = A_p x + b_p v`` whose
    first state is y(k): ``e = r - y(k)``, ``v = Cc x_c + Dc e`` (one controller at a time)."""
    n = a_plant.shape[0]
    m, nc = bc.shape
    f = np.zeros((m, n + nc, n + nc))
    g = np.zeros((m, n + nc))
    for i in range(m):
        f[i, :n, :n] = a_plant
        f[i, :n, 0] -= b_plant * dc[i]
        f[i, :n, n:] = np.outer(b_plant, cc[i])
        f[i, n:, 0] = -bc[i]
        f[i, n:, n:] = ac[i]
        g[i, :n] = b_plant * dc[i]
        g[i, n:] = bc[i]
    return f, g


def closed_loop_matrices_incremental(arx, ac, bc, cc, dc):
    """:func:`closed_loop_matrices` for the incremental predictor: ``z = [y(k), y(k-1),
    y(k-2), v(k-1), v(k-2), x_c]`` (:func:`incremental_plant`)."""
    return _closed_loop_from_plant(*incremental_plant(arx), ac, bc, cc, dc)


def closed_loop_matrices_reference(arx, ac, bc, cc, dc):
    """:func:`closed_loop_matrices` one controller at a time (the reference form, for tests)."""
    a1d, a2d, b1d, b2d = arx
    a_plant = np.array([[-a1d, -a2d, b2d], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    b_plant = np.array([b1d, 0.0, 1.0])
    return _closed_loop_from_plant(a_plant, b_plant, ac, bc, cc, dc)


def _matrix_powers(f: np.ndarray, highest: int) -> np.ndarray:
    """``F_c^p`` for p = 0..highest, shape (m, highest + 1, nz, nz), by doubling (few products)."""
    m, nz = f.shape[0], f.shape[1]
    powers = np.empty((m, highest + 1, nz, nz))
    powers[:, 0] = np.eye(nz)
    if highest >= 1:
        powers[:, 1] = f
    known = 1  # powers[:, :known + 1] are filled
    while known < highest:
        count = min(known, highest - known)  # F^(known + i) = F^i F^known, i = 1..count
        np.matmul(powers[:, 1:count + 1], powers[:, known: known + 1],
                  out=powers[:, known + 1: known + count + 1])
        known += count
    return powers


@functools.lru_cache(maxsize=32)
def _slot_patterns(lengths: tuple[int, ...], nz: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Per slot: the Toeplitz lag index (``p - q``, or the zero row where q > p) and the
    ``+r(k+j)`` unit block of the errors, (length, nw)."""
    horizon = sum(lengths)
    longest = max(lengths)
    nw = nz + horizon + 1
    out, j0 = [], 0
    for length in lengths:
        lag = np.subtract.outer(np.arange(length), np.arange(length))
        lag_index = np.where(lag >= 0, lag, longest)  # row ``longest`` of the impulses is zero
        unit = np.zeros((length, nw))
        unit[np.arange(length), nz + j0 + 1 + np.arange(length)] = 1.0
        lag_index.setflags(write=False)
        unit.setflags(write=False)
        out.append((lag_index, unit))
        j0 += length
    return tuple(out)


def prediction_matrix(f: np.ndarray, g: np.ndarray, lengths: tuple[int, ...]) -> np.ndarray:
    """Matrix P with ``errors = P @ [z0; r(k..k+HP)]``, shape (M^SP, HP, nz + HP + 1).

    Sequences are in the order of :func:`candidate_sequences` (lexicographic), slot ``l``
    lasting ``lengths[l]`` samples; ``errors[s, j-1] = r(k+j) - y(k+j)`` for j = 1..HP.

    Vectorised over the horizon: within a slot of controller c starting at step j0 with the
    prefix's map ``Z`` (``z(j0) = Z w``), ``z(j0 + p) = F_c^p Z + sum_{q=1..p} F_c^(p-q) G_c
    r(k + j0 + q - 1)``, so each slot is one batched product with the powers ``F_c^p``
    (computed once, up to the longest slot) plus a Toeplitz block of ``F_c^d G_c``, for all
    prefixes (M, M^2, ... per slot) at once.  Equal to the step-by-step recursion to round-off
    (``tests/test_supervisor.py`` holds it to a reference recursion).
    """
    lengths = tuple(int(x) for x in lengths)
    m, nz = f.shape[0], f.shape[1]
    slots = len(lengths)
    horizon = sum(lengths)
    nw = nz + horizon + 1
    longest = max(lengths)
    powers = _matrix_powers(f, longest)
    impulse = np.zeros((m, longest + 1, nz, 1))  # F_c^d G_c for d < longest; a zero row last
    np.matmul(powers[:, :longest], g[:, None, :, None], out=impulse[:, :longest])
    impulse = impulse[..., 0]
    errors = np.empty((m**slots, horizon, nw))
    # z_flat[:, q * nw: (q + 1) * nw] is prefix q's map (z(j0) = map @ w), all prefixes side by side
    z_flat = np.zeros((nz, nw))
    z_flat[:, :nz] = np.eye(nz)
    prefixes = 1
    j0 = 0
    for level, (length, (lag_index, unit)) in enumerate(zip(lengths, _slot_patterns(lengths, nz))):
        cols = slice(nz + j0, nz + j0 + length)
        # y(j0 + p), p = 1..len, of every prefix continued by every controller: (m, len, P, nw)
        y_map = (powers[:, 1:length + 1, 0, :].reshape(m * length, nz) @ z_flat).reshape(
            m, length, prefixes, nw)
        y_map[..., cols] += impulse[:, lag_index, 0][:, :, None, :]
        repeats = m ** (slots - 1 - level)  # sequences sharing each prefix of this slot
        block = errors.reshape(prefixes, m, repeats, horizon, nw)[:, :, :, j0: j0 + length]
        np.subtract(unit, y_map.transpose(2, 0, 1, 3)[:, :, None], out=block)
        j0 += length
        if level + 1 == slots:
            break
        # the maps at the end of the slot, the next slot's prefixes (q * m + c): (m, nz, P, nw)
        z_end = (powers[:, length].reshape(m * nz, nz) @ z_flat).reshape(m, nz, prefixes, nw)
        z_end[..., cols] += impulse[:, length - 1::-1].transpose(0, 2, 1)[:, :, None, :]
        prefixes *= m
        z_flat = z_end.transpose(1, 2, 0, 3).reshape(nz, prefixes * nw)
    return errors


class Supervisor:
    """The switching controller: the PI bank plus the receding-horizon selector.

    Parameters
    ----------
    kp, ki : sequence of float
        Published gains of the bank (f, m, s), V/um and V/(um s).
    sample_time_s : float
        T, s.
    nominal : PlantModel
        G0, the first predictor model and the reference model of the adaptation.
    horizon_samples, slots : int
        HP and SP.
    decision : {"every_sample", "slot_boundary"}
    integrator : {"shared", "velocity"}
    switch_hysteresis : float
        Relative cost advantage needed to change controller (0 = off).
    adapt : callable, optional
        ``adapt(kp, ki, nominal, estimate) -> (kp, ki)``; used by :meth:`set_model`.
    predictor : {"level", "incremental"}
        The prediction's plant state (module docstring): the level form (default) or the
        incremental one.
    v_limits_volt : (float, float)
        The amplifier's range, V: the bank's v is clamped to it with anti-windup
        (:class:`cosim.loop.controllers.PIBank`); the prediction stays linear.
    """

    def __init__(self, kp, ki, sample_time_s: float, nominal: PlantModel, *,
                 horizon_samples: int = 20, slots: int = 3, decision: str = "every_sample",
                 integrator: str = "shared", switch_hysteresis: float = 0.0,
                 adapt: AdaptFunction | None = None, predictor: str = "level",
                 v_limits_volt: tuple[float, float] = (-math.inf, math.inf)):
        if decision not in ("every_sample", "slot_boundary"):
            raise ValueError(f"decision must be every_sample or slot_boundary, got {decision!r}")
        if predictor not in PREDICTORS:
            raise ValueError(f"predictor must be level or incremental, got {predictor!r}")
        self.predictor = predictor
        self._incremental = predictor == "incremental"
        self._plant_states = PLANT_STATES_BY_PREDICTOR[predictor]
        self.sample_time_s = float(sample_time_s)
        self.horizon_samples = int(horizon_samples)
        self.lookahead_samples = self.horizon_samples
        self.slot_lengths = slot_lengths(self.horizon_samples, slots)
        self.decision = decision
        self.integrator = integrator
        self.switch_hysteresis = float(switch_hysteresis)
        self._keep_factor = (1.0 - self.switch_hysteresis) ** 2 * (1.0 - TIE_REL)
        self._kp0 = [float(x) for x in kp]
        self._ki0 = [float(x) for x in ki]
        self._nominal = nominal
        self._adapt = adapt
        self._bank = PIBank(kp, ki, sample_time_s, integrator, v_limits_volt)
        self.sequences = candidate_sequences(self._bank.size, slots)
        self._first = self.sequences[:, 0].copy()
        self._first_list = [int(i) for i in self._first]
        self._stay_masks = [self._first == i for i in range(self._bank.size)]
        nc = 1 if integrator == "shared" else 2
        self._nz = self._plant_states + nc
        count = len(self.sequences)
        self._w = np.zeros(self._nz + self.horizon_samples + 1)
        self._errors = np.zeros(count * self.horizon_samples)
        self._errors_2d = self._errors.reshape(count, self.horizon_samples)
        self._cost_sum = np.zeros(count)
        self._ones = np.ones(self.horizon_samples)
        self._score_shift = np.zeros(self.horizon_samples)
        self._y_prev_um = 0.0
        self._v_prev_volt = 0.0
        self._y_prev2_um = 0.0  # y(k-2), v(k-2): the incremental predictor's
        self._v_prev2_volt = 0.0
        self._active = 0
        self._hold_left = 0
        self.model = nominal
        self._rebuild(nominal)

    # -- the Controller interface ------------------------------------------------------------

    @property
    def active_controller(self) -> int:
        """0-based index of the PI applied at the last :meth:`command`."""
        return self._active

    @property
    def gains(self) -> tuple[np.ndarray, np.ndarray]:
        """The bank's current (possibly adapted) ``(kp, ki)``."""
        return self._bank.gains

    @property
    def costs_um(self) -> np.ndarray:
        """Predicted RMSE (um) of every sequence at the last decision."""
        return np.sqrt(self._cost_sum / self.horizon_samples)

    def command(self, r_future_um: np.ndarray, y_um: float,
                r_score_um: np.ndarray | None = None) -> float:
        """Decide (when due) and return v(k) in V.

        ``r_future_um`` holds r(k) .. r(k+HP) (HP + 1 samples): the reference the PIs act on
        (the pre-compensated one when Cpre is on), which the prediction is driven with.
        ``r_score_um``, when given (same length), is the reference the candidates are scored
        against: the raw r, since tracking means y ~ r, not y ~ Cpre r (scoring against the
        filtered reference makes the supervisor fight the pre-compensator).
        """
        if self._hold_left <= 0:
            self._decide(r_future_um, y_um, r_score_um)
        self._hold_left -= 1
        v_volt = self._bank.step(self._active, float(r_future_um[0]) - y_um)
        if self._incremental:
            self._y_prev2_um = self._y_prev_um
            self._v_prev2_volt = self._v_prev_volt
        self._y_prev_um = y_um
        self._v_prev_volt = v_volt
        return v_volt

    def control_state(self) -> tuple:
        """What :meth:`command` advances: the bank's state, the predictor's y(k-1), v(k-1), the
        active controller, the samples it is still held and y(k-2), v(k-2) (for
        :meth:`restore_control_state`; the last two kept by the incremental predictor only,
        0 with the level one)."""
        return (self._bank.control_state(), self._y_prev_um, self._v_prev_volt, self._active,
                self._hold_left, self._y_prev2_um, self._v_prev2_volt)

    def restore_control_state(self, state: tuple) -> None:
        """Return to a :meth:`control_state` (the model and the gains are not part of it)."""
        (bank, self._y_prev_um, self._v_prev_volt, self._active, self._hold_left,
         self._y_prev2_um, self._v_prev2_volt) = state
        self._bank.restore_control_state(bank)

    def set_applied_voltage(self, v_volt: float) -> None:
        """Replace the predictor's v(k-1) by the voltage the plant actually got."""
        self._v_prev_volt = float(v_volt)

    def set_model(self, model: PlantModel) -> None:
        """Predict with ``model`` from now on and adapt the bank's gains to it."""
        if self._adapt is not None:
            kp, ki = adapt_bank(self._kp0, self._ki0, self._nominal, model, self._adapt)
            self._bank.set_gains(kp, ki)
        self.model = model
        self._rebuild(model)

    # -- internals ---------------------------------------------------------------------------

    def _rebuild(self, model: PlantModel) -> None:
        kp, ki = self._bank.gains
        ac, bc, cc, dc = pi_state_space(kp, ki, self.sample_time_s, self.integrator)
        matrices = closed_loop_matrices_incremental if self._incremental else closed_loop_matrices
        f, g = matrices(discrete_arx(model, self.sample_time_s), ac, bc, cc, dc)
        errors = prediction_matrix(f, g, self.slot_lengths)
        self._prediction = np.ascontiguousarray(errors.reshape(-1, errors.shape[2]))

    def _decide(self, r_future_um: np.ndarray, y_um: float,
                r_score_um: np.ndarray | None = None) -> None:
        w = self._w
        w[0] = y_um
        w[1] = self._y_prev_um
        if self._incremental:
            w[2] = self._y_prev2_um
            w[3] = self._v_prev_volt
            w[4] = self._v_prev2_volt
        else:
            w[2] = self._v_prev_volt
        self._bank.write_state(w[self._plant_states:self._nz])
        horizon = self.horizon_samples
        w[self._nz:] = r_future_um[: horizon + 1]
        np.dot(self._prediction, w, out=self._errors)
        if r_score_um is not None:
            # errors against r_score = errors against r_drive + (r_score - r_drive)(k+1..k+HP)
            np.subtract(r_score_um[1: horizon + 1], r_future_um[1: horizon + 1],
                        out=self._score_shift)
            self._errors_2d += self._score_shift
        np.multiply(self._errors, self._errors, out=self._errors)
        np.dot(self._errors_2d, self._ones, out=self._cost_sum)
        best = self._cost_sum.argmin()
        choice = self._first_list[best]
        if choice != self._active:
            best_sum = float(self._cost_sum[best])
            stay = float(np.min(self._cost_sum[self._stay_masks[self._active]]))
            # Ties (round-off, or a settled loop where every cost is ~0) keep the controller.
            if best_sum >= self._keep_factor * stay - TIE_ABS_UM2 * self.horizon_samples:
                choice = self._active
        self._active = choice
        self._hold_left = 1 if self.decision == "every_sample" else self.slot_lengths[0]
