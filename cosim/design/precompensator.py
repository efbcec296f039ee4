"""Phase pre-compensator on the reference path (docs/method.md §7).

``Cpre(s) = k (s + b) / (s + a)`` with a fixed pole ``a`` (rad/s) is tuned so that at the
reference frequency w0 the pre-compensated closed loop has unit gain and zero phase.  Two
designs (``precompensator.design`` of a scenario):

continuous (the study's, Table 1 of ``cosim design``)
    ``Cpre(j w0) T(j w0) = 1`` with ``T = G C / (1 + G C)``, ``C(s) = kp + ki / s``;
sampled (the default of the loop)
    ``Cpre_d(e^{j w0 T}) T_d(e^{j w0 T}) = 1`` on the discrete closed loop exactly as the
    master runs it: the plant's ZOH equivalent ``G_d(z)`` (y(k) is read before v(k) is
    computed, so G_d carries the ZOH's one-sample delay), the discrete PI
    ``C_d(z) = kp + ki T / (z - 1)``, and for ``coupling = "delayed"`` without
    ``delay_compensation`` one more sample of delay ``z^-1`` on the plant input:
    ``T_d = z^-d G_d C_d / (1 + z^-d G_d C_d)``.  Cpre runs discretised by Tustin prewarped at w0 (:func:`cosim.loop.controllers.tustin_prewarped`), whose
    response at ``z0 = e^{j w0 T}`` equals ``Cpre(j w0)`` exactly, so the sampled design is the
    same closed form with ``T_d(z0)`` in place of ``T(j w0)``.  On the plant it is designed for,
    a fixed PI then tracks the sine with no steady-state error (to round-off).

With ``q = (j w0 + a) / T`` the equation reads ``k (j w0 + b) = q``, so the closed form is
``k = Im(q) / w0`` and ``b = Re(q) / k``.  The solution is exact and costs a few complex
multiplications, so it is re-solved whenever the model estimate changes.
"""

from __future__ import annotations

import cmath
import math

import numpy as np
import scipy.linalg

from cosim.plant.data import PlantModel

__all__ = [
    "DESIGNS", "closed_loop_at", "design_precompensator", "precompensator_tf",
    "sampled_closed_loop_at", "zoh_response_at",
]

DESIGNS = ("sampled", "continuous")
"""The pre-compensator designs: on the sampled loop (default) or the study's continuous one."""


def closed_loop_at(plant: PlantModel, kp: float, ki: float, omega_rad_s: float) -> complex:
    """``T(j w) = G C / (1 + G C)`` of the unity negative-feedback loop with ``C = kp + ki/s``.

    Parameters
    ----------
    plant : PlantModel
        ``(b1 s + b0) / (s^2 + a1 s + a0)``, V -> um.
    kp, ki : float
        PI gains, V/um and V/(um s).
    omega_rad_s : float
        Frequency, rad/s (> 0).
    """
    s = 1j * omega_rad_s
    loop = (plant.b1 * s + plant.b0) / (s * s + plant.a1 * s + plant.a0) * (kp + ki / s)
    return loop / (1.0 + loop)


def zoh_response_at(plant: PlantModel, z: complex, sample_time_s: float) -> complex:
    """``G_d(z) = C (z I - Phi)^-1 Gamma`` of the plant's zero-order-hold equivalent at T.

    ``[Phi Gamma; 0 1] = expm([A B; 0 0] T)`` of the observer-canonical realisation.
    """
    augmented = np.array([[-plant.a1, 1.0, plant.b1], [-plant.a0, 0.0, plant.b0],
                          [0.0, 0.0, 0.0]]) * sample_time_s
    transition = scipy.linalg.expm(augmented)
    phi, gamma = transition[:2, :2], transition[:2, 2]
    return complex(np.linalg.solve(z * np.eye(2) - phi, gamma.astype(complex))[0])


