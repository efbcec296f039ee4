"""The switching-controller FMU: its model folder ``fmus/controller/`` described to the builder.

``cosim export controller-fmu [--out DIR] [--scenario PATH] [--fmi-version 2|3]
[--delay-compensation]`` renders ``fmus/controller`` with the design data (the published PI bank,
T, HP, SP; with ``--scenario`` also the scenario's decision mode, integrator form, hysteresis,
predictor and reference as start values) through the one FMU builder
:func:`cosim.fmu.build.build_fmu` (:func:`controller_model` is this model's
:class:`cosim.fmu.build.FmuModel`): FMI 2.0 or 3.0
co-simulation, model identifier ``pzt_controller``, sources included, validated by fmpy.

The FMU is the supervisor of :mod:`cosim.loop.supervisor` in plain C: the same ZOH prediction
model, the same cost, the same tie-breaking.  One communication step of length T reads y(k) at
t_k.  Coupling (docs/method.md §10; the model description and :func:`coupling_reproduced` say
which one a build reproduces):

``delay_compensation = false``
    the step computes sample k and publishes v(k) at t_k + T; a master that exchanges values
    after all FMUs have stepped (libcosim, fmpy's ``simulate_ssp``) applies it over the next
    step, which is the toolchain's ``coupling = "delayed"``;
``delay_compensation = true`` (the SSP export's setting)
    the step computes sample k again from y(k) for the state, predicts y(k+1) with the model it
    holds (G0 or the last accepted estimate) and the last prediction's error, and publishes
    v(k+1): under that master the loop is the direct coupling of ``cosim run``, as
    :class:`cosim.loop.compensation.DelayCompensator` in the toolchain's master.

The reference r(k .. k + HP) is generated inside from the ``ref_*`` parameters (square, step,
ramp, sine, as :mod:`cosim.loop.signals`); with ``ref_kind = 0`` it is the input ``r``, held over
the horizon (the supervisor then does not know the future).

M.E. (Boolean parameter ``estimation``): the scenario's estimator and guard, chosen by name
(Integer parameters ``estimator``, :data:`ESTIMATOR_CODES`, and ``guard``, :data:`GUARD_CODES`).

``kalman`` (the loop's default): the block update of ``models/estimator_kalman.onnx``
(:func:`cosim.estimators.kalman.build_kalman_graph`; float64 reference
:func:`cosim.estimators.kalman.block_update`) in double, every ``kalman.block_rows`` rows, the
rows rounded to float32 as the graph is fed; its tuning is the ``kalman.*`` parameters
(:func:`kalman_tuning`).  ``physical`` (the default guard): :class:`cosim.estimators.guard.ModelGuard`
with the ``guard.*`` parameters (:func:`guard_limits`), its recent data fed the same rows, and
``max_nugap`` as its optional bound (1 = none).  Accepted, the model adapts the PIs
(:func:`cosim.design.adaptation.adapt_pi`) and the predictor, as
:meth:`cosim.loop.supervisor.Supervisor.set_model`.

``onnx`` (the earlier estimator): ``models/estimator.onnx`` in C — a
float32 history ring buffer of L rows (y, v) (L and T read from the ONNX file's metadata at
build time, the compensated noise the file's constant or, when the scenario declares one, its
``estimation.noise_std_um`` as a float32, as the loop rewrites the constant; both rendered into
``config.h``), the
bias-compensated least-squares ARX(2,2) fit and analytic map of
:func:`cosim.estimators.graphs.build_ls_graph` in double (same centring, Gram, noise subtraction,
elimination order and clipping; the result rounded to float32 as the file's output is), run every
``update_period_samples`` rows; every ``update_period_samples`` samples the newest estimate goes
through the guard of :class:`cosim.estimators.guard.EstimateGuard` (real negative poles,
positive gain, finite, nu-gap to G0 on the grid of :func:`cosim.design.gap.nugap_second_order`
at most ``max_nugap``, default :func:`cosim.estimators.guard.guard_threshold`) and, accepted,
adapts the PIs with :func:`cosim.design.adaptation.adapt_pi` and replaces the predictor's model,
as :meth:`cosim.loop.supervisor.Supervisor.set_model`.  The estimator pairs y(k) with the
voltage applied over the last step: ``estimator_v_source`` 1 (default) takes the FMU's own
v(k-2) (a master with delayed coupling, libcosim), 0 its v(k-1) (direct coupling), 2 the input
``v_applied``; with delay compensation it takes the output it published at t_k, the voltage a
Jacobi master applies over [t_k, t_k+1], one step early, as the toolchain's master does with its
own estimator (:mod:`cosim.loop.master`; so the estimate of sample k + 1, made
from rows up to k, adapts v(k+1) as in the direct loop).  An estimate whose zero is not in the
left half plane is counted as rejected (``adapt_pi`` would raise in Python).

The phase pre-compensator (Integer parameter ``precompensator``: 0 off, 1 one Cpre shared by the
bank, designed for the fast PI, 2 one per PI): :mod:`cosim.design.precompensator` in C, the
sampled design (``precompensator_design`` 0: on the ZOH loop the master runs, with
``precompensator_delay_samples`` more samples of delay) or the study's continuous one (1),
Tustin-prewarped at ``precompensator_frequency``, redesigned whenever the model in use changes,
and run as :class:`cosim.loop.controllers.PrecompensatorBank`: r(k) filtered by the Cpre of the PI
active at the last sample, the filter continued over r(k+1 .. k+HP) for the prediction, the
candidates scored against the raw r.  The output ``r_filtered`` is Cpre r(k) of the sample of
the y the step read.  With the delay compensation Cpre's state is part of what the FMU saves
and computes again (as :class:`cosim.loop.compensation.DelayCompensator`'s): sample k filters
r(k) from Cpre's state after sample k-1, sample k+1 from the state after sample k.

Not in the C model yet: the other estimators (``kalman-numpy``, the oracle, XGBoost, RLS, IV,
nominal) and the fixed-PI mode; scenarios that need them are refused.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

from cosim.design.inputs import CHARACTERS
from cosim.errors import UserError
from cosim.files import make_output_folder
from cosim.fmu.build import (COEFFICIENT_UNITS, FmuModel, Variable, build_fmu, writer_for,
                             xml_escape)
from cosim.plant.data import PlantModel

__all__ = [
    "CONTROLLER_NAMES", "ControllerDesign", "DECISIONS", "ESTIMATOR_CODES", "EstimatorConstants",
    "FMU_NAME", "GUARD_CODES", "INTEGRATORS", "KALMAN_MAX_PRIOR_CONDITION", "MODEL_IDENTIFIER",
    "PRECOMPENSATOR_DESIGNS", "PRECOMPENSATOR_MODES", "PREDICTORS", "REF_KINDS",
    "build_controller_fmu", "controller_model", "controller_variables", "coupling_reproduced",
    "default_design", "default_estimator", "design_from_scenario", "guard_limits",
    "kalman_tuning", "parameter_values",
]


MODEL_IDENTIFIER = "pzt_controller"
FMU_NAME = f"{MODEL_IDENTIFIER}.fmu"
CONTROLLER_NAMES = CHARACTERS

REF_KINDS = {"input": 0, "square": 1, "step": 2, "ramp": 3, "sine": 4}
DECISIONS = {"every_sample": 0, "slot_boundary": 1}
INTEGRATORS = {"shared": 0, "velocity": 1}
PREDICTORS = {"level": 0, "incremental": 1}
"""The ``predictor`` parameter, by ``[control] predictor``."""
PRECOMPENSATOR_MODES = {"off": 0, "shared": 1, "per_controller": 2}
"""The ``precompensator`` parameter: off, or ``precompensator.bank`` of a scenario."""
PRECOMPENSATOR_DESIGNS = {"sampled": 0, "continuous": 1}
"""The ``precompensator_design`` parameter, by ``precompensator.design``."""

# (name, value reference, unit, reference field of cosim.loop.signals, default)
_REFERENCE_PARAMETERS = (
    ("square_low", 41, "um", "square", "low_um", 0.0),
    ("square_high", 42, "um", "square", "high_um", 10.0),
    ("square_period", 43, "s", "square", "period_s", 3.0),
    ("square_first_rise", 44, "s", "square", "first_rise_s", 1.5),
    ("step_initial", 45, "um", "step", "initial_um", 0.0),
    ("step_final", 46, "um", "step", "final_um", 10.0),
    ("step_time", 47, "s", "step", "time_s", 0.0),
    ("ramp_slope", 48, "um/s", "ramp", "slope_um_per_s", 20.0),
    ("ramp_start", 49, "s", "ramp", "start_s", 0.0),
    ("ramp_initial", 50, "um", "ramp", "initial_um", 0.0),
    ("ramp_final", 51, "um", "ramp", "final_um", math.inf),
    ("sine_amplitude", 52, "um", "sine", "amplitude_um", 10.0),
    ("sine_frequency", 53, "Hz", "sine", "frequency_hz", 2.0),
    ("sine_offset", 54, "um", "sine", "offset_um", 0.0),
    ("sine_phase_deg", 55, "deg", "sine", "phase_deg", 0.0),
)

@dataclass(frozen=True)
class ControllerDesign:
    """Everything the controller FMU is parameterised with (docs/method.md §4).

    Attributes
    ----------
    kp, ki : tuple of float
        Gains of the bank f, m, s (V/um, V/(um s)).
    sample_time_s : float
        T, s.
    nominal : PlantModel
        G0, the predictor's model.
    horizon_samples, slots : int
        HP and SP.
    decision, integrator : str
        ``every_sample`` | ``slot_boundary``; ``shared`` | ``velocity``.
    switch_hysteresis : float
        Relative cost advantage needed to change controller.
    v_min_volt, v_max_volt : float
        The amplifier's range, V: v is clamped to it with anti-windup, as
        :class:`cosim.loop.controllers.PIBank` does (the scenario's ``plant.v_min_volt``,
        ``plant.v_max_volt``; infinite = none).
    predictor : str
        ``level`` | ``incremental`` (``[control] predictor``, :mod:`cosim.loop.supervisor`).
    reference_kind : str
        ``input`` (the FMU input r) or one of square, step, ramp, sine.
    reference : dict
        FMU parameter name -> value for the reference (the ``square_*``, ... parameters).
    stop_time_s : float
        The default experiment's stop time, s.
    estimation : bool
        M.E.: the estimator adapts the bank and the predictor (off by default).
    update_period_samples : int
        Estimates reach the controllers every this many samples.
    estimator_v_source : int
        0 own v(k-1) (direct coupling), 1 own v(k-2) (delayed coupling), 2 the input v_applied.
    max_nugap : float, optional
        The guard's limit (default :func:`cosim.estimators.guard.guard_threshold` with
        ``nugap``, none with ``physical``).
    delay_compensation : bool
        Publish v(k+1), computed from the predicted y(k+1), at t_k + T: under a master that
        exchanges values after all FMUs have stepped the loop is then the direct-coupling loop
        of ``cosim run`` (see :mod:`cosim.loop.compensation`); off: that master adds one sample
        of delay (``coupling = "delayed"``).
    estimator, guard : str
        ``onnx`` | ``kalman`` (registry names, :data:`ESTIMATOR_CODES`); ``nugap`` | ``physical``
        (``[estimation] guard``, :data:`GUARD_CODES`).  Without a scenario the earlier pair.
    estimation_noise_std_um : float
        The sensor noise the Kalman filter and the physical guard compensate, um (the
        scenario's ``estimation.noise_std_um``, else its plant's).
    least_squares_noise_std_um : float or None
        The sensor noise the least-squares estimator compensates, um: the scenario's
        ``estimation.noise_std_um`` when it sets one, else None (the file's own constant, as
        the loop runs the file).
    precompensator : str
        ``off`` or the scenario's ``precompensator.bank`` (``shared`` | ``per_controller``).
    precompensator_design : str
        ``sampled`` | ``continuous`` (``precompensator.design``).
    precompensator_frequency_hz, precompensator_pole_rad_s : float
        Cpre's design frequency, Hz, and its fixed pole a, rad/s.
    precompensator_delay_samples : int
        Extra samples of loop delay of the sampled design: 1 (default, as ``estimator_v_source``'s)
        for a master that applies v a step late without the FMU's delay compensation, 0 for the
        direct loop (direct coupling, or with the compensation).
    guard_loop_delay_samples : int
        Extra samples of loop delay of the loop on which the physical guard checks the adapted
        bank's poles (``GuardSettings.loop_delay_samples``): 1 (default, as Cpre's) for a master
        that applies v a step late without the FMU's delay compensation, 0 for the direct loop.
    """

    kp: tuple[float, ...]
    ki: tuple[float, ...]
    sample_time_s: float
    nominal: PlantModel
    horizon_samples: int = 20
    slots: int = 3
    decision: str = "every_sample"
    integrator: str = "shared"
    switch_hysteresis: float = 0.0
    v_min_volt: float = -math.inf
    v_max_volt: float = math.inf
    predictor: str = "level"
    reference_kind: str = "input"
    reference: dict = field(default_factory=dict)
    stop_time_s: float = 1.0
    estimation: bool = False
    update_period_samples: int = 10
    estimator_v_source: int = 1
    max_nugap: float | None = None
    delay_compensation: bool = False
    estimator: str = "onnx"
    guard: str = "nugap"
    estimation_noise_std_um: float = 0.0
    least_squares_noise_std_um: float | None = None
    precompensator: str = "off"
    precompensator_design: str = "sampled"
    precompensator_frequency_hz: float = 2.0
    precompensator_pole_rad_s: float = 1e4
    precompensator_delay_samples: int = 1
    guard_loop_delay_samples: int = 1


ESTIMATOR_CODES = {"onnx": 0, "kalman": 1}
"""The estimators the C model implements (``estimator`` parameter), by registry name."""
GUARD_CODES = {"nugap": 0, "physical": 1}
"""The guards the C model implements (``guard`` parameter), by ``[estimation] guard``."""


def default_design() -> ControllerDesign:
    """The published bank on G0 with the study's settings, reference from the input r."""
    from cosim.design.inputs import load_design_inputs
    from cosim.plant.data import load_plant_set

    inputs = load_design_inputs()
    kp, ki = inputs.published_bank()
    return ControllerDesign(
        kp=tuple(kp),
        ki=tuple(ki),
        sample_time_s=float(inputs.sample_time_s),
        nominal=load_plant_set().nominal,
    )


