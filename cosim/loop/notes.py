"""What a finished run's figures ask its user to check: notes that ``cosim run`` prints.

A scenario can be valid and still not be what its author meant: a reference table whose times
were written in milliseconds, an amplifier range typed in millivolts.  Both run without error
and give figures that look like a bad controller.  The notes name the key and the figure; they
are printed, never written into the results (which stay the run's alone).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

__all__ = ["EstimatorFailureWarning", "SATURATED_SHARE_NOTED", "TABLE_SPAN_NOTED",
           "estimation_note", "estimator_failure_note",
           "precompensator_frequency_note", "reference_span_note", "run_notes",
           "saturation_note", "warn_estimator_failures"]

#: A reference table whose times run this many times past the run's end is noted.
TABLE_SPAN_NOTED = 10.0
#: A run whose v sits at the amplifier's limit in more than this share of its samples is noted.
SATURATED_SHARE_NOTED = 0.2


def reference_span_note(scenario) -> str | None:
    """A note when the CSV reference's times run far past the run's end (a table in ms)."""
    reference = scenario.reference
    if getattr(reference, "kind", None) != "csv" or not reference.t_s:
        return None
    table_end_s, duration_s = float(reference.t_s[-1]), float(scenario.duration_s)
    if table_end_s <= TABLE_SPAN_NOTED * duration_s:
        return None
    return (f"reference.path = {reference.path!r}: its times run to {table_end_s:g} s and the "
            f"run lasts {duration_s:g} s, so it followed the first "
            f"{100.0 * duration_s / table_end_s:.2g} % of the table (its first column is t in "
            "seconds: a table in milliseconds is read 1000 times too slow)")


def precompensator_frequency_note(scenario) -> str | None:
    """A note when Cpre's design frequency is 2 pi times the sine's (or 1 / 2 pi of it): a
    frequency in rad/s typed into ``precompensator.frequency_hz``."""
    reference, cpre = scenario.reference, scenario.precompensator
    if not cpre.enabled or cpre.frequency_hz is None or getattr(reference, "kind", None) != "sine":
        return None
    ratio = float(cpre.frequency_hz) / float(reference.frequency_hz)
    if not any(abs(ratio / factor - 1.0) <= 0.01 for factor in (2.0 * math.pi, 0.5 / math.pi)):
        return None
    return (f"precompensator.frequency_hz = {cpre.frequency_hz:g} is {ratio:.4g} times the sine's "
            f"reference.frequency_hz = {reference.frequency_hz:g}: a frequency in rad/s where Hz "
            "is meant (or the other way)? Cpre removes the lag at the frequency it is designed "
            "for (left out, it takes the sine's)")


def saturation_note(result) -> str | None:
    """A note when v sat at the amplifier's limit in much of the run (a range typed in mV)."""
    plant = result.scenario.plant
    v_volt = np.asarray(result.timeseries["v_volt"], float)
    if plant.v_min_volt is None or v_volt.size == 0:
        return None
    low, high = float(plant.v_min_volt), float(plant.v_max_volt)
    tolerance = 1e-9 * max(high - low, 1e-12)
    at_limit = (v_volt <= low + tolerance) | (v_volt >= high - tolerance)
    share = float(np.mean(at_limit))
    if share <= SATURATED_SHARE_NOTED:
        return None
    return (f"v sat at the amplifier's limit in {100.0 * share:.0f} % of the samples "
            f"(plant.v_min_volt .. v_max_volt = {low:g} .. {high:g} V): the stage cannot follow "
            "this reference within that range (the bounds are in volts)")


def estimation_note(result) -> str | None:
    """A note when model estimation was on and adopted none of its estimates: the run was
    C.S. on G0, which its summary line does not show (a windowed estimator of one's own under
    the default physical guard, on a reference that leaves coefficients unexcited)."""
    estimation, metrics = result.scenario.estimation, result.metrics
    if not estimation.enabled or metrics.get("model_updates") != 0:
        return None
    refused = int(metrics.get("rejected_estimates") or 0)
    if refused == 0:
        return None
    reasons = ", ".join(f"{count} {reason}" for reason, count
                        in sorted((metrics.get("refusals") or {}).items()) if count)
    # the reasons are the physical guard's (the nu-gap guard and the controller FMU give none)
    refused_text = f"{refused} refused: {reasons}" if reasons else f"{refused} refused"
    return (f"model estimation ({estimation.estimator}, guard {estimation.guard}) adopted none of "
            f"its estimates ({refused_text}), so the run was C.S. with G0; "
            "docs/estimators.md says what each reference lets an estimate show, and what each "
            "guard asks of it")


class EstimatorFailureWarning(RuntimeWarning):
    """:func:`cosim.loop.runner.simulate` gives this when the run's estimator raised at some of
    its samples (:func:`estimator_failure_note`): the run went on with the model in use."""


def estimator_failure_note(result) -> str | None:
    """A note when the estimator raised at some of its samples: the master kept the model in
    use there (G0 until an estimate is adopted), so a run whose estimator failed at every
    sample was C.S. with G0 although its scenario asks for M.E."""
    metrics = result.metrics
    failures = int(metrics.get("estimator_failures") or 0)
    if failures == 0:
        return None
    steps = int(metrics.get("steps") or 0)
    share = "every one of the run's" if failures >= steps else f"{failures} of the run's {steps}"
    first = " ".join(str(metrics.get("first_estimator_error")).split())  # a note is one line
    adopted_none = int(metrics.get("model_updates") or 0) == 0
    return (f"the estimator raised at {share} samples (the first at {first}); the "
            "run went on with the model in use there (G0 until an estimate is adopted)"
            + (", so it was C.S. with G0" if adopted_none else "")
            + "; metrics.json counts them as estimator_failures")


def warn_estimator_failures(result) -> None:
    """Give an :class:`EstimatorFailureWarning` when :func:`estimator_failure_note` has one."""
    note = estimator_failure_note(result)
    if note is not None:
        warnings.warn(f"{result.scenario.name}: {note}", EstimatorFailureWarning, stacklevel=3)


def run_notes(result) -> list[str]:
    """The notes of a finished run (a :class:`cosim.loop.runner.RunResult`), in order."""
    notes = (reference_span_note(result.scenario), precompensator_frequency_note(result.scenario),
             saturation_note(result), estimator_failure_note(result), estimation_note(result))
    return [note for note in notes if note is not None]
