"""The benchmark's C timing (benchmarks/c_update_timing.c) runs the controller FMU's own code on
the measurements of a run and gives that run back: its timings are the FMU's."""

import numpy as np
import pytest

from benchmark_modules import load_benchmark

pytestmark = pytest.mark.slow


def _bench():
    return load_benchmark("bench_loop")


@pytest.mark.parametrize("config,least_refused", [("me_drift_fmu", 1), ("me_drift_fmu_cpre", 0)])
def test_the_c_replay_is_the_run_and_times_its_updates(tmp_path, config, least_refused):
    costs = _bench().c_update_costs(3000, 2, tmp_path, config)
    assert costs["_v_error"] == 0.0
    assert costs["_updates"] >= 1 and costs["_refused"] >= least_refused
    for part, us in costs.items():
        if not part.startswith("_"):
            assert np.isfinite(us) and us > 0.0, part


def test_a_replay_that_is_not_the_run_is_refused():
    from types import SimpleNamespace

    bench = _bench()
    v_volt = np.linspace(0.0, 1.0, 50)
    record = SimpleNamespace(v_volt=v_volt, model_updates=2, rejected_estimates=3)
    rows = np.zeros((2, 50, 7))
    rows[:, :, 3] = v_volt
    rows[:, -1, 4], rows[:, -1, 5] = 2, 3
    assert bench.check_c_replay(rows, record) == 0.0
    for column, value in ((3, 1e-9), (4, 1.0), (5, -1.0)):
        wrong = rows.copy()
        wrong[1, -1, column] += value
        with pytest.raises(RuntimeError, match="the C replay is not the run"):
            bench.check_c_replay(wrong, record)
