"""Figures of merit of one run, each defined precisely here (and in docs/usage.md).

All figures use the true displacement ``y_true`` (um) against the raw reference r (um), not the
pre-compensated one, sampled at t = k T.

Step figures (square and step references), on the *first rising edge* at t_e, over the window
from t_e to the next falling edge (square: t_e + period/2; step: the end of the run), cut at
the run's end when that comes first (the figures are then of the part the run covers: an
overshoot of 0 for a run stopped before y passed ``high``), with ``low``/``high`` the
reference levels and ``D = high - low``:

``rise_time_s``
    time from the first crossing of ``low + 0.1 D`` to the first crossing of ``low + 0.9 D``
    after t_e, crossings linearly interpolated between samples;
``settling_time_s``
    time from t_e to the sample that follows the window's last sample outside
    ``high +- 0.02 D`` (y stays within the band from it to the window's end; null if y is
    outside the band at the window's last sample);
``settling_time_from_zero_s``
    the study's convention: the same instant measured from t = 0 (``t_e + settling_time_s``);
``overshoot_pct``
    ``100 max(0, max(y) - high) / D`` over the window.

Whole-run figures (every reference): ``rmse_um = sqrt(mean((r - y)^2))`` and
``max_abs_error_um = max |r - y|`` over every recorded sample, t = 0 included (no transient is
excluded; the study calls the latter MAE).

Steady-state figures (every reference), the same over the samples with ``t >= steady_start_s``
(``metrics.steady_start_s`` of the scenario, default 1 s: after the start transient):
``rmse_steady_um`` and ``max_abs_error_steady_um`` (None when the run is shorter).

Redraw-free figures, to separate the error the plant redraws cause: the steady window without
the ``redraw_exclusion_s`` (default 50 ms) after each change of the true plant (a redraw that
draws the plant already in use changes nothing and is not counted):
``rmse_steady_no_redraw_um``, ``max_abs_error_steady_no_redraw_um``; ``plant_changes`` counts the
changes in the whole run.

Phase figures (sine references), over the steady window t >= one reference period, when it
holds at least one full period (else null):

``phase_lag_deg`` (= ``phase_lag_fundamental_deg``)
    lag of y's fundamental behind r's: both are least-squares fitted with
    ``A sin(w t) + B cos(w t) + C``; lag = phase(r) - phase(y), wrapped to (-180, 180];
``phase_lag_peak_delay_deg``
    the study's reading: ``360 f T d``, d the mean delay in samples from each extremum (maximum
    and minimum in each whole reference period of the window, counted from its start) of r to
    the same extremum of y within half a period centred on it; an extremum whose half period
    leaves the window is not counted (sine2_cs, 2 Hz over 3 s: 8 of the 10); ``peak_delay_samples``
    is d.

Figures that do not apply to a reference are None (null in metrics.json).  A run that diverged
on a reading that is not a number keeps it as its last row: a figure over a window that holds it
is NaN (null in metrics.json) or, for the settling time, None (the reading is outside the band).
"""

from __future__ import annotations

import math

import numpy as np

from cosim.loop import signals

__all__ = [
    "SETTLING_BAND", "compute_metrics", "peak_delay_samples", "sine_metrics", "step_metrics",
    "tracking_errors", "windowed_errors",
]

SETTLING_BAND = 0.02
RISE_LOW, RISE_HIGH = 0.1, 0.9


def _crossing_time_s(t_s: np.ndarray, y: np.ndarray, level: float) -> float | None:
    """First time y reaches ``level`` from below, linearly interpolated; None if never."""
    above = np.nonzero(y >= level)[0]
    if above.size == 0:
        return None
    i = int(above[0])
    if i == 0:
        return float(t_s[0])
    y0, y1 = y[i - 1], y[i]
    return float(t_s[i - 1] + (level - y0) / (y1 - y0) * (t_s[i] - t_s[i - 1]))


