"""A scenario's own plants and bank: ``[plant] plants_file`` and ``[control] design_file``.

A control engineer with plants of their own designs a bank for them (``cosim design --plants
FILE --json PATH``) and runs it on them: the true plant is drawn from their file, the
predictor's model is their nominal, the bank runs their design's PIs; in-process, through the
plant FMU, and with the controller FMU alike.
"""

import hashlib
import json

import numpy as np
import pytest

from cosim.cli import main
from cosim.errors import UserError
from cosim.loop.runner import simulate
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.paths import SCENARIOS_DIR
from plant_texts import OWN_PLANTS, time_scaled_plants

PLANTS = OWN_PLANTS


@pytest.fixture(scope="module")
def own(tmp_path_factory):
    """A folder with the plants file, its design (``cosim design --plants --json``) and a
    square scenario naming both."""
    folder = tmp_path_factory.mktemp("own_design")
    (folder / "my_plants.toml").write_text(PLANTS, encoding="utf-8")
    assert main(["design", "--plants", str(folder / "my_plants.toml"),
                 "--json", str(folder / "my_design.json")]) == 0
    text = (SCENARIOS_DIR / "square_cs.toml").read_text()
    text = (text.replace("[plant]\n", '[plant]\nplants_file = "my_plants.toml"\n', 1)
            .replace("[control]\n", '[control]\ndesign_file = "my_design.json"\n', 1)
            .replace('name = "square_cs"', 'name = "square_mine"'))
    (folder / "square_mine.toml").write_text(text, encoding="utf-8")
    return folder


def _scenario(own, **overrides):
    scenario = load_scenario(own / "square_mine.toml")
    return with_overrides(scenario, {"duration_s": 3.0, **overrides}) if overrides else scenario


def test_a_run_draws_from_its_own_plants_and_runs_its_own_bank(own):
    """The true plant is one of A1..A3 (plant_index 1..3, redrawn among them), the model in
    use is N0, the bank is the design's ``pi`` (the controller FMU's design says so too), and
    the run differs from the shipped plants' and bank's; metrics.json records both files'
    sha256."""
    from cosim.interop.controller_fmu import design_from_scenario

    scenario = _scenario(own, **{"plant.kind": "lti"})
    run = simulate(scenario)
    assert set(np.unique(run.timeseries["plant_index"])) == {1, 2, 3}  # redrawn among them
    nominal = run.models_in_use[0][1]
    assert (nominal.name, nominal.b1, nominal.a1) == ("N0", 193.6, 521.3)
    design = json.loads((own / "my_design.json").read_text())
    fmu_design = design_from_scenario(scenario)
    assert list(fmu_design.kp) == [design["pi"][c]["kp"] for c in "fms"]
    assert list(fmu_design.ki) == [design["pi"][c]["ki"] for c in "fms"]
    assert fmu_design.nominal.name == "N0"
    # and the Python loop runs them: at the first rising edge, the loop at rest before it (the
    # integral still 0), v is the kp of the PI in use times the error (the design's kp_f is
    # 0.0838 V/um here, the published one 0.0715)
    ts = run.timeseries
    k = int(np.argmax(ts["r_um"] > 0.0))
    assert k > 0 and np.all(ts["v_volt"][:k] == 0.0)
    in_use = "fms"[int(ts["controller"][k])]
    assert ts["v_volt"][k] == pytest.approx(
        design["pi"][in_use]["kp"] * (ts["r_um"][k] - ts["y_um"][k]), rel=1e-12)
    shipped = simulate(with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"),
                                      {"duration_s": 3.0, "plant.kind": "lti"}))
    assert np.max(np.abs(run.timeseries["y_um"] - shipped.timeseries["y_um"])) > 0.1
    digests = run.metrics["file_sha256"]
    for key, name in (("plant.plants_file", "my_plants.toml"),
                      ("control.design_file", "my_design.json")):
        assert digests[key] == hashlib.sha256((own / name).read_bytes()).hexdigest()