def design_from_scenario(scenario, delay_compensation: bool = False) -> ControllerDesign:
    """The controller design of a C.S. or M.E. + C.S. scenario (published bank, the scenario's
    settings, its estimator and guard).

    ``delay_compensation`` is the start value of the FMU's parameter of that name (the SSP
    export turns it on).

    Raises
    ------
    UserError
        For what the C model does not do yet: fixed-PI mode, an estimator other than
        ``kalman`` and ``onnx``, an estimator file of the scenario's own (``onnx_path``), a
        dither, a chirp or CSV reference.
    """
    where = scenario.source
    if scenario.control.mode != "switching":
        raise UserError(f"{where}: control.mode = {scenario.control.mode!r}: the controller FMU "
                        "implements the switching supervisor only (expected \"switching\")")
    spec = scenario.estimation
    if spec.enabled:
        from cosim.estimators.registry import REGISTRY, entry

        if not entry(spec.estimator).controller_fmu:
            in_c = [name for name, e in REGISTRY.items() if e.controller_fmu]
            raise UserError(f"{where}: estimation.estimator = {spec.estimator!r}: the controller "
                            f"FMU implements only {', '.join(repr(n) for n in in_c)} in C "
                            "(the Kalman filter of models/estimator_kalman.onnx and the "
                            "windowed least squares of models/estimator.onnx)")
        if spec.guard not in GUARD_CODES:
            raise UserError(f"{where}: estimation.guard = {spec.guard!r}: the controller FMU "
                            f"implements the guards {', '.join(map(repr, GUARD_CODES))}")
    if spec.enabled and spec.dither_um > 0.0:
        raise UserError(f"{where}: estimation.dither_um = {spec.dither_um:g}: the controller FMU "
                        "adds no dither (expected estimation.dither_um = 0)")
    if spec.enabled and spec.onnx_path is not None:
        raise UserError(f"{where}: estimation.onnx_path = {str(spec.onnx_path)!r}: the controller "
                        "FMU's estimator is compiled in from the shipped file of "
                        f"{spec.estimator!r}, not read from another (expected no onnx_path, or "
                        "--controller python to run that file)")
    if spec.enabled:
        from cosim.estimators.registry import entry

        built_for = entry(spec.estimator).sample_time_s
        if abs(scenario.sample_time_s - built_for) > 1e-15:
            raise UserError(f"{where}: sample_time_s = {scenario.sample_time_s:g}: the estimator "
                            f"{spec.estimator!r} was built for T = {built_for:g} s (expected that "
                            "sample time with estimation.enabled = true)")
    precompensator_fields = _precompensator_fields(scenario, delay_compensation)
    ref = scenario.reference
    if ref.kind not in REF_KINDS or ref.kind == "input":
        raise UserError(f"{where}: reference.kind = {ref.kind!r}: the controller FMU generates "
                        f"square, step, ramp and sine references (expected one of those)")
    values = {}
    for name, _vr, _unit, kind, attribute, _default in _REFERENCE_PARAMETERS:
        if kind == ref.kind:
            value = getattr(ref, attribute)
            if value is None:  # a ramp without final_um: ramp_final = INF (none)
                value = math.inf
            values[name] = float(value)
    from cosim.loop.own_design import scenario_bank, scenario_plant_set

    kp, ki = scenario_bank(scenario)
    nominal = scenario_plant_set(scenario).nominal
    control = scenario.control
    from cosim.loop.runner import voltage_limits_volt

    v_min_volt, v_max_volt = voltage_limits_volt(scenario)
    estimation_fields = {}
    if spec.enabled:
        from cosim.loop.runner import estimation_noise_std_um

        estimation_fields = dict(estimator=spec.estimator, guard=spec.guard,
                                 estimation_noise_std_um=float(estimation_noise_std_um(scenario)),
                                 least_squares_noise_std_um=spec.noise_std_um)
    return ControllerDesign(
        kp=tuple(kp), ki=tuple(ki), sample_time_s=scenario.sample_time_s, nominal=nominal,
        horizon_samples=control.horizon_samples, slots=control.slots, decision=control.decision,
        integrator=control.integrator, switch_hysteresis=control.switch_hysteresis,
        v_min_volt=v_min_volt, v_max_volt=v_max_volt,
        predictor=control.predictor, reference_kind=ref.kind, reference=values,
        stop_time_s=scenario.duration_s,
        estimation=bool(spec.enabled), update_period_samples=int(spec.update_period_samples),
        max_nugap=getattr(spec, "max_nugap", None),
        delay_compensation=bool(delay_compensation), **estimation_fields,
        **precompensator_fields,
        # the guard's bank check on the loop an exported FMU meets, as Cpre's design
        guard_loop_delay_samples=0 if delay_compensation else 1,
    )


