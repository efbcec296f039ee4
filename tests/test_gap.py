"""The nu-gap against closed forms, a brute-force grid, and the winding-number condition."""

import math

import control
import numpy as np
import pytest

from cosim.design.gap import nugap, nugap_second_order, select_nominal, winding_condition_holds
from cosim.plant.data import PlantModel, load_plant_set


def _brute_force_kappa_max(g1: PlantModel, g2: PlantModel) -> float:
    omega = np.logspace(-2, 7, 400_001)
    s = 1j * omega
    p1 = np.polyval(g1.num, s) / np.polyval(g1.den, s)
    p2 = np.polyval(g2.num, s) / np.polyval(g2.den, s)
    return float(np.max(np.abs(p1 - p2) / np.sqrt((1 + abs(p1) ** 2) * (1 + abs(p2) ** 2))))


def _first_order_closed_form(k1: float, k2: float) -> float:
    """max over w of kappa(k1/(jw+1), k2/(jw+1)): with x = 1 + w^2 >= 1,
    kappa^2 = (k1-k2)^2 x / ((x+k1^2)(x+k2^2)), maximal at x = k1 k2 if k1 k2 >= 1."""
    if k1 * k2 >= 1:
        return abs(k1 - k2) / (k1 + k2)
    return abs(k1 - k2) / math.sqrt((1 + k1**2) * (1 + k2**2))


@pytest.mark.parametrize("k1, k2", [(2.0, 3.0), (0.2, 0.5), (1.0, 10.0), (148.9, 150.0)])
def test_first_order_gain_change_matches_closed_form(k1, k2):
    g1, g2 = control.tf([k1], [1, 1]), control.tf([k2], [1, 1])
    assert nugap(g1, g2) == pytest.approx(_first_order_closed_form(k1, k2), abs=1e-9)


def test_identified_plants_match_brute_force_grid_to_1e6():
    plants = load_plant_set()
    for g in plants.identified:
        exact = nugap(g, plants.nominal)
        brute = _brute_force_kappa_max(g, plants.nominal)
        assert brute - 1e-12 <= exact <= brute + 1e-6, g.name


def test_winding_condition_sign_convention():
    # 2/(s-1) and 2/(s+1): both stabilised by u = -y; the condition holds and the gap is the
    # chordal distance at w = 0, 4/(5 + w^2) -> 0.8.  Symmetric in its arguments.
    unstable, stable = control.tf([2], [1, -1]), control.tf([2], [1, 1])
    assert nugap(unstable, stable) == pytest.approx(0.8, abs=1e-9)
    assert nugap(stable, unstable) == pytest.approx(0.8, abs=1e-9)
    # 0.5/(s-1) and 0.5/(s+1): chordal distance at most 0.8 as well, but the winding condition
    # fails (no controller of small gain can stabilise both): the gap is 1.
    weak_unstable, weak_stable = control.tf([0.5], [1, -1]), control.tf([0.5], [1, 1])
    assert not winding_condition_holds([0.5], [1, -1], [0.5], [1, 1])
    assert nugap(weak_unstable, weak_stable) == 1.0
    assert nugap(weak_stable, weak_unstable) == 1.0
    # 1/(s-1) vs 1/(s+1): 1 + P2(-s)P1(s) vanishes at s = 0.
    assert nugap(control.tf([1], [1, -1]), control.tf([1], [1, 1])) == 1.0


def test_accepts_plant_model_transfer_function_and_state_space():
    plants = load_plant_set()
    g0, g4 = plants.nominal, plants.by_index(4)
    reference = nugap(g0, g4)
    assert nugap(g0.tf(), g4.tf()) == pytest.approx(reference, abs=1e-12)
    assert nugap(control.ss(g0.tf()), g4) == pytest.approx(reference, abs=1e-9)
    assert nugap(g0, g0) == 0.0


def test_nominal_selection_picks_g4_on_the_shipped_table():
    selection = select_nominal(load_plant_set().identified)
    assert selection.index_1based == 4
    np.testing.assert_array_equal(selection.table, selection.table.T)
    assert np.all(np.diag(selection.table) == 0)
    np.testing.assert_array_equal(selection.row_max, selection.table.max(axis=1))


def _columns(models):
    return [np.array([getattr(g, key) for g in models]) for key in ("b1", "b0", "a1", "a0")]


def test_fast_variant_agrees_with_exact_on_identified_plants():
    plants = load_plant_set()
    fast = nugap_second_order(*_columns(plants.identified), plants.nominal)
    exact = np.array([nugap(g, plants.nominal) for g in plants.identified])
    np.testing.assert_allclose(fast, exact, atol=1e-6, rtol=0)
    one = nugap_second_order(*_columns(plants.identified[:1]), plants.nominal)
    assert one.shape == (1,) and one[0] == pytest.approx(exact[0], abs=1e-6)
    scalar = nugap_second_order(148.9, 3.2e5, 519.3, 4.5e4, plants.nominal)
    assert scalar.shape == () and float(scalar) == pytest.approx(exact[3], abs=1e-6)


