"""PI reduction: exact step responses two ways, recovery of a known PI, the three designs."""


import control
import numpy as np
import pytest

from cosim.design.inputs import load_design_inputs
from cosim.design.loopshaping import design_loop_shaping
from cosim.plant.data import load_plant_set
from cosim.design.reduction import (
    controller_step_response,
    modal_step_responses,
    pi_closed_loop_matrices,
    pi_step_fit,
    reduce_to_pi,
    step_responses,
)
from mutation_stats import shared_unless_stats_run


def test_modal_and_time_stepping_step_responses_agree_with_python_control():
    g0 = load_plant_set().nominal
    kp, ki = np.array([0.0715, 0.0407, 0.0232]), np.array([24.2909, 7.2924, 2.9655])
    a, b, c = pi_closed_loop_matrices(g0, kp, ki)
    dt, n = 2.5e-4, 800
    stepped = step_responses(a, b, c, 0.0, dt, n)
    modal, ok = modal_step_responses(a, b, c, dt * np.arange(n + 1))
    assert ok.all()
    np.testing.assert_allclose(modal, stepped, atol=1e-10)
    for i in range(3):
        loop = control.feedback(g0.tf() * control.tf([kp[i], ki[i]], [1, 0]), 1)
        reference = control.step_response(loop, dt * np.arange(n + 1)).outputs
        np.testing.assert_allclose(stepped[i], reference, atol=1e-8)


def test_a_pi_controller_is_reduced_to_itself():
    g0 = load_plant_set().nominal
    reduced = reduce_to_pi(g0, control.tf([0.0407, 7.2924], [1, 0]), seed=3)
    assert reduced.kp == pytest.approx(0.0407, rel=1e-4)
    assert reduced.ki == pytest.approx(7.2924, rel=1e-4)
    assert reduced.fit_rms_rel < 1e-6


def _reduce_all():
    g0 = load_plant_set().nominal
    out = {}
    for character, weight in load_design_inputs().weights.items():
        design = design_loop_shaping(g0, weight)
        out[character] = (design, reduce_to_pi(g0, design.controller, seed=0))
    return out


@pytest.fixture(scope="module")
def _reductions_once():
    return _reduce_all()


@pytest.fixture
def reductions(request):
    """The three designs and their reductions (seed 0), made once for the module (made for each
    test in mutmut's stats run: ``tests/mutation_stats.py``)."""
    return shared_unless_stats_run(request, "_reductions_once", _reduce_all)


def test_reduced_pis_fit_their_controllers_and_keep_the_characters(reductions):
    g0 = load_plant_set().nominal
    for design, reduced in reductions.values():
        assert 0 <= reduced.fit_rms_rel < 0.03
        # the fit figure is what it says: recompute it from python-control's step responses
        t = reduced.dt_s * np.arange(int(round(reduced.horizon_s / reduced.dt_s)) + 1)
        y_k = control.step_response(control.feedback(g0.tf() * design.controller, 1), t).outputs
        y_pi = control.step_response(
            control.feedback(g0.tf() * control.tf([reduced.kp, reduced.ki], [1, 0]), 1), t
        ).outputs
        # python-control's route through the near-optimal 6th-order K's loop agrees to ~4e-5
        assert np.sqrt(np.mean((y_pi - y_k) ** 2)) == pytest.approx(reduced.fit_rms_rel, rel=1e-4)
    ki = [reductions[c][1].ki for c in "fms"]
    assert ki[0] > ki[1] > ki[2]


def test_reduced_pis_have_positive_gains_and_follow_k_better_than_the_published(reductions):
    g0 = load_plant_set().nominal
    published = load_design_inputs().published_pi
    for character, (design, reduced) in reductions.items():
        assert reduced.kp > 1e-3 and reduced.ki > 0.1  # not at a bound: kp is searched in (-1, 1)
        p = published[character]
        assert reduced.fit_rms_rel <= pi_step_fit(g0, design.controller, p.kp, p.ki)
        assert pi_step_fit(g0, design.controller, reduced.kp, reduced.ki) == pytest.approx(
            reduced.fit_rms_rel, rel=1e-9)


def test_at_gamma_1_1_the_smooth_k_has_no_pi_with_positive_kp():
    """The cause of the old degenerate reduction (kp = 0 at its bound): the K itself."""
    g0 = load_plant_set().nominal
    design = design_loop_shaping(g0, load_design_inputs().weights["s"], 1.1)
    assert reduce_to_pi(g0, design.controller, seed=0).kp < 0


