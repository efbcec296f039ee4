"""What the default estimator does with a stage at rest: sensor noise and nothing else (not a test).

    python benchmarks/bench_kalman_rest.py              # ~2 s
    python benchmarks/bench_kalman_rest.py --seeds 10 --duration 3

The shipped Kalman filter (``models/estimator_kalman.onnx``, run as the loop runs it) is fed a
stage at rest at 0 um: v = 0, y = white sensor noise.  Nothing in these data informs the plant,
so an ideal filter would keep G0.  The filter subtracts the known noise's share from each
block's Gram matrix (bias compensation, ``cosim.estimators.kalman``); over a 10-row block that
share is an expectation, not what the block holds, so a block of noise alone leaves an
indefinite Gram whose fluctuation the filter took as information, until the excitation test
(``cosim.estimators.kalman.EXCITATION_MIN``) skipped such blocks.  Printed, for each case, the
change of every coefficient from G0 after 0.5 s and after ``--duration`` seconds, as the median
and the largest magnitude over the seeds:

* ``matched``: the noise the filter compensates is the noise present (1 nm and 2 nm: what the
  runner hands it, the scenario's ``plant.noise_std_um``);
* ``declared, absent``: the filter told of 1 nm of noise on noiseless data (an
  ``estimation.noise_std_um`` larger than the stage's): the compensation takes what is not there;
* ``not compensated``: 1 nm of noise, the filter told of none.

The guard (``cosim.estimators.guard.ModelGuard``) stands between these estimates and the
controllers: a change needs evidence in its own window of the data, which a stage at rest does
not give.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # this checkout's cosim

COEFFICIENTS = ("b1", "b0", "a1", "a0")
CASES = (("matched, 1 nm", 0.001, 0.001), ("matched, 2 nm", 0.002, 0.002),
         ("declared 1 nm, absent", 0.001, 0.0), ("not compensated, 1 nm", 0.0, 0.001))


def wander(estimator_noise_um: float, data_noise_um: float, seed: int, samples: int,
           checkpoints: tuple[int, ...]) -> list[np.ndarray]:
    """Percent change of (b1, b0, a1, a0) from G0 at each checkpoint (sample counts)."""
    from cosim.estimators.kalman import KalmanEstimator
    from cosim.estimators.registry import KALMAN_ONNX
    from cosim.plant.data import load_plant_set

    g0 = load_plant_set().nominal
    estimator = KalmanEstimator(KALMAN_ONNX, noise_std_um=estimator_noise_um)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(samples):
        model = estimator.update(data_noise_um * rng.standard_normal(), 0.0)
        if k + 1 in checkpoints:
            out.append(np.array([100.0 * (getattr(model, c) / getattr(g0, c) - 1.0)
                                 for c in COEFFICIENTS]))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=5, help="noise seeds per case (5)")
    parser.add_argument("--duration", type=float, default=3.0, help="seconds at rest (3)")
    args = parser.parse_args(argv)
    if args.seeds < 1 or not args.duration >= 0.5:
        from cosim.errors import UserError

        raise UserError("--seeds must be >= 1 and --duration >= 0.5 s")
    samples = int(round(args.duration / 1e-3))
    checkpoints = tuple(sorted({500, samples}))  # 0.5 s and the end (one row when equal)
    print(f"bench_kalman_rest: the shipped Kalman filter on a stage at rest (v = 0, y = noise), "
          f"{args.seeds} seeds; % change from G0 (median / largest magnitude over the seeds)")
    header = f"{'case':<24} {'t':>6}  " + "  ".join(f"{c:>16}" for c in COEFFICIENTS)
    print(header)
    print("-" * len(header))
    for label, estimator_noise, data_noise in CASES:
        runs = [wander(estimator_noise, data_noise, seed, samples, checkpoints)
                for seed in range(1, args.seeds + 1)]
        for j, k in enumerate(checkpoints):
            values = np.array([run[j] for run in runs])
            cells = []
            for c in range(len(COEFFICIENTS)):
                column = values[:, c]
                largest = column[np.argmax(np.abs(column))]
                cells.append(f"{statistics.median(column):+7.1f} / {largest:+6.1f}")
            print(f"{label:<24} {k / 1000:>5.1f}s  " + "  ".join(f"{cell:>16}" for cell in cells))
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_kalman_rest.py"))
