"""The estimate guard at its boundaries: models just inside and just outside each limit.

Each refused model here differs from an accepted one by 0.1 % in one coefficient, and passes
every other test of the guard, so removing (or loosening) any single check lets one through.
"""

from __future__ import annotations

import math

import numpy as np

import pytest

from cosim.design.gap import nugap
from cosim.errors import UserError
from cosim.estimators.guard import EstimateGuard, guard_threshold, pi_stability_margin
from cosim.plant.data import PlantModel, load_plant_set
from cosim.design.inputs import load_design_inputs

G0 = load_plant_set().nominal
LIMIT = guard_threshold()


def _gain_scaled(factor: float) -> PlantModel:
    """G0 with its gain scaled: the nu-gap is exactly (factor - 1) / (factor + 1)."""
    return PlantModel(f"G0x{factor:.6f}", G0.b1 * factor, G0.b0 * factor, G0.a1, G0.a0)


def test_the_limit_is_the_smallest_published_pi_margin_on_g0():
    """0.157 (models/design.json key pi_margin), recomputed here from the published PIs."""
    margins = [pi_stability_margin(G0, pi.kp, pi.ki)
               for pi in load_design_inputs().published_pi.values()]
    assert LIMIT == pytest.approx(min(margins), rel=1e-4)
    assert LIMIT == pytest.approx(0.1567, abs=5e-4)


def test_gain_change_just_inside_the_nugap_limit_passes_and_just_outside_is_refused():
    factor_at_limit = (1 + LIMIT) / (1 - LIMIT)  # 1.372
    inside, outside = _gain_scaled(factor_at_limit * 0.999), _gain_scaled(factor_at_limit * 1.001)
    assert nugap(inside, G0) == pytest.approx(LIMIT, abs=1e-3) and nugap(inside, G0) < LIMIT
    assert LIMIT < nugap(outside, G0) < 1.01 * LIMIT  # far below twice the limit
    guard = EstimateGuard(G0, LIMIT)
    assert guard.accept(inside) is inside and guard.last_good is inside
    assert guard.accept(outside) is None and guard.last_good is inside
    assert (guard.accepted_count, guard.rejected_count) == (1, 1)


def test_complex_poles_just_past_the_double_pole_are_refused():
    """a1 = 2 sqrt(a0) (1 -+ 0.1 %): real poles pass, complex ones are refused, both at a gap of
    0.08 from G0 (half the limit), with positive gain and a left-half-plane zero."""
    double_pole_a1 = 2 * math.sqrt(G0.a0)
    real = PlantModel("real", G0.b1, G0.b0, double_pole_a1 * 1.001, G0.a0)
    complex_ = PlantModel("complex", G0.b1, G0.b0, double_pole_a1 * 0.999, G0.a0)
    assert real.a1**2 - 4 * real.a0 > 0 > complex_.a1**2 - 4 * complex_.a0
    assert nugap(complex_, G0) < 0.6 * LIMIT and nugap(real, G0) < 0.6 * LIMIT
    guard = EstimateGuard(G0, LIMIT)
    assert guard.plausible(real)
    assert not guard.plausible(complex_)


@pytest.mark.parametrize("field", ["b1", "b0", "a1", "a0"])
def test_each_sign_check_refuses_a_model_otherwise_within_the_limit(field):
    """One coefficient with its sign flipped (shrunk to 1e-6 of its size) is refused with no
    gap limit at all (only the physical checks act); G0 itself passes."""
    guard = EstimateGuard(G0, 1.0)  # no gap limit: only the physical checks act
    values = {"b1": G0.b1, "b0": G0.b0, "a1": G0.a1, "a0": G0.a0}
    flipped = dict(values, **{field: -abs(values[field]) * 1e-6})
    assert not guard.plausible(PlantModel("flipped", **flipped))
    assert guard.plausible(PlantModel("G0 copy", **values))


# --------------------------------------------------------------------------------------------
# The margin behind the limit, and the edges of each physical check