def _precompensator_fields(scenario, delay_compensation: bool) -> dict:
    """The ``ControllerDesign`` fields of the scenario's Cpre (none when it is off).

    Designed, as ``estimator_v_source`` defaults, for the master an exported FMU meets: one
    that exchanges values after all FMUs have stepped and so applies v a step late
    (``precompensator_delay_samples = 1``, the toolchain's ``coupling = "delayed"``), unless
    the FMU's delay compensation removes that step (0: the direct loop); ``cosim run
    --controller fmu`` sets the scenario's own loop
    (:func:`cosim.interop.fmu_controller.controller_fmu_model`).
    """
    spec = scenario.precompensator
    if not spec.enabled:
        return {}
    return dict(precompensator=spec.bank, precompensator_design=spec.design,
                precompensator_frequency_hz=float(scenario.precompensator_frequency_hz),
                precompensator_pole_rad_s=float(spec.pole_rad_s),
                precompensator_delay_samples=0 if delay_compensation else 1)


@dataclass(frozen=True)
class EstimatorConstants:
    """What the C estimator is rendered with, read from the default ONNX file."""

    window_length: int
    sample_time_s: float
    noise_std_um: float
    """The float32 default of the file's ``noise_std_um`` input, as a double."""


def default_estimator(path=None) -> EstimatorConstants:
    """L, T and the noise default of ``models/estimator.onnx`` (an ``ls`` file)."""
    import numpy as np
    import onnx
    from onnx import numpy_helper

    from cosim.estimators.runtime import DEFAULT_ONNX

    path = Path(path) if path is not None else DEFAULT_ONNX
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # noqa: BLE001
        raise UserError(f"{path}: cannot read the default estimator ({exc})") from None
    meta = {p.key: p.value for p in model.metadata_props}
    if meta.get("cosim.estimator") != "ls":
        raise UserError(f"{path}: metadata cosim.estimator = {meta.get('cosim.estimator')!r}: "
                        "the controller FMU implements the least-squares estimator (expected "
                        "\"ls\", built by cosim.estimators.graphs.build_ls_graph)")
    noise = [numpy_helper.to_array(i) for i in model.graph.initializer if i.name == "noise_std_um"]
    if not noise:
        raise UserError(f"{path}: no noise_std_um initializer (expected the LS graph's default)")
    return EstimatorConstants(
        window_length=int(meta["window_length"]),
        sample_time_s=float(meta["sample_time_s"]),
        noise_std_um=float(np.asarray(noise[0], np.float32).reshape(-1)[0]),
    )


