"""Robust stability of the published PI bank on every plant of a plant file (docs/design.md).

Two facts per plant G and PI C (``C(s) = kp + ki/s``, negative feedback):

guarantee (Vinnicombe)
    C stabilises every plant G with ``nu-gap(G0, G) < b(G0, C)`` (and then
    ``arcsin b(G, C) >= arcsin b(G0, C) - arcsin nu-gap(G0, G)``).  The condition is sufficient,
    not necessary: a plant outside it may still be stabilised.
poles
    Whether C does stabilise G, from the closed loop's poles: the continuous loop
    ``G C / (1 + G C)``, and the sampled loop at T as the master runs it with direct coupling
    (the plant's ZOH equivalent ``G_d(z)``, y(k) read before v(k) is computed, the discrete PI
    ``C_d(z) = kp + ki T / (z - 1)``; see :mod:`cosim.design.precompensator`).

``b(G, C)`` itself (0 when the continuous loop is unstable) is reported beside them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cosim.plant.data import PlantModel

__all__ = [
    "LoopCheck", "PlantRobustness", "check_bank", "compensated_closed_loop_poles",
    "continuous_closed_loop_poles", "pi_tf", "sampled_closed_loop_poles",
]


@dataclass(frozen=True)
class LoopCheck:
    """One PI on one plant."""

    nugap_to_nominal: float
    """nu-gap(G0, G)."""
    margin_nominal: float
    """b(G0, C): the guarantee covers plants with nu-gap(G0, G) below it."""
    margin: float
    """b(G, C), 0 when the continuous loop is unstable."""
    max_real_pole_rad_s: float
    """Largest real part of the continuous closed loop's poles, rad/s (< 0: stable)."""
    max_pole_radius_sampled: float
    """Largest modulus of the sampled closed loop's poles at T (< 1: stable)."""

    @property
    def covered(self) -> bool:
        """True when the nu-gap guarantee holds: nu-gap(G0, G) < b(G0, C)."""
        return self.nugap_to_nominal < self.margin_nominal

    @property
    def stable_continuous(self) -> bool:
        return self.max_real_pole_rad_s < 0.0

    @property
    def stable_sampled(self) -> bool:
        return self.max_pole_radius_sampled < 1.0

    @property
    def stable(self) -> bool:
        """Stable both as a continuous loop and as the sampled loop at T."""
        return self.stable_continuous and self.stable_sampled


@dataclass(frozen=True)
class PlantRobustness:
    """The bank on one plant: ``loops`` maps a character (f, m, s) to its :class:`LoopCheck`."""

    name: str
    is_nominal: bool
    nugap_to_nominal: float
    loops: dict

    def unstable(self) -> list[str]:
        """The characters whose PI does not stabilise this plant."""
        return [c for c, loop in self.loops.items() if not loop.stable]

    def uncovered(self) -> list[str]:
        """The characters whose guarantee does not cover this plant."""
        return [c for c, loop in self.loops.items() if not loop.covered]


def pi_tf(kp: float, ki: float):
    """``C(s) = kp + ki / s`` as a ``control.TransferFunction``."""
    import control

    return control.tf([kp, ki], [1.0, 0.0])


def continuous_closed_loop_poles(plant: PlantModel, kp: float, ki: float) -> np.ndarray:
    """Poles of ``G C / (1 + G C)`` (rad/s): the roots of ``s A(s) + B(s) (kp s + ki)``."""
    import control

    return np.asarray(control.feedback(plant.tf() * pi_tf(kp, ki), 1).poles())


def sampled_closed_loop_poles(plant: PlantModel, kp: float, ki: float,
                              sample_time_s: float, delay_samples: int = 0) -> np.ndarray:
    """Poles (z) of ``G_d C_d / (1 + G_d C_d)``: ZOH plant at T, ``C_d = kp + ki T / (z - 1)``;
    ``delay_samples`` more samples of loop delay ``z^-d`` (1: a master that applies v a step
    late, ``coupling = "delayed"`` without compensation)."""
    import control

    g_d = control.c2d(plant.tf(), sample_time_s, method="zoh")
    c_d = control.tf([kp, ki * sample_time_s - kp], [1.0, -1.0], sample_time_s)
    delay = control.tf([1.0], [1.0] + [0.0] * int(delay_samples), sample_time_s)
    return np.asarray(control.feedback(delay * g_d * c_d, 1).poles())


