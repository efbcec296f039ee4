"""A plant FMU of its own interface, run as a plain plant (``plant.fmu_input`` / ``fmu_output``).

The FMU here is the toolchain's plant library behind a model description cut down to two
variables and renamed (``v`` -> ``u``, ``y`` -> ``x``; no ``y_true``, no ``plant_index``, no
parameters): an FMU another tool could have written.  Its parameters keep their start values
(plant G4, no redraw, no noise), so the run must be the in-process plant's with G4 fixed.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

import hostile
from cosim.cli import main
from cosim.errors import UserError
from cosim.loop.runner import simulate
from cosim.loop.scenario import load_scenario, parse_scenario, scenario_to_dict

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def own_fmu(tmp_path_factory):
    return hostile.fmu_with_only(tmp_path_factory.mktemp("own"), kept=("v", "y"),
                                 renamed={"v": "u", "y": "x"})


def _scenario(tmp_path, text, duration=1.0, name="s.toml"):
    return hostile.square_scenario(tmp_path, text, duration, name)


def _own_plant(fmu, input_scale=2.0, output_scale=0.5):
    return (f'[plant]\nfmu_path = "{fmu}"\nfmu_input = "u"\nfmu_output = "x"\n'
            f"fmu_input_scale = {input_scale}\nfmu_output_scale = {output_scale}\n")


#: G4 fixed, its gain doubled: what the loop sees through an input or an output scale of 2
DOUBLED_IN_PROCESS = '[plant]\nkind = "lti"\nswitch_period_s = 0\nb1_scale = 2\nb0_scale = 2\n'


@pytest.mark.parametrize("estimation", ["", "[estimation]\nenabled = true\n"],
                         ids=["C.S.", "M.E. + C.S."])
@pytest.mark.parametrize("input_scale, output_scale", [(2.0, 1.0), (1.0, 2.0)],
                         ids=["input x2", "output x2"])
def test_an_fmu_of_its_own_interface_runs_as_the_same_plant_in_process(
        tmp_path, own_fmu, estimation, input_scale, output_scale):
    """The command goes in times fmu_input_scale, the output comes out times
    fmu_output_scale: either scale at 2 is the plant G4 of twice the gain, and the run is the
    in-process plant's with b1, b0 x2 to rounding, M.E. (default estimator and guard)
    included; y_true is y, plant_index 0.  (The FMU scales v, the in-process plant its
    coefficients: ~1e-13 apart, which the estimator's updates carry to ~1e-9 um on one
    machine and 2.4e-8 um on another, whose kernels differ in the last bits.)"""
    own = simulate(load_scenario(_scenario(
        tmp_path, _own_plant(own_fmu, input_scale, output_scale) + estimation)))
    lti = simulate(load_scenario(_scenario(tmp_path, DOUBLED_IN_PROCESS + estimation,
                                           name="lti.toml")))
    y_own, y_lti = own.timeseries["y_um"], lti.timeseries["y_um"]
    assert np.max(np.abs(y_lti)) > 10.0  # the square's edges were followed
    np.testing.assert_allclose(y_own, y_lti, rtol=0, atol=1e-7 if estimation else 1e-11)
    np.testing.assert_array_equal(own.timeseries["y_true_um"], y_own)
    assert set(own.timeseries["plant_index"]) == {0}
    assert own.metrics["model_updates"] == lti.metrics["model_updates"]
    assert own.metrics["overshoot_pct"] == pytest.approx(lti.metrics["overshoot_pct"], abs=1e-6)


def test_the_scales_are_applied(tmp_path, own_fmu):
    """Negative control of the test above: with both scales 1 the same FMU is G4 itself, not
    the doubled plant, so the comparison can fail."""
    own = simulate(load_scenario(_scenario(tmp_path, _own_plant(own_fmu, 1.0, 1.0),
                                           duration=0.3)))
    lti = simulate(load_scenario(_scenario(tmp_path, DOUBLED_IN_PROCESS, duration=0.3,
                                           name="lti.toml")))
    assert np.max(np.abs(own.timeseries["y_um"] - lti.timeseries["y_um"])) > 0.1


def test_cosim_run_writes_the_results_of_an_fmu_of_its_own_interface(tmp_path, own_fmu, capsys):
    path = _scenario(tmp_path, _own_plant(own_fmu), duration=0.3)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 0
    with open(tmp_path / "out" / "own" / "timeseries.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 300 and {r["plant_index"] for r in rows} == {"0"}
    assert all(r["y_um"] == r["y_true_um"] for r in rows)
    assert "own: RMSE" in capsys.readouterr().out


def test_the_controller_fmu_runs_the_same_loop_around_it(tmp_path, own_fmu):
    """``--controller fmu`` (the loop's controller as a C FMU in the master) around the plain
    plant FMU: the Python loop's output within the controller FMU's stated tolerance."""
    path = _scenario(tmp_path, _own_plant(own_fmu) + "[estimation]\nenabled = true\n",
                     duration=0.5)
    python_loop = simulate(load_scenario(path))
    c_loop = simulate(load_scenario(path), controller_kind="fmu")
    np.testing.assert_allclose(c_loop.timeseries["y_um"], python_loop.timeseries["y_um"],
                               rtol=0, atol=1e-6)


def test_the_scenario_round_trips(tmp_path, own_fmu):
    scenario = load_scenario(_scenario(tmp_path, _own_plant(own_fmu)))
    again = parse_scenario(scenario_to_dict(scenario), "again", scenario.base_dir)
    assert again.plant == scenario.plant
    assert scenario.plant.switch_period_s == 0.0  # the study's 0.5 s redraw is a pzt parameter


@pytest.mark.parametrize("plant, extra, fragment", [
    ('fmu_input = "uu"\nfmu_output = "x"', "", "variable 'uu' is missing; expected a scalar Real "
     "variable with causality 'input'"),
    ('fmu_input = "x"\nfmu_output = "u"', "", "variable 'x' has causality 'output'; expected a "
     "scalar Real variable with causality 'input'"),
    ('fmu_input = "u"', "", "variable 'y' is missing; expected a scalar Real variable with "
     "causality 'output'"),
    ('fmu_input = "u"\nfmu_output = "x"\nhysteresis_alpha = 0.2', "",
     "a plant FMU run through plant.fmu_input / fmu_output keeps its own parameters, and 1 "
     "key(s) set those of the pzt_stage interface: plant.hysteresis_alpha = 0.2 (expected it "
     "left out, or 0.0)"),
    ('fmu_input = "u"\nfmu_output = "x"\nswitch_period_s = 0.5\nswitch_seed = 3\n'
     "noise_std_um = 0.002\nv_min_volt = -10\nv_max_volt = 10", "",
     "3 key(s) set those of the pzt_stage interface: plant.switch_period_s = 0.5 (expected it "
     "left out, or 0.0; 0.5 s is the toolchain plant's default redraw, written out when a "
     "scenario of it is overridden: give plant.switch_period_s = 0 with the override); "
     "plant.switch_seed = 3 (expected it left out); plant.noise_std_um = 0.002 "
     "(expected it left out, or 0.0)"),
    ('fmu_input = "U"\nfmu_output = "x"', "", "variable 'U' is missing; expected a scalar Real "
     "variable with causality 'input' (its real inputs: u; real outputs: x)"),
    ('fmu_input = "u"\nfmu_output = "x"\nb1_scale = 1.2', "", "plant.b1_scale = 1.2"),
    ('fmu_input = "u"\nfmu_output = "x"', '[estimation]\nenabled = true\nestimator = "oracle"',
     "estimation.estimator = 'oracle' reads the true plant's model"),
    ('fmu_output_scale = 2.0', "", "plant.fmu_output_scale is only allowed with "
     "plant.fmu_input or plant.fmu_output"),
    ("", "", "variable 'v' is missing; expected a scalar Real variable with causality 'input' "
     "(a plant FMU of another interface runs as a plain plant: name its input and output with "
     "plant.fmu_input and plant.fmu_output)"),
])
def test_what_a_plain_plant_fmu_cannot_do_is_refused_when_the_scenario_loads(
        tmp_path, own_fmu, plant, extra, fragment):
    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{own_fmu}"\n{plant}\n{extra}\n')
    with pytest.raises(UserError) as excinfo:
        load_scenario(path)
    assert fragment in str(excinfo.value)
    assert str(path) in str(excinfo.value)


def test_the_values_that_set_nothing_are_accepted(tmp_path, own_fmu):
    """The pzt_stage keys at the values that set nothing (what ``scenario_to_dict`` writes)
    are no refusal."""
    text = _own_plant(own_fmu) + ("switch_period_s = 0\nnoise_std_um = 0\nactive_index = 4\n"
                                  'redraw_state = "physical"\nhysteresis_alpha = 0\n'
                                  "gain_drift_per_s = 0\nb1_scale = 1\n")
    assert load_scenario(_scenario(tmp_path, text)).plant.fmu_input == "u"


def test_fmu_input_without_fmu_path_is_refused(tmp_path):
    path = _scenario(tmp_path, '[plant]\nfmu_input = "u"\n')
    with pytest.raises(UserError, match=r"plant\.fmu_input names a variable of plant\.fmu_path, "
                                        r"which is not given"):
        load_scenario(path)


def test_a_refused_plain_fmu_scenario_exits_2_and_writes_nothing(tmp_path, own_fmu, capsys):
    path = _scenario(tmp_path, _own_plant(own_fmu) + "noise_std_um = 0.002\n")
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "plant.noise_std_um = 0.002" in err and "Traceback" not in err
    assert not out.exists()


def _with_unit(fmu, folder, variable: str, unit: str, definition: str):
    """A copy of ``fmu`` whose model description declares ``variable`` in ``unit``, defined by
    ``definition`` (a ``<Unit>`` element) among its unit definitions."""
    import re
    import zipfile

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{variable}_in_{unit}.fmu"
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                block = re.search(rf'<ScalarVariable name="{variable}".*?</ScalarVariable>',
                                  text, re.S).group(0)
                text = text.replace(block, re.sub(r'unit="[^"]*"', f'unit="{unit}"', block))
                text = text.replace("<UnitDefinitions>", "<UnitDefinitions>" + definition, 1)
                data = text.encode()
            dst.writestr(item, data)
    return path


@pytest.mark.parametrize("variable, unit, definition, fragment", [
    ("u", "mV", '<Unit name="mV"/>',  # no base unit: known by its name
     "plant.fmu_input = 'u': the FMU declares it in 'mV', and the loop works with the "
     "command in V (expected plant.fmu_input_scale = 1000, mV per V)"),
    ("x", "mm_stage", '<Unit name="mm_stage"><BaseUnit m="1" factor="0.001"/></Unit>',
     "plant.fmu_output = 'x': the FMU declares it in 'mm_stage', and the loop works with y "
     "in um (expected plant.fmu_output_scale = 1000, um per mm_stage)"),
])
def test_a_variable_declared_in_another_unit_needs_its_scale(tmp_path, own_fmu, variable, unit,
                                                             definition, fragment):
    """A unit of the loop's quantity other than its own (read from its base units, or by its
    name when it has none) is refused without the scale, which the message gives; with the
    scale given, or a unit of another quantity, the scenario loads."""
    fmu = _with_unit(own_fmu, tmp_path, variable, unit, definition)
    plain = f'[plant]\nfmu_path = "{fmu}"\nfmu_input = "u"\nfmu_output = "x"\n'
    role = "input" if variable == "u" else "output"
    refused = _scenario(tmp_path, plain)
    with pytest.raises(UserError) as excinfo:
        load_scenario(refused)
    assert fragment in str(excinfo.value)
    assert str(excinfo.value).startswith(f"{refused}: plant.fmu_{role} = ")
    assert load_scenario(_scenario(tmp_path, plain + f"fmu_{role}_scale = 1000\n",
                                   name="scaled.toml"))
    other = _with_unit(own_fmu, tmp_path / "other", variable, "kg_stage",
                       '<Unit name="kg_stage"><BaseUnit kg="1"/></Unit>')
    assert load_scenario(_scenario(tmp_path, plain.replace(str(fmu), str(other)),
                                   name="other.toml"))


@pytest.fixture(scope="module")
def fmu_with_parameters(tmp_path_factory):
    """The same library with two of its parameters kept, renamed: an Integer (the active plant)
    and a Real (the gain drift, 1/s)."""
    return hostile.fmu_with_only(
        tmp_path_factory.mktemp("own_parameters"), kept=("v", "y", "active_index", "gain_drift"),
        renamed={"v": "u", "y": "x", "active_index": "plant_no", "gain_drift": "drift"})


def test_fmu_parameters_set_the_fmus_start_values(tmp_path, fmu_with_parameters):
    """``fmu_parameters = { plant_no = 2, drift = 0.05 }`` makes the FMU G2 with a 5 %/s gain
    drift: the in-process plant with active_index 2 and gain_drift_per_s 0.05, to rounding;
    without the table it is G4 without drift (the FMU's start values)."""
    plain = (f'[plant]\nfmu_path = "{fmu_with_parameters}"\nfmu_input = "u"\n'
             'fmu_output = "x"\n')
    own = simulate(load_scenario(_scenario(
        tmp_path, plain + "fmu_parameters = { plant_no = 2, drift = 0.05 }\n")))
    lti = simulate(load_scenario(_scenario(
        tmp_path, '[plant]\nkind = "lti"\nswitch_period_s = 0\nactive_index = 2\n'
        "gain_drift_per_s = 0.05\n", name="lti.toml")))
    np.testing.assert_allclose(own.timeseries["y_um"], lti.timeseries["y_um"], rtol=0,
                               atol=1e-9)
    default = simulate(load_scenario(_scenario(tmp_path, plain, name="default.toml")))
    assert np.max(np.abs(default.timeseries["y_um"] - own.timeseries["y_um"])) > 0.01


@pytest.mark.parametrize("table, fragment", [
    ("{ plant_no = true }", "'plant_no' is Integer: expected a 32-bit integer, got True"),
    ("{ plant_no = 2.5 }", "'plant_no' is Integer: expected a 32-bit integer, got 2.5"),
    ("{ drift = true }", "'drift' is Real: expected a finite number, got True"),
    ("{ drift = " + "9" * 400 + " }", "'drift' is Real: expected a finite number, got an integer beyond the "
     "largest float"),
    ("{ spring.c = 1.0 }", "'spring.c' is not a variable of the FMU"),  # a dotted name
    ("{ gain = 1.0 }", "'gain' is not a variable of the FMU (the FMU's parameters: drift, "
     "plant_no)"),
    ("{ x = 1.0 }", "'x' is output Real, not a Real, Integer or Boolean parameter"),
    ('{ drift = "fast" }', "plant.fmu_parameters.drift = 'fast': expected a number"),
    ("1.5", "plant.fmu_parameters = 1.5: expected a table of names to numbers or booleans"),
])
def test_fmu_parameters_that_the_fmu_cannot_take_are_refused(tmp_path, fmu_with_parameters,
                                                             table, fragment):
    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{fmu_with_parameters}"\nfmu_input = "u"\n'
                               f'fmu_output = "x"\nfmu_parameters = {table}\n')
    with pytest.raises(UserError) as excinfo:
        load_scenario(path)
    assert fragment in str(excinfo.value)
    assert str(excinfo.value).startswith(f"{path}: plant.fmu_parameters")