def test_fast_variant_agrees_with_exact_on_wide_perturbations_and_failures():
    g0 = load_plant_set().nominal
    rng = np.random.default_rng(20250101)
    n = 60
    factors = 1 + 0.3 * rng.standard_normal((4, n))
    models = [
        PlantModel("x", g0.b1 * f1, g0.b0 * f0, g0.a1 * f3, g0.a0 * f2)
        for f1, f0, f3, f2 in factors.T
    ]
    models += [
        PlantModel("neg_gain", -148.9, -3.2e5, 521.3, 4.5e4),  # winding fails
        PlantModel("unstable", 148.9, 3.2e5, 521.3, -1.0e3),  # one RHP pole
        PlantModel("same", g0.b1, g0.b0, g0.a1, g0.a0),  # irregular Routh array
    ]
    fast = nugap_second_order(*_columns(models), g0)
    exact = np.array([nugap(g, g0) for g in models])
    np.testing.assert_allclose(fast, exact, atol=5e-5, rtol=0)
    assert exact[-3] == 1.0 and fast[-3] == 1.0
    assert fast[-1] == pytest.approx(0.0, abs=1e-12)
    for g, expected in zip(models[-3:], exact[-3:]):
        single = float(nugap_second_order(g.b1, g.b0, g.a1, g.a0, g0))
        assert single == pytest.approx(expected, abs=5e-5)


def _quartic_rhp_roots(g: PlantModel, ref: PlantModel) -> int:
    """Open-RHP roots of ref_den(-s) den(s) + ref_num(-s) num(s) (numpy's roots, independent)."""
    flip = np.array([1.0, -1.0, 1.0])
    ref_den_minus = np.array([1.0, ref.a1, ref.a0]) * flip
    ref_num_minus = np.array([ref.b1, ref.b0]) * np.array([-1.0, 1.0])
    quartic = np.polyadd(np.polymul(ref_den_minus, [1.0, g.a1, g.a0]),
                         np.polymul(ref_num_minus, [g.b1, g.b0]))
    return int(np.sum(np.roots(quartic).real > 0))


def test_fast_variant_winding_count_on_random_sign_perturbed_plants():
    """Every coefficient of G0 scaled by exp(U(-1, 1)) and given a random sign: about half the
    plants fail the winding condition, many with 3 or 4 RHP roots (not only 0 or 1)."""
    g0 = load_plant_set().nominal
    rng = np.random.default_rng(20261216)
    n = 2000
    signs = rng.choice([-1.0, 1.0], size=(4, n))
    scales = np.exp(rng.uniform(-1.0, 1.0, size=(4, n)))
    b1, b0, a1, a0 = (s * m * c for s, m, c in zip(signs, scales, (g0.b1, g0.b0, g0.a1, g0.a0)))
    models = [PlantModel(f"p{i}", *c) for i, c in enumerate(zip(b1, b0, a1, a0))]
    fast = nugap_second_order(b1, b0, a1, a0, g0)
    exact = np.array([nugap(g, g0) for g in models])
    np.testing.assert_allclose(fast, exact, atol=1e-4, rtol=0)
    rhp = np.array([_quartic_rhp_roots(g, g0) for g in models])
    assert np.all(exact[rhp != 2] == 1.0) and np.all(fast[rhp != 2] == 1.0)
    # every way of failing is represented (this draw: 91 with 1, 902 with 3, 10 with 4 roots)
    for count, at_least in ((1, 20), (3, 200), (4, 5)):
        assert np.count_nonzero(rhp == count) >= at_least, count
    assert 200 < np.count_nonzero(exact < 1.0) < n - 200
    # the winding test itself, plant by plant, in the vector and the one-plant (plain float)
    # paths, against numpy's roots of the quartic
    from cosim.design.gap import _second_order_winding_ok, _second_order_winding_ok_scalar

    np.testing.assert_array_equal(_second_order_winding_ok(b1, b0, a1, a0, g0), rhp == 2)
    scalar = [_second_order_winding_ok_scalar(*c, g0) for c in zip(b1, b0, a1, a0)]
    np.testing.assert_array_equal(scalar, rhp == 2)
    two = _second_order_winding_ok(b1[:2], b0[:2], a1[:2], a0[:2], g0)  # two plants: vector
    np.testing.assert_array_equal(two, rhp[:2] == 2)
    for i in np.flatnonzero(rhp >= 1)[:20]:
        single = float(nugap_second_order(b1[i], b0[i], a1[i], a0[i], g0))
        assert single == pytest.approx(exact[i], abs=1e-4), (i, rhp[i])


def _monic_quartic_rows(*root_sets):
    """Rows (c3, c2, c1, c0) of the monic quartics with the given roots."""
    rows = np.array([np.real(np.poly(roots))[1:] for roots in root_sets])
    return rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3]


def test_quartic_root_count_by_eigenvalues_on_known_roots():
    from cosim.design.gap import _quartic_has_two_rhp_roots

    cases = [
        ((1.0, 2.0, -1.0, -3.0), True),  # two RHP roots
        ((1.0, -1.0, -2.0, -3.0), False),  # one
        ((1.0, 2.0, 3.0, -1.0), False),  # three
        ((1.0 + 2j, 1.0 - 2j, -1.0, -5.0), True),  # a complex RHP pair
        ((1j, -1j, 1.0, 2.0), False),  # two RHP roots but a pair on the axis
        ((0.0, 1.0, 2.0, -1.0), False),  # two RHP roots and one at the origin
    ]
    got = _quartic_has_two_rhp_roots(*_monic_quartic_rows(*(r for r, _ in cases)))
    assert got.tolist() == [expected for _, expected in cases]
    # the axis tolerance is relative to each row's own root scale: a root at 1e-4 is off the
    # axis in a row of unit roots even beside a row whose roots are of order 1e6
    got = _quartic_has_two_rhp_roots(*_monic_quartic_rows((1e-4, 2.0, -1.0, -3.0),
                                                          (1e6, 2e6, -1e6, -3e6)))
    assert got.tolist() == [True, True]
    near_axis = _quartic_has_two_rhp_roots(*_monic_quartic_rows((1e-12, 2.0, 3.0, -3.0),
                                                                (1e-4, 2e6, -1e6, -3e6)))
    assert near_axis.tolist() == [False, False]  # within 1e-9 of the row's scale: on the axis


