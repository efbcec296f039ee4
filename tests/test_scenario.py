"""The scenario schema: shipped files load, documents round-trip, bad input is refused."""

import math

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from cosim.errors import UserError
from cosim.paths import SCENARIOS_DIR
from cosim.loop.scenario import load_scenario, parse_scenario, scenario_to_dict, with_overrides

SHIPPED = sorted(SCENARIOS_DIR.glob("*.toml"))
BASE = {"duration_s": 2.0, "reference": {"kind": "square"}}


def test_every_shipped_scenario_loads_and_round_trips():
    assert len(SHIPPED) >= 17
    for path in SHIPPED:
        s = load_scenario(path)
        again = parse_scenario(scenario_to_dict(s), "again", base_dir=s.base_dir)
        assert scenario_to_dict(again) == scenario_to_dict(s)
        assert s.name == path.stem


def test_defaults_and_seed_resolution():
    s = parse_scenario(dict(BASE, seed=7), "doc", default_name="x")
    assert s.sample_time_s == 1e-3 and s.control.horizon_samples == 20
    assert s.control.slots == 3 and s.plant.kind == "fmu" and s.plant.switch_period_s == 0.5
    assert s.switch_seed == 7 and s.noise_seed == 7 and s.step_count == 2000
    s2 = with_overrides(s, {"seed": 9})
    assert s2.switch_seed == 9  # derived seeds follow the scenario seed


def test_overrides_are_validated():
    s = parse_scenario(BASE, "doc", default_name="x")
    s2 = with_overrides(s, {"plant.noise_std_um": 2e-3, "duration_s": 1.0})
    assert s2.plant.noise_std_um == 2e-3 and s2.duration_s == 1.0
    with pytest.raises(UserError, match="plant.*unknown key"):
        with_overrides(s, {"plant.noise": 1.0})
    with pytest.raises(UserError, match="duration_s"):
        with_overrides(s, {"duration_s": -1.0})
    with pytest.raises(UserError, match="no section"):
        with_overrides(s, {"nosuch.key": 1})


@pytest.mark.parametrize("change, fragment", [
    ({"sample_time_s": 0.0}, "sample_time_s = 0: expected > 0"),
    ({"sample_time_s": -1e-3}, "sample_time_s"),
    ({"duration_s": float("nan")}, "duration_s = nan: expected a finite number"),
    ({"duration_s": "6"}, "duration_s = '6': expected a number"),
    ({"bogus": 1}, "unknown key(s) ['bogus']"),
    ({"control": {"horizon_samples": 2, "slots": 3}}, "HP >= SP"),
    ({"control": {"mode": "mpc"}}, "control.mode = 'mpc': expected one of switching, fixed"),
    ({"reference": {"kind": "sine", "amplitude_um": 150.0, "frequency_hz": 2.0}},
     "beyond the stage's travel"),
    ({"reference": {"kind": "sine", "amplitude_um": 5.0}}, "missing key 'reference.frequency_hz'"),
    ({"reference": {"kind": "step"}}, "missing key 'reference.final_um'"),
    ({"reference": {"kind": "ramp"}}, "missing key 'reference.slope_um_per_s'"),
    ({"reference": {"kind": "csv"}}, "missing key 'reference.path'"),
    ({"estimation": {"estimator": "rls", "onnx_path": "x.onnx"}}, "estimation.onnx_path is only"),
    ({"estimation": {"estimator": "onnx", "onnx_path": "nosuch.onnx"}},
     "estimation.onnx_path = 'nosuch.onnx'"),
    ({"reference": {"kind": "ramp", "slope_um_per_s": 60.0}}, "reference.slope_um_per_s"),
    ({"reference": {"kind": "ramp", "slope_um_per_s": 20.0, "initial_um": 10.0, "final_um": 5.0}},
     "reference.final_um = 5 is never reached by a ramp from initial_um = 10 at "
     "slope_um_per_s = 20 (expected final_um above initial_um)"),
    ({"reference": {"kind": "ramp", "slope_um_per_s": -20.0, "initial_um": 10.0,
                    "final_um": 15.0}}, "(expected final_um below initial_um)"),
    ({"reference": {"kind": "ramp", "slope_um_per_s": 0.0, "final_um": 5.0}},
     "a ramp of slope 0 stays at initial_um"),
    ({"reference": {"kind": "square", "freq": 2}}, "[reference] unknown key(s) ['freq']"),
    ({"reference": {"kind": "tri"}}, "reference.kind = 'tri'"),
    ({"plant": {"active_index": 11}}, "plant.active_index = 11"),
    ({"plant": {"v_min_volt": -10.0}}, "give both or neither"),
    ({"plant": "fmu"}, "[plant] must be a table"),
    ({"estimation": {"enabled": 1}}, "estimation.enabled = 1: expected true or false"),
    ({"precompensator": {"enabled": True}}, "precompensator.frequency_hz: missing"),
    ({"name": "../x"}, "name = '../x'"),
    ({"coupling": "late"}, "coupling = 'late'"),
    ({"plant": {"switch_period_s": 1e-9}},
     "plant.switch_period_s = 1e-09 s is below sample_time_s = 0.001 s (expected 0, no redraw"),
    ({"sample_time_s": 1e-7, "duration_s": 0.1, "plant": {"switch_period_s": 5e-7}},
     "plant.switch_period_s = 5e-07 s is below 1e-06 s, the plant's shortest redraw period "
     "(expected 0, no redraw, or a period >= it)"),
    ({"name": "cosim-manifest.json"}, "name = 'cosim-manifest.json': reserved for the list"),
])
def test_bad_documents_name_the_key(change, fragment):
    doc = dict(BASE)
    doc.update(change)
    with pytest.raises(UserError) as info:
        parse_scenario(doc, "my.toml", default_name="x")
    assert "my.toml" in str(info.value) and fragment in str(info.value)


