"""Training data, training and evaluation of the placeability classifier (paper, "Classification":
"trained ... on hand-labeled three-channel SDFs from a database of candidate solutions in
automatically generated walls (fig. S3)").

Dataset (:func:`generate_dataset`). Each job is one automatically generated wall: a straight wall
of random length, thickness and batter (`DatasetConfig`), its own generated stones (so a test
set of walls holds stones never seen in training), a first course laid along both faces
(`drystone.planning.courses.lay_course`), then ``iterations`` planner-like rounds: rim, seeds,
TICR and the physics check (the planner's stages 1-2), and for every stable candidate the three
SDF channels (`drystone.planning.classifier.candidate_features`) and the label of
`drystone.planning.labels.label_candidates`. Between rounds the fittest compatible placeable
candidates are placed, so later rounds label candidates on stones, over joints. Each wall is
written to its own ``wall-NNNN.npz`` (atomically) in the dataset directory: an interrupted run
resumes where it stopped; a finished one is not redone.

Labels may be replaced by a user's own (`read_labels_csv`: candidate id, 0/1).

Training (:func:`train_classifier`): binary cross-entropy with AdamW, class-balanced loss weights,
which rules failed as auxiliary targets, features in the canonical orientation
(`drystone.planning.classifier.canonical_orientation`) and mirrored along the wall at random
(the labels do not change under either; a mirror across the wall's centre surface is not needed
on top: the canonical orientation already puts the nearer face at +y, which such a mirror would
undo). With a validation set (`train_from_directory`: the last tenth of the training walls,
never the test walls) the weights of the epoch with the best validation accuracy are kept, and
the decision threshold that maximises it is folded into the output's bias (0.5 stays the
threshold, the planner's ``min_probability``).
Evaluation (:func:`evaluate_classifier`): accuracy, precision, recall on the placeable class.
"""

from __future__ import annotations

import copy
import csv
import io
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from drystone.errors import InputError
from drystone.geometry.io import atomic_write_bytes
from drystone.planning.classifier import (
    FeatureConfig,
    SDFClassifier,
    build_network,
    candidate_features,
    canonical_orientation,
)
from drystone.planning.labels import RULES, LabelConfig, label_candidates, perturbed_poses

DATASET_VERSION = 1
"""The ``version`` entry of every wall file."""


@dataclass(frozen=True, kw_only=True)
class DatasetConfig:
    """What walls the dataset is made from. Small walls and inventories keep one wall to about
    5-6 min on one loaded core, about 160 candidates (measured: 14 walls, 2,281 candidates, two
    processes on a shared 2-core machine, with ``repeat_labels``; the convex decomposition of each
    wall's 16 new stones is a large part of it)."""

    walls: int = 40
    """Generated walls (jobs)."""
    length_range_m: tuple[float, float] = (3.0, 6.0)
    """Wall length, drawn uniformly."""
    thickness_range_m: tuple[float, float] = (1.2, 1.8)
    """Mean thickness (paper's walls: 1.7 and 1.8 m)."""
    rake_range_deg: tuple[float, float] = (0.0, 6.0)
    """Batter of both faces (paper: 3 deg)."""
    height_m: float = 2.0
    """Design height (only the first two courses are built)."""
    course_stones: int = 8
    """Stones generated for the first course (those that do not fit are left out)."""
    inventory_stones: int = 8
    """Stones in the inventory."""
    intermediate_axis_range_m: tuple[float, float] = (0.35, 0.9)
    """Stone size I (the generator's range; the paper's stones were 0.3-1.8 m)."""
    course_gap_range_m: tuple[float, float] = (0.02, 0.25)
    """Gap between the first course's stones, drawn per wall."""
    seeds: int = 1500
    """Seeds per round (the planner's n; paper 2x10^4)."""
    top: int = 250
    """Registered candidates through physics per round (the planner's n_top; paper 5x10^3)."""
    passes: int = 1
    """Registration-plus-physics passes (the planner: 2)."""
    iterations: int = 2
    """Rounds per wall; after each, up to ``place_per_iteration`` placeable candidates are placed."""
    place_per_iteration: int = 4
    """Placements added between rounds."""
    seed: int = 0
    """Master seed: wall j uses the generator seeded with (seed, j)."""
    repeat_labels: bool = False
    """Label every candidate a second time at a pose perturbed by ``repeat_perturbation``
    (``failed_repeat`` in the wall file): how repeatable each rule is, the look-ahead's physics
    above all. Doubles the look-ahead's cost."""
    repeat_perturbation: tuple[float, float] = (0.002, 0.2)
    """Standard deviation of the repeat's pose perturbation: metres per axis, degrees per axis."""

    def __post_init__(self) -> None:
        if self.walls < 1 or self.iterations < 1 or self.seeds < 1 or self.top < 1 or self.passes not in (1, 2):
            raise InputError(f"walls, iterations, seeds, top must be >= 1 and passes 1 or 2, got {self.walls}, "
                             f"{self.iterations}, {self.seeds}, {self.top}, {self.passes}")
        for name in ("length_range_m", "thickness_range_m", "rake_range_deg", "intermediate_axis_range_m", "course_gap_range_m"):
            low, high = getattr(self, name)
            if not (np.isfinite(low) and np.isfinite(high) and 0 <= low <= high):
                raise InputError(f"{name} must be (low, high) with 0 <= low <= high, got {(low, high)}")


