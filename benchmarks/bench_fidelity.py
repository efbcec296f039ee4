"""Study fidelity: pre-compensator accuracy, plant redraw, slot-boundary overshoot (not a test).

    python benchmarks/bench_fidelity.py            # ~1-2 min on the in-process plant

Prints five tables, each from runs of the shipped scenarios on the in-process LTI plant (equal
to the plant FMU to 1e-9) with the study's redraw (true plant drawn from G1..G10 every 0.5 s):

1. C.S. + Cpre on the study's seed (1), sines at 2, 5 and 8 Hz: steady-state RMSE (t >= 1 s) as a
   percentage of C.S.'s, for the study's design (continuous Cpre, one per controller, the
   supervisor scoring against the filtered reference: the former behaviour) and each fix alone
   and together.  Targets: <= 2 % at 2 Hz, <= 4 % at 5 and 8 Hz.
2. M.E. + C.S. + Cpre on redraw seeds 1-10 against C.S. on the same seed, with the true plant
   model handed to the supervisor (an oracle estimator: it needs a good estimator, and the
   oracle bounds what one can give) through the earlier nu-gap guard and through the default
   one, and with the shipped estimator.  Target: <= 1 % on every seed.
3. The plant redraw: max |e| and RMSE over the run, in steady state, and in steady state
   without the 50 ms after each redraw, for ``plant.redraw_state`` physical and canonical.
4. Slot-boundary decisions on the square: overshoot against where the edge falls in the
   7-sample decision grid; every-sample decisions with the shared and the velocity-form PIs.
5. The shipped robustness case (hysteresis, noise, redraw) as shipped, and with its estimation
   and then its Cpre switched off: steady and whole-run RMSE.
"""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

ROOT = Path(__file__).resolve().parent.parent
FREQUENCIES_HZ = (2.0, 5.0, 8.0)
SEEDS = tuple(range(1, 11))


class OracleEstimator:
    """Returns the true active plant every sample (what a perfect estimator would give).

    The plant schedule is recomputed from the scenario's redraw seed with the same
    counter-based generator as the plant, so the oracle needs no access to the plant.
    """

    def __init__(self, scenario):
        from cosim.loop.runner import scaled_plants
        from cosim.plant.counter_rng import STREAM_REDRAW, redraw_index, stream_key
        from cosim.plant.data import load_plant_set
        from cosim.plant.lti import switch_interval

        self._plants = scaled_plants(scenario.plant, load_plant_set().identified)
        self._key = stream_key(scenario.switch_seed, STREAM_REDRAW)
        self._sample_time_s = scenario.sample_time_s
        self._period_s = scenario.plant.switch_period_s
        self._active = scenario.plant.active_index
        self._redraw_index, self._interval = redraw_index, switch_interval
        self._k = 0

    def update(self, y_um, v_volt):  # noqa: ARG002 - the oracle ignores the data
        t_s = self._k * self._sample_time_s
        self._k += 1
        index = self._active
        if self._period_s > 0.0:
            index = self._redraw_index(self._key, self._interval(t_s, self._period_s),
                                       len(self._plants))
        return self._plants[index - 1]

    def reset(self):
        self._k = 0


class _FilteredScoring:
    """A supervisor that scores against the reference it is driven with (the former rule)."""

    def __init__(self, inner):
        self._inner = inner
        self.lookahead_samples = inner.lookahead_samples

    def __getattr__(self, name):
        return getattr(self._inner, name)

    @property
    def active_controller(self):
        return self._inner.active_controller

    @property
    def gains(self):
        return self._inner.gains

    def command(self, r_future_um, y_um, r_score_um=None):  # noqa: ARG002 - dropped on purpose
        return self._inner.command(r_future_um, y_um)


@contextlib.contextmanager
def filtered_scoring():
    """Run :func:`cosim.loop.runner.simulate` with the former scoring (benchmark only)."""
    import cosim.loop.runner as runner

    original = runner.make_controller
    runner.make_controller = lambda *a, **k: _FilteredScoring(original(*a, **k))
    try:
        yield
    finally:
        runner.make_controller = original


