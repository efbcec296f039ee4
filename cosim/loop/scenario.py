"""Scenario files: the schema of ``scenarios/*.toml`` and its one validating loader.

A scenario says what to run: the reference, the duration and sample time, the plant, the
control configuration (one fixed PI, or the switching supervisor), model estimation in the loop
and the phase pre-compensator.  :func:`load_scenario` reads a TOML file, :func:`parse_scenario`
validates a document (the same checks for files, sweeps and overrides), and
:func:`scenario_to_dict` gives the canonical document back (it round-trips through
:func:`parse_scenario`; sweeps hash it).  Every refusal is a :class:`~cosim.errors.UserError`
naming the file, the key and what is allowed.

The schema is declared once, below (:data:`TOP`, :data:`REFERENCE`, :data:`SECTIONS`, built
from :mod:`cosim.schema`): the loader reads it, and so do the reference page
``docs/scenarios.md`` and the template of ``cosim new scenario`` (both written by
:mod:`cosim.loop.scenario_docs`; a test keeps the page in sync).  Units are in the key names.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from cosim.loop import signals
from cosim.design.inputs import CHARACTERS
from cosim import schema
from cosim.errors import UserError
from cosim.estimators.registry import DEFAULT_ESTIMATOR, ESTIMATOR_NAMES, REGISTRY

__all__ = [
    "CONTROL", "CONTROLLER_NAMES", "ControlSpec", "ESTIMATION", "ESTIMATORS", "EstimationSpec",
    "GUARDS", "K", "MAX_DURATION_S", "MAX_STEPS", "METRICS", "MetricsSpec",
    "ONNX_ESTIMATOR_NAMES", "OUTPUTS", "OutputSpec", "PATH_KEYS", "PLANT", "PRECOMPENSATOR",
    "PlantSpec",
    "PrecompensatorSpec", "R", "REFERENCE", "SECTIONS", "Scenario", "TOP", "TRAVEL_UM",
    "estimator_file", "load_scenario", "parse_scenario", "scenario_sections", "scenario_to_dict",
    "with_overrides",
]

TRAVEL_UM = 100.0
"""Travel of the stage, um: a reference must stay within |r| <= TRAVEL_UM."""

MAX_DURATION_S = 3600.0
#: Most steps a run may take (duration_s / sample_time_s): an hour at 1 kHz.
MAX_STEPS = 3_600_000
CONTROLLER_NAMES = CHARACTERS  # the bank, in models/design.toml order
GUARDS = ("physical", "nugap")
ESTIMATORS = ESTIMATOR_NAMES  # the registry's names (cosim.estimators.registry)
_NAME_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,99}$")


def _steps_of(duration_s: float, sample_time_s: float) -> int:
    """The master steps of a run: round(duration_s / sample_time_s)."""
    return int(round(duration_s / sample_time_s))


@dataclass(frozen=True)
class PlantSpec:
    """The simulated stage (see the module docstring for every key)."""

    kind: str = "fmu"
    plants_file: str | None = None
    fmu_path: str | None = None
    fmu_input: str | None = None
    fmu_output: str | None = None
    fmu_input_scale: float | None = None
    fmu_output_scale: float | None = None
    #: ``(name, value)`` pairs (a tuple, so that the spec stays hashable); a table in the file
    fmu_parameters: tuple[tuple[str, int | float | bool], ...] | None = None
    active_index: int = 4
    switch_period_s: float = 0.5
    switch_seed: int | None = None
    redraw_state: str = "physical"
    noise_std_um: float = 0.0
    noise_seed: int | None = None
    v_min_volt: float | None = None
    v_max_volt: float | None = None
    hysteresis_alpha: float = 0.0
    hysteresis_beta: float = 0.0
    hysteresis_gamma: float = 0.0
    gain_drift_per_s: float = 0.0
    b1_scale: float = 1.0
    b0_scale: float = 1.0
    a1_scale: float = 1.0
    a0_scale: float = 1.0


@dataclass(frozen=True)
class ControlSpec:
    """One fixed PI, or the switching supervisor of docs/method.md §4."""

    mode: str = "switching"
    fixed_controller: str = "f"
    integrator: str = "shared"
    horizon_samples: int = 20
    slots: int = 3
    decision: str = "every_sample"
    switch_hysteresis: float = 0.0
    predictor: str = "level"
    design_file: str | None = None


@dataclass(frozen=True)
class EstimationSpec:
    """Model estimation in the loop (M.E.)."""

    enabled: bool = False
    estimator: str = "kalman"
    update_period_samples: int = 10
    guard: str = "physical"
    max_nugap: float | None = None
    noise_std_um: float | None = None
    onnx_path: str | None = None
    dither_um: float = 0.0
    dither_seed: int | None = None


@dataclass(frozen=True)
class PrecompensatorSpec:
    """The phase pre-compensator Cpre of docs/method.md §7."""

    enabled: bool = False
    frequency_hz: float | None = None
    """The design frequency as given; None = the sine's (:attr:`Scenario.precompensator_frequency_hz`)."""
    pole_rad_s: float = 1e4
    design: str = "sampled"
    bank: str = "shared"


@dataclass(frozen=True)
class MetricsSpec:
    """Windows of the steady-state and redraw-free figures (:mod:`cosim.loop.metrics`)."""

    steady_start_s: float = 1.0
    redraw_exclusion_s: float = 0.05


@dataclass(frozen=True)
class OutputSpec:
    """What ``cosim run`` writes beside timeseries.csv and metrics.json."""

    plot: bool = True


@dataclass(frozen=True)
class Scenario:
    """A validated scenario; build it with :func:`parse_scenario` or :func:`load_scenario`."""

    name: str
    duration_s: float
    reference: signals.Reference
    description: str = ""
    sample_time_s: float = 1e-3
    seed: int = 0
    coupling: str = "direct"
    delay_compensation: bool = False
    divergence_limit_um: float = 200.0
    plant: PlantSpec = field(default_factory=PlantSpec)
    control: ControlSpec = field(default_factory=ControlSpec)
    estimation: EstimationSpec = field(default_factory=EstimationSpec)
    precompensator: PrecompensatorSpec = field(default_factory=PrecompensatorSpec)
    metrics: MetricsSpec = field(default_factory=MetricsSpec)
    outputs: OutputSpec = field(default_factory=OutputSpec)
    source: str = "<scenario>"
    base_dir: Path | None = None

    @property
    def step_count(self) -> int:
        """Number of master steps, round(duration_s / sample_time_s)."""
        return _steps_of(self.duration_s, self.sample_time_s)

    @property
    def loop_delay_samples(self) -> int:
        """Samples of loop delay beyond the design's direct loop: 1 with ``coupling =
        "delayed"`` unless ``delay_compensation`` removes it, else 0 (what Cpre's sampled design
        is made for)."""
        return 1 if self.coupling == "delayed" and not self.delay_compensation else 0

    @property
    def precompensator_frequency_hz(self) -> float | None:
        """Cpre's design frequency: ``precompensator.frequency_hz``, else the sine's (derived
        from the reference as it is now, so an override of the reference frequency moves it)."""
        if self.precompensator.frequency_hz is not None:
            return self.precompensator.frequency_hz
        return signals.reference_frequency_hz(self.reference)

    @property
    def switch_seed(self) -> int:
        """Seed of the true plant's random redraw: plant.switch_seed, else seed."""
        return self.seed if self.plant.switch_seed is None else self.plant.switch_seed

    @property
    def noise_seed(self) -> int:
        """Seed of the sensor noise: plant.noise_seed, else seed."""
        return self.seed if self.plant.noise_seed is None else self.plant.noise_seed

    @property
    def dither_seed(self) -> int:
        """Seed of the estimation dither: estimation.dither_seed, else seed."""
        spec = self.estimation
        return self.seed if spec.dither_seed is None else spec.dither_seed

    @property
    def configuration(self) -> str:
        """The study's label: "PI f" (fixed), "C.S.", "M.E. + C.S.", "M.E. + C.S. + Cpre"."""
        if self.control.mode == "fixed":
            label = f"PI {self.control.fixed_controller}"
            label += " + M.E." if self.estimation.enabled else ""
        else:
            label = "M.E. + C.S." if self.estimation.enabled else "C.S."
        return label + (" + Cpre" if self.precompensator.enabled else "")