def test_reduction_is_deterministic_for_a_seed(reductions):
    g0 = load_plant_set().nominal
    design, first = reductions["m"]
    again = reduce_to_pi(g0, design.controller, seed=0)
    assert (again.kp, again.ki, again.fit_rms_rel) == (first.kp, first.ki, first.fit_rms_rel)
    k_step = controller_step_response(g0, design.controller, 1e-3, 10)
    assert k_step[0] == 0.0 and np.all(np.diff(k_step) >= 0)


def _triple_pole_gains(plant):
    """kp, ki that put all three closed-loop poles at one point -p: matching
    s^3 + (a1 + b1 kp) s^2 + (a0 + b0 kp + b1 ki) s + b0 ki = (s + p)^3 gives kp = (3p - a1)/b1,
    ki = p^3/b0 and the cubic (b1/b0) p^3 - 3 p^2 + (3 b0/b1) p + a0 - b0 a1/b1 = 0 for p."""
    b1, b0, a1, a0 = plant.b1, plant.b0, plant.a1, plant.a0
    roots = np.roots([b1 / b0, -3.0, 3.0 * b0 / b1, a0 - b0 * a1 / b1])
    p = max(r.real for r in roots if abs(r.imag) < 1e-9 and (3 * r.real - a1) / b1 > 0)
    return (3 * p - a1) / b1, p**3 / b0, p


def test_step_fit_error_redoes_defective_rows_and_prices_unstable_ones():
    """Four gain pairs on G0 against python-control's step response of the published medium PI:
    that PI itself (fit 0), a pair with a triple closed-loop pole at -182 rad/s (its
    eigenvectors are parallel, so the modal form, ~1e-6 off there, is not used and the row is
    stepped in time: its fit is python-control's RMS difference, and its fit to python-control's
    own response of that loop is 0 to 1e-10), ki = 0 (a pole at s = 0 exactly: the integral of
    the P loop's steady error grows without bound) and ki = -0.1 V/(um s) (a pole at
    +0.55 rad/s, growing slowly over the 0.5 s): both unstable ones cost exactly 1e6."""
    from cosim.design.reduction import step_fit_error

    g0 = load_plant_set().nominal
    dt, n = 2.5e-4, 2000
    t = dt * np.arange(n + 1)
    kp3, ki3, p = _triple_pole_gains(g0)
    loop3 = control.feedback(g0.tf() * control.tf([kp3, ki3], [1, 0]), 1)
    np.testing.assert_allclose(loop3.poles(), -p, rtol=1e-4)
    target = control.step_response(
        control.feedback(g0.tf() * control.tf([0.0407, 7.2924], [1, 0]), 1), t).outputs
    y3 = control.step_response(loop3, t).outputs
    unstable = control.feedback(g0.tf() * control.tf([0.04, -0.1], [1, 0]), 1).poles()
    assert 0 < np.max(unstable.real) < 1  # slightly unstable: a growth rate below 1/s
    cost = step_fit_error(g0, [0.0407, kp3, 0.04, 0.04], [7.2924, ki3, 0.0, -0.1], target, dt)
    assert cost[0] < 1e-9
    assert cost[1] == pytest.approx(np.sqrt(np.mean((y3 - target) ** 2)), rel=1e-6)
    assert cost[2] == 1e6 and cost[3] == 1e6
    assert step_fit_error(g0, [0.0407, kp3], [7.2924, ki3], y3, dt)[1] < 1e-10


def test_an_unstable_pair_costs_1e6_when_floating_point_faults_raise():
    """cosim design computes under np.errstate(over="raise"): a pair whose loop grows fast
    (kp = -1 on a stage of b0 = 1e9 um/(V s^2), a pole at +3e4 rad/s) overflowed in the square
    of its step difference, and the design of such a stage failed "numerically" in the first
    generation of the search; it costs 1e6 beside a stable pair's fit, as without the faults."""
    from cosim.design.reduction import step_fit_error
    from cosim.plant.data import PlantModel

    stage = PlantModel(name="N0", b1=1e3, b0=1e9, a1=3e3, a0=4.5e6)
    target = np.zeros(2001)
    quiet = step_fit_error(stage, [-1.0, 0.001], [200.0, 1.0], target, 2.5e-4)
    with np.errstate(over="raise", invalid="raise", divide="raise"):
        cost = step_fit_error(stage, [-1.0, 0.001], [200.0, 1.0], target, 2.5e-4)
    assert cost[0] == 1e6 and 0 < cost[1] < 1e6
    np.testing.assert_array_equal(cost, quiet)


