"""Reliability of scenario files (issue 7, item 1).

Broken documents are generated from the shipped ``scenarios/*.toml`` (unknown and missing keys,
wrong types, negative, zero, huge and NaN numbers, wrong units strings, empty files, binary
garbage) and each must end in exit status 2 through ``cosim run`` with one message on stderr
that names the file and the key -- no traceback, and nothing written in the output folder.
Valid documents round-trip through :func:`scenario_to_dict` and :func:`parse_scenario`, and
through TOML text and :func:`load_scenario`.
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import os
import re
import subprocess
import sys
import tempfile
import tomllib
from dataclasses import replace
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cosim import cli
from cosim.estimators.registry import REGISTRY
from cosim.loop.scenario import load_scenario, parse_scenario, scenario_to_dict

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
SHIPPED = sorted(SCENARIO_DIR.glob("*.toml"))
SHIPPED_DOCS = {p.name: tomllib.loads(p.read_text(encoding="utf-8")) for p in SHIPPED}

SETTINGS = settings(max_examples=120, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])

# Integer keys of the schema (cosim/scenario.py docstring); every other number is a float.
INT_KEYS = {"seed", "switch_seed", "noise_seed", "active_index", "horizon_samples", "slots",
            "update_period_samples"}
# Keys documented as strictly positive / non-negative: zero or a negative value is refused.
POSITIVE_KEYS = {"duration_s", "sample_time_s", "divergence_limit_um", "period_s",
                 "frequency_hz", "sweep_s", "max_nugap", "pole_rad_s", "active_index",
                 "horizon_samples", "slots", "update_period_samples"}
NONNEGATIVE_KEYS = {"seed", "switch_seed", "noise_seed", "first_rise_s", "time_s", "start_s",
                    "amplitude_um", "switch_period_s", "noise_std_um", "hysteresis_alpha",
                    "hysteresis_beta", "switch_hysteresis", "f0_hz", "f1_hz"}
CHOICE_KEYS = {"coupling", "kind", "mode", "fixed_controller", "integrator", "decision",
               "estimator"}
# The keys a scenario must have.
REQUIRED = [("duration_s",), ("reference",), ("reference", "kind")]


# --------------------------------------------------------------------------------------------
# A small TOML writer (tomllib only reads): top-level tables as [section], deeper ones inline.


def _toml_string(text: str) -> str:
    """A TOML basic string: backslash, quote and control characters escaped."""
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        items = (f"{_toml_string(k)} = {_toml_value(v)}" for k, v in value.items())
        return "{" + ", ".join(items) + "}"
    raise TypeError(type(value))


def to_toml(doc: dict) -> str:
    lines = [f"{_toml_string(k)} = {_toml_value(v)}" for k, v in doc.items()
             if not isinstance(v, dict)]
    for key, table in doc.items():
        if isinstance(table, dict):
            lines.append(f"\n[{_toml_string(key)}]")
            lines.extend(f"{_toml_string(k)} = {_toml_value(v)}" for k, v in table.items())
    return "\n".join(lines) + "\n"


def test_toml_writer_round_trips_the_shipped_documents():
    for doc in SHIPPED_DOCS.values():
        assert tomllib.loads(to_toml(doc)) == doc


# --------------------------------------------------------------------------------------------
# Running a document through the real command


def run_cli(content: bytes | str, file_name: str = "broken.toml"):
    """``cosim run FILE --out OUT`` in this process: (status, stdout, stderr, out entries)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / file_name
        if isinstance(content, str):
            path.write_text(content, encoding="utf-8")
        else:
            path.write_bytes(content)
        out = Path(tmp) / "out"
        stdout, stderr = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            try:
                status = cli.main(["run", str(path), "--out", str(out)])
            except SystemExit as exc:  # argparse
                status = exc.code
        written = sorted(p.name for p in out.rglob("*")) if out.exists() else []
        return status, stdout.getvalue(), stderr.getvalue(), written, str(path)


