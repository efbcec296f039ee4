"""Faulty estimators: the oracle with a fault, to hold a guard to its promise.

A guard promises that no update moves the controllers' model away from the true plant by more
than the bank's stability margin (:func:`cosim.drift.update_margins`).  These estimators
return what a broken estimator would: each reads the true plant as the oracle does
(``plant.true_model()``) and hands on ``fault(truth, k)``, k the number of samples fed so far.
Run one with ``simulate(scenario, estimator=FaultyEstimator(make_fault(name, G0)))``: the
runner gives it the plant it runs (:meth:`FaultyEstimator.bind_plant`) and the scenario's own
guard judges what it returns.

The faults (:data:`FAULT_NAMES`):

``noise``
    every coefficient times an independent log-normal factor, 20 % std, drawn each sample;
``bias``, ``gross_bias``
    the gain (b1 and b0) 30 % and 100 % high;
``pole_bias``
    a1 x0.6 and a0 x1.6 (poles moved; b1 and b0 kept, so the DC gain b0 / a0 x0.62);
``stale``
    the true plant as it was 400 samples (0.4 s at 1 kHz) ago, G0 before that;
``jumps``
    the redraw's jumps seen by an estimator that gets them wrong: every 500 samples (the
    study's redraw period at 1 kHz) each coefficient is scaled anew by a factor drawn
    uniformly in [0.7, 1.3] (the drift suite's +-30 % redraw scales), held until the next;
``garbage``
    (k, -k, k, k): a negative b0 that grows without bound.
"""

from __future__ import annotations

import numpy as np

from cosim.errors import ArgumentTypeError, ArgumentValueError, UserError
from cosim.plant.data import PlantModel

__all__ = ["FAULT_NAMES", "FaultyEstimator", "make_fault"]

FAULT_NAMES = ("noise", "bias", "gross_bias", "pole_bias", "stale", "jumps", "garbage")
STALE_SAMPLES = 400
JUMP_PERIOD_SAMPLES = 500
JUMP_SCALE_RANGE = (0.7, 1.3)
NOISE_LOG_STD = 0.2


def _scaled(model: PlantModel, factors, name: str) -> PlantModel:
    b1, b0, a1, a0 = factors
    return PlantModel(name, model.b1 * b1, model.b0 * b0, model.a1 * a1, model.a0 * a0)


def _noisy(seed: int):
    rng = np.random.default_rng(seed)
    return lambda m, k: _scaled(m, np.exp(NOISE_LOG_STD * rng.standard_normal(4)), "noisy")


def _stale(nominal: PlantModel):
    kept: dict[int, PlantModel] = {}

    def fault(m, k):
        kept[k] = m
        kept.pop(k - STALE_SAMPLES - 1, None)
        return kept.get(k - STALE_SAMPLES, nominal)
    return fault


def _jumps(seed: int):
    rng = np.random.default_rng(seed)
    factors = [np.ones(4)]

    def fault(m, k):
        if k % JUMP_PERIOD_SAMPLES == 1:
            factors[0] = rng.uniform(*JUMP_SCALE_RANGE, 4)
        return _scaled(m, factors[0], "jumped")
    return fault


def make_fault(name: str, nominal: PlantModel, seed: int = 3):
    """``fault(truth, k) -> PlantModel`` of :data:`FAULT_NAMES` (the module docstring);
    ``nominal`` is what ``stale`` returns before it has a past, ``seed`` feeds the random ones."""
    makers = {
        "noise": lambda: _noisy(seed),
        "bias": lambda: (lambda m, k: _scaled(m, (1.3, 1.3, 1.0, 1.0), "biased")),
        "gross_bias": lambda: (lambda m, k: _scaled(m, (2.0, 2.0, 1.0, 1.0), "biased")),
        "pole_bias": lambda: (lambda m, k: _scaled(m, (1.0, 1.0, 0.6, 1.6), "biased poles")),
        "stale": lambda: _stale(nominal),
        "jumps": lambda: _jumps(seed),
        "garbage": lambda: (lambda m, k: PlantModel("garbage", k, -k, k, k)),
    }
    if name not in makers:
        raise ArgumentValueError(f"make_fault(name={name!r}): expected one of "
                                 f"{', '.join(FAULT_NAMES)}")
    return _Fault(makers[name])


class _Fault:
    """A fault of :func:`make_fault`, ``fault(truth, k) -> PlantModel``, and its builder:
    :meth:`reset` builds it anew (the random ones reseeded, ``stale``'s past cleared), so that
    every run starts from the same fault."""

    def __init__(self, build) -> None:
        self._build = build
        self._fault = build()

    def __call__(self, truth: PlantModel, k: int) -> PlantModel:
        return self._fault(truth, k)

    def reset(self) -> None:
        self._fault = self._build()


class FaultyEstimator:
    """An estimator that hands on ``fault(plant.true_model(), k)`` at every sample.

    Parameters
    ----------
    fault : callable
        ``fault(truth, k) -> PlantModel`` (:func:`make_fault`).
    plant : Plant, optional
        With ``true_model()``; :func:`cosim.loop.runner.simulate` binds the plant it runs
        (:meth:`bind_plant`), in place of one given here.
    """

    v_lag_samples = 1

    def __init__(self, fault, plant=None) -> None:
        if not callable(fault):  # a fault's name: else every update would fail and be counted
            raise ArgumentTypeError(
                f"FaultyEstimator(fault={fault!r}): expected a callable fault(truth, k) -> "
                f"PlantModel (make_fault(name, nominal), name one of {', '.join(FAULT_NAMES)}), "
                f"got {type(fault).__name__}")
        self.fault = fault
        self.plant = plant
        self.k = 0

    def bind_plant(self, plant) -> None:
        self.plant = plant

    def reset(self) -> None:
        """Start again: the count at 0 and the fault rebuilt (when it has a ``reset``, as
        those of :func:`make_fault` have), so that a run after a reset repeats the first."""
        self.k = 0
        if callable(getattr(self.fault, "reset", None)):
            self.fault.reset()

    def update(self, y_um: float, v_volt: float) -> PlantModel:
        if self.plant is None:
            raise UserError("FaultyEstimator: no plant to read the true model from (simulate "
                            "binds the plant it runs; outside it, give FaultyEstimator(fault, "
                            "plant) or call bind_plant(plant))")
        self.k += 1
        return self.fault(self.plant.true_model(), self.k)