def kalman_tuning(design: ControllerDesign) -> dict[str, float | int]:
    """The ``kalman.*`` parameters: the tuning :class:`cosim.estimators.kalman.KalmanEstimator`
    runs ``models/estimator_kalman.onnx`` with (the file's block length, the module's tuning, the
    sensor noise as the float32 the graph's constant ``noise_std_um`` is rewritten to).

    Raises
    ------
    UserError
        The file is missing, not a Kalman estimator, or was built for another nominal plant or
        prior than the one the C filter would start from.
    """
    import json

    import numpy as np

    from cosim.estimators import kalman
    from cosim.estimators.registry import KALMAN_ONNX
    from cosim.plant.data import PlantModel

    _session, meta, _noise_is_input = kalman.load_kalman_file(KALMAN_ONNX)
    rows = int(meta["block_rows"])
    tuning = dict(lowpass_rad_s=kalman.LOWPASS_RAD_S, prior_std_log=kalman.PRIOR_STD_LOG,
                  gain_std_log=kalman.GAIN_STD_LOG, pole_std_log=kalman.POLE_STD_LOG,
                  walk_std_log_per_sqrt_s=kalman.WALK_STD_LOG_PER_SQRT_S,
                  equation_error_std_um=kalman.EQUATION_ERROR_STD_UM,
                  envelope_factor=kalman.ENVELOPE_FACTOR)
    file_nominal = PlantModel("G0", *json.loads(meta["nominal"]))
    settings = kalman.KalmanSettings(file_nominal, float(meta["sample_time_s"]), block_rows=rows,
                                     **tuning)
    expected = kalman.graph_metadata(settings)
    initial = np.array(json.loads(meta["initial_state"]), float)
    nominal = np.array([design.nominal.b1, design.nominal.b0, design.nominal.a1, design.nominal.a0])
    if (meta.get("features") != expected["features"]
            or not np.allclose(initial, settings.initial_state(), rtol=1e-15, atol=0.0)
            or not np.allclose(np.exp(initial[:4]), nominal, rtol=1e-14, atol=0.0)):
        raise UserError(f"{KALMAN_ONNX}: built with another nominal plant or tuning than "
                        "cosim.estimators.kalman's (rebuild it with `cosim export onnx`)")
    noise32 = float(np.float32(design.estimation_noise_std_um))
    return {"kalman.block_rows": rows, **{f"kalman.{k}": float(v) for k, v in tuning.items()},
            "kalman.noise_std_um": noise32}


def guard_limits(design: ControllerDesign) -> dict[str, float | int]:
    """The ``guard.*`` parameters: the :class:`cosim.estimators.guard.GuardSettings` the loop
    gives its physical guard (the defaults, the scenario's sensor noise, the design's loop
    delay)."""
    from cosim.estimators.guard import GuardSettings

    g = GuardSettings(noise_std_um=float(design.estimation_noise_std_um),
                      loop_delay_samples=int(design.guard_loop_delay_samples))
    return {"guard.envelope_factor": g.envelope_factor, "guard.step_max_log": g.step_max_log,
            "guard.step_max_log_b1": g.step_max_log_b1, "guard.window_rows": int(g.window_rows),
            "guard.closed_loop_radius_max": g.closed_loop_radius_max,
            "guard.min_change_log": g.min_change_log, "guard.noise_std_um": g.noise_std_um,
            "guard.equation_error_std_um": g.equation_error_std_um,
            "guard.lowpass_rad_s": g.lowpass_rad_s,
            "guard.loop_delay_samples": int(g.loop_delay_samples)}


