"""The plant FMU in model exchange under fmpy: a sampled input given as held samples, against
one row a sample (interpolated), each against the exact zero-order-hold response.

    python docs/examples/me_held_input.py [pzt_stage.fmu]     # default: the toolchain's build
"""
import sys

import control
import numpy as np
from fmpy import simulate_fmu

from cosim.plant.data import load_plant_set

if len(sys.argv) > 1:
    FMU = sys.argv[1]
else:
    from cosim.fmu.build import ensure_plant_fmu

    FMU = str(ensure_plant_fmu())

T = 1e-3
t = np.arange(0.0, 0.5, T)
v = 10.0 * np.sin(2 * np.pi * 5.0 * t)                      # one sample a step, V
g = load_plant_set().identified[3]                          # the FMU's default plant: G4, fixed
zoh = control.c2d(control.tf([g.b1, g.b0], [1.0, g.a1, g.a0]), T, "zoh")
exact = control.forced_response(zoh, t, v).outputs         # y(t_k) under v held over each step

rows = np.array(list(zip(t, v)), dtype=[("time", np.float64), ("v", np.float64)])
held = np.array(list(zip(np.repeat(t, 2)[1:], np.repeat(v, 2)[:-1])),   # v(t_k) over [t_k, t_k+1)
                dtype=[("time", np.float64), ("v", np.float64)])


def me_run(inputs, rtol):
    result = simulate_fmu(FMU, fmi_type="ModelExchange", input=inputs, stop_time=t[-1],
                          output_interval=T, relative_tolerance=rtol, output=["y_true"])
    times, y = result["time"], result["y_true"]
    last = np.append(times[1:] != times[:-1], True)        # rows repeat at each input event:
    times, y = times[last], y[last]                         # keep the last row of each time
    return np.interp(t, times, y)


for label, inputs in (("one row a sample (interpolated)", rows), ("held samples", held)):
    for rtol in (None, 1e-6, 1e-7, 1e-8, 1e-10):
        tolerance = "fmpy's default" if rtol is None else f"rtol {rtol:.0e}"
        try:
            error = np.max(np.abs(me_run(inputs, rtol) - exact))
            print(f"{label:32s} {tolerance:15s}: max |y - y_zoh| = {error:.2g} um")
        except Exception as exc:  # noqa: BLE001 - CVode's refusal is one of the findings
            print(f"{label:32s} {tolerance:15s}: fails ({str(exc).split(' in module')[0]})")
