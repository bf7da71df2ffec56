"""Learned 2D instance segmentation of stones in camera images (paper, "Mapping and segmentation").

The paper used a Mask R-CNN (He et al. 2017) trained on synthetic renders of stone piles and
fine-tuned on a few hand-labelled site images (Fig. 6A-D). A Mask R-CNN does not train on a
CPU in an hour, so this is a bottom-up design with the same inputs and outputs (an RGB image in,
one mask and score per stone out) that does:

Network (:func:`build_network`). A compact U-Net (Ronneberger et al. 2015): two 3x3
convolutions with batch norm and ReLU per level, six levels from the working resolution down to
1/32 of it (enough context for a boulder that fills a fifth of the frame), narrow at full
resolution (8 channels: the outlines between small stones, 15-40 pixels across in a 320 x 240
render, need it) and a decoder with skip connections; about 0.4 M parameters at the default widths. It predicts two
maps per pixel: the foreground logit (stone or not) and the normalised distance to the instance's
boundary, d = EDT(pixel) / max EDT over its instance, in [0, 1]: 1 at each stone's core, 0 on
its outline, also where two stones touch (:func:`distance_target`).

Grouping (:func:`group_instances`). Foreground p >= ``foreground_threshold``; seeds are the
connected components of d >= ``seed_threshold`` inside it (the cores of the stones, separated
even where the stones touch); a seeded watershed on -d grows each seed over the foreground.
Foreground components without a seed become an instance of their own. Instances below
``min_area_px`` are dropped. An instance's score is its mean foreground probability times its
largest d (a confident core and a confident mask).

Resolution. The network runs at ``working_width_px`` (the image is resized, aspect kept, and
padded to a multiple of 32); its maps are resized back to the input's resolution before grouping,
so masks have the input image's shape. The convolutions do not depend on it, so a model may be
trained further at another width (`drystone.perception.segment_training.train` with ``initial``).

:meth:`StoneSegmenter.load` without a path reads the model shipped in
``drystone/perception/models/segment2d.pt``: trained on 320 x 240 renders of simulated piles, then
trained further at 640 px on 640 x 480 views from the simulated excavator's cabin camera, its arm
in sight (`drystone.sim.camera.render_dataset` with ``machine_fraction=1``), which is the camera
the site perception sees through; then trained for an hour more on 1920 new cabin views (four
times the views of the first 640 px run), then 90 minutes more on those and 960 more (2880 views).
Its file's metadata lists every run's data and settings.
Only running the 320 px network at 640 px raised the 3D AP50 (> 30 % visible) of
``benchmarks/perception.py --piles 4`` from 0.57 to 0.72 (the outlines of small stones); with the
training at that width it is 0.79 on 8 piles. The hour on new views raised the 2D AP50 of 96
held-out cabin views from 80.8 to 87.3 % and, on 24 simulated piles seen by neither training nor
the benchmark (seeds 3000-3023, 6 views), the 3D AP50 (> 30 % visible) from 0.857 to 0.883 and the
recall of those stones from 0.862 to 0.887 (README). The 90 minutes on 2880 views raised them to
90.3 %, 0.898 and 0.901 (README).
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, fields, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from drystone.errors import InputError

MODEL_FORMAT = "drystone.segment2d"
"""The ``format`` entry of a model file written by :meth:`StoneSegmenter.save`."""

MODEL_VERSION = 1
"""The ``version`` entry this drystone reads and writes."""

DEFAULT_MODEL = "segment2d.pt"
"""The shipped model's file name in ``drystone/perception/models/``."""

OUTPUTS = 2
"""Network outputs per pixel: foreground logit, normalised boundary-distance logit."""

_LEVELS = 6  # the U-Net's levels: full resolution, then halved five times
_STRIDE = 2 ** (_LEVELS - 1)


@dataclass(frozen=True, kw_only=True)
class Segmentation:
    """Stone instances found in one image."""

    masks: np.ndarray
    """(K, H, W) bool, one mask per instance at the input image's resolution; masks do not overlap."""
    scores: np.ndarray
    """(K,) float in [0, 1], the confidence of each instance (higher first is not implied)."""

    def __post_init__(self) -> None:
        masks = np.asarray(self.masks)
        scores = np.asarray(self.scores, dtype=float)
        if masks.ndim != 3 or masks.dtype != bool:
            raise ValueError(f"masks must be (K, H, W) bool, got shape {masks.shape} dtype {masks.dtype}")
        if scores.shape != (len(masks),):
            raise ValueError(f"scores must be ({len(masks)},), got {scores.shape}")
        object.__setattr__(self, "masks", masks)
        object.__setattr__(self, "scores", scores)

    def __len__(self) -> int:
        return len(self.masks)

    def labels(self) -> np.ndarray:
        """(H, W) int32 label image: instance k where ``masks[k]``, -1 elsewhere."""
        out = np.full(self.masks.shape[1:], -1, dtype=np.int32)
        for k, mask in enumerate(self.masks):
            out[mask] = k
        return out