def test_routh_count_equals_the_roots_on_regular_rows_of_every_scale():
    from cosim.design.gap import _routh_rhp_count_quartic

    rng = np.random.default_rng(5)
    root_sets = []
    for scale in (0.05, 0.3, 1.0, 7.0, 300.0):
        for _ in range(40):
            real = rng.choice([-1.0, 1.0], 4) * rng.uniform(0.2, 1.0, 4) * scale
            root_sets.append(tuple(real))
    count, regular = _routh_rhp_count_quartic(*_monic_quartic_rows(*root_sets))
    expected = np.array([sum(r > 0 for r in roots) for roots in root_sets])
    assert regular.sum() > 150
    np.testing.assert_array_equal(count[regular], expected[regular])


# --------------------------------------------------------------------------------------------
# Inputs the exact routine refuses or handles specially


def test_models_the_exact_routine_refuses_name_the_problem():
    siso = control.tf([1.0], [1.0, 1.0])
    with pytest.raises(TypeError, match="expected a PlantModel, TransferFunction or StateSpace, "
                                        "got <class 'str'>"):
        nugap("G0", siso)
    with pytest.raises(ValueError, match="^nu-gap: only SISO models are supported$"):
        nugap(control.tf([[[1.0]], [[2.0]]], [[[1.0, 1.0]], [[1.0, 2.0]]]), siso)
    with pytest.raises(ValueError, match="^nu-gap: only continuous-time models are supported$"):
        nugap(control.tf([1.0], [1.0, 0.5], 0.1), siso)
    with pytest.raises(ValueError, match=r"^nu-gap: improper model \(numerator degree above "
                                         r"denominator degree\)$"):
        nugap(control.tf([1.0, 0.0, 1.0], [1.0, 1.0]), siso)
    with pytest.raises(ValueError, match="^nugap_second_order: the reference plant must be "
                                         "stable$"):
        nugap_second_order(1.0, 1.0, 1.0, 1.0, PlantModel("u", 1.0, 1.0, 1.0, -1.0))


def test_biproper_models_use_their_feedthrough_at_infinity():
    """(2s + 1)/(s + 1) against (s + 2)/(s + 1): at w -> inf the gains are 2 and 1, kappa
    |2 - 1| / sqrt(5 * 2) = 0.316; at w = 0 they are 1 and 2: the same.  Brute force agrees."""
    g1, g2 = control.tf([2.0, 1.0], [1.0, 1.0]), control.tf([1.0, 2.0], [1.0, 1.0])
    w = np.logspace(-4, 8, 200_001)
    p1 = (2 * 1j * w + 1) / (1j * w + 1)
    p2 = (1j * w + 2) / (1j * w + 1)
    brute = float(np.max(np.abs(p1 - p2) / np.sqrt((1 + abs(p1) ** 2) * (1 + abs(p2) ** 2))))
    assert nugap(g1, g2) == pytest.approx(brute, abs=1e-6)
    assert nugap(g1, g2) == pytest.approx(1 / math.sqrt(10), abs=1e-6)
    # strictly proper against biproper: the limit at infinity is 0 against 3
    g3 = control.tf([3.0, 1.0], [1.0, 2.0])
    p3 = (3 * 1j * w + 1) / (1j * w + 2)
    p0 = 1.0 / (1j * w + 2)
    brute = float(np.max(np.abs(p3 - p0) / np.sqrt((1 + abs(p3) ** 2) * (1 + abs(p0) ** 2))))
    assert nugap(g3, control.tf([1.0], [1.0, 2.0])) == pytest.approx(brute, abs=1e-6)


def test_an_integrator_and_a_zero_model():
    """Poles on the axis (1/s) and a zero numerator are handled (brute force off the axis)."""
    w = np.logspace(-4, 6, 200_001)
    p1 = 1.0 / (1j * w)
    p2 = 1.0 / (1j * w + 1.0)
    brute = float(np.max(np.abs(p1 - p2) / np.sqrt((1 + abs(p1) ** 2) * (1 + abs(p2) ** 2))))
    assert nugap(control.tf([1.0], [1.0, 0.0]), control.tf([1.0], [1.0, 1.0])) == \
        pytest.approx(brute, abs=1e-5)
    zero = control.tf([0.0], [1.0, 1.0])
    assert nugap(zero, control.tf([2.0], [1.0, 1.0])) == pytest.approx(
        _first_order_closed_form(1e-300, 2.0), abs=1e-6)


# --------------------------------------------------------------------------------------------
# The exact routine against independent computations: a closed form for any plant under a gain
# change, the winding number read off the phase of f(jw) on a dense grid, symmetry