@dataclass(frozen=True, kw_only=True)
class Dataset:
    """Labelled candidates: features, labels and where each came from."""

    features: np.ndarray
    """(K, 3, n, n, n) float16 or float32 SDF channels (`candidate_features`)."""
    labels: np.ndarray
    """(K,) int8: 1 placeable, 0 not."""
    candidate_ids: np.ndarray
    """(K,) str: ``w<wall>-i<round>-c<candidate>``, unique; the key of a user's label CSV."""
    stone_ids: np.ndarray
    """(K,) str: the candidate's stone (ids are unique per wall: ``g<wall>-<n>``)."""
    groups: np.ndarray
    """(K,) int64: the wall; splits by group keep test stones out of training."""
    failed: np.ndarray
    """(K, 4) bool: which labelling rules (labels.RULES) failed."""

    def __post_init__(self) -> None:
        k = len(self.labels)
        for name in ("features", "candidate_ids", "stone_ids", "groups", "failed"):
            if len(getattr(self, name)) != k:
                raise InputError(f"{name} must have one entry per label ({k}), got {len(getattr(self, name))}")

    def __len__(self) -> int:
        return len(self.labels)

    def subset(self, mask: np.ndarray) -> Dataset:
        """The candidates where ``mask`` ((K,) bool or indices) selects."""
        return Dataset(features=self.features[mask], labels=self.labels[mask], candidate_ids=self.candidate_ids[mask],
                       stone_ids=self.stone_ids[mask], groups=self.groups[mask], failed=self.failed[mask])

    def split(self, test_groups: Sequence[int]) -> tuple[Dataset, Dataset]:
        """(train, test) by wall: the test set's stones were never seen in training."""
        test = np.isin(self.groups, np.asarray(test_groups))
        return self.subset(~test), self.subset(test)

    def with_labels(self, labels: dict[str, int]) -> Dataset:
        """Only the candidates in ``labels`` (candidate id -> 0/1), labelled by it."""
        keep = np.array([c in labels for c in self.candidate_ids], dtype=bool)
        if not keep.any():
            raise InputError("no candidate id of the label file occurs in the dataset")
        chosen = self.subset(keep)
        new = np.array([labels[c] for c in chosen.candidate_ids], dtype=np.int8)
        return Dataset(features=chosen.features, labels=new, candidate_ids=chosen.candidate_ids,
                       stone_ids=chosen.stone_ids, groups=chosen.groups, failed=chosen.failed)


# --- generation --------------------------------------------------------------------------------------


def _wall_path(directory: Path, index: int) -> Path:
    return directory / f"wall-{index:04d}.npz"