def test_a_redraw_every_sample_is_the_shortest_period():
    doc = dict(BASE, plant={"switch_period_s": 1e-3})
    assert parse_scenario(doc, "my.toml", default_name="x").plant.switch_period_s == 1e-3


def test_a_file_with_a_byte_order_mark_reads_as_without(tmp_path):
    text = 'duration_s = 2.0\n[reference]\nkind = "step"\nfinal_um = 5.0\n'
    (tmp_path / "plain.toml").write_text(text, encoding="utf-8")
    (tmp_path / "bom.toml").write_text(text, encoding="utf-8-sig")
    assert (tmp_path / "bom.toml").read_bytes().startswith(b"\xef\xbb\xbf")
    a, b = load_scenario(tmp_path / "plain.toml"), load_scenario(tmp_path / "bom.toml")
    assert a.reference == b.reference and a.duration_s == b.duration_s == 2.0


def test_bad_files(tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    broken = tmp_path / "broken.toml"
    broken.write_text("duration_s = = 3")
    for path, fragment in ((empty, "empty scenario"), (binary, "not a text file"),
                           (broken, "not valid TOML"),
                           (tmp_path / "none.toml", "no such scenario file")):
        with pytest.raises(UserError) as info:
            load_scenario(path)
        assert str(path) in str(info.value) and fragment in str(info.value)


def test_csv_reference_resolved_against_the_scenario_folder(tmp_path):
    (tmp_path / "r.csv").write_text("0,0\n1,5\n2,5\n")
    (tmp_path / "s.toml").write_text('duration_s = 2.0\n[reference]\nkind = "csv"\npath = "r.csv"\n')
    s = load_scenario(tmp_path / "s.toml")
    assert s.reference.resolved == tmp_path / "r.csv"
    (tmp_path / "bad.csv").write_text("0,0\n1,5\n1,6\n")
    (tmp_path / "b.toml").write_text('duration_s = 2.0\n[reference]\nkind = "csv"\npath = "bad.csv"\n')
    with pytest.raises(UserError, match=r"bad\.csv: times must increase strictly; row 3"):
        load_scenario(tmp_path / "b.toml")


_values = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
                    st.lists(st.integers(), max_size=2))
_keys = st.sampled_from(["duration_s", "sample_time_s", "seed", "coupling", "name",
                         "plant.noise_std_um", "plant.active_index", "control.slots",
                         "control.horizon_samples", "control.decision", "estimation.enabled",
                         "reference.period_s", "reference.kind", "precompensator.pole_rad_s",
                         "plant.bogus", "bogus"])


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(_keys, _values, min_size=1, max_size=3))
def test_random_broken_values_give_one_user_error_or_a_valid_scenario(changes):
    doc = {"duration_s": 2.0, "reference": {"kind": "square"}, "plant": {}, "control": {},
           "estimation": {}, "precompensator": {}}
    for dotted, value in changes.items():
        if "." in dotted:
            section, key = dotted.split(".")
            doc[section][key] = value
        else:
            doc[dotted] = value
    try:
        s = parse_scenario(doc, "fuzz.toml", default_name="x")
    except UserError as exc:
        assert str(exc).startswith("fuzz.toml") and "\n" not in str(exc)
        return
    assert math.isfinite(s.duration_s) and s.sample_time_s > 0
    assert scenario_to_dict(parse_scenario(scenario_to_dict(s), "again")) == scenario_to_dict(s)