@pytest.mark.parametrize("k", [0.5, 2.0, 3.7, 20.0])
def test_a_gain_change_of_any_plant_has_the_textbook_gap(k):
    """kappa(P, kP) = |1 - k| |P| / sqrt((1 + |P|^2)(1 + k^2 |P|^2)) is largest where
    |P(jw)| = 1 / sqrt(k), where it equals |1 - k| / (1 + k): the gap of a stable plant whose
    magnitude passes through that level (G0's runs from 7.1 at w = 0 to 0)."""
    g0 = load_plant_set().nominal
    scaled = PlantModel("k G0", k * g0.b1, k * g0.b0, g0.a1, g0.a0)
    assert nugap(g0, scaled) == pytest.approx(abs(1 - k) / (1 + k), abs=1e-13)
    assert nugap(scaled, g0) == pytest.approx(abs(1 - k) / (1 + k), abs=1e-13)


@pytest.mark.parametrize("k1, k2", [(2.0, 3.0), (1.5, 1.6), (0.9, 40.0), (148.9, 150.0)])
def test_the_refined_maximum_is_the_closed_form_to_rounding(k1, k2):
    """The bounded search puts the maximum of the first-order pair's kappa (at w^2 = k1 k2 - 1,
    between grid points) to rounding: 1e-13, far tighter than the 1e-9 the grid alone gives."""
    g1, g2 = control.tf([k1], [1, 1]), control.tf([k2], [1, 1])
    assert nugap(g1, g2) == pytest.approx(_first_order_closed_form(k1, k2), abs=1e-13)
    assert nugap(g1, g2, grid_points=41) == pytest.approx(_first_order_closed_form(k1, k2),
                                                          abs=1e-13)


def _poly(gain: float, roots) -> np.ndarray:
    return np.real(gain * np.poly(roots)) if len(roots) else np.array([float(gain)])


def _winding_by_phase(num1, den1, num2, den2, rhp_poles1: int, rhp_poles2: int) -> bool | None:
    """The winding-number condition read off the phase of f(jw) = 1 + P2(-jw) P1(jw) on a dense
    grid (no root of f is computed): the D-contour runs up the axis and closes clockwise
    through the right half plane, so wno f = -(change of arg f over the whole axis) / 2 pi,
    twice the change over w >= 0 (f has real coefficients).  None where f comes near zero on
    the axis or at infinity (then the condition fails; the exact routine is held to that
    separately)."""
    w = np.concatenate([[0.0], np.logspace(-6, 8, 70_001)])
    s = 1j * w
    f = 1.0 + np.polyval(num2, -s) / np.polyval(den2, -s) * np.polyval(num1, s) / np.polyval(den1, s)
    d1 = num1[0] / den1[0] if num1.size == den1.size else 0.0
    d2 = num2[0] / den2[0] if num2.size == den2.size else 0.0
    if np.min(np.abs(f)) < 1e-3 or abs(1.0 + d1 * d2) < 1e-3:
        return None
    phase = np.unwrap(np.angle(f))
    wno = -2.0 * (phase[-1] - phase[0]) / (2.0 * math.pi)
    assert abs(wno - round(wno)) < 1e-3
    return round(wno) + rhp_poles1 - rhp_poles2 == 0


def _kappa_dense_max(num1, den1, num2, den2) -> float:
    """Largest chordal distance on w = 0, a dense log grid and w = infinity (the feedthroughs)."""
    w = np.concatenate([[0.0], np.logspace(-6, 8, 70_001)])
    s = 1j * w
    p1 = np.polyval(num1, s) / np.polyval(den1, s)
    p2 = np.polyval(num2, s) / np.polyval(den2, s)
    p1 = np.append(p1, num1[0] / den1[0] if num1.size == den1.size else 0.0)
    p2 = np.append(p2, num2[0] / den2[0] if num2.size == den2.size else 0.0)
    return float(np.max(np.abs(p1 - p2) / np.sqrt((1 + abs(p1) ** 2) * (1 + abs(p2) ** 2))))


def _random_plant(rng):
    """(num, den, open-RHP poles) of a random plant: 1 to 3 poles (real or a complex pair), as
    many zeros or fewer, either half plane, either sign of gain."""
    n_poles = int(rng.integers(1, 4))
    poles = list(rng.choice([-1.0, 1.0], n_poles, p=[0.7, 0.3]) * np.exp(rng.uniform(-1, 2, n_poles)))
    if n_poles >= 2 and rng.random() < 0.4:
        re, im = poles[0], abs(poles[1])
        poles[:2] = [complex(re, im), complex(re, -im)]
    n_zeros = int(rng.integers(0, n_poles + 1))
    zeros = list(rng.choice([-1.0, 1.0], n_zeros, p=[0.7, 0.3]) * np.exp(rng.uniform(-1, 2, n_zeros)))
    gain = float(rng.choice([-1.0, 1.0], p=[0.2, 0.8]) * np.exp(rng.uniform(-1.5, 2.5)))
    rhp = int(np.sum(np.real(poles) > 0))
    return _poly(gain, zeros), _poly(1.0, poles), rhp