KALMAN_MAX_PRIOR_CONDITION = 1e12
"""The largest condition number of the C filter's first P0 + Q the FMU takes: every block
inverts P + Q by Gauss-Jordan without pivoting, which gave NaN (the state clipped to the
envelope's corner, every estimate refused) at 1.8e17 (prior_std_log 1e-9, no walk) and ran at
2e16; both 0, P0 + Q is singular."""

# (name, value reference, type, unit, description) of the kalman.* and guard.* parameters; the
# limits of the kalman.* are what the filter can run with, those of the guard.* what leaves the
# physical guard a guard, checked when initialization ends (validateKalmanTuning and
# validateGuardTuning of fmus/controller/model.c)
_KALMAN_PARAMETERS = (
    ("kalman.block_rows", 82, "Integer", None, "rows per Gram block (one filter update), 3..100"),
    ("kalman.lowpass_rad_s", 83, "Real", "rad/s", "corner of the low-pass on y and v, > 0"),
    ("kalman.prior_std_log", 84, "Real", None,
     "prior std of each log-coefficient, >= 0; with walk_std_log_per_sqrt_s not both 0: the "
     f"condition number of the first P0 + Q at most {KALMAN_MAX_PRIOR_CONDITION:g}"),
    ("kalman.gain_std_log", 85, "Real", None,
     "prior std of the common gain of b1, b0 (log), >= 0"),
    ("kalman.pole_std_log", 86, "Real", None, "prior std of a1 and a0 each (log), added, >= 0"),
    ("kalman.walk_std_log_per_sqrt_s", 87, "Real", None,
     "random-walk std of each log-coefficient per square root of a second, >= 0 (see "
     "prior_std_log)"),
    ("kalman.equation_error_std_um", 88, "Real", "um",
     "std of one row's equation error without sensor noise, >= 0; > 0 when noise_std_um = 0"),
    ("kalman.envelope_factor", 89, "Real", None, "each coefficient within G0 / f .. G0 f, f > 1"),
    ("kalman.noise_std_um", 90, "Real", "um",
     "sensor noise the filter compensates (the float32 value of the ONNX graph's constant), "
     ">= 0"),
)
_GUARD_PARAMETERS = (
    ("guard.envelope_factor", 94, "Real", None,
     "each coefficient within G0 / f .. G0 f, f > 1 with ln f > min_change_log"),
    ("guard.step_max_log", 95, "Real", None,
     "trust region per update of b0, a1, a0 (log), > 0"),
    ("guard.step_max_log_b1", 96, "Real", None,
     "trust region per update of b1 (log), > 0; the larger of the two steps > min_change_log"),
    ("guard.window_rows", 97, "Integer", None, "rows of the recent-data window, 1..5000"),
    ("guard.closed_loop_radius_max", 98, "Real", None,
     "largest closed-loop pole magnitude of the adapted bank, at most 1; with the physical "
     "guard on, above the published bank's own on G0"),
    ("guard.min_change_log", 99, "Real", None,
     "a change below this in every log-coefficient is no update, >= 0"),
    ("guard.noise_std_um", 100, "Real", "um",
     "sensor noise the window's Gram compensates, >= 0"),
    ("guard.equation_error_std_um", 101, "Real", "um",
     "std of one row's equation error without sensor noise (the evidence floor), >= 0; > 0 "
     "when noise_std_um = 0"),
    ("guard.lowpass_rad_s", 102, "Real", "rad/s",
     "corner of the low-pass on the window's y, v, > 0"),
    ("guard.loop_delay_samples", 103, "Integer", None,
     "extra samples of loop delay of the loop the adapted bank's poles are checked on: 1 under "
     "a master that applies v a step late, 0 for the direct loop or with delay_compensation"),
)


def _estimation_values(design: ControllerDesign) -> dict[str, float | int]:
    """Start values of the kalman.* and guard.* parameters (the Kalman tuning only when the
    design's estimator is the Kalman filter: otherwise the module's defaults, no file read)."""
    if design.estimator == "kalman":
        values = kalman_tuning(design)
    else:
        import numpy as np

        from cosim.estimators import kalman

        values = {"kalman.block_rows": kalman.BLOCK_ROWS,
                  "kalman.lowpass_rad_s": kalman.LOWPASS_RAD_S,
                  "kalman.prior_std_log": kalman.PRIOR_STD_LOG,
                  "kalman.gain_std_log": kalman.GAIN_STD_LOG,
                  "kalman.pole_std_log": kalman.POLE_STD_LOG,
                  "kalman.walk_std_log_per_sqrt_s": kalman.WALK_STD_LOG_PER_SQRT_S,
                  "kalman.equation_error_std_um": kalman.EQUATION_ERROR_STD_UM,
                  "kalman.envelope_factor": kalman.ENVELOPE_FACTOR,
                  "kalman.noise_std_um": float(np.float32(design.estimation_noise_std_um))}
    return {**values, **guard_limits(design)}


def _real(value: float) -> str:
    if math.isinf(value):
        return "INF" if value > 0 else "-INF"
    return repr(float(value))