# --------------------------------------------------------------------------------------------
# The schema: every key, once (read by the loader, the reference in docs/scenarios.md and the
# template of ``cosim new scenario``)

_BIG = 1e6
K = schema.Key
R = schema.REQUIRED


def _scale_key(name: str, what: str) -> schema.Key:
    return K(name, "number", f"scale every candidate true plant's {what} (plant variation beyond "
             "G1..G10; the predictor's nominal G0 is not scaled)", 1.0, low=0.5, high=2.0)


TOP = schema.Section("", "The run: its name, length, sample time and seeds.", (
    K("name", "string", "folder name of the results: letters, digits, `_`, `-`, `.`, not "
      "starting with `.` or `-`, at most 100 characters", None,
      default_doc="the file's stem", example="my_scenario"),
    K("description", "string", "free text, copied into metrics.json", ""),
    K("duration_s", "number", "length of the run, s", R, low=0.0, low_open=True,
      high=MAX_DURATION_S, example=6.0),
    K("sample_time_s", "number", "sample time T of the master, the controllers and the "
      "estimator, s; at most duration_s; with estimation on it must equal the estimator's", 1e-3,
      low=0.0, low_open=True, high=1.0),
    K("seed", "integer", "default of the plant's seeds", 0, low=0, high=2**31 - 1),
    K("coupling", "choice", "`delayed`: the plant gets v one step late", "direct",
      choices=("direct", "delayed")),
    K("delay_compensation", "boolean", "with `coupling = \"delayed\"`: the controller predicts y "
      "one sample ahead and so reproduces the direct loop (its Cpre, when on, included)", False),
    K("divergence_limit_um", "number", "stop (results marked incomplete) when abs(y) exceeds "
      "this, um, or y is not finite", 200.0, low=0.0, low_open=True, high=_BIG),
))

_KIND = K("kind", "choice", "the reference signal", R,
          choices=("square", "step", "ramp", "sine", "chirp", "csv"))

#: ``[reference]``, one section a kind (``kind`` selects which keys apply).
REFERENCE = {
    "square": schema.Section("reference", "`kind = \"square\"`: a square wave between two "
                             "levels.", (
        _KIND,
        K("low_um", "number", "lower level, um", 0.0, low=-_BIG, high=_BIG),
        K("high_um", "number", "upper level, um (above low_um)", 10.0, low=-_BIG, high=_BIG),
        K("period_s", "number", "period, s", 3.0, low=0.0, low_open=True, high=_BIG),
        K("first_rise_s", "number", "time of the first rising edge, s", None, low=0.0, high=_BIG,
          default_doc="half a period", example=1.5),
    )),
    "step": schema.Section("reference", "`kind = \"step\"`: one step.", (
        _KIND,
        K("initial_um", "number", "level before the step, um", 0.0, low=-_BIG, high=_BIG),
        K("final_um", "number", "level after the step, um", R, low=-_BIG, high=_BIG,
          example=10.0),
        K("time_s", "number", "time of the step, s", 0.0, low=0.0, high=_BIG),
    )),
    "ramp": schema.Section("reference", "`kind = \"ramp\"`: a ramp, held at final_um if given.", (
        _KIND,
        K("slope_um_per_s", "number", "slope, um/s", R, low=-_BIG, high=_BIG, example=10.0),
        K("start_s", "number", "start of the ramp, s", 0.0, low=0.0, high=_BIG),
        K("initial_um", "number", "level before the start, um", 0.0, low=-_BIG, high=_BIG),
        K("final_um", "number", "level where the ramp stops, um (beyond initial_um in the "
          "slope's direction)", None, low=-_BIG, high=_BIG,
          default_doc="none (no stop)", example=50.0),
    )),
    "sine": schema.Section("reference", "`kind = \"sine\"`: offset + amplitude sin(2 pi f t + "
                           "phase).", (
        _KIND,
        K("amplitude_um", "number", "amplitude, um", 10.0, low=0.0, high=_BIG),
        K("frequency_hz", "number", "frequency, Hz", R, low=0.0, low_open=True, high=_BIG,
          example=2.0),
        K("offset_um", "number", "offset, um", 0.0, low=-_BIG, high=_BIG),
        K("phase_deg", "number", "phase at t = 0, degrees", 0.0, low=-360.0, high=360.0),
    )),
    "chirp": schema.Section("reference", "`kind = \"chirp\"`: a linear frequency sweep from "
                            "`f0_hz` at t = 0 to `f1_hz` at `sweep_s`, then a sine at `f1_hz` "
                            "(the phase continuous).", (
        _KIND,
        K("amplitude_um", "number", "amplitude, um", 5.0, low=0.0, high=_BIG),
        K("f0_hz", "number", "start frequency, Hz", R, low=0.0, high=_BIG, example=0.5),
        K("f1_hz", "number", "end frequency, Hz", R, low=0.0, high=_BIG, example=8.0),
        K("sweep_s", "number", "length of the sweep, s", 5.0, low=0.0, low_open=True, high=_BIG),
        K("offset_um", "number", "offset, um", 0.0, low=-_BIG, high=_BIG),
    )),
    "csv": schema.Section("reference", "`kind = \"csv\"`: a table of (t_s, r_um) rows, linearly "
                          "interpolated between rows: two numeric columns separated by a comma, "
                          "time in s and "
                          "reference in um, an optional header row first (one that names "
                          "another unit, `t_ms` or `r_nm`, is refused: convert the column; "
                          "so is one that names the time second, `r_um,t_s`, and one of "
                          "other than two names, `x,t_s,extra`), "
                          "times increasing "
                          "strictly from 0. The rows need not be evenly spaced (a table of "
                          "breakpoints such as `0,0` `1,5` `2,5` `6,0` is a piecewise-linear "
                          "reference); after the last row the reference holds its last value.",
                          (
        _KIND,
        K("path", "string", "the CSV file, relative to the scenario file: rows t_s, r_um (an "
          "optional header row; times from 0, increasing; linear between rows, the last value "
          "held after them)", R,
          example="reference.csv"),
    )),
}

#: The most plants a plants file of one's own may give a scenario (the shipped file has 10).
MAX_PLANTS = 1000

