"""Perception benchmark: 3D stone instances on held-out simulated piles against the truth.

    python benchmarks/perception.py [--piles 6] [--views 6] [--seed 1000] [--oracle] [--model FILE]
                                    [--real] [--json OUT.json]

Each pile (``--piles`` of them, seeds ``--seed`` + k: generated stones never seen in training,
which used seeds 1 and 3) holds 15 to 40 stones, heaped on uneven terrain, or with ``--real`` the
scanned stones of ../shared/data/stones-stonepacking3d scaled to boulders. The machine observes it
from ``--views`` poses (camera image, cabin and arm LiDAR sweeps, odometry and calibration error);
the learned segmenter (or the truth masks: ``--oracle``, the 3D stage's upper bound) masks each
image and the 3D pipeline builds the instance map, scored on voxels against the simulation's truth
(`drystone.perception.metrics`): precision and recall of instances at IoU 0.5 (recall also for the
stones with more than 30 % of their surface seen), mean IoU of matched instances, AP50; per-frame
time (2D segmentation plus the 3D stage). The 3D stage is rerun on the same masks without hidden
point removal, without label diffusion, without instance splitting and without instance merging, to show what each buys. Goals (issue 9): AP50 >= 0.8 and
recall >= 0.9 for stones more than 30 % visible.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "stones-stonepacking3d"
KEYS = ("ap50", "ap50_visible", "precision", "recall", "recall_visible", "mean_iou")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--piles", type=int, default=6)
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--seed", type=int, default=1000)
    parser.add_argument("--oracle", action="store_true")
    parser.add_argument("--model", default=None)
    parser.add_argument("--real", action="store_true", help="pile the real scanned stones (skipped when absent)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from drystone.perception.segment2d import StoneSegmenter
    from drystone.perception.simulated import (
        ABLATIONS,
        SimulatedSiteConfig,
        perceive_simulated_site,
    )

    if args.real and not REAL.is_dir():
        print(f"skipped: {REAL} is absent (see ../shared/data/README.md)")
        return
    segmenter = None if args.oracle else StoneSegmenter.load(args.model)
    rng = np.random.default_rng(args.seed)
    rows, seconds = [], []
    started = time.perf_counter()
    for k in range(args.piles):
        n = int(rng.integers(15, 41))
        config = SimulatedSiteConfig(n_stones=n, seed=args.seed + k, views=args.views, oracle=args.oracle,
                                     meshes_folder=str(REAL) if args.real else None)
        result = perceive_simulated_site(config, segmenter=segmenter, ablations=ABLATIONS)
        figures = {"full": result.metrics.as_dict(), **{name: m.as_dict() for name, m in result.ablations.items()}}
        rows.append({"seed": config.seed, "stones": n, **figures, "seconds": result.seconds})
        seconds.append(result.seconds["per_frame"])
        m = result.metrics
        print(f"pile {k} (seed {config.seed}, {n} stones, {m.visible} > 30 % visible): AP50 {m.ap50:.2f}, precision "
              f"{m.precision:.2f}, recall {m.recall:.2f} / visible {m.recall_visible:.2f}, mean IoU {m.mean_iou:.2f}; "
              + "; ".join(f"{name}: AP50 {a.ap50:.2f}, recall visible {a.recall_visible:.2f}" for name, a in result.ablations.items())
              + f"; {result.seconds['per_frame']:.2f} s per frame", flush=True)

    segmenting = "truth masks (oracle)" if args.oracle else f"learned segmenter ({args.model or 'shipped model'})"
    print(f"\n{args.piles} held-out {'real-stone ' if args.real else ''}piles, {args.views} views each, {segmenting}; "
          f"{time.perf_counter() - started:.0f} s in all")
    print(f"{'':32s}" + "".join(f"{key:>14s}" for key in KEYS))
    for variant in ("full", *ABLATIONS):
        means = [np.mean([row[variant][key] for row in rows]) for key in KEYS]
        print(f"{variant:32s}" + "".join(f"{value:14.3f}" for value in means))
    print(f"per frame (2D + 3D): median {np.median(seconds):.2f} s; goals: AP50 >= 0.8, recall (> 30 % visible) >= 0.9")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