# (name, value reference, causality, type, start ("" = calculated), unit, description);
# inputs are continuous, outputs discrete (they change at communication points only) and
# calculated: the FMU computes them, so a master cannot set them (FMI: an output with a start
# value, initial = "exact", may be set before initialization)
_SIGNALS = (
    ("r", 1, "input", "Real", "0", "um",
     "reference (used when ref_kind = 0, held over the horizon)"),
    ("y", 2, "input", "Real", "0", "um", "measured displacement"),
    ("v", 3, "output", "Real", "", "V",
     "amplifier voltage published at t_k + T: v(k), or v(k+1) with delay_compensation"),
    ("controller", 4, "output", "Integer", "", None,
     "active PI of the published v: 0 = f, 1 = m, 2 = s"),
    ("r_used", 5, "output", "Real", "", "um", "the reference sample the published v used"),
    ("r_filtered", 115, "output", "Real", "", "um",
     "Cpre r(k) of the sample whose y this step read (r(k) without Cpre; one sample behind "
     "r_used with delay_compensation)"),
    ("p1", 6, "output", "Real", "", "rad/s", "predictor model: first pole"),
    ("p2", 7, "output", "Real", "", "rad/s", "predictor model: second pole"),
    ("z", 8, "output", "Real", "", "rad/s", "predictor model: zero"),
    ("k", 9, "output", "Real", "", "um/(V.s)",
     "predictor model: gain k of k (s - z) / ((s - p1)(s - p2))"),
    ("rejected_estimates", 60, "output", "Integer", "", None, "estimates the guard refused"),
    ("model_updates", 61, "output", "Integer", "", None,
     "estimates accepted (predictor and PIs adapted)"),
    *((f"estimate.{name}", 62 + i, "output", "Real", "", unit,
       f"last raw estimate of the estimator: {name} (0 before the first, a float32 value)")
      for i, (name, unit) in enumerate((("p1", "rad/s"), ("p2", "rad/s"), ("z", "rad/s"),
                                        ("k", "um/(V.s)")))),
    ("v_applied", 66, "input", "Real", "0", "V",
     "voltage applied over the last step (used by the estimator when estimator_v_source = 2)"),
    *((f"estimate.{name}", 68 + i, "output", "Real", "", COEFFICIENT_UNITS[name],
       f"last raw estimate of the estimator: {name} of (b1 s + b0) / (s^2 + a1 s + a0) (0 "
       "before the first; the Kalman filter's starts at G0)")
      for i, name in enumerate(("b1", "b0", "a1", "a0"))),
    *((f"model.{name}", 72 + i, "output", "Real", "", COEFFICIENT_UNITS[name],
       f"predictor model (G0 or the last accepted estimate): {name}")
      for i, name in enumerate(("b1", "b0", "a1", "a0"))),
)

# (name, value reference, type, unit, description, start value of a design)
_SETTINGS = (
    ("sample_time", 20, "Real", "s", "T; every communication step must be T",
     lambda d: _real(d.sample_time_s)),
    ("horizon_samples", 21, "Integer", None, "HP, 1..200", lambda d: str(d.horizon_samples)),
    ("slots", 22, "Integer", None, "SP, 1..6 (3^SP sequences)", lambda d: str(d.slots)),
    ("decision", 23, "Integer", None, "0 = re-decide every sample, 1 = at slot boundaries",
     lambda d: str(DECISIONS[d.decision])),
    ("integrator", 24, "Integer", None, "0 = shared integrator, 1 = velocity form (bumpless)",
     lambda d: str(INTEGRATORS[d.integrator])),
    ("switch_hysteresis", 25, "Real", None,
     "relative cost advantage needed to switch, 0 <= h < 1",
     lambda d: _real(d.switch_hysteresis)),
    ("v_min", 117, "Real", "V",
     "the amplifier's range, lower bound: v is clamped to [v_min, v_max] with anti-windup "
     "(-INF = none)", lambda d: _real(d.v_min_volt)),
    ("v_max", 118, "Real", "V", "the amplifier's range, upper bound (INF = none)",
     lambda d: _real(d.v_max_volt)),
    ("predictor", 116, "Integer", None,
     "the prediction's plant state: 0 = level (the model from the measured y(k), y(k-1), "
     "v(k-1)), 1 = incremental (its increments from the measured level)",
     lambda d: str(PREDICTORS[d.predictor])),
    ("estimation", 26, "Boolean", None, "M.E.: the estimator (parameter estimator) adapts PIs and predictor",
     lambda d: _boolean(d.estimation)),
    ("update_period_samples", 27, "Integer", None,
     "estimates reach the controllers every this many samples (>= 1)",
     lambda d: str(int(d.update_period_samples))),
    ("estimator_v_source", 28, "Integer", None,
     "voltage paired with y(k): 0 = own v(k-1) (direct coupling), 1 = own v(k-2) (delayed "
     "coupling), 2 = the input v_applied; with delay_compensation the FMU's own output "
     "published at t_k", lambda d: str(int(d.estimator_v_source))),
    ("max_nugap", 29, "Real", None, "the guard's largest admitted nu-gap of an estimate to G0 "
     "(with guard = 1 (physical), 1 = no bound)", lambda d: _real(_max_nugap(d))),
    ("estimator", 80, "Integer", None,
     "0 = onnx (windowed least squares, models/estimator.onnx), 1 = kalman (Kalman filter on "
     "log(b1, b0, a1, a0), models/estimator_kalman.onnx)",
     lambda d: str(ESTIMATOR_CODES[d.estimator])),
    ("guard", 81, "Integer", None,
     "0 = nugap (real poles and a nu-gap to G0), 1 = physical (physics, envelope, informed "
     "directions and trust region, evidence of the recent data, a stable adapted bank)",
     lambda d: str(GUARD_CODES[d.guard])),
    ("delay_compensation", 67, "Boolean", None,
     "publish v(k+1) from the predicted y(k+1) at t_k + T, so that a master exchanging values "
     "after all FMUs have stepped gives the direct-coupling loop; false: that master adds one "
     "sample of delay", lambda d: _boolean(d.delay_compensation)),
    *((f"G0.{name}", 30 + c, "Real", COEFFICIENT_UNITS[name],
       f"predictor model: {name} of (b1 s + b0) / (s^2 + a1 s + a0)",
       lambda d, name=name: _real(getattr(d.nominal, name)))
      for c, name in enumerate(("b1", "b0", "a1", "a0"))),
    ("ref_kind", 40, "Integer", None, "0 = input r, 1 = square, 2 = step, 3 = ramp, 4 = sine",
     lambda d: str(REF_KINDS[d.reference_kind])),
    ("precompensator", 110, "Integer", None,
     "phase pre-compensator on the reference path: 0 = off, 1 = one Cpre shared by the bank "
     "(designed for the fast PI), 2 = one per PI", lambda d: str(PRECOMPENSATOR_MODES[d.precompensator])),
    ("precompensator_design", 111, "Integer", None,
     "0 = sampled (Cpre_d T_d = 1 on the ZOH loop), 1 = continuous (Cpre T = 1, the study's)",
     lambda d: str(PRECOMPENSATOR_DESIGNS[d.precompensator_design])),
    ("precompensator_frequency", 112, "Real", "Hz",
     "the reference frequency Cpre is designed at (below the Nyquist frequency)",
     lambda d: _real(d.precompensator_frequency_hz)),
    ("precompensator_pole", 113, "Real", "rad/s", "the fixed pole a of Cpre = k (s + b) / (s + a)",
     lambda d: _real(d.precompensator_pole_rad_s)),
    ("precompensator_delay_samples", 114, "Integer", None,
     "extra samples of loop delay the sampled design has: 1 under a master that applies v a "
     "step late, 0 for the direct loop or with delay_compensation (set it with that one)",
     lambda d: str(int(d.precompensator_delay_samples))),
)


