"""The Python API as a first-time user meets it: shipped names, reused estimators, overrides of
every kind, scenarios built by hand, and wrong argument types (each refused with a message
naming the argument, never a traceback from deep inside)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cosim import load_scenario, load_sweep, simulate, with_overrides
from cosim.errors import UserError
from cosim.paths import SCENARIOS_DIR


# --------------------------------------------------------------------------------------------
# Shipped scenarios and sweeps by name, from any folder


def test_load_scenario_takes_a_shipped_name_or_repository_path_from_another_folder(
        tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    by_name = load_scenario("square_cs")
    by_path = load_scenario("scenarios/square_cs.toml")
    assert by_name == by_path
    assert by_name.base_dir == SCENARIOS_DIR
    assert load_sweep("monte_carlo").name == "monte_carlo"


def test_a_path_that_exists_wins_over_the_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    own = (SCENARIOS_DIR / "square_cs.toml").read_text().replace(
        "duration_s = ", "duration_s = 1.0\n# was: duration_s = ", 1)
    (tmp_path / "square_cs.toml").write_text(own)
    assert load_scenario("square_cs.toml").duration_s == 1.0
    with pytest.warns(UserWarning, match="is not used"):  # the bare name: the shipped one
        assert load_scenario("square_cs").duration_s != 1.0


def test_a_name_that_matches_nothing_lists_the_shipped_ones(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError, match=r"no_such: no such scenario file .*shipped: .*square_cs"):
        load_scenario("no_such")
    with pytest.raises(UserError, match=r"no such sweep file .*shipped: .*monte_carlo"):
        load_sweep("no_such")


# --------------------------------------------------------------------------------------------
# One estimator object, two runs


def _short_estimating_scenario(**overrides):
    scenario = load_scenario("sine2_me_cs")
    return with_overrides(scenario, {"plant.kind": "lti", "duration_s": 1.5,
                                     "plant.b1_scale": 1.4, "plant.b0_scale": 1.4, **overrides})


def _same_runs(first, second) -> None:
    assert first.metrics == second.metrics
    for name, values in first.timeseries.items():
        assert values.tobytes() == second.timeseries[name].tobytes(), name


def test_one_kalman_estimator_given_to_two_runs_gives_the_same_results():
    from cosim import make_estimator
    from cosim.plant.data import load_plant_set

    scenario = _short_estimating_scenario()
    estimator = make_estimator("kalman", nominal=load_plant_set().nominal)
    first = simulate(scenario, estimator=estimator)
    second = simulate(scenario, estimator=estimator)
    _same_runs(first, second)
    _same_runs(first, simulate(scenario, estimator=make_estimator(
        "kalman", nominal=load_plant_set().nominal)))


@pytest.mark.parametrize("fault", ["noise", "stale", "jumps"])
def test_one_faulty_estimator_given_to_two_runs_gives_the_same_results(fault):
    from cosim.estimators.faults import FaultyEstimator, make_fault
    from cosim.plant.data import load_plant_set

    scenario = _short_estimating_scenario()
    estimator = FaultyEstimator(make_fault(fault, load_plant_set().nominal))
    first = simulate(scenario, estimator=estimator)
    _same_runs(first, simulate(scenario, estimator=estimator))


def test_a_faulty_estimator_refuses_a_fault_s_name_for_the_fault():
    """FaultyEstimator("bias") was taken: every update then failed (a str is not callable),
    and simulate ran the whole run as C.S., counting one estimator failure a sample."""
    from cosim.estimators.faults import FaultyEstimator

    with pytest.raises(UserError, match=r"FaultyEstimator\(fault='bias'\): expected a callable "
                                        r"fault\(truth, k\).*make_fault\(name, nominal\).*got str"):
        FaultyEstimator("bias")


def test_a_faulty_estimator_with_no_plant_says_so():
    from cosim.estimators.faults import FaultyEstimator, make_fault
    from cosim.plant.data import load_plant_set

    estimator = FaultyEstimator(make_fault("bias", load_plant_set().nominal))
    with pytest.raises(UserError, match=r"FaultyEstimator: no plant .*bind_plant\(plant\)"):
        estimator.update(0.0, 0.0)


def test_a_fault_s_reset_rebuilds_it():
    from cosim.estimators.faults import make_fault
    from cosim.plant.data import load_plant_set

    nominal, truth = load_plant_set().nominal, load_plant_set().identified[0]
    noisy = make_fault("noise", nominal)
    drawn = [noisy(truth, k) for k in (1, 2)]
    noisy.reset()
    assert [noisy(truth, k) for k in (1, 2)] == drawn
    stale = make_fault("stale", nominal)
    for k in range(1, 402):
        stale(truth, k)
    stale.reset()
    assert stale(truth, 401) == nominal  # its past is gone: G0 again


# --------------------------------------------------------------------------------------------
# with_overrides: tables, NumPy numbers, None, paths


def test_a_table_given_to_a_section_is_merged_into_it():
    scenario = load_scenario("robust_square_me_cs")
    assert scenario.plant.hysteresis_alpha > 0.0
    merged = with_overrides(scenario, {"plant": {"noise_std_um": 1e-3}})
    assert merged == with_overrides(scenario, {"plant.noise_std_um": 1e-3})
    assert merged.plant.hysteresis_alpha == scenario.plant.hysteresis_alpha
    assert merged.plant.noise_std_um == 1e-3


def test_a_reference_table_of_another_kind_starts_from_that_kind():
    scenario = load_scenario("square_cs")
    sine = with_overrides(scenario, {"reference": {"kind": "sine", "frequency_hz": 2.0}})
    assert sine.reference.kind == "sine" and sine.reference.frequency_hz == 2.0
    same_kind = with_overrides(scenario, {"reference": {"period_s": 2.0}})
    assert same_kind.reference.high_um == scenario.reference.high_um


@pytest.mark.parametrize("key, value, plain", [
    ("seed", "int64", int), ("seed", "int32", int), ("outputs.plot", "bool_", bool),
    ("duration_s", "float32", float), ("duration_s", "int64", float)])
def test_numpy_numbers_are_taken_as_the_python_ones(key, value, plain):
    import numpy as np

    scenario = load_scenario("square_cs")
    given = {"int64": np.int64(3), "int32": np.int32(3), "bool_": np.bool_(False),
             "float32": np.float32(2.0)}[value]
    out = with_overrides(scenario, {key: given})
    section, _, name = key.rpartition(".")
    got = getattr(getattr(out, section) if section else out, name)
    assert type(got) is plain and got == given


def test_a_numpy_bool_is_not_an_integer():
    import numpy as np

    with pytest.raises(UserError, match="seed = True: expected an integer, got bool"):
        with_overrides(load_scenario("square_cs"), {"seed": np.bool_(True)})


def test_none_removes_a_key_back_to_its_default():
    scenario = with_overrides(load_scenario("square_cs"),
                              {"plant.v_min_volt": -50.0, "plant.v_max_volt": 50.0})
    unset = with_overrides(scenario, {"plant.v_min_volt": None, "plant.v_max_volt": None})
    assert unset.plant.v_min_volt is None and unset.plant.v_max_volt is None
    assert unset == load_scenario("square_cs")
    assert with_overrides(scenario, {"plant": {"v_min_volt": None, "v_max_volt": None}}) == unset


def test_a_relative_path_in_an_override_is_relative_to_the_current_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "ref.csv").write_text("t_s,r_um\n0,0\n1,5\n")
    csv = with_overrides(load_scenario("square_cs"),
                         {"reference": {"kind": "csv", "path": "ref.csv"}})
    assert csv.reference.resolved == tmp_path / "ref.csv"
    other = tmp_path / "other"
    other.mkdir()
    (other / "ref.csv").write_text("t_s,r_um\n0,0\n1,7\n")
    given = with_overrides(load_scenario("square_cs"),
                           {"reference.kind": "csv", "reference.path": "ref.csv"},
                           base_dir=other)
    assert given.reference.resolved == other / "ref.csv"


def test_a_sweep_s_paths_stay_relative_to_its_base_scenario(tmp_path, monkeypatch):
    from cosim.sweep import resolve_cases

    base = tmp_path / "base"
    base.mkdir()
    (base / "ref.csv").write_text("t_s,r_um\n0,0\n1,5\n")
    (base / "s.toml").write_text('duration_s = 0.5\n[reference]\nkind = "square"\n'
                                 '[plant]\nkind = "lti"\n')
    (tmp_path / "sweep.toml").write_text('base = "base/s.toml"\n[set]\n'
                                         '"reference.kind" = "csv"\n'
                                         '"reference.path" = "ref.csv"\n')
    monkeypatch.chdir(base.parent.parent)  # neither the sweep's folder nor the base's
    (case,) = resolve_cases(load_sweep(tmp_path / "sweep.toml"))
    assert case.scenario_doc["reference"] == {"kind": "csv", "path": "ref.csv"}
    assert case.base_dir == str(base)


# --------------------------------------------------------------------------------------------
# simulate: scenarios built by hand and arguments of the wrong type


def _short_lti():
    return with_overrides(load_scenario("square_cs"), {"plant.kind": "lti", "duration_s": 0.2})


@pytest.mark.parametrize("change, message", [
    ({"duration_s": -5.0}, "duration_s = -5: expected > 0"),
    ({"plant": {"b1_scale": 50.0}}, "plant.b1_scale = 50: expected <= 2"),
    ({"plant": {"kind": "LTI"}}, "plant.kind = 'LTI': expected one of fmu, lti"),
])
def test_a_scenario_built_with_replace_is_validated_by_simulate(change, message):
    scenario = _short_lti()
    for name, value in change.items():
        if isinstance(value, dict):
            value = dataclasses.replace(getattr(scenario, name), **value)
        scenario = dataclasses.replace(scenario, **{name: value})
    with pytest.raises(UserError, match=rf"given to simulate\): {message}"):
        simulate(scenario)


class _TupleEstimator:
    v_lag_samples = 1

    def update(self, y_um, v_volt):
        from cosim.plant.data import load_plant_set

        return (load_plant_set().nominal, 1.0)

    def reset(self):
        pass


@pytest.mark.parametrize("arguments, message", [
    ({"scenario": "square_cs"}, r"simulate\(scenario='square_cs'\): expected a Scenario"),
    ({"scenario": {"duration_s": 1.0}}, r"simulate\(scenario=\{.*expected a Scenario.*got dict"),
    ({"estimator": "oracle"}, r"simulate\(estimator='oracle'\): expected an estimator object"),
    ({"fmi_version": None}, r"simulate\(fmi_version=None\): expected the FMI version"),
    ({"fmi_version": 4}, r"simulate\(fmi_version=4\): expected 2 or 3"),
    ({"controller_kind": "c"}, r"simulate\(controller_kind='c'\): expected one of"),
    ({"progress": "no"}, r"simulate\(progress='no'\): expected True or False.*got str"),
    ({"progress": None}, r"simulate\(progress=None\): expected True or False"),
    ({"warn_failures": "no"}, r"simulate\(warn_failures='no'\): expected True or False"),
])
def test_simulate_names_the_argument_of_a_wrong_type_or_value(arguments, message):
    scenario = with_overrides(_short_lti(), {"estimation.enabled": True})
    with pytest.raises(UserError, match=message):
        simulate(**{"scenario": scenario, **arguments})


@pytest.mark.parametrize("arguments, message", [
    # the scenario for its result: an AttributeError from inside write_results
    ({"result": "scenario"}, r"write_results\(result=Scenario\(.*expected a RunResult"),
    ({"result": None}, r"write_results\(result=None\): expected a RunResult"),
    # os.fspath's TypeError, naming neither the function nor the argument
    ({"out_dir": 5}, r"write_results\(out_dir=5\): expected the folder"),
    ({"out_dir": None}, r"write_results\(out_dir=None\): expected the folder"),
])
def test_write_results_names_the_argument_of_a_wrong_type(tmp_path, arguments, message):
    from cosim import write_results

    scenario = _short_lti()
    given = {"result": simulate(scenario), "out_dir": tmp_path, **arguments}
    if given["result"] == "scenario":
        given["result"] = scenario
    with pytest.raises(UserError, match=message):
        write_results(**given)
    assert list(tmp_path.iterdir()) == []


def test_progress_takes_a_numpy_bool_as_the_bool_it_stands_for(capsys):
    """A string such as "no" was taken as true and drew a bar; NumPy's bool_ is a bool."""
    import numpy as np

    result = simulate(_short_lti(), progress=np.bool_(False))
    assert result.complete and capsys.readouterr().err == ""