def test_fmu_parameters_round_trip_and_take_overrides(tmp_path, fmu_with_parameters):
    """The table goes through scenario_to_dict and with_overrides (a sweep's way) as a whole;
    on the pzt_stage interface it is refused."""
    from cosim.loop.scenario import with_overrides

    scenario = load_scenario(_scenario(
        tmp_path, f'[plant]\nfmu_path = "{fmu_with_parameters}"\nfmu_input = "u"\n'
                  'fmu_output = "x"\nfmu_parameters = { plant_no = 3 }\n'))
    again = parse_scenario(scenario_to_dict(scenario), "again", scenario.base_dir)
    assert again.plant == scenario.plant
    assert with_overrides(scenario, {"plant.fmu_parameters": {"drift": 0.01}}).plant \
        .fmu_parameters == (("drift", 0.01),)
    assert hash(scenario.plant) == hash(again.plant)  # the spec stays hashable
    with pytest.raises(UserError, match=r"plant\.fmu_parameters is only allowed with "
                                        r"plant\.fmu_input or plant\.fmu_output"):
        load_scenario(_scenario(tmp_path, "[plant]\nfmu_parameters = { k = 1 }\n",
                                name="pzt.toml"))


def test_an_empty_variable_name_is_refused(tmp_path, own_fmu):
    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{own_fmu}"\nfmu_input = ""\n'
                               'fmu_output = "x"\n')
    with pytest.raises(UserError, match=r'plant\.fmu_input = "": expected the name of one of '
                                        r"the FMU's variables"):
        load_scenario(path)