@pytest.mark.slow
def test_the_plant_fmu_and_the_controller_fmu_run_the_same_own_loop(own):
    """The plant FMU takes the file's plants in its first slots (3 of 10) and the controller
    FMU the design's bank and nominal: the same run as in process (measured: y within 1e-10
    um)."""
    scenario = _scenario(own)
    lti = simulate(with_overrides(scenario, {"plant.kind": "lti"})).timeseries
    fmu = simulate(scenario).timeseries
    controller_fmu = simulate(scenario, controller_kind="fmu").timeseries
    for other in (fmu, controller_fmu):
        assert np.max(np.abs(other["y_um"] - lti["y_um"])) <= 1e-8
        np.testing.assert_array_equal(other["plant_index"], lti["plant_index"])
        np.testing.assert_array_equal(other["controller"], lti["controller"])


def _refused(own, tmp_path, replace_from, replace_to, fragment, extra=None):
    text = (own / "square_mine.toml").read_text().replace(replace_from, replace_to, 1)
    for name in ("my_plants.toml", "my_design.json"):
        (tmp_path / name).write_bytes((own / name).read_bytes())
    if extra:
        extra(tmp_path)
    path = tmp_path / "s.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(UserError) as refused:
        load_scenario(path)
    assert fragment in str(refused.value), str(refused.value)
    assert str(refused.value).startswith(str(path))


def test_a_design_for_other_plants_is_refused(own, tmp_path):
    """A bank is a design for one nominal: a design.json made for another plants file (here
    the shipped models/design.json, made for models/plants.toml) is refused, naming the file
    it was made for; so is the scenario's own design without the scenario's plants file."""
    from cosim.paths import MODELS_DIR

    _refused(own, tmp_path, 'design_file = "my_design.json"', 'design_file = "other.json"',
             "was designed for the plants file plants.toml",
             extra=lambda f: (f / "other.json").write_bytes((MODELS_DIR / "design.json").read_bytes()))
    _refused(own, tmp_path, 'plants_file = "my_plants.toml"\n', "",
             "was designed for the plants file my_plants.toml (sha256 ")


def test_a_bank_that_does_not_stabilise_a_plant_is_refused_when_the_file_loads(own, tmp_path):
    """The gains of the design file are checked on every plant of the scenario, continuous
    and sampled at T: a fast PI with kp x200 (sampled pole radius 3.7 on N0) is named."""
    def boosted(folder):
        doc = json.loads((folder / "my_design.json").read_text())
        doc["pi"]["f"]["kp"] *= 200.0
        (folder / "my_design.json").write_text(json.dumps(doc))

    _refused(own, tmp_path, "x", "x", "its PIs (pi) do not all stabilise the loop on the "
             "scenario's plants: f on N0", extra=boosted)


def test_the_stability_check_is_of_the_loop_the_coupling_makes(own, tmp_path):
    """A fast PI with kp = 2 V/um is stable sampled on the direct loop (pole radius 0.986 on
    N0) but not with the sample of delay of ``coupling = "delayed"`` (1.04 and more, and a
    run diverged at 0.08 s): refused there, accepted with the compensation that removes the
    delay."""
    def kp2(folder):
        doc = json.loads((folder / "my_design.json").read_text())
        doc["pi"]["f"]["kp"] = 2.0
        (folder / "my_design.json").write_text(json.dumps(doc))

    _refused(own, tmp_path, 'name = "square_mine"', 'name = "square_mine"\ncoupling = "delayed"',
             "do not all stabilise the delayed loop (coupling = \"delayed\", one sample of "
             "delay) on the scenario's plants: f on N0", extra=kp2)
    text = (tmp_path / "s.toml").read_text()
    (tmp_path / "direct.toml").write_text(text.replace('coupling = "delayed"\n', ""))
    assert load_scenario(tmp_path / "direct.toml").control.design_file == "my_design.json"
    (tmp_path / "compensated.toml").write_text(text.replace(
        'coupling = "delayed"', 'coupling = "delayed"\ndelay_compensation = true'))
    assert load_scenario(tmp_path / "compensated.toml").delay_compensation


