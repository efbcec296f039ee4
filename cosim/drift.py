"""The drift suite: what estimation buys where the plant really moves (docs/method.md §5.3).

``scenarios/drift/suite.toml`` names a few plants far from the identified ones and the study's
five references (:func:`load_suite` reads it); :func:`suite_scenario` builds the scenario of one
cell of the matrix (plant x reference x configuration) in code, and :func:`run_suite` runs the
whole matrix.  Each case runs in three configurations:

``cs``
    C.S.: switching on the nominal G0, no estimation;
``me``
    M.E. + C.S. with the shipped default estimator (``[estimation]`` defaults) or the one named;
``oracle``
    M.E. + C.S. with the oracle estimator: the true plant, through the same guard and adaptation.

Scores (:func:`case_scores`) are taken after the reference's first period (``score_from_s`` of
the reference: square from its second rising edge; no causal estimator knows the plant before
the first edge has excited it).  The figure of merit of a case is the overshoot at the scored
rising edge for the square and the RMSE over the scored window otherwise.  Targets
(:func:`case_verdict`): where the oracle improves the figure by >= 10 % over C.S., M.E.
recovers >= 80 % of that improvement; on no case is M.E. more than 2 % worse than the worse of
C.S. and the oracle.

``cosim report --suite drift`` writes ``estimation.json``, ``estimation.md`` and
``estimation.png`` (:func:`write_suite_report`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim import schema
from cosim.errors import UserError
from cosim.paths import SCENARIOS_DIR

__all__ = [
    "CONFIGURATIONS", "CONFIGURATION_LABELS", "IMPROVEMENT_MIN", "RECOVERY_MIN", "SUITE_FILE",
    "Suite", "SuiteReference", "WORSE_MAX", "case_scores", "case_verdict", "load_suite",
    "plot_suite", "rising_edges_s", "run_suite", "suite_scenario", "suite_table",
    "true_loop_margins", "true_model_at", "update_margins", "write_suite_report",
]

SUITE_FILE = SCENARIOS_DIR / "drift" / "suite.toml"
CONFIGURATIONS = ("cs", "me", "oracle")
CONFIGURATION_LABELS = {"cs": "C.S.", "me": "M.E. + C.S.", "oracle": "oracle M.E. + C.S."}
SUITE_TABLES = ("base", "references", "plants")
REFERENCE_KEYS = ("duration_s", "reference", "precompensator", "score_from_s")
IMPROVEMENT_MIN = 0.10
RECOVERY_MIN = 0.80
WORSE_MAX = 0.02


@dataclass(frozen=True)
class SuiteReference:
    name: str
    duration_s: float
    reference: dict
    precompensator: bool
    score_from_s: float


@dataclass(frozen=True)
class Suite:
    path: Path
    base: dict
    references: dict[str, SuiteReference]
    plants: dict[str, dict]


def _check_plant_keys(path: Path, base_plant: dict, plants: dict) -> None:
    """Refuse a key of no [plant] table in ``base.plant`` or a ``plants.*`` table, naming the
    table it is in (every cell of the matrix merges both, so the scenario loader's message
    named the first cell, whichever table the key came from)."""
    from cosim.loop.scenario import SECTIONS

    allowed = {key.name for key in SECTIONS["plant"].keys}
    for where, table in (("base.plant", base_plant),
                         *((f"plants.{name}", table) for name, table in plants.items())):
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise UserError(f"{path}: {where}: unknown key(s) {unknown} (expected keys of a "
                            f"scenario's [plant] table: {', '.join(sorted(allowed))})")


def load_suite(path: Path | str = SUITE_FILE) -> Suite:
    """Read and check a suite file (UserError naming the file and key otherwise)."""
    from cosim.files import read_toml

    path = Path(path)
    doc = read_toml(path, "suite file")
    unknown = sorted(set(doc) - set(SUITE_TABLES))
    if unknown:
        raise UserError(f"{path}: unknown key '{unknown[0]}' (expected the tables "
                        f"{', '.join(SUITE_TABLES)})")
    for key in SUITE_TABLES:
        if not isinstance(doc.get(key), dict) or not doc[key]:
            raise UserError(f"{path}: key '{key}' must be a non-empty table")
    references = {name: _suite_reference(path, name, table)
                  for name, table in doc["references"].items()}
    plants = {}
    for name, table in doc["plants"].items():
        if not isinstance(table, dict):
            raise UserError(f"{path}: plants.{name} = {table!r}: expected a table of [plant] keys "
                            "(e.g. b1_scale = 1.5)")
        plants[name] = dict(table)
    from cosim.loop.scenario import SECTIONS

    for key, value in doc["base"].items():
        if key in SECTIONS and key and not isinstance(value, dict):
            raise UserError(f"{path}: base.{key} = {value!r}: expected a table of [{key}] keys")
    _check_plant_keys(path, doc["base"].get("plant", {}), plants)
    suite = Suite(path, doc["base"], references, plants)
    for plant in plants:  # every scenario of the matrix validates before anything runs
        for ref in references:
            for configuration in CONFIGURATIONS:
                scenario = suite_scenario(suite, plant, ref, configuration)
            problem = _score_problem(references[ref], scenario)
            if problem is not None:
                raise UserError(f"{path}: references.{ref}.score_from_s = "
                                f"{references[ref].score_from_s!r}: {problem}")
    return suite


def _suite_reference(path: Path, name: str, table) -> SuiteReference:
    """``[references.<name>]`` of a suite file, its keys and their types checked (UserError
    naming the key otherwise)."""
    where = f"{path}: references.{name}"
    if not isinstance(table, dict):
        raise UserError(f"{where} = {table!r}: expected a table of {', '.join(REFERENCE_KEYS)}")
    unknown = sorted(set(table) - set(REFERENCE_KEYS))
    if unknown:
        raise UserError(f"{where}: unknown key '{unknown[0]}' (expected "
                        f"{', '.join(REFERENCE_KEYS)})")
    missing = [key for key in ("duration_s", "reference", "score_from_s") if key not in table]
    if missing:
        raise UserError(f"{where}: no '{missing[0]}' (expected duration_s, reference and "
                        "score_from_s; precompensator optional)")
    for key in ("duration_s", "score_from_s"):
        value = table[key]
        if not schema.is_finite_number(value):
            raise UserError(f"{where}.{key} = {schema.shown_number(value)}: expected a finite "
                            "number of seconds")
    if not isinstance(table["reference"], dict):
        raise UserError(f"{where}.reference = {table['reference']!r}: expected a table of "
                        "[reference] keys (e.g. { kind = \"sine\", ... })")
    precompensator = table.get("precompensator", False)
    if not isinstance(precompensator, bool):
        raise UserError(f"{where}.precompensator = {precompensator!r}: expected true or false")
    return SuiteReference(name, float(table["duration_s"]), dict(table["reference"]),
                          precompensator, float(table["score_from_s"]))


def _score_problem(ref: SuiteReference, scenario) -> str | None:
    """Why the scored span of ``ref`` holds nothing to score (None when it does): it must start
    at or after 0 s and at or before the run's last sample and, on a square, at or before a
    rising edge."""
    from cosim.loop import signals

    last_sample_s = (scenario.step_count - 1) * scenario.sample_time_s
    if not (math.isfinite(ref.score_from_s) and 0.0 <= ref.score_from_s <= last_sample_s + 1e-9):
        return (f"expected a time from 0 s to the run's last sample, {last_sample_s:g} s "
                f"(duration_s = {ref.duration_s:g} s)")
    if isinstance(scenario.reference, signals.Square) and not any(
            edge >= ref.score_from_s - 1e-9
            for edge in rising_edges_s(scenario.reference,
                                       last_sample_s + 0.5 * scenario.sample_time_s)):
        return (f"the square has no rising edge from then to duration_s = {ref.duration_s:g} s "
                "(the square's figure is the overshoot of the first edge scored)")
    return None


def suite_scenario(suite: Suite, plant: str, reference: str, configuration: str,
                   estimator: str | None = None, plant_kind: str | None = None,
                   control: dict | None = None):
    """The scenario of one cell of the matrix (validated by the scenario loader); ``control``:
    ``[control]`` keys over the suite's (e.g. ``{"predictor": "incremental"}``)."""
    from cosim.errors import require_type
    from cosim.loop.scenario import parse_scenario

    require_type(suite, Suite, "suite_scenario", "suite",
                 "a Suite (cosim.drift.load_suite() reads the shipped one, load_suite(PATH) yours)")
    for argument, value, names in (("plant", plant, suite.plants),
                                   ("reference", reference, suite.references),
                                   ("configuration", configuration, CONFIGURATIONS)):
        if not isinstance(value, str) or value not in names:
            raise UserError(f"suite_scenario({argument}={value!r}): expected one of "
                            f"{', '.join(names)} ({suite.path})")
    ref = suite.references[reference]
    plant_table = dict(suite.base.get("plant", {}))
    plant_table.update(suite.plants[plant])
    if plant_kind is not None:
        plant_table["kind"] = plant_kind
    estimation = {"enabled": configuration != "cs"}
    if configuration == "oracle":
        estimation["estimator"] = "oracle"
    elif configuration == "me" and estimator is not None:
        estimation["estimator"] = estimator
    doc = {key: value for key, value in suite.base.items() if key != "plant"}
    doc.update({
        "name": f"{plant}_{reference}_{configuration}",
        "description": f"drift suite: plant {plant}, reference {reference}, "
                       f"{CONFIGURATION_LABELS[configuration]}",
        "duration_s": ref.duration_s, "reference": ref.reference, "plant": plant_table,
        "estimation": estimation, "precompensator": {"enabled": ref.precompensator},
        "outputs": {"plot": False},
    })
    if control:
        doc["control"] = {**suite.base.get("control", {}), **control}
    return parse_scenario(doc, f"{suite.path}: plants.{plant} x references.{reference}",
                          suite.path.parent)


