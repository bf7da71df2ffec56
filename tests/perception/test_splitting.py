"""The normalized cut that splits instances joining two stones (perception.splitting)."""

from __future__ import annotations

import numpy as np
import pytest

from drystone.errors import InputError
from drystone.perception.splitting import (
    MergeConfig,
    SplitConfig,
    adjacent_normalized_cuts,
    best_normalized_cut,
    split_joined_instances,
)


def _two_cliques(n: int, bridge: float) -> np.ndarray:
    weights = np.zeros((2 * n, 2 * n))
    weights[:n, :n] = weights[n:, n:] = 1.0
    np.fill_diagonal(weights, 0.0)
    weights[n - 1, n] = weights[n, n - 1] = bridge
    return weights


def test_the_cut_parts_two_cliques_at_their_weak_bridge_and_costs_what_the_formula_says():
    n, bridge = 12, 0.3
    ncut, side = best_normalized_cut(_two_cliques(n, bridge))
    assert side[:n].all() != side[n:].any() and side.sum() == n
    # Ncut = cut / vol(A) + cut / vol(B), vol = n (n - 1) + bridge on each side.
    volume = n * (n - 1) + bridge
    assert ncut == pytest.approx(2 * bridge / volume, rel=1e-6)


def test_a_complete_graph_has_no_cheap_cut_and_small_parts_are_not_offered():
    n = 30
    full = np.ones((n, n)) - np.eye(n)
    ncut, side = best_normalized_cut(full, min_part=0.2)
    # The cheapest balanced cut of K_n: k (n - k) edges over volumes k (n - 1) and (n - k)(n - 1).
    k = side.sum()
    assert ncut == pytest.approx(k * (n - k) * (1 / (k * (n - 1)) + 1 / ((n - k) * (n - 1))))
    assert ncut > 0.9
    # A clique of 3 hangs on a big one: min_part 0.2 of 23 nodes (4.6) keeps it from being cut off.
    weights = np.zeros((23, 23))
    weights[:20, :20] = 1.0
    weights[20:, 20:] = 1.0
    np.fill_diagonal(weights, 0.0)
    weights[19, 20] = weights[20, 19] = 0.01
    _, side = best_normalized_cut(weights, min_part=0.2)
    assert 5 <= side.sum() <= 18


def test_the_lanczos_path_finds_the_same_cut_as_the_dense_one():
    weights = _two_cliques(30, 0.2)
    dense = best_normalized_cut(weights, dense_below=1000)
    lanczos = best_normalized_cut(weights, dense_below=10)
    assert lanczos[0] == pytest.approx(dense[0], rel=1e-4)
    assert (lanczos[1] == dense[1]).all() or (lanczos[1] == ~dense[1]).all()


def test_instances_are_split_recursively_and_only_where_the_cut_is_cheap():
    # Three cliques of 10 in one instance, joined in a chain by weak edges; a fourth instance is one clique.
    n = 10
    weights = np.zeros((4 * n, 4 * n))
    for block in range(4):
        weights[block * n:(block + 1) * n, block * n:(block + 1) * n] = 1.0
    np.fill_diagonal(weights, 0.0)
    for a, b in ((n - 1, n), (2 * n - 1, 2 * n)):
        weights[a, b] = weights[b, a] = 0.05
    i, j = np.nonzero(weights)
    labels = np.array([1] * (3 * n) + [2] * n)
    config = SplitConfig(min_voxels=8)
    new, made = split_joined_instances(labels, i, j, weights[i, j], next_id=3, config=config)
    assert len(made) == 2 and {child for _, child, _ in made} == {3, 4} and all(new for _, _, new in made)
    parts = [set(new[block * n:(block + 1) * n]) for block in range(4)]
    assert all(len(p) == 1 for p in parts) and len(set.union(*parts)) == 4
    assert parts[3] == {2}
    # A refusing decide keeps every instance whole.
    same, made = split_joined_instances(labels, i, j, weights[i, j], next_id=3, config=config, decide=lambda instance, a, b: None)
    assert made == [] and (same == labels).all()


def test_bad_settings_are_refused():
    with pytest.raises(InputError, match="max_normalized_cut"):
        SplitConfig(max_normalized_cut=0.0)
    with pytest.raises(InputError, match="min_part"):
        SplitConfig(min_part=0.5)
    with pytest.raises(InputError, match="square"):
        best_normalized_cut(np.ones((3, 4)))


def test_adjacent_instances_are_ranked_by_the_normalized_cut_of_their_common_boundary():
    # Instance 1 and 2: two halves of one clique (a dear cut); 2 and 3: two cliques under a weak bridge.
    n = 6
    weights = np.zeros((3 * n, 3 * n))
    weights[: 2 * n, : 2 * n] = 1.0
    weights[2 * n:, 2 * n:] = 1.0
    np.fill_diagonal(weights, 0.0)
    weights[2 * n - 1, 2 * n] = weights[2 * n, 2 * n - 1] = 0.1
    i, j = np.nonzero(weights)
    labels = np.repeat([1, 2, 3], n)
    cuts = adjacent_normalized_cuts(labels, i, j, weights[i, j])
    assert [(a, b) for a, b, _ in cuts] == [(1, 2), (2, 3)]
    # Halves of K12: cut n^2 = 36, vol of a half within both 2 * 15 + 36 = 66; so Ncut = 2 * 36 / 66.
    assert cuts[0][2] == pytest.approx(2 * 36 / 66)
    # Two K6 under a bridge of 0.1: vol 2 * 15 + 0.1 each.
    assert cuts[1][2] == pytest.approx(2 * 0.1 / 30.1)
    with pytest.raises(InputError, match="min_normalized_cut"):
        MergeConfig(min_normalized_cut=0.0)
