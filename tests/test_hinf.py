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
    from cosim.design.hinf import four_block_closed_loop

    loop = control.ss(*four_block_closed_loop(g0, k))
    assert b == pytest.approx(1.0 / hinf_norm_grid(loop), rel=1e-10)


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


def _dense_norm(system):
    """||G||_inf from python-control's frequency response (numpy SVD on a dense log grid,
    then a bounded search around the largest point): independent of the Hamiltonian code."""
    from scipy.optimize import minimize_scalar

    omega = np.logspace(-3, 8, 40001)
    response = np.moveaxis(np.atleast_3d(system.frequency_response(omega).complex), -1, 0)
    values = np.linalg.svd(response.reshape(omega.size, system.noutputs, system.ninputs),
                           compute_uv=False)[:, 0]
    i = int(np.argmax(values))

    def sigma(log_w):
        value = np.atleast_2d(system(1j * 10.0**log_w))
        return -np.linalg.svd(value, compute_uv=False)[0]

    found = minimize_scalar(sigma, bounds=(np.log10(omega[max(i - 1, 0)]),
                                           np.log10(omega[min(i + 1, omega.size - 1)])),
                            method="bounded", options={"xatol": 1e-12})
    return max(float(values[i]), -float(found.fun))


@pytest.mark.parametrize("zeta, peak", [
    (0.375, 1 / (2 * 0.375 * np.sqrt(1 - 0.375**2))),
    (0.6, 1 / (2 * 0.6 * 0.8)),
    (0.9, 1.0),  # no resonance above zeta = 1/sqrt(2): the peak is |G(0)| = 1
])
def test_resonance_peaks_are_lower_bounds_within_the_stated_accuracy(zeta, peak):
    """1/(s^2 + 2 zeta s + 1) peaks at 1/(2 zeta sqrt(1 - zeta^2)) for zeta < 1/sqrt(2), else at
    w = 0 with 1: the result is a lower bound within HINF_RTOL's promise ||G|| <= (1 + 2 rtol)
    gamma.  At zeta = 0.9 the poles' magnitude and imaginary part (1 and 0.44 rad/s) are not
    where the peak is, so w = 0 must be among the first candidates; at zeta = 0.6 the first
    level must be above the first candidate's value for the iteration to climb."""
    from cosim.design.hinf import HINF_RTOL

    norm = hinf_norm(control.tf([1], [1, 2 * zeta, 1]))
    assert peak / (1 + 2 * HINF_RTOL) <= norm <= peak * (1 + 1e-14)


def test_degenerate_norms_static_gain_zero_system_and_dc_peak():
    """A static gain's norm is its largest singular value (here D = [[1, 2], [3, 4]] / 10: 100 D'D
    has the eigenvalues 15 +- sqrt(221), so sqrt(15 + sqrt(221)) / 10 = 0.54650, not the
    Frobenius norm sqrt(30) / 10, and below any figure that is not D's); a system with no output
    is 0 exactly; 1/(s + 1) peaks at w = 0 with exactly 1.  The dense-grid estimate gives the
    static gain's figure too."""
    d = control.ss([], [], [], [[0.1, 0.2], [0.3, 0.4]])
    expected = np.sqrt(15 + np.sqrt(221)) / 10
    assert hinf_norm(d) == pytest.approx(expected, rel=1e-14)
    assert hinf_norm_grid(d) == pytest.approx(expected, rel=1e-14)
    assert hinf_norm(control.ss([[-1.0]], [[1.0]], [[0.0]], [[0.0]])) == 0.0
    assert hinf_norm(control.tf([1], [1, 1])) == pytest.approx(1.0, rel=1e-14)


def test_poles_on_or_right_of_the_axis_give_an_infinite_norm():
    """An integrator (pole at s = 0 exactly), a pole at +0.5 rad/s and an unstable resonance
    (poles at +0.1 +- 0.995j rad/s): the norm is infinite, not a finite figure of L-infinity."""
    for den in ([1, 0], [1, -0.5], [1, -0.2, 1]):
        assert hinf_norm(control.tf([1], den)) == float("inf")


def test_two_mode_norm_does_not_depend_on_the_time_unit():
    """Two resonances (zeta 0.3 at wn, 0.05 at 3 wn): G(s / wn) has the norm of G(s) for every
    wn.  At wn = 1e4 rad/s (the piezo's range) the Hamiltonian's eigenvalues are ~1e4, so the
    test that an eigenvalue is on the imaginary axis must scale with them (or the near-axis
    fallback find what an absolute 1e-7 misses: without either, the first candidate is returned,
    0.4 % low); checked against python-control's dense frequency response."""
    def two_modes(wn):
        return (control.tf([wn**2], [1, 2 * 0.3 * wn, wn**2])
                * control.tf([(3 * wn) ** 2], [1, 2 * 0.05 * 3 * wn, (3 * wn) ** 2]))

    reference = hinf_norm(two_modes(1.0))
    assert reference == pytest.approx(_dense_norm(two_modes(1.0)), rel=1e-9)
    for wn in (1e3, 1e4, 1e6):
        assert hinf_norm(two_modes(wn)) == pytest.approx(reference, rel=1e-9)


