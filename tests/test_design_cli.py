"""`cosim design`: the shipped summary is what the command writes; bad input exits 2."""

import json
import math

import pytest

from cosim.cli import main
from cosim.paths import MODELS_DIR, PLANTS_FILE

DESIGN_JSON = MODELS_DIR / "design.json"
DESIGN_TOML = MODELS_DIR / "design.toml"


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("design") / "design.json"
    assert main(["design", "--json", str(out)]) == 0
    return out


def test_shipped_design_json_is_exactly_what_the_command_writes(regenerated):
    assert regenerated.read_bytes() == DESIGN_JSON.read_bytes()


def test_summary_keys_and_values(regenerated):
    doc = json.loads(regenerated.read_text())
    assert list(doc) == [
        "nominal_index", "nugap_max", "margins", "pi", "precompensators", "pi_published", "pi_margin",
        "pi_fit",
    ]
    assert doc["nominal_index"] == 4 and len(doc["nugap_max"]) == 10
    assert doc["nugap_max"].index(min(doc["nugap_max"])) == 3
    for c in "fms":
        m = doc["margins"][c]
        assert 0 < m["b"] < m["b_shaped"] <= m["eps_max"] < 1
        assert set(doc["precompensators"][c]) == {"2", "5", "8"}
        assert all(p["a"] == 10000 for p in doc["precompensators"][c].values())
        assert 0 < doc["pi_margin"][c] < 1
        assert doc["pi"][c]["kp"] > 0 and doc["pi"][c]["ki"] > 0
        assert 0 < doc["pi_fit"][c]["reduced"] <= doc["pi_fit"][c]["published"]
    assert doc["pi_published"]["f"] == {"kp": 0.0715, "ki": 24.2909}
    # the guard threshold exceeds every identified plant's gap to G0
    assert min(doc["pi_margin"].values()) > max(doc["nugap_max"])


def test_tables_are_printed(capsys):
    assert main(["design"]) == 0
    out = capsys.readouterr().out
    assert "Selected nominal: G4" in out
    for fragment in ("eps_max", "b(G0,K)", "kp published", "fit published", "Hankel s.v.",
                     "8 Hz", "24.2909"):
        assert fragment in out


def _run_bad(args, tmp_path, capsys):
    out = tmp_path / "never.json"
    code = main(["design", "--json", str(out), *args])
    err = capsys.readouterr().err
    assert code == 2 and not out.exists() and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    return err


PLANT_BAD = {
    "missing": ('den = [1.0, 519.3, 4.4e4]', "missing key 'num'"),
    "non-numeric": ('num = [148.0, "x"]\nden = [1.0, 519.3, 4.4e4]', "expected a number"),
    "unstable": ('num = [148.0, 3.2e5]\nden = [1.0, -519.3, 4.4e4]', "unstable model"),
    "improper": ('num = [1.0, 148.0, 3.2e5]\nden = [1.0, 519.3, 4.4e4]', "improper model"),
    "rhp_zero": ('num = [148.0, -3.2e5]\nden = [1.0, 519.3, 4.4e4]', "expected b1 > 0 and b0 > 0"),
    "no_zero": ('num = [0.0, 3.2e5]\nden = [1.0, 519.3, 4.4e4]', "expected b1 > 0 and b0 > 0"),
}


@pytest.mark.parametrize("case", sorted(PLANT_BAD))
def test_bad_plant_file_exits_2_naming_file_and_entry(case, tmp_path, capsys):
    entry, fragment = PLANT_BAD[case]
    text = PLANTS_FILE.read_text().replace(
        'name = "G3"\nnum = [148.5, 3.2e5]\nden = [1.0, 521.2, 4.5e4]', f'name = "G3"\n{entry}'
    )
    path = tmp_path / "plants.toml"
    path.write_text(text)
    err = _run_bad(["--plants", str(path)], tmp_path, capsys)
    assert str(path) in err and "#3" in err and "G3" in err and fragment in err


def test_zero_weight_gain_exits_2(tmp_path, capsys):
    path = tmp_path / "design.toml"
    path.write_text(DESIGN_TOML.read_text().replace("gain = 15.0", "gain = 0.0"))
    err = _run_bad(["--design-inputs", str(path)], tmp_path, capsys)
    assert str(path) in err and "weights.m.gain = 0" in err and "> 0" in err


def test_weight_zero_cancelling_a_plant_pole_exits_2(tmp_path, capsys):
    # nominal with poles at -40 pi (the fast weight's zero) and -300 rad/s
    zero = 40 * math.pi
    text = PLANTS_FILE.read_text().replace(
        "den = [1.0, 521.3, 4.5e4]", f"den = [1.0, {zero + 300.0!r}, {zero * 300.0!r}]", 1
    )
    path = tmp_path / "plants.toml"
    path.write_text(text)
    err = _run_bad(["--plants", str(path)], tmp_path, capsys)
    assert str(path) in err and "[nominal]" in err and "[weights.f]" in err
    assert "cancels the plant pole" in err