def generate_wall(index: int, *, config: DatasetConfig = DatasetConfig(), features: FeatureConfig = FeatureConfig(),
                  labels: LabelConfig = LabelConfig(), parts=None) -> dict[str, np.ndarray]:
    """The labelled candidates of generated wall ``index`` (module docstring) as arrays."""
    from drystone.stones.digitize import stone_from_mesh
    from drystone.planning.courses import lay_course
    from drystone.planning.physics_check import (
        ConvexPartsCache,
        physics_world,
        register_and_check,
    )
    from drystone.planning.registration import search_space, stone_samples
    from drystone.planning.rim import find_rim
    from drystone.planning.scene import Scene
    from drystone.planning.seeding import SeedingConfig, seed_candidates
    from drystone.planning.subset import (
        candidate_conflicts,
        candidate_fitness,
        select_subset,
    )
    from drystone.planning.wall import WallDesign, wall_from_design
    from drystone.sim.stones import StoneGeneratorConfig, generate_stones

    parts = parts if parts is not None else ConvexPartsCache()
    rng = np.random.default_rng([config.seed, index])
    label_rng = np.random.default_rng([config.seed, index, 1])  # rule 4's repeated trials
    repeat_rng = np.random.default_rng([config.seed, index, 2])  # its own: the walls do not depend on repeat_labels
    length = rng.uniform(*config.length_range_m)
    rake = rng.uniform(*config.rake_range_deg)
    wall = wall_from_design(WallDesign(name=f"generated-{index}", path_xy_m=((0.0, 0.0), (length, 0.0)),
                                       height_m=config.height_m, mean_thickness_m=rng.uniform(*config.thickness_range_m),
                                       rake_deg=(rake, rake)))
    generated = generate_stones(config.course_stones + config.inventory_stones, seed=int(rng.integers(2**31)),
                                config=StoneGeneratorConfig(intermediate_axis_range_m=config.intermediate_axis_range_m))
    stones = [stone_from_mesh(g.vertices, g.faces, stone_id=f"g{index:04d}-{i:04d}", density_kg_m3=g.density_kg_m3,
                              provenance={"source": "generated stone mesh (a perfect scan)", "seed": g.seed}).stone
              for i, g in enumerate(generated)]
    scene, _ = lay_course(wall, Scene.flat_ground((-2.0, -3.0), (length + 2.0, 3.0)), stones[: config.course_stones],
                          gap_m=rng.uniform(*config.course_gap_range_m))
    inventory = list(stones[config.course_stones:])
    out: dict[str, list] = {"features": [], "labels": [], "candidate_ids": [], "stone_ids": [], "failed": [],
                            "outward_slope_deg": [], "gaps_m": [], "lap_m": [], "neighbours": [], "failed_repeat": []}
    for iteration in range(config.iterations):
        if not inventory:
            break
        rim = find_rim(wall, scene)
        if not rim.ok:
            break
        seeds = seed_candidates(wall, rim, inventory, config=SeedingConfig(max_seeds=config.seeds),
                                seed=int(rng.integers(2**31)))
        if len(seeds) == 0:
            break
        space = search_space(wall, scene)
        world = physics_world(scene, parts)
        checked = register_and_check(inventory, seeds.stone_index, seeds.T_world_stone, space, world, parts, top=config.top,
                                     passes=config.passes, samples=[stone_samples(s) for s in inventory], workers=1)
        keep = np.flatnonzero(checked.survived)
        if len(keep) == 0:
            world.close()
            break
        stone_index, poses = checked.stone_index[keep], checked.T_world_stone[keep]
        conflicts = candidate_conflicts(inventory, stone_index, poses)
        labelled = label_candidates(wall, scene, inventory, stone_index, poses, world=world, parts=parts,
                                    conflicts=conflicts, config=labels, rng=label_rng)
        if config.repeat_labels:
            repeat = label_candidates(wall, scene, inventory, stone_index,
                                      perturbed_poses(poses, repeat_rng, *config.repeat_perturbation), world=world, parts=parts,
                                      conflicts=conflicts, config=labels)
            out["failed_repeat"].append(repeat.failed)
        world.close()
        out["outward_slope_deg"].append(labelled.outward_slope_deg)
        out["gaps_m"].append(labelled.gaps_m)
        out["lap_m"].append(labelled.lap_m)
        out["neighbours"].append(labelled.neighbours)
        out["features"].append(candidate_features(inventory, stone_index, poses, space, config=features).astype(np.float16))
        out["labels"].append(labelled.placeable.astype(np.int8))
        out["candidate_ids"] += [f"w{index:04d}-i{iteration}-c{k:04d}" for k in range(len(keep))]
        out["stone_ids"] += [inventory[int(i)].id for i in stone_index]
        out["failed"].append(labelled.failed)
        placeable = np.flatnonzero(labelled.placeable)
        if iteration + 1 == config.iterations or len(placeable) == 0:
            continue
        # Build on: the fittest compatible placeable candidates (Eq. 10), up to place_per_iteration.
        fitness = candidate_fitness(checked.rmse_m[keep[placeable]], np.ones(len(placeable)), checked.contacts[keep[placeable]],
                                    poses[placeable, 2, 3])
        chosen = select_subset(fitness, candidate_conflicts(inventory, stone_index[placeable], poses[placeable])).chosen
        chosen = chosen[np.argsort(-fitness[chosen], kind="stable")][: config.place_per_iteration]
        used = set()
        for c in chosen:
            scene = scene.with_stone(inventory[int(stone_index[placeable[c]])], poses[placeable[c]])
            used.add(int(stone_index[placeable[c]]))
        inventory = [s for i, s in enumerate(inventory) if i not in used]
    n = features.grid_points
    return {
        "version": np.array(DATASET_VERSION),
        "features": np.concatenate(out["features"]) if out["features"] else np.zeros((0, 3, n, n, n), np.float16),
        "labels": np.concatenate(out["labels"]) if out["labels"] else np.zeros(0, np.int8),
        "candidate_ids": np.array(out["candidate_ids"], dtype=str),
        "stone_ids": np.array(out["stone_ids"], dtype=str),
        "failed": np.concatenate(out["failed"]) if out["failed"] else np.zeros((0, len(RULES)), bool),
        "group": np.array(index),
        # The rules' measurements (labels.Labels), for analysis; read_dataset does not need them.
        "outward_slope_deg": np.concatenate(out["outward_slope_deg"]) if out["outward_slope_deg"] else np.zeros(0),
        "gaps_m": np.concatenate(out["gaps_m"]) if out["gaps_m"] else np.zeros((0, 2)),
        "lap_m": np.concatenate(out["lap_m"]) if out["lap_m"] else np.zeros(0),
        "neighbours": np.concatenate(out["neighbours"]) if out["neighbours"] else np.zeros(0, np.int64),
        **({"failed_repeat": np.concatenate(out["failed_repeat"]) if out["failed_repeat"] else np.zeros((0, len(RULES)), bool)}
           if config.repeat_labels else {}),
    }


