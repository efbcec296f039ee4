"""The plant file loader: the shipped data, and every kind of bad entry it must refuse."""

import math

import numpy as np
import pytest

from cosim.errors import UserError
from cosim.plant.data import PlantModel, load_plant_set

GOOD_HEADER = """
[nominal]
name = "G0"
num = [148.9, 3.2e5]
den = [1.0, 521.3, 4.5e4]
"""


def test_shipped_plants_match_the_study_table():
    plants = load_plant_set()
    assert len(plants.identified) == 10
    g4 = plants.by_index(4)
    assert (g4.b1, g4.b0, g4.a1, g4.a0) == (148.9, 3.2e5, 519.3, 4.5e4)
    assert plants.identified[0].a0 == 4.4e4
    assert plants.nominal.a1 == 521.3


def test_poles_zero_gain_round_trip_and_roots():
    g = load_plant_set().nominal
    p1, p2, z, k = g.poles_zero_gain()
    assert p1 <= p2 < 0
    np.testing.assert_allclose(sorted(np.roots(g.den).real), [p1, p2], rtol=1e-12)
    assert z == pytest.approx(-3.2e5 / 148.9) and k == 148.9
    back = PlantModel.from_poles_zero_gain(p1, p2, z, k)
    for a, b in zip((back.b1, back.b0, back.a1, back.a0), (g.b1, g.b0, g.a1, g.a0)):
        assert math.isclose(a, b, rel_tol=1e-12)


@pytest.mark.parametrize(
    "entry, fragment",
    [
        ('num = [148.0]\nden = [1.0, 519.3, 4.4e4]', "num has 1 entries: expected 2"),
        ('den = [1.0, 519.3, 4.4e4]', "missing key 'num'"),
        ('num = [148.0, "x"]\nden = [1.0, 519.3, 4.4e4]', "num[1] = 'x': expected a number"),
        ('num = [1.0, 148.0, 3.2e5]\nden = [1.0, 519.3, 4.4e4]', "improper model"),
        ('num = [148.0, 3.2e5]\nden = [1.0, -519.3, 4.4e4]', "unstable model"),
        ('num = [148.0, 3.2e5]\nden = [2.0, 519.3, 4.4e4]', "must be monic"),
        ('num = [148.0, 3.2e5]\nden = [1.0, 519.3, 4.4e4]\ngain = 3', "unknown key"),
    ],
)
def test_bad_plant_entries_name_file_entry_and_problem(tmp_path, entry, fragment):
    path = tmp_path / "plants.toml"
    path.write_text(GOOD_HEADER + '\n[[identified]]\nname = "G1"\n' + entry + "\n")
    with pytest.raises(UserError) as info:
        load_plant_set(path)
    message = str(info.value)
    assert str(path) in message and "#1" in message and "G1" in message
    assert fragment in message


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(UserError, match="cannot read plant file"):
        load_plant_set(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[nominal\n")
    with pytest.raises(UserError, match="not valid TOML"):
        load_plant_set(bad)
    bad.write_text(GOOD_HEADER)
    with pytest.raises(UserError, match=r"missing \[\[identified\]\]"):
        load_plant_set(bad)


_ENTRY = 'num = [148.0, 3.2e5]\nden = [1.0, 519.3, 4.4e4]\n'


@pytest.mark.parametrize("extra", ['[[identifed]]\nname = "G2"\n' + _ENTRY,
                                   '[nominall]\n' + _ENTRY, 'sample_time_s = 1e-3\n'])
def test_a_key_or_table_outside_nominal_and_identified_is_refused(tmp_path, extra):
    """A misspelt [[identified]] table was ignored: its plant was left out of the set (of the
    design, of a scenario's plants_file redraw) without a word."""
    path = tmp_path / "plants.toml"
    path.write_text(extra + GOOD_HEADER + "[[identified]]\n" + _ENTRY)
    with pytest.raises(UserError) as info:
        load_plant_set(path)
    unknown = extra.split("\n")[0].strip("[]").split(" ")[0]
    assert str(info.value) == (f"{path}: unknown key(s) [{unknown!r}]; allowed: identified, "
                               "nominal")


@pytest.mark.parametrize("identified, said", [
    ("[identified]\n" + _ENTRY, "[identified] is a single table; expected [[identified]] tables "
                                 "(double brackets), one a plant"),
    ("identified = 5\n", "identified = 5: expected [[identified]] tables (double brackets), one "
                          "a plant with keys name, num, den"),
])
def test_identified_plants_not_written_as_an_array_of_tables_are_named_so(tmp_path, identified,
                                                                         said):
    """[identified] with one bracket was refused as 'missing [[identified]] plant tables',
    of a file that has them, only mistyped."""
    path = tmp_path / "plants.toml"
    path.write_text(identified + GOOD_HEADER if identified.startswith("identified =")
                    else GOOD_HEADER + identified)
    with pytest.raises(UserError) as info:
        load_plant_set(path)
    assert str(info.value) == f"{path}: {said}"


def test_two_plants_with_one_name_are_refused_naming_both_entries(tmp_path):
    path = tmp_path / "plants.toml"
    path.write_text(GOOD_HEADER + "".join(f'\n[[identified]]\nname = "{n}"\n{_ENTRY}'
                                          for n in ("A1", "A2", "A1")))
    with pytest.raises(UserError) as info:
        load_plant_set(path)
    message = str(info.value)
    assert str(path) in message
    assert "[[identified]] #1 and [[identified]] #3 are both named 'A1'" in message
    # the nominal's name counts too
    path.write_text(GOOD_HEADER + f'\n[[identified]]\nname = "G0"\n{_ENTRY}')
    with pytest.raises(UserError, match=r"\[nominal\] and \[\[identified\]\] #1 are both named "
                                        "'G0'"):
        load_plant_set(path)


def test_a_plant_without_a_name_is_g_and_its_index(tmp_path):
    """A short default (G0 for the nominal, G<k> for the k-th identified plant, as the shipped
    file names them) keeps the design's table headers readable; it collides like any name."""
    path = tmp_path / "plants.toml"
    header = GOOD_HEADER.replace('name = "G0"\n', "")
    path.write_text(header + f"\n[[identified]]\n{_ENTRY}\n[[identified]]\nname = \"A2\"\n{_ENTRY}"
                    f"\n[[identified]]\n{_ENTRY}")
    plants = load_plant_set(path)
    assert plants.nominal.name == "G0"
    assert [g.name for g in plants.identified] == ["G1", "A2", "G3"]
    path.write_text(header + f'\n[[identified]]\nname = "G2"\n{_ENTRY}\n[[identified]]\n{_ENTRY}')
    with pytest.raises(UserError, match=r"#1 and \[\[identified\]\] #2 are both named 'G2'"):
        load_plant_set(path)
    path.write_text(GOOD_HEADER + f'\n[[identified]]\nname = " "\n{_ENTRY}')
    with pytest.raises(UserError, match=r"#1: name = ' ': expected a non-empty name"):
        load_plant_set(path)


def test_the_plant_set_records_the_files_sha256(tmp_path):
    import hashlib

    path = tmp_path / "plants.toml"
    path.write_text(GOOD_HEADER + f'\n[[identified]]\nname = "A1"\n{_ENTRY}')
    assert load_plant_set(path).source_sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
