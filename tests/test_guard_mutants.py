"""The default guard (ModelGuard, RecentData, Jury's test) exactly on the boundaries of its tests.

Each test sits on one limit of the guard with inputs built by hand, so that the decision on
either side is known without the guard: cubics with a root exactly on the circle, a window's
information with an eigenvalue exactly at the floor, a newest-rows error ratio exactly 30, an
improvement exactly the floor, a change exactly ``min_change_log``.  Most of the evidence tests
drive :meth:`ModelGuard._supported` through a stand-in for the window (:class:`HandWindow`, the
Gram of each evidence window given) and a linear stand-in for the coefficient map
(``c(x) = c_used + J (x - x_used)``): every quantity the guard compares is then a sum of
products of small dyadic numbers, exact in floating point, and computed here by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.estimators.guard import (GuardSettings, ModelGuard, RecentData, cubic_roots_within,
                                    log_coefficients)
from cosim.loop.supervisor import discrete_arx
from cosim.plant.data import PlantModel, load_plant_set

T = 1e-3
G0 = load_plant_set().nominal
KP = [0.0715, 0.0407, 0.0232]
KI = [24.2909, 7.2924, 2.9655]
UNIT = PlantModel("unit", 1.0, 1.0, 1.0, 1.0)  # log-coefficients exactly 0


def scaled(model, b=1.0, name="scaled"):
    return PlantModel(name, model.b1 * b, model.b0 * b, model.a1, model.a0)


def fed_guard(truth, settings=None, steps=600, seed=0, guard=None):
    """A guard (or ``guard``) fed ``steps`` open-loop rows of ``truth`` (ZOH at 1 ms) under
    random steps, in the master's order."""
    guard = guard or ModelGuard(G0, KP, KI, T, settings)
    a1d, a2d, b1d, b2d = discrete_arx(truth, T)
    rng = np.random.default_rng(seed)
    v = np.repeat(rng.uniform(0.5, 2.0, steps // 50 + 1), 50)[:steps]
    y = np.zeros(steps)
    for k in range(2, steps):
        y[k] = -a1d * y[k - 1] - a2d * y[k - 2] + b1d * v[k - 1] + b2d * v[k - 2]
    for y_um, v_volt in zip(y, v):
        guard.observe(float(y_um), float(v_volt))
    return guard


# ----------------------------------------------------------------------------------------------
# Jury's test with a root exactly on the circle |z| = radius


@pytest.mark.parametrize("monic, where", [
    ((-1.75, 0.875, -0.125), "z = +r"),  # (z - 1)(z - 1/2)(z - 1/4): char(r) = 0
    ((0.25, -0.625, 0.125), "z = -r"),   # (z + 1)(z - 1/2)(z - 1/4): char(-r) = 0
    ((-0.5, 1.0, -0.5), "z = +-j r"),    # (z - 1/2)(z^2 + 1): a pair on the circle
    ((-1.5, 1.5, -0.5), "z = r exp(+-j pi/3)"),  # (z - 1/2)(z^2 - z + 1)
])
@pytest.mark.parametrize("radius", [1.0, 0.5, 2.0])
def test_a_root_exactly_on_the_circle_is_not_strictly_inside(monic, where, radius):
    """Roots of modulus exactly ``radius`` (the others inside; the cubic of the roots at radius
    1 scaled to z / radius, every coefficient dyadic, so exact): refused (|z| < radius is
    strict); the same cubic at a radius 1 % larger is accepted, 1 % smaller refused."""
    c2, c1, c0 = monic
    char = [1.0, c2 * radius, c1 * radius**2, c0 * radius**3]
    assert float(np.max(np.abs(np.roots(char)))) == pytest.approx(radius, rel=1e-7)
    assert not cubic_roots_within(char, radius), where
    assert cubic_roots_within(char, radius * 1.01), where
    assert not cubic_roots_within(char, radius * 0.99), where
    assert not cubic_roots_within([-x for x in char], radius * 1.01)  # leading < 0: refused


def test_the_on_circle_cubics_sit_exactly_on_each_inequality():
    """The premise of the test above, by hand at radius 1: char(1) = 0 exactly, char(-1) = 0
    exactly, and for a pair on the circle |c0^2 - c3^2| = |c0 c2 - c3 c1| exactly."""
    c = [1.0, -1.75, 0.875, -0.125]  # (z - 1)(z - 0.5)(z - 0.25)
    np.testing.assert_array_equal(np.real(np.poly([1.0, 0.5, 0.25])), c)
    assert sum(c) == 0.0 and not cubic_roots_within(c, 1.0)
    c = [1.0, 0.25, -0.625, 0.125]  # (z + 1)(z - 0.5)(z - 0.25)
    assert -c[0] + c[1] - c[2] + c[3] == 0.0 and not cubic_roots_within(c, 1.0)
    c = [1.0, -0.5, 1.0, -0.5]  # (z - 0.5)(z^2 + 1)
    assert abs(c[3] ** 2 - c[0] ** 2) == abs(c[3] * c[1] - c[0] * c[2]) == 0.75
    assert not cubic_roots_within(c, 1.0)
    assert cubic_roots_within([1.0, -0.5, 0.98, -0.49], 1.0)  # the pair at 0.99: inside


# ----------------------------------------------------------------------------------------------
# The physical test and the adapted bank's gains


def test_coefficients_below_one_are_physical():
    """The physical test is b1, b0, a1, a0 > 0, not > 1: a slow, weak plant (every coefficient
    below 1) is no refusal when it is the nominal itself."""
    slow = PlantModel("slow", 0.5, 0.5, 1.0, 0.2)
    guard = ModelGuard(slow, KP, KI, T)
    assert guard.check(PlantModel("copy", 0.5, 0.5, 1.0, 0.2)) == (slow, "")
    assert guard.accept(PlantModel("copy", 0.5, 0.5, 1.0, 0.2)) is None
    assert guard.refusals["physical"] == 0 and guard.rejected_count == 0


def test_an_adapted_pi_with_a_zero_proportional_gain_is_refused_though_its_loop_is_stable():
    """kp = 0 exactly (a pure integral controller) is no proper PI (every gain must be > 0),
    refused by the gain rule alone: the pure-I loops on G0 have every pole within 0.98
    (numpy's roots of the closed loop's cubic, built here), so the radius test would pass."""
    for ki in KI:
        a1d, a2d, b1d, b2d = discrete_arx(G0, T)
        # (z^2 + a1d z + a2d)(z - 1) + (b1d z + b2d) ki T
        char = np.polyadd(np.polymul([1.0, a1d, a2d], [1.0, -1.0]), [b1d * ki * T, b2d * ki * T])
        assert np.max(np.abs(np.roots(char))) < 0.98
    pure_i = ModelGuard(G0, KP, KI, T, adapt=lambda kp, ki, nominal, model: (0.0, ki))
    assert not pure_i._bank_ok(G0)
    assert ModelGuard(G0, KP, KI, T)._bank_ok(G0)


# ----------------------------------------------------------------------------------------------
# The informed directions: eigenvalues of J' G J against the floor and the best one

SELECT = np.vstack([np.zeros(4), np.eye(4)])  # dc/dx of a map with c[1:] = x: J' G J = G[1:, 1:]


def _diagonal_gram(values, energy=1.0):
    return np.diag([energy, *values])


def test_an_eigenvalue_exactly_at_the_floor_is_not_informed():
    """A direction is informed when one trust-region step along it moves the error by *more
    than* the floor: with the floor exactly 2 step^2, the eigenvalue 2 is not, 4 and 8 are;
    with the floor one ulp lower, 2 is informed too.  The change along what is not informed is
    removed, the rest kept."""
    guard = ModelGuard(G0, KP, KI, T)
    step = guard._step_min
    values = [1.0, 2.0, 4.0, 8.0]
    eigenvalues, vectors = np.linalg.eigh(SELECT.T @ _diagonal_gram(values) @ SELECT)
    np.testing.assert_array_equal(eigenvalues, values)  # exact: a diagonal information
    np.testing.assert_array_equal(np.abs(vectors), np.eye(4))
    floor = 2.0 * step * step
    change = np.array([0.01, -0.02, 0.03, -0.04])
    kept, informed = guard.informed_change(_diagonal_gram(values), np.zeros(4), change, SELECT,
                                           floor, count=True)
    assert informed == 2
    np.testing.assert_array_equal(kept, [0.0, 0.0, 0.03, -0.04])
    kept, informed = guard.informed_change(_diagonal_gram(values), np.zeros(4), change, SELECT,
                                           float(np.nextafter(floor, 0.0)), count=True)
    assert informed == 3
    np.testing.assert_array_equal(kept, [0.0, -0.02, 0.03, -0.04])


def test_a_direction_counts_only_above_a_millionth_of_the_best_informed_one():
    """No floor: the relative threshold alone, 1e-6 of the largest eigenvalue (1e7 here, so 10):
    1e3 and 1e7 are informed, 1 and 1e-12 not (not 1e-6 of the second largest or the second
    smallest)."""
    guard = ModelGuard(G0, KP, KI, T)
    gram = _diagonal_gram([1e-12, 1.0, 1e3, 1e7])
    change = np.array([0.01, 0.02, 0.03, 0.04])
    kept, informed = guard.informed_change(gram, np.zeros(4), change, SELECT, 0.0, count=True)
    assert informed == 2
    np.testing.assert_allclose(kept, [0.0, 0.0, 0.03, 0.04], rtol=0, atol=1e-15)


@pytest.mark.parametrize("scale", [1e-9, 1e-6, 1e-3, 1.0, 1e3, 1e6])
def test_the_informed_directions_do_not_depend_on_the_units_of_the_gram(scale):
    """The relative threshold is scale-free: eigenvalues 1e-10, 1e-5, 0.1, 1e3 times any scale
    (the floor scaled with them) inform the same two directions, below 1 included."""
    guard = ModelGuard(G0, KP, KI, T)
    gram = _diagonal_gram(np.array([1e-10, 1e-5, 0.1, 1e3]) * scale, energy=scale)
    for floor in (0.0, 1e-12 * scale):
        _, informed = guard.informed_change(gram, np.zeros(4), np.ones(4), SELECT, floor,
                                            count=True)
        assert informed == 2, floor


def test_without_a_jacobian_the_information_is_that_of_dc_dx_at_the_model_in_use():
    """informed_change computes J itself when none is given: with G = P' D P (P the
    pseudo-inverse of J = dc/dx at G0, by central differences of step 1e-5 here), J' G J = D,
    whose eigenvalues are 0.5, 1.5, 3 and 10 floors per step^2: three informed directions, the
    first (the b1 axis) removed from the change."""
    from cosim.estimators.kalman import equation_error_coefficients

    guard = ModelGuard(G0, KP, KI, T)
    x0 = log_coefficients(G0)
    h = 1e-5
    c = equation_error_coefficients(x0 + np.vstack([np.eye(4), -np.eye(4)]) * h, T)
    jac = ((c[:4] - c[4:]) / (2 * h)).T
    p = np.linalg.pinv(jac)
    d = np.array([0.5, 1.5, 3.0, 10.0]) * guard._floor / guard._step_min**2
    gram = p.T @ np.diag(d) @ p
    change = np.array([0.01, 0.02, 0.03, 0.04])
    kept, informed = guard.informed_change(gram, x0, change, count=True)
    assert informed == 3
    np.testing.assert_allclose(kept, [0.0, 0.02, 0.03, 0.04], rtol=0, atol=1e-9)
    np.testing.assert_allclose(guard.informed_change(gram, x0, change), kept, rtol=0, atol=0)


def test_the_floor_is_the_window_s_equation_error_and_noise_energy():
    """The floor of the whole window: window_rows (eq_std^2 + 4 var), var the variance of the
    low-passed sensor noise, sigma^2 (1 - alpha) / (1 + alpha) with alpha = exp(-lowpass T)
    (first-order filter, computed here).  An eigenvalue 1 % above floor / step^2 is informed,
    1 % below is not."""
    s = GuardSettings(noise_std_um=2e-3)
    guard = ModelGuard(G0, KP, KI, T, s)
    alpha = math.exp(-s.lowpass_rad_s * T)
    var = s.noise_std_um**2 * (1.0 - alpha) / (1.0 + alpha)
    floor = s.window_rows * (s.equation_error_std_um**2 + 4.0 * var)
    assert 4.0 * var > 100 * s.equation_error_std_um**2  # the noise's share dominates
    at = floor / guard._step_min**2
    gram = _diagonal_gram([0.99 * at, 1.01 * at, 10 * at, 100 * at])
    kept, informed = guard.informed_change(gram, np.zeros(4), np.ones(4), SELECT, count=True)
    assert informed == 3
    np.testing.assert_array_equal(kept, [0.0, 1.0, 1.0, 1.0])


# ----------------------------------------------------------------------------------------------
# The evidence tests of _supported, on hand-made windows


class HandWindow:
    """Stands in for :class:`RecentData`: the Gram of each evidence window (by row count)."""

    def __init__(self, grams: dict[int, np.ndarray], ready: bool = True) -> None:
        self.grams = grams
        self.ready = ready

    def gram(self, rows=None):
        return self.grams[rows].copy()


def _gram(energy, cross=0.0, curvature=0.0, other=0.0):
    """A window's Gram in the linear stand-in: y energy G00, the coupling G04 and curvature
    G44 of c4 (the a0 direction, c4 = 1 + x3 at the model in use) and G33 (the a1 direction);
    G01 = 0, G11 = energy (so G[0, 1] is not G[0, 0])."""
    g = np.zeros((5, 5))
    g[0, 0] = g[1, 1] = energy
    g[0, 4] = g[4, 0] = cross
    g[4, 4] = curvature
    g[3, 3] = other
    return g


C_USED = np.array([1.0, 0.0, 0.0, 0.0, 1.0])
STEP_SETTINGS = dict(window_rows=64, recent_halvings=2, step_max_log=0.5, step_max_log_b1=0.5,
                     equation_error_std_um=2.0**-5)  # floors 2^-4, 2^-5, 2^-6: exact


def _hand_guard(grams, ready=True, **settings):
    """A guard whose windows are ``grams`` and whose coefficient map is c(x) = C_USED + J x
    (J = SELECT, model in use at x = 0, so dc/dx = J is handed to _supported as check would):
    error(x) = c' G c, exactly."""
    guard = ModelGuard(G0, KP, KI, T, GuardSettings(**{**STEP_SETTINGS, **settings}))
    guard.recent = HandWindow(grams, ready)
    # both forms of the map (the batch one computes the Jacobian when none is handed on)
    guard._coefficients = lambda xs, t: C_USED + np.asarray(xs, float) @ SELECT.T
    guard._coefficients_one = lambda x, t: C_USED + SELECT @ np.asarray(x, float)
    halvings = guard.settings.recent_halvings
    assert guard._recent_rows() == ([64, 32, 16][:1 + halvings] if ready else [64])
    assert guard._floor == 2.0**-4 and guard._floor_row == 2.0**-10
    return guard


def _error(gram, x3):
    """The error c' G c of the stand-in at x = (0, 0, 0, x3), by hand."""
    c4 = 1.0 + x3
    return gram[0, 0] + 2.0 * gram[0, 4] * c4 + gram[4, 4] * c4 * c4


def _supported(guard, x):
    return guard._supported(np.asarray(x, float), np.zeros(4), SELECT, C_USED)


# Old rows that the model in use (c4 = 1) fits: energy 16, error 1/8 (cross = (E - Y - d) / 2)
OLD = _gram(16.0, (0.125 - 16.0 - 16.0) / 2, 16.0)


def _changed_plant_windows(newest_error):
    """The newest 32 rows: energy 16, error ``newest_error``, their best c4 below 1 (a plant
    that changed); the whole window is OLD plus them.  The newest 16 are not reached."""
    newest = _gram(16.0, (newest_error - 16.0 - 8.0) / 2, 8.0)
    return {64: OLD + newest, 32: newest, 16: np.zeros((5, 5))}


def test_the_newest_rows_are_tried_when_the_model_in_use_fits_them_more_than_30_times_worse():
    """Newest 32 rows: error 4 per 16 of y energy; the 32 older: 1/8 per 16, 32 times less.
    The whole window refuses the step x3 = 1/4 (error up by 17/32), the newest half supports it
    (error down by 1/2, more than its floor 1/32): accepted there."""
    grams = _changed_plant_windows(4.0)
    full, newest = grams[64], grams[32]
    assert _error(full, 0.0) == 4.125 and _error(newest, 0.0) == 4.0
    assert _error(full, 0.25) - _error(full, 0.0) == 17 / 32
    assert _error(newest, 0.25) - _error(newest, 0.0) == -0.5
    ratio = (4.0 / 16.0) / ((4.125 - 4.0) / (32.0 - 16.0))
    assert ratio == 32.0
    guard = _hand_guard(grams)
    np.testing.assert_array_equal(_supported(guard, [0.0, 0.0, 0.0, 0.25]), [0, 0, 0, 0.25])
    assert _hand_guard(grams, recent_halvings=0)._supported(  # the whole window only: refused
        np.array([0.0, 0.0, 0.0, 0.25]), np.zeros(4), SELECT, C_USED) is None


def test_a_model_in_use_exactly_30_times_worse_on_the_newest_rows_is_not_enough():
    """The same windows with the newest rows' error 3.75 per 16: exactly 30 times the older
    rows' (1/8 per 16; every product exact), not more: the whole window's refusal stands,
    though the newest half alone would support the step."""
    grams = _changed_plant_windows(3.75)
    full, newest = grams[64], grams[32]
    error_full, error_newest = _error(full, 0.0), _error(newest, 0.0)
    assert (error_full, error_newest) == (3.875, 3.75)
    assert error_newest * (full[0, 0] - newest[0, 0]) == 30.0 * newest[0, 0] * (
        error_full - error_newest) == 60.0
    assert _error(newest, 0.25) + 2.0**-5 < error_newest  # the newest half would support it
    assert _error(full, 0.25) + 2.0**-4 > error_full  # the whole window does not
    guard = _hand_guard(grams)
    assert _supported(guard, [0.0, 0.0, 0.0, 0.25]) is None
    guard = _hand_guard(grams, change_ratio=30.0 - 1e-9)  # a hair lower: the newest rows decide
    np.testing.assert_array_equal(_supported(guard, [0.0, 0.0, 0.0, 0.25]), [0, 0, 0, 0.25])


def test_a_newest_half_with_nothing_to_change_hands_on_to_the_newest_quarter():
    """Whole window (64 rows): informs a0 only (a1's information 0.2 times the trust region's
    step^2, 1/4, below its floor 1/16), refuses the step a0 + 1/4.  Newest half (32): informs a1
    only (a0's 0.1 x 1/4 below its floor 1/32; a1's above) and fits 30+ times worse than the older rows, but the candidate
    does not change a1: nothing to test there.  Newest quarter (16): informs both (floor 1/64),
    fits 30+ times worse than the 48 rows before it, supports the step: accepted."""
    quarter = _gram(4.0, -0.5, 0.1, 0.2)
    between = _gram(0.25)  # rows 17..32 from the newest: little y energy, fitted as it is
    half = quarter + between
    full = OLD + half
    step, trust = 0.25, 0.5  # the candidate's step; the trust region's, which informs
    floors = {64: 2.0**-4, 32: 2.0**-5, 16: 2.0**-6}
    for rows, g, a1, a0 in ((64, full, False, True), (32, half, True, False),
                            (16, quarter, True, True)):
        assert (g[3, 3] * trust**2 > floors[rows], g[4, 4] * trust**2 > floors[rows]) == (
            a1, a0), rows
    assert _error(full, step) + floors[64] > _error(full, 0.0)
    assert _error(quarter, step) + floors[16] < _error(quarter, 0.0)
    for g in (half, quarter):  # the model in use fits the newest rows 30+ times worse
        older_error, older_energy = _error(full, 0.0) - _error(g, 0.0), full[0, 0] - g[0, 0]
        assert _error(g, 0.0) / g[0, 0] > 30 * older_error / older_energy
    guard = _hand_guard({64: full, 32: half, 16: quarter})
    np.testing.assert_array_equal(_supported(guard, [0.0, 0.0, 0.0, step]), [0, 0, 0, step])
    guard = _hand_guard({64: full, 32: half, 16: quarter}, recent_halvings=1)
    assert _supported(guard, [0.0, 0.0, 0.0, step]) is None  # the half alone: no evidence


@pytest.mark.parametrize("gain, supported", [(2.0**-4, True), (2.0**-5, False)])
def test_the_candidate_must_explain_the_window_better_by_at_least_the_floor(gain, supported):
    """Whole window only (not full yet), floor 1/16: an improvement of exactly the floor is
    evidence (``error + floor <= error in use``), half of it is not.  Energy 8, curvature 4,
    the cross term set so that the step a0 + 1/4 lowers the error by ``gain``, exactly."""
    step, curvature = 0.25, 4.0
    # error(step) - error(0) = 2 step (cross + curvature) + curvature step^2 = -gain
    cross = (-gain - curvature * step * step) / (2 * step) - curvature
    g = _gram(8.0, cross, curvature)
    assert _error(g, step) - _error(g, 0.0) == -gain
    guard = _hand_guard({64: g}, ready=False)
    result = _supported(guard, [0.0, 0.0, 0.0, step])
    if supported:
        np.testing.assert_array_equal(result, [0, 0, 0, step])
    else:
        assert result is None


def test_a_supported_change_of_exactly_min_change_log_is_an_update():
    """The informed change is a0 + 2^-9 exactly, ``min_change_log`` = 2^-9: not less than it,
    so it is tested (and supported: error down by ~0.094 > floor 1/16), not dropped as no
    change; half of it is no change (the model in use stays, no refusal)."""
    m = 2.0**-9
    g = _gram(256.0, -32.0, 8.0)
    assert _error(g, m) + 2.0**-4 < _error(g, 0.0)
    guard = _hand_guard({64: g}, ready=False, min_change_log=m)
    np.testing.assert_array_equal(_supported(guard, [0.0, 0.0, 0.0, m]), [0, 0, 0, m])
    x_used = np.zeros(4)
    assert guard._supported(np.array([0.0, 0.0, 0.0, m / 2]), x_used, SELECT, C_USED) is x_used


def test_a_change_of_exactly_min_change_log_reaches_the_evidence_test_in_check():
    """In check: the candidate differs from the model in use (log-coefficients 0) by exactly
    ``min_change_log`` in b1; the window informs b1 and contradicts the change (the error only
    grows along it): refused as "data", not passed over as no change."""
    x = np.log((1.002, 1.0, 1.0, 1.0))  # the form of the guard's physical test
    m = float(x[0])
    guard = ModelGuard(UNIT, KP, KI, T, GuardSettings(min_change_log=m))
    guard.recent = HandWindow({200: np.diag([1.0, 1.0, 0.0, 0.0, 0.0])}, ready=False)
    # c(x) = (1, x): dc/dx by the guard's central differences is exactly SELECT at x = 0
    guard._coefficients = lambda xs, t: np.hstack([np.ones((len(xs), 1)), xs])
    guard._coefficients_one = lambda x_, t: np.concatenate([[1.0], x_])
    assert guard.check(PlantModel("b1 up", 1.002, 1.0, 1.0, 1.0)) == (None, "data")
    assert guard.check(PlantModel("b1 less up", 1.0019, 1.0, 1.0, 1.0)) == (UNIT, "")


# ----------------------------------------------------------------------------------------------
# check and accept


def test_a_change_the_window_does_not_inform_is_no_update_and_no_refusal():
    """No data: 5 % on the gain is a change worth an update, but nothing the window informs
    changes: the model in use, reason "" (no refusal counted)."""
    guard = ModelGuard(G0, KP, KI, T)
    assert guard.check(scaled(G0, b=1.05)) == (G0, "")
    assert guard.accept(scaled(G0, b=1.05)) is None
    assert guard.rejected_count == 0 and guard.accepted_count == 0


def test_a_coefficient_exactly_at_the_envelope_factor_is_within_the_envelope():
    """b1 = 2.5 b1(G0): log change exactly log(2.5), within the envelope (refused only beyond
    it); with no data it is no update.  One part in 1e12 further: refused as envelope."""
    at = PlantModel("at", G0.b1 * 2.5, G0.b0, G0.a1, G0.a0)
    x = np.log((at.b1, at.b0, at.a1, at.a0))
    assert float(np.max(np.abs(x - log_coefficients(G0)))) == math.log(2.5)
    guard = ModelGuard(G0, KP, KI, T)
    assert guard.check(at) == (G0, "")
    assert guard.check(PlantModel("beyond", G0.b1 * 2.5 * (1 + 1e-12), G0.b0, G0.a1,
                                  G0.a0)) == (None, "envelope")


def test_a_candidate_exactly_at_the_nugap_bound_is_accepted():
    """``max_nugap`` is inclusive: the bound set to the candidate's own nu-gap to G0 accepts
    it; the next float below refuses it as "nugap"."""
    from cosim.design.gap import nugap_second_order

    truth = scaled(G0, b=1.05)
    candidate = fed_guard(truth).accept(truth)
    assert candidate is not None
    gap = float(nugap_second_order(candidate.b1, candidate.b0, candidate.a1, candidate.a0, G0))
    at = fed_guard(truth, GuardSettings(max_nugap=gap)).accept(truth)
    assert at is not None and (at.b1, at.b0, at.a1, at.a0) == (
        candidate.b1, candidate.b0, candidate.a1, candidate.a0)
    below = fed_guard(truth, GuardSettings(max_nugap=float(np.nextafter(gap, 0.0))))
    assert below.accept(truth) is None and below.refusals["nugap"] == 1


def test_a_nugap_that_cannot_be_computed_is_a_refusal_not_a_crash(monkeypatch):
    import cosim.design.gap as gap_module

    def failing(*args, **kwargs):
        raise ArithmeticError("no nu-gap")

    truth = scaled(G0, b=1.05)
    guard = fed_guard(truth, GuardSettings(max_nugap=0.5))
    monkeypatch.setattr(gap_module, "nugap_second_order", failing)
    assert guard.check(truth) == (None, "nugap")


def test_each_accepted_update_is_counted():
    """A gain 10 % off: the trust region takes it in two accepted steps (b1 +2.8 %, +3.0 %),
    then the model in use is close enough (the third is no update)."""
    truth = scaled(G0, b=1.1)
    guard = fed_guard(truth)
    first, second = guard.accept(truth), guard.accept(truth)
    assert first is not None and second is not None and second is not first
    assert G0.b1 < first.b1 < second.b1 <= truth.b1 * 1.001
    assert guard.accepted_count == 2 and guard.rejected_count == 0


# ----------------------------------------------------------------------------------------------
# Defaults and the window's feeds


def test_the_guard_s_default_sample_time_is_one_millisecond():
    """ModelGuard(nominal, kp, ki) without T: the 1 ms guard, the same update on the same rows."""
    truth = scaled(G0, b=1.05)
    explicit, default = fed_guard(truth), fed_guard(truth, guard=ModelGuard(G0, KP, KI))
    assert default.sample_time_s == 1e-3
    got, want = default.accept(truth), explicit.accept(truth)
    assert got is not None and (got.b1, got.b0, got.a1, got.a0) == (want.b1, want.b0, want.a1,
                                                                   want.a0)


def test_recent_data_defaults_are_the_guard_s():
    """RecentData(): 200 rows, low-pass 200 rad/s at T = 1 ms (alpha = exp(-0.2)): the same
    window as the guard's default one, fed the same rows."""
    default, guards = RecentData(), ModelGuard(G0, KP, KI, T).recent
    assert default.window_rows == 200 and default.alpha == math.exp(-0.2)
    rng = np.random.default_rng(5)
    for y_um, v_volt in rng.normal(size=(230, 2)):
        default.observe(float(y_um), float(v_volt))
        guards.observe(float(y_um), float(v_volt))
    np.testing.assert_array_equal(default.gram(), guards.gram())


def test_the_guard_s_window_low_passes_at_the_guard_s_sample_time():
    """At T = 0.5 ms the window's filter is exp(-lowpass T) = exp(-0.1) (scipy's lfilter of the
    same rows here), not the 1 ms default's."""
    from scipy import signal

    guard = ModelGuard(G0, KP, KI, 5e-4)
    assert guard.recent.alpha == math.exp(-200.0 * 5e-4)
    k = np.arange(60)
    y_um, v_volt = np.sin(0.3 * k), np.cos(0.2 * k)
    for y, v in zip(y_um, v_volt):
        guard.observe_row(float(y), float(v))
    a = math.exp(-0.1)
    yf, vf = (signal.lfilter([1.0 - a], [1.0, -a], x) for x in (y_um, v_volt))
    rows = 30
    regression = np.column_stack([yf[2:], yf[1:-1], yf[:-2], vf[1:-1], vf[:-2]])[-rows:]
    np.testing.assert_allclose(guard.recent.gram(rows), regression.T @ regression,
                               rtol=1e-12, atol=1e-12)


def test_observe_row_feeds_the_guard_s_window_complete_rows():
    """guard.observe_row(y(t_k), v(t_k)) is the window's own observe_row: the same Gram as the
    master's lagged feed observe(y(t_k), v(t_k-1))."""
    rng = np.random.default_rng(9)
    rows = rng.normal(size=(250, 2))
    lagged, complete = ModelGuard(G0, KP, KI, T), ModelGuard(G0, KP, KI, T)
    v_prev = 0.0
    for y_um, v_volt in rows:
        lagged.observe(float(y_um), v_prev)
        v_prev = float(v_volt)
    for y_um, v_volt in rows[:-1]:
        complete.observe_row(float(y_um), float(v_volt))
    assert complete.recent.rows == lagged.recent.rows == 249
    np.testing.assert_array_equal(complete.recent.gram(), lagged.recent.gram())


def test_the_window_is_ready_once_it_holds_window_rows_regression_rows():
    """A regression row needs two lags: window_rows + 2 samples make the window ready, one
    fewer does not; reset empties it again."""
    data = RecentData(window_rows=20)
    assert data.rows == 0 and not data.ready
    for k in range(21):
        data.observe_row(1.0 + k, 0.5)
    assert data.rows == 21 and not data.ready
    data.observe_row(22.0, 0.5)
    assert data.rows == 22 and data.ready
    data.reset()
    assert data.rows == 0 and not data.ready
    np.testing.assert_array_equal(data.gram(), np.zeros((5, 5)))