def test_the_input_scale_is_not_the_output_scale(tmp_path):
    """On a plant that is not linear (the toolchain's FMU run as a plain plant, its amplifier
    saturating at 1 V: fmu_parameters) an input scale of 2 is the same FMU with twice the gain
    of its plant G4 saturating at 0.5 V, and an output scale of 2 is not (it saturates at 1 V).
    (The saturation is the FMU's own, which the controllers do not know; a scenario's
    ``plant.v_max_volt`` they do know, and clamp v to it: ``tests/test_saturation.py``.)"""
    from cosim.fmu.build import ensure_plant_fmu
    from cosim.plant.data import load_plant_set

    fmu = ensure_plant_fmu()
    g4 = load_plant_set().identified[3]
    plain = (f'[plant]\nfmu_path = "{fmu}"\nfmu_input = "v"\nfmu_output = "y_true"\n'
             "fmu_parameters = { v_max = 1.0 }\n")
    doubled = plain.replace("{ v_max = 1.0 }", f'{{ v_max = 0.5, "G4.b1" = {2 * g4.b1!r}, '
                                                 f'"G4.b0" = {2 * g4.b0!r} }}')
    doubled_run = simulate(load_scenario(_scenario(tmp_path, doubled, name="doubled.toml")))
    by_input = simulate(load_scenario(_scenario(tmp_path, plain + "fmu_input_scale = 2\n")))
    by_output = simulate(load_scenario(_scenario(tmp_path, plain + "fmu_output_scale = 2\n",
                                                 name="out.toml")))
    assert np.max(doubled_run.timeseries["v_volt"]) > 0.6  # the saturation is reached
    np.testing.assert_allclose(by_input.timeseries["y_um"], doubled_run.timeseries["y_um"], rtol=0,
                               atol=1e-8)  # to rounding (measured 2.3e-9 um)
    assert np.max(np.abs(by_output.timeseries["y_um"] - doubled_run.timeseries["y_um"])) > 0.1


