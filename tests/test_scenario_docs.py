"""docs/scenarios.md and `cosim new scenario` come from the schema code and load as they say."""

import dataclasses
import re
import tomllib
from pathlib import Path

import pytest

from cosim.cli import main
from cosim.loop import scenario as sc
from cosim.loop.scenario_docs import reference_markdown, template
from cosim.paths import SCENARIOS_DIR

ROOT = Path(__file__).resolve().parent.parent


def test_docs_scenarios_md_is_the_generated_reference():
    text = (ROOT / "docs" / "scenarios.md").read_text(encoding="utf-8")
    assert text == reference_markdown(), (
        "docs/scenarios.md is out of date: python -m cosim.loop.scenario_docs > docs/scenarios.md")


def test_the_reference_names_every_key_the_loader_accepts():
    text = reference_markdown()
    for section in [*sc.SECTIONS.values(), *sc.REFERENCE.values()]:
        for key in section.keys:
            assert f"| `{key.name}` |" in text, key.name


@pytest.mark.parametrize("kind", [k for k in sc.REFERENCE if k != "csv"])
def test_each_template_is_a_valid_scenario_with_the_defaults(kind):
    scenario = sc.parse_scenario(tomllib.loads(template("t", kind)), "t.toml", default_name="t")
    assert scenario.reference.kind == kind and scenario.name == "t"
    assert scenario.plant == sc.PlantSpec() and scenario.control == sc.ControlSpec()


def test_uncommenting_every_default_of_the_template_gives_the_same_scenario():
    names = {k.name for s in [*sc.SECTIONS.values(), *sc.REFERENCE.values()] for k in s.keys}
    text = template("t", "square")
    lines = [re.sub(r"^# (\w+) = ", r"\1 = ", line) if re.match(r"^# (\w+) = ", line)
             and line.split()[1] in names else line for line in text.splitlines()]
    doc = tomllib.loads("\n".join(lines))
    for section in ("plant", "control", "estimation", "precompensator", "outputs"):
        assert set(doc[section]) == sc.SECTIONS[section].names(), section
    doc["estimation"].pop("onnx_path")  # the example file does not exist
    for key in ("fmu_path", "fmu_input", "fmu_output", "fmu_input_scale", "fmu_output_scale",
                "fmu_parameters"):
        doc["plant"].pop(key)  # a plain plant FMU's keys: the example file does not exist
    doc["plant"].pop("plants_file")  # nor do the example plants and design files
    doc["control"].pop("design_file")
    full = sc.parse_scenario(doc, "uncommented", default_name="t")
    plain = sc.parse_scenario(tomllib.loads(text), "plain", default_name="t")
    assert full.control == plain.control and full.reference == plain.reference