def compensated_closed_loop_poles(plant: PlantModel, model: PlantModel, kp: float, ki: float,
                                  sample_time_s: float) -> np.ndarray:
    """Poles (z) of the delayed loop with delay compensation (:mod:`cosim.loop.compensation`)
    predicting with ``model``: the direct loop's when ``model`` is ``plant``, another loop when
    it is not (the one-step prediction error of the mismatch enters through kp).

    State ``(y(k), y(k-1), u(k), u(k-1), M(k-1), I(k))``: u(k) the voltage applied over
    [t_k, t_k+1], ``M(k) = -a1d y(k) - a2d y(k-1) + b1d u(k) + b2d u(k-1)`` the model's
    prediction of y(k+1), ``I`` the PI's integral (``I(k+1) = I(k) - ki T y(k)``) and
    ``u(k+1) = -kp (M(k) + y(k) - M(k-1)) + I(k+1)``.
    """
    from cosim.loop.supervisor import discrete_arx

    a1, a2, b1, b2 = discrete_arx(plant, sample_time_s)
    m1, m2, n1, n2 = discrete_arx(model, sample_time_s)
    kit = ki * sample_time_s
    predicted = np.array([-m1, -m2, n1, n2, 0.0, 0.0])
    integral = np.array([-kit, 0.0, 0.0, 0.0, 0.0, 1.0])
    a = np.zeros((6, 6))
    a[0] = [-a1, -a2, b1, b2, 0.0, 0.0]
    a[1, 0] = 1.0
    a[2] = -kp * (predicted + np.array([1.0, 0.0, 0.0, 0.0, -1.0, 0.0])) + integral
    a[3, 2] = 1.0
    a[4] = predicted
    a[5] = integral
    return np.linalg.eigvals(a)


def _loop_check(plant: PlantModel, nugap_to_nominal: float, margin_nominal: float, pi,
                sample_time_s: float) -> LoopCheck:
    from cosim.design.hinf import stability_margin

    return LoopCheck(
        nugap_to_nominal=nugap_to_nominal,
        margin_nominal=margin_nominal,
        margin=stability_margin(plant.tf(), pi_tf(pi.kp, pi.ki)),
        max_real_pole_rad_s=float(np.max(continuous_closed_loop_poles(plant, pi.kp, pi.ki).real)),
        max_pole_radius_sampled=float(np.max(np.abs(
            sampled_closed_loop_poles(plant, pi.kp, pi.ki, sample_time_s)))),
    )


def check_bank(plants, nugap_to_nominal, bank: dict, margins_nominal: dict,
               sample_time_s: float) -> tuple[PlantRobustness, ...]:
    """The bank on the nominal and on each identified plant, in the file's order.

    Parameters
    ----------
    plants : cosim.plant.data.PlantSet
    nugap_to_nominal : sequence of float
        nu-gap(G0, G_i) of each identified plant.
    bank : dict
        ``{character: PI}`` with ``kp``, ``ki`` (the published PIs: the bank that runs).
    margins_nominal : dict
        ``{character: b(G0, C)}``.
    sample_time_s : float
        T of the sampled loop, s.
    """
    rows = [(plants.nominal, True, 0.0)] + [
        (g, False, float(gap)) for g, gap in zip(plants.identified, nugap_to_nominal)]
    return tuple(
        PlantRobustness(
            name=plant.name, is_nominal=is_nominal, nugap_to_nominal=gap,
            loops={c: _loop_check(plant, gap, margins_nominal[c], pi, sample_time_s)
                   for c, pi in bank.items()},
        )
        for plant, is_nominal, gap in rows
    )
