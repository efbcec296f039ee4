"""The ONNX estimator runtime (``cosim.estimators.runtime``) where the other tests did not sit
(hand mutations they let through): the update rule's schedule (an estimate at each multiple of
``update_period_samples`` complete rows once the window is full, also for a period longer than
the window; a reset starts it over), a file loaded with one sensor noise asked for its default, and
the refusals at their bounds (an update period below 1, a negative noise, RLS's forgetting
factor of exactly 1 taken)."""

import numpy as np
import onnx
import pytest

from cosim.estimators import graphs as eg
from cosim.estimators import runtime as es
from cosim.errors import UserError

T = 1e-3
L = 20


@pytest.fixture(scope="module")
def ls_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("ls") / "ls.onnx"
    onnx.save(eg.build_ls_graph(L, T, 1e-3, {"test": True}), path)
    return path


def _counting(estimator):
    """The complete rows at each graph run of ``estimator``."""
    calls = []
    run = estimator._run

    def counted(outputs, feeds):
        calls.append(estimator._history.complete_rows)
        return run(outputs, feeds)

    estimator._run = counted
    return calls


def _feed(estimator, n, start=0):
    estimates = []
    for k in range(start, start + n):
        estimates.append(estimator.update(np.sin(0.3 * k) + 0.01 * k, np.cos(0.2 * k)))
    return estimates


@pytest.mark.parametrize("period, expected", [(7, [21, 28, 35, 42, 49]), (1, list(range(20, 50))),
                                              (50, [50])])
def test_an_estimate_comes_at_each_multiple_of_the_period_once_the_window_is_full(
        ls_file, period, expected):
    """The graph runs when the count of complete rows is a multiple of the update period and
    the window holds L rows: at the samples where the master hands an estimate on, so that the
    estimate is the window just before (tests/test_estimate_phase.py)."""
    estimator = es.OnnxEstimator(ls_file, update_period_samples=period, v_lag_samples=0)
    calls = _counting(estimator)
    n = 75 if period == 50 else 49
    estimates = _feed(estimator, n)
    assert calls == expected
    first = expected[0]
    assert all(e is None for e in estimates[:first - 1]) and estimates[first - 1] is not None
    # between two runs the last estimate is handed on, the same object
    assert estimates[first] is estimates[first - 1] or period == 1
    estimator.reset()
    calls.clear()
    assert estimator.update(1.0, 1.0) is None
    _feed(estimator, n - 1, start=1)
    assert calls == expected  # a reset starts the schedule over


def _windows(n=3, noise=0.02, seed=4):
    rng = np.random.default_rng(seed)
    k = np.arange(L)
    v = np.sin(0.7 * k[None, :] + rng.uniform(0, 3, (n, 1)))
    y = np.cumsum(v, axis=1) * 0.1 + noise * rng.standard_normal((n, L))
    return np.stack([y, v], axis=2).astype(np.float32)


def test_a_file_loaded_with_another_noise_predicts_with_the_noise_each_call_asks_for(ls_file):
    """``predict(noise_std_um=...)`` runs with the noise asked for, also when that is the file's
    own default and the file was loaded with another."""
    default = es.load_onnx_estimator(ls_file)
    other = es.load_onnx_estimator(ls_file, noise_std_um=0.05)
    assert other.noise_std_um == 0.05 and other.noise_std_um_default == default.noise_std_um
    history = _windows()
    a, b = default.predict(history), other.predict(history)
    assert not np.allclose(a, b)  # the noise compensated matters on these windows
    np.testing.assert_array_equal(other.predict(history, noise_std_um=default.noise_std_um), a)
    np.testing.assert_array_equal(other.predict(history, noise_std_um=1e-3), a)
    np.testing.assert_array_equal(default.predict(history, noise_std_um=0.05), b)
    np.testing.assert_array_equal(other.predict(history, noise_std_um=0.05), b)


@pytest.mark.parametrize("period", [0, -3])
def test_an_update_period_below_one_sample_is_refused(ls_file, period):
    with pytest.raises(UserError, match=rf"^update_period_samples = {period}; expected an "
                                        r"integer >= 1$"):
        es.OnnxEstimator(ls_file, update_period_samples=period)
    assert es.OnnxEstimator(ls_file, update_period_samples=1).update_period_samples == 1


def test_a_negative_sensor_noise_is_refused_and_zero_is_taken(ls_file):
    """A negative std would subtract the wrong sign of noise from the Gram."""
    with pytest.raises(UserError, match=r"ls\.onnx: noise_std_um = -0\.01: expected >= 0$"):
        es.load_onnx_estimator(ls_file, noise_std_um=-0.01)
    with pytest.raises(UserError, match=r"noise_std_um = -0\.01: expected >= 0"):
        es.OnnxEstimator(ls_file, noise_std_um=-0.01)
    assert es.checked_noise_std_um(0, "x") == 0.0 and es.checked_noise_std_um(None, "x") is None
    assert es.load_onnx_estimator(ls_file, noise_std_um=0.0).noise_std_um == 0.0


def test_rls_without_forgetting_is_taken_and_a_factor_outside_0_1_is_refused():
    """forgetting = 1 is plain recursive least squares (the range is (0, 1])."""
    assert es.RlsEstimator(forgetting=1.0).forgetting == 1.0
    assert es.IvEstimator(forgetting=1.0).forgetting == 1.0
    for bad in (0.0, 1.0 + 1e-12, -0.5):
        with pytest.raises(UserError, match=rf"forgetting = {bad}; expected a number in \(0, 1\]"):
            es.RlsEstimator(forgetting=bad)
