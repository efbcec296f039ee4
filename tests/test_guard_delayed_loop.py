"""The guard's bank check on the loop the master runs: with ``coupling = "delayed"`` and no
``delay_compensation`` the plant gets v a sample late, and the adapted bank's poles are those of
that loop (a quartic), not the direct loop's cubic.

The case: a plants file with the shipped G0 whose one plant, with the schema's scales
(b1, a1 x0.5; b0, a0 x2), is G0 with b1, a1 x0.425 and b0, a0 x2.35 (a lightly damped pair).
The bank adapted to it is stable on the direct loop (fast PI 0.958) and unstable on the delayed
one (1.007): before the check used the delayed loop, the oracle's square run accepted 37 models
whose adapted bank lies beyond 0.99 on the loop it ran (up to 0.992), the direct check saying
0.982 at most.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from cosim.design.adaptation import adapt_pi
from cosim.design.inputs import load_design_inputs
from cosim.design.robustness import sampled_closed_loop_poles
from cosim.estimators.guard import (GuardSettings, ModelGuard, bank_pole_radius,
                                    bank_within_radius, discrete_char_poly, quartic_roots_within)
from cosim.plant.data import PlantModel, load_plant_set

T_S = 1e-3
G0 = load_plant_set().nominal
KP, KI = load_design_inputs().published_bank()
FAR_PLANTS = """[nominal]
name = "G0"
num = [148.9, 3.2e5]
den = [1.0, 521.3, 4.5e4]

