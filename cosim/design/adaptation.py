"""Real-time controller modification (docs/method.md §6): keep the loop ``G_est C_est = G0 C``.

For a PI ``C(s) = kp + ki/s`` designed on the nominal G0 and a new model G_est,

    C_est(s) = C(s) G0(s) / G_est(s)                       (fourth order, biproper)

has an integrator (the PI's) and three stable poles (G0's poles and G_est's zero).  The full
method (:func:`adapt_controller`) splits off the integrator, ``C_est = r0 / s + C_st(s)``,
computes the Hankel singular values of the stable part ``C_st`` from its Gramians, reduces it by
balanced truncation to zero states -- leaving a PI with ``ki_est = r0`` and ``kp_est`` the
reduced stable part -- discretises the PI by zero-order hold at T, and reports the
frequency-response error of the PI against the full C_est over 0.1-1000 rad/s.

Two reductions of the stable part to zero states are offered (both balanced, both keep the
integrator): ``"truncate"`` (default) keeps its direct feedthrough, ``kp_est = C_st(inf) =
kp b1_0 / b1_est``; ``"matchdc"`` (singular perturbation) keeps its static gain,
``kp_est = C_st(0)``.  Measured on the published PIs with G_est = G1, G2, G7 (largest relative
error over the band): truncate 0.5-2.2 %, matchdc 0.4-4.6 %; truncation is the default because
it is never far off and the integrator already fixes the low-frequency behaviour.

:func:`adapt_pi` is the same reduction in closed form (no python-control, a few microseconds)
for the master, which calls it at every model update.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from cosim.plant.data import PlantModel

__all__ = [
    "AdaptedController", "ERROR_BAND_RAD_S", "REDUCTION_METHODS", "adapt_controller",
    "adapt_pi", "adapted_controller_tf", "balanced_reduction", "frequency_response_error",
    "hankel_singular_values", "split_integrator",
]

REDUCTION_METHODS = ("truncate", "matchdc")
#: The band of the frequency-response error figure, rad/s.
ERROR_BAND_RAD_S = (0.1, 1000.0)


def _check_estimate(estimate: PlantModel) -> None:
    if estimate.b1 == 0 or estimate.b0 == 0:
        raise ValueError(f"{estimate.name}: C G0 / G_est needs a finite nonzero zero (b1, b0 != 0)")
    if -estimate.b0 / estimate.b1 >= 0:
        raise ValueError(
            f"{estimate.name}: zero {-estimate.b0 / estimate.b1:g} rad/s is not in the left half "
            "plane, so C G0 / G_est would be unstable"
        )


def adapt_pi(
    kp: float, ki: float, nominal: PlantModel, estimate: PlantModel, method: str = "truncate"
) -> tuple[float, float]:
    """PI gains adapted to ``estimate``: the reduction of ``C G0 / G_est`` in closed form.

    Parameters
    ----------
    kp, ki : float
        The PI designed on ``nominal`` (V/um, V/(um s)).
    nominal, estimate : PlantModel
        G0 and G_est.  G_est must be minimum phase (a left-half-plane zero).
    method : {"truncate", "matchdc"}
        How the stable part is reduced to zero states (see the module docstring).

    Returns
    -------
    (kp_est, ki_est) : tuple of float
        ``ki_est = ki G0(0) / G_est(0)`` (residue of the integrator); ``kp_est`` the reduced
        stable part: ``kp b1_0 / b1_est`` (truncate) or its static gain (matchdc).
    """
    _check_estimate(estimate)
    dc_ratio = (nominal.b0 / nominal.a0) / (estimate.b0 / estimate.a0)
    ki_est = ki * dc_ratio
    if method == "truncate":
        return kp * nominal.b1 / estimate.b1, ki_est
    if method == "matchdc":
        # d/ds [s C_est(s)] at 0 = kp R(0) + ki R'(0), R = G0 / G_est, R'/R = sum of log-derivatives
        log_slope = (
            nominal.b1 / nominal.b0 + estimate.a1 / estimate.a0
            - nominal.a1 / nominal.a0 - estimate.b1 / estimate.b0
        )
        return kp * dc_ratio + ki * dc_ratio * log_slope, ki_est
    raise ValueError(f"unknown reduction method {method!r}; expected one of {REDUCTION_METHODS}")


def adapted_controller_tf(kp: float, ki: float, nominal: PlantModel, estimate: PlantModel):
    """``C_est = (kp + ki/s) G0 / G_est`` as a fourth-order ``control.TransferFunction``."""
    import control

    _check_estimate(estimate)
    num = np.polymul(np.polymul([kp, ki], nominal.num), estimate.den)
    den = np.polymul(np.polymul([1.0, 0.0], nominal.den), estimate.num)
    return control.tf(num, den)


def split_integrator(num, den) -> tuple[float, np.ndarray, np.ndarray]:
    """Split ``N(s) / (s M(s))`` into ``r0 / s + Q(s) / M(s)``.

    Parameters
    ----------
    num, den : array_like
        Polynomials (highest power first) with ``den(0) == 0`` exactly (one integrator).

    Returns
    -------
    (r0, q, m) : residue at s = 0, numerator and denominator of the remainder.
    """
    num, den = np.asarray(num, float), np.asarray(den, float)
    if den[-1] != 0.0:
        raise ValueError("expected an integrator: the denominator's constant term must be 0")
    m = den[:-1]
    r0 = float(np.polyval(num, 0.0) / np.polyval(m, 0.0))
    remainder = np.polysub(num, r0 * np.polymul([1.0], m))
    q, _ = np.polydiv(remainder, [1.0, 0.0])  # remainder(0) = num(0) - r0 m(0): rounding only
    return r0, q, m


def hankel_singular_values(a, b, c) -> np.ndarray:
    """Hankel singular values of a stable ``(A, B, C)``, largest first.

    ``sigma_i = sqrt(eig(Wc Wo))`` with the Gramians ``A Wc + Wc A' + B B' = 0`` and
    ``A' Wo + Wo A + C' C = 0`` (scipy.linalg.solve_continuous_lyapunov).
    """
    a, b, c = (np.atleast_2d(np.asarray(x, float)) for x in (a, b, c))
    if a.size == 0:
        return np.zeros(0)
    if np.max(np.linalg.eigvals(a).real) >= 0:
        raise ValueError("Hankel singular values need a stable system")
    wc = scipy.linalg.solve_continuous_lyapunov(a, -b @ b.T)
    wo = scipy.linalg.solve_continuous_lyapunov(a.T, -c.T @ c)
    values = np.sqrt(np.abs(np.linalg.eigvals(wc @ wo)))
    return np.sort(values)[::-1]


def _gramian_factor(gramian: np.ndarray) -> np.ndarray:
    """A square factor L with ``L L' = W`` of a symmetric positive semi-definite Gramian."""
    values, vectors = np.linalg.eigh((gramian + gramian.T) / 2)
    return vectors * np.sqrt(np.clip(values, 0.0, None))


