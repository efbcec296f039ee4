"""What a dither buys the estimator and what it costs in tracking (not a test).

    python benchmarks/bench_dither.py                       # ~2-4 min on the in-process plant
    python benchmarks/bench_dither.py --levels 0 0.005      # some dither levels, um

``[estimation] dither_um`` adds a random binary sequence (+/- dither_um, a new level every
sample) to the reference the loop follows; every figure is still scored against the reference
without it.  For each level this runs the drift suite (scenarios/drift/suite.toml: C.S. without
dither, M.E. + C.S. with the default estimator and oracle M.E. + C.S., both with the dither) and
prints:

* the suite's targets at that level (recovery of the oracle's gain, never > 2 % worse than the
  worse of C.S. and the oracle: the oracle here also carries the dither, so the target asks
  whether the estimator uses the excitation as well as a perfect model would);
* the dither's own cost in tracking: the oracle's figure with the dither against the oracle's
  without it (a perfect model, so what is left is the dither itself), median and worst case;
* what it buys: M.E.'s figure against M.E. without dither, median and best/worst case;
* the study's redraw (plants.study) with Cpre at 2 Hz on redraw seeds 1-10: M.E. + C.S. + Cpre
  steady RMSE (t >= 1 s) as a % of C.S.'s (no Cpre, no estimation) on the same seed, the
  worst seed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

DEFAULT_LEVELS_UM = (0.0, 0.002, 0.005, 0.01, 0.02)
SEEDS = tuple(range(1, 11))


def suite_figures(suite, level_um: float) -> dict:
    """{case: {cs, me, oracle}} figures of the suite with the dither on M.E. and the oracle."""
    from cosim.drift import CONFIGURATIONS, case_scores, suite_scenario
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import with_overrides

    figures = {}
    for plant in suite.plants:
        for ref in suite.references:
            row = {}
            for configuration in CONFIGURATIONS:
                scenario = suite_scenario(suite, plant, ref, configuration, plant_kind="lti")
                if configuration != "cs" and level_um > 0.0:
                    scenario = with_overrides(scenario, {"estimation.dither_um": level_um})
                scores = case_scores(simulate(scenario), suite.references[ref].score_from_s)
                row[configuration] = scores["figure"]
            figures[f"{plant}/{ref}"] = row
    return figures


def redraw_worst_pct(level_um: float) -> tuple[float, int]:
    """Worst M.E. + C.S. + Cpre steady RMSE over C.S. (%) on redraw seeds 1-10, sine 2 Hz."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    base = load_scenario(SCENARIOS_DIR / "sine2_me_cs_cpre.toml")
    worst, worst_seed = -1.0, 0
    for seed in SEEDS:
        common = {"plant.kind": "lti", "plant.switch_seed": seed, "outputs.plot": False}
        cs = with_overrides(base, {**common, "estimation.enabled": False,
                                   "precompensator.enabled": False})
        me = with_overrides(base, {**common, "estimation.dither_um": level_um})
        pct = (100.0 * simulate(me).metrics["rmse_steady_um"]
               / simulate(cs).metrics["rmse_steady_um"])
        if pct > worst:
            worst, worst_seed = pct, seed
    return worst, worst_seed


def targets(figures: dict) -> tuple[int, int, int, int]:
    """(recovery met, recovery cases, worse met, cases) of the suite's targets."""
    from cosim.drift import case_verdict

    verdicts = [case_verdict(f["cs"], f["me"], f["oracle"]) for f in figures.values()]
    applies = [v for v in verdicts if v["recovery_target_applies"]]
    return (sum(1 for v in applies if v["recovery_met"]), len(applies),
            sum(1 for v in verdicts if v["worse_met"]), len(verdicts))


def misses(figures: dict) -> list[str]:
    """The cases that miss "never more than 2 % worse than the worse of C.S. and the oracle"."""
    from cosim.drift import case_verdict

    return [case for case, f in figures.items()
            if not case_verdict(f["cs"], f["me"], f["oracle"])["worse_met"]]


def cost_summary(figures: dict, baseline: dict, configuration: str) -> dict:
    """Added error against the same configuration without dither: RMSE cases in nm, square
    cases in overshoot percentage points; median and worst, and the cases better / worse by
    more than 10 %."""
    rmse_nm, square_pp, better, worse = [], [], [], []
    for case, row in figures.items():
        now, before = row[configuration], baseline[case][configuration]
        (square_pp if case.endswith("/square") else rmse_nm).append(
            now - before if case.endswith("/square") else 1e3 * (now - before))
        if before > 0 and now < 0.9 * before:
            better.append(case)
        elif before > 0 and now > 1.1 * before:
            worse.append(case)
    return {"rmse_nm": rmse_nm, "square_pp": square_pp, "better": better, "worse": worse}


def main() -> int:
    from cosim.drift import load_suite

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--levels", type=float, nargs="+", default=DEFAULT_LEVELS_UM,
                        help="dither levels, um (0 is always run as the baseline)")
    args = parser.parse_args()
    levels = sorted({0.0, *args.levels})
    suite = load_suite()
    start = time.perf_counter()
    baseline = None
    rows = []
    for level_um in levels:
        print(f"  running dither {level_um:g} um ...", file=sys.stderr, flush=True)
        figures = suite_figures(suite, level_um)
        baseline = baseline or figures
        rows.append((level_um, figures, redraw_worst_pct(level_um)))
    print("dither_um | recovery met | worse met | oracle: added steady RMSE nm (median / worst)"
          ", square overshoot pp (worst) | M.E.: cases >10 % better / worse than without "
          "dither | redraw sine2+Cpre worst seed, % of C.S.")
    for level_um, figures, (worst_pct, worst_seed) in rows:
        recovered, recovery_cases, worse_met, cases = targets(figures)
        oracle = cost_summary(figures, baseline, "oracle")
        me = cost_summary(figures, baseline, "me")
        print(f"{level_um:9.4g} | {recovered:>5}/{recovery_cases:<6} | {worse_met:>3}/{cases:<5} | "
              f"{statistics.median(oracle['rmse_nm']):+.2f} / {max(oracle['rmse_nm']):+.2f} nm, "
              f"{max(oracle['square_pp']):+.3f} pp | {len(me['better'])} / {len(me['worse'])} | "
              f"{worst_pct:.2f} % (seed {worst_seed})", flush=True)
    for level_um, figures, _ in rows:
        print(f"dither {level_um:g} um, over 2 % worse than the worse of C.S. and the oracle: "
              f"{', '.join(misses(figures)) or '-'}")
    for level_um, figures, _ in rows[1:]:
        me = cost_summary(figures, baseline, "me")
        print(f"dither {level_um:g} um, M.E. better by > 10 %: {', '.join(me['better']) or '-'};"
              f" worse by > 10 %: {', '.join(me['worse']) or '-'}")
    print(f"({time.perf_counter() - start:.0f} s; figures as in benchmarks/bench_drift.py: "
          "overshoot after the second rising edge for the square, steady RMSE otherwise)")
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_dither.py"))
