"""The exported SSP in other masters against the toolchain's own (a measurement, not a test).

    python benchmarks/interop_figures.py

Two tables, for the study's square and 2 Hz sine C.S. scenarios (fixed G4 and the random
redraw), the square M.E. + C.S. scenario, the 2 Hz sine M.E. + C.S. + Cpre scenario (Cpre in
the controller FMU), a drift case (square_cs with the plant gain drifting by 5 %/s, so that
the true plant moves off every model the controller holds) and square_cs on a plant 30 % above
G0 in gain (b1, b0 x1.3, fixed):

1. *uncompensated* archives (``cosim export ssp --no-delay-compensation``) in libcosim against
   the master with ``coupling = "delayed"`` (what such a master does): max |dy|, max |dv| and
   whether the controller and the plant index agree at every sample;
2. *compensated* archives (the default export) in libcosim and in fmpy's ``simulate_ssp``
   against ``cosim run``'s default direct coupling: max |dy| and the overshoot of both (the
   targets are 0.01 um and 0.1 percentage point), and the first sample (in s) at which the
   two run another PI (a switching decision that flips is where two such loops part); and,
   for comparison, the same master's uncompensated loop. The shipped sine 2 Hz and ramp
   20 um/s M.E. + C.S. scenarios are in this table too;
3. the controller FMU in the toolchain's own master (``cosim run --controller fmu``: the
   Kalman filter, guard, adaptation and supervisor in C) against the Python loop, on the drift
   cases of ``tests/test_fmu3.py`` (each coupling, the incremental predictor) and its 6 s case
   with many updates: the model updates and refusals of both, max |dy|, whether the PI chosen
   agrees at every sample, and the largest relative difference of the models in use.

``tests/test_interop.py`` and ``tests/test_fmu3.py`` hold the same comparisons to their
tolerances.
"""

from __future__ import annotations

import math
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

DELAYED_CASES = (("square_cs", False), ("square_cs", True), ("sine2_cs", False),
                 ("sine2_cs", True), ("square_me_cs", True), ("sine2_me_cs_cpre", True))
DIRECT_CASES = ("square_cs", "sine2_cs", "square_me_cs", "sine2_me_cs", "ramp20_me_cs",
                "sine2_me_cs_cpre", "drift", "gain_x1.3")
DRIFT = {"plant.gain_drift_per_s": 0.05}
#: square_cs on G4 with its gain 30 % up (b1, b0): a plant far from the G0 the controller holds
GAIN_X13 = {"plant.b1_scale": 1.3, "plant.b0_scale": 1.3, "plant.switch_period_s": 0.0}


def _scenario(name: str, redraw: bool = True):
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    base = "square_cs" if name in ("drift", "gain_x1.3") else name
    scenario = load_scenario(SCENARIOS_DIR / f"{base}.toml")
    if name == "drift":
        scenario = with_overrides(scenario, DRIFT)
    if name == "gain_x1.3":
        scenario = with_overrides(scenario, GAIN_X13)
    if not redraw:
        scenario = with_overrides(scenario, {"plant.switch_period_s": 0.0})
    return scenario


def compare_delayed(name: str, redraw: bool, out_dir: Path) -> tuple[float, float, bool, bool]:
    from cosim.interop.ssp import export_ssp, run_with_libcosim
    from cosim.loop.runner import simulate
    from cosim.loop.scenario import with_overrides

    scenario = _scenario(name, redraw)
    archive = export_ssp(scenario, out_dir / f"{name}-{redraw}", delay_compensation=False)
    record = run_with_libcosim(archive, scenario.step_count, scenario.sample_time_s)
    master = simulate(with_overrides(scenario, {"coupling": "delayed"})).timeseries
    return (float(np.max(np.abs(record.y_um - master["y_um"]))),
            float(np.max(np.abs(record.v_volt - master["v_volt"]))),
            bool(np.array_equal(record.controller, master["controller"])),
            bool(np.array_equal(record.plant_index, master["plant_index"])))


def _figures(scenario, y_true_um, r_um) -> tuple[float, float]:
    """``(overshoot %, RMSE um)`` of a response (NaN overshoot for a sine)."""
    from cosim.loop.metrics import compute_metrics

    t_s = np.arange(y_true_um.size) * scenario.sample_time_s
    metrics = compute_metrics(scenario.reference, t_s, r_um, y_true_um, scenario.sample_time_s)
    overshoot = metrics.get("overshoot_pct")
    return (math.nan if overshoot is None else float(overshoot)), float(metrics["rmse_um"])


def compare_direct(name: str, out_dir: Path) -> list[tuple]:
    """``(master, max |dy| um, (overshoot %, RMSE um), the direct run's, first time s at which
    the two run another PI or None)`` rows of a scenario."""
    from cosim.interop.ssp import export_ssp, run_with_fmpy, run_with_libcosim
    from cosim.loop.runner import simulate

    scenario = _scenario(name)
    direct = simulate(scenario).timeseries
    figures_direct = _figures(scenario, direct["y_true_um"], direct["r_um"])
    rows = []
    for compensated in (True, False):
        archive = export_ssp(scenario, out_dir / f"{name}-{compensated}",
                             delay_compensation=compensated)
        for master, run in (("libcosim", run_with_libcosim), ("fmpy simulate_ssp", run_with_fmpy)):
            record = run(archive, scenario.step_count, scenario.sample_time_s)
            label = f"{master}{'' if compensated else ', uncompensated'}"
            # from sample 1: a record's sample 0 holds the controller's start value
            other_pi = np.flatnonzero(record.controller[1:] != direct["controller"][1:]) + 1
            rows.append((label, float(np.max(np.abs(record.y_um - direct["y_um"]))),
                         _figures(scenario, record.y_true_um, direct["r_um"]), figures_direct,
                         None if other_pi.size == 0 else float(direct["t_s"][other_pi[0]])))
    return rows