def sampled_closed_loop_at(plant: PlantModel, kp: float, ki: float, omega_rad_s: float,
                           sample_time_s: float, delay_samples: int = 0) -> complex:
    """``T_d(e^{j w T})`` of the discrete loop the master runs (see the module docstring).

    Parameters
    ----------
    plant : PlantModel
        The continuous plant, V -> um; discretised here by ZOH at T.
    kp, ki : float
        PI gains, V/um and V/(um s); ``C_d(z) = kp + ki T / (z - 1)``.
    omega_rad_s : float
        Frequency, rad/s (> 0).
    sample_time_s : float
        T, s.
    delay_samples : int
        Extra samples of delay on the plant input (1 for ``coupling = "delayed"`` without
        ``delay_compensation``).
    """
    z = cmath.exp(1j * omega_rad_s * sample_time_s)
    g_d = zoh_response_at(plant, z, sample_time_s) * z ** (-int(delay_samples))
    loop = g_d * (kp + ki * sample_time_s / (z - 1.0))
    return loop / (1.0 + loop)


def design_precompensator(
    plant: PlantModel, kp: float, ki: float, f_hz: float, pole_rad_s: float = 1e4, *,
    design: str = "continuous", sample_time_s: float | None = None, delay_samples: int = 0,
) -> tuple[float, float]:
    """Gain k and zero b of ``Cpre(s) = k (s + b)/(s + a)`` with ``Cpre T = 1`` at w0.

    Parameters
    ----------
    plant : PlantModel
        The plant model the loop is designed on (G0, or the current estimate).
    kp, ki : float
        The PI gains of the controller in the loop.
    f_hz : float
        Reference frequency, Hz (w0 = 2 pi f_hz).
    pole_rad_s : float
        The fixed pole a, rad/s (the study's 10,000).
    design : {"continuous", "sampled"}
        ``Cpre(j w0) T(j w0) = 1`` (the study's), or ``Cpre_d T_d = 1`` at ``e^{j w0 T}`` on the
        sampled loop (needs ``sample_time_s``; Cpre then runs Tustin-prewarped at w0).
    sample_time_s : float, optional
        T, s (sampled design only).
    delay_samples : int
        Extra input delay of the sampled loop, samples (1 for ``coupling = "delayed"`` without
        ``delay_compensation``).

    Returns
    -------
    (k, b) : tuple of float
        Gain (dimensionless) and zero (rad/s).

    Raises
    ------
    ValueError
        A non-positive frequency, or a closed loop in phase at w0 (then no real k, b exist).
    """
    if not f_hz > 0:
        raise ValueError(f"pre-compensator frequency must be > 0 Hz, got {f_hz!r}")
    omega_rad_s = 2.0 * math.pi * f_hz
    if design == "continuous":
        closed = closed_loop_at(plant, kp, ki, omega_rad_s)
    elif design == "sampled":
        if sample_time_s is None or not sample_time_s > 0:
            raise ValueError(f"the sampled design needs a sample time > 0 s, got {sample_time_s!r}")
        if not omega_rad_s * sample_time_s < math.pi:
            raise ValueError(f"pre-compensator frequency {f_hz:g} Hz is not below the Nyquist "
                             f"frequency {0.5 / sample_time_s:g} Hz")
        closed = sampled_closed_loop_at(plant, kp, ki, omega_rad_s, sample_time_s, delay_samples)
    else:
        raise ValueError(f"design must be one of {DESIGNS}, got {design!r}")
    q = (1j * omega_rad_s + pole_rad_s) / closed
    if q.imag == 0.0:
        raise ValueError(f"no pre-compensator with a real zero exists at {f_hz:g} Hz (k = 0)")
    k = q.imag / omega_rad_s
    return k, q.real / k


def precompensator_tf(k: float, b: float, pole_rad_s: float = 1e4):
    """The continuous pre-compensator ``k (s + b) / (s + a)`` as a ``control.TransferFunction``."""
    import control

    return control.tf([k, k * b], [1.0, pole_rad_s])
