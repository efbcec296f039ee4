"""Metric functions against signals whose figures are known by hand."""

import dataclasses
import math

import numpy as np
import pytest

from cosim.loop import metrics

from cosim.loop import signals


def test_first_order_step_rise_settling_and_no_overshoot():
    tau_s, dt = 0.02, 1e-5
    t = np.arange(0, 1.0, dt)
    edge = 0.1
    y = np.where(t >= edge, 10.0 * (1 - np.exp(-(t - edge) / tau_s)), 0.0)
    out = metrics.step_metrics(t, y, 0.0, 10.0, edge, 1.0)
    assert out["rise_time_s"] == pytest.approx(tau_s * math.log(9.0), abs=2 * dt)
    assert out["settling_time_s"] == pytest.approx(tau_s * math.log(50.0), abs=2 * dt)
    assert out["settling_time_from_zero_s"] == pytest.approx(edge + tau_s * math.log(50.0),
                                                             abs=2 * dt)
    assert out["overshoot_pct"] == 0.0


def test_second_order_overshoot_matches_the_damping_formula():
    zeta, wn, dt = 0.5, 100.0, 1e-5
    t = np.arange(0, 0.5, dt)
    wd = wn * math.sqrt(1 - zeta**2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2)
                                       * np.sin(wd * t))
    out = metrics.step_metrics(t, y, 0.0, 1.0, 0.0, 0.5)
    expected = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert out["overshoot_pct"] == pytest.approx(expected, rel=1e-4)


def test_unsettled_response_has_no_settling_time():
    t = np.arange(0, 1, 1e-3)
    y = np.where(t > 0.5, 5.0, 0.0)
    out = metrics.step_metrics(t, y, 0.0, 10.0, 0.0, 1.0)
    assert out["settling_time_s"] is None and out["rise_time_s"] is None


@pytest.mark.parametrize("frequency_hz, delay_samples", [(2.0, 9), (5.0, 9), (5.0, 3)])
def test_delayed_sine_phase_lag_and_peak_delay(frequency_hz, delay_samples):
    dt = 1e-3
    t = np.arange(0, 3.0, dt)
    r = 10 * np.sin(2 * math.pi * frequency_hz * t)
    y = 10 * np.sin(2 * math.pi * frequency_hz * (t - delay_samples * dt))
    out = metrics.sine_metrics(t, r, y, frequency_hz, dt)
    expected_deg = 360.0 * frequency_hz * delay_samples * dt
    assert out["phase_lag_fundamental_deg"] == pytest.approx(expected_deg, abs=1e-9)
    assert out["phase_lag_deg"] == out["phase_lag_fundamental_deg"]
    assert out["peak_delay_samples"] == pytest.approx(delay_samples)
    assert out["phase_lag_peak_delay_deg"] == pytest.approx(expected_deg)


def test_the_fundamental_fit_takes_out_each_signals_own_offset():
    """A sine about 20 um (y about 19.5 um: a steady offset of its own) over a steady window
    of 2.6 periods, not whole ones: the fit's constant term takes each offset out, so the
    lag is the delay's, 360 f d T, to rounding (a fit of sin and cos only would lean on the
    offsets over the part period)."""
    dt, f, delay = 1e-3, 2.0, 9
    t = np.arange(0, 1.8, dt)
    r = 20.0 + 10 * np.sin(2 * math.pi * f * t)
    y = 19.5 + 10 * np.sin(2 * math.pi * f * (t - delay * dt))
    out = metrics.sine_metrics(t, r, y, f, dt)
    assert out["phase_lag_fundamental_deg"] == pytest.approx(360.0 * f * delay * dt, abs=1e-9)


def test_tracking_errors_and_compute_metrics_dispatch():
    r = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 0.0, 2.0, 5.0])
    out = metrics.tracking_errors(r, y)
    assert out["rmse_um"] == pytest.approx(math.sqrt((1 + 4) / 4))
    assert out["max_abs_error_um"] == 2.0
    t = np.arange(4) * 1e-3
    ramp = metrics.compute_metrics(signals.Ramp(1000.0), t, r, y, 1e-3)
    assert ramp["overshoot_pct"] is None and ramp["phase_lag_deg"] is None
    assert ramp["rmse_um"] == out["rmse_um"]