def test_models_other_than_continuous_lti_are_refused_with_their_reason():
    with pytest.raises(TypeError, match="^expected an LTI model, got str$"):
        hinf_norm("G")
    with pytest.raises(ValueError, match="^only continuous-time models are supported$"):
        hinf_norm(control.tf([1], [1, -0.5], 1e-3))


def _biproper_mimo_pair():
    """G 2x1 and K 1x2, both with direct feedthrough (so (I + G K)^-1 is not I at w = inf)."""
    g = control.ss([[-1.0, 0.3], [0.0, -4.0]], [[1.0], [0.5]], [[2.0, 0.0], [0.4, 1.0]],
                   [[0.5], [-0.3]])
    k = control.ss([[-3.0]], [[1.0, -0.6]], [[0.7]], [[0.2, 0.1]])
    return g, k


def test_four_block_realisation_matches_the_formula_in_both_conventions():
    """The realisation's frequency response is [K; I](I + G K)^-1 [I G] (negative feedback,
    the default) and [K; I](I - G K)^-1 [I G] (positive), with G(jw), K(jw) from python-control;
    its A's eigenvalues are python-control's closed-loop poles."""
    from cosim.design.hinf import four_block_closed_loop

    g, k = _biproper_mimo_pair()
    for feedback, sign in (("negative", 1.0), ("positive", -1.0)):
        a, b, c, d = (four_block_closed_loop(g, k) if feedback == "negative"
                      else four_block_closed_loop(g, k, feedback))
        for w in (0.0, 0.7, 3.0, 40.0):
            gj, kj = np.atleast_2d(g(1j * w)), np.atleast_2d(k(1j * w))
            s_inv = np.linalg.inv(np.eye(2) + sign * gj @ kj)
            expected = np.vstack([kj, np.eye(2)]) @ s_inv @ np.hstack([np.eye(2), gj])
            realised = c @ np.linalg.solve(1j * w * np.eye(a.shape[0]) - a, b) + d
            np.testing.assert_allclose(realised, expected, rtol=1e-12, atol=1e-12)
        loop = control.feedback(g, k, sign=-sign)
        np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(a)),
                                   np.sort_complex(loop.poles()), rtol=1e-10)


def test_four_block_refusals_name_what_was_expected():
    from cosim.design.hinf import four_block_closed_loop

    g, k = _biproper_mimo_pair()
    with pytest.raises(ValueError, match="^feedback must be 'negative' or 'positive', got 'sideways'$"):
        four_block_closed_loop(g, k, "sideways")
    with pytest.raises(ValueError, match=r"^controller must be 1x2 for a 2x1 plant, got \(2, 1\)$"):
        four_block_closed_loop(g, control.ss([[-1.0]], [[1.0]], [[1.0], [1.0]], [[0.0], [0.0]]))


def test_a_controller_with_the_right_inputs_but_too_few_outputs_is_refused():
    """Both of K's dimensions are checked, not its rows alone: a 1x1 controller on a 2x1 plant
    has as many rows as G has inputs, and with the rows alone checked it ended in numpy's
    matmul error, naming neither K nor the shape expected."""
    from cosim.design.hinf import four_block_closed_loop

    g, _ = _biproper_mimo_pair()
    with pytest.raises(ValueError, match=r"^controller must be 1x2 for a 2x1 plant, got \(1, 1\)$"):
        four_block_closed_loop(g, control.ss([[-1.0]], [[1.0]], [[1.0]], [[0.5]]))


def test_first_order_margin_has_its_closed_form():
    """G = 1/(s + a), K = k: b^2 = min over x = w^2 of (x + (a + k)^2) / ((x + a^2 + 1)(1 + k^2)),
    monotone in x, so b = min(|a + k| / sqrt(a^2 + 1), 1) / sqrt(1 + k^2).  For a = k = 0.1
    (closed-loop pole at -0.2 rad/s) b = 0.2 / 1.01; a closed-loop pole within 1e-12 rad/s of
    the axis (k = -1 + 1e-13 on a = 1) counts as unstable: b = 0, not ~1e-13."""
    assert stability_margin(control.tf([1], [1, 0.1]), control.tf([0.1], [1])) == pytest.approx(
        0.2 / 1.01, rel=1e-9)
    assert stability_margin(control.tf([1], [1, 1.0]), control.tf([-1 + 1e-13], [1])) == 0.0


def test_a_lightly_damped_mode_elsewhere_does_not_stop_the_near_axis_candidates():
    """The near-axis candidates are tried whenever the crossings on the axis give nothing
    higher, not only when there are none: a decoupled, lightly damped mode that adds nothing to
    the norm (1e-9 / (s^2 + 2e-3 s + 100)) keeps an eigenvalue on the axis, and the stiff f loop
    beside it came out 1.1e-6 low."""
    from cosim.design.hinf import four_block_closed_loop
    from cosim.design.loopshaping import design_loop_shaping

    g0 = load_plant_set().nominal
    design = design_loop_shaping(g0, load_design_inputs().weights["f"])
    loop = control.ss(*four_block_closed_loop(g0.tf(), design.controller))
    quiet_mode = control.ss(control.tf([1e-9], [1.0, 2e-3, 100.0]))
    both = control.append(loop, quiet_mode)
    assert hinf_norm(both) == pytest.approx(hinf_norm_grid(loop), rel=1e-10)