[[identified]]
name = "G1"
num = [126.565, 376470.588]
den = [1.0, 443.105, 52941.176]
"""
FAR_SCALES = {"plant.b1_scale": 0.5, "plant.b0_scale": 2.0, "plant.a1_scale": 0.5,
              "plant.a0_scale": 2.0}


def _scaled(b: float, a: float) -> PlantModel:
    """G0 with b1, a1 times ``b`` and b0, a0 divided by it (``a`` the same for the poles)."""
    return PlantModel("far", G0.b1 * b, G0.b0 / b, G0.a1 * a, G0.a0 / a)


def _adapted(model):
    gains = [adapt_pi(p, i, G0, model) for p, i in zip(KP, KI)]
    return [g[0] for g in gains], [g[1] for g in gains]


def _delayed_radius_state_space(plant, kp, ki) -> float:
    """The largest pole magnitude of the delayed loop from its state space (ZOH plant, a state
    holding v(k-1), the PI's integrator), independent of the guard's polynomials."""
    a, b, c, d = scipy.signal.tf2ss(plant.num, plant.den)
    ad, bd, cd, _, _ = scipy.signal.cont2discrete((a, b, c, d), T_S, method="zoh")
    radius = 0.0
    for p, i in zip(kp, ki):
        # states [x, v(k-1), I]: x(k+1) = ad x + bd v(k-1); the master's PI on e = -y (r = 0),
        # v(k) = kp e(k) + I(k), I(k+1) = I(k) + ki T e(k)
        n = ad.shape[0]
        m = np.zeros((n + 2, n + 2))
        m[:n, :n] = ad
        m[:n, n] = bd[:, 0]                           # the plant gets the held v(k-1)
        m[n, :n] = -p * cd[0]                         # v(k) = -kp y(k) + I(k)
        m[n, n + 1] = 1.0
        m[n + 1, :n] = -i * T_S * cd[0]               # I(k+1) = I(k) - ki T y(k)
        m[n + 1, n + 1] = 1.0
        radius = max(radius, float(np.max(np.abs(np.linalg.eigvals(m)))))
    return radius


def test_the_delayed_quartic_has_the_poles_of_python_control_and_of_the_state_space():
    for model in (G0, _scaled(0.41, 0.41), _scaled(0.45, 0.6)):
        kp, ki = _adapted(model)
        for p, i in zip(kp, ki):
            got = np.sort_complex(np.roots(discrete_char_poly(model, p, i, T_S, delay_samples=1)))
            want = np.sort_complex(sampled_closed_loop_poles(model, p, i, T_S, delay_samples=1))
            np.testing.assert_allclose(got, want, atol=1e-9)
        assert bank_pole_radius(model, kp, ki, T_S, 1) == pytest.approx(
            _delayed_radius_state_space(model, kp, ki), abs=1e-9)


def test_schur_cohn_agrees_with_numpy_roots_on_random_quartics():
    rng = np.random.default_rng(11)
    checked = 0
    for _ in range(3000):
        roots = rng.uniform(0.3, 1.1, 4) * np.exp(1j * rng.uniform(0, np.pi, 4))
        roots = np.concatenate([roots[:1].real, roots[1:2].real, roots[2:3], roots[2:3].conj()])
        char = np.real(np.poly(roots)) * rng.uniform(0.5, 2.0)
        for radius in (0.99, 1.0):
            largest = float(np.max(np.abs(roots)))
            if abs(largest - radius) < 1e-9:
                continue
            assert quartic_roots_within(char, radius) == (largest < radius), (roots, radius)
            checked += 1
    assert checked > 5000
    assert not quartic_roots_within([-1.0, 0.1, 0.1, 0.1, 0.01], 1.0)  # leading < 0


def test_the_bank_check_refuses_on_the_delayed_loop_a_bank_unstable_there():
    """G0 with b1, a1 x0.41 and b0, a0 x2.44 (inside the 2.5 envelope), as the model in use
    and the candidate: the bank adapted to it passes the direct loop's check (fast PI 0.962)
    but is unstable on the delayed loop (1.015, python-control and the state space)."""
    far = _scaled(0.41, 0.41)
    kp, ki = _adapted(far)
    direct = max(max(abs(sampled_closed_loop_poles(far, p, i, T_S))) for p, i in zip(kp, ki))
    delayed = max(max(abs(sampled_closed_loop_poles(far, p, i, T_S, 1))) for p, i in zip(kp, ki))
    assert direct < 0.99 < 1.0 < delayed == pytest.approx(_delayed_radius_state_space(far, kp, ki))
    assert bank_within_radius(far, kp, ki, T_S, 0.99)
    assert not bank_within_radius(far, kp, ki, T_S, 0.99, delay_samples=1)
    direct_guard = ModelGuard(G0, KP, KI, T_S)
    delayed_guard = ModelGuard(G0, KP, KI, T_S, GuardSettings(loop_delay_samples=1))
    for guard in (direct_guard, delayed_guard):
        guard.last_good = far
    assert direct_guard._bank_ok(far)
    assert not delayed_guard._bank_ok(far)
    # the nominal bank on G0 passes both (0.976 delayed)
    assert ModelGuard(G0, KP, KI, T_S, GuardSettings(loop_delay_samples=1))._bank_ok(G0)


def test_the_delayed_check_leaves_the_direct_one_as_it_was():
    rng = np.random.default_rng(5)
    for _ in range(200):
        model = PlantModel("m", *(np.array([G0.b1, G0.b0, G0.a1, G0.a0])
                                  * np.exp(rng.uniform(-0.9, 0.9, 4))))
        kp, ki = _adapted(model)
        assert bank_within_radius(model, kp, ki, T_S, 0.99) == bank_within_radius(
            model, kp, ki, T_S, 0.99, delay_samples=0)


@pytest.mark.parametrize("value", [2, -1, True, 0.5])
def test_a_loop_delay_the_check_does_not_know_is_refused(value):
    with pytest.raises(ValueError, match="loop_delay_samples"):
        GuardSettings(loop_delay_samples=value)


@pytest.mark.parametrize("coupling, compensation, delay", [
    ("direct", False, 0), ("delayed", False, 1), ("delayed", True, 0)])
def test_the_scenarios_guard_checks_the_loop_its_coupling_runs(coupling, compensation, delay):
    from cosim.loop.runner import make_guard
    from cosim.loop.scenario import load_scenario, with_overrides
    from cosim.paths import SCENARIOS_DIR

    scenario = with_overrides(load_scenario(SCENARIOS_DIR / "sine2_me_cs.toml"),
                              {"coupling": coupling, "delay_compensation": compensation})
    assert make_guard(scenario, G0).settings.loop_delay_samples == delay


def _far_scenario(tmp_path, configuration, duration_s=None):
    from cosim.drift import load_suite, suite_scenario
    from cosim.loop.scenario import with_overrides

    path = tmp_path / "plants_far.toml"
    path.write_text(FAR_PLANTS, encoding="utf-8")
    overrides = {"plant.kind": "lti", "coupling": "delayed", "plant.plants_file": str(path),
                 "plant.active_index": 1, **FAR_SCALES, "precompensator.enabled": False}
    if duration_s is not None:
        overrides["duration_s"] = duration_s
    return with_overrides(suite_scenario(load_suite(), "poles_complex", "square", configuration),
                          overrides)


def _delayed_radii(result):
    """The adapted bank of each accepted model on the delayed loop, on that model and on the
    model in use before it (python-control)."""
    radii = []
    models = result.models_in_use
    for (_, model), (_, before) in zip(models[1:], models[:-1]):
        kp, ki = _adapted(model)
        radii.append(max(max(abs(sampled_closed_loop_poles(on, p, i, T_S, 1)))
                         for on in (model, before) for p, i in zip(kp, ki)))
    return radii


def test_no_model_the_guard_accepts_puts_the_delayed_loop_beyond_the_radius(tmp_path):
    """The oracle on the far plant, square, delayed coupling: before, 37 of 65 accepted models
    had their adapted bank beyond 0.99 on the delayed loop (up to 0.9920); now none, the
    difference refused as "bank"."""
    from cosim.loop.runner import simulate

    result = simulate(_far_scenario(tmp_path, "oracle", duration_s=15.0))
    radii = _delayed_radii(result)
    assert len(radii) >= 20
    assert max(radii) <= 0.99
    assert result.metrics["refusals"]["bank"] > 0


def test_the_controller_fmu_checks_the_delayed_loop_as_the_python_guard(tmp_path):
    """M.E. (the Kalman filter) on the far plant in the delayed master, inside the controller
    FMU and in Python: the same updates and refusals (bank refusals among them), no accepted
    model beyond 0.99 on the delayed loop."""
    from cosim.interop import controller_fmu as cf
    from cosim.interop.fmu_controller import controller_fmu_model
    from cosim.loop.runner import simulate

    scenario = _far_scenario(tmp_path, "me")
    config = controller_fmu_model(scenario).config
    assert config["DEFAULT_GD_LOOP_DELAY"] == 1
    python, fmu = simulate(scenario), simulate(scenario, controller_kind="fmu")
    assert python.metrics["refusals"]["bank"] > 0
    for key in ("model_updates", "rejected_estimates"):
        assert fmu.metrics[key] == python.metrics[key], key
    assert [k for k, _ in fmu.models_in_use] == [k for k, _ in python.models_in_use]
    assert max(_delayed_radii(fmu)) <= 0.99
    assert np.max(np.abs(python.timeseries["y_um"] - fmu.timeseries["y_um"])) <= 1e-6
    # an exported FMU meets a master that applies v a step late unless it compensates
    for compensation, delay in ((False, 1), (True, 0)):
        design = cf.design_from_scenario(scenario, delay_compensation=compensation)
        assert cf.guard_limits(design)["guard.loop_delay_samples"] == delay
