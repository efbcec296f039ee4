"""The switching supervisor against a brute-force loop over every sequence."""

import itertools
import math

import numpy as np
import pytest
import scipy.signal

from cosim.loop.controllers import PIBank
from cosim.plant.data import PlantModel, load_plant_set
from cosim.loop.supervisor import Supervisor, candidate_sequences, discrete_arx, slot_lengths

KP = [0.0715, 0.0407, 0.0232]
KI = [24.2909, 7.2924, 2.9655]
T = 1e-3


def test_slots_and_sequences():
    assert slot_lengths(20, 3) == (7, 7, 6)
    assert slot_lengths(10, 4) == (3, 3, 2, 2)
    seqs = candidate_sequences(3, 3)
    assert seqs.shape == (27, 3) and len({tuple(s) for s in seqs}) == 27


@pytest.mark.parametrize("model", [load_plant_set().nominal,
                                   PlantModel("G", 150.0, 3.3e5, 530.0, 4.6e4)])
def test_discrete_arx_matches_scipy_zoh(model):
    num, den, _ = scipy.signal.cont2discrete((model.num, model.den), T, "zoh")
    a1d, a2d, b1d, b2d = discrete_arx(model, T)
    np.testing.assert_allclose([a1d, a2d], den[1:], rtol=1e-10)
    np.testing.assert_allclose([b1d, b2d], num[0][1:], rtol=1e-9)