def controller_variables(design: ControllerDesign) -> list[Variable]:
    """The model variables, start values from ``design``."""
    out = []
    for name, vr, causality, vtype, start, unit, description in _SIGNALS:
        out.append(Variable(name, vr, causality,
                            "continuous" if causality == "input" else "discrete", type=vtype,
                            start=start or None,
                            initial=None if causality == "input" else
                            ("exact" if start else "calculated"),
                            unit=unit, description=description,
                            # computed in doStep only: no input feeds through at a point
                            depends_on=() if causality == "output" else None))
    gains = [(f"{kind}_{c}", base + i, unit, f"{label} gain of PI {c}", values[i])
             for kind, base, unit, label, values in (
                 ("kp", 10, "V/um", "proportional", design.kp),
                 ("ki", 13, "V/(um.s)", "integral", design.ki))
             for i, c in enumerate(CONTROLLER_NAMES)]
    settings = [(name, vr, vtype, unit, description, start(design))
                for name, vr, vtype, unit, description, start in _SETTINGS]
    references = [(name, vr, "Real", unit, f"{kind} reference: {attribute}",
                   _real(design.reference.get(name, default)))
                  for name, vr, unit, kind, attribute, default in _REFERENCE_PARAMETERS]
    for name, vr, unit, description, value in gains:
        out.append(_parameter(name, vr, "Real", unit, description, _real(value)))
    for name, vr, vtype, unit, description, start in settings + references:
        out.append(_parameter(name, vr, vtype, unit, description, start))
    values = _estimation_values(design)
    for name, vr, vtype, unit, description in _KALMAN_PARAMETERS + _GUARD_PARAMETERS:
        value = values[name]
        out.append(_parameter(name, vr, vtype, unit, description,
                              str(int(value)) if vtype == "Integer" else _real(value)))
    return out


def _parameter(name, vr, vtype, unit, description, start) -> Variable:
    return Variable(name, vr, "parameter", "fixed", type=vtype, initial="exact", start=start,
                    unit=unit, description=description)


def _boolean(value: bool) -> str:
    return "true" if value else "false"


def _max_nugap(design: ControllerDesign) -> float:
    if design.max_nugap is not None:
        return float(design.max_nugap)
    if design.guard == "physical":
        return 1.0  # no nu-gap bound (every nu-gap is <= 1)
    from cosim.estimators.guard import guard_threshold

    return float(guard_threshold())


def parameter_values(design: ControllerDesign) -> list[tuple[str, str, float | int | bool]]:
    """``(name, "Real" | "Integer" | "Boolean", value)`` of every parameter (SSP parameter sets)."""
    out = []
    for var in controller_variables(design):
        if var.causality != "parameter":
            continue
        text = var.start or "0"
        if var.type == "Integer":
            out.append((var.name, "Integer", int(text)))
        elif var.type == "Boolean":
            out.append((var.name, "Boolean", text == "true"))
        else:
            value = math.inf if text == "INF" else -math.inf if text == "-INF" else float(text)
            out.append((var.name, "Real", value))
    return out


def coupling_reproduced(delay_compensation: bool) -> str:
    """What a master that exchanges values after all FMUs have stepped gives with this FMU."""
    if delay_compensation:
        return ("delay_compensation = true: at t_k + T the FMU publishes v(k+1), computed from "
                "y(k+1) predicted with its model, so a master that exchanges values after all "
                "FMUs have stepped (libcosim, fmpy simulate_ssp) reproduces the direct coupling "
                "of cosim run (coupling = \"direct\"); a master that feeds v to the plant in "
                "the same step would see v one sample early")
    return ("delay_compensation = false: at t_k + T the FMU publishes v(k), computed from y(k), "
            "so a master that exchanges values after all FMUs have stepped (libcosim, fmpy "
            "simulate_ssp) adds one sample of loop delay: it reproduces cosim run with "
            "coupling = \"delayed\", not the designed direct loop")


def _description(design: ControllerDesign) -> str:
    if design.estimation:
        model = (f"predicting with the model in use: G0 at first, then the {design.estimator} "
                 f"estimator's estimates that the {design.guard} guard accepts, the bank "
                 "adapted to each")
    else:
        model = "predicting with G0"
    return ("Switching robust-PI supervisor of the PZT stage: a bank of three PIs and an "
            f"M^SP-sequence receding-horizon selector {model} (cosim.loop.supervisor); "
            "the reference is generated inside or taken from the input r. Coupling: "
            + coupling_reproduced(design.delay_compensation))


def controller_model(design: ControllerDesign) -> FmuModel:
    """The :class:`cosim.fmu.build.FmuModel` of ``fmus/controller`` for ``design``."""
    from cosim.estimators.runtime import DEFAULT_ONNX

    hash_data = repr((design, default_estimator(), _max_nugap(design))).encode()
    from cosim.estimators.registry import KALMAN_ONNX

    for path in (DEFAULT_ONNX, KALMAN_ONNX):
        if path.exists():
            hash_data += hashlib.sha256(path.read_bytes()).digest()
    return FmuModel(
        folder="controller", model_identifier=MODEL_IDENTIFIER,
        variables=tuple(controller_variables(design)), config=_config_values(design),
        description={"DESCRIPTION": xml_escape(_description(design)),
                     "STOP_TIME": repr(float(design.stop_time_s)),
                     "STEP_SIZE": repr(float(design.sample_time_s))},
        # no dependencies given: on every known, FMI's default (the initial unknowns follow
        # the parameters set in Initialization Mode, G0's coefficients, the bank, and with the
        # delay compensation the inputs too: sample 0's v)
        hash_data=hash_data)


