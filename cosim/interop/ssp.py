"""The closed loop as an SSP 1.0 archive for other masters (``cosim export ssp``).

``cosim export ssp SCENARIO [--out DIR]`` writes ``DIR/<scenario-name>.ssp``, a zip with

``SystemStructure.ssd``
    the system ``pzt_loop`` with two components, ``plant`` (``resources/pzt_stage.fmu``, built by
    :func:`cosim.fmu.build.build_plant_fmu`) and ``controller`` (``resources/pzt_controller.fmu``,
    :mod:`cosim.interop.controller_fmu`), their ``ssd:Connector`` lists, the connections
    ``controller.v -> plant.v`` and ``plant.y -> controller.y``, one parameter set per component
    (the scenario's plant schedule and the controller's bank, T, HP, SP, decision mode,
    integrator form, hysteresis and reference), the units of the FMUs' variables on the real
    connectors and parameter values (with their definitions), a ``DefaultExperiment`` from 0 to the
    scenario's duration and the OSP annotation ``osp:FixedStepAlgorithm`` with
    ``baseStepSize = T`` and ``numWorkerThreads = "1"``;
``resources/``
    the two FMUs (FMI 2.0 co-simulation, binaries for this platform and their C sources;
    libcosim runs FMI 1/2 only).

The reference r is generated inside the controller FMU from the scenario's parameters: libcosim
has no signal source, and the supervisor needs r over its horizon anyway.

libcosim and fmpy's ``simulate_ssp`` exchange values only after every FMU has stepped (Jacobi),
so the plant receives each v one step after it was published.  The export therefore turns the
controller FMU's ``delay_compensation`` on (start value and parameter set): the controller
publishes v(k+1) from the predicted y(k+1), and the archive reproduces ``cosim run`` with the
default direct coupling (``export_ssp(..., delay_compensation=False)``, ``cosim export ssp
--no-delay-compensation``: it reproduces ``coupling = "delayed"``).  The system's annotation
``org.cosim.coupling`` (:func:`archive_delay_compensation`) and the controller FMU's description
say which; :func:`expected_master_behaviour` is the sentence ``cosim export ssp`` prints.

:func:`run_with_libcosim` runs an archive with libcosimpy and :func:`run_with_fmpy` with fmpy's
``simulate_ssp``; both return the signals on the master's time grid, for comparison with
:func:`cosim.loop.runner.simulate`.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from cosim.errors import UserError
from cosim.files import (check_file_replaceable, check_writable_folder, install_owned_file,
                         scratch_folder)

__all__ = [
    "CONNECTIONS", "CONTROLLER", "CONTROLLER_CONNECTORS", "COUPLING_ANNOTATION",
    "LibcosimRecord", "PLANT", "PLANT_CONNECTORS", "SSD_NAMESPACES",
    "archive_delay_compensation", "expected_master_behaviour", "export_ssp",
    "fmu_variable_units", "plant_parameters", "render_ssd", "run_with_fmpy", "run_with_libcosim",
]


SSD_NAMESPACES = {
    "ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
    "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
    "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues",
    "osp": "http://opensimulationplatform.com/SSP/OSPAnnotations",
    "cosim": "urn:cosim:ssp:coupling",
}
COUPLING_ANNOTATION = "org.cosim.coupling"
"""``ssc:Annotation`` type of the element that says which coupling the archive reproduces."""
PLANT = "plant"
CONTROLLER = "controller"
CONNECTIONS = ((CONTROLLER, "v", PLANT, "v"), (PLANT, "y", CONTROLLER, "y"))
PLANT_CONNECTORS = (("v", "input", "Real"), ("y", "output", "Real"),
                    ("y_true", "output", "Real"), ("plant_index", "output", "Integer"))
CONTROLLER_CONNECTORS = (("y", "input", "Real"), ("v", "output", "Real"),
                         ("controller", "output", "Integer"), ("r_used", "output", "Real"))


def plant_parameters(scenario) -> list[tuple[str, str, float | int]]:
    """``(name, type, value)`` of the plant FMU parameters a scenario sets: those
    :class:`~cosim.fmu.plant.FmuPlant` sets for ``cosim run`` (the schedule, noise, hysteresis,
    drift, saturation, and every slot's coefficients with ``[plant]``'s scales applied)."""
    _, reals, ints = _scenario_plant(scenario)
    return ([(name, "Integer", value) for name, value in ints.items()]
            + [(name, "Real", value) for name, value in reals.items()])


def _scenario_plant(scenario):
    """``(config, reals, ints)``: the scenario's plant configuration and the plant FMU
    parameters that carry it (:func:`cosim.fmu.plant.fmu_parameters`)."""
    from cosim.fmu.plant import fmu_parameters
    from cosim.loop.own_design import scenario_plant_set
    from cosim.loop.runner import plant_config

    config = plant_config(scenario, scenario_plant_set(scenario).identified)
    return (config, *fmu_parameters(config))


def scenario_plant_build(scenario) -> dict:
    """``build_plant_fmu``'s ``plants`` and ``parameters`` for the scenario: the archive's plant
    FMU has the values its bindings set compiled in as start values too, so a master that does
    not apply the SSD's bindings (fmpy's ``simulate_ssp`` called on the archive alone) still
    runs the scenario's plant."""
    config, reals, ints = _scenario_plant(scenario)
    parameters = {name: value for name, value in {**reals, **ints}.items()
                  if not name.startswith("G")}
    return {"plants": tuple(config.plants), "parameters": parameters}


