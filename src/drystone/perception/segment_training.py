"""Training, evaluation and fine-tuning of the stone segmenter (`drystone.perception.segment2d`).

The paper trained its Mask R-CNN on automatically masked renders of simulated stone piles, then
fine-tuned it on a few hand-labelled site images (paper, "Mapping and segmentation", Fig. 6A-B).
Here the same two steps, on a CPU:

Data. A synthetic dataset is a folder of ``.npz`` files, each with ``rgb`` (H, W, 3) uint8 and
``instance`` (H, W) int: k >= 0 a stone, -1 background, -2 the machine (background here), as the
simulated camera writes them (`drystone.sim.camera.CameraImage`). A user's own labelled images come
as COCO instance annotations (:func:`read_coco`): polygons, uncompressed RLE, or the compressed
RLE string of the COCO tools, all decoded here (:func:`polygon_mask`, :func:`rle_decode`), so no
pycocotools is needed. Crowd annotations (``iscrowd`` 1) are ignored by the loss.

Augmentation (:func:`augment_batch`). A random crop (most centred on a stone) at a random scale, a small rotation and a
left-right flip in one affine resampling of image and targets; then per-image colour changes
(brightness, contrast, white balance, gamma, saturation), sensor noise and sometimes a blur.

Loss. Foreground: binary cross-entropy plus soft Dice. Boundary distance: binary cross-entropy
against the normalised distance target, weighted to the stones (on the background it is not used
by the grouping). Optionally (``small_stone_area_px``) the pixels of a small stone weigh more in
both cross-entropies, (area_ref / area)^0.5 up to 4x, so that a stone of a hundred pixels counts
nearer to a boulder of thousands (class balancing per instance; the grouping needs a core in each).

Continuing. :func:`train` with ``initial`` starts from a trained model instead of new weights,
optionally at another working width (``drystone segment train DIR --init MODEL --working-width
640``): how the shipped model moved from the 320 x 240 renders to the cabin camera's views.

Schedule. AdamW with a short warm-up and a cosine decay whose progress is the larger of the step
fraction and the time fraction, so a time budget ends at a low learning rate too; a checkpoint is
written every ``checkpoint_seconds`` so an interrupted run leaves a usable model.

Evaluation (:func:`evaluate`). Per image, predictions sorted by score are matched one-to-one to
the true masks at IoU >= 0.5; over the dataset: precision, recall, AP50 (area under the
all-point interpolated precision-recall curve, as PASCAL VOC 2010+), mean IoU of the matched
pairs, milliseconds per image. True stones smaller than ``min_gt_area_px`` are 'ignored' (COCO's
crowd rule): they count neither as missed nor, when a prediction matches one, as a false positive.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from drystone.errors import InputError
from drystone.perception.segment2d import (
    SegmenterConfig,
    StoneSegmenter,
    _torch,
    build_network,
    distance_target,
    standardise,
)

IGNORE = -3
"""Instance value of pixels the loss ignores (COCO crowd regions)."""


@dataclass(frozen=True, kw_only=True)
class TrainingConfig:
    """How the segmenter is trained (module docstring). The shipped model: these defaults with
    ``crop_px=(160, 224)``, 40 minutes on one thread, then continued on the same renders plus
    cabin views with the machine in sight; then continued at a working width of 640 px on 640 x 480
    cabin views (``learning_rate`` 1.5e-3, 40 minutes, a 2 % warm-up); then continued on 1920 new
    cabin views (``learning_rate`` 1e-3, 60 minutes on two threads, 8,949 steps); then on those
    and 960 more in five folders (``learning_rate`` 1e-3, 90 minutes on two threads, 13,144
    steps). Its file's metadata lists each run's data and settings."""

    steps: int = 20000
    """Optimiser steps at most."""
    max_seconds: float = 1800.0
    """Wall-clock budget; training stops at whichever of ``steps`` and this comes first."""
    batch_size: int = 8
    """Crops per step."""
    crop_px: tuple[int, int] = (192, 256)
    """(rows, cols) of a training crop, pixels at the working resolution (multiples of 32)."""
    scale_range: tuple[float, float] = (0.7, 1.4)
    """Random zoom of a crop (log-uniform): stones nearer and farther than in the renders."""
    stone_centred: float = 0.7
    """Fraction of crops centred on a random stone pixel (the rest anywhere): renders are mostly
    ground and sky, the outlines between stones are what must be learnt."""
    rotation_deg: float = 10.0
    """Largest random rotation of a crop (the cabin camera rolls a little with the machine)."""
    colour_jitter: float = 0.25
    """Strength of the colour changes (brightness, contrast, white balance, saturation, gamma)."""
    noise_std: float = 0.03
    """Largest standard deviation of the added pixel noise (RGB in [0, 1])."""
    learning_rate: float = 3e-3
    """Peak AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    warmup_fraction: float = 0.03
    """Fraction of the run with a linear learning-rate warm-up."""
    distance_weight: float = 1.0
    """Weight of the boundary-distance loss relative to the foreground loss."""
    small_stone_area_px: float = 0.0
    """Stones smaller than this (pixels at the working resolution, before the crop's zoom) weigh
    (this / area)^0.5 in the loss, at most ``MAX_SMALL_STONE_WEIGHT`` (module docstring); 0: every
    pixel weighs the same. Measured: continuing the model shipped then for 40 minutes (one thread, 946
    steps, learning rate 1e-3) on its 640 x 480 cabin views with 1600 raised the 2D AP50 of 96
    held-out cabin views (render seed 7) from 80.8 to 83.8 % and the recall from 83.3 to 86.2 %
    (no run without it for the same time, so the share of the longer training is unknown), but
    the 3D AP50 and recall of 24 simulated piles did not move (0.868 / 0.877 against 0.870 /
    0.877), so that model is not shipped."""
    checkpoint_seconds: float = 120.0
    """A checkpoint of the model is written this often (seconds) to the output path."""
    threads: int = 2
    """torch CPU threads during training."""
    seed: int = 0
    """Seeds the weights' initialisation, the sampling of crops and the augmentation."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InputError(f"{name} must be a positive integer, got {value!r}")
        crop = tuple(self.crop_px)
        object.__setattr__(self, "crop_px", crop)
        if len(crop) != 2 or any(not isinstance(c, int) or c < 32 or c % 32 for c in crop):
            raise InputError(f"crop_px must be two multiples of 32, got {self.crop_px!r}")
        low, high = self.scale_range
        if not (0 < low <= high):
            raise InputError(f"scale_range must be 0 < low <= high, got {self.scale_range!r}")
        for name in ("max_seconds", "learning_rate", "checkpoint_seconds"):
            if not getattr(self, name) > 0:
                raise InputError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 <= self.stone_centred <= 1:
            raise InputError(f"stone_centred must lie in [0, 1], got {self.stone_centred}")
        for name in ("rotation_deg", "colour_jitter", "noise_std", "weight_decay", "distance_weight", "small_stone_area_px"):
            if not getattr(self, name) >= 0:
                raise InputError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not 0 <= self.warmup_fraction < 1:
            raise InputError(f"warmup_fraction must lie in [0, 1), got {self.warmup_fraction}")


FINETUNE = TrainingConfig(steps=1500, max_seconds=600.0, learning_rate=1e-3, warmup_fraction=0.05, checkpoint_seconds=60.0)
"""Fine-tuning defaults: a third of the training's peak learning rate and a ten-minute run (the
paper fine-tuned on "a small set" of real images)."""


# --- samples -----------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True, eq=False)
class Sample:
    """One labelled image."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    instance: np.ndarray
    """(H, W) int32: k >= 0 stone k, -1 background, -2 the machine (background), -3 ignored."""
    name: str = ""
    """Where it came from (file name), for messages."""

    def __post_init__(self) -> None:
        rgb = np.asarray(self.rgb)
        instance = np.asarray(self.instance)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise InputError(f"{self.name or 'sample'}: rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if instance.shape != rgb.shape[:2] or not np.issubdtype(instance.dtype, np.integer):
            raise InputError(f"{self.name or 'sample'}: instance must be ({rgb.shape[0]}, {rgb.shape[1]}) integers, "
                             f"got {instance.shape} {instance.dtype}")
        object.__setattr__(self, "instance", instance.astype(np.int32, copy=False))


def read_sample(path: str | os.PathLike) -> Sample:
    """One ``.npz`` of a synthetic dataset (module docstring)."""
    path = Path(path)
    try:
        with np.load(path) as data:
            if "rgb" not in data or "instance" not in data:
                raise InputError(f"{str(path)!r} must hold arrays 'rgb' and 'instance', it holds {sorted(data.files)}")
            return Sample(rgb=data["rgb"], instance=data["instance"], name=path.name)
    except (OSError, ValueError) as error:
        if isinstance(error, InputError):
            raise
        raise InputError(f"{str(path)!r} is not a readable .npz sample ({error})") from None


def dataset_files(directory: str | os.PathLike) -> list[Path]:
    """The ``.npz`` files of a dataset folder, sorted by name; InputError if there are none."""
    directory = Path(directory)
    if not directory.is_dir():
        raise InputError(f"dataset folder {str(directory)!r} does not exist")
    files = sorted(directory.glob("*.npz"))
    if not files:
        raise InputError(f"dataset folder {str(directory)!r} holds no .npz samples")
    return files


def read_dataset(directory: str | os.PathLike | Sequence[str | os.PathLike], *,
                 max_samples: int | None = None) -> list[Sample]:
    """Every sample of a dataset folder, or of several folders one after the other (the first
    ``max_samples`` of them, by name within each folder, if given)."""
    return list(iter_dataset(directory, max_samples=max_samples))


def iter_dataset(directory: str | os.PathLike | Sequence[str | os.PathLike], *,
                 max_samples: int | None = None) -> Iterator[Sample]:
    """`read_dataset` one sample at a time; every folder is checked (InputError if one is missing
    or empty) before the first sample is read."""
    folders = [directory] if isinstance(directory, (str, os.PathLike)) else list(directory)
    if not folders:
        raise InputError("no dataset folder given")
    files = [f for folder in folders for f in dataset_files(folder)]
    if max_samples is not None:
        files = files[:max_samples]
    return (read_sample(f) for f in files)


# --- COCO annotations ----------------------------------------------------------------------------------


def polygon_mask(polygons: Sequence[Sequence[float]], height: int, width: int) -> np.ndarray:
    """Rasterise COCO polygons ``[[x1, y1, x2, y2, ...], ...]`` (pixels, x right, y down) into an
    (height, width) bool mask: pixel (row, col) is inside when its centre (col + 0.5, row + 0.5)
    is inside a polygon (even-odd rule); several polygons are united. A 20 x 10 pixel axis-aligned
    rectangle with integer corners covers exactly 200 pixels."""
    out = np.zeros((height, width), dtype=bool)
    for polygon in polygons:
        xy = np.asarray(polygon, dtype=float)
        if xy.ndim != 1 or len(xy) < 6 or len(xy) % 2:
            raise InputError(f"a COCO polygon must be a flat list of at least 3 (x, y) pairs, got {len(xy)} numbers")
        x0, y0 = xy[0::2], xy[1::2]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        toggles = np.zeros((height, width + 1), dtype=np.int64)
        for ax, ay, bx, by in zip(x0, y0, x1, y1):
            if ay == by:
                continue
            low, high = min(ay, by), max(ay, by)
            # Rows whose centre line y = r + 0.5 crosses the edge, half-open so a vertex counts once.
            r_first = max(0, math.ceil(low - 0.5))
            r_last = min(height - 1, math.ceil(high - 0.5) - 1)
            if r_last < r_first:
                continue
            rows = np.arange(r_first, r_last + 1)
            x_cross = ax + (rows + 0.5 - ay) * (bx - ax) / (by - ay)
            first_col = np.clip(np.floor(x_cross - 0.5).astype(np.int64) + 1, 0, width)  # first centre right of it
            np.add.at(toggles, (rows, first_col), 1)
        out |= (np.cumsum(toggles, axis=1)[:, :width] % 2).astype(bool)
    return out


def rle_string_decode(text: str) -> list[int]:
    """Run lengths from the COCO compressed RLE string: each count (after the third, as the change
    from the count two before) in 5-bit groups, least significant first, offset by 48 ('0'), bit
    0x20 'more groups follow', bit 0x10 of the last group the sign."""
    counts: list[int] = []
    position = 0
    data = text.encode("ascii") if isinstance(text, str) else bytes(text)
    while position < len(data):
        value, shift, more = 0, 0, True
        while more:
            if position >= len(data):
                raise InputError(f"COCO RLE string ends inside a count: {text[:40]!r}")
            c = data[position] - 48
            if c < 0 or c > 63:
                raise InputError(f"COCO RLE string has a character outside '0'-'o': {chr(data[position])!r}")
            value |= (c & 0x1F) << shift
            more = bool(c & 0x20)
            position += 1
            shift += 5
            if not more and (c & 0x10):
                value |= -1 << shift
        if len(counts) > 2:
            value += counts[-2]
        counts.append(value)
    return counts


def rle_string_encode(counts: Sequence[int]) -> str:
    """The COCO compressed RLE string of run lengths (inverse of `rle_string_decode`)."""
    chars = []
    for i, count in enumerate(counts):
        value = int(count) - (int(counts[i - 2]) if i > 2 else 0)
        more = True
        while more:
            c = value & 0x1F
            value >>= 5  # arithmetic shift: negative values end at -1
            more = value != -1 if c & 0x10 else value != 0
            if more:
                c |= 0x20
            chars.append(chr(c + 48))
    return "".join(chars)


def rle_decode(rle: dict) -> np.ndarray:
    """A COCO RLE ``{"size": [h, w], "counts": [...] or "..."}`` as an (h, w) bool mask: runs of
    0s and 1s alternating, starting with 0s, over the pixels in column-major order."""
    try:
        height, width = (int(v) for v in rle["size"])
        counts = rle["counts"]
    except (KeyError, TypeError, ValueError) as error:
        raise InputError(f"a COCO RLE needs 'size' [h, w] and 'counts', got {rle!r:.80} ({error})") from None
    counts = rle_string_decode(counts) if isinstance(counts, (str, bytes)) else [int(c) for c in counts]
    counts = np.asarray(counts, dtype=np.int64)
    if (counts < 0).any() or counts.sum() != height * width:
        raise InputError(f"COCO RLE counts must be non-negative and sum to h * w = {height * width}, "
                         f"got sum {int(counts.sum())}")
    flat = np.repeat((np.arange(len(counts)) % 2).astype(bool), counts)
    return flat.reshape(width, height).T.copy()


def rle_encode(mask: np.ndarray, *, compressed: bool = True) -> dict:
    """The COCO RLE of an (h, w) bool mask (inverse of `rle_decode`); ``compressed``: counts as the
    COCO string, else as a list."""
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise InputError(f"mask must be (H, W), got {mask.shape}")
    flat = mask.T.ravel()
    change = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0]:
        counts = [0] + counts
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": rle_string_encode(counts) if compressed else counts}


