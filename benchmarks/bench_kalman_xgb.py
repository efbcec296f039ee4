"""The XGBoost-corrected Kalman filter (``kalman_xgb``) against the filter alone (``kalman``) and
the oracle, on the drift suite and the study's scenarios, each figure measured here.

Per drift case: the figure after the reference's first period (square: overshoot at the second
rising edge; others: RMSE) with C.S., M.E. + C.S. with each estimator, and the oracle; the
targets of ``benchmarks/bench_drift.py`` for each estimator; and where ``kalman_xgb`` is better
or worse than ``kalman`` by more than ``--margin`` (default 1 %).  Then the study's scenarios as
shipped (whole-run figures), target M.E. + C.S. within 1 % of C.S.

With ``--held-out N``: N closed-loop cases drawn as the training cases are but with seed 1 (the
shipped trees were trained on seed 0's; none is close to a drift-suite case), each run with the
filter alone and with the correction at each ``--fusion-scale`` (R multiplied by it; 1 = as
shipped), scored after the reference's first period; mean and median log ratio to the filter.
Last, the cost of ``update`` per sample of each estimator (min of 3 passes over 20,000 samples).

    python benchmarks/bench_kalman_xgb.py [--plant lti|fmu] [--margin 0.01] [--json PATH]
                                          [--skip-study] [--latency-only] [--held-out N]
                                          [--fusion-scale 1 [2 ...]] [--skip-suite]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's cosim
sys.path.insert(0, str(Path(__file__).resolve().parent))

ESTIMATORS = ("kalman", "kalman_xgb")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=("fmu", "lti"), default="lti")
    parser.add_argument("--margin", type=float, default=0.01,
                        help="relative difference that counts as better / worse (0.01)")
    parser.add_argument("--json", default=None, help="also write both drift documents here")
    parser.add_argument("--skip-study", action="store_true")
    parser.add_argument("--latency-only", action="store_true")
    parser.add_argument("--held-out", type=int, default=0, metavar="N",
                        help="also run N held-out drawn closed-loop cases (seed 1)")
    parser.add_argument("--fusion-scale", type=float, nargs="+", default=[1.0],
                        help="scales of R for the held-out cases (1 = as shipped)")
    parser.add_argument("--skip-suite", action="store_true", help="only the held-out cases")
    args = parser.parse_args(argv)
    if args.latency_only:
        latency()
        return 0
    if args.held_out:
        held_out(args.held_out, args.fusion_scale, args.margin)
    if args.skip_suite:
        return 0
    from bench_drift import STUDY_TOLERANCE, study_rows

    from cosim.drift import load_suite, run_suite

    start = time.perf_counter()
    suite = load_suite()
    docs = {name: run_suite(suite, name, args.plant) for name in ESTIMATORS}
    base, new = (docs[name]["cases"] for name in ESTIMATORS)
    print(f"drift suite ({args.plant} plant), figures after the first period; kalman_xgb against "
          f"kalman: better / worse = more than {100 * args.margin:g} % apart\n")
    print("| case | figure | C.S. | kalman | kalman_xgb | oracle | xgb vs kalman | "
          "updates kalman / xgb |")
    print("|---|---|---|---|---|---|---|---|")
    better, worse = [], []
    for case, c in base.items():
        x = new[case]
        k_fig, x_fig = c["me"]["figure"], x["me"]["figure"]
        change = x_fig / k_fig - 1.0 if k_fig > 0 else 0.0
        if change < -args.margin:
            better.append(case)
        elif change > args.margin:
            worse.append(case)
        unit = "overshoot %" if c["figure_name"] == "overshoot_steady_pct" else "RMSE um"
        print(f"| {case} | {unit} | {c['cs']['figure']:.4g} | {k_fig:.4g} | {x_fig:.4g} | "
              f"{c['oracle']['figure']:.4g} | {100 * change:+.1f} % | "
              f"{c['me']['model_updates']} / {x['me']['model_updates']} |")
    print()
    for name in ESTIMATORS:
        s = docs[name]["summary"]
        print(f"{name}: recovery >= 80 % where the oracle gains >= 10 %: {s['recovery_met']} of "
              f"{s['recovery_cases']}; within 2 % of the worse of C.S. and the oracle: "
              f"{s['worse_met']} of {s['cases']}; missed: {', '.join(s['failures']) or 'none'}")
    print(f"kalman_xgb better than kalman on {len(better)} cases: {', '.join(better) or 'none'}")
    print(f"kalman_xgb worse than kalman on {len(worse)} cases: {', '.join(worse) or 'none'}")
    if args.json:
        Path(args.json).write_text(json.dumps(docs, indent=2, sort_keys=True) + "\n")
    if not args.skip_study:
        print("\nthe study's scenarios as shipped (whole-run figures; square: overshoot % of the "
              "first edge, others RMSE um):\n")
        print("| scenario | C.S. | kalman | kalman_xgb | oracle | kalman_xgb vs C.S. | within 1 % |")
        print("|---|---|---|---|---|---|---|")
        plant = None if args.plant == "fmu" else args.plant
        rows = {name: study_rows(plant, name) for name in ESTIMATORS}
        met = 0
        for (name, _, cs, me_k, oracle, _), (_, _, _, me_x, _, _) in zip(*rows.values()):
            ok = me_x / cs - 1 <= STUDY_TOLERANCE
            met += ok
            print(f"| {name} | {cs:.4g} | {me_k:.4g} | {me_x:.4g} | {oracle:.4g} | "
                  f"{100 * (me_x / cs - 1):+.2f} % | {'yes' if ok else 'NO'} |")
        print(f"\nkalman_xgb within 1 % of C.S. on the study's scenarios: {met} of {len(rows['kalman'])}")
    latency()
    print(f"\n({time.perf_counter() - start:.0f} s)")
    return 0


def held_out(n_cases: int, scales, margin: float) -> None:
    """The filter against the correction on drawn cases that neither the training nor the
    suite holds."""
    import numpy as np

    from cosim.drift import case_scores
    from cosim.estimators.kalman_xgb import KalmanXgbEstimator
    from cosim.estimators.kalman_xgb_training import draw_cases
    from cosim.estimators.registry import KALMAN_ONNX, KALMAN_XGB_ONNX
    from cosim.loop.runner import estimation_noise_std_um, simulate
    from cosim.loop.scenario import parse_scenario

    figures = []
    for doc in draw_cases(n_cases, seed=1):
        scenario = parse_scenario(doc, doc["name"], Path("."))
        ref = doc["reference"]
        score_from_s = {"square": ref.get("first_rise_s", 0.0) + ref.get("period_s", 0.0),
                        "ramp": 1.0}.get(ref["kind"], 1.0 / ref.get("frequency_hz", 1.0))
        row = []
        for scale in (None, *scales):
            estimator = KalmanXgbEstimator(KALMAN_ONNX, None if scale is None else KALMAN_XGB_ONNX,
                                           noise_std_um=estimation_noise_std_um(scenario))
            if scale is not None:
                estimator._residual = estimator._residual * scale
            row.append(case_scores(simulate(scenario, estimator=estimator), score_from_s)["figure"])
        figures.append(row)
    ratio = np.log(np.maximum(np.array(figures)[:, 1:], 1e-9)
                   / np.maximum(np.array(figures)[:, :1], 1e-9))
    print(f"held-out drawn cases (seed 1, {n_cases} cases), kalman_xgb against kalman after the "
          "first period:")
    for j, scale in enumerate(scales):
        r = ratio[:, j]
        print(f"  R x {scale:g}: mean log ratio {r.mean():+.4f}, median {np.median(r):+.4f}; "
              f"better by > {100 * margin:g} % on {int(np.sum(r < np.log1p(-margin)))}, worse on "
              f"{int(np.sum(r > np.log1p(margin)))}")
    print()


def latency(samples: int = 20_000, passes: int = 3) -> None:
    """Per-sample cost of ``update`` (the filter runs once a block of 10, the trees too)."""
    import numpy as np

    from cosim.estimators.registry import make_estimator

    rng = np.random.default_rng(0)
    y_um = np.cumsum(rng.normal(0.0, 0.01, samples))
    v_volt = rng.normal(0.0, 1.0, samples)
    print()
    for name in ESTIMATORS:
        best = []
        for _ in range(passes):
            estimator = make_estimator(name)
            update = estimator.update
            started = time.perf_counter()
            for k in range(samples):
                update(float(y_um[k]), float(v_volt[k]))
            best.append((time.perf_counter() - started) / samples * 1e6)
        print(f"{name}: update {min(best):.1f} us per sample (min of {passes} x {samples})")


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_kalman_xgb.py"))