PLANT = schema.Section("plant", "The simulated stage: which implementation, which true plant "
                       "and what it adds (noise, saturation, hysteresis, drift).", (
    K("kind", "choice", "`fmu`: the plant FMU (built on demand); `lti`: in-process, the same "
      "equations", "fmu", choices=("fmu", "lti")),
    K("plants_file", "string", "your own plants (the format of models/plants.toml, relative to "
      "the scenario file): the true plant is drawn from its [[identified]] G1..Gn (at most 10 "
      "with the plant FMU), and the predictor's model is its [nominal] (estimation only when "
      "that is the shipped G0); checked when the file is loaded", None,
      default_doc="the shipped models/plants.toml", example="my_plants.toml"),
    K("fmu_path", "string", "a plant FMU (FMI 2.0 or 3.0) to use instead: the pzt_stage "
      "interface, or any plant of one real input and one real output named by fmu_input and "
      "fmu_output (relative to the scenario file; checked when the file is loaded)", None,
      default_doc="built on demand", example="pzt_stage.fmu"),
    K("fmu_input", "string", "with fmu_path: run an FMU of its own interface (not pzt_stage's) "
      "as a plain plant, the command v into its real input of this name; its parameters keep "
      "their start values (but for fmu_parameters), and redraw, noise, hysteresis, drift and "
      "the coefficient scales are refused (they are pzt_stage parameters); v_min_volt / "
      "v_max_volt then give the range of its input, in the loop's volts, that the controllers "
      "clamp v to", None,
      default_doc="\"v\" (with fmu_output), else the pzt_stage interface", example="u"),
    K("fmu_output", "string", "with fmu_path: the real output of that FMU read as the measured "
      "displacement y (also written as y_true)", None,
      default_doc="\"y\" (with fmu_input), else the pzt_stage interface", example="x"),
    K("fmu_input_scale", "number", "with fmu_input / fmu_output: the FMU's input per volt of the "
      "command", None, low=0.0, low_open=True, high=1e12, default_doc="1", example=1.0),
    K("fmu_output_scale", "number", "with fmu_input / fmu_output: um of y per unit of the FMU's "
      "output (1e6 for an output in metres)", None, low=0.0, low_open=True, high=1e12,
      default_doc="1", example=1.0),
    K("fmu_parameters", "table", "with fmu_input / fmu_output: start values of the FMU's "
      "parameters (causality parameter, Real, Integer or Boolean), by name: a table such as "
      "{ k = 1.4 }", None, default_doc="the FMU's own", example={"k": 1.0}),
    K("active_index", "integer", "1-based plant G1..G10 (of plants_file: G1..Gn) used when "
      "switch_period_s = 0", 4, low=1, high=MAX_PLANTS),
    K("switch_period_s", "number", "redraw the true plant from G1..G10 (of plants_file: G1..Gn) "
      "this often, s (0 = never)",
      0.5, low=0.0, high=_BIG),
    K("switch_seed", "integer", "seed of the redraw", None, low=0, high=2**31 - 1,
      default_doc="seed", example=1),
    K("redraw_state", "choice", "at a redraw: `physical` keeps position and velocity continuous; "
      "`canonical` keeps the observer-canonical state (y continuous, its slope jumps)",
      "physical", choices=("physical", "canonical")),
    K("noise_std_um", "number", "Gaussian sensor noise, std, um", 0.0, low=0.0, high=10.0),
    K("noise_seed", "integer", "seed of the noise", None, low=0, high=2**31 - 1,
      default_doc="seed", example=1),
    K("v_min_volt", "number", "amplifier saturation, lower bound, V (give both bounds or "
      "neither); the controllers clamp v to the range, with anti-windup, and the estimator "
      "sees the clamped v", None, low=-1e4, high=1e4, default_doc="none", example=-100.0),
    K("v_max_volt", "number", "amplifier saturation, upper bound, V", None, low=-1e4, high=1e4,
      default_doc="none", example=100.0),
    K("hysteresis_alpha", "number", "Bouc-Wen hysteresis weight (0 = none)", 0.0, low=0.0,
      high=1.0),
    K("hysteresis_beta", "number", "Bouc-Wen beta, 1/V", 0.0, low=0.0, high=10.0),
    K("hysteresis_gamma", "number", "Bouc-Wen gamma, 1/V", 0.0, low=-10.0, high=10.0),
    K("gain_drift_per_s", "number", "relative drift of the plant's gain, 1/s", 0.0, low=-0.1,
      high=0.1),
    _scale_key("b1_scale", "b1"),
    _scale_key("b0_scale", "b0"),
    _scale_key("a1_scale", "a1"),
    _scale_key("a0_scale", "a0"),
))

CONTROL = schema.Section("control", "One fixed PI, or the switching supervisor over the bank "
                         "f, m, s.", (
    K("mode", "choice", "`switching`: the supervisor picks a PI on line; `fixed`: one PI",
      "switching", choices=("switching", "fixed")),
    K("fixed_controller", "choice", "the PI of fixed mode", "f", choices=CONTROLLER_NAMES),
    K("integrator", "choice", "`shared`: one integrator state; `velocity`: bumpless (velocity "
      "form)", "shared", choices=("shared", "velocity")),
    K("horizon_samples", "integer", "prediction horizon HP, samples (>= slots)", 20, low=1,
      high=200),
    K("slots", "integer", "switching slots SP in the horizon", 3, low=1, high=6),
    K("decision", "choice", "when the supervisor decides", "every_sample",
      choices=("every_sample", "slot_boundary")),
    K("switch_hysteresis", "number", "switch only when the best cost is below (1 - h) x the "
      "best cost that keeps the current controller", 0.0, low=0.0, high=0.99),
    K("predictor", "choice", "the prediction's plant state: `level` (the model from the "
      "measured y(k), y(k-1), v(k-1)) or `incremental` (its increments from the measured "
      "level: a model off in static gain no longer predicts a drift; docs/method.md §4)",
      "level", choices=("level", "incremental")),
    K("design_file", "string", "the design.json of `cosim design --plants FILE --json PATH` "
      "(relative to the scenario file): the bank runs that design's PIs (its `pi`, the PI "
      "reduction of its loop shaping), made for the scenario's plants (plant.plants_file, or "
      "the shipped plants: checked by the file's sha256), its PIs checked to stabilise them; "
      "not with estimation", None,
      default_doc="the study's published bank", example="my_design.json"),
))

ESTIMATION = schema.Section("estimation", "Model estimation in the loop (M.E.): the estimator "
                            "updates the predictor's model and the adapted PIs.", (
    K("enabled", "boolean", "estimation on", False),
    K("estimator", "choice", "a name of `cosim.estimators.registry`: `kalman` (the Kalman "
      "filter on log-coefficients, as ONNX), `kalman_xgb` (the same filter plus an XGBoost "
      "correction of its estimate, an option: docs/estimators.md), `kalman-numpy`, `oracle`, "
      "`onnx` (the in-graph "
      "least squares), `onnx-xgb`, `onnx-paper` (the XGBoost files), `xgb` (native XGBoost, "
      "needs the [train] extra), `rls`, `iv`, `nominal` (always G0)", DEFAULT_ESTIMATOR,
      choices=ESTIMATOR_NAMES),
    K("onnx_path", "string", "your own estimator ONNX file (relative to the scenario file), "
      "checked against the estimator contract when the file is loaded; replaces the shipped "
      "file of an `onnx*` estimator", None, default_doc="the shipped file",
      example="my_estimator.onnx"),
    K("update_period_samples", "integer", "hand a new model to the controllers this often, "
      "samples", 10, low=1, high=100000),
    K("guard", "choice", "`physical`: physics, trust region, recent data, a stable adapted "
      "bank; `nugap`: the earlier guard (real poles and a nu-gap to G0 within max_nugap); both are "
      "in the controller FMU", "physical", choices=GUARDS),
    K("max_nugap", "number", "estimates farther from G0 (nu-gap) are refused", None,
      low=0.0, low_open=True, high=1.0,
      default_doc="none with `physical`; the smallest PI stability margin b(G0, C_i) with "
                  "`nugap`", example=0.3),
    K("noise_std_um", "number", "sensor noise the estimator and the guard assume, um (a real "
      "stage's datasheet figure); the least-squares files (`onnx`, `onnx-xgb`, and `xgb` "
      "natively) compensate it only when it is set, else their own constant, 1 nm", None,
      low=0.0, high=10.0, default_doc="plant.noise_std_um", example=0.001),
    K("dither_um", "number", "amplitude of a random binary dither (+/- this, a new level every "
      "sample) added, with estimation on, to the reference the loop follows, to excite what "
      "the reference alone does not; the figures are still scored against the reference without it; 0 = off, um",
      0.0, low=0.0, high=1.0),
    K("dither_seed", "integer", "seed of the dither sequence", None, low=0,
      default_doc="seed", example=7),
))

PRECOMPENSATOR = schema.Section("precompensator", "The phase pre-compensator Cpre on the "
                                "reference path.", (
    K("enabled", "boolean", "Cpre on", False),
    K("frequency_hz", "number", "design frequency, Hz (below the Nyquist frequency)", None,
      low=0.0, low_open=True, high=100.0,
      default_doc="the sine's frequency, re-derived after overrides", example=2.0),
    K("pole_rad_s", "number", "the pole a of Cpre, rad/s", 1e4, low=0.0, low_open=True,
      high=1e7),
    K("design", "choice", "`sampled`: Cpre T_d = 1 on the sampled loop as it runs; "
      "`continuous`: the study's Cpre(jw0) T(jw0) = 1", "sampled",
      choices=("sampled", "continuous")),
    K("bank", "choice", "`shared`: one Cpre (the fast PI's) for the whole bank; "
      "`per_controller`: each PI its own, following the active one", "shared",
      choices=("shared", "per_controller")),
))

METRICS = schema.Section("metrics", "Windows of the steady-state and redraw-free figures.", (
    K("steady_start_s", "number", "steady-state figures use t >= this, s", 1.0, low=0.0,
      high=MAX_DURATION_S),
    K("redraw_exclusion_s", "number", "\"without redraws\" figures leave out this long after "
      "each plant redraw, s", 0.05, low=0.0, high=MAX_DURATION_S),
))

