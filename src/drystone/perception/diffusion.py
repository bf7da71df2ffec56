"""Graph-based label diffusion over the voxel map (paper ref. 95).

Paper, "Mapping and segmentation": as segmented clouds are integrated, the 3D segmentation is
"continually regularized ... by means of an efficient, graph-based label diffusion approach. This
method allowed instance labels to be easily propagated between neighboring 3D voxels if the
underlying surface was smooth, thus enforcing 3D segmentation boundaries to match actual
geometric boundaries" (Mascaro, Teixeira and Chli, ref. 95).

The graph joins each occupied voxel to its occupied 26-neighbours. An edge (i, j) has weight

    w_ij = exp(-|x_i - x_j|^2 / (2 sigma_d^2)) * exp(-(1 - n_i . n_j) / sigma_n)

with x the voxel means and n the PCA normals (oriented towards the sensors). sigma_n depends on
the local convexity (n_i - n_j) . (x_i - x_j) / |x_i - x_j|: positive on a convex bend (the
rounded edge of one stone: lenient ``convex_normal_scale``), negative in a concave crease (where a
stone meets the ground or another stone: strict ``concave_normal_scale``), the convexity criterion
that locally convex connected patches segmentation and ref. 95 use to find object boundaries.

Label distributions P (V, L) (column 0 background, column k instance k) minimise
sum_i a_i |P_i - P0_i|^2 + 1/2 sum_ij w_ij |P_i - P_j|^2, with P0 the normalised votes and
a_i = data_weight * t_i / (t_i + 1) growing with the votes t_i a voxel has received. A few Jacobi
sweeps P_i <- (a_i P0_i + sum_j w_ij P_j) / (a_i + sum_j w_ij), warm-started from the previous
state, keep it converging as votes arrive ("continually").
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from drystone.errors import InputError


@dataclass(frozen=True, kw_only=True)
class DiffusionConfig:
    """Parameters of label diffusion (ref. 95 gives the scheme, not numbers: ours, with reasons)."""

    iterations: int = 10
    """Jacobi sweeps per call; the state is kept between calls, so labels keep spreading."""
    distance_scale_voxels: float = 1.0
    """sigma_d in voxel sizes: face neighbours weigh 0.61, corner neighbours 0.22."""
    convex_normal_scale: float = 0.5
    """sigma_n on convex bends: a 60 degree bend inside one stone still passes 37 % of the weight."""
    concave_normal_scale: float = 0.02
    """sigma_n in concave creases: PCA normals at 1 cm range noise wobble by a few degrees
    (1 - cos 5 deg = 0.004, weight 0.8), a 30 degree crease gives 1 - cos = 0.13, weight 0.001."""
    convexity_tolerance: float = 0.05
    """Convexity values above -tolerance count as convex (flat surfaces scatter around 0)."""
    data_weight: float = 1.0
    """a_max: how strongly a well-observed voxel holds on to its own votes."""
    min_probability: float = 0.05
    """A voxel whose largest label probability is below this stays unlabelled (-1)."""

    def __post_init__(self) -> None:
        if self.iterations < 0:
            raise InputError(f"iterations must be >= 0, got {self.iterations}")
        for name in ("distance_scale_voxels", "convex_normal_scale", "concave_normal_scale", "data_weight"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0.0 <= self.min_probability < 1.0:
            raise InputError(f"min_probability must be in [0, 1), got {self.min_probability}")


@dataclass(frozen=True, kw_only=True, eq=False)
class DiffusionResult:
    """Per-voxel labels after diffusion."""

    labels: np.ndarray
    """(V,) int64 label (0 background, k >= 1 instance k), -1 where no label is likely enough."""
    confidence: np.ndarray
    """(V,) float the probability of that label."""
    state: np.ndarray
    """(V, L) float32 the label distributions (the warm start of the next call)."""
    edges: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    """(i, j, weights) of the graph's directed edges from the updated voxels, where known."""


