"""The one table of estimators: name -> factory, its file, the sample time it was built for.

The scenario schema (``[estimation] estimator``), the runner, ``cosim report --estimator`` and
the controller-FMU export all read this table; nothing else lists estimator names.

Each factory takes keyword options (those it does not use are ignored; :func:`make_estimator`
refuses one that none takes, :data:`OPTIONS`):
``nominal`` (G0), ``plant`` (the plant being run, for the oracle), ``update_period_samples``,
``sample_time_s`` (the loop's T, s: the estimators built for any T map their estimate with it;
a file built for one T was checked against the scenario's when it was loaded),
``noise_std_um`` (the sensor noise the estimator assumes: the scenario's
``estimation.noise_std_um``, else its plant's), ``declared_noise_std_um`` (the scenario's
``estimation.noise_std_um`` itself, None when unset: the least-squares files and the native
XGBoost hybrid compensate their own constant unless a scenario declares a noise), ``path``
(another file), ``v_lag_samples`` (the feeding convention: 1, the default,
``update(y(t_k), v(t_k-1))``; 0, a complete row ``update(y(t_k), v(t_k))``, as the master feeds
under delay compensation).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from cosim.errors import UserError
from cosim.paths import MODELS_DIR

__all__ = [
    "DEFAULT_ESTIMATOR", "ESTIMATOR_NAMES", "EstimatorEntry", "KALMAN_ONNX", "KALMAN_XGB_ONNX",
    "OPTIONS", "REGISTRY",
    "entry", "make_estimator",
]

DEFAULT_ESTIMATOR = "kalman"
KALMAN_ONNX = MODELS_DIR / "estimator_kalman.onnx"
KALMAN_XGB_ONNX = MODELS_DIR / "estimator_kalman_xgb.onnx"


@dataclass(frozen=True)
class EstimatorEntry:
    """One estimator of the table.

    Attributes
    ----------
    name : str
        What ``[estimation] estimator`` names.
    factory : callable
        ``factory(**options) -> Estimator``.
    file : Path or None
        The model file it runs (None: nothing to load).
    sample_time_s : float or None
        The loop sample time it was built for (None: any).
    description : str
    controller_fmu : bool
        Implemented in C by the controller FMU (``cosim export controller-fmu``).
    needs_plant : bool
        Reads the plant itself (the oracle).
    """

    name: str
    factory: Callable
    file: Path | None
    sample_time_s: float | None
    description: str
    controller_fmu: bool = False
    needs_plant: bool = False


def _kalman(path=None, noise_std_um=None, v_lag_samples=1, **_):
    from cosim.estimators.kalman import KalmanEstimator

    return KalmanEstimator(KALMAN_ONNX if path is None else path, noise_std_um=noise_std_um,
                           v_lag_samples=v_lag_samples)


def _kalman_xgb(path=None, noise_std_um=None, v_lag_samples=1, **_):
    from cosim.estimators.kalman_xgb import KalmanXgbEstimator

    return KalmanXgbEstimator(KALMAN_ONNX, KALMAN_XGB_ONNX if path is None else path,
                              noise_std_um=noise_std_um, v_lag_samples=v_lag_samples)


def _kalman_reference(nominal=None, noise_std_um=None, sample_time_s=1e-3, v_lag_samples=1, **_):
    from cosim.estimators.kalman import KalmanReference
    from cosim.plant.data import load_plant_set

    return KalmanReference(nominal or load_plant_set().nominal, sample_time_s,
                           noise_std_um=noise_std_um or 0.0, v_lag_samples=v_lag_samples)


def _oracle(plant=None, update_period_samples=10, v_lag_samples=1, **_):
    from cosim.estimators.oracle import OracleEstimator

    if plant is None:
        raise UserError("estimator 'oracle' reads the plant: it runs only inside a simulation")
    return OracleEstimator(plant, update_period_samples, v_lag_samples=v_lag_samples)


def _onnx_file(default: Path):
    def factory(path=None, declared_noise_std_um=None, update_period_samples=10,
                v_lag_samples=1, **_):
        from cosim.estimators.runtime import OnnxEstimator

        return OnnxEstimator(default if path is None else path,
                             noise_std_um=declared_noise_std_um,
                             update_period_samples=update_period_samples,
                             v_lag_samples=v_lag_samples)
    return factory


def _xgb(path=None, declared_noise_std_um=None, update_period_samples=10, v_lag_samples=1,
         **_):
    """The hybrid bundle natively: its least squares compensate the declared noise, else the
    bundle's own, as its ONNX export ``onnx-xgb`` does (:func:`_onnx_file`)."""
    from cosim.estimators.runtime import HYBRID_JSON, XgbEstimator

    return XgbEstimator(HYBRID_JSON if path is None else path, noise_std_um=declared_noise_std_um,
                        update_period_samples=update_period_samples, v_lag_samples=v_lag_samples)


