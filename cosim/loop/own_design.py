"""A scenario's own plants and bank: ``[plant] plants_file`` and ``[control] design_file``.

``plants_file``
    A plant file of the format of ``models/plants.toml``: the true plant is drawn from its
    ``[[identified]]`` plants (G1..Gn in the file's order: ``active_index`` and the redraw count
    them), and its ``[nominal]`` is the predictor's model G0 and the design point of the
    pre-compensator.  With the plant FMU (the toolchain's, or one of the pzt_stage interface)
    at most as many plants as the FMU has slots (10).
``design_file``
    The ``design.json`` that ``cosim design --plants FILE --json PATH`` writes: the bank runs
    its PIs, ``pi`` (the PI reduction of its loop shaping), instead of the study's published
    gains.  The file records the sha256 of the plants file it was designed for, which must be
    the scenario's (``plants_file``, or the shipped ``models/plants.toml``): a bank is a design
    for one nominal.  Each PI must stabilise each of the scenario's plants (its ``[plant]``
    scales applied), in continuous time and sampled at the scenario's T as the loop runs it
    (with the sample of delay of ``coupling = "delayed"`` without ``delay_compensation``, and
    with it the compensated loop, whose prediction with the nominal is exact on the nominal
    only; :mod:`cosim.design.robustness`), or the scenario is refused when it loads.

Model estimation (M.E.) is refused with a ``design_file``, and with a ``plants_file`` whose
nominal is not the shipped G0: the estimators' prior and envelope, the guard's bank check and
the adaptation are built around the shipped G0 and the published bank.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

from cosim import schema
from cosim.errors import UserError

__all__ = ["MAX_DESIGN_BYTES", "check_own_design", "load_scenario_plants", "plant_slots_problem",
           "read_design_bank", "scenario_bank", "scenario_plant_set"]

#: Largest design.json read, bytes (the shipped one is about 10 kB).
MAX_DESIGN_BYTES = 4 * 1024 * 1024


def _resolve(text: str, base_dir: Path | None) -> Path:
    """A scenario's relative path against its folder, as every path key is resolved."""
    from cosim.loop.scenario import _resolve as resolve_scenario_path

    return resolve_scenario_path(text, None if base_dir is None else Path(base_dir))


def load_scenario_plants(text: str, base_dir: Path | None, where: str):
    """The plants file a scenario's ``plant.plants_file`` names, its problems a UserError
    naming ``where`` and the key."""
    from cosim.plant.data import load_plant_set

    try:
        return load_plant_set(_resolve(text, base_dir))
    except UserError as exc:
        raise UserError(f"{where}: plant.plants_file = {text!r}: {exc}") from None