def test_steady_state_and_redraw_free_windows():
    t = np.arange(10) * 0.1  # 0 .. 0.9 s
    r = np.zeros(10)
    y = np.array([5.0, 4.0, 0.0, 0.0, 1.0, 3.0, 0.0, -2.0, 0.0, 0.0])
    index = np.array([1, 1, 1, 1, 1, 2, 2, 2, 2, 2])  # a redraw at t = 0.5 s
    out = metrics.windowed_errors(t, r, y, steady_start_s=0.3, plant_index=index,
                                  redraw_exclusion_s=0.25)
    steady = y[3:]
    assert out["rmse_steady_um"] == pytest.approx(math.sqrt(np.mean(steady ** 2)))
    assert out["max_abs_error_steady_um"] == 3.0
    kept = y[[3, 4, 8, 9]]  # 0.5, 0.6, 0.7 s follow the redraw within 0.25 s
    assert out["rmse_steady_no_redraw_um"] == pytest.approx(math.sqrt(np.mean(kept ** 2)))
    assert out["max_abs_error_steady_no_redraw_um"] == 1.0
    assert out["plant_changes"] == 1
    late = metrics.windowed_errors(t, r, y, steady_start_s=5.0)
    assert late["rmse_steady_um"] is None and late["plant_changes"] == 0
    # compute_metrics carries them beside the whole-run figures
    full = metrics.compute_metrics(signals.Ramp(1.0), t, r, y, 0.1, steady_start_s=0.3,
                                   plant_index=index, redraw_exclusion_s=0.25)
    assert full["rmse_steady_um"] == out["rmse_steady_um"]
    assert full["max_abs_error_um"] == 5.0


# --------------------------------------------------------------------------------------------
# Crafted second-order responses: every figure computed here independently of cosim's code,
# from the closed-form response evaluated on a grid 1000 times finer than the samples.

LOW_UM, HIGH_UM = 2.0, 12.0  # low != 0: the overshoot is relative to the step high - low


def _second_order_step(t_s, edge_s, zeta=0.3, wn_rad_s=60.0):
    """Underdamped unit-step response low -> high starting at ``edge_s`` (closed form)."""
    tau = np.maximum(np.asarray(t_s, float) - edge_s, 0.0)
    wd = wn_rad_s * math.sqrt(1 - zeta**2)
    unit = 1 - np.exp(-zeta * wn_rad_s * tau) * (np.cos(wd * tau) + zeta / math.sqrt(1 - zeta**2)
                                                 * np.sin(wd * tau))
    return LOW_UM + (HIGH_UM - LOW_UM) * unit


def _dense_first_crossing_s(edge_s, level_um, end_s, **shape):
    t = np.linspace(edge_s, end_s, 2_000_001)
    y = _second_order_step(t, edge_s, **shape)
    return float(t[np.argmax(y >= level_um)])


@pytest.fixture
def crafted():
    """Samples every 1 ms of a zeta = 0.3 response (overshoot 37 %), edge between two samples."""
    dt, edge = 1e-3, 0.1003
    t = np.arange(0, 0.5, dt)
    return dt, edge, t, _second_order_step(t, edge)


def test_overshoot_is_relative_to_the_step_span_not_the_high_level(crafted):
    dt, edge, t, y = crafted
    expected = 100 * (float(np.max(y)) - HIGH_UM) / (HIGH_UM - LOW_UM)
    analytic = 100 * math.exp(-0.3 * math.pi / math.sqrt(1 - 0.09))  # 37.2 %
    out = metrics.step_metrics(t, y, LOW_UM, HIGH_UM, edge, 0.5)
    assert out["overshoot_pct"] == pytest.approx(expected, rel=1e-12)
    assert out["overshoot_pct"] == pytest.approx(analytic, abs=0.2)  # sampled peak near 37.2
    assert abs(out["overshoot_pct"] - expected * (HIGH_UM - LOW_UM) / HIGH_UM) > 5.0


def test_rise_time_crossings_are_interpolated_between_samples(crafted):
    dt, edge, t, _ = crafted
    y = _second_order_step(t, edge, wn_rad_s=64.0)  # rise 20.6 ms: not a whole number of samples
    span = HIGH_UM - LOW_UM
    t10 = _dense_first_crossing_s(edge, LOW_UM + 0.1 * span, 0.2, wn_rad_s=64.0)
    t90 = _dense_first_crossing_s(edge, LOW_UM + 0.9 * span, 0.2, wn_rad_s=64.0)
    out = metrics.step_metrics(t, y, LOW_UM, HIGH_UM, edge, 0.5)
    # linear interpolation on a 1 ms grid is within 20 us of the true crossings here; the first
    # sample at or past each level would be off by up to one sample (1 ms)
    assert out["rise_time_s"] == pytest.approx(t90 - t10, abs=2e-5)
    first_samples = t[np.argmax(y >= LOW_UM + 0.9 * span)] - t[np.argmax(y >= LOW_UM + 0.1 * span)]
    assert abs(first_samples - (t90 - t10)) > 2e-4  # the un-interpolated figure differs here


