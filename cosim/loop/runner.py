"""``cosim run``: scenario -> components -> master -> results folder.

:func:`simulate` builds the components a scenario names (plant FMU or in-process plant, fixed
PI or switching supervisor, estimator and guard, pre-compensator), runs the master and returns
a :class:`RunResult` in memory.  :func:`write_results` writes ``timeseries.csv``,
``metrics.json`` and ``plot.png`` into a temporary folder beside the target and renames it into
place only when everything is written, so a folder ``DIR/<name>/`` is always complete (or is
the previous run's, untouched).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cosim.plant.interface import BoucWen, PlantConfig
from cosim.errors import UserError, require_type
from cosim.files import json_safe
from cosim.schema import plain_scalar
from cosim.plant.data import PlantModel
from cosim.loop.scenario import CONTROLLER_NAMES, Scenario, scenario_to_dict

__all__ = [
    "CONTROLLER_KINDS", "RunResult", "TIMESERIES_COLUMNS", "estimation_noise_std_um",
    "make_controller", "make_estimator_and_guard", "make_guard", "make_plant",
    "make_prefilter", "metrics_json_text", "plant_config", "scaled_plants", "simulate",
    "timeseries_csv_text", "voltage_limits_volt", "write_results",
]


TIMESERIES_COLUMNS = ("t_s", "r_um", "r_filtered_um", "y_um", "y_true_um", "v_volt",
                      "controller", "plant_index", "p1_rad_s", "p2_rad_s", "z_rad_s", "k",
                      "est_p1_rad_s", "est_p2_rad_s", "est_z_rad_s", "est_k",
                      "a1_per_s", "a0_per_s2", "est_a1_per_s", "est_a0_per_s2")
"""timeseries.csv columns: p1 .. k are the predictor's model (the last accepted estimate, G0
before), est_p1 .. est_k the estimator's latest raw estimate, accepted or not (nan before);
then the denominators' a1, a0 of both, which with k = b1 and b0 = -z k rebuild a model whose
poles are complex (its p1, p2 nan)."""


@dataclass
class RunResult:
    """One simulated scenario, in memory.

    ``timeseries`` maps the :data:`TIMESERIES_COLUMNS` to arrays (``controller`` holds 0, 1, 2
    for f, m, s); ``metrics`` is the content of metrics.json; ``complete`` is False when the run
    stopped early (``message`` says why).
    """

    scenario: Scenario
    timeseries: dict[str, np.ndarray]
    metrics: dict
    complete: bool
    message: str
    models_in_use: tuple = ()
    """The predictor's model from sample 0 and each one adopted, as (first sample, PlantModel)
    (the coefficients: the timeseries' p1, p2 columns are NaN where the poles are complex)."""


# --------------------------------------------------------------------------------------------
# Building the components


def scaled_plants(spec, plants) -> tuple[PlantModel, ...]:
    """The candidate true plants with the ``[plant]`` coefficient scales applied."""
    scales = (spec.b1_scale, spec.b0_scale, spec.a1_scale, spec.a0_scale)
    if scales == (1.0, 1.0, 1.0, 1.0):
        return tuple(plants)
    return tuple(
        replace(m, b1=m.b1 * scales[0], b0=m.b0 * scales[1], a1=m.a1 * scales[2], a0=m.a0 * scales[3])
        for m in plants
    )


def plant_config(scenario: Scenario, plants) -> PlantConfig:
    """The :class:`PlantConfig` of a scenario's ``[plant]`` table."""
    spec = scenario.plant
    return PlantConfig(
        plants=scaled_plants(spec, plants),
        active_index=spec.active_index,
        switch_period_s=spec.switch_period_s,
        switch_seed=scenario.switch_seed,
        noise_std_um=spec.noise_std_um,
        noise_seed=scenario.noise_seed,
        v_min_volt=-math.inf if spec.v_min_volt is None else spec.v_min_volt,
        v_max_volt=math.inf if spec.v_max_volt is None else spec.v_max_volt,
        hysteresis=BoucWen(spec.hysteresis_alpha, spec.hysteresis_beta, spec.hysteresis_gamma),
        gain_drift_per_s=spec.gain_drift_per_s,
        redraw_state=spec.redraw_state,
    )


def make_plant(scenario: Scenario, config: PlantConfig, fmi_version: int = 2):
    """The in-process :class:`~cosim.plant.lti.LtiPlant`, the toolchain's plant FMU (built on
    demand, FMI 2.0 or 3.0 by ``fmi_version``, in-process), or a foreign ``plant.fmu_path`` in a
    watched child process (:class:`~cosim.fmu.isolated.IsolatedFmuPlant`; through the
    pzt_stage interface, or as a plain plant of one input and one output with
    ``plant.fmu_input`` / ``fmu_output``)."""
    if scenario.plant.kind == "lti":
        from cosim.plant.lti import LtiPlant

        return LtiPlant(config)
    from cosim.fmu.plant import FmuPlant

    fmu_path = scenario.plant.fmu_path
    if fmu_path is None:
        return FmuPlant(config, fmi_version=fmi_version)
    from cosim.fmu.isolated import IsolatedFmuPlant
    from cosim.loop.scenario import fmu_binding

    if scenario.base_dir is not None and not Path(fmu_path).is_absolute():
        fmu_path = str(scenario.base_dir / fmu_path)
    return IsolatedFmuPlant(config, fmu_path, fmu_binding(scenario.plant))


def voltage_limits_volt(scenario: Scenario) -> tuple[float, float]:
    """The amplifier's range the controllers clamp v to (``plant.v_min_volt``,
    ``plant.v_max_volt``; unlimited when the scenario sets none)."""
    plant = scenario.plant
    if plant.v_min_volt is None:
        return -math.inf, math.inf
    return float(plant.v_min_volt), float(plant.v_max_volt)


def make_controller(scenario: Scenario, nominal, kp, ki):
    """The switching :class:`~cosim.loop.supervisor.Supervisor` or one
    :class:`~cosim.loop.controllers.FixedPI`, its v clamped to the amplifier's range (with
    anti-windup) when the scenario's plant saturates."""
    from cosim.loop.controllers import FixedPI
    from cosim.loop.supervisor import Supervisor

    adapt = None
    if scenario.estimation.enabled:
        from cosim.design.adaptation import adapt_pi

        adapt = adapt_pi
    control = scenario.control
    if control.mode == "fixed":
        return FixedPI(kp, ki, CONTROLLER_NAMES.index(control.fixed_controller),
                       scenario.sample_time_s, control.integrator, nominal=nominal, adapt=adapt,
                       v_limits_volt=voltage_limits_volt(scenario))
    return Supervisor(kp, ki, scenario.sample_time_s, nominal,
                      horizon_samples=control.horizon_samples, slots=control.slots,
                      decision=control.decision, integrator=control.integrator,
                      switch_hysteresis=control.switch_hysteresis, adapt=adapt,
                      predictor=control.predictor, v_limits_volt=voltage_limits_volt(scenario))


def estimation_noise_std_um(scenario: Scenario) -> float:
    """The sensor noise the estimator and guard assume: ``estimation.noise_std_um``, else the
    plant's."""
    spec = scenario.estimation
    return scenario.plant.noise_std_um if spec.noise_std_um is None else spec.noise_std_um


def make_guard(scenario: Scenario, nominal):
    """The guard of ``[estimation]``: :class:`~cosim.estimators.guard.ModelGuard` ("physical",
    with the ``max_nugap`` bound only when set, its bank check on the loop the scenario's
    coupling runs) or the earlier nu-gap :class:`~cosim.estimators.guard.EstimateGuard`
    ("nugap")."""
    from cosim.design.inputs import load_design_inputs
    from cosim.estimators.guard import EstimateGuard, GuardSettings, ModelGuard, guard_threshold

    spec = scenario.estimation
    if spec.guard == "nugap":
        return EstimateGuard(nominal, guard_threshold() if spec.max_nugap is None else spec.max_nugap)
    kp, ki = load_design_inputs().published_bank()
    # the bank check on the loop the master runs: one more sample of delay under an
    # uncompensated delayed coupling
    settings = GuardSettings(max_nugap=spec.max_nugap, noise_std_um=estimation_noise_std_um(scenario),
                             loop_delay_samples=scenario.loop_delay_samples)
    return ModelGuard(nominal, kp, ki, scenario.sample_time_s, settings)


def make_estimator_and_guard(scenario: Scenario, nominal, plant=None):
    """The estimator named by ``[estimation]`` (through :mod:`cosim.estimators.registry`) and
    its guard (or None, None).  ``plant`` is the plant being run (the oracle reads it).  With
    ``delay_compensation`` the estimator takes complete rows (``v_lag_samples = 0``): the master
    feeds it one sample ahead (:mod:`cosim.loop.master`)."""
    if not scenario.estimation.enabled:
        return None, None
    from cosim.estimators.registry import entry

    spec = scenario.estimation
    v_lag_samples = 0 if scenario.delay_compensation else 1
    if spec.onnx_path is not None:  # the scenario's own file (contract and T checked at load),
        from cosim.loop.scenario import estimator_file  # run as the registry runs the shipped one

        estimator = entry(spec.estimator).factory(
            path=estimator_file(spec, scenario.base_dir),
            noise_std_um=estimation_noise_std_um(scenario), declared_noise_std_um=spec.noise_std_um,
            update_period_samples=spec.update_period_samples, v_lag_samples=v_lag_samples)
        return estimator, make_guard(scenario, nominal)
    # the scenario's validation refused an estimator built for another sample time
    estimator = entry(spec.estimator).factory(
        nominal=nominal, plant=plant, update_period_samples=spec.update_period_samples,
        sample_time_s=scenario.sample_time_s, noise_std_um=estimation_noise_std_um(scenario),
        declared_noise_std_um=spec.noise_std_um, v_lag_samples=v_lag_samples)
    return estimator, make_guard(scenario, nominal)


def _check_given_estimator(scenario: Scenario, estimator) -> None:
    """An estimator given to :func:`simulate` takes the feed the master gives it: complete rows
    under delay compensation, otherwise (y(t_k), v(t_k-1)) (UserError before the run)."""
    from cosim.loop.master import estimator_feed_problem

    problem = estimator_feed_problem(estimator, scenario.delay_compensation, "delay_compensation")
    if problem:
        raise UserError(f"{scenario.name}: {problem}")


def make_prefilter(scenario: Scenario, controller, nominal):
    """The discrete Cpre bank for the reference path (None when off).

    ``precompensator.design`` picks the sampled design (on the discrete loop as the master runs
    it, with ``coupling = "delayed"``'s extra sample unless ``delay_compensation`` removes it)
    or the study's continuous one;
    ``precompensator.bank = "shared"`` gives every controller one Cpre (one filter, no
    switching transients), designed for the fast PI (the first of the bank) under switching and
    for the applied PI in fixed mode; ``"per_controller"`` gives each PI its own.  The master
    redesigns the bank whenever a new model reaches the controllers.
    """
    spec = scenario.precompensator
    if not spec.enabled:
        return None
    from cosim.loop.controllers import PrecompensatorBank, PrecompensatorDesign
    from cosim.loop.signals import level_before_start_um, reference_offset_um
    from cosim.design.precompensator import design_precompensator

    frequency_hz = scenario.precompensator_frequency_hz
    delay_samples = scenario.loop_delay_samples  # the compensated loop is the direct one
    shared_index = controller.active_controller if scenario.control.mode == "fixed" else 0

    def design_one(model, kp_i, ki_i):
        k, b = design_precompensator(model, float(kp_i), float(ki_i), frequency_hz,
                                     spec.pole_rad_s, design=spec.design,
                                     sample_time_s=scenario.sample_time_s,
                                     delay_samples=delay_samples)
        return PrecompensatorDesign(k=k, b_rad_s=b, a_rad_s=spec.pole_rad_s)

    def design(model, kp, ki):
        if spec.bank == "shared":
            return [design_one(model, kp[shared_index], ki[shared_index])] * len(kp)
        return [design_one(model, kp_i, ki_i) for kp_i, ki_i in zip(kp, ki)]

    bank = PrecompensatorBank(design, frequency_hz, scenario.sample_time_s,
                              controller.lookahead_samples,
                              offset_um=reference_offset_um(scenario.reference))
    bank.set_model(nominal, *controller.gains)
    bank.select(controller.active_controller)
    bank.settle(level_before_start_um(scenario.reference))
    return bank


# --------------------------------------------------------------------------------------------
# Running


CONTROLLER_KINDS = ("python", "fmu")


def simulate(scenario: Scenario, progress: bool = False, estimator=None, fmi_version: int = 2,
             controller_kind: str = "python", warn_failures: bool = True) -> RunResult:
    """Run one scenario and return the result in memory (nothing is written).

    Parameters
    ----------
    scenario : Scenario
        A validated scenario.
    progress : bool
        Show a tqdm bar on stderr (only for runs longer than 1 s of simulated time).
    estimator : cosim.loop.interfaces.Estimator, optional
        Any implementation of the estimator interface, used instead of the one the scenario's
        ``[estimation]`` names (which must be enabled); the scenario's guard still applies.  One
        that reads the plant, as the oracle does, gets the plant being run through its
        ``bind_plant(plant)`` method (when it has one) before the run
        (:class:`cosim.estimators.faults.FaultyEstimator`).  Its ``reset()`` is called at the
        start of the run, so one object given to two runs gives the same results twice.
    fmi_version : int
        FMI version (2 or 3) of the FMUs built on demand: the plant FMU (``plant.kind = "fmu"``
        without ``fmu_path``) and, with ``controller_kind = "fmu"``, the controller FMU.
    controller_kind : {"python", "fmu"}
        The Python supervisor (default) or the controller FMU
        (:mod:`cosim.interop.fmu_controller`; with M.E. the FMU runs the scenario's estimator,
        guard and adaptation inside, and ``estimator`` must not be given).
    warn_failures : bool
        Give the warning below (False: the caller reports ``metrics["estimator_failures"]``
        itself, as ``cosim run``'s notes, a sweep's records and the reports do).

    Warns
    -----
    cosim.loop.notes.EstimatorFailureWarning
        When the estimator raised at some of its samples (``metrics["estimator_failures"]``):
        the run went on with the model in use there, and with none adopted it was C.S. with G0.
    """
    from cosim.loop.master import run_master
    from cosim.loop.notes import warn_estimator_failures
    from cosim.loop.own_design import plant_slots_problem, scenario_bank, scenario_plant_set

    fmi_version, progress, warn_failures = _check_arguments(
        scenario, progress, estimator, fmi_version, controller_kind, warn_failures)
    _check_valid(scenario)
    slots = plant_slots_problem(scenario)
    if slots is not None:
        raise UserError(slots)
    plant_set = scenario_plant_set(scenario)
    nominal = plant_set.nominal
    kp, ki = scenario_bank(scenario)
    if controller_kind == "fmu" and estimator is not None:
        raise UserError(f"{scenario.name}: an estimator was given with the controller FMU, which "
                        "runs the scenario's own estimator inside (expected controller_kind = "
                        "'python' to run another)")
    if estimator is not None and not scenario.estimation.enabled:
        raise UserError(
            f"{scenario.name}: an estimator was given but estimation.enabled is false")
    from cosim.sweep.plan import named_file_digests

    # the scenario as written, and the files the run reads as they are now (its metrics.json)
    scenario_doc = scenario_to_dict(scenario)
    file_digests = named_file_digests(scenario_doc, scenario.base_dir)
    plant = controller = None
    try:
        try:
            plant = make_plant(scenario, plant_config(scenario, plant_set.identified),
                               fmi_version)
        except UserError as exc:  # a plant FMU that will not start: name the scenario too
            raise type(exc)(f"{scenario.source}: {exc}") from None
        if controller_kind == "fmu":
            from cosim.interop.fmu_controller import make_fmu_controller

            # initialised with y(0), from which its delay compensation computes v(0)
            controller = make_fmu_controller(scenario, fmi_version, kp, ki,
                                             initial_y_um=plant.read().y_um)
        else:
            controller = make_controller(scenario, nominal, kp, ki)
        # the controller FMU filters the reference inside; the delay compensator runs Cpre itself
        prefilter = (make_prefilter(scenario, controller, nominal) if controller_kind == "python"
                     else None)
        if scenario.delay_compensation and controller_kind == "python":
            from cosim.loop.compensation import DelayCompensator

            controller = DelayCompensator(controller, scenario.sample_time_s, prefilter)
            prefilter = None
        steps = scenario.step_count
        t_ref_s = np.arange(steps + controller.lookahead_samples) * scenario.sample_time_s
        reference_um = np.ascontiguousarray(scenario.reference.samples(t_ref_s), dtype=float)
        drive_um = _with_dither(scenario, reference_um)
        if controller_kind == "fmu":
            estimator = guard = None  # M.E., when on, runs inside the FMU
        elif estimator is None:
            estimator, guard = make_estimator_and_guard(scenario, nominal, plant)
        else:
            _check_given_estimator(scenario, estimator)
            if callable(getattr(estimator, "bind_plant", None)):
                estimator.bind_plant(plant)
            estimator.reset()  # every run from the same state: a reused object repeats its run
            guard = make_guard(scenario, nominal)
    except BaseException:
        if plant is not None:
            plant.close()
        if controller_kind == "fmu" and controller is not None:
            controller.close()
        raise
    bar = _progress_bar(scenario, steps) if progress else None
    try:
        record = run_master(
            plant, controller, drive_um, sample_time_s=scenario.sample_time_s,
            steps=steps, model=nominal, estimator=estimator, guard=guard, prefilter=prefilter,
            update_period_samples=scenario.estimation.update_period_samples,
            coupling=scenario.coupling, divergence_limit_um=scenario.divergence_limit_um,
            progress=bar,
            estimation_ahead=scenario.delay_compensation and controller_kind == "python")
        if controller_kind == "fmu" and scenario.estimation.enabled:
            controller.write_estimation(record, nominal, steps)
        if controller_kind == "fmu" and scenario.precompensator.enabled:
            controller.write_filtered_reference(record)
    finally:
        plant.close()
        if controller_kind == "fmu":
            controller.close()
        if bar is not None:
            bar.close()
    if drive_um is not reference_um:  # the figures are scored against r without the dither
        record.r_um[:] = reference_um[:record.r_um.shape[0]]
    result = _result(scenario, record, scenario_doc, file_digests)
    if warn_failures:
        warn_estimator_failures(result)
    return result


def _check_arguments(scenario, progress, estimator, fmi_version, controller_kind,
                     warn_failures) -> tuple[int, bool, bool]:
    """Refuse arguments of :func:`simulate` of the wrong type or value, naming the argument
    (whatever the plant: ``fmi_version`` too); the FMI version as a plain ``int``, ``progress``
    and ``warn_failures`` as plain ``bool`` (a string such as ``"no"`` is refused, not taken as
    true)."""
    from cosim.errors import ArgumentTypeError
    from cosim.fmu.build import FMI_VERSIONS

    require_type(scenario, Scenario, "simulate", "scenario",
                 "a Scenario (cosim.load_scenario(\"square_cs\") loads one by name or path; "
                 "cosim.parse_scenario(doc, where) validates a dict)")
    show, warn = plain_scalar(progress), plain_scalar(warn_failures)
    require_type(show, bool, "simulate", "progress", "True or False (a progress bar on stderr)")
    require_type(warn, bool, "simulate", "warn_failures",
                 "True or False (an EstimatorFailureWarning when the estimator raised)")
    if estimator is not None and not all(callable(getattr(estimator, method, None))
                                         for method in ("update", "reset")):
        raise ArgumentTypeError(
            f"simulate(estimator={estimator!r}): expected an estimator object with update(y_um, "
            f"v_volt) and reset() (cosim.loop.interfaces.Estimator), got "
            f"{type(estimator).__name__} (to run an estimator by name, override "
            "estimation.estimator: with_overrides(s, {\"estimation.estimator\": NAME}))")
    version = plain_scalar(fmi_version)
    require_type(version, int, "simulate", "fmi_version", "the FMI version, 2 or 3")
    if isinstance(version, bool) or version not in FMI_VERSIONS:
        raise UserError(f"simulate(fmi_version={fmi_version!r}): expected 2 or 3 (the FMI "
                        "version of the FMUs built on demand)")
    if controller_kind not in CONTROLLER_KINDS:
        raise UserError(f"simulate(controller_kind={controller_kind!r}): expected one of "
                        f"{', '.join(map(repr, CONTROLLER_KINDS))}")
    return version, show, warn


def _check_valid(scenario: Scenario) -> None:
    """Validate ``scenario`` as a file is (one built with :func:`dataclasses.replace` skipped the
    schema): its canonical document through :func:`~cosim.loop.scenario.parse_scenario`."""
    from cosim.loop.scenario import parse_scenario

    parse_scenario(scenario_to_dict(scenario), f"{scenario.source} (the scenario given to "
                   "simulate)", base_dir=scenario.base_dir)


def _with_dither(scenario: Scenario, reference_um: np.ndarray) -> np.ndarray:
    """The reference the loop follows: r plus ``estimation.dither_um`` of binary dither when
    estimation is on and the dither is set (else ``reference_um`` itself)."""
    from cosim.loop.signals import binary_dither_um

    spec = scenario.estimation
    if not (spec.enabled and spec.dither_um > 0.0):
        return reference_um
    dither_um = binary_dither_um(reference_um.shape[0], spec.dither_um, scenario.dither_seed)
    return reference_um + dither_um


def _progress_bar(scenario: Scenario, steps: int):
    from cosim.progress import progress_bar

    return progress_bar(total=steps, desc=scenario.name, unit="step", delay=1.0, leave=False,
                        disable=scenario.duration_s <= 1.0)


def _result(scenario: Scenario, record, scenario_doc: dict, file_digests: dict) -> RunResult:
    """The run's result; ``scenario_doc``: :func:`scenario_to_dict` of ``scenario`` (written as
    ``metrics["scenario"]``); ``file_digests``: the SHA-256 of each file the scenario names
    (``{"plant.fmu_path": ...}``), written as ``metrics["file_sha256"]`` when there are any."""
    from cosim.loop.metrics import compute_metrics

    timeseries = {
        "t_s": record.t_s, "r_um": record.r_um, "r_filtered_um": record.r_filtered_um,
        "y_um": record.y_um, "y_true_um": record.y_true_um, "v_volt": record.v_volt,
        "controller": record.controller, "plant_index": record.plant_index,
        "p1_rad_s": record.model_columns[:, 0], "p2_rad_s": record.model_columns[:, 1],
        "z_rad_s": record.model_columns[:, 2], "k": record.model_columns[:, 3],
        "est_p1_rad_s": record.estimate_columns[:, 0],
        "est_p2_rad_s": record.estimate_columns[:, 1],
        "est_z_rad_s": record.estimate_columns[:, 2], "est_k": record.estimate_columns[:, 3],
        "a1_per_s": record.model_columns[:, 4], "a0_per_s2": record.model_columns[:, 5],
        "est_a1_per_s": record.estimate_columns[:, 4],
        "est_a0_per_s2": record.estimate_columns[:, 5],
    }
    metrics = compute_metrics(scenario.reference, record.t_s, record.r_um, record.y_true_um,
                              scenario.sample_time_s,
                              steady_start_s=scenario.metrics.steady_start_s,
                              plant_index=record.plant_index,
                              redraw_exclusion_s=scenario.metrics.redraw_exclusion_s)
    shares = np.bincount(record.controller, minlength=3)[:3] / max(1, record.steps_done)
    metrics.update({
        "switch_count": record.switch_count,
        "controller_share": {c: float(s) for c, s in zip(CONTROLLER_NAMES, shares)},
        "rejected_estimates": record.rejected_estimates,
        "refusals": record.extra.get("refusals"),
        "estimator_failures": record.estimator_failures,
        "first_estimator_error": record.first_estimator_error or None,
        "first_adaptation_error": record.first_adaptation_error or None,
        "model_updates": record.model_updates,
        "complete": record.complete,
        "message": record.message or None,
        "steps": record.steps_done,
        "scenario_name": scenario.name,
        "configuration": scenario.configuration,
        "seed": scenario.seed,
        "switch_seed": scenario.switch_seed,
        "noise_seed": scenario.noise_seed,
        **({"file_sha256": dict(file_digests)} if file_digests else {}),
        "scenario": scenario_doc,
    })
    return RunResult(scenario=scenario, timeseries=timeseries, metrics=json_safe(metrics),
                     complete=record.complete, message=record.message,
                     models_in_use=tuple(record.models_in_use))


# --------------------------------------------------------------------------------------------
# Writing


def timeseries_csv_text(timeseries: dict[str, np.ndarray]) -> str:
    """The CSV text: a header of :data:`TIMESERIES_COLUMNS`, numbers in ``%.12g``.

    ``controller`` is written as its name (f, m, s); NaN as ``nan``.  The numbers are
    formatted by Python, not ``np.char.mod``, which swallowed a Ctrl-C or SIGTERM arriving
    while it ran (seconds on a long run): the run went on and replaced the old results.
    """
    names = np.array(CONTROLLER_NAMES)
    columns = []
    for name in TIMESERIES_COLUMNS:
        values = timeseries[name]
        if name == "controller":
            columns.append(names[values])
        else:
            form = "%d" if name == "plant_index" else "%.12g"
            columns.append(np.array([form % value for value in np.asarray(values).tolist()],
                                    dtype=object))
    lines = [",".join(TIMESERIES_COLUMNS)]
    if columns and columns[0].size:
        rows = columns[0].astype(object)
        for col in columns[1:]:
            rows = rows + "," + col.astype(object)
        lines.extend(rows.tolist())
    return "\n".join(lines) + "\n"


def metrics_json_text(metrics: dict) -> str:
    """metrics.json text: sorted keys, two-space indent, no NaN."""
    return json.dumps(metrics, indent=2, sort_keys=True, allow_nan=False) + "\n"


def write_results(result: RunResult, out_dir: Path | str) -> Path:
    """Write ``out_dir/<name>/`` atomically (:func:`cosim.files.atomic_folder`).

    An existing folder of the same name is replaced only once the new one is complete; on any
    error or interruption the temporary folder is removed and the old results stay untouched.
    """
    from cosim.errors import require_type
    from cosim.files import atomic_folder

    require_type(result, RunResult, "write_results", "result",
                 "a RunResult (what simulate(scenario) returns)")
    require_type(out_dir, (str, os.PathLike), "write_results", "out_dir",
                 "the folder the run's folder is written into (str or pathlib.Path)")
    target = Path(out_dir) / result.scenario.name
    with atomic_folder(target) as temp:
        (temp / "timeseries.csv").write_text(timeseries_csv_text(result.timeseries),
                                             encoding="utf-8")
        (temp / "metrics.json").write_text(metrics_json_text(result.metrics), encoding="utf-8")
        if result.scenario.outputs.plot:
            from cosim.loop.plots import plot_run

            plot_run(result, temp / "plot.png")
    return target