def _config_values(design: ControllerDesign) -> dict[str, object]:
    """The ``config.h.in`` values: every parameter's start value, the estimator's constants."""
    import numpy as np

    from cosim.design.gap import default_fast_grid_rad_s

    n = design.nominal
    est = default_estimator()
    grid = default_fast_grid_rad_s()
    return dict(
        DEFAULT_KP=", ".join(repr(float(x)) for x in design.kp),
        DEFAULT_KI=", ".join(repr(float(x)) for x in design.ki),
        DEFAULT_NOMINAL=", ".join(repr(float(x)) for x in (n.b1, n.b0, n.a1, n.a0)),
        DEFAULT_SAMPLE_TIME=repr(float(design.sample_time_s)),
        DEFAULT_HORIZON=int(design.horizon_samples),
        DEFAULT_SLOTS=int(design.slots),
        DEFAULT_DECISION=DECISIONS[design.decision],
        DEFAULT_INTEGRATOR=INTEGRATORS[design.integrator],
        DEFAULT_HYSTERESIS=repr(float(design.switch_hysteresis)),
        DEFAULT_V_MIN=_c_real(design.v_min_volt),
        DEFAULT_V_MAX=_c_real(design.v_max_volt),
        DEFAULT_PREDICTOR=PREDICTORS[design.predictor],
        DEFAULT_REF_KIND=REF_KINDS[design.reference_kind],
        DEFAULT_ESTIMATION=int(design.estimation),
        DEFAULT_DELAY_COMPENSATION=int(design.delay_compensation),
        DEFAULT_UPDATE_PERIOD=int(design.update_period_samples),
        DEFAULT_EST_V_SOURCE=int(design.estimator_v_source),
        DEFAULT_MAX_NUGAP=repr(_max_nugap(design)),
        EST_WINDOW=est.window_length,
        EST_SAMPLE_TIME=repr(est.sample_time_s),
        # the sensor noise the LS fit compensates: the file's constant, or the scenario's
        # declared noise as the float32 the loop rewrites that constant to
        EST_NOISE_STD_UM=repr(est.noise_std_um if design.least_squares_noise_std_um is None
                              else float(np.float32(design.least_squares_noise_std_um))),
        DEFAULT_ESTIMATOR=ESTIMATOR_CODES[design.estimator],
        DEFAULT_GUARD=GUARD_CODES[design.guard],
        DEFAULT_CPRE_MODE=PRECOMPENSATOR_MODES[design.precompensator],
        DEFAULT_CPRE_DESIGN=PRECOMPENSATOR_DESIGNS[design.precompensator_design],
        DEFAULT_CPRE_FREQUENCY=repr(float(design.precompensator_frequency_hz)),
        DEFAULT_CPRE_POLE=repr(float(design.precompensator_pole_rad_s)),
        DEFAULT_CPRE_DELAY=int(design.precompensator_delay_samples),
        **_estimation_config(design),
        NUGAP_GRID_POINTS=len(grid),
        NUGAP_GRID=", ".join(repr(float(w)) for w in grid),
        DEFAULT_REF=", ".join(_c_real(design.reference.get(name, default))
                              for name, _vr, _u, _k, _a, default in _REFERENCE_PARAMETERS),
    )


def _estimation_config(design: ControllerDesign) -> dict[str, object]:
    """``config.h.in`` values of the Kalman filter and the physical guard."""
    from cosim.estimators import guard, kalman

    v = _estimation_values(design)
    names = {"KF_BLOCK_ROWS": "kalman.block_rows", "KF_LOWPASS": "kalman.lowpass_rad_s",
             "KF_PRIOR_STD": "kalman.prior_std_log", "KF_GAIN_STD": "kalman.gain_std_log",
             "KF_POLE_STD": "kalman.pole_std_log", "KF_WALK_STD": "kalman.walk_std_log_per_sqrt_s",
             "KF_EQ_STD": "kalman.equation_error_std_um", "KF_ENVELOPE": "kalman.envelope_factor",
             "KF_NOISE_STD": "kalman.noise_std_um", "GD_ENVELOPE": "guard.envelope_factor",
             "GD_STEP_MAX": "guard.step_max_log", "GD_STEP_MAX_B1": "guard.step_max_log_b1",
             "GD_WINDOW": "guard.window_rows", "GD_RADIUS_MAX": "guard.closed_loop_radius_max",
             "GD_MIN_CHANGE": "guard.min_change_log", "GD_NOISE_STD": "guard.noise_std_um",
             "GD_EQ_STD": "guard.equation_error_std_um", "GD_LOWPASS": "guard.lowpass_rad_s",
             "GD_LOOP_DELAY": "guard.loop_delay_samples"}
    out = {f"DEFAULT_{macro}": (int(v[name]) if isinstance(v[name], int) else repr(float(v[name])))
           for macro, name in names.items()}
    out.update(KF_MAX_PRIOR_CONDITION=repr(float(KALMAN_MAX_PRIOR_CONDITION)),
               KF_ROBUST_KAPPA=repr(float(kalman.ROBUST_KAPPA)),
               KF_EXCITATION_MIN=repr(float(kalman.EXCITATION_MIN)),
               KF_STEP_MAX_LOG=repr(float(kalman.STEP_MAX_LOG)),
               KF_FD_STEP=repr(float(kalman.FD_STEP)), GD_FD_STEP=repr(float(guard._FD)),
               GD_RECENT_HALVINGS=int(guard.GuardSettings().recent_halvings),
               GD_CHANGE_RATIO=repr(float(guard.GuardSettings().change_ratio)))
    return out


def _c_real(value: float) -> str:
    if math.isinf(value):
        return "INFINITY" if value > 0 else "-INFINITY"
    return repr(float(value))


def build_controller_fmu(out_dir: Path | str, design: ControllerDesign | None = None,
                         fmi_version: int = 2, owned: bool = False) -> Path:
    """Render, compile, package and validate ``out_dir/pzt_controller.fmu``.

    Parameters
    ----------
    out_dir : Path
        Folder to write the FMU into (created if missing); built in a temporary folder and
        moved into place.
    design : ControllerDesign, optional
        Start values of the parameters (default: :func:`default_design`).
    fmi_version : int
        2 (FMI 2.0) or 3 (FMI 3.0), co-simulation.
    owned : bool
        An export into a folder that may hold the user's files: an FMU already there is
        replaced only when the toolchain wrote it (:func:`cosim.fmu.build.build_fmu`).

    Returns
    -------
    Path
        The FMU.
    """
    writer_for(fmi_version)
    design = design if design is not None else default_design()
    return build_fmu(controller_model(design), make_output_folder(out_dir), fmi_version,
                     owned=owned)