def test_settling_time_is_the_last_exit_from_the_band_plus_one_sample(crafted):
    dt, edge, t, y = crafted
    band = 0.02 * (HIGH_UM - LOW_UM)
    dense_t = np.linspace(edge, 0.5, 4_000_001)
    outside = np.abs(_second_order_step(dense_t, edge) - HIGH_UM) > band
    last_exit_s = float(dense_t[np.flatnonzero(outside)[-1]])
    first_inside_sample = float(t[np.argmax(t > last_exit_s)])  # stays inside from here on
    first_entry_sample = float(t[np.argmax((t >= edge) & (np.abs(y - HIGH_UM) <= band))])
    out = metrics.step_metrics(t, y, LOW_UM, HIGH_UM, edge, 0.5)
    assert out["settling_time_s"] == pytest.approx(first_inside_sample - edge, abs=1e-12)
    assert out["settling_time_from_zero_s"] == pytest.approx(first_inside_sample, abs=1e-12)
    # the controls: "first entry into the band" is far earlier; off by one sample is 1 ms off
    assert first_entry_sample < first_inside_sample - 0.05
    # and below the analytic envelope bound exp(-zeta wn ts) = 0.02 sqrt(1 - zeta^2) (0.220 s)
    envelope_s = -math.log(0.02 * math.sqrt(1 - 0.09)) / (0.3 * 60.0)
    assert 0.7 * envelope_s < out["settling_time_s"] <= envelope_s + dt


def test_settling_is_zero_inside_the_band_throughout_and_none_if_outside_at_the_end():
    t = np.arange(0, 0.1, 1e-3)
    inside = np.full_like(t, HIGH_UM + 0.01)
    assert metrics.step_metrics(t, inside, LOW_UM, HIGH_UM, 0.0, 0.1)["settling_time_s"] == 0.0
    last_out = inside.copy()
    last_out[-1] = HIGH_UM + 0.5
    assert metrics.step_metrics(t, last_out, LOW_UM, HIGH_UM, 0.0, 0.1)["settling_time_s"] is None
    exit_at_5 = inside.copy()
    exit_at_5[5] = HIGH_UM - 0.3  # one sample outside: settled from the next sample on
    out = metrics.step_metrics(t, exit_at_5, LOW_UM, HIGH_UM, 0.0, 0.1)
    assert out["settling_time_s"] == pytest.approx(6e-3, abs=1e-15)


def test_crossing_time_interpolates_linearly():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 1.0, 5.0, 6.0])
    assert metrics._crossing_time_s(t, y, 3.0) == pytest.approx(1.5)
    assert metrics._crossing_time_s(t, y, 0.0) == 0.0
    assert metrics._crossing_time_s(t, y, 7.0) is None


def test_square_reference_uses_the_first_rising_edge_and_half_a_period():
    """compute_metrics on a square: the window ends at first_rise + period/2 (the falling edge)."""
    dt = 1e-3
    square = signals.Square(low_um=LOW_UM, high_um=HIGH_UM, period_s=0.6, first_rise_s=0.1003)
    t = np.arange(0, 1.2, dt)
    r = square.samples(t)
    y = _second_order_step(t, square.first_rise_s)
    y[t >= square.first_rise_s + 0.3] = LOW_UM + 5.0  # after the falling edge: ignored
    direct = metrics.step_metrics(t, y, LOW_UM, HIGH_UM, square.first_rise_s, 0.4003)
    out = metrics.compute_metrics(square, t, r, y, dt)
    for key in ("rise_time_s", "settling_time_s", "overshoot_pct"):
        assert out[key] == direct[key], key
    assert out["settling_time_s"] is not None
    assert out["phase_lag_deg"] is None
    step = metrics.compute_metrics(signals.Step(LOW_UM, HIGH_UM, 0.1003), t, r, y, dt)
    assert step["settling_time_s"] is None  # the whole run is the window: outside at its end


# --------------------------------------------------------------------------------------------
# Edges of each definition: window bounds, empty and tiny inputs, exact keys, dispatch

STEP_KEYS = {"rise_time_s", "settling_time_s", "settling_time_from_zero_s", "overshoot_pct"}
SINE_KEYS = {"phase_lag_deg", "phase_lag_fundamental_deg", "phase_lag_peak_delay_deg",
             "peak_delay_samples"}
