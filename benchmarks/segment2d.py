"""Stone segmenter benchmark: held-out mask precision, recall, AP50 and the cost per image.

    python benchmarks/segment2d.py [--test DIR] [--model FILE] [--threads 1] [--repeats 10]

1. The model (default: the shipped one) on a held-out folder of simulator renders
   (`drystone.sim.camera.render_dataset`, default /tmp/perception/test, piles never seen in
   training): precision and recall at IoU 0.5, AP50, mean IoU of the matched masks. Twice: true
   stones under the segmenter's minimum area ignored (the default of `evaluate`), then every true
   stone counted, however few of its pixels are visible.
2. Milliseconds per image on ``--threads`` CPU threads (median of ``--repeats``), network and
   grouping apart, at 320 x 240 (the renders) and 640 x 480 (a render upscaled: the network
   still runs at its working width, the grouping at the full resolution). Goal: under 1 s.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def accuracy(args) -> None:
    from drystone.perception.segment_training import evaluate, summary

    print(f"1. {args.test}")
    figures = evaluate(args.model, args.test)
    print(f"   small stones ignored: {summary(figures)}")
    figures = evaluate(args.model, args.test, min_gt_area_px=1)
    print(f"   every stone counted:  {summary(figures)}")


def cost(args) -> None:
    import torch
    from PIL import Image

    from drystone.perception.segment2d import StoneSegmenter, group_instances
    from drystone.perception.segment_training import dataset_files, read_sample

    torch.set_num_threads(args.threads)
    segmenter = StoneSegmenter.load(args.model)
    print(f"2. {segmenter.parameter_count()} parameters, working width {segmenter.config.working_width_px} px, "
          f"{args.threads} thread(s)")
    rgb = read_sample(dataset_files(args.test)[0]).rgb
    for width, height in ((320, 240), (640, 480)):
        image = np.asarray(Image.fromarray(rgb).resize((width, height), Image.BILINEAR))
        segmenter.predict(image)  # warm-up
        network, grouping = [], []
        for _ in range(args.repeats):
            start = time.perf_counter()
            foreground, distance = segmenter.maps(image)
            middle = time.perf_counter()
            rows, cols = segmenter.working_shape(height, width)
            result = group_instances(foreground, distance, config=segmenter.config,
                                     area_scale=foreground.size / (rows * cols))
            network.append(middle - start)
            grouping.append(time.perf_counter() - middle)
        total = np.median(np.add(network, grouping))
        print(f"   {width} x {height}: {1000 * total:.0f} ms per image (network {1000 * np.median(network):.0f} ms, "
              f"grouping {1000 * np.median(grouping):.0f} ms), {len(result)} stones")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--test", default="/tmp/perception/test", help="held-out folder of .npz renders")
    parser.add_argument("--model", default=None, help="model file (default: the shipped one)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    accuracy(args)
    cost(args)


if __name__ == "__main__":
    main()