# --------------------------------------------------------------------------------------------
# Scores


def rising_edges_s(reference, duration_s: float) -> list[float]:
    """Rising-edge times of a square reference within the run."""
    edges, t = [], float(reference.first_rise_s)
    while t < duration_s - 1e-9:
        edges.append(t)
        t += float(reference.period_s)
    return edges


def case_scores(result, score_from_s: float) -> dict:
    """The figures of one run (see the module docstring); errors on y_true against raw r."""
    from cosim.loop import signals

    ts = result.timeseries
    t, r, y = ts["t_s"], ts["r_um"], ts["y_true_um"]
    scenario = result.scenario
    steady = t >= score_from_s - 1e-9
    error = r[steady] - y[steady]
    out = {
        "rmse_um": float(np.sqrt(np.mean((r - y) ** 2))),
        "rmse_steady_um": float(np.sqrt(np.mean(error**2))) if error.size else None,
        "max_abs_error_steady_um": float(np.max(np.abs(error))) if error.size else None,
        "model_updates": result.metrics["model_updates"],
        "refused_estimates": result.metrics["rejected_estimates"],
        "refusals": result.metrics.get("refusals"),
        "complete": result.complete,
    }
    ref = scenario.reference
    if isinstance(ref, signals.Square):
        span = ref.high_um - ref.low_um
        # the edges the run's samples reach (the last sample is at (N - 1) T, and a run that
        # stopped early ends sooner)
        end_s = float(t[-1]) + 0.5 * scenario.sample_time_s if t.size else 0.0
        edges = rising_edges_s(ref, end_s)
        per_edge = []
        for edge in edges:
            window = (t >= edge - 1e-9) & (t < edge + ref.period_s / 2 - 1e-9)
            # np.maximum, not max: max(0.0, nan) is 0.0 (a run that diverged on a NaN reading)
            per_edge.append(100.0 * float(np.maximum(0.0, np.max(y[window]) - ref.high_um))
                            / span)
        out["overshoot_per_edge_pct"] = per_edge
        scored = [o for e, o in zip(edges, per_edge) if e >= score_from_s - 1e-9]
        out["overshoot_steady_pct"] = scored[0] if scored else None
        out["figure"] = out["overshoot_steady_pct"]
        out["figure_name"] = "overshoot_steady_pct"
    else:
        out["figure"] = out["rmse_steady_um"]
        out["figure_name"] = "rmse_steady_um"
    return out