WINDOWED_KEYS = {"rmse_steady_um", "max_abs_error_steady_um", "rmse_steady_no_redraw_um",
                 "max_abs_error_steady_no_redraw_um", "plant_changes"}
ALL_KEYS = STEP_KEYS | SINE_KEYS | WINDOWED_KEYS | {"rmse_um", "max_abs_error_um"}


def test_crossing_time_edges():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    assert metrics._crossing_time_s(t, np.array([1.0, 2.0, 3.0, 4.0]), 0.5) == 0.0  # at once
    assert metrics._crossing_time_s(t, np.array([0.0, 1.0, 5.0, 6.0]), 0.5) == pytest.approx(0.5)
    # flat exactly on the level, then above: the first sample on the level is the crossing
    assert metrics._crossing_time_s(t, np.array([0.0, 5.0, 5.0, 6.0]), 5.0) == 1.0


def test_step_window_bounds_edge_inclusive_end_exclusive():
    dt = 1e-3
    t = np.arange(0, 0.02, dt)
    y = np.full_like(t, 10.0)
    y[:5] = 0.0
    y[5] = 0.0  # the edge sample (t = 5 ms) still at low: part of the window
    y[6] = 5.0  # 10 % is crossed 0.2 samples after the edge
    y[2] = 30.0  # before the edge: not part of the window
    out = metrics.step_metrics(t, y, 0.0, 10.0, 5 * dt, 15 * dt)
    assert out["rise_time_s"] == pytest.approx(dt * (1.0 + 0.8 - 0.2), abs=1e-12)
    assert out["overshoot_pct"] == 0.0  # the spike before the edge is ignored
    y[15] = 0.0  # the sample at the window's end is outside the window
    out = metrics.step_metrics(t, y, 0.0, 10.0, 5 * dt, 15 * dt)
    assert out["settling_time_s"] == pytest.approx(2 * dt, abs=1e-12)
    y[14] = 0.0  # ... and the one before it is inside: unsettled
    assert metrics.step_metrics(t, y, 0.0, 10.0, 5 * dt, 15 * dt)["settling_time_s"] is None


def test_step_metrics_of_too_few_samples_are_exactly_the_four_nones():
    t = np.arange(0, 0.01, 1e-3)
    y = np.full_like(t, 10.0)
    out = metrics.step_metrics(t, y, 0.0, 10.0, 0.009, 0.02)  # one sample in the window
    assert out == {key: None for key in STEP_KEYS}
    two = metrics.step_metrics(t, y, 0.0, 10.0, 0.008, 0.02)  # two samples: figures exist
    assert two["overshoot_pct"] == 0.0 and two["settling_time_s"] == 0.0


def test_a_sample_exactly_on_the_band_edge_is_inside():
    t = np.arange(0, 0.01, 1e-3)
    y = np.full_like(t, 50.0)
    y[4] = 51.0  # |51 - 50| = 1.0 = 0.02 * 50 exactly
    assert metrics.step_metrics(t, y, 0.0, 50.0, 0.0, 0.01)["settling_time_s"] == 0.0


def test_a_run_that_diverged_on_a_nan_reading_has_no_overshoot_or_settling_time():
    """The master keeps a NaN reading as a diverged run's last row: y rose to 50 % over the
    high level, then read NaN.  The overshoot was 0 (Python's max(0.0, nan) is 0.0) and the
    NaN sample counted as inside the band, so the run "settled" on it."""
    t = np.arange(0, 2.0, 1e-3)
    ref = signals.Square(0.0, 10.0, 3.0, 1.5)
    y = np.where(t >= 1.5, 10.0 * (1.0 - np.exp(-(t - 1.5) / 0.005)), 0.0)
    y[1700:] += np.linspace(0.0, 5.0, 300)
    y[-1] = np.nan
    out = metrics.compute_metrics(ref, t, ref.samples(t), y, 1e-3)
    assert math.isnan(out["overshoot_pct"]) and out["settling_time_s"] is None
    assert out["settling_time_from_zero_s"] is None
    assert out["rise_time_s"] == pytest.approx(0.005 * math.log(9.0), abs=1e-3)  # before it
    y[-1] = 15.0  # the same run with a number there: overshoot and no settling, as before
    out = metrics.compute_metrics(ref, t, ref.samples(t), y, 1e-3)
    assert out["overshoot_pct"] == pytest.approx(50.0) and out["settling_time_s"] is None


