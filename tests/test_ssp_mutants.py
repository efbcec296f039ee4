"""The SSP archive writer (``cosim.interop.ssp``) without building or running an FMU: the SSD
text itself (the connections, the parameter sets' values, the coupling annotation, the
default experiment and the OSP algorithm), the archive's coupling read back, and the record a
master's values are put on the toolchain's time grid with."""

import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest

from cosim.interop import ssp
from cosim.interop.controller_fmu import design_from_scenario, parameter_values
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.paths import SCENARIOS_DIR

NS = ssp.SSD_NAMESPACES


@pytest.fixture(scope="module")
def scenario():
    """An M.E. scenario with sensor noise and a gain drift: values of more than six digits."""
    return with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                          {"plant.noise_std_um": 0.002, "plant.gain_drift_per_s": 1.2345678901e-3})


def _ssd(scenario, delay_compensation=True):
    design = design_from_scenario(scenario, delay_compensation=delay_compensation)
    return ET.fromstring(ssp.render_ssd(scenario, parameter_values(design), delay_compensation))


def _parameters(root, component):
    element = root.find(f".//ssd:Component[@name='{component}']", NS)
    out = {}
    for parameter in element.iter(f"{{{NS['ssv']}}}Parameter"):
        (value,) = list(parameter)
        out[parameter.get("name")] = (value.tag.split("}")[1], value.get("value"))
    return out


@pytest.mark.parametrize("delay_compensation", [True, False])
def test_the_ssd_connects_v_and_y_and_says_the_coupling_it_reproduces(scenario,
                                                                      delay_compensation):
    root = _ssd(scenario, delay_compensation)
    connections = [(c.get("startElement"), c.get("startConnector"), c.get("endElement"),
                    c.get("endConnector")) for c in root.iter(f"{{{NS['ssd']}}}Connection")]
    assert connections == [("controller", "v", "plant", "v"), ("plant", "y", "controller", "y")]
    coupling = root.find(".//cosim:Coupling", NS)
    assert coupling.get("delayCompensation") == ("true" if delay_compensation else "false")
    assert coupling.get("reproduces") == ("direct" if delay_compensation else "delayed")
    assert coupling.get("description") == ssp.expected_master_behaviour(delay_compensation)
    experiment = root.find("ssd:DefaultExperiment", NS)
    assert float(experiment.get("startTime")) == 0.0
    assert float(experiment.get("stopTime")) == scenario.duration_s
    algorithm = experiment.find(".//osp:FixedStepAlgorithm", NS)
    assert float(algorithm.get("baseStepSize")) == scenario.sample_time_s
    assert algorithm.get("numWorkerThreads") == "1"
    controller = _parameters(root, "controller")
    assert controller["delay_compensation"] == ("Boolean", "true" if delay_compensation
                                                else "false")


def test_the_parameter_sets_carry_each_value_exactly_in_its_type(scenario):
    design = design_from_scenario(scenario, delay_compensation=True)
    root = _ssd(scenario)
    controller = _parameters(root, "controller")
    expected = {}
    for name, kind, value in parameter_values(design):
        if kind == "Real" and not np.isfinite(value):
            assert name not in controller  # left at the FMU's start value (INF)
            continue
        text = (("true" if value else "false") if kind == "Boolean"
                else str(value) if kind == "Integer" else repr(float(value)))
        expected[name] = (kind, text)
    assert controller == expected
    assert any(not np.isfinite(v) for _, k, v in parameter_values(design) if k == "Real")
    # every value read back is the one set, to the last bit
    assert float(controller["kp_f"][1]) == design.kp[0]
    assert controller["horizon_samples"] == ("Integer", str(design.horizon_samples))
    assert controller["kalman.noise_std_um"] == ("Real", repr(float(np.float32(0.002))))
    plant = _parameters(root, "plant")
    assert plant == {name: (kind, str(int(value)) if kind == "Integer" else repr(float(value)))
                     for name, kind, value in ssp.plant_parameters(scenario)
                     if kind == "Integer" or np.isfinite(value)}
    assert plant["gain_drift"] == ("Real", "0.0012345678901")


def _archive(path, ssd_text):
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("SystemStructure.ssd", ssd_text)
    return path


def test_an_archives_coupling_is_read_from_its_annotation_and_false_without_one(scenario,
                                                                                tmp_path):
    design = design_from_scenario(scenario)
    for flag in (True, False):
        text = ssp.render_ssd(scenario, parameter_values(design), flag)
        assert ssp.archive_delay_compensation(_archive(tmp_path / f"{flag}.ssp", text)) is flag
    # an archive of another tool: no cosim annotation
    text = ssp.render_ssd(scenario, parameter_values(design), True)
    start = text.index("    <ssd:Annotations>\n      <ssc:Annotation type=\"org.cosim.coupling\"")
    end = text.index("</ssd:Annotations>", start) + len("</ssd:Annotations>")
    foreign = _archive(tmp_path / "foreign.ssp", text[:start] + text[end:])
    assert "cosim:Coupling" not in zipfile.ZipFile(foreign).read("SystemStructure.ssd").decode()
    assert ssp.archive_delay_compensation(foreign) is False


@pytest.mark.parametrize("delay_compensation", [False, True])
def test_a_masters_values_are_put_on_the_grid_of_the_run(delay_compensation):
    """After step k a master holds y(t_k+1) and the controller's output of that step; the
    record has sample k at t_k: y shifted by one, v applied one step after it was published,
    and with the delay compensation the controller of the published v(k+1) moved to k+1."""
    y = np.array([0.0, 1.0, 2.0, 3.0])
    y_true = y + 0.5
    plant_index = np.array([0, 4, 5, 6])
    v_cmd = np.array([10.0, 11.0, 12.0, 0.0])
    active = np.array([1, 2, 0, 0])
    record = ssp._record(3, 0.25, y, y_true, plant_index, v_cmd, active, delay_compensation)
    np.testing.assert_array_equal(record.t_s, [0.0, 0.25, 0.5])
    np.testing.assert_array_equal(record.y_um, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(record.y_true_um, [0.5, 1.5, 2.5])
    np.testing.assert_array_equal(record.plant_index, [4, 4, 5])  # t_0's is step 0's
    np.testing.assert_array_equal(record.v_volt, [0.0, 10.0, 11.0])
    np.testing.assert_array_equal(record.controller, [0, 1, 2] if delay_compensation
                                  else [1, 2, 0])
    assert record.controller.dtype == np.int64


def test_fmpys_parameter_set_carries_the_booleans_as_booleans(scenario, tmp_path):
    """fmpy's simulate_ssp sets a Boolean to ``value != 0.0``: the text "false" would be
    true; the set handed to it holds Python booleans, the other values as the SSD has them."""
    design = design_from_scenario(scenario, delay_compensation=False)
    archive = _archive(tmp_path / "a.ssp", ssp.render_ssd(scenario, parameter_values(design),
                                                          False))
    values = {p.name: (p.type, p.value) for p in ssp._fmpy_parameter_set(archive).parameters}
    assert values["controller.delay_compensation"] == ("Boolean", False)
    assert values["controller.estimation"] == ("Boolean", True)
    assert values["controller.horizon_samples"][0] == "Integer"
    assert int(values["controller.horizon_samples"][1]) == design.horizon_samples
    assert float(values["controller.kp_f"][1]) == design.kp[0]
    assert {name.split(".")[0] for name in values} == {"plant", "controller"}
