"""Glover-McFarlane loop shaping: eps_max two ways, the central controller's margin, errors."""


import control
import numpy as np
import pytest

from cosim.design.adaptation import hankel_singular_values
from cosim.design.inputs import CHARACTERS, LoopShapingWeight, load_design_inputs
from cosim.design.hinf import stability_margin
from cosim.design.loopshaping import (
    DEFAULT_GAMMA_FACTOR,
    GammaError,
    ShapingError,
    central_controller,
    design_loop_shaping,
    ncf_riccati,
    optimal_gamma,
    shaped_plant,
)
from cosim.plant.data import PlantModel, load_plant_set
from mutation_stats import shared_unless_stats_run


def _design_all():
    g0 = load_plant_set().nominal
    return {c: design_loop_shaping(g0, w) for c, w in load_design_inputs().weights.items()}


@pytest.fixture(scope="module")
def _designs_once():
    return _design_all()


@pytest.fixture
def designs(request):
    """The three designs, made once for the module and shared by its tests (made for each test
    in mutmut's stats run: ``tests/mutation_stats.py``)."""
    return shared_unless_stats_run(request, "_designs_once", _design_all)


@pytest.mark.parametrize("character", CHARACTERS)
def test_eps_max_equals_hankel_norm_formula(designs, character):
    # Independent route: eps_max = sqrt(1 - ||[N M]||_H^2) for the normalised left coprime
    # factors [N M] = (A + H C, [B H], C, [0 I]), H = -Z C' (filter Riccati only).
    gs = designs[character].shaped_plant
    a, b, c = (np.asarray(m) for m in (gs.A, gs.B, gs.C))
    _, z = ncf_riccati(a, b, c)
    h = -z @ c.T
    hankel = hankel_singular_values(a + h @ c, np.hstack([b, h]), c)[0]
    assert designs[character].eps_max == pytest.approx(np.sqrt(1 - hankel**2), rel=1e-9)


@pytest.mark.parametrize("character", CHARACTERS)
def test_central_controller_margin_between_guarantee_and_optimum(designs, character):
    d = designs[character]
    assert d.gamma == pytest.approx(DEFAULT_GAMMA_FACTOR * d.gamma_min)
    assert 1 / d.gamma - 1e-12 <= d.b_shaped <= d.eps_max + 1e-12
    assert 0 < d.b < d.b_shaped  # the margin on G0 with K = W Kbar is smaller (docs/method.md §2)
    assert d.controller_order == 6
    loop = control.feedback(d.shaped_plant * d.controller_shaped, 1)
    assert np.max(loop.poles().real) < 0
    plant_loop = control.feedback(load_plant_set().nominal.tf() * d.controller, 1)
    assert np.max(plant_loop.poles().real) < 0


def test_near_optimal_central_controller_attains_one_over_gamma():
    g0 = load_plant_set().nominal
    for weight in load_design_inputs().weights.values():
        gs = shaped_plant(g0, weight)
        x, z = ncf_riccati(gs.A, gs.B, gs.C)
        gamma = 1.0001 * optimal_gamma(x, z)
        b = stability_margin(gs, central_controller(gs, gamma, x, z))
        assert b == pytest.approx(1 / gamma, abs=1e-6)


def test_riccati_solutions_satisfy_their_equations(designs):
    gs = designs["f"].shaped_plant
    a, b, c = (np.asarray(m) for m in (gs.A, gs.B, gs.C))
    assert np.any(np.abs(np.linalg.eigvals(a)) < 1e-9)  # the weight's integrator
    x, z = ncf_riccati(a, b, c)
    np.testing.assert_allclose(a.T @ x + x @ a - x @ b @ b.T @ x + c.T @ c, 0, atol=1e-6 * np.abs(x).max())
    np.testing.assert_allclose(a @ z + z @ a.T - z @ c.T @ c @ z + b @ b.T, 0, atol=1e-6 * np.abs(z).max())
    assert np.max(np.linalg.eigvals(a - b @ b.T @ x).real) < 0
    assert np.max(np.linalg.eigvals(a - z @ c.T @ c).real) < 0


def test_cancellations_are_refused():
    g0 = load_plant_set().nominal
    pole = float(np.roots(g0.den).real.max())
    cancelling = LoopShapingWeight(gain=30.0, zero_rad_s=-pole, pole_rad_s=47.0)
    with pytest.raises(ShapingError, match="cancels the plant pole"):
        shaped_plant(g0, cancelling)
    differentiator = PlantModel("G", 148.9, 0.0, 521.3, 4.5e4)  # zero at s = 0 hides the integrator
    with pytest.raises(ShapingError, match="cancels the weight pole"):
        shaped_plant(differentiator, load_design_inputs().weights["f"])
    with pytest.raises(ShapingError, match="weight is zero"):
        shaped_plant(g0, control.tf([0.0], [1.0, 1.0, 0.0]))


