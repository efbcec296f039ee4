"""The plot of one run: reference and response, error, controller in use, model in use.

Drawn with matplotlib's non-interactive Agg backend (no display needed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cosim.design.inputs import CHARACTER_NAMES, CHARACTERS
from cosim.plant.interface import drift_gain

__all__ = [
    "CONTROLLER_LABELS", "edge_window", "model_figures", "models_per_sample", "plot_run",
    "true_model_pzk", "true_plants",
]

CONTROLLER_LABELS = CHARACTERS


def true_plants(scenario):
    """The plants a run of ``scenario`` draws from, ``[plant]`` scales applied (as the runner
    builds them and sets them on a pzt_stage FMU, the toolchain's or a foreign one), or None
    for a plant FMU of its own interface (``plant.fmu_input`` / ``fmu_output``), whose plant
    the toolchain does not know."""
    from cosim.loop.own_design import scenario_plant_set
    from cosim.loop.runner import scaled_plants
    from cosim.loop.scenario import plain_fmu_plant

    if plain_fmu_plant(scenario.plant):
        return None
    return scaled_plants(scenario.plant, scenario_plant_set(scenario).identified)


def true_model_pzk(plant_index: np.ndarray, plants=None) -> np.ndarray:
    """(p1, p2, z, k) of the true plant G_i at each sample (``plants``: :func:`true_plants` of
    the run, default the shipped table; NaN poles where a plant's poles are complex)."""
    from cosim.plant.data import load_plant_set, model_pzk

    plants = load_plant_set().identified if plants is None else plants
    table = np.array([model_pzk(g) for g in plants])
    index = np.clip(plant_index - 1, 0, len(table) - 1)
    return table[index]


def model_figures(b0, a1, a0) -> tuple[np.ndarray, np.ndarray]:
    """The DC gain b0 / a0 (um/V) and a1 (1/s: -(p1 + p2) for the real poles p1, p2 < 0, 2 zeta
    wn for complex ones) of models (b1 s + b0) / (s^2 + a1 s + a0): both defined for complex poles as for
    real ones (the poles p1, p2 are not), and the two in which the identified plants differ."""
    b0, a1, a0 = (np.asarray(x, float) for x in (b0, a1, a0))
    return b0 / a0, a1


def models_per_sample(models_in_use, samples: int) -> tuple[np.ndarray, ...]:
    """``(b0, a1, a0)`` of the predictor's model at each of ``samples`` samples, from a run's
    ``models_in_use`` ((first sample, PlantModel), in order)."""
    b0, a1, a0 = (np.full(samples, np.nan) for _ in range(3))
    for first, model in models_in_use:
        b0[first:], a1[first:], a0[first:] = model.b0, model.a1, model.a0
    return b0, a1, a0


def edge_window(t_s: np.ndarray, r_um: np.ndarray,
                sample_time_s: float) -> tuple[float, float, str]:
    """The time span of the zoom panel: around the largest reference jump (a square or step edge,
    where overshoot and settling show), else the last fifth of the run."""
    if len(t_s) < 3:
        return float(t_s[0]), float(t_s[-1]), "zoom"
    jumps = np.abs(np.diff(r_um))
    span = float(np.nanmax(r_um) - np.nanmin(r_um)) if np.isfinite(r_um).any() else 0.0
    k = int(np.nanargmax(jumps)) if np.isfinite(jumps).any() else 0
    if span > 0 and jumps[k] > 0.5 * span:  # an edge, not the slope of a sampled ramp or sine
        t_edge = float(t_s[k + 1])
        lo, hi = t_edge - 0.02, t_edge + 0.25
        return max(lo, float(t_s[0])), min(hi, float(t_s[-1])), f"zoom on the edge at {t_edge:g} s"
    lo = float(t_s[0] + 0.8 * (t_s[-1] - t_s[0]))
    return lo, float(t_s[-1]), "zoom on the last fifth"


def _robust_limits(*series: np.ndarray) -> tuple[float, float] | None:
    """Limits that show the spread between plants: the 0.5 .. 99.5 % quantiles plus a margin."""
    values = np.concatenate([np.asarray(s, float).ravel() for s in series])
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    lo, hi = np.quantile(values, [0.005, 0.995])
    pad = max(0.1 * (hi - lo), 1e-3 * max(abs(lo), abs(hi), 1.0))
    return float(lo - pad), float(hi + pad)


def model_axis_limits(true_series: np.ndarray | None,
                      used_series: np.ndarray) -> tuple[float, float] | None:
    """Limits of a model panel: the spread of the true plants (robust quantiles, as
    :func:`_robust_limits`), widened to every model the predictor used, however briefly (the
    starting model G0 is held only until the first accepted estimate, too few samples for
    a quantile to keep)."""
    used = np.asarray(used_series, float)
    limits = _robust_limits(used if true_series is None else true_series, used)
    finite = used[np.isfinite(used)]
    if limits is None or finite.size == 0:
        return limits
    lo, hi = min(limits[0], float(finite.min())), max(limits[1], float(finite.max()))
    pad = 0.05 * (hi - lo)
    return (lo - pad if lo < limits[0] else lo), (hi + pad if hi > limits[1] else hi)


def plot_run(result, path: Path) -> None:
    """Write the PNG of one run (a :class:`cosim.loop.runner.RunResult`) to ``path``.

    Panels: reference and response, a zoom on a square edge (or the end of the run), the error,
    the amplifier voltage v (saturation is the first thing to check on a PZT stage), the
    controller in use (step plot, named), and the DC gain and a1 of the true plant (its gain
    drift applied) and of the predictor's model (defined for complex poles too), each on its
    own scale so that the differences between plants show.  Legends sit outside the data.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    ts = result.timeseries
    scenario = result.scenario
    t = ts["t_s"]
    fig = Figure(figsize=(12, 13), layout="constrained")
    grid = fig.add_gridspec(5, 2, width_ratios=(2.2, 1), height_ratios=(1.3, 0.9, 0.9, 0.7, 1.0))
    ax_y = fig.add_subplot(grid[0, 0])
    ax_zoom = fig.add_subplot(grid[0, 1])
    ax_e = fig.add_subplot(grid[1, :], sharex=ax_y)
    ax_v = fig.add_subplot(grid[2, :], sharex=ax_y)
    ax_c = fig.add_subplot(grid[3, :], sharex=ax_y)
    ax_gain = fig.add_subplot(grid[4, 0], sharex=ax_y)
    ax_a1 = fig.add_subplot(grid[4, 1], sharex=ax_y)
    title = f"{scenario.name} ({scenario.configuration})"
    if not result.complete:
        title += " - INCOMPLETE"
    fig.suptitle(title)

    filtered = not np.allclose(ts["r_filtered_um"], ts["r_um"], equal_nan=True)
    for ax in (ax_y, ax_zoom):
        ax.plot(t, ts["r_um"], "k--", lw=1, label="reference r")
        if filtered:
            ax.plot(t, ts["r_filtered_um"], color="tab:orange", lw=1, label="r after Cpre")
        ax.plot(t, ts["y_true_um"], color="tab:blue", lw=1, label="response y (true)")
        ax.set_ylabel("displacement (µm)")
    ax_y.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=3, fontsize=8, frameon=False)
    lo, hi, label = edge_window(t, ts["r_um"], scenario.sample_time_s)
    if hi <= lo:  # a one-sample run: widen the zoom to one sample time
        hi = lo + scenario.sample_time_s
    ax_zoom.set_xlim(lo, hi)
    inside = (t >= lo) & (t <= hi)
    limits = _robust_limits(ts["y_true_um"][inside], ts["r_um"][inside])
    if limits is not None:
        ax_zoom.set_ylim(*limits)
    ax_zoom.set_title(label, fontsize=9)
    ax_zoom.set_xlabel("t (s)")

    ax_e.plot(t, ts["r_um"] - ts["y_true_um"], color="tab:red", lw=1)
    ax_e.set_ylabel("error r - y (µm)")
    ax_v.plot(t, ts["v_volt"], color="tab:gray", lw=1, label="v")
    if scenario.plant.v_min_volt is not None:
        for bound in (scenario.plant.v_min_volt, scenario.plant.v_max_volt):
            ax_v.axhline(bound, color="k", lw=0.8, ls=":")
        ax_v.text(1.0, 1.0, f"saturation {scenario.plant.v_min_volt:g} .. "
                  f"{scenario.plant.v_max_volt:g} V (dotted)", transform=ax_v.transAxes,
                  ha="right", va="bottom", fontsize=8)
    ax_v.set_ylabel("amplifier input v (V)")

    ax_c.step(t, ts["controller"], where="post", color="tab:green", lw=1)
    ax_c.set_yticks(range(len(CONTROLLER_LABELS)),
                    [f"{c} ({CHARACTER_NAMES[c]})" for c in CONTROLLER_LABELS])
    ax_c.set_ylim(-0.4, len(CONTROLLER_LABELS) - 0.6)
    ax_c.set_ylabel("controller in use")

    plants = true_plants(scenario)
    true = None
    if plants is not None:
        index = np.clip(np.asarray(ts["plant_index"]) - 1, 0, len(plants) - 1)
        gain, a1 = model_figures(*([getattr(plants[i], name) for i in index]
                                   for name in ("b0", "a1", "a0")))
        # the plant's gain drift scales b1 and b0, as the plant runs it: the DC gain drifts, a1
        # does not
        true = (gain * drift_gain(scenario.plant.gain_drift_per_s, np.asarray(t, float)), a1)
    used = model_figures(*models_per_sample(result.models_in_use, len(t)))
    panels = ((ax_gain, 0, "DC gain b0/a0 (µm/V)", "tab:purple"),
              (ax_a1, 1, "a1 = −(p1 + p2) = 2ζωn (1/s)", "tab:brown"))
    for ax, column, name, colour in panels:
        if true is not None:
            ax.plot(t, true[column], color=colour, lw=1, label="true plant")
        ax.plot(t, used[column], color="k", lw=1, ls="--", label="predictor's model")
        limits = model_axis_limits(None if true is None else true[column], used[column])
        if limits is not None:
            ax.set_ylim(*limits)
        ax.set_ylabel(name)
        ax.set_xlabel("t (s)")
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, fontsize=8, frameon=False)
    fig.savefig(path, dpi=90)
