"""The compiled small solvers against their oracles (scipy's nnls, DAQP) and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import nnls as scipy_nnls

from drystone.planning.least_squares import (
    QP_INFEASIBLE,
    QP_OPTIMAL,
    QP_SOFT_VIOLATED,
    constrained_steps,
    nnls,
    quadratic_program,
)
from drystone.planning.registration import _STEP_SETTINGS, RegistrationConfig, _qp, _step


def random_least_squares(rng, n_variables):
    """A positive semi-definite objective of a least-squares fit, sometimes rank-deficient (as a
    stone whose matched foot points all share one normal)."""
    J = rng.normal(size=(int(rng.integers(1, 40)), n_variables)) * rng.choice([1e-2, 1.0, 10.0])
    if rng.random() < 0.2:
        J[:, :2] = 0.0
    H = J.T @ J + 1e-9 * np.eye(n_variables)
    return H, J.T @ rng.normal(size=len(J)) * 0.1


@pytest.mark.parametrize("seed", range(4))
def test_nnls_reaches_scipys_residual_on_random_and_equilibrium_like_problems(seed):
    rng = np.random.default_rng(seed)
    for _ in range(200):
        n = int(rng.integers(1, 200))
        columns = rng.normal(size=(n, 6))
        b = rng.normal(size=6)
        if rng.random() < 0.5:  # pyramid edges push up; the weight is to be balanced
            columns[:, 2] = np.abs(columns[:, 2])
            b = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
        x = nnls(columns, b, 30 * n)
        reference = scipy_nnls(columns.T, b, maxiter=30 * n)[0]
        assert x.min() >= 0.0
        assert np.linalg.norm(columns.T @ x - b) <= np.linalg.norm(columns.T @ reference - b) + 1e-9


def test_nnls_of_a_consistent_nonnegative_system_is_exact():
    columns = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]])
    x = nnls(columns, np.array([2.0, 3.0, 4.0]), 120)
    np.testing.assert_allclose(columns.T @ x, [2.0, 3.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(nnls(columns, np.array([-1.0, -2.0, -3.0]), 120), 0.0)  # the best is x = 0


@pytest.mark.parametrize("seed", range(4))
def test_quadratic_program_matches_daqp_where_the_rows_can_hold(seed):
    rng = np.random.default_rng(seed)
    compared = 0
    for trial in range(300):
        n = 6 if trial % 2 else 4
        H, f = random_least_squares(rng, n)
        k = int(rng.integers(0, 60))
        A, b = rng.normal(size=(k, n)), rng.normal(size=k) * 0.05 + 0.02
        upper = np.array([0.1] * (n - 3) + [0.05] * 3)
        reference, _ = _qp(H, f, A, b, -upper, upper, soft=False)
        x, status = quadratic_program(H, f, A, b, -upper, upper, 0.0)
        if reference is None:
            continue  # DAQP: infeasible; near-degenerate edge cases may differ
        compared += 1
        assert status == QP_OPTIMAL
        np.testing.assert_allclose(x, reference, atol=1e-5)
        assert np.all(A @ x - b <= 1e-5) and np.all(np.abs(x) <= upper)
    assert compared > 40  # the test compares enough problems (about a quarter of them can hold)


def test_contradicting_rows_are_infeasible_hard_and_split_their_violation_soft():
    """x <= -a and x >= a cannot both hold. Soft, both are violated at the optimum of
    1/2 h x^2 + f x + w/2 ((x + a)^2 + (a - x)^2): x = -f / (h + 2 w)."""
    a, h, f, w = 0.01, 2.0, np.array([0.5]), 1e3
    A, b = np.array([[1.0], [-1.0]]), np.array([-a, -a])
    bounds = np.array([1.0])
    _, status = quadratic_program(np.array([[h]]), f, A, b, -bounds, bounds, 0.0)
    assert status == QP_INFEASIBLE
    x, status = quadratic_program(np.array([[h]]), f, A, b, -bounds, bounds, w)
    assert status == QP_SOFT_VIOLATED
    np.testing.assert_allclose(x, -f / (h + 2 * w), rtol=1e-6)


def test_the_bounds_hold_where_the_unconstrained_optimum_lies_outside():
    x, status = quadratic_program(np.eye(3), np.array([-5.0, 5.0, 0.1]), np.zeros((0, 3)), np.zeros(0),
                                  np.full(3, -1.0), np.full(3, 1.0), 0.0)
    assert status == QP_OPTIMAL
    np.testing.assert_allclose(x, [1.0, -1.0, -0.1], atol=1e-12)


def test_constrained_steps_of_a_batch_equal_the_reference_step_where_the_rows_can_hold():
    """The compiled batch (constraint generation, the forced rotation about omega) gives the
    steps of registration._step with DAQP, candidate by candidate."""
    rng = np.random.default_rng(7)
    config = RegistrationConfig()
    batch = 40
    H, f, A, b, points, counts, axes, has_axis = [], [], [], [], [], [], [], []
    for _ in range(batch):
        Hj, fj = random_least_squares(rng, 6)
        k = int(rng.integers(0, 80))
        H.append(Hj), f.append(fj), counts.append(k)
        A.append(rng.normal(size=(k, 6))), b.append(np.abs(rng.normal(size=k)) * 0.05 + 0.002)
        points.append(rng.normal(size=(k, 3)))
        axis = rng.normal(size=3)
        axes.append(axis / np.linalg.norm(axis)), has_axis.append(rng.random() < 0.4)
    bounds = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    phi, step_m = np.full(batch, 0.05), np.full(batch, config.max_step_m)
    steps, failed = constrained_steps(np.array(H), np.array(f), np.concatenate(A), np.concatenate(b), np.concatenate(points),
                                      bounds, np.array(axes), np.array(has_axis), phi, step_m, config.max_step_rad,
                                      **_STEP_SETTINGS)
    assert not failed.any()
    for j in range(batch):
        reference = _step(H[j], f[j], A[j], b[j], points[j], axes[j] if has_axis[j] else None, phi[j], step_m[j], config)
        np.testing.assert_allclose(steps[j], reference, atol=1e-5)