def case_verdict(cs: float, me: float, oracle: float) -> dict:
    """Improvement of the oracle over C.S., share of it M.E. recovers, M.E. against the worse."""
    improvement = (cs - oracle) / cs if cs > 0 else 0.0
    recovered = (cs - me) / (cs - oracle) if abs(cs - oracle) > 1e-12 else None
    worse = max(cs, oracle)
    # both at 0 (a square neither overshoots): any figure of M.E. above 0 is beyond 2 % of it
    versus_worse = me / worse - 1.0 if worse > 0 else (0.0 if me <= 0 else math.inf)
    needs_recovery = improvement >= IMPROVEMENT_MIN
    return {
        "oracle_improvement": improvement,
        "recovered": recovered,
        "me_vs_worse_of_cs_and_oracle": versus_worse,
        "recovery_target_applies": needs_recovery,
        "recovery_met": (recovered is not None and recovered >= RECOVERY_MIN) if needs_recovery else None,
        "worse_met": versus_worse <= WORSE_MAX,
    }


# --------------------------------------------------------------------------------------------
# The guard's promise, measured on a run


def true_model_at(scenario, timeseries: dict, i: int, config=None):
    """The true plant's linear part at sample ``i`` of a run of ``scenario`` on the identified
    plants: the slot ``plant_index`` names, its ``[plant]`` scales and gain drift applied
    (``config``: the scenario's :class:`~cosim.plant.interface.PlantConfig`, built when not
    given)."""
    from cosim.loop.own_design import scenario_plant_set
    from cosim.loop.runner import plant_config
    from cosim.plant.data import PlantModel
    from cosim.plant.interface import drift_gain

    if config is None:
        config = plant_config(scenario, scenario_plant_set(scenario).identified)
    model = config.plants[int(timeseries["plant_index"][i]) - 1]
    gain = drift_gain(config.gain_drift_per_s, float(timeseries["t_s"][i]))
    return PlantModel(model.name, model.b1 * gain, model.b0 * gain, model.a1, model.a0)


