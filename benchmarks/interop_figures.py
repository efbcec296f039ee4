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
   20 um/s M.E. + C.S. scenarios are in this table too.

``tests/test_interop.py`` holds the same comparisons to their tolerances.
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
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "interop_figures.py"))