OUTPUTS = schema.Section("outputs", "What `cosim run` writes beside timeseries.csv and "
                         "metrics.json.", (
    K("plot", "boolean", "write plot.png", True),
))

#: What the loader checks across keys, beyond each key's own range (the reference page lists
#: them; each is refused with a message naming the keys).
CROSS_KEY_RULES = (
    "`sample_time_s` <= `duration_s`, and `duration_s / sample_time_s` at most "
    f"{MAX_STEPS:,} steps (the run's record is held in memory).",
    "`name` is not `cosim-manifest.json` (the list of what cosim writes into a folder).",
    f"The reference stays within the stage's travel, |r| <= {TRAVEL_UM:g} um at every sample "
    "of the run (a ramp's slope and a step's or sine's levels count with the duration).",
    "The sample time represents the reference: a square's `period_s` at least two samples, a "
    "sine's `frequency_hz` and a chirp's `f0_hz`, `f1_hz` at most the Nyquist frequency "
    "`0.5 / sample_time_s` (500 Hz at 1 kHz); the pre-compensator's frequency below it.",
    "`plant.switch_period_s` is 0 (no redraw) or at least `sample_time_s` and 1e-06 s (the "
    "plant's shortest redraw period, which the plant FMU refuses below too).",
    "`plant.v_min_volt` and `plant.v_max_volt` both or neither, the minimum below the maximum; "
    "`plant.fmu_path` only with `plant.kind = \"fmu\"`.",
    "`plant.fmu_input`, `plant.fmu_output` only with `plant.fmu_path`, and then the FMU's real "
    "input and output of those names; its `[plant]` keys of the pzt_stage interface left out "
    "(or at the values that set nothing: `switch_period_s = 0`, `noise_std_um = 0`, ...), the "
    "scales only with them, and no `oracle` estimator (the FMU gives no true model).",
    "`control.horizon_samples` >= `control.slots`.",
    "`estimation.onnx_path` only with an `onnx*` estimator; with `estimation.enabled`, an "
    "estimator built for one sample time needs that `sample_time_s` (the shipped ones: "
    + ", ".join(f"`{name}` {item.sample_time_s:g} s" for name, item in REGISTRY.items()
                if item.sample_time_s is not None)
    + "; the others run at any).",
    "`delay_compensation = true` only with `coupling = \"delayed\"`.",
    "An estimator that reads the true plant (`oracle`) only with the toolchain's plant: not with "
    "`plant.fmu_path`.",
    "`precompensator.enabled` on a reference without a frequency (not a sine) needs "
    "`precompensator.frequency_hz`.",
)

#: Every table of a scenario file by name (``""``: the top level); ``reference`` by kind.
SECTIONS = {"": TOP, "plant": PLANT, "control": CONTROL, "estimation": ESTIMATION,
            "precompensator": PRECOMPENSATOR, "metrics": METRICS, "outputs": OUTPUTS}
ONNX_ESTIMATOR_NAMES = ("onnx", "onnx-xgb", "onnx-paper")


def scenario_sections(doc: dict) -> dict[str, schema.Section]:
    """:data:`SECTIONS` plus the ``[reference]`` of the document's kind (every kind's keys when
    the kind is missing or wrong: that error comes first anyway)."""
    raw = doc.get("reference")
    kind = raw.get("kind") if isinstance(raw, dict) else None
    if isinstance(kind, str) and kind in REFERENCE:
        reference = REFERENCE[kind]
    else:
        names = {k.name: k for s in REFERENCE.values() for k in s.keys}
        reference = schema.Section("reference", "", tuple(names.values()))
    return {**SECTIONS, "reference": reference}


# --------------------------------------------------------------------------------------------
# Sections


def _parse_reference(doc: dict, where: str, base_dir: Path | None) -> signals.Reference:
    if "reference" not in doc:
        raise UserError(f"{where}: missing table [reference] (expected kind = one of "
                        f"{', '.join(REFERENCE)})")
    raw = schema.table(doc, "reference", where)
    kind = _KIND.read(raw, where, "reference")
    values = REFERENCE[kind].read(raw, where)
    del values["kind"]
    if kind == "square":
        if values["first_rise_s"] is None:
            values["first_rise_s"] = values["period_s"] / 2.0
        ref = signals.Square(**values)
        if ref.high_um <= ref.low_um:
            raise UserError(f"{where}: reference.high_um must be above reference.low_um")
    elif kind == "step":
        ref = signals.Step(**values)
    elif kind == "ramp":
        ref = signals.Ramp(**values)
        if ref.final_um is not None and not (ref.final_um - ref.initial_um) * ref.slope_um_per_s > 0:
            expected = ("no final_um: a ramp of slope 0 stays at initial_um"
                        if ref.slope_um_per_s == 0 else
                        f"final_um {'above' if ref.slope_um_per_s > 0 else 'below'} initial_um")
            raise UserError(
                f"{where}: reference.final_um = {ref.final_um:g} is never reached by a ramp "
                f"from initial_um = {ref.initial_um:g} at slope_um_per_s = "
                f"{ref.slope_um_per_s:g} (expected {expected})")
    elif kind == "sine":
        ref = signals.Sine(**values)
    elif kind == "chirp":
        ref = signals.Chirp(**values)
    else:
        path_text = values["path"]
        schema.file_name(path_text, where, "reference.path")
        resolved = _resolve(path_text, base_dir)
        times, values = signals.read_reference_csv(resolved, f"{where}: reference.path")
        ref = signals.CsvTable(path=path_text, resolved=resolved, t_s=times, r_um=values)
    return ref


def _resolve(path_text: str, base_dir: Path | None) -> Path:
    resolved = Path(path_text)
    if not resolved.is_absolute() and base_dir is not None:
        resolved = base_dir / resolved
    return resolved


_AMPLITUDE_KEYS = {
    "square": "low_um/high_um", "step": "initial_um/final_um", "ramp": "slope_um_per_s/final_um",
    "sine": "amplitude_um/offset_um", "chirp": "amplitude_um/offset_um", "csv": "path (r_um)",
}


def _check_switch_period_floor(switch_period_s: float, where: str) -> None:
    """The plant's shortest redraw period (:data:`cosim.plant.lti.MIN_SWITCH_PERIOD_S`), which
    the plant FMU refuses below as well."""
    from cosim.plant.lti import MIN_SWITCH_PERIOD_S

    if 0.0 < switch_period_s < MIN_SWITCH_PERIOD_S:
        raise UserError(f"{where}: plant.switch_period_s = {switch_period_s:g} s is below "
                        f"{MIN_SWITCH_PERIOD_S:g} s, the plant's shortest redraw period "
                        "(expected 0, no redraw, or a period >= it)")


def _check_sampling(ref: signals.Reference, sample_time_s: float, where: str) -> None:
    """Refuse a periodic reference the sample time cannot represent (below two samples a
    period, the sampled reference is constant or aliased)."""
    nyquist_hz = 0.5 / sample_time_s
    if ref.kind == "square" and ref.period_s < 2.0 * sample_time_s:
        raise UserError(f"{where}: reference.period_s = {ref.period_s:g}: expected at least two "
                        f"samples a period (>= 2 x sample_time_s = {2.0 * sample_time_s:g} s)")
    for key in {"sine": ("frequency_hz",), "chirp": ("f0_hz", "f1_hz")}.get(ref.kind, ()):
        value = getattr(ref, key)
        if value > nyquist_hz:
            raise UserError(f"{where}: reference.{key} = {value:g}: expected at most the "
                            f"Nyquist frequency, half the sample rate ({nyquist_hz:g} Hz)")


def _check_travel(ref: signals.Reference, duration_s: float, sample_time_s: float,
                  where: str) -> None:
    count = _steps_of(duration_s, sample_time_s) + 1  # the samples, and the end of the run
    t_s = np.arange(count) * sample_time_s
    r_um = ref.samples(t_s)
    worst = int(np.argmax(np.abs(r_um)))
    if abs(r_um[worst]) > TRAVEL_UM:
        raise UserError(
            f"{where}: reference.{_AMPLITUDE_KEYS[ref.kind]}: the reference reaches "
            f"{r_um[worst]:g} um at t = {t_s[worst]:g} s, beyond the stage's travel "
            f"(expected |r| <= {TRAVEL_UM:g} um over the run)"
        )


