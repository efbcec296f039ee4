"""The oracle estimator: the true active plant, read from the plant itself (docs/method.md §5.3).

It answers "what could estimation buy at best?": its model goes through the same guard and the
same adaptation as any estimate, so the difference between oracle M.E. + C.S. and C.S. is what
a perfect estimator would change.  The plant (the FMU or the in-process plant) must offer
``true_model()`` — the FMU's ``plant_index``, that slot's coefficients and its gain drift; the
linear part only (hysteresis and saturation are not a linear model).
"""

from __future__ import annotations

from cosim.errors import UserError
from cosim.plant.data import PlantModel

__all__ = [
    "OracleEstimator",
]


class OracleEstimator:
    """Returns ``plant.true_model()``, read once every ``update_period_samples`` samples.

    Parameters
    ----------
    plant : Plant
        With a ``true_model()`` method (:class:`cosim.fmu.plant.FmuPlant`,
        :class:`cosim.plant.lti.LtiPlant`).
    update_period_samples : int
        How often the plant is read (the master hands estimates on at this period).
    v_lag_samples : {1, 0}
        The feeding convention, as every estimator's: 1 (``update(y(t_k), v(t_k-1))``, read at
        the calls k = 0, P, 2P ..) or 0 (the master one sample ahead, under delay compensation:
        the call of step k serves the hand-on of sample k + 1, so it reads at k + 1 = P, 2P ..).
        Ahead it reads the plant of [t_k, t_k+1], not the one of sample k + 1: after a redraw
        at sample k + 1 its model is one update period late.
    """

    def __init__(self, plant, update_period_samples: int = 10, v_lag_samples: int = 1) -> None:
        if not callable(getattr(plant, "true_model", None)):
            raise UserError(f"the oracle estimator needs a plant with true_model(); "
                            f"{type(plant).__name__} has none")
        self.plant = plant
        self.update_period_samples = int(update_period_samples)
        if v_lag_samples not in (0, 1):
            raise ValueError("v_lag_samples must be 0 (simultaneous) or 1 (last applied)")
        self.v_lag_samples = int(v_lag_samples)
        self.reset()

    def reset(self) -> None:
        self._count = 0
        self._estimate: PlantModel | None = None

    def update(self, y_um: float, v_volt: float) -> PlantModel | None:
        if (self._count + 1 - self.v_lag_samples) % self.update_period_samples == 0:
            self._estimate = self.plant.true_model()
        self._count += 1
        return self._estimate
