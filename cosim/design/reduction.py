"""PI reduction of a loop-shaping controller (docs/method.md §3).

The study reduces each sixth-order K to ``C(s) = kp + ki/s`` by particle-swarm optimisation
without publishing the objective.  **(ours)** The objective (the fit) is the RMS difference,
over 0.5 s sampled every 0.25 ms, between the unit-step responses of the two closed loops on G0
(unity negative feedback), relative to the step height:
``fit = sqrt(mean_t (y_PI(t) - y_K(t))^2)``.  kp is searched on both sides of 0 and ki > 0.  At
the design's near-optimal gamma (1.001 gamma_min) all three K's reduce to kp > 0, ki > 0
(f 0.0853/29.07, m 0.0441/8.23, s 0.0132/2.67; fits 0.97 / 0.74 / 0.34 %), and each follows
its K better than the published PI does on the same K and measure (2.02 / 1.48 / 2.07 %).  At
1.1 gamma_min the smooth K's best PI has kp = -0.0035 (its K has no positive PI part).

**(ours)** Optimiser: ``scipy.optimize.differential_evolution`` (seeded, population evaluated in
one vectorised call), then a Nelder–Mead refinement of its best point to a relative step of
1e-9 in each gain.  The evolution is a population-based global optimiser like PSO, ships with
scipy (no extra dependency), and is deterministic for a given seed.  The refinement is what
makes the result the optimum's, not the search's: the fit is so flat around its optimum
(ki 1e-5 off changes it by 1e-12 relative) that the evolution's last population, with
L-BFGS-B's default polish, stopped up to 1.7e-5 from it, at a point that moved with the seed
and with the machine's last bits (another CPU's BLAS gave another sixth digit in
``design.json``).  Refined, seeds 0, 1 and 2 agree to about 1e-8 in kp and ki.

Step responses are exact samples of the continuous responses: K's closed loop is discretised by
the matrix exponential at ``dt_s`` and iterated (exact for a step input); the population's PI
loops (3 states each) are evaluated in closed form from their eigen-decompositions, all at
once (time-stepping is the fallback for nearly defective rows and the cross-check in tests).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.optimize import differential_evolution

from cosim.plant.data import PlantModel

__all__ = [
    "DEFAULT_DT_S", "DEFAULT_HORIZON_S", "DEFAULT_KI_BOUNDS", "DEFAULT_KP_BOUNDS",
    "PIReduction", "controller_step_response", "modal_step_responses",
    "pi_closed_loop_matrices", "pi_step_fit", "reduce_to_pi", "step_fit_error",
    "step_responses",
]

DEFAULT_HORIZON_S = 0.5
DEFAULT_DT_S = 2.5e-4
DEFAULT_KP_BOUNDS = (-1.0, 1.0)
"""kp's search box is two-sided so that a K whose best PI has kp <= 0 shows it (no bound at 0
hides it); the design's near-optimal K's all reduce to kp > 0."""
DEFAULT_KI_BOUNDS = (0.0, 200.0)
EDGE_FRACTION = 1e-6
"""A reduced gain within this fraction of its box's width from an edge is on that edge."""


def _plant_matrices(plant: PlantModel):
    """Controllable canonical ``(Ap, Bp, Cp)`` of ``(b1 s + b0)/(s^2 + a1 s + a0)``."""
    ap = np.array([[0.0, 1.0], [-plant.a0, -plant.a1]])
    bp = np.array([0.0, 1.0])
    cp = np.array([plant.b0, plant.b1])
    return ap, bp, cp


def pi_closed_loop_matrices(plant: PlantModel, kp, ki):
    """Closed loop ``r -> y`` of ``C = kp + ki/s`` on ``plant``, vectorised over gains.

    States ``(x_plant (2), integral of e)``, ``e = r - y``, ``u = kp e + ki * integral``.

    Returns
    -------
    (a, b, c) : arrays of shapes (P, 3, 3), (P, 3), (3,) for P gain pairs.
    """
    kp, ki = np.broadcast_arrays(np.atleast_1d(np.asarray(kp, float)), np.atleast_1d(np.asarray(ki, float)))
    ap, bp, cp = _plant_matrices(plant)
    p = kp.size
    a = np.zeros((p, 3, 3))
    a[:, :2, :2] = ap - kp[:, None, None] * np.outer(bp, cp)
    a[:, :2, 2] = ki[:, None] * bp
    a[:, 2, :2] = -cp
    b = np.zeros((p, 3))
    b[:, :2] = kp[:, None] * bp
    b[:, 2] = 1.0
    c = np.concatenate([cp, [0.0]])
    return a, b, c