def test_the_winding_condition_and_the_gap_agree_with_the_phase_and_a_dense_grid():
    """Random plant pairs of every kind (strictly proper and biproper, poles and zeros in either
    half plane, either sign of gain): the exact routine's winding test equals the phase-read
    one, the gap is the dense grid's largest chordal distance where the condition holds and 1
    where it fails, and it is symmetric."""
    rng = np.random.default_rng(18)
    verdicts = []
    for _ in range(60):
        num1, den1, rhp1 = _random_plant(rng)
        num2, den2, rhp2 = _random_plant(rng)
        by_phase = _winding_by_phase(num1, den1, num2, den2, rhp1, rhp2)
        if by_phase is None:
            continue
        holds = winding_condition_holds(num1, den1, num2, den2)
        assert holds == by_phase, (num1, den1, num2, den2)
        assert winding_condition_holds(num2, den2, num1, den1) == holds
        g1, g2 = control.tf(num1, den1), control.tf(num2, den2)
        gap = nugap(g1, g2)
        assert nugap(g2, g1) == pytest.approx(gap, abs=1e-9)
        if holds:
            brute = _kappa_dense_max(num1, den1, num2, den2)
            assert brute - 1e-12 <= gap <= brute + 1e-6, (num1, den1, num2, den2)
        else:
            assert gap == 1.0
        verdicts.append(holds)
    assert len(verdicts) >= 40 and 10 <= sum(verdicts) <= len(verdicts) - 10


def test_the_winding_condition_on_plants_with_known_answers():
    # f = 1 + P2(-s) P1(s) vanishes at infinity when the feedthroughs multiply to -1:
    # P1 = (s + 1)/(s + 2) -> 1, P2 = -(s + 3)/(s + 4) -> -1
    assert not winding_condition_holds([1, 1], [1, 2], [-1, -3], [1, 4])
    assert not winding_condition_holds([1, 1], [1, 0], [-1, -3], [1, 4])  # P1 = (s + 1)/s
    assert winding_condition_holds([1, 1], [1, 2], [1, 3], [1, 4])  # feedthroughs 1 and 1
    # f has a zero at s = 0 that no pole of f cancels (P1(0) P2(0) = -1), f's nearest pole at
    # -0.5; f = -s (s - 1.5) / ((2 - s)(s + 0.5)) would otherwise count 1 - 1 = 0
    assert not winding_condition_holds([0.5], [1, 0.5], [-2], [1, 2])
    # ... while a zero at s = 0 of f cancelled by a pole of f at s = 0 (the plant s/(s(s + 1))
    # with its common factor kept) is harmless: the gap is the one of 1/(s + 1) and 2/(s + 1)
    assert winding_condition_holds([1, 0], [1, 1, 0], [2], [1, 1])
    assert nugap(control.tf([1, 0], [1, 1, 0]), control.tf([2], [1, 1])) == pytest.approx(
        _first_order_closed_form(1.0, 2.0), abs=1e-12)
    # an integrator as the second plant: its pole on the axis counts in eta0(P2)
    assert winding_condition_holds([1], [1, 1], [1], [1, 0])
    assert winding_condition_holds([1], [1, 0], [1], [1, 1])
    # non-minimum-phase against minimum-phase: (1 - s)/(s + 1)^2 and (1 + s)/(s + 1)^2
    assert winding_condition_holds([-1, 1], [1, 2, 1], [1, 1], [1, 2, 1])


def test_an_integrator_gives_the_same_gap_in_either_order():
    integrator, lag = control.tf([1.0], [1.0, 0.0]), control.tf([1.0], [1.0, 1.0])
    assert nugap(lag, integrator) == pytest.approx(nugap(integrator, lag), abs=1e-12)
    assert 0.0 < nugap(lag, integrator) < 1.0


def test_root_counts_use_a_tolerance_relative_to_the_largest_root():
    from cosim.design.gap import _root_counts

    assert _root_counts(np.poly([1.0, -2.0, 3.0])) == (2, 0)
    assert _root_counts(np.real(np.poly([1j, -1j, -1.0]))) == (0, 2)
    assert _root_counts(np.array([0.0, 0.0, 1.0, 2.0])) == (0, 0)  # leading zeros: s + 2
    assert _root_counts(np.array([5.0])) == (0, 0)
    assert _root_counts(np.array([0.0])) == (0, 0)
    assert _root_counts(np.poly([0.0, -1.0])) == (0, 1)
    # 1e-9 relative to max(1, largest root): 1.5e-9 is off the axis among unit roots, 5e-10 on it
    assert _root_counts(np.poly([1.5e-9, -1.0])) == (1, 0)
    assert _root_counts(np.poly([-1.5e-9, -1.0])) == (0, 0)
    assert _root_counts(np.poly([5e-10, -1.0])) == (0, 1)
    # ... and 1e-4 is on the axis beside a root at 1e6, 1e-2 is not
    assert _root_counts(np.poly([1e-4, -1e6])) == (0, 1)
    assert _root_counts(np.poly([1e-2, -1e6])) == (1, 0)
    assert _root_counts(np.poly([-1e-2, -1e6])) == (0, 0)


def test_the_frequency_grid_spans_three_decades_beyond_every_pole_and_zero():
    from cosim.design.gap import _frequency_grid

    grid = _frequency_grid(np.array([1.0, 0.1]), np.poly([-2.0, -500.0]),
                           np.array([3.0]), np.array([1.0, 40.0]), 71)
    assert grid.size == 71
    assert grid[0] == pytest.approx(1e-4, rel=1e-12)  # 0.1 / 1e3
    assert grid[-1] == pytest.approx(5e5, rel=1e-12)  # 500 * 1e3
    np.testing.assert_allclose(np.diff(np.log10(grid)), (math.log10(5e5) - -4.0) / 70, rtol=1e-9)
    # poles at the origin carry no magnitude; leading zero coefficients are no roots
    grid = _frequency_grid(np.array([0.0, 2.0]), np.array([1.0, 0.0]),
                           np.array([1.0]), np.array([1.0, 7.0]), 5)
    assert grid[0] == pytest.approx(7e-3, rel=1e-12) and grid[-1] == pytest.approx(7e3, rel=1e-12)
    # constant models: three decades either side of 1 rad/s
    grid = _frequency_grid(np.array([2.0]), np.array([1.0]), np.array([3.0]), np.array([1.0]), 3)
    np.testing.assert_allclose(grid, [1e-3, 1.0, 1e3], rtol=1e-12)