def assert_refused(content, key: str | None, section: str | None = None):
    status, stdout, stderr, written, path = run_cli(content)
    assert status == 2, (status, stderr)
    assert "Traceback" not in stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    message = lines[0]
    assert message.startswith("cosim: error: "), message
    assert path in message, message  # names the file
    if key is not None:
        # names the key as a key: quoted ('key', as "unknown key(s) ['key']" or "missing key
        # 'key'"), a table ("[key]"), or the subject of its value ("key = ...", "section.key =
        # ...", "key / ..."), not as letters of another word (hypothesis draws one-letter keys)
        named = re.escape(key)
        assert re.search(rf"'([\w.]+\.)?{named}'|\[{named}\]|(^|[\s.]){named} [=/]", message), (
            key, message)
    if section is not None:
        assert section in message, message
    assert stdout == ""
    assert written == [], written  # nothing written


# --------------------------------------------------------------------------------------------
# Strategies: a shipped document and a mutation that must make it invalid


def leaves(doc: dict):
    """(section or None, key, value) of every non-table entry."""
    for key, value in doc.items():
        if isinstance(value, dict):
            for sub, leaf in value.items():
                yield key, sub, leaf
        else:
            yield None, key, value


def _set(doc: dict, section: str | None, key: str, value) -> dict:
    doc = copy.deepcopy(doc)
    (doc if section is None else doc[section])[key] = value
    return doc


def _delete(doc: dict, path: tuple[str, ...]) -> dict:
    doc = copy.deepcopy(doc)
    if len(path) == 1:
        del doc[path[0]]
    else:
        del doc[path[0]][path[1]]
    return doc


shipped_doc = st.sampled_from(sorted(SHIPPED_DOCS)).map(lambda name: SHIPPED_DOCS[name])
identifier = st.from_regex(r"\A[a-z][a-z0-9_]{0,14}\Z")
ALL_SCHEMA_KEYS = {key for doc in SHIPPED_DOCS.values() for _, key, _ in leaves(doc)} | {
    "reference", "plant", "control", "estimation", "precompensator", "outputs", "name",
    "description", "duration_s", "sample_time_s", "seed", "coupling", "divergence_limit_um",
    "low_um", "high_um", "period_s", "first_rise_s", "initial_um", "final_um", "time_s",
    "slope_um_per_s", "start_s", "amplitude_um", "frequency_hz", "offset_um", "phase_deg",
    "f0_hz", "f1_hz", "sweep_s", "path", "kind", "fmu_path", "active_index", "switch_period_s",
    "switch_seed", "noise_std_um", "noise_seed", "v_min_volt", "v_max_volt",
    "hysteresis_alpha", "hysteresis_beta", "hysteresis_gamma", "gain_drift_per_s", "mode",
    "fixed_controller", "integrator", "horizon_samples", "slots", "decision",
    "switch_hysteresis", "enabled", "estimator", "update_period_samples", "max_nugap",
    "pole_rad_s", "plot"}
SECTIONS = ("reference", "plant", "control", "estimation", "precompensator", "outputs")


@st.composite
def unknown_key(draw):
    doc = draw(shipped_doc)
    key = draw(identifier.filter(lambda k: k not in ALL_SCHEMA_KEYS))
    section = draw(st.sampled_from((None,) + SECTIONS))
    if section is not None and section not in doc:
        doc = _set(doc, None, section, {})
    value = draw(st.sampled_from([1, 1.5, "x", True]))
    return _set(doc, section, key, value), key, section


@st.composite
def missing_key(draw):
    doc = draw(shipped_doc)
    path = draw(st.sampled_from(REQUIRED))
    return _delete(doc, path), path[-1], None


def _wrong_type_values(section, key, value):
    if section is None and key in SECTIONS:
        return [3, "table", [1, 2], True]
    if isinstance(value, bool):
        return [1, "true", [True], {"a": 1}]
    if isinstance(value, (int, float)):
        wrong = ["1", "", [value], {"value": value}, True, False]
        return wrong + ([float(value) + 0.5] if key in INT_KEYS else [])
    if isinstance(value, str):
        return [1, 2.5, True, [value], {"s": value}]
    raise AssertionError(value)


@st.composite
def wrong_type(draw):
    doc = draw(shipped_doc)
    entries = list(leaves(doc)) + [(None, s, doc[s]) for s in SECTIONS if s in doc]
    section, key, value = draw(st.sampled_from(entries))
    bad = draw(st.sampled_from(_wrong_type_values(section, key, value)))
    return _set(doc, section, key, bad), key, section


def _numeric_entries(doc):
    return [(s, k, v) for s, k, v in leaves(doc)
            if isinstance(v, (int, float)) and not isinstance(v, bool)]


