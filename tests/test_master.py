"""The master: FMU == in-process plant, coupling orders, estimator faults, divergence."""

import numpy as np
import pytest

from cosim.plant.interface import PlantConfig
from cosim.loop.controllers import FixedPI, PIBank
from cosim.estimators.guard import EstimateGuard
from cosim.loop.master import run_master
from cosim.plant.lti import LtiPlant
from cosim.plant.data import PlantModel, load_plant_set
from cosim.loop.scenario import load_scenario, with_overrides
from cosim.paths import SCENARIOS_DIR
from cosim.loop.runner import simulate
from cosim.loop.signals import Square
from cosim.loop.supervisor import Supervisor

KP = [0.0715, 0.0407, 0.0232]
KI = [24.2909, 7.2924, 2.9655]
T = 1e-3
PLANTS = load_plant_set()


def _config(**kw):
    return PlantConfig(plants=PLANTS.identified, switch_period_s=0.5, switch_seed=3, **kw)


def _reference(steps, lookahead=20):
    return Square().samples(np.arange(steps + lookahead) * T)


@pytest.mark.slow
def test_master_with_the_fmu_plant_equals_the_lti_plant():
    base = with_overrides(load_scenario(SCENARIOS_DIR / "square_cs.toml"),
                          {"duration_s": 2.5, "plant.noise_std_um": 0.002})
    fmu = simulate(base)
    lti = simulate(with_overrides(base, {"plant.kind": "lti"}))
    assert fmu.complete and lti.complete
    for key in ("y_um", "y_true_um", "v_volt"):
        np.testing.assert_allclose(fmu.timeseries[key], lti.timeseries[key], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(fmu.timeseries["controller"], lti.timeseries["controller"])
    np.testing.assert_array_equal(fmu.timeseries["plant_index"], lti.timeseries["plant_index"])


@pytest.mark.parametrize("coupling, lag", [("direct", 0), ("delayed", 1)])
def test_coupling_orders_against_a_hand_written_loop(coupling, lag):
    steps = 2500
    r = _reference(steps, 0)
    rec = run_master(LtiPlant(_config()), FixedPI(KP, KI, 0, T), r, sample_time_s=T,
                     steps=steps, model=PLANTS.nominal, coupling=coupling)
    plant, bank = LtiPlant(_config()), PIBank(KP, KI, T)
    queue = [0.0] * lag
    y = []
    for k in range(steps):
        y.append(plant.read().y_um)
        queue.append(bank.step(0, r[k] - y[-1]))
        plant.step(queue.pop(0), T)
    np.testing.assert_array_equal(rec.y_um, y)
    assert rec.complete and rec.steps_done == steps


class _FlakyEstimator:
    """Returns a plausible model, then raises from sample 200 on, then an unstable model."""

    def __init__(self):
        self.k = 0
        self.good = PlantModel("G_est", 149.4, 3.3e5, 524.5, 4.5e4)

    def update(self, y_um, v_volt):
        self.k += 1
        if self.k < 200:
            return self.good
        if self.k < 400:
            raise RuntimeError("estimator broke")
        return PlantModel("bad", 149.0, 3.2e5, -10.0, 4.5e4)

    def reset(self):
        self.k = 0


def test_estimator_faults_keep_the_last_good_model_and_are_counted():
    steps = 1000
    sup = Supervisor(KP, KI, T, PLANTS.nominal)
    guard = EstimateGuard(PLANTS.nominal, 0.3)
    rec = run_master(LtiPlant(_config()), sup, _reference(steps), sample_time_s=T, steps=steps,
                     model=PLANTS.nominal, estimator=_FlakyEstimator(), guard=guard,
                     update_period_samples=10)
    assert rec.complete and rec.steps_done == steps
    assert rec.estimator_failures == 200
    assert "estimator broke" in rec.first_estimator_error
    assert rec.rejected_estimates == guard.rejected_count == 60  # samples 400..999, every 10th
    assert sup.model.name == "G_est" and rec.model_updates == 19  # k = 10, 20, ..., 190
    # the recorded predictor model is the good estimate from its first update on
    p1, p2, z, k = PLANTS.nominal.poles_zero_gain()
    assert rec.model_columns[0, 3] == k
    np.testing.assert_allclose(rec.model_columns[-1, :4], sup.model.poles_zero_gain())
    assert tuple(rec.model_columns[-1, 4:]) == (sup.model.a1, sup.model.a0)


def test_a_diverged_runs_last_row_names_the_pi_in_use():
    """The row a divergence stops at (its y read, no command computed) carries the PI in use,
    not controller 0: a fixed medium PI that diverges makes no switch."""
    steps = 3000
    unstable = FixedPI([0, -0.5, 0], [0, -50.0, 0], 1, T)  # the medium one, positive feedback
    rec = run_master(LtiPlant(_config()), unstable, _reference(steps, 0), sample_time_s=T,
                     steps=steps, model=PLANTS.nominal, divergence_limit_um=200.0)
    assert not rec.complete and rec.steps_done < steps
    assert np.all(rec.controller == 1)


def test_diverging_run_stops_and_keeps_its_data():
    steps = 3000
    unstable = FixedPI([-0.5, 0, 0], [-50.0, 0, 0], 0, T)  # positive feedback
    rec = run_master(LtiPlant(_config()), unstable, _reference(steps, 0), sample_time_s=T,
                     steps=steps, model=PLANTS.nominal, divergence_limit_um=200.0)
    assert not rec.complete and "diverged" in rec.message
    assert 1500 < rec.steps_done < steps and rec.y_um.shape == (rec.steps_done,)
    assert abs(rec.y_um[-1]) > 200.0 and np.all(np.abs(rec.y_um[:-1]) <= 200.0)
