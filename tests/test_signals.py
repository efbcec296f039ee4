"""Reference signals: values at hand-checked instants, and the CSV reader's refusals."""

import math

import numpy as np
import pytest

from cosim.loop import signals
from cosim.errors import UserError


def test_square_is_low_then_high_from_the_first_rising_edge():
    sq = signals.Square(low_um=0.0, high_um=10.0, period_s=3.0, first_rise_s=1.5)
    t = np.arange(6001) * 1e-3
    r = sq.samples(t)
    assert r[1499] == 0.0 and r[1500] == 10.0 and r[2999] == 10.0 and r[3000] == 0.0
    assert r[4500] == 10.0 and np.count_nonzero(np.diff(r)) == 4  # up 1.5, down 3, up 4.5, down 6
    np.testing.assert_allclose(sq.rising_edges_s(6.0), [1.5, 4.5])
    # the study's first rise is half a period, where t - first_rise and t + first_rise give the
    # same phase: a first rise of 1 s in a 3 s period (and a low level other than 0) tells them
    # apart: up at 1, down at 2.5, up at 4, down at 5.5
    sq = signals.Square(low_um=-2.0, high_um=8.0, period_s=3.0, first_rise_s=1.0)
    r = sq.samples(t)
    assert r[0] == r[999] == -2.0 and r[1000] == r[2499] == 8.0 and r[2500] == r[3999] == -2.0
    assert r[4000] == r[5499] == 8.0 and r[5500] == r[6000] == -2.0
    assert np.count_nonzero(np.diff(r)) == 4
    np.testing.assert_allclose(sq.rising_edges_s(6.0), [1.0, 4.0])


