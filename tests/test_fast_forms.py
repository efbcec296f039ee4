"""The accepted-estimate path's fast forms equal their reference forms on many random plants.

The model-update path (guard check, adaptation, predictor rebuild, Cpre redesign) was made
cheaper without changing a single output byte: the fast forms do the same floating-point
operations on the same values, vectorised or cached.  These tests hold each to its reference
form (the row-by-row or uncached computation), exactly (bit for bit, stronger than 1e-12).
"""

import math

import numpy as np
import pytest

from cosim.estimators.guard import (_FD, _OFFSETS_AND_ZERO, ModelGuard, _from_log,
                                    bank_within_radius, log_coefficients)
from cosim.loop.controllers import (PrecompensatorBank, PrecompensatorDesign,
                                    _first_order_maps, _first_order_maps_reference,
                                    pi_state_space)
from cosim.loop.supervisor import (closed_loop_matrices, closed_loop_matrices_reference,
                                   discrete_arx)
from cosim.plant.data import PlantModel, load_plant_set

T = 1e-3
G0 = load_plant_set().nominal
KP = [0.0715, 0.0407, 0.0232]
KI = [24.2909, 7.2924, 2.9655]


def random_plant(rng, name="random", spread=0.4):
    """G0 with each coefficient scaled by exp(N(0, spread)) (complex poles included)."""
    scale = np.exp(rng.normal(scale=spread, size=4))
    return PlantModel(name, G0.b1 * scale[0], G0.b0 * scale[1], G0.a1 * scale[2],
                      G0.a0 * scale[3])


def assert_equal_arrays(fast, reference):
    for a, b in zip(fast, reference):
        assert a.shape == b.shape
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_closed_loop_matrices_equal_the_per_controller_form(integrator):
    rng = np.random.default_rng(13)
    for _ in range(200):
        plant = random_plant(rng)
        kp = KP * np.exp(rng.normal(scale=0.5, size=3))
        ki = KI * np.exp(rng.normal(scale=0.5, size=3))
        pi = pi_state_space(kp, ki, T, integrator)
        arx = discrete_arx(plant, T)
        assert_equal_arrays(closed_loop_matrices(arx, *pi),
                            closed_loop_matrices_reference(arx, *pi))


def test_first_order_maps_equal_the_row_by_row_form():
    rng = np.random.default_rng(14)
    for length in (1, 2, 3, 21, 81):
        for _ in range(50):
            n0, n1, d1 = rng.normal(size=3)
            assert_equal_arrays(_first_order_maps(n0, n1, d1, length),
                                _first_order_maps_reference(n0, n1, d1, length))


def test_a_shared_precompensator_bank_equals_one_built_per_controller():
    """The shared bank discretises its one design once; copies of it give the same filters."""
    rng = np.random.default_rng(15)
    for _ in range(20):
        design = PrecompensatorDesign(k=float(rng.uniform(0.5, 2)),
                                      b_rad_s=float(rng.uniform(10, 1e4)), a_rad_s=1e4)
        shared = PrecompensatorBank(lambda m, kp, ki: [design] * 3, 2.0, T, 20)
        copies = PrecompensatorBank(
            lambda m, kp, ki: [PrecompensatorDesign(design.k, design.b_rad_s, design.a_rad_s)
                               for _ in range(3)], 2.0, T, 20)
        for bank in (shared, copies):
            bank.set_model(G0, KP, KI)
        assert shared._coefficients == copies._coefficients  # noqa: SLF001
        for a, b in zip(shared._input_maps + shared._state_maps,  # noqa: SLF001
                        copies._input_maps + copies._state_maps):  # noqa: SLF001
            np.testing.assert_array_equal(a, b)
        r = rng.normal(size=200)
        out = [[bank.filter_ahead(r[k: k + 21]).copy() for k in range(150)]
               for bank in (shared, copies)]
        np.testing.assert_array_equal(np.array(out[0]), np.array(out[1]))