def annotation_mask(annotation: dict, height: int, width: int) -> np.ndarray:
    """The (height, width) bool mask of one COCO annotation's ``segmentation`` (polygons or RLE)."""
    segmentation = annotation.get("segmentation")
    if isinstance(segmentation, list):
        return polygon_mask(segmentation, height, width)
    if isinstance(segmentation, dict):
        if isinstance(segmentation.get("counts"), list) and segmentation.get("size") is None:
            segmentation = {**segmentation, "size": [height, width]}
        mask = rle_decode(segmentation)
        if mask.shape != (height, width):
            raise InputError(f"annotation {annotation.get('id')!r}: RLE size {list(mask.shape)} differs from its "
                             f"image's {[height, width]}")
        return mask
    raise InputError(f"annotation {annotation.get('id')!r} has no polygon or RLE segmentation")


def read_coco(coco_json: str | os.PathLike, image_dir: str | os.PathLike, *,
              category_ids: Sequence[int] | None = None) -> list[Sample]:
    """Training samples from COCO instance annotations: every image of the file that has at least
    one annotation, read from ``image_dir`` (by ``file_name``), its annotations painted into an
    instance map largest first (a smaller stone in front stays whole), crowd ones as ignored.
    ``category_ids``: only these categories are stones (None: all)."""
    from PIL import Image

    coco_json, image_dir = Path(coco_json), Path(image_dir)
    try:
        document = json.loads(coco_json.read_text())
    except (OSError, ValueError) as error:
        raise InputError(f"{str(coco_json)!r} is not a readable COCO JSON file ({error})") from None
    if not isinstance(document, dict) or "images" not in document or "annotations" not in document:
        raise InputError(f"{str(coco_json)!r} is not COCO instance annotations (needs 'images' and 'annotations')")
    by_image: dict[Any, list[dict]] = {}
    for annotation in document["annotations"]:
        if category_ids is None or annotation.get("category_id") in category_ids:
            by_image.setdefault(annotation.get("image_id"), []).append(annotation)
    samples = []
    for image in document["images"]:
        annotations = by_image.get(image.get("id"), [])
        if not annotations:
            continue
        path = image_dir / image["file_name"]
        try:
            with Image.open(path) as opened:
                rgb = np.asarray(opened.convert("RGB"))
        except OSError as error:
            raise InputError(f"image {str(path)!r} of {str(coco_json)!r} cannot be read ({error})") from None
        height, width = rgb.shape[:2]
        if (image.get("height", height), image.get("width", width)) != (height, width):
            raise InputError(f"image {str(path)!r} is {height} x {width} pixels, the annotations say "
                             f"{image.get('height')} x {image.get('width')}")
        masks = [(annotation_mask(a, height, width), bool(a.get("iscrowd", 0))) for a in annotations]
        instance = np.full((height, width), -1, dtype=np.int32)
        k = 0
        for mask, crowd in sorted(masks, key=lambda m: -int(m[0].sum())):
            if crowd:
                instance[mask] = IGNORE
            else:
                instance[mask] = k
                k += 1
        samples.append(Sample(rgb=rgb, instance=instance, name=str(image["file_name"])))
    if not samples:
        raise InputError(f"{str(coco_json)!r} has no image with an annotation"
                         + (f" of categories {list(category_ids)}" if category_ids is not None else ""))
    return samples


