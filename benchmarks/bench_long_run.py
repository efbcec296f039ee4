"""Long run: a 10-minute simulated M.E. + C.S. run (600,000 steps) -- memory growth and drift.

The shipped ``scenarios/sine2_me_cs.toml`` (the 2 Hz sine, M.E. + C.S. with the file's
estimator, the default Kalman filter, and the true plant redrawn every 0.5 s) is run for
``--steps`` master steps (default 600,000 = 10 minutes at T = 1 ms) on the plant FMU, through
:func:`cosim.loop.master.run_master`. The plant handed to the master is a
:class:`ShadowedPlant`: the FMU, plus the in-process :class:`cosim.plant.lti.LtiPlant` of the
same configuration stepped with the same voltage, so that every sample compares the two.

Figures:

- **drift**: the largest |y_true(FMU) - y_true(LTI)| and |y(FMU) - y(LTI)| (µm) over the run and
  in each tenth of it, relative to max(1 µm, |y_true|), and the count of samples whose active
  plant differs; the bound is 1e-9 relative and no growth from the first tenth to the last;
- **memory**: Python heap traced by ``tracemalloc`` (every 1000 steps) and the process RSS.  The
  master allocates its record (every signal, every sample) before the first step, so it is not
  growth; its list of the models in use grows by one entry per accepted estimate (recording).
  The growth from the warm-up checkpoint (``--warmup`` steps, default 10,000: the estimator's
  window is full) to the end is split into the recording and everything else (the components:
  plant adapter, estimator, guard, supervisor, adaptation), whose bound is stated by
  ``--bound-kib`` (default 256 KiB). The recording is what ``cosim/loop/master.py`` allocated
  plus the models the record keeps, which the guard allocated when it built them (the growth
  at the lines of ``_from_log``, where the physical guard builds the models it passes; under
  the ``nugap`` guard the record keeps the estimator's own models, and they count as
  components).  Both snapshots follow a ``gc.collect()``; this script's own probe lists are
  left out.

  Without tracemalloc (``--no-tracemalloc``) the RSS growth after warm-up is held to
``--rss-bound-kib`` (default 4 MiB: the allocator's noise) once the record's zero-initialised
pages, which become resident only as the master writes them, are subtracted.

    python benchmarks/bench_long_run.py [--steps 600000] [--warmup 10000] [--no-tracemalloc]
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import resource
import sys
import time
import tracemalloc
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCENARIO_NAME = "sine2_me_cs.toml"
DEFAULT_BOUND_KIB = 256.0
DEFAULT_RSS_BOUND_KIB = 4 * 1024.0
DRIFT_BOUND_REL = 1e-9


def rss_kib() -> float:
    """Current resident set size of this process, KiB (from /proc; peak RSS elsewhere)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as handle:
            pages = int(handle.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1024.0
    except (OSError, ValueError):
        return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


@dataclass
class DriftStats:
    """Running maxima of the FMU-vs-LTI differences (no per-sample storage)."""

    chunk_steps: int
    max_abs_true_um: float = 0.0
    max_abs_measured_um: float = 0.0
    max_rel_true: float = 0.0
    index_mismatches: int = 0
    samples: int = 0
    chunk_max_rel: list[float] = field(default_factory=list)

    def add(self, fmu, lti) -> None:
        d_true = abs(fmu.y_true_um - lti.y_true_um)
        d_meas = abs(fmu.y_um - lti.y_um)
        rel = d_true / max(1.0, abs(lti.y_true_um))
        if not (d_true <= self.max_abs_true_um):  # also catches NaN
            self.max_abs_true_um = d_true
        if not (d_meas <= self.max_abs_measured_um):
            self.max_abs_measured_um = d_meas
        if not (rel <= self.max_rel_true):
            self.max_rel_true = rel
        if fmu.active_index != lti.active_index:
            self.index_mismatches += 1
        chunk = self.samples // self.chunk_steps
        if chunk == len(self.chunk_max_rel):
            self.chunk_max_rel.append(0.0)
        if not (rel <= self.chunk_max_rel[chunk]):
            self.chunk_max_rel[chunk] = rel
        self.samples += 1


class ShadowedPlant:
    """A :class:`cosim.plant.interface.Plant`: the FMU, shadowed by the LTI plant for comparison.

    ``read`` returns the FMU's sample (the loop runs on the FMU) after comparing it with the LTI
    plant's; ``step`` steps both with the same held voltage (V) and step (s).
    """

    def __init__(self, fmu, lti, drift: DriftStats):
        self.fmu, self.lti, self.drift = fmu, lti, drift

    def read(self):
        sample = self.fmu.read()
        self.drift.add(sample, self.lti.read())
        return sample

    def step(self, v_volt: float, dt_s: float) -> None:
        self.fmu.step(v_volt, dt_s)
        self.lti.step(v_volt, dt_s)

    def close(self) -> None:
        self.fmu.close()
        self.lti.close()


class MemoryProbe:
    """The master's progress hook (``update(n)`` every 1000 steps): samples memory.

    At ``warmup_steps`` it takes a tracemalloc snapshot (when tracing), the baseline of the
    growth figures.
    """

    def __init__(self, warmup_steps: int, trace: bool):
        self.steps = 0
        self.warmup_steps = warmup_steps
        self.trace = trace
        self.baseline = None
        self.traced_kib: list[tuple[int, float]] = []
        self.rss: list[tuple[int, float]] = []

    def update(self, n: int) -> None:
        self.steps += n
        if self.trace:
            self.traced_kib.append((self.steps, tracemalloc.get_traced_memory()[0] / 1024.0))
        self.rss.append((self.steps, rss_kib()))
        if self.steps == self.warmup_steps and self.trace:
            gc.collect()  # garbage in reference cycles awaiting collection is not growth
            self.baseline = tracemalloc.take_snapshot()


def build_loop(steps: int, scenarios_dir: Path, estimator: str | None):
    """(scenario, controller, estimator, guard, reference, nominal, fmu, lti) for ``steps``.

    The same assembly as :func:`cosim.loop.runner.simulate`, from the runner's builders, except that
    both plants are made (the runner makes one).
    """
    from cosim.design.inputs import load_design_inputs
    from cosim.plant.data import load_plant_set
    from cosim.loop.runner import (make_controller, make_estimator_and_guard, make_plant,
                              plant_config)
    from cosim.loop.scenario import load_scenario, with_overrides

    base = load_scenario(Path(scenarios_dir) / SCENARIO_NAME)
    overrides = {"duration_s": steps * base.sample_time_s, "outputs.plot": False}
    if estimator is not None:
        overrides["estimation.estimator"] = estimator
    scenario = with_overrides(base, overrides)
    plant_set = load_plant_set()
    nominal = plant_set.nominal
    kp, ki = load_design_inputs().published_bank()
    controller = make_controller(scenario, nominal, kp, ki)
    est, guard = make_estimator_and_guard(scenario, nominal)
    t_s = np.arange(scenario.step_count + controller.lookahead_samples) * scenario.sample_time_s
    reference = np.ascontiguousarray(scenario.reference.samples(t_s), dtype=float)
    config = plant_config(scenario, plant_set.identified)
    fmu = make_plant(with_overrides(scenario, {"plant.kind": "fmu"}), config)
    lti = make_plant(with_overrides(scenario, {"plant.kind": "lti"}), config)
    return scenario, controller, est, guard, reference, nominal, fmu, lti


def long_run(steps: int, warmup_steps: int = 10_000, trace: bool = True,
             scenarios_dir: Path | None = None, estimator: str | None = None) -> dict:
    """Run the M.E. + C.S. loop for ``steps`` samples; return the drift and memory figures.

    Parameters
    ----------
    steps : int
        Master steps (T = the scenario's, 1 ms).
    warmup_steps : int
        Baseline of the memory growth (a multiple of 1000, below ``steps``).
    trace : bool
        Trace the Python heap with tracemalloc (slower; RSS is always sampled).
    scenarios_dir : Path, optional
        Folder of ``sine2_me_cs.toml`` (default: the shipped scenarios).
    estimator : str, optional
        Override of ``estimation.estimator``.
    """
    from cosim.loop.master import run_master
    from cosim.paths import SCENARIOS_DIR

    if warmup_steps % 1000 or not 0 < warmup_steps < steps:
        raise ValueError("warmup_steps must be a positive multiple of 1000 below steps")
    scenario, controller, est, guard, reference, nominal, fmu, lti = build_loop(
        steps, scenarios_dir or SCENARIOS_DIR, estimator)
    drift = DriftStats(chunk_steps=max(1, steps // 10))
    plant = ShadowedPlant(fmu, lti, drift)
    probe = MemoryProbe(warmup_steps, trace)
    rss_start = rss_kib()
    if trace:
        tracemalloc.start(1)
    start = time.perf_counter()
    try:
        record = run_master(plant, controller, reference, sample_time_s=scenario.sample_time_s,
                            steps=scenario.step_count, model=nominal, estimator=est, guard=guard,
                            update_period_samples=scenario.estimation.update_period_samples,
                            coupling=scenario.coupling,
                            divergence_limit_um=scenario.divergence_limit_um, progress=probe)
        wall_s = time.perf_counter() - start
        gc.collect()
        growth = _growth_by_file(probe.baseline, tracemalloc.take_snapshot()) if trace else None
    finally:
        if trace:
            tracemalloc.stop()
        plant.close()
    rss_at_warmup = dict(probe.rss).get(warmup_steps, rss_start)
    return {
        "steps": record.steps_done, "complete": record.complete, "message": record.message,
        "wall_s": wall_s, "model_updates": record.model_updates, "warmup_steps": warmup_steps,
        "rejected_estimates": record.rejected_estimates,
        "models_in_use_at": [k for k, _model in record.models_in_use],
        "estimator_failures": record.estimator_failures,
        "drift": drift, "growth": growth,
        "traced_kib": probe.traced_kib, "rss_kib": probe.rss,
        "rss_start_kib": rss_start, "rss_warmup_kib": rss_at_warmup,
        "rss_end_kib": probe.rss[-1][1] if probe.rss else rss_kib(),
        "record_kib": sum(getattr(record, n).nbytes for n in (
            "t_s", "r_um", "r_filtered_um", "y_um", "y_true_um", "v_volt", "controller",
            "plant_index", "model_columns")) / 1024.0,
    }


RECORDING = "recording (cosim/loop/master.py and the models in use it keeps)"
COMPONENTS = "components (everything else)"


def _model_lines() -> tuple[str, range]:
    """``(file, lines)`` where the guard builds the models it passes (``_from_log``): what of
    them the heap keeps after the run is the record's models in use."""
    import inspect

    from cosim.estimators import guard

    lines, first = inspect.getsourcelines(guard._from_log)  # noqa: SLF001 - attribution only
    return inspect.getsourcefile(guard._from_log), range(first, first + len(lines))


def _growth_by_file(baseline, final) -> dict:
    """Traced growth (KiB) from ``baseline`` to ``final``, by the line that allocated it: the
    recording (the master's file, and the guard's lines that built the models the record keeps)
    and the rest, with the five files of the rest that grew most."""
    if baseline is None:
        return {RECORDING: math.nan, COMPONENTS: math.nan, "models_kib": math.nan}
    model_file, model_lines = _model_lines()
    master_kib = models_kib = 0.0
    other: dict[str, float] = {}
    for stat in final.compare_to(baseline, "lineno"):
        frame = stat.traceback[0]
        kib = stat.size_diff / 1024.0
        if Path(frame.filename).parts[-3:] == ("cosim", "loop", "master.py"):
            master_kib += kib
        elif frame.filename == model_file and frame.lineno in model_lines:
            models_kib += kib
        elif not frame.filename.endswith(("tracemalloc.py", Path(__file__).name)):
            other[frame.filename] = other.get(frame.filename, 0.0) + kib
    top = sorted(((kib, name) for name, kib in other.items()), reverse=True)[:5]
    return {RECORDING: master_kib + models_kib, COMPONENTS: sum(other.values()),
            "models_kib": models_kib, "top": [(kib, _short(name)) for kib, name in top]}


def _short(filename: str) -> str:
    parts = Path(filename).parts
    for anchor in ("cosim", "site-packages"):
        if anchor in parts:
            return "/".join(parts[parts.index(anchor) + (anchor == "site-packages"):])
    return Path(filename).name


def print_report(figures: dict, bound_kib: float, rss_bound_kib: float) -> bool:
    """Print the tables; return True when every bound holds."""
    drift: DriftStats = figures["drift"]
    steps = figures["steps"]
    print(f"{steps} steps ({steps / 1000:.0f} s simulated) in {figures['wall_s']:.1f} s wall "
          f"({figures['wall_s'] / max(1, steps) * 1e6:.1f} us/step with the shadow plant"
          f"{' and tracemalloc' if figures['growth'] is not None else ''}); complete: "
          f"{figures['complete']} {figures['message'] or ''}")
    print(f"estimates: {figures['model_updates']} accepted, {figures['rejected_estimates']} "
          f"rejected, {figures['estimator_failures']} estimator failures")
    print("\ndrift between the FMU and the in-process LTI plant (same voltage every step)")
    print(f"  max |y_true FMU - LTI|   {drift.max_abs_true_um:.3e} um")
    print(f"  max |y FMU - LTI|        {drift.max_abs_measured_um:.3e} um")
    print(f"  max relative (y_true)    {drift.max_rel_true:.3e}   (bound {DRIFT_BOUND_REL:g})")
    print(f"  active-plant mismatches  {drift.index_mismatches}")
    print("  max relative per tenth of the run: "
          + " ".join(f"{v:.1e}" for v in drift.chunk_max_rel))
    drift_ok = drift.max_rel_true <= DRIFT_BOUND_REL and drift.index_mismatches == 0
    print("\nmemory")
    print(f"  master record (allocated before step 0): {figures['record_kib']:.0f} KiB")
    print(f"  RSS start / at warm-up / end: {figures['rss_start_kib']:.0f} / "
          f"{figures['rss_warmup_kib']:.0f} / {figures['rss_end_kib']:.0f} KiB "
          f"(growth after warm-up {figures['rss_end_kib'] - figures['rss_warmup_kib']:+.0f} KiB)")
    memory_ok = True
    growth = figures["growth"]
    rss_growth = figures["rss_end_kib"] - figures["rss_warmup_kib"]
    # np.zeros arrays of the record (controller, plant_index: 2 x int64 a step) are calloc'ed:
    # their pages become resident only as the master writes them, after the warm-up too.
    lazy_kib = 16.0 * (steps - figures["warmup_steps"]) / 1024.0
    print(f"  of which the record's zero-initialised pages written after warm-up: "
          f"{lazy_kib:.0f} KiB; remainder {rss_growth - lazy_kib:+.0f} KiB")
    if growth is None:
        print(f"  RSS bound after warm-up, remainder: {rss_bound_kib:g} KiB (allocator and page "
              "noise)")
        memory_ok = rss_growth - lazy_kib <= rss_bound_kib
    else:
        print("  (RSS includes tracemalloc's own tables; run with --no-tracemalloc for the RSS "
              "figure)")
    if growth is not None:
        traced = figures["traced_kib"]
        tenth = max(1, len(traced) // 10)
        print("  traced heap (KiB) every tenth: "
              + " ".join(f"{kib:.0f}" for _, kib in traced[::tenth]))
        comp = growth[COMPONENTS]
        adopted = sum(k >= figures["warmup_steps"] for k in figures["models_in_use_at"])
        print(f"  traced growth after warm-up: recording {growth[RECORDING]:+.1f} KiB (of which "
              f"{growth['models_kib']:+.1f} KiB the {adopted} models adopted since, built by the "
              f"guard), components {comp:+.1f} KiB (bound {bound_kib:g} KiB)")
        print("  components by file:")
        for kib, name in growth.get("top", []):
            print(f"    {kib:+8.1f} KiB  {name}")
        memory_ok = comp <= bound_kib
    ok = drift_ok and memory_ok and figures["complete"]
    print(f"\nbounds: drift {'held' if drift_ok else 'EXCEEDED'}; memory "
          f"{'held' if memory_ok else 'EXCEEDED'}")
    return ok


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600_000, help="master steps (600000)")
    parser.add_argument("--warmup", type=int, default=10_000,
                        help="baseline of the memory growth, steps (10000)")
    parser.add_argument("--bound-kib", type=float, default=DEFAULT_BOUND_KIB,
                        help=f"growth bound of the components, KiB ({DEFAULT_BOUND_KIB:g})")
    parser.add_argument("--rss-bound-kib", type=float, default=DEFAULT_RSS_BOUND_KIB,
                        help="RSS growth bound with --no-tracemalloc, KiB (4096)")
    parser.add_argument("--no-tracemalloc", action="store_true", help="RSS only (faster)")
    parser.add_argument("--estimator", default=None, help="override estimation.estimator")
    args = parser.parse_args(argv)
    print(f"bench_long_run: {SCENARIO_NAME}, {len(os.sched_getaffinity(0))} usable CPUs")
    figures = long_run(args.steps, args.warmup, not args.no_tracemalloc, estimator=args.estimator)
    return 0 if print_report(figures, args.bound_kib, args.rss_bound_kib) else 1


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_long_run.py"))
