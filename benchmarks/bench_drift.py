"""Estimation targets: the drift suite and the study's own scenarios, C.S. against M.E. + C.S.
and the oracle, each figure measured here (no timing: this is about tracking).

1. The drift suite (``scenarios/drift/suite.toml``, :mod:`cosim.drift`): per case the figure
   after the reference's first period (square: overshoot at the second rising edge; others:
   RMSE), the oracle's gain over C.S., the share of it M.E. + C.S. recovers with the shipped
   default estimator, M.E. against the worse of C.S. and the oracle; the targets:
   - where the oracle gains >= 10 %, M.E. recovers >= 80 % of it;
   - on no case is M.E. more than 2 % worse than the worse of C.S. and the oracle;
2. on every case missed, what an exact model gives: the true plant handed to the adapted bank
   at every change, no guard in between (for the hysteresis plant also its effective linear
   part, ``(1 - alpha)`` times the linear plant: Bouc-Wen's incremental gain away from the
   saturation of h), and M.E.'s own estimates with no guard, to tell a miss the estimator
   could close from one no correct model closes; and the exact model with its b1 alone 1 %
   off either way, to show how finely the case's figure resolves a model error;
   and where the M.E. run loses: just before the scored span and 0.2 s into it, the estimator's
   latest estimate and the guard's model in use against the true linear plant, coefficient by
   coefficient, and how many times better the estimate explains the guard's window (an
   estimate near the truth that explains the window far better, with a model in use far from
   it, is a miss of the guard, not of the estimator);
3. the study's scenarios as shipped (``scenarios/<input>_cs.toml`` against ``_me_cs`` and, for
   the sines, C.S. + Cpre against ``_me_cs_cpre``), whole-run figures as the study reports
   them and the oracle beside them; target: M.E. + C.S. within 1 % of C.S.; for each one
   missed, the true model handed to the adapted bank D samples after every change (no guard):
   how soon an estimate would have to be adopted; the same scenario with the published bank
   kept (the predictor takes the models, the PIs are not adapted: the true model at once, the
   guarded oracle and M.E.), to split the loss into adaptation and adoption latency; and the
   spans of 0.1 s where M.E. loses.

    python benchmarks/bench_drift.py [--plant fmu|lti] [--estimator NAME]
                                     [--predictor level|incremental] [--json PATH]

``--predictor`` sets ``[control] predictor`` in every run (C.S., M.E., the oracle and the
exact-model rows alike; default: the files', ``level``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's cosim

STUDY = (("square", "square_cs", "square_me_cs", False), ("ramp20", "ramp20_cs", "ramp20_me_cs", False),
         ("ramp50", "ramp50_cs", "ramp50_me_cs", False), ("sine2", "sine2_cs", "sine2_me_cs", False),
         ("sine5", "sine5_cs", "sine5_me_cs", False), ("sine2", "sine2_cs", "sine2_me_cs_cpre", True),
         ("sine5", "sine5_cs", "sine5_me_cs_cpre", True))
STUDY_TOLERANCE = 0.01


def _control_overrides(control: dict | None) -> dict:
    """``control`` as dotted scenario overrides (``{"control.predictor": ...}``)."""
    return {f"control.{key}": value for key, value in (control or {}).items()}


def study_rows(plant: str | None, estimator: str | None, control: dict | None = None):
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    rows = []
    for name, cs_file, me_file, cpre in STUDY:
        over = {} if plant is None else {"plant.kind": plant}
        over.update(_control_overrides(control))
        me = with_overrides(load_scenario(SCENARIOS_DIR / f"{me_file}.toml"), over)
        if estimator is not None:
            me = with_overrides(me, {"estimation.estimator": estimator})
        cs = with_overrides(me, {"estimation.enabled": False}) if cpre else \
            with_overrides(load_scenario(SCENARIOS_DIR / f"{cs_file}.toml"), over)
        oracle = with_overrides(me, {"estimation.estimator": "oracle"})
        key = "overshoot_pct" if name == "square" else "rmse_um"
        figures = [simulate(s).metrics for s in (cs, me, oracle)]
        rows.append((me_file, key, *[m[key] for m in figures], figures[1]["model_updates"]))
    return rows


class _Unguarded:
    """Passes every changed model through (the exact-model rows only: no guard at all)."""

    rejected_count = 0

    def __init__(self):
        self._last = None

    def accept(self, model):
        values = (model.b1, model.b0, model.a1, model.a0)
        if values == self._last:
            return None
        self._last = values
        return model


class _ScaledTruth:
    """The true linear plant with its numerator coefficients scaled: ``b1`` and ``b0`` both by
    1 - alpha for the hysteresis plant's effective model (Bouc-Wen's incremental gain), b1
    alone for the figure-resolution columns."""

    def __init__(self, plant, b1: float = 1.0, b0: float = 1.0):
        self.plant, self.b1, self.b0 = plant, b1, b0

    def reset(self):
        pass

    def update(self, y_um, v_volt):  # noqa: ARG002 - an exact model ignores the data
        from cosim.plant.data import PlantModel

        m = self.plant.true_model()
        return PlantModel("scaled truth", m.b1 * self.b1, m.b0 * self.b0, m.a1, m.a0)


B1_FACTORS = (0.99, 1.01)
"""The exact model's b1 off by 1 % either way: how finely a missed case's figure resolves."""


def simulate_unadapted(scenario, make=None):
    """``simulate(scenario)`` (through :func:`simulate_with` when ``make`` is given) with the
    published bank kept: the predictor takes every model the guard passes, the PIs are not
    adapted to it."""
    import cosim.loop.runner as runner

    from cosim.loop.scenario import with_overrides

    build = runner.make_controller

    def unadapted(scenario, *args):  # the runner's controller as it builds it without M.E.
        return build(with_overrides(scenario, {"estimation.enabled": False}), *args)

    runner.make_controller = unadapted
    try:
        return runner.simulate(scenario) if make is None else simulate_with(scenario, make)
    finally:
        runner.make_controller = build


def simulate_with(scenario, make):
    """``simulate(scenario)`` with its estimator and guard built by ``make(scenario, nominal,
    plant, build)`` instead (``build`` is the runner's own builder, to wrap or to ignore); the
    runner is restored afterwards."""
    import cosim.loop.runner as runner

    build = runner.make_estimator_and_guard
    runner.make_estimator_and_guard = lambda s, nominal, plant=None: make(s, nominal, plant, build)
    try:
        return runner.simulate(scenario)
    finally:
        runner.make_estimator_and_guard = build


def exact_model_rows(doc: dict, plant_kind: str | None, control: dict | None = None):
    """(case, M.E., oracle, exact model unguarded, effective model or None, C.S., M.E.'s own
    estimates unguarded, (the exact model with b1 x each of B1_FACTORS, unguarded)) for every
    missed case of ``doc``."""
    from cosim.drift import case_scores, load_suite, suite_scenario

    suite = load_suite()
    rows = []
    for name in doc["summary"]["failures"]:
        plant, ref = name.split("/")
        case = doc["cases"][name]
        scenario = suite_scenario(suite, plant, ref, "oracle", plant_kind=plant_kind,
                                  control=control)
        figures = []
        alpha = float(suite.plants[plant].get("hysteresis_alpha", 0.0))
        me_scenario = suite_scenario(suite, plant, ref, "me", plant_kind=plant_kind,
                                     control=control)
        runs = [(scenario, 1.0)] + ([(scenario, 1.0 - alpha)] if alpha else []) + [(me_scenario, 1.0)]
        for run_scenario, gain in runs:
            def make(s, nominal, plant, build, gain=gain):
                estimator, _guard = build(s, nominal, plant)
                truth = _ScaledTruth(plant, b1=gain, b0=gain)
                return (estimator if gain == 1.0 else truth), _Unguarded()
            result = simulate_with(run_scenario, make)
            figures.append(case_scores(result, suite.references[ref].score_from_s)["figure"])
        resolution = []
        for factor in B1_FACTORS:
            def make(s, nominal, plant, build, factor=factor):  # noqa: ARG001 - no build
                return _ScaledTruth(plant, b1=factor), _Unguarded()
            result = simulate_with(scenario, make)
            resolution.append(case_scores(result, suite.references[ref].score_from_s)["figure"])
        rows.append((name, case["me"]["figure"], case["oracle"]["figure"], figures[0],
                     figures[1] if alpha else None, case["cs"]["figure"], figures[-1],
                     tuple(resolution)))
    return rows


COEFFICIENTS = ("b1", "b0", "a1", "a0")
SNAPSHOTS_AFTER_SCORE_S = (-0.005, 0.2)
"""When the missed cases' estimate is compared with the truth: at the last update before the
scored span starts (the model the loop enters it with: for the square, before the scored edge
has moved anything) and 0.2 s into it (the guard's 200-sample window then holds the
scored edge, or the ramp's first 0.2 s)."""


def _window_ratio(guard, model) -> float | None:
    """The guard's window equation error of its model in use over that of ``model``; None for
    a guard without a data window, an unphysical ``model``, or a model in use that explains
    the window within the guard's floor (no evidence either way)."""
    x = guard._physical(model) if hasattr(guard, "_window_gram") else None  # noqa: SLF001
    if x is None:
        return None
    gram = guard._window_gram()  # noqa: SLF001 - the guard's own evidence
    c_used = guard._model_in_use()[2]  # noqa: SLF001
    error_in_use = float(c_used @ gram @ c_used)
    if not error_in_use > guard._floor:  # noqa: SLF001
        return None
    return error_in_use / guard._error(gram, x)  # noqa: SLF001


def estimate_error_rows(doc: dict, plant_kind: str | None, control: dict | None = None):
    """Where each missed case of ``doc`` loses, in its M.E. run: for every moment of
    :data:`SNAPSHOTS_AFTER_SCORE_S`, ``(case, time s, estimate errors %, model-in-use errors %,
    window ratio)``.  The errors are ``100 (value / true - 1)`` per coefficient against the true
    linear plant then; the ratio is the guard's window equation error of the model in use over
    that of the estimate (how much better the estimate explains the recent data; see
    :func:`_window_ratio`)."""
    from cosim.drift import load_suite, suite_scenario

    suite = load_suite()
    rows = []
    for name in doc["summary"]["failures"]:
        plant_name, ref = name.split("/")
        moments_s = [suite.references[ref].score_from_s + t for t in SNAPSHOTS_AFTER_SCORE_S]
        seen = []

        def make(s, nominal, plant, build, seen=seen, moments_s=moments_s):
            estimator, guard = build(s, nominal, plant)
            accept = guard.accept

            def recording_accept(model):
                if len(seen) < len(moments_s) and plant.time_s >= moments_s[len(seen)]:
                    seen.append((plant.time_s, model, guard.last_good, plant.true_model(),
                                 _window_ratio(guard, model)))
                return accept(model)
            guard.accept = recording_accept
            return estimator, guard
        simulate_with(suite_scenario(suite, plant_name, ref, "me", plant_kind=plant_kind,
                                     control=control), make)

        for time_s, estimate, in_use, truth, ratio in seen:
            def errors(model, truth=truth):
                return [100.0 * (getattr(model, c) / getattr(truth, c) - 1.0) for c in COEFFICIENTS]
            rows.append((name, time_s, errors(estimate), errors(in_use), ratio))
    return rows


class _DelayedTruth:
    """The true plant as it was ``delay_samples`` samples ago (the delayed-truth rows only)."""

    def __init__(self, plant, delay_samples: int):
        self.plant, self.delay_samples, self._history = plant, int(delay_samples), []

    def reset(self):
        self._history = []

    def update(self, y_um, v_volt):  # noqa: ARG002 - an exact model ignores the data
        self._history.append(self.plant.true_model())
        return self._history[max(0, len(self._history) - 1 - self.delay_samples)]


DELAYS_SAMPLES = (0, 10, 20, 50)


def delayed_truth_rows(me_file: str, plant_kind: str | None, control: dict | None = None):
    """Whole-run RMSE of ``me_file`` with the true model adopted D samples late, no guard."""
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    over = {"estimation.estimator": "oracle", **_control_overrides(control)}
    if plant_kind is not None:
        over["plant.kind"] = plant_kind
    scenario = with_overrides(load_scenario(SCENARIOS_DIR / f"{me_file}.toml"), over)
    figures = []
    for delay in DELAYS_SAMPLES:
        def make(s, nominal, plant, build, delay=delay):  # noqa: ARG001 - the truth, no build
            return _DelayedTruth(plant, delay), _Unguarded()
        figures.append(simulate_with(scenario, make).metrics["rmse_um"])
    return figures


def unadapted_rows(me_file: str, plant_kind: str | None, control: dict | None = None):
    """Whole-run RMSE of ``me_file`` with the published bank kept (the predictor alone takes
    the models): (the true model at once, no guard; the oracle, guarded; M.E.). The guard is
    unchanged: its bank check still tests the bank it would adapt to a candidate."""
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    over = dict(_control_overrides(control))
    if plant_kind is not None:
        over["plant.kind"] = plant_kind
    me = with_overrides(load_scenario(SCENARIOS_DIR / f"{me_file}.toml"), over)
    oracle = with_overrides(me, {"estimation.estimator": "oracle"})

    def exact(s, nominal, plant, build):  # noqa: ARG001 - the truth, no build
        return _DelayedTruth(plant, 0), _Unguarded()
    return tuple(simulate_unadapted(*run).metrics["rmse_um"]
                 for run in ((oracle, exact), (oracle,), (me,)))


def loss_by_span(me_file: str, plant_kind: str | None, span_s: float = 0.1,
                 control: dict | None = None):
    """Where a study scenario's M.E. run loses against C.S.: per ``span_s`` of the run, the RMSE
    (um) of C.S., M.E. + C.S. and the oracle, and the samples at which M.E. runs another PI than
    C.S.; only the spans where M.E. is more than 2 % off C.S. (rows of
    ``(start s, cs, me, oracle, samples with another PI)``)."""
    import numpy as np

    from cosim.loop.runner import simulate
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    over = {} if plant_kind is None else {"plant.kind": plant_kind}
    over.update(_control_overrides(control))
    me_scenario = with_overrides(load_scenario(SCENARIOS_DIR / f"{me_file}.toml"), over)
    runs = [simulate(with_overrides(me_scenario, extra)).timeseries for extra in (
        {"estimation.enabled": False}, {}, {"estimation.estimator": "oracle"})]
    t_s = runs[0]["t_s"]
    errors = [run["y_true_um"] - run["r_um"] for run in runs]
    rows = []
    for start in np.arange(0.0, t_s[-1], span_s):
        span = (t_s >= start - 1e-9) & (t_s < start + span_s - 1e-9)
        cs, me, oracle = (float(np.sqrt(np.mean(e[span] ** 2))) for e in errors)
        if abs(me / cs - 1.0) > 0.02:
            other_pi = int(np.count_nonzero(runs[1]["controller"][span] != runs[0]["controller"][span]))
            rows.append((float(start), cs, me, oracle, other_pi))
    return rows


WORSE_THAN_CS = 0.02
"""M.E. + C.S. this much worse than C.S. alone is listed by :func:`worse_than_cs_line`."""


def worse_than_cs_line(doc: dict) -> str:
    """The cases where M.E. + C.S. is more than 2 % worse than C.S. alone, and how many of them
    the oracle is too: the ≤ 2 % target is judged against the worse of C.S. and the oracle,
    because an exact model restores the nominal design, which a detuned C.S. loop beats on
    some plants (a ramp's lag, a square's overshoot)."""
    cases = doc["cases"]
    worse = [name for name, c in cases.items()
             if c["me"]["figure"] > (1.0 + WORSE_THAN_CS) * c["cs"]["figure"]]
    oracle_too = [name for name in worse if cases[name]["oracle"]["figure"]
                  > (1.0 + WORSE_THAN_CS) * cases[name]["cs"]["figure"]]
    alone = [name for name in worse if name not in oracle_too]
    return (f"M.E. + C.S. more than {100 * WORSE_THAN_CS:g} % worse than C.S. alone: {len(worse)} "
            f"of {len(cases)} cases, the oracle too on {len(oracle_too)} of them (the exact model "
            f"restores the nominal design; C.S. on the drifted plant is a detuned loop)"
            + (f"; M.E. but not the oracle: {', '.join(alone)}" if alone else "")
            + (f"\n  {', '.join(worse)}" if worse else ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plant", choices=("fmu", "lti"), default=None,
                        help="override plant.kind (default: the files', the FMU)")
    parser.add_argument("--estimator", default=None, help="the M.E. estimator (default: shipped)")
    parser.add_argument("--predictor", choices=("level", "incremental"), default=None,
                        help="[control] predictor of every run (default: the files', level)")
    parser.add_argument("--json", default=None, help="also write the drift document here")
    parser.add_argument("--skip-study", action="store_true")
    args = parser.parse_args(argv)
    from cosim.drift import load_suite, run_suite, suite_table

    control = None if args.predictor is None else {"predictor": args.predictor}
    start = time.perf_counter()
    doc = run_suite(load_suite(), args.estimator, args.plant, control=control)
    predictor = f", {args.predictor} predictor" if args.predictor else ""
    print(f"drift suite ({doc['estimator']} estimator, {doc['plant_kind']} plant{predictor}), "
          "figures after the first period:\n")
    print(suite_table(doc))
    s = doc["summary"]
    print(f"targets: recovery >= 80 % where the oracle gains >= 10 %: {s['recovery_met']} of "
          f"{s['recovery_cases']} cases; within 2 % of the worse of C.S. and the oracle: "
          f"{s['worse_met']} of {s['cases']} cases; missed: {', '.join(s['failures']) or 'none'}")
    print(worse_than_cs_line(doc))
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2, sort_keys=True) + "\n")
    if s["failures"]:
        print("\nthe missed cases with an exact model (the true plant handed to the adapted bank "
              "at every change, no guard):\n")
        print("| case | C.S. | M.E. + C.S. | oracle (guarded) | exact model, unguarded | "
              "exact model with b1 " + " / ".join(f"x{f:g}" for f in B1_FACTORS) + ", unguarded | "
              "effective model (1 - alpha) G, unguarded | M.E.'s own estimates, unguarded | "
              "limit (worse of C.S. and oracle + 2 %) |")
        print("|---|---|---|---|---|---|---|---|---|")
        for name, me, oracle, exact, effective, cs, me_unguarded, resolution in exact_model_rows(
                doc, args.plant, control):
            eff = "—" if effective is None else f"{effective:.4g}"
            res = " / ".join(f"{f:.4g}" for f in resolution)
            print(f"| {name} | {cs:.4g} | {me:.4g} | {oracle:.4g} | {exact:.4g} | {res} | {eff} | "
                  f"{me_unguarded:.4g} | {max(cs, oracle) * 1.02:.4g} |")
        print("\nwhere each missed case loses, in its M.E. run just before the scored span and "
              f"{SNAPSHOTS_AFTER_SCORE_S[1]:g} s into it: the estimator's latest estimate and the "
              "guard's model in use against the true linear plant (% per coefficient), and how "
              "many times better the estimate explains the guard's window than the model in use "
              "does (— while the model in use explains it within the guard's floor):\n")
        print("| case | t (s) | " + " | ".join(f"estimate {c}" for c in COEFFICIENTS) + " | "
              + " | ".join(f"in use {c}" for c in COEFFICIENTS) + " | window error, in use / estimate |")
        print("|---|---|" + "---|" * (2 * len(COEFFICIENTS) + 1))
        for name, time_s, estimate, in_use, ratio in estimate_error_rows(doc, args.plant, control):
            print(f"| {name} | {time_s:.2f} | " + " | ".join(f"{e:+.1f} %" for e in estimate + in_use)
                  + f" | {'—' if ratio is None else f'{ratio:.3g}'} |")
    if not args.skip_study:
        print("\nthe study's scenarios as shipped (whole-run figures; square: overshoot % of the "
              "first edge, others RMSE um):\n")
        print("| scenario | figure | C.S. | M.E. + C.S. | oracle | M.E. vs C.S. | oracle vs C.S. | "
              "updates | within 1 % |")
        print("|---|---|---|---|---|---|---|---|---|")
        met = 0
        rows = study_rows(args.plant, args.estimator, control)
        for name, key, cs, me, oracle, updates in rows:
            ok = me / cs - 1 <= STUDY_TOLERANCE  # better than C.S. is no miss
            met += ok
            print(f"| {name} | {key} | {cs:.4g} | {me:.4g} | {oracle:.4g} | {100 * (me / cs - 1):+.2f} %"
                  f" | {100 * (oracle / cs - 1):+.2f} % | {updates} | {'yes' if ok else 'NO'} |")
        print(f"\ntarget: M.E. + C.S. at most 1 % worse than C.S. on the study's scenarios: {met} of "
              f"{len(rows)}")
        missed = [(name, cs) for name, key, cs, me, _o, _u in rows
                  if key == "rmse_um" and me / cs - 1 > STUDY_TOLERANCE]
        if missed:
            print("\nthe missed ones with the true model adopted D samples after every redraw "
                  "(no guard), RMSE um and against C.S.:\n")
            print("| scenario | " + " | ".join(f"D = {d}" for d in DELAYS_SAMPLES) + " |")
            print("|---|" + "---|" * len(DELAYS_SAMPLES))
            for name, cs in missed:
                cells = [f"{f:.4g} ({100 * (f / cs - 1):+.1f} %)"
                         for f in delayed_truth_rows(name, args.plant, control)]
                print(f"| {name} | " + " | ".join(cells) + " |")
            print("\nthe same with the published bank kept (the predictor takes the models, the "
                  "PIs are not adapted), RMSE um and against C.S.:\n")
            print("| scenario | true model at once, no guard | oracle (guarded) | M.E. + C.S. |")
            print("|---|---|---|---|")
            for name, cs in missed:
                cells = [f"{f:.4g} ({100 * (f / cs - 1):+.2f} %)"
                         for f in unadapted_rows(name, args.plant, control)]
                print(f"| {name} | " + " | ".join(cells) + " |")
            print("\nwhere they lose: the spans of 0.1 s where M.E. + C.S. is more than 2 % off "
                  "C.S. (RMSE um), and the samples in each at which M.E. runs another PI than "
                  "C.S.:\n")
            print("| scenario | span (s) | C.S. | M.E. + C.S. | oracle | samples with another PI |")
            print("|---|---|---|---|---|---|")
            for name, _cs in missed:
                for from_s, cs, me, oracle, other_pi in loss_by_span(name, args.plant,
                                                                     control=control):
                    print(f"| {name} | {from_s:.1f}-{from_s + 0.1:.1f} | {cs:.4f} | {me:.4f} | "
                          f"{oracle:.4f} | {other_pi} |")
    print(f"\n({time.perf_counter() - start:.0f} s)")
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_drift.py"))