def step_metrics(t_s: np.ndarray, y_um: np.ndarray, low_um: float, high_um: float,
                 edge_s: float, window_end_s: float) -> dict[str, float | None]:
    """Rise time, settling time (from the edge and from 0) and overshoot of one rising step.

    Parameters
    ----------
    t_s, y_um : ndarray
        Sample times (s) and response (um).
    low_um, high_um : float
        Reference levels before and after the edge.
    edge_s, window_end_s : float
        The edge time and the end of the window (exclusive), s.
    """
    inside = (t_s >= edge_s - 1e-9) & (t_s < window_end_s - 1e-9)
    t_w, y_w = t_s[inside], y_um[inside]
    empty = {"rise_time_s": None, "settling_time_s": None, "settling_time_from_zero_s": None,
             "overshoot_pct": None}
    if t_w.size < 2:
        return empty
    span = high_um - low_um
    t10 = _crossing_time_s(t_w, y_w, low_um + RISE_LOW * span)
    t90 = _crossing_time_s(t_w, y_w, low_um + RISE_HIGH * span)
    rise = None if t10 is None or t90 is None else t90 - t10
    # a reading that is not a number (the last row of a run that diverged on one) is outside
    outside = np.nonzero(~(np.abs(y_w - high_um) <= SETTLING_BAND * abs(span)))[0]
    if outside.size == 0:
        settling = 0.0
    elif outside[-1] == t_w.size - 1:
        settling = None
    else:
        settling = float(t_w[outside[-1] + 1] - edge_s)
    # np.maximum, not max: max(0.0, nan) is 0.0, the overshoot of a run that diverged on a NaN
    overshoot = 100.0 * float(np.maximum(0.0, np.max(y_w) - high_um)) / span
    return {
        "rise_time_s": rise,
        "settling_time_s": settling,
        "settling_time_from_zero_s": None if settling is None else edge_s + settling,
        "overshoot_pct": overshoot,
    }


def tracking_errors(r_um: np.ndarray, y_um: np.ndarray) -> dict[str, float | None]:
    """``rmse_um`` and ``max_abs_error_um`` over all samples."""
    if r_um.size == 0:
        return {"rmse_um": None, "max_abs_error_um": None}
    error = r_um - y_um
    return {"rmse_um": float(np.sqrt(np.mean(error * error))),
            "max_abs_error_um": float(np.max(np.abs(error)))}


def windowed_errors(t_s: np.ndarray, r_um: np.ndarray, y_um: np.ndarray, *,
                    steady_start_s: float, plant_index: np.ndarray | None = None,
                    redraw_exclusion_s: float = 0.05) -> dict[str, float | int | None]:
    """Steady-state and redraw-free RMSE and max |error| (see the module docstring).

    Parameters
    ----------
    t_s, r_um, y_um : ndarray
        Sample times (s), raw reference and true displacement (um).
    steady_start_s : float
        Start of the steady window, s.
    plant_index : ndarray of int, optional
        The true plant at each sample (1-based); its changes are the redraws.
    redraw_exclusion_s : float
        Length left out after each change of the true plant, s.
    """
    steady = t_s >= steady_start_s - 1e-9
    out: dict[str, float | int | None] = {}
    for suffix, mask in (("steady", steady), ("steady_no_redraw",
                                               steady & ~_after_redraws(t_s, plant_index,
                                                                        redraw_exclusion_s))):
        errors = tracking_errors(r_um[mask], y_um[mask])
        out[f"rmse_{suffix}_um"] = errors["rmse_um"]
        out[f"max_abs_error_{suffix}_um"] = errors["max_abs_error_um"]
    out["plant_changes"] = 0 if plant_index is None or plant_index.size < 2 else int(
        np.count_nonzero(np.diff(plant_index)))
    return out


def _after_redraws(t_s: np.ndarray, plant_index: np.ndarray | None,
                   exclusion_s: float) -> np.ndarray:
    """Samples within ``[t_c, t_c + exclusion_s)`` of a change of the true plant at t_c."""
    near = np.zeros(t_s.shape, dtype=bool)
    if plant_index is None or plant_index.size < 2 or exclusion_s <= 0.0:
        return near
    change_t_s = t_s[np.nonzero(np.diff(plant_index))[0] + 1]
    if change_t_s.size == 0:
        return near
    # every span is exclusion_s long, so a sample lies in one when it lies in the span of the
    # latest change at or before it: one search, not one pass per change
    latest = np.searchsorted(change_t_s, t_s + 1e-12, side="right") - 1
    after = latest >= 0
    near[after] = t_s[after] < change_t_s[latest[after]] + exclusion_s - 1e-9
    return near


def _fundamental_phase_rad(t_s: np.ndarray, x: np.ndarray, omega_rad_s: float) -> float:
    basis = np.column_stack([np.sin(omega_rad_s * t_s), np.cos(omega_rad_s * t_s),
                             np.ones_like(t_s)])
    (a, b, _), *_ = np.linalg.lstsq(basis, x, rcond=None)
    return math.atan2(b, a)  # x ~ |.| sin(w t + phase)