# --------------------------------------------------------------------------------------------
# The fast variant's corners: irregular Routh rows, a root at the origin, grid edges, two plants


def _rhp_and_axis_of_quartics(b1, b0, a1, a0, ref):
    """(open-RHP roots, any root on the axis) of each plant's quartic, by numpy's roots."""
    rhp, axis = [], []
    for c in zip(b1, b0, a1, a0):
        g = PlantModel("p", *c)
        flip = np.array([1.0, -1.0, 1.0])
        quartic = np.polyadd(np.polymul(np.array([1.0, ref.a1, ref.a0]) * flip, [1.0, g.a1, g.a0]),
                             np.polymul(np.array([-ref.b1, ref.b0]), [g.b1, g.b0]))
        roots = np.roots(quartic)
        scale = max(1.0, float(np.max(np.abs(roots))))
        rhp.append(int(np.sum(roots.real > 1e-9 * scale)))
        axis.append(bool(np.any(np.abs(roots.real) <= 1e-9 * scale)))
    return np.array(rhp), np.array(axis)


def test_the_winding_test_on_irregular_routh_rows_counts_by_the_roots():
    """a1 = G0's a1 makes the Routh column's second entry 0, a b0 chosen for the a1 the third
    (irregular rows): such plants, with random other coefficients and signs, are counted by the
    eigenvalues in both paths."""
    from cosim.design.gap import _second_order_winding_ok, _second_order_winding_ok_scalar

    g0 = load_plant_set().nominal
    rng = np.random.default_rng(31)
    n = 300
    signs = rng.choice([-1.0, 1.0], size=(3, n))
    scales = np.exp(rng.uniform(-1.0, 1.0, size=(3, n)))
    b1, b0, a0 = (sg * sc * c for sg, sc, c in zip(signs, scales, (g0.b1, g0.b0, g0.a0)))
    a1 = np.full(n, g0.a1)
    # the second half: a1 anywhere, b0 chosen so that the column's third entry
    # r3 = c2 - c1 / c3 vanishes (c2 c3 = c1 is linear in b0)
    half = n // 2
    a1[half:] = g0.a1 * np.exp(rng.uniform(-1.0, 1.0, n - half))
    c3 = a1[half:] - g0.a1
    c2 = a0[half:] - g0.a1 * a1[half:] + g0.a0 - g0.b1 * b1[half:]
    b0[half:] = (g0.a0 * a1[half:] - g0.a1 * a0[half:] + g0.b0 * b1[half:] - c2 * c3) / g0.b1
    rhp, axis = _rhp_and_axis_of_quartics(b1, b0, a1, a0, g0)
    expected = (rhp == 2) & ~axis
    assert 50 < expected.sum() < n - 50 and 20 < expected[half:].sum() < n - half - 20
    np.testing.assert_array_equal(_second_order_winding_ok(b1, b0, a1, a0, g0), expected)
    scalar = [_second_order_winding_ok_scalar(*c, g0) for c in zip(b1, b0, a1, a0)]
    np.testing.assert_array_equal(scalar, expected)


def test_a_quartic_root_at_the_origin_fails_the_winding_test_in_every_path():
    """b0 = -G0.a0 a0 / G0.b0 puts a root of the quartic at s = 0 (its c0 vanishes): f has a
    zero on the axis, the gap is 1 (exact routine, vector and one-plant paths)."""
    g0 = load_plant_set().nominal
    for a1, a0, b1 in ((400.0, 3.0e4, 120.0), (600.0, 6.0e4, 180.0), (521.3, 4.5e4, 148.9)):
        b0 = -g0.a0 * a0 / g0.b0
        plant = PlantModel("origin", b1, b0, a1, a0)
        assert nugap(plant, g0) == 1.0
        assert float(nugap_second_order(b1, b0, a1, a0, g0)) == 1.0
        pair = nugap_second_order([b1, g0.b1], [b0, g0.b0], [a1, g0.a1], [a0, g0.a0], g0)
        assert pair[0] == 1.0 and pair[1] == pytest.approx(0.0, abs=1e-12)


def test_the_eigenvalue_count_holds_a_near_axis_root_to_its_rows_scale():
    from cosim.design.gap import _quartic_has_two_rhp_roots

    # two large RHP roots and one at 1e-4 (within 1e-9 of the row's scale 3e6: on the axis)
    got = _quartic_has_two_rhp_roots(*_monic_quartic_rows((1e-4, 2e6, 1e6, -3e6),
                                                          (1e2, 2e6, 1e6, -3e6)))
    assert got.tolist() == [False, False]


