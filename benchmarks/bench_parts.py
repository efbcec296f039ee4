"""Cost of the toolchain's small parts, one call each (median of repeats; not a test).

    python benchmarks/bench_parts.py

Prints: plant FMU build time (FMI 2 and 3), a step + read of the in-process plant, of
``FmuPlant`` and of the FMI 3 FMU through fmpy's ``FMU3Slave``; the fast and the exact nu-gap;
the on-line controller adaptation and pre-compensator design.  The machine is shared: figures
move by tens of percent between runs.
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

REPEATS = 7


def per_call_us(function, calls: int) -> float:
    """Median over REPEATS of the mean µs per call of ``calls`` calls."""
    samples = []
    for _ in range(REPEATS):
        start = time.perf_counter()
        for _ in range(calls):
            function()
        samples.append((time.perf_counter() - start) / calls * 1e6)
    return statistics.median(samples)


def build_seconds(out_dir: Path, fmi_version: int) -> tuple[float, Path]:
    from cosim.fmu.build import build_plant_fmu

    start = time.perf_counter()
    fmu = build_plant_fmu(out_dir / f"v{fmi_version}", fmi_version=fmi_version)
    return time.perf_counter() - start, fmu


def plant_step_us(plant, calls: int = 5000) -> float:
    def one():
        plant.read()
        plant.step(1.0, 1e-3)

    return per_call_us(one, calls)


def fmu3_step_us(fmu: Path, calls: int = 5000) -> float:
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Slave

    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    slave = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(fmu)),
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="bench")
    slave.instantiate()
    slave.enterInitializationMode()
    slave.exitInitializationMode()
    clock = [0.0]

    def one():
        slave.setFloat64([vr["v"]], [1.0])
        slave.doStep(clock[0], 1e-3)
        clock[0] += 1e-3
        slave.getFloat64([vr["y"], vr["y_true"]])

    try:
        return per_call_us(one, calls)
    finally:
        slave.terminate()
        slave.freeInstance()


def main() -> int:
    from cosim.design.adaptation import adapt_pi
    from cosim.plant.interface import PlantConfig
    from cosim.design.inputs import load_design_inputs
    from cosim.fmu.plant import FmuPlant
    from cosim.design.gap import nugap, nugap_second_order
    from cosim.plant.lti import LtiPlant
    from cosim.plant.data import load_plant_set
    from cosim.design.precompensator import design_precompensator

    plants = load_plant_set()
    nominal, g2 = plants.nominal, plants.by_index(2)
    kp, ki = load_design_inputs().published_bank()
    config = PlantConfig(plants=plants.identified, switch_period_s=0.5, switch_seed=1)
    rng = np.random.default_rng(0)
    scale = 1.0 + rng.uniform(-0.2, 0.2, size=(4, 10_000))
    coeffs = [c * s for c, s in zip((nominal.b1, nominal.b0, nominal.a1, nominal.a0), scale)]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        t2, fmu2 = build_seconds(Path(tmp), 2)
        t3, fmu3 = build_seconds(Path(tmp), 3)
        rows += [("plant FMU build, FMI 2 (render, cc, package, validate)", t2 * 1e6),
                 ("plant FMU build, FMI 3", t3 * 1e6)]
        with LtiPlant(config) as lti:
            rows.append(("LtiPlant read + step", plant_step_us(lti)))
        with FmuPlant(config, fmu_path=fmu2) as fmu_plant:
            rows.append(("FmuPlant (FMI 2, fmpy ctypes) read + step", plant_step_us(fmu_plant)))
        rows.append(("FMI 3 FMU via fmpy FMU3Slave set + doStep + get", fmu3_step_us(fmu3)))
    rows += [
        ("nugap_second_order, one plant",
         per_call_us(lambda: nugap_second_order(g2.b1, g2.b0, g2.a1, g2.a0, nominal), 500)),
        ("nugap_second_order, 10,000 plants", per_call_us(
            lambda: nugap_second_order(*coeffs, nominal), 1)),
        ("nugap (exact, refined), one pair", per_call_us(lambda: nugap(g2, nominal), 5)),
        ("adapt_pi (closed form), one PI",
         per_call_us(lambda: adapt_pi(kp[0], ki[0], nominal, g2), 20_000)),
        ("design_precompensator, one (C, f)",
         per_call_us(lambda: design_precompensator(nominal, kp[0], ki[0], 2.0), 20_000)),
    ]
    print(f"bench_parts: median of {REPEATS} repeats, {os.cpu_count()} CPUs (shared: noisy)")
    width = max(len(name) for name, _ in rows)
    for name, us in rows:
        if us >= 1e5:
            figure = f"{us / 1e6:.2f} s"
        elif us >= 1e3:
            figure = f"{us / 1e3:.1f} ms"
        else:
            figure = f"{us:.1f} µs" if us >= 1 else f"{us:.2f} µs"
        print(f"{name:<{width}}  {figure}")
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_parts.py"))