def test_fmi_version_is_checked_with_the_lti_plant_too():
    with pytest.raises(UserError, match=r"fmi_version=4"):
        simulate(_short_lti(), fmi_version=4)


def test_an_estimator_returning_something_else_than_a_model_stops_at_its_first_estimate():
    scenario = with_overrides(_short_lti(), {"estimation.enabled": True})
    with pytest.raises(TypeError, match=r"_TupleEstimator: update\(\) returned tuple .* at "
                                        r"t = 0.01 s; expected a cosim.plant.data.PlantModel"):
        simulate(scenario, estimator=_TupleEstimator())


class _CoefficientEstimator:
    """G0 with b1 as ``value``: a PlantModel, but of coefficients that are not numbers."""

    v_lag_samples = 1

    def __init__(self, value):
        self.value = value

    def update(self, y_um, v_volt):
        from cosim.plant.data import load_plant_set

        return dataclasses.replace(load_plant_set().nominal, b1=self.value)

    def reset(self):
        pass


@pytest.mark.parametrize("value, kind", [
    ("148.9", "str"),  # was a TypeError from inside the model's zero: float / str
    (np.array([148.9]), "ndarray"),  # was a ValueError of NumPy's, setting an array element
    (None, "NoneType"),
])
def test_an_estimator_returning_a_model_of_coefficients_not_numbers_stops_naming_them(value,
                                                                                      kind):
    scenario = with_overrides(_short_lti(), {"estimation.enabled": True})
    with pytest.raises(TypeError, match=rf"_CoefficientEstimator: update\(\) returned a PlantModel "
                                        rf"at t = 0.01 s whose coefficients are not all real "
                                        rf"numbers: .*got b1 {kind}, b0 float, a1 float, a0 float"):
        simulate(scenario, estimator=_CoefficientEstimator(value))


