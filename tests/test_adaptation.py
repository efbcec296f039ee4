"""Controller adaptation: the loop identity, the Hankel reduction and its closed form."""

import control
import numpy as np
import pytest

from cosim.design.adaptation import (
    REDUCTION_METHODS,
    adapt_controller,
    adapt_pi,
    adapted_controller_tf,
    balanced_reduction,
    hankel_singular_values,
)
from cosim.design.inputs import load_design_inputs
from cosim.plant.data import PlantModel, load_plant_set

OMEGA = np.logspace(-1, 4, 301)


def _freq(sys, omega):
    return np.array([complex(sys(1j * w)) for w in omega])


@pytest.mark.parametrize("index", [1, 7])
def test_adapted_loop_equals_nominal_loop_on_a_grid(index):
    plants = load_plant_set()
    g0, g_est = plants.nominal, plants.by_index(index)
    pi = load_design_inputs().published_pi["f"]
    c_est = adapted_controller_tf(pi.kp, pi.ki, g0, g_est)
    assert len(c_est.den[0][0]) - 1 == 4 and len(c_est.num[0][0]) - 1 == 4
    left = _freq(g_est.tf() * c_est, OMEGA)
    right = _freq(g0.tf() * control.tf([pi.kp, pi.ki], [1, 0]), OMEGA)
    np.testing.assert_allclose(left, right, rtol=1e-10)


def test_hankel_singular_values_of_known_systems():
    # 1/(s + a): sigma = 1/(2a); two decoupled first-order systems give both.
    assert hankel_singular_values([[-4.0]], [[1.0]], [[1.0]]) == pytest.approx([0.125])
    a = np.diag([-1.0, -10.0])
    hsv = hankel_singular_values(a, [[1.0], [1.0]], [[0.0, 1.0]])
    np.testing.assert_allclose(hsv, [1 / 20, 0.0], atol=1e-12)