def test_cosim_new_scenario_writes_a_runnable_file_and_refuses_to_overwrite(tmp_path, capsys):
    assert main(["new", "scenario", "mine", "--reference", "ramp", "--out", str(tmp_path)]) == 0
    path = tmp_path / "mine.toml"
    assert sc.load_scenario(path).reference.kind == "ramp"
    # the name is the file's stem (left commented): a copy runs into its own results folder
    assert sc.load_scenario(path).name == "mine"
    copy = tmp_path / "mine2.toml"
    copy.write_text(path.read_text())
    assert sc.load_scenario(copy).name == "mine2"
    assert main(["new", "scenario", "mine", "--out", str(tmp_path)]) == 2
    assert "not overwritten" in capsys.readouterr().err
    assert main(["new", "scenario", "x", "--reference", "triangle", "--out", str(tmp_path)]) == 2
    assert "expected one of" in capsys.readouterr().err
    (tmp_path / "afile").write_text("")
    assert main(["new", "scenario", "x", "--out", str(tmp_path / "afile")]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_new_scenario_takes_the_files_name_and_makes_its_folder(tmp_path, capsys):
    """``mine.toml`` names the scenario ``mine`` (it wrote ``mine.toml.toml``, scenario
    "mine.toml"); a missing --out folder is made, and not left behind by a refusal."""
    out = tmp_path / "new" / "dir"
    assert main(["new", "scenario", "mine.toml", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["mine.toml"]
    assert sc.load_scenario(out / "mine.toml").name == "mine"
    assert "wrote " + str(out / "mine.toml") in capsys.readouterr().out
    refused = tmp_path / "other"
    assert main(["new", "scenario", "x", "--reference", "triangle", "--out", str(refused)]) == 2
    assert not refused.exists()
    assert main(["new", "scenario", "cosim-manifest.json", "--out", str(refused)]) == 2
    assert "'cosim-manifest.json': reserved for the list" in capsys.readouterr().err
    assert not refused.exists()
    first = (out / "mine.toml").read_text().splitlines()[:2]
    assert first == ["# mine: a cosim scenario (every key: docs/scenarios.md, or from an install",
                     "# `python -m cosim.loop.scenario_docs`)."]


def test_run_help_points_to_the_reference(capsys):
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    assert "docs/scenarios.md" in capsys.readouterr().out


def test_a_commented_value_that_is_not_the_default_is_marked_as_an_example():
    """`# switch_seed = 1` is an example (the default is the scenario's seed): marked, so that
    a reader does not take it for the default; every other commented value is the default."""
    checked = 0
    for name, section in sc.SECTIONS.items():
        if not name:
            continue  # the top-level keys: the template sets name and duration_s
        lines = section.template().splitlines()
        for key in section.keys:
            commented = [l for l in lines if l.startswith(f"# {key.name} = ")]
            if key.required:
                assert not commented
                continue
            (line,) = commented
            assert line.endswith("# an example, not the default") == (key.default is None), line
            checked += 1
    assert checked > 30
    assert "# switch_seed = 1  # an example, not the default" in template("t", "sine")


def test_a_csv_template_says_which_table_to_write_before_it_runs(tmp_path, capsys):
    assert main(["new", "scenario", "mine", "--reference", "csv", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"write the reference table it names, {tmp_path / 'reference.csv'}" in out
    (tmp_path / "reference.csv").write_text("t_s,r_um\n0,0\n0.1,1\n0.2,2\n")
    scenario = sc.load_scenario(tmp_path / "mine.toml")
    assert scenario.reference.kind == "csv"


@pytest.mark.parametrize("shipped", sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml")))
def test_new_scenario_from_any_shipped_one_copies_it_under_the_new_name(shipped, tmp_path,
                                                                        capsys):
    """`--from` copies the shipped file byte for byte but its `name` line, which says the new
    name (so the copy runs into its own results folder); the copy loads as the shipped
    scenario does, but for its name and file."""
    assert main(["new", "scenario", "mine", "--from", shipped, "--out", str(tmp_path)]) == 0
    assert f"a copy of the shipped {shipped}" in capsys.readouterr().out
    text = (SCENARIOS_DIR / f"{shipped}.toml").read_text()
    copy = (tmp_path / "mine.toml").read_text()
    assert tomllib.loads(copy)["name"] == "mine"
    assert copy.replace('name = "mine"', f'name = "{shipped}"', 1) == text
    original = sc.load_scenario(SCENARIOS_DIR / f"{shipped}.toml")
    mine = sc.load_scenario(tmp_path / "mine.toml")
    assert dataclasses.replace(mine, name=original.name, base_dir=original.base_dir,
                               source=original.source) == original


def test_new_scenario_from_refuses_what_it_cannot_copy_and_notes_a_shipped_name(tmp_path,
                                                                               capsys,
                                                                               monkeypatch):
    """Refused: an unknown or path-like shipped name (listing the shipped ones), --reference
    beside --from, an existing file; a new file named as a shipped scenario gets a note (the
    bare name runs the shipped one; both write results/<name>/).  A single-quoted name line
    is renamed too, its comment kept."""
    from cosim.loop import scenario_docs

    monkeypatch.chdir(tmp_path)
    assert main(["new", "scenario", "mine", "--from", "square_cs"]) == 0
    capsys.readouterr()
    for argv, says in ((["x", "--from", "nope"], "not a shipped scenario (expected one of "
                                                 "ramp20_cs, ramp20_me_cs,"),
                       (["x", "--from", "../square_cs"], "not a shipped scenario"),
                       (["x", "--from", "square_cs", "--reference", "sine"],
                        "--reference and --from: give one"),
                       (["mine", "--from", "square_cs"], "exists; not overwritten")):
        assert main(["new", "scenario", *argv]) == 2
        err = capsys.readouterr().err
        assert says in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine.toml"]
    assert main(["new", "scenario", "square_cs", "--from", "sine2_cs"]) == 0
    assert ("note: square_cs is also a shipped scenario's name: `cosim run square_cs` runs the "
            "shipped one (run yours as square_cs.toml)") in capsys.readouterr().err
    assert main(["new", "scenario", "other"]) == 0
    assert "note:" not in capsys.readouterr().err
    renamed = scenario_docs._TOP_NAME_LINE.sub(lambda m: 'name = "x"' + m["rest"],
                                               "name = 'old'  # kept\n")
    assert renamed == 'name = "x"  # kept\n'