def test_a_peak_delay_window_holding_a_nan_reading_gives_no_delay():
    """A 2 Hz sine followed 9 samples late that read NaN at its last row, 2.624 s, the end of
    the last maximum's search window: argmax picked the NaN, a delay of 43.3 samples."""
    dt, f = 1e-3, 2.0
    t = np.arange(2625) * dt
    ref = signals.Sine(10.0, f)
    y = ref.samples(t - 9 * dt)
    assert metrics.compute_metrics(ref, t, ref.samples(t), y, dt)["peak_delay_samples"] == 9.0
    y[-1] = np.nan
    out = metrics.compute_metrics(ref, t, ref.samples(t), y, dt)
    assert math.isnan(out["phase_lag_deg"]) and math.isnan(out["peak_delay_samples"])
    assert math.isnan(out["phase_lag_peak_delay_deg"])


def test_tracking_errors_of_nothing_and_of_one_sample():
    assert metrics.tracking_errors(np.array([]), np.array([])) == {"rmse_um": None,
                                                                  "max_abs_error_um": None}
    assert metrics.tracking_errors(np.array([2.0]), np.array([-1.0])) == {
        "rmse_um": 3.0, "max_abs_error_um": 3.0}


@pytest.mark.parametrize("angle, wrapped", [(0.0, 0.0), (190.0, -170.0), (-190.0, 170.0),
                                            (180.0, 180.0), (-180.0, 180.0), (540.0, 180.0),
                                            (359.0, -1.0), (-359.0, 1.0), (179.5, 179.5)])
def test_wrap_to_minus_180_exclusive_180_inclusive(angle, wrapped):
    assert metrics._wrap_deg(angle) == pytest.approx(wrapped, abs=1e-12)