def test_balanced_reduction_full_order_is_exact_and_zero_order_matches_gains():
    sys = control.tf2ss(control.tf([1.0, 3.0, 2.5], [1.0, 6.0, 11.0, 6.0]))
    ar, br, cr, dr, _ = balanced_reduction(sys.A, sys.B, sys.C, sys.D, 3)
    full = control.ss(ar, br, cr, dr)
    np.testing.assert_allclose(_freq(full, OMEGA), _freq(sys, OMEGA), rtol=1e-9)
    *_, d_trunc, _ = balanced_reduction(sys.A, sys.B, sys.C, sys.D, 0, "truncate")
    *_, d_dc, _ = balanced_reduction(sys.A, sys.B, sys.C, sys.D, 0, "matchdc")
    assert d_trunc[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert d_dc[0, 0] == pytest.approx(2.5 / 6.0, rel=1e-10)


@pytest.mark.parametrize("method", REDUCTION_METHODS)
def test_fast_adapt_pi_agrees_with_full_hankel_reduction(method):
    plants = load_plant_set()
    rng = np.random.default_rng(7)
    estimates = list(plants.identified) + [
        PlantModel("r", 148.9 * f1, 3.2e5 * f2, 521.3 * f3, 4.5e4 * f4)
        for f1, f2, f3, f4 in 1 + 0.2 * rng.standard_normal((5, 4))
    ]
    for pi in load_design_inputs().published_pi.values():
        for g_est in estimates:
            full = adapt_controller(pi.kp, pi.ki, plants.nominal, g_est, 1e-3, method)
            kp_fast, ki_fast = adapt_pi(pi.kp, pi.ki, plants.nominal, g_est, method)
            assert kp_fast == pytest.approx(full.kp, rel=1e-8)
            assert ki_fast == pytest.approx(full.ki, rel=1e-10)


def test_full_method_reports_hsv_zoh_and_small_error():
    plants = load_plant_set()
    pi = load_design_inputs().published_pi["m"]
    result = adapt_controller(pi.kp, pi.ki, plants.nominal, plants.by_index(7), 1e-3)
    assert np.isinf(result.hankel_singular_values[0])
    assert np.all(np.diff(result.hankel_singular_values[1:]) <= 0)
    # ZOH of kp + ki/s is kp + ki T / (z - 1) = (kp z + (ki T - kp)) / (z - 1)
    num, den = result.pi_discrete.num[0][0], result.pi_discrete.den[0][0]
    np.testing.assert_allclose(num, [result.kp, result.ki * 1e-3 - result.kp], rtol=1e-10)
    np.testing.assert_allclose(den, [1.0, -1.0])
    assert 0 < result.error_max_rel < 0.05 and result.error_rms_rel <= result.error_max_rel
    # independent error figure on the band
    s = 1j * np.logspace(-1, 3, 2001)
    full = _freq(result.c_est, s.imag)
    ratio = np.abs(result.kp + result.ki / s - full) / np.abs(full)
    assert result.error_max_rel == pytest.approx(np.max(ratio), rel=1e-9)


def test_estimate_equal_to_nominal_leaves_the_pi_unchanged():
    g0 = load_plant_set().nominal
    for method in REDUCTION_METHODS:
        kp, ki = adapt_pi(0.0407, 7.2924, g0, g0, method)
        assert kp == pytest.approx(0.0407, rel=1e-12) and ki == pytest.approx(7.2924, rel=1e-12)
    result = adapt_controller(0.0407, 7.2924, g0, g0, 1e-3)
    assert result.error_max_rel < 1e-9


def test_non_minimum_phase_estimate_is_refused():
    g0 = load_plant_set().nominal
    with pytest.raises(ValueError):
        adapt_pi(0.04, 7.0, g0, PlantModel("nmp", 148.9, -3.2e5, 521.3, 4.5e4))


def test_balanced_truncation_to_first_order_keeps_the_dominant_mode():
    # two well separated modes: keeping one balanced state leaves the slow one (error bound 2 sigma_2)
    sys = control.tf2ss(control.tf([11.0, 30.0], [1.0, 21.0, 20.0]))  # 1/(s+1) + 10/(s+20)
    ar, br, cr, dr, hsv = balanced_reduction(sys.A, sys.B, sys.C, sys.D, 1)
    reduced = control.ss(ar, br, cr, dr)
    error = np.max(np.abs(_freq(reduced, OMEGA) - _freq(sys, OMEGA)))
    assert error <= 2 * hsv[1] + 1e-9
    ar, br, cr, dr, _ = balanced_reduction(sys.A, sys.B, sys.C, sys.D, 1, "matchdc")
    assert complex(control.ss(ar, br, cr, dr)(0)) == pytest.approx(1.5, rel=1e-9)


# ----------------------------------------------------------------------------------------------
# the pieces one at a time, against independent computations (from a mutation run)


G0 = load_plant_set().nominal


def _estimate(b1, b0, a1=G0.a1, a0=G0.a0):
    return PlantModel("G", b1, b0, a1, a0)


@pytest.mark.parametrize("b1,b0", [(0.0, G0.b0), (G0.b1, 0.0)])
def test_an_estimate_without_a_finite_nonzero_zero_is_refused(b1, b0):
    with pytest.raises(ValueError) as caught:
        adapt_pi(1.0, 10.0, G0, _estimate(b1, b0))
    assert str(caught.value) == "G: C G0 / G_est needs a finite nonzero zero (b1, b0 != 0)"


@pytest.mark.parametrize("b1,b0", [(1.0, G0.b0), (G0.b1, 1.0), (1.0, 1.0)])
def test_coefficients_of_one_are_an_estimate_like_any_other(b1, b0):
    kp, ki = adapt_pi(1.0, 10.0, G0, _estimate(b1, b0))
    assert kp == pytest.approx(G0.b1 / b1) and ki == pytest.approx(
        10.0 * (G0.b0 / G0.a0) / (b0 / G0.a0))


def test_a_right_half_plane_zero_below_one_rad_s_is_refused_with_its_value():
    """b1 = 2, b0 = -1: the zero at +0.5 rad/s (a bound of 1 instead of 0, or a product
    instead of the quotient, would pass it or misname it)."""
    with pytest.raises(ValueError) as caught:
        adapt_pi(1.0, 10.0, G0, _estimate(2.0, -1.0))
    assert str(caught.value) == ("G: zero 0.5 rad/s is not in the left half plane, so "
                                 "C G0 / G_est would be unstable")


def test_adapt_pi_truncates_by_default_and_names_an_unknown_method():
    estimate = load_plant_set().by_index(7)
    assert adapt_pi(1.0, 10.0, G0, estimate) == adapt_pi(1.0, 10.0, G0, estimate, "truncate")
    assert adapt_pi(1.0, 10.0, G0, estimate) != adapt_pi(1.0, 10.0, G0, estimate, "matchdc")
    with pytest.raises(ValueError) as caught:
        adapt_pi(1.0, 10.0, G0, estimate, "exact")
    assert str(caught.value) == ("unknown reduction method 'exact'; expected one of "
                                 "('truncate', 'matchdc')")
    with pytest.raises(ValueError) as caught:
        balanced_reduction([[-1.0]], [[1.0]], [[1.0]], [[0.0]], 0, "exact")
    assert str(caught.value) == ("unknown reduction method 'exact'; expected one of "
                                 "('truncate', 'matchdc')")


def _lyapunov_hsv(a, b, c):
    """Hankel singular values by another route: the eigenvalues of the product of the two
    Gramians, each from the Kronecker form of its Lyapunov equation."""
    n = a.shape[0]
    eye = np.eye(n)
    wc = np.linalg.solve(np.kron(eye, a) + np.kron(a, eye), -(b @ b.T).reshape(-1)).reshape(n, n)
    wo = np.linalg.solve(np.kron(eye, a.T) + np.kron(a.T, eye), -(c.T @ c).reshape(-1)).reshape(n, n)
    return np.sort(np.sqrt(np.linalg.eigvals(wc @ wo).real))[::-1]


def _random_stable(seed, n=4):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n, n))
    a -= (np.max(np.linalg.eigvals(a).real) + 1.0) * np.eye(n)
    return a, rng.standard_normal((n, 1)), rng.standard_normal((1, n)), rng.standard_normal((1, 1))