def _parse_plant(doc: dict, where: str, base_dir: Path | None = None) -> PlantSpec:
    values = PLANT.read(schema.table(doc, "plant", where), where)
    if values["fmu_parameters"] is not None:
        values["fmu_parameters"] = tuple(values["fmu_parameters"].items())
    spec = PlantSpec(**values)
    if (spec.v_min_volt is None) != (spec.v_max_volt is None):
        raise UserError(f"{where}: plant.v_min_volt and plant.v_max_volt: give both or neither")
    if spec.v_min_volt is not None and spec.v_min_volt >= spec.v_max_volt:
        raise UserError(f"{where}: plant.v_min_volt must be below plant.v_max_volt")
    if spec.kind == "lti" and spec.fmu_path is not None:
        raise UserError(f"{where}: plant.fmu_path is only allowed with plant.kind = \"fmu\"")
    if plain_fmu_plant(spec):
        spec = _plain_fmu_spec(spec, schema.table(doc, "plant", where), where)
    else:
        for name in _PLAIN_FMU_KEYS[2:]:
            if getattr(spec, name) is not None:
                raise UserError(f"{where}: plant.{name} is only allowed with plant.fmu_input or "
                                "plant.fmu_output (a plant FMU of its own interface)")
    if spec.fmu_path is not None:
        _check_plant_fmu(spec, where, base_dir)
    return spec


_PLAIN_FMU_KEYS = ("fmu_input", "fmu_output", "fmu_input_scale", "fmu_output_scale",
                   "fmu_parameters")
#: The [plant] keys that set pzt_stage parameters, with the value that sets nothing: what a
#: plant FMU of its own interface (``plant.fmu_input`` / ``fmu_output``) is run with.
_PZT_STAGE_ONLY = (("active_index", 4), ("switch_period_s", 0.0), ("switch_seed", None),
                   ("redraw_state", "physical"), ("noise_std_um", 0.0), ("noise_seed", None),
                   ("hysteresis_alpha", 0.0), ("hysteresis_beta", 0.0), ("hysteresis_gamma", 0.0),
                   ("gain_drift_per_s", 0.0), ("b1_scale", 1.0), ("b0_scale", 1.0),
                   ("a1_scale", 1.0), ("a0_scale", 1.0))


_DEFAULT_REDRAW_NOTE = ("; 0.5 s is the toolchain plant's default redraw, written out when "
                        "a scenario of it is overridden: give plant.switch_period_s = 0 with "
                        "the override")


def plain_fmu_plant(spec: PlantSpec) -> bool:
    """Whether ``[plant]`` asks for an FMU of its own interface: ``fmu_input`` or
    ``fmu_output`` given (what that requires is checked by :func:`_parse_plant`)."""
    return spec.fmu_input is not None or spec.fmu_output is not None


def _plain_fmu_spec(spec: PlantSpec, table: dict, where: str) -> PlantSpec:
    """``spec`` of a plain plant FMU: its pzt_stage keys checked to set nothing (the redraw
    period, 0.5 s by default, is 0 unless given), the mapping's defaults filled in."""
    if spec.fmu_path is None:
        given = "fmu_input" if spec.fmu_input is not None else "fmu_output"
        raise UserError(f"{where}: plant.{given} names a variable of plant.fmu_path, which is "
                        "not given (expected plant.fmu_path = \"your.fmu\")")
    if "switch_period_s" not in table:
        spec = replace(spec, switch_period_s=0.0)
    setting = [(name, neutral) for name, neutral in _PZT_STAGE_ONLY
               if getattr(spec, name) != neutral]
    if setting:
        listed = "; ".join(
            f"plant.{name} = {schema.toml_value(getattr(spec, name))} (expected it left out"
            + ("" if neutral is None else f", or {schema.toml_value(neutral)}")
            + (_DEFAULT_REDRAW_NOTE if name == "switch_period_s" else "") + ")"
            for name, neutral in setting)
        raise UserError(f"{where}: a plant FMU run through plant.fmu_input / fmu_output keeps "
                        f"its own parameters, and {len(setting)} key(s) set those of the "
                        f"pzt_stage interface: {listed}")
    for key in ("fmu_input", "fmu_output"):
        if getattr(spec, key) == "":
            raise UserError(f"{where}: plant.{key} = \"\": expected the name of one of the FMU's "
                            "variables")
    return replace(spec, fmu_input="v" if spec.fmu_input is None else spec.fmu_input,
                   fmu_output="y" if spec.fmu_output is None else spec.fmu_output)


def fmu_binding(spec: PlantSpec):
    """The :class:`cosim.fmu.plant.FmuBinding` of a plain plant FMU's ``[plant]``, else None
    (the pzt_stage interface)."""
    if not plain_fmu_plant(spec):
        return None
    from cosim.fmu.plant import FmuBinding

    def scale(value):
        return 1.0 if value is None else float(value)

    return FmuBinding(spec.fmu_input, spec.fmu_output, scale(spec.fmu_input_scale),
                      scale(spec.fmu_output_scale),
                      spec.fmu_parameters or ())


_PLAIN_FMU_HINT = (" (a plant FMU of another interface runs as a plain plant: name its input "
                   "and output with plant.fmu_input and plant.fmu_output)")


def _listed(names: list[str], most: int = 20) -> str:
    """``a, b, c`` (``none`` when empty), the first ``most`` of a long list and its count."""
    if not names:
        return "none"
    shown = ", ".join(names[:most])
    return shown if len(names) <= most else f"{shown}, ... ({len(names)} in all)"


def _real_variables_hint(fmu: Path) -> str:
    """`` (its real inputs: u; real outputs: x, x_um)`` of an FMU the gate otherwise accepts
    (what to name in plant.fmu_input / fmu_output), or "" when it is refused as a whole."""
    from cosim.fmu.gate import inspect_plant_fmu

    try:
        info = inspect_plant_fmu(fmu, allow_fmi3=True, required_inputs=(), required_outputs=())
    except UserError:
        return ""

    def named(causality):
        return _listed([n for n, (c, kind) in info.variables.items()
                        if c == causality and _PARAMETER_TYPES.get(kind) is float])
    return f" (its real inputs: {named('input')}; real outputs: {named('output')})"


#: The units a plain plant FMU's variables may declare, by SI base-unit exponents (kg, m, s, A,
#: K, mol, cd, rad): the loop's own unit of each, in SI; and the names understood without a
#: definition in the model description.
_LENGTH = (0, 1, 0, 0, 0, 0, 0, 0)
_VOLTAGE = (1, 2, -3, -1, 0, 0, 0, 0)
_LOOP_UNITS = {"output": ("y in um", _LENGTH, 1e-6), "input": ("the command in V", _VOLTAGE, 1.0)}
_UNIT_NAMES = {**{name: (_LENGTH, factor) for name, factor in
                  (("m", 1.0), ("cm", 1e-2), ("mm", 1e-3), ("um", 1e-6), ("µm", 1e-6),
                   ("nm", 1e-9))},
               **{name: (_VOLTAGE, factor) for name, factor in
                  (("V", 1.0), ("mV", 1e-3), ("kV", 1e3))}}


def _check_declared_units(spec: PlantSpec, info, where: str) -> None:
    """Refuse a plain plant FMU's input or output declared in another unit of the same
    quantity than the loop's (V, um: a stage's output in metres, say) when its scale is not
    given; the message names the scale it takes.  A given scale is the user's word; a unit of
    another quantity, or none, is not checked."""
    for role, variable, scale in (("output", spec.fmu_output, spec.fmu_output_scale),
                                  ("input", spec.fmu_input, spec.fmu_input_scale)):
        declared = info.units.get(variable)
        if scale is not None or declared is None:
            continue
        unit, exponents, factor = declared
        if exponents is None:
            exponents, factor = _UNIT_NAMES.get(unit, (None, 1.0))
        loop_text, loop_exponents, loop_factor = _LOOP_UNITS[role]
        if exponents != loop_exponents:
            continue
        needed = factor / loop_factor if role == "output" else loop_factor / factor
        if not math.isclose(needed, 1.0, rel_tol=1e-9):
            per = f"um per {unit}" if role == "output" else f"{unit} per V"
            raise UserError(
                f"{where}: plant.fmu_{role} = {variable!r}: the FMU declares it in {unit!r}, "
                f"and the loop works with {loop_text} (expected plant.fmu_{role}_scale = "
                f"{needed:g}, {per})")