#: b(G0, C) of the published PIs by this frequency sweep (20,001 points, 1e-2..1e7 rad/s), as
#: measured; models/design.json (written by cosim design) quotes 0.1643372502, 0.1657018785,
#: 0.1566621901: 5e-8 apart, and the denser brute-force grid below agrees with both to 1e-7.
PUBLISHED_MARGINS = {"f": 0.16433730134716906, "m": 0.16570188117383947,
                     "s": 0.15666219277008953}


def _brute_force_margin(plant: PlantModel, kp: float, ki: float) -> float:
    """b(G, C) on a grid 10 times denser and a decade wider each side than the code's."""
    w = np.logspace(-3, 8, 220_001)
    s = 1j * w
    g = (plant.b1 * s + plant.b0) / (s * s + plant.a1 * s + plant.a0)
    c = kp + ki / s
    return float(np.min(np.abs(1 + g * c) / np.sqrt((1 + abs(g) ** 2) * (1 + abs(c) ** 2))))


@pytest.mark.parametrize("name", sorted(PUBLISHED_MARGINS))
def test_pi_stability_margin_of_each_published_pi(name):
    pi = load_design_inputs().published_pi[name]
    margin = pi_stability_margin(G0, pi.kp, pi.ki)
    assert margin == pytest.approx(PUBLISHED_MARGINS[name], abs=1e-12)
    assert margin == pytest.approx(_brute_force_margin(G0, pi.kp, pi.ki), abs=1e-7)


@pytest.mark.parametrize("kp, ki, largest_real_pole", [
    (-0.01, -1.0, 7.05),  # clearly unstable
    (-0.05, -0.01, 0.110),  # a slow unstable pole, below 1 rad/s
    (-0.05, 0.0, 0.0),  # a pole at the origin: not stable either
])
def test_an_unstable_loop_has_no_margin(kp, ki, largest_real_pole):
    char = np.polyadd(np.polymul([1.0, 0.0], G0.den), np.polymul([kp, ki], G0.num))
    assert np.max(np.roots(char).real) == pytest.approx(largest_real_pole, abs=5e-3)
    assert pi_stability_margin(G0, kp, ki) == 0.0


def test_a_stable_loop_off_the_published_ones_has_its_brute_force_margin():
    assert pi_stability_margin(G0, 5.0, 24.0) == pytest.approx(
        _brute_force_margin(G0, 5.0, 24.0), abs=1e-7)


@pytest.mark.parametrize("field", ["b1", "b0", "a0"])
def test_a_zero_coefficient_is_refused_even_without_a_gap_limit(field):
    values = {"b1": G0.b1, "b0": G0.b0, "a1": G0.a1, "a0": G0.a0, field: 0.0}
    assert not EstimateGuard(G0, 1.0).plausible(PlantModel("zero", **values))


def test_small_positive_coefficients_and_a_double_pole_are_physical():
    """Without a gap limit: coefficients below 1 (a slow, weak plant) and a double real pole
    (discriminant exactly 0, and 0.5) pass the physical checks."""
    guard = EstimateGuard(G0, 1.0)
    assert guard.plausible(PlantModel("slow", 0.5, 0.5, 1.0, 0.2))
    assert guard.plausible(PlantModel("double", G0.b1, G0.b0, 400.0, 4.0e4))  # 400^2 = 4 a0
    assert guard.plausible(PlantModel("near double", G0.b1, G0.b0, math.sqrt(160000.5), 4.0e4))


def test_the_limit_itself_is_admitted():
    from cosim.design.gap import nugap_second_order

    model = _gain_scaled(1.2)
    gap = float(nugap_second_order(model.b1, model.b0, model.a1, model.a0, G0))
    assert EstimateGuard(G0, gap).plausible(model)


def test_an_unstable_reference_makes_every_model_implausible():
    unstable = PlantModel("unstable", G0.b1, G0.b0, G0.a1, -G0.a0)
    assert not EstimateGuard(unstable, 1.0).plausible(G0)


