"""The perception pipeline in one call: camera frames and LiDAR sweeps to a 3D stone instance map.

``perceive(frames, segment)`` feeds each ``SiteFrame`` (an image, the believed camera pose and the
sweeps acquired since the previous image) through the 2D segmenter and ``InstanceMap.update``.
``segment`` is the learned model's ``StoneSegmenter.predict`` (rgb -> Segmentation) or None for the
oracle, which reads the simulator's truth masks (``oracle_segmenter``): the upper bound of the 3D
stage and the segmenter that tests use.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import numpy as np

from drystone.errors import InputError
from drystone.perception.instances import InstanceMap, InstanceMapConfig


ORACLE_MIN_AREA_FRACTION = 40 / (320 * 240)
"""Smallest mask the oracle reports, as a share of the image: the learned segmenter's
``min_area_px`` (40 pixels at its 320 x 240 working resolution)."""


def oracle_segmenter(frame, *, min_area_fraction: float = ORACLE_MIN_AREA_FRACTION, score: float = 1.0):
    """The truth ``Segmentation`` of ``frame.image``: one mask per stone index in
    ``image.instance`` covering at least ``min_area_fraction`` of the image, each with ``score``."""
    from drystone.perception.segment2d import Segmentation

    instance = np.asarray(frame.image.instance)
    ids, counts = np.unique(instance[instance >= 0], return_counts=True)
    ids = ids[counts >= min_area_fraction * instance.size]
    masks = instance[None, :, :] == ids[:, None, None]
    return Segmentation(masks=masks.astype(bool), scores=np.full(len(ids), float(score)))


def perceive(
    frames: Iterable,
    segment: Callable[[np.ndarray], object] | None = None,
    *,
    config: InstanceMapConfig = InstanceMapConfig(),
    progress: Callable[[int, object], None] | None = None,
    instance_map: InstanceMap | None = None,
) -> InstanceMap:
    """Build (or continue, with ``instance_map``) the instance map from ``frames``.

    ``segment(rgb) -> Segmentation`` segments each image; None uses ``oracle_segmenter``.
    ``progress(frame_index, report)`` is called after each frame with its ``FrameReport``, whose
    ``seconds`` gain a "segment" entry (the 2D network's time; "total" includes it). The per-frame
    reports are also in ``instance_map.reports``.
    """
    if segment is not None and not callable(segment):
        raise InputError(f"segment must be a callable rgb -> Segmentation or None, got {type(segment).__name__}")
    mapping = InstanceMap(config) if instance_map is None else instance_map
    for frame in frames:
        index = len(mapping.reports)
        started = time.perf_counter()
        segmentation = oracle_segmenter(frame) if segment is None else segment(frame.image.rgb)
        segment_s = time.perf_counter() - started
        report = mapping.update(frame, segmentation, frame_index=index)
        report.seconds["segment"] = segment_s
        report.seconds["total"] += segment_s
        if progress is not None:
            progress(index, report)
    return mapping