#: The FMU types a plain plant FMU's parameter may have, by the Python type its value must be.
_PARAMETER_TYPES = {"Real": float, "Float64": float, "Integer": int, "Int32": int,
                    "Boolean": bool}


def _check_fmu_parameters(spec: PlantSpec, info, where: str) -> None:
    """Refuse a ``plant.fmu_parameters`` entry that is not a settable parameter of the FMU of a
    supported type, or whose value is not of that type (every problem in one message)."""
    problems = []
    parameters = sorted(n for n, (c, kind) in info.variables.items()
                        if c == "parameter" and kind in _PARAMETER_TYPES)
    for name, value in spec.fmu_parameters or ():
        causality, kind = info.variables.get(name, (None, None))
        if causality is None:
            problems.append(f"{name!r} is not a variable of the FMU")
        elif causality != "parameter" or kind not in _PARAMETER_TYPES:
            problems.append(f"{name!r} is {causality} {kind}, not a Real, Integer or Boolean "
                            "parameter")
        elif _PARAMETER_TYPES[kind] is bool and not isinstance(value, bool):
            problems.append(f"{name!r} is Boolean: expected true or false, got {value!r}")
        elif _PARAMETER_TYPES[kind] is int and (isinstance(value, bool) or not isinstance(
                value, int) or not -2**31 <= value < 2**31):
            problems.append(f"{name!r} is {kind}: expected a 32-bit integer, got "
                            f"{schema.shown_number(value)}")
        elif _PARAMETER_TYPES[kind] is float and not schema.is_finite_number(value):
            problems.append(f"{name!r} is {kind}: expected a finite number, got "
                            f"{schema.shown_number(value)}")
    if problems:
        raise UserError(f"{where}: plant.fmu_parameters: " + "; ".join(problems)
                        + f" (the FMU's parameters: {_listed(parameters)})")


def _check_plant_fmu(spec: PlantSpec, where: str, base_dir: Path | None) -> None:
    """Refuse a missing or unusable ``plant.fmu_path`` when the scenario is loaded.

    The FMU archive is inspected (not extracted, no code loaded) by the foreign-FMU gate, so a
    batch of scenarios is refused before the first one runs: the pzt_stage interface, or the
    input and output a plain plant FMU's ``fmu_input`` / ``fmu_output`` name.
    """
    from cosim.fmu.gate import inspect_plant_fmu

    fmu_path = spec.fmu_path
    schema.file_name(fmu_path, where, "plant.fmu_path")
    resolved = _resolve(fmu_path, base_dir)
    plain = plain_fmu_plant(spec)
    variables = {"required_inputs": (spec.fmu_input,), "required_outputs": (spec.fmu_output,)} \
        if plain else {"required_outputs": ("y", "y_true")}
    try:
        info = inspect_plant_fmu(resolved, allow_fmi3=True, **variables)
    except UserError as exc:
        hint = _real_variables_hint(resolved) if plain else _PLAIN_FMU_HINT
        raise UserError(f"{where}: plant.fmu_path = {fmu_path!r}: {exc}{hint}") from None
    if plain:
        _check_declared_units(spec, info, where)
        _check_fmu_parameters(spec, info, where)
        return
    from cosim.fmu.plant import interface_problem
    from cosim.plant.data import load_plant_set

    if spec.plants_file is None:
        n_plants = len(load_plant_set().identified)
    else:
        from cosim.loop.own_design import load_scenario_plants

        n_plants = len(load_scenario_plants(spec.plants_file, base_dir, where).identified)
    problem = interface_problem(info.variables, n_plants)
    if problem is not None:
        raise UserError(f"{where}: plant.fmu_path = {fmu_path!r}: {resolved} {problem}"
                        f"{_PLAIN_FMU_HINT}")


def _parse_control(doc: dict, where: str) -> ControlSpec:
    spec = ControlSpec(**CONTROL.read(schema.table(doc, "control", where), where))
    if spec.horizon_samples < spec.slots:
        raise UserError(
            f"{where}: control.horizon_samples = {spec.horizon_samples} is below control.slots "
            f"= {spec.slots} (expected HP >= SP: every slot needs at least one sample)"
        )
    return spec


def _parse_estimation(doc: dict, where: str, base_dir: Path | None,
                      sample_time_s: float) -> EstimationSpec:
    spec = EstimationSpec(**ESTIMATION.read(schema.table(doc, "estimation", where), where))
    schema.file_name(spec.onnx_path, where, "estimation.onnx_path")
    if spec.onnx_path is not None and spec.estimator not in ONNX_ESTIMATOR_NAMES:
        raise UserError(f"{where}: estimation.onnx_path is only allowed with estimation.estimator "
                        f"= one of {', '.join(ONNX_ESTIMATOR_NAMES)} (got {spec.estimator!r})")
    if spec.onnx_path is not None or (spec.enabled and spec.estimator in ONNX_ESTIMATOR_NAMES):
        _check_estimator_file(spec, where, base_dir, sample_time_s)
    elif spec.enabled:
        built_for = REGISTRY[spec.estimator].sample_time_s
        if built_for is not None and not math.isclose(built_for, sample_time_s, rel_tol=1e-9):
            raise UserError(
                f"{where}: sample_time_s = {sample_time_s:g} s, but estimation.estimator = "
                f"{spec.estimator!r} was built for {built_for:g} s (expected sample_time_s = "
                f"{built_for:g}, an estimator for any sample time, or estimation.enabled = "
                "false)")
    return spec


def estimator_file(spec: EstimationSpec, base_dir: Path | None) -> Path:
    """The ONNX file of an ``onnx*`` estimator: ``onnx_path`` (resolved), else the shipped one."""
    from cosim.estimators import runtime

    if spec.onnx_path is not None:
        return _resolve(spec.onnx_path, base_dir)
    return {"onnx": runtime.DEFAULT_ONNX, "onnx-xgb": runtime.XGB_ONNX,
            "onnx-paper": runtime.PAPER_ONNX}[spec.estimator]


def _check_estimator_file(spec: EstimationSpec, where: str, base_dir: Path | None,
                          sample_time_s: float) -> None:
    """The estimator file keeps its contract and was built for the scenario's sample time."""
    from cosim.estimators.runtime import estimator_file_facts

    path = estimator_file(spec, base_dir)
    key = "estimation.onnx_path" if spec.onnx_path is not None else "estimation.estimator"
    value = spec.onnx_path if spec.onnx_path is not None else spec.estimator
    try:
        window_length, file_sample_time_s = estimator_file_facts(path)
    except UserError as exc:
        raise UserError(f"{where}: {key} = {value!r}: {exc}") from None
    if spec.enabled and not math.isclose(file_sample_time_s, sample_time_s, rel_tol=1e-9):
        raise UserError(
            f"{where}: sample_time_s = {sample_time_s:g} s, but the estimator ({key} = "
            f"{value!r}, {path.name}) was built for {file_sample_time_s:g} s: its windows of "
            f"{window_length} samples would be read at the wrong rate and every estimate "
            "refused (expected sample_time_s equal to the estimator's, another estimator, or "
            "estimation.enabled = false)")


def _parse_precompensator(doc: dict, where: str, ref: signals.Reference) -> PrecompensatorSpec:
    spec = PrecompensatorSpec(**PRECOMPENSATOR.read(schema.table(doc, "precompensator", where),
                                                    where))
    # The derived default stays None (not frozen here): Scenario.precompensator_frequency_hz
    # derives it from the reference, so an override of the reference frequency moves it.
    if spec.enabled and spec.frequency_hz is None and signals.reference_frequency_hz(ref) is None:
        raise UserError(
            f"{where}: precompensator.frequency_hz: missing; needed for a {ref.kind} "
            "reference (the design frequency defaults to a sine's frequency only)"
        )
    return spec


