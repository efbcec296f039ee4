"""Sweeps and Monte Carlo studies: many scenario runs over grids and seeded random draws.

The package: :mod:`~cosim.sweep.spec` (the sweep file), :mod:`~cosim.sweep.plan` (cases),
:mod:`~cosim.sweep.run` (workers, the record store, resumable runs), :mod:`~cosim.sweep.summary`
(tables and the results writer), :mod:`~cosim.sweep.plots`, :mod:`~cosim.sweep.executors`
(local processes or Dask).

A sweep file (TOML) names one or more base scenarios and what varies::

    name = "robustness"                 # optional; default the file's stem
    base = "../square_cs.toml"          # or a list; paths relative to the sweep file
    plant = "lti"                       # "lti" (default, fast) or "fmu"
    seed = 2025                         # seed of the random draws (required with [random])
    count = 100                         # number of random draws (required with [random])

    [set]                               # overrides applied to every case
    "duration_s" = 4.5
    "outputs.plot" = false

    [grid]                              # cartesian product of these lists
    "control.horizon_samples" = [10, 20, 30]

    [random]                            # one distribution a key
    "plant.noise_std_um" = {uniform = [0.0, 0.005]}
    "plant.switch_seed" = {integers = [0, 2147483647]}

    [configurations."C.S."]             # configurations to compare: name -> overrides
    "control.mode" = "switching"
    "estimation.enabled" = false

Keys are the dotted scenario keys of :func:`cosim.loop.scenario.with_overrides`.  Distributions:
``uniform = [low, high]``, ``normal = [mean, std]``, ``integers = [low, high]`` (both ends
included), ``choice = [v1, v2, ...]``, and ``relative_uniform = [low, high]`` / ``relative_normal
= [mean, std]``, which multiply the base scenario's value by ``1 + draw`` (``[-0.2, 0.2]`` is a
+-20 % variation).  Each key draws from its own generator, seeded by ``(seed, crc32(key))``, so
adding a key leaves the other keys' draws unchanged; draw j is the same in every configuration
and grid point (common random numbers: configurations are compared on the same plants).

Cases are, in this order (the case index): base scenario x configuration x grid point x draw.
Each case is its base scenario with, in turn, the plant choice, ``[set]``, the configuration,
the grid point and the draw applied.  Its key is the SHA-256 of the canonical JSON of
:func:`cosim.loop.scenario.scenario_to_dict` of the resolved scenario (:func:`scenario_hash`).

Output folder (``--out DIR``)::

    DIR/cases/<hash>.json   one record a resolved scenario: status, error, metrics, execution
    DIR/cases.csv           one row a case, by case index: parameters, status, error, metrics
    DIR/summary.json        per configuration: mean / p50 / p95 / worst of each metric
    DIR/distributions.png   RMSE, overshoot and settling time, per configuration
    DIR/vs_<key>.png        the same against each varied numeric parameter (not the seeds)

Each record is written atomically (temporary file, then rename) as its case finishes; re-running
the sweep skips the cases whose record says ``ok`` and runs only missing or failed ones.  The
tables and plots depend only on the records, never on the executor, so a local run and a Dask
run give identical ``cases.csv`` and ``summary.json``.
"""

from cosim.sweep.plan import Case, CasePlan, draw_values, plan_cases, resolve_cases, scenario_hash
from cosim.sweep.run import (STATUS_DIVERGED, STATUS_ERROR, STATUS_OK, CaseStore, SweepOutcome,
                             make_record, run_case, run_sweep)
from cosim.sweep.spec import PLANT_KINDS, RandomDraw, SweepSpec, load_sweep, parse_sweep
from cosim.sweep.summary import (PREFERRED_METRICS, cases_table, summarise, summary_markdown,
                                 write_results)

__all__ = [
    "Case", "CasePlan", "CaseStore", "PLANT_KINDS", "PREFERRED_METRICS", "RandomDraw",
    "STATUS_DIVERGED", "STATUS_ERROR", "STATUS_OK", "SweepOutcome", "SweepSpec", "cases_table",
    "draw_values", "load_sweep", "make_record", "parse_sweep", "plan_cases", "resolve_cases",
    "run_case", "run_sweep", "scenario_hash", "summarise", "summary_markdown", "write_results",
]