def generate_dataset(
    directory: str | os.PathLike,
    *,
    config: DatasetConfig = DatasetConfig(),
    features: FeatureConfig = FeatureConfig(),
    labels: LabelConfig = LabelConfig(),
    parts_directory: str | os.PathLike | None = None,
    indices: Sequence[int] | None = None,
    progress: Callable[[int, int, int], None] | None = None,
) -> Path:
    """Generate (or resume) the dataset in ``directory``: one ``wall-NNNN.npz`` per wall, each
    written atomically once done; walls already there are skipped, so an interrupted run resumes
    and a larger ``config.walls`` extends the dataset. ``indices``: the walls to make, in this
    order (default 0 .. walls - 1), so that several processes can share one directory. ``progress(done, total,
    candidates)`` is called after each wall. Returns the directory."""
    from drystone.planning.physics_check import ConvexPartsCache

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    import json

    # Every setting but the number of walls must match the files already there (more walls extend it).
    settings = {"dataset": {k: v for k, v in asdict(config).items() if k != "walls"}, "features": asdict(features),
                "labels": asdict(labels)}
    settings = json.loads(json.dumps(settings))
    manifest = directory / "settings.json"
    if manifest.exists():
        before = json.loads(manifest.read_text())
        before.get("dataset", {}).pop("walls", None)
        if before != settings:
            raise InputError(f"{str(directory)!r} holds a dataset made with other settings ({manifest}); use another directory")
    atomic_write_bytes(manifest, json.dumps(settings, indent=1, sort_keys=True).encode())
    parts = ConvexPartsCache(parts_directory)
    candidates = 0
    indices = list(range(config.walls)) if indices is None else [int(i) for i in indices]
    for done, index in enumerate(indices, start=1):
        if not 0 <= index < config.walls:
            raise InputError(f"indices must lie in [0, {config.walls}), got {index}")
        path = _wall_path(directory, index)
        if not path.exists():
            arrays = generate_wall(index, config=config, features=features, labels=labels, parts=parts)
            buffer = io.BytesIO()
            np.savez_compressed(buffer, **arrays)
            atomic_write_bytes(path, buffer.getvalue())
        with np.load(path) as data:
            candidates += len(data["labels"])
        if progress is not None:
            progress(done, len(indices), candidates)
    return directory