# --- training ----------------------------------------------------------------------------------------


MAX_SMALL_STONE_WEIGHT = 4.0
"""The most a small stone's pixel weighs in the loss (``TrainingConfig.small_stone_area_px``)."""


def _prepared(sample: Sample, working_width_px: int, small_stone_area_px: float = 0.0):
    """(7, h, w) uint8 tensor at the working resolution: RGB, foreground (255 stone),
    boundary distance (0-255), loss weight (255 counted, 0 ignored), and the pixel's stone's
    weight (``TrainingConfig.small_stone_area_px``, 1 to MAX_SMALL_STONE_WEIGHT) mapped onto 0-255."""
    torch = _torch()
    from PIL import Image

    rgb, instance = sample.rgb, sample.instance
    height, width = instance.shape
    if width != working_width_px:
        rows = max(1, round(height * working_width_px / width))
        rgb = np.asarray(Image.fromarray(rgb).resize((working_width_px, rows), Image.BILINEAR))
        r = np.minimum(((np.arange(rows) + 0.5) * height / rows).astype(int), height - 1)
        c = np.minimum(((np.arange(working_width_px) + 0.5) * width / working_width_px).astype(int), width - 1)
        instance = instance[r][:, c]
    stones = instance >= 0
    size_weight = np.ones(instance.shape)
    if small_stone_area_px > 0 and stones.any():
        area = np.bincount(instance[stones])
        per_stone = np.clip(np.sqrt(small_stone_area_px / np.maximum(area, 1)), 1.0, MAX_SMALL_STONE_WEIGHT)
        size_weight[stones] = per_stone[instance[stones]]
    channels = np.concatenate([
        rgb.transpose(2, 0, 1),
        (stones * 255).astype(np.uint8)[None],
        np.round(distance_target(np.where(stones, instance, -1)) * 255).astype(np.uint8)[None],
        ((instance != IGNORE) * 255).astype(np.uint8)[None],
        np.round((size_weight - 1) * 255 / (MAX_SMALL_STONE_WEIGHT - 1)).astype(np.uint8)[None],
    ])
    return torch.from_numpy(np.ascontiguousarray(channels))