def update_margins(scenario, result, margin: float | None = None) -> dict:
    """How far each model update of ``result`` took the model in use from the true plant.

    For each update (sample i, from the run's ``models_in_use``): ``excess = nugap(after,
    truth) - max(margin, nugap(before, truth))``, ``margin`` the bank's smallest stability
    margin b_min (:func:`cosim.estimators.guard.guard_threshold`; a controller with margin b on
    its model stabilises every plant within nu-gap b of it).  An excess above 0 is an update
    that made the model wrong (beyond b_min), or a model already wrong more wrong.  Complex
    poles are measured as real ones are.  Returns ``worst`` (the largest excess, -1 with no
    update), ``worst_t_s``, ``updates``, and the two kinds apart: ``worst_made_wrong`` over
    the updates from a model within b_min, ``worst_more_wrong`` over those from a model
    already beyond it (each -1 with no such update).
    """
    from cosim.design.gap import nugap
    from cosim.estimators.guard import guard_threshold
    from cosim.loop.own_design import scenario_plant_set
    from cosim.loop.runner import plant_config

    b_min = guard_threshold() if margin is None else float(margin)
    config = plant_config(scenario, scenario_plant_set(scenario).identified)
    ts = result.timeseries
    steps = ts["t_s"].shape[0]
    models = list(result.models_in_use)
    worst, worst_t, measured = -1.0, None, 0
    by_kind = {"worst_made_wrong": -1.0, "worst_more_wrong": -1.0}
    for (_, before), (i, after) in zip(models, models[1:]):
        if i >= steps:
            continue  # adopted at the last step of a run stopped early: no sample of its own
        truth = true_model_at(scenario, ts, i, config).tf()
        gap_before = nugap(before.tf(), truth)
        excess = float(nugap(after.tf(), truth) - max(b_min, gap_before))
        kind = "worst_made_wrong" if gap_before <= b_min else "worst_more_wrong"
        by_kind[kind] = max(by_kind[kind], excess)
        measured += 1
        if excess > worst:
            worst, worst_t = excess, float(ts["t_s"][i])
    return {"worst": worst, "worst_t_s": worst_t, "updates": measured, **by_kind}


