"""Case expansion: random draws, grid points and configurations resolved into scenarios."""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cosim.errors import UserError
from cosim.schema import is_finite_number, shown_number
from cosim.sweep.spec import PLANT_KIND_KEY, RandomDraw, SweepSpec

__all__ = [
    "Case", "CasePlan", "REFERENCED_FILE_KEYS", "draw_values", "get_dotted", "plan_cases",
    "referenced_file_digests", "resolve_cases", "scenario_hash",
]




@dataclass(frozen=True)
class CasePlan:
    """One case before it meets its base scenario: what to override, and where it came from."""

    index: int
    base_index: int
    configuration: str
    grid_values: dict
    draw_index: int | None
    draw_values: dict


def draw_values(draws: Sequence[RandomDraw], seed: int, count: int) -> list[dict]:
    """The ``count`` random draws, each a dict key -> value (a factor for relative draws).

    Each key has its own generator ``numpy.random.default_rng([seed, crc32(key)])``.
    Relative draws return the factor ``1 + draw``.
    """
    columns = {}
    for draw in draws:
        rng = np.random.default_rng([seed, zlib.crc32(draw.key.encode("utf-8"))])
        a, b = draw.parameters[0], draw.parameters[-1]
        if draw.distribution in ("uniform", "relative_uniform"):
            values = [float(x) for x in rng.uniform(a, b, size=count)]
        elif draw.distribution in ("normal", "relative_normal"):
            values = [float(x) for x in rng.normal(a, b, size=count)]
        elif draw.distribution == "integers":
            values = [int(x) for x in rng.integers(a, b, size=count, endpoint=True)]
        else:  # choice
            picks = rng.integers(0, len(draw.parameters), size=count)
            values = [copy.deepcopy(draw.parameters[int(i)]) for i in picks]
        if draw.relative:
            values = [1.0 + v for v in values]
        columns[draw.key] = values
    return [{key: columns[key][j] for key in columns} for j in range(count)]


def plan_cases(spec: SweepSpec) -> list[CasePlan]:
    """All cases in case-index order: base x configuration x grid point x draw."""
    configurations = list(spec.configurations) or ["base"]
    grid_keys = list(spec.grid)
    grid_points = [dict(zip(grid_keys, combo))
                   for combo in itertools.product(*(spec.grid[k] for k in grid_keys))]
    draws = draw_values(spec.random, spec.seed, spec.count) if spec.random else [None]
    plans = []
    for base_index in range(len(spec.bases)):
        for configuration in configurations:
            for point in grid_points:
                for j, draw in enumerate(draws):
                    plans.append(CasePlan(len(plans), base_index, configuration, point,
                                          None if draw is None else j, draw or {}))
    return plans


def get_dotted(doc: dict, key: str):
    """``doc["a"]["b"]`` for ``key = "a.b"``; ``KeyError`` when absent."""
    value = doc
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise KeyError(key)
        value = value[part]
    return value


def scenario_hash(scenario_doc: dict, file_digests: dict | None = None) -> str:
    """SHA-256 (hex, first 16 digits) of the canonical JSON of a resolved scenario's dict, and,
    when given, of the contents of the files it names (:func:`referenced_file_digests`)."""
    keyed = scenario_doc if not file_digests else {"scenario": scenario_doc,
                                                   "files": file_digests}
    text = json.dumps(keyed, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:16]


REFERENCED_FILE_KEYS = (("reference", "path"), ("plant", "fmu_path"), ("estimation", "onnx_path"),
                        ("plant", "plants_file"), ("control", "design_file"))
"""Where a scenario names a file whose contents shape the run: a CSV reference, a plant FMU,
an estimator ONNX file."""


SHIPPED_REPORTS = ("estimator_training.json", "estimator_training.png", "kalman_xgb_training.json")
"""The files of the shipped ``models/`` folder that are training reports: read by no run."""
MODEL_SUFFIXES = (".onnx", ".json", ".toml")
"""What the shipped files a run reads end in (a hidden temporary file of a concurrent
``--update-shipped``, an editor's backup are not among them)."""