def _number(value) -> int | float:
    """A JSON number, as it is (a boolean or a string is not one: TypeError)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"expected a number, got {type(value).__name__}")
    return value


def _text(value) -> str:
    if not isinstance(value, str):
        raise TypeError(f"expected a string, got {type(value).__name__}")
    return value


def read_design_bank(path: Path, where: str, key: str = "control.design_file"
                     ) -> tuple[list[float], list[float], dict]:
    """``(kp, ki, plants)`` of a design.json: its ``pi`` gains in f, m, s order and its
    ``plants`` record (``file``, ``sha256``: the plants file it was designed for); every
    problem a UserError naming ``where`` and ``key``."""
    from cosim.design.inputs import CHARACTERS
    from cosim.files import read_text_bounded

    named = f"{where}: {key} = {str(path)!r}"
    try:
        text = read_text_bounded(path, MAX_DESIGN_BYTES, "design file")
    except UserError as exc:
        raise UserError(f"{named}: {exc}") from None
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError) as exc:  # a nesting deeper than the parser goes
        detail = (f"{exc.msg} at line {exc.lineno}, column {exc.colno}"
                  if isinstance(exc, json.JSONDecodeError) else type(exc).__name__)
        raise UserError(f"{named}: not valid JSON ({detail})") from None
    try:
        pis = [doc["pi"][c] for c in CHARACTERS]
        kp, ki = [_number(pi["kp"]) for pi in pis], [_number(pi["ki"]) for pi in pis]
        plants = {"file": _text(doc["plants"]["file"]), "sha256": _text(doc["plants"]["sha256"])}
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{named}: not a design.json of `cosim design --json` (expected "
                        "pi.f/m/s.kp and .ki, and plants.file and .sha256; a file written "
                        "before the design recorded its plants file has none: write it again)"
                        ) from None
    bad = [f"{c}: kp = {schema.shown_number(p)}, ki = {schema.shown_number(i)}"
           for c, p, i in zip(CHARACTERS, kp, ki) if not (
               schema.is_finite_number(p) and schema.is_finite_number(i) and p > 0 and i > 0)]
    if bad:
        raise UserError(f"{named}: pi {'; '.join(bad)}: expected finite gains > 0")
    return [float(p) for p in kp], [float(i) for i in ki], plants


def _loop_poles(plant, kp: float, ki: float, sample_time_s: float, delayed: bool,
                model=None):
    """The largest real part of the continuous loop's poles (rad/s) and the sampled loop's
    largest pole radius, with the one sample of delay of an uncompensated delayed coupling, or
    (``model`` given) of the delay compensation predicting with ``model``: the direct loop only
    when ``model`` is the plant."""
    from cosim.design.robustness import (compensated_closed_loop_poles,
                                         continuous_closed_loop_poles, sampled_closed_loop_poles)

    real = float(max(continuous_closed_loop_poles(plant, kp, ki).real))
    if model is not None:
        poles = compensated_closed_loop_poles(plant, model, kp, ki, sample_time_s)
    else:
        poles = sampled_closed_loop_poles(plant, kp, ki, sample_time_s,
                                          delay_samples=int(delayed))
    return real, float(max(abs(poles)))


@functools.lru_cache(maxsize=64)
def _unstable_loops(kp: tuple, ki: tuple, plants: tuple, sample_time_s: float,
                    delayed: bool, model=None) -> tuple[str, ...]:
    """Each PI of ``(kp, ki)`` that does not stabilise a plant, described (cached: a sweep
    parses its scenario once a case, and each check takes ~5 ms a plant)."""
    from cosim.design.inputs import CHARACTERS

    unstable = []
    for plant in plants:
        for c, p, i in zip(CHARACTERS, kp, ki):
            real, radius = _loop_poles(plant, p, i, sample_time_s, delayed, model)
            if not (real < 0.0 and radius < 1.0):
                unstable.append(f"{c} on {plant.name} (largest real part {real:+.4g} rad/s, "
                                f"sampled pole radius {radius:.6f})")
    return tuple(unstable)


def _check_bank_stable(kp, ki, plants, sample_time_s: float, delayed: bool, where: str,
                       text: str, model=None) -> None:
    """Refuse a bank with a PI that does not stabilise a plant the run may meet (continuous,
    and sampled at T as the loop runs it: with the delay of ``coupling = "delayed"`` when no
    compensation removes it; with it, the compensated loop predicting with ``model``)."""
    unstable = _unstable_loops(tuple(kp), tuple(ki), tuple(plants), float(sample_time_s),
                               bool(delayed), model)
    if unstable:
        loop = ("the delayed loop (coupling = \"delayed\", one sample of delay)" if delayed
                else f"the compensated loop (delay_compensation, predicting with {model.name})"
                if model is not None else "the loop")
        raise UserError(f"{where}: control.design_file = {text!r}: its PIs (pi) do not all "
                        f"stabilise {loop} on the scenario's plants: {'; '.join(unstable)} "
                        "(expected PIs that stabilise every plant, checked in continuous time "
                        "and sampled at T)")


def plant_slots_problem(scenario) -> str | None:
    """Why the scenario's plants do not fit the plant FMU (more than its 10 slots), checked
    when the run is built (after ``--plant lti`` or a sweep's ``plant``); None when they do."""
    from cosim.loop.scenario import plain_fmu_plant

    spec = scenario.plant
    # a plant FMU of the pzt_stage interface of one's own (fmu_path) is checked against its own
    # slots when the scenario loads
    if (spec.plants_file is None or spec.kind != "fmu" or spec.fmu_path is not None
            or plain_fmu_plant(spec)):
        return None
    n = len(scenario_plant_set(scenario).identified)
    if n <= 10:
        return None
    return (f"{scenario.source}: plant.plants_file = {spec.plants_file!r} has {n} plants; the "
            "plant FMU has 10 slots (expected at most 10, or plant.kind = \"lti\": --plant lti)")


def check_own_design(plant, control, estimation, where: str, base_dir: Path | None,
                     sample_time_s: float, delayed: bool = False,
                     compensated: bool = False) -> None:
    """Refuse, when the scenario is loaded, what its ``plants_file`` / ``design_file`` cannot
    run (module docstring); ``delayed``: the coupling adds a sample of delay (``coupling =
    "delayed"`` without ``delay_compensation``); ``compensated``: ``delay_compensation``
    removes it by a prediction with the nominal, exact on the nominal only."""
    from cosim.loop.runner import scaled_plants
    from cosim.loop.scenario import plain_fmu_plant
    from cosim.plant.data import load_plant_set

    schema.file_name(plant.plants_file, where, "plant.plants_file")
    schema.file_name(control.design_file, where, "control.design_file")
    plants = (load_plant_set() if plant.plants_file is None
              else load_scenario_plants(plant.plants_file, base_dir, where))
    n = len(plants.identified)
    # the plant (in process and FMU) reads active_index only without redraws: with a plants
    # file of fewer than 4 plants the default 4 is then no mistake; of the shipped ten it
    # never is one, and a typo there is still refused
    read = plant.switch_period_s == 0.0 or plant.plants_file is None
    if read and not plain_fmu_plant(plant) and not 1 <= plant.active_index <= n:
        given = ("the shipped plants" if plant.plants_file is None
                 else f"plant.plants_file = {plant.plants_file!r}")
        raise UserError(f"{where}: plant.active_index = {plant.active_index}: {given} has {n} "
                        f"plant(s) (expected 1..{n})")
    if plant.plants_file is None and control.design_file is None:
        return
    if plant.plants_file is not None and plain_fmu_plant(plant):
        raise UserError(f"{where}: plant.plants_file with plant.fmu_input / fmu_output: a plant "
                        "FMU of its own interface is its own plant (expected no plants_file)")
    if estimation.enabled:
        shipped = load_plant_set().nominal
        same = all(getattr(plants.nominal, c) == getattr(shipped, c)
                   for c in ("b1", "b0", "a1", "a0"))
        if control.design_file is not None or not same:
            key = "control.design_file" if control.design_file is not None else (
                "plant.plants_file, whose [nominal] is not the shipped G0,")
            raise UserError(f"{where}: {key} with estimation.enabled: the estimators, the "
                            "guard and the adaptation are built around the shipped G0 and the "
                            "published bank (expected estimation.enabled = false, or a plants "
                            "file with the shipped nominal and no design_file)")
    if control.design_file is None:
        return
    text = control.design_file
    kp, ki, designed_for = read_design_bank(_resolve(text, base_dir), where)
    if designed_for["sha256"] != plants.source_sha256:
        if plain_fmu_plant(plant):
            raise UserError(
                f"{where}: control.design_file = {text!r} was designed for the plants file "
                f"{designed_for['file']}, but a plant FMU of its own interface (plant.fmu_input "
                "/ fmu_output) runs with the shipped plants, as no plants_file applies to it "
                "(expected a design of the shipped plants, `cosim design --json PATH`, or no "
                "control.design_file)")
        if (plant.plants_file is not None
                and Path(str(designed_for["file"])).name == Path(plant.plants_file).name):
            raise UserError(
                f"{where}: control.design_file = {text!r} was designed for "
                f"{designed_for['file']} as it was then (sha256 {designed_for['sha256'][:12]}...)"
                f"; plant.plants_file = {plant.plants_file!r} has changed since (sha256 "
                f"{str(plants.source_sha256)[:12]}...; any edit counts, a comment too): design "
                f"the bank again, `cosim design --plants {plant.plants_file} --json {text}`")
        now = ("the shipped plants (no plant.plants_file)" if plant.plants_file is None
               else f"plant.plants_file = {plant.plants_file!r}")
        raise UserError(f"{where}: control.design_file = {text!r} was designed for the plants "
                        f"file {designed_for['file']} (sha256 {designed_for['sha256'][:12]}...), "
                        f"not for {now} (sha256 {str(plants.source_sha256)[:12]}...): a bank "
                        "is a design for one nominal (expected plant.plants_file naming that "
                        "file as it was designed, or a design of the scenario's plants: `cosim "
                        "design --plants FILE --json PATH`)")
    checked = (plants.nominal, *scaled_plants(plant, plants.identified))
    _check_bank_stable(kp, ki, checked, sample_time_s, delayed, where, text,
                       plants.nominal if compensated and not delayed else None)


def published_bank_note(scenario) -> str | None:
    """A note when a scenario runs the published bank (no ``control.design_file``) on plants of
    its own (``plant.plants_file``) on which a PI of it is unstable: the run will diverge, and
    ``cosim design`` makes a bank for those plants."""
    from cosim.loop.runner import scaled_plants

    if scenario.plant.plants_file is None or scenario.control.design_file is not None:
        return None
    kp, ki = scenario_bank(scenario)
    plants = scenario_plant_set(scenario)
    delayed = scenario.coupling == "delayed" and not scenario.delay_compensation
    unstable = _unstable_loops(tuple(kp), tuple(ki),
                               (plants.nominal, *scaled_plants(scenario.plant, plants.identified)),
                               float(scenario.sample_time_s), bool(delayed))
    if not unstable:
        return None
    return (f"the published bank runs on plant.plants_file = {scenario.plant.plants_file!r}, "
            f"and not every PI of it stabilises those plants: {'; '.join(unstable)}; a bank of "
            f"their own: `cosim design --plants {scenario.plant.plants_file} --json D`, then "
            "control.design_file = D")


def scenario_plant_set(scenario):
    """The :class:`~cosim.plant.data.PlantSet` a run of ``scenario`` draws from (its
    ``plant.plants_file``, else the shipped plants)."""
    from cosim.plant.data import load_plant_set

    text = scenario.plant.plants_file
    return load_plant_set(None if text is None else _resolve(text, scenario.base_dir))


def scenario_bank(scenario) -> tuple[list[float], list[float]]:
    """``(kp, ki)`` of the bank a run of ``scenario`` runs, f, m, s: its ``control.design_file``'s
    PIs, else the study's published ones."""
    from cosim.design.inputs import load_design_inputs

    text = scenario.control.design_file
    if text is None:
        return load_design_inputs().published_bank()
    kp, ki, _ = read_design_bank(_resolve(text, scenario.base_dir), scenario.source)
    return kp, ki