def _spike_train(size, period, max_delays, min_delays):
    """r = sin(2 pi k / period); y = +1 spikes d samples after r's maxima (25 + period k) and
    -1 spikes after its minima (75 + period k), zero elsewhere: y's extremum near each of r's
    is that spike, so each pair's delay is known by construction."""
    k = np.arange(size)
    r = np.sin(2 * math.pi * k / period)
    y = np.zeros(size)
    for j, d in enumerate(max_delays):
        y[period // 4 + period * j + d] = 1.0
    for j, d in enumerate(min_delays):
        y[3 * period // 4 + period * j + d] = -1.0
    return r, y


@pytest.mark.parametrize("size, used", [
    # the first maximum (25) has no whole search window (+-50 samples) before it: skipped;
    # 500 samples: segments 0..4, the last minimum (475) has none after it: skipped too
    (500, ([6, 9, 12, 15], [-4, -8, -12, -16])),
    # 599 samples: still five whole segments (the sixth, 99 samples, is not one)
    (599, ([6, 9, 12, 15], [-4, -8, -12, -16, -20])),
])
def test_peak_delay_is_the_mean_over_the_extrema_of_whole_periods(size, used):
    r, y = _spike_train(size, 100, [3, 6, 9, 12, 15], [-4, -8, -12, -16, -20])
    expected = np.mean(used[0] + used[1])
    assert metrics.peak_delay_samples(r, y, 100) == pytest.approx(expected, abs=1e-12)


def test_peak_delay_searches_half_a_period_either_side():
    t = np.arange(400)
    r = np.sin(2 * math.pi * t / 100)
    far = np.sin(2 * math.pi * (t - 40) / 100)  # 0.4 period late: found
    assert metrics.peak_delay_samples(r, far, 100) == pytest.approx(40.0)


def test_peak_delay_of_a_run_shorter_than_a_period_is_none():
    assert metrics.peak_delay_samples(np.zeros(50), np.zeros(50), 100) is None


def test_sine_metrics_need_one_period_of_steady_samples_and_return_exactly_the_four_keys():
    dt, f = 1e-3, 2.0
    t = np.arange(0, 0.999, dt)  # 499 samples from t = 0.5 s: less than one period
    r = np.sin(2 * math.pi * f * t)
    assert metrics.sine_metrics(t, r, r, f, dt) == {key: None for key in SINE_KEYS}
    t = np.arange(0, 1.0, dt)  # exactly one period (500 samples) from t = 0.5 s: computed
    r = np.sin(2 * math.pi * f * t)
    y = np.sin(2 * math.pi * f * (t - 3 * dt))
    out = metrics.sine_metrics(t, r, y, f, dt)
    assert set(out) == SINE_KEYS
    assert out["phase_lag_fundamental_deg"] == pytest.approx(360 * f * 3 * dt, abs=1e-9)
    assert out["peak_delay_samples"] is None  # no extremum with a whole search window
    assert out["phase_lag_peak_delay_deg"] is None
    t = np.arange(0, 2.0, dt)
    out = metrics.sine_metrics(t, np.sin(2 * math.pi * f * t),
                               np.sin(2 * math.pi * f * (t - 3 * dt)), f, dt)
    assert out["peak_delay_samples"] == pytest.approx(3.0)
    assert out["phase_lag_peak_delay_deg"] == pytest.approx(360 * f * 3 * dt)


def test_sine_steady_window_starts_at_one_period():
    """A disturbance before t = 1/f is outside the fitted window, one at t = 1/f inside."""
    dt, f = 1e-3, 2.0
    t = np.arange(0, 2.0, dt)
    r = np.sin(2 * math.pi * f * t)
    y = r.copy()
    y[499] += 5.0  # t = 0.499 s < 0.5 s
    assert metrics.sine_metrics(t, r, y, f, dt)["phase_lag_fundamental_deg"] == \
        pytest.approx(0.0, abs=1e-12)
    y[500] += 5.0  # t = 0.5 s: counted
    assert abs(metrics.sine_metrics(t, r, y, f, dt)["phase_lag_fundamental_deg"]) > 1e-3


def test_compute_metrics_keys_and_dispatch_for_every_reference():
    dt = 1e-3
    t = np.arange(0, 2.0, dt)
    sine = signals.Sine(amplitude_um=5.0, frequency_hz=2.0)
    r = sine.samples(t)
    y = 5.0 * np.sin(2 * math.pi * 2.0 * (t - 4 * dt))
    out = metrics.compute_metrics(sine, t, r, y, dt)
    assert set(out) == ALL_KEYS
    assert {k: out[k] for k in SINE_KEYS} == metrics.sine_metrics(t, r, y, 2.0, dt)
    assert all(out[k] is None for k in STEP_KEYS)
    ramp = metrics.compute_metrics(signals.Ramp(1000.0), t, r, y, dt)
    assert set(ramp) == ALL_KEYS and all(ramp[k] is None for k in STEP_KEYS | SINE_KEYS)
    down = metrics.compute_metrics(signals.Step(10.0, 0.0, 0.5), t, r, y, dt)
    flat = metrics.compute_metrics(signals.Step(10.0, 10.0, 0.5), t, r, y, dt)
    for figures in (down, flat):  # only a rising step has step figures
        assert set(figures) == ALL_KEYS and all(figures[k] is None for k in STEP_KEYS)
    empty = metrics.compute_metrics(signals.Ramp(1000.0), t[:0], r[:0], y[:0], dt)
    assert set(empty) == ALL_KEYS
    assert all(empty[k] is None for k in STEP_KEYS | SINE_KEYS | {"rmse_um", "max_abs_error_um"})


def test_compute_metrics_windows_end_at_the_falling_edge_or_the_run():
    """Square: the window ends at first_rise + period/2 (a dip before it counts, after it not);
    a run that ends earlier ends the window with its last sample (included)."""
    dt = 1e-3
    square = signals.Square(low_um=0.0, high_um=10.0, period_s=0.6, first_rise_s=0.1)
    t = np.arange(0, 1.2, dt)
    r = square.samples(t)
    y = np.where(t >= 0.1, 10.0, 0.0)
    y[(t > 0.33) & (t < 0.34)] = 9.0  # dip in (t_e + period/3, t_e + period/2): counted
    out = metrics.compute_metrics(square, t, r, y, dt)
    assert out["settling_time_s"] == pytest.approx(0.34 - 0.1, abs=1e-9)
    short_t = t[t < 0.2]
    short_y = y[t < 0.2].copy()
    short_y[-1] = 0.0  # the run's last sample, outside the band: unsettled
    short = metrics.compute_metrics(square, short_t, r[t < 0.2], short_y, dt)
    assert short["settling_time_s"] is None
    short_y[-1] = 10.0
    short_y[-2] = 0.0  # the one before it: settled at the last sample
    short = metrics.compute_metrics(square, short_t, r[t < 0.2], short_y, dt)
    assert short["settling_time_s"] == pytest.approx(0.199 - 0.1, abs=1e-9)


def test_peak_delay_uses_an_extremum_whose_window_just_fits_at_either_end():
    """r's first maximum at exactly half a period from the start (window from sample 0) and its
    last minimum exactly half a period before the end (window up to the last sample): both used."""
    period = 100
    k = np.arange(3 * period)
    r = np.sin(2 * math.pi * (k - 25) / period)  # maxima at 50, 150, 250; minima at 100, 200, 0
    y = np.zeros(k.size)
    for centre, delay, sign in ((50, 7, 1.0), (150, 7, 1.0), (250, 7, 1.0), (100, -3, -1.0),
                                (200, -3, -1.0)):
        y[centre + delay] = sign
    # minimum of the first segment at index 0: lo = -50, skipped; the maximum at 250 has its
    # window [200, 300) ending exactly at the end: used
    assert metrics.peak_delay_samples(r, y, period) == pytest.approx((7 * 3 - 3 * 2) / 5)


def test_the_samples_after_redraws_are_those_of_every_changes_span():
    """The spans after the true plant's changes, found by one search, against the union of
    every change's span built one by one (random schedules, spans that overlap and that do
    not, changes on the first and last samples)."""
    from cosim.loop.metrics import _after_redraws

    rng = np.random.default_rng(5)
    t_s = np.arange(3000) * 1e-3
    for trial in range(200):
        index = np.cumsum(rng.random(t_s.size) < rng.choice([0.002, 0.02, 0.2])) % 10
        exclusion_s = float(rng.choice([0.0, 1e-3, 0.004, 0.05, 0.3]))
        expected = np.zeros(t_s.size, dtype=bool)
        if exclusion_s > 0.0:
            for change in np.nonzero(np.diff(index))[0] + 1:
                t_c = t_s[change]
                expected |= (t_s >= t_c - 1e-12) & (t_s < t_c + exclusion_s - 1e-9)
        np.testing.assert_array_equal(_after_redraws(t_s, index, exclusion_s), expected)
    assert not _after_redraws(t_s, np.zeros(t_s.size, int), 0.1).any()


def test_the_run_plot_shows_the_true_plants_the_run_drew(tmp_path):
    """The plot's "true plant" poles are those of the plants the run drew, `[plant]` scales
    applied (a drift case's moved poles, complex ones as gaps), not the shipped table's; a
    foreign FMU of the pzt_stage interface has the plants the run sets on it, a plant FMU of
    its own interface none known, and they are not drawn."""
    from cosim.loop.plots import plot_run, true_model_pzk, true_plants
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR
    from cosim.plant.data import load_plant_set

    base = load_scenario(SCENARIOS_DIR / "square_cs.toml")
    moved = with_overrides(base, {"plant.a0_scale": 0.6, "plant.a1_scale": 1.4,
                                  "plant.kind": "lti", "duration_s": 0.3})
    plants = true_plants(moved)
    shipped = load_plant_set().identified
    assert [g.a0 for g in plants] == pytest.approx([0.6 * g.a0 for g in shipped])
    index = np.array([1, 2, 3])
    assert not np.allclose(true_model_pzk(index, plants)[:, :2], true_model_pzk(index)[:, :2])
    complex_poles = with_overrides(base, {"plant.a1_scale": 0.5, "plant.a0_scale": 1.5})
    assert np.isnan(true_model_pzk(index, true_plants(complex_poles))[:, 0]).all()
    foreign = dataclasses.replace(base, plant=dataclasses.replace(base.plant, fmu_path="x.fmu"))
    assert true_plants(foreign) == true_plants(base)  # its slots are set from [plant]
    plain = dataclasses.replace(base, plant=dataclasses.replace(
        base.plant, fmu_path="x.fmu", fmu_input="u", fmu_output="x", switch_period_s=0.0))
    assert true_plants(plain) is None
    plot_run(simulate(moved), tmp_path / "plot.png")
    assert (tmp_path / "plot.png").stat().st_size > 10_000


def test_the_run_plot_draws_the_models_by_figures_complex_poles_have_too(tmp_path):
    """The plot's last panels are the DC gain b0/a0 and a1 (p1 + p2, or 2 zeta wn) of the
    true plant and of the predictor's model, finite where the poles are complex (the poles
    p1, p2 drawn before were NaN there: an empty panel with a legend); the model in use
    is read from the run's models in use, sample by sample."""
    from cosim.loop.plots import model_figures, models_per_sample, plot_run, true_plants
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR
    from cosim.plant.data import PlantModel

    gain, a1 = model_figures([4.0e5, 2.0e5], [300.0, 500.0], [4.0e4, 1.0e4])
    assert list(gain) == [10.0, 20.0] and list(a1) == [300.0, 500.0]
    g0, g1 = (PlantModel(name=n, b1=1.0, b0=b0, a1=10.0, a0=a0)
              for n, b0, a0 in (("a", 4.0, 2.0), ("b", 9.0, 3.0)))
    b0, a1, a0 = models_per_sample(((0, g0), (3, g1)), 5)
    assert list(b0) == [4.0, 4.0, 4.0, 9.0, 9.0] and list(a0) == [2.0, 2.0, 2.0, 3.0, 3.0]
    assert list(a1) == [10.0] * 5
    base = load_scenario(SCENARIOS_DIR / "square_me_cs.toml")
    complex_poles = with_overrides(base, {"plant.a1_scale": 0.5, "plant.a0_scale": 1.5,
                                          "plant.kind": "lti", "duration_s": 2.0})
    plants = true_plants(complex_poles)
    assert all(g.a1 ** 2 < 4 * g.a0 for g in plants)  # every one complex
    assert np.isfinite(model_figures(*([getattr(g, n) for g in plants]
                                       for n in ("b0", "a1", "a0")))).all()
    run = simulate(complex_poles)
    assert np.isfinite(model_figures(*models_per_sample(run.models_in_use, 2000))).all()
    plot_run(run, tmp_path / "plot.png")
    assert (tmp_path / "plot.png").stat().st_size > 10_000


def test_the_run_plots_true_dc_gain_drifts_with_the_plants_gain(tmp_path, monkeypatch):
    """With `plant.gain_drift_per_s` the "true plant" DC gain of the plot is the drifting
    plant's, (1 + drift t) times the drawn slot's, as the plant runs it
    (`cosim.drift.true_model_at`): drawn without it, a 2 %/s drift on a 4 s sine put the
    predictor's model, which tracked the stage, 8 % above the "true plant" line at the end."""
    from matplotlib.figure import Figure

    from cosim.drift import true_model_at
    from cosim.loop.own_design import scenario_plant_set
    from cosim.loop.plots import plot_run
    from cosim.loop.runner import plant_config, simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"),
                              {"plant.gain_drift_per_s": 0.05, "plant.kind": "lti",
                               "duration_s": 2.0})
    run = simulate(scenario)
    figures = []
    monkeypatch.setattr(Figure, "savefig", lambda self, path, **kw: figures.append(self))
    plot_run(run, tmp_path / "plot.png")
    ax_gain = figures[0].axes[-2]
    assert ax_gain.get_ylabel().startswith("DC gain")
    (true_line,) = [line for line in ax_gain.get_lines() if line.get_label() == "true plant"]
    ts = run.timeseries
    config = plant_config(scenario, scenario_plant_set(scenario).identified)
    expected = [(m.b0 / m.a0) for m in (true_model_at(scenario, ts, i, config)
                                        for i in range(len(ts["t_s"])))]
    np.testing.assert_allclose(true_line.get_ydata(), expected, rtol=1e-12)
    slots = [config.plants[int(i) - 1] for i in ts["plant_index"]]
    undrifted = np.array([g.b0 / g.a0 for g in slots])
    assert true_line.get_ydata()[-1] / undrifted[-1] == pytest.approx(1.0 + 0.05 * 1.999)


def test_the_model_panels_show_every_model_the_predictor_used(tmp_path, monkeypatch):
    """The DC-gain and a1 panels keep the starting model G0 in view: held only until the first
    accepted estimate, it fell outside the quantile limits (on a plant 25 % above nominal the
    G0 line sat below the axis)."""
    from matplotlib.figure import Figure

    from cosim.loop.plots import (model_axis_limits, model_figures, models_per_sample,
                                  plot_run, true_plants)
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    true = np.full(10_000, 8.9)
    used = np.concatenate([np.full(10, 7.1), np.full(9_990, 8.9)])
    low, high = model_axis_limits(true, used)
    assert low < 7.1 and high > 8.9
    assert model_axis_limits(None, used)[0] < 7.1
    assert model_axis_limits(true, np.full(10_000, np.nan)) is not None

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                              {"plant.b1_scale": 1.25, "plant.b0_scale": 1.25,
                               "plant.kind": "lti", "plant.switch_period_s": 0.0,
                               "duration_s": 1.0})
    run = simulate(scenario)
    steps = len(run.timeseries["t_s"])
    gain, a1 = model_figures(*models_per_sample(run.models_in_use, steps))
    assert len(run.models_in_use) > 1 and gain[0] != gain[-1]
    figures = []
    monkeypatch.setattr(Figure, "savefig", lambda self, path, **kw: figures.append(self))
    plot_run(run, tmp_path / "plot.png")
    ax_gain, ax_a1 = figures[0].axes[-2:]
    for ax, series in ((ax_gain, gain), (ax_a1, a1)):
        low, high = ax.get_ylim()
        assert low <= np.nanmin(series) and np.nanmax(series) <= high
    assert true_plants(scenario) is not None