def test_ramp_sine_step_and_chirp():
    t = np.array([0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(signals.Ramp(20.0).samples(t), [0, 10, 20, 40])
    np.testing.assert_allclose(signals.Ramp(20.0, final_um=15.0).samples(t), [0, 10, 15, 15])
    np.testing.assert_allclose(signals.Step(0.0, 5.0, 1.0).samples(t), [0, 0, 5, 5])
    # a ramp that starts late from a level, and one that falls to its final value
    np.testing.assert_allclose(signals.Ramp(20.0, start_s=0.5, initial_um=2.0).samples(t),
                               [2, 2, 12, 32])
    np.testing.assert_allclose(signals.Ramp(-20.0, initial_um=10.0, final_um=-5.0).samples(t),
                               [10, 0, -5, -5])
    # sine: an offset, a phase, and instants where sin is neither 0 nor +-1 (at the peaks a
    # square wave of the same amplitude gives the same values); angles 30, 66 and 246 degrees
    sine = signals.Sine(10.0, 2.0, offset_um=1.0, phase_deg=30.0).samples(
        np.array([0.0, 0.05, 0.3]))
    np.testing.assert_allclose(sine, 1.0 + 10.0 * np.sin(np.radians([30.0, 66.0, 246.0])),
                               atol=1e-12)
    # chirp: phase 2 pi (f0 t + (f1 - f0) t^2 / (2 sweep)) inside the sweep, f1 after it; a
    # sweep rate other than 1 Hz/s and instants of a fractional cycle count (at whole cycles
    # sin is 0 whichever frequency is held after the sweep)
    chirp = signals.Chirp(amplitude_um=2.0, f0_hz=1.0, f1_hz=4.0, sweep_s=2.0, offset_um=0.5)
    values = chirp.samples(np.array([0.3, 1.0, 2.6, 3.35]))
    # rate 1.5 Hz/s: 0.3 + 0.75 * 0.09, 1 + 0.75, then 2 + 0.75 * 4 = 5 cycles at the sweep's
    # end plus 4 Hz for 0.6 s and for 1.35 s
    cycles = [0.3675, 1.75, 7.4, 10.4]
    np.testing.assert_allclose(values, 0.5 + 2.0 * np.sin(2 * math.pi * np.array(cycles)),
                               atol=1e-9)


def test_csv_reference_interpolates_and_holds(tmp_path):
    path = tmp_path / "ref.csv"
    path.write_text("t_s,r_um\n0,0\n1,10\n2,10\n")
    t, r = signals.read_reference_csv(path, "test")
    table = signals.CsvTable(path="ref.csv", resolved=path, t_s=t, r_um=r)
    np.testing.assert_allclose(table.samples(np.array([0.5, 1.5, 5.0])), [5.0, 10.0, 10.0])


@pytest.mark.parametrize("header, refused", [
    ("t_ms,r_um", "row 1 names column 1 't_ms', in ms; expected t_s"),
    ("t_s,r_nm", "row 1 names column 2 'r_nm', in nm; expected r_um"),
    ("time [ms],position", "column 1 'time [ms]', in ms"),
    ("t_s,position (mm)", "column 2 'position (mm)', in mm"),
    ("t_s,r_m", "column 2 'r_m', in m; expected r_um"),
    ("t_msec,r", "column 1 't_msec', in msec"),
    ("t_s,r_um", None), ("T_S,R_UM", None), ("t (s),r (µm)", None), ("time,reference", None),
    ("t,r", None), ("t_s,r_\u03bcm", None),  # the Greek mu, as the micro sign
    ("t_s,r_s", None), ("t_s,r_um_filtered_s", None), ("time_sec,r", None),  # not a length unit
])
def test_a_csv_header_naming_other_units_is_refused(tmp_path, header, refused):
    """The table is read in seconds and micrometres whatever its header says: a header that
    names another unit (``t_ms``: a trajectory in milliseconds ran 1000 times too slowly,
    silently) is refused naming the column; a header of no unit or of these is skipped."""
    path = tmp_path / "ref.csv"
    path.write_text(f"{header}\n0,0\n1,5\n", encoding="utf-8")
    if refused is None:
        assert signals.read_reference_csv(path, "s.toml: reference.path") == ((0.0, 1.0),
                                                                             (0.0, 5.0))
        return
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "s.toml: reference.path")
    assert str(info.value).startswith(f"{path}: row 1 names ") and refused in str(info.value)
    assert str(info.value).endswith("(the table is read in seconds and micrometres: convert the "
                                    "column) (s.toml: reference.path)")


@pytest.mark.parametrize("header", ["r_um,t_s", "position_um,time_s", "r, Time",
                                    "ref,time [s]", "r_um,t_ms"])
def test_a_csv_header_naming_the_time_second_is_refused(tmp_path, header):
    """The first column is read as the time whatever the header says: a table written r_um,
    t_s ran with its columns swapped, silently where both increase (this one's times ran to
    10 s, and the run followed the reference's values as times)."""
    path = tmp_path / "ref.csv"
    path.write_text(f"{header}\n0,0\n5,0.1\n10,1\n", encoding="utf-8")
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "s.toml: reference.path")
    second = header.split(",")[1].strip()
    assert str(info.value) == (
        f"{path}: row 1 names column 2 {second!r}, a time; expected the columns t_s, r_um in "
        "that order (the first column is read as the time: swap the columns) "
        "(s.toml: reference.path)")


@pytest.mark.parametrize("header, names", [
    ("x,t_s,extra", "3 columns ('x', 't_s', 'extra')"),
    ("t_s,r_um,", "3 columns ('t_s', 'r_um', '')"),
    ("reference", "1 column ('reference')"),
])
def test_a_csv_header_of_other_than_two_names_is_refused(tmp_path, header, names):
    """The rows are read as t_s, r_um whatever the header names: x,t_s,extra over rows of two
    values was skipped silently, and the table ran as if its header said t_s, r_um."""
    path = tmp_path / "ref.csv"
    path.write_text(f"{header}\n0,0\n5,0.1\n", encoding="utf-8")
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "s.toml: reference.path")
    assert str(info.value) == (f"{path}: row 1 names {names}, expected 2 (t_s, r_um) "
                               "(s.toml: reference.path)")