@pytest.mark.parametrize("b1, b0, a1, a0", [
    (148.9, 3.2e5, 60.0, 4.5e4),  # complex poles (the matrix exponential)
    (0.0, 2.0e4, 400.0, 4.0e4),  # a double pole at -200, no b1
    (10.0, 5.0e3, 400.0, 4.0e4 * (1 - 1e-14)),  # poles 1e-5 % apart (the closed form: 7e-10)
    (50.0, 1.0e4, 300.0, 0.0),  # an integrator (a pole at 0)
    (-20.0, 3.0e3, 700.0, 1.0e4),  # distinct real poles, a zero in the right half plane
    (5.0, -4.0e3, -100.0, -2.0e4),  # an unstable pole
])
def test_discrete_arx_matches_scipy_zoh_for_every_kind_of_pole(b1, b0, a1, a0):
    model = PlantModel("G", b1, b0, a1, a0)
    num, den, _ = scipy.signal.cont2discrete(([b1, b0] if b1 else [b0], [1.0, a1, a0]), T, "zoh")
    arx = discrete_arx(model, T)
    assert all(isinstance(value, float) for value in arx)
    np.testing.assert_allclose(arx[:2], den[1:], rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(arx[2:], num[0][1:], rtol=1e-11, atol=0)


def _bank_in_state(integrator, bank_state):
    """The published bank with its state set: [I] (shared) or [v(k-1), e(k-1)] (velocity)."""
    bank = PIBank(KP, KI, T, integrator)
    if integrator == "shared":
        bank._integral_volt = bank_state[0]
    else:
        bank._v_prev_volt, bank._e_prev_um = bank_state
    return bank


def _sequence_costs(integrator, bank_state, r_future, r_score, lengths, start, advance):
    """Every sequence simulated sample by sample: the bank from ``bank_state``, the plant
    from ``start`` (its first entry y(k)) advanced by ``advance(state, v)``; RMSE against
    ``r_score``."""
    horizon = sum(lengths)
    costs = []
    for seq in itertools.product(range(3), repeat=len(lengths)):
        per_sample = np.repeat(seq, lengths)
        bank = _bank_in_state(integrator, bank_state)
        state = start
        total = 0.0
        for j in range(horizon):
            v = bank.step(int(per_sample[j]), r_future[j] - state[0])
            state = advance(state, v)
            total += (r_score[j + 1] - state[0]) ** 2
        costs.append(math.sqrt(total / horizon))
    return np.array(costs)


def brute_force_costs(model, integrator, y_hist, v_prev, bank_state, r_future, lengths,
                      r_score=None):
    """Simulate every sequence sample by sample (independent of the matrix form), driven by
    ``r_future`` and scored against ``r_score`` (default the same)."""
    r_score = r_future if r_score is None else r_score
    a1d, a2d, b1d, b2d = discrete_arx(model, T)

    def advance(state, v):  # [y(k), y(k-1), v(k-1)]
        y, y_prev, v_last = state
        return (-a1d * y - a2d * y_prev + b1d * v + b2d * v_last, y, v)
    return _sequence_costs(integrator, bank_state, r_future, r_score, lengths,
                           (y_hist[0], y_hist[1], v_prev), advance)


def brute_force_costs_incremental(model, integrator, y_hist, v_hist, bank_state, r_future,
                                  lengths):
    """:func:`brute_force_costs` for the incremental predictor, sample by sample: ``y(k+1) =
    y(k) - a1d (y(k) - y(k-1)) - a2d (y(k-1) - y(k-2)) + b1d (v(k) - v(k-1)) + b2d (v(k-1) -
    v(k-2))`` from the measured y(k), y(k-1), y(k-2), v(k-1), v(k-2)."""
    a1d, a2d, b1d, b2d = discrete_arx(model, T)

    def advance(state, v):  # [y(k), y(k-1), y(k-2), v(k-1), v(k-2)]
        y0, y1, y2, v1, v2 = state
        y_next = y0 - a1d * (y0 - y1) - a2d * (y1 - y2) + b1d * (v - v1) + b2d * (v1 - v2)
        return (y_next, y0, y1, v, v1)
    return _sequence_costs(integrator, bank_state, r_future, r_future, lengths,
                           (*y_hist, *v_hist), advance)


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_incremental_predictor_costs_equal_brute_force_and_ignore_a_static_gain_error(integrator):
    """``predictor = "incremental"``: every sequence's cost equals the sample-by-sample
    recursion of the incremental model on a closed loop driven by a ramp through a plant 30 %
    stronger than the model.  And what it is for: once the loop tracks the ramp, the level
    predictor, from the same measurements, predicts the output falling away towards the
    model's weaker static gain, the incremental one does not (the active sequence's cost
    within 0.05 um of the true plant's own prediction; the level one's over 1 um off)."""
    nominal = load_plant_set().nominal
    truth = PlantModel("stronger", nominal.b1 * 1.3, nominal.b0 * 1.3, nominal.a1, nominal.a0)
    sup = Supervisor(KP, KI, T, nominal, predictor="incremental", integrator=integrator)
    level = Supervisor(KP, KI, T, nominal, integrator=integrator)
    exact = Supervisor(KP, KI, T, truth, predictor="incremental", integrator=integrator)
    assert sup.predictor == "incremental" and level.predictor == "level"
    r = 20.0 * np.arange(1400) * T  # 20 um/s
    a1d, a2d, b1d, b2d = discrete_arx(truth, T)
    y = [0.0, 0.0, 0.0]
    v_hist = [0.0, 0.0]
    for k in range(1300):
        state = sup._bank.state().copy()
        saved = [s.control_state() for s in (level, exact)]
        v = sup.command(r[k:k + 21], y[0])
        if k % 97 == 0 or k == 1299:
            expected = brute_force_costs_incremental(nominal, integrator, tuple(y),
                                                     tuple(v_hist), state, r[k:k + 21], (7, 7, 6))
            np.testing.assert_allclose(sup.costs_um, expected, rtol=1e-7, atol=1e-9)
        for other, before in zip((level, exact), saved):  # the same measurements, decided on
            other.restore_control_state(before)
            other.command(r[k:k + 21], y[0])
            other.restore_control_state(sup.control_state())
        y_next = -a1d * y[0] - a2d * y[1] + b1d * v + b2d * v_hist[0]
        y = [y_next, y[0], y[1]]
        v_hist = [v, v_hist[0]]
    assert y[0] > 20.0  # the ramp is at 26 um
    active = sup.active_controller * 9 + sup.active_controller * 3 + sup.active_controller
    incremental_off = abs(sup.costs_um[active] - exact.costs_um[active])  # measured 0.015 um
    level_off = level.costs_um[active] - exact.costs_um[active]  # measured 2.1 um
    assert incremental_off < 0.05 and level_off > 1.0 and level_off > 20 * incremental_off


def test_a_bad_predictor_is_refused():
    with pytest.raises(ValueError, match="^predictor must be level or incremental, got 'x'$"):
        Supervisor(KP, KI, T, load_plant_set().nominal, predictor="x")


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_supervisor_costs_and_choice_equal_brute_force(integrator):
    rng = np.random.default_rng(11)
    nominal = load_plant_set().nominal
    sup = Supervisor(KP, KI, T, nominal, integrator=integrator)
    r = np.concatenate([np.zeros(30), 10 * np.ones(300)]) + 0.3 * rng.normal(size=330)
    y_meas, y_prev, v_prev = 0.0, 0.0, 0.0
    y_sim = [0.0, 0.0]
    a1d, a2d, b1d, b2d = discrete_arx(PlantModel("G", 149.4, 3.3e5, 524.5, 4.5e4), T)
    checked = 0
    for k in range(120):
        state = sup._bank.state().copy()
        r_future = r[k:k + 21]
        v = sup.command(r_future, y_meas)
        expected = brute_force_costs(nominal, integrator, (y_meas, y_prev), v_prev, state,
                                     r_future, (7, 7, 6))
        np.testing.assert_allclose(sup.costs_um, expected, rtol=1e-7, atol=1e-9)
        order = np.sort(expected)
        if order[1] - order[0] > 1e-6 * order[0]:  # a unique best sequence
            assert sup.active_controller == candidate_sequences(3, 3)[np.argmin(expected)][0]
            checked += 1
        # a mismatched true plant (G2) closes the loop, so states are generic
        y_next = -a1d * y_sim[0] - a2d * y_sim[1] + b1d * v + b2d * v_prev
        y_sim = [y_next, y_sim[0]]
        y_prev, y_meas, v_prev = y_meas, y_next, v
    assert checked > 50


def test_costs_are_scored_against_the_raw_reference_when_driven_by_a_filtered_one():
    """With Cpre the PIs act on r_f but tracking means y ~ r: the cost uses r - y."""
    nominal = load_plant_set().nominal
    sup = Supervisor(KP, KI, T, nominal)
    t = np.arange(400) * T
    r = 10.0 * np.sin(2 * np.pi * 5.0 * t)
    r_f = 1.03 * 10.0 * np.sin(2 * np.pi * 5.0 * t + 0.2)  # a lead filter's output, roughly
    y_meas, y_prev, v_prev = 0.0, 0.0, 0.0
    a1d, a2d, b1d, b2d = discrete_arx(nominal, T)
    for k in range(150):
        state = sup._bank.state().copy()
        v = sup.command(r_f[k:k + 21], y_meas, r[k:k + 21])
        scored = brute_force_costs(nominal, "shared", (y_meas, y_prev), v_prev, state,
                                   r_f[k:k + 21], (7, 7, 6), r_score=r[k:k + 21])
        np.testing.assert_allclose(sup.costs_um, scored, rtol=1e-7, atol=1e-9)
        y_next = -a1d * y_meas - a2d * y_prev + b1d * v + b2d * v_prev
        y_prev, y_meas, v_prev = y_meas, y_next, v
    unscored = brute_force_costs(nominal, "shared", (y_meas, y_prev), v_prev,
                                 sup._bank.state(), r_f[150:171], (7, 7, 6))
    assert np.max(np.abs(unscored - scored)) > 1e-2  # the two scorings differ here


def test_slot_boundary_decisions_hold_the_first_slot():
    nominal = load_plant_set().nominal
    sup = Supervisor(KP, KI, T, nominal, decision="slot_boundary")
    r = np.concatenate([np.zeros(5), 10 * np.ones(200)])
    active = []
    for k in range(140):
        sup.command(r[k:k + 21], 0.0 if k < 5 else 9.0)
        active.append(sup.active_controller)
    changes = np.nonzero(np.diff(active))[0] + 1
    assert changes.size >= 2  # the case switches, so the boundaries are tested
    assert all(c % 7 == 0 for c in changes)


def test_hysteresis_reduces_switching():
    nominal = load_plant_set().nominal
    rng = np.random.default_rng(2)
    r = 10 + 0.05 * rng.normal(size=3021)
    counts = {}
    for h in (0.0, 0.3):
        sup = Supervisor(KP, KI, T, nominal, switch_hysteresis=h)
        a1d, a2d, b1d, b2d = discrete_arx(nominal, T)
        y, y_prev, v_prev, active = 0.0, 0.0, 0.0, []
        for k in range(3000):
            v = sup.command(r[k:k + 21], y)
            y, y_prev = -a1d * y - a2d * y_prev + b1d * v + b2d * v_prev, y
            v_prev = v
            active.append(sup.active_controller)
        counts[h] = int(np.count_nonzero(np.diff(active)))
    assert counts[0.3] < counts[0.0]


def test_set_model_adapts_the_gains_and_rebuilds_the_predictor():
    nominal = load_plant_set().nominal
    other = PlantModel("G", 2 * 148.9, 2 * 3.2e5, 521.3, 4.5e4)  # twice the gain

    def adapt(kp, ki, g0, g):
        ratio = g0.dc_gain_um_per_v / g.dc_gain_um_per_v
        return kp * ratio, ki * ratio

    sup = Supervisor(KP, KI, T, nominal, adapt=adapt)
    before = sup._prediction.copy()
    sup.set_model(other)
    kp, ki = sup.gains
    np.testing.assert_allclose(kp, np.array(KP) / 2)
    np.testing.assert_allclose(ki, np.array(KI) / 2)
    # loop gain G C unchanged -> identical predicted errors w.r.t. the reference columns,
    # but the state column of v(k-1) (w[2]) scales with the plant gain
    np.testing.assert_allclose(sup._prediction[:, 4:], before[:, 4:], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sup._prediction[:, 2], 2 * before[:, 2], rtol=1e-9, atol=1e-12)
    assert np.max(np.abs(before[:, 2])) > 1e-3
    assert sup.model is other


def _prediction_matrix_reference(f, g, lengths):
    """The step-by-step recursion (the former implementation), one sample at a time."""
    m, nz = f.shape[0], f.shape[1]
    slots, horizon = len(lengths), sum(lengths)
    nw = nz + horizon + 1
    errors = np.zeros((m**slots, horizon, nw))
    z_map = np.zeros((1, nz, nw))
    z_map[0, :, :nz] = np.eye(nz)
    j = 0
    for level, length in enumerate(lengths):
        prefixes = z_map.shape[0]
        z_map = np.repeat(z_map, m, axis=0)  # prefix q continues with controller q % m
        f_sel, g_sel = np.tile(f, (prefixes, 1, 1)), np.tile(g, (prefixes, 1))
        slot_errors = np.zeros((prefixes * m, length, nw))
        for i in range(length):
            z_map = np.matmul(f_sel, z_map)
            z_map[:, :, nz + j] += g_sel
            slot_errors[:, i, nz + j + 1] = 1.0
            slot_errors[:, i, :] -= z_map[:, 0, :]
            j += 1
        errors[:, j - length: j, :] = np.repeat(slot_errors, m ** (slots - 1 - level), axis=0)
    return errors


@pytest.mark.parametrize("seed", range(6))
def test_vectorised_prediction_matrix_equals_the_recursion(seed):
    """Random closed loops (M = 1..3, nz = 3..5, SP = 1..5, HP up to 40): equal to 1e-12."""
    from cosim.loop.supervisor import prediction_matrix, slot_lengths

    rng = np.random.default_rng(seed)
    for _ in range(20):
        m, nz = int(rng.integers(1, 4)), int(rng.integers(3, 6))
        slots = int(rng.integers(1, 6))
        horizon = int(rng.integers(slots, 41))
        f = rng.normal(size=(m, nz, nz)) * 0.4
        g = rng.normal(size=(m, nz))
        lengths = slot_lengths(horizon, slots)
        ref = _prediction_matrix_reference(f, g, lengths)
        new = prediction_matrix(f, g, lengths)
        assert new.shape == ref.shape
        assert np.max(np.abs(new - ref)) <= 1e-12 * max(1.0, np.max(np.abs(ref)))


def test_prediction_matrix_of_the_supervisor_equals_the_recursion():
    """The study's loop (G0 and G1, the published PIs, HP = 20, SP = 3) in both integrators."""
    from cosim.loop.controllers import pi_state_space
    from cosim.plant.data import load_plant_set
    from cosim.loop.supervisor import closed_loop_matrices, discrete_arx, prediction_matrix

    plants = load_plant_set()
    for integrator in ("shared", "velocity"):
        for model in (plants.nominal, plants.identified[0]):
            ac, bc, cc, dc = pi_state_space(np.array(KP), np.array(KI), T, integrator)
            f, g = closed_loop_matrices(discrete_arx(model, T), ac, bc, cc, dc)
            ref = _prediction_matrix_reference(f, g, (7, 7, 6))
            assert np.max(np.abs(prediction_matrix(f, g, (7, 7, 6)) - ref)) <= \
                1e-12 * np.max(np.abs(ref))


# --------------------------------------------------------------------------------------------
# The decision rule as documented: the voltage applied, ties, the hysteresis, held slots


def test_bad_arguments_are_refused_with_what_was_expected():
    with pytest.raises(ValueError, match=r"^need 1 <= slots <= horizon_samples, got 0, 20$"):
        slot_lengths(20, 0)
    with pytest.raises(ValueError, match=r"^need 1 <= slots <= horizon_samples, got 4, 3$"):
        slot_lengths(3, 4)
    with pytest.raises(ValueError, match="^decision must be every_sample or slot_boundary, "
                                         "got 'sometimes'$"):
        Supervisor(KP, KI, T, load_plant_set().nominal, decision="sometimes")


def test_a_new_supervisor_predicts_with_the_nominal_over_its_horizon():
    nominal = load_plant_set().nominal
    sup = Supervisor(KP, KI, T, nominal, horizon_samples=12, slots=2)
    assert sup.model is nominal
    assert sup.lookahead_samples == 12 and sup.slot_lengths == (6, 6)
    # at rest every sequence costs 0: the tie keeps the first controller
    sup.command(np.zeros(13), 0.0)
    assert sup.active_controller == 0 and np.all(sup.costs_um == 0.0)


@pytest.mark.parametrize("integrator", ["shared", "velocity"])
def test_the_voltage_is_the_active_pi_acting_on_r_k_minus_y_k(integrator):
    rng = np.random.default_rng(3)
    sup = Supervisor(KP, KI, T, load_plant_set().nominal, integrator=integrator)
    bank = PIBank(KP, KI, T, integrator)
    r = np.concatenate([np.zeros(5), 10.0 * np.ones(100)]) + 0.2 * rng.normal(size=105)
    y_um = 0.0
    for k in range(80):
        v = sup.command(r[k:k + 21], y_um)
        assert v == bank.step(sup.active_controller, r[k] - y_um)
        y_um = 0.9 * y_um + 0.05 * v + 0.01 * rng.normal()


def _supervisor_in_state(active: int, **kwargs):
    """A supervisor at rest with controller ``active`` applied (its state restored)."""
    sup = Supervisor(KP, KI, T, load_plant_set().nominal, **kwargs)
    state = list(sup.control_state())
    state[3] = active
    sup.restore_control_state(tuple(state))
    return sup


def _best_and_stay(sup, active: int) -> tuple[float, float, int]:
    """The least squared cost sum, the least of the sequences starting with ``active``, and the
    first controller of the best sequence (from the reported RMS costs)."""
    sums = sup.costs_um ** 2 * sup.horizon_samples
    best = int(np.argmin(sums))
    stay = float(np.min(sums[sup.sequences[:, 0] == active]))
    return float(sums[best]), stay, int(sup.sequences[best, 0])


def test_restored_state_sets_the_active_controller_and_at_rest_it_is_kept():
    sup = _supervisor_in_state(2)
    assert sup.active_controller == 2
    sup.command(np.zeros(21), 0.0)  # every cost 0: a tie, the active controller stays
    assert sup.active_controller == 2


def test_identical_controllers_tie_and_the_active_one_stays():
    """Controllers 0 and 1 identical: their sequences cost exactly the same, so from controller 1
    the best sequence (lowest index: controller 0's) does not beat staying."""
    kp, ki = [KP[0], KP[0], KP[2]], [KI[0], KI[0], KI[2]]
    r = 10.0 * np.ones(21)
    for active in (0, 1):
        sup = Supervisor(kp, ki, T, load_plant_set().nominal)
        state = sup.control_state()
        sup.restore_control_state((state[0], 0.0, 0.0, active, 0, 0.0, 0.0))
        sup.command(r, 0.0)
        best, stay, first = _best_and_stay(sup, active)
        assert best == stay and first in (0, 1)
        assert sup.active_controller == active


def test_a_change_needs_more_than_a_femtometre_of_advantage():
    """From the worst first controller, a step of size A changes the controller only when the
    cost advantage (linear in A^2 from rest) exceeds (1e-9 um)^2 per sample: not at
    A ~ 1e-9.6 um (advantage ~ 1e-19 um^2 a sample), yes at A = 1e-6 um."""
    probe = _supervisor_in_state(0)
    probe.command(np.ones(21), 0.0)
    sums = probe.costs_um ** 2 * probe.horizon_samples
    firsts = probe.sequences[:, 0]
    worst = int(max(range(3), key=lambda c: np.min(sums[firsts == c])))
    _, stay, first = _best_and_stay(probe, worst)
    assert first != worst
    advantage = stay - float(np.min(sums))  # at A = 1 um
    for amplitude, switches in ((math.sqrt(2e-18 / advantage), False), (1e-6, True)):
        sup = _supervisor_in_state(worst)
        sup.command(amplitude * np.ones(21), 0.0)
        assert (sup.active_controller != worst) == switches, amplitude


def test_hysteresis_changes_controller_only_below_the_stated_fraction():
    """With h = 0.1 a change happens exactly when the best RMS cost is below 0.9 times the best
    of the sequences that keep the active controller (decisions within 1e-6 of the boundary
    are not judged)."""
    h = 0.1
    nominal = load_plant_set().nominal
    rng = np.random.default_rng(7)
    sup = Supervisor(KP, KI, T, nominal, switch_hysteresis=h)
    a1d, a2d, b1d, b2d = discrete_arx(PlantModel("G", 160.0, 3.5e5, 500.0, 4.3e4), T)
    t = np.arange(700) * T
    r = 10 * np.sign(np.sin(2 * np.pi * 8 * t)) + 0.3 * rng.normal(size=t.size)
    y, y_prev, v_prev = 0.0, 0.0, 0.0
    outcomes = set()
    for k in range(650):
        before = sup.active_controller
        v = sup.command(r[k:k + 21], y)
        best, stay, first = _best_and_stay(sup, before)
        ratio = math.sqrt(best / stay) if stay > 0 else 1.0
        if abs(ratio - (1 - h)) > 1e-6 and first != before:
            expected = first if ratio < 1 - h else before
            assert sup.active_controller == expected, (k, ratio)
            outcomes.add(expected == before)
        y, y_prev = -a1d * y - a2d * y_prev + b1d * v + b2d * v_prev, y
        v_prev = v
    assert outcomes == {True, False}  # both kept and changed decisions were judged


def test_slot_boundary_holds_the_first_slot_when_it_is_the_longest():
    nominal = load_plant_set().nominal
    sup = Supervisor(KP, KI, T, nominal, horizon_samples=10, slots=3, decision="slot_boundary")
    assert sup.slot_lengths == (4, 3, 3)
    rng = np.random.default_rng(4)
    r = np.concatenate([np.zeros(3), 10 * np.ones(200)]) + rng.normal(size=203)
    active = []
    for k in range(160):
        sup.command(r[k:k + 11], 0.0 if k < 3 else 9.0 + rng.normal())
        active.append(sup.active_controller)
    changes = np.nonzero(np.diff(active))[0] + 1
    assert changes.size > 3 and all(c % 4 == 0 for c in changes)


def test_restoring_a_state_repeats_the_same_commands_and_the_applied_voltage_is_predicted_from():
    nominal = load_plant_set().nominal
    sup = Supervisor(KP, KI, T, nominal)
    r = np.concatenate([np.zeros(5), 10 * np.ones(100)])
    for k in range(12):
        sup.command(r[k:k + 21], 0.5 * k)
    saved = sup.control_state()
    first = [sup.command(r[k:k + 21], 3.0) for k in range(12, 20)]
    sup.restore_control_state(saved)
    assert [sup.command(r[k:k + 21], 3.0) for k in range(12, 20)] == first
    # the predictor starts from the voltage the plant got, as the brute force loop does
    sup.restore_control_state(saved)
    sup.set_applied_voltage(-2.5)
    state = sup._bank.state().copy()
    sup.command(r[12:33], 3.0)
    expected = brute_force_costs(nominal, "shared", (3.0, saved[1]), -2.5, state, r[12:33],
                                 (7, 7, 6))
    np.testing.assert_allclose(sup.costs_um, expected, rtol=1e-7, atol=1e-9)