def test_a_plant_zero_within_tolerance_of_the_weights_integrator_is_refused():
    """The cancellation tolerance is 1e-6 relative to max(1, |pole|): a plant zero 5e-7 rad/s
    off the weight's integrator (a pole at 0, whose own magnitude gives no tolerance at all)
    is named as the cancellation it is, not left to the PBH test (which refuses it too, but as
    an unobservable mode at s = 0, hiding its cause)."""
    weight = load_design_inputs().weights["f"]
    near = PlantModel("G", 148.9, 148.9 * 5e-7, 521.3, 4.5e4)  # zero at s = -5e-7
    with pytest.raises(ShapingError, match=r"^plant zero at s = -5e-07 cancels the weight pole "
                                           r"at s = -?0: "):
        shaped_plant(near, weight)


def test_the_pbh_rank_tolerance_scales_with_the_shaped_plants_size():
    """Beyond the cancellation tolerance, a plant zero 1e-5 rad/s off the weight's integrator
    still leaves the mode at s = 0 nearly unobservable; the PBH rank test, its tolerance 1e-9
    relative to ||A|| (about 5e4 here), refuses it, where an absolute 1e-9 would let the design
    go on with a near-hidden integrator.  A zero 1e-3 rad/s off shapes."""
    weight = load_design_inputs().weights["f"]
    with pytest.raises(ShapingError, match=r"^shaped plant G0 W is not detectable: its mode at "
                                           r"s = -?0 is unobservable "):
        shaped_plant(PlantModel("G", 148.9, 148.9 * 1e-5, 521.3, 4.5e4), weight)
    assert shaped_plant(PlantModel("G", 148.9, 148.9 * 1e-3, 521.3, 4.5e4), weight).nstates == 4


def test_refusals_name_the_mode_and_what_was_expected():
    """Each refusal of the shaped plant says what is wrong and what was expected: a weight zero
    within 1e-6 relative of a plant pole (here 5e-7 relative off the slow pole at -109.2 rad/s),
    a plant zero on the weight's integrator, a plant with a cancelled mode of its own
    ((s - 1) / ((s - 1)(s + 2)): the mode at +1 is unobservable in the realisation), a shaped
    plant with direct feedthrough."""
    import re

    g0 = load_plant_set().nominal
    pole = float(np.roots(g0.den).real.max())
    near = LoopShapingWeight(gain=30.0, zero_rad_s=-pole * (1 + 5e-7), pole_rad_s=47.0)
    expected = (f"weight zero at s = {pole:.6g} cancels the plant pole at s = {pole:.6g}: the "
                "shaped plant G0 W has a hidden mode (expected no pole-zero cancellation between "
                "plant and weight)")
    with pytest.raises(ShapingError, match=f"^{re.escape(expected)}$"):
        shaped_plant(g0, near)
    differentiator = PlantModel("G", 148.9, 0.0, 521.3, 4.5e4)
    with pytest.raises(ShapingError, match=r"^plant zero at s = -?0 cancels the weight pole at "
                                           r"s = -?0: the shaped plant G0 W has a hidden mode "
                                           r"\(expected no pole-zero cancellation between plant "
                                           r"and weight\)$"):
        shaped_plant(differentiator, load_design_inputs().weights["f"])
    with pytest.raises(ShapingError, match=r"^the weight is zero: the shaped plant G0 W has no "
                                           r"input \(expected gain > 0\)$"):
        shaped_plant(g0, control.tf([0.0], [1.0, 1.0, 0.0]))
    hidden = control.tf([1.0, -1.0], [1.0, 1.0, -2.0])
    with pytest.raises(ShapingError, match=r"^shaped plant G0 W is not detectable: its mode at "
                                           r"s = 1 is unobservable \(expected every pole with "
                                           r"Re >= 0 to be seen at the output\)$"):
        shaped_plant(hidden, load_design_inputs().weights["f"])
    with pytest.raises(ShapingError, match="^shaped plant G0 W must be strictly proper$"):
        shaped_plant(control.tf([1.0, 3.0], [1.0, 1.0]), control.tf([1.0, 5.0], [1.0, 2.0]))