def read_dataset(directory: str | os.PathLike) -> Dataset:
    """Every wall file of a dataset directory, in wall order."""
    directory = Path(directory)
    paths = sorted(directory.glob("wall-*.npz"))
    if not paths:
        raise InputError(f"{str(directory)!r} holds no dataset (no wall-*.npz files)")
    parts: dict[str, list] = {"features": [], "labels": [], "candidate_ids": [], "stone_ids": [], "groups": [], "failed": []}
    for path in paths:
        with np.load(path) as data:
            if int(data["version"]) != DATASET_VERSION:
                raise InputError(f"{path} has dataset version {int(data['version'])}; this drystone reads {DATASET_VERSION}")
            count = len(data["labels"])
            parts["features"].append(data["features"])
            parts["labels"].append(data["labels"])
            parts["candidate_ids"].append(data["candidate_ids"])
            parts["stone_ids"].append(data["stone_ids"])
            parts["groups"].append(np.full(count, int(data["group"]), dtype=np.int64))
            parts["failed"].append(data["failed"])
    return Dataset(**{key: np.concatenate(value) for key, value in parts.items()})


def read_labels_csv(path: str | os.PathLike) -> dict[str, int]:
    """A user's labels: a CSV of ``candidate_id,label`` rows (label 0 or 1; a header row with
    these names is optional). Returns candidate id -> label."""
    labels: dict[str, int] = {}
    with open(path, newline="") as handle:
        for number, row in enumerate(csv.reader(handle), start=1):
            if not row or (number == 1 and row[0].strip().lower() in ("candidate_id", "id")):
                continue
            if len(row) < 2 or row[1].strip() not in ("0", "1"):
                raise InputError(f"{path}, line {number}: expected 'candidate_id,0' or 'candidate_id,1', got {row!r}")
            labels[row[0].strip()] = int(row[1].strip())
    if not labels:
        raise InputError(f"{path} holds no labels")
    return labels


# --- training and evaluation -------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class TrainingConfig:
    """Optimiser settings (tuned here; the paper gives none)."""

    width: int = 8
    """Channels of the network's first level (classifier.build_network)."""
    epochs: int = 24
    """Passes over the training set; the best epoch on the validation walls is kept. Chosen by
    validation accuracy (1 wall, 210 candidates; 1,605 training candidates): 24 epochs at
    learning rate 1e-3 and rule weight 1: 72.4 % (best at the last epoch); 20 at 2e-3 and rule
    weight 2: 67.1 %. Both gave 68.5 % on the test walls. On 41 training walls (6,963
    candidates; 5 validation walls, 778 candidates) the best epoch was the 19th of 24 (79.8 %)."""
    batch_size: int = 32
    """Samples per step."""
    learning_rate: float = 1e-3
    """Adam step size (one-cycle schedule); see ``epochs`` for the figures that chose it."""
    weight_decay: float = 1e-4
    """Adam L2 penalty."""
    rule_weight: float = 1.0
    """Weight of the auxiliary loss on which labelling rules failed (a user's labels have none: 0);
    see ``epochs``."""
    augment: bool = True
    """Random mirrors along the wall (label-preserving; after classifier.canonical_orientation)."""
    shift_cells: int = 2
    """With ``augment``: the features also moved by a random whole number of grid cells, up to
    this many along each axis, the edges repeated (the scene moved against the grid: the labels
    do not change). 57 walls (6,963 training candidates), 24 epochs: 79.8 % on the validation
    walls against 80.1 % without, 76.8 % against 75.2 % on the test walls, and less overfit
    (78.7 % against 80.9 % on the training walls). 0: no shift."""
    threads: int = 1
    """torch CPU threads."""
    seed: int = 0
    """Seed of initialisation, shuffling and augmentation."""

    def __post_init__(self) -> None:
        if isinstance(self.shift_cells, bool) or not isinstance(self.shift_cells, int) or self.shift_cells < 0:
            raise InputError(f"shift_cells must be a whole number >= 0, got {self.shift_cells!r}")


