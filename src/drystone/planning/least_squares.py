"""Small least-squares solvers for the planner's inner loops, compiled with numba.

TICR solves two tiny problems per candidate and iteration (paper, Eq. 7-8): the static-equilibrium
test, a non-negative least-squares problem with 6 rows and a few hundred columns, and the
registration step, a quadratic program in 6 (or 4) variables with box bounds and tens to
hundreds of inequality rows. Through scipy's ``nnls`` and DAQP the Python call around each
solve cost more than the solve itself (about 130 us and 55 us a call on the planner benchmark's
seeds): here both are compiled functions, called for a whole batch of candidates at once.

- :func:`nnls`: Lawson and Hanson's active-set NNLS ("Solving Least Squares Problems", 1974,
  ch. 23, algorithm NNLS), the method scipy's ``nnls`` implements (the test oracle).
- :func:`quadratic_program`: min 1/2 x'Hx + f'x subject to A x <= b and lower <= x <= upper, for
  positive semi-definite H (regularised), by the dual active-set method of Goldfarb and Idnani
  (1983), which starts from the unconstrained minimum and adds the most violated constraint at a
  time: few steps, since most of TICR's rows are far from active. With ``soft_weight`` w > 0 the
  rows may be violated at a cost of w / 2 per squared violation, so that where they contradict
  each other their least-squares violation is found; the bounds always hold. This soft cost is
  drystone's (DAQP's soft constraints weigh differently: the two differ where rows contradict).
  DAQP is the test oracle where the rows can hold.
- :func:`constrained_steps` and :func:`nnls_residuals_of_groups`: a whole batch's steps (Eq. 8,
  registration's constraint generation) and equilibrium residuals (Eq. 7) in one call.

Everything is plain loops: numba compiles each numpy call inside a jitted function at a cost of
1-4 s on this machine, and the first run on a machine compiles all of it (about 35 s on 2 cores;
later runs load numba's on-disk cache in about a second). Each compiled call graph stays in this
module: numba's cache does not notice a change in another module that a jitted function calls.
"""

from __future__ import annotations

import numba
import numpy as np

QP_OPTIMAL = 1
"""quadratic_program's status: solved, every row of A x <= b holds."""
QP_SOFT_VIOLATED = 2
"""quadratic_program's status: solved with soft rows, some of them violated."""
QP_INFEASIBLE = 0
"""quadratic_program's status: the hard rows and the bounds contradict each other (x is zeros)."""
QP_UNSOLVED = 3
"""quadratic_program's status: stopped at its iteration cap (degenerate or ill-conditioned; x is
zeros): the caller may hand the problem to a general solver."""

NNLS_ITERATIONS_PER_COLUMN = 30
"""Lawson-Hanson's iterations are capped at this many per column (scipy's default is 3; contact
sets with nearly parallel columns, degenerate, need more). A capped solve returns its last
feasible iterate: the residual may then be larger than the optimum's, never smaller."""

_EPS = float(np.finfo(np.float64).eps)

_CHOLESKY_PIVOT = 1e-10
"""A Cholesky pivot of the passive columns' normal equations is kept at least this fraction of
its diagonal entry (nearly dependent columns). LAPACK's least squares instead would cost 15 s of
numba compilation on the first run, for a case the tests never met."""

_REGULARIZATION = 1e-8
"""quadratic_program adds this times H's largest diagonal entry (at least 1) to H's diagonal."""

_VIOLATION_TOLERANCE = 1e-9
"""The dual active-set method stops once no constraint is violated by more than this."""

_DEGENERATE = 1e-12
"""Relative size below which a step direction or a multiplier's change counts as zero."""

_DUAL_ITERATIONS_PER_ROW = 4
"""Cap on the dual active-set method's steps, per constraint."""

_SOFT_NEWTON_STEPS = 20
"""Cap on the Newton steps over the pieces of the soft rows' cost."""

_FEASIBILITY_TOLERANCE = 1e-5
"""quadratic_program: soft rows violated by more than this count as violated (QP_SOFT_VIOLATED);
far below what TICR resolves (its constraint generation adds rows violated by more than 1e-4 m)."""