def test_a_plant_without_zeros_and_transfer_function_inputs_are_accepted():
    """G0's poles over a constant numerator (no zero to cancel the weight's integrator) shape
    without complaint; G0 and W given as transfer functions give the design of the
    PlantModel and LoopShapingWeight, figure for figure."""
    g0 = load_plant_set().nominal
    weight = load_design_inputs().weights["m"]
    no_zeros = control.tf([g0.b0], g0.den)
    assert shaped_plant(no_zeros, weight).nstates == 4
    given = design_loop_shaping(g0, weight)
    as_tf = design_loop_shaping(g0.tf(), weight.tf())
    assert (as_tf.gamma_min, as_tf.b_shaped, as_tf.b) == pytest.approx(
        (given.gamma_min, given.b_shaped, given.b), rel=1e-12)


def test_pbh_check_refuses_unreachable_or_unseen_modes_on_or_right_of_the_axis():
    """The PBH test at each eigenvalue with Re >= 0 (within 1e-9 relative of the axis): a mode at
    +1 reached only through 1e-9 of the input (below the rank tolerance 1e-9 ||A|| = 1e-5 next to
    a mode at -1e4, listed first), the same mode seen through 1e-9 of the output, a mode at s = 0
    exactly, and a lightly damped pair at -1e-8 +- 100j (on the axis within 1e-9 of its
    magnitude); a stable mode neither reached nor seen is accepted."""
    from cosim.design.loopshaping import _check_stabilisable_detectable

    fast_unstable = np.diag([-1e4, 1.0])
    with pytest.raises(ShapingError, match=r"^shaped plant G0 W is not stabilisable: its mode at "
                                           r"s = 1 is uncontrollable \(expected every pole with "
                                           r"Re >= 0 to be reachable from the input\)$"):
        _check_stabilisable_detectable(fast_unstable, np.array([[1.0], [1e-9]]), np.ones((1, 2)))
    with pytest.raises(ShapingError, match=r"^shaped plant G0 W is not detectable: its mode at "
                                           r"s = 1 is unobservable \(expected every pole with "
                                           r"Re >= 0 to be seen at the output\)$"):
        _check_stabilisable_detectable(fast_unstable, np.ones((2, 1)), np.array([[1.0, 1e-9]]))
    with pytest.raises(ShapingError, match="mode at s = 0 is uncontrollable"):
        _check_stabilisable_detectable(np.diag([-2.0, 0.0]), np.array([[1.0], [0.0]]),
                                       np.ones((1, 2)))
    pair = np.zeros((3, 3))
    pair[:2, :2] = [[-1e-8, 100.0], [-100.0, -1e-8]]
    pair[2, 2] = -1.0
    with pytest.raises(ShapingError, match="mode at s = -1e-08 is uncontrollable"):
        _check_stabilisable_detectable(pair, np.array([[0.0], [0.0], [1.0]]), np.ones((1, 3)))
    _check_stabilisable_detectable(np.diag([-1.0, 1.0]), np.array([[0.0], [1.0]]),
                                   np.array([[0.0, 1.0]]))


def test_central_controller_solves_its_riccati_equations_when_not_handed_them():
    """Without X and Z (or with only one of them) the central controller is the one made from
    them, and it keeps its guarantee b(Gs, K) >= 1/gamma; a level not above gamma_min by more than 1e-9 relative (where
    L = (1 - gamma^2) I + X Z is singular) is refused, as is gamma_factor <= 1, each saying why."""
    g0 = load_plant_set().nominal
    weight = load_design_inputs().weights["s"]
    gs = shaped_plant(g0, weight)
    x, z = ncf_riccati(gs.A, gs.B, gs.C)
    gamma_min = optimal_gamma(x, z)
    gamma = 1.01 * gamma_min
    alone = central_controller(gs, gamma)
    handed = central_controller(gs, gamma, x, z)
    for partly in (alone, central_controller(gs, gamma, x=x), central_controller(gs, gamma, z=z)):
        for mine, theirs in zip((partly.A, partly.B, partly.C, partly.D),
                                (handed.A, handed.B, handed.C, handed.D)):
            np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-9 * np.abs(theirs).max())
    assert stability_margin(gs, alone) >= 1 / gamma - 1e-12
    for level in (gamma_min, gamma_min * (1 + 1e-10)):
        with pytest.raises(GammaError, match="must exceed gamma_min"):
            central_controller(gs, level, x, z)
    with pytest.raises(GammaError, match=rf"^gamma = 1 must exceed gamma_min = {gamma_min:g}$"):
        central_controller(gs, 1.0, x, z)
    with pytest.raises(GammaError, match=r"^gamma_factor must be > 1, got 1\.0$"):
        design_loop_shaping(g0, weight, 1.0)