@pytest.mark.parametrize("value", [np.float32(148.9), np.array(148.9), 149, float("nan")])
def test_numpy_integer_and_non_finite_coefficients_reach_the_guard(value):
    """NaN is for the guard to refuse (physical), NumPy scalars and ints are numbers."""
    scenario = with_overrides(_short_lti(), {"estimation.enabled": True})
    result = simulate(scenario, estimator=_CoefficientEstimator(value))
    assert result.complete and result.metrics["estimator_failures"] == 0


@pytest.mark.parametrize("call, message", [
    (lambda: with_overrides(load_scenario("square_cs"), [("duration_s", 1.0)]),
     r"with_overrides\(overrides=\[.*expected a dict"),
    (lambda: with_overrides("square_cs", {"duration_s": 1.0}),
     r"with_overrides\(scenario='square_cs'\): expected a Scenario"),
    (lambda: with_overrides(load_scenario("square_cs"), {("duration_s",): 1.0}),
     r"override \('duration_s',\): expected a key"),
    (lambda: load_scenario(5), r"load_scenario\(path=5\): expected a scenario file path"),
    (lambda: load_sweep(None), r"load_sweep\(path=None\): expected a sweep file path"),
    # a raw TypeError of os.fspath, naming neither the function nor the argument
    (lambda: with_overrides(load_scenario("square_cs"), {"duration_s": 1.0}, base_dir=5),
     r"with_overrides\(base_dir=5\): expected the folder of the overrides' relative paths"),
])
def test_the_loaders_and_with_overrides_name_an_argument_of_the_wrong_type(call, message):
    with pytest.raises(UserError, match=message):
        call()