def true_loop_margins(scenario, result) -> dict | None:
    """What each model update of ``result`` left the true stage with: the bank adapted to the
    model in use (as the controllers adapt it, :func:`cosim.design.adaptation.adapt_pi` from
    the published bank on G0), closed on the true plant at the update's sample.

    The consequence beside :func:`update_margins`' measure: a model beyond the bank's nu-gap
    margin *may* leave a loop unstable; this says whether the adapted loops on the true plant
    were, and how robust.  b is the smallest generalized stability margin b(truth, C) over the
    bank's PIs (:func:`cosim.estimators.guard.pi_stability_margin`, continuous time, as the
    design states its margins; 0 for a loop unstable in continuous time: a PI on this plant of
    relative degree one is not at any gain, so the sampled loop's pole radius below is what
    shows an instability from too high a gain).  Each update's b is compared with the
    smaller of two references on the same true plant: the published bank (what C.S. has
    there) and the bank adapted to the true plant itself (what an exact model gives); the
    shortfall is that reference less b.  Returns None with no update, else ``worst_b`` (the
    smallest b over the updates) and ``worst_b_t_s``, ``worst_shortfall`` (the largest) and
    ``worst_shortfall_t_s``, ``published_b`` and ``exact_b`` at the update of the largest
    shortfall, ``worst_radius`` (the largest closed-loop pole magnitude of the sampled loops at
    T over the updates, as the scenario's coupling runs them, >= 1 unstable) and ``updates``.
    """
    from cosim.design.adaptation import adapt_pi
    from cosim.design.inputs import load_design_inputs
    from cosim.estimators.guard import bank_pole_radius, pi_stability_margin
    from cosim.loop.controllers import adapt_bank
    from cosim.loop.own_design import scenario_plant_set
    from cosim.loop.runner import plant_config

    plants = scenario_plant_set(scenario)
    config = plant_config(scenario, plants.identified)
    published = load_design_inputs().published_bank()
    ts = result.timeseries
    steps = ts["t_s"].shape[0]

    def adapted(model):  # (kp, ki), as the controllers adapt the bank
        return adapt_bank(*published, plants.nominal, model, adapt_pi)

    def bank_b(truth, bank):
        return min(pi_stability_margin(truth, p, q) for p, q in zip(*bank))

    references: dict[tuple, tuple[float, float]] = {}  # per true plant: (published b, exact b)
    worst_b = worst_short = None
    radius_max, measured = 0.0, 0
    for i, model in list(result.models_in_use)[1:]:
        if i >= steps:
            continue  # adopted at the last step of a run stopped early (as update_margins)
        truth = true_model_at(scenario, ts, i, config)
        key = (truth.b1, truth.b0, truth.a1, truth.a0)
        if key not in references:
            references[key] = (bank_b(truth, published), bank_b(truth, adapted(truth)))
        bank = adapted(model)
        b = bank_b(truth, bank)
        radius_max = max(radius_max, bank_pole_radius(truth, *bank, scenario.sample_time_s,
                                                      scenario.loop_delay_samples))
        measured += 1
        t_s = float(ts["t_s"][i])
        if worst_b is None or b < worst_b[0]:
            worst_b = (b, t_s)
        shortfall = min(references[key]) - b
        if worst_short is None or shortfall > worst_short[0]:
            worst_short = (shortfall, t_s, *references[key])
    if worst_b is None:
        return None
    return {"worst_b": worst_b[0], "worst_b_t_s": worst_b[1],
            "worst_shortfall": worst_short[0], "worst_shortfall_t_s": worst_short[1],
            "published_b": worst_short[2], "exact_b": worst_short[3],
            "worst_radius": radius_max, "updates": measured}


# --------------------------------------------------------------------------------------------
# Running


def run_suite(suite: Suite, estimator: str | None = None, plant_kind: str | None = None,
              plants=None, references=None, progress=None, control: dict | None = None) -> dict:
    """Run the matrix; returns the ``estimation.json`` document (``control``: as
    :func:`suite_scenario`'s)."""
    from cosim.loop.runner import simulate

    cases = {}
    for plant in plants or suite.plants:
        for ref in references or suite.references:
            scores = {}
            for configuration in CONFIGURATIONS:
                scenario = suite_scenario(suite, plant, ref, configuration, estimator, plant_kind,
                                          control)
                result = simulate(scenario)
                scores[configuration] = case_scores(result, suite.references[ref].score_from_s)
                if progress is not None:
                    progress(f"{scenario.name}: {scores[configuration]['figure']:.4g}")
            verdict = case_verdict(*(scores[c]["figure"] for c in CONFIGURATIONS))
            cases[f"{plant}/{ref}"] = {"plant": plant, "reference": ref,
                                       "figure_name": scores["cs"]["figure_name"],
                                       **scores, **verdict}
    applies = [c for c in cases.values() if c["recovery_target_applies"]]
    summary = {
        "cases": len(cases),
        "recovery_cases": len(applies),
        "recovery_met": sum(1 for c in applies if c["recovery_met"]),
        "worse_met": sum(1 for c in cases.values() if c["worse_met"]),
        "failures": [name for name, c in cases.items()
                     if c["recovery_met"] is False or not c["worse_met"]],
    }
    doc = {"suite": str(suite.path.name), "estimator": estimator or "default",
           "plant_kind": plant_kind or suite.base.get("plant", {}).get("kind", "fmu"),
           "targets": {"improvement_min": IMPROVEMENT_MIN, "recovery_min": RECOVERY_MIN,
                       "worse_max": WORSE_MAX},
           "summary": summary, "cases": cases}
    if control:
        doc["control"] = dict(control)
    return doc


