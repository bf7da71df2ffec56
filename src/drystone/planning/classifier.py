"""The placeability classifier: three signed-distance channels around a candidate, a small 3D CNN
(paper, "Classification", Fig. 8H-I).

Features (:func:`candidate_features`). For each registered and stable candidate c_i, a box
centred on its origin O_i (the stone frame's origin, the centroid), axis-aligned in the world,
with ``clearance_m`` (1 m, paper) of clearance on all sides of the candidate's axis-aligned
bounding box, is sampled on a 32^3 grid (paper). At every node, three signed distances (paper):
to the candidate stone's surface, to the bounding volume M_b and to the rigid objects M_r. All
three are trilinear interpolations of fields computed before: the stone's own field from
digitization (`Stone.distance_field`, stone frame) and the planning iteration's fields of M_b and
M_r (`drystone.planning.registration.SearchSpace`). No mesh distance query is made per candidate.

Orientation (:func:`canonical_orientation`). The grid is then turned by a multiple of 90 deg about
z and mirrored so that the wall runs along its x axis and the candidate's nearer face lies toward
+y; the labels do not change under these, so the network need not learn each case.

Model (:func:`build_network`). The paper trained a 3D U-Net (Cicek et al. 2016) on 9000
hand-labelled samples. A 1.4M-parameter 3D U-Net costs about 35 ms per sample on this machine's
CPU (ARCHITECTURE.md): too slow for the thousands of survivors of a planning iteration. This is
the U-Net's contracting path, shrunk: 3x3x3 convolutions with batch norm and ReLU, strided four
times (32^3 -> 2^3), then two fully connected layers; about 0.1M parameters at width 8, a few
milliseconds per candidate on one core (benchmarks/classifier.py). Its first output is the
placeability logit; the others predict which labelling rule failed (auxiliary training targets).
Measured (benchmarks/classifier.py, one loaded thread): features 17 ms + network 2.6 ms per
candidate.

The shipped model (trained on 41 generated walls, 6,963 candidates, labels of
`drystone.planning.labels`, mirrors and whole-cell shifts as augmentation; early stopping on 5
more walls) reaches 76.8 % accuracy on 11 held-out walls of unseen stones (2,165 candidates,
52.0 % placeable, so "always the majority class" scores 52.0 %), precision 79.8 %, recall
74.0 %. The model before it (10 walls, 1,605 candidates) scores 67.3 % on the same walls: more
walls are what helped most. Still short of the paper's 87 %, and walls planned with it are not
better yet (benchmarks/classifier.py, a 5 m wall, 2 iterations: 5 stones placed, 5 stable, 0.72 m
high with it; 10 placed, 9 stable, 1.16 m without), so the planner does not use it by default. Where its errors lie (test walls): of the candidates that fail only the running-joint
rule 26 % are called placeable, and of those that pass every rule and stand on stones (a lap
of at least 0.1 m) only 20-43 % are, whatever the lap: the joints of the course below (gaps
of 2-25 cm, ~9 cm grid) are not learnt. Of those that fail only the top-slope rule 21 % are
called placeable; its 5 deg limit sits at the mode of the candidates' top slopes (within 1 deg
of it: 44-67 % right, beyond 10 deg 90 %). The look-ahead is half noise (labels.py): of the
candidates it alone fails, 73 % are called placeable.

:func:`load_classifier` returns the callable `drystone.planning.planner.plan` takes; without a
path it loads the model shipped in ``drystone/planning/models/``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from drystone.errors import InputError
from drystone.geometry.distance_field import DistanceField
from drystone.planning.registration import SearchSpace
from drystone.stones.record import Stone

MODEL_FORMAT = "drystone.placeability"
"""The ``format`` entry of a model file written by :meth:`SDFClassifier.save`."""

MODEL_VERSION = 1
"""The ``version`` entry this drystone reads and writes."""

DEFAULT_MODEL = "placeability.pt"
"""The shipped model's file name in ``drystone/planning/models/``."""