@numba.njit(cache=True)
def nnls(columns: np.ndarray, b: np.ndarray, max_iterations: int) -> np.ndarray:  # pragma: no cover - compiled
    """argmin |A x - b| with x >= 0 for A = columns.T.

    Args:
        columns: (n, m) float64, C order: A's columns as rows.
        b: (m,) float64.
        max_iterations: cap on the inner iterations (:data:`NNLS_ITERATIONS_PER_COLUMN` x n).

    Returns:
        (n,) x >= 0.
    """
    n, m = columns.shape
    x = np.zeros(n)
    if n == 0:
        return x
    passive = np.zeros(n, dtype=np.bool_)
    rejected = np.zeros(n, dtype=np.bool_)  # entered at this x with a non-positive coefficient
    largest = 1.0
    for j in range(n):
        for i in range(m):
            largest = max(largest, abs(columns[j, i]))
    tolerance = 10.0 * max(m, n) * _EPS * largest
    residual = b.copy()
    index = np.empty(n, dtype=np.int64)  # the passive columns, in order: index[:p]
    iterations = 0
    while iterations < max_iterations:
        best, entering = tolerance, -1
        for j in range(n):  # the largest entry of minus the gradient, A^T (b - A x), off the passive set
            if not passive[j] and not rejected[j]:
                w = 0.0
                for i in range(m):
                    w += columns[j, i] * residual[i]
                if w > best:
                    best, entering = w, j
        if entering < 0:
            break
        passive[entering] = True
        p = _passive_index(passive, index)
        z = _passive_least_squares(columns, index[:p], b)
        iterations += 1
        position = 0
        while index[position] != entering:
            position += 1
        if z[position] <= 0.0:
            # Round-off: the column that should decrease the residual gets no positive weight.
            # Lawson and Hanson reject it (w_j = 0) and try the next one, x unchanged.
            passive[entering] = False
            rejected[entering] = True
            continue
        while True:
            smallest = z[0]
            for k in range(1, p):
                smallest = min(smallest, z[k])
            if smallest > 0.0:
                x[:] = 0.0
                for k in range(p):
                    x[index[k]] = z[k]
                break
            # Step from x toward z until the first passive variable reaches zero; it leaves.
            alpha = 1.0
            for k in range(p):
                if z[k] <= 0.0:
                    alpha = min(alpha, x[index[k]] / (x[index[k]] - z[k]))
            for k in range(p):
                x[index[k]] += alpha * (z[k] - x[index[k]])
                if x[index[k]] <= tolerance:
                    x[index[k]] = 0.0
                    passive[index[k]] = False
            p = _passive_index(passive, index)
            if p == 0 or iterations >= max_iterations:
                break
            z = _passive_least_squares(columns, index[:p], b)
            iterations += 1
        rejected[:] = False
        for i in range(m):  # b - A x
            value = b[i]
            for j in range(n):
                value -= columns[j, i] * x[j]
            residual[i] = value
    return x
    passive = np.zeros(n, dtype=np.bool_)
    rejected = np.zeros(n, dtype=np.bool_)  # entered at this x with a non-positive coefficient
    tolerance = 10.0 * max(m, n) * _EPS * max(1.0, np.abs(columns).max())
    residual = b.copy()
    iterations = 0
    while iterations < max_iterations:
        w = columns @ residual  # minus the gradient, A^T (b - A x)
        best, entering = tolerance, -1
        for j in range(n):
            if not passive[j] and not rejected[j] and w[j] > best:
                best, entering = w[j], j
        if entering < 0:
            break
        passive[entering] = True
        index = np.flatnonzero(passive)
        z = _passive_least_squares(columns, index, b)
        iterations += 1
        if z[np.searchsorted(index, entering)] <= 0.0:
            # Round-off: the column that should decrease the residual gets no positive weight.
            # Lawson and Hanson reject it (w_j = 0) and try the next one, x unchanged.
            passive[entering] = False
            rejected[entering] = True
            continue
        while True:
            if z.min() > 0.0:
                x[:] = 0.0
                x[index] = z
                break
            # Step from x toward z until the first passive variable reaches zero; it leaves.
            alpha = 1.0
            for k in range(len(index)):
                if z[k] <= 0.0:
                    alpha = min(alpha, x[index[k]] / (x[index[k]] - z[k]))
            for k in range(len(index)):
                x[index[k]] += alpha * (z[k] - x[index[k]])
                if x[index[k]] <= tolerance:
                    x[index[k]] = 0.0
                    passive[index[k]] = False
            index = np.flatnonzero(passive)
            if len(index) == 0 or iterations >= max_iterations:
                break
            z = _passive_least_squares(columns, index, b)
            iterations += 1
        rejected[:] = False
        residual = b - columns.T @ x
    return x