def test_counts_add_up_over_many_estimates():
    guard = EstimateGuard(G0, LIMIT)
    assert guard.last_good is G0 and (guard.accepted_count, guard.rejected_count) == (0, 0)
    for _ in range(3):
        guard.accept(G0)
    guard.accept(_gain_scaled(2.0))
    guard.accept(None)  # no estimate: neither accepted nor rejected
    assert (guard.accepted_count, guard.rejected_count) == (3, 1)


def test_the_limit_is_read_from_the_design_summary_or_computed_without_it(tmp_path):
    assert guard_threshold() == 0.1566621901  # models/design.json, key pi_margin, verbatim
    assert guard_threshold(tmp_path / "absent.json") == PUBLISHED_MARGINS["s"]
    other = tmp_path / "design.json"
    other.write_text('{"pi_margin": {"f": 0.3, "m": 0.2, "s": "n/a"}}')
    assert guard_threshold(other) == 0.2  # the smallest number given
    for fallback in ('{"pi_margin": {}}', "[0.1, 0.2]", '{"pi_margin": [0.1]}'):
        other.write_text(fallback)  # no usable table of margins: computed from the PIs
        assert guard_threshold(other) == PUBLISHED_MARGINS["s"], fallback
    other.write_text("{not json")
    with pytest.raises(UserError, match="design.json: cannot read design summary"):
        guard_threshold(other)


# ----------------------------------------------------------------------------------------------
# The default guard's closed-loop pieces, each against an independent computation


def _default_guard(**settings):
    from cosim.estimators.guard import GuardSettings, ModelGuard
    from cosim.plant.data import load_plant_set

    return ModelGuard(load_plant_set().nominal, [0.0715, 0.0407, 0.0232],
                      [24.2909, 7.2924, 2.9655], 1e-3, GuardSettings(**settings))


def test_jury_agrees_with_numpy_roots_on_random_cubics():
    """Roots drawn anywhere in |z| < 1.6 (real ones near +-1 included, complex pairs), leading
    coefficient of either sign: inside the radius exactly when every root is."""
    from cosim.estimators.guard import cubic_roots_within

    rng = np.random.default_rng(7)
    checked = 0
    for _ in range(3000):
        if rng.random() < 0.5:
            roots = rng.uniform(-1.6, 1.6, 3)
        else:
            modulus, angle = rng.uniform(0.0, 1.6), rng.uniform(0.0, np.pi)
            roots = np.array([rng.uniform(-1.6, 1.6), modulus * np.exp(1j * angle),
                              modulus * np.exp(-1j * angle)])
        lead = rng.choice([2.5, -1.0])
        char = lead * np.real(np.poly(roots))
        for radius in (0.5, 0.99, 1.0, 1.3):
            largest = float(np.max(np.abs(roots)))
            if abs(largest - radius) < 1e-6:
                continue
            expected = lead > 0 and largest < radius
            assert cubic_roots_within(char, radius) == expected, (roots, lead, radius)
            checked += 1
    assert checked > 11000
    assert not cubic_roots_within([0.0, 1.0, 0.2, 0.01], 1.0)  # not a cubic: refused


def test_the_characteristic_cubic_has_the_closed_loop_poles_of_python_control():
    """ZOH plant with the discrete PI kp + ki T / (z - 1), unity feedback: python-control's
    closed-loop poles are the roots of the guard's cubic."""
    import control

    from cosim.estimators.guard import discrete_char_poly
    from cosim.plant.data import PlantModel

    for b1, b0, a1, a0 in ((148.9, 3.2e5, 521.3, 4.5e4), (223.0, 4.8e5, 312.8, 6.75e4),
                           (90.0, 1.9e5, 730.0, 2.7e4)):
        model = PlantModel("m", b1, b0, a1, a0)
        plant_d = control.c2d(control.tf([b1, b0], [1.0, a1, a0]), 1e-3, "zoh")
        for kp, ki in ((0.0715, 24.29), (0.0232, 2.97), (0.2, 80.0)):
            pi_d = control.tf([kp, ki * 1e-3 - kp], [1.0, -1.0], 1e-3)
            expected = np.sort_complex(control.feedback(plant_d * pi_d, 1).poles())
            got = np.sort_complex(np.roots(discrete_char_poly(model, kp, ki, 1e-3)))
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