#: What the columns of :func:`suite_table` mean (printed above it in estimation.md).
SUITE_LEGEND = (
    "Each case is one drifted plant on one reference, scored after the reference's first period "
    "(the square: overshoot at its second rising edge; the others: RMSE). C.S. is control "
    "switching on G0 alone (with the pre-compensator on the sines); M.E. + C.S. adds the "
    "estimator named above; the oracle is M.E. + C.S. handed the true plant at every update, "
    "through the same guard: what estimation could buy at best. *Oracle gain*: the oracle's "
    "improvement over C.S. (negative: the exact model does worse, as the nominal design's "
    "ramp lag can). *Recovered*: the share of that gain M.E. gets, shown where the gain is at "
    "least 10 % (the target there: 80 %). *M.E. vs worse*: M.E. against the worse of C.S. and "
    "the oracle (the target: at most +2 %). A case MISSED is explained, with its figures, in "
    "the project's docs/estimators.md.\n")


def suite_table(doc: dict) -> str:
    """A Markdown table of the figures of every case."""
    lines = ["| case | figure | C.S. | M.E. + C.S. | oracle | oracle gain | recovered | "
             "M.E. vs worse | updates (M.E.) | refused (M.E.) | verdict |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, c in doc["cases"].items():
        recovered = ("—" if c["recovered"] is None or not c["recovery_target_applies"]
                     else f"{100 * c['recovered']:.0f} %")
        verdict = "ok" if (c["recovery_met"] is not False and c["worse_met"]) else "MISSED"
        unit = "%" if c["figure_name"] == "overshoot_steady_pct" else "µm"
        lines.append(
            f"| {name} | {'overshoot' if unit == '%' else 'RMSE'} ({unit}) | "
            f"{c['cs']['figure']:.4g} | {c['me']['figure']:.4g} | {c['oracle']['figure']:.4g} | "
            f"{100 * c['oracle_improvement']:+.1f} % | {recovered} | "
            f"{100 * c['me_vs_worse_of_cs_and_oracle']:+.1f} % | {c['me']['model_updates']} | "
            f"{c['me']['refused_estimates']} | {verdict} |")
    return "\n".join(lines) + "\n"


def plot_suite(doc: dict, path: Path) -> None:
    """Each case's figure in M.E. and oracle relative to C.S. (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(doc["cases"])
    cs = np.array([doc["cases"][n]["cs"]["figure"] for n in names], float)
    floor = 1e-6
    fig, ax = plt.subplots(figsize=(max(8, 0.28 * len(names)), 4.8))
    x = np.arange(len(names))
    for offset, config, color in ((-0.2, "me", "tab:blue"), (0.2, "oracle", "tab:gray")):
        values = np.array([doc["cases"][n][config]["figure"] for n in names], float)
        ax.bar(x + offset, np.maximum(values, floor) / np.maximum(cs, floor), 0.4,
               label=CONFIGURATION_LABELS[config], color=color)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(x, names, rotation=90, fontsize=7)
    # two short lines: on one, the label ran past the figure's top and bottom (the rotated
    # case names leave the axes under 2 inches of the figure's 4.8)
    ax.set_ylabel("figure / C.S. figure\n(square: overshoot; others: RMSE)")
    ax.set_title(f"drift suite: estimator {doc['estimator']}, after the first period")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_suite_report(doc: dict, out_dir: Path | str) -> Path:
    """``estimation.json``, ``estimation.md`` and ``estimation.png`` into ``out_dir`` (atomic)."""
    from cosim.files import atomic_folder

    out_dir = Path(out_dir)
    with atomic_folder(out_dir) as temp:
        (temp / "estimation.json").write_text(
            json.dumps(_json_safe(doc), indent=2, sort_keys=True, allow_nan=False) + "\n",
            encoding="utf-8")
        s = doc["summary"]
        text = (f"# Drift suite ({doc['estimator']} estimator, {doc['plant_kind']} plant)\n\n"
                f"Recovery target met on {s['recovery_met']} of {s['recovery_cases']} cases where "
                f"the oracle gains >= 10 %; within 2 % of the worse of C.S. and the oracle on "
                f"{s['worse_met']} of {s['cases']} cases.\n\n" + SUITE_LEGEND + "\n"
                + suite_table(doc) + "\n![figures relative to C.S.](estimation.png)\n")
        (temp / "estimation.md").write_text(text, encoding="utf-8")
        plot_suite(doc, temp / "estimation.png")
    return out_dir


def _json_safe(value):
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return None if not math.isfinite(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value
