"""The sweep file, case expansion, hashing, the case store, the tables and the executors.

These tests need no simulation; ``test_sweep_run.py`` runs real sweeps.
"""

import csv
import io
import itertools
import json
import math
import zlib
from pathlib import Path

import numpy as np
import pytest

from cosim import sweep
from cosim.cli import main
from cosim.errors import UserError
from cosim.files import MANIFEST_NAME
from cosim.sweep.executors import LocalProcessExecutor, make_executor, parse_dask_option
from cosim.sweep.plan import shipped_models_digest

BASE_SCENARIO = """
duration_s = 0.5
[reference]
kind = "step"
final_um = 5.0
[plant]
switch_period_s = 0.0
"""


def write_sweep(folder: Path, body: str, base: str = BASE_SCENARIO) -> Path:
    (folder / "base.toml").write_text(base, encoding="utf-8")
    path = folder / "study.toml"
    path.write_text('base = "base.toml"\n' + body, encoding="utf-8")
    return path


# ---------------------------------------------------------------------------------- schema


def test_a_scenario_file_given_as_a_sweep_says_what_it_is(tmp_path, capsys):
    """`cosim sweep` on a scenario file (a user's `mine.toml` instead of the sweep over it)
    listed every table of the scenario as an unknown sweep key; it now says it is a scenario
    and which commands run it or sweep it, as `cosim run` does of a sweep file."""
    (tmp_path / "mine.toml").write_text(BASE_SCENARIO, encoding="utf-8")
    assert main(["sweep", str(tmp_path / "mine.toml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert (f"{tmp_path / 'mine.toml'}: a scenario file (it has [reference]), not a sweep (run "
            f"it with: cosim run {tmp_path / 'mine.toml'}; a sweep over it: cosim new sweep "
            f"NAME --base {tmp_path / 'mine.toml'})") in err
    assert "unknown key" not in err and not (tmp_path / "out").exists()


def test_nested_and_quoted_dotted_keys_mean_the_same(tmp_path):
    quoted = sweep.load_sweep(write_sweep(tmp_path, '[grid]\n"control.slots" = [1, 2]\n'))
    nested = sweep.load_sweep(write_sweep(tmp_path, "[grid]\ncontrol.slots = [1, 2]\n"))
    assert quoted.grid == nested.grid == {"control.slots": [1, 2]}


def test_a_grid_of_tables_beside_a_set_key_it_leaves_alone_is_taken(tmp_path):
    """A table of values is merged into its section, so it clashes only with the keys it
    holds: [set] plant.b1_scale stays in every case."""
    spec = sweep.load_sweep(write_sweep(tmp_path, '[set]\n"plant.b1_scale" = 1.1\n[grid]\n'
                                                  "plant = [{noise_std_um = 0.001}]\n"))
    from cosim.sweep.plan import resolve_cases

    (case,) = resolve_cases(spec)
    plant = case.scenario_doc["plant"]
    assert plant["b1_scale"] == 1.1 and plant["noise_std_um"] == 0.001


def test_random_table_keeps_distributions_as_leaves(tmp_path):
    spec = sweep.load_sweep(write_sweep(tmp_path, """
seed = 3
count = 4
[random]
plant.noise_std_um = {uniform = [0.0, 0.005]}
"plant.switch_seed" = {integers = [0, 9]}
"""))
    assert [(d.key, d.distribution, d.parameters) for d in spec.random] == [
        ("plant.noise_std_um", "uniform", (0.0, 0.005)),
        ("plant.switch_seed", "integers", (0, 9)),
    ]
    assert spec.varied_keys == ("plant.noise_std_um", "plant.switch_seed")


def test_seed_and_count_written_under_a_table_are_pointed_at(tmp_path):
    path = write_sweep(tmp_path, '[set]\n"duration_s" = 1\nseed = 1\ncount = 2\n[random]\n'
                                 '"plant.noise_std_um" = {uniform = [0, 0.001]}\n')
    with pytest.raises(UserError) as info:
        sweep.load_sweep(path)
    assert str(info.value) == (
        f"{path}: [random] needs 'seed' (an integer >= 0) and 'count' (the number of draws, "
        ">= 1); found 'count' in [set], 'seed' in [set]: if meant for the sweep, write them "
        "before the first [table] (TOML puts a key under the table above it)")


def test_a_draw_of_the_scenarios_own_seed_is_not_taken_for_a_misplaced_sweep_seed(tmp_path):
    """``seed`` is also a scenario key: ``[random] seed = {integers = ...}`` draws it."""
    path = write_sweep(tmp_path, 'seed = 1\ncount = 2\n[random]\nseed = {integers = [0, 9]}\n')
    spec = sweep.load_sweep(path)
    assert [draw.key for draw in spec.random] == ["seed"]


def test_two_bases_of_one_file_name_are_refused_naming_them(tmp_path):
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "x.toml").write_text(BASE_SCENARIO, encoding="utf-8")
    path = tmp_path / "study.toml"
    path.write_text('base = ["a/x.toml", "b/x.toml"]\n', encoding="utf-8")
    with pytest.raises(UserError) as info:
        sweep.load_sweep(path)
    assert str(info.value) == (f"{path}: 'base' lists 2 scenario files named 'x' (a/x.toml, "
                               "b/x.toml): a case is named after its base's file, so give each "
                               "base a file name of its own")


@pytest.mark.parametrize(
    "body, fragment",
    [
        ("colour = 3\n", "unknown key(s) ['colour']"),
        # a key one level too deep: "[plant] unknown key(s) ['b1_scale']" (a key it allows)
        ("seed = 1\ncount = 2\n[random]\n\"plant.b1_scale.x\" = {relative_uniform = [0, 1]}\n",
         "[random] 'plant.b1_scale.x': expected 'key' or 'section.key'"),
        ("[grid]\n\"plant.b1_scale.x\" = [1, 2]\n", "[grid] 'plant.b1_scale.x': expected 'key'"),
        ("[set]\nplant.b1_scale.x = 1\n", "[set] 'plant.b1_scale.x': expected 'key'"),
        ("[configurations.a]\n\"plant..x\" = 1\n",
         "[configurations.a] 'plant..x': expected 'key' or 'section.key'"),
        ('plant = "spice"\n', "plant = 'spice': expected one of"),
        ("[grid]\n\"control.slots\" = []\n", "[grid] 'control.slots' must be a non-empty list"),
        ("[grid]\n\"control.slots\" = 2\n", "[grid] 'control.slots' must be a non-empty list"),
        ('[random]\n"plant.noise_std_um" = {uniform = [0, 1]}\n', "needs 'seed'"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {gauss = [0, 1]}\n", "must be one distribution"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {uniform = [2, 1]}\n", "low <= high"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {normal = [0, -1]}\n", "std >= 0"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {integers = [0.5, 3]}\n", "integers low <= high"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {relative_uniform = [-1.5, 0.2]}\n", "low > -1"),
        # beyond what the generator draws: numpy's ValueError and OverflowError, tracebacks
        ("seed = 1\ncount = 2\n[random]\n\"seed\" = {integers = [0, 99999999999999999999]}\n",
         "'seed' integers needs [low, high] within -9223372036854775808..9223372036854775807"),
        ("seed = 1\ncount = 2\n[random]\n\"seed\" = {integers = [-9223372036854775809, 0]}\n",
         "within -9223372036854775808..9223372036854775807"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {uniform = [-1e308, 1e308]}\n",
         "'a.b' uniform needs [low, high] whose span high - low is a finite number"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {uniform = [0, " + "9" * 400 + "]}\n",
         "'a.b' uniform needs two finite numbers"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {uniform = [0, 0x" + "F" * 5000 + "]}\n",
         "'a.b' uniform needs two finite numbers, got [0, an integer beyond the largest float"),
        ("seed = 1\ncount = 2\n[random]\n\"a.b\" = {uniform = 0x" + "F" * 5000 + "}\n",
         "'a.b' uniform needs a list, got an integer beyond the largest float"),
        ("seed = 1\ncount = 0\n[random]\n\"a.b\" = {uniform = [0, 1]}\n", "count = 0: expected an integer >= 1"),
        ("count = 3\n", "no [random] table"),
        ("seed = 1\ncount = 2\n[grid]\n\"a.b\" = [1]\n[random]\n\"a.b\" = {uniform = [0, 1]}\n",
         "both in [grid] and [random]"),
        ("[set]\n\"control.slots\" = 2\n[grid]\n\"control.slots\" = [1, 3]\n",
         "key(s) ['control.slots'] are both in [set] and varied"),
        ("seed = 1\ncount = 2\n[set]\n\"plant.noise_std_um\" = 0.001\n[random]\n"
         "\"plant.noise_std_um\" = {uniform = [0, 1]}\n", "both in [set] and varied"),
        # a table of values set its keys as well: the [set] value, the configuration's or
        # the other grid key was dropped in every case without a word
        ("[set]\n\"plant.noise_std_um\" = 0.5\n[grid]\nplant = [{noise_std_um = 0.001}]\n",
         "key(s) ['plant.noise_std_um'] are both in [set] and varied"),
        ("[grid]\nplant = [{noise_std_um = 0.001}]\n\"plant.noise_std_um\" = [0.0, 0.002]\n",
         "[grid] sets key(s) ['plant.noise_std_um'] twice (a key and a table that holds it)"),
        ("seed = 1\ncount = 2\n[random]\nplant = {choice = [{noise_std_um = 0.001}]}\n"
         "\"plant.noise_std_um\" = {uniform = [0, 1]}\n",
         "[random] sets key(s) ['plant.noise_std_um'] twice"),
        ("seed = 1\ncount = 2\n[grid]\nplant = [{noise_std_um = 0.001}]\n[random]\n"
         "\"plant.noise_std_um\" = {uniform = [0, 1]}\n",
         "key(s) ['plant.noise_std_um'] are both in [grid] and [random]"),
        ("[grid]\nplant = [{noise_std_um = 0.001}]\n[configurations.A]\n"
         "\"plant.noise_std_um\" = 0.1\n",
         "key(s) ['plant.noise_std_um'] are both in [configurations] and varied"),
        ("[configurations]\nfast = 3\n", "[configurations] 'fast' must be a table"),
        ("[random]\n\"plant.noise_std_um\" = {uniform = [0, 1]}\nseed = 1\ncount = 2\n",
         "[random] holds 'seed', 'count', which are top-level keys of the sweep file: TOML puts "
         "a key under the table above it, so write seed and count before the first [table]"),
        ("[grid]\n\"duration_s\" = [1, 2]\n[configurations.A]\n\"duration_s\" = 3\n",
         "key(s) ['duration_s'] are both in [configurations] and varied"),
        ("seed = 1\ncount = 2\n[random]\n\"plant.noise_std_um\" = {uniform = [0, 1]}\n"
         "[configurations.A]\n\"plant.noise_std_um\" = 0.001\n", "both in [configurations] and "
         "varied"),
    ],
)
def test_bad_sweep_files_are_refused_naming_file_and_key(tmp_path, body, fragment):
    path = write_sweep(tmp_path, body)
    with pytest.raises(UserError) as info:
        sweep.load_sweep(path)
    assert str(path) in str(info.value) and fragment in str(info.value)


def test_a_base_path_holding_a_nul_character_is_refused_naming_it(tmp_path):
    """"\\u0000" in a TOML string is no file name: 'base' ended in a ValueError traceback."""
    path = tmp_path / "study.toml"
    path.write_text('base = "a\\u0000b.toml"\n', encoding="utf-8")
    with pytest.raises(UserError) as info:
        sweep.load_sweep(path)
    assert str(info.value) == (f"{path}: 'base' = 'a\\x00b.toml': not a file name this system "
                               "can open")


@pytest.mark.parametrize("base", [".", "sub"])
def test_a_base_that_is_a_folder_is_named_a_folder(tmp_path, base):
    """It said 'no such scenario file' of a path that exists."""
    (tmp_path / "sub").mkdir()
    path = tmp_path / "study.toml"
    path.write_text(f'base = "{base}"\n', encoding="utf-8")
    with pytest.raises(UserError) as info:
        sweep.load_sweep(path)
    assert str(info.value) == (f"{path}: 'base' = {base!r}: is a folder; expected a scenario "
                               "TOML file (relative to the sweep file's folder)")


@pytest.mark.parametrize("entry, parameters", [
    ("{normal = [5, 1]}", (5.0, 1.0)),
    ("{normal = [0, 0]}", (0.0, 0.0)),  # std 0 is >= 0
    ("{relative_normal = [0, 0.1]}", (0.0, 0.1)),
    ("{uniform = [1, 1]}", (1.0, 1.0)),  # low <= high
    ("{integers = [3, 3]}", (3, 3)),
    ("{relative_uniform = [-0.99, 0.2]}", (-0.99, 0.2)),  # low > -1
    ('{choice = ["a"]}', ("a",)),
])
def test_draws_at_the_edge_of_each_refusal_are_accepted(tmp_path, entry, parameters):
    """The positive side of the refusals above: each check refuses only what it says (a check
    that refused every normal draw, or a uniform of equal bounds, passed those tests)."""
    path = write_sweep(tmp_path, f'seed = 1\ncount = 2\n[random]\n"a.b" = {entry}\n')
    (draw,) = sweep.load_sweep(path).random
    assert draw.key == "a.b" and draw.parameters == parameters
    assert [type(p) for p in draw.parameters] == [type(p) for p in parameters]


def test_a_relative_uniform_from_minus_one_is_refused(tmp_path):
    path = write_sweep(tmp_path, 'seed = 1\ncount = 2\n[random]\n'
                                 '"a.b" = {relative_uniform = [-1, 0.2]}\n')
    with pytest.raises(UserError, match=r"relative_uniform low = -1 would make the value change "
                                        r"sign or vanish \(expected low > -1\)"):
        sweep.load_sweep(path)


@pytest.mark.slow
def test_a_base_with_its_own_plant_fmu_in_a_sweep_of_the_default_plant_kind_says_so(tmp_path,
                                                                                     capsys):
    """The sweep's ``plant`` (default "lti") sets every case's plant.kind: a base naming
    plant.fmu_path is refused with what to write (it was refused as if the base itself were
    wrong), and runs with ``plant = "fmu"``."""
    import shutil

    from cosim.fmu.build import ensure_plant_fmu

    shutil.copy(ensure_plant_fmu(), tmp_path / "stage.fmu")
    base = BASE_SCENARIO.replace("[plant]\n", '[plant]\nkind = "fmu"\nfmu_path = "stage.fmu"\n')
    path = write_sweep(tmp_path, "")
    (tmp_path / "base.toml").write_text(base, encoding="utf-8")
    spec = sweep.load_sweep(path)
    with pytest.raises(UserError, match=r"plant = 'lti' \(the sweep's plant kind: its file's "
                       r"`plant`, default 'lti', or --plant\) .* names plant.fmu_path = "
                       r"'stage.fmu' \(expected plant = \"fmu\", in the sweep file or by "):
        sweep.resolve_cases(spec)
    path.write_text('base = "base.toml"\nplant = "fmu"\n', encoding="utf-8")
    (case,) = sweep.resolve_cases(sweep.load_sweep(path))
    assert case.scenario_doc["plant"]["fmu_path"] == "stage.fmu"


def test_a_combination_refused_by_one_table_and_mended_by_a_later_one_is_a_valid_case(tmp_path):
    """[set] sample_time_s = 5e-4 on an estimating base (its estimator is built for 1 ms) with
    configurations that turn the estimation off: valid cases, though [set] alone is refused
    (applied table by table, the sweep was refused at [set]); a configuration that leaves the
    estimation on is refused, naming [set]."""
    from cosim.paths import SCENARIOS_DIR

    base = (SCENARIOS_DIR / "square_me_cs.toml").read_text()
    body = ('[set]\n"sample_time_s" = 5e-4\n'
            '[configurations."off"]\n"estimation.enabled" = false\n'
            '[configurations."off, seeded"]\n"estimation.enabled" = false\n"seed" = 3\n')
    cases = sweep.resolve_cases(sweep.load_sweep(write_sweep(tmp_path, body, base=base)))
    assert [c.configuration for c in cases] == ["off", "off, seeded"]
    assert all(c.scenario_doc["sample_time_s"] == 5e-4 and
               c.scenario_doc["estimation"]["enabled"] is False for c in cases)
    refused = body + '[configurations."on"]\n"seed" = 4\n'
    with pytest.raises(UserError, match=r"\[set\]: .*sample_time_s = 0.0005 s, but "
                                        r"estimation.estimator = 'kalman' was built for"):
        sweep.resolve_cases(sweep.load_sweep(write_sweep(tmp_path, refused, base=base)))


def test_missing_base_scenario_is_named(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text('base = "nowhere.toml"\n', encoding="utf-8")
    with pytest.raises(UserError, match="'base' = 'nowhere.toml': no such scenario file"):
        sweep.load_sweep(path)


def test_bad_sweep_file_exits_2_with_one_message_and_writes_nothing(tmp_path, capsys):
    path = write_sweep(tmp_path, "[grid]\n\"control.slots\" = [1, 2]\n\"control.colour\" = [1]\n")
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cosim: error:") and "Traceback" not in err
    assert str(path) in err and "[grid]" in err and "colour" in err
    assert not out.exists()


def test_invalid_toml_exits_2(tmp_path, capsys):
    path = tmp_path / "broken.toml"
    path.write_text("base = \n", encoding="utf-8")
    assert main(["sweep", str(path), "--no-progress"]) == 2
    assert "not valid TOML" in capsys.readouterr().err


# ------------------------------------------------------------------------------- expansion


def test_draws_are_seeded_per_key_and_follow_their_distribution(tmp_path):
    # the ranges are not symmetric about 0 and the integers do not start at 0: a relative
    # factor 1 - draw, a normal's mean and std swapped or an integer draw that drops its lower
    # end would give the same figures on [-0.2, 0.2] and [0, 2]
    draws = (
        sweep.RandomDraw("x.u", "uniform", (2.0, 3.0)),
        sweep.RandomDraw("x.i", "integers", (3, 5)),
        sweep.RandomDraw("x.r", "relative_uniform", (-0.1, 0.3)),
        sweep.RandomDraw("x.c", "choice", ("a", "b")),
        sweep.RandomDraw("x.n", "normal", (10.0, 2.0)),
        sweep.RandomDraw("x.rn", "relative_normal", (0.05, 0.1)),
    )
    values = sweep.draw_values(draws, seed=11, count=400)
    assert len(values) == 400
    # Independent computation of one key's stream.
    rng = np.random.default_rng([11, zlib.crc32(b"x.u")])
    np.testing.assert_array_equal([v["x.u"] for v in values], rng.uniform(2.0, 3.0, size=400))
    assert {v["x.i"] for v in values} == {3, 4, 5}  # both ends included
    factors = np.array([v["x.r"] for v in values])  # 1 + a draw in [-0.1, 0.3]
    assert factors.min() >= 0.9 and factors.max() <= 1.3 and abs(factors.mean() - 1.1) < 0.02
    assert factors.min() < 0.92 and factors.max() > 1.28
    assert {v["x.c"] for v in values} == {"a", "b"}
    normal = np.array([v["x.n"] for v in values])  # mean 10, std 2: within 4 sigma of each
    assert abs(normal.mean() - 10.0) < 4 * 2.0 / math.sqrt(400)
    assert abs(normal.std() / 2.0 - 1.0) < 4 / math.sqrt(2 * 400)
    factors = np.array([v["x.rn"] for v in values])  # 1 + a draw of mean 0.05, std 0.1
    assert abs(factors.mean() - 1.05) < 4 * 0.1 / math.sqrt(400)
    assert abs(factors.std() / 0.1 - 1.0) < 4 / math.sqrt(2 * 400)
    # Adding a key leaves the other keys' draws unchanged.
    fewer = sweep.draw_values(draws[:1], seed=11, count=400)
    assert [v["x.u"] for v in fewer] == [v["x.u"] for v in values]


def test_plan_order_is_base_configuration_grid_draw(tmp_path):
    spec = sweep.load_sweep(write_sweep(tmp_path, """
seed = 5
count = 2
[grid]
"control.slots" = [1, 3]
"control.horizon_samples" = [10, 20, 30]
[random]
"plant.noise_std_um" = {uniform = [0.0, 0.005]}
[configurations.fast]
"control.mode" = "fixed"
[configurations.switching]
"control.mode" = "switching"
"""))
    plans = sweep.plan_cases(spec)
    assert len(plans) == 2 * 2 * 3 * 2
    assert [p.index for p in plans] == list(range(24))
    expected = itertools.product(["fast", "switching"], [1, 3], [10, 20, 30], [0, 1])
    for plan, (conf, slots, horizon, j) in zip(plans, expected):
        assert (plan.configuration, plan.grid_values, plan.draw_index) == (
            conf, {"control.slots": slots, "control.horizon_samples": horizon}, j)
    # Common random numbers: draw j is the same in every configuration and grid point.
    by_draw = {}
    for plan in plans:
        by_draw.setdefault(plan.draw_index, set()).add(plan.draw_values["plant.noise_std_um"])
    assert all(len(v) == 1 for v in by_draw.values())


def test_resolved_cases_apply_overrides_and_hash_the_canonical_scenario(tmp_path):
    from cosim.loop.scenario import load_scenario, scenario_to_dict, with_overrides

    spec = sweep.load_sweep(write_sweep(tmp_path, """
seed = 5
count = 3
[set]
duration_s = 0.25
[grid]
"control.slots" = [1, 3]
[random]
"plant.noise_std_um" = {uniform = [0.0, 0.005]}
"plant.hysteresis_alpha" = {uniform = [0.1, 0.2]}
"""))
    cases = sweep.resolve_cases(spec)
    assert len(cases) == 6 and len({c.case_hash for c in cases}) == 6
    base = load_scenario(tmp_path / "base.toml")
    for case in cases:
        expected = with_overrides(base, {"plant.kind": "lti", "duration_s": 0.25,
                                         **case.parameters})
        assert case.scenario_doc == scenario_to_dict(expected)
        # the key covers the scenario and the shipped files a run reads
        assert case.case_hash == sweep.scenario_hash(
            scenario_to_dict(expected), {"models/": shipped_models_digest()})
        assert case.scenario_doc["plant"]["kind"] == "lti"


def test_relative_draws_scale_the_base_value(tmp_path):
    spec = sweep.load_sweep(write_sweep(tmp_path, """
seed = 2
count = 5
[set]
"plant.hysteresis_alpha" = 0.25
[random]
"plant.hysteresis_alpha" = {relative_uniform = [-0.2, 0.1]}
"""))
    # the factors from the key's own stream (not from draw_values, the code under test)
    rng = np.random.default_rng([2, zlib.crc32(b"plant.hysteresis_alpha")])
    factors = 1.0 + rng.uniform(-0.2, 0.1, size=5)
    cases = sweep.resolve_cases(spec)
    assert len(cases) == 5
    for case, factor in zip(cases, factors):
        assert case.scenario_doc["plant"]["hysteresis_alpha"] == pytest.approx(0.25 * factor)
        assert case.parameters["plant.hysteresis_alpha"] == pytest.approx(0.25 * factor)


@pytest.mark.parametrize("key, said", [
    ("plant.b1_scal", "[plant] unknown key(s) ['b1_scal'] (allowed: a0_scale, a1_scale, "),
    ("plnt.b1_scale", "unknown key(s) ['plnt'] (allowed: "),
    ("duration", "unknown key(s) ['duration'] (allowed: "),
    ("plant.v_min_volt", "the base scenario sets no value for it (its default is none) to "
                         "vary relatively; give one in [set]"),
], ids=["misspelt key", "misspelt section", "misspelt top-level key", "default none"])
def test_a_relative_draw_of_a_key_the_base_has_no_value_for_says_why(tmp_path, key, said):
    """A misspelt key drawn relatively is refused as an unknown key, with what is allowed, as
    a [set], [grid] or absolute [random] key is: it said only that "the base scenario has no
    such value to vary relatively", as for a real key whose default is none."""
    spec = sweep.load_sweep(write_sweep(tmp_path, f"""
seed = 2
count = 2
[random]
"{key}" = {{relative_uniform = [-0.2, 0.1]}}
"""))
    with pytest.raises(UserError) as info:
        sweep.resolve_cases(spec)
    assert str(info.value).startswith(f"{spec.source}: [random] '{key}': {said}")


@pytest.mark.parametrize("value, shown", [
    ("0x" + "F" * 5000, "an integer beyond the largest float (about 1.8e308)"),
    ("inf", "inf"),
    ('"0.25"', "'0.25'"),
], ids=["5000-digit integer", "inf", "string"])
def test_a_relative_draw_of_a_set_value_that_is_no_finite_number_is_refused_naming_it(
        tmp_path, value, shown):
    """A [set] value the scenario refuses stays pending, and a relative draw of that key
    scales it: one that is no finite number is named in the draw's message.  An infinite one
    was scaled into the case and refused there instead, and the repr of a 5000-digit integer
    raised ValueError (a traceback, not a message)."""
    spec = sweep.load_sweep(write_sweep(tmp_path, f"""
seed = 2
count = 2
[set]
"plant.hysteresis_alpha" = {value}
[random]
"plant.hysteresis_alpha" = {{relative_uniform = [-0.2, 0.1]}}
"""))
    with pytest.raises(UserError) as info:
        sweep.resolve_cases(spec)
    assert str(info.value) == (f"{spec.source}: [random] 'plant.hysteresis_alpha': relative "
                               f"draws need a number in the base scenario, found {shown}")


def test_an_override_the_scenario_refuses_names_the_sweep_table(tmp_path):
    spec = sweep.load_sweep(write_sweep(tmp_path, '[grid]\n"control.slots" = [2, 9]\n'))
    with pytest.raises(UserError) as info:
        sweep.resolve_cases(spec)
    message = str(info.value)
    assert str(spec.source) in message and "[grid]" in message and "control.slots" in message


def test_plant_choice_defaults_to_lti_and_fmu_on_request(tmp_path):
    lti = sweep.resolve_cases(sweep.load_sweep(write_sweep(tmp_path, "")))
    fmu = sweep.resolve_cases(sweep.load_sweep(write_sweep(tmp_path, 'plant = "fmu"\n')))
    assert lti[0].scenario_doc["plant"]["kind"] == "lti"
    assert fmu[0].scenario_doc["plant"]["kind"] == "fmu"
    assert lti[0].case_hash != fmu[0].case_hash


def test_scenario_hash_ignores_key_order_and_sees_every_value():
    doc = {"a": 1, "b": {"c": 2.5, "d": "x"}}
    reordered = {"b": {"d": "x", "c": 2.5}, "a": 1}
    assert sweep.scenario_hash(doc) == sweep.scenario_hash(reordered)
    assert sweep.scenario_hash(doc) != sweep.scenario_hash({"a": 1, "b": {"c": 2.5000001, "d": "x"}})
    assert len(sweep.scenario_hash(doc)) == 16


# ------------------------------------------------------------------------- store and tables


def _record(case_hash, status, metrics, error=""):
    task = {"case_hash": case_hash, "scenario": {"k": case_hash}}
    return sweep.make_record(task, status, error, metrics, 0.0, 0.0)


def test_store_round_trip_and_unreadable_records_count_as_missing(tmp_path):
    store = sweep.CaseStore(tmp_path)
    record = _record("abc", sweep.STATUS_OK, {"rmse_um": 0.5})
    store.save(record)
    assert store.load("abc") == record
    assert [p.name for p in store.folder.iterdir()] == ["abc.json"]  # no temporary left over
    store.path("bad").write_text("{half", encoding="utf-8")
    assert store.load("bad") is None and store.load("absent") is None


def _cases(spec_like_rows):
    return [sweep.Case(i, h, "base", conf, params, {}) for i, (h, conf, params) in
            enumerate(spec_like_rows)]


def test_cases_table_is_ordered_by_index_with_status_and_metrics():
    cases = _cases([("h0", "A", {"p": 1.0}), ("h1", "A", {"p": 2.0}), ("h2", "B", {"p": 3.0})])
    records = {
        "h2": _record("h2", sweep.STATUS_ERROR, {}, "ValueError: bad\nthing"),
        "h0": _record("h0", sweep.STATUS_OK, {"rmse_um": 0.25, "max_abs_error_um": 1.5,
                                               "phase_lag_deg": None, "extra": 3}),
    }
    rows = list(csv.DictReader(io.StringIO(sweep.cases_table(cases, records, ["p"]))))
    assert [r["case_index"] for r in rows] == ["0", "1", "2"]
    assert list(rows[0])[:7] == ["case_index", "case_hash", "scenario", "configuration", "p",
                                 "status", "error"]
    assert list(rows[0])[7:] == [*sweep.PREFERRED_METRICS, "extra"]
    assert rows[0]["rmse_um"] == "0.25" and rows[0]["phase_lag_deg"] == ""
    assert rows[1]["status"] == "missing"
    assert rows[2]["status"] == "error" and rows[2]["error"] == "ValueError: bad thing"


def test_summary_statistics_against_hand_computed_values(tmp_path):
    spec = sweep.load_sweep(write_sweep(tmp_path, ""))
    rmse = [1.0, 2.0, 3.0, 4.0, 10.0]
    # a case without a record in each configuration, so that the totals add over both
    rows = [(f"h{i}", "A", {}) for i in range(5)] + [("h5", "A", {}), ("h6", "B", {}),
                                                      ("h7", "A", {})]
    cases = _cases(rows)
    records = {f"h{i}": _record(f"h{i}", sweep.STATUS_OK, {"rmse_um": v, "overshoot_pct": None})
               for i, v in enumerate(rmse)}
    records["h5"] = _record("h5", sweep.STATUS_DIVERGED, {"rmse_um": 1e9}, "diverged")
    summary = sweep.summarise(spec, cases, records)
    group = summary["configurations"]["A"]
    assert (group["n_cases"], group["n_ok"], group["n_failed"], group["n_missing"]) == (7, 5, 1, 1)
    stats = group["metrics"]["rmse_um"]
    # p50 of [1, 2, 3, 4, 10] is 3; p95 by linear interpolation: 4 + 0.8 * (10 - 4) = 8.8.
    assert stats == {"n": 5, "mean": 4.0, "p50": 3.0, "p95": pytest.approx(8.8), "worst": 10.0}
    assert group["metrics"]["overshoot_pct"]["n"] == 0
    assert summary["configurations"]["B"]["n_missing"] == 1
    assert (summary["n_ok"], summary["n_failed"], summary["n_missing"]) == (5, 1, 2)
    table = sweep.summary_markdown(summary)
    assert "| A | rmse_um | 5 | 4 | 3 | 8.8 | 10 |" in table


def test_the_printed_table_keeps_a_configuration_whose_cases_all_failed(tmp_path):
    """A configuration with no `ok` case (every run diverged) had no row at all in the table
    the sweep prints: it read as a sweep of the other configurations only."""
    spec = sweep.load_sweep(write_sweep(tmp_path, ""))
    cases = _cases([("h0", "loose", {}), ("h1", "tight", {}), ("h2", "tight", {})])
    records = {"h0": _record("h0", sweep.STATUS_OK, {"rmse_um": 0.5}),
               "h1": _record("h1", sweep.STATUS_DIVERGED, {"rmse_um": 0.7}, "diverged")}
    table = sweep.summary_markdown(sweep.summarise(spec, cases, records))
    assert "| loose | rmse_um | 1 | 0.5 | 0.5 | 0.5 | 0.5 |" in table
    assert "| tight | no case ok (1 failed, 1 missing) | 0 | – | – | – | – |" in table
    # ok cases without a value of the printed metrics are said so, not "no case ok"
    records["h2"] = _record("h2", sweep.STATUS_OK, {"rmse_um": None})
    table = sweep.summary_markdown(sweep.summarise(spec, cases, records))
    assert ("| tight | 1 ok without a value of these metrics (1 failed, 0 missing) | 0 | – |"
            in table)


def test_the_printed_table_keeps_a_grid_cell_whose_cases_all_failed(tmp_path):
    """A grid point where every case diverged (a horizon too short) had no row in the
    per-cell table the sweep prints, though its configuration kept one: the table read as a
    sweep of the other grid points only. It gets one row saying so, with its counts, as a
    configuration does."""
    spec = sweep.load_sweep(write_sweep(tmp_path, '[grid]\n"control.slots" = [1, 2]\n'))
    cases = [sweep.Case(i, f"h{i}", "base", "base", {"control.slots": 1 + i // 2}, {})
             for i in range(4)]
    records = {"h0": _record("h0", sweep.STATUS_OK, {"rmse_um": 0.5}),
               "h1": _record("h1", sweep.STATUS_OK, {"rmse_um": 0.7}),
               "h2": _record("h2", sweep.STATUS_DIVERGED, {"rmse_um": 0.9}, "diverged")}
    summary = sweep.summarise(spec, cases, records)
    table = sweep.summary_markdown(summary)
    assert "| base at control.slots=1 | rmse_um | 2 | 0.6 |" in table
    assert ("| base at control.slots=2 | no case ok (1 failed, 1 missing) | 0 | – | – | – | – |"
            in table)
    cell = summary["grid_cells"]["base at control.slots=2"]
    assert (cell["n_cases"], cell["n_ok"], cell["n_failed"], cell["n_missing"]) == (2, 0, 1, 1)


def test_write_results_writes_tables_and_plots(tmp_path):
    spec = sweep.load_sweep(write_sweep(tmp_path, '[grid]\n"control.slots" = [1, 2]\n'))
    cases = [sweep.Case(0, "h0", "base", "base", {"control.slots": 1}, {}),
             sweep.Case(1, "h1", "base", "base", {"control.slots": 2}, {})]
    records = {h: _record(h, sweep.STATUS_OK, {"rmse_um": r, "max_abs_error_um": 2 * r})
               for h, r in (("h0", 0.1), ("h1", 0.2))}
    summary = sweep.write_results(spec, cases, records, tmp_path / "out")
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    written = ["cases.csv", "distributions.png", "summary.json", "vs_control.slots.png"]
    assert names == sorted([*written, MANIFEST_NAME])
    assert sorted(json.loads((tmp_path / "out" / MANIFEST_NAME).read_text())["exports"]) == written
    assert written == sorted(sweep.summary.result_files(spec, cases))  # what the CLI checks first
    assert json.loads((tmp_path / "out" / "summary.json").read_text()) == summary
    assert (tmp_path / "out" / "distributions.png").read_bytes()[:4] == b"\x89PNG"


def test_the_cases_table_has_a_column_per_varied_key_and_each_case_in_its_row(tmp_path):
    """``cases.csv``: the varied keys in the spec's order, each case's own values in them (a
    bool as true/false, a table as compact JSON), rows by case index whatever the order of the
    cases given, a missing record marked missing with empty metric cells."""
    import csv
    import io

    spec = sweep.load_sweep(write_sweep(
        tmp_path, '[grid]\n"control.slots" = [1, 2]\n"estimation.enabled" = [true, false]\n'))
    assert spec.varied_keys == ("control.slots", "estimation.enabled")
    cases = [sweep.Case(2, "h2", "base", "cfg", {"control.slots": 2, "estimation.enabled": True},
                        {}),
             sweep.Case(0, "h0", "base", "base", {"control.slots": 1, "estimation.enabled": False},
                        {}),
             sweep.Case(1, "h1", "base", "base", {"control.slots": 7, "estimation.enabled": True},
                        {})]
    records = {"h0": _record("h0", sweep.STATUS_OK, {"rmse_um": 0.25}),
               "h2": _record("h2", sweep.STATUS_OK, {"rmse_um": 0.5})}
    rows = list(csv.reader(io.StringIO(sweep.summary.cases_table(cases, records,
                                                                 spec.varied_keys))))
    assert rows[0][:8] == ["case_index", "case_hash", "scenario", "configuration",
                           "control.slots", "estimation.enabled", "status", "error"]
    rmse = rows[0].index("rmse_um")
    assert [row[:8] + [row[rmse]] for row in rows[1:]] == [
        ["0", "h0", "base", "base", "1", "false", "ok", "", "0.25"],
        ["1", "h1", "base", "base", "7", "true", "missing", "", ""],
        ["2", "h2", "base", "cfg", "2", "true", "ok", "", "0.5"]]
    assert all(len(row) == len(rows[0]) for row in rows)
    assert all(cell == "" for cell in rows[2][8:])  # the missing case: no metric at all
    assert sweep.summary._cell({"k": 1.5, "a": [1, 2]}) == '{"a":[1,2],"k":1.5}'


def _panel_texts(monkeypatch, tmp_path, records):
    """The words on each panel of both sweep figures, for two cases with these records."""
    from cosim.sweep import plots

    figures = []
    monkeypatch.setattr(plots, "_png", lambda figure: figures.append(figure) or b"")
    spec = sweep.load_sweep(write_sweep(tmp_path, '[grid]\n"control.slots" = [1, 2]\n'))
    cases = [sweep.Case(0, "h0", "base", "base", {"control.slots": 1}, {}),
             sweep.Case(1, "h1", "base", "base", {"control.slots": 2}, {})]
    plots.plot_distributions(spec, cases, records)
    plots.plot_metrics_vs_parameter(spec, cases, records, "control.slots")
    assert len(figures) == 2
    return [[" ".join(t.get_text() for t in ax.texts) for ax in figure.axes]
            for figure in figures]


def test_a_metric_no_case_has_is_said_on_its_panel_not_left_as_empty_axes(tmp_path,
                                                                          monkeypatch):
    """A sweep of sines has no overshoot or settling time: those panels say so and why; the
    RMSE panel holds the data, with no such words."""
    records = {h: _record(h, sweep.STATUS_OK, {"rmse_um": r, "overshoot_pct": None,
                                               "settling_time_s": None})
               for h, r in (("h0", 0.1), ("h1", 0.2))}
    for rmse, overshoot, settling in _panel_texts(monkeypatch, tmp_path, records):
        assert rmse == ""
        overshoot, settling = (" ".join(text.split()) for text in (overshoot, settling))
        assert overshoot == ("overshoot (%): no case has a value (defined for step and "
                             "square references only)")
        assert settling.startswith("settling time (s): no case has a value (defined for "
                                   "step and square references, once the response settles")


def _drawn_figures(monkeypatch, spec, cases, records, key):
    """Both sweep figures of these cases, drawn, with their renderer."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from cosim.sweep import plots

    figures = []
    monkeypatch.setattr(plots, "_png", lambda figure: figures.append(figure) or b"")
    plots.plot_distributions(spec, cases, records)
    plots.plot_metrics_vs_parameter(spec, cases, records, key)
    drawn = []
    for figure in figures:
        canvas = FigureCanvasAgg(figure)
        canvas.draw()
        drawn.append((figure, canvas.get_renderer()))
    return drawn


@pytest.mark.parametrize("configurations", [("C.S.", "M.E. + C.S."), ("base",)],
                         ids=["two configurations", "one (the narrowest panels)"])
def test_a_panels_words_stay_inside_the_panel(tmp_path, monkeypatch, configurations):
    """The words on a panel with no value (a sweep of sines: no overshoot, no settling time)
    fit inside that panel: with matplotlib's wrap, which wraps at the figure's edge, "(defined
    for step and square references only)" ran across the neighbouring panels; and lines of 28
    characters still ran past the edges of a sweep of one configuration's box plots."""
    spec = sweep.load_sweep(write_sweep(tmp_path, '[grid]\n"control.slots" = [1, 2]\n'))
    cases = [sweep.Case(i, f"h{i}", "base", configurations[i % len(configurations)],
                        {"control.slots": 1 + i % 2}, {}) for i in range(4)]
    records = {c.case_hash: _record(c.case_hash, sweep.STATUS_OK,
                                    {"rmse_um": 0.5 + 0.01 * c.index, "overshoot_pct": None,
                                     "settling_time_s": None}) for c in cases}
    worded = 0
    for figure, renderer in _drawn_figures(monkeypatch, spec, cases, records, "control.slots"):
        for ax in figure.axes:
            box = ax.get_window_extent(renderer)
            for text in ax.texts:
                inner = text.get_window_extent(renderer)
                assert box.x0 <= inner.x0 and inner.x1 <= box.x1, text.get_text()
                worded += 1
    assert worded == 4  # overshoot and settling time, on both figures


def test_the_tick_labels_of_a_small_parameter_do_not_run_into_each_other(tmp_path,
                                                                         monkeypatch):
    """A sensor noise drawn from 0 .. 0.002 um: its ticks, written out as 0.00025, 0.00050,
    ..., overlapped into one unreadable line under each panel of `vs_plant.noise_std_um.png`;
    in powers of ten they are apart."""
    spec = sweep.load_sweep(write_sweep(
        tmp_path, 'seed = 1\ncount = 6\n[random]\n"plant.noise_std_um" = '
                  '{uniform = [0.0, 0.002]}\n'))
    noises = (0.00017, 0.00052, 0.00071, 0.00125, 0.00148, 0.00159)
    cases = [sweep.Case(i, f"h{i}", "base", "base", {"plant.noise_std_um": x}, {})
             for i, x in enumerate(noises)]
    records = {c.case_hash: _record(c.case_hash, sweep.STATUS_OK,
                                    {"rmse_um": 0.5 + c.index * 0.01, "overshoot_pct": 1.0,
                                     "settling_time_s": 0.05}) for c in cases}
    (_, _), (figure, renderer) = _drawn_figures(monkeypatch, spec, cases, records,
                                                "plant.noise_std_um")
    for ax in figure.axes:
        boxes = sorted((label.get_window_extent(renderer) for label in ax.get_xticklabels()
                        if label.get_text() and label.get_visible()), key=lambda b: b.x0)
        assert len(boxes) >= 3
        assert all(a.x1 < b.x0 for a, b in zip(boxes, boxes[1:])), ax.get_xlabel()


def test_the_box_plots_say_what_each_mark_is_and_how_many_cases_each_box_holds(tmp_path,
                                                                                monkeypatch):
    """The legend names the box, the median, the mean and the outliers, drawn in the styles the
    boxes use; each group's tick gives its count of cases with a value (the failed case and the
    one without the metric are not counted)."""
    import matplotlib.colors as mcolors

    from cosim.sweep import plots

    figures = []
    monkeypatch.setattr(plots, "_png", lambda figure: figures.append(figure) or b"")
    spec = sweep.load_sweep(write_sweep(tmp_path, '[grid]\n"control.slots" = [1, 2]\n'))
    cases = [sweep.Case(i, f"h{i}", "base", "base" if i < 3 else "cfg", {"control.slots": 1}, {})
             for i in range(5)]
    records = {"h0": _record("h0", sweep.STATUS_OK, {"rmse_um": 0.1}),
               "h1": _record("h1", sweep.STATUS_OK, {"rmse_um": 0.3}),
               "h2": _record("h2", sweep.STATUS_DIVERGED, {"rmse_um": 9.0}),
               "h3": _record("h3", sweep.STATUS_OK, {"rmse_um": 0.2}),
               "h4": _record("h4", sweep.STATUS_OK, {"rmse_um": None})}
    plots.plot_distributions(spec, cases, records)
    (figure,) = figures
    (legend,) = figure.legends
    assert [t.get_text() for t in legend.get_texts()] == [
        "quartiles (box)", "median", "mean", "beyond 1.5 IQR (whiskers: within)"]
    rmse_axes = figure.axes[0]
    assert [t.get_text() for t in rmse_axes.get_xticklabels()] == ["base (n = 2)", "cfg (n = 1)"]
    handles = {t.get_text(): h for t, h in zip(legend.get_texts(), legend.legend_handles)}
    means = [line for line in rmse_axes.lines if line.get_marker() == "^"]
    assert len(means) == 2 and means[0].get_ydata()[0] == pytest.approx(0.2)
    assert handles["mean"].get_marker() == "^" and mcolors.same_color(
        handles["mean"].get_markerfacecolor(), means[0].get_markerfacecolor())
    medians = [line for line in rmse_axes.lines
               if mcolors.same_color(line.get_color(), plots.MEDIAN_STYLE["color"])]
    assert len(medians) == 2 and mcolors.same_color(handles["median"].get_color(), "C1")


def test_a_sweep_whose_cases_all_failed_says_so_on_every_panel(tmp_path, monkeypatch):
    records = {"h0": _record("h0", sweep.STATUS_DIVERGED, {"rmse_um": 3.0}),
               "h1": _record("h1", sweep.STATUS_ERROR, {})}
    for panels in _panel_texts(monkeypatch, tmp_path, records):
        assert [p.split(":")[1] for p in panels] == ["\nno case ran to completion"] * 3


def test_box_plots_with_no_box_have_no_legend_of_the_marks(tmp_path, monkeypatch):
    """A sweep whose cases all failed draws no box: a legend naming the box, median, mean and
    outliers had nothing to name there."""
    from cosim.sweep import plots

    figures = []
    monkeypatch.setattr(plots, "_png", lambda figure: figures.append(figure) or b"")
    spec = sweep.load_sweep(write_sweep(tmp_path, '[grid]\n"control.slots" = [1, 2]\n'))
    cases = [sweep.Case(0, "h0", "base", "base", {"control.slots": 1}, {}),
             sweep.Case(1, "h1", "base", "base", {"control.slots": 2}, {})]
    failed = {"h0": _record("h0", sweep.STATUS_DIVERGED, {"rmse_um": 3.0}),
              "h1": _record("h1", sweep.STATUS_ERROR, {})}
    plots.plot_distributions(spec, cases, failed)
    plots.plot_distributions(spec, cases, {**failed, "h1": _record("h1", sweep.STATUS_OK,
                                                                   {"rmse_um": 0.5})})
    assert [len(figure.legends) for figure in figures] == [0, 1]


# ------------------------------------------------------------------------------- executors


def test_dask_option_parsing():
    assert parse_dask_option("local:2") == (None, 2)
    assert parse_dask_option("tcp://127.0.0.1:8786") == ("tcp://127.0.0.1:8786", None)
    assert parse_dask_option("tls://[::1]:8786") == ("tls://[::1]:8786", None)
    for bad in ("local:0", "local:x", "127.0.0.1:8786", "", "tcp://127.0.0.1",
                "tcp://127.0.0.1:99999", "tcp://127.0.0.1:0", "inproc://x", "tcp://a b:1"):
        with pytest.raises(UserError, match="--dask"):
            parse_dask_option(bad)
    with pytest.raises(UserError, match="exclude each other"):
        make_executor(workers=2, dask="local:2")
    with pytest.raises(UserError, match="--workers 0"):
        make_executor(workers=0)
    # a digit too many is refused before anything starts (it started a cluster that filled
    # the memory and could not be interrupted); the limit itself is accepted
    assert parse_dask_option("local:256") == (None, 256)
    for option, call in (("--dask local:257", lambda: parse_dask_option("local:257")),
                         ("--workers 100000", lambda: make_executor(workers=100000)),
                         ("--dask local:100000", lambda: make_executor(dask="local:100000"))):
        with pytest.raises(UserError, match=f"{option}: expected a number of worker processes "
                                            "from 1 to 256 on this machine"):
            call()


def test_each_way_to_local_workers_holds_to_the_limit_itself(monkeypatch):
    """The CLI's check before the sweep is read (check_executor_options) and the two executors
    built directly (both public) refuse past 256, not make_executor alone: a check left in one
    place only passed the test above.  (No cluster may start: 257 workers would.)"""
    import distributed

    from cosim.sweep import executors

    def no_cluster(*args, **kwargs):
        raise AssertionError("a LocalCluster was started")

    monkeypatch.setattr(distributed, "LocalCluster", no_cluster)
    executors.check_executor_options(workers=256)
    executors.check_executor_options(dask="local:256")
    for option, call in (
            ("--workers 257", lambda: executors.check_executor_options(workers=257)),
            ("--dask local:257", lambda: executors.check_executor_options(dask="local:257")),
            ("--workers 257", lambda: LocalProcessExecutor(257)),
            ("--workers 0", lambda: LocalProcessExecutor(0)),
            ("--dask local:257", lambda: executors.DaskExecutor(local_workers=257))):
        with pytest.raises(UserError, match=f"{option}: expected a number of worker processes "
                                            "from 1 to 256 on this machine"):
            call()


def test_the_default_worker_count_is_the_usable_cpus_up_to_the_limit(monkeypatch):
    """A machine of 384 CPUs runs a sweep of no worker option on 256 processes: the limit on
    what is asked for is no refusal of what is not."""
    from cosim.sweep import executors

    for usable, expected in ((384, 256), (3, 3), (0, 1)):
        monkeypatch.setattr(executors.os, "sched_getaffinity", lambda pid, n=usable: range(n),
                            raising=False)
        assert executors.default_worker_count() == expected
    executors.check_executor_options(workers=None, dask=None)


def test_local_executor_yields_every_outcome_and_keeps_exceptions():
    values = [4.0, -1.0, 9.0, 16.0]
    with LocalProcessExecutor(2) as executor:
        outcomes = dict(executor.run(math.sqrt, values))
    assert sorted(outcomes) == [0, 1, 2, 3]
    assert outcomes[0] == 2.0 and outcomes[2] == 3.0 and outcomes[3] == 4.0
    assert isinstance(outcomes[1], ValueError)


def test_dask_local_cluster_executor_yields_every_outcome_and_keeps_exceptions():
    with make_executor(dask="local:2") as executor:
        assert executor.n_workers == 2
        outcomes = dict(executor.run(math.sqrt, [4.0, -1.0, 9.0]))
    assert outcomes[0] == 2.0 and outcomes[2] == 3.0
    assert isinstance(outcomes[1], ValueError)


def test_a_local_dask_cluster_beside_a_running_one_takes_a_free_port_without_a_warning():
    """`--dask local:N` on a machine where a Dask cluster already runs (the one a sweep's
    `--dask tcp://...` uses): the local cluster's scheduler put its HTTP server on Dask's
    fixed port 8787, found it taken and printed Dask's UserWarning ("Port 8787 is already in
    use. Perhaps you already have a cluster running?", with a path into Dask's source) on the
    sweep's stderr; it takes a free loopback port instead."""
    import socket
    import warnings

    holder = socket.socket()
    try:
        holder.bind(("0.0.0.0", 8787))
        holder.listen()
    except OSError:  # taken already, by a running cluster or another process: the same case
        pass
    with holder, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        with make_executor(dask="local:1") as executor:
            assert dict(executor.run(math.sqrt, [4.0])) == {0: 2.0}
            server = executor._cluster.scheduler.http_server
            assert server.address == "127.0.0.1" and server.port != 8787
    assert [str(w.message) for w in caught if "already in use" in str(w.message)] == []


def test_a_dask_scheduler_lost_while_the_cases_run_is_one_message(caplog):
    """A remote scheduler that goes away mid-sweep: the client cancelled every pending case at
    once, each was recorded as a failed case ("worker failed: FutureCancelledError ...
    scheduler-connection-lost") and written into the tables, and Dask's client logged an ERROR
    with two chained tracebacks. It is one UserError naming the address, the finished cases
    kept, and no ERROR of Dask's."""
    import logging
    import socket
    import subprocess
    import sys
    import time

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
         "--port", str(port), "--no-dashboard"], stderr=subprocess.DEVNULL)
    worker = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
         "--no-nanny", "--no-dashboard"], stderr=subprocess.DEVNULL)
    outcomes = []
    try:
        with caplog.at_level(logging.ERROR, logger="distributed.client"):
            with pytest.raises(UserError) as info:
                with make_executor(dask=address, connect_timeout_s=30.0) as executor:
                    for position, outcome in executor.run(time.sleep, [0.2] * 20):
                        outcomes.append((position, outcome))
                        if scheduler.poll() is None:
                            log_level = logging.getLogger("distributed.client").level
                            scheduler.kill()
                            scheduler.wait()
            # the client's log, held while the lost client closed, is the process's again
            assert logging.getLogger("distributed.client").level == log_level
    finally:
        worker.kill()
        scheduler.kill()
        worker.wait()
        scheduler.wait()
    assert str(info.value) == (f"--dask {address}: lost the connection to the Dask scheduler "
                               "while the sweep ran; the cases that finished are kept: run "
                               "the same command again to run the rest")
    assert len(outcomes) == 1 and outcomes[0][1] is None  # the case that finished, no other
    assert [r for r in caplog.records if r.name.startswith("distributed.client")] == []


def test_what_counts_as_the_scheduler_lost_and_what_as_a_cases_failure():
    """A cancelled task or a closed connection met while fetching a result counts as the
    scheduler lost once the client no longer runs; with the client running, the same errors
    (a case's own OSError, a task cancelled by someone else) are the case's outcome."""
    from concurrent.futures import CancelledError
    from types import SimpleNamespace

    from distributed.comm.core import CommClosedError

    from cosim.sweep.executors import DaskExecutor

    executor = object.__new__(DaskExecutor)
    lost = CancelledError("key")
    lost.reason = "scheduler-connection-lost"
    for status, exc, expected in (
            ("running", lost, True), ("running", CancelledError("key"), False),
            ("running", CommClosedError("in <TCP>"), False), ("running", OSError("disk"), False),
            ("running", ValueError("case"), False), ("closed", CancelledError("key"), True),
            ("connecting", CommClosedError("in <TCP>"), True),
            ("closed", ValueError("case"), False)):
        executor._client = SimpleNamespace(status=status)
        assert executor._scheduler_lost(exc) is expected, (status, exc)


def test_unreachable_dask_scheduler_is_a_user_error():
    import socket

    # a loopback port held bound but not listening for the whole test: no other process can
    # take it meanwhile (closing it first would leave a window), and connecting is refused
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
        with pytest.raises(UserError, match="cannot reach a Dask scheduler"):
            make_executor(dask=f"tcp://127.0.0.1:{port}", connect_timeout_s=2.0)


@pytest.mark.parametrize("answer", [None, b"\xff" * 64], ids=["silent", "garbage"])
def test_a_server_that_is_not_a_dask_scheduler_is_a_user_error_in_bounded_time(answer):
    """A server there that accepts and says nothing (an HTTP server waiting for a request) held
    the sweep for minutes; one that answers garbage ended in a traceback (its bytes read as a
    frame's length: an allocation of exabytes)."""
    import socket
    import threading
    import time

    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        accepted = []

        def serve():
            try:
                while True:
                    connection, _ = server.accept()
                    accepted.append(connection)
                    if answer is not None:
                        connection.sendall(answer)
            except OSError:
                return

        threading.Thread(target=serve, daemon=True).start()
        started = time.monotonic()
        with pytest.raises(UserError, match=rf"--dask tcp://127.0.0.1:{port}: "):
            make_executor(dask=f"tcp://127.0.0.1:{port}", connect_timeout_s=1.0)
        assert time.monotonic() - started < 30.0
        for connection in accepted:
            connection.close()


@pytest.mark.parametrize("path", sorted((Path(__file__).parent.parent / "scenarios" / "sweeps")
                                        .glob("*.toml")), ids=lambda p: p.name)
def test_shipped_sweep_files_load_and_resolve_to_distinct_lti_cases(path):
    spec = sweep.load_sweep(path)
    cases = sweep.resolve_cases(spec)
    assert len(cases) == len(spec.bases) * max(1, len(spec.configurations)) * spec.count * \
        math.prod(len(v) for v in spec.grid.values())
    assert len({c.case_hash for c in cases}) == len(cases)
    assert all(c.scenario_doc["plant"]["kind"] == "lti" for c in cases)


def test_summary_has_a_row_per_grid_cell_and_no_plot_against_a_seed(tmp_path):
    body = ('seed = 1\ncount = 2\n[grid]\n"control.slots" = [1, 2]\n[random]\n'
            '"plant.switch_seed" = {integers = [0, 9]}\n')
    spec = sweep.load_sweep(write_sweep(tmp_path, body))
    cases = [sweep.Case(i, f"h{i}", "base", "base",
                        {"control.slots": 1 + i // 2, "plant.switch_seed": i}, {})
             for i in range(4)]
    records = {f"h{i}": _record(f"h{i}", sweep.STATUS_OK,
                                {"rmse_um": 0.1 * (i + 1), "overshoot_pct": 5.0 + i,
                                 "settling_time_s": 0.01})
               for i in range(4)}
    summary = sweep.write_results(spec, cases, records, tmp_path / "out")
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert "vs_control.slots.png" in names and not any("seed" in n for n in names)
    cells = summary["grid_cells"]
    assert len(cells) == 2 and all(c["n_ok"] == 2 for c in cells.values())
    (first,) = [c for label, c in cells.items() if label.endswith("control.slots=1")]
    assert first["metrics"]["rmse_um"]["mean"] == pytest.approx(0.15)
    table = sweep.summary_markdown(summary)
    assert "Per grid cell" in table and "| base at control.slots=2 | overshoot_pct | 2 | 7.5" in table


def test_the_sweep_file_example_of_the_package_docs_is_a_valid_sweep(tmp_path):
    """docs/sweeps.md sends the reader to this docstring for the schema: it must load."""
    import shutil
    import textwrap

    from cosim.paths import SCENARIOS_DIR

    block = sweep.__doc__.split("what varies::\n", 1)[1].split("\nKeys are", 1)[0]
    (tmp_path / "sweeps").mkdir()
    shutil.copy(SCENARIOS_DIR / "square_cs.toml", tmp_path / "square_cs.toml")
    path = tmp_path / "sweeps" / "example.toml"
    path.write_text(textwrap.dedent(block), encoding="utf-8")
    spec = sweep.load_sweep(path)
    assert spec.name == "robustness" and len(sweep.resolve_cases(spec)) == 3 * 100


def test_a_users_file_of_a_table_name_is_refused_before_any_case_runs(tmp_path, capsys):
    path = write_sweep(tmp_path, "[grid]\n\"control.horizon_samples\" = [10, 20]\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text("my summary")
    assert main(["sweep", str(path), "--out", str(out), "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err
    mine = out / "summary.json"
    assert f"{mine}: exists and is not listed in its folder's {MANIFEST_NAME}" in err
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]  # no case ran
    assert (out / "summary.json").read_text() == "my summary"


def test_a_process_started_while_a_local_dask_cluster_starts_has_sigint_blocked():
    """What the cluster's processes inherit: SIGINT blocked (a Ctrl-C at the terminal stays
    pending in them, no traceback), where a process started outside has it unblocked."""
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from cosim.sweep.executors import _sigint_held_from_children

    def sigint_blocked(pid: int) -> bool:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigBlk:"):
                return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))
        raise AssertionError("no SigBlk line")

    children = []
    try:
        with _sigint_held_from_children():
            children.append(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                                             stdin=subprocess.DEVNULL))
        children.append(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"],
                                         stdin=subprocess.DEVNULL))
        inside, outside = children
        assert sigint_blocked(inside.pid) and not sigint_blocked(outside.pid)
    finally:
        for child in children:
            child.kill()
            child.wait(10)


@pytest.mark.parametrize("signame, where", [("SIGTERM", "main"), ("SIGINT", "main"),
                                            ("SIGINT", "other thread")])
def test_a_sigterm_or_ctrl_c_while_a_local_dask_cluster_starts_is_taken_once_it_is_up(signame,
                                                                                    where):
    """During the start SIGINT is blocked in the starting thread (the cluster's processes
    inherit the mask, so a Ctrl-C at the terminal never reaches them) and both signals are
    recorded, not raised inside Dask's start (which left a half-made cluster whose exit hook
    printed tracebacks); the caller takes either once the cluster is up, and closes it.  A
    Ctrl-C used to be lost there (ignored).  It reaches a thread that does not block it (a
    native library's threads, made at import) and is recorded at once, or it stays pending on
    the blocked ones and is taken at the start's end."""
    import signal
    import threading
    import time

    from cosim.sweep.executors import _sigint_held_from_children

    before = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    mask_before = signal.pthread_sigmask(signal.SIG_BLOCK, set())
    unblocked = threading.Event()
    release = threading.Event()
    other = threading.Thread(target=lambda: (unblocked.set(), release.wait(10)))
    other.start()  # made before the start: SIGINT not blocked there
    unblocked.wait(10)
    try:
        with _sigint_held_from_children() as start:
            assert signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, set())
            target = threading.main_thread() if where == "main" else other
            signal.pthread_kill(target.ident, getattr(signal, signame))
            if where == "main" and signame == "SIGINT":
                assert not start.requested and signal.SIGINT in signal.sigpending()
            else:  # delivered now; the handler runs in the main thread at its next check
                for _ in range(1000):
                    if start.requested:
                        break
                    time.sleep(0.001)
                assert start.requested
    finally:
        release.set()
        other.join(10)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == before
    assert signal.pthread_sigmask(signal.SIG_BLOCK, set()) == mask_before
    assert signal.SIGINT not in signal.sigpending()
    with pytest.raises(KeyboardInterrupt):
        start.raise_if_requested()
    start.raise_if_requested()  # taken once