def fmu_variable_units(fmu_path: Path | str) -> dict[str, str]:
    """``{variable: unit}`` of an FMU's variables that declare a unit (its model description,
    read by fmpy): what the archive's connectors and parameter values then declare."""
    from fmpy import read_model_description

    return {v.name: v.unit for v in read_model_description(str(fmu_path)).modelVariables
            if getattr(v, "unit", None)}


def _unit_attribute(unit: str | None) -> str:
    return "" if unit is None else f" unit={quoteattr(unit)}"


def _units_xml(tag: str, units, indent: str) -> str:
    """``<tag>`` with an ``ssc:Unit`` of each unit of ``units`` (the FMUs' own definitions,
    :data:`cosim.fmu.build.UNITS`); "" when there are none."""
    from cosim.fmu.build import UNITS

    names = [name for name in UNITS if name in set(units)]
    if not names:
        return ""
    rows = "\n".join(f'{indent}  <ssc:Unit name={quoteattr(name)}><ssc:BaseUnit {UNITS[name]}/>'
                     f'</ssc:Unit>' for name in names)
    return f'{indent}<{tag}>\n{rows}\n{indent}</{tag}>\n'


def _check_units(units: dict[str, dict[str, str]]) -> None:
    """Refuse a unit the archive could not define (it defines those of
    :data:`cosim.fmu.build.UNITS`, as the FMUs do): declared without a definition, the SSD
    would name a unit no element of it defines."""
    from cosim.errors import ArgumentValueError
    from cosim.fmu.build import UNITS

    unknown = [f"{component}.{variable} ({unit!r})" for component, table in units.items()
               for variable, unit in table.items() if unit not in UNITS]
    if unknown:
        raise ArgumentValueError(f"render_ssd(units=...): units without a definition in "
                                 f"cosim.fmu.build.UNITS: {', '.join(unknown)}")