def sine_scenario(f_hz: float, seed: int, **overrides):
    from cosim.loop.scenario import load_scenario, with_overrides

    base = load_scenario(ROOT / "scenarios" / "sine2_cs.toml")
    return with_overrides(base, {"reference.frequency_hz": f_hz, "plant.kind": "lti",
                                 "plant.switch_seed": seed, "outputs.plot": False, **overrides})


def steady_rmse_um(scenario, estimator=None) -> float:
    from cosim.loop.runner import simulate

    return simulate(scenario, estimator=estimator).metrics["rmse_steady_um"]


def table_cpre_seed1() -> list[str]:
    variants = (
        ("study: continuous, per controller, scored vs filtered r", "continuous",
         "per_controller", True),
        ("continuous, shared, scored vs raw r", "continuous", "shared", False),
        ("sampled, per controller, scored vs filtered r", "sampled", "per_controller", True),
        ("sampled, per controller, scored vs raw r", "sampled", "per_controller", False),
        ("**sampled, shared, scored vs raw r (default)**", "sampled", "shared", False),
    )
    lines = ["| C.S. + Cpre, seed 1, steady RMSE % of C.S. | 2 Hz | 5 Hz | 8 Hz |",
             "|---|---|---|---|"]
    cs = {f: steady_rmse_um(sine_scenario(f, 1)) for f in FREQUENCIES_HZ}
    lines.append("| C.S. (µm) | " + " | ".join(f"{cs[f]:.4f}" for f in FREQUENCIES_HZ) + " |")
    for label, design, bank, filtered in variants:
        cells = []
        for f in FREQUENCIES_HZ:
            scenario = sine_scenario(f, 1, **{"precompensator.enabled": True,
                                              "precompensator.design": design,
                                              "precompensator.bank": bank})
            with filtered_scoring() if filtered else contextlib.nullcontext():
                cells.append(f"{100 * steady_rmse_um(scenario) / cs[f]:.2f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("| target | 2 | 4 | 4 |")
    return lines


def table_me_seeds() -> list[str]:
    lines = ["| M.E. + C.S. + Cpre, steady RMSE % of C.S. | f Hz | seeds 1-10 | worst |",
             "|---|---|---|---|"]
    for label, kind, guard in (("C.S. + Cpre (G0 only)", "none", None),
                               ("oracle through the nu-gap guard", "oracle", "nugap"),
                               ("oracle: the true plant model", "oracle", None),
                               ("shipped estimator (kalman)", "kalman", None)):
        for f in FREQUENCIES_HZ:
            shares = []
            for seed in SEEDS:
                cs = steady_rmse_um(sine_scenario(f, seed))
                overrides = {"precompensator.enabled": True}
                if kind != "none":
                    overrides["estimation.enabled"] = True
                if guard is not None:
                    overrides["estimation.guard"] = guard
                scenario = sine_scenario(f, seed, **overrides)
                estimator = OracleEstimator(scenario) if kind == "oracle" else None
                shares.append(100 * steady_rmse_um(scenario, estimator) / cs)
            lines.append(f"| {label} | {f:g} | " + " ".join(f"{s:.2f}" for s in shares)
                         + f" | {max(shares):.2f} |")
    lines.append("| target | | | 1 |")
    return lines


def table_redraw() -> list[str]:
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides

    keys = ("max_abs_error_um", "rmse_um", "max_abs_error_steady_um", "rmse_steady_um",
            "max_abs_error_steady_no_redraw_um", "rmse_steady_no_redraw_um")
    lines = ["| C.S., seed 1 | redraw | max \\|e\\| run | RMSE run | max \\|e\\| t ≥ 1 s | "
             "RMSE t ≥ 1 s | max \\|e\\| t ≥ 1 s w/o 50 ms after redraws | RMSE idem |",
             "|---|---|---|---|---|---|---|---|"]
    for name in ("ramp20_cs", "ramp50_cs", "sine2_cs", "square_cs"):
        for state in ("physical", "canonical"):
            scenario = with_overrides(load_scenario(ROOT / "scenarios" / f"{name}.toml"),
                                      {"plant.kind": "lti", "plant.redraw_state": state,
                                       "outputs.plot": False})
            m = simulate(scenario).metrics
            lines.append(f"| {name} | {state} | " + " | ".join(f"{m[k]:.4f}" for k in keys)
                         + " |")
    return lines


def table_slot_phase() -> list[str]:
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides

    base = load_scenario(ROOT / "scenarios" / "square_cs.toml")
    lines = ["| square, slot-boundary decisions: edge at | samples after the last decision | "
             "overshoot % (redraw, seed 1) | overshoot % (fixed G4) | f samples after the edge |",
             "|---|---|---|---|---|"]
    for shift in range(7):
        edge_s = 1.5 + shift * 1e-3
        row = []
        for extra in ({}, {"plant.switch_period_s": 0.0}):
            result = simulate(with_overrides(base, {
                "plant.kind": "lti", "control.decision": "slot_boundary",
                "reference.first_rise_s": edge_s, "outputs.plot": False, **extra}))
            row.append(result)
        edge = int(round(edge_s / base.sample_time_s))
        controller = row[0].timeseries["controller"]
        held_fast = int(np.argmax(controller[edge:] != 0))
        lines.append(f"| {edge_s:.3f} s | {edge % 7} | {row[0].metrics['overshoot_pct']:.2f} | "
                     f"{row[1].metrics['overshoot_pct']:.2f} | {held_fast} |")
    every = simulate(with_overrides(base, {"plant.kind": "lti", "outputs.plot": False}))
    lines.append(f"| every-sample decisions (1.500 s) | – | {every.metrics['overshoot_pct']:.2f} "
                 "| | |")
    velocity = simulate(with_overrides(base, {"plant.kind": "lti", "outputs.plot": False,
                                              "control.integrator": "velocity"}))
    lines.append("| every-sample decisions, velocity-form PIs (1.500 s) | – | "
                 f"{velocity.metrics['overshoot_pct']:.2f} | | |")
    return lines


def table_robust_case() -> list[str]:
    """The shipped robustness case (Bouc-Wen hysteresis, 2 nm noise, the redraw) as shipped and
    with its estimation, then its Cpre too, switched off: steady RMSE (t >= 1 s)."""
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides

    base = load_scenario(ROOT / "scenarios" / "robust_sine2_me_cs_cpre.toml")
    lines = ["| robust_sine2_me_cs_cpre (in-process plant) | steady RMSE (µm) | whole-run RMSE (µm) |",
             "|---|---|---|"]
    for label, extra in (("as shipped: M.E. + C.S. + Cpre", {}),
                         ("estimation off: C.S. + Cpre", {"estimation.enabled": False}),
                         ("estimation and Cpre off: C.S.", {"estimation.enabled": False,
                                                            "precompensator.enabled": False})):
        metrics = simulate(with_overrides(base, {"plant.kind": "lti", "outputs.plot": False,
                                                 **extra})).metrics
        lines.append(f"| {label} | {metrics['rmse_steady_um']:.4f} | {metrics['rmse_um']:.4f} |")
    return lines


def main() -> int:
    start = time.perf_counter()
    for title, table in (("Pre-compensator, study's seed", table_cpre_seed1),
                         ("Pre-compensator with a model, redraw seeds 1-10", table_me_seeds),
                         ("Plant redraw", table_redraw),
                         ("Slot-boundary decisions", table_slot_phase),
                         ("The robustness case", table_robust_case)):
        print(f"\n{title}\n")
        print("\n".join(table()))
    print(f"\n({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_fidelity.py"))