def test_a_design_file_that_cannot_be_read_names_the_scenario_and_the_key(own, tmp_path):
    for value, fragment in (("nope.json", "control.design_file = "),
                            ("", "control.design_file = '': expected a file name")):
        text = (own / "square_mine.toml").read_text().replace(
            'design_file = "my_design.json"', f'design_file = "{value}"')
        path = tmp_path / "s.toml"
        path.write_text(text)
        (tmp_path / "my_plants.toml").write_bytes((own / "my_plants.toml").read_bytes())
        with pytest.raises(UserError) as refused:
            load_scenario(path)
        assert str(refused.value).startswith(f"{path}: {fragment}"), str(refused.value)


@pytest.mark.parametrize("replace_from, replace_to, fragment", [
    ("switch_period_s = 0.5", "switch_period_s = 0.0",  # active_index 4 by default
     "plant.active_index = 4: plant.plants_file = 'my_plants.toml' has 3 plant(s) (expected 1..3)"),
    ('plants_file = "my_plants.toml"', 'plants_file = "none.toml"', "plant.plants_file = "
     "'none.toml': "),
    ("[control]\n", "[estimation]\nenabled = true\n\n[control]\n",
     "with estimation.enabled: the estimators, the guard and the adaptation are built around"),
], ids=["active_index", "missing", "estimation"])
def test_what_an_own_design_cannot_run_is_refused_when_the_file_loads(own, tmp_path,
                                                                      replace_from, replace_to,
                                                                      fragment):
    _refused(own, tmp_path, replace_from, replace_to, fragment)


def test_more_plants_than_the_plant_fmu_has_slots_are_refused_with_it(own, tmp_path):
    """Eleven plants run in process, not through the plant FMU's ten slots."""
    many = PLANTS + "".join(
        f'\n[[identified]]\nname = "B{i}"\nnum = [190.0, 4.1e5]\nden = [1.0, {500 + i}.0, 4.4e4]\n'
        for i in range(8))

    text = (own / "square_mine.toml").read_text().replace('design_file = "my_design.json"\n', "")
    (tmp_path / "my_plants.toml").write_text(many)
    path = tmp_path / "s.toml"
    path.write_text(text.replace("[plant]\n", "[plant]\nactive_index = 11\n", 1))
    scenario = with_overrides(load_scenario(path), {"duration_s": 0.6})
    with pytest.raises(UserError, match="has 11 plants; the plant FMU has 10 slots"):
        simulate(scenario)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()
    # in process (the file's kind, or --plant lti over a kind = "fmu" file): the 11th plant runs
    run = simulate(with_overrides(scenario, {"plant.kind": "lti", "plant.switch_period_s": 0}))
    assert set(run.timeseries["plant_index"]) == {11}
    assert main(["run", str(path), "--plant", "lti", "--duration", "0.2",
                 "--out", str(tmp_path / "out")]) == 0


def test_a_sweep_or_an_override_takes_a_plants_file_on_a_shipped_scenario(own, tmp_path):
    """``with_overrides`` (a sweep's values alike) setting plant.plants_file on the shipped
    square, which redraws: active_index is not read then, and its default 4 is not refused; the
    run draws from the three plants.  Without redraws it must name one of them."""
    from cosim.paths import SCENARIOS_DIR

    base = load_scenario(SCENARIOS_DIR / "square_cs.toml")
    plants = str(own / "my_plants.toml")
    moved = with_overrides(base, {"plant.plants_file": plants, "plant.kind": "lti",
                                  "duration_s": 1.0})
    assert set(np.unique(simulate(moved).timeseries["plant_index"])) <= {1, 2, 3}
    with pytest.raises(UserError, match=r"plant.active_index = 4: .* has 3 plant\(s\)"):
        with_overrides(moved, {"plant.switch_period_s": 0.0})
    fixed = with_overrides(moved, {"plant.switch_period_s": 0.0, "plant.active_index": 2})
    assert set(simulate(fixed).timeseries["plant_index"]) == {2}