def _jitter(rgb, strength: float, generator):
    """Colour changes of one (3, h, w) image in [0, 1]: contrast, brightness, white balance,
    saturation, gamma, each drawn with the given strength."""
    torch = _torch()
    rand = 2 * torch.rand(7, generator=generator) - 1
    mean = rgb.mean()
    rgb = (rgb - mean) * (1 + strength * rand[0]) + mean
    rgb = rgb * (1 + strength * rand[1]) * (1 + 0.5 * strength * rand[2:5]).view(3, 1, 1)
    grey = rgb.mean(dim=0, keepdim=True)
    rgb = grey + (rgb - grey) * (1 + 2 * strength * rand[5])
    return rgb.clamp(0, 1) ** torch.exp(strength * rand[6])


def augment_batch(images: Sequence, config: TrainingConfig, generator):
    """A training batch from prepared samples (module docstring, "Augmentation").

    images: (7, h, w) uint8 tensors (`_prepared`); returns (B, 3, rows, cols) standardised input,
    (B, 1, rows, cols) foreground target and distance target, floats in [0, 1], and the loss
    weight (0 ignored, 1 counted, up to MAX_SMALL_STONE_WEIGHT on small stones).
    The colours are changed and standardised over the whole image before cropping, as
    `StoneSegmenter.predict` standardises whole images (a crop centred on a stone has other
    statistics); the area a crop takes from outside the image is the image's mean colour."""
    torch = _torch()
    F = torch.nn.functional
    rows, cols = config.crop_px
    low, high = math.log(config.scale_range[0]), math.log(config.scale_range[1])

    def uniform(a: float = 0.0, b: float = 1.0) -> float:
        return a + (b - a) * float(torch.rand((), generator=generator))

    out = []
    for image in images:
        h, w = image.shape[-2:]
        rgb = image[:3].float() / 255.0
        if config.colour_jitter > 0:
            rgb = _jitter(rgb, config.colour_jitter, generator)
        full = torch.cat([standardise(rgb[None], torch)[0], image[3:].float() / 255.0])
        scale = math.exp(uniform(low, high))  # output pixels per input pixel
        angle = math.radians(uniform(-config.rotation_deg, config.rotation_deg))
        flip = -1.0 if uniform() < 0.5 else 1.0
        half_h, half_w = rows / (2 * scale), cols / (2 * scale)  # half the crop, input pixels
        stone_pixels = torch.nonzero(image[3] > 127) if uniform() < config.stone_centred else None
        if stone_pixels is not None and len(stone_pixels):
            pick = stone_pixels[int(torch.randint(len(stone_pixels), (), generator=generator))]
            cy, cx = float(pick[0]) + 0.5, float(pick[1]) + 0.5
        else:
            cy = uniform(half_h, h - half_h) if h > 2 * half_h else h / 2 + uniform(-1, 1) * (half_h - h / 2)
            cx = uniform(half_w, w - half_w) if w > 2 * half_w else w / 2 + uniform(-1, 1) * (half_w - w / 2)
        cos, sin = math.cos(angle), math.sin(angle)
        # Output normalised (x, y) -> input pixels: centre + R (x * cols / 2, y * rows / 2) / scale.
        theta = torch.tensor([
            [2 / w * cos * flip * cols / 2 / scale, -2 / w * sin * rows / 2 / scale, 2 * cx / w - 1],
            [2 / h * sin * flip * cols / 2 / scale, 2 / h * cos * rows / 2 / scale, 2 * cy / h - 1],
        ], dtype=torch.float32)
        grid = F.affine_grid(theta[None], [1, len(full), rows, cols], align_corners=False)
        out.append(F.grid_sample(full[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0])
    batch = torch.stack(out)
    x, foreground, distance = batch[:, :3], batch[:, 3:4], batch[:, 4:5]
    weight = batch[:, 5:6] * (1 + batch[:, 6:7] * (MAX_SMALL_STONE_WEIGHT - 1))
    b = len(batch)
    if config.colour_jitter > 0:
        blur = torch.rand(b, generator=generator) < 0.2  # defocus and motion
        if blur.any():
            x[blur] = F.avg_pool2d(x[blur], 3, stride=1, padding=1, count_include_pad=False)
    if config.noise_std > 0:  # sensor noise, relative to a typical image's spread of about 0.2
        sigma = config.noise_std / 0.2 * torch.rand((b, 1, 1, 1), generator=generator)
        x = x + sigma * torch.randn(x.shape, generator=generator)
    return x, foreground, distance, weight


def _loss(torch, logits, foreground, distance, weight, distance_weight: float):
    F = torch.nn.functional
    fg_logit, d_logit = logits[:, 0:1], logits[:, 1:2]
    bce = (F.binary_cross_entropy_with_logits(fg_logit, foreground, reduction="none") * weight).sum() \
        / weight.sum().clamp_min(1.0)
    p = torch.sigmoid(fg_logit) * weight.clamp(max=1.0)  # Dice counts each pixel once
    dice = 1 - (2 * (p * foreground).sum() + 1) / (p.sum() + (foreground * weight.clamp(max=1.0)).sum() + 1)
    d_weight = weight * (foreground + 0.05)  # the grouping reads d on the stones only
    d_loss = (F.binary_cross_entropy_with_logits(d_logit, distance, reduction="none") * d_weight).sum() \
        / d_weight.sum().clamp_min(1.0)
    return bce + dice + distance_weight * d_loss


def fit(
    segmenter: StoneSegmenter,
    samples: Iterable[Sample],
    out_path: str | os.PathLike,
    *,
    config: TrainingConfig = TrainingConfig(),
    progress: Callable[[int, int, float, float], None] | None = None,
) -> tuple[StoneSegmenter, list[dict]]:
    """Train ``segmenter``'s network in place on ``samples`` (module docstring), writing it to
    ``out_path`` every ``config.checkpoint_seconds`` and at the end. ``progress(step, steps,
    loss, elapsed_s)`` every 50 steps. Returns the segmenter and the history (one entry per 50 steps).

    ``samples`` may be a generator (`iter_dataset`, as `train` passes it): each is turned into its
    training tensors as it comes and not kept, which halves the memory a dataset takes (a 640 x 480
    view: 2.2 MB of tensors instead of those and 2.1 MB of raw image and instance map; `drystone
    segment train` on 300 cabin views peaked at 1.37 GB instead of 1.99 GB)."""
    torch = _torch()
    images = [_prepared(s, segmenter.config.working_width_px, config.small_stone_area_px) for s in samples]
    if not images:
        raise InputError("training needs at least one sample, got none")
    if not any(bool((image[3] > 0).any()) for image in images):
        raise InputError("training needs at least one stone in the samples; every instance map is background")
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    generator = torch.Generator().manual_seed(config.seed)
    network = segmenter.network.to(memory_format=torch.channels_last)
    optimiser = torch.optim.AdamW(network.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay)
    history: list[dict] = []
    start = last_checkpoint = time.perf_counter()
    running, order, cursor = [], torch.randperm(len(images), generator=generator), 0
    segmenter.metadata.setdefault("trainings", [])
    run_record = {"config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
                  "samples": len(images)}
    segmenter.metadata["trainings"] = [*segmenter.metadata["trainings"], run_record]
    step = 0
    try:
        network.train()
        while step < config.steps:
            elapsed = time.perf_counter() - start
            fraction = max(step / config.steps, elapsed / config.max_seconds)
            if fraction >= 1.0:
                break
            if fraction < config.warmup_fraction:
                lr = config.learning_rate * (0.1 + 0.9 * fraction / config.warmup_fraction)
            else:
                t = (fraction - config.warmup_fraction) / (1 - config.warmup_fraction)
                lr = config.learning_rate * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * t)))
            for group in optimiser.param_groups:
                group["lr"] = lr
            picks = []
            for _ in range(config.batch_size):
                if cursor >= len(order):
                    order, cursor = torch.randperm(len(images), generator=generator), 0
                picks.append(images[int(order[cursor])])
                cursor += 1
            x, foreground, distance, weight = augment_batch(picks, config, generator)
            logits = network(x.contiguous(memory_format=torch.channels_last))
            loss = _loss(torch, logits, foreground, distance, weight, config.distance_weight)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            step += 1
            running.append(float(loss.detach()))
            if step % 50 == 0:
                elapsed = time.perf_counter() - start
                history.append({"step": step, "loss": float(np.mean(running)), "lr": lr, "seconds": elapsed})
                running = []
                if progress is not None:
                    progress(step, config.steps, history[-1]["loss"], elapsed)
            if time.perf_counter() - last_checkpoint >= config.checkpoint_seconds:
                _checkpoint(segmenter, run_record, step, start, history, out_path)
                network.train()
                last_checkpoint = time.perf_counter()
    finally:
        torch.set_num_threads(previous_threads)
        network.eval()
    _checkpoint(segmenter, run_record, step, start, history, out_path)
    return segmenter, history