def test_two_plants_get_each_their_own_gap():
    g0 = load_plant_set().nominal
    gains = np.array([1.3, 0.6])
    pair = nugap_second_order(gains * g0.b1, gains * g0.b0, g0.a1, g0.a0, g0)
    np.testing.assert_allclose(pair, np.abs(1 - gains) / (1 + gains), atol=5e-5)  # as stated
    assert abs(pair[0] - pair[1]) > 0.1
    for k, value in zip(gains, pair):
        assert float(nugap_second_order(k * g0.b1, k * g0.b0, g0.a1, g0.a0, g0)) == \
            pytest.approx(value, abs=1e-12)


def _gain_change_peak_rad_s(g0: PlantModel, k: float) -> float:
    """Where kappa(G0, k G0) peaks: |G0(jw)| = 1/sqrt(k) (a dense grid, to ~1e-5 relative)."""
    w = np.logspace(-1, 6, 1_400_001)
    s = 1j * w
    magnitude = np.abs((g0.b1 * s + g0.b0) / (s * s + g0.a1 * s + g0.a0))
    return float(w[np.argmin(np.abs(magnitude - 1 / math.sqrt(k)))])


@pytest.mark.parametrize("paths", ["one plant", "vector"])
def test_the_fast_peak_at_and_next_to_the_grid_edges(paths):
    """On short custom grids (0.05 decade apart) around the peak of kappa(G0, 1.3 G0): beyond
    either end the grid's end value is returned as it is; with the peak next to an end
    (grid index 1 or n-2) the parabola refines it (above the grid value, within 1e-6 of the
    textbook 0.3 / 2.3)."""
    from cosim.design.gap import chordal_distance

    g0 = load_plant_set().nominal
    k = 1.3
    peak = _gain_change_peak_rad_s(g0, k)
    exact = (k - 1) / (k + 1)
    n, step = 9, 0.05

    def fast(grid):
        if paths == "one plant":
            return float(nugap_second_order(k * g0.b1, k * g0.b0, g0.a1, g0.a0, g0, grid))
        pair = nugap_second_order([k * g0.b1, g0.b1], [k * g0.b0, g0.b0], g0.a1, g0.a0, g0, grid)
        assert pair[1] == 0.0
        return float(pair[0])

    def kappa(omega):
        s = 1j * omega
        g = (g0.b1 * s + g0.b0) / (s * s + g0.a1 * s + g0.a0)
        return float(chordal_distance(g, k * g))

    for top, expect_refined in ((n - 1, False), (0, False), (n - 2, True), (1, True)):
        offset = {n - 1: n - 1 + 3.0, 0: -3.0, n - 2: n - 2 + 0.3, 1: 1 + 0.3}[top]
        grid = peak * 10.0 ** ((np.arange(n) - offset) * step)
        value = fast(list(grid))
        if expect_refined:
            assert kappa(grid[top]) + 1e-7 < value <= exact + 1e-6, top
        else:
            assert value == pytest.approx(kappa(grid[top]), rel=1e-12), top


# --------------------------------------------------------------------------------------------
# The refinement of the maximum, on functions whose maximum a fine grid finds independently


def _bumps(peaks):
    """kappa-like function of omega: the largest of Gaussian bumps in log10(omega), each
    ``(centre, height, width)``, on a gentle slope (no flat stretch, so the local maxima of a
    grid are the bumps' only)."""
    def kappa(omega):
        x = np.log10(np.asarray(omega, float))
        values = [h * np.exp(-(((x - c) / w) ** 2)) for c, h, w in peaks]
        return 0.02 + 0.002 * x + np.max(values, axis=0)
    return kappa


def _fine_maximum(kappa, peaks) -> float:
    """The largest value on a 1e-7-decade grid around every centre (independent of Brent)."""
    best = 0.0
    for centre, _, width in peaks:
        x = np.linspace(centre - 0.2 * width, centre + 0.2 * width, 400_001)
        best = max(best, float(np.max(kappa(10.0 ** x))))
    return best


@pytest.mark.parametrize("offset", [0.3, -0.3])
def test_a_sharp_maximum_between_grid_points_beats_a_higher_grid_value(offset):
    """A broad bump whose grid values are the highest (0.8) and a sharp one (width 0.03
    decade, true height 0.95) whose grid point holds only ~0.5, its centre 0.3 of a step to
    either side of that point: the refinement around each local maximum finds 0.95."""
    from cosim.design.gap import _refine_maximum

    grid = np.logspace(0.0, 6.0, 61)  # 0.1 decade apart
    sharp_at = 3.5 + offset * 0.1
    peaks = [(1.0, 0.8, 0.6), (sharp_at, 0.95, 0.03), (5.0, 0.3, 0.2)]
    kappa = _bumps(peaks)
    values = kappa(grid)
    assert np.argmax(values) != 35 and values[35] < 0.8
    best = _refine_maximum(grid, values, kappa, 1e-10)
    assert best == pytest.approx(_fine_maximum(kappa, peaks), abs=1e-9)
    assert best > 0.95


def test_the_five_highest_local_maxima_are_refined_whatever_their_frequency():
    """Seven local maxima; the highest on the grid is the last in frequency and its true value
    lies between grid points: it is refined (ranked by value, not by frequency)."""
    from cosim.design.gap import _refine_maximum

    grid = np.logspace(0.0, 7.0, 71)
    peaks = [(0.5 + 0.8 * k, 0.3 + 0.02 * k, 0.15) for k in range(6)] + [(6.53, 0.9, 0.05)]
    kappa = _bumps(peaks)
    values = kappa(grid)
    assert int(np.argmax(values)) == 65 and values[65] < 0.9 - 1e-3
    best = _refine_maximum(grid, values, kappa, 1e-10)
    assert best == pytest.approx(_fine_maximum(kappa, peaks), abs=1e-9)