@pytest.mark.parametrize("content, fragment", [
    ("[" * 200000 + "]" * 200000, "not valid JSON (RecursionError)"),
    ('{\n  "pi": {},,\n  "plants": {}\n}\n',
     "not valid JSON (Expecting property name enclosed in double quotes at line 2, column 12)"),
    ("", "not valid JSON (Expecting value at line 1, column 1)"),
    (json.dumps({"pi": {c: {"kp": True, "ki": 1.0} for c in "fms"},
                 "plants": {"file": "x", "sha256": "0"}}), "not a design.json"),
    (json.dumps({"pi": {c: {"kp": "0.08", "ki": 1.0} for c in "fms"},
                 "plants": {"file": "x", "sha256": "0"}}), "not a design.json"),
    (json.dumps({"pi": {c: {"kp": 0.08, "ki": 1.0} for c in "fms"},
                 "plants": {"file": "x", "sha256": None}}), "not a design.json"),
], ids=["deep", "syntax", "empty", "bool", "string", "null-sha"])
def test_a_design_file_of_the_wrong_shape_is_refused_with_a_message(own, tmp_path, content,
                                                                    fragment):
    def write(folder):
        (folder / "my_design.json").write_text(content)

    _refused(own, tmp_path, "x", "x", fragment, extra=write)


def test_a_pzt_stage_fmu_of_ones_own_is_held_to_its_own_slots_not_ten(own):
    """The 10-slot limit is the toolchain's plant FMU's; a pzt_stage FMU of one's own
    (plant.fmu_path) was checked against its real slots when the scenario loaded."""
    import dataclasses

    from cosim.loop.own_design import plant_slots_problem

    scenario = load_scenario(own / "square_mine.toml")
    many = dataclasses.replace(scenario, plant=dataclasses.replace(
        scenario.plant, plants_file=str(own / "eleven.toml")))
    (own / "eleven.toml").write_text(PLANTS + "".join(
        f'\n[[identified]]\nname = "B{i}"\nnum = [190.0, 4.1e5]\nden = [1.0, {500 + i}.0, 4.4e4]\n'
        for i in range(8)))
    assert "the plant FMU has 10 slots" in plant_slots_problem(many)
    own_fmu = dataclasses.replace(many, plant=dataclasses.replace(many.plant,
                                                                  fmu_path="stage11.fmu"))
    assert plant_slots_problem(own_fmu) is None