def _parameter_set_xml(name: str, parameters, indent: str, units: dict[str, str]) -> str:
    rows = []
    used = []
    for pname, ptype, value in parameters:
        if ptype == "Real" and not math.isfinite(value):
            continue  # the FMU's start value (INF) already; libcosim cannot parse "INF"
        if ptype == "Boolean":
            text = "true" if value else "false"
        else:
            text = str(int(value)) if ptype == "Integer" else repr(float(value))
        unit = units.get(pname) if ptype == "Real" else None
        used += [unit] if unit is not None else []
        rows.append(f'{indent}      <ssv:Parameter name={quoteattr(pname)}>'
                    f'<ssv:{ptype} value="{text}"{_unit_attribute(unit)}/></ssv:Parameter>')
    body = "\n".join(rows)
    return (f'{indent}<ssd:ParameterBindings>\n{indent}  <ssd:ParameterBinding>\n'
            f'{indent}    <ssd:ParameterValues>\n'
            f'{indent}    <ssv:ParameterSet version="1.0" name={quoteattr(name)}>\n'
            f'{indent}     <ssv:Parameters>\n{body}\n{indent}     </ssv:Parameters>\n'
            f'{_units_xml("ssv:Units", used, indent + "     ")}'
            f'{indent}    </ssv:ParameterSet>\n{indent}    </ssd:ParameterValues>\n'
            f'{indent}  </ssd:ParameterBinding>\n{indent}</ssd:ParameterBindings>')


def _connector_units(connectors, units: dict[str, str]) -> list[str | None]:
    return [units.get(c) if t == "Real" else None for c, _, t in connectors]


def _component_xml(name: str, source: str, connectors, parameters,
                   units: dict[str, str]) -> str:
    ind = "        "
    conn = "\n".join(f'{ind}  <ssd:Connector name="{c}" kind="{kind}">'
                     f'<ssc:{t}{_unit_attribute(unit)}/></ssd:Connector>'
                     for (c, kind, t), unit in zip(connectors, _connector_units(connectors, units)))
    return (f'      <ssd:Component name="{name}" type="application/x-fmu-sharedlibrary" '
            f'source="{source}">\n{ind}<ssd:Connectors>\n{conn}\n{ind}</ssd:Connectors>\n'
            f'{_parameter_set_xml(name + "_parameters", parameters, ind, units)}\n'
            f'      </ssd:Component>')


def expected_master_behaviour(delay_compensation: bool) -> str:
    """What a master running the archive reproduces, in one sentence (printed by the export)."""
    if delay_compensation:
        return ("the controller FMU runs with delay_compensation = true: a master that exchanges "
                "values after all FMUs have stepped (libcosim, fmpy simulate_ssp: Jacobi) "
                "reproduces `cosim run` with the default coupling = \"direct\" (when r(0) is "
                "not 0, given the FMUs' outputs after initialization as the first inputs: "
                "libcosim does, fmpy's simulate_ssp starts every connection at 0); a master that "
                "passes v to the plant within the same step (Gauss-Seidel, controller first) "
                "would instead apply every v one sample early")
    return ("the controller FMU runs with delay_compensation = false: a master that exchanges "
            "values after all FMUs have stepped (libcosim, fmpy simulate_ssp) adds one sample of "
            "loop delay and reproduces `cosim run` with coupling = \"delayed\", not the "
            "designed direct loop")


def _coupling_annotation_xml(delay_compensation: bool) -> str:
    reproduces = "direct" if delay_compensation else "delayed"
    return (f'    <ssd:Annotations>\n'
            f'      <ssc:Annotation type="{COUPLING_ANNOTATION}">\n'
            f'        <cosim:Coupling masterExchange="after all FMUs have stepped" '
            f'delayCompensation="{"true" if delay_compensation else "false"}" '
            f'reproduces="{reproduces}" '
            f'description={quoteattr(expected_master_behaviour(delay_compensation))}/>\n'
            f'      </ssc:Annotation>\n    </ssd:Annotations>')


def archive_delay_compensation(ssp_path: Path | str) -> bool:
    """The ``delayCompensation`` of an archive's coupling annotation (False without one)."""
    import xml.etree.ElementTree as ET

    with zipfile.ZipFile(ssp_path) as zf:
        root = ET.fromstring(zf.read("SystemStructure.ssd"))
    element = root.find(".//cosim:Coupling", SSD_NAMESPACES)
    return element is not None and element.get("delayCompensation") == "true"


