"""The Python API as a first-time user meets it: shipped names, reused estimators, overrides of
every kind, scenarios built by hand, and wrong argument types (each refused with a message
naming the argument, never a traceback from deep inside)."""

from __future__ import annotations

import dataclasses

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
    assert load_scenario("square_cs").duration_s != 1.0  # the bare name: the shipped one, as cosim run


def test_a_name_that_matches_nothing_lists_the_shipped_ones(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UserError, match=r"no_such: no such scenario file .*shipped: .*square_cs"):
        load_scenario("no_such")
    with pytest.raises(UserError, match=r"no such sweep file .*shipped: .*monte_carlo"):
        load_sweep("no_such")