def _check_precompensator_nyquist(spec: PrecompensatorSpec, ref: signals.Reference,
                                  sample_time_s: float, where: str) -> None:
    frequency_hz = spec.frequency_hz if spec.frequency_hz is not None else \
        signals.reference_frequency_hz(ref)
    if spec.enabled and frequency_hz is not None and not frequency_hz < 0.5 / sample_time_s:
        key = "frequency_hz" if spec.frequency_hz is not None else "(the sine's frequency)"
        raise UserError(f"{where}: precompensator.{key} = {frequency_hz:g} Hz: expected below "
                        f"the Nyquist frequency 1/(2 sample_time_s) = {0.5 / sample_time_s:g} Hz")


def _parse_metrics(doc: dict, where: str) -> MetricsSpec:
    return MetricsSpec(**METRICS.read(schema.table(doc, "metrics", where), where))


def _check_true_model_given(plant: PlantSpec, estimator: str, where: str) -> None:
    """Refuse an estimator that reads the true plant's model (the oracle) on a plant that does
    not give it: the in-process plant and the toolchain's plant FMU do (``true_model()``); a
    plant FMU of ``plant.fmu_path`` runs in a watched process of its own that answers its steps
    only (the run would stop at its start), and one of its own interface has no known model."""
    if plain_fmu_plant(plant):
        raise UserError(f"{where}: estimation.estimator = {estimator!r} reads the true "
                        "plant's model, which a plant FMU run through plant.fmu_input / "
                        "fmu_output does not give (expected another estimator, e.g. \"kalman\")")
    if plant.fmu_path is not None:
        raise UserError(f"{where}: estimation.estimator = {estimator!r} reads the true "
                        "plant's model, which a plant FMU of plant.fmu_path does not give (it "
                        "runs in a process of its own, which answers its steps only; expected "
                        "another estimator, e.g. \"kalman\", or the toolchain's plant: no "
                        "plant.fmu_path)")


def parse_scenario(doc: dict, where: str, base_dir: Path | None = None,
                   default_name: str | None = None) -> Scenario:
    """Validate a scenario document and return the :class:`Scenario`.

    Parameters
    ----------
    doc : dict
        The parsed TOML (or the output of :func:`scenario_to_dict`).
    where : str
        Names the source in messages (usually the file path).
    base_dir : Path, optional
        Folder that relative paths (a CSV reference, ``fmu_path``, ``onnx_path``, ``plants_file``,
        ``design_file``) are resolved
        against.
    default_name : str, optional
        Name when the document has no ``name`` (the file stem).

    Raises
    ------
    UserError
        Naming ``where``, the key and what is allowed; every unknown key of the document at
        once.
    """
    if not isinstance(doc, dict):
        raise UserError(f"{where}: expected a table of scenario keys")
    schema.refuse_unknown_keys(doc, scenario_sections(doc), where)
    top = {k.name: doc[k.name] for k in TOP.keys if k.name in doc}
    from_stem = "name" not in top and default_name is not None
    if from_stem:
        top["name"] = default_name
    name_key = TOP.key("name")
    if "name" not in top:
        raise schema.missing(where, "name", name_key.expected())
    name = name_key.check(top["name"], where)
    if not _NAME_PATTERN.fullmatch(name):
        given = (f"the file gives no name, and its stem {name!r}, the default, is not one"
                 if from_stem else f"name = {name!r}")
        hint = " (set name = \"...\" in the file)" if from_stem else ""
        raise UserError(
            f"{where}: {given}: expected letters, digits, '_', '-' or '.' (a folder "
            f"name, not starting with '.' or '-', at most 100 characters){hint}"
        )
    from cosim.files import MANIFEST_NAME

    if name == MANIFEST_NAME:
        raise UserError(f"{where}: name = {name!r}: reserved for the list of what cosim writes "
                        "into a folder (expected another name)")
    duration_s = TOP.key("duration_s").read(top, where)
    sample_time_s = TOP.key("sample_time_s").read(top, where)
    if sample_time_s > duration_s:
        raise UserError(f"{where}: sample_time_s = {sample_time_s:g} is longer than duration_s "
                        f"= {duration_s:g} (expected T <= duration)")
    if duration_s / sample_time_s > MAX_STEPS:
        raise UserError(f"{where}: duration_s / sample_time_s = {duration_s / sample_time_s:.4g} "
                        f"steps; expected at most {MAX_STEPS} (the run's record is held in "
                        "memory)")
    seed = TOP.key("seed").read(top, where)
    reference = _parse_reference(doc, where, base_dir)
    _check_sampling(reference, sample_time_s, where)
    _check_travel(reference, duration_s, sample_time_s, where)
    outputs = OUTPUTS.read(schema.table(doc, "outputs", where), where)
    coupling = TOP.key("coupling").read(top, where)
    delay_compensation = TOP.key("delay_compensation").read(top, where)
    precompensator = _parse_precompensator(doc, where, reference)
    if delay_compensation and coupling != "delayed":
        raise UserError(f"{where}: delay_compensation = true with coupling = {coupling!r}: the "
                        "compensation removes the delay of coupling = \"delayed\" (expected "
                        "that coupling, or delay_compensation = false)")
    _check_precompensator_nyquist(precompensator, reference, sample_time_s, where)
    plant = _parse_plant(doc, where, base_dir)
    if 0.0 < plant.switch_period_s < sample_time_s:
        raise UserError(f"{where}: plant.switch_period_s = {plant.switch_period_s:g} s is below "
                        f"sample_time_s = {sample_time_s:g} s (expected 0, no redraw, or a period "
                        ">= sample_time_s: the loop sees the plant once a sample)")
    _check_switch_period_floor(plant.switch_period_s, where)
    estimation = _parse_estimation(doc, where, base_dir, sample_time_s)
    control = _parse_control(doc, where)
    from cosim.loop.own_design import check_own_design

    check_own_design(plant, control, estimation, where, base_dir, sample_time_s,
                     delayed=coupling == "delayed" and not delay_compensation,
                     compensated=coupling == "delayed" and delay_compensation)
    if estimation.enabled and REGISTRY[estimation.estimator].needs_plant:
        _check_true_model_given(plant, estimation.estimator, where)
    return Scenario(
        name=name,
        description=TOP.key("description").read(top, where),
        duration_s=duration_s,
        sample_time_s=sample_time_s,
        seed=seed,
        coupling=coupling,
        delay_compensation=delay_compensation,
        divergence_limit_um=TOP.key("divergence_limit_um").read(top, where),
        reference=reference,
        plant=plant,
        control=control,
        estimation=estimation,
        precompensator=precompensator,
        metrics=_parse_metrics(doc, where),
        outputs=OutputSpec(**outputs),
        source=where,
        base_dir=base_dir,
    )


def load_scenario(path: Path | str) -> Scenario:
    """Read and validate a scenario TOML file (the one loader of scenario files).

    ``path`` is resolved as ``cosim run`` resolves its argument
    (:func:`cosim.paths.resolve_shipped`): a path that exists wins; else the same relative path
    among the shipped data (``"scenarios/square_cs.toml"`` from any folder, and from an
    installed package), else a shipped scenario by name (``"square_cs"``).  When nothing
    matches, the :class:`~cosim.errors.UserError` lists the shipped names.
    """
    from cosim.files import read_toml
    from cosim.paths import SCENARIOS_DIR, resolve_shipped_argument

    path = resolve_shipped_argument(path, SCENARIOS_DIR, "scenario", "load_scenario")
    doc = read_toml(path, "scenario file")
    if not doc:
        raise UserError(f"{path}: empty scenario (expected at least duration_s and [reference])")
    _refuse_other_kind_of_file(doc, path)
    return parse_scenario(doc, str(path), base_dir=path.parent, default_name=path.stem)