def _checkpoint(segmenter, run_record, step, start, history, out_path) -> None:
    segmenter.network.eval()
    run_record.update(steps=step, seconds=round(time.perf_counter() - start, 1),
                      final_loss=history[-1]["loss"] if history else None)
    segmenter.save(out_path)


def train(
    dataset_dir: str | os.PathLike | Sequence[str | os.PathLike],
    out_path: str | os.PathLike,
    *,
    config: TrainingConfig = TrainingConfig(),
    segmenter_config: SegmenterConfig | None = None,
    initial: StoneSegmenter | str | os.PathLike | None = None,
    working_width_px: int | None = None,
    max_samples: int | None = None,
    progress: Callable[[int, int, float, float], None] | None = None,
) -> tuple[StoneSegmenter, list[dict]]:
    """Train a segmenter on a synthetic dataset folder, or several (module docstring), and write
    it to ``out_path`` (checkpoints on the way); returns the segmenter and the loss history.

    New weights by default (``segmenter_config`` None: the defaults). With ``initial`` (a
    `StoneSegmenter` or model file) training continues from its weights and settings instead;
    ``working_width_px`` then runs its network at another resolution (the convolutions do not
    depend on it), and the grouping's area thresholds, given at the working resolution, are
    scaled with it so that they keep the same share of the image. This is how the shipped model
    went from the 320 x 240 renders to the cabin camera's 640 x 480 views."""
    torch = _torch()
    samples = iter_dataset(dataset_dir, max_samples=max_samples)  # read as training prepares them (`fit`)
    if not isinstance(dataset_dir, (str, os.PathLike)):
        dataset_dir = " + ".join(str(folder) for folder in dataset_dir)
    torch.manual_seed(config.seed)
    if initial is None:
        segmenter_config = SegmenterConfig() if segmenter_config is None else segmenter_config
        if working_width_px is not None:
            segmenter_config = replace(segmenter_config, working_width_px=working_width_px)
        segmenter = StoneSegmenter(build_network(segmenter_config.widths), config=segmenter_config,
                                   metadata={"dataset": str(dataset_dir)})
        return fit(segmenter, samples, out_path, config=config, progress=progress)
    if segmenter_config is not None:
        raise InputError("give either segmenter_config (new weights) or initial (continue a model), not both")
    start = initial if isinstance(initial, StoneSegmenter) else StoneSegmenter.load(initial)
    start_config = start.config
    if working_width_px is not None and working_width_px != start_config.working_width_px:
        area = (working_width_px / start_config.working_width_px) ** 2
        start_config = replace(start_config, working_width_px=working_width_px,
                               min_area_px=round(start_config.min_area_px * area),
                               min_seed_area_px=round(start_config.min_seed_area_px * area))
    metadata = dict(start.metadata)
    metadata["dataset"] = (f"{metadata.get('dataset', 'unknown')}; then {dataset_dir} "
                           f"at working width {start_config.working_width_px} px")
    segmenter = StoneSegmenter(start.network, config=start_config, metadata=metadata)
    return fit(segmenter, samples, out_path, config=config, progress=progress)