def shipped_models_digest() -> str:
    """SHA-256 of the shipped ``models/`` folder's files a run may read (the plant data, the
    design, every estimator file), names and contents: a case is run again, not resumed, once
    ``cosim train --update-shipped`` or an upgrade has changed them."""
    from cosim.paths import MODELS_DIR

    digest = hashlib.sha256()
    for path in sorted(MODELS_DIR.iterdir()):
        if (path.is_file() and path.suffix in MODEL_SUFFIXES and not path.name.startswith(".")
                and path.name not in SHIPPED_REPORTS):
            digest.update(path.name.encode() + b"\0" + hashlib.sha256(path.read_bytes()).digest())
    return digest.hexdigest()


def referenced_file_digests(scenario_doc: dict, base_dir, cache: dict | None = None) -> dict:
    """``{"section.key": SHA-256 of the file}`` for every file the scenario names (relative
    paths against ``base_dir``), so that a case is run again when such a file changes, and two
    bases naming different files by the same relative path are two cases; and ``"models/"``,
    the shipped files' digest (:func:`shipped_models_digest`)."""
    cache = {} if cache is None else cache
    digests = named_file_digests(scenario_doc, base_dir, cache)
    if "models/" not in cache:
        cache["models/"] = shipped_models_digest()
    digests["models/"] = cache["models/"]
    return digests


def named_file_digests(scenario_doc: dict, base_dir, cache: dict | None = None) -> dict:
    """The part of :func:`referenced_file_digests` for the files the scenario names itself (a
    CSV reference, an FMU, an ONNX file): what a worker checks again around its run."""
    from pathlib import Path

    cache = {} if cache is None else cache
    digests = {}
    for section, key in REFERENCED_FILE_KEYS:
        text = (scenario_doc.get(section) or {}).get(key)
        if not isinstance(text, str):
            continue
        path = Path(text)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        if path not in cache:
            try:
                cache[path] = hashlib.sha256(path.read_bytes()).hexdigest()
            except OSError as exc:
                raise UserError(f"{section}.{key} = {text!r}: cannot read {path} ({exc.strerror})"
                                ) from None
        digests[f"{section}.{key}"] = cache[path]
    return digests


@dataclass(frozen=True)
class Case:
    """A resolved case: its scenario (as the canonical dict), key, and varied parameters.

    ``base_dir`` is the folder the scenario's relative paths (a CSV reference) resolve against;
    it is not part of the key, the contents of the files those paths name are
    (:func:`referenced_file_digests`).
    """

    index: int
    case_hash: str
    scenario_name: str
    configuration: str
    parameters: dict
    scenario_doc: dict
    base_dir: str | None = None
    #: :func:`named_file_digests` at planning (checked again by the worker around its run)
    file_digests: dict | None = None


def _apply(scenario, overrides: dict, where: str):
    from cosim.loop.scenario import with_overrides

    if not overrides:
        return scenario
    try:
        return with_overrides(scenario, overrides, base_dir=scenario.base_dir)
    except UserError as exc:
        raise UserError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class _Stage:
    """A scenario being built table by table ([set], a configuration, a grid point, the draws):
    the last valid scenario, the overrides whose combination with it was refused so far (a
    later table may make it valid: [set] sample_time_s = 5e-4 on an estimating base, and
    configurations that turn the estimation off), and that first refusal, named by its table."""

    scenario: object
    pending: dict
    error: UserError | None = None


def _stage(stage: _Stage, overrides: dict, where: str) -> _Stage:
    from cosim.loop.scenario import with_overrides

    if not overrides:
        return stage
    pending = {**stage.pending, **overrides}
    try:
        return _Stage(with_overrides(stage.scenario, pending, base_dir=stage.scenario.base_dir),
                      {})
    except UserError as exc:
        return _Stage(stage.scenario, pending, stage.error or UserError(f"{where}: {exc}"))


def _finished(stage: _Stage):
    """The case's scenario, or its first refusal when the tables together still do not make
    a valid one."""
    if stage.pending:
        raise stage.error
    return stage.scenario