def _recursive(instrumental: bool):
    def factory(sample_time_s=1e-3, update_period_samples=10, v_lag_samples=1, **_):
        from cosim.estimators.runtime import IvEstimator, RlsEstimator

        kind = IvEstimator if instrumental else RlsEstimator
        return kind(sample_time_s=sample_time_s, update_period_samples=update_period_samples,
                    v_lag_samples=v_lag_samples)
    return factory


def _nominal(nominal=None, v_lag_samples=1, **_):
    from cosim.estimators.runtime import NominalEstimator

    return NominalEstimator(nominal, v_lag_samples=v_lag_samples)


_ENTRIES = (
    EstimatorEntry("kalman", _kalman, KALMAN_ONNX, 1e-3,
                   "default: Kalman filter on log(b1, b0, a1, a0), one ONNX block update per "
                   "10 samples", controller_fmu=True),
    EstimatorEntry("kalman_xgb", _kalman_xgb, KALMAN_XGB_ONNX, 1e-3,
                   "the Kalman filter plus an XGBoost correction of its estimate after every "
                   "block, trained on closed-loop windows (ONNX; cosim train --kalman-xgb)"),
    EstimatorEntry("kalman-numpy", _kalman_reference, None, None,
                   "the same filter in float64 numpy (the graph's reference)"),
    EstimatorEntry("oracle", _oracle, None, None,
                   "the true active plant read from the plant (what estimation could buy)",
                   needs_plant=True),
    EstimatorEntry("onnx", _onnx_file(MODELS_DIR / "estimator.onnx"), MODELS_DIR / "estimator.onnx",
                   1e-3, "windowed bias-compensated least squares, L = 1000 (ONNX contract)",
                   controller_fmu=True),
    EstimatorEntry("onnx-xgb", _onnx_file(MODELS_DIR / "estimator_xgb.onnx"),
                   MODELS_DIR / "estimator_xgb.onnx", 1e-3,
                   "least squares + XGBoost residual trees (ONNX)"),
    EstimatorEntry("onnx-paper", _onnx_file(MODELS_DIR / "estimator_paper.onnx"),
                   MODELS_DIR / "estimator_paper.onnx", 1e-3, "the study's XGBoost recipe (ONNX)"),
    EstimatorEntry("xgb", _xgb, MODELS_DIR / "estimator_hybrid_xgb.json", 1e-3,
                   "the hybrid through native XGBoost"),
    EstimatorEntry("rls", _recursive(False), None, None, "recursive least squares, forgetting 0.999"),
    EstimatorEntry("iv", _recursive(True), None, None, "recursive instrumental variables"),
    EstimatorEntry("nominal", _nominal, None, None, "always G0"),
)

REGISTRY: dict[str, EstimatorEntry] = {entry.name: entry for entry in _ENTRIES}
ESTIMATOR_NAMES: tuple[str, ...] = tuple(REGISTRY)


def entry(name: str) -> EstimatorEntry:
    """The table's entry for ``name``; UserError naming the known ones otherwise."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise UserError(f"unknown estimator {name!r}; expected one of "
                        f"{', '.join(ESTIMATOR_NAMES)}") from None


#: The keyword options of :func:`make_estimator` (the module docstring): each estimator takes
#: those it uses and ignores the others, so that one set of options builds any of them.
OPTIONS = ("nominal", "plant", "update_period_samples", "sample_time_s", "noise_std_um",
           "declared_noise_std_um", "path", "v_lag_samples")


def make_estimator(name: str, **options):
    """Build the estimator ``name`` (options as in the module docstring).

    An option that no estimator takes (a misspelt ``noise_stdum``) is refused; one that
    another estimator takes is ignored by one that does not use it.
    """
    unknown = sorted(set(options) - set(OPTIONS))
    if unknown:
        import difflib

        hints = [f"{key!r} (did you mean {close[0]!r}?)" if close else repr(key)
                 for key in unknown for close in [difflib.get_close_matches(key, OPTIONS, 1)]]
        raise UserError(f"make_estimator({name!r}): unknown option(s) {', '.join(hints)}; "
                        f"expected among {', '.join(OPTIONS)}")
    return entry(name).factory(**options)