def step_responses(a, b, c, d, dt_s: float, n_steps: int) -> np.ndarray:
    """Exact unit-step responses of ``x' = A x + B r``, ``y = C x + D r`` sampled every dt_s.

    Parameters
    ----------
    a : ndarray (P, n, n)
    b : ndarray (P, n)
    c : ndarray (n,) or (P, n)
    d : float
    dt_s : float
        Sampling step, s (the step input is constant, so the discretisation is exact).
    n_steps : int

    Returns
    -------
    ndarray (P, n_steps + 1)
        y at t = 0, dt, ..., n_steps dt (stable or not; unstable rows grow without bound).
    """
    p, n, _ = a.shape
    augmented = np.zeros((p, n + 1, n + 1))
    augmented[:, :n, :n] = a * dt_s
    augmented[:, :n, n] = b * dt_s
    transition = scipy.linalg.expm(augmented)
    phi, gamma = transition[:, :n, :n], transition[:, :n, n]
    x = np.zeros((p, n))
    out = np.empty((p, n_steps + 1))
    c = np.broadcast_to(c, (p, n))
    with np.errstate(over="ignore", invalid="ignore"):
        out[:, 0] = d
        for k in range(1, n_steps + 1):
            x = np.einsum("pij,pj->pi", phi, x) + gamma
            out[:, k] = np.einsum("pi,pi->p", c, x) + d
    return out


def controller_step_response(plant: PlantModel, controller, dt_s: float, n_steps: int) -> np.ndarray:
    """Unit-step response of ``feedback(G K, 1)`` (any LTI controller K), shape (n_steps + 1,)."""
    import control

    loop = control.feedback(plant.tf() * control.ss(controller), 1)
    loop = control.ss(loop)
    a = np.asarray(loop.A)[None]
    b = np.asarray(loop.B)[:, 0][None]
    c = np.asarray(loop.C)[0]
    return step_responses(a, b, c, float(np.asarray(loop.D)[0, 0]), dt_s, n_steps)[0]


