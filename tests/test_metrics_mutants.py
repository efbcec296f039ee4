"""The steady-state and redraw-free windows of cosim.loop.metrics, against figures counted by
hand: the defaults (steady window from 1 s, 50 ms left out after a change of the true plant),
compute_metrics handing its plant index and exclusion on, the shortest runs that hold a change,
and a change late in a long run (where 1e-12 s is below the time's resolution)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cosim.loop import metrics, signals

# A 3 s run sampled every 10 ms (k = 0 .. 299), r = 0, so the error is y.  The true plant
# changes once, at t = 2.0 s (sample 200).  Errors: 9 at 0.9 s (before the steady window), 5 at
# 1.5 s, 3 at 2.02 s (within 50 ms of the change), 2 at 2.10 s (within 250 ms of it, not 50 ms)
# and 1 at 2.80 s; zero elsewhere.
T_S = np.arange(300) * 0.01
R_UM = np.zeros(300)
Y_UM = np.zeros(300)
Y_UM[[90, 150, 202, 210, 280]] = [9.0, 5.0, 3.0, 2.0, 1.0]
PLANT = np.where(np.arange(300) < 200, 1, 2)

# Steady window from 1 s: samples 100 .. 299 (200 samples), squares 25 + 9 + 4 + 1 = 39.
STEADY_RMSE = math.sqrt(39 / 200)
# Without the 50 ms after the change: samples 200 .. 204 out (t = 2.00 .. 2.04 s; 2.05 s is the
# span's open end), 195 kept, the 3 at 2.02 s among those left out: 39 - 9 = 30.
NO_REDRAW_50MS_RMSE = math.sqrt(30 / 195)
# Without 250 ms: samples 200 .. 224 out, 175 kept, the 3 and the 2 left out: 39 - 9 - 4 = 26.
NO_REDRAW_250MS_RMSE = math.sqrt(26 / 175)


def test_windowed_errors_leave_out_50_ms_after_a_change_by_default():
    out = metrics.windowed_errors(T_S, R_UM, Y_UM, steady_start_s=1.0, plant_index=PLANT)
    assert out["rmse_steady_um"] == pytest.approx(STEADY_RMSE, rel=1e-12)
    assert out["max_abs_error_steady_um"] == 5.0
    assert out["rmse_steady_no_redraw_um"] == pytest.approx(NO_REDRAW_50MS_RMSE, rel=1e-12)
    assert out["max_abs_error_steady_no_redraw_um"] == 5.0
    assert out["plant_changes"] == 1


def test_compute_metrics_defaults_steady_window_from_1_s_and_50_ms_after_a_change():
    out = metrics.compute_metrics(signals.Ramp(0.0), T_S, R_UM, Y_UM, 0.01, plant_index=PLANT)
    assert out["rmse_um"] == pytest.approx(math.sqrt((81 + 39) / 300), rel=1e-12)
    assert out["max_abs_error_um"] == 9.0
    # from 1 s on: the 5 at 1.5 s is in (a window from 2 s would hold only 3, 2 and 1)
    assert out["rmse_steady_um"] == pytest.approx(STEADY_RMSE, rel=1e-12)
    assert out["max_abs_error_steady_um"] == 5.0
    assert out["rmse_steady_no_redraw_um"] == pytest.approx(NO_REDRAW_50MS_RMSE, rel=1e-12)
    assert out["plant_changes"] == 1


def test_compute_metrics_hands_on_its_plant_index_and_exclusion():
    out = metrics.compute_metrics(signals.Ramp(0.0), T_S, R_UM, Y_UM, 0.01, steady_start_s=1.0,
                                  plant_index=PLANT, redraw_exclusion_s=0.25)
    assert out["rmse_steady_um"] == pytest.approx(STEADY_RMSE, rel=1e-12)
    assert out["rmse_steady_no_redraw_um"] == pytest.approx(NO_REDRAW_250MS_RMSE, rel=1e-12)
    assert out["max_abs_error_steady_no_redraw_um"] == 5.0
    assert out["plant_changes"] == 1
    # without a plant index nothing is left out and no change is counted
    none = metrics.compute_metrics(signals.Ramp(0.0), T_S, R_UM, Y_UM, 0.01, steady_start_s=1.0,
                                   redraw_exclusion_s=0.25)
    assert none["rmse_steady_no_redraw_um"] == pytest.approx(STEADY_RMSE, rel=1e-12)
    assert none["plant_changes"] == 0


def test_a_two_sample_run_with_a_change_counts_it_and_leaves_out_its_sample():
    t = np.array([0.0, 0.1])
    index = np.array([1, 2])  # the plant changes at the second (and last) sample
    np.testing.assert_array_equal(metrics._after_redraws(t, index, 0.05), [False, True])
    out = metrics.windowed_errors(t, np.zeros(2), np.array([1.0, 3.0]), steady_start_s=0.0,
                                  plant_index=index, redraw_exclusion_s=0.05)
    assert out["plant_changes"] == 1
    assert out["rmse_steady_um"] == pytest.approx(math.sqrt((1 + 9) / 2), rel=1e-12)
    assert out["max_abs_error_steady_um"] == 3.0
    assert out["rmse_steady_no_redraw_um"] == 1.0
    assert out["max_abs_error_steady_no_redraw_um"] == 1.0
    one = metrics.windowed_errors(t[:1], np.zeros(1), np.array([1.0]), steady_start_s=0.0,
                                  plant_index=index[:1])
    assert one["plant_changes"] == 0 and one["rmse_steady_no_redraw_um"] == 1.0


def test_the_change_sample_is_left_out_at_times_where_1e_12_s_is_below_the_resolution():
    """Sample times from 2e4 s on (a recording with an offset clock, or longer than a run of
    the toolchain, which stops at an hour): a float step of the time there is 3.6e-12 s, so
    t + 1e-12 is t; the sample at the change is still the first of its span [t_c, t_c + 2 ms)."""
    t = 20000.0 + np.arange(10) * 1e-3
    assert t[3] + 1e-12 == t[3]  # the premise: the offset is lost here
    index = np.array([1, 1, 1, 2, 2, 2, 2, 2, 2, 2])
    np.testing.assert_array_equal(metrics._after_redraws(t, index, 0.002),
                                  [False, False, False, True, True, False, False, False, False,
                                   False])
    y = np.zeros(10)
    y[3] = 7.0  # the error at the change itself
    y[6] = 1.0
    out = metrics.windowed_errors(t, np.zeros(10), y, steady_start_s=0.0, plant_index=index,
                                  redraw_exclusion_s=0.002)
    assert out["max_abs_error_steady_um"] == 7.0
    assert out["max_abs_error_steady_no_redraw_um"] == 1.0
    assert out["rmse_steady_no_redraw_um"] == pytest.approx(math.sqrt(1 / 8), rel=1e-12)