def test_modal_form_marks_what_it_cannot_compute_and_takes_a_row_per_output():
    """The modal form's ok mask: a stable row True beside a pole at s = 0 exactly (ki = 0), a
    slowly unstable row (ki < 0) and a triple pole, all False, the stable row computed right in
    their company, without a warning of their divisions; with one output row per gain pair (here
    the integral of the error, c = (0, 0, 1)) it matches python-control's response of that
    output."""
    import warnings

    g0 = load_plant_set().nominal
    kp3, ki3, _ = _triple_pole_gains(g0)
    a, b, c = pi_closed_loop_matrices(g0, [0.0407, 0.04, 0.04, kp3], [7.2924, 0.0, -0.1, ki3])
    t = 2.5e-4 * np.arange(801)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        y, ok = modal_step_responses(a, b, c, t)
    assert ok.tolist() == [True, False, False, False]
    loop = control.feedback(g0.tf() * control.tf([0.0407, 7.2924], [1, 0]), 1)
    np.testing.assert_allclose(y[0], control.step_response(loop, t).outputs, atol=1e-8)
    integral = np.array([0.0, 0.0, 1.0])
    per_row = np.vstack([c, integral])
    y2, ok2 = modal_step_responses(a[[0, 0]], b[[0, 0]], per_row, t)
    assert ok2.all()
    np.testing.assert_allclose(y2[0], y[0], atol=1e-12)
    reference = control.step_response(control.ss(a[0], b[0][:, None], integral[None], 0), t)
    np.testing.assert_allclose(y2[1], reference.outputs, atol=1e-10)