def modal_step_responses(a, b, c, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit-step responses of stable ``(A, B, C, 0)`` by eigen-decomposition, vectorised.

    ``y(t) = sum_i (C V)_i (V^-1 B)_i (exp(l_i t) - 1) / l_i``.  Returns ``(y, ok)`` with
    ``y`` of shape (P, len(t_s)); rows that are unstable or nearly defective (condition number
    of V above 1e8) are marked ``ok = False`` and must be computed another way.
    """
    eigenvalues, vectors = np.linalg.eig(a)
    with np.errstate(all="ignore"):
        right = np.linalg.solve(vectors, b[..., None].astype(complex))[..., 0]
        left = np.einsum("i,pij->pj", c, vectors) if c.ndim == 1 else np.einsum("pi,pij->pj", c, vectors)
        weights = left * right / eigenvalues
        y = np.einsum("pm,pmt->pt", weights, np.expm1(eigenvalues[:, :, None] * t_s)).real
    ok = (np.max(eigenvalues.real, axis=1) < 0) & (np.linalg.cond(vectors) < 1e8)
    return y, ok


#: The fit of a PI whose closed loop on the plant is unstable (no step response to compare).
UNSTABLE_FIT = 1e6


def step_fit_error(plant: PlantModel, kp, ki, target: np.ndarray, dt_s: float) -> np.ndarray:
    """RMS of ``y_PI - target`` over the horizon, per gain pair (unit step, so relative).

    Unstable closed loops cost :data:`UNSTABLE_FIT` (1e6).
    """
    a, b, c = pi_closed_loop_matrices(plant, kp, ki)
    t_s = dt_s * np.arange(target.size)
    y, ok = modal_step_responses(a, b, c, t_s)
    unstable = np.max(np.linalg.eigvals(a).real, axis=1) >= 0
    redo = np.flatnonzero(~ok & ~unstable)
    if redo.size:
        y[redo] = step_responses(a[redo], b[redo], c, 0.0, dt_s, target.size - 1)
    # an unstable row's response grows far beyond what its square holds: under a caller's
    # np.errstate(over="raise") (cosim design's) that overflow ended the whole design
    with np.errstate(over="ignore", invalid="ignore"):
        error = np.sqrt(np.mean((y - target) ** 2, axis=1))
    return np.where(np.isfinite(error) & ~unstable, error, UNSTABLE_FIT)


def pi_step_fit(plant: PlantModel, controller, kp: float, ki: float, *,
                horizon_s: float = DEFAULT_HORIZON_S, dt_s: float = DEFAULT_DT_S) -> float:
    """The reduction's measure for any PI: RMS of its step response minus the controller's."""
    n_steps = int(round(horizon_s / dt_s))
    target = controller_step_response(plant, controller, dt_s, n_steps)
    return float(step_fit_error(plant, kp, ki, target, dt_s)[0])


#: Nelder–Mead's stop of :func:`_refine`: the simplex within this relative step of each gain,
#: and its fits within this much of each other (the fit, about 0.01, to 1e-13 of itself; the
#: gains then agree to about 1e-8 from any seed, below design.json's six digits)
REFINE_RELATIVE_STEP = 1e-9
REFINE_FIT_TOLERANCE = 1e-15


def _refine(fit_of, start, bounds) -> tuple[float, float]:
    """The local optimum of ``fit_of((kp, ki))`` from ``start`` within ``bounds`` (the search
    box), by Nelder–Mead on the gains relative to the start (both gains then move on one scale,
    whatever their units).  A gain at exactly 0 has no scale: the start is returned."""
    from scipy.optimize import minimize

    start = np.asarray(start, float)
    if np.any(start == 0.0):
        return float(start[0]), float(start[1])
    scaled_bounds = [tuple(sorted((low / x, high / x))) for (low, high), x in zip(bounds, start)]
    result = minimize(lambda scale: fit_of(start * scale), np.ones(2), method="Nelder-Mead",
                      bounds=scaled_bounds,
                      options={"xatol": REFINE_RELATIVE_STEP, "fatol": REFINE_FIT_TOLERANCE,
                               "initial_simplex": [[1.0, 1.0], [1.001, 1.0], [1.0, 1.001]],
                               "maxiter": 2000})
    kp, ki = np.clip(start * result.x, [b[0] for b in bounds], [b[1] for b in bounds])
    return float(kp), float(ki)


@dataclass(frozen=True)
class PIReduction:
    """A reduced PI and its fit: ``fit_rms_rel`` is the RMS step difference / step height."""

    kp: float
    ki: float
    fit_rms_rel: float
    horizon_s: float
    dt_s: float
    seed: int
    kp_bounds: tuple[float, float] = DEFAULT_KP_BOUNDS
    ki_bounds: tuple[float, float] = DEFAULT_KI_BOUNDS

    def gains_on_bounds(self) -> list[tuple[str, float, tuple[float, float]]]:
        """``(name, value, bounds)`` of each gain the search left on an edge of its box (within
        1e-6 of the box's width): the fit's optimum may then lie beyond it, and the PI is the
        box's best, not the fit's (a stage whose gain is far from what the box was made for)."""
        gains = (("kp", self.kp, self.kp_bounds), ("ki", self.ki, self.ki_bounds))
        return [(name, value, (low, high)) for name, value, (low, high) in gains
                if min(value - low, high - value) <= EDGE_FRACTION * (high - low)]


def reduce_to_pi(
    plant: PlantModel,
    controller,
    *,
    seed: int = 0,
    horizon_s: float = DEFAULT_HORIZON_S,
    dt_s: float = DEFAULT_DT_S,
    kp_bounds: tuple[float, float] = DEFAULT_KP_BOUNDS,
    ki_bounds: tuple[float, float] = DEFAULT_KI_BOUNDS,
    maxiter: int = 60,
) -> PIReduction:
    """Fit ``kp, ki`` so the PI's closed-loop step on ``plant`` matches the controller's.

    Parameters
    ----------
    plant : PlantModel
        G0.
    controller : LTI model
        K (negative feedback), e.g. ``design_loop_shaping(...).controller``.
    seed : int
        Seed of the differential-evolution population.
    horizon_s, dt_s : float
        Horizon and sampling of the compared step responses, s.
    kp_bounds, ki_bounds : (float, float)
        Search box (V/um, V/(um s)).
    maxiter : int
        Generations of differential evolution.
    """
    n_steps = int(round(horizon_s / dt_s))
    target = controller_step_response(plant, controller, dt_s, n_steps)

    def cost(params):
        params = np.atleast_2d(np.asarray(params, float).T).T
        return step_fit_error(plant, params[0], params[1], target, dt_s)

    result = differential_evolution(
        cost,
        bounds=[kp_bounds, ki_bounds],
        seed=np.random.default_rng(seed),
        vectorized=True,
        updating="deferred",
        popsize=12,
        maxiter=maxiter,
        tol=1e-8,
        polish=False,
    )
    kp, ki = _refine(lambda kp_ki: float(cost(kp_ki)[0]), result.x, [kp_bounds, ki_bounds])
    fit = float(step_fit_error(plant, kp, ki, target, dt_s)[0])
    return PIReduction(kp=kp, ki=ki, fit_rms_rel=fit, horizon_s=horizon_s, dt_s=dt_s, seed=seed,
                       kp_bounds=tuple(kp_bounds), ki_bounds=tuple(ki_bounds))