def test_the_amplifier_range_of_a_plain_plant_fmu_is_known_to_the_controllers(tmp_path):
    """``plant.v_min_volt`` / ``v_max_volt`` with a plain plant FMU: the range of its input
    that the controllers clamp v to, with anti-windup.  The toolchain's FMU run as a plain
    plant, saturating at +-1 V by its own parameters and with that range given, is the
    toolchain's plant with the same saturation (which the controllers know); without the
    range the PIs wind up on what the FMU cannot apply, and the run differs."""
    from cosim.fmu.build import ensure_plant_fmu

    fmu = ensure_plant_fmu()
    plain = (f'[plant]\nfmu_path = "{fmu}"\nfmu_input = "v"\nfmu_output = "y_true"\n'
             "fmu_parameters = { v_min = -1.0, v_max = 1.0 }\n")
    known = simulate(load_scenario(_scenario(
        tmp_path, plain + "v_min_volt = -1\nv_max_volt = 1\n", name="known.toml")))
    unknown = simulate(load_scenario(_scenario(tmp_path, plain, name="unknown.toml")))
    toolchain = simulate(load_scenario(_scenario(
        tmp_path, '[plant]\nkind = "fmu"\nswitch_period_s = 0\nv_min_volt = -1\n'
                  "v_max_volt = 1\n", name="toolchain.toml")))
    v_known = known.timeseries["v_volt"]
    assert np.max(v_known) == pytest.approx(1.0) and np.min(v_known) >= -1.0
    assert np.max(unknown.timeseries["v_volt"]) > 2.0  # the PIs wind up on the FMU's range
    # the figures docs/plant.md quotes: v to 23 V, y 7.7 um off
    assert np.max(unknown.timeseries["v_volt"]) == pytest.approx(23.2, abs=0.05)
    np.testing.assert_allclose(known.timeseries["y_um"], toolchain.timeseries["y_um"], rtol=0,
                               atol=1e-9)
    assert np.max(np.abs(unknown.timeseries["y_um"] - known.timeseries["y_um"])) > 0.1
    assert np.max(np.abs(unknown.timeseries["y_um"] - known.timeseries["y_um"])) == \
        pytest.approx(7.66, abs=0.01)