def reference_check(guard: ModelGuard, model: PlantModel):
    """The guard's check computed from scratch at every call (nothing cached): the form the
    cached :meth:`ModelGuard.check` must equal."""
    s = guard.settings
    x = guard._physical(model)  # noqa: SLF001
    if x is None:
        return None, "physical"
    if np.any(np.abs(x - guard._x0) > guard._envelope):  # noqa: SLF001
        return None, "envelope"
    x_used = log_coefficients(guard.last_good)
    if np.max(np.abs(x - x_used)) < s.min_change_log:
        return guard.last_good, ""
    c = guard._coefficients(x_used + _OFFSETS_AND_ZERO, T)  # noqa: SLF001
    jac = ((c[:4] - c[4:8]) / (2 * _FD)).T
    full = s.window_rows
    windows = [full] + ([full // 2, full // 4] if guard.recent.rows >= full + 2 else [])
    supported = None
    for rows in windows:
        gram = guard._window_gram(rows)  # noqa: SLF001
        floor = guard._floor * rows / full  # noqa: SLF001
        error_used = float(c[8] @ gram @ c[8])
        change, informed = guard.informed_change(gram, x_used, x - x_used, jac, floor, count=True)
        if rows == full:
            first = (error_used, gram, informed)
        elif informed < first[2] or not (error_used * (first[1][0, 0] - gram[0, 0])
                                         > s.change_ratio * gram[0, 0]
                                         * max(first[0] - error_used, 0.0)):
            break
        x_new = x_used + np.clip(change, -guard._steps, guard._steps)  # noqa: SLF001
        if np.max(np.abs(x_new - x_used)) < s.min_change_log:
            if rows == full:
                return guard.last_good, ""
            continue
        if guard._error(gram, x_new) + floor <= error_used:  # noqa: SLF001
            supported = x_new
            break
    if supported is None:
        return None, "data"
    x = supported
    candidate = _from_log(x, model.name)
    gains = [guard._adapt(p, i, guard.nominal, candidate)  # noqa: SLF001
             for p, i in zip(guard._kp0, guard._ki0)]  # noqa: SLF001
    kp, ki = [g[0] for g in gains], [g[1] for g in gains]
    if not all(math.isfinite(v) and v > 0.0 for v in kp + ki):
        return None, "bank"
    if not all(bank_within_radius(m, kp, ki, T, s.closed_loop_radius_max)
               for m in (candidate, guard.last_good)):
        return None, "bank"
    return candidate, ""


def test_the_cached_guard_check_equals_the_check_from_scratch():
    """On random plants driven by random steps, each estimate (near the truth, or far off) is
    checked both ways; accepted ones become the model in use, so the cache is renewed often."""
    rng = np.random.default_rng(16)
    reasons = set()
    for trial in range(12):
        truth = random_plant(rng, spread=0.3)
        guard = ModelGuard(G0, KP, KI, T)
        a1d, a2d, b1d, b2d = discrete_arx(truth, T)
        y = [0.0, 0.0]
        v = np.repeat(rng.uniform(-1.0, 2.0, 40), 25) + rng.normal(scale=0.05, size=1000)
        for k in range(1, 1000):
            y.append(-a1d * y[-1] - a2d * y[-2] + b1d * v[k - 1] + b2d * v[k - 2])
            guard.observe(y[-1] + rng.normal(scale=1e-3), float(v[k - 1]))
            if k % 10 or k < 250:
                continue
            estimate = random_plant(rng, spread=0.02) if rng.random() < 0.3 else PlantModel(
                "near", *(np.array([truth.b1, truth.b0, truth.a1, truth.a0])
                          * np.exp(rng.normal(scale=0.01, size=4))))
            expected, expected_reason = reference_check(guard, estimate)
            got, reason = guard.check(estimate)
            assert reason == expected_reason
            reasons.add(reason)
            if expected is None:
                assert got is None
                continue
            assert (got.b1, got.b0, got.a1, got.a0) == (expected.b1, expected.b0, expected.a1,
                                                        expected.a0)
            guard.accept(estimate)
        assert guard.accepted_count > 0, trial
    assert "" in reasons and len(reasons) >= 2  # both accepted and refused estimates were seen


def equation_error_coefficients_reference(x, sample_time_s):
    """The ZOH equation-error coefficients with every selection made elementwise (the form
    before the all-real and all-nonzero shortcuts)."""
    b1, b0, a1, a0 = np.moveaxis(np.exp(np.asarray(x, float)), -1, 0)
    t = sample_time_s
    disc = a1 * a1 / 4.0 - a0
    w = np.sqrt(np.abs(disc))
    wt = w * t
    real = disc >= 0.0
    cosine = np.where(real, np.cosh(wt), np.cos(wt))
    sine = np.where(real, np.sinh(wt), np.sin(wt))
    s_over_w = np.where(wt > 1e-8, sine / np.where(w > 0.0, w, 1.0), t)
    decay = np.exp(-a1 * t / 2.0)
    p11 = decay * (cosine - a1 / 2.0 * s_over_w)
    p12 = decay * s_over_w
    p21 = -a0 * decay * s_over_w
    p22 = decay * (cosine + a1 / 2.0 * s_over_w)
    q1 = (p11 - 1.0) * b1 + p12 * b0
    q2 = p21 * b1 + (p22 - 1.0) * b0
    g1 = -q2 / a0
    g2 = q1 - a1 / a0 * q2
    a1d = -(p11 + p22)
    a2d = p11 * p22 - p12 * p21
    return np.stack([np.ones_like(a1d), a1d, a2d, -g1, -(p12 * g2 - p22 * g1)], axis=-1)


def test_equation_error_coefficients_equal_the_elementwise_form():
    """All-real batches (the shortcut), mixed and all-complex ones, and repeated poles."""
    from cosim.estimators.kalman import equation_error_coefficients

    rng = np.random.default_rng(17)
    x0 = np.log([G0.b1, G0.b0, G0.a1, G0.a0])
    critical = x0.copy()
    critical[3] = np.log(np.exp(x0[2]) ** 2 / 4.0)  # a0 = a1^2 / 4: one double pole
    for spread in (0.01, 0.3, 1.5):
        for _ in range(50):
            x = x0 + rng.normal(scale=spread, size=(9, 4))
            x[rng.random(9) < 0.2] = critical
            np.testing.assert_array_equal(equation_error_coefficients(x, T),
                                          equation_error_coefficients_reference(x, T))
            np.testing.assert_array_equal(equation_error_coefficients(x[0], T),
                                          equation_error_coefficients_reference(x[0], T))


def test_the_window_gram_equals_the_column_stack_form():
    """RecentData.gram fills a reused buffer; the Gram of the column_stack of the same lags
    (the earlier form) must be equal to the bit: before the window fills, and as it wraps.
    The window is kept here independently of RecentData's ring buffer (the rows low-passed as
    the docstring says, zeros before the first ones), so a buffer that loses or misplaces rows
    cannot check itself."""
    from cosim.estimators.guard import RecentData

    rng = np.random.default_rng(21)
    recent = RecentData(window_rows=50)
    size = recent.window_rows + 2
    a = math.exp(-200.0 * T)  # the default low-pass, 200 rad/s at 1 ms
    rows_seen = [(0.0, 0.0)] * size  # the missing rows of a window not yet full are zeros
    yf = vf = 0.0
    pending = None
    checked = 0
    for k in range(400):
        y_um, v_volt = float(rng.normal(scale=5.0)), float(rng.uniform(-1.0, 2.0))
        recent.observe(y_um, v_volt)
        if pending is not None:  # observe(y(t_k), v(t_k-1)) completes the row (y(t_k-1), v)
            yf = a * yf + (1.0 - a) * pending
            vf = a * vf + (1.0 - a) * v_volt
            rows_seen.append((yf, vf))
        pending = y_um
        if k % 7:
            continue
        window = np.array(rows_seen[-size:])
        for rows in (None, 25, 12):  # the whole window, its newest half and quarter
            w = window if rows is None else window[recent.window_rows - rows:]
            y, v = w[:, 0], w[:, 1]
            regression = np.column_stack([y[2:], y[1:-1], y[:-2], v[1:-1], v[:-2]])
            np.testing.assert_array_equal(recent.gram(rows), regression.T @ regression)
        checked += 1
    assert checked > 50 and recent.rows > 3 * recent.window_rows
    assert recent.rows == len(rows_seen) - size