@st.composite
def bad_number(draw):
    doc = draw(shipped_doc)
    section, key, value = draw(st.sampled_from(_numeric_entries(doc)))
    candidates = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e308, -1.7976931348623157e308]
    if key in INT_KEYS:
        candidates += [2**63 - 1, -(2**63)]
    if key in POSITIVE_KEYS:
        candidates += [0, 0.0, -1, -1e-3, -abs(value) - 1] if key not in INT_KEYS else [0, -1]
    if key in NONNEGATIVE_KEYS:
        candidates += [-1] if key in INT_KEYS else [-1e-9, -1.0, -abs(value) - 1]
    bad = draw(st.sampled_from(candidates))
    return _set(doc, section, key, bad), key, section


UNITS = ("s", "ms", "um", "µm", "nm", "Hz", "V", "rad/s", "%")


@st.composite
def wrong_units(draw):
    doc = draw(shipped_doc)
    how = draw(st.sampled_from(("unit string", "renamed key", "choice")))
    if how == "unit string":  # duration_s = "6 s": a number with its unit is a string
        section, key, value = draw(st.sampled_from(_numeric_entries(doc)))
        unit = draw(st.sampled_from(UNITS))
        text = draw(st.sampled_from((f"{value} {unit}", f"{value}{unit}", f"{unit}")))
        return _set(doc, section, key, text), key, section
    if how == "renamed key":  # duration_ms = 6000 instead of duration_s = 6
        units = [(s, k, v) for s, k, v in _numeric_entries(doc) if "_" in k]
        section, key, value = draw(st.sampled_from(units))
        stem, unit = key.rsplit("_", 1)
        other = draw(st.sampled_from([u for u in ("s", "ms", "us", "um", "nm", "mm", "hz",
                                                   "khz", "volt", "mv", "rad_s") if u != unit]))
        new_key = f"{stem}_{other}"
        doc = copy.deepcopy(doc)
        table = doc if section is None else doc[section]
        table[new_key] = table.pop(key)
        return doc, new_key, section
    choices = [(s, k, v) for s, k, v in leaves(doc) if k in CHOICE_KEYS]
    section, key, value = draw(st.sampled_from(choices))
    bad = draw(st.sampled_from((value.upper(), value + " ", value + "_x", "", "auto",
                                value + "_ms")))
    return _set(doc, section, key, bad), key, section


# --------------------------------------------------------------------------------------------
# Refusals


@SETTINGS
@given(case=unknown_key())
def test_unknown_key_is_refused_naming_it(case):
    doc, key, section = case
    assert_refused(to_toml(doc), key, section)


@SETTINGS
@given(case=missing_key())
def test_missing_required_key_is_refused_naming_it(case):
    doc, key, section = case
    assert_refused(to_toml(doc), key, section)


@SETTINGS
@given(case=wrong_type())
def test_wrong_type_is_refused_naming_the_key(case):
    doc, key, section = case
    assert_refused(to_toml(doc), key, section)


@SETTINGS
@given(case=bad_number())
def test_nan_inf_huge_negative_zero_numbers_are_refused_naming_the_key(case):
    doc, key, section = case
    assert_refused(to_toml(doc), key, section)


@SETTINGS
@given(case=wrong_units())
def test_wrong_units_and_choices_are_refused_naming_the_key(case):
    doc, key, section = case
    assert_refused(to_toml(doc), key, section)


@pytest.mark.parametrize("content", ["", "\n\n  \n", "# only a comment\n", b"\xef\xbb\xbf"])
def test_empty_file_is_refused(content):
    assert_refused(content, None)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(garbage=st.binary(min_size=1, max_size=300)
       | st.binary(max_size=200).map(lambda b: b"\x00\xff\xfe" + b)
       | st.text(max_size=200))
def test_binary_garbage_is_refused(garbage):
    assert_refused(garbage, None)


@pytest.mark.parametrize("section, key", [(None, "duration_s"), ("reference", "high_um"),
                                          ("reference", "low_um"), ("plant", "noise_std_um"),
                                          (None, "seed"), ("plant", "active_index")])
@pytest.mark.parametrize("sign, digits", [("", "9" * 400), ("-", "9" * 400),
                                           ("", "0x" + "F" * 5000)])