def test_time_stepping_carries_the_direct_term_and_overflows_quietly():
    """step_responses with D = 1: (s + 2)/(s + 1) steps from 1 to 2 as 2 - e^-t (python-control
    agrees); an unstable row (a mode at +10 1/s, dt = 1 s) overflows to inf without a warning,
    beside a stable row that stays exact."""
    import warnings

    t = 0.05 * np.arange(41)
    biproper = control.ss([[-1.0]], [[1.0]], [[1.0]], [[1.0]])
    y = step_responses(np.array([[[-1.0]]]), np.array([[1.0]]), np.array([1.0]), 1.0, 0.05, 40)
    np.testing.assert_allclose(y[0], 2.0 - np.exp(-t), atol=1e-13)
    np.testing.assert_allclose(y[0], control.step_response(biproper, t).outputs, atol=1e-12)
    a = np.array([[[10.0, 0.0], [0.0, -1.0]], [[-1.0, 0.0], [0.0, -2.0]]])
    b = np.ones((2, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = step_responses(a, b, np.array([1.0, 0.0]), 0.0, 1.0, 100)
    assert not np.isfinite(out[0, -1])
    np.testing.assert_allclose(out[1], 1.0 - np.exp(-np.arange(101.0)), atol=1e-12)


def test_the_search_ends_at_a_minimum_and_defaults_to_seed_0(reductions):
    """The reduction's differential evolution converges: Nelder-Mead (another optimiser) started
    at the reduced f and m PIs finds no fit lower by more than 1e-7 relative; and without a seed
    the reduction is that of seed 0, which it records."""
    from scipy.optimize import minimize

    from cosim.design.reduction import step_fit_error

    g0 = load_plant_set().nominal
    for character in "fm":
        design, reduced = reductions[character]
        n = int(round(reduced.horizon_s / reduced.dt_s))
        target = controller_step_response(g0, design.controller, reduced.dt_s, n)
        found = minimize(lambda x: step_fit_error(g0, x[0], x[1], target, reduced.dt_s)[0],
                         [reduced.kp, reduced.ki], method="Nelder-Mead",
                         options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 400})
        assert found.fun >= reduced.fit_rms_rel * (1 - 1e-7)
    design, seeded = reductions["m"]
    default = reduce_to_pi(g0, design.controller)
    assert default == seeded and default.seed == 0


def test_pi_step_fit_samples_the_controller_at_the_step_it_is_given():
    """pi_step_fit at a dt_s other than the default: the controller's response is sampled at
    that dt_s too (one sampled at the default 0.25 ms would be compared with the PI's at 0.5
    ms, a fit of a PI on itself far from 0); the figure equals the RMS step difference computed
    here with python-control."""
    g0 = load_plant_set().nominal
    k = control.tf([0.0407, 7.2924], [1, 0])
    dt, horizon = 5e-4, 0.25
    assert pi_step_fit(g0, k, 0.0407, 7.2924, horizon_s=horizon, dt_s=dt) < 1e-9
    t = dt * np.arange(int(round(horizon / dt)) + 1)

    def step(kp, ki):
        loop = control.feedback(g0.tf() * control.tf([kp, ki], [1, 0]), 1)
        return np.asarray(control.step_response(loop, t).outputs)

    expected = float(np.sqrt(np.mean((step(0.0715, 24.2909) - step(0.0407, 7.2924)) ** 2)))
    assert expected > 1e-2
    assert pi_step_fit(g0, k, 0.0715, 24.2909, horizon_s=horizon, dt_s=dt) == pytest.approx(
        expected, rel=1e-6)


def test_the_search_keeps_within_the_bounds_it_is_given():
    """kp_bounds and ki_bounds reach the optimiser: a PI (0.0407, 7.2924) fitted within kp in
    [0.1, 1] (ki free) ends with kp in that box, and within ki in [0, 5] (kp free) with ki in
    that one, not at the PI itself (which the default box holds)."""
    g0 = load_plant_set().nominal
    k = control.tf([0.0407, 7.2924], [1, 0])
    by_kp = reduce_to_pi(g0, k, seed=3, maxiter=15, kp_bounds=(0.1, 1.0))
    assert 0.1 <= by_kp.kp <= 1.0 and by_kp.fit_rms_rel > 1e-3
    by_ki = reduce_to_pi(g0, k, seed=3, maxiter=15, ki_bounds=(0.0, 5.0))
    assert 0.0 <= by_ki.ki <= 5.0 and by_ki.fit_rms_rel > 1e-3


def test_the_reduced_pi_is_the_optimums_not_the_searchs():
    """The fit is so flat around its optimum that the evolution's last population stopped at a
    point that moved with the seed (kp 0.0853017 from seed 0, 0.0853021 from seed 1): refined,
    any seed gives the same gains to the six digits design.json keeps."""
    g0 = load_plant_set().nominal
    k = design_loop_shaping(g0, load_design_inputs().weights["f"]).controller
    seed0, seed1 = (reduce_to_pi(g0, k, seed=seed) for seed in (0, 1))
    assert f"{seed0.kp:.6g} {seed0.ki:.6g}" == f"{seed1.kp:.6g} {seed1.ki:.6g}"
    assert seed0.kp == pytest.approx(seed1.kp, rel=1e-7)
    assert seed0.ki == pytest.approx(seed1.ki, rel=1e-7)


@pytest.mark.parametrize("kp, ki, expected", [
    (0.05, 29.0, []),
    (-1.0, 29.0, [("kp", -1.0)]),
    (0.05, 200.0, [("ki", 200.0)]),
    (0.05, 200.0 - 1e-4, [("ki", 200.0 - 1e-4)]),  # within 1e-6 of the box's width
    (0.05, 200.0 - 1e-3, []),
    (1.0, 0.0, [("kp", 1.0), ("ki", 0.0)]),
])
def test_a_gain_on_an_edge_of_the_search_box_is_named(kp, ki, expected):
    from cosim.design.reduction import PIReduction

    reduction = PIReduction(kp=kp, ki=ki, fit_rms_rel=0.01, horizon_s=0.5, dt_s=2.5e-4, seed=0)
    assert [(name, value) for name, value, _ in reduction.gains_on_bounds()] == expected


def test_the_reduction_keeps_the_box_it_searched():
    """The box travels with the result: the edge is judged on the box the search used."""
    from cosim.design.reduction import reduce_to_pi

    g0 = load_plant_set().nominal
    design = design_loop_shaping(g0, load_design_inputs().weights["m"])  # its ki is 8.23
    reduced = reduce_to_pi(g0, design.controller, ki_bounds=(0.0, 5.0), maxiter=20)
    assert reduced.ki_bounds == (0.0, 5.0)
    assert [(name, bounds) for name, _, bounds in reduced.gains_on_bounds()] == [("ki", (0.0, 5.0))]
