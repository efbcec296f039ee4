"""Long run, CI variant: 20,000 M.E. + C.S. steps on the FMU shadowed by the LTI plant.

The full 600,000-step run is ``benchmarks/bench_long_run.py``; this is the same code on a short
run: no FMU-vs-LTI drift beyond 1e-9 (relative to max(1 µm, |y|)), no active-plant mismatch, and
bounded growth of the traced heap of the recording-free parts (everything but the master's
record) after the warm-up.
"""

from __future__ import annotations

import pytest

from benchmark_modules import load_benchmark
from cosim.estimators.runtime import DEFAULT_ONNX

STEPS = 20_000
WARMUP_STEPS = 5_000
COMPONENT_BOUND_KIB = 128.0


def _bench():
    return load_benchmark("bench_long_run")


@pytest.fixture(scope="module")
def figures():
    bench = _bench()
    # the estimator file is build output of cosim export onnx; RLS when it is absent
    estimator = None if DEFAULT_ONNX.is_file() else "rls"
    return bench.long_run(STEPS, WARMUP_STEPS, trace=True, estimator=estimator)


def test_long_run_completes(figures):
    assert figures["complete"], figures["message"]
    assert figures["steps"] == STEPS


def test_no_drift_between_fmu_and_lti_plant(figures):
    drift = figures["drift"]
    assert drift.samples == STEPS
    assert drift.max_rel_true <= 1e-9
    assert drift.max_abs_measured_um <= 1e-9 * 100.0
    assert drift.index_mismatches == 0
    assert len(drift.chunk_max_rel) == 10


def test_bounded_memory_growth_of_the_recording_free_parts(figures):
    growth = figures["growth"]
    assert growth is not None
    assert growth[_bench().COMPONENTS] <= COMPONENT_BOUND_KIB, growth
    # the heap is sampled every 1000 steps from step 1000 on
    assert len(figures["traced_kib"]) == STEPS // 1000


def test_drift_stats_catch_a_difference_and_nan():
    from cosim.plant.interface import PlantSample

    stats = _bench().DriftStats(chunk_steps=2)
    same = PlantSample(y_um=1.0, y_true_um=1.0, active_index=3)
    stats.add(same, same)
    stats.add(PlantSample(2.0, 2.0 + 1e-6, 3), PlantSample(2.0, 2.0, 4))
    assert stats.max_abs_true_um == pytest.approx(1e-6)
    assert stats.max_rel_true == pytest.approx(0.5e-6)
    assert stats.index_mismatches == 1
    stats.add(PlantSample(float("nan"), float("nan"), 3), same)
    assert stats.max_rel_true != stats.max_rel_true  # NaN is kept, not hidden by max()
    assert len(stats.chunk_max_rel) == 2


TOTAL_BOUND_KIB = 128.0  # measured: about 12 KiB over the 15,000 steps after the warm-up


def test_bounded_growth_of_the_whole_traced_heap(figures):
    """Everything the master records is preallocated, so the whole heap, record included, must
    stay flat after the warm-up (a per-sample Python list would grow it by ~0.2 KiB a sample)."""
    after_warmup = [kib for step, kib in figures["traced_kib"] if step >= WARMUP_STEPS]
    assert len(after_warmup) == (STEPS - WARMUP_STEPS) // 1000 + 1
    assert max(after_warmup) - after_warmup[0] <= TOTAL_BOUND_KIB, figures["traced_kib"]