def _refuse_other_kind_of_file(doc: dict, path: Path) -> None:
    """A sweep file or a drift suite file given where a scenario is expected: say which it is
    and what runs it (the schema would list its keys as unknown ones)."""
    if "base" not in doc or "duration_s" in doc:
        return
    if "references" in doc or "plants" in doc:
        raise UserError(f"{path}: a drift suite file (it has 'base', 'plants', 'references'), not "
                        f"a scenario (run it with: cosim report --suite drift --suite-file {path})")
    raise UserError(f"{path}: a sweep file (it has 'base'), not a scenario (run it with: cosim "
                    f"sweep {path})")


def _section_dict(spec) -> dict:
    return {f.name: getattr(spec, f.name) for f in fields(spec)
            if getattr(spec, f.name) is not None}


def _plant_dict(spec: PlantSpec) -> dict:
    """``[plant]`` as the file writes it: ``fmu_parameters`` a table again."""
    doc = _section_dict(spec)
    if spec.fmu_parameters is not None:
        doc["fmu_parameters"] = dict(spec.fmu_parameters)
    return doc


def _reference_dict(ref: signals.Reference) -> dict:
    out: dict[str, Any] = {"kind": ref.kind}
    if isinstance(ref, signals.CsvTable):
        out["path"] = ref.path
        return out
    for f in fields(ref):
        value = getattr(ref, f.name)
        if value is not None:
            out[f.name] = value
    return out


def scenario_to_dict(scenario: Scenario) -> dict:
    """The canonical document of a scenario: every key explicit, defaults resolved, but for
    the keys below.

    Round-trips: ``parse_scenario(scenario_to_dict(s), where, s.base_dir) == s`` (up to
    ``source``).  Keys whose value is "none" (no saturation, ...) are left out, and so, on
    purpose, are two keys at their defaults: ``control.predictor = "level"`` and
    ``delay_compensation = false`` are written only when set otherwise, so that the documents of
    scenarios older than those keys (metrics.json's ``scenario``, a sweep's case hashes) stay
    byte-identical.
    """
    doc: dict[str, Any] = {
        "name": scenario.name,
        "description": scenario.description,
        "duration_s": scenario.duration_s,
        "sample_time_s": scenario.sample_time_s,
        "seed": scenario.seed,
        "coupling": scenario.coupling,
        "divergence_limit_um": scenario.divergence_limit_um,
        "reference": _reference_dict(scenario.reference),
        "plant": _plant_dict(scenario.plant),
        "control": _control_dict(scenario.control),
        "estimation": _section_dict(scenario.estimation),
        "precompensator": _section_dict(scenario.precompensator),
        "metrics": _section_dict(scenario.metrics),
        "outputs": _section_dict(scenario.outputs),
    }
    if scenario.delay_compensation:  # written only when on: older outputs stay byte-identical
        doc["delay_compensation"] = True
    return doc


def _control_dict(control: ControlSpec) -> dict:
    """``[control]`` as written: ``predictor`` only when not the default level form, so that
    older outputs (metrics.json's scenario, sweep case hashes) stay byte-identical."""
    doc = _section_dict(control)
    if doc["predictor"] == "level":
        del doc["predictor"]
    return doc


#: The keys whose value is a file path (relative paths: see :func:`with_overrides`).
PATH_KEYS = (("reference", "path"), ("plant", "fmu_path"), ("estimation", "onnx_path"),
             ("plant", "plants_file"), ("control", "design_file"))


def with_overrides(scenario: Scenario, overrides: dict[str, Any],
                   base_dir: Path | str | None = None) -> Scenario:
    """A copy of ``scenario`` with overrides applied and validated.

    ``with_overrides(s, {"plant.noise_std_um": 2e-3, "duration_s": 1.0})``.  A key names a
    top-level key or ``section.key``; a section may also be given a table, which is merged into
    it key by key (``{"plant": {"noise_std_um": 2e-3}}`` is ``{"plant.noise_std_um": 2e-3}``:
    the section's other keys stay), as a sweep file's nested tables mean its dotted keys.  A key
    whose value is itself a table (``plant.fmu_parameters``) is set whole.  A ``[reference]``
    override that changes ``kind`` starts from that kind's defaults (the old kind's keys do not
    apply to it).  A value of ``None`` removes the key, which is back to its default
    (``{"plant.v_min_volt": None, "plant.v_max_volt": None}``: no saturation).  Numbers of
    other types (NumPy's ``int64``, ``float32``, ``bool_``) are taken as the Python ``int``,
    ``float`` or ``bool`` they stand for.

    A relative file path given in ``overrides`` (``reference.path``, ``plant.fmu_path``,
    ``estimation.onnx_path``, ``plant.plants_file``, ``control.design_file``: :data:`PATH_KEYS`)
    is relative to ``base_dir``: by default the current folder, as a
    path typed in a script is, not the scenario's folder (which is a shipped scenario's inside the
    package); it is written into the scenario as an absolute path.  A sweep passes the base
    scenario's folder (docs/sweeps.md).  The scenario's own paths keep its folder.

    The result goes through :func:`parse_scenario`, so an unknown key or a bad value is refused
    like in a file.
    """
    from cosim.errors import require_type

    require_type(scenario, Scenario, "with_overrides", "scenario",
                 "a Scenario (from load_scenario or parse_scenario)")
    require_type(overrides, dict, "with_overrides", "overrides",
                 "a dict of dotted keys to values ({\"duration_s\": 1.0})")
    require_type(base_dir, (str, os.PathLike, type(None)), "with_overrides", "base_dir",
                 "the folder of the overrides' relative paths (str or pathlib.Path) or None")
    doc = scenario_to_dict(scenario)
    grouped = _grouped_overrides(overrides, doc, scenario.source)
    _absolute_override_paths(grouped, scenario.base_dir, base_dir)
    for name, value in grouped.pop("", {}).items():
        _set_or_remove(doc, name, value)
    for section, values in grouped.items():
        table = dict(doc[section])
        if section == "reference" and values.get("kind", table.get("kind")) != table.get("kind"):
            table = {}
        for key, value in values.items():
            _set_or_remove(table, key, value)
        doc[section] = table
    where = f"{scenario.source} (overrides {', '.join(map(str, overrides))})"
    return replace(parse_scenario(doc, where, base_dir=scenario.base_dir),
                   source=scenario.source)


def _grouped_overrides(overrides: dict, doc: dict, source: str) -> dict[str, dict]:
    """``{"": top-level values, section: {key: value}}`` of the overrides, in their order (a
    table given to a section spread into its keys)."""
    grouped: dict[str, dict] = {"": {}}
    for dotted, value in overrides.items():
        if not isinstance(dotted, str):
            raise UserError(f"{source}: override {dotted!r}: expected a key 'key' or "
                            f"'section.key' (a str), got {type(dotted).__name__}")
        parts = dotted.split(".")
        if len(parts) > 2 or not all(parts):
            raise UserError(f"{source}: override {dotted!r}: expected 'key' or 'section.key'")
        if len(parts) == 1 and isinstance(value, dict) and isinstance(doc.get(dotted), dict):
            grouped.setdefault(dotted, {}).update(value)
        elif len(parts) == 1:
            grouped[""][dotted] = value
        elif not isinstance(doc.get(parts[0]), dict):
            raise UserError(f"{source}: override {dotted!r}: no section [{parts[0]}]")
        else:
            grouped.setdefault(parts[0], {})[parts[1]] = value
    return grouped


def _absolute_override_paths(grouped: dict[str, dict], scenario_dir: Path | None,
                             base_dir: Path | str | None) -> None:
    """Rewrite, in place, each relative path of :data:`PATH_KEYS` given in the overrides as an
    absolute path under ``base_dir`` (the current folder when None), unless that is the folder
    the scenario's own paths resolve against (they are kept as written, as a sweep's are)."""
    target = (Path.cwd() if base_dir is None else Path(base_dir)).absolute()
    own = (Path.cwd() if scenario_dir is None else Path(scenario_dir)).absolute()
    if target == own:
        return
    for section, key in PATH_KEYS:
        text = grouped.get(section, {}).get(key)
        if isinstance(text, str) and text and not Path(text).is_absolute():
            grouped[section][key] = str(target / text)


def _set_or_remove(table: dict, key: str, value: Any) -> None:
    """``table[key] = value``; ``None`` removes the key (back to its default)."""
    if value is None:
        table.pop(key, None)
    else:
        table[key] = value