def edge_weights(
    positions: np.ndarray, normals: np.ndarray, i: np.ndarray, j: np.ndarray, voxel_size_m: float,
    config: DiffusionConfig = DiffusionConfig(),
) -> np.ndarray:
    """(P,) weights of the edges (i, j) between voxels with means ``positions`` (V, 3) and unit
    ``normals`` (V, 3) (see the module docstring)."""
    delta = positions[i] - positions[j]
    distance = np.linalg.norm(delta, axis=1)
    sigma_d = config.distance_scale_voxels * voxel_size_m
    ni, nj = normals[i], normals[j]
    bend = 1.0 - np.clip(np.einsum("ij,ij->i", ni, nj), -1.0, 1.0)
    convexity = np.einsum("ij,ij->i", ni - nj, delta) / np.maximum(distance, 1e-12)
    scale = np.where(convexity > -config.convexity_tolerance, config.convex_normal_scale, config.concave_normal_scale)
    return np.exp(-(distance**2) / (2.0 * sigma_d**2)) * np.exp(-bend / scale)


def diffuse_labels(
    votes: np.ndarray, i: np.ndarray, j: np.ndarray, weights: np.ndarray, *,
    initial: np.ndarray | None = None, active: np.ndarray | None = None, config: DiffusionConfig = DiffusionConfig(),
) -> DiffusionResult:
    """Jacobi label diffusion of ``votes`` (V, L) over the graph with directed edges (i, j) of
    ``weights`` (both directions must be listed for a symmetric graph).

    ``initial`` (V, L) warm-starts the state (default: the normalised votes). ``active`` (V,) bool
    restricts the update to those voxels (the others keep their ``initial`` state and act as
    boundary values), which keeps large terrain areas far from any stone out of the cost.
    """
    from scipy.sparse import csr_matrix

    votes = np.asarray(votes, dtype=np.float32)
    if votes.ndim != 2:
        raise InputError(f"votes must be (V, L), got {votes.shape}")
    v = len(votes)
    if not (len(i) == len(j) == len(weights)):
        raise InputError(f"i, j and weights must have the same length, got {len(i)}, {len(j)}, {len(weights)}")
    total = votes.sum(axis=1)
    prior = votes / np.maximum(total, 1e-12)[:, None]
    data = (config.data_weight * total / (total + 1.0)).astype(np.float32)
    state = prior.copy() if initial is None else np.array(initial, dtype=np.float32, copy=True)
    if state.shape != votes.shape:
        raise InputError(f"initial must have the shape of votes {votes.shape}, got {state.shape}")
    active_rows = np.arange(v) if active is None else np.flatnonzero(active)
    if len(active_rows) and config.iterations:
        row_of = np.full(v, -1, dtype=np.int64)
        row_of[active_rows] = np.arange(len(active_rows))
        use = row_of[i] >= 0
        graph = csr_matrix((weights[use].astype(np.float32), (row_of[i[use]], j[use])), shape=(len(active_rows), v))
        degree = np.asarray(graph.sum(axis=1)).ravel().astype(np.float32)
        a = data[active_rows]
        numerator_data = a[:, None] * prior[active_rows]
        denominator = np.maximum(a + degree, 1e-12)[:, None]
        for _ in range(config.iterations):
            state[active_rows] = (numerator_data + graph @ state) / denominator
    best = state.argmax(axis=1) if state.shape[1] else np.zeros(v, dtype=np.int64)
    confidence = state[np.arange(v), best] if state.shape[1] else np.zeros(v)
    labels = np.where(confidence >= max(config.min_probability, 1e-9), best, -1).astype(np.int64)
    return DiffusionResult(labels=labels, confidence=confidence.astype(float), state=state)


def diffuse_voxel_map(voxel_map, *, active: np.ndarray | None = None, config: DiffusionConfig = DiffusionConfig()) -> DiffusionResult:
    """Diffuse the votes of a ``VoxelMap`` over its 26-neighbourhood graph, warm-started from and
    written back to ``voxel_map.label_state``. ``active`` (V,) bool limits the update (and the
    normal and edge computations) to those voxels and their neighbours' values."""
    n = voxel_map.size
    if active is None:
        active = np.ones(n, dtype=bool)
    rows = np.flatnonzero(active)
    i, j, _ = voxel_map.neighbour_pairs(1, slots=rows)
    involved = np.unique(np.concatenate([rows, j]))
    normals = np.zeros((n, 3))
    normals[involved] = voxel_map.normals(involved)[0]
    weights = edge_weights(voxel_map.means, normals, i, j, voxel_map.config.voxel_size_m, config)
    result = diffuse_labels(voxel_map.votes, i, j, weights, initial=voxel_map.label_state, active=active, config=config)
    voxel_map.label_state[:] = result.state
    return replace(result, edges=(i, j, weights))