def test_plant_zero_at_origin_is_refused_at_load(tmp_path, capsys):
    """A zero at the origin (no DC gain; it would cancel the weights' integrator) is refused
    with the plant file, before any design."""
    text = PLANTS_FILE.read_text().replace("num = [148.9, 3.2e5]\nden = [1.0, 521.3", "num = [148.9, 0.0]\nden = [1.0, 521.3", 1)
    path = tmp_path / "plants.toml"
    path.write_text(text)
    err = _run_bad(["--plants", str(path)], tmp_path, capsys)
    assert "[nominal]" in err and "expected b1 > 0 and b0 > 0" in err


def test_bad_options_exit_2(tmp_path, capsys):
    _run_bad(["--gamma-factor", "1.0"], tmp_path, capsys)
    # above 1, yet too close for gamma to clear gamma_min: one message, no traceback
    assert "--gamma-factor 1.0000000001" in _run_bad(["--gamma-factor", "1.0000000001"],
                                                     tmp_path, capsys)
    for index in ("11", "0"):
        assert (f"--estimate {index}: plant index {index} is out of range: expected 1..10"
                in _run_bad(["--estimate", index], tmp_path, capsys))
    missing = tmp_path / "nope" / "d.json"
    assert main(["design", "--json", str(missing)]) == 2
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.parametrize(
    "old, new, fragment",
    [
        ("sample_time_s = 1e-3", "", "missing key 'sample_time_s'"),
        ("zero_over_pi = 40.0", 'zero_over_pi = "x"', "weights.f.zero_over_pi = 'x': expected a number"),
        ("[published_pi.s]", "[published_pi.q]", "unknown key(s) ['q']"),
        ("ki = 2.9655", "ki = 2.9655\nkd = 1.0", "unknown key(s) ['kd']"),
        ("[2.0, 5.0, 8.0]", "[2.0, -5.0]", "precompensator.design_frequencies_hz[1] = -5: expected > 0"),
        ("pole_rad_s = 10000.0", "", "missing key 'precompensator.pole_rad_s'"),
        ("sample_time_s = 1e-3", "sample_time_s = 0.1",
         "= 5 Hz is not below the Nyquist frequency 5 Hz"),
    ],
)
def test_bad_design_inputs_name_file_and_key(old, new, fragment, tmp_path):
    from cosim.design.inputs import load_design_inputs
    from cosim.errors import UserError

    text = DESIGN_TOML.read_text()
    assert old in text
    path = tmp_path / "design.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(UserError) as info:
        load_design_inputs(path)
    assert str(path) in str(info.value) and fragment in str(info.value)


def test_shipped_design_inputs():
    from cosim.design.inputs import load_design_inputs

    inputs = load_design_inputs()
    assert inputs.sample_time_s == 1e-3
    assert inputs.weights["f"].zero_rad_s == pytest.approx(40 * math.pi)
    assert inputs.weights["s"].pole_rad_s == pytest.approx(50 * math.pi)
    assert inputs.published_pi["m"].kp == 0.0407
    assert inputs.design_frequencies_hz == (2.0, 5.0, 8.0)


def test_json_never_replaces_a_users_file(tmp_path, capsys, monkeypatch):
    """Refused before the design is computed; the toolchain's own file is replaced."""
    import cosim.design.summary

    def no_design(*args, **kwargs):
        raise AssertionError("the design started before the user's file was refused")

    mine = tmp_path / "design.json"
    mine.write_text("my notes")
    with monkeypatch.context() as patch:
        patch.setattr(cosim.design.summary, "compute_design_summary", no_design)
        assert main(["design", "--json", str(mine)]) == 2
    err = capsys.readouterr().err
    assert f"{mine}: exists and is not listed in its folder's cosim-manifest.json" in err
    assert "--json" in err and mine.read_text() == "my notes"
    own = tmp_path / "own.json"
    assert main(["design", "--json", str(own)]) == 0
    assert main(["design", "--json", str(own)]) == 0
    assert own.read_bytes() == DESIGN_JSON.read_bytes()


def test_update_shipped_rewrites_the_shipped_design_json_and_nothing_else(tmp_path,
                                                                         monkeypatch, capsys):
    """``cosim design --update-shipped`` is the one way to rewrite models/design.json (an
    ``--json`` naming it is refused); beside ``--json`` it is refused, as ``--out`` beside it
    is for the estimator commands."""
    import shutil

    import cosim.paths

    models = tmp_path / "models"
    shutil.copytree(MODELS_DIR, models)
    (models / "design.json").write_text("{}")
    monkeypatch.setattr(cosim.paths, "MODELS_DIR", models)
    assert main(["design", "--update-shipped"]) == 0
    assert (models / "design.json").read_bytes() == DESIGN_JSON.read_bytes()
    capsys.readouterr()
    assert main(["design", "--update-shipped", "--json", str(tmp_path / "d.json")]) == 2
    assert capsys.readouterr().err == ("cosim: error: --json and --update-shipped exclude each "
                                       "other\n")
    assert main(["export", "onnx", "--update-shipped", "--out", str(models)]) == 2
    assert capsys.readouterr().err == ("cosim: error: --out and --update-shipped exclude each "
                                       "other\n")
    assert not (tmp_path / "d.json").exists()