def finetune(
    model: StoneSegmenter | str | os.PathLike | None,
    coco_json: str | os.PathLike,
    image_dir: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    config: TrainingConfig = FINETUNE,
    category_ids: Sequence[int] | None = None,
    mix_dir: str | os.PathLike | None = None,
    mix_samples: int = 200,
    progress: Callable[[int, int, float, float], None] | None = None,
) -> tuple[StoneSegmenter, list[dict]]:
    """Fine-tune a trained segmenter (a `StoneSegmenter`, a model file, or None: the shipped one)
    on a user's COCO-labelled images (`read_coco`) and write it to ``out_path``. ``mix_dir``: a
    synthetic dataset folder whose first ``mix_samples`` samples are mixed in, so that a handful
    of real images does not make the network forget the renders."""
    segmenter = model if isinstance(model, StoneSegmenter) else StoneSegmenter.load(model)
    samples = read_coco(coco_json, image_dir, category_ids=category_ids)
    segmenter.metadata["finetune"] = {"coco": str(coco_json), "images": len(samples)}
    if mix_dir is not None:
        samples = samples + read_dataset(mix_dir, max_samples=mix_samples)
    return fit(segmenter, samples, out_path, config=config, progress=progress)


# --- evaluation --------------------------------------------------------------------------------------


