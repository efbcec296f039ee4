"""The Kalman filter's random walk along the directions a block excites (kalman.informed_walk).

The walk a used block adds is q Pi Pi' with Pi = I P (I P + r)^-1 (I the block's information,
P the covariance before it, r = kalman.WALK_INFORMATION_RATIO).  The tests check it against
independent computations: Pi from an eigendecomposition of I P, whose eigenvalues are the
generalized eigenvalues lambda of I against P^-1, each passed as lambda / (lambda + r).
"""

import numpy as np
import pytest
import scipy.linalg

from cosim.estimators import kalman as kf
from cosim.plant.data import load_plant_set

G0 = load_plant_set().nominal


def _settings():
    return kf.KalmanSettings(G0, 1e-3, noise_std_um=0.002)


def _random_spd(rng, scale):
    a = rng.standard_normal((4, 4))
    return scale * (a @ a.T + 0.1 * np.eye(4))


def test_a_block_that_informs_nothing_walks_nowhere():
    settings = _settings()
    walk = kf.informed_walk(settings, settings.p0, np.zeros((4, 4)))
    assert np.array_equal(walk, np.zeros((4, 4)))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_walk_is_q_pi_pi_t_with_pi_of_eigenvalues_lambda_over_lambda_plus_r(seed):
    """Independently: M = I P diagonalised (numpy's eig), Pi = M (M + r)^-1 = S diag(mu / (mu +
    r)) S^-1, and the walk q Pi Pi'; the eigenvalues mu of I P are the generalized eigenvalues
    lambda of I against P^-1 (scipy's eigh)."""
    rng = np.random.default_rng(seed)
    settings = _settings()
    p = _random_spd(rng, 0.01)
    b = rng.standard_normal((4, 4))
    informed = b @ np.diag([50.0, 5.0, 0.5, 0.05]) @ b.T
    mu, vectors = np.linalg.eig(informed @ p)
    pi = (vectors @ np.diag(mu / (mu + kf.WALK_INFORMATION_RATIO)) @ np.linalg.inv(vectors)).real
    expected = settings.walk_var * pi @ pi.T
    assert np.allclose(kf.informed_walk(settings, p, informed), expected, rtol=1e-9, atol=1e-18)
    lam = scipy.linalg.eigh(informed, np.linalg.inv(p), eigvals_only=True)
    assert np.allclose(np.sort(mu.real), lam, rtol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_direction_the_block_leaves_unexcited_gets_no_walk(seed):
    """A ramp or a tone leaves directions unexcited: I n = 0.  The walk q Pi Pi' has n in its
    null space (Pi' n = (I + r P^-1)^-1 I n = 0), whatever P's correlations."""
    rng = np.random.default_rng(seed)
    settings = _settings()
    p = _random_spd(rng, 0.01)
    b = rng.standard_normal((4, 2))
    informed = 50.0 * b @ b.T
    null = scipy.linalg.null_space(b.T)  # (4, 2)
    walk = kf.informed_walk(settings, p, informed)
    assert np.max(np.abs(walk @ null)) < 1e-12 * settings.walk_var
    assert np.linalg.matrix_rank(walk, tol=1e-9 * settings.walk_var) == 2


def test_a_direction_informed_as_much_as_the_filter_knows_walks_half_its_deviation():
    settings = _settings()
    p = np.diag([0.04, 0.01, 0.09, 0.0025])
    informed = np.zeros((4, 4))
    informed[1, 1] = kf.WALK_INFORMATION_RATIO / p[1, 1]  # lambda = r along b0 alone
    walk = kf.informed_walk(settings, p, informed)
    expected = np.zeros((4, 4))
    expected[1, 1] = settings.walk_var * 0.25
    assert np.allclose(walk, expected, rtol=1e-12, atol=1e-18)


def test_a_direction_informed_far_beyond_what_the_filter_knows_walks_almost_fully():
    settings = _settings()
    p = settings.p0
    informed = 1e9 * np.eye(4)
    assert np.allclose(kf.informed_walk(settings, p, informed), settings.q, rtol=1e-6)


def test_a_used_block_adds_the_informed_walk_and_a_skipped_one_the_whole_walk():
    """block_update takes P + Q for a block it skips (noise alone at rest), and the informed
    walk for one it uses (a 2 Hz excitation): with r = 0 (the whole walk) the same block gives
    another covariance."""
    settings = _settings()
    state = settings.initial_state()
    t = np.arange(10) * 1e-3
    rest = np.column_stack([0.002 * np.random.default_rng(3).standard_normal(10), np.zeros(10)])
    skipped = kf.block_update(settings, state, rest)
    assert np.allclose(skipped[4:20].reshape(4, 4), settings.p0 + settings.q, rtol=0, atol=0)
    moving = np.column_stack([5.0 * np.sin(2 * np.pi * 2 * t), 0.4 * np.sin(2 * np.pi * 2 * t)])
    used = kf.block_update(settings, state, moving)
    # the walk shrank: the covariance after a used block is below the one after P + Q and the
    # same information (the information form with the whole walk, computed here)
    monkey = pytest.MonkeyPatch()
    with monkey.context() as m:  # r = 0: Pi = I, the whole walk in every direction
        m.setattr(kf, "WALK_INFORMATION_RATIO", 0.0)
        whole = kf.block_update(settings, state, moving)
    assert not np.allclose(used[4:20], whole[4:20], rtol=1e-6, atol=0)