@numba.njit(cache=True)
def _passive_index(passive: np.ndarray, index: np.ndarray) -> int:  # pragma: no cover - compiled
    """Write the indices of the True entries of ``passive`` into ``index``; return their count."""
    p = 0
    for j in range(len(passive)):
        if passive[j]:
            index[p] = j
            p += 1
    return p


@numba.njit(cache=True)
def _passive_least_squares(columns: np.ndarray, index: np.ndarray, b: np.ndarray) -> np.ndarray:  # pragma: no cover
    """argmin |A_P z - b| over the passive columns ``columns[index]``: by the normal equations
    and a Cholesky factor (the passive columns are few and independent, Lawson and Hanson's
    invariant; where they are nearly dependent, a pivot is kept from vanishing)."""
    p = len(index)
    gram = np.empty((p, p))
    rhs = np.empty(p)
    m = len(b)
    for i in range(p):
        value = 0.0
        for d in range(m):
            value += columns[index[i], d] * b[d]
        rhs[i] = value
        for j in range(i + 1):
            value = 0.0
            for d in range(m):
                value += columns[index[i], d] * columns[index[j], d]
            gram[i, j] = value
    return _spd_solve(gram, rhs, _CHOLESKY_PIVOT)


@numba.njit(cache=True)
def quadratic_program(H: np.ndarray, f: np.ndarray, A: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                      soft_weight: float) -> tuple[np.ndarray, int]:  # pragma: no cover - compiled
    """argmin 1/2 x'Hx + f'x subject to A x <= b and lower <= x <= upper (module docstring).

    Args:
        H: (n, n) symmetric positive semi-definite (regularised here); f: (n,).
        A: (k, n) rows, b: (k,) their bounds.
        lower, upper: (n,) finite bounds on x, lower <= upper.
        soft_weight: 0: the rows are hard; > 0: each row's violation costs soft_weight / 2 times
            its square.

    Returns:
        x (n,) and a status: QP_OPTIMAL, QP_SOFT_VIOLATED, QP_INFEASIBLE or QP_UNSOLVED (x
        zeros for the last two).
    """
    n = len(f)
    scale = 1.0
    for i in range(n):
        scale = max(scale, abs(H[i, i]))
    H = H.copy()
    for i in range(n):
        H[i, i] += _REGULARIZATION * scale
    if soft_weight > 0.0:
        return _soft_rows(H, f, A, b, lower, upper, soft_weight)
    k = len(b)
    G = np.zeros((k + 2 * n, n))  # G x >= h: -A x >= -b, x >= lower, -x >= -upper
    h = np.empty(k + 2 * n)
    for i in range(k):
        for j in range(n):
            G[i, j] = -A[i, j]
        h[i] = -b[i]
    _box_rows(lower, upper, G[k:], h[k:])
    x, status = _dual_active_set(H, f, G, h)
    if status == QP_OPTIMAL:
        for i in range(n):
            x[i] = min(max(x[i], lower[i]), upper[i])
    return x, status


@numba.njit(cache=True)
def _box_rows(lower: np.ndarray, upper: np.ndarray, G: np.ndarray, h: np.ndarray) -> None:  # pragma: no cover - compiled
    """Write lower <= x <= upper as rows G x >= h (2n of them, G zeros on entry)."""
    n = len(lower)
    for i in range(n):
        G[i, i] = 1.0
        h[i] = lower[i]
        G[n + i, i] = -1.0
        h[n + i] = -upper[i]