def _no_base_value(where: str, key: str, base_doc: dict) -> UserError:
    """Why a relative draw of ``key`` finds no value in the base scenario: a key the scenario
    schema does not know (a misspelling, refused as any unknown key is, with what is allowed),
    or one the base leaves at a default of none (``plant.v_min_volt``), which [set] can give."""
    from cosim import schema
    from cosim.loop.scenario import scenario_sections

    section, _, name = key.rpartition(".")
    probe = {section: {name: 0}} if section else {name: 0}
    try:
        schema.refuse_unknown_keys(probe, scenario_sections(base_doc), where)
    except UserError as exc:
        return exc
    return UserError(f"{where}: the base scenario sets no value for it (its default is none) "
                     "to vary relatively; give one in [set], or draw it with uniform or normal")


def resolve_cases(spec: SweepSpec, plans: Sequence[CasePlan] | None = None,
                  progress: bool = False) -> list[Case]:
    """Apply each plan to its base scenario and key it by the hash of the result (``progress``:
    a tqdm bar on stderr; each case is validated by the schema, some 0.3 ms apiece).

    Raises
    ------
    UserError
        A base scenario or an override is refused by the scenario schema; the message names the
        sweep file and the table the override came from.
    """
    from cosim.progress import progress_bar

    from cosim.loop.scenario import load_scenario, scenario_to_dict

    plans = plan_cases(spec) if plans is None else plans
    where = str(spec.source)
    prepared = []
    for base_path in spec.bases:
        scenario = load_scenario(base_path)
        if spec.plant_kind != "fmu" and scenario.plant.fmu_path is not None:
            raise UserError(
                f"{where}: plant = {spec.plant_kind!r} (the sweep's plant kind: its file's "
                "`plant`, default 'lti', or --plant) would run the base scenario "
                f"{base_path} on the in-process plant, but it names plant.fmu_path = "
                f"{scenario.plant.fmu_path!r} (expected plant = \"fmu\", in the sweep file or "
                "by --plant fmu)")
        scenario = _apply(scenario, {PLANT_KIND_KEY: spec.plant_kind}, f"{where}: 'plant'")
        fixed = _stage(_Stage(scenario, {}), spec.fixed, f"{where}: [set]")
        by_configuration = {
            name: _stage(fixed, overrides, f"{where}: [configurations] '{name}'")
            for name, overrides in (spec.configurations or {"base": {}}).items()
        }
        prepared.append((base_path.stem, by_configuration))
    cases = []
    file_cache: dict = {}
    for plan in progress_bar(plans, desc="planning", unit="case", disable=not progress,
                             leave=False, mininterval=0.5, delay=1.0):  # once it takes a second
        scenario_name, by_configuration = prepared[plan.base_index]
        stage = _stage(by_configuration[plan.configuration], plan.grid_values,
                       f"{where}: [grid] case {plan.index}")
        values = dict(plan.draw_values)
        for draw in spec.random:
            if draw.relative:
                base_doc = scenario_to_dict(stage.scenario)
                try:
                    base_value = (stage.pending[draw.key] if draw.key in stage.pending
                                  else get_dotted(base_doc, draw.key))
                except KeyError:
                    raise _no_base_value(f"{where}: [random] '{draw.key}'", draw.key,
                                         base_doc) from None
                if not is_finite_number(base_value):
                    raise UserError(f"{where}: [random] '{draw.key}': relative draws need a "
                                    "number in the base scenario, found "
                                    f"{shown_number(base_value)}")
                values[draw.key] = float(base_value) * values[draw.key]
        scenario = _finished(_stage(stage, values, f"{where}: [random] case {plan.index}"))
        doc = scenario_to_dict(scenario)
        parameters = {**plan.grid_values, **values}
        base_dir = None if scenario.base_dir is None else str(scenario.base_dir)
        digests = referenced_file_digests(doc, base_dir, file_cache)
        cases.append(Case(plan.index, scenario_hash(doc, digests), scenario_name,
                          plan.configuration, parameters, doc, base_dir,
                          {k: v for k, v in digests.items() if k != "models/"}))
    return cases