def test_the_bank_check_needs_a_stable_bank_on_the_candidate_and_on_the_model_in_use():
    """a0 x 0.3: the bank adapted to it is stable on it (largest pole 0.979) but not within
    0.99 on G0, the model in use (0.994): refused; a0 x 0.7 passes both."""
    from cosim.plant.data import PlantModel

    guard = _default_guard()
    g0 = guard.nominal
    slow = PlantModel("slow", g0.b1, g0.b0, g0.a1, g0.a0 * 0.3)
    assert not guard._bank_ok(slow)
    assert guard._bank_ok(PlantModel("near", g0.b1, g0.b0, g0.a1, g0.a0 * 0.7))


@pytest.mark.parametrize("adapt", [
    lambda kp, ki, nominal, model: (kp, 0.0),            # a PI without integral action
    lambda kp, ki, nominal, model: (-kp, ki),            # a negative gain
    lambda kp, ki, nominal, model: (float("nan"), ki),   # not a number
], ids=["zero_ki", "negative_kp", "nan"])
def test_an_adaptation_that_gives_no_proper_pi_is_refused(adapt):
    from cosim.estimators.guard import GuardSettings, ModelGuard

    guard = _default_guard()
    faulty = ModelGuard(guard.nominal, guard._kp0, guard._ki0, 1e-3, GuardSettings(),
                        adapt=adapt)
    assert guard._bank_ok(guard.nominal) and not faulty._bank_ok(guard.nominal)


def test_an_adaptation_that_raises_is_a_refusal_not_a_crash():
    from cosim.estimators.guard import GuardSettings, ModelGuard

    def raising(kp, ki, nominal, model):
        raise ZeroDivisionError("b1 = 0")

    guard = _default_guard()
    faulty = ModelGuard(guard.nominal, guard._kp0, guard._ki0, 1e-3, GuardSettings(),
                        adapt=raising)
    assert not faulty._bank_ok(guard.nominal)


def test_pure_sensor_noise_leaves_next_to_no_evidence_in_the_window():
    """The noise's share of the Gram is taken out: on noise alone (v = 0) what remains of the
    y block is a small fraction of the raw Gram's (doubled, or left in, it would not be)."""
    guard = _default_guard(noise_std_um=2e-3)
    rng = np.random.default_rng(3)
    for y_um in rng.normal(0.0, 2e-3, guard.settings.window_rows + 50):
        guard.observe(float(y_um), 0.0)
    raw = guard.recent.gram()[:3, :3]
    left = guard._window_gram()[:3, :3]
    assert np.trace(raw) > 0 and abs(np.trace(left)) < 0.3 * np.trace(raw)


def test_the_newest_rows_tried_are_the_halves_down_to_ten_rows():
    guard = _default_guard(window_rows=40, recent_halvings=3)
    assert guard._recent_rows() == [40]  # not full yet: nothing to compare the newest with
    for k in range(60):
        guard.observe(math.sin(0.1 * k), math.cos(0.1 * k))
    assert guard._recent_rows() == [40, 20, 10]  # 5 rows would be fewer than ten
    assert _default_guard(window_rows=200)._recent_rows() == [200]


def test_a_model_from_log_coefficients_keeps_its_name_and_values():
    from cosim.estimators.guard import _from_log, log_coefficients

    g0 = _default_guard().nominal
    model = _from_log(log_coefficients(g0), "estimate")
    assert model.name == "estimate"
    np.testing.assert_allclose([model.b1, model.b0, model.a1, model.a0],
                               [g0.b1, g0.b0, g0.a1, g0.a0], rtol=1e-12)