@numba.njit(cache=True)
def _soft_rows(H: np.ndarray, f: np.ndarray, A: np.ndarray, b: np.ndarray, lower: np.ndarray, upper: np.ndarray,
               weight: float) -> tuple[np.ndarray, int]:  # pragma: no cover - compiled
    """min 1/2 x'Hx + f'x + weight / 2 sum max(0, A x - b)^2 within the bounds: a convex piecewise
    quadratic, by Newton's method on its pieces (the set V of violated rows fixes a quadratic,
    H + w A_V'A_V, f - w A_V'b_V; solve it within the bounds, update V, until V repeats)."""
    n = len(f)
    k = len(b)
    G = np.zeros((2 * n, n))
    h = np.empty(2 * n)
    _box_rows(lower, upper, G, h)
    violated = np.empty(k, dtype=np.bool_)
    for i in range(k):
        violated[i] = b[i] < 0.0  # the rows violated at x = 0
    HV = np.empty((n, n))
    fV = np.empty(n)
    for _ in range(_SOFT_NEWTON_STEPS):
        HV[:, :] = H
        fV[:] = f
        for i in range(k):
            if violated[i]:
                for r in range(n):
                    fV[r] -= weight * b[i] * A[i, r]
                    for c in range(n):
                        HV[r, c] += weight * A[i, r] * A[i, c]
        x, status = _dual_active_set(HV, fV, G, h)
        if status != QP_OPTIMAL:
            return np.zeros(n), QP_UNSOLVED
        for i in range(n):
            x[i] = min(max(x[i], lower[i]), upper[i])
        same = True
        worst = 0.0
        for i in range(k):
            excess = -b[i]
            for j in range(n):
                excess += A[i, j] * x[j]
            worst = max(worst, excess)
            now = excess > 0.0
            same = same and now == violated[i]
            violated[i] = now
        if same:
            return x, QP_SOFT_VIOLATED if worst > _FEASIBILITY_TOLERANCE else QP_OPTIMAL
    return np.zeros(n), QP_UNSOLVED


@numba.njit(cache=True)
def _dual_active_set(H: np.ndarray, f: np.ndarray, G: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, int]:  # pragma: no cover
    """argmin 1/2 x'Hx + f'x subject to G x >= h, for positive definite H: the dual active-set
    method of Goldfarb and Idnani ("A numerically stable dual method for solving strictly convex
    quadratic programs", Math. Programming 27, 1983), with the projections recomputed from H^-1
    at every step (n and the active set are at most a few: cheaper than updating factors), in
    plain loops (numba's small matrix products through BLAS cost more than their arithmetic).

    Starts at the unconstrained minimum; repeatedly adds the most violated constraint p, moving
    x and the multipliers u along the step that keeps the active constraints tight, and drops an
    active constraint whose multiplier would turn negative first (a partial step)."""
    n = len(f)
    m = len(h)
    H_inv = _spd_inverse(H)
    x = np.zeros(n)
    for i in range(n):
        for j in range(n):
            x[i] -= H_inv[i, j] * f[j]
    active = np.empty(m, dtype=np.int64)
    u = np.zeros(m + 1)
    q = 0
    Hn = np.empty(n)
    z = np.empty(n)
    HN = np.empty((n, n))  # H^-1 times each active normal, as columns
    S = np.empty((n, n))
    Nh = np.empty(n)
    r = np.zeros(n)
    for _ in range(_DUAL_ITERATIONS_PER_ROW * (m + n)):
        p, worst = -1, -_VIOLATION_TOLERANCE
        for i in range(m):
            value = -h[i]
            for j in range(n):
                value += G[i, j] * x[j]
            if value < worst:
                p, worst = i, value
        if p < 0:
            return x, QP_OPTIMAL
        u_p = 0.0
        while True:
            for i in range(n):
                value = 0.0
                for j in range(n):
                    value += H_inv[i, j] * G[p, j]
                Hn[i] = value
            for j in range(q):
                a = active[j]
                for i in range(n):
                    value = 0.0
                    for l in range(n):
                        value += H_inv[i, l] * G[a, l]
                    HN[i, j] = value
            for j in range(q):
                Nh[j] = 0.0
                for i in range(n):
                    Nh[j] += G[active[j], i] * Hn[i]
                for l in range(q):
                    value = 0.0
                    for i in range(n):
                        value += G[active[j], i] * HN[i, l]
                    S[j, l] = value
            r[:q] = _spd_solve(S[:q, :q], Nh[:q], 0.0)
            zn = 0.0
            hn = 0.0
            for i in range(n):
                value = Hn[i]
                for j in range(q):
                    value -= HN[i, j] * r[j]
                z[i] = value
                zn += value * G[p, i]
                hn += Hn[i] * G[p, i]
            t_dual, drop = np.inf, -1
            for j in range(q):
                if r[j] > _DEGENERATE and u[j] / r[j] < t_dual:
                    t_dual, drop = u[j] / r[j], j
            if q == n or zn <= _DEGENERATE * max(hn, _DEGENERATE):
                # n_p depends on the active normals: only the multipliers move.
                if drop < 0:
                    return np.zeros(n), QP_INFEASIBLE
                for j in range(q):
                    u[j] -= t_dual * r[j]
                u_p += t_dual
            else:
                violation = -h[p]
                for i in range(n):
                    violation += G[p, i] * x[i]
                t_primal = -violation / zn
                t = min(t_dual, t_primal)
                for i in range(n):
                    x[i] += t * z[i]
                for j in range(q):
                    u[j] -= t * r[j]
                u_p += t
                if t_primal <= t_dual:  # full step: p joins the active set
                    active[q] = p
                    u[q] = u_p
                    q += 1
                    break
            for j in range(drop, q - 1):  # partial step: the blocking constraint leaves
                active[j] = active[j + 1]
                u[j] = u[j + 1]
            q -= 1
    return np.zeros(n), QP_UNSOLVED