@pytest.mark.parametrize("seed", [1, 2])
def test_hankel_singular_values_match_the_kronecker_gramians(seed):
    a, b, c, _ = _random_stable(seed)
    expected = _lyapunov_hsv(a, b, c)
    np.testing.assert_allclose(hankel_singular_values(a, b, c), expected, rtol=1e-9,
                               atol=1e-9 * expected[0])


@pytest.mark.parametrize("pole", [0.0, 0.5])
def test_hankel_singular_values_refuse_a_system_that_is_not_stable(pole):
    with pytest.raises(ValueError) as caught:
        hankel_singular_values([[pole]], [[1.0]], [[1.0]])
    assert str(caught.value) == "Hankel singular values need a stable system"


def test_hankel_singular_values_of_a_system_without_states_are_none():
    values = hankel_singular_values(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)))
    assert values.shape == (0,)


def test_a_gramian_factor_reproduces_the_gramian_even_when_singular():
    from cosim.design.adaptation import _gramian_factor

    rng = np.random.default_rng(3)
    basis = rng.standard_normal((4, 2))
    gramian = basis @ basis.T  # rank 2: two eigenvalues at rounding level, some negative
    factor = _gramian_factor(gramian)
    assert np.all(np.isfinite(factor))
    np.testing.assert_allclose(factor @ factor.T, gramian, atol=1e-12)
    full = gramian + np.diag([0.3, 0.2, 0.1, 0.05])
    np.testing.assert_allclose(_gramian_factor(full) @ _gramian_factor(full).T, full, rtol=1e-12)


