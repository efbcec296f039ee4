"""The bank's robust stability on each plant (cosim/design/robustness.py), each figure checked
against an independent computation."""

import math

import numpy as np
import pytest
import scipy.linalg

from cosim.design.robustness import (check_bank, continuous_closed_loop_poles,
                                     sampled_closed_loop_poles)
from cosim.plant.data import PlantModel, PlantSet

G0 = PlantModel("N0", 193.6, 4.16e5, 521.3, 4.5e4)
FAR = PlantModel("A1", 19.0, 4.15e4, 5.0, 4.5e4)
T = 1e-3


def test_continuous_poles_are_the_roots_of_the_characteristic_cubic():
    kp, ki = 0.0715, 24.2909
    cubic = [1.0, FAR.a1 + FAR.b1 * kp, FAR.a0 + FAR.b1 * ki + FAR.b0 * kp, FAR.b0 * ki]
    np.testing.assert_allclose(np.sort_complex(continuous_closed_loop_poles(FAR, kp, ki)),
                               np.sort_complex(np.roots(cubic)), rtol=1e-9)
    assert max(continuous_closed_loop_poles(FAR, kp, ki).real) == pytest.approx(7.1652, abs=1e-4)


def _sampled_loop_matrix(plant, kp, ki, t_s):
    """The sampled loop as a state recursion: x(k+1) = Phi x + Gamma v, y = C x,
    I(k+1) = I + ki T e, v = kp e + I, e = -y (r = 0)."""
    aug = np.array([[-plant.a1, 1.0, plant.b1], [-plant.a0, 0.0, plant.b0], [0, 0, 0]]) * t_s
    trans = scipy.linalg.expm(aug)
    phi, gamma = trans[:2, :2], trans[:2, 2:]
    c = np.array([[1.0, 0.0]])
    top = np.hstack([phi - gamma @ (kp * c), gamma])
    bottom = np.hstack([-ki * t_s * c, [[1.0]]])
    return np.vstack([top, bottom])


@pytest.mark.parametrize("plant", [G0, FAR])
@pytest.mark.parametrize("kp, ki", [(0.0715, 24.2909), (0.0232, 2.9655)])
def test_sampled_poles_are_those_of_the_loop_as_the_master_runs_it(plant, kp, ki):
    expected = np.linalg.eigvals(_sampled_loop_matrix(plant, kp, ki, T))
    got = sampled_closed_loop_poles(plant, kp, ki, T)
    assert max(abs(got)) == pytest.approx(max(abs(expected)), rel=1e-9)
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(expected), atol=1e-9)


def test_check_bank_rows_and_verdicts():
    from types import SimpleNamespace

    from cosim.design.hinf import stability_margin
    from cosim.design.robustness import pi_tf

    bank = {"f": SimpleNamespace(kp=0.0715, ki=24.2909), "s": SimpleNamespace(kp=0.0232,
                                                                              ki=2.9655)}
    margins = {c: stability_margin(G0, pi_tf(p.kp, p.ki)) for c, p in bank.items()}
    plants = PlantSet(identified=(FAR,), nominal=G0, source=None)
    rows = check_bank(plants, [0.749583], bank, margins, T)
    assert [(r.name, r.is_nominal) for r in rows] == [("N0", True), ("A1", False)]
    nominal, far = rows
    assert nominal.unstable() == [] and nominal.uncovered() == []
    assert nominal.loops["f"].margin == pytest.approx(margins["f"], rel=1e-12)
    assert far.unstable() == ["f"] and far.uncovered() == ["f", "s"]
    assert far.loops["f"].margin == 0.0 and not far.loops["f"].stable_sampled
    assert far.loops["s"].stable and 0 < far.loops["s"].margin < margins["s"]
    # the guarantee is a strict inequality
    edge = check_bank(plants, [margins["s"]], bank, margins, T)[1]
    assert not edge.loops["s"].covered
    assert math.isclose(edge.loops["s"].margin_nominal, margins["s"])


def test_a_sample_of_delay_adds_a_pole_and_can_destabilise_a_stable_pi():
    """``delay_samples = 1`` is the loop z^-1 G_d C_d: one pole more, and a PI stable on the
    direct loop (kp = 2 V/um on the nominal: radius below 1) is unstable delayed, as a
    recursion of the delayed loop itself says (its output grows)."""
    import control

    from cosim.design.robustness import sampled_closed_loop_poles
    from cosim.plant.data import PlantModel

    g = PlantModel(name="N0", b1=193.6, b0=4.16e5, a1=521.3, a0=4.5e4)
    direct = sampled_closed_loop_poles(g, 2.0, 27.16, 1e-3)
    delayed = sampled_closed_loop_poles(g, 2.0, 27.16, 1e-3, delay_samples=1)
    assert len(delayed) == len(direct) + 1
    assert max(abs(direct)) < 1.0 < max(abs(delayed))
    loop = control.feedback(control.tf([1.0], [1.0, 0.0], 1e-3)
                            * control.c2d(g.tf(), 1e-3, method="zoh")
                            * control.tf([2.0, 27.16e-3 - 2.0], [1.0, -1.0], 1e-3), 1)
    _, y = control.step_response(loop, T=np.arange(400) * 1e-3)
    assert np.max(np.abs(y[-50:])) > 10.0