@dataclass(frozen=True, kw_only=True)
class Evaluation:
    """How well predictions match labels (placeable is the positive class)."""

    accuracy: float
    """Share of candidates predicted right."""
    precision: float
    """Of the candidates predicted placeable, the share that are (NaN if none predicted)."""
    recall: float
    """Of the placeable candidates, the share predicted so (NaN if none)."""
    count: int
    """Candidates evaluated."""
    confusion: np.ndarray
    """(2, 2) int64: [label, prediction] counts."""
    threshold: float
    """Probabilities at or above it are predicted placeable."""

    def summary(self) -> str:
        """One line: count, accuracy, precision, recall."""
        return (f"{self.count} candidates: accuracy {100 * self.accuracy:.1f} %, precision {100 * self.precision:.1f} %, "
                f"recall {100 * self.recall:.1f} % (threshold {self.threshold:.2f}; placeable {int(self.confusion[1].sum())})")


def evaluate_predictions(labels: np.ndarray, probabilities: np.ndarray, *, threshold: float = 0.5) -> Evaluation:
    """Accuracy, precision and recall of ``probabilities >= threshold`` against 0/1 ``labels``."""
    labels = np.asarray(labels).astype(np.int64)
    probabilities = np.asarray(probabilities, dtype=float)
    if labels.shape != probabilities.shape or labels.ndim != 1 or len(labels) == 0:
        raise InputError(f"labels and probabilities must be equal non-empty (K,), got {labels.shape} and {probabilities.shape}")
    predicted = (probabilities >= threshold).astype(np.int64)
    confusion = np.zeros((2, 2), dtype=np.int64)
    np.add.at(confusion, (labels, predicted), 1)
    tp, fp, fn = confusion[1, 1], confusion[0, 1], confusion[1, 0]
    return Evaluation(accuracy=float(np.trace(confusion) / len(labels)),
                      precision=float(tp / (tp + fp)) if tp + fp else float("nan"),
                      recall=float(tp / (tp + fn)) if tp + fn else float("nan"), count=len(labels),
                      confusion=confusion, threshold=threshold)


def evaluate_classifier(classifier: SDFClassifier, dataset: Dataset, *, threshold: float = 0.5) -> Evaluation:
    """`evaluate_predictions` of the classifier on a dataset's features."""
    return evaluate_predictions(dataset.labels, classifier.predict(dataset.features), threshold=threshold)


def _augment(torch, x, generator, shift_cells: int = 0):
    # After canonical_orientation only the mirror along the wall (grid x) leaves the labels as they
    # are; moving the whole box by whole cells does too (its edges repeated, not wrapped around).
    x = x.flip(2) if torch.rand((), generator=generator) < 0.5 else x
    if shift_cells <= 0:
        return x
    n = x.shape[-1]
    o = torch.randint(0, 2 * shift_cells + 1, (3,), generator=generator).tolist()
    padded = torch.nn.functional.pad(x, (shift_cells,) * 6, mode="replicate")
    return padded[:, :, o[0]:o[0] + n, o[1]:o[1] + n, o[2]:o[2] + n]


