"""Sweep throughput: cases per second on 1 and 2 workers, local processes and Dask, in one run.

Runs the same sweep of ``--cases`` cases (default 200: the study's square wave on the in-process
LTI plant with C.S., a random redraw seed and sensor noise per case) four times, each into a
fresh folder: local processes with 1 and 2 workers, Dask LocalCluster with 1 and 2 workers.
Prints, for each, the wall time including the executor's start-up and the cases per second, the
mean number of cases in flight, and the CPU share a case got (its worker's CPU time over its wall
time: well below 1 means other jobs compete for the cores), then the scaling ratio (2 workers /
1 worker) of each executor; the target on a 2-core machine is >= 1.6.  It also checks that the
four ``cases.csv`` are identical.

    python benchmarks/bench_sweep.py [--cases 200] [--duration 2.0]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from cosim import sweep
from cosim.sweep.executors import make_executor

SWEEP_TEMPLATE = """
name = "bench"
base = "base.toml"
plant = "lti"
seed = 7
count = {count}

[random]
"plant.switch_seed" = {{integers = [0, 2147483647]}}
"plant.noise_std_um" = {{uniform = [0.0, 0.005]}}
"""

BASE_TEMPLATE = """
name = "bench_square"
duration_s = {duration}
[reference]
kind = "square"
period_s = {period}
first_rise_s = {rise}
[plant]
switch_period_s = 0.5
[control]
mode = "switching"
[outputs]
plot = false
"""


def run_once(spec, cases, out_dir: Path, workers: int | None, dask: str | None) -> dict:
    """Wall times (s) of one sweep: with the executor's start-up and stop, and the cases alone."""
    start = time.perf_counter()
    with make_executor(workers=workers, dask=dask) as executor:
        ready = time.perf_counter()
        outcome = sweep.run_sweep(cases, out_dir, executor, progress=False)
        done = time.perf_counter()
    stopped = time.perf_counter()
    sweep.write_results(spec, cases, outcome.records, out_dir)
    runs = [r["execution"] for r in outcome.records.values()]
    span_s = (max(r["started_unix_s"] + r["elapsed_s"] for r in runs)
              - min(r["started_unix_s"] for r in runs))
    return {"total_s": stopped - start, "cases_s": done - ready, "failed": outcome.n_failed,
            "executed": outcome.n_executed,
            # cases in flight at once: sum of case wall times over the span they cover
            "concurrency": sum(r["elapsed_s"] for r in runs) / span_s,
            # CPU share a case got: its worker's CPU time over its wall time (1 = a free core)
            "cpu_share": sum(r["cpu_s"] for r in runs) / sum(r["elapsed_s"] for r in runs)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=200)
    parser.add_argument("--duration", type=float, default=2.0, help="seconds simulated a case")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        folder = Path(tmp)
        (folder / "base.toml").write_text(BASE_TEMPLATE.format(
            duration=args.duration, period=args.duration, rise=args.duration / 4))
        (folder / "bench.toml").write_text(SWEEP_TEMPLATE.format(count=args.cases))
        spec = sweep.load_sweep(folder / "bench.toml")
        cases = sweep.resolve_cases(spec)
        print(f"sweep of {len(cases)} cases, {args.duration:g} s simulated each, "
              f"{len(os.sched_getaffinity(0))} usable CPUs")
        runs = {}
        for label, workers, dask in (("local 1", 1, None), ("local 2", 2, None),
                                     ("dask 1", None, "local:1"), ("dask 2", None, "local:2")):
            out_dir = folder / label.replace(" ", "_")
            runs[label] = run_once(spec, cases, out_dir, workers, dask)
            runs[label]["csv"] = (out_dir / "cases.csv").read_bytes()
            r = runs[label]
            print(f"{label:8s} total {r['total_s']:7.2f} s  {len(cases) / r['total_s']:6.2f} cases/s"
                  f"   (cases only {r['cases_s']:7.2f} s, {len(cases) / r['cases_s']:6.2f} cases/s)"
                  f"   failed {r['failed']}   in flight {r['concurrency']:.2f}"
                  f"   CPU share a case {r['cpu_share']:.2f}")
            sys.stdout.flush()
        for kind in ("local", "dask"):
            one, two = runs[f"{kind} 1"], runs[f"{kind} 2"]
            print(f"{kind}: 2 workers / 1 worker = {one['total_s'] / two['total_s']:.2f} "
                  f"(cases only {one['cases_s'] / two['cases_s']:.2f}); target >= 1.6")
        identical = len({r["csv"] for r in runs.values()}) == 1
        print(f"cases.csv identical across the four runs: {identical}")
    return 0 if identical else 1


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_sweep.py"))
