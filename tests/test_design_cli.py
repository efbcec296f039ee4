"""`cosim design`: the shipped summary is what the command writes; bad input exits 2."""

import hashlib
import json
import math

import pytest

from cosim.cli import main
from cosim.paths import MODELS_DIR, PLANTS_FILE
from plant_texts import NOMINAL_N0, OWN_PLANTS, time_scaled_plants

DESIGN_JSON = MODELS_DIR / "design.json"
DESIGN_TOML = MODELS_DIR / "design.toml"


#: The largest relative difference between two machines' design.json numbers: the design's
#: Riccati solutions, H-infinity norms and step responses run on the machine's BLAS and LAPACK,
#: whose kernels differ from CPU to CPU in the last bits, and the near-optimal gamma (1.001
#: gamma_min) carries those bits into the sixth digit (measured: the published PIs' fit on K,
#: 0.0202378 on one machine and 0.0202365 on another, 6.4e-5 apart; every other number within
#: 3e-5).  On one machine the command writes the same bytes every time (the tests below).
MACHINE_RTOL = 2e-4


def assert_same_design(written: bytes, shipped: bytes, path: str = "design.json") -> None:
    """The same summary as the shipped one: the same keys and texts, and each number within
    :data:`MACHINE_RTOL` of the shipped one's (exactly equal bytes on the machine that wrote
    it)."""
    if written == shipped:
        return
    _same_value(json.loads(written), json.loads(shipped), path)


def _same_value(value, expected, where: str) -> None:
    if isinstance(expected, dict):
        assert isinstance(value, dict) and list(value) == list(expected), where
        for key in expected:
            _same_value(value[key], expected[key], f"{where}.{key}")
    elif isinstance(expected, list):
        assert isinstance(value, list) and len(value) == len(expected), where
        for i, (item, expected_item) in enumerate(zip(value, expected)):
            _same_value(item, expected_item, f"{where}[{i}]")
    elif isinstance(expected, (int, float)) and not isinstance(expected, bool):
        assert isinstance(value, (int, float)) and not isinstance(value, bool), where
        assert math.isclose(value, expected, rel_tol=MACHINE_RTOL, abs_tol=1e-12), (
            f"{where}: {value!r}, shipped {expected!r}")
    else:
        assert value == expected, f"{where}: {value!r}, shipped {expected!r}"


@pytest.fixture(scope="module")
def regenerated(tmp_path_factory):
    out = tmp_path_factory.mktemp("design") / "design.json"
    assert main(["design", "--json", str(out)]) == 0
    return out


def test_shipped_design_json_is_exactly_what_the_command_writes(regenerated, tmp_path):
    assert_same_design(regenerated.read_bytes(), DESIGN_JSON.read_bytes())
    again = tmp_path / "again.json"
    assert main(["design", "--json", str(again)]) == 0
    assert again.read_bytes() == regenerated.read_bytes()  # on one machine, the same bytes


def test_the_design_comparison_tells_another_design():
    """Negative control of the comparison above: a gain off by 1e-3 relative, a key more or a
    text changed is another design."""
    shipped = DESIGN_JSON.read_bytes()
    doc = json.loads(shipped)
    doc["pi"]["f"]["kp"] *= 1.001
    with pytest.raises(AssertionError, match=r"design\.json\.pi\.f\.kp"):
        assert_same_design(json.dumps(doc).encode(), shipped)
    doc = json.loads(shipped)
    doc["pi"]["f"]["kp"] *= 1 + MACHINE_RTOL / 4
    assert_same_design(json.dumps(doc).encode(), shipped)
    doc["extra"] = 1
    with pytest.raises(AssertionError):
        assert_same_design(json.dumps(doc).encode(), shipped)
    doc = json.loads(shipped)
    doc["plants"]["nominal"] = "G1"
    with pytest.raises(AssertionError, match="nominal"):
        assert_same_design(json.dumps(doc).encode(), shipped)