def test_a_run_of_the_published_bank_on_plants_it_does_not_stabilise_is_noted(tmp_path, capsys):
    """Plants of one's own with no design_file run the published bank: on plants whose
    coefficients were scaled as by a rad/s-for-Hz slip its fast PI is unstable, and the run
    diverged with no word of why; `cosim run` now notes it before the run, naming the PI, the
    plants and the command that designs a bank for them.  On the plants of PLANTS, none."""
    from cosim.loop.own_design import published_bank_note

    (tmp_path / "slow.toml").write_text(time_scaled_plants(PLANTS, 1.0 / (2.0 * np.pi)))
    (tmp_path / "near.toml").write_text(PLANTS)
    for name, plants in (("slow_run", "slow.toml"), ("near_run", "near.toml")):
        (tmp_path / f"{name}.toml").write_text(
            f'duration_s = 0.2\n[reference]\nkind = "step"\nfinal_um = 10.0\n[plant]\nkind = "lti"\n'
            f'plants_file = "{plants}"\n')
    note = published_bank_note(load_scenario(tmp_path / "slow_run.toml"))
    assert note is not None and "not every PI of it stabilises those plants: f on N0" in note
    assert "`cosim design --plants slow.toml --json D`" in note
    assert published_bank_note(load_scenario(tmp_path / "near_run.toml")) is None
    assert published_bank_note(load_scenario(SCENARIOS_DIR / "square_cs.toml")) is None
    main(["run", str(tmp_path / "slow_run.toml"), str(tmp_path / "near_run.toml"),
          "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert "cosim: note: slow_run: the published bank runs on plant.plants_file" in err
    assert "near_run:" not in err


def test_a_design_of_a_plants_file_edited_since_says_so(own, tmp_path):
    """The design records its plants file's sha256: after an edit (a comment will do) the
    refusal named two hashes and asked for the file "as it was designed"; it now says the file
    changed since, and gives the command that designs the bank again."""
    text = (own / "square_mine.toml").read_text(encoding="utf-8")
    (tmp_path / "my_plants.toml").write_text(PLANTS + "# edited\n", encoding="utf-8")
    (tmp_path / "my_design.json").write_bytes((own / "my_design.json").read_bytes())
    (tmp_path / "square_mine.toml").write_text(text, encoding="utf-8")
    with pytest.raises(UserError, match=r"plant.plants_file = 'my_plants.toml' has changed since "
                                        r".*`cosim design --plants my_plants.toml --json "
                                        r"my_design.json`"):
        load_scenario(tmp_path / "square_mine.toml")



def test_the_compensated_loop_is_checked_with_the_nominal_it_predicts_with(tmp_path):
    """delay_compensation predicts y(k+1) with the nominal: the loop is the direct one on the
    nominal only.  A fast PI kp = 0.4587, ki = 14.16 on A1 = (1911 s + 3.809e6)/(s^2 + 593.9 s
    + 8.998e4) with N0's prediction, T = 0.5 ms: direct pole radius 0.985 (what the check took),
    compensated 1.0167 (a run diverged at 0.62 s): refused, naming the compensated loop; with
    kp = 0.4 (compensated 0.9833) accepted."""
    from cosim.design.robustness import (compensated_closed_loop_poles,
                                         sampled_closed_loop_poles)
    from cosim.plant.data import load_plant_set

    (tmp_path / "p.toml").write_text(
        '[nominal]\nname = "N0"\nnum = [193.6, 4.16e5]\nden = [1.0, 521.3, 4.5e4]\n'
        '[[identified]]\nname = "A1"\nnum = [1911, 3.809e6]\nden = [1.0, 593.9, 8.998e4]\n')
    plants = load_plant_set(tmp_path / "p.toml")
    n0, a1 = plants.nominal, plants.identified[0]
    same = compensated_closed_loop_poles(n0, n0, 0.4587, 14.16, 5e-4)
    assert max(abs(same)) == pytest.approx(max(abs(sampled_closed_loop_poles(
        n0, 0.4587, 14.16, 5e-4))), rel=1e-9)
    assert max(abs(sampled_closed_loop_poles(a1, 0.4587, 14.16, 5e-4))) < 0.99
    assert max(abs(compensated_closed_loop_poles(a1, n0, 0.4587, 14.16, 5e-4))) > 1.01

    def scenario(kp):
        sha = hashlib.sha256((tmp_path / "p.toml").read_bytes()).hexdigest()
        (tmp_path / "d.json").write_text(json.dumps({
            "pi": {"f": {"kp": kp, "ki": 14.16}, "m": {"kp": 0.3, "ki": 14.16},
                   "s": {"kp": 0.3, "ki": 14.0}},
            "plants": {"file": "p.toml", "sha256": sha}}))
        (tmp_path / "s.toml").write_text(
            'name = "dc"\nduration_s = 1.0\nsample_time_s = 5e-4\ncoupling = "delayed"\n'
            'delay_compensation = true\n[reference]\nkind = "square"\nlow_um = 0.0\n'
            'high_um = 10.0\nperiod_s = 3.0\nfirst_rise_s = 0.5\n[plant]\nkind = "lti"\n'
            'plants_file = "p.toml"\nswitch_period_s = 0.0\nactive_index = 1\n[control]\n'
            'mode = "fixed"\ndesign_file = "d.json"\n')
        return load_scenario(tmp_path / "s.toml")

    with pytest.raises(UserError, match=r"the compensated loop \(delay_compensation, "
                       r"predicting with N0\) on the scenario's plants: f on A1 .*radius 1\.0167"):
        scenario(0.4587)
    assert scenario(0.4).delay_compensation