@numba.njit(cache=True)
def _spd_inverse(H: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """H^-1 of a small symmetric positive definite H, column by column from its Cholesky factor."""
    n = len(H)
    out = np.empty((n, n))
    unit = np.zeros(n)
    for j in range(n):
        unit[:] = 0.0
        unit[j] = 1.0
        out[:, j] = _spd_solve(H, unit, 0.0)
    return out


@numba.njit(cache=True)
def _spd_solve(S: np.ndarray, rhs: np.ndarray, pivot: float) -> np.ndarray:  # pragma: no cover - compiled
    """S^-1 rhs for a small symmetric positive definite S (only its lower triangle is read), by
    Cholesky, each pivot kept at least ``pivot`` times its diagonal entry (nearly singular S)."""
    q = len(rhs)
    factor = np.zeros((q, q))  # lower triangular, S = factor factor^T
    for i in range(q):
        for j in range(i + 1):
            value = S[i, j]
            for k in range(j):
                value -= factor[i, k] * factor[j, k]
            if i == j:
                factor[i, i] = np.sqrt(max(value, pivot * S[i, i], 1e-300))
            else:
                factor[i, j] = value / factor[j, j]
    z = np.empty(q)
    for i in range(q):  # forward, then back substitution
        value = rhs[i]
        for k in range(i):
            value -= factor[i, k] * z[k]
        z[i] = value / factor[i, i]
    for i in range(q - 1, -1, -1):
        value = z[i]
        for k in range(i + 1, q):
            value -= factor[k, i] * z[k]
        z[i] = value / factor[i, i]
    return z


@numba.njit(cache=True)
def constrained_steps(H: np.ndarray, f: np.ndarray, A: np.ndarray, b: np.ndarray, row_points: np.ndarray, bounds: np.ndarray,
                      axes: np.ndarray, has_axis: np.ndarray, phi: np.ndarray, step_m: np.ndarray, max_step_rad: float,
                      soft_weight: float, initial_slack_m: float, row_tolerance_m: float, rounds: int,
                      soft_voxel_m: float) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover - compiled
    """TICR's constrained steps (Eq. 8) of a batch of candidates: registration._step's
    algorithm (constraint generation; the rotation about omega by at least phi given up first
    where the rows contradict, then the rows made soft, one per voxel), its QPs solved by
    :func:`quadratic_program`.

    Args:
        H, f: (B, 6, 6) and (B, 6): each candidate's objective 1/2 x'Hx + f'x over x = (a, t).
        A, b, row_points: (K, 6), (K,), (K, 3): the constraint rows A x <= b of every
            candidate, candidate j's in [bounds[j], bounds[j + 1]) of the (B + 1,) ``bounds``,
            with the points they belong to (for the soft rows' voxels).
        axes, has_axis, phi: (B, 3), (B,), (B,): omega, whether to force the rotation about it,
            and by at least how much (rad).
        step_m, max_step_rad: (B,) and a float: the trust region.
        soft_weight, initial_slack_m, row_tolerance_m, rounds, soft_voxel_m: registration's
            settings of the same meaning.

    Returns:
        The (B, 6) steps and (B,) whether a candidate's QP stopped unsolved (QP_UNSOLVED, or a
        soft QP that failed): its step is zeros; the caller solves it again with a general
        solver.
    """
    batch = len(f)
    steps = np.zeros((batch, 6))
    failed = np.zeros(batch, dtype=np.bool_)
    upper, lower = np.empty(6), np.empty(6)
    upper_reduced, lower_reduced = np.empty(4), np.empty(4)
    H_reduced, f_reduced = np.empty((4, 4)), np.empty(4)
    for j in range(batch):
        lo, hi = bounds[j], bounds[j + 1]
        count = hi - lo
        for i in range(6):
            upper[i] = max_step_rad if i < 3 else step_m[j]
            lower[i] = -upper[i]
        forced = has_axis[j]
        axis = axes[j]
        if forced:
            # Rotation only about omega, by at least phi: x = (s omega, t) with phi <= s. The
            # reduced objective and bounds are the same in every round: made once.
            _reduce(H[j], f[j], axis, H_reduced, f_reduced)
            upper_reduced[0] = max_step_rad
            lower_reduced[0] = min(phi[j], max_step_rad)
            for i in range(1, 4):
                upper_reduced[i] = step_m[j]
                lower_reduced[i] = -step_m[j]
        taken = np.empty(count, dtype=np.bool_)
        for i in range(count):
            taken[i] = b[lo + i] <= initial_slack_m
        x = np.zeros(6)
        for _ in range(rounds):
            rows = np.flatnonzero(taken)
            Ar, br = np.empty((len(rows), 6)), np.empty(len(rows))
            for r in range(len(rows)):
                Ar[r] = A[lo + rows[r]]
                br[r] = b[lo + rows[r]]
            if forced:
                Ar_reduced = np.empty((len(rows), 4))
                for r in range(len(rows)):
                    Ar_reduced[r, 0] = Ar[r, 0] * axis[0] + Ar[r, 1] * axis[1] + Ar[r, 2] * axis[2]
                    Ar_reduced[r, 1:] = Ar[r, 3:]
                y, status = quadratic_program(H_reduced, f_reduced, Ar_reduced, br, lower_reduced, upper_reduced, 0.0)
                if status == QP_UNSOLVED:
                    failed[j] = True
                    break
                if status == QP_OPTIMAL:
                    for i in range(3):
                        x[i] = y[0] * axis[i]
                        x[3 + i] = y[1 + i]
                else:
                    forced = False  # give up the forced rotation, keep the rows found so far
            if not forced:
                x, status = quadratic_program(H[j], f[j], Ar, br, lower, upper, 0.0)
                if status == QP_UNSOLVED:
                    failed[j] = True
                    break
                if status != QP_OPTIMAL:
                    # The rows contradict: least violation (soft rows), one row per voxel.
                    soft = _one_row_per_voxel(rows, b[lo:hi], row_points[lo:hi], soft_voxel_m)
                    As, bs = np.empty((len(soft), 6)), np.empty(len(soft))
                    for r in range(len(soft)):
                        As[r] = A[lo + soft[r]]
                        bs[r] = b[lo + soft[r]]
                    x, status = quadratic_program(H[j], f[j], As, bs, lower, upper, soft_weight)
                    failed[j] = status == QP_INFEASIBLE or status == QP_UNSOLVED
                    break
            added = False
            for i in range(count):
                if not taken[i]:
                    value = -b[lo + i]
                    for d in range(6):
                        value += A[lo + i, d] * x[d]
                    if value > row_tolerance_m:
                        taken[i] = True
                        added = True
            if not added:
                break
        steps[j] = x
    return steps, failed


@numba.njit(cache=True)
def _reduce(H: np.ndarray, f: np.ndarray, axis: np.ndarray, H_reduced: np.ndarray,
            f_reduced: np.ndarray) -> None:  # pragma: no cover - compiled
    """R'HR and R'f for x = R y, R = [[omega, 0], [0, I3]] (y = (s, t)), into the outputs."""
    Ha = np.zeros(6)  # H's columns combined along omega: H[:, :3] omega
    for r in range(6):
        for i in range(3):
            Ha[r] += H[r, i] * axis[i]
    H_reduced[0, 0] = Ha[0] * axis[0] + Ha[1] * axis[1] + Ha[2] * axis[2]
    f_reduced[0] = f[0] * axis[0] + f[1] * axis[1] + f[2] * axis[2]
    for i in range(3):
        H_reduced[0, 1 + i] = Ha[3 + i]
        H_reduced[1 + i, 0] = Ha[3 + i]
        f_reduced[1 + i] = f[3 + i]
        for k in range(3):
            H_reduced[1 + i, 1 + k] = H[3 + i, 3 + k]


@numba.njit(cache=True)
def _one_row_per_voxel(rows: np.ndarray, b: np.ndarray, points: np.ndarray, voxel_m: float) -> np.ndarray:  # pragma: no cover
    """Of ``rows``, the one with the smallest bound b (most demanding) in each voxel of its point,
    in the voxels' (x, y, z) order; of equal bounds, the first in ``rows``."""
    count = len(rows)
    if count == 0:
        return rows
    cells = np.empty((count, 3), dtype=np.int64)
    for r in range(count):
        for d in range(3):
            cells[r, d] = np.int64(np.floor(points[rows[r], d] / voxel_m))
    low = cells[0].copy()
    high = cells[0].copy()
    for r in range(count):
        for d in range(3):
            low[d] = min(low[d], cells[r, d])
            high[d] = max(high[d], cells[r, d])
    key = np.empty(count, dtype=np.int64)
    for r in range(count):
        key[r] = ((cells[r, 0] - low[0]) * (high[1] - low[1] + 1) + cells[r, 1] - low[1]) * (high[2] - low[2] + 1) + (
            cells[r, 2] - low[2])
    order = np.argsort(key)
    out = np.empty(count, dtype=np.int64)
    kept = 0
    start = 0
    while start < count:  # each voxel's run of the sorted keys: its most demanding row
        best = order[start]
        end = start + 1
        while end < count and key[order[end]] == key[order[start]]:
            candidate = order[end]
            if b[rows[candidate]] < b[rows[best]] or (b[rows[candidate]] == b[rows[best]] and candidate < best):
                best = candidate
            end += 1
        out[kept] = rows[best]
        kept += 1
        start = end
    return out[:kept]


@numba.njit(cache=True)
def nnls_residuals_of_groups(columns: np.ndarray, bounds: np.ndarray, b: np.ndarray) -> np.ndarray:  # pragma: no cover - compiled
    """(B, 6) residual wrench A lambda - b of each group's NNLS, group g's columns
    ``columns[bounds[g]:bounds[g + 1]]`` (zeros minus b for an empty group)."""
    out = np.empty((len(bounds) - 1, len(b)))
    for g in range(len(bounds) - 1):
        block = columns[bounds[g]:bounds[g + 1]]
        lam = nnls(block, b, NNLS_ITERATIONS_PER_COLUMN * len(block))
        _residual(block, lam, b, out[g])
    return out


@numba.njit(cache=True)
def _residual(columns: np.ndarray, x: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:  # pragma: no cover - compiled
    """out = A x - b for A = columns.T, in plain loops."""
    for i in range(len(b)):
        value = -b[i]
        for j in range(len(x)):
            value += columns[j, i] * x[j]
        out[i] = value