def test_the_fifth_highest_local_maximum_on_the_grid_is_refined_too():
    """Four broad bumps hold the four highest grid values (0.60 to 0.66); a sharp one (true
    height 0.95, width 0.03 decade) is only the fifth on the grid (~0.35, its centre 0.3 of a
    step off the grid point); a sixth, lower one follows.  The refinement reaches the fifth
    maximum and finds 0.95 (a refinement of only the four highest would return ~0.67)."""
    from cosim.design.gap import _refine_maximum

    grid = np.logspace(0.0, 6.0, 61)  # 0.1 decade apart
    peaks = [(0.5, 0.60, 0.3), (1.5, 0.62, 0.3), (2.5, 0.64, 0.3), (5.5, 0.66, 0.3),
             (3.53, 0.95, 0.03), (4.5, 0.2, 0.2)]
    kappa = _bumps(peaks)
    values = kappa(grid)
    interior = np.flatnonzero((values[1:-1] >= values[:-2]) & (values[1:-1] >= values[2:])) + 1
    ranked = sorted(interior.tolist(), key=lambda i: -values[i])
    assert ranked[4] == 35 and len(ranked) == 6 and values[35] < 0.4
    best = _refine_maximum(grid, values, kappa, 1e-10)
    assert best == pytest.approx(_fine_maximum(kappa, peaks), abs=1e-9)
    assert best > 0.95


def test_models_with_a_zero_at_the_origin_or_a_double_integrator_are_kept_whole():
    """s/(s^2 + s + 4) (a zero at s = 0) and 2/(s (s + 3)) (a pole at s = 0): their trailing
    zero coefficients are roots, not padding; the gaps agree with a dense grid."""
    w = np.logspace(-5, 7, 400_001)
    s = 1j * w

    def brute(p1, p2):
        return float(np.max(np.abs(p1 - p2) / np.sqrt((1 + abs(p1) ** 2) * (1 + abs(p2) ** 2))))

    derivative = control.tf([1.0, 0.0], [1.0, 1.0, 4.0])
    lag = control.tf([1.0], [1.0, 1.0, 4.0])
    assert nugap(derivative, lag) == pytest.approx(
        brute(s / (s * s + s + 4), 1 / (s * s + s + 4)), abs=1e-6)
    integrating = control.tf([2.0], [1.0, 3.0, 0.0])
    stable = control.tf([2.0], [1.0, 3.0, 1.0])
    assert nugap(integrating, stable) == pytest.approx(
        brute(2 / (s * (s + 3)), 2 / (s * s + 3 * s + 1)), abs=1e-5)


def test_a_pole_at_the_origin_skips_kappa_at_zero_without_a_division_by_zero():
    """kappa(0) is an extreme only when neither model has a pole at s = 0: with one integrator
    (in either order) the origin is left to the grid, not evaluated as 1/0 (no NaN, no numpy
    warning, even under warnings-as-errors)."""
    import warnings

    integrating = control.tf([2.0], [1.0, 3.0, 0.0])
    stable = control.tf([2.0], [1.0, 3.0, 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        forward, backward = nugap(integrating, stable), nugap(stable, integrating)
    assert math.isfinite(forward) and forward == pytest.approx(backward, abs=1e-9)
    assert 0.0 < forward < 1.0


def test_biproper_models_with_non_monic_denominators_use_their_true_feedthrough():
    """(4s + 1)/(2s + 1) -> 2 and (s + 4)/(2s + 1) -> 0.5 at infinity: kappa there is
    1.5 / sqrt(5 * 1.25) = 0.6, the largest value (a dense grid agrees)."""
    g1, g2 = control.tf([4.0, 1.0], [2.0, 1.0]), control.tf([1.0, 4.0], [2.0, 1.0])
    w = np.logspace(-5, 8, 200_001)
    s = 1j * w
    p1, p2 = (4 * s + 1) / (2 * s + 1), (s + 4) / (2 * s + 1)
    brute = float(np.max(np.abs(p1 - p2) / np.sqrt((1 + abs(p1) ** 2) * (1 + abs(p2) ** 2))))
    assert 0.59 < brute <= 0.6 + 1e-12  # approached as w grows
    assert nugap(g1, g2) == pytest.approx(0.6, abs=1e-12)
    assert nugap(g2, g1) == pytest.approx(0.6, abs=1e-12)


def test_the_winding_condition_near_the_origin_and_with_static_gains():
    # f_num = -(s - 1e-8)(s - 100): a zero 1e-8 from the origin is on the axis at the scale of
    # its companion root 100 (1e-9 * 100), and no pole of f is near it: the condition fails
    b = 101.0 + 1e-8
    assert not winding_condition_holds([1.0], [1.0, 1.0], [-(b + 1e-6)], [1.0, b])
    # s/s (the common factor kept) against the static gain 2: f's zero at the origin is
    # cancelled by its pole there; the gap is the one of 1 and 2, 1 / sqrt(10)
    assert winding_condition_holds([1.0, 0.0], [1.0, 0.0], [2.0], [1.0])
    assert nugap(control.tf([1.0, 0.0], [1.0, 0.0]), control.tf([2.0], [1.0])) == \
        pytest.approx(1 / math.sqrt(10), abs=1e-12)
