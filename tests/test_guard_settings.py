"""The default guard's settings refuse the values that leave it no guard, as the controller
FMU's guard.* parameters are refused: each message names the setting and what is expected.
The values that run sensibly stay accepted."""

import math

import pytest

from cosim.estimators.guard import GuardSettings, ModelGuard
from cosim.plant.data import load_plant_set

G0 = load_plant_set().nominal
KP, KI = [0.0715, 0.0407, 0.0232], [24.2909, 7.2924, 2.9655]


@pytest.mark.parametrize("settings, words", [
    ({"step_max_log": -0.1}, r"^GuardSettings\.step_max_log = -0\.1: expected a finite number >= 0$"),
    ({"noise_std_um": math.nan}, r"^GuardSettings\.noise_std_um = nan: expected a finite"),
    ({"change_ratio": math.inf}, r"^GuardSettings\.change_ratio = inf: expected a finite"),
    ({"window_rows": 0}, r"^GuardSettings\.window_rows = 0: expected an integer >= 1$"),
    ({"window_rows": 2.5}, r"^GuardSettings\.window_rows = 2\.5: expected an integer >= 1$"),
    ({"recent_halvings": -1}, r"^GuardSettings\.recent_halvings = -1: expected an integer >= 0$"),
    ({"envelope_factor": 1.0}, r"^GuardSettings\.envelope_factor = 1\.0: expected > 1 "),
    ({"envelope_factor": 1.001}, r"^GuardSettings\.envelope_factor = 1\.001 with min_change_log "
                                 r"= 0\.002: an estimate inside the envelope"),
    ({"step_max_log": 0.0}, r"^GuardSettings\.step_max_log = 0: expected > 0 "),
    ({"step_max_log_b1": 0.0}, r"^GuardSettings\.step_max_log_b1 = 0: expected > 0 "),
    ({"min_change_log": 0.1}, r"^GuardSettings\.min_change_log = 0\.1 with step_max_log = 0\.1, "
                              r"step_max_log_b1 = 0\.05: .* \(expected min_change_log < 0\.1\)$"),
    ({"closed_loop_radius_max": 1.5}, r"^GuardSettings\.closed_loop_radius_max = 1\.5: expected "
                                      r"0 < radius <= 1 "),
    ({"closed_loop_radius_max": 0.0}, r"^GuardSettings\.closed_loop_radius_max = 0\.0: expected"),
    ({"lowpass_rad_s": 0.0}, r"^GuardSettings\.lowpass_rad_s = 0: expected > 0 "),
])
def test_a_setting_that_leaves_no_guard_is_refused(settings, words):
    with pytest.raises(ValueError, match=words):
        GuardSettings(**settings)


def test_an_evidence_floor_of_zero_is_refused_when_the_guard_is_made():
    """No equation error and no noise: the floor is 0 and any better fit, the noise's
    included, would pass (the floor needs the sample time: the guard checks it)."""
    settings = GuardSettings(equation_error_std_um=0.0, noise_std_um=0.0)
    with pytest.raises(ValueError, match=r"^GuardSettings\.equation_error_std_um = 0\.0 um with "
                                         r"noise_std_um = 0\.0 um: the evidence floor"):
        ModelGuard(G0, KP, KI, 1e-3, settings)


@pytest.mark.parametrize("settings", [
    {}, {"closed_loop_radius_max": 1.0}, {"window_rows": 1}, {"recent_halvings": 0},
    {"min_change_log": 0.0}, {"step_max_log": 10.0, "step_max_log_b1": 10.0},
    {"envelope_factor": 1.003}, {"envelope_factor": 1e6}, {"noise_std_um": 2e-3},
    {"equation_error_std_um": 0.0, "noise_std_um": 2e-3}, {"change_ratio": 0.0},
    {"envelope_factor": 4.0, "step_max_log": 2.0},
])
def test_settings_that_run_sensibly_are_taken(settings):
    """Taken (the controller FMU runs each of them: measured when its guard.* checks were
    written); G0 handed to a fresh guard is no update (with min_change_log = 0 every estimate
    counts as a change, and the window, empty, supports none: a refusal)."""
    guard = ModelGuard(G0, KP, KI, 1e-3, GuardSettings(**settings))
    assert guard.accept(G0) is None
    assert guard.rejected_count == (1 if settings.get("min_change_log") == 0.0 else 0)
