"""Perception of a simulated site, end to end, with its metrics: what ``drystone perceive`` and
``benchmarks/perception.py`` run.

A pile (or scatter) of generated or imported stones is dropped on uneven terrain
(`drystone.sim.piles`), the machine observes it from ``views`` poses (`drystone.sim.site_views`:
camera images, cabin and arm LiDAR sweeps, odometry and calibration error), each image is
segmented by the learned model (or the truth masks: ``oracle``), and the 3D pipeline builds the
instance map (`drystone.perception.pipeline`), scored against the simulation's truth
(`drystone.perception.metrics`). The 2D masks are computed once per image, so runs of the 3D stage
with hidden point removal or label diffusion switched off (`ablations`) see the same masks.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drystone.errors import InputError
from drystone.perception.instances import InstanceMap, InstanceMapConfig
from drystone.perception.metrics import InstanceMetrics, evaluate_instance_map
from drystone.perception.pipeline import oracle_segmenter, perceive

LAYOUTS = ("pile", "scatter")


@dataclass(frozen=True, kw_only=True)
class SimulatedSiteConfig:
    """The simulated site and how it is observed."""

    n_stones: int = 25
    """Stones in the pile (the issue's held-out piles hold 15 to 40)."""
    layout: str = "pile"
    """"pile" (heaped, touching, occluding) or "scatter"."""
    seed: int = 0
    views: int = 4
    """Machine poses the site is observed from (one image and 1-3 sweeps each)."""
    meshes_folder: str | None = None
    """Real stone meshes to pile instead of generated ones (scaled to boulders, see `units`, `scale`)."""
    units: str = "cm"
    scale: float = 5.0
    oracle: bool = False
    """Segment with the truth masks (the upper bound of the 3D stage) instead of the learned model."""
    mapping: InstanceMapConfig = field(default_factory=InstanceMapConfig)

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            raise InputError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        if self.n_stones < 1 or self.views < 1:
            raise InputError(f"n_stones and views must be >= 1, got {self.n_stones}, {self.views}")


@dataclass(frozen=True, kw_only=True, eq=False)
class SimulatedSiteResult:
    """One perceived site."""

    pile: object
    """The `SimulatedPile`."""
    frames: list
    """The `SiteFrame`s observed."""
    segmentations: list
    """The 2D `Segmentation` of each frame's image."""
    instance_map: InstanceMap
    metrics: InstanceMetrics
    seconds: dict[str, float]
    """Wall time: "pile", "observe", "segment" (all images), "map" (the 3D stage), "per_frame"
    (segment + map over frames)."""
    ablations: dict[str, InstanceMetrics] = field(default_factory=dict)
    """The 3D stage rerun on the same masks with a step switched off, by name."""

    def summary(self) -> dict:
        """JSON-ready figures."""
        return {"stones": len(self.pile.stones), "frames": len(self.frames), "metrics": self.metrics.as_dict(),
                "seconds": self.seconds, "ablations": {k: m.as_dict() for k, m in self.ablations.items()}}


ABLATIONS = {"without hidden point removal": {"hidden_point_removal": False},
             "without label diffusion": {"label_diffusion": False},
             "without instance splitting": {"split": None},
             "without instance merging": {"merge": None}}
"""The 3D-stage steps the benchmark switches off one at a time."""


def perceive_simulated_site(config: SimulatedSiteConfig = SimulatedSiteConfig(), *, segmenter=None,
                            ablations: dict[str, dict] | None = None,
                            progress: Callable[[str, dict], None] | None = None) -> SimulatedSiteResult:
    """Make, observe, segment and map a simulated site, and score the map (module docstring).

    segmenter: a `StoneSegmenter` (default: the shipped model; unused with ``config.oracle``).
    ablations: {name: InstanceMapConfig changes} to rerun the 3D stage with (e.g. ABLATIONS).
    progress(stage, figures) is told of each stage."""
    from drystone.sim.piles import PileConfig, load_stone_meshes, make_pile
    from drystone.sim.site_views import SiteViewConfig, observe_site

    def tell(stage: str, **figures) -> None:
        if progress is not None:
            progress(stage, figures)

    seconds: dict[str, float] = {}
    start = time.perf_counter()
    meshes = load_stone_meshes(config.meshes_folder, units=config.units, scale=config.scale) if config.meshes_folder else None
    pile = make_pile(seed=config.seed, config=PileConfig(n_stones=config.n_stones, layout=config.layout), meshes=meshes)
    seconds["pile"] = time.perf_counter() - start
    tell("pile", stones=len(pile.stones), seconds=seconds["pile"])

    start = time.perf_counter()
    frames = observe_site(pile, n_views=config.views, seed=config.seed + 1, config=SiteViewConfig())
    seconds["observe"] = time.perf_counter() - start
    tell("observe", frames=len(frames), seconds=seconds["observe"])

    start = time.perf_counter()
    if config.oracle:
        segmentations = [oracle_segmenter(frame) for frame in frames]
    else:
        if segmenter is None:
            from drystone.perception.segment2d import StoneSegmenter

            segmenter = StoneSegmenter.load()
        segmentations = [segmenter.predict(frame.image.rgb) for frame in frames]
    seconds["segment"] = time.perf_counter() - start
    tell("segment", masks=[len(s.masks) for s in segmentations], seconds=seconds["segment"])

    stones = [(s.vertices, s.faces) for s in pile.stones]

    def map_and_score(mapping: InstanceMapConfig) -> tuple[InstanceMap, InstanceMetrics, float]:
        masks = iter(segmentations)
        began = time.perf_counter()
        instance_map = perceive(frames, lambda _rgb: next(masks), config=mapping)
        elapsed = time.perf_counter() - began
        return instance_map, evaluate_instance_map(instance_map, frames, stones, seed=config.seed), elapsed

    instance_map, metrics, seconds["map"] = map_and_score(config.mapping)
    seconds["per_frame"] = (seconds["segment"] + seconds["map"]) / len(frames)
    tell("map", instances=len(instance_map.instances()), seconds=seconds["map"], **metrics.as_dict())
    results = {}
    for name, changes in (ablations or {}).items():
        _, results[name], _ = map_and_score(dataclasses.replace(config.mapping, **changes))
        tell("ablation", name=name, **results[name].as_dict())
    return SimulatedSiteResult(pile=pile, frames=frames, segmentations=segmentations, instance_map=instance_map,
                               metrics=metrics, seconds=seconds, ablations=results)


def write_outputs(result: SimulatedSiteResult, out_dir: str | os.PathLike) -> dict[str, Path]:
    """instances.ply (the map coloured by instance), metrics.json, and frames.png (each image
    beside its predicted masks)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"ply": Path(result.instance_map.to_ply(out / "instances.ply"))}
    from drystone.geometry.io import atomic_write_bytes

    paths["json"] = atomic_write_bytes(out / "metrics.json", json.dumps(result.summary(), indent=2).encode())
    paths["png"] = _write_frames_png(result, out / "frames.png")
    return paths


def _write_frames_png(result: SimulatedSiteResult, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    rows = len(result.frames)
    figure, axes = plt.subplots(rows, 2, figsize=(8, 3 * rows), squeeze=False)
    palette = np.random.default_rng(0).uniform(0.2, 1.0, size=(256, 3))
    for row, (frame, segmentation) in enumerate(zip(result.frames, result.segmentations)):
        rgb = frame.image.rgb
        overlay = rgb.astype(float) / 255.0 * 0.35
        for k, mask in enumerate(segmentation.masks):
            overlay[mask] = palette[k % 256]
        axes[row, 0].imshow(rgb)
        axes[row, 1].imshow(overlay)
        axes[row, 0].set_title(f"view {row}")
        axes[row, 1].set_title(f"{len(segmentation.masks)} masks")
        for axis in axes[row]:
            axis.axis("off")
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)
    return path