@dataclass(frozen=True, kw_only=True)
class SegmenterConfig:
    """The network's architecture and the grouping's thresholds (module docstring).

    The first two fields define the network and are stored with its weights; the others only
    post-process its output and may be changed on a trained model (`StoneSegmenter.with_config`).
    """

    widths: tuple[int, ...] = (8, 16, 32, 48, 64, 96)
    """Channels of each level of the U-Net: the first at the working resolution, each next one at
    half the previous one's."""
    working_width_px: int = 320
    """Width the image is resized to before the network (`drystone segment dataset` renders
    320 x 240 by default; the shipped model runs at 640, the cabin camera's width)."""
    foreground_threshold: float = 0.5
    """Foreground probability at or above which a pixel belongs to a stone."""
    seed_threshold: float = 0.45
    """Normalised boundary distance d at or above which a foreground pixel is a stone's core (seed).
    Measured and not kept: also seeding the maxima of d that stand 0.15 above their saddles
    (h-maxima, for small stones whose predicted core stays below this) cut the masks joining two
    stones on 16 simulated tuning piles from 124 to 100 and raised the 2D AP50 of 96 held-out
    cabin views from 80.6 to 81.7 %, but the 3D AP50 (> 30 % visible) of ``benchmarks/perception.py
    --piles 8`` fell from 0.838 to 0.817 (tuning piles: 0.906 to 0.913)."""
    min_area_px: int = 40
    """Instances smaller than this, in pixels at the working resolution, are dropped (0.05 % of
    the image: stones too small or too hidden to grasp; the shipped model's 160 at 640 x 480)."""
    min_seed_area_px: int = 6
    """Seeds smaller than this (pixels at the working resolution) are noise and merged by the watershed."""

    def __post_init__(self) -> None:
        widths = tuple(self.widths)
        object.__setattr__(self, "widths", widths)
        if len(widths) != _LEVELS or any(isinstance(w, bool) or not isinstance(w, int) or w < 2 for w in widths):
            raise InputError(f"widths must be {_LEVELS} integers >= 2 (one per level of the U-Net), got {self.widths!r}")
        if isinstance(self.working_width_px, bool) or not isinstance(self.working_width_px, int) \
                or self.working_width_px < _STRIDE:
            raise InputError(f"working_width_px must be an integer >= {_STRIDE}, got {self.working_width_px!r}")
        for name in ("foreground_threshold", "seed_threshold"):
            value = getattr(self, name)
            if not (0.0 < value < 1.0):
                raise InputError(f"{name} must lie in (0, 1), got {value}")
        for name in ("min_area_px", "min_seed_area_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputError(f"{name} must be a non-negative integer, got {value!r}")

    ARCHITECTURE = ("widths", "working_width_px")

    def architecture(self) -> dict:
        """The fields that define the network (stored with its weights)."""
        return {name: getattr(self, name) for name in self.ARCHITECTURE}


# --- targets and grouping (numpy / scipy / scikit-image) ---------------------------------------------


def distance_target(instance: np.ndarray) -> np.ndarray:
    """The normalised boundary distance of each pixel (module docstring).

    instance: (H, W) int, stone k >= 0, anything negative background. Returns (H, W) float32 in
    [0, 1]: the Euclidean distance (pixels) from the pixel's centre to the nearest pixel outside
    its own instance, divided by its instance's largest such distance; 0 on background. Pixels of
    two touching stones are each 'outside' the other, so the target falls to its minimum along
    their common outline.
    """
    from scipy import ndimage

    instance = np.asarray(instance)
    if instance.ndim != 2 or not np.issubdtype(instance.dtype, np.integer):
        raise InputError(f"instance must be (H, W) integers, got shape {instance.shape} dtype {instance.dtype}")
    out = np.zeros(instance.shape, dtype=np.float32)
    padded = np.pad(instance, 1, constant_values=-1)  # the image border is an outline
    ids = np.unique(instance[instance >= 0])
    if not len(ids):
        return out
    boxes = ndimage.find_objects(np.where(padded >= 0, padded + 1, 0))
    for k in ids:
        box = boxes[int(k)]
        if box is None:
            continue
        rows = slice(box[0].start - 1, box[0].stop + 1)
        cols = slice(box[1].start - 1, box[1].stop + 1)
        inside = padded[rows, cols] == k
        edt = ndimage.distance_transform_edt(inside)
        peak = edt.max()
        if peak > 0:
            target = out[rows.start:rows.stop - 2, cols.start:cols.stop - 2]
            inner = inside[1:-1, 1:-1]
            target[inner] = (edt[1:-1, 1:-1][inner] / peak).astype(np.float32)
    return out


def group_instances(
    foreground: np.ndarray,
    distance: np.ndarray,
    *,
    config: SegmenterConfig = SegmenterConfig(),
    area_scale: float = 1.0,
) -> Segmentation:
    """Instances from the network's two maps (module docstring, "Grouping").

    foreground: (H, W) stone probability in [0, 1]; distance: (H, W) normalised boundary distance
    in [0, 1]; area_scale: pixels of these maps per pixel of the working resolution (the area
    thresholds are given at the working resolution). Returns a `Segmentation` of (H, W) masks.
    """
    from scipy import ndimage
    from skimage.segmentation import watershed

    foreground = np.asarray(foreground, dtype=np.float32)
    distance = np.asarray(distance, dtype=np.float32)
    if foreground.ndim != 2 or distance.shape != foreground.shape:
        raise InputError(f"foreground and distance must be equal (H, W) maps, got {foreground.shape} and {distance.shape}")
    if not area_scale > 0:
        raise InputError(f"area_scale must be positive, got {area_scale}")
    shape = foreground.shape
    mask = foreground >= config.foreground_threshold
    if not mask.any():
        return Segmentation(masks=np.zeros((0, *shape), dtype=bool), scores=np.zeros(0))
    seeds, n_seeds = ndimage.label(mask & (distance >= config.seed_threshold))
    if n_seeds:
        seed_area = np.bincount(seeds.ravel(), minlength=n_seeds + 1)
        small = seed_area < config.min_seed_area_px * area_scale
        small[0] = False
        seeds[small[seeds]] = 0
    labels = watershed(-distance, markers=seeds, mask=mask) if seeds.any() else np.zeros(shape, dtype=np.int32)
    # Foreground components that hold no seed (thin or small stones) are instances of their own.
    orphans, n_orphans = ndimage.label(mask & (labels == 0))
    if n_orphans:
        labels = np.where(orphans > 0, orphans + labels.max(), labels)
    count = int(labels.max())
    area = np.bincount(labels.ravel(), minlength=count + 1)
    keep = [k for k in range(1, count + 1) if area[k] >= max(1.0, config.min_area_px * area_scale)]
    if not keep:
        return Segmentation(masks=np.zeros((0, *shape), dtype=bool), scores=np.zeros(0))
    index = np.asarray(keep)
    mean_p = ndimage.mean(foreground, labels, index)
    peak_d = ndimage.maximum(distance, labels, index)
    masks = labels[None, :, :] == index[:, None, None]
    scores = np.clip(np.asarray(mean_p) * np.clip(np.asarray(peak_d), 0.0, 1.0), 0.0, 1.0)
    return Segmentation(masks=masks, scores=scores)


# --- the network -----------------------------------------------------------------------------------


def _torch():
    try:
        import torch
    except ImportError as error:  # pragma: no cover - torch comes with the classifier extra
        raise ImportError("the stone segmenter needs PyTorch: pip install 'drystone[classifier]' "
                          "(CPU wheels: --extra-index-url https://download.pytorch.org/whl/cpu)") from error
    return torch


def build_network(widths: tuple[int, ...] = SegmenterConfig.widths):
    """The U-Net (module docstring): input (B, 3, H, W) standardised RGB with H, W multiples of 32,
    output (B, 2, H, W) logits (foreground, boundary distance). ``widths``: channels per level."""
    torch = _torch()
    nn = torch.nn
    F = torch.nn.functional

    def block(c_in: int, c_out: int, stride: int = 1):
        return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
                             nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))

    class UNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            w = list(widths)
            self.down = nn.ModuleList(nn.Sequential(block(w[i - 1] if i else 3, w[i], 2 if i else 1), block(w[i], w[i]))
                                      for i in range(len(w)))  # 1, 1/2, ..., 1/32 of the input
            self.up = nn.ModuleList(nn.Sequential(block(w[i + 1] + w[i], w[i]), block(w[i], w[i]))
                                    for i in range(len(w) - 1))
            self.head = nn.Conv2d(w[0], OUTPUTS, 1)

        def forward(self, x):
            levels = [x]
            for down in self.down:
                levels.append(down(levels[-1]))
            levels = levels[1:]
            y = levels[-1]
            for i in reversed(range(len(self.up))):
                y = F.interpolate(y, size=levels[i].shape[-2:], mode="bilinear", align_corners=False)
                y = self.up[i](torch.cat([y, levels[i]], dim=1))
            return self.head(y)

    return UNet()


