"""Splitting instances that join touching stones, and merging instances that are fragments of one
stone, by normalized cuts of their voxel graph.

The learned masks often join two touching stones in one view. The first such view founds one
instance covering both, and a later view that parts them cannot undo it: each part's segment
associates with the joined instance or founds a new one that the older votes outweigh. Touching
stones meet at a concave crease, where the label-diffusion edge weights (``perception.diffusion``)
are near zero, while the graph inside one stone is well connected. So an instance whose voxel
graph has a cheap two-way cut is two stones.

The cut is the normalized cut of Shi and Malik ("Normalized cuts and image segmentation", IEEE
TPAMI 22(8), 2000):

    Ncut(A, B) = cut(A, B) / vol(A) + cut(A, B) / vol(B),

with cut the summed weight of the edges between A and B and vol the summed degree of a part. It is
minimised approximately by sweeping a threshold over the Fiedler vector D^-1/2 v_2, v_2 the
eigenvector of the second-smallest eigenvalue of the normalized Laplacian I - D^-1/2 W D^-1/2
(Shi and Malik, section 2.1); both parts must hold at least ``min_part`` of the voxels.

Measured on the voxel sets of the true stones in the final maps of two simulated tuning piles
(seeds 2000-2001, truth masks; 50 stones and 51 touching pairs): the median Ncut of one stone is
0.105 (none below 0.02, 2 below 0.05), of a touching pair 0.009; half of the pairs cut below
0.02 with at least 85 % of voxels on the right side (the median pair: 98 %).

The reverse error, one stone held by two instances (fragments: a mask that covered only part of
the stone founded an instance, and the masks of later views that cover the whole stone keep the
parts apart, see ``InstanceMapConfig.merged_mask_cover``), shows in the same graph: the boundary
between two fragments runs over the stone's smooth surface, so the cut between them is dear.
``adjacent_normalized_cuts`` gives Ncut(A, B) of every pair of touching instances, in the graph
of A and B together. Measured on the final maps of four simulated tuning piles (seeds 2008, 2010,
2012, 2015, shipped segmenter): of 211 touching pairs, 22 were fragments of one stone; above
Ncut 0.1 lay 15 of these and 7 pairs of two stones (each with a part of fewer than 40 voxels), and
with one kept image also showing both in one mask, 10 fragment pairs and no pair of two stones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError


@dataclass(frozen=True, kw_only=True)
class SplitConfig:
    """When an instance is split (``InstanceMapConfig.split``)."""

    max_normalized_cut: float = 0.02
    """An instance whose best two-way cut costs less than this may be split. Chosen on simulated
    tuning piles (seeds 2000-2003 / 2004-2007, not the benchmark's), shipped segmenter, 6 views,
    AP50 (> 30 % visible): without the parting-view test 0.954 / 0.872 at 0.02, 0.949 / 0.872 at
    0.03, 0.937 / 0.854 at 0.05; with it (a side moving to a new instance) 0.934 / 0.888 at 0.02,
    0.934 / 0.887 at 0.04, 0.879 / 0.886 at 0.08; without splitting 0.925 / 0.864."""
    min_part: float = 0.2
    """Each part holds at least this share of the instance's voxels (a sliver cut off a stone's
    rim is not a second stone)."""
    min_voxels: int = 20
    """Instances with fewer voxels are not split (a normalized cut of a dozen nodes means little)."""
    parted_by_a_view: bool = True
    """Split only where one of the images the map keeps (``InstanceMapConfig.reproject_frames``)
    shows the two parts mostly in two different masks, each part with at least
    ``min_voxels_seen`` visible voxels: the cut says where two stones may meet, a mask that parts
    them says that they do (a stone seen in two patches is cut cheaply too)."""
    min_voxels_seen: int = 3
    dense_below: int = 800
    """Up to this many voxels the eigenvectors come from a dense solver, above it from Lanczos."""

    def __post_init__(self) -> None:
        if not self.max_normalized_cut > 0:
            raise InputError(f"max_normalized_cut must be > 0, got {self.max_normalized_cut}")
        if not 0.0 < self.min_part < 0.5:
            raise InputError(f"min_part must be in (0, 0.5), got {self.min_part}")
        if self.min_voxels < 4 or self.dense_below < 4:
            raise InputError("min_voxels and dense_below must be >= 4")


@dataclass(frozen=True, kw_only=True)
class MergeConfig:
    """When two touching instances are merged into one (``InstanceMapConfig.merge``)."""

    min_normalized_cut: float = 0.1
    """Two touching instances whose boundary costs more than this (Ncut of the pair in their joint
    graph, `adjacent_normalized_cuts`) may be fragments of one stone (module docstring)."""
    joined_by_a_view: bool = True
    """Merge only where one of the images the map keeps shows both mostly in one mask, each with
    at least ``min_voxels_seen`` visible voxels: the cut says the surface runs on smoothly, a mask
    over both says that the camera sees one stone."""
    min_voxels_seen: int = 3

    def __post_init__(self) -> None:
        if not 0.0 < self.min_normalized_cut < 2.0:
            raise InputError(f"min_normalized_cut must be in (0, 2), got {self.min_normalized_cut}")
        if self.min_voxels_seen < 1:
            raise InputError(f"min_voxels_seen must be >= 1, got {self.min_voxels_seen}")


def adjacent_normalized_cuts(labels: np.ndarray, i: np.ndarray, j: np.ndarray,
                             weights: np.ndarray) -> list[tuple[int, int, float]]:
    """[(a, b, Ncut(A, B))] for every pair a < b of instances (labels >= 1 of ``labels`` (V,))
    joined by at least one of the directed edges (``i``, ``j``) with ``weights`` (each edge given
    in both directions, as ``diffusion.edge_weights`` are): the normalized cut between A and B in
    the graph of A and B together, cut / vol_A + cut / vol_B with vol_A the summed degree of A's
    voxels within A and B. Dearest first."""
    labels = np.asarray(labels, dtype=np.int64)
    a, b = labels[i], labels[j]
    n = int(labels.max(initial=0)) + 1
    inside = (a == b) & (a >= 1)
    internal = np.bincount(a[inside], weights=weights[inside], minlength=n)  # 2 x the inner weight
    across = (a >= 1) & (b >= 1) & (a != b)
    low, high = np.minimum(a[across], b[across]), np.maximum(a[across], b[across])
    pairs, index = np.unique(low * n + high, return_inverse=True)
    cut = np.bincount(index.ravel(), weights=weights[across], minlength=len(pairs)) / 2.0  # each edge twice
    first, second = pairs // n, pairs % n
    with np.errstate(divide="ignore", invalid="ignore"):
        ncut = np.nan_to_num(cut / (internal[first] + cut) + cut / (internal[second] + cut))
    order = np.argsort(-ncut, kind="stable")
    return [(int(first[k]), int(second[k]), float(ncut[k])) for k in order]


def best_normalized_cut(weights, *, min_part: float = 0.2, dense_below: int = 800) -> tuple[float, np.ndarray]:
    """The cheapest two-way cut of the graph with symmetric non-negative ``weights`` (N, N),
    dense or scipy sparse, found on its Fiedler vector (module docstring): (Ncut, (N,) bool side
    A). Each side holds at least ``min_part`` of the nodes. A disconnected graph cuts at 0."""
    from scipy import sparse

    n = weights.shape[0]
    if weights.shape != (n, n):
        raise InputError(f"weights must be square, got {weights.shape}")
    lo, hi = max(1, int(min_part * n)), int((1.0 - min_part) * n) - 1
    if n < 4 or hi < lo:
        return float("inf"), np.zeros(n, dtype=bool)
    W = sparse.csr_matrix(weights, dtype=float)
    degree = np.asarray(W.sum(axis=1)).ravel() + 1e-12
    scale = 1.0 / np.sqrt(degree)
    normalized = sparse.diags(scale) @ W @ sparse.diags(scale)  # eigenvalues 1 - those of the Laplacian
    if n <= dense_below:
        _, vectors = np.linalg.eigh(normalized.toarray())
        fiedler = vectors[:, -2]
    else:
        from scipy.sparse.linalg import eigsh

        _, vectors = eigsh(normalized, k=2, which="LA", v0=np.sqrt(degree), tol=1e-6, maxiter=20 * n)
        fiedler = vectors[:, 0]
    order = np.argsort(fiedler * scale, kind="stable")
    # Prefix sums over the sorted nodes: vol(A_k) and assoc(A_k, A_k) for A_k the first k nodes.
    sorted_W = W[order][:, order]
    lower = sparse.tril(sorted_W, k=-1).tocsr()
    inner = np.cumsum(2.0 * np.asarray(lower.sum(axis=1)).ravel() + sorted_W.diagonal())
    volume = np.cumsum(degree[order])
    total = volume[-1]
    k = np.arange(lo, hi + 1)
    cut = volume[k - 1] - inner[k - 1]
    ncut = cut / volume[k - 1] + cut / np.maximum(total - volume[k - 1], 1e-12)
    best = int(np.argmin(ncut))
    side = np.zeros(n, dtype=bool)
    side[order[: k[best]]] = True
    return float(max(ncut[best], 0.0)), side


def split_joined_instances(labels: np.ndarray, i: np.ndarray, j: np.ndarray, weights: np.ndarray, next_id: int,
                           config: SplitConfig = SplitConfig(), *,
                           decide=None) -> tuple[np.ndarray, list[tuple[int, int, bool]]]:
    """Split every instance (label >= 1 of ``labels`` (V,)) whose graph, the directed edges
    (``i``, ``j``) with ``weights`` between voxels, has a normalized cut below
    ``config.max_normalized_cut``; the parts are split again until none is.

    ``decide(instance id, voxels of one side, voxels of the other)``, when given, returns None to keep the
    instance whole, or (which side moves: True the first, False the second, the id it moves to:
    an existing instance, or 0 for a new one); without it the first side moves to a new instance.
    New instances take ids from ``next_id`` on. Returns the new labels and [(parent id, id moved
    to, whether that id is new)] in order."""
    from scipy import sparse

    labels = np.array(labels, dtype=np.int64, copy=True)
    inside = (labels[i] == labels[j]) & (labels[i] >= 1)
    i, j, weights = i[inside], j[inside], weights[inside]
    sizes = np.bincount(labels[labels >= 1], minlength=1)
    queue = [int(x) for x in np.flatnonzero(sizes >= config.min_voxels)]
    row_of = np.full(len(labels), -1, dtype=np.int64)
    made: list[tuple[int, int, bool]] = []
    moved_between: set[tuple[int, int]] = set()
    while queue:
        instance = queue.pop()
        voxels = np.flatnonzero(labels == instance)
        if len(voxels) < config.min_voxels:
            continue
        row_of[voxels] = np.arange(len(voxels))
        edge = (row_of[i] >= 0) & (row_of[j] >= 0)
        graph = sparse.coo_matrix((weights[edge], (row_of[i[edge]], row_of[j[edge]])), shape=(len(voxels),) * 2)
        row_of[voxels] = -1
        graph = (graph + graph.T) * 0.5
        ncut, side = best_normalized_cut(graph, min_part=config.min_part, dense_below=config.dense_below)
        if not ncut < config.max_normalized_cut:
            continue
        decision = (True, 0) if decide is None else decide(instance, voxels[side], voxels[~side])
        if decision is None:
            continue
        first_moves, target = decision
        if target >= 1 and ({(instance, target), (target, instance)} & moved_between):
            continue  # a side already moved between these two: no moving back and forth
        is_new = not target >= 1
        if is_new:
            target, next_id = next_id, next_id + 1
        labels[voxels[side] if first_moves else voxels[~side]] = target
        made.append((instance, int(target), is_new))
        moved_between.add((instance, int(target)))
        queue += [instance, int(target)]
    return labels, made