def balanced_reduction(a, b, c, d, order: int, method: str = "truncate"):
    """Balanced truncation (or singular perturbation) of a stable ``(A, B, C, D)`` to ``order``.

    Square-root method: ``Wc = Lc Lc'``, ``Wo = Lo Lo'``, ``U S V' = Lo' Lc``; the kept balanced
    states are ``x_r = S1^-1/2 U1' Lo' x`` with ``x = Lc V1 S1^-1/2 x_r`` (only the kept, largest
    singular values are inverted, so non-minimal realisations are fine for truncation).
    ``"matchdc"`` eliminates the discarded balanced states at steady state (same static gain);
    for ``order == 0`` that is ``D - C A^-1 B``; for ``order > 0`` the realisation must be
    minimal.

    Returns
    -------
    (ar, br, cr, dr, hsv) : reduced matrices and the Hankel singular values (largest first).
    """
    a, b, c, d = (np.atleast_2d(np.asarray(x, float)) for x in (a, b, c, d))
    if method not in REDUCTION_METHODS:
        raise ValueError(f"unknown reduction method {method!r}; expected one of {REDUCTION_METHODS}")
    wc = scipy.linalg.solve_continuous_lyapunov(a, -b @ b.T)
    wo = scipy.linalg.solve_continuous_lyapunov(a.T, -c.T @ c)
    lc, lo = _gramian_factor(wc), _gramian_factor(wo)
    u, hsv, vt = np.linalg.svd(lo.T @ lc)
    k = order
    if method == "matchdc" and k == 0:
        return a[:0, :0], b[:0], c[:, :0], d - c @ np.linalg.solve(a, b), hsv
    if method == "truncate":
        scale = np.diag(hsv[:k] ** -0.5)
        t, t_inv = lc @ vt[:k].T @ scale, scale @ u[:, :k].T @ lo.T
        return t_inv @ a @ t, t_inv @ b, c @ t, d, hsv
    if hsv[-1] <= 1e-12 * hsv[0]:
        raise ValueError("matchdc to a nonzero order needs a minimal realisation")
    scale = np.diag(hsv**-0.5)
    t, t_inv = lc @ vt.T @ scale, scale @ u.T @ lo.T
    ab, bb, cb = t_inv @ a @ t, t_inv @ b, c @ t
    a11, a12, a21, a22 = ab[:k, :k], ab[:k, k:], ab[k:, :k], ab[k:, k:]
    a22_inv_a21, a22_inv_b2 = np.linalg.solve(a22, a21), np.linalg.solve(a22, bb[k:])
    return (
        a11 - a12 @ a22_inv_a21,
        bb[:k] - a12 @ a22_inv_b2,
        cb[:, :k] - cb[:, k:] @ a22_inv_a21,
        d - cb[:, k:] @ a22_inv_b2,
        hsv,
    )