def test_a_gramian_factor_gives_a_slightly_negative_eigenvalue_no_weight():
    """A Gramian of rank 2 whose null directions came out at 0 and -1e-10 (round-off of a
    Lyapunov solve): the factor is that of the Gramian with both set to 0 (clipped, not
    sqrt(|-1e-10|) = 1e-5 along a direction no input reaches), so L L' is the positive
    semi-definite Gramian and L has no weight along the null directions."""
    from cosim.design.adaptation import _gramian_factor

    q, _ = np.linalg.qr(np.random.default_rng(5).standard_normal((4, 4)))
    gramian = q @ np.diag([2.0, 1.0, 0.0, -1e-10]) @ q.T
    factor = _gramian_factor(gramian)
    assert np.linalg.norm(factor.T @ q[:, 2:]) < 1e-7
    np.testing.assert_allclose(factor @ factor.T, q @ np.diag([2.0, 1.0, 0.0, 0.0]) @ q.T,
                               atol=1e-12)


def _tf_of(a, b, c, d, s):
    return (c @ np.linalg.solve(s * np.eye(a.shape[0]) - a, b) + d)[0, 0] if a.size else d[0, 0]


@pytest.mark.parametrize("seed", [1, 2])
def test_balanced_truncation_is_balanced_and_within_its_error_bound(seed):
    """The reduced realisation's two Gramians are both diag(hsv[:k]), and the error stays within
    twice the sum of the discarded Hankel singular values (the truncation's bound)."""
    a, b, c, d = _random_stable(seed)
    ar, br, cr, dr, hsv = balanced_reduction(a, b, c, d, 2)
    np.testing.assert_allclose(hsv, _lyapunov_hsv(a, b, c), rtol=1e-9, atol=1e-9 * hsv[0])
    wc = np.linalg.solve(np.kron(np.eye(2), ar) + np.kron(ar, np.eye(2)),
                         -(br @ br.T).reshape(-1)).reshape(2, 2)
    wo = np.linalg.solve(np.kron(np.eye(2), ar.T) + np.kron(ar.T, np.eye(2)),
                         -(cr.T @ cr).reshape(-1)).reshape(2, 2)
    np.testing.assert_allclose(wc, np.diag(hsv[:2]), atol=1e-9 * hsv[0])
    np.testing.assert_allclose(wo, np.diag(hsv[:2]), atol=1e-9 * hsv[0])
    errors = [abs(_tf_of(a, b, c, d, 1j * w) - _tf_of(ar, br, cr, dr, 1j * w))
              for w in np.logspace(-2, 3, 200)]
    assert max(errors) <= 2.0 * hsv[2:].sum() * (1 + 1e-9)


@pytest.mark.parametrize("seed", [1, 2])
def test_matchdc_keeps_the_static_gain_at_every_order(seed):
    a, b, c, d = _random_stable(seed)
    dc = _tf_of(a, b, c, d, 0.0)
    for order in (1, 2, 3):
        ar, br, cr, dr, _ = balanced_reduction(a, b, c, d, order, "matchdc")
        assert ar.shape == (order, order)
        assert _tf_of(ar, br, cr, dr, 0.0) == pytest.approx(dc, rel=1e-9)
    ar, br, cr, dr, _ = balanced_reduction(a, b, c, d, 0, "matchdc")
    assert (ar.shape, br.shape, cr.shape) == ((0, 0), (0, 1), (1, 0))
    assert dr[0, 0] == pytest.approx(dc, rel=1e-12)