@pytest.mark.parametrize("stored, says", [
    (0, "cosim: sweep interrupted: 0 of 2 scenarios stored; run the same command again"),
    (1, "cosim: sweep interrupted: 1 of 2 scenarios stored in {cases}; run the same command"),
])
def test_an_interrupted_sweep_names_its_store_only_when_it_holds_a_case(tmp_path, monkeypatch,
                                                                        capsys, stored, says):
    """Interrupted before any case was stored, there is no cases folder to point at."""
    import cosim.sweep
    from cosim.cli import main
    from cosim.sweep.run import SweepOutcome

    def interrupted(cases, out_dir, executor, progress=True):
        return SweepOutcome(n_cases=2, n_unique=2, n_skipped=0, n_executed=stored, n_failed=0,
                            records={}, interrupted=True)

    monkeypatch.setattr(cosim.sweep, "run_sweep", interrupted)
    path = write_sweep(tmp_path, '[grid]\n"control.slots" = [1, 2]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--no-progress"]) == 130
    assert says.format(cases=out / "cases") in capsys.readouterr().err


def test_a_script_that_starts_a_sweep_without_a_main_guard_is_told_so(tmp_path):
    """The workers are spawned and import the main script again: a script that starts a sweep
    at its top level started it in every worker, whose sweep then found the folder held by
    the first ("another sweep is running its cases there now") and died, and every case was
    reported as a crash of foreign code.  The worker now stops at once with the reason, and
    the case's failure names it; with the guard the same script runs its case."""
    import subprocess
    import sys

    from cosim.sweep.executors import UNGUARDED_SCRIPT

    write_sweep(tmp_path, '[grid]\n"reference.final_um" = [2.0]\n',
                base=BASE_SCENARIO.replace("[plant]\n", '[plant]\nkind = "lti"\n'))
    body = ("from pathlib import Path\n"
            "from cosim import load_sweep, resolve_cases, run_sweep\n"
            "from cosim.sweep.executors import make_executor\n"
            "spec = load_sweep('study.toml')\n"
            "with make_executor(workers=1) as executor:\n"
            "    outcome = run_sweep(resolve_cases(spec), Path('out'), executor, progress=False)\n"
            "print('failed', outcome.n_failed)\n")
    (tmp_path / "unguarded.py").write_text(body, encoding="utf-8")
    done = subprocess.run([sys.executable, "unguarded.py"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert UNGUARDED_SCRIPT in done.stderr
    assert "another sweep is running" not in done.stderr
    assert "failed 1" in done.stdout
    record = json.loads(next((tmp_path / "out" / "cases").glob("*.json")).read_text())
    assert "a sweep started there without `if __name__" in json.dumps(record)
    guarded = "def main():\n" + "".join(f"    {line}\n" for line in body.splitlines()) + \
        "\nif __name__ == '__main__':\n    main()\n"
    (tmp_path / "guarded.py").write_text(guarded.replace("'out'", "'out2'"), encoding="utf-8")
    done = subprocess.run([sys.executable, "guarded.py"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert done.returncode == 0 and "failed 0" in done.stdout, done.stderr


def test_cosim_new_sweep_writes_a_sweep_over_the_users_scenario(tmp_path, capsys, monkeypatch):
    """`cosim new sweep NAME --base FILE` writes an annotated sweep file whose base is FILE
    relative to it; the file loads and plans its 20 cases (10 draws x C.S., M.E. + C.S.);
    an existing file is not overwritten, a shipped scenario's bare name is refused with the
    way to copy it, and a refusal leaves no folder behind."""
    from cosim.sweep.plan import resolve_cases

    monkeypatch.chdir(tmp_path)
    assert main(["new", "scenario", "mine", "--from", "square_cs"]) == 0
    assert main(["new", "sweep", "study", "--base", "mine.toml", "--out", "sweeps/a"]) == 0
    path = tmp_path / "sweeps" / "a" / "study.toml"
    text = path.read_text(encoding="utf-8")
    assert 'base = "../../mine.toml"' in text and 'plant = "lti"' in text
    spec = sweep.load_sweep(path)
    assert spec.name == "study" and spec.bases == ((tmp_path / "mine.toml").resolve(),)
    cases = resolve_cases(spec)
    assert len(cases) == 20
    assert {c.configuration for c in cases} == {"C.S.", "M.E. + C.S."}
    cs, me = cases[3], cases[13]  # draw 3 of each configuration: the same plant
    assert (cs.configuration, me.configuration) == ("C.S.", "M.E. + C.S.")
    assert cs.parameters == me.parameters and 0.8 <= cs.parameters["plant.b1_scale"] <= 1.2
    assert cs.scenario_doc["plant"] == me.scenario_doc["plant"]
    assert me.scenario_doc["estimation"]["enabled"] and not cs.scenario_doc["estimation"]["enabled"]
    assert "cosim sweep" in capsys.readouterr().out

    assert main(["new", "sweep", "study", "--base", "mine.toml", "--out", "sweeps/a"]) == 2
    assert "not overwritten" in capsys.readouterr().err
    assert path.read_text(encoding="utf-8") == text
    for base, message in (("square_cs", "cosim new scenario mine --from square_cs"),
                          ("nothere.toml", "no such scenario file"),
                          ("sweeps", "is a folder")):
        assert main(["new", "sweep", "other", "--base", base, "--out", "fresh"]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "fresh").exists()


@pytest.mark.parametrize("folder", ["sp ace", 'q"uote', "back\\slash", "it's", "\u00fcn\u00ef",
                                    "\U0001F600", "tab\there", "new\nline", "del\x7f"])
def test_cosim_new_sweep_names_a_base_whatever_its_folder_is_called(tmp_path, capsys,
                                                                   monkeypatch, folder):
    """The base's path is written as a TOML string: a character outside the BMP (escaped by
    JSON as a surrogate pair, which TOML refuses) ended in a TOMLDecodeError traceback."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / folder).mkdir()
    assert main(["new", "scenario", "mine", "--from", "square_cs", "--out", folder]) == 0
    assert main(["new", "sweep", "study", "--base", f"{folder}/mine.toml", "--out", "s"]) == 0
    capsys.readouterr()
    spec = sweep.load_sweep(tmp_path / "s" / "study.toml")
    assert spec.bases == ((tmp_path / folder / "mine.toml").resolve(),)


def test_cosim_new_sweep_refuses_a_base_path_that_is_not_utf8(tmp_path, capsys, monkeypatch):
    """A file name of bytes that are not UTF-8 (surrogates in Python) has no TOML spelling:
    it ended in a TOMLDecodeError traceback."""
    import os

    monkeypatch.chdir(tmp_path)
    assert main(["new", "scenario", "mine", "--from", "square_cs"]) == 0
    name = os.fsdecode(b"bad\xff.toml")
    (tmp_path / "mine.toml").rename(tmp_path / name)
    capsys.readouterr()
    assert main(["new", "sweep", "study", "--base", name, "--out", "s"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("cosim: error: --base ") and "not UTF-8" in line
    assert not (tmp_path / "s").exists()


def test_cosim_new_sweep_over_a_plant_fmu_of_its_own_interface_says_why_not(tmp_path, capsys,
                                                                           monkeypatch):
    """A base whose plant FMU runs through plant.fmu_input / fmu_output keeps its own
    parameters: the template's draws of pzt_stage's coefficients cannot apply.  The refusal
    named a sweep file that was never written (by its absolute path), its "[random] case 0"
    and six drawn values, not the reason; a pzt_stage FMU of the user's gets plant = "fmu"."""
    from cosim.fmu.build import build_plant_fmu

    monkeypatch.chdir(tmp_path)
    build_plant_fmu(tmp_path / "fmu")
    own = ('duration_s = 1.0\n[reference]\nkind = "sine"\nfrequency_hz = 2.0\n'
           'amplitude_um = 5.0\n[plant]\nkind = "fmu"\nfmu_path = "fmu/pzt_stage.fmu"\n')
    (tmp_path / "stage.toml").write_text(own)
    (tmp_path / "plain.toml").write_text(own + 'fmu_input = "v"\nfmu_output = "y"\n')
    assert main(["new", "sweep", "plain", "--base", "plain.toml", "--out", "s"]) == 2
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith("cosim: error: --base 'plain.toml': its plant FMU has an interface")
    assert "plant.fmu_input" in line and str(tmp_path) not in line
    assert not (tmp_path / "s").exists()
    assert main(["new", "sweep", "stage", "--base", "stage.toml", "--out", "s"]) == 0
    assert 'plant = "fmu"' in (tmp_path / "s" / "stage.toml").read_text()


def test_closing_the_local_executor_gives_its_busy_workers_one_grace_together(monkeypatch):
    """After a Ctrl-C the executor waits for the cases in flight, then kills the workers still
    busy: each worker had a grace of its own (5 s each: a Ctrl-C on two busy workers took up to
    10 s); now the grace is shared."""
    from cosim.sweep import executors

    clock = {"now_s": 100.0}
    monkeypatch.setattr(executors.time, "monotonic", lambda: clock["now_s"])

    class BusyWorker:
        def __init__(self):
            self.killed = False

        def join(self, timeout=None):
            if timeout is not None:  # a case that never ends: the whole wait is spent
                clock["now_s"] += timeout

        def is_alive(self):
            return not self.killed

        def kill(self):
            self.killed = True

    workers = [BusyWorker() for _ in range(3)]

    class Pool:
        _processes = {i: w for i, w in enumerate(workers)}

        def shutdown(self, wait, cancel_futures):
            assert (wait, cancel_futures) == (False, True)

    executor = executors.LocalProcessExecutor.__new__(executors.LocalProcessExecutor)
    executor._pool = Pool()
    executor.close()
    assert all(w.killed for w in workers)
    assert clock["now_s"] - 100.0 == pytest.approx(executors.CLOSE_GRACE_S)
    assert executor._pool is None


def test_a_second_ctrl_c_while_the_local_workers_end_stops_them_at_once():
    """A Ctrl-C (or SIGTERM) during the grace the busy workers get once a sweep is stopped (a
    user pressing Ctrl-C again): raised inside the wait, it left the workers running their
    cases, and the exit waited for those to end (74 s, measured, on a sweep of long cases).
    The workers are killed at once, then the interrupt is raised."""
    import os
    import signal
    import threading
    import time

    from cosim.sweep.executors import CLOSE_GRACE_S

    executor = LocalProcessExecutor(1)
    executor._pool.submit(time.sleep, 60.0)  # a case in flight
    processes = list(executor._pool._processes.values())
    assert processes
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    started = time.monotonic()
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            executor.close()
        assert time.monotonic() - started < CLOSE_GRACE_S
        assert not any(p.is_alive() for p in processes)
    finally:
        timer.cancel()
        for process in processes:
            if process.is_alive():
                process.kill()
                process.join()