@dataclass(frozen=True)
class AdaptedController:
    """The result of the full adaptation of one PI to an estimate.

    ``hankel_singular_values`` lists ``inf`` for the integrator first, then the stable part's.
    ``error_max_rel`` is ``max |C_pi(jw) - C_est(jw)| / |C_est(jw)|`` over the band,
    ``error_rms_rel`` the RMS of that ratio on a log-spaced grid of the band.
    """

    kp: float
    ki: float
    c_est: object
    hankel_singular_values: np.ndarray
    pi_discrete: object
    error_max_rel: float
    error_rms_rel: float


def frequency_response_error(c_full, kp: float, ki: float, band_rad_s=ERROR_BAND_RAD_S, points=2001):
    """Relative error of the PI ``kp + ki/s`` against ``c_full`` on a log grid of ``band_rad_s``.

    Returns ``(max, rms)`` of ``|C_pi(jw) - C_full(jw)| / |C_full(jw)|``.
    """
    omega = np.logspace(np.log10(band_rad_s[0]), np.log10(band_rad_s[1]), points)
    s = 1j * omega
    num, den = np.asarray(c_full.num[0][0], float), np.asarray(c_full.den[0][0], float)
    full = np.polyval(num, s) / np.polyval(den, s)
    ratio = np.abs(kp + ki / s - full) / np.abs(full)
    return float(np.max(ratio)), float(np.sqrt(np.mean(ratio**2)))


def adapt_controller(
    kp: float,
    ki: float,
    nominal: PlantModel,
    estimate: PlantModel,
    sample_time_s: float,
    method: str = "truncate",
) -> AdaptedController:
    """The full method: C_est, Hankel singular values, balanced reduction to PI, ZOH at T.

    Parameters
    ----------
    kp, ki : float
        The PI designed on ``nominal``.
    nominal, estimate : PlantModel
        G0 and G_est (minimum phase).
    sample_time_s : float
        Loop sample time T, s, of the zero-order-hold discretisation.
    method : {"truncate", "matchdc"}
        Reduction of the stable part (see the module docstring).
    """
    import control

    c_est = adapted_controller_tf(kp, ki, nominal, estimate)
    r0, q, m = split_integrator(c_est.num[0][0], c_est.den[0][0])
    stable = control.tf2ss(control.tf(q, m))
    _, _, _, d_red, hsv = balanced_reduction(stable.A, stable.B, stable.C, stable.D, 0, method)
    kp_est, ki_est = float(d_red[0, 0]), r0
    pi_discrete = control.sample_system(control.tf([kp_est, ki_est], [1.0, 0.0]), sample_time_s, "zoh")
    error_max, error_rms = frequency_response_error(c_est, kp_est, ki_est)
    return AdaptedController(
        kp=kp_est,
        ki=ki_est,
        c_est=c_est,
        hankel_singular_values=np.concatenate([[np.inf], hsv]),
        pi_discrete=pi_discrete,
        error_max_rel=error_max,
        error_rms_rel=error_rms,
    )
