"""The in-process plant against independent references: python-control's exact discrete
response, a piecewise re-simulation of the redraw rule, scipy's ODE solver for Bouc-Wen, and the
published splitmix64 sequence."""

import math

import control
import numpy as np
import pytest
import scipy.integrate

from cosim.plant.interface import BoucWen, PlantConfig
from cosim.plant.counter_rng import STREAM_REDRAW, random_u64, stream_key
from cosim.plant.lti import LtiPlant, bouc_wen_jump
from cosim.plant.data import load_plant_set

H_S = 1e-3
PLANTS = load_plant_set().identified


def _run(plant, v_volt, h_s=H_S):
    """y_true, y and index read before each step (so sample k is at t = k h)."""
    out = []
    for v in v_volt:
        s = plant.read()
        out.append((s.y_true_um, s.y_um, s.active_index))
        plant.step(v, h_s)
    return np.array(out)


def _swept_sine(n, h_s=H_S):
    t = np.arange(n) * h_s
    return 2.0 * np.sin(2 * np.pi * (1.0 + 100.0 * t) * t) + 1.0


def _rel_err(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


@pytest.mark.parametrize("index", range(1, 11))
def test_step_and_swept_sine_equal_exact_zoh_response(index):
    g_d = control.c2d(PLANTS[index - 1].tf(), H_S, "zoh")
    n = 600
    t = np.arange(n) * H_S
    for v in (np.ones(n), _swept_sine(n)):
        _, y_ref = control.forced_response(g_d, T=t, U=v)
        got = _run(LtiPlant(PlantConfig(plants=PLANTS, active_index=index)), v)
        assert _rel_err(got[:, 0], y_ref) < 1e-9
        assert np.array_equal(got[:, 0], got[:, 1])  # no noise: y == y_true
        assert set(got[:, 2]) == {index}


def _observer_ss(model):
    a = [[-model.a1, 1.0], [-model.a0, 0.0]]
    return control.ss(a, [[model.b1], [model.b0]], [[1.0, 0.0]], [[0.0]])


def _companion_ss(model):
    """(y, dy/dt) as the state, driven by b0 u; dy/dt jumps by b1 du where u jumps."""
    a = [[0.0, 1.0], [-model.a0, -model.a1]]
    return control.ss(a, [[0.0], [model.b0]], [[1.0, 0.0]], [[0.0]])


def _redraw_reference(v, index, steps_per_period, redraw_state):
    """Piecewise re-simulation of the redraw rule, independent of the plant's code.

    canonical: per interval the drawn plant's exact discrete observer-canonical model, started
    from the (x1, x2) the previous interval ended in.  physical: the same in the (y, dy/dt)
    realisation, where the input's jumps add ``b1 du`` to dy/dt (the old plant's b1 at a
    redraw: the input changes, then the coefficients) and (y, dy/dt) carries over a redraw.
    """
    x = np.zeros(2)
    u_prev = 0.0
    y_ref = []
    for j in range(len(v) // steps_per_period):
        drawn = int(index[j * steps_per_period])
        model = PLANTS[drawn - 1]
        seg = v[j * steps_per_period:(j + 1) * steps_per_period]
        if redraw_state == "canonical":
            sys_d = control.c2d(_observer_ss(model), H_S, "zoh")
            t = np.arange(len(seg) + 1) * H_S
            _, y_seg, x_seg = control.forced_response(
                sys_d, T=t, U=np.append(seg, 0.0), X0=x, return_x=True)
            y_ref.extend(y_seg[:-1])
            x = x_seg[:, -1]
            continue
        sys_d = control.c2d(_companion_ss(model), H_S, "zoh")
        phi, gamma = np.asarray(sys_d.A), np.asarray(sys_d.B)[:, 0]
        b1_before = model.b1 if j == 0 else PLANTS[int(index[j * steps_per_period - 1]) - 1].b1
        for i, u in enumerate(seg):
            y_ref.append(x[0])
            x[1] += (b1_before if i == 0 else model.b1) * (u - u_prev)
            x = phi @ x + gamma * u
            u_prev = u
    return np.array(y_ref)


@pytest.mark.parametrize("redraw_state", ["physical", "canonical"])
def test_random_redraw_changes_only_at_period_multiples_against_a_reference(redraw_state):
    period_s, n = 0.05, 1000
    cfg = PlantConfig(plants=PLANTS, switch_period_s=period_s, switch_seed=7,
                      redraw_state=redraw_state)
    v = _swept_sine(n)
    got = _run(LtiPlant(cfg), v)
    index = got[:, 2].astype(int)
    changes = np.nonzero(np.diff(index))[0] + 1
    assert len(changes) > 5
    steps_per_period = round(period_s / H_S)
    assert all(k % steps_per_period == 0 for k in changes)
    for j in range(n // steps_per_period):
        assert index[j * steps_per_period] == 1 + random_u64(stream_key(7, STREAM_REDRAW), j) % 10
    assert _rel_err(got[:, 0], _redraw_reference(v, index, steps_per_period, redraw_state)) < 1e-9


def test_physical_redraw_keeps_velocity_and_canonical_does_not():
    """Across a redraw inside a step, with the input held: y and dy/dt continuous (physical)."""
    g_low, g_high = PLANTS[0], PLANTS[6]
    plants = (g_low, g_high)

    def slope_jump(redraw_state):
        cfg = PlantConfig(plants=plants, active_index=1, switch_period_s=0.0105, switch_seed=0,
                          redraw_state=redraw_state)
        schedule = [1 + random_u64(stream_key(0, STREAM_REDRAW), j) % 2 for j in range(40)]
        j = next(i for i in range(1, 40) if schedule[i] != schedule[i - 1])
        plant = LtiPlant(cfg)
        t_redraw = j * 0.0105
        dt = 1e-7
        while plant.time_s < t_redraw - 2.5 * dt:  # 1 ms steps, then small ones up to the redraw
            plant.step(5.0, min(1e-3, t_redraw - 2.5 * dt - plant.time_s))
        ys = []
        for _ in range(5):
            ys.append(plant.read().y_true_um)
            plant.step(5.0, dt)
        ys = np.array(ys)
        before, after = (ys[1] - ys[0]) / dt, (ys[4] - ys[3]) / dt
        return abs(after - before) / abs(before)

    assert slope_jump("physical") < 1e-3
    assert slope_jump("canonical") > 1e-2


def test_redraw_same_seed_same_sequence_other_seed_differs():
    def indices(seed):
        cfg = PlantConfig(plants=PLANTS, switch_period_s=0.01, switch_seed=seed)
        return _run(LtiPlant(cfg), np.zeros(500))[:, 2]

    a, b, c = indices(1), indices(1), indices(2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert set(a) <= set(range(1, 11))


def test_step_crossing_a_redraw_time_is_split_there():
    # 3 ms steps against a 10 ms period: with v held constant the exact answer does not depend
    # on the step grid, so it must equal 1 ms steps at the common times.
    cfg = PlantConfig(plants=PLANTS, switch_period_s=0.01, switch_seed=3)
    coarse = _run(LtiPlant(cfg), np.full(100, 0.7), h_s=3e-3)
    fine = _run(LtiPlant(cfg), np.full(300, 0.7), h_s=1e-3)
    assert _rel_err(coarse[:, 0], fine[::3, 0]) < 1e-9
    # A 3 ms step never holds a redraw of its own state: it crosses at most one boundary, and
    # the state it starts from is already that of the boundary's first side.  25 ms steps span
    # two or three boundaries, each carrying the state over to the next plant mid-step
    # ("physical": y and dy/dt kept), in both redraw states.
    for redraw_state in ("physical", "canonical"):
        cfg = PlantConfig(plants=PLANTS, switch_period_s=0.01, switch_seed=3,
                          redraw_state=redraw_state)
        coarse = _run(LtiPlant(cfg), np.full(20, 0.7), h_s=25e-3)
        fine = _run(LtiPlant(cfg), np.full(500, 0.7), h_s=1e-3)
        assert len(set(fine[:, 2])) > 3  # the plant really changes inside the coarse steps
        assert _rel_err(coarse[:, 0], fine[::25, 0]) < 1e-9, redraw_state
        np.testing.assert_array_equal(coarse[:, 2], fine[::25, 2])


def test_splitmix64_matches_the_published_sequence():
    # splitmix64 seeded with 0 (Vigna's reference code): first three outputs.
    expected = [0xE220A8397B1DCDAF, 0x6E789E6AA1B965F4, 0x06C45D188009454F]
    assert [random_u64(0, c) for c in range(3)] == expected


def test_noise_is_gaussian_reproducible_and_seeded():
    def noise(seed):
        cfg = PlantConfig(plants=PLANTS, noise_std_um=0.02, noise_seed=seed)
        got = _run(LtiPlant(cfg), np.ones(20000))
        return got[:, 1] - got[:, 0]

    a, b, c = noise(5), noise(5), noise(6)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    assert abs(np.mean(a)) < 4 * 0.02 / math.sqrt(len(a))
    assert abs(np.std(a) / 0.02 - 1.0) < 0.03
    assert abs(np.mean(np.abs(a) < 0.02) - 0.6827) < 0.01  # Gaussian, not uniform


def test_saturation_clamps_the_input():
    cfg = PlantConfig(plants=PLANTS, v_min_volt=-1.0, v_max_volt=1.0)
    clamped = _run(LtiPlant(cfg), np.array([5.0, -7.0, 0.5] * 50))
    limited = _run(LtiPlant(PlantConfig(plants=PLANTS)), np.array([1.0, -1.0, 0.5] * 50))
    assert np.array_equal(clamped, limited)


def test_gain_drift_scales_the_held_input():
    drift = 0.5
    n = 400
    t = np.arange(n) * H_S
    v = _swept_sine(n)
    got = _run(LtiPlant(PlantConfig(plants=PLANTS, gain_drift_per_s=drift)), v)
    g_d = control.c2d(PLANTS[3].tf(), H_S, "zoh")
    _, y_ref = control.forced_response(g_d, T=t, U=v * (1.0 + drift * t))
    assert _rel_err(got[:, 0], y_ref) < 1e-9


def test_bouc_wen_jump_matches_an_ode_solver_and_drives_the_plant():
    bw = BoucWen(alpha=0.3, beta=0.02, gamma=0.01)
    # (h0, v0, v1, tolerance in V): RK4 is accurate while h keeps its sign; a sign change of h
    # inside one jump (the |h| kink) costs accuracy: ~1e-4 V over a 15 V jump, ~1e-8 V over the
    # sub-volt jumps of a 1 ms step.
    cases = [(0.0, 0.0, 10.0, 1e-8), (0.5, 1.0, 0.2, 1e-8), (0.01, 1.0, 0.5, 1e-6),
             (2.5, 10.0, -5.0, 2e-4), (-1.0, -5.0, 3.0, 2e-4)]
    for h0, v0, v1, tol in cases:
        s = math.copysign(1.0, v1 - v0)
        sol = scipy.integrate.solve_ivp(
            lambda v, h: bw.alpha - bw.beta * s * h - bw.gamma * abs(h),
            (v0, v1), [h0], rtol=1e-12, atol=1e-12,
        )
        assert bouc_wen_jump(h0, v0, v1, bw) == pytest.approx(sol.y[0, -1], abs=tol)
    # The plant with hysteresis equals the linear plant driven by v - h.
    v = 10.0 * np.sin(2 * np.pi * 5.0 * np.arange(400) * H_S)
    got = _run(LtiPlant(PlantConfig(plants=PLANTS, hysteresis=bw)), v)
    h, v_prev, u = 0.0, 0.0, []
    for vk in v:
        h = bouc_wen_jump(h, v_prev, vk, bw) if vk != v_prev else h
        v_prev = vk
        u.append(vk - h)
    g_d = control.c2d(PLANTS[3].tf(), H_S, "zoh")
    _, y_ref = control.forced_response(g_d, T=np.arange(400) * H_S, U=np.array(u))
    assert _rel_err(got[:, 0], y_ref) < 1e-9
    linear = _run(LtiPlant(PlantConfig(plants=PLANTS)), v)
    assert _rel_err(got[:, 0], linear[:, 0]) > 0.05  # hysteresis really acts


@pytest.mark.parametrize(
    "changes, fragment",
    [
        ({"active_index": 0}, "active_index"),
        ({"active_index": 11}, "active_index"),
        ({"v_min_volt": 2.0, "v_max_volt": 1.0}, "v_min_volt <= v_max_volt"),
        ({"v_min_volt": math.nan}, "NaN"),
        ({"switch_period_s": -0.5}, "switch_period_s"),
        ({"noise_std_um": math.inf}, "noise_std_um"),
        ({"noise_std_um": 1.7e308}, "expected at most 1000 um"),  # y was inf
        ({"noise_std_um": 1000.001}, "expected at most 1000 um"),
        ({"noise_seed": -1}, "noise_seed"),
        ({"plants": ()}, "empty"),
    ],
)
def test_bad_configuration_is_refused(changes, fragment):
    kwargs = {"plants": PLANTS, **changes}
    with pytest.raises(ValueError, match=fragment):
        LtiPlant(PlantConfig(**kwargs))


@pytest.mark.parametrize("v, dt", [(math.nan, H_S), (math.inf, H_S), (-math.inf, H_S),
                                   (1.0, 0.0), (1.0, -1e-3), (1.0, math.nan)])
def test_bad_step_is_refused_and_leaves_the_state(v, dt):
    plant = LtiPlant(PlantConfig(plants=PLANTS))
    plant.step(1.0, H_S)
    before = plant.read()
    with pytest.raises(ValueError):
        plant.step(v, dt)
    assert plant.read() == before
    plant.step(1.0, H_S)
    assert math.isfinite(plant.read().y_um)


def test_a_huge_input_never_passes_a_non_finite_output():
    plant = LtiPlant(PlantConfig(plants=PLANTS))
    with pytest.raises(ValueError, match="non-finite"):
        plant.step(1e308, H_S)
    assert plant.read().y_um == 0.0


def test_calls_after_close_are_refused():
    with LtiPlant(PlantConfig(plants=PLANTS)) as plant:
        plant.step(1.0, H_S)
    with pytest.raises(ValueError, match="close"):
        plant.step(1.0, H_S)
    with pytest.raises(ValueError, match="close"):
        plant.read()


def test_a_redraw_period_below_the_shortest_is_refused_as_the_fmu_refuses_it():
    """LtiPlant takes a switch_period_s of 0 or >= MIN_SWITCH_PERIOD_S (1 us), as the plant FMU:
    1e-12 s was taken (and each 1 ms step refused as spanning more than 100,000 redraws)."""
    from cosim.plant.lti import MIN_SWITCH_PERIOD_S

    for period_s in (1e-12, math.nextafter(MIN_SWITCH_PERIOD_S, 0.0)):
        with pytest.raises(ValueError, match=r"PlantConfig\.switch_period_s = .* s: expected 0 "
                                             r"\(no redraw\) or a period >= 1e-06 s"):
            LtiPlant(PlantConfig(plants=PLANTS, switch_period_s=period_s))
    with LtiPlant(PlantConfig(plants=PLANTS, switch_period_s=MIN_SWITCH_PERIOD_S)) as plant:
        plant.step(1.0, 1e-3)
        assert plant.read().y_true_um != 0.0


def test_a_step_spanning_too_many_redraw_periods_is_refused():
    from cosim.plant.lti import MAX_REDRAWS_PER_STEP

    config = PlantConfig(plants=load_plant_set().identified, switch_period_s=0.05, switch_seed=3)
    with LtiPlant(config) as plant:
        with pytest.raises(ValueError, match="redraw periods"):
            plant.step(1.0, 0.05 * MAX_REDRAWS_PER_STEP * 1.01)
        with pytest.raises(ValueError, match="finite step"):
            plant.step(1.0, 1e308 * 10)
        plant.step(1.0, 1e-3)  # refused steps leave the plant usable
        assert plant.read().y_true_um != 0.0


def test_a_step_beyond_the_redraw_schedules_reach_is_refused_as_the_fmu_refuses_it():
    """Past 2^52 redraw periods from 0 the boundaries (j + 1) P stop being distinct doubles and
    a walk over them would not advance (the FMU hung there); only a plant whose clock has got
    there (set here by hand) meets it."""
    config = PlantConfig(plants=load_plant_set().identified, switch_period_s=1e-3, switch_seed=3)
    with LtiPlant(config) as plant:
        plant._t_s = 1e17  # noqa: SLF001 - a clock no run reaches
        with pytest.raises(ValueError, match=r"from t = 1e\+17 s: the time is beyond 2\^52 "
                                             r"plant redraw periods of 0.001 s"):
            plant.step(1.0, 1e-3)


def test_a_redraw_boundary_whose_quotient_rounds_below_it_is_in_the_interval_it_starts():
    """Far from 0 (from ~2^23 intervals on) t / P at a boundary (j + 1) P can round below j + 1
    by more than the 1e-9 tolerance: at 32768.005 s with P = 1 ms it floored to 32768004, and a
    step across that boundary walked onto it for ever (the FMU alike).  The boundaries are now
    the doubles the walk steps on, and the step crosses it, with the redraw there."""
    import cosim.plant.lti as lti

    assert math.floor(32768.005 / 1e-3 + 1e-9) == 32768004  # what the tolerance left
    assert lti.switch_interval(32768.005, 1e-3) == 32768005
    assert lti.switch_interval(math.nextafter(32768.005, 0.0), 1e-3) == 32768004  # 7e-12 s
    for period in (1e-3, 0.003, 0.1, 0.3):  # every boundary of a stretch is its own interval's
        for j in range(32768000, 32768100):
            assert lti.switch_interval(j * period, period) == j
    config = PlantConfig(plants=PLANTS, switch_period_s=1e-3, switch_seed=0)
    with LtiPlant(config) as plant:
        plant._t_s = 32768.0045  # noqa: SLF001 - a clock of nine hours' steps
        plant._index = plant._state_index = plant._index_at(plant._t_s)  # noqa: SLF001
        key = stream_key(0, STREAM_REDRAW)
        before, after = (1 + random_u64(key, j) % len(PLANTS) for j in (32768004, 32768005))
        assert plant.read().active_index == before != after
        plant.step(1.0, 1e-3)
        assert plant.time_s == 32768.0055 and plant.read().active_index == after


def test_equal_saturation_limits_hold_the_input_at_that_voltage():
    """v_min_volt = v_max_volt is a valid range (the FMU takes it too): every input is held at
    that one voltage."""
    held = _run(LtiPlant(PlantConfig(plants=PLANTS, v_min_volt=0.75, v_max_volt=0.75)),
                np.array([5.0, -7.0, 0.5] * 20))
    constant = _run(LtiPlant(PlantConfig(plants=PLANTS)), np.full(60, 0.75))
    assert np.array_equal(held, constant) and held[-1, 0] != 0.0


def test_a_step_of_exactly_the_largest_number_of_redraw_periods_is_taken(monkeypatch):
    """The limit is inclusive, as the FMU's (``dt > MAX_REDRAWS_PER_STEP * P`` is refused): with
    the limit set to 4 and P = 0.25 s, a step of 1 s is taken, one a hair longer is not."""
    import cosim.plant.lti as lti

    monkeypatch.setattr(lti, "MAX_REDRAWS_PER_STEP", 4.0)
    config = PlantConfig(plants=PLANTS, switch_period_s=0.25, switch_seed=3)
    with LtiPlant(config) as plant:
        with pytest.raises(ValueError, match="redraw periods"):
            plant.step(1.0, math.nextafter(1.0, 2.0))
        plant.step(1.0, 1.0)
        assert plant.time_s == 1.0 and plant.read().y_true_um != 0.0


def test_steps_of_ever_new_sizes_keep_the_zoh_cache_bounded():
    """A caller stepping with a new size each time (an importer's variable step) gets the same
    response as a plant that caches nothing, with at most ZOH_CACHE_ENTRIES maps kept (the
    cache grew by one map a step)."""
    from cosim.plant.lti import ZOH_CACHE_ENTRIES, zoh_matrices

    plants = load_plant_set().identified
    config = PlantConfig(plants=tuple(plants), active_index=3)
    plant = LtiPlant(config)
    x1 = x2 = 0.0
    p = plants[2]
    for k in range(ZOH_CACHE_ENTRIES + 200):
        h_s = 1e-4 * (1.0 + k / 997.0)
        v = math.sin(0.3 * k)
        plant.step(v, h_s)
        (p11, p12, p21, p22), (g1, g2) = zoh_matrices(p, h_s)
        x1, x2 = p11 * x1 + p12 * x2 + g1 * v, p21 * x1 + p22 * x2 + g2 * v
        assert plant.read().y_true_um == x1
        assert len(plant._zoh_cache) <= ZOH_CACHE_ENTRIES
    assert len(plant._zoh_cache) == 200  # emptied once when full, then filled again