def test_plant_coefficient_scales_apply_to_every_candidate_and_are_bounded():
    from cosim.plant.data import load_plant_set
    from cosim.loop.runner import plant_config

    base = load_scenario(SCENARIOS_DIR / "square_cs.toml")
    scaled = with_overrides(base, {"plant.b0_scale": 1.2, "plant.a1_scale": 0.8})
    identified = load_plant_set().identified
    config = plant_config(scaled, identified)
    for original, model in zip(identified, config.plants):
        assert model.b0 == pytest.approx(1.2 * original.b0)
        assert model.a1 == pytest.approx(0.8 * original.a1)
        assert (model.b1, model.a0) == (original.b1, original.a0)
    assert plant_config(base, identified).plants == tuple(identified)
    assert parse_scenario(scenario_to_dict(scaled), "round trip").plant == scaled.plant
    with pytest.raises(UserError, match=r"plant.a0_scale = 3: expected <= 2"):
        with_overrides(base, {"plant.a0_scale": 3.0})


def test_precompensator_frequency_follows_an_override_of_the_reference_frequency():
    s = parse_scenario({"duration_s": 1.0, "reference": {"kind": "sine", "frequency_hz": 5.0},
                        "precompensator": {"enabled": True}}, "doc", default_name="x")
    assert s.precompensator_frequency_hz == 5.0
    moved = with_overrides(s, {"reference.frequency_hz": 2.0})
    assert moved.precompensator_frequency_hz == 2.0
    again = parse_scenario(scenario_to_dict(moved), "again")
    assert again.precompensator_frequency_hz == 2.0
    pinned = with_overrides(s, {"precompensator.frequency_hz": 8.0})
    assert with_overrides(pinned, {"reference.frequency_hz": 2.0}).precompensator_frequency_hz == 8.0
    assert s.precompensator.design == "sampled" and s.precompensator.bank == "shared"
    with pytest.raises(UserError, match="Nyquist"):
        with_overrides(s, {"reference.frequency_hz": 600.0})


def test_metrics_windows_and_redraw_state_keys():
    s = parse_scenario(BASE, "doc", default_name="x")
    assert s.metrics.steady_start_s == 1.0 and s.metrics.redraw_exclusion_s == 0.05
    assert s.plant.redraw_state == "physical"
    s2 = with_overrides(s, {"metrics.steady_start_s": 0.5, "plant.redraw_state": "canonical"})
    assert s2.metrics.steady_start_s == 0.5 and s2.plant.redraw_state == "canonical"
    with pytest.raises(UserError, match="plant.redraw_state"):
        with_overrides(s, {"plant.redraw_state": "kept"})
    with pytest.raises(UserError, match="metrics.*unknown key"):
        with_overrides(s, {"metrics.start": 1.0})


def test_every_unknown_key_of_a_file_is_reported_at_once():
    doc = {**BASE, "colour": 1, "plant": {"noise": 1.0, "kind": "lti"}, "control": {"mod": "x"},
           "reference": {**BASE["reference"], "freq": 2}}
    with pytest.raises(UserError) as info:
        parse_scenario(doc, "my.toml", default_name="x")
    message = str(info.value)
    for fragment in ("unknown key(s) ['colour']", "[plant] unknown key(s) ['noise']",
                     "[control] unknown key(s) ['mod']", "[reference] unknown key(s) ['freq']"):
        assert fragment in message


def test_a_square_without_first_rise_starts_rising_at_half_a_period():
    s = parse_scenario({"duration_s": 2.0, "reference": {"kind": "square", "high_um": 5.0,
                        "period_s": 0.8}}, "doc", default_name="x")
    assert s.reference.first_rise_s == 0.4


def test_schema_defaults_are_the_dataclass_defaults():
    from dataclasses import MISSING, fields

    from cosim.loop import scenario as sc

    for section, cls in ((sc.PLANT, sc.PlantSpec), (sc.CONTROL, sc.ControlSpec),
                         (sc.ESTIMATION, sc.EstimationSpec),
                         (sc.PRECOMPENSATOR, sc.PrecompensatorSpec), (sc.METRICS, sc.MetricsSpec),
                         (sc.OUTPUTS, sc.OutputSpec)):
        assert section.names() == {f.name for f in fields(cls)}, cls
        for f in fields(cls):
            assert f.default is not MISSING and section.key(f.name).default == f.default, f.name
