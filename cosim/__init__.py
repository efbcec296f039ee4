"""cosim: FMU co-simulation and model-exchange toolchain for a switched robust PI loop of a
piezoelectric nano-positioning stage.

The face of the package: the names a user needs, importable from ``cosim`` directly::

    from cosim import load_scenario, with_overrides, simulate, write_results
    result = simulate(with_overrides(load_scenario("square_cs"), {"duration_s": 3.0}))
    print(result.metrics["overshoot_pct"])

``load_scenario`` and ``load_sweep`` take a path, or a shipped scenario or sweep by name
(``"square_cs"``, ``"monte_carlo"``) as ``cosim run`` and ``cosim sweep`` do.

Each name lives in the module of its concept (the folder map is in docs/architecture.md):

- ``cosim.plant``: plant data (``PlantModel``, ``load_plant_set``), configuration
  (``PlantConfig``, ``BoucWen``) and the in-process plant (``LtiPlant``);
- ``cosim.design``: nu-gap, H-infinity margins, loop shaping, PI reduction, adaptation,
  pre-compensators and the design summary;
- ``cosim.fmu``: the FMU builder, the gate every foreign FMU passes, the fmpy-stepped plant;
- ``cosim.estimators``: estimator data, ONNX graphs, runtime estimators, training and export;
- ``cosim.loop``: references, scenarios, controllers, supervisor, master, metrics, runs;
- ``cosim.interop``: the controller FMU and the SSP archive;
- ``cosim.sweep``: many runs, locally or on Dask.

The names are loaded on first use, so ``import cosim`` (and ``cosim --help``) stays fast.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

#: Public name -> the module that defines it.
_FACE: dict[str, str] = {
    # errors
    "UserError": "cosim.errors",
    # plant
    "PlantModel": "cosim.plant.data",
    "PlantSet": "cosim.plant.data",
    "load_plant_set": "cosim.plant.data",
    "PlantConfig": "cosim.plant.interface",
    "BoucWen": "cosim.plant.interface",
    "LtiPlant": "cosim.plant.lti",
    # design
    "load_design_inputs": "cosim.design.inputs",
    "nugap": "cosim.design.gap",
    "nugap_second_order": "cosim.design.gap",
    "select_nominal": "cosim.design.gap",
    "stability_margin": "cosim.design.hinf",
    "design_loop_shaping": "cosim.design.loopshaping",
    "reduce_to_pi": "cosim.design.reduction",
    "adapt_controller": "cosim.design.adaptation",
    "adapt_pi": "cosim.design.adaptation",
    "design_precompensator": "cosim.design.precompensator",
    "compute_design_summary": "cosim.design.summary",
    # FMUs
    "build_plant_fmu": "cosim.fmu.build",
    "ensure_plant_fmu": "cosim.fmu.build",
    "inspect_plant_fmu": "cosim.fmu.gate",
    "FmuPlant": "cosim.fmu.plant",
    # estimators
    "make_estimator": "cosim.estimators.registry",
    "load_onnx_estimator": "cosim.estimators.runtime",
    # the loop
    "load_scenario": "cosim.loop.scenario",
    "parse_scenario": "cosim.loop.scenario",
    "with_overrides": "cosim.loop.scenario",
    "scenario_to_dict": "cosim.loop.scenario",
    "Supervisor": "cosim.loop.supervisor",
    "run_master": "cosim.loop.master",
    "compute_metrics": "cosim.loop.metrics",
    "simulate": "cosim.loop.runner",
    "write_results": "cosim.loop.runner",
    "RunResult": "cosim.loop.runner",
    # interop
    "build_controller_fmu": "cosim.interop.controller_fmu",
    "export_ssp": "cosim.interop.ssp",
    "run_with_libcosim": "cosim.interop.ssp",
    # sweeps
    "load_sweep": "cosim.sweep.spec",
    "resolve_cases": "cosim.sweep.plan",
    "run_sweep": "cosim.sweep.run",
}

__all__ = ["__version__", *sorted(_FACE)]


def __getattr__(name: str):
    """Load a public name from its module on first use (PEP 562)."""
    module_name = _FACE.get(name)
    if module_name is None:
        raise AttributeError(f"module 'cosim' has no attribute {name!r}")
    value = getattr(importlib.import_module(module_name), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_FACE))