def render_ssd(scenario, controller_parameters, delay_compensation: bool = True,
               units: dict[str, dict[str, str]] | None = None) -> str:
    """The ``SystemStructure.ssd`` text of a scenario's closed loop.

    The system's annotation :data:`COUPLING_ANNOTATION` names the coupling a master that
    exchanges values after all FMUs have stepped reproduces with it.  ``units``:
    ``{component: {variable: unit}}`` (:func:`fmu_variable_units` of each FMU), which the real
    connectors and parameter values declare, with the units' definitions (``ssd:Units``, and
    ``ssv:Units`` in each parameter set); none without it.
    """
    units = units or {}
    _check_units(units)
    plant_units, controller_units = units.get(PLANT, {}), units.get(CONTROLLER, {})
    ns = " ".join(f'xmlns:{k}="{v}"' for k, v in SSD_NAMESPACES.items())
    components = "\n".join([
        _component_xml(PLANT, "resources/pzt_stage.fmu", PLANT_CONNECTORS,
                       plant_parameters(scenario), plant_units),
        _component_xml(CONTROLLER, "resources/pzt_controller.fmu", CONTROLLER_CONNECTORS,
                       controller_parameters, controller_units),
    ])
    connector_units = (_connector_units(PLANT_CONNECTORS, plant_units)
                       + _connector_units(CONTROLLER_CONNECTORS, controller_units))
    system_units = _units_xml("ssd:Units", [u for u in connector_units if u is not None], "  ")
    connections = "\n".join(
        f'      <ssd:Connection startElement="{a}" startConnector="{ac}" endElement="{b}" '
        f'endConnector="{bc}"/>' for a, ac, b, bc in CONNECTIONS)
    step = repr(float(scenario.sample_time_s))
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription {ns} version="1.0" name={quoteattr(scenario.name)} generationTool="cosim">
  <ssd:System name="pzt_loop" description={quoteattr(scenario.description or scenario.name)}>
    <ssd:Elements>
{components}
    </ssd:Elements>
    <ssd:Connections>
{connections}
    </ssd:Connections>
{_coupling_annotation_xml(delay_compensation)}
  </ssd:System>
{system_units}  <ssd:DefaultExperiment startTime="0" stopTime="{float(scenario.duration_s)!r}">
    <ssd:Annotations>
      <ssc:Annotation type="com.opensimulationplatform">
        <osp:Algorithm>
          <osp:FixedStepAlgorithm baseStepSize="{step}" numWorkerThreads="1"/>
        </osp:Algorithm>
      </ssc:Annotation>
    </ssd:Annotations>
  </ssd:DefaultExperiment>
