"""What running a foreign plant FMU in its own process costs (not a test).

    python benchmarks/bench_isolated.py                 # ~10 s
    python benchmarks/bench_isolated.py --steps 20000 --repeats 5

A scenario's ``plant.fmu_path`` is a foreign FMU: its code runs in a child process
(``cosim.fmu.isolated.IsolatedFmuPlant``), one round trip over a pipe a step, so that a crash
or a hang of that code ends the run with a message instead of taking the toolchain with it.
Printed, for the toolchain's own plant FMU given as such a file and run both ways on the same
inputs (a 2 Hz sine of voltage, the study's plant redraw every 0.5 s):

* the start: from the call to the first sample ready (the child's interpreter, the FMU's
  inspection, extraction and instantiation), against the in-process ``FmuPlant``'s;
* the median µs a step (wall time; the median of ``--repeats`` runs of ``--steps`` steps) and
  the difference, the price of the isolation;
* the largest difference of y between the two (they run the same FMU: 0).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's cosim


def _config():
    from cosim.plant.data import load_plant_set
    from cosim.plant.interface import PlantConfig

    return PlantConfig(plants=load_plant_set().identified, switch_period_s=0.5, switch_seed=1)


def _run(make_plant, steps: int, dt_s: float = 1e-3) -> tuple[float, float, list[float]]:
    """``(start s, µs a step, y)`` of one run of ``steps`` steps."""
    start = time.perf_counter()
    plant = make_plant()
    try:
        started_s = time.perf_counter() - start
        ys = []
        begin = time.perf_counter()
        for k in range(steps):
            plant.step(math.sin(2 * math.pi * 2.0 * k * dt_s), dt_s)
            ys.append(plant.read_values()[0])
        per_step_us = (time.perf_counter() - begin) / steps * 1e6
    finally:
        plant.close()
    return started_s, per_step_us, ys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="steps a run (default 5000)")
    parser.add_argument("--repeats", type=int, default=3, help="runs each way (default 3)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error("--steps and --repeats must be at least 1")

    from cosim.fmu.build import ensure_plant_fmu
    from cosim.fmu.isolated import IsolatedFmuPlant
    from cosim.fmu.plant import FmuPlant

    fmu = ensure_plant_fmu()
    config = _config()
    ways = {"in process (FmuPlant)": lambda: FmuPlant(config, fmu_path=fmu),
            "own process (IsolatedFmuPlant)": lambda: IsolatedFmuPlant(config, fmu)}
    runs = {name: [_run(make, args.steps) for _ in range(args.repeats)]
            for name, make in ways.items()}
    print(f"plant FMU, {args.steps} steps of 1 ms, median of {args.repeats} runs\n")
    print("| plant | start (s) | µs a step |")
    print("|---|---|---|")
    medians = {}
    for name, results in runs.items():
        start_s = statistics.median(r[0] for r in results)
        step_us = statistics.median(r[1] for r in results)
        medians[name] = step_us
        print(f"| {name} | {start_s:.2f} | {step_us:.1f} |")
    inside, outside = medians.values()
    (first, *_), (second, *_) = runs.values()
    y_diff = max(abs(a - b) for a, b in zip(first[2], second[2]))
    print(f"\nthe isolation costs {outside - inside:.1f} µs a step ({outside / inside:.1f}× the "
          f"in-process step); largest |Δy| between the two: {y_diff:.3g} µm")
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_isolated.py"))