def _wrap_deg(angle_deg: float) -> float:
    wrapped = (angle_deg + 180.0) % 360.0 - 180.0
    return 180.0 if wrapped == -180.0 else wrapped


def peak_delay_samples(r_um: np.ndarray, y_um: np.ndarray, period_samples: float) -> float | None:
    """Mean delay (samples) from r's extrema to y's, one maximum and minimum per period (NaN
    when a search window holds a reading that is not a number, as the fit's lag is then)."""
    half = int(round(period_samples / 2))
    whole = int(round(period_samples))
    delays = []
    for start in range(0, r_um.size - whole + 1, whole):
        segment = r_um[start: start + whole]
        for pick, ref_index in ((np.argmax, int(np.argmax(segment))),
                                (np.argmin, int(np.argmin(segment)))):
            centre = start + ref_index
            lo, hi = centre - half, centre + half
            if lo < 0 or hi > y_um.size:
                continue
            window = y_um[lo:hi]
            if not np.all(np.isfinite(window)):  # argmax would pick the NaN
                delays.append(math.nan)
                continue
            delays.append(lo + int(pick(window)) - centre)
    return float(np.mean(delays)) if delays else None


def sine_metrics(t_s: np.ndarray, r_um: np.ndarray, y_um: np.ndarray, frequency_hz: float,
                 sample_time_s: float) -> dict[str, float | None]:
    """Fundamental phase lag and peak delay over t >= one period (see the module docstring)."""
    period_s = 1.0 / frequency_hz
    steady = t_s >= period_s - 1e-9
    none = {"phase_lag_deg": None, "phase_lag_fundamental_deg": None,
            "phase_lag_peak_delay_deg": None, "peak_delay_samples": None}
    if np.count_nonzero(steady) < period_s / sample_time_s:
        return none
    t_w, r_w, y_w = t_s[steady], r_um[steady], y_um[steady]
    omega = 2.0 * math.pi * frequency_hz
    lag = _wrap_deg(math.degrees(_fundamental_phase_rad(t_w, r_w, omega)
                                 - _fundamental_phase_rad(t_w, y_w, omega)))
    delay = peak_delay_samples(r_w, y_w, period_s / sample_time_s)
    return {
        "phase_lag_deg": lag,
        "phase_lag_fundamental_deg": lag,
        "phase_lag_peak_delay_deg": None if delay is None else 360.0 * frequency_hz *
        sample_time_s * delay,
        "peak_delay_samples": delay,
    }


def compute_metrics(reference: signals.Reference, t_s: np.ndarray, r_um: np.ndarray,
                    y_um: np.ndarray, sample_time_s: float, *, steady_start_s: float = 1.0,
                    plant_index: np.ndarray | None = None,
                    redraw_exclusion_s: float = 0.05) -> dict[str, float | None]:
    """Every figure that applies to ``reference`` (the others None).

    ``steady_start_s``, ``plant_index`` and ``redraw_exclusion_s`` define the steady-state and
    redraw-free windows (:func:`windowed_errors`).
    """
    out: dict[str, float | None] = {
        "rise_time_s": None, "settling_time_s": None, "settling_time_from_zero_s": None,
        "overshoot_pct": None, "phase_lag_deg": None, "phase_lag_fundamental_deg": None,
        "phase_lag_peak_delay_deg": None, "peak_delay_samples": None,
    }
    out.update(tracking_errors(r_um, y_um))
    out.update(windowed_errors(t_s, r_um, y_um, steady_start_s=steady_start_s,
                               plant_index=plant_index, redraw_exclusion_s=redraw_exclusion_s))
    end_s = float(t_s[-1]) + sample_time_s if t_s.size else 0.0
    if isinstance(reference, signals.Square):
        out.update(step_metrics(t_s, y_um, reference.low_um, reference.high_um,
                                reference.first_rise_s,
                                min(reference.first_rise_s + reference.period_s / 2.0, end_s)))
    elif isinstance(reference, signals.Step) and reference.final_um > reference.initial_um:
        out.update(step_metrics(t_s, y_um, reference.initial_um, reference.final_um,
                                reference.time_s, end_s))
    elif isinstance(reference, signals.Sine):
        out.update(sine_metrics(t_s, r_um, y_um, reference.frequency_hz, sample_time_s))
    return out
