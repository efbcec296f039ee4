"""The estimation dither: added to the reference the loop follows, never to the scored one."""

import numpy as np
import pytest

from cosim.errors import UserError
from cosim.interop.controller_fmu import design_from_scenario
from cosim.loop.runner import simulate
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.loop.signals import binary_dither_um
from cosim.paths import SCENARIOS_DIR

LEVEL_UM = 0.005


@pytest.fixture(scope="module")
def sine_me():
    return with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                          {"plant.kind": "lti", "duration_s": 0.5, "outputs.plot": False})


def test_the_loop_follows_r_plus_dither_and_is_scored_against_r(sine_me):
    plain = simulate(sine_me)
    dithered = simulate(with_overrides(sine_me, {"estimation.dither_um": LEVEL_UM,
                                                 "estimation.dither_seed": 5}))
    ts, ts0 = dithered.timeseries, plain.timeseries
    assert np.array_equal(ts["r_um"], ts0["r_um"])  # the scored reference has no dither
    lookahead = sine_me.control.horizon_samples  # the reference runs this far past the end
    expected = binary_dither_um(ts["r_um"].size + lookahead, LEVEL_UM, 5)[:ts["r_um"].size]
    np.testing.assert_allclose(ts["r_filtered_um"] - ts["r_um"], expected, atol=1e-12)
    assert not np.array_equal(ts["y_um"], ts0["y_um"])  # the loop really followed it
    error = ts["r_um"] - ts["y_true_um"]
    assert dithered.metrics["rmse_um"] == pytest.approx(np.sqrt(np.mean(error**2)), rel=1e-9)


def test_the_dither_seed_defaults_to_the_scenario_seed(sine_me):
    scenario = with_overrides(sine_me, {"estimation.dither_um": LEVEL_UM, "seed": 11})
    assert scenario.dither_seed == 11
    assert with_overrides(scenario, {"estimation.dither_seed": 2}).dither_seed == 2


def test_without_estimation_the_dither_is_not_added(sine_me):
    off = with_overrides(sine_me, {"estimation.enabled": False,
                                   "estimation.dither_um": LEVEL_UM})
    ts = simulate(off).timeseries
    assert np.array_equal(ts["r_filtered_um"], ts["r_um"])


def test_a_negative_or_huge_dither_is_refused_naming_the_key(sine_me):
    for bad in (-1e-3, 2.0):
        with pytest.raises(UserError, match="estimation.dither_um"):
            with_overrides(sine_me, {"estimation.dither_um": bad})


def test_the_controller_fmu_refuses_a_dither():
    shipped = load_scenario(SCENARIOS_DIR / "square_me_cs.toml")
    with pytest.raises(UserError, match="estimation.dither_um"):
        design_from_scenario(with_overrides(shipped, {"estimation.dither_um": LEVEL_UM}))