def mask_iou(masks_a: np.ndarray, masks_b: np.ndarray) -> np.ndarray:
    """(A, B) intersection over union of (A, H, W) and (B, H, W) bool masks."""
    masks_a, masks_b = np.asarray(masks_a, dtype=bool), np.asarray(masks_b, dtype=bool)
    if not len(masks_a) or not len(masks_b):
        return np.zeros((len(masks_a), len(masks_b)))
    if masks_a.shape[1:] != masks_b.shape[1:]:
        raise InputError(f"masks must have equal (H, W), got {masks_a.shape[1:]} and {masks_b.shape[1:]}")
    a = masks_a.reshape(len(masks_a), -1).astype(np.float32)
    b = masks_b.reshape(len(masks_b), -1).astype(np.float32)
    intersection = a @ b.T
    union = a.sum(1)[:, None] + b.sum(1)[None, :] - intersection
    return intersection / np.maximum(union, 1.0)


def match_instances(pred_masks: np.ndarray, scores: np.ndarray, gt_masks: np.ndarray, *,
                    ignored: np.ndarray | None = None, iou_threshold: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Match predictions to true masks greedily by descending score (COCO's rule): each takes the
    unmatched true mask of highest IoU >= ``iou_threshold``, counted ones before ignored ones.

    Returns (P,) int: per prediction the matched true index, -1 unmatched (a false positive), -2
    matched to an ignored true mask (not counted); and (P,) float: the IoU of that match (0 if none)."""
    iou = mask_iou(pred_masks, gt_masks)
    ignored = np.zeros(len(gt_masks), dtype=bool) if ignored is None else np.asarray(ignored, dtype=bool)
    taken = np.zeros(len(gt_masks), dtype=bool)
    match = np.full(len(pred_masks), -1, dtype=np.int64)
    match_iou = np.zeros(len(pred_masks))
    for p in np.argsort(-np.asarray(scores, dtype=float), kind="stable"):
        if not len(gt_masks):
            break
        for use_ignored in (False, True):
            candidates = np.where(~taken & (ignored == use_ignored) & (iou[p] >= iou_threshold), iou[p], -1.0)
            g = int(np.argmax(candidates))
            if candidates[g] >= 0:
                taken[g] = True
                match[p] = -2 if use_ignored else g
                match_iou[p] = iou[p, g]
                break
    return match, match_iou


def average_precision(scores: np.ndarray, true_positive: np.ndarray, positives: int) -> float:
    """Area under the all-point interpolated precision-recall curve (PASCAL VOC 2010+) of
    detections with these scores and true-positive flags, out of ``positives`` true instances."""
    if positives <= 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, dtype=float), kind="stable")
    tp = np.asarray(true_positive, dtype=float)[order]
    cumulative_tp = np.cumsum(tp)
    precision = cumulative_tp / np.arange(1, len(tp) + 1)
    recall = cumulative_tp / positives
    precision = np.concatenate([[0.0], precision, [0.0]])
    recall = np.concatenate([[0.0], recall, [recall[-1] if len(recall) else 0.0]])
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum((recall[1:] - recall[:-1]) * precision[1:]))


def evaluate(
    model: StoneSegmenter | str | os.PathLike | None,
    dataset_dir: str | os.PathLike,
    *,
    min_gt_area_px: int | None = None,
    iou_threshold: float = 0.5,
    max_samples: int | None = None,
) -> dict:
    """The segmenter (or a model file; None: the shipped one) on a dataset folder (module
    docstring, "Evaluation"). ``min_gt_area_px``: true stones smaller than this (pixels of the
    image) are ignored; None: the segmenter's ``min_area_px`` at the image's resolution.

    Returns a dict: images, instances (counted true stones), ignored, predictions, precision,
    recall, ap50, mean_iou (of the matched pairs), ms_per_image (mean of `predict`)."""
    segmenter = model if isinstance(model, StoneSegmenter) else StoneSegmenter.load(model)
    files = dataset_files(dataset_dir)[:max_samples]
    all_scores, all_tp, ious = [], [], []
    positives = ignored_total = predictions = 0
    seconds = 0.0
    for path in files:
        sample = read_sample(path)
        start = time.perf_counter()
        result = segmenter.predict(sample.rgb)
        seconds += time.perf_counter() - start
        ids = np.unique(sample.instance[sample.instance >= 0])
        gt = sample.instance[None] == ids[:, None, None]
        rows, cols = segmenter.working_shape(*sample.instance.shape)
        threshold = segmenter.config.min_area_px * sample.instance.size / (rows * cols) if min_gt_area_px is None \
            else min_gt_area_px
        ignored = gt.sum(axis=(1, 2)) < threshold
        match, match_iou = match_instances(result.masks, result.scores, gt, ignored=ignored, iou_threshold=iou_threshold)
        counted = match != -2
        all_scores.append(result.scores[counted])
        all_tp.append(match[counted] >= 0)
        ious.extend(match_iou[match >= 0].tolist())
        positives += int((~ignored).sum())
        ignored_total += int(ignored.sum())
        predictions += int(counted.sum())
    scores = np.concatenate(all_scores) if all_scores else np.zeros(0)
    tp = np.concatenate(all_tp) if all_tp else np.zeros(0, dtype=bool)
    true_positives = int(tp.sum())
    return {
        "images": len(files),
        "instances": positives,
        "ignored": ignored_total,
        "predictions": predictions,
        "precision": true_positives / predictions if predictions else float("nan"),
        "recall": true_positives / positives if positives else float("nan"),
        "ap50": average_precision(scores, tp, positives),
        "mean_iou": float(np.mean(ious)) if ious else float("nan"),
        "ms_per_image": 1000.0 * seconds / max(1, len(files)),
        "min_gt_area_px": min_gt_area_px,
        "iou_threshold": iou_threshold,
    }


def summary(figures: dict) -> str:
    """One line of `evaluate`'s figures."""
    return (f"{figures['images']} images, {figures['instances']} stones ({figures['ignored']} too small, ignored), "
            f"{figures['predictions']} predicted: precision {100 * figures['precision']:.1f} %, "
            f"recall {100 * figures['recall']:.1f} %, AP50 {100 * figures['ap50']:.1f} %, "
            f"mean IoU {figures['mean_iou']:.3f}, {figures['ms_per_image']:.0f} ms per image")


# --- what the CLI calls (drystone segment train|evaluate|finetune) ------------------------------------


def _progress_printer(label: str):
    def show(step: int, steps: int, loss: float, elapsed: float) -> None:
        if step % 500 == 0:
            print(f"{label}: step {step}/{steps}, loss {loss:.4f}, {elapsed / 60:.1f} min", flush=True)
    return show


def _config_from_args(args, base: TrainingConfig) -> TrainingConfig:
    changes = {}
    if getattr(args, "minutes", None) is not None:
        changes["max_seconds"] = 60.0 * args.minutes
    for name in ("steps", "threads", "seed", "learning_rate", "small_stone_area_px"):
        if getattr(args, name, None) is not None:
            changes[name] = getattr(args, name)
    return replace(base, **changes)


def segment_train_command(args) -> int:
    """``drystone segment train DIR [DIR ...] --out FILE [--init MODEL] [--working-width PX] [--learning-rate LR]
    [--small-stone-area PX] [--minutes M] [--steps N] [--threads T] [--seed S] [--test DIR]``."""
    config = _config_from_args(args, TrainingConfig())
    views = sum(len(dataset_files(folder)) for folder in args.dir)
    if getattr(args, "max_samples", None) is not None:
        views = min(views, args.max_samples)
    print(f"train: reading and preparing {views} views from {len(args.dir)} folder(s)", flush=True)
    segmenter, _ = train(args.dir, args.out, config=config, initial=getattr(args, "init", None),
                         working_width_px=getattr(args, "working_width", None),
                         max_samples=getattr(args, "max_samples", None), progress=_progress_printer("train"))
    print(f"wrote {args.out}: {segmenter.parameter_count()} parameters, "
          f"{segmenter.metadata['trainings'][-1]['steps']} steps in {segmenter.metadata['trainings'][-1]['seconds']:.0f} s")
    if getattr(args, "test", None):
        figures = evaluate(segmenter, args.test)
        segmenter.metadata["test"] = {"dataset": str(args.test), **figures}
        segmenter.save(args.out)
        print(f"test: {summary(figures)}")
    return 0


def segment_evaluate_command(args) -> int:
    """``drystone segment evaluate DIR [--model FILE] [--min-area PX] [--json FILE]``."""
    figures = evaluate(getattr(args, "model", None), args.dir, min_gt_area_px=getattr(args, "min_area", None))
    print(summary(figures))
    if getattr(args, "json", None):
        Path(args.json).write_text(json.dumps(figures, indent=2))
    return 0


def segment_finetune_command(args) -> int:
    """``drystone segment finetune COCO_JSON IMAGE_DIR --out FILE [--model FILE] [--mix DIR] [--minutes M] [--steps N]``."""
    config = _config_from_args(args, FINETUNE)
    segmenter, _ = finetune(getattr(args, "model", None), args.coco, args.images, args.out, config=config,
                            mix_dir=getattr(args, "mix", None), progress=_progress_printer("finetune"))
    print(f"wrote {args.out}: fine-tuned on {segmenter.metadata['finetune']['images']} images, "
          f"{segmenter.metadata['trainings'][-1]['steps']} steps")
    return 0


__all__ = [
    "FINETUNE",
    "IGNORE",
    "Sample",
    "TrainingConfig",
    "annotation_mask",
    "augment_batch",
    "average_precision",
    "dataset_files",
    "evaluate",
    "finetune",
    "fit",
    "mask_iou",
    "match_instances",
    "polygon_mask",
    "read_coco",
    "read_dataset",
    "read_sample",
    "rle_decode",
    "rle_encode",
    "rle_string_decode",
    "rle_string_encode",
    "segment_evaluate_command",
    "segment_finetune_command",
    "segment_train_command",
    "summary",
]