def standardise(rgb, torch):
    """(B, 3, H, W) float RGB in [0, 1] -> each image's channels to zero mean, unit spread (an
    exposure- and white-balance-invariant input: renders and site photos differ most in these)."""
    mean = rgb.mean(dim=(2, 3), keepdim=True)
    std = rgb.std(dim=(2, 3), keepdim=True).clamp_min(0.02)
    return (rgb - mean) / std


def _check_rgb(rgb: Any) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise InputError(f"rgb must be an (H, W, 3) image of at least 8 x 8 pixels, got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise InputError(f"rgb must be uint8 (0-255), got dtype {rgb.dtype}")
    return rgb


class StoneSegmenter:
    """A trained stone segmenter: network plus grouping. Holds a torch module (a resource);
    `close` frees it.

    ``segmenter.predict(rgb) -> Segmentation``; ``StoneSegmenter.load(path=None)`` reads a model file.
    """

    def __init__(self, network, *, config: SegmenterConfig = SegmenterConfig(), metadata: dict | None = None) -> None:
        self.network = network.eval()
        self.config = config
        self.metadata = dict(metadata or {})

    def with_config(self, **changes) -> StoneSegmenter:
        """The same network with other grouping thresholds (architecture fields cannot change)."""
        bad = sorted(set(changes) & set(SegmenterConfig.ARCHITECTURE))
        if bad:
            raise InputError(f"{bad} define the trained network and cannot change; train a new model instead")
        return StoneSegmenter(self.network, config=replace(self.config, **changes), metadata=self.metadata)

    def working_shape(self, height: int, width: int) -> tuple[int, int]:
        """(rows, cols) of the image the network sees for an input of this size: scaled to the
        working width, aspect kept (`maps` then pads each to a multiple of 32)."""
        scale = self.config.working_width_px / width
        rows = max(1, round(height * scale))
        cols = self.config.working_width_px
        return rows, cols

    def maps(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network's (foreground probability, normalised boundary distance), each (H, W)
        float32 at the input image's resolution."""
        torch = _torch()
        F = torch.nn.functional
        rgb = _check_rgb(rgb)
        height, width = rgb.shape[:2]
        rows, cols = self.working_shape(height, width)
        with torch.inference_mode():
            x = torch.from_numpy(np.array(rgb, copy=True)).permute(2, 0, 1)[None].float() / 255.0  # a writable copy
            if (rows, cols) != (height, width):
                x = F.interpolate(x, size=(rows, cols), mode="bilinear", align_corners=False, antialias=True)
            x = standardise(x, torch)
            pad_rows, pad_cols = -rows % _STRIDE, -cols % _STRIDE
            if pad_rows or pad_cols:
                x = F.pad(x, (0, pad_cols, 0, pad_rows), mode="replicate")
            logits = self.network(x.contiguous(memory_format=torch.channels_last))[:, :, :rows, :cols]
            if (rows, cols) != (height, width):
                logits = F.interpolate(logits, size=(height, width), mode="bilinear", align_corners=False)
            maps = torch.sigmoid(logits[0]).float().numpy()
        return maps[0], maps[1]

    def predict(self, rgb: np.ndarray) -> Segmentation:
        """Stone instances in an (H, W, 3) uint8 RGB image: masks at (H, W) and scores."""
        foreground, distance = self.maps(rgb)
        rows, cols = self.working_shape(*foreground.shape)
        area_scale = foreground.size / float(rows * cols)
        return group_instances(foreground, distance, config=self.config, area_scale=area_scale)

    def parameter_count(self) -> int:
        """Number of trained parameters of the network."""
        return int(sum(p.numel() for p in self.network.parameters()))

    def save(self, path: str | os.PathLike) -> None:
        """Write the model file (format, version, config, weights as float16, metadata), atomically."""
        torch = _torch()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        # float16 halves the file; the batch-norm counters stay integers.
        state = {key: (value.detach().cpu().half() if value.is_floating_point() else value.detach().cpu()).contiguous()
                 for key, value in self.network.state_dict().items()}
        config = asdict(self.config)
        config["widths"] = list(config["widths"])
        blob = {"format": MODEL_FORMAT, "version": MODEL_VERSION, "config": config, "state_dict": state,
                "metadata": self.metadata}
        temporary = path.with_name(path.name + ".tmp")
        torch.save(blob, temporary)
        os.replace(temporary, path)

    def close(self) -> None:
        """Drop the network (the segmenter cannot predict afterwards)."""
        self.network = None

    @classmethod
    def load(cls, path: str | os.PathLike | None = None, *, config: SegmenterConfig | None = None) -> StoneSegmenter:
        """The segmenter in a model file written by `save` (None: the shipped model).

        config: thresholds to use instead of the file's; its architecture fields must equal the
        file's. Raises InputError naming the file when it is missing, not a drystone segmenter, of
        another version, its weights do not fit the architecture it declares, or ``config``'s
        architecture differs from the file's.
        """
        torch = _torch()
        path = default_model_path() if path is None else Path(path)
        if not path.is_file():
            raise InputError(f"segmenter model file {str(path)!r} does not exist")
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # noqa: BLE001 - torch raises several kinds for a file that is not a torch archive
            raise InputError(f"{str(path)!r} is not a drystone segmenter model (torch could not read it: {error})") from None
        if not isinstance(blob, dict) or blob.get("format") != MODEL_FORMAT:
            found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
            raise InputError(f"{str(path)!r} is not a drystone segmenter model: format {found!r}, expected {MODEL_FORMAT!r}")
        if blob.get("version") != MODEL_VERSION:
            raise InputError(f"{str(path)!r} has segmenter model version {blob.get('version')!r}; "
                             f"this drystone reads version {MODEL_VERSION}")
        try:
            stored = dict(blob["config"])
            known = {f.name for f in fields(SegmenterConfig)}
            stored_config = SegmenterConfig(**{k: (tuple(v) if k == "widths" else v) for k, v in stored.items() if k in known})
        except (KeyError, TypeError, ValueError) as error:
            raise InputError(f"{str(path)!r} lacks a valid segmenter config ({error})") from None
        if config is not None:
            if config.architecture() != stored_config.architecture():
                raise InputError(f"config does not match the model in {str(path)!r}: architecture "
                                 f"{config.architecture()} given, the file's network is {stored_config.architecture()}")
            stored_config = config
        network = build_network(stored_config.widths)
        expected = network.state_dict()
        given = blob.get("state_dict", {})
        if not isinstance(given, dict):
            raise InputError(f"{str(path)!r} has no weights (state_dict is {type(given).__name__})")
        missing = sorted(set(expected) - set(given))
        extra = sorted(set(given) - set(expected))
        if missing or extra:
            raise InputError(f"{str(path)!r} does not match the segmenter network of widths {stored_config.widths}: "
                             f"missing weights {missing[:3]}, unexpected weights {extra[:3]}")
        for key, tensor in expected.items():
            if tuple(given[key].shape) != tuple(tensor.shape):
                raise InputError(f"{str(path)!r} does not match the segmenter network of widths {stored_config.widths}: "
                                 f"weight {key!r} has shape {tuple(given[key].shape)}, expected {tuple(tensor.shape)}")
        network.load_state_dict({key: value.to(expected[key].dtype) for key, value in given.items()})
        network = network.to(memory_format=torch.channels_last)
        return cls(network, config=stored_config, metadata=blob.get("metadata", {}))


def default_model_path() -> Path:
    """Path of the model shipped with drystone."""
    return Path(str(resources.files("drystone.perception").joinpath("models", DEFAULT_MODEL)))


__all__ = [
    "DEFAULT_MODEL",
    "MODEL_FORMAT",
    "MODEL_VERSION",
    "OUTPUTS",
    "Segmentation",
    "SegmenterConfig",
    "StoneSegmenter",
    "build_network",
    "default_model_path",
    "distance_target",
    "group_instances",
    "standardise",
]