# --------------------------------------------------------------------------------------------
# Estimators: the noise they assume, and their options


@pytest.mark.parametrize("noise_std_um", [-1.0, float("nan"), float("inf")])
def test_an_estimator_refuses_a_negative_or_non_finite_noise(noise_std_um):
    from cosim import load_onnx_estimator, make_estimator
    from cosim.estimators.kalman import KalmanReference
    from cosim.paths import MODELS_DIR
    from cosim.plant.data import load_plant_set

    with pytest.raises(UserError, match=r"estimator_ls.onnx: noise_std_um = .*: expected"):
        load_onnx_estimator(MODELS_DIR / "estimator_ls.onnx", noise_std_um=noise_std_um)
    with pytest.raises(UserError, match=r"estimator_kalman.onnx: noise_std_um = "):
        make_estimator("kalman", noise_std_um=noise_std_um)
    with pytest.raises(UserError, match=r"noise_std_um = "):
        KalmanReference(load_plant_set().nominal, noise_std_um=noise_std_um)


def test_make_estimator_refuses_an_option_no_estimator_takes():
    from cosim import make_estimator

    with pytest.raises(UserError, match=r"unknown option\(s\) 'noise_stdum' \(did you mean "
                                        r"'noise_std_um'\?\)"):
        make_estimator("kalman", noise_stdum=0.002)
    make_estimator("rls", noise_std_um=0.002)  # another estimator's option: ignored, as designed


