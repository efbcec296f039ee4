"""H-infinity norm and the robust stability margin b(G, K).

:func:`hinf_norm` uses the Hamiltonian method of Bruinsma and Steinbuch (1990): sigma_max(G(jw))
has the level gamma at w exactly when ``j w`` is an eigenvalue of the Hamiltonian ``H(gamma)``
(Boyd, Balakrishnan and Kabamba 1989); starting from a lower bound the level is raised to the
largest singular value at the midpoints of the frequency intervals where it is exceeded, which
converges quadratically.  :func:`hinf_norm_grid` is the independent dense-grid estimate the
tests compare with.

:func:`stability_margin` is Vinnicombe's / Glover-McFarlane's generalised stability margin

    b(G, K) = || [K; I] (I + G K)^-1 [I  G] ||_inf^-1      (negative feedback, u = -K y)

the convention of python-control and of the study's loop shaping.  The textbook formula is
written for positive feedback, ``[K; I] (I - G K)^-1 [I G]`` with ``u = K y``; the two agree
under ``K -> -K`` (flipping the sign of a block row leaves the norm unchanged), and
``feedback="positive"`` selects the latter.  b is 0 when the loop is not internally stable.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "HINF_RTOL", "NEAR_AXIS_RTOL", "four_block_closed_loop", "hinf_norm", "hinf_norm_grid",
    "stability_margin",
]

#: Relative accuracy of :func:`hinf_norm` (the returned value is a lower bound within it, as far
#: as the Hamiltonian's eigenvalues are accurate: see :func:`hinf_norm`).
HINF_RTOL = 1e-10


def _matrices(system):
    """``(A, B, C, D)`` as 2-D float arrays of a continuous LTI model (ss, tf or PlantModel)."""
    import control

    from cosim.plant.data import PlantModel

    if isinstance(system, PlantModel):
        system = system.tf()
    if isinstance(system, control.TransferFunction):
        system = control.tf2ss(system)
    if not isinstance(system, control.StateSpace):
        raise TypeError(f"expected an LTI model, got {type(system).__name__}")
    if not system.isctime():
        raise ValueError("only continuous-time models are supported")
    return tuple(np.atleast_2d(np.asarray(x, float)) for x in (system.A, system.B, system.C, system.D))


def _sigma_max(a, b, c, d, omega_rad_s: float) -> float:
    """Largest singular value of ``C (j w I - A)^-1 B + D``."""
    n = a.shape[0]
    if n == 0:
        return float(np.linalg.norm(d, 2))
    response = c @ np.linalg.solve(1j * omega_rad_s * np.eye(n) - a, b) + d
    return float(np.linalg.norm(response, 2))


def _sigma_max_many(a, b, c, d, omega_rad_s: np.ndarray) -> np.ndarray:
    """:func:`_sigma_max` on many frequencies at once (batched solves and SVDs)."""
    n = a.shape[0]
    if n == 0:
        return np.full(omega_rad_s.shape, float(np.linalg.norm(d, 2)))
    shifted = 1j * omega_rad_s[:, None, None] * np.eye(n) - a
    response = c @ np.linalg.solve(shifted, np.broadcast_to(b, (omega_rad_s.size, *b.shape))) + d
    return np.linalg.svd(response, compute_uv=False)[:, 0]


#: Relative distance from the imaginary axis (|Re l| / |l|) within which an eigenvalue of the
#: Hamiltonian is still tried as a crossing when none lies within the strict tolerance: in a
#: stiff loop (a controller pole at -7e4 rad/s beside a peak near 100 rad/s) the two crossings
#: around a peak nearly coalesce as gamma nears it, and a near-double eigenvalue leaves the
#: axis by ~sqrt(eps) of the matrix's scale.  sigma is evaluated exactly at the candidates, so a
#: false one costs an evaluation and the result stays a lower bound.
NEAR_AXIS_RTOL = 1e-2


def _imaginary_eigenvalues(a, b, c, d, gamma: float, near: bool = False) -> np.ndarray:
    """Positive frequencies w where sigma_i(G(jw)) = gamma (imaginary eigenvalues of H(gamma));
    ``near``: those within :data:`NEAR_AXIS_RTOL` of the axis, each relative to its own
    magnitude (the fallback of :func:`hinf_norm`)."""
    m = b.shape[1]
    r = gamma**2 * np.eye(m) - d.T @ d
    r_inv = np.linalg.inv(r)
    a_h = a + b @ r_inv @ d.T @ c
    hamiltonian = np.block(
        [
            [a_h, b @ r_inv @ b.T],
            [-c.T @ (np.eye(c.shape[0]) + d @ r_inv @ d.T) @ c, -a_h.T],
        ]
    )
    eigenvalues = np.linalg.eigvals(hamiltonian)
    if near:
        on_axis = np.abs(eigenvalues.real) <= NEAR_AXIS_RTOL * np.abs(eigenvalues)
    else:
        scale = max(1.0, float(np.max(np.abs(eigenvalues)))) if eigenvalues.size else 1.0
        on_axis = np.abs(eigenvalues.real) <= 1e-7 * scale
    omegas = np.abs(eigenvalues[on_axis].imag)
    return np.unique(np.round(omegas[omegas >= 0], 12))


def hinf_norm(system, rtol: float = HINF_RTOL) -> float:
    """H-infinity norm ``sup_w sigma_max(G(jw))`` of a continuous LTI model.

    Parameters
    ----------
    system : control.StateSpace, control.TransferFunction or PlantModel
        SISO or MIMO, continuous time.
    rtol : float
        Relative accuracy; the result is a lower bound ``gamma`` (a value of sigma_max at some
        frequency) with ``||G|| <= (1 + 2 rtol) gamma`` as far as the Hamiltonian's eigenvalues
        are accurate: on stiff, lightly damped systems they are not, and the result can be low
        by up to ~1e-6 relative (never high).

    Returns
    -------
    float
        The norm (``inf`` when A has an eigenvalue in the closed right half plane).
    """
    a, b, c, d = _matrices(system)
    n = a.shape[0]
    if n and np.max(np.linalg.eigvals(a).real) >= 0:
        return float("inf")
    if n == 0:
        return float(np.linalg.norm(d, 2))
    poles = np.linalg.eigvals(a)
    candidates = [0.0] + [abs(p) for p in poles] + [abs(p.imag) for p in poles]
    gamma_low = max([float(np.linalg.norm(d, 2))] + [_sigma_max(a, b, c, d, w) for w in candidates])
    if gamma_low == 0.0:
        return 0.0
    for _ in range(100):
        gamma = (1.0 + 2.0 * rtol) * gamma_low
        best = _best_at_crossings(a, b, c, d, gamma, near=False)
        if not best > gamma_low * (1.0 + rtol):
            # nothing higher between the crossings on the axis (or none there): try those that
            # ill-conditioning moved off it before concluding (one lightly damped mode elsewhere
            # keeps the strict set from being empty)
            best = _best_at_crossings(a, b, c, d, gamma, near=True)
        if not best > gamma_low * (1.0 + rtol):
            return gamma_low  # converged to within the eigenvalue tolerance
        gamma_low = best
    return gamma_low


def _best_at_crossings(a, b, c, d, gamma: float, near: bool) -> float:
    """The largest sigma_max at the midpoints between the level-``gamma`` crossings (at the one
    crossing when there is one; -inf when there is none)."""
    omegas = _imaginary_eigenvalues(a, b, c, d, gamma, near=near)
    if omegas.size == 0:
        return -np.inf
    midpoints = omegas if omegas.size == 1 else (omegas[:-1] + omegas[1:]) / 2.0
    return max(_sigma_max(a, b, c, d, w) for w in midpoints)


def hinf_norm_grid(system, omega_rad_s=None, refine: bool = True) -> float:
    """Dense-grid estimate of the H-infinity norm, refined by golden-section search.

    Parameters
    ----------
    system : LTI model
        Stable, continuous time.
    omega_rad_s : array_like, optional
        The grid, rad/s; default 20,001 log-spaced points over 1e-4..1e7.
    refine : bool
        Refine the largest grid maxima by bounded search in log10(omega) to 1e-12.
    """
    from scipy.optimize import minimize_scalar

    a, b, c, d = _matrices(system)
    omega = np.logspace(-4, 7, 20001) if omega_rad_s is None else np.asarray(omega_rad_s, float)
    values = _sigma_max_many(a, b, c, d, omega)
    best = max(float(np.max(values)), _sigma_max(a, b, c, d, 0.0), float(np.linalg.norm(d, 2)))
    if refine:
        for i in np.argsort(values)[-3:]:
            lo, hi = omega[max(i - 1, 0)], omega[min(i + 1, omega.size - 1)]
            result = minimize_scalar(
                lambda x: -_sigma_max(a, b, c, d, 10.0**x),
                bounds=(np.log10(lo), np.log10(hi)),
                method="bounded",
                options={"xatol": 1e-12},
            )
            best = max(best, -float(result.fun))
    return best


def four_block_closed_loop(plant, controller, feedback: str = "negative"):
    """State-space ``(A, B, C, D)`` of ``[K; I] (I + G K)^-1 [I  G]`` (negative feedback).

    The loop: ``y = G (w2 + u)``, ``z = w1 + y``, ``u = -K z``; outputs ``(K z, z)``, inputs
    ``(w1, w2)``.  Each state of G and K appears once, so A's eigenvalues are the closed-loop
    poles.  With ``feedback="positive"`` (u = K z) the outputs are ``(K z, z)`` as well: the
    realisation is then ``[K; I] (I - G K)^-1 [I  G]``.
    """
    ag, bg, cg, dg = _matrices(plant)
    ak, bk, ck, dk = _matrices(controller)
    if feedback == "positive":
        ck, dk = -ck, -dk
    elif feedback != "negative":
        raise ValueError(f"feedback must be 'negative' or 'positive', got {feedback!r}")
    p, m = dg.shape
    if dk.shape != (m, p):
        raise ValueError(f"controller must be {m}x{p} for a {p}x{m} plant, got {dk.shape}")
    ng, nk = ag.shape[0], ak.shape[0]
    e = np.linalg.inv(np.eye(p) + dg @ dk)
    z_x = e @ np.hstack([cg, -dg @ ck])
    z_w = e @ np.hstack([np.eye(p), dg])
    u_x = np.hstack([np.zeros((m, ng)), -ck]) - dk @ z_x
    u_w = -dk @ z_w
    bg_full = np.vstack([bg, np.zeros((nk, m))])
    bk_full = np.vstack([np.zeros((ng, p)), bk])
    a_cl = np.block([[ag, np.zeros((ng, nk))], [np.zeros((nk, ng)), ak]]) + bg_full @ u_x + bk_full @ z_x
    b_cl = bg_full @ (u_w + np.hstack([np.zeros((m, p)), np.eye(m)])) + bk_full @ z_w
    c_cl = np.vstack([-u_x, z_x])
    d_cl = np.vstack([-u_w, z_w])
    if feedback == "positive":
        c_cl[:m], d_cl[:m] = -c_cl[:m], -d_cl[:m]
    return a_cl, b_cl, c_cl, d_cl


def stability_margin(plant, controller, feedback: str = "negative") -> float:
    """Generalised stability margin ``b(G, K)`` in [0, 1] (0 if the loop is unstable).

    Parameters
    ----------
    plant, controller : LTI models
        G (p x m) and K (m x p), SISO or MIMO, continuous time.
    feedback : {"negative", "positive"}
        ``"negative"``: u = -K y (python-control and the study); ``"positive"``: u = K y, the
        convention in which the formula ``[K; I](I - GK)^-1 [I G]`` is usually printed.
    """
    import control

    a, b, c, d = four_block_closed_loop(plant, controller, feedback)
    if a.size and np.max(np.linalg.eigvals(a).real) >= -1e-12:
        return 0.0
    norm = hinf_norm(control.ss(a, b, c, d))
    return float(1.0 / norm)