@pytest.mark.parametrize("text, refused", [
    ("t_s,r_um\n0\t0\n0.1\t5\n",
     "row 2 has 1 values, expected 2 (t_s, r_um; the row holds a tab: the separator is a comma)"),
    ("t_s,r_um\n0;0\n0.1;5\n",
     "row 2 has 1 values, expected 2 (t_s, r_um; the row holds a ';': the separator is a comma)"),
    ("t_s\tr_um\n0\t0\n0.1\t5\n", "row 1 names 1 column ('t_s\\tr_um'), expected 2 "
     "(t_s, r_um; the row holds a tab: the separator is a comma)"),
    ("0;0\n0.1;5\n", "row 1 names 1 column ('0;0'), expected 2 "
     "(t_s, r_um; the row holds a ';': the separator is a comma)"),
    ("t_s,r_um\n0;0,5\n0.1;1,0\n", "row 2: '0;0' is not a finite number (gap or bad value; "
     "expected t_s, r_um; the row holds a ';': the separator is a comma)"),  # decimal commas
    ("t_s,r_um\n0,0,1\n0.1,5\n", "row 2 has 3 values, expected 2 (t_s, r_um)"),  # no hint
])
def test_a_csv_separated_by_tabs_or_semicolons_is_refused_with_a_hint(tmp_path, text, refused):
    """A tab- or ';'-separated table is read as one value a row: the refusal said only "row 2
    has 1 values, expected 2"; it now says the separator is a comma."""
    path = tmp_path / "ref.csv"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "s.toml: reference.path")
    assert str(info.value) == f"{path}: {refused} (s.toml: reference.path)"


def test_a_csv_of_uneven_breakpoints_is_a_piecewise_linear_reference(tmp_path):
    """Rows need not be evenly spaced (it used to be refused as a "gap" longer than twice the
    median interval): 0,0 1,5 2,5 6,0 ramps up in 1 s, holds 1 s, ramps down over 4 s."""
    path = tmp_path / "ref.csv"
    path.write_text("0,0\n1,5\n2,5\n6,0\n")
    t, r = signals.read_reference_csv(path, "test")
    assert t == (0.0, 1.0, 2.0, 6.0) and r == (0.0, 5.0, 5.0, 0.0)
    table = signals.CsvTable(path="ref.csv", resolved=path, t_s=t, r_um=r)
    np.testing.assert_allclose(table.samples(np.array([0.5, 1.5, 4.0, 5.5, 7.0])),
                               [2.5, 5.0, 2.5, 0.625, 0.0])


@pytest.mark.parametrize("text, fragment", [
    ("t_s,r_um\n0,0\n1,\n2,1\n", "row 3"),
    ("0,0\n2,1\n1,1\n", "increase strictly; row 3 does not"),
    ("t_s,r_um\n0,0\n1,1\n1,2\n", "increase strictly; row 4 does not"),  # the header is row 1
    ("0.5,0\n1,1\n", "first time"),
    ("0,0\n", "at least 2 rows"),
    ("0,0,1\n1,1,1\n", "expected 2"),
    ("0,0\n1,nan\n", "not a finite number"),
])
def test_bad_csv_is_refused_naming_the_file(tmp_path, text, fragment):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(UserError) as info:
        signals.read_reference_csv(path, "scenario.toml: reference.path")
    assert str(path) in str(info.value) and fragment in str(info.value)


def test_binary_dither_is_plus_minus_its_level_balanced_white_and_seeded():
    dither = signals.binary_dither_um(20000, 0.005, seed=3)
    assert set(np.unique(dither)) == {-0.005, 0.005}
    assert abs(dither.mean()) < 4 * 0.005 / math.sqrt(dither.size)  # zero mean within 4 sigma
    lag_one = np.corrcoef(dither[:-1], dither[1:])[0, 1]
    assert abs(lag_one) < 4 / math.sqrt(dither.size)  # a new level every sample: white
    assert np.array_equal(dither, signals.binary_dither_um(20000, 0.005, seed=3))
    assert not np.array_equal(dither, signals.binary_dither_um(20000, 0.005, seed=4))
    assert not signals.binary_dither_um(10, 0.0, seed=3).any()
