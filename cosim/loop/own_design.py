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
    for one nominal.  Each PI must stabilise each of the scenario's plants, in continuous time
    and sampled at the scenario's T (:mod:`cosim.design.robustness`), or the scenario is
    refused when it loads.

Model estimation (M.E.) is refused with either: the estimators' prior and envelope, the guard's
bank check and the adaptation are built around the shipped G0 and the published bank.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from cosim.errors import UserError

__all__ = ["MAX_DESIGN_BYTES", "check_own_design", "read_design_bank", "scenario_bank",
           "scenario_plant_set"]

#: Largest design.json read, bytes (the shipped one is about 10 kB).
MAX_DESIGN_BYTES = 4 * 1024 * 1024


def _resolve(text: str, base_dir: Path | None) -> Path:
    path = Path(text)
    return path if path.is_absolute() or base_dir is None else Path(base_dir) / path


def _load_plants(text: str, base_dir: Path | None, where: str):
    from cosim.plant.data import load_plant_set

    try:
        return load_plant_set(_resolve(text, base_dir))
    except UserError as exc:
        raise UserError(f"{where}: plant.plants_file = {text!r}: {exc}") from None


def read_design_bank(path: Path, where: str) -> tuple[list[float], list[float], str]:
    """``(kp, ki, plants_sha256)`` of a design.json: its ``pi`` gains in f, m, s order and the
    sha256 of the plants file it was designed for."""
    from cosim.design.inputs import CHARACTERS
    from cosim.files import read_text_bounded

    text = read_text_bounded(path, MAX_DESIGN_BYTES, "design file")
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise UserError(f"{where}: {path}: not valid JSON ({exc})") from None
    try:
        pis = [doc["pi"][c] for c in CHARACTERS]
        kp, ki = [float(pi["kp"]) for pi in pis], [float(pi["ki"]) for pi in pis]
        plants_sha256 = str(doc["plants"]["sha256"])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{where}: {path}: not a design.json of `cosim design --json` (expected "
                        "pi.f/m/s.kp and .ki, and plants.sha256; a file written before the "
                        "design recorded its plants file has no plants.sha256: write it again)"
                        ) from None
    bad = [f"{c}: kp = {p:g}, ki = {i:g}" for c, p, i in zip(CHARACTERS, kp, ki)
           if not (math.isfinite(p) and math.isfinite(i) and p > 0.0 and i > 0.0)]
    if bad:
        raise UserError(f"{where}: {path}: pi {'; '.join(bad)}: expected finite gains > 0")
    return kp, ki, plants_sha256


def _check_bank_stable(kp, ki, plants, sample_time_s: float, where: str, text: str) -> None:
    """Refuse a bank with a PI that does not stabilise a plant of the set (continuous, or
    sampled at T as the loop runs it)."""
    from cosim.design.inputs import CHARACTERS
    from cosim.design.robustness import continuous_closed_loop_poles, sampled_closed_loop_poles

    unstable = []
    for plant in (plants.nominal, *plants.identified):
        for c, p, i in zip(CHARACTERS, kp, ki):
            real = float(max(continuous_closed_loop_poles(plant, p, i).real))
            radius = float(max(abs(sampled_closed_loop_poles(plant, p, i, sample_time_s))))
            if not (real < 0.0 and radius < 1.0):
                unstable.append(f"{c} on {plant.name} (largest real part {real:+.4g} rad/s, "
                                f"sampled pole radius {radius:.6f})")
    if unstable:
        raise UserError(f"{where}: control.design_file = {text!r}: its bank does not stabilise "
                        f"every plant of the scenario: {'; '.join(unstable)} (expected a design "
                        "whose PIs stabilise its plants: see `cosim design`'s robust-stability "
                        "table)")


def check_own_design(plant, control, estimation, where: str, base_dir: Path | None,
                     sample_time_s: float) -> None:
    """Refuse, when the scenario is loaded, what its ``plants_file`` / ``design_file`` cannot
    run (module docstring)."""
    from cosim.loop.scenario import plain_fmu_plant
    from cosim.plant.data import load_plant_set

    if plant.plants_file is None and control.design_file is None:
        return
    if plant.plants_file is not None and plain_fmu_plant(plant):
        raise UserError(f"{where}: plant.plants_file with plant.fmu_input / fmu_output: a plant "
                        "FMU of its own interface is its own plant (expected no plants_file)")
    plants = (load_plant_set() if plant.plants_file is None
              else _load_plants(plant.plants_file, base_dir, where))
    n = len(plants.identified)
    if plant.plants_file is not None and plant.active_index > n:
        raise UserError(f"{where}: plant.active_index = {plant.active_index}: "
                        f"plant.plants_file = {plant.plants_file!r} has {n} plant(s) "
                        f"(expected 1..{n})")
    if plant.plants_file is not None and plant.kind == "fmu" and n > 10:
        raise UserError(f"{where}: plant.plants_file = {plant.plants_file!r} has {n} plants; the "
                        "plant FMU has 10 slots (expected at most 10, or plant.kind = \"lti\")")
    if estimation.enabled:
        keys = [k for k, v in (("plant.plants_file", plant.plants_file),
                               ("control.design_file", control.design_file)) if v is not None]
        shipped = load_plant_set().nominal
        same = all(getattr(plants.nominal, c) == getattr(shipped, c) for c in ("b1", "b0", "a1", "a0"))
        if control.design_file is not None or not same:
            raise UserError(f"{where}: {' and '.join(keys)} with estimation.enabled: the "
                            "estimators, the guard and the adaptation are built around the "
                            "shipped G0 and the published bank (expected estimation.enabled = "
                            "false, or the shipped nominal and bank)")
    if control.design_file is None:
        return
    text = control.design_file
    kp, ki, designed_for = read_design_bank(_resolve(text, base_dir), where)
    if designed_for != plants.source_sha256:
        raise UserError(f"{where}: control.design_file = {text!r} was designed for another "
                        f"plants file (sha256 {designed_for[:12]}...) than the scenario's "
                        f"{plants.source.name} (sha256 {str(plants.source_sha256)[:12]}...): a "
                        "bank is a design for one nominal (expected `cosim design --plants "
                        f"{plants.source.name} --json ...` of the scenario's plant.plants_file)")
    _check_bank_stable(kp, ki, plants, sample_time_s, where, text)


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