def test_matchdc_to_order_zero_takes_a_non_minimal_realisation_and_a_nonzero_order_does_not():
    """A third state nothing drives: order 0 is the static gain D - C A^-1 B all the same; a
    nonzero order needs every balanced state inverted, which the missing one cannot be."""
    a = np.diag([-1.0, -3.0, -7.0])
    b = np.array([[1.0], [2.0], [0.0]])
    c = np.array([[1.0, 1.0, 5.0]])
    d = np.array([[0.5]])
    _, _, _, dr, hsv = balanced_reduction(a, b, c, d, 0, "matchdc")
    assert dr[0, 0] == pytest.approx(0.5 + 1.0 + 2.0 / 3.0, rel=1e-12)
    assert hsv[-1] <= 1e-12 * hsv[0] < hsv[-2]
    with pytest.raises(ValueError) as caught:
        balanced_reduction(a, b, c, d, 1, "matchdc")
    assert str(caught.value) == "matchdc to a nonzero order needs a minimal realisation"


def test_the_frequency_response_error_is_the_max_and_rms_of_the_relative_error():
    """C_full = 2 (s + 10) / s.  The PI 1 + 10/s is C_full / 2: both figures are 0.5.  The PI
    2.2 + 20/s is off by 0.2, i.e. by 0.1 w / sqrt(w^2 + 100) of C_full: the figures are that
    ratio's max and RMS over the band's log grid, computed here in closed form."""
    from cosim.design.adaptation import frequency_response_error

    full = control.tf([2.0, 20.0], [1.0, 0.0])
    assert frequency_response_error(full, 1.0, 10.0) == pytest.approx((0.5, 0.5), rel=1e-12)
    omega = np.logspace(-1, 3, 2001)
    ratio = 0.1 * omega / np.sqrt(omega**2 + 100.0)
    max_rel, rms_rel = frequency_response_error(full, 2.2, 20.0)
    assert max_rel == pytest.approx(float(ratio.max()), rel=1e-9)
    assert rms_rel == pytest.approx(float(np.sqrt(np.mean(ratio**2))), rel=1e-9)


@pytest.mark.parametrize("seed", [1, 2])
def test_matchdc_is_within_the_balanced_error_bound(seed):
    """The singular perturbation of a balanced realisation obeys the truncation's bound, twice
    the sum of the discarded Hankel singular values: it is balanced first."""
    a, b, c, d = _random_stable(seed)
    ar, br, cr, dr, hsv = balanced_reduction(a, b, c, d, 2, "matchdc")
    errors = [abs(_tf_of(a, b, c, d, 1j * w) - _tf_of(ar, br, cr, dr, 1j * w))
              for w in np.logspace(-2, 3, 200)]
    assert max(errors) <= 2.0 * hsv[2:].sum() * (1 + 1e-9)


def test_matchdc_refuses_a_state_weaker_than_1e_12_of_the_largest():
    """Hankel singular values about (1012, 5e-4, 3e-12): the third is below 1e-12 of the first,
    so the realisation counts as not minimal for a nonzero order (a bound taken from the
    second value, or divided by the first, would let it through)."""
    a = np.diag([-1.0, -2.0, -3.0])
    b = np.array([[45.0], [0.045], [4.5e-6]])
    c = b.T.copy()
    hsv = hankel_singular_values(a, b, c)
    assert 1e3 < hsv[0] and 1e-12 * hsv[1] < hsv[2] <= 1e-12 * hsv[0] and hsv[2] > 1e-12 / hsv[0]
    with pytest.raises(ValueError, match="^matchdc to a nonzero order needs a minimal realisation$"):
        balanced_reduction(a, b, c, np.zeros((1, 1)), 1, "matchdc")


def test_split_integrator_needs_an_integrator():
    from cosim.design.adaptation import split_integrator

    r0, q, m = split_integrator([1.0, 3.0, 2.0], [1.0, 1.0, 0.0])  # (s^2 + 3 s + 2) / (s (s + 1))
    assert r0 == pytest.approx(2.0)
    np.testing.assert_allclose(np.polyadd(np.polymul(q, [1.0, 0.0]), r0 * m), [1.0, 3.0, 2.0])
    with pytest.raises(ValueError) as caught:
        split_integrator([1.0, 3.0, 2.0], [1.0, 1.0, 0.5])
    assert str(caught.value) == ("expected an integrator: the denominator's constant term must "
                                 "be 0")
