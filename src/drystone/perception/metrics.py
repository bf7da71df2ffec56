"""3D instance metrics of an instance map against the simulator's truth (issue 9 acceptance).

Truth lives on the same voxels as the prediction: each voxel takes the majority of the
``truth_instance`` of the returns that fell into it (stone index >= 0, -1 terrain, -2 the machine).
A stone is *observed* when it owns at least one voxel; its *visible surface fraction* is the share
of samples of its true surface lying within ``tolerance_voxels`` voxel sizes of one of its own
returns. Predicted and true instances are voxel sets, matched at IoU >= 0.5 (unique at that
threshold). Reported:

- precision: matched predictions / predictions; recall: matched stones / observed stones, and
  ``recall_visible`` over the stones more than ``min_visible_fraction`` visible;
- ``mean_iou`` of the matched pairs;
- ``recall_seen`` and ``ap50_seen``: the same over the visible stones that at least one image
  shows, with a mask the oracle would report, once the map holds returns of them (the others no
  camera-based labelling could find);
- AP50: predictions ranked by confidence, each a true positive if it matches a not yet matched
  stone at IoU >= 0.5; the area under the interpolated precision-recall curve (VOC 2010+ / COCO
  all-point interpolation). ``ap50_visible`` counts only the stones more than
  ``min_visible_fraction`` visible; predictions matching a less visible stone are ignored there
  (COCO's "ignore" regions), neither true nor false positives.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from drystone.errors import InputError
from drystone.geometry.transforms import transform_points


@dataclass(frozen=True, kw_only=True, eq=False)
class InstanceMetrics:
    """3D instance metrics of one map."""

    precision: float
    recall: float
    recall_visible: float
    mean_iou: float
    ap50: float
    ap50_visible: float
    predicted: int
    """Predicted instances."""
    observed: int
    """Stones owning at least one voxel."""
    visible: int
    """Stones more than ``min_visible_fraction`` visible."""
    recall_seen: float = float("nan")
    """Recall over the stones more than ``min_visible_fraction`` visible that some image shows (a
    mask of at least the oracle's minimum area) at a time when the map already holds returns of
    them (``min_seen_returns`` from the sweeps up to that image): the 3D stage cannot label a stone
    that no camera looked at while the LiDARs had it."""
    ap50_seen: float = float("nan")
    seen: int = 0
    """Stones counted by ``recall_seen``."""
    matches: tuple[tuple[int, int, float], ...]
    """(predicted id, stone index, IoU) of the matched pairs."""
    visible_fraction: np.ndarray
    """(S,) visible surface fraction of each stone of the pile (NaN where not computed)."""

    def as_dict(self) -> dict:
        return {"precision": self.precision, "recall": self.recall, "recall_visible": self.recall_visible,
                "mean_iou": self.mean_iou, "ap50": self.ap50, "ap50_visible": self.ap50_visible,
                "recall_seen": self.recall_seen, "ap50_seen": self.ap50_seen,
                "predicted": self.predicted, "observed": self.observed, "visible": self.visible, "seen": self.seen}


def truth_voxel_labels(voxel_map, points_world: np.ndarray, truth_instance: np.ndarray) -> np.ndarray:
    """(V,) int64 majority truth label of each voxel of ``voxel_map`` over the returns
    ``points_world`` (N, 3) with labels ``truth_instance`` (N,); -3 where no return fell."""
    points_world = np.asarray(points_world, dtype=float).reshape(-1, 3)
    truth_instance = np.asarray(truth_instance, dtype=np.int64).reshape(-1)
    if len(points_world) != len(truth_instance):
        raise InputError(f"points_world and truth_instance must have the same length, got {len(points_world)} and {len(truth_instance)}")
    slots = voxel_map.lookup(points_world)
    keep = slots >= 0
    labels = np.full(voxel_map.size, -3, dtype=np.int64)
    if not keep.any():
        return labels
    shifted = truth_instance[keep] + 2  # -2 .. S-1 -> 0 .. S+1
    width = int(shifted.max()) + 1
    counts = np.bincount(slots[keep] * width + shifted, minlength=voxel_map.size * width).reshape(voxel_map.size, width)
    seen = counts.sum(axis=1) > 0
    labels[seen] = counts[seen].argmax(axis=1) - 2
    return labels


def frame_returns(frames: Iterable) -> tuple[np.ndarray, np.ndarray]:
    """All returns of the frames' sweeps in the believed world frame (M, 3) and their truth (M,)."""
    points, truth = [], []
    for frame in frames:
        for sweep in frame.sweeps:
            points.append(transform_points(np.asarray(sweep.T_world_sensor, dtype=float), np.asarray(sweep.points_sensor, dtype=float)))
            truth.append(np.asarray(sweep.truth_instance, dtype=np.int64))
    if not points:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    return np.concatenate(points), np.concatenate(truth)


def visible_surface_fraction(
    stones: Sequence[tuple[np.ndarray, np.ndarray]], points_world: np.ndarray, truth_instance: np.ndarray, *,
    tolerance_m: float, samples_per_m2: float = 2000.0, seed: int = 0,
) -> np.ndarray:
    """(S,) for each stone (world-frame vertices, faces): the fraction of surface samples (area
    uniform, ``samples_per_m2``, at least 200) within ``tolerance_m`` of a return labelled with that
    stone's index."""
    from scipy.spatial import cKDTree

    from drystone.geometry.sampling import sample_surface, triangle_areas

    points_world = np.asarray(points_world, dtype=float).reshape(-1, 3)
    truth_instance = np.asarray(truth_instance, dtype=np.int64).reshape(-1)
    rng = np.random.default_rng(seed)
    fraction = np.zeros(len(stones))
    order = np.argsort(truth_instance, kind="stable")
    sorted_truth = truth_instance[order]
    for index, (vertices, faces) in enumerate(stones):
        lo, hi = np.searchsorted(sorted_truth, [index, index + 1])
        if hi == lo:
            continue
        area = float(triangle_areas(np.asarray(vertices, dtype=float), np.asarray(faces, dtype=np.int64)).sum())
        samples, _, _ = sample_surface(vertices, faces, max(200, int(samples_per_m2 * area)), rng=rng)
        distance, _ = cKDTree(points_world[order[lo:hi]]).query(samples, distance_upper_bound=tolerance_m)
        fraction[index] = float(np.mean(distance <= tolerance_m))
    return fraction


def _average_precision(tp: np.ndarray, n_truth: int) -> float:
    """All-point interpolated AP of a ranked list of true (1) / false (0) positives."""
    if n_truth == 0 or len(tp) == 0:
        return 0.0
    tp_cum = np.cumsum(tp)
    precision = tp_cum / np.arange(1, len(tp) + 1)
    recall = tp_cum / n_truth
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    previous = np.r_[0.0, recall[:-1]]
    return float(np.sum((recall - previous) * precision))


def match_voxel_instances(
    predicted: np.ndarray, confidence: dict[int, float], truth: np.ndarray, *, eligible: np.ndarray | None = None,
    iou_threshold: float = 0.5, visible_fraction: np.ndarray | None = None,
) -> InstanceMetrics:
    """Metrics of per-voxel predicted ids ``predicted`` (V,) (>= 1 instance, else none) against
    per-voxel truth ``truth`` (V,) (>= 0 stone index, else none). Only ids in ``confidence``
    count as predictions. ``eligible`` (S,) bool marks the stones counted by ``recall_visible`` and
    ``ap50_visible`` (default: all observed)."""
    predicted = np.asarray(predicted, dtype=np.int64)
    truth = np.asarray(truth, dtype=np.int64)
    if predicted.shape != truth.shape:
        raise InputError(f"predicted and truth must have the same shape, got {predicted.shape} and {truth.shape}")
    if not 0.0 < iou_threshold <= 1.0:
        raise InputError(f"iou_threshold must be in (0, 1], got {iou_threshold}")
    ids = np.array(sorted(confidence), dtype=np.int64)
    stone_count = int(max(truth.max(initial=-1) + 1, 0 if eligible is None else len(eligible)))
    truth_size = np.bincount(truth[truth >= 0], minlength=stone_count)
    observed = truth_size > 0
    if eligible is not None:
        given = np.asarray(eligible, dtype=bool).reshape(-1)
        eligible = np.zeros(stone_count, dtype=bool)
        eligible[: len(given)] = given[:stone_count]
    eligible = observed if eligible is None else (eligible & observed)
    column = np.full(int(predicted.max(initial=0)) + 1, -1, dtype=np.int64)
    column[ids[ids < len(column)]] = np.arange(int(np.sum(ids < len(column))))
    pred_col = np.where(predicted >= 1, column[np.clip(predicted, 0, len(column) - 1)], -1)
    pred_size = np.bincount(pred_col[pred_col >= 0], minlength=len(ids))
    both = (pred_col >= 0) & (truth >= 0)
    inter = np.bincount(pred_col[both] * stone_count + truth[both], minlength=len(ids) * stone_count)
    inter = inter.reshape(len(ids), stone_count).astype(float)
    union = pred_size[:, None] + truth_size[None, :] - inter
    iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    best_stone = iou.argmax(axis=1) if stone_count else np.zeros(len(ids), dtype=np.int64)
    best_iou = iou[np.arange(len(ids)), best_stone] if stone_count else np.zeros(len(ids))
    is_match = best_iou >= iou_threshold  # IoU >= 0.5 pairs are unique both ways
    matches = tuple((int(ids[p]), int(best_stone[p]), float(best_iou[p])) for p in np.flatnonzero(is_match))
    n_match = len(matches)

    ranked = np.argsort([-confidence[int(i)] for i in ids], kind="stable")
    tp_all = is_match[ranked].astype(float)
    ignored = is_match[ranked] & ~eligible[best_stone[ranked]] if stone_count else np.zeros(len(ids), dtype=bool)
    tp_visible = tp_all[~ignored]
    n_observed, n_visible = int(observed.sum()), int(eligible.sum())
    matched_stones = np.zeros(stone_count, dtype=bool)
    matched_stones[[m[1] for m in matches]] = True
    return InstanceMetrics(
        precision=n_match / len(ids) if len(ids) else 0.0,
        recall=n_match / n_observed if n_observed else 0.0,
        recall_visible=float(matched_stones[eligible].mean()) if n_visible else 0.0,
        mean_iou=float(np.mean([m[2] for m in matches])) if matches else 0.0,
        ap50=_average_precision(tp_all, n_observed), ap50_visible=_average_precision(tp_visible, n_visible),
        predicted=len(ids), observed=n_observed, visible=n_visible, matches=matches,
        visible_fraction=np.full(stone_count, np.nan) if visible_fraction is None else np.asarray(visible_fraction, dtype=float))


def evaluate_instance_map(
    instance_map, frames: Sequence, stones: Sequence[tuple[np.ndarray, np.ndarray]], *,
    min_visible_fraction: float = 0.3, tolerance_voxels: float = 1.5, iou_threshold: float = 0.5, seed: int = 0,
    min_seen_returns: int = 20,
) -> InstanceMetrics:
    """Metrics of ``instance_map`` (an ``InstanceMap`` built from ``frames``) against the truth of
    the frames' returns and the pile's stones [(world vertices, faces)] indexed as in
    ``truth_instance`` (``[(s.vertices, s.faces) for s in pile.stones]``)."""
    if not 0.0 <= min_visible_fraction < 1.0:
        raise InputError(f"min_visible_fraction must be in [0, 1), got {min_visible_fraction}")
    points, truth = frame_returns(frames)
    voxel_truth = truth_voxel_labels(instance_map.voxel_map, points, truth)
    size = instance_map.voxel_map.config.voxel_size_m
    fraction = visible_surface_fraction(stones, points, truth, tolerance_m=tolerance_voxels * size, seed=seed)
    from dataclasses import replace

    from drystone.perception.pipeline import ORACLE_MIN_AREA_FRACTION

    confidence = {s.id: s.confidence for s in instance_map.instances()}
    eligible = fraction > min_visible_fraction
    predicted = np.where(np.isin(instance_map.voxel_labels, list(confidence)), instance_map.voxel_labels, -1)
    truth_labels = np.where(voxel_truth >= 0, voxel_truth, -1)
    result = match_voxel_instances(predicted, confidence, truth_labels, eligible=eligible, iou_threshold=iou_threshold,
                                   visible_fraction=fraction)
    in_an_image = np.zeros(len(stones), dtype=bool)
    returns_so_far = np.zeros(len(stones), dtype=np.int64)
    for frame in frames:
        for sweep in frame.sweeps:
            labels = np.asarray(sweep.truth_instance)
            returns_so_far += np.bincount(labels[(labels >= 0) & (labels < len(stones))], minlength=len(stones))[: len(stones)]
        instance = np.asarray(frame.image.instance)
        counts = np.bincount(instance[(instance >= 0) & (instance < len(stones))], minlength=len(stones))[: len(stones)]
        in_an_image |= (counts / instance.size >= ORACLE_MIN_AREA_FRACTION) & (returns_so_far >= min_seen_returns)
    seen = match_voxel_instances(predicted, confidence, truth_labels, eligible=eligible & in_an_image,
                                 iou_threshold=iou_threshold)
    return replace(result, recall_seen=seen.recall_visible, ap50_seen=seen.ap50_visible, seen=seen.visible)