# --------------------------------------------------------------------------------------------
# The cache folder


def test_cosim_cache_dir_set_after_the_import_is_honoured(tmp_path, monkeypatch):
    from cosim import paths

    monkeypatch.setattr(paths, "INSTALLED", True)  # the cache folder is an installed package's
    monkeypatch.delenv(paths.BUILD_DIR_ENV, raising=False)
    monkeypatch.setenv("COSIM_CACHE_DIR", str(tmp_path / "cache"))
    assert paths.build_root() == tmp_path / "cache"
    assert paths.BUILD_ROOT == tmp_path / "cache"


# --------------------------------------------------------------------------------------------
# Messages


def test_a_file_stem_that_is_not_a_name_says_the_name_is_its_default(tmp_path):
    path = tmp_path / "my scen.toml"
    path.write_text('duration_s = 1.0\n[reference]\nkind = "square"\n')
    with pytest.raises(UserError, match=r"my scen.toml: the file gives no name, and its stem "
                                        r"'my scen', the default, is not one: expected letters"
                                        r".*\(set name = \"...\" in the file\)"):
        load_scenario(path)
    path.write_text('name = "my_scen"\nduration_s = 1.0\n[reference]\nkind = "square"\n')
    assert load_scenario(path).name == "my_scen"


def test_a_shipped_name_that_leaves_a_local_copy_unused_says_so(tmp_path, monkeypatch):
    """As the CLI's note: ``load_scenario("square_cs")`` in a folder holding a square_cs.toml
    of the user's loads the shipped one, and warns that the local file is not used."""
    from cosim import load_scenario

    monkeypatch.chdir(tmp_path)
    (tmp_path / "square_cs.toml").write_text('duration_s = 1.0\n[reference]\nkind = "step"\n'
                                           'final_um = 5.0\n')
    with pytest.warns(UserWarning, match=r"the square_cs.toml here is not used \(pass "
                                         r"'square_cs.toml' to load it\)"):
        scenario = load_scenario("square_cs")
    assert scenario.duration_s == 6.0
    assert load_scenario("square_cs.toml").duration_s == 1.0
