"""Loop speed: microseconds per master step, against the bare FMU stepped by fmpy, in one run.

Measures, as medians over ``--repeats`` runs of ``--steps`` steps each (T = 1 ms, the study's
2 Hz sine, the true plant redrawn every 0.5 s):

1. µs per step of
   - ``fmu``: the bare plant FMU through fmpy's ``FMU2Slave`` alone (setReal, doStep, getReal,
     getInteger) -- the floor;
   - ``fixed PI``: the master with one fixed PI on the FMU;
   - ``C.S.``: the master with the switching supervisor (M = 3, SP = 3, HP = 20);
   - ``M.E. + C.S.``: the same plus the ONNX estimator (``models/estimator.onnx``; when that file
     is missing, the in-graph least-squares estimator is built into a temporary file and the
     table says so), the estimate guard and the controller adaptation;
   each as a ratio to the floor, and the real-time factor ``T / step``;
2. a breakdown of one M.E. + C.S. step: each component replayed alone on the signals recorded
   in a M.E. + C.S. run (FMU through the adapter, estimator, supervisor decision + PI, guard,
   adaptation + predictor rebuild, amortised per step), the master's own overhead being the
   remainder;
3. single-row latency of the study's XGBoost estimator: onnxruntime against native XGBoost
   (``inplace_predict``); the models are the shipped ``models/estimator_paper*`` when present,
   otherwise a seeded stand-in of the study's size (100 trees, 16 leaves, 5 features, 4 targets);
4. the supervisor's cost per decision against M^SP (SP = 1..5) and HP (10..80);
5. the drift case of the estimation issue (gain x1.5, 2 Hz sine + Cpre, the shipped default
   estimator: Kalman, ONNX, and guard), in which the estimates the data support are accepted,
   and the same case without Cpre twice: in the Python loop and with the controller FMU (the
   Kalman filter, guard, adaptation and supervisor in C, ``cosim run --controller fmu``) in the
   master, and the case with Cpre on the controller FMU (Cpre in C too), with what an update
   costs inside the FMU (:func:`fmu_update_costs`, from outside;
   :func:`c_update_costs`, the FMU's C code timed inside on a replay of the run):
   its µs per step beside the bare FMU's, the µs per call of each part of the
   accepted-estimate path (:func:`accepted_path_costs`: the guard's check with the model in
   use just changed and unchanged, the adaptation, the predictor rebuild, the Cpre redesign),
   and where its step goes (:func:`drift_breakdown`: every part timed inside a run).

Targets: M.E. + C.S. at least 40x faster than real time at T = 1 ms and at most 4x the
floor, on the study's case and on the drift case; guard + adaptation + predictor rebuild
<= 30 us an update.  The machine has 2 shared cores: figures move by 10-30 % between runs;
ratios are measured in the same run and are steadier than absolute times.  ``--profile``
prints cProfile tables of a M.E. + C.S. run and of a drift run.

    python benchmarks/bench_loop.py [--steps 10000] [--repeats 5] [--profile]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's cosim

SAMPLE_TIME_S = 1e-3
TARGET_REALTIME = 40.0
TARGET_RATIO = 4.0
TARGET_PATH_US = 30.0


# --------------------------------------------------------------------------------------------
# Building blocks


def bench_scenario(steps: int, estimation: bool, mode: str = "switching"):
    """The 2 Hz sine scenario of the study on the FMU, ``steps`` long."""
    from cosim.loop.scenario import parse_scenario

    doc = {
        "name": "bench", "duration_s": (steps + 1) * SAMPLE_TIME_S, "seed": 1,
        "reference": {"kind": "sine", "frequency_hz": 2.0, "amplitude_um": 10.0},
        "plant": {"kind": "fmu", "switch_period_s": 0.5},
        "control": {"mode": mode},
        "estimation": {"enabled": estimation, "estimator": "rls"},
        "outputs": {"plot": False},
    }
    return parse_scenario(doc, "bench_loop")


def estimator_file(tmp: Path) -> tuple[Path, str]:
    """``models/estimator.onnx`` if shipped, else the LS graph written to ``tmp``."""
    from cosim.estimators.runtime import DEFAULT_ONNX

    if DEFAULT_ONNX.is_file():
        return DEFAULT_ONNX, "models/estimator.onnx"
    from cosim.estimators import graphs as eg

    path = tmp / "estimator_ls.onnx"
    path.write_bytes(eg.build_ls_graph(1000, SAMPLE_TIME_S, 1e-3, {}).SerializeToString())
    return path, "LS graph built on the fly (models/estimator.onnx missing)"


DRIFT_CONFIGS = ("me_drift", "me_drift_no_cpre", "me_drift_fmu", "me_drift_fmu_cpre")
"""The drift case's configurations: the Python loop with and without Cpre, the controller FMU
without and with Cpre."""


class Loop:
    """Fresh components for one master run (construction is not timed)."""

    def __init__(self, steps: int, config: str, onnx_path: Path | None):
        from cosim.design.inputs import load_design_inputs
        from cosim.plant.data import load_plant_set
        from cosim.loop.runner import make_controller, make_plant, plant_config

        plant_set = load_plant_set()
        self.nominal = plant_set.nominal
        kp, ki = load_design_inputs().published_bank()
        self.prefilter = None
        if config in DRIFT_CONFIGS:
            self._drift(steps, plant_set, kp, ki, config)
            return
        estimation = config == "me_cs"
        scenario = bench_scenario(steps, estimation, "fixed" if config == "fixed" else "switching")
        self.scenario = scenario
        self.controller = make_controller(scenario, self.nominal, kp, ki)
        self.estimator = self.guard = None
        if estimation:
            from cosim.estimators.guard import EstimateGuard, guard_threshold
            from cosim.estimators.runtime import OnnxEstimator

            self.estimator = OnnxEstimator(onnx_path, update_period_samples=10)
            self.guard = EstimateGuard(self.nominal, guard_threshold())
        lookahead = self.controller.lookahead_samples
        t_s = np.arange(steps + lookahead) * SAMPLE_TIME_S
        self.reference_um = np.ascontiguousarray(scenario.reference.samples(t_s), dtype=float)
        self.plant = make_plant(scenario, plant_config(scenario, plant_set.identified))
        self.steps = steps

    def _drift(self, steps, plant_set, kp, ki, config):
        """The drift case of the estimation issue: gain x1.5, 2 Hz sine + Cpre, the shipped
        default estimator (Kalman, ONNX) and guard; every estimate the data support is accepted.
        ``me_drift_no_cpre``: the same without Cpre; ``me_drift_fmu``: that one with the
        controller FMU (estimator, guard, adaptation and supervisor in C) in the master;
        ``me_drift_fmu_cpre``: the controller FMU with Cpre (in C too)."""
        from cosim.drift import load_suite, suite_scenario
        from cosim.loop.runner import (make_controller, make_estimator_and_guard, make_plant,
                                       make_prefilter, plant_config)
        from cosim.loop.scenario import with_overrides

        over = {"duration_s": (steps + 1) * SAMPLE_TIME_S}
        if config not in ("me_drift", "me_drift_fmu_cpre"):
            over["precompensator.enabled"] = False
        scenario = with_overrides(suite_scenario(load_suite(), "gain_x1.5", "sine2", "me"), over)
        self.scenario = scenario
        self.plant = make_plant(scenario, plant_config(scenario, plant_set.identified))
        self.steps = steps
        if config in ("me_drift_fmu", "me_drift_fmu_cpre"):
            from cosim.interop.fmu_controller import make_fmu_controller

            self.controller = make_fmu_controller(scenario, 2, kp, ki)
            self.estimator = self.guard = None
        else:
            self.controller = make_controller(scenario, self.nominal, kp, ki)
            self.prefilter = make_prefilter(scenario, self.controller, self.nominal)
            self.estimator, self.guard = make_estimator_and_guard(scenario, self.nominal,
                                                                  self.plant)
        lookahead = self.controller.lookahead_samples
        t_s = np.arange(steps + lookahead) * SAMPLE_TIME_S
        self.reference_um = np.ascontiguousarray(scenario.reference.samples(t_s), dtype=float)

    def run(self):
        from cosim.loop.master import run_master

        try:
            record = run_master(self.plant, self.controller, self.reference_um,
                                sample_time_s=SAMPLE_TIME_S, steps=self.steps, model=self.nominal,
                                estimator=self.estimator, guard=self.guard,
                                prefilter=self.prefilter, update_period_samples=10)
            if hasattr(self.controller, "write_estimation"):  # M.E. inside the controller FMU
                self.controller.write_estimation(record, self.nominal, self.steps)
            return record
        finally:
            self.plant.close()
            if hasattr(self.controller, "close"):
                self.controller.close()


def time_master(steps: int, config: str, onnx_path: Path | None, counts: dict | None = None,
                cpu_us: list | None = None) -> float:
    """µs per step of one master run (components built beforehand); the thread's CPU time per
    step is appended to ``cpu_us`` when given."""
    loop = Loop(steps, config, onnx_path)
    start, start_cpu = time.perf_counter(), time.thread_time()
    record = loop.run()
    elapsed = time.perf_counter() - start
    if cpu_us is not None:
        cpu_us.append((time.thread_time() - start_cpu) / steps * 1e6)
    if not record.complete:
        raise RuntimeError(f"{config}: {record.message}")
    if counts is not None:
        counts.update(updates=record.model_updates, refused=record.rejected_estimates)
    return elapsed / steps * 1e6


ACCEPTED_PATH_PARTS = ("guard.check, model in use just changed (full path)",
                       "adaptation of the bank (adapt_bank + set_gains)",
                       "predictor rebuild (Supervisor._rebuild)")
"""The parts of the accepted-estimate path the <= 30 us target covers (one update)."""


def accepted_path_costs(steps: int, repeats: int, calls: int = 50) -> dict:
    """µs per call of each part of the accepted-estimate path on the drift case.

    Measured after a drift run of ``steps`` samples (so that the guard's window holds the
    loop's data), BLAS limited to one thread as in ``run_master``, on a probe model 1 % off the
    last accepted one in b1 and b0:

    - the guard's check when the model in use has just changed (what follows every accepted
      update: the quantities of the model in use are recomputed), and when it has not (a check
      after a refusal or a "no change": they are cached);
    - the adaptation of the bank (``adapt_bank`` and the bank's ``set_gains``);
    - the predictor rebuild (closed-loop maps and the prediction matrix);
    - the pre-compensator's redesign (sampled design on the exact discrete loop, then its
      discrete filters).

    Returns ``{part: µs}`` and ``"_updates"``: the model updates of the drift run.
    """
    from threadpoolctl import threadpool_limits

    from cosim.loop.controllers import adapt_bank

    loop = Loop(steps, "me_drift", None)
    record = loop.run()
    guard, ctrl, pre = loop.guard, loop.controller, loop.prefilter
    accepted = guard.last_good
    model_type = type(accepted)
    probe = model_type(name="probe", b1=accepted.b1 * 1.01, b0=accepted.b0 * 1.01,
                       a1=accepted.a1, a0=accepted.a0)
    # a new object per call: the guard sees a model in use that has just changed
    in_use = [model_type(name="in use", b1=accepted.b1, b0=accepted.b0, a1=accepted.a1,
                         a0=accepted.a0) for _ in range(calls)]
    kp0, ki0, nominal, adapt = ctrl._kp0, ctrl._ki0, ctrl._nominal, ctrl._adapt  # noqa: SLF001
    bank = ctrl._bank  # noqa: SLF001

    def guard_changed():
        for model in in_use:
            guard.last_good = model
            guard.check(probe)

    def guard_unchanged():
        for _ in range(calls):
            guard.check(probe)

    def adaptation():
        for _ in range(calls):
            bank.set_gains(*adapt_bank(kp0, ki0, nominal, probe, adapt))

    def rebuild():
        for _ in range(calls):
            ctrl._rebuild(probe)  # noqa: SLF001

    def redesign():
        for _ in range(calls):
            pre.set_model(probe, *ctrl.gains)

    estimator = loop.estimator

    def estimator_block():
        rows = estimator._rows.copy()  # noqa: SLF001 - a block of the run's own rows
        for _ in range(calls):
            estimator._run_block(rows)  # noqa: SLF001

    parts = {ACCEPTED_PATH_PARTS[0]: guard_changed,
             "guard.check, model in use unchanged (cached)": guard_unchanged,
             ACCEPTED_PATH_PARTS[1]: adaptation, ACCEPTED_PATH_PARTS[2]: rebuild,
             "Cpre redesign (prefilter.set_model)": redesign}
    if hasattr(estimator, "_run_block"):  # not on the path: one call per 10 samples, always
        parts["(not on the path) estimator block update (Kalman ONNX)"] = estimator_block
    out: dict[str, list[float]] = {k: [] for k in parts}
    with threadpool_limits(limits=1, user_api="blas"):
        for _ in range(repeats):
            for name, fn in parts.items():
                start = time.perf_counter()
                fn()
                out[name].append((time.perf_counter() - start) / calls)
    guard.last_good = accepted
    costs = {k: statistics.median(v) * 1e6 for k, v in out.items()}
    costs["_updates"] = record.model_updates
    return costs


DRIFT_PARTS = (
    ("FMU (adapter read + step)", "plant", ("read_values", "step")),
    ("Kalman ONNX block update (one call per 10 samples)", "estimator", ("_run_block",)),
    ("estimator, the rest (rows, estimate)", "estimator", ("update",)),
    ("guard: recent data (every sample)", "recent", ("observe",)),
    ("guard: check (every 10 samples)", "guard", ("accept",)),
    ("supervisor decision + PI", "controller", ("command",)),
    ("adaptation + predictor rebuild (accepted updates)", "controller", ("set_model",)),
    ("Cpre: filter ahead", "prefilter", ("filter_ahead",)),
    ("Cpre: redesign (accepted updates)", "prefilter", ("set_model",)),
)
"""The parts of a drift-case step :func:`drift_breakdown` times: (label, component, methods)."""


def drift_breakdown(steps: int, repeats: int) -> dict[str, float]:
    """Where a drift-case step goes: µs per step of each part, timed inside one run.

    Each method of :data:`DRIFT_PARTS` is wrapped by a timer of the thread's CPU time
    (``time.thread_time_ns``: the loop is single-threaded, and on a shared machine CPU time is
    steadier than wall time); the master's own work is the run's total less the parts.  The
    estimator's "rest" is its ``update`` less the block updates it calls.  The timers add ~0.2
    µs per wrapped call to the total.  Medians over ``repeats`` runs.
    """
    tick = time.thread_time_ns
    out: dict[str, list[float]] = {}
    for _ in range(repeats):
        loop = Loop(steps, "me_drift", None)
        spent: dict[str, int] = {label: 0 for label, _, _ in DRIFT_PARTS}
        for label, owner, methods in DRIFT_PARTS:
            target = loop.guard.recent if owner == "recent" else getattr(loop, owner)
            for method in methods:
                def timed(*args, _f=getattr(target, method), _label=label, **kwargs):
                    start = tick()
                    try:
                        return _f(*args, **kwargs)
                    finally:
                        spent[_label] += tick() - start
                setattr(target, method, timed)
        loop.guard.observe = loop.guard.recent.observe  # the master reads guard.observe
        start = tick()
        loop.run()
        total = tick() - start
        block = spent["Kalman ONNX block update (one call per 10 samples)"]
        spent["estimator, the rest (rows, estimate)"] -= block
        spent["master loop (the remainder)"] = total - sum(spent.values())
        spent["drift-case step (CPU time of this instrumented run)"] = total
        for label, ns in spent.items():
            out.setdefault(label, []).append(ns / steps / 1e3)
    return {label: statistics.median(v) for label, v in out.items()}


def fmu_update_costs(steps: int, repeats: int) -> dict[str, float]:
    """What an update costs inside the controller FMU (``me_drift_fmu``): each controller step
    (set y, ``doStep``, get the outputs) timed in the run (``perf_counter_ns``), its median over
    the samples of each kind: plain samples (k not a multiple of the update period), update
    samples whose estimate was not adopted (the Kalman block update and the guard's check), and
    accepted updates (block, guard, adaptation of the bank, predictor rebuild).  The accepted
    update less a plain sample bounds guard + adaptation + rebuild from above (it includes the
    block update).  Medians over the samples of ``repeats`` runs."""
    tick = time.perf_counter_ns
    kinds: dict[str, list[float]] = {"plain": [], "update, not adopted": [], "accepted": []}
    for _ in range(repeats):
        loop = Loop(steps, "me_drift_fmu", None)
        command, spent = loop.controller.command, []

        def timed(*args, **kwargs):
            start = tick()
            value = command(*args, **kwargs)
            spent.append(tick() - start)
            return value
        loop.controller.command = timed
        period = loop.controller.update_period_samples
        record = loop.run()
        accepted = {k for k, _ in loop.controller.model_changes}
        if record.model_updates == 0:
            raise RuntimeError("me_drift_fmu: no model update accepted: nothing to time")
        for k, ns in enumerate(spent):
            kind = ("accepted" if k in accepted else
                    "update, not adopted" if k and k % period == 0 else "plain")
            kinds[kind].append(ns / 1e3)
    return {f"controller FMU step, {kind} (median of {len(v)})": statistics.median(v)
            for kind, v in kinds.items()}


C_TIMING_DRIVER = Path(__file__).resolve().parent / "c_update_timing.c"


def check_c_replay(rows: np.ndarray, record) -> float:
    """The C replay's columns (repeats, steps, 7) against the run's record: every repeat's v(k)
    within 1e-12 V, the updates and refusals the run's; returns max |dv|, else RuntimeError."""
    v_error = float(np.max(np.abs(rows[:, :, 3] - record.v_volt[None, :])))
    updates, refused = rows[:, -1, 4], rows[:, -1, 5]
    same_path = np.array_equal(rows[:, :, 4:], np.broadcast_to(rows[:1, :, 4:], rows[:, :, 4:].shape))
    if not (v_error <= 1e-12 and same_path and np.all(updates == record.model_updates)
            and np.all(refused == record.rejected_estimates)):
        raise RuntimeError(f"the C replay is not the run: max |dv| {v_error:.3g} V, updates "
                           f"{updates.tolist()} against {record.model_updates}, refusals "
                           f"{refused.tolist()} against {record.rejected_estimates}, the same "
                           f"updates, refusals and blocks in every repeat: {same_path}")
    return v_error


def c_update_costs(steps: int, repeats: int, work: Path,
                   config: str = "me_drift_fmu") -> dict[str, float]:
    """What an update costs in C, timed inside: the controller FMU's own ``model.c`` (rendered
    for the design of ``config``, ``me_drift_fmu`` or ``me_drift_fmu_cpre``, compiled -O2 as
    the FMU is) run by ``c_update_timing.c`` on the y(k) of a run of it, each part of every
    sample timed with ``clock_gettime``.  The replay must give the run's v(k) (to 1e-12 V) and
    its model updates and refusals, else RuntimeError.  Medians over the samples of ``repeats``
    replays: the guard step (check, adaptation of the bank, predictor rebuild, and with Cpre
    its redesign) of accepted, refused and unchanged updates, the estimator's sample with and
    without a Kalman block, the control sample (with Cpre, its filter too)."""
    import subprocess

    from cosim.fmu.build import render_sources
    from cosim.interop.fmu_controller import controller_fmu_model

    loop = Loop(steps, config, None)
    record = loop.run()
    work = work / config
    work.mkdir(parents=True, exist_ok=True)
    y_file, out_file, exe = work / "y.f64", work / "timing.f64", work / "c_update_timing"
    np.ascontiguousarray(record.y_um, dtype=np.float64).tofile(y_file)
    src = work / "controller_sources"
    render_sources(src, controller_fmu_model(loop.scenario), "bench-c-update-timing", 2)
    from cosim.fmu.build import COMPILE_FLAGS

    subprocess.run(["cc", *COMPILE_FLAGS, "-I", str(src), "-o", str(exe), str(C_TIMING_DRIVER),
                    "-lm"], check=True)
    subprocess.run([str(exe), str(y_file), str(steps), str(repeats), str(out_file)], check=True)
    rows = np.fromfile(out_file).reshape(repeats, steps, 7)
    v_error = check_c_replay(rows, record)
    updates, refused = rows[0, -1, 4], rows[0, -1, 5]
    period = loop.scenario.estimation.update_period_samples
    k = np.arange(steps)
    due = (k > 0) & (k % period == 0)
    accepted = np.diff(rows[0, :, 4], prepend=0.0) > 0
    rejected = np.diff(rows[0, :, 5], prepend=0.0) > 0
    block = rows[0, :, 6] > 0
    us = rows[:, :, :3] / 1e3

    def median(part: int, mask) -> float:
        return float(np.median(us[:, mask, part])) if mask.any() else math.nan

    return {
        "guard step, accepted update (check, adaptation, rebuild)": median(1, accepted),
        "guard step, refused update (check)": median(1, rejected),
        "guard step, no change worth an update": median(1, due & ~accepted & ~rejected),
        "estimator, sample completing a Kalman block": median(0, block),
        "estimator, other samples": median(0, ~block),
        "control sample (decision, PI)": median(2, k >= 0),
        "_updates": float(updates), "_refused": float(refused), "_v_error": v_error,
    }


def time_bare_fmu(steps: int, cpu_us: list | None = None) -> float:
    """µs per step of the FMU alone through fmpy FMU2Slave: setReal, doStep, getReal, getInteger
    (the thread's CPU time per step appended to ``cpu_us`` when given)."""
    from cosim.plant.interface import PlantConfig
    from cosim.fmu.plant import FmuPlant
    from cosim.plant.data import load_plant_set

    config = PlantConfig(plants=tuple(load_plant_set().identified), switch_period_s=0.5,
                         switch_seed=1)
    plant = FmuPlant(config)
    try:
        slave = plant.slave
        vr = plant._vr  # noqa: SLF001 - the value references FmuPlant looked up once
        vr_in, vr_out, vr_int = [vr["v"]], [vr["y"], vr["y_true"]], [vr["plant_index"]]
        set_real, do_step = slave.setReal, slave.doStep
        get_real, get_int = slave.getReal, slave.getInteger
        v_volt = np.sin(np.arange(steps) * 0.01).tolist()
        t_s = 0.0
        start, start_cpu = time.perf_counter(), time.thread_time()
        for k in range(steps):
            set_real(vr_in, [v_volt[k]])
            do_step(t_s, SAMPLE_TIME_S)
            t_s += SAMPLE_TIME_S
            get_real(vr_out)
            get_int(vr_int)
        elapsed = time.perf_counter() - start
        if cpu_us is not None:
            cpu_us.append((time.thread_time() - start_cpu) / steps * 1e6)
    finally:
        plant.close()
    return elapsed / steps * 1e6


def median_over(repeats: int, fn, *args) -> float:
    return statistics.median(fn(*args) for _ in range(repeats))


# --------------------------------------------------------------------------------------------
# Breakdown of one M.E. + C.S. step


def breakdown(steps: int, onnx_path: Path, repeats: int) -> dict:
    """µs per step of each part, replayed alone on the signals of a recorded M.E. + C.S. run.

    Returns ``{"parts": {name: µs per step}, "per_call": {name: µs per call}, "counts": {...}}``.
    The guard and the adaptation run once per update period (10 samples) and only on an
    estimate; their per-call cost is also measured on a plausible model (G1), whose nu-gap
    check and adaptation take the full path, so the cost of a run in which every estimate is
    accepted can be stated even when the recorded run accepted none.
    """
    from cosim.plant.data import load_plant_set

    loop = Loop(steps, "me_cs", onnx_path)
    record = loop.run()
    y_um = record.y_um.tolist()
    v_volt = record.v_volt.tolist()
    v_prev = [0.0] + v_volt[:-1]
    names = ("FMU (adapter read + step)", "estimator (ONNX, 1 call / 10 samples)",
             "supervisor decision + PI", "guard on the recorded estimates",
             "adaptation + predictor rebuild of the accepted ones")
    parts: dict[str, list[float]] = {k: [] for k in names}
    plausible = load_plant_set().identified[0]
    per_call: dict[str, list[float]] = {"guard.accept(G1)": [], "controller.set_model(G1)": [],
                                        "estimator ONNX run": []}
    counts = {}
    for _ in range(repeats):
        fresh = Loop(steps, "me_cs", onnx_path)
        plant, est, guard, ctrl = fresh.plant, fresh.estimator, fresh.guard, fresh.controller
        try:
            start = time.perf_counter()
            for k in range(steps):
                plant.read()
                plant.step(v_volt[k], SAMPLE_TIME_S)
            parts[names[0]].append(time.perf_counter() - start)
        finally:
            plant.close()
        estimates = []
        start = time.perf_counter()
        for k in range(steps):
            e = est.update(y_um[k], v_prev[k])
            if k and k % 10 == 0 and e is not None:
                estimates.append(e)
        parts[names[1]].append(time.perf_counter() - start)
        lookahead = ctrl.lookahead_samples
        ref = fresh.reference_um
        start = time.perf_counter()
        for k in range(steps):
            ctrl.command(ref[k: k + lookahead + 1], y_um[k])
        parts[names[2]].append(time.perf_counter() - start)
        start = time.perf_counter()
        accepted = [m for m in (guard.accept(e) for e in estimates) if m is not None]
        parts[names[3]].append(time.perf_counter() - start)
        start = time.perf_counter()
        for m in accepted:
            ctrl.set_model(m)
        parts[names[4]].append(time.perf_counter() - start)
        counts = {"estimates": len(estimates), "accepted": len(accepted)}
        for name, fn in (("guard.accept(G1)", lambda: guard.accept(plausible)),
                         ("controller.set_model(G1)", lambda: ctrl.set_model(plausible))):
            start = time.perf_counter()
            for _ in range(50):
                fn()
            per_call[name].append((time.perf_counter() - start) / 50)
        history = np.asarray(est._history.window()[None])  # noqa: SLF001 - the window fed to ONNX
        feeds = dict(est._feeds, history=history)  # noqa: SLF001
        start = time.perf_counter()
        for _ in range(50):
            est.file.session.run(["params"], feeds)
        per_call["estimator ONNX run"].append((time.perf_counter() - start) / 50)
    return {"parts": {k: statistics.median(v) / steps * 1e6 for k, v in parts.items()},
            "per_call": {k: statistics.median(v) * 1e6 for k, v in per_call.items()},
            "counts": counts, "window_length": loop.estimator.file.window_length}


# --------------------------------------------------------------------------------------------
# ONNX vs XGBoost, supervisor scaling


def xgb_models(tmp: Path, seed: int):
    """(regressors, paper ONNX session, label): the shipped study estimator or a stand-in."""
    from cosim.estimators import graphs as eg
    from cosim.estimators.runtime import PAPER_JSON, PAPER_ONNX, load_onnx_estimator, load_xgb_bundle

    if PAPER_JSON.is_file() and PAPER_ONNX.is_file():
        _, regs, _ = load_xgb_bundle(PAPER_JSON)
        return regs, load_onnx_estimator(PAPER_ONNX).session, "models/estimator_paper*"
    import xgboost as xgb

    rng = np.random.default_rng(seed)
    x = rng.normal(size=(5000, 5)).astype(np.float32)
    regs = []
    for target in range(4):
        y = np.sin(x[:, target]) + 0.1 * x @ rng.normal(size=5)
        reg = xgb.XGBRegressor(n_estimators=100, learning_rate=0.4, max_leaves=16,
                               tree_method="hist", grow_policy="lossguide", nthread=1,
                               random_state=seed)
        regs.append(reg.fit(x, y))
    model = eg.build_paper_graph(3, SAMPLE_TIME_S, eg.convert_tree_models(regs, 5), {})
    path = tmp / "paper_standin.onnx"
    path.write_bytes(model.SerializeToString())
    return regs, load_onnx_estimator(path).session, "seeded stand-in (100 trees, 16 leaves)"


def single_row_latency(tmp: Path, repeats: int, seed: int) -> dict[str, float]:
    """Median µs of one single-row prediction of all four targets."""
    regs, session, label = xgb_models(tmp, seed)
    history = np.random.default_rng(seed).normal(size=(1, 3, 2)).astype(np.float32)
    row = np.column_stack([history[:, 2, 0], history[:, 1, 0], history[:, 0, 0],
                           history[:, 2, 1], history[:, 1, 1]]).astype(np.float32)
    boosters = [r.get_booster() for r in regs]
    for booster in boosters:
        booster.set_param({"nthread": 1})  # onnxruntime runs single-threaded too
    feeds = {"history": history}

    def onnx_call():
        return session.run(["params"], feeds)

    def xgb_call():
        return [b.inplace_predict(row) for b in boosters]

    out = {}
    for name, fn in (("onnxruntime (one call, 4 targets)", onnx_call),
                     ("XGBoost inplace_predict (4 boosters)", xgb_call)):
        fn()
        samples = []
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(200):
                fn()
            samples.append((time.perf_counter() - start) / 200 * 1e6)
        out[name] = statistics.median(samples)
    out["_label"] = label
    return out


def supervisor_scaling(horizons, slot_counts, decisions: int, repeats: int, seed: int,
                       blas_threads: int | None = None):
    """µs per decision (``command``) for each (SP, HP): {(sp, hp): µs}.

    ``blas_threads``: None, the BLAS default (as in ``run_master``); 1: limited by threadpoolctl.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=blas_threads, user_api="blas"):
        return _supervisor_scaling(horizons, slot_counts, decisions, repeats, seed)


def _supervisor_scaling(horizons, slot_counts, decisions: int, repeats: int, seed: int):
    from cosim.design.inputs import load_design_inputs
    from cosim.plant.data import load_plant_set
    from cosim.loop.supervisor import Supervisor

    nominal = load_plant_set().nominal
    kp, ki = load_design_inputs().published_bank()
    rng = np.random.default_rng(seed)
    out = {}
    for sp in slot_counts:
        for hp in horizons:
            if hp < sp:
                continue
            sup = Supervisor(kp, ki, SAMPLE_TIME_S, nominal, horizon_samples=hp, slots=sp)
            ref = 10.0 * np.sin(np.arange(decisions + hp + 1) * 2 * math.pi * 2e-3)
            y = (ref[:decisions] + rng.normal(scale=0.1, size=decisions)).tolist()
            samples = []
            for _ in range(repeats):
                start = time.perf_counter()
                for k in range(decisions):
                    sup.command(ref[k: k + hp + 1], y[k])
                samples.append((time.perf_counter() - start) / decisions * 1e6)
            out[(sp, hp)] = statistics.median(samples)
    return out


# --------------------------------------------------------------------------------------------
# Printing


def print_table(title: str, header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(str(r[i])) for r in [header] + rows) for i in range(len(header))]
    print(f"\n{title}")
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    print("  ".join("-" * w for w in widths))
    for row in rows:
        print("  ".join(str(c).ljust(w) for c, w in zip(row, widths)))


def profile_me_cs(steps: int, onnx_path: Path, top: int = 25, config: str = "me_cs") -> None:
    import cProfile
    import pstats

    loop = Loop(steps, config, onnx_path)
    profiler = cProfile.Profile()
    profiler.enable()
    loop.run()
    profiler.disable()
    print(f"\ncProfile of one {config} run of {steps} steps (tottime, top {top}):")
    pstats.Stats(profiler, stream=sys.stdout).sort_stats("tottime").print_stats(top)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10000,
                        help="master steps a run (10000; the estimator starts after its window)")
    parser.add_argument("--repeats", type=int, default=5, help="runs per figure (median; 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="cProfile a M.E. + C.S. run and a drift run")
    parser.add_argument("--skip-scaling", action="store_true", help="skip the M^SP x HP table")
    args = parser.parse_args(argv)
    from cosim.fmu.build import ensure_plant_fmu

    ensure_plant_fmu()
    print(f"bench_loop: {args.steps} steps a run, median of {args.repeats}, T = 1 ms, "
          f"{len(os.sched_getaffinity(0))} usable CPUs (shared: figures are noisy)")
    with tempfile.TemporaryDirectory(prefix="bench_loop_") as tmp_name:
        tmp = Path(tmp_name)
        onnx_path, onnx_label = estimator_file(tmp)
        print(f"estimator: {onnx_label}")
        time_bare_fmu(500)  # warm-up: extraction, page cache
        time_master(500, "me_cs", onnx_path)
        # Interleave the configurations repeat by repeat so that machine noise hits all alike.
        configs = ("fixed", "cs", "me_cs") + DRIFT_CONFIGS
        samples: dict[str, list[float]] = {k: [] for k in ("fmu",) + configs}
        cpu: dict[str, list[float]] = {k: [] for k in samples}
        counts: dict[str, dict] = {k: {} for k in configs}
        for config in ("me_drift_fmu", "me_drift_fmu_cpre"):  # build the controller FMUs
            time_master(500, config, onnx_path)
        for _ in range(args.repeats):
            samples["fmu"].append(time_bare_fmu(args.steps, cpu["fmu"]))
            for config in configs:
                samples[config].append(time_master(args.steps, config, onnx_path,
                                                   counts[config], cpu[config]))
        drift_counts = counts["me_drift"]
        med = {k: statistics.median(v) for k, v in samples.items()}
        med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
        labels = {"fmu": "bare FMU by fmpy (floor)", "fixed": "fixed PI", "cs": "C.S.",
                  "me_cs": "M.E. + C.S. (ONNX LS, nu-gap guard)",
                  "me_drift": "drift gain x1.5, sine 2 Hz + Cpre, M.E. + C.S. (Kalman, guard)",
                  "me_drift_no_cpre": "drift gain x1.5, sine 2 Hz, M.E. + C.S. (Kalman, guard)",
                  "me_drift_fmu": "the same, controller FMU: Kalman, guard, adaptation in C",
                  "me_drift_fmu_cpre": "the same + Cpre, controller FMU (Cpre in C too)"}
        rows = [[labels[k], f"{med[k]:.1f}", f"{med[k] / med['fmu']:.2f}",
                 f"{SAMPLE_TIME_S * 1e6 / med[k]:.0f}x",
                 f"{min(samples[k]):.1f}-{max(samples[k]):.1f}", f"{med_cpu[k]:.1f}",
                 f"{med_cpu[k] / med_cpu['fmu']:.2f}", f"{SAMPLE_TIME_S * 1e6 / med_cpu[k]:.0f}x"]
                for k in labels]
        print_table("µs per master step (median; ratio to the floor measured in this run; cpu: "
                    "the thread's CPU time, steadier than wall time on a shared machine)",
                    ["configuration", "us/step", "x floor", "real time (T=1 ms)", "range",
                     "cpu us/step", "cpu x floor", "cpu real time"], rows)
        rt, ratio = SAMPLE_TIME_S * 1e6 / med["me_cs"], med["me_cs"] / med["fmu"]
        print(f"targets: real time >= {TARGET_REALTIME:g}x: {rt:.0f}x "
              f"({'met' if rt >= TARGET_REALTIME else 'MISSED'}); step <= {TARGET_RATIO:g}x floor:"
              f" {ratio:.2f}x ({'met' if ratio <= TARGET_RATIO else 'MISSED'})")

        rt, ratio = SAMPLE_TIME_S * 1e6 / med["me_drift"], med["me_drift"] / med["fmu"]
        print(f"drift case ({drift_counts.get('updates')} model updates accepted, "
              f"{drift_counts.get('refused')} refused in {args.steps} steps): real time "
              f">= {TARGET_REALTIME:g}x: {rt:.0f}x ({'met' if rt >= TARGET_REALTIME else 'MISSED'});"
              f" step <= {TARGET_RATIO:g}x floor: {ratio:.2f}x "
              f"({'met' if ratio <= TARGET_RATIO else 'MISSED'})")
        for config in ("me_drift_no_cpre", "me_drift_fmu", "me_drift_fmu_cpre"):
            rt, ratio = SAMPLE_TIME_S * 1e6 / med[config], med[config] / med["fmu"]
            print(f"{labels[config]} ({counts[config].get('updates')} model updates accepted, "
                  f"{counts[config].get('refused')} refused): real time >= {TARGET_REALTIME:g}x:"
                  f" {rt:.0f}x ({'met' if rt >= TARGET_REALTIME else 'MISSED'}); step <= "
                  f"{TARGET_RATIO:g}x floor: {ratio:.2f}x "
                  f"({'met' if ratio <= TARGET_RATIO else 'MISSED'})")
        rt, ratio = SAMPLE_TIME_S * 1e6 / med_cpu["me_drift"], med_cpu["me_drift"] / med_cpu["fmu"]
        print(f"drift case in CPU time: {med_cpu['me_drift']:.1f} us/step = {rt:.0f}x real time "
              f"({'met' if rt >= TARGET_REALTIME else 'MISSED'}), {ratio:.2f}x the bare fmpy "
              f"step's {med_cpu['fmu']:.1f} us ({'met' if ratio <= TARGET_RATIO else 'MISSED'})")
        costs = accepted_path_costs(min(args.steps, 3000), args.repeats)
        costs.pop("_updates")
        path_us = sum(costs[k] for k in ACCEPTED_PATH_PARTS)
        costs["guard (full) + adaptation + rebuild"] = path_us
        print_table("accepted-estimate path on the drift case, µs per update (median; BLAS 1 "
                    "thread as in the loop)", ["part", "us/call"],
                    [[k, f"{v:.1f}"] for k, v in costs.items()])
        print(f"target: guard + adaptation + predictor rebuild <= {TARGET_PATH_US:g} us an update:"
              f" {path_us:.1f} us ({'met' if path_us <= TARGET_PATH_US else 'MISSED'}); with the "
              f"Cpre redesign {path_us + costs['Cpre redesign (prefilter.set_model)']:.1f} us; "
              f"bare fmpy step {med['fmu']:.1f} us, drift loop step {med['me_drift']:.1f} us "
              f"(same run)")

        fmu_costs = fmu_update_costs(args.steps, args.repeats)
        plain = next(v for k, v in fmu_costs.items() if ", plain" in k)
        accepted = next(v for k, v in fmu_costs.items() if ", accepted" in k)
        print_table("an update inside the controller FMU (the drift case without Cpre), µs per "
                    "controller step (set y, doStep, get outputs), timed in the run",
                    ["step", "us"], [[k, f"{v:.1f}"] for k, v in fmu_costs.items()])
        not_adopted = next(v for k, v in fmu_costs.items() if ", update, not adopted" in k)
        bound = accepted - plain
        print(f"from outside: adaptation + predictor rebuild ~{accepted - not_adopted:.1f} us (an "
              f"accepted update's step less one not adopted); Kalman block + guard check ~"
              f"{not_adopted - plain:.1f} us (a step with an update not adopted, refused or "
              f"unchanged, less a plain one)")
        print(f"from outside: an accepted update's step less a plain step {bound:.1f} us (the "
              f"Kalman block update and the FMI calls included; bare fmpy step "
              f"{med['fmu']:.1f} us in this run); the target is judged on the C timing below")

        for config, what in (("me_drift_fmu", "the same update"),
                             ("me_drift_fmu_cpre", "the drift case with Cpre (redesigned at "
                                                   "each accepted update)")):
            c_costs = c_update_costs(args.steps, args.repeats, tmp, config)
            c_updates, c_refused = c_costs.pop("_updates"), c_costs.pop("_refused")
            c_v_error = c_costs.pop("_v_error")
            print_table(f"{what} in C, timed inside (the FMU's model.c replaying the run's "
                        f"y(k): the run's v, max |dv| {c_v_error:.3g} V, its {c_updates:.0f} "
                        f"updates and {c_refused:.0f} refusals), µs", ["part", "us"],
                        [[k, f"{v:.2f}"] for k, v in c_costs.items()])
            path_c = c_costs["guard step, accepted update (check, adaptation, rebuild)"]
            print(f"target: guard + adaptation + predictor rebuild <= {TARGET_PATH_US:g} us an "
                  f"update, in C timed inside: {path_c:.1f} us "
                  f"({'met' if path_c <= TARGET_PATH_US else 'MISSED'})")

        parts = drift_breakdown(args.steps, args.repeats)
        total = parts["drift-case step (CPU time of this instrumented run)"]
        print_table("where a drift-case step goes (each part timed inside one run, CPU time of "
                    "the thread, µs per step)", ["part", "us/step", "share"],
                    [[k, f"{v:.2f}", f"{100 * v / total:.0f} %"] for k, v in parts.items()])

        result = breakdown(args.steps, onnx_path, args.repeats)
        parts, per_call, counts = result["parts"], result["per_call"], result["counts"]
        total = med["me_cs"]
        rows = [[name, f"{us:.2f}", f"{100 * us / total:.0f} %"] for name, us in parts.items()]
        rest = total - sum(parts.values())
        rows.append(["master overhead (remainder)", f"{rest:.2f}", f"{100 * rest / total:.0f} %"])
        rows.append(["M.E. + C.S. step (measured above)", f"{total:.2f}", "100 %"])
        print_table("breakdown of one M.E. + C.S. step (each part replayed alone, µs per step)",
                    ["part", "us/step", "share"], rows)
        print(f"recorded run: {counts['estimates']} estimates handed to the guard, "
              f"{counts['accepted']} accepted; the estimator runs only once its window of "
              f"L = {result['window_length']} samples is full")
        rows = [[name, f"{us:.1f}", f"{us / 10:.2f}"] for name, us in per_call.items()]
        print_table("per-call costs (µs) and amortised at one call per 10 samples",
                    ["call", "us/call", "us/step"], rows)
        every = total + (per_call["guard.accept(G1)"] + per_call["controller.set_model(G1)"]) / 10 \
            - parts["guard on the recorded estimates"] \
            - parts["adaptation + predictor rebuild of the accepted ones"]
        print(f"M.E. + C.S. step if every estimate passed the guard (estimated from the parts): "
              f"{every:.1f} us = {SAMPLE_TIME_S * 1e6 / every:.0f}x real time, "
              f"{every / med['fmu']:.2f}x floor")

        lat = single_row_latency(tmp, args.repeats, args.seed)
        label = lat.pop("_label")
        print_table(f"single-row latency of the study's estimator ({label}), median µs",
                    ["runtime", "us/call"], [[k, f"{v:.1f}"] for k, v in lat.items()])

        if not args.skip_scaling:
            horizons, slot_counts = (10, 20, 40, 80), (1, 2, 3, 4, 5)
            table = supervisor_scaling(horizons, slot_counts, 2000, args.repeats, args.seed)
            rows = [[str(sp), str(3 ** sp)] + [f"{table[(sp, hp)]:.1f}" if (sp, hp) in table
                                                else "-" for hp in horizons]
                    for sp in slot_counts]
            print_table("supervisor µs per decision (M = 3 controllers) vs SP and HP, BLAS default"
                        " threads (as in run_master)",
                        ["SP", "M^SP"] + [f"HP={hp}" for hp in horizons], rows)
            big = supervisor_scaling((80,), (4, 5), 2000, args.repeats, args.seed,
                                     blas_threads=1)
            print("same, BLAS limited to 1 thread (threadpoolctl): " + ", ".join(
                f"SP={sp} HP={hp}: {us:.1f}" for (sp, hp), us in big.items()))
        if args.profile:
            profile_me_cs(args.steps, onnx_path)
            profile_me_cs(args.steps, onnx_path, config="me_drift")
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_loop.py"))