DELAYED_COUPLING = {"coupling": "delayed"}
COMPENSATED = {"coupling": "delayed", "delay_compensation": True}
INCREMENTAL = {"control.predictor": "incremental"}
#: (drift plant, reference, what the overrides are, overrides), run for 2.5 s without Cpre:
#: tests/test_fmu3.py's cases
FMU_CONTROLLER_CASES = (
    ("gain_x1.5", "sine2", "", {}), ("poles_complex", "square", "", {}),
    ("poles_complex", "square", "delayed", DELAYED_COUPLING),
    ("gain_x1.5", "sine2", "compensated", COMPENSATED),
    ("redraw_down30", "ramp20", "compensated", COMPENSATED),
    ("gain_x1.5", "square", "incremental", INCREMENTAL),
    ("redraw_down30", "ramp20", "compensated, incremental", {**COMPENSATED, **INCREMENTAL}),
    ("poles_complex", "square", "incremental, velocity",
     {**INCREMENTAL, "control.integrator": "velocity"}))
#: sine5_me_cs made 6 s of a 5 Hz sine of 20 +- 20 um, b0 x1.3 and a 5 %/s gain drift
LONG_RUN = {"duration_s": 6.0, "reference": {"kind": "sine", "amplitude_um": 20.0,
                                             "offset_um": 20.0, "frequency_hz": 5.0},
            "plant": {"kind": "lti", "b0_scale": 1.3, "gain_drift_per_s": 0.05}}


def _controller_fmu_scenarios():
    """(label, scenario) of the third table."""
    from cosim.drift import load_suite, suite_scenario
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    suite = load_suite()
    for plant, ref, what, overrides in FMU_CONTROLLER_CASES:
        scenario = suite_scenario(suite, plant, ref, "me", plant_kind="lti")
        yield f"{plant}/{ref}" + (f", {what}" if what else ""), with_overrides(
            scenario, {"precompensator.enabled": False, "duration_s": 2.5, **overrides})
    yield "sine5_me_cs, 6 s, drift", with_overrides(
        load_scenario(SCENARIOS_DIR / "sine5_me_cs.toml"), LONG_RUN)


def compare_controller_fmu(scenario) -> tuple:
    """(updates Python / FMU, refusals Python / FMU, max |dy| um, same PI at every sample,
    largest relative difference of the models in use)."""
    from cosim.loop.runner import simulate

    python, fmu = simulate(scenario), simulate(scenario, controller_kind="fmu")
    dy = float(np.max(np.abs(python.timeseries["y_um"] - fmu.timeseries["y_um"])))
    same_pi = bool(np.array_equal(python.timeseries["controller"], fmu.timeseries["controller"]))
    models = [np.array([[m.b1, m.b0, m.a1, m.a0] for _, m in run.models_in_use])
              for run in (python, fmu)]
    model_rel = (float(np.max(np.abs(models[1] / models[0] - 1.0)))
                 if models[0].shape == models[1].shape and models[0].size else math.nan)
    return ((python.metrics["model_updates"], fmu.metrics["model_updates"]),
            (python.metrics["rejected_estimates"], fmu.metrics["rejected_estimates"]),
            dy, same_pi, model_rel)


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        print("uncompensated SSP in libcosim vs the master with coupling = \"delayed\"")
        print(f"{'scenario':<16} {'plant':<22} {'max|dy| um':>11} {'max|dv| V':>11}  "
              "controller  plant")
        for name, redraw in DELAYED_CASES:
            dy, dv, same_c, same_p = compare_delayed(name, redraw, Path(tmp))
            plant = "redrawn every 0.5 s" if redraw else "fixed G4"
            print(f"{name:<16} {plant:<22} {dy:11.2e} {dv:11.2e}  {'same' if same_c else 'DIFF':<10}  "
                  f"{'same' if same_p else 'DIFF'}")
        print()
        print("compensated SSP (the default export) vs cosim run, coupling = \"direct\"")
        print(f"{'scenario':<16} {'master':<34} {'max|dy| um':>11} {'overshoot %':>12} "
              f"{'direct %':>9} {'RMSE um':>8} {'direct':>8} {'other PI from s':>16}")
        for name in DIRECT_CASES:
            label = "square_cs+drift" if name == "drift" else name
            for master, dy, (overshoot, rmse), (os_direct, rmse_direct), other_pi_s in \
                    compare_direct(name, Path(tmp)):
                parted = "never" if other_pi_s is None else f"{other_pi_s:.3f}"
                print(f"{label:<16} {master:<34} {dy:11.2e} {overshoot:12.4f} {os_direct:9.4f} "
                      f"{rmse:8.4f} {rmse_direct:8.4f} {parted:>16}")
    print(f"(drift case: square_cs with {DRIFT}; plants redrawn every 0.5 s, seed 1)")
    print()
    print("the controller FMU in cosim's master (--controller fmu) vs the Python loop, M.E. + C.S.")
    print(f"{'case':<46} {'updates':>9} {'refused':>9} {'max|dy| um':>11}  {'PI':<5} "
          f"{'models rel':>10}   (updates, refused: Python / FMU; models rel: the largest "
          "relative difference of the models in use)")
    for label, scenario in _controller_fmu_scenarios():
        updates, refused, dy, same_pi, model_rel = compare_controller_fmu(scenario)
        print(f"{label:<46} {updates[0]:>4}/{updates[1]:<4} {refused[0]:>4}/{refused[1]:<4} "
              f"{dy:11.2e}  {'same' if same_pi else 'DIFF':<5} {model_rel:10.2e}")
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "interop_figures.py"))