@pytest.mark.parametrize("table", ['[set]\n"plant.fmu_parameters" = { plant_no = 2 }\n',
                                   "[set]\nplant.fmu_parameters = { plant_no = 2 }\n",
                                   "[configurations.g2]\nplant.fmu_parameters = { plant_no = 2 }"
                                   "\n",
                                   '[grid]\n"plant.fmu_parameters" = [{ plant_no = 2 }]\n'])
def test_a_sweep_sets_and_varies_fmu_parameters_as_a_whole(tmp_path, fmu_with_parameters, table):
    """``[set]``, ``[configurations.NAME]`` and ``[grid]`` give the table whole: a nested TOML
    table is not taken for two more levels of keys."""
    import cosim.sweep as sweep

    (tmp_path / "base.toml").write_text(
        hostile.SQUARE_SCENARIO.format(duration=0.2) + f'[plant]\nfmu_path = "{fmu_with_parameters}"\n'
        'fmu_input = "u"\nfmu_output = "x"\n')
    path = tmp_path / "s.toml"
    path.write_text('base = "base.toml"\nplant = "fmu"\n' + table)
    (case,) = sweep.resolve_cases(sweep.load_sweep(path))
    assert case.scenario_doc["plant"]["fmu_parameters"] == {"plant_no": 2}