</ssd:SystemStructureDescription>
"""


def export_ssp(scenario, out_dir: Path | str, delay_compensation: bool = True) -> Path:
    """Build both FMUs and write ``out_dir/<scenario name>.ssp``.

    With ``delay_compensation`` (default) the controller FMU's parameter of that name is on
    (start value and parameter set): libcosim and fmpy's ``simulate_ssp`` then reproduce the
    direct coupling of ``cosim run``; off, they reproduce ``coupling = "delayed"``.

    Raises
    ------
    UserError
        For a scenario the controller FMU cannot run (see
        :func:`cosim.interop.controller_fmu.design_from_scenario`), a plant that is not the
        toolchain's FMU (``plant.fmu_path``), or an ``out_dir/<name>.ssp`` the toolchain did
        not write (:func:`cosim.files.install_owned_file`: a user's file is never replaced).
    """
    from cosim.interop.controller_fmu import build_controller_fmu, design_from_scenario, \
        parameter_values
    from cosim.fmu.build import build_plant_fmu, write_archive

    if scenario.plant.fmu_path is not None:
        raise UserError(f"{scenario.source}: plant.fmu_path: the SSP export packages the "
                        "toolchain's own plant FMU (expected no plant.fmu_path; for a plant "
                        "FMU of your own, `cosim export controller-fmu --scenario` gives the "
                        "controller FMU to connect to it in your own system; or run the "
                        "toolchain's plant with plants of your own, plant.plants_file, or with "
                        "its G1..G10 scaled, plant.b1_scale .. a0_scale)")
    design = design_from_scenario(scenario, delay_compensation=delay_compensation)
    out_dir = check_writable_folder(out_dir)  # refused now, not after the builds
    check_file_replaceable(out_dir / f"{scenario.name}.ssp")
    with scratch_folder(out_dir, f"{scenario.name}.ssp") as tmp:
        tmp = Path(tmp)
        plant_fmu = build_plant_fmu(tmp / "plant", **scenario_plant_build(scenario))
        controller_fmu = build_controller_fmu(tmp / "controller", design)
        ssd = render_ssd(scenario, parameter_values(design), delay_compensation,
                         units={PLANT: fmu_variable_units(plant_fmu),
                                CONTROLLER: fmu_variable_units(controller_fmu)})
        archive = tmp / "loop.ssp"
        write_archive(archive, [("SystemStructure.ssd", ssd.encode("utf-8")),
                                ("resources/pzt_stage.fmu", Path(plant_fmu).read_bytes()),
                                ("resources/pzt_controller.fmu",
                                 Path(controller_fmu).read_bytes())])
        final = install_owned_file(archive, out_dir / f"{scenario.name}.ssp")
    return final


@dataclass
class LibcosimRecord:
    """Signals of a libcosim run on the master's grid t = k T, k = 0 .. steps - 1.

    ``y_um[k]``, ``y_true_um[k]``, ``plant_index[k]``: the plant at t_k; ``v_volt[k]``: the
    voltage applied over [t_k, t_k+1] (the controller's output published at t_k; at k = 0 its
    output after initialization, which no observer reads before the first step: recorded as 0,
    though with delay compensation libcosim applies v(0) there);
    ``controller[k]``: the PI of the voltage computed for sample k (with delay compensation
    the one applied over [t_k, t_k+1]; ``controller[0]`` is then the FMU's output after
    initialization, 0, the decision of sample 0 being internal).
    """

    t_s: np.ndarray
    y_um: np.ndarray
    y_true_um: np.ndarray
    v_volt: np.ndarray
    controller: np.ndarray
    plant_index: np.ndarray


def _variable_references(execution, index: int) -> dict[str, int]:
    return {v.name.decode(): int(v.reference) for v in execution.slave_variables(index)}


def run_with_libcosim(ssp_path: Path | str, steps: int, sample_time_s: float) -> LibcosimRecord:
    """Load an SSP archive with libcosimpy, run ``steps`` steps and return the signals.

    The execution is created from the archive itself (``CosimExecution.from_ssp_file``, which
    takes the algorithm, step size and worker threads from the OSP annotation); values are read
    with a last-value observer after every step.
    """
    from cosim.errors import import_optional

    import_optional("libcosimpy", "libcosim")
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver

    ssp_path = Path(ssp_path)
    if not ssp_path.is_file():  # a bad path makes libcosim crash, not fail
        raise UserError(f"{ssp_path}: no such SSP archive")
    log_output_level(CosimLogLevel.WARNING)
    execution = CosimExecution.from_ssp_file(str(ssp_path))
    observer = CosimObserver.create_last_value()
    execution.add_observer(observer=observer)
    plant = execution.slave_index_from_instance_name(PLANT)
    controller = execution.slave_index_from_instance_name(CONTROLLER)
    pvr = _variable_references(execution, plant)
    cvr = _variable_references(execution, controller)
    y = np.zeros(steps + 1)
    y_true = np.zeros(steps + 1)
    plant_index = np.zeros(steps + 1, dtype=np.int64)
    v_cmd = np.zeros(steps + 1)
    active = np.zeros(steps + 1, dtype=np.int64)
    plant_real = [pvr["y"], pvr["y_true"]]
    for k in range(steps):
        if not execution.step():
            raise RuntimeError(f"libcosim failed at step {k} of {ssp_path}")
        y[k + 1], y_true[k + 1] = observer.last_real_values(plant, plant_real)
        plant_index[k + 1] = observer.last_integer_values(plant, [pvr["plant_index"]])[0]
        v_cmd[k] = observer.last_real_values(controller, [cvr["v"]])[0]
        active[k] = observer.last_integer_values(controller, [cvr["controller"]])[0]
    del observer, execution
    return _record(steps, sample_time_s, y, y_true, plant_index, v_cmd, active,
                   archive_delay_compensation(ssp_path))


def _record(steps: int, sample_time_s: float, y, y_true, plant_index, v_cmd, active,
            delay_compensation: bool) -> LibcosimRecord:
    """The record from the values after each step k (y etc. at t_k+1, the controller's output)."""
    plant_index[0] = plant_index[1] if steps else 0
    v_applied = np.concatenate([[0.0], v_cmd[: steps - 1]])
    controller = active[:steps]
    if delay_compensation:  # the output after step k is sample k + 1's
        controller = np.concatenate([[0], active[: steps - 1]]).astype(np.int64)
    return LibcosimRecord(t_s=np.arange(steps) * sample_time_s, y_um=y[:steps],
                          y_true_um=y_true[:steps], v_volt=v_applied,
                          controller=controller, plant_index=plant_index[:steps])


def _fmpy_parameter_set(ssp_path: Path):
    """The archive's component parameter sets as one fmpy ``ParameterSet`` ("component.name").

    fmpy's ``simulate_ssp`` applies only the set it is given, not the bindings of the SSD, and
    sets a Boolean to ``value != 0.0``: the values are converted here.
    """
    from fmpy.ssp.ssd import Parameter, ParameterSet, find_components, read_ssd

    out = ParameterSet(name="cosim")
    for component in find_components(read_ssd(str(ssp_path)).system):
        for binding in component.parameterBindings:
            for values in binding.parameterValues:
                for p in values.parameters:
                    value = (p.value == "true") if p.type == "Boolean" else p.value
                    out.parameters.append(Parameter(name=f"{component.name}.{p.name}",
                                                    type=p.type, value=value))
    return out


def run_with_fmpy(ssp_path: Path | str, steps: int, sample_time_s: float) -> LibcosimRecord:
    """Run an archive with fmpy's ``simulate_ssp`` (a Jacobi master) and return the signals.

    Same record as :func:`run_with_libcosim`; fmpy steps every FMU from t_k, then copies the
    outputs to the connected inputs.
    """
    from fmpy.ssp.simulation import simulate_ssp

    ssp_path = Path(ssp_path)
    if not ssp_path.is_file():
        raise UserError(f"{ssp_path}: no such SSP archive")
    rows = simulate_ssp(str(ssp_path), stop_time=(steps + 0.5) * sample_time_s,
                        step_size=sample_time_s, parameter_set=_fmpy_parameter_set(ssp_path))
    if rows.shape[0] < steps:
        raise RuntimeError(f"fmpy simulate_ssp gave {rows.shape[0]} steps of {ssp_path}, "
                           f"expected {steps}")
    rows = rows[:steps]

    def column(name, dtype=float):
        return np.concatenate([[0], rows[name]]).astype(dtype)  # index k + 1: after step k

    y, y_true = column(f"{PLANT}.y"), column(f"{PLANT}.y_true")
    plant_index = column(f"{PLANT}.plant_index", np.int64)
    v_cmd = np.asarray(rows[f"{CONTROLLER}.v"], float)
    active = np.asarray(rows[f"{CONTROLLER}.controller"], np.int64)
    return _record(steps, sample_time_s, y, y_true, plant_index, np.append(v_cmd, 0.0),
                   np.append(active, 0), archive_delay_compensation(ssp_path))
