"""Ctrl-C and SIGTERM during ``cosim train``'s XGBoost fits.

XGBoost builds its training matrix through ctypes callbacks into Python.  A signal handler
that raises there (Python's Ctrl-C handler, the CLI's SIGTERM handler) raises inside the
callback: ctypes prints "Exception ignored on calling ctypes callback function" with a
traceback and returns to XGBoost, whose native state is then broken.  ``cosim train`` stopped
with a traceback, exit 1, or died of glibc's "corrupted size vs. prev_size" (exit 134) or a
segmentation fault (exit 139) instead of ``cosim: interrupted``, exit 130, the promise of
docs/reliability.md.  Every fit therefore holds an interrupt until it returns, then raises it.

The fits here are stand-ins (no XGBoost needed): each sends the process the signal from
inside ``fit`` and records whether ``fit`` ran to its end.
"""

from __future__ import annotations

import os
import signal
import types

import numpy as np
import pytest

from cosim.estimators import kalman_xgb_training, training


class NativeFit:
    """A regressor whose ``fit`` stands for a native call a signal handler must not enter."""

    def __init__(self, *args, signum, **kwargs):  # noqa: ARG002 - the factories' arguments
        self.signum = signum
        self.finished = False
        self.best_iteration = 0

    def fit(self, x, y, **kwargs):  # noqa: ARG002
        if self.signum is not None:
            os.kill(os.getpid(), self.signum)
        total = 0
        for i in range(1000):  # bytecodes, where a pending handler would run
            total += i
        self.finished = True
        return self

    def predict(self, x, **kwargs):  # noqa: ARG002
        return np.zeros(len(x))


@pytest.fixture(params=[signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def signum(request):
    """The signal, with a handler that raises KeyboardInterrupt as the CLI's do."""
    previous = signal.signal(request.param, signal.default_int_handler)
    try:
        yield request.param
    finally:
        signal.signal(request.param, previous)


def _factory(made, signum):
    def make(*args, **kwargs):
        reg = NativeFit(*args, signum=signum, **kwargs)
        made.append(reg)
        return reg
    return make


def _hybrid_data(monkeypatch) -> None:
    """train_hybrid on eight rows of zeros, one split: no simulation behind it."""
    monkeypatch.setattr(training, "_split_runs", lambda runs, fraction, seed: (None, None))
    arrays = (np.zeros((8, 3), np.float32), np.ones((8, 4)), np.ones((8, 4)), np.ones((8, 4)))
    monkeypatch.setattr(training, "hybrid_training_set", lambda *args, **kwargs: arrays)


def _kalman_runs() -> list[dict]:
    """Four closed-loop runs of zeros in the shape train_correction reads."""
    return [{"features": np.zeros((4, 3)), "x": np.zeros((4, 4)), "truth": np.zeros((4, 4)),
             "p": np.zeros((4, 4, 4))} for _ in range(4)]


def test_an_interrupt_during_a_paper_fit_waits_for_the_fit(monkeypatch, signum):
    made = []
    monkeypatch.setattr(training, "_regressor", _factory(made, signum))
    rows = np.zeros((8, 5), np.float32)
    data = types.SimpleNamespace(x_train=rows, x_valid=rows, y_train=np.zeros((8, 4)),
                                 y_valid=np.zeros((8, 4)))
    with pytest.raises(KeyboardInterrupt):
        training.train_paper(data, 0, {"learning_rate": (0.1,)}, progress=False)
    assert made and all(reg.finished for reg in made)


def test_an_interrupt_during_a_hybrid_fit_waits_for_the_fit(monkeypatch, signum):
    made = []
    monkeypatch.setattr(training, "_hybrid_regressor", _factory(made, signum))
    _hybrid_data(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        training.train_hybrid(None, 100, [0], 1e-3, 0, {}, grid={"max_depth": (2,)})
    assert made and all(reg.finished for reg in made)


def test_an_interrupt_during_a_kalman_xgb_fit_waits_for_the_fit(monkeypatch, signum):
    made = []
    monkeypatch.setattr(kalman_xgb_training, "_regressor", _factory(made, signum))
    with pytest.raises(KeyboardInterrupt):
        kalman_xgb_training.train_correction(_kalman_runs(), 0, max_rounds=2)
    assert made and all(reg.finished for reg in made)


def _final_fit_factory(made, signum):
    """Regressors whose fit signals only when made for a final refit (no early stopping, the
    third argument None): the search's fits before them run undisturbed."""
    def make(seed, rounds, early_stopping, **params):
        reg = NativeFit(seed, rounds, early_stopping,
                        signum=signum if early_stopping is None else None, **params)
        made.append((early_stopping, reg))
        return reg
    return make


def test_an_interrupt_during_a_hybrid_refit_waits_for_the_refit(monkeypatch, signum):
    """The final refits on the chosen rounds hold the interrupt as the search's fits do."""
    made = []
    monkeypatch.setattr(training, "_hybrid_regressor", _final_fit_factory(made, signum))
    _hybrid_data(monkeypatch)
    monkeypatch.setattr(training, "mean_nugap", lambda *args: 0.0)
    with pytest.raises(KeyboardInterrupt):
        training.train_hybrid(None, 100, [0], 1e-3, 0, {}, grid={"max_depth": (2,)})
    # the search's four fits, then the first refit, after which the interrupt is raised
    assert [early_stopping is None for early_stopping, _ in made] == [False] * 4 + [True]
    assert all(reg.finished for _, reg in made)


def test_an_interrupt_during_a_kalman_xgb_refit_waits_for_the_refit(monkeypatch, signum):
    made = []
    monkeypatch.setattr(kalman_xgb_training, "_regressor", _final_fit_factory(made, signum))
    with pytest.raises(KeyboardInterrupt):
        kalman_xgb_training.train_correction(_kalman_runs(), 0, max_rounds=2)
    # the first target's early-stopping fit, then its refit, after which the interrupt is raised
    assert [early_stopping is None for early_stopping, _ in made] == [False, True]
    assert all(reg.finished for _, reg in made)


def test_a_sigint_ignored_from_the_start_stays_ignored():
    """A job started with `&` from a script begins with SIGINT ignored; cosim caught it while a
    fit or a sweep's wait ran (interrupted at 8 s, not at 3 or 20 s). An ignored signal is now
    left ignored, and one that is not ignored is still held and raised after the block."""
    import os
    import signal

    from cosim.files import handled_signals, interrupts_deferred
    from cosim.sweep.executors import _DeferredInterrupt

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        assert handled_signals((signal.SIGINT, signal.SIGTERM)) == (signal.SIGTERM,)
        with interrupts_deferred():
            os.kill(os.getpid(), signal.SIGINT)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        with _DeferredInterrupt() as deferred:
            os.kill(os.getpid(), signal.SIGINT)
            assert not deferred.requested
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        signal.signal(signal.SIGINT, signal.default_int_handler)
        with pytest.raises(KeyboardInterrupt):
            with interrupts_deferred():
                os.kill(os.getpid(), signal.SIGINT)
        with _DeferredInterrupt() as deferred:
            os.kill(os.getpid(), signal.SIGINT)
            assert deferred.requested
    finally:
        signal.signal(signal.SIGINT, previous)