def test_summary_keys_and_values(regenerated):
    doc = json.loads(regenerated.read_text())
    assert list(doc) == [
        "nominal_index", "nugap_max", "margins", "pi", "precompensators", "pi_published", "pi_margin",
        "pi_fit", "plants", "robust_stability", "robust_stability_pi",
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
    assert doc["plants"] == {
        "file": "plants.toml", "sha256": hashlib.sha256(PLANTS_FILE.read_bytes()).hexdigest(),
        "nominal": "G0", "identified": [f"G{i}" for i in range(1, 11)]}
    robust = doc["robust_stability"]
    assert robust["stable"] and robust["unstable"] == [] and robust["outside_guarantee"] == []
    assert robust["sample_time_s"] == 1e-3 and robust["coupling"] == "direct"
    assert list(robust["by_plant"]) == ["G0", *doc["plants"]["identified"]]
    for name, entry in robust["by_plant"].items():
        assert entry["nominal"] == (name == "G0")
        for c in "fms":
            loop = entry[c]
            assert loop["covered"] and loop["stable"]
            assert loop["max_real_pole_rad_s"] < 0 and loop["max_pole_radius_sampled"] < 1
            # Vinnicombe: arcsin b(G, C) >= arcsin b(G0, C) - arcsin nu-gap(G0, G)
            assert math.asin(loop["b"]) >= (math.asin(doc["pi_margin"][c])
                                             - math.asin(entry["nugap_to_nominal"]) - 1e-9)
    assert robust["by_plant"]["G0"]["f"]["b"] == doc["pi_margin"]["f"]


def test_tables_are_printed(capsys):
    assert main(["design"]) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "Selected nominal: G4" in out
    for fragment in ("eps_max", "b(G0,K)", "kp published", "fit published", "Hankel s.v.",
                     "8 Hz", "24.2909"):
        assert fragment in out
    assert "edge of its search range" not in out + captured.err  # the shipped PIs are inside


#: A stage of b0 = 1e9 um/(V s^2), 2,400 times the shipped plants' b0, its poles ten times as
#: fast (its static gain 24 times): its K's best PIs need ki beyond the search's 200 V/(um s).
STIFF_PLANTS = """[nominal]
name = "N0"
num = [1e3, 1e9]
den = [1.0, 3e3, 4.5e6]

[[identified]]
name = "A1"
num = [1.01e3, 1.01e9]
den = [1.0, 3e3, 4.5e6]

[[identified]]
name = "A2"
num = [0.99e3, 0.99e9]
den = [1.0, 3.05e3, 4.5e6]
"""


def test_a_reduced_gain_on_the_edge_of_its_search_range_is_warned_of(tmp_path, capsys):
    """On a stage far from the shipped plants' gain the search ends on its box's edge (ki = 200
    on all three PIs): the tables note it and stderr warns, before the reduced PIs' refusal."""
    code, out, err, doc, _ = _design_of(tmp_path, capsys, STIFF_PLANTS)
    assert code == 1 and "Traceback" not in err
    lines = err.strip().splitlines()
    for i, character in enumerate("fms"):
        assert lines[i] == (f"cosim: warning: the reduced PI {character} has ki = 200 on the upper "
                            "edge of its search range [0, 200] (V/(um s)): the best fit to K may "
                            "lie beyond it (the range suits stages of about the shipped plants' "
                            "gain)")
        assert f"note: the reduced PI {character} has ki = 200 on the upper edge" in out
    assert "do not stabilise N0" in lines[3]
    assert [doc["pi"][c]["ki"] for c in "fms"] == [200, 200, 200]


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
    assert_same_design(own.read_bytes(), DESIGN_JSON.read_bytes())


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
    assert_same_design((models / "design.json").read_bytes(), DESIGN_JSON.read_bytes())
    capsys.readouterr()
    assert main(["design", "--update-shipped", "--json", str(tmp_path / "d.json")]) == 2
    assert capsys.readouterr().err == ("cosim: error: --json and --update-shipped exclude each "
                                       "other\n")
    assert main(["export", "onnx", "--update-shipped", "--out", str(models)]) == 2
    assert capsys.readouterr().err == ("cosim: error: --out and --update-shipped exclude each "
                                       "other\n")
    assert not (tmp_path / "d.json").exists()


#: The engineer's report: a nominal N0 of their own and a plant A1 far from it, on which the
#: published f and m PIs are unstable (continuous poles at Re +7.17 and +0.34 rad/s).
FAR_PLANTS = "\n" + NOMINAL_N0 + """[[identified]]
name = "A1"
num = [19.0, 4.15e4]
den = [1.0, 5.0, 4.5e4]
"""

#: A1 0.176 from N0 in nu-gap, beyond every b(N0, C) (0.135 / 0.135 / 0.125), yet stabilised.
MILD_PLANTS = FAR_PLANTS.replace("num = [19.0, 4.15e4]\nden = [1.0, 5.0, 4.5e4]",
                                 "num = [193.6, 4.16e5]\nden = [1.0, 300.0, 4.5e4]")


def _design_of(tmp_path, capsys, plants_text, name="mine.toml"):
    plants = tmp_path / name
    plants.write_text(plants_text)
    out = tmp_path / "design.json"
    code = main(["design", "--plants", str(plants), "--json", str(out)])
    captured = capsys.readouterr()
    return code, captured.out, captured.err, json.loads(out.read_text()), plants


def test_a_bank_unstable_on_a_users_plant_exits_1_and_says_where(tmp_path, capsys):
    code, out, err, doc, plants = _design_of(tmp_path, capsys, FAR_PLANTS)
    assert code == 1 and "Traceback" not in err
    lines = err.strip().splitlines()
    assert lines[0].startswith("cosim: warning: A1 is outside the nu-gap guarantee of f, m, s: "
                               "nu-gap to N0 0.749583 >= b(N0, C) 0.134826 / 0.134686 / 0.125255")
    # the reduced PIs (pi), the bank a scenario's design_file runs: f and m unstable too
    assert lines[1] == ("cosim: warning: the reduced PI(s) f, m (pi) do not stabilise A1: a "
                        "scenario's control.design_file of this design is refused")
    assert lines[2].startswith("cosim: error: the published bank is unstable on A1: PI f "
                               "(continuous max Re +7.1652 rad/s, sampled max |z| 1.008129), "
                               "PI m (continuous max Re +0.3444 rad/s")
    assert len(lines) == 3
    reduced = doc["robust_stability_pi"]
    assert reduced["stable"] is False
    assert reduced["unstable"] == [{"plant": "A1", "controllers": ["f", "m"]}]
    assert reduced["by_plant"]["A1"]["f"]["max_real_pole_rad_s"] == pytest.approx(8.1218,
                                                                                  abs=1e-4)
    assert reduced["by_plant"]["A1"]["s"]["stable"]
    row = next(line for line in out.splitlines() if line.split()[:2] == ["A1", "f"])
    assert row.split() == ["A1", "f", "0.749583", "0.134826", "NO", "0.000000", "+7.1652",
                           "1.008129", "NO", "(both)"]
    robust = doc["robust_stability"]
    assert robust["stable"] is False
    assert robust["unstable"] == [{"plant": "A1", "controllers": ["f", "m"]}]
    assert robust["outside_guarantee"] == [{"plant": "A1", "controllers": ["f", "m", "s"]}]
    assert robust["by_plant"]["A1"]["f"]["max_real_pole_rad_s"] == pytest.approx(7.1652, abs=1e-4)
    assert robust["by_plant"]["A1"]["s"]["stable"] and robust["by_plant"]["N0"]["m"]["stable"]
    assert doc["plants"] == {"file": "mine.toml",
                             "sha256": hashlib.sha256(plants.read_bytes()).hexdigest(),
                             "nominal": "N0", "identified": ["A1"]}
    assert str(tmp_path) not in json.dumps(doc)  # the file's name, never its folder


def test_a_plant_outside_the_guarantee_is_a_warning_not_a_failure(tmp_path, capsys):
    code, out, err, doc, _ = _design_of(tmp_path, capsys, MILD_PLANTS)
    assert code == 0
    assert err.startswith("cosim: warning: A1 is outside the nu-gap guarantee of f, m, s: "
                          "nu-gap to N0 0.176258 >= b(N0, C) 0.134826 / 0.134686 / 0.125255")
    assert len(err.strip().splitlines()) == 1
    assert "\nwarning: A1 is outside the nu-gap guarantee" in out
    assert doc["robust_stability"]["stable"] is True
    assert doc["robust_stability"]["outside_guarantee"] == [{"plant": "A1",
                                                             "controllers": ["f", "m", "s"]}]


def test_the_shipped_plants_are_all_inside_the_guarantee_and_stable(capsys):
    assert main(["design"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    assert ("Every plant is within the nu-gap guarantee of each PI, and every PI stabilises "
            "every plant (continuous and sampled).") in captured.out
    section = captured.out.split("Robust stability of the published PIs on each plant")[1]
    rows = [line.split() for line in section.splitlines()[4:37]]
    assert [row[-1] for row in rows] == ["yes"] * 33 and all("holds" in row for row in rows)
    assert [row[0] for row in rows[::3]] == [f"G{i}" for i in range(11)]
    reduced = section.split("The same for the reduced PIs")[1]
    rows = [line.split() for line in reduced.splitlines()[4:37]]
    assert [row[-1] for row in rows] == ["yes"] * 33
    assert "Every reduced PI stabilises every plant (continuous and sampled)." in reduced
    from cosim.paths import MODELS_DIR

    shipped = json.loads((MODELS_DIR / "design.json").read_text())
    assert shipped["robust_stability_pi"]["stable"] is True


def test_a_users_nominal_is_named_as_itself_not_as_the_published_g0(tmp_path, capsys):
    _, out, _, _, _ = _design_of(tmp_path, capsys, MILD_PLANTS)
    assert "designs use the nominal N0 of mine.toml ([nominal])." in out
    assert "published N0" not in out
    for header in ("b = b(N0, K)", "b(N0,K)", "b(N0,C published)", "C_est = C N0/G_est",
                   "for the published PIs on N0", "step response on N0 minus K's"):
        assert header in out
    assert "G0" not in out


def test_update_shipped_never_writes_a_bank_unstable_on_its_plants(tmp_path, monkeypatch,
                                                                    capsys):
    import shutil

    import cosim.paths

    models = tmp_path / "models"
    shutil.copytree(MODELS_DIR, models)
    monkeypatch.setattr(cosim.paths, "MODELS_DIR", models)
    plants = tmp_path / "far.toml"
    plants.write_text(FAR_PLANTS)
    assert main(["design", "--update-shipped", "--plants", str(plants)]) == 1
    assert "not rewritten: the bank is unstable" in capsys.readouterr().err
    assert_same_design((models / "design.json").read_bytes(), DESIGN_JSON.read_bytes())


def test_docs_quote_the_shipped_robust_stability_figures():
    """docs/design.md's figures of the shipped plants are design.json's, rounded as shown."""
    doc = json.loads(DESIGN_JSON.read_text())
    by_plant = doc["robust_stability"]["by_plant"]
    text = " ".join((MODELS_DIR.parent / "docs" / "design.md").read_text().split())
    worst_re = [max(e[c]["max_real_pole_rad_s"] for e in by_plant.values()) for c in "fms"]
    worst_z = [max(e[c]["max_pole_radius_sampled"] for e in by_plant.values()) for c in "fms"]
    gap = max(e["nugap_to_nominal"] for e in by_plant.values())
    assert f"largest gap {gap:.6f}, G2" in text
    assert ("b(G2, C) = " + " / ".join(f"{by_plant['G2'][c]['b']:.6f}" for c in "fms")) in text
    assert ("continuous max Re " + " / ".join(f"{v:.2f}" for v in worst_re).replace("-", "−")
            + " rad/s at worst") in text
    assert ("sampled max |z| " + " / ".join(f"{v:.6f}" for v in worst_z)) in text


#: Plants of one's own with time slowed 2 pi-fold (the coefficients of a rad/s-for-Hz slip):
#: the published f does not stabilise their nominal, the reduced PIs stabilise every one.
SLOW_NOMINAL_PLANTS = time_scaled_plants(OWN_PLANTS, 1.0 / (2.0 * math.pi))


def test_a_published_pi_unstable_on_the_nominal_is_said_so_not_as_a_sentinel(tmp_path, capsys):
    """A published PI that does not stabilise the nominal has no step fit (its cost is a
    sentinel, printed as "100000000.00 %") and b(N0, C) = 0 (printed as "nu-gap 0.000000 >=
    b(N0, C) 0.000000"): the table says "unstable", the warning that the PI does not
    stabilise N0."""
    code, out, err, doc, _ = _design_of(tmp_path, capsys, SLOW_NOMINAL_PLANTS)
    assert code == 1
    row = next(line for line in out.splitlines() if line.startswith("f ")
               and "unstable" in line)
    assert "%" not in row.split("unstable")[0].split()[-1]
    assert "100000000" not in out
    assert "b(N0, C) 0 (the PI does not stabilise N0)" in err
    # exit 1 is the published bank's; the user's own bank, which a design_file runs, is fine
    assert doc["robust_stability_pi"]["stable"] is True
    assert err.rstrip().endswith("cosim: note: the exit status follows the published bank; the "
                                 "reduced PIs (pi), the bank a scenario's control.design_file "
                                 "of this design runs, stabilise every plant")
    assert doc["pi_fit"]["f"]["published"] >= 1e6  # the file keeps the cost as it was