def test_an_integer_beyond_the_largest_float_is_refused_naming_the_key(section, key, sign,
                                                                       digits):
    """TOML integers have no bound: one of 400 digits is no finite number (it was an
    OverflowError and a traceback, converted to a float before the finiteness check); a hex
    one of 5000 digits is past what str() of an int converts, and the message does not print
    it (nor does an integer key's range message: seed, active_index)."""
    huge = sign + digits
    lines = {None: ["duration_s = 0.2"], "reference": ['kind = "square"'], "plant": []}
    lines[section] = [line for line in lines[section] if not line.startswith(key)]
    lines[section].append(f"{key} = {huge}")
    text = "\n".join(lines[None]) + "\n[reference]\n" + "\n".join(lines["reference"]) \
        + "\n[plant]\n" + "\n".join(lines["plant"]) + "\n"
    assert_refused(text, key, section)


@pytest.mark.parametrize("section, key, table", [
    ("reference", "path", 'kind = "csv"\npath = "a\\u0000b.csv"'),
    ("plant", "plants_file", 'plants_file = "a\\u0000b.toml"'),
    ("control", "design_file", 'design_file = "a\\u0000b.json"'),
    ("estimation", "onnx_path",
     'enabled = true\nestimator = "onnx"\nonnx_path = "a\\u0000b.onnx"'),
])
def test_a_file_path_holding_a_nul_character_is_refused_naming_the_key(section, key, table):
    """A TOML string may hold "\\u0000", which no file name can: the path keys said so with a
    ValueError and a traceback (os.open, Path.stat)."""
    tables = {"reference": 'kind = "square"', "plant": 'kind = "lti"', section: table}
    text = "duration_s = 0.2\n" + "".join(f"[{name}]\n{body}\n" for name, body in tables.items())
    assert_refused(text, None, section)
    assert f"{section}.{key}" in run_cli(text)[2]


def test_too_many_steps_is_refused_naming_both_keys():
    doc = _set(SHIPPED_DOCS["square_cs.toml"], None, "duration_s", 3600.0)
    doc = _set(doc, None, "sample_time_s", 1e-5)
    assert_refused(to_toml(doc), "duration_s")
    assert_refused(to_toml(doc), "sample_time_s")


@pytest.mark.parametrize("content", [
    b"\x89PNG\r\n\x1a\n\x00\x00garbage",
    'duration_s = nan\n[reference]\nkind = "square"\n',
    'duration_s = "6 s"\n[reference]\nkind = "square"\n',
])
def test_the_installed_command_refuses_without_a_traceback(tmp_path, content):
    """The console script (a real process) ends in exit 2 with one line and writes nothing."""
    path = tmp_path / "bad.toml"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "cosim.cli", "run", str(path), "--out",
                             str(out)], capture_output=True, text=True, timeout=120,
                            env=dict(os.environ, PYTHONWARNINGS="ignore"))
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and str(path) in lines[0], result.stderr
    assert not out.exists()


# --------------------------------------------------------------------------------------------
# Valid documents round-trip


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_shipped_scenario_round_trips(path, tmp_path):
    scenario = load_scenario(path)
    doc = scenario_to_dict(scenario)
    assert parse_scenario(doc, scenario.source, scenario.base_dir) == scenario
    # and through TOML text and the file loader
    copy_path = tmp_path / "copy.toml"
    copy_path.write_text(to_toml(doc), encoding="utf-8")
    again = load_scenario(copy_path)
    assert replace(again, source=scenario.source, base_dir=scenario.base_dir) == scenario
    assert scenario_to_dict(again) == doc


finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def valid_variation(draw):
    doc = copy.deepcopy(draw(shipped_doc))
    doc["seed"] = draw(st.integers(0, 2**31 - 1))
    doc["duration_s"] = draw(st.floats(0.01, 1.9, **finite))  # ramps stay in travel
    doc["sample_time_s"] = draw(st.sampled_from([1e-4, 5e-4, 1e-3, 2e-3]))
    doc["coupling"] = draw(st.sampled_from(["direct", "delayed"]))
    doc["divergence_limit_um"] = draw(st.floats(1e-3, 1e6, **finite))
    plant = doc.setdefault("plant", {})
    plant["kind"] = draw(st.sampled_from(["fmu", "lti"]))
    plant["noise_std_um"] = draw(st.floats(0.0, 10.0, **finite))
    plant["switch_period_s"] = draw(st.one_of(  # 0 (no redraw), or at least a sample
        st.just(0.0), st.floats(doc["sample_time_s"], 1e6, **finite)))
    plant["active_index"] = draw(st.integers(1, 10))
    if draw(st.booleans()):
        low = draw(st.floats(-1e4, 1e4 - 1, **finite))
        plant["v_min_volt"], plant["v_max_volt"] = low, draw(st.floats(low + 0.5, 1e4, **finite))
    plant["gain_drift_per_s"] = draw(st.floats(-0.1, 0.1, **finite))
    control = doc.setdefault("control", {})
    control["slots"] = draw(st.integers(1, 6))
    control["horizon_samples"] = draw(st.integers(control["slots"], 200))
    control["switch_hysteresis"] = draw(st.floats(0.0, 0.99, **finite))
    control["integrator"] = draw(st.sampled_from(["shared", "velocity"]))
    est = doc.setdefault("estimation", {})
    est["estimator"] = draw(st.sampled_from(["onnx", "onnx-xgb", "onnx-paper", "xgb", "rls",
                                             "iv", "nominal"]))
    if draw(st.booleans()):
        est["max_nugap"] = draw(st.floats(1e-6, 1.0, **finite))
    if est.get("enabled") and REGISTRY[est["estimator"]].sample_time_s is not None:
        doc["sample_time_s"] = 1e-3  # the shipped files' T: any other is refused (tested apart)
        plant["switch_period_s"] = max(plant["switch_period_s"], 1e-3) if plant[
            "switch_period_s"] else 0.0
    doc["description"] = draw(st.text(max_size=40))
    return doc


@SETTINGS
@given(doc=valid_variation())
def test_valid_documents_round_trip(doc):
    scenario = parse_scenario(doc, "<generated>")
    canonical = scenario_to_dict(scenario)
    assert parse_scenario(canonical, "<generated>") == scenario
    assert tomllib.loads(to_toml(canonical)) == canonical
    assert parse_scenario(tomllib.loads(to_toml(canonical)), "<generated>") == scenario


@pytest.mark.parametrize("fmu_path", ["nowhere.fmu", "junk.bin"])
def test_bad_fmu_path_is_refused_naming_file_and_key_before_anything_is_written(tmp_path,
                                                                               fmu_path):
    (tmp_path / "junk.bin").write_bytes(b"not a zip \x00\xff")
    good = tmp_path / "good.toml"
    good.write_text('duration_s = 0.05\n[reference]\nkind = "step"\nfinal_um = 5.0\n[plant]\nkind = "lti"\n'
                    '[outputs]\nplot = false\n')
    bad = tmp_path / "bad.toml"
    bad.write_text(f'duration_s = 0.05\n[reference]\nkind = "step"\nfinal_um = 5.0\n[plant]\n'
                   f'fmu_path = "{fmu_path}"\n')
    out = tmp_path / "out"
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
        status = cli.main(["run", str(good), str(bad), "--out", str(out)])
    assert status == 2
    message = stderr.getvalue().strip()
    assert str(bad) in message and "plant.fmu_path" in message, message
    assert not out.exists() or not any(out.iterdir())  # nothing written


@pytest.mark.parametrize("duration", ["nan", "inf", "-1", "0", "1e9"])
def test_bad_duration_override_is_refused_naming_the_file_and_key(duration):
    path = str(SCENARIO_DIR / "square_cs.toml")
    with tempfile.TemporaryDirectory() as tmp:
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            status = cli.main(["run", path, "--out", tmp + "/out", f"--duration={duration}"])
        assert status == 2
        lines = stderr.getvalue().strip().splitlines()
        assert len(lines) == 1 and path in lines[0] and "duration_s" in lines[0], lines
        assert not Path(tmp, "out").exists()


def test_one_bad_scenario_among_several_means_nothing_is_run_or_written(tmp_path):
    """Every file is validated before the first run starts."""
    good = tmp_path / "good.toml"
    good.write_text('duration_s = 0.05\n[reference]\nkind = "step"\nfinal_um = 5.0\n[plant]\nkind = "lti"\n')
    bad = tmp_path / "bad.toml"
    bad.write_text(to_toml(_set(SHIPPED_DOCS["square_cs.toml"], "control", "slots", 0)))
    out = tmp_path / "out"
    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
        status = cli.main(["run", str(good), str(bad), "--out", str(out)])
    assert status == 2
    assert str(bad) in stderr.getvalue() and "control.slots" in stderr.getvalue()
    assert not out.exists()