def train_classifier(
    train: Dataset,
    *,
    validation: Dataset | None = None,
    config: TrainingConfig = TrainingConfig(),
    features: FeatureConfig = FeatureConfig(),
    progress: Callable[[int, int, float, Evaluation | None], None] | None = None,
) -> tuple[SDFClassifier, list[dict]]:
    """Train a classifier on ``train`` (module docstring). ``progress(epoch, epochs, loss,
    validation evaluation or None)`` after each epoch. Returns the classifier and per-epoch history."""
    import torch

    if len(train) < 2 or len(np.unique(train.labels)) < 2:
        raise InputError(f"training needs both labels among at least 2 candidates, got {len(train)} with labels "
                         f"{np.unique(train.labels).tolist()}")
    n = features.grid_points
    if train.features.shape[1:] != (3, n, n, n):
        raise InputError(f"train.features must be (K, 3, {n}, {n}, {n}), got {train.features.shape}")
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    network = build_network(width=config.width, grid_points=n).to(memory_format=torch.channels_last_3d)
    x_all = torch.from_numpy(np.asarray(train.features))  # float16 kept: 0.2 MB a sample as float32
    y_all = torch.from_numpy(train.labels.astype(np.float32))
    rules_all = torch.from_numpy(train.failed.astype(np.float32))
    positive = float(y_all.mean())
    pos_weight = torch.tensor((1.0 - positive) / max(positive, 1e-6))  # balance the two classes
    placeable_loss = torch.nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    rules_loss = torch.nn.BCEWithLogitsLoss()

    def loss_fn(logits, index):
        # Placeability, plus which rules failed as auxiliary targets (classifier.OUTPUTS).
        return placeable_loss(logits[:, 0], y_all[index]) + config.rule_weight * rules_loss(logits[:, 1:], rules_all[index])
    optimiser = torch.optim.AdamW(network.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    steps = config.epochs * -(-len(train) // config.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=config.learning_rate, total_steps=steps)
    history = []
    best = None  # (validation accuracy, epoch, weights)
    classifier = SDFClassifier(network, features=features, width=config.width)
    try:
        for epoch in range(config.epochs):
            network.train()
            order = torch.randperm(len(train), generator=generator)
            total, start = 0.0, time.perf_counter()
            for begin in range(0, len(train), config.batch_size):
                index = order[begin:begin + config.batch_size]
                if len(index) < 2:
                    continue
                x = torch.from_numpy(canonical_orientation(x_all[index].float().numpy()))
                if config.augment:
                    x = _augment(torch, x, generator, config.shift_cells)
                x = x.contiguous(memory_format=torch.channels_last_3d)
                loss = loss_fn(network(x), index)
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                schedule.step()
                total += float(loss.detach()) * len(index)
            network.eval()
            evaluation = evaluate_classifier(classifier, validation) if validation is not None and len(validation) else None
            record = {"epoch": epoch + 1, "loss": total / len(train), "seconds": time.perf_counter() - start}
            if evaluation is not None:
                record.update(accuracy=evaluation.accuracy, precision=evaluation.precision, recall=evaluation.recall)
            history.append(record)
            if evaluation is not None and (best is None or evaluation.accuracy > best[0]):
                best = (evaluation.accuracy, epoch + 1, copy.deepcopy(network.state_dict()))
            if progress is not None:
                progress(epoch + 1, config.epochs, record["loss"], evaluation)
        threshold = 0.5
        if best is not None:
            # Early stopping: the weights of the epoch with the best validation accuracy; then the
            # decision threshold that maximises it, folded into the placeability output's bias so that
            # 0.5 stays the threshold (the planner's min_probability).
            network.load_state_dict(best[2])
            network.eval()
            probabilities = classifier.predict(validation.features)
            grid = np.round(np.arange(0.2, 0.81, 0.025), 3)
            scores = [evaluate_predictions(validation.labels, probabilities, threshold=t).accuracy for t in grid]
            threshold = float(grid[int(np.argmax(np.asarray(scores) + 1e-9 * -np.abs(grid - 0.5)))])
            with torch.no_grad():
                network[-1].bias[0] -= float(np.log(threshold / (1.0 - threshold)))
    finally:
        torch.set_num_threads(previous_threads)
    network.eval()
    classifier.metadata = {"training": asdict(config), "train_candidates": len(train),
                           "train_placeable_fraction": positive}
    if best is not None:
        classifier.metadata.update(best_epoch=best[1], validation_accuracy=best[0], validation_candidates=len(validation),
                                   threshold_folded=threshold)
    return classifier, history


# --- what the CLI calls (drystone classifier dataset|train|evaluate) -----------------------------------


def held_out_walls(dataset: Dataset, *, fraction: float = 0.2) -> np.ndarray:
    """The last ``fraction`` of the dataset's walls (at least one): the default test set. Each
    wall has its own generated stones, so these stones are never seen in training."""
    if not 0.0 < fraction < 1.0:
        raise InputError(f"fraction must lie in (0, 1), got {fraction}")
    walls = np.unique(dataset.groups)
    if len(walls) < 2:
        raise InputError(f"a train/test split by wall needs at least 2 walls, the dataset has {len(walls)}")
    return walls[-max(1, round(fraction * len(walls))):]


def train_from_directory(
    directory: str | os.PathLike,
    output: str | os.PathLike,
    *,
    labels_csv: str | os.PathLike | None = None,
    test_fraction: float = 0.2,
    validation_fraction: float = 0.1,
    config: TrainingConfig = TrainingConfig(),
    progress: Callable[[int, int, float, Evaluation | None], None] | None = None,
) -> tuple[Evaluation, Evaluation]:
    """``drystone classifier train``: train on the dataset's walls but the held-out ones
    (`held_out_walls`), with a user's labels if given, save the model to ``output``. The last
    ``validation_fraction`` of the training walls (at least one; 0: none) are kept out of training
    for early stopping and the decision threshold (`train_classifier`); the test walls are never
    looked at before the final evaluation. Returns the (train, test) evaluations; the test walls
    and figures are stored in the model's metadata."""
    dataset = read_dataset(directory)
    if labels_csv is not None:
        dataset = dataset.with_labels(read_labels_csv(labels_csv))
        config = replace(config, rule_weight=0.0)  # the rules' verdicts do not explain a user's labels
    test_walls = held_out_walls(dataset, fraction=test_fraction)
    train, test = dataset.split(test_walls)
    validation_walls = np.zeros(0, dtype=np.int64)
    if validation_fraction > 0:
        validation_walls = held_out_walls(train, fraction=validation_fraction)
    train, validation = train.split(validation_walls)
    n = int(train.features.shape[-1])
    features = FeatureConfig(**{**asdict(FeatureConfig()), "grid_points": n})
    classifier, history = train_classifier(train, validation=validation if len(validation) else None, config=config,
                                           features=features, progress=progress)
    on_train, on_test = evaluate_classifier(classifier, train), evaluate_classifier(classifier, test)
    classifier.metadata.update({
        "dataset": str(directory), "labels": "user CSV" if labels_csv is not None else "drystone.planning.labels rules",
        "validation_walls": validation_walls.tolist(), "test_walls": test_walls.tolist(), "test_candidates": len(test),
        "test_accuracy": on_test.accuracy, "test_precision": on_test.precision, "test_recall": on_test.recall,
        "history": history,
    })
    classifier.save(output)
    return on_train, on_test


def evaluate_from_directory(
    directory: str | os.PathLike,
    *,
    model: str | os.PathLike | None = None,
    labels_csv: str | os.PathLike | None = None,
    walls: Sequence[int] | None = None,
) -> Evaluation:
    """``drystone classifier evaluate``: a model (None: the shipped one) on a dataset's walls
    (None: the walls the model was not trained on, from its metadata, else all)."""
    from drystone.planning.classifier import load_classifier

    classifier = load_classifier(model)
    dataset = read_dataset(directory)
    if labels_csv is not None:
        dataset = dataset.with_labels(read_labels_csv(labels_csv))
    if walls is None and "test_walls" in classifier.metadata:
        walls = classifier.metadata["test_walls"]
    if walls is not None:
        dataset = dataset.subset(np.isin(dataset.groups, np.asarray(walls)))
    if len(dataset) == 0:
        raise InputError(f"no candidate of walls {list(walls or [])} in {str(directory)!r}")
    if dataset.features.shape[-1] != classifier.features.grid_points:
        raise InputError(f"the dataset's grids have {dataset.features.shape[-1]} nodes per axis, the model expects "
                         f"{classifier.features.grid_points}")
    return evaluate_classifier(classifier, dataset)


__all__ = [
    "DATASET_VERSION",
    "Dataset",
    "DatasetConfig",
    "Evaluation",
    "TrainingConfig",
    "evaluate_classifier",
    "evaluate_from_directory",
    "evaluate_predictions",
    "generate_dataset",
    "generate_wall",
    "held_out_walls",
    "read_dataset",
    "read_labels_csv",
    "train_classifier",
    "train_from_directory",
]