@dataclass(frozen=True, kw_only=True)
class FeatureConfig:
    """How a candidate becomes three SDF channels (paper, "Classification")."""

    grid_points: int = 32
    """Nodes per axis of the voxel grid (paper: 32^3)."""
    clearance_m: float = 1.0
    """Clearance on all sides of the candidate's axis-aligned bounding box (paper: one metre)."""
    clip_m: float = 1.0
    """Distances are clipped to [-clip_m, clip_m] (beyond a metre only the sign matters to the
    network; keeps far grid corners, where fields extrapolate, from dominating the input)."""

    def __post_init__(self) -> None:
        if isinstance(self.grid_points, bool) or not isinstance(self.grid_points, int) or self.grid_points < 16 \
                or self.grid_points % 16:
            raise InputError(f"grid_points must be a multiple of 16 (the network halves it four times), got {self.grid_points!r}")
        for name in ("clearance_m", "clip_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"{name} must be positive, got {value}")


def _check_candidates(stones: Sequence[Stone], stone_index: Any, T_world_stone: Any) -> tuple[np.ndarray, np.ndarray]:
    stone_index = np.asarray(stone_index)
    T_world_stone = np.asarray(T_world_stone, dtype=float)
    if stone_index.ndim != 1 or (stone_index.size and not np.issubdtype(stone_index.dtype, np.integer)):
        raise InputError(f"stone_index must be (K,) integers, got shape {stone_index.shape} dtype {stone_index.dtype}")
    if T_world_stone.shape != (len(stone_index), 4, 4):
        raise InputError(f"T_world_stone must be (K, 4, 4) = ({len(stone_index)}, 4, 4), got {T_world_stone.shape}")
    if len(stone_index) and (stone_index.min() < 0 or stone_index.max() >= len(stones)):
        raise InputError(f"stone_index must lie in [0, {len(stones)}), got [{stone_index.min()}, {stone_index.max()}]")
    return stone_index.astype(np.int64), T_world_stone


def candidate_boxes(
    stones: Sequence[Stone], stone_index: np.ndarray, T_world_stone: np.ndarray, *, config: FeatureConfig = FeatureConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """The sampling box of each candidate: centred on O_i, half-extent per world axis the larger
    reach of the candidate's bounding box from O_i plus the clearance (paper: "nonuniform
    dimensions ... one meter of clearance on all sides of the axis-aligned bounding box").

    Returns (K, 3) lower corners and (K, 3) upper corners, metres, world frame.
    """
    stone_index, T_world_stone = _check_candidates(stones, stone_index, T_world_stone)
    lower = np.empty((len(stone_index), 3))
    upper = np.empty((len(stone_index), 3))
    for k, (i, T) in enumerate(zip(stone_index, T_world_stone)):
        points = stones[int(i)].low_vertices @ T[:3, :3].T + T[:3, 3]
        reach = np.maximum(points.max(axis=0) - T[:3, 3], T[:3, 3] - points.min(axis=0)) + config.clearance_m
        lower[k], upper[k] = T[:3, 3] - reach, T[:3, 3] + reach
    return lower, upper


def field_values(field: DistanceField, points: np.ndarray) -> np.ndarray:
    """`DistanceField.sample`'s values without its gradients (the features need none), by
    scipy's compiled trilinear interpolation: (N, 3) points in the field's frame -> (N,) metres.
    Outside the grid, like `DistanceField.sample`: the nearest border value plus the distance to
    the grid box."""
    from scipy.ndimage import map_coordinates

    clamped = np.clip(points, field.origin, field.upper)
    outside = np.linalg.norm(points - clamped, axis=1)
    u = ((clamped - field.origin) / field.spacing_m).T
    return map_coordinates(field.values, u, order=1, mode="nearest", prefilter=False).astype(float) + outside


def lattice_values(field: DistanceField, axes: Sequence[np.ndarray]) -> np.ndarray:
    """`field_values` at every node of an axis-aligned lattice (the field's frame): axes are the
    (n_x,), (n_y,), (n_z,) node coordinates; returns (n_x, n_y, n_z) metres.

    Trilinear interpolation on such a lattice is separable: a linear interpolation along x
    between the two field slices around each lattice coordinate, then along y, then along z, on
    the block of the field's nodes the lattice covers. Dense per-axis weight matrices applied by
    tensordot give the same values (to 1e-15 m) but cost 32 ms per 32^3 channel of a 5 cm field
    against 6.5 ms here (both measured on a loaded 2-core machine): they were most of the
    features' cost.
    """
    block, lerps, excess = [], [], []
    for coordinates, start, count in zip(axes, field.origin, field.shape):
        coordinates = np.asarray(coordinates, dtype=float)
        clamped = np.clip(coordinates, start, start + field.spacing_m * (count - 1))
        excess.append(coordinates - clamped)
        u = (clamped - start) / field.spacing_m
        i0 = np.minimum(np.floor(u).astype(np.int64), count - 2)
        low = int(i0.min())
        block.append(slice(low, int(i0.max()) + 2))
        lerps.append((i0 - low, u - i0))
    out = field.values[tuple(block)].astype(float)
    for axis, (i0, t) in enumerate(lerps):
        shape = [1, 1, 1]
        shape[axis] = len(t)
        t = t.reshape(shape)
        out = np.take(out, i0, axis=axis) * (1.0 - t) + np.take(out, i0 + 1, axis=axis) * t
    e_x, e_y, e_z = excess
    return out + np.sqrt(e_x[:, None, None] ** 2 + e_y[None, :, None] ** 2 + e_z[None, None, :] ** 2)


def candidate_features(
    stones: Sequence[Stone],
    stone_index: np.ndarray,
    T_world_stone: np.ndarray,
    space: SearchSpace,
    *,
    config: FeatureConfig = FeatureConfig(),
) -> np.ndarray:
    """The three-channel SDF of each candidate (module docstring).

    stones: the inventory; stone_index: (K,) int, candidate k is ``stones[stone_index[k]]`` at
    ``T_world_stone[k]`` ((4, 4), stone frame to world); space: the iteration's fields of M_b and M_r.
    Returns (K, 3, n, n, n) float32, metres, clipped to +-clip_m: channel 0 the signed distance to
    the candidate stone, 1 to M_b, 2 to M_r (negative inside each); axes x, y, z of the world
    (node [a, b, c] at lower + (a, b, c) * (upper - lower) / (n - 1)).
    """
    if not isinstance(space, SearchSpace):
        raise InputError(f"space must be a SearchSpace (drystone.planning.registration.search_space), got {type(space).__name__}")
    stone_index, T_world_stone = _check_candidates(stones, stone_index, T_world_stone)
    n = config.grid_points
    lower, upper = candidate_boxes(stones, stone_index, T_world_stone, config=config)
    unit = np.linspace(0.0, 1.0, n)
    unit_grid = np.stack(np.meshgrid(unit, unit, unit, indexing="ij"), axis=-1).reshape(-1, 3)  # (n^3, 3)
    out = np.empty((len(stone_index), 3, n, n, n), dtype=np.float32)
    for k in range(len(stone_index)):
        points_world = lower[k] + unit_grid * (upper[k] - lower[k])
        T = T_world_stone[k]
        points_stone = (points_world - T[:3, 3]) @ T[:3, :3]  # R^T (p - t), row-wise
        d_stone = field_values(stones[int(stone_index[k])].distance_field, points_stone)
        # The box is axis-aligned in the world: M_b's and M_r's fields are separable lookups.
        axes = [lower[k, i] + unit * (upper[k, i] - lower[k, i]) for i in range(3)]
        d_wall = lattice_values(space.wall, axes)
        d_rigid = lattice_values(space.rigid, axes)
        out[k, 0] = d_stone.reshape(n, n, n)
        out[k, 1] = d_wall
        out[k, 2] = d_rigid
    np.clip(out, -config.clip_m, config.clip_m, out=out)
    return out


def canonical_orientation(features: np.ndarray) -> np.ndarray:
    """The features turned (by a multiple of 90 deg about z) and mirrored so that the wall runs
    along the grid's x axis and the candidate's nearer face of M_b lies toward +y.

    The labels do not change under these (a mason's rules are the same on either face and either
    way along the wall), so the network need not learn each case. Which way the wall runs and
    which face is nearer come from the M_b channel itself, on the horizontal slice through the box
    centre: the slice's boundary nodes (M_b's distance under a node spacing) mostly lie on the
    faces, so the wall runs across the direction most of their normals take; outside M_b
    (distance > 0) lies beyond the faces, so the nearer face is on the half of the slice with more
    outside nodes. Only on ties do the distance's differences across the box centre, half a box
    apart, decide: inside M_b they are dominated by its top and bottom near the ground, and used
    alone they turned 254 of 631 candidates of straight walls along x (4 generated walls) the
    wrong way (the boundary normals: 40, and 18 ties).
    (K, 3, n, n, n) in, a new array of the same shape out.
    """
    features = np.asarray(features)
    if features.ndim != 5 or features.shape[1] != 3:
        raise InputError(f"features must be (K, 3, n, n, n), got {features.shape}")
    n = features.shape[-1]
    c, a, b = n // 2, n // 4, n - 1 - n // 4
    wall = features[:, 1].astype(np.float32)
    middle = wall[:, :, :, n // 2 - 1:n // 2 + 1].mean(axis=3)  # (K, n_x, n_y) slice at the centre height
    outside = (middle > 0).astype(np.float32)
    # Boundary nodes of the slice (|distance| under a node spacing): their normals are mostly the faces'.
    d_x, d_y = np.gradient(middle, axis=1), np.gradient(middle, axis=2)
    spacing = np.median(np.maximum(np.abs(d_x), np.abs(d_y)).reshape(len(wall), -1), axis=1)
    boundary = np.abs(middle) < spacing[:, None, None]
    across_x = (boundary & (np.abs(d_x) > np.abs(d_y))).sum(axis=(1, 2))  # face normals along x: the wall runs along y
    across_y = (boundary & (np.abs(d_y) > np.abs(d_x))).sum(axis=(1, 2))
    g_x = wall[:, b, c, c] - wall[:, a, c, c]
    g_y = wall[:, c, b, c] - wall[:, c, a, c]
    along_y = np.where(across_x != across_y, across_x > across_y, np.abs(g_x) > np.abs(g_y))
    out = np.array(features, copy=True)
    out[along_y] = out[along_y].transpose(0, 1, 3, 2, 4)
    outside = np.where(along_y[:, None, None], outside.transpose(0, 2, 1), outside)
    g_y = np.where(along_y, g_x, g_y)  # after the transpose the across axis is y
    half = n // 2
    minus, plus = outside[:, :, :half].sum(axis=(1, 2)), outside[:, :, n - half:].sum(axis=(1, 2))
    toward_minus = np.where(minus != plus, minus > plus, g_y < 0)  # the nearer face is where more lies outside
    out[toward_minus] = out[toward_minus][:, :, :, ::-1, :]
    return out


# --- the network -----------------------------------------------------------------------------------


def _torch():
    try:
        import torch
    except ImportError as error:  # pragma: no cover - torch comes with the classifier extra
        raise ImportError("the placeability classifier needs PyTorch: pip install 'drystone[classifier]' "
                          "(CPU wheels: --extra-index-url https://download.pytorch.org/whl/cpu)") from error
    return torch


OUTPUTS = 5
"""Network outputs: the placeability logit, then one logit per labelling rule failed
(`drystone.planning.labels.RULES`): auxiliary targets that tell training why a candidate is not
placeable (a richer signal from few samples); only the first is used to classify."""


def build_network(*, width: int = 8, grid_points: int = 32, outputs: int = OUTPUTS):
    """The classifier network (module docstring): input (B, 3, n, n, n) SDFs in metres, output
    (B, outputs) logits, column 0 placeability. ``width``: channels of the first level (doubling
    per level)."""
    torch = _torch()
    nn = torch.nn

    def block(c_in: int, c_out: int, stride: int) -> list:
        return [nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1, bias=False), nn.BatchNorm3d(c_out), nn.ReLU(inplace=True)]

    w = width
    final = grid_points // 16
    return nn.Sequential(
        *block(3, w, 2), *block(w, w, 1),  # 16^3
        *block(w, 2 * w, 2), *block(2 * w, 2 * w, 1),  # 8^3
        *block(2 * w, 4 * w, 2), *block(4 * w, 4 * w, 1),  # 4^3
        *block(4 * w, 4 * w, 2),  # 2^3
        nn.Flatten(), nn.Linear(4 * w * final**3, 64), nn.ReLU(inplace=True), nn.Dropout(0.2), nn.Linear(64, outputs),
    )


class SDFClassifier:
    """A trained placeability classifier: features plus network, callable as the planner wants.

    ``classifier(stones, stone_index, T_world_stone, space) -> (K,) probabilities in [0, 1]``.
    Holds a torch module (a resource); `close` frees it.
    """

    def __init__(self, network, *, features: FeatureConfig = FeatureConfig(), width: int = 8,
                 metadata: dict | None = None, batch_size: int = 64) -> None:
        self.network = network.eval()
        self.features = features
        self.width = width
        self.metadata = dict(metadata or {})
        self.batch_size = batch_size

    def __call__(self, stones: Sequence[Stone], stone_index: np.ndarray, T_world_stone: np.ndarray,
                 space: SearchSpace) -> np.ndarray:
        """(K,) placeability probabilities of the candidates (see `candidate_features`)."""
        stone_index, T_world_stone = _check_candidates(stones, stone_index, T_world_stone)
        probabilities = np.empty(len(stone_index))
        for start in range(0, len(stone_index), self.batch_size):
            chunk = slice(start, start + self.batch_size)
            features = candidate_features(stones, stone_index[chunk], T_world_stone[chunk], space, config=self.features)
            probabilities[chunk] = self.predict(features)
        return probabilities

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(K,) probabilities from (K, 3, n, n, n) features (`candidate_features`)."""
        torch = _torch()
        n = self.features.grid_points
        features = np.asarray(features)
        if features.ndim != 5 or features.shape[1:] != (3, n, n, n):
            raise InputError(f"features must be (K, 3, {n}, {n}, {n}), got {features.shape}")
        out = np.empty(len(features))
        with torch.inference_mode():
            for start in range(0, len(features), self.batch_size):
                batch = canonical_orientation(np.asarray(features[start:start + self.batch_size], dtype=np.float32))
                x = torch.from_numpy(batch).contiguous(memory_format=torch.channels_last_3d)
                out[start:start + len(x)] = torch.sigmoid(self.network(x)[:, 0]).double().numpy()
        return out

    def save(self, path: str | os.PathLike) -> None:
        """Write the model file (format, version, architecture, weights, metadata), atomically."""
        torch = _torch()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {key: value.detach().cpu().contiguous() for key, value in self.network.state_dict().items()}
        outputs = int(self.network[-1].out_features)
        blob = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "width": self.width, "outputs": outputs,
                "features": asdict(self.features),
                "state_dict": state, "metadata": self.metadata}
        temporary = path.with_name(path.name + ".tmp")
        torch.save(blob, temporary)
        os.replace(temporary, path)

    def close(self) -> None:
        """Drop the network (the classifier cannot be called afterwards)."""
        self.network = None


def default_model_path() -> Path:
    """Path of the model shipped with drystone."""
    return Path(str(resources.files("drystone.planning").joinpath("models", DEFAULT_MODEL)))


def load_classifier(path: str | os.PathLike | None = None) -> SDFClassifier:
    """The classifier in a model file written by `SDFClassifier.save` (None: the shipped model).

    Raises InputError naming the file when it is not such a model, has another version, or its
    weights do not fit the architecture it declares (a tensor of another shape, missing or extra).
    """
    torch = _torch()
    path = default_model_path() if path is None else Path(path)
    if not path.is_file():
        raise InputError(f"classifier model file {str(path)!r} does not exist")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises several kinds for a file that is not a torch archive
        raise InputError(f"{str(path)!r} is not a drystone placeability model (torch could not read it: {error})") from None
    if not isinstance(blob, dict) or blob.get("format") != MODEL_FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise InputError(f"{str(path)!r} is not a drystone placeability model: format {found!r}, expected {MODEL_FORMAT!r}")
    if blob.get("version") != MODEL_VERSION:
        raise InputError(f"{str(path)!r} has model version {blob.get('version')!r}; this drystone reads version {MODEL_VERSION}")
    try:
        features = FeatureConfig(**blob["features"])
        width = int(blob["width"])
        network = build_network(width=width, grid_points=features.grid_points, outputs=int(blob.get("outputs", OUTPUTS)))
    except (KeyError, TypeError) as error:
        raise InputError(f"{str(path)!r} lacks a valid architecture entry ({error})") from None
    expected = network.state_dict()
    given = blob.get("state_dict", {})
    missing = sorted(set(expected) - set(given))
    extra = sorted(set(given) - set(expected))
    if missing or extra:
        raise InputError(f"{str(path)!r} does not match the placeability network of width {width}: "
                         f"missing weights {missing[:3]}, unexpected weights {extra[:3]}")
    for key, tensor in expected.items():
        if tuple(given[key].shape) != tuple(tensor.shape):
            raise InputError(f"{str(path)!r} does not match the placeability network of width {width}: weight {key!r} "
                             f"has shape {tuple(given[key].shape)}, expected {tuple(tensor.shape)}")
    network.load_state_dict(given)
    network = network.to(memory_format=torch.channels_last_3d)
    return SDFClassifier(network, features=features, width=width, metadata=blob.get("metadata", {}))


__all__ = [
    "DEFAULT_MODEL",
    "MODEL_FORMAT",
    "MODEL_VERSION",
    "OUTPUTS",
    "FeatureConfig",
    "SDFClassifier",
    "build_network",
    "candidate_boxes",
    "candidate_features",
    "canonical_orientation",
    "default_model_path",
    "field_values",
    "lattice_values",
    "load_classifier",
]
