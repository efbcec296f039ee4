"""The guard's promise across the whole drift suite: no model update gets the controllers' model
farther from the true plant (nu-gap) than the bank's margin b_min, nor a model already beyond
it farther (:func:`cosim.drift.update_margins`; the measure of the faulty-estimator tests).

Every drift case (plant x reference, LTI plant) runs M.E. + C.S. with each estimator:
- ``default``: the shipped default estimator (the ``me`` configuration);
- ``oracle``: the true plant, through the same guard;
- each fault of :mod:`cosim.estimators.faults` (the oracle with a fault), ``--seeds`` of each
  random one (noise, jumps).

Printed: per estimator, the cases where the promise holds (largest excess <= 1e-3, the tests'
tolerance), the largest excess and where, the updates measured, the runs where an update made
a model within the margin wrong ("made wrong", the rest made a model already beyond it, G0 on
a drifted plant, more wrong) and that kind's largest excess; what it costs in tracking, judged
as the drift targets judge M.E.: the runs whose figure (square: overshoot at the scored edge,
else RMSE, after the first period) is more than 10 % worse than the worse of the case's C.S.
and oracle runs, the worst and where; what the updates left the true stage with
(:func:`cosim.drift.true_loop_margins`: the bank adapted to each model in use closed on the
true plant; the runs where a loop was unstable, the runs where its stability margin b fell
short of both C.S.'s and the exact model's, the largest shortfall, the smallest b, the largest
pole radius); the failing runs.  No timing.

    python benchmarks/bench_guard.py [--workers 2] [--seeds 3] [--only gain_x1.5/sine2,...]
                                     [--predictor level|incremental] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's cosim

TOLERANCE = 1e-3
WORSE_TRACKING = 0.10
RANDOM_FAULTS = ("noise", "jumps")


def run_cell(plant: str, reference: str, estimator: str, seed: int,
             predictor: str | None = None) -> dict:
    """One M.E. run of a drift case with ``estimator`` (default, oracle or a fault name), or
    its C.S. run (``cs``: no estimation, the tracking figure the others are compared with);
    ``predictor``: the runs' ``[control] predictor`` (default: the suite's, level)."""
    from cosim.drift import (case_scores, load_suite, suite_scenario, true_loop_margins,
                             update_margins)
    from cosim.estimators.faults import FaultyEstimator, make_fault
    from cosim.loop.runner import simulate
    from cosim.plant.data import load_plant_set

    suite = load_suite()
    control = None if predictor is None else {"predictor": predictor}
    if estimator in ("cs", "default", "oracle"):
        configuration = {"cs": "cs", "default": "me", "oracle": "oracle"}[estimator]
        scenario = suite_scenario(suite, plant, reference, configuration, plant_kind="lti",
                                  control=control)
        result = simulate(scenario)
    else:
        scenario = suite_scenario(suite, plant, reference, "me", plant_kind="lti",
                                  control=control)
        fault = make_fault(estimator, load_plant_set().nominal, seed)
        result = simulate(scenario, estimator=FaultyEstimator(fault))
    margins = update_margins(scenario, result)
    figure = case_scores(result, suite.references[reference].score_from_s)["figure"]
    return {"case": f"{plant}/{reference}", "estimator": estimator, "seed": seed,
            "complete": result.complete, "figure": figure, **margins,
            "true_loop": true_loop_margins(scenario, result),
            "final_dc_gain": final_dc_gains(scenario, result)}


def final_dc_gains(scenario, result) -> dict | None:
    """The static gain b0/a0 (µm/V) of the model in use at the run's end (G0's when no update
    was made, as in C.S.) and of the true plant then; None for a run without a sample."""
    from cosim.drift import true_model_at

    if not result.models_in_use or not len(result.timeseries["t_s"]):
        return None
    _, model = result.models_in_use[-1]
    true = true_model_at(scenario, result.timeseries, len(result.timeseries["t_s"]) - 1)
    return {"model_in_use_um_per_v": model.b0 / model.a0, "true_plant_um_per_v": true.b0 / true.a0}


def with_tracking_ratio(rows: list[dict]) -> list[dict]:
    """The M.E. rows, each with ``vs_worse``: its tracking figure against the worse of its
    case's C.S. and oracle runs, as the drift suite's targets judge M.E. (figure / worse - 1;
    the square's overshoot at the scored edge, else the RMSE, after the first period)."""
    cs = {r["case"]: r["figure"] for r in rows if r["estimator"] == "cs"}
    oracle = {r["case"]: r["figure"] for r in rows if r["estimator"] == "oracle"}
    out = []
    for r in rows:
        if r["estimator"] == "cs":
            continue
        worse = max(cs[r["case"]], oracle[r["case"]])
        out.append({**r, "vs_worse": r["figure"] / worse - 1.0 if worse > 0 else 0.0})
    return out


def cells(only: set[str] | None, seeds: int) -> list[tuple[str, str, str, int]]:
    from cosim.drift import load_suite
    from cosim.estimators.faults import FAULT_NAMES

    suite = load_suite()
    out = []
    for plant in suite.plants:
        for reference in suite.references:
            if only and f"{plant}/{reference}" not in only:
                continue
            for estimator in ("cs", "default", "oracle", *FAULT_NAMES):
                for seed in range(3, 3 + (seeds if estimator in RANDOM_FAULTS else 1)):
                    out.append((plant, reference, estimator, seed))
    return out


def _failure(row: dict) -> str:
    """One failing run in words: its case, seed, largest excess and when, or that it stopped."""
    where = f"{row['case']} (seed {row['seed']}"
    if row["worst_t_s"] is not None and row["worst"] > TOLERANCE:
        where += f", {row['worst']:+.3f} at {row['worst_t_s']:.2f} s"
    return where + (")" if row["complete"] else ", stopped early)")


def true_loop_summary(loops: list[dict], weakest: dict | None) -> dict:
    """What the updates left the true stage with (:func:`cosim.drift.true_loop_margins`), over
    the runs with an update (counted): the runs where an adapted loop on the true plant was
    unstable, the runs where the adapted bank's b on it fell short, by more than the tolerance,
    of the smaller of the published bank's (C.S.) and the exact model's adapted bank's, the
    largest shortfall and where, the smallest b and where, and the largest pole radius."""
    if weakest is None:
        return {"loops": 0, "loops_unstable": 0, "loops_short": 0, "weakest_b": None,
                "weakest_b_case": None, "largest_shortfall": None,
                "largest_shortfall_case": None, "largest_radius": None}
    short = max(loops, key=lambda r: r["true_loop"]["worst_shortfall"])
    return {"loops": len(loops),
            "loops_unstable": sum(1 for r in loops if r["true_loop"]["worst_b"] <= 0.0
                                  or r["true_loop"]["worst_radius"] >= 1.0),
            "loops_short": sum(1 for r in loops
                               if r["true_loop"]["worst_shortfall"] > TOLERANCE),
            "weakest_b": weakest["true_loop"]["worst_b"], "weakest_b_case": weakest["case"],
            "largest_shortfall": short["true_loop"]["worst_shortfall"],
            "largest_shortfall_case": short["case"],
            "largest_radius": max(r["true_loop"]["worst_radius"] for r in loops)}


def summary(rows: list[dict]) -> list[dict]:
    by_estimator: dict[str, list[dict]] = {}
    for row in rows:
        by_estimator.setdefault(row["estimator"], []).append(row)
    out = []
    for estimator, group in by_estimator.items():
        failed = [r for r in group if r["worst"] > TOLERANCE or not r["complete"]]
        worst = max(group, key=lambda r: r["worst"])
        made_wrong = [r for r in group if r["worst_made_wrong"] > TOLERANCE]
        worst_tracking = max(group, key=lambda r: r["vs_worse"])
        loops = [r for r in group if r["true_loop"] is not None]
        weakest = min(loops, key=lambda r: r["true_loop"]["worst_b"], default=None)
        out.append({"estimator": estimator, "runs": len(group), "held": len(group) - len(failed),
                    "made_wrong": len(made_wrong),
                    "worst_made_wrong": max(r["worst_made_wrong"] for r in group),
                    "worst": worst["worst"], "worst_case": worst["case"],
                    "worst_seed": worst["seed"], "worst_t_s": worst["worst_t_s"],
                    "updates": sum(r["updates"] for r in group),
                    "worse_tracking": sum(1 for r in group if r["vs_worse"] > WORSE_TRACKING),
                    "worst_vs_worse": worst_tracking["vs_worse"],
                    "worst_vs_worse_case": worst_tracking["case"],
                    **true_loop_summary(loops, weakest),
                    "failed": sorted(_failure(r) for r in failed)})
    return out


def print_header(header: str) -> None:
    print(header)
    print("-" * len(header))


def print_summary(table: list[dict]) -> None:
    print("the guard's promise over the drift suite (LTI plant): largest nu-gap excess of an "
          f"update over max(b_min, before); held = excess <= {TOLERANCE:g}; tracking: runs more "
          "than 10 % worse than the worse of C.S. and the oracle, and the worst")
    header = (f"{'estimator':<12} {'held':>9} {'largest excess':>15} {'where':<26} "
              f"{'updates':>8} {'made wrong':>10} {'its largest':>11} "
              f"{'> +10 %':>8} {'worst':>9} {'where':<22}")
    print_header(header)
    for row in table:
        held = f"{row['held']}/{row['runs']}"
        where = f"{row['worst_case']}" + (f" s{row['worst_seed']}" if row["estimator"] in
                                          RANDOM_FAULTS else "")
        print(f"{row['estimator']:<12} {held:>9} {row['worst']:>+15.4f} {where:<26} "
              f"{row['updates']:>8} {row['made_wrong']:>10} {row['worst_made_wrong']:>+11.4f} "
              f"{row['worse_tracking']:>8} {100 * row['worst_vs_worse']:>+8.1f}% "
              f"{row['worst_vs_worse_case']:<22}")
    print("\nwhat the updates left the true stage with: the bank adapted to the model in use, on "
          "the true plant at each update's sample, each PI on the plant frozen there (updated: "
          "runs with an update; b: smallest generalized stability margin of the "
          "bank, continuous time; short: b below the smaller of the published bank's (C.S.) "
          f"and the exact model's bank's b on that plant by > {TOLERANCE:g}; radius: largest "
          "closed-loop pole magnitude at T)")
    header = (f"{'estimator':<12} {'updated':>8} {'unstable':>9} {'short':>6} "
              f"{'largest shortfall':>18} "
              f"{'where':<24} {'smallest b':>11} {'where':<24} {'largest radius':>15}")
    print_header(header)
    for row in table:
        if row["weakest_b"] is None:
            print(f"{row['estimator']:<12} (no update)")
            continue
        print(f"{row['estimator']:<12} {row['loops']:>8} {row['loops_unstable']:>9} "
              f"{row['loops_short']:>6} "
              f"{row['largest_shortfall']:>+18.4f} {row['largest_shortfall_case']:<24} "
              f"{row['weakest_b']:>11.4f} {row['weakest_b_case']:<24} "
              f"{row['largest_radius']:>15.4f}")
    for row in table:
        if row["failed"]:
            print(f"\n{row['estimator']}: fails on {len(row['failed'])}:")
            for line in row["failed"]:
                print(f"  {line}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    parser.add_argument("--seeds", type=int, default=3,
                        help="seeds of each random fault (noise, jumps), from 3 (default 3)")
    parser.add_argument("--only", default=None, help="comma-separated cases plant/reference")
    parser.add_argument("--predictor", choices=("level", "incremental"), default=None,
                        help="[control] predictor of every run (default: the suite's, level)")
    parser.add_argument("--json", default=None, help="also write every run's figures here")
    args = parser.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None
    todo = cells(only, args.seeds)
    if not todo:
        print(f"bench_guard: no drift case matches --only {args.only}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(run_cell, *cell, args.predictor) for cell in todo]
        for n, future in enumerate(as_completed(futures), 1):
            row = future.result()
            rows.append(row)
            print(f"[{n}/{len(todo)}] {row['case']} {row['estimator']} (seed {row['seed']}): "
                  f"{row['worst']:+.4f}", file=sys.stderr, flush=True)
    cs_rows = sorted((r for r in rows if r["estimator"] == "cs"), key=lambda r: r["case"])
    rows = sorted(with_tracking_ratio(rows), key=lambda r: (r["estimator"], r["case"], r["seed"]))
    table = summary(rows)
    predictor = f", {args.predictor} predictor" if args.predictor else ""
    print(f"bench_guard: {len(rows)} runs in {time.perf_counter() - started:.0f} s{predictor}")
    print_summary(table)
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": table, "runs": rows, "cs": cs_rows},
                                              indent=1))
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_guard.py"))
