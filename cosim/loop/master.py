"""The fixed-step master: steps plant, reference filter, controller and estimator at T.

The master composes components through their interfaces only (:mod:`cosim.loop.interfaces`:
``Plant``, ``Estimator``, ``Guard``, ``Controller``, ``ReferenceFilter``) and records every signal into arrays allocated
before the first step.

One step k (t = k T), coupling ``"direct"`` (default)
    1. read the plant: y(k), y_true(k), the active true plant;
    2. stop if y or y_true is not finite or beyond ``divergence_limit_um``;
    3. the guard (when it has ``observe``) and the estimator take (y(k), v(k-1)) (the voltage
       applied over the last step; 0 at k = 0);
       every ``update_period_samples`` samples (k > 0) its newest estimate goes through the
       guard and, when accepted, to the controller (which adapts its PIs) and to the
       pre-compensator (redesigned for the new model and gains).  An estimator that raises is
       counted and skipped: the loop goes on with the last good model;
    4. filter the reference (Cpre, if any) over r(k) .. r(k + lookahead);
    5. the controller computes v(k) from the (filtered) reference and y(k); a supervisor
       predicts with the filtered reference and scores its candidates against the raw one;
    6. the plant is stepped over [t, t + T] with v(k) held (ZOH).
Coupling ``"delayed"``
    The plant gets the controller's output one step late, v_applied(k) = v(k - 1) (v(-1) = 0):
    what a master such as libcosim does, which transfers values between FMUs only after all of
    them have stepped.  The recorded ``v_volt`` is always the voltage applied to the plant.
    With the scenario's ``delay_compensation`` the runner hands the master a
    :class:`cosim.loop.compensation.DelayCompensator`, which answers at step k with the voltage
    of sample k + 1 (and records that sample's controller), and before the first step with
    v(0) from r(0) and y(0) (``initial_voltage``, which the plant gets over [t_0, t_1] in place
    of v(-1) = 0): the loop is the direct one again.
    M.E. then runs one sample ahead too (``estimation_ahead``): at step k the compensator first
    computes sample k again from y(k) (``measure``); the guard and the estimator take the
    complete row (y(k), v over [t_k, t_k+1]) (known at step k: the plant got it from the last
    step; ``observe_row``, an estimator with ``v_lag_samples = 0``), the direct loop's step
    k + 1 work; and every ``update_period_samples`` samples (k + 1 > 0) the estimate goes through
    the guard and, accepted, to the controller before it computes sample k + 1 (recorded from
    sample k + 1 on, as the direct loop records it).  With Cpre the compensator runs it itself
    (the master's ``prefilter`` is then None) as part of the state it computes again, and the
    record's ``r_filtered_um`` is its ``r_filtered_um``, Cpre r(k) of sample k.  The controller
    FMU does the same inside.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cosim.loop.interfaces import Estimator, Plant
from cosim.loop.interfaces import Controller, Guard, ReferenceFilter
from cosim.plant.data import PlantModel, model_pzk
from cosim.schema import plain_scalar

__all__ = [
    "COUPLINGS", "MasterRecord", "PROGRESS_CHUNK", "estimator_feed_problem", "record_estimation",
    "run_master",
]

COUPLINGS = ("direct", "delayed")
PROGRESS_CHUNK = 1000


@dataclass
class MasterRecord:
    """Everything the master recorded; arrays hold ``steps_done`` samples (t = k T)."""

    t_s: np.ndarray
    r_um: np.ndarray
    r_filtered_um: np.ndarray
    y_um: np.ndarray
    y_true_um: np.ndarray
    v_volt: np.ndarray
    controller: np.ndarray
    plant_index: np.ndarray
    model_columns: np.ndarray
    """Predictor model in use at each sample as columns p1, p2 (rad/s), z (rad/s), k = b1
    (um/(V s)), a1 (1/s), a0 (1/s^2): :func:`model_columns`; the poles NaN where complex, the
    coefficients rebuild it whatever its poles."""
    estimate_columns: np.ndarray
    """The estimator's latest estimate handed to the guard (accepted or not), same columns,
    held until the next one; NaN before the first (and without an estimator)."""
    models_in_use: list[tuple[int, PlantModel]] = field(default_factory=list)
    """The predictor's model from sample 0 and each one adopted, as (first sample, model): the
    coefficients."""
    complete: bool = True
    message: str = ""
    steps_done: int = 0
    model_updates: int = 0
    rejected_estimates: int = 0
    estimator_failures: int = 0
    first_estimator_error: str = ""
    """The estimator's first raise, with its time ("" when it never raised)."""
    first_adaptation_error: str = ""
    """The first accepted estimate the adaptation could not use, with its time ("" when none)."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def switch_count(self) -> int:
        """Number of changes of the applied controller."""
        return int(np.count_nonzero(np.diff(self.controller))) if self.controller.size else 0


def _allocate(steps: int, sample_time_s: float) -> MasterRecord:
    empty = np.full(steps, np.nan)
    return MasterRecord(
        t_s=np.arange(steps) * sample_time_s,
        r_um=empty.copy(), r_filtered_um=empty.copy(), y_um=empty.copy(),
        y_true_um=empty.copy(), v_volt=empty.copy(),
        controller=np.zeros(steps, dtype=np.int64), plant_index=np.zeros(steps, dtype=np.int64),
        model_columns=np.full((steps, MODEL_COLUMNS), np.nan),
        estimate_columns=np.full((steps, MODEL_COLUMNS), np.nan),
    )


def _truncate(record: MasterRecord, steps_done: int) -> MasterRecord:
    for name in ("t_s", "r_um", "r_filtered_um", "y_um", "y_true_um", "v_volt", "controller",
                 "plant_index", "model_columns", "estimate_columns"):
        setattr(record, name, getattr(record, name)[:steps_done])
    record.steps_done = steps_done
    return record


def run_master(plant: Plant, controller: Controller, reference_um: np.ndarray, *,
               sample_time_s: float, steps: int, model: PlantModel,
               estimator: Estimator | None = None, guard: Guard | None = None,
               prefilter: ReferenceFilter | None = None, update_period_samples: int = 10,
               coupling: str = "direct", divergence_limit_um: float = 200.0,
               progress=None, estimation_ahead: bool = False) -> MasterRecord:
    """Run the closed loop for ``steps`` samples and return the record.

    Parameters
    ----------
    plant : Plant
        Stepped with the held voltage (V); read for y and y_true (um).
    controller : Controller
        The supervisor or a fixed PI.
    reference_um : ndarray
        r at t = k T for k = 0 .. steps - 1 + ``controller.lookahead_samples`` (um).
    sample_time_s : float
        T, s.
    steps : int
        Number of master steps.
    model : PlantModel
        The controller's model at the start (G0), recorded until an estimate replaces it.
    estimator : Estimator, optional
        Fed (y(k), v(k)) every sample (M.E.).
    guard : Guard, optional
        ``guard.accept(model) -> PlantModel | None`` and ``guard.rejected_count``; without a
        guard, estimates with a pole in the closed right half plane are rejected.
    prefilter : ReferenceFilter, optional
        Cpre on the reference path.
    update_period_samples : int
        Estimates reach the controllers every this many samples.
    coupling : {"direct", "delayed"}
    divergence_limit_um : float
        Stop (record marked incomplete) when |y| exceeds this or y is not finite.
    progress : optional
        A tqdm-like object; ``update(n)`` is called every :data:`PROGRESS_CHUNK` steps.
    estimation_ahead : bool
        With ``coupling = "delayed"`` and a controller that answers a sample ahead (it has
        ``measure``, :class:`cosim.loop.compensation.DelayCompensator`): M.E. one sample ahead
        (the module's docstring); the estimator must take complete rows (``v_lag_samples`` 0).

    BLAS is limited to one thread for the run (threadpoolctl): the supervisor's matrix-vector
    product is too small to gain from threads, and on a shared machine a second BLAS thread
    made it slower (measured in ``benchmarks/bench_loop.py``).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _run(plant, controller, reference_um, sample_time_s=sample_time_s, steps=steps,
                    model=model, estimator=estimator, guard=guard, prefilter=prefilter,
                    update_period_samples=update_period_samples, coupling=coupling,
                    divergence_limit_um=divergence_limit_um, progress=progress,
                    estimation_ahead=estimation_ahead)


def _run(plant: Plant, controller: Controller, reference_um: np.ndarray, *,
         sample_time_s: float, steps: int, model: PlantModel, estimator: Estimator | None,
         guard: Guard | None, prefilter: ReferenceFilter | None, update_period_samples: int,
         coupling: str, divergence_limit_um: float, progress, estimation_ahead: bool
         ) -> MasterRecord:
    """:func:`run_master`'s loop (its parameters), with BLAS already limited to one thread (not
    decorated: so that its code, the master's core, is a plain function, which mutmut mutates)."""
    if coupling not in COUPLINGS:
        raise ValueError(f"coupling must be one of {COUPLINGS}, got {coupling!r}")
    if estimation_ahead and estimator is not None:
        _check_ahead(controller, guard, coupling)
    problem = estimator_feed_problem(estimator, bool(estimation_ahead))
    if problem:
        raise ValueError(problem)
    lookahead = int(controller.lookahead_samples)
    if reference_um.shape[0] < steps + lookahead:
        raise ValueError(f"reference has {reference_um.shape[0]} samples, need "
                         f"{steps + lookahead}")
    ahead = bool(estimation_ahead) and estimator is not None
    measure = controller.measure if ahead else None
    record = _allocate(steps, sample_time_s)
    rf_rec, y_rec = record.r_filtered_um, record.y_um
    yt_rec, v_rec = record.y_true_um, record.v_volt
    c_rec, p_rec = record.controller, record.plant_index
    model_changes: list[tuple[int, PlantModel]] = [(0, model)]
    estimate_rec = record.estimate_columns  # raw estimates at their samples, forward-filled at the end
    estimated_at = np.zeros(steps, dtype=bool)
    delayed = coupling == "delayed"
    v_held_volt = 0.0
    v_applied_volt = 0.0
    limit = float(divergence_limit_um)
    steps_done = steps
    r_filled = steps  # samples whose r_filtered is set (not the one a divergent read stops at)
    # Hot loop: bound methods and locals looked up once; r (and r_filtered without Cpre) is
    # copied from the reference after the loop instead of sample by sample.
    read_values = getattr(plant, "read_values", None)
    if read_values is None:
        def read_values(read=plant.read):
            sample = read()
            return sample.y_um, sample.y_true_um, sample.active_index
    plant_step = plant.step
    command = controller.command
    est_update = estimator.update if estimator is not None else None
    # a guard that tests estimates against the recent data sees every sample
    guard_observe = (getattr(guard, "observe_row" if ahead else "observe", None)
                     if estimator is not None else None)
    hand_shift = 1 if ahead else 0  # the sample whose hand-on a step's estimation serves, less k
    filter_ahead = prefilter.filter_ahead if prefilter is not None else None
    # a delay compensator running Cpre itself: its Cpre r(k), computed again from y(k)
    measured_filter = getattr(controller, "prefilter", None) is not None
    if measured_filter and prefilter is not None:
        raise ValueError("the controller runs its own pre-compensator (its prefilter): the "
                         "master's prefilter must be None, or r would be filtered twice")
    select = prefilter.select if prefilter is not None else None
    isfinite = math.isfinite
    span = lookahead + 1
    # a controller a sample ahead (the delay compensators) gives v(0) for the first step of a
    # delayed master, from y(0) read once here (reads do not advance the plant); without one
    # the plant gets v(-1) = 0 there
    initial_voltage = getattr(controller, "initial_voltage", None) if delayed else None
    if initial_voltage is not None and steps > 0:
        v_held_volt = initial_voltage(reference_um[:span], read_values()[0])
    for k in range(steps):
        y_um, y_true_um, active_index = read_values()
        y_rec[k] = y_um
        yt_rec[k] = y_true_um
        p_rec[k] = active_index
        if not (abs(y_um) <= limit and abs(y_true_um) <= limit):
            c_rec[k] = controller.active_controller  # the PI in use when it diverged
            record.complete = False
            record.message = (f"run diverged at t = {k * sample_time_s:.6g} s: y = {y_um:.6g} um"
                              f" (limit |y| <= {limit:g} um); data kept up to this sample")
            steps_done = k + 1
            r_filled = k
            break
        r_ahead = reference_um[k: k + span]
        if measure is not None:
            measure(r_ahead, y_um)
        # the voltage the estimator pairs with y(k): over [t_k-1, t_k], or ahead over [t_k, t_k+1]
        v_row_volt = v_held_volt if ahead else v_applied_volt
        if guard_observe is not None:
            guard_observe(y_um, v_row_volt)
        if est_update is not None:
            try:
                estimate = est_update(y_um, v_row_volt)
            except Exception as exc:  # noqa: BLE001 - any estimator fault: keep the last good model
                _estimator_failed(record, exc, k, sample_time_s)
                estimate = None
            k_hand = k + hand_shift  # ahead, the last step would serve sample `steps`: none
            if (estimate is not None and k_hand != 0 and k_hand % update_period_samples == 0
                    and k_hand < steps):
                if not isinstance(estimate, PlantModel) or not _real_coefficients(estimate):
                    raise _not_a_model(estimator, estimate, k, sample_time_s)
                estimate_rec[k_hand] = model_columns(estimate)
                estimated_at[k_hand] = True
                _hand_on(estimate, guard, controller, prefilter, record, model_changes, k_hand,
                         sample_time_s)
        if filter_ahead is not None:
            r_drive = filter_ahead(r_ahead)
            rf_rec[k] = r_drive[0]
            v_cmd_volt = command(r_drive, y_um, r_ahead)  # driven by Cpre r, scored against r
        else:
            v_cmd_volt = command(r_ahead, y_um)
            if measured_filter:
                rf_rec[k] = controller.r_filtered_um
        active = controller.active_controller
        c_rec[k] = active
        if select is not None:
            select(active)
        v_volt = v_held_volt if delayed else v_cmd_volt
        v_held_volt = v_cmd_volt
        v_applied_volt = v_volt
        v_rec[k] = v_volt
        if not isfinite(v_volt):
            record.complete = False
            record.message = (f"run diverged at t = {k * sample_time_s:.6g} s: the controller "
                              f"gave v = {v_volt!r} V; data kept up to this sample")
            steps_done = r_filled = k + 1
            break
        try:
            plant_step(v_volt, sample_time_s)
        except ValueError as exc:
            record.complete = False
            record.message = f"run stopped at t = {k * sample_time_s:.6g} s: plant refused a step ({exc})"
            steps_done = r_filled = k + 1
            break
        if progress is not None and (k + 1) % PROGRESS_CHUNK == 0:
            progress.update(PROGRESS_CHUNK)
    record.r_um[:steps_done] = reference_um[:steps_done]
    if prefilter is None and not measured_filter:
        rf_rec[:r_filled] = reference_um[:r_filled]
    record.rejected_estimates += (
        int(guard.rejected_count) if (guard is not None and estimator is not None) else 0)
    if guard is not None and estimator is not None and hasattr(guard, "refusals"):
        record.extra["refusals"] = dict(guard.refusals)
    record.models_in_use = model_changes
    _fill_models(record.model_columns, model_changes)
    _hold_rows(record.estimate_columns, estimated_at)
    return _truncate(record, steps_done)


def estimator_feed_problem(estimator, ahead: bool, ahead_name: str = "estimation_ahead"
                           ) -> str | None:
    """What is wrong with feeding ``estimator`` (None: nothing): one sample ahead (``ahead``,
    which ``ahead_name`` turns on) it must take complete rows (``v_lag_samples = 0``), otherwise
    the usual feed (y(t_k), v(t_k-1)) (``v_lag_samples = 1``, the default of one without it)."""
    if estimator is None:
        return None
    lag = getattr(estimator, "v_lag_samples", None if ahead else 1)
    name = type(estimator).__name__
    if ahead and lag != 0:
        return (f"with {ahead_name} the master feeds the estimator complete rows (y(t_k), the "
                f"voltage over [t_k, t_k+1]) one sample ahead: expected an estimator with "
                f"v_lag_samples = 0, {name} has {'none' if lag is None else lag}")
    if not ahead and lag == 0:
        return (f"{name} takes complete rows (v_lag_samples = 0), which the master feeds only "
                f"with {ahead_name}: expected v_lag_samples = 1 (the voltage applied over the "
                f"last step)")
    return None


def _check_ahead(controller, guard, coupling: str) -> None:
    """What M.E. one sample ahead needs of the loop (ValueError naming what is missing)."""
    if coupling != "delayed":
        raise ValueError(f"estimation_ahead needs coupling 'delayed', got {coupling!r}")
    if not callable(getattr(controller, "measure", None)):
        raise ValueError(f"estimation_ahead needs a controller that answers a sample ahead "
                         f"(with measure()); {type(controller).__name__} has none")
    if hasattr(guard, "observe") and not callable(getattr(guard, "observe_row", None)):
        raise ValueError(f"estimation_ahead feeds the guard complete rows: "
                         f"{type(guard).__name__} has observe() but no observe_row()")


def _real_coefficients(model: PlantModel) -> bool:
    """Whether b1, b0, a1, a0 are each a real number (NaN and inf included: the guard refuses
    those), not a string, an array or None."""
    return all(_real(c) for c in (model.b1, model.b0, model.a1, model.a0))


def _real(value) -> bool:
    """A real number: Python's or NumPy's (a 0-d array of one too), not a bool
    (:func:`cosim.schema.plain_scalar` judges the scalar)."""
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    return type(plain_scalar(value)) in (int, float)


def _not_a_model(estimator, estimate, k: int, sample_time_s: float) -> Exception:
    """The error of an estimator whose ``update`` returned something else than a model or None
    (a mistake in its code, not a fault of the run: the run stops at its first estimate)."""
    from cosim.errors import ArgumentTypeError

    if isinstance(estimate, PlantModel):
        return ArgumentTypeError(
            f"estimator {type(estimator).__name__}: update() returned a PlantModel at t = "
            f"{k * sample_time_s:.6g} s whose coefficients are not all real numbers: expected "
            "b1, b0, a1, a0 each a float, got " + ", ".join(
                f"{name} {type(getattr(estimate, name)).__name__}"
                for name in ("b1", "b0", "a1", "a0")))
    return ArgumentTypeError(
        f"estimator {type(estimator).__name__}: update() returned {type(estimate).__name__} "
        f"{_short(estimate)} at t = {k * sample_time_s:.6g} s; expected a "
        "cosim.plant.data.PlantModel (or None while it has no estimate: "
        "cosim.loop.interfaces.Estimator)")


def _short(value) -> str:
    import reprlib

    return reprlib.repr(value)


def _estimator_failed(record: MasterRecord, exc: Exception, k: int, sample_time_s: float) -> None:
    """Count an estimator fault; keep the first one's description."""
    record.estimator_failures += 1
    if not record.first_estimator_error:
        record.first_estimator_error = (f"t = {k * sample_time_s:.6g} s: "
                                        f"{type(exc).__name__}: {exc}")


def _hand_on(estimate, guard, controller, prefilter, record: MasterRecord, model_changes: list,
             k: int, sample_time_s: float) -> None:
    """Every update period: the estimate through the guard, and when accepted to the controller."""
    if guard is not None:
        accepted = guard.accept(estimate)
    elif estimate.is_stable():
        accepted = estimate
    else:
        accepted = None
        record.rejected_estimates += 1
    if accepted is None:
        return
    controller_adapted = False
    try:
        controller.set_model(accepted)
        controller_adapted = True
        if prefilter is not None:
            prefilter.set_model(accepted, *controller.gains)
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        if controller_adapted:  # Cpre's design refused it: the PIs go back to the model in use
            controller.set_model(model_changes[-1][1])
        # an estimate the guard let through but the adaptation cannot use: keep the last model,
        # and tell a guard that can hear it (its model in use is the last one again, and it
        # counts the refusal in its rejected_count); without one the master counts it
        refuse_after_accept = getattr(guard, "refuse_after_accept", None)
        if refuse_after_accept is not None:
            refuse_after_accept()
        else:
            record.rejected_estimates += 1
        if not record.first_adaptation_error:
            record.first_adaptation_error = (f"t = {k * sample_time_s:.6g} s: adaptation to "
                                             f"{accepted}: {exc}")
        return
    record.model_updates += 1
    model_changes.append((k, accepted))


def record_estimation(record: MasterRecord, model: PlantModel,
                      changes: list[tuple[int, PlantModel]],
                      estimates: list[tuple[int, PlantModel]], rejected_estimates: int) -> None:
    """Fill the M.E. columns and counts of ``record`` from a controller that estimates inside
    (the controller FMU): ``model`` in use from sample 0, each accepted one of ``changes`` from
    its sample on, each of ``estimates`` held until the next (NaN before the first), as
    :func:`run_master` records its own estimator's.  Entries beyond ``record.steps_done`` (a run
    stopped early) are left out; a change at ``steps_done`` itself (made at the last step of a
    run stopped early by a controller estimating a sample ahead) is counted, as
    :func:`run_master` counts its own (the caller leaves out what is beyond the planned run)."""
    steps = record.steps_done
    kept = [(k, accepted) for k, accepted in changes if k <= steps]
    record.models_in_use = [(0, model)] + kept
    _fill_models(record.model_columns, record.models_in_use)
    written = np.zeros(steps, dtype=bool)
    for k, estimate in estimates:
        if k < steps:
            record.estimate_columns[k] = model_columns(estimate)
            written[k] = True
    _hold_rows(record.estimate_columns, written)
    record.model_updates = len(kept)
    record.rejected_estimates = int(rejected_estimates)


def _hold_rows(rows: np.ndarray, written: np.ndarray) -> None:
    """Forward-fill ``rows`` in place from the rows flagged in ``written`` (NaN before the first)."""
    last = np.where(written, np.arange(written.size), -1)
    np.maximum.accumulate(last, out=last)
    held = last >= 0
    rows[held] = rows[last[held]]


#: Columns of :func:`model_columns`
MODEL_COLUMNS = 6


def model_columns(model: PlantModel) -> tuple[float, ...]:
    """``(p1, p2, z, k, a1, a0)`` of a model (:func:`cosim.plant.data.model_pzk` and the
    denominator's coefficients): with k = b1 and b0 = -z k, the coefficients rebuild the model
    where its poles, complex, are NaN."""
    return (*model_pzk(model), float(model.a1), float(model.a0))


def _fill_models(out: np.ndarray, changes: list[tuple[int, PlantModel]]) -> None:
    """Forward-fill the :func:`model_columns` from the list of (first sample, model)."""
    for (start, model), (stop, _) in zip(changes, changes[1:] + [(out.shape[0], None)]):
        out[start:stop] = model_columns(model)