def test_metrics_record_the_sha256_of_the_plant_fmu_the_run_read(tmp_path, own_fmu):
    """A run records the digest of each file its scenario names (the plant FMU here), so that a
    result says which FMU made it; a scenario that names none has no such key."""
    import hashlib

    own = simulate(load_scenario(_scenario(tmp_path, _own_plant(own_fmu), duration=0.05)))
    assert own.metrics["file_sha256"] == {
        "plant.fmu_path": hashlib.sha256(own_fmu.read_bytes()).hexdigest()}
    lti = simulate(load_scenario(_scenario(tmp_path, DOUBLED_IN_PROCESS, duration=0.05,
                                           name="lti.toml")))
    assert "file_sha256" not in lti.metrics


def test_an_fmu_that_refuses_to_start_is_named_with_the_parameters_the_scenario_set(
        tmp_path, fmu_with_parameters, capsys):
    """An FMU that refuses its start values (here its active plant 11 of 10) is reported with
    the ``plant.fmu_parameters`` the scenario set, which its refusal is likely about, beside
    its own log line."""
    path = _scenario(tmp_path, f'[plant]\nfmu_path = "{fmu_with_parameters}"\nfmu_input = "u"\n'
                               'fmu_output = "x"\nfmu_parameters = { plant_no = 11 }\n')
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) != 0
    err = capsys.readouterr().err
    assert "the plant FMU did not start with plant.fmu_parameters plant_no = 11: " in err
    assert "out of range" in err and "Traceback" not in err


def test_a_design_file_with_a_plant_fmu_of_its_own_says_which_design_applies(tmp_path, own_fmu):
    """A plant FMU of its own interface refuses plants_file; the refusal of a design of other
    plants then asked for "plant.plants_file naming that file", the key just refused.  It now
    says that such a plant runs with the shipped plants, and which design applies."""
    (tmp_path / "mine.toml").write_text(
        '[nominal]\nname = "N0"\nnum = [193.6, 4.16e5]\nden = [1.0, 521.3, 4.5e4]\n'
        '[[identified]]\nname = "A1"\nnum = [190.0, 4.1e5]\nden = [1.0, 510.0, 4.4e4]\n')
    assert main(["design", "--plants", str(tmp_path / "mine.toml"),
                 "--json", str(tmp_path / "mine.json")]) == 0
    path = _scenario(tmp_path, _own_plant(own_fmu) + "switch_period_s = 0\n"
                     + '[control]\ndesign_file = "mine.json"\n')
    with pytest.raises(UserError) as refused:
        load_scenario(path)
    message = str(refused.value)
    assert "runs with the shipped plants" in message and "cosim design --json PATH" in message
    assert "expected plant.plants_file naming that file" not in message
