"""H-infinity norm (Hamiltonian vs dense grid, closed forms) and b(G, K) vs a sensitivity sweep."""

import control
import numpy as np
import pytest

from cosim.design.inputs import load_design_inputs
from cosim.design.hinf import hinf_norm, hinf_norm_grid, stability_margin
from cosim.plant.data import load_plant_set


def test_closed_forms():
    assert hinf_norm(control.tf([1], [1, 4])) == pytest.approx(0.25, rel=1e-10)
    zeta = 0.05
    peak = 1 / (2 * zeta * np.sqrt(1 - zeta**2))
    assert hinf_norm(control.tf([1], [1, 2 * zeta, 1])) == pytest.approx(peak, rel=1e-9)
    assert hinf_norm(control.tf([1], [1, -1])) == float("inf")
    assert hinf_norm(control.ss([], [], [], [[3.0, 4.0]])) == pytest.approx(5.0)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_hamiltonian_agrees_with_dense_refined_grid_mimo(seed):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((6, 6))
    a = a - (np.max(np.linalg.eigvals(a).real) + 0.3) * np.eye(6)
    sys = control.ss(a, rng.standard_normal((6, 3)), rng.standard_normal((2, 6)), rng.standard_normal((2, 3)))
    assert hinf_norm(sys) == pytest.approx(hinf_norm_grid(sys), rel=1e-8)


def _sweep_margin(g, kp, ki):
    omega = np.logspace(-3, 7, 400_001)
    s = 1j * omega
    gj = (g.b1 * s + g.b0) / (s * s + g.a1 * s + g.a0)
    kj = kp + ki / s
    # SISO: the four-block matrix is rank one, sigma_max = sqrt((1+|G|^2)(1+|K|^2)) / |1 + G K|
    return float(np.min(np.abs(1 + gj * kj) / np.sqrt((1 + abs(gj) ** 2) * (1 + abs(kj) ** 2))))


@pytest.mark.parametrize("character", ["f", "m", "s"])
def test_margin_of_published_pis_matches_sensitivity_sweep(character):
    g0 = load_plant_set().nominal
    pi = load_design_inputs().published_pi[character]
    k = control.tf([pi.kp, pi.ki], [1, 0])
    b = stability_margin(g0, k)
    sweep = _sweep_margin(g0, pi.kp, pi.ki)
    assert b <= sweep + 1e-12 and b == pytest.approx(sweep, rel=1e-6)
    assert stability_margin(g0, -k, feedback="positive") == pytest.approx(b, rel=1e-12)


def test_unstable_loop_has_zero_margin_and_mimo_diagonal_is_min_of_channels():
    g0 = load_plant_set().nominal
    assert stability_margin(g0, control.tf([-0.05, -30.0], [1, 0])) == 0.0
    g1, k1 = control.tf([1], [1, 1]), control.tf([2], [1])
    g2, k2 = control.tf([3], [1, 2]), control.tf([1, 1], [1, 5])
    diag_g = control.append(control.ss(g1), control.ss(g2))
    diag_k = control.append(control.ss(k1), control.ss(k2))
    expected = min(stability_margin(g1, k1), stability_margin(g2, k2))
    assert stability_margin(diag_g, diag_k) == pytest.approx(expected, rel=1e-9)


def test_mimo_margin_matches_four_block_frequency_sweep():
    rng = np.random.default_rng(11)
    a = np.array([[-1.0, 0.5], [0.0, -2.0]])
    g = control.ss(a, rng.standard_normal((2, 2)), rng.standard_normal((2, 2)), np.zeros((2, 2)))
    k = control.ss([[-3.0]], [[0.2, 0.1]], [[0.3], [-0.2]], 0.1 * np.eye(2))
    b = stability_margin(g, k)
    omega = np.logspace(-3, 4, 20001)
    gj = np.moveaxis(g.frequency_response(omega).complex, -1, 0)
    kj = np.moveaxis(k.frequency_response(omega).complex, -1, 0)
    eye = np.broadcast_to(np.eye(2), gj.shape)
    s_inv = np.linalg.inv(eye + gj @ kj)
    block = np.concatenate([kj, eye], axis=1) @ s_inv @ np.concatenate([eye, gj], axis=2)
    worst = np.max(np.linalg.svd(block, compute_uv=False)[:, 0])
    assert b > 0 and b == pytest.approx(1 / worst, rel=1e-5)


@pytest.mark.parametrize("character", ["f", "m", "s"])
def test_the_margin_of_the_loop_shaping_controllers_matches_the_dense_grid(character):
    """The Glover-McFarlane K's are stiff (a pole near -7e4 rad/s beside a peak near 100 rad/s):
    near the peak the two crossings of the Hamiltonian nearly coalesce and leave the imaginary
    axis by more than the strict tolerance.  The norm stopped at its first lower bound there,
    b(G0, K) 1e-6 to 2e-6 too high; the near-axis candidates now reach the grid's figure to
    1e-10 relative, on G0 and on the shaped plant."""
    from cosim.design.hinf import four_block_closed_loop
    from cosim.design.loopshaping import design_loop_shaping

    g0 = load_plant_set().nominal
    design = design_loop_shaping(g0, load_design_inputs().weights[character])
    for plant, controller in ((g0.tf(), design.controller),
                              (design.shaped_plant, design.controller_shaped)):
        loop = control.ss(*four_block_closed_loop(plant, controller))
        grid = hinf_norm_grid(loop)
        assert hinf_norm(loop) == pytest.approx(grid, rel=1e-10)
        assert stability_margin(plant, controller) == pytest.approx(1.0 / grid, rel=1e-10)
