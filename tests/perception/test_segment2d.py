"""2D stone instance segmentation: COCO decoding, targets, grouping, training, evaluation, model files."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import ndimage

torch = pytest.importorskip("torch")

from drystone.errors import InputError
from drystone.perception import segment_training as st
from drystone.perception.segment2d import (
    Segmentation,
    SegmenterConfig,
    StoneSegmenter,
    build_network,
    distance_target,
    group_instances,
)


def disc(shape, centre_rc, radius):
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]] + 0.5
    return (rows - centre_rc[0]) ** 2 + (cols - centre_rc[1]) ** 2 < radius**2


def textured_image(rng, shape, discs):
    """A grey, noisy ground with textured, shaded stones (discs) drawn on it: (rgb, instance)."""
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]] + 0.5
    rgb = 0.3 + 0.08 * rng.standard_normal((*shape, 3))
    instance = np.full(shape, -1, dtype=np.int32)
    for k, (centre, radius) in enumerate(discs):
        mask = disc(shape, centre, radius)
        r2 = ((rows - centre[0]) ** 2 + (cols - centre[1]) ** 2)[mask] / radius**2
        colour = np.array([0.75, 0.6, 0.45]) * (0.85 + 0.3 * rng.random())
        rgb[mask] = colour * (1.0 - 0.6 * r2)[:, None] + 0.05 * rng.standard_normal((int(mask.sum()), 3))
        instance[mask] = k
    return (np.clip(rgb, 0, 1) * 255).astype(np.uint8), instance


# --- COCO decoding -----------------------------------------------------------------------------------


def test_polygon_rectangle_covers_its_area_exactly():
    mask = st.polygon_mask([[10, 5, 30, 5, 30, 15, 10, 15]], 40, 50)
    assert mask.sum() == 20 * 10
    assert mask[5:15, 10:30].all()


def test_polygon_triangle_area_and_union_of_parts():
    # A right triangle with legs 40: area 800; pixel centres inside differ by at most the hypotenuse's pixels.
    triangle = st.polygon_mask([[0, 0, 40, 0, 0, 40]], 64, 64)
    assert abs(int(triangle.sum()) - 800) <= 40
    # Two separate squares in one annotation are united.
    two = st.polygon_mask([[0, 0, 4, 0, 4, 4, 0, 4], [10, 10, 13, 10, 13, 13, 10, 13]], 20, 20)
    assert two.sum() == 16 + 9
    with pytest.raises(InputError, match="at least 3"):
        st.polygon_mask([[0, 0, 1, 1]], 5, 5)


def test_rle_string_matches_the_coco_encoding_by_hand():
    # 100 = 0b11_00100: low group 4 with the 'more' bit (4 + 32 + 48 = 'T'), then 3 ('3').
    assert st.rle_string_encode([100]) == "T3"
    # From the fourth count on, the change from two before: 1 - 3 = -2 -> 30 with the sign bit -> 'N'.
    assert st.rle_string_encode([5, 3, 2, 1]) == "532N"
    assert st.rle_string_decode("532N") == [5, 3, 2, 1]
    # Uncompressed: runs alternate 0s and 1s in column-major order.
    mask = st.rle_decode({"size": [2, 3], "counts": [1, 2, 3]})
    np.testing.assert_array_equal(mask, [[False, True, False], [True, False, False]])


def test_rle_round_trips_both_encodings():
    rng = np.random.default_rng(3)
    for _ in range(5):
        mask = rng.random((37, 23)) < rng.uniform(0.1, 0.9)
        mask[:5, :5] = True  # starts with 1s: the counts begin with a zero run
        for compressed in (True, False):
            np.testing.assert_array_equal(st.rle_decode(st.rle_encode(mask, compressed=compressed)), mask)
    with pytest.raises(InputError, match="sum to"):
        st.rle_decode({"size": [4, 4], "counts": [3, 3]})


def test_read_coco_paints_polygons_and_both_rles(tmp_path):
    from PIL import Image

    height, width = 40, 60
    Image.fromarray(np.full((height, width, 3), 90, dtype=np.uint8)).save(tmp_path / "a.png")
    square = np.zeros((height, width), dtype=bool)
    square[20:30, 40:50] = True
    small = np.zeros((height, width), dtype=bool)
    small[2:6, 2:6] = True
    document = {
        "images": [{"id": 7, "file_name": "a.png", "height": height, "width": width},
                   {"id": 8, "file_name": "unlabelled.png", "height": height, "width": width}],
        "annotations": [
            {"id": 1, "image_id": 7, "category_id": 1, "segmentation": [[5, 10, 25, 10, 25, 30, 5, 30]], "iscrowd": 0},
            {"id": 2, "image_id": 7, "category_id": 1, "segmentation": st.rle_encode(square, compressed=True), "iscrowd": 0},
            {"id": 3, "image_id": 7, "category_id": 1, "segmentation": st.rle_encode(small, compressed=False), "iscrowd": 1},
        ],
        "categories": [{"id": 1, "name": "stone"}],
    }
    (tmp_path / "coco.json").write_text(json.dumps(document))
    samples = st.read_coco(tmp_path / "coco.json", tmp_path)
    assert len(samples) == 1  # the image without annotations is skipped (and never opened)
    instance = samples[0].instance
    assert (instance == 0).sum() == 400  # the 20 x 20 polygon, the larger, painted first
    np.testing.assert_array_equal(instance == 1, square)
    np.testing.assert_array_equal(instance == st.IGNORE, small)
    with pytest.raises(InputError, match="no image with an annotation"):
        st.read_coco(tmp_path / "coco.json", tmp_path, category_ids=[5])


# --- targets and grouping --------------------------------------------------------------------------------


def test_distance_target_peaks_in_each_stone_and_dips_where_they_touch():
    shape = (60, 90)
    a, b = disc(shape, (30, 25), 15), disc(shape, (30, 54), 15)
    b &= ~a
    instance = np.full(shape, -1, dtype=np.int32)
    instance[a], instance[b] = 0, 1
    d = distance_target(instance)
    assert d[~(a | b)].max() == 0
    assert d[a].max() == pytest.approx(1.0) and d[b].max() == pytest.approx(1.0)
    assert d[30, 24] > 0.9  # the centre of disc a (pixel centre 24.5 from its centre 25)
    # Along the line of centres, where the discs touch (col 39-40), d is an outline's.
    assert d[30, 39] <= 1.0 / 14 + 1e-6 and d[30, 40] <= 1.0 / 14 + 1e-6


def test_grouping_separates_two_touching_discs_from_ideal_maps():
    from scipy import ndimage

    shape = (80, 120)
    a, b = disc(shape, (40, 40), 22), disc(shape, (42, 80), 20)
    b &= ~a
    assert ndimage.label(a | b)[1] == 1  # one foreground blob: connected components alone would merge them
    instance = np.full(shape, -1, dtype=np.int32)
    instance[a], instance[b] = 0, 1
    result = group_instances((a | b).astype(np.float32), distance_target(instance), config=SegmenterConfig())
    assert len(result) == 2
    iou = st.mask_iou(result.masks, np.stack([a, b]))
    assert iou.max(axis=1).min() > 0.95
    assert (result.masks.sum(axis=0) <= 1).all()  # no pixel in two instances
    assert np.all((result.scores > 0.9) & (result.scores <= 1.0))


def test_grouping_drops_instances_below_the_minimum_area():
    shape = (50, 50)
    big, tiny = disc(shape, (20, 20), 10), disc(shape, (44, 44), 2)
    instance = np.full(shape, -1, dtype=np.int32)
    instance[big], instance[tiny] = 0, 1
    foreground = (big | tiny).astype(np.float32)
    kept = group_instances(foreground, distance_target(instance), config=SegmenterConfig(min_area_px=40))
    assert len(kept) == 1 and kept.masks[0].sum() == big.sum()
    both = group_instances(foreground, distance_target(instance), config=SegmenterConfig(min_area_px=5))
    assert len(both) == 2


# --- evaluation ----------------------------------------------------------------------------------------


def test_average_precision_closed_form():
    # Two true stones; detections by score: hit, miss, hit -> precision 1 at recall 1/2, 2/3 at recall 1.
    assert st.average_precision(np.array([0.9, 0.8, 0.7]), np.array([True, False, True]), 2) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert st.average_precision(np.array([0.9, 0.8]), np.array([True, True]), 2) == pytest.approx(1.0)
    assert st.average_precision(np.array([0.9]), np.array([True]), 2) == pytest.approx(0.5)


def test_matching_is_one_to_one_by_score_and_respects_ignored():
    shape = (40, 40)
    a = np.zeros(shape, bool)
    a[0:20, 0:20] = True
    b = np.zeros(shape, bool)
    b[25:30, 25:30] = True
    gt = np.stack([a, b])
    duplicate = a.copy()
    duplicate[0:2] = False  # IoU 0.9 with a
    match, iou = st.match_instances(np.stack([duplicate, a, b]), np.array([0.5, 0.9, 0.8]), gt,
                                    ignored=np.array([False, True]))
    assert match.tolist() == [-1, 0, -2]  # the better-scored exact mask takes a; b is ignored
    assert iou[1] == pytest.approx(1.0)


# --- the network, training, model files ---------------------------------------------------------------------

TINY = SegmenterConfig(widths=(8, 8, 8, 16, 16, 16), working_width_px=96, min_area_px=20)


def test_augmentation_keeps_image_and_targets_aligned():
    rng = np.random.default_rng(0)
    rgb, instance = textured_image(rng, (96, 128), [((40, 50), 20), ((60, 95), 18)])
    rgb[..., 0] = np.where(instance >= 0, 220, 30).astype(np.uint8)  # red channel = the stones exactly
    image = st._prepared(st.Sample(rgb=rgb, instance=instance), 128)  # no resizing
    config = st.TrainingConfig(crop_px=(64, 96), colour_jitter=0.0, noise_std=0.0, rotation_deg=20.0)
    generator = torch.Generator().manual_seed(1)
    x, foreground, distance, weight = st.augment_batch([image] * 6, config, generator)
    assert x.shape == (6, 3, 64, 96) and foreground.shape == (6, 1, 64, 96)
    for k in range(6):
        red, fg = x[k, 0].flatten().numpy(), foreground[k, 0].flatten().numpy()
        if fg.std() > 0.1:
            assert np.corrcoef(red, fg)[0, 1] > 0.95
        assert (distance[k] <= foreground[k] + 1e-6).all()  # the distance target lives on the stones
    assert torch.allclose(weight[foreground > 0.5], torch.ones(()))


def test_tiny_network_overfits_two_images(tmp_path):
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    samples = [st.Sample(rgb=rgb, instance=instance) for rgb, instance in (
        textured_image(rng, (64, 96), [((22, 22), 12), ((24, 44), 12), ((46, 74), 11)]),  # two touch
        textured_image(rng, (64, 96), [((32, 30), 15), ((34, 60), 14)]),
    )]
    segmenter = StoneSegmenter(build_network(TINY.widths), config=TINY)
    config = st.TrainingConfig(steps=100, batch_size=4, crop_px=(64, 96), scale_range=(1.0, 1.0), rotation_deg=0.0,
                               colour_jitter=0.0, noise_std=0.0, learning_rate=1e-2, threads=1, max_seconds=60.0)
    segmenter, history = st.fit(segmenter, samples, tmp_path / "tiny.pt", config=config)
    assert history[-1]["loss"] < history[0]["loss"]
    for sample in samples:
        result = segmenter.predict(sample.rgb)
        ids = np.unique(sample.instance[sample.instance >= 0])
        truth = sample.instance[None] == ids[:, None, None]
        assert len(result) == len(ids)  # touching stones are separated
        iou = st.mask_iou(truth, result.masks)
        assert iou.max(axis=1).min() > 0.8
    # The checkpoint fit wrote predicts the same masks (its weights are stored as float16).
    first = segmenter.predict(samples[0].rgb)
    again = StoneSegmenter.load(tmp_path / "tiny.pt").predict(samples[0].rgb)
    assert len(again) == len(first) and st.mask_iou(first.masks, again.masks).max(axis=1).min() > 0.95


def test_predict_returns_masks_at_the_input_resolution():
    segmenter = StoneSegmenter(build_network(TINY.widths), config=TINY)
    result = segmenter.predict(np.zeros((100, 150, 3), dtype=np.uint8))
    assert isinstance(result, Segmentation)
    assert result.masks.shape[1:] == (100, 150) and result.masks.dtype == bool
    foreground, distance = segmenter.maps(np.full((90, 200, 3), 128, dtype=np.uint8))
    assert foreground.shape == distance.shape == (90, 200)
    with pytest.raises(InputError, match="uint8"):
        segmenter.predict(np.zeros((100, 150, 3), dtype=np.float32))
    with pytest.raises(InputError, match=r"\(H, W, 3\)"):
        segmenter.predict(np.zeros((100, 150), dtype=np.uint8))


def test_load_rejects_files_that_are_not_segmenters(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        StoneSegmenter.load(tmp_path / "missing.pt")
    (tmp_path / "text.pt").write_text("not a model")
    with pytest.raises(InputError, match="not a drystone segmenter"):
        StoneSegmenter.load(tmp_path / "text.pt")
    torch.save({"format": "drystone.placeability", "version": 1}, tmp_path / "other.pt")
    with pytest.raises(InputError, match="format 'drystone.placeability'"):
        StoneSegmenter.load(tmp_path / "other.pt")
    segmenter = StoneSegmenter(build_network(TINY.widths), config=TINY)
    segmenter.save(tmp_path / "tiny.pt")
    with pytest.raises(InputError, match="config does not match"):
        StoneSegmenter.load(tmp_path / "tiny.pt", config=SegmenterConfig())
    # Thresholds may change, the architecture may not.
    assert StoneSegmenter.load(tmp_path / "tiny.pt", config=TINY.__class__(**{**TINY.__dict__, "min_area_px": 5})) \
        .config.min_area_px == 5
    blob = torch.load(tmp_path / "tiny.pt", weights_only=True)
    blob["config"]["widths"] = [8, 8, 8, 16, 16, 32]  # weights of another network than declared
    torch.save(blob, tmp_path / "lying.pt")
    with pytest.raises(InputError, match="has shape"):
        StoneSegmenter.load(tmp_path / "lying.pt")
    with pytest.raises(InputError, match="cannot change"):
        segmenter.with_config(widths=(4, 4, 4, 4, 4, 4))


def test_shipped_model_loads_and_finds_stones():
    from drystone.perception.segment2d import default_model_path

    if not default_model_path().is_file():
        pytest.skip("no shipped segmenter model in this checkout")
    segmenter = StoneSegmenter.load()
    assert segmenter.config.widths == SegmenterConfig().widths
    assert segmenter.config.working_width_px == 640  # the cabin camera's 640 x 480 (sim.site_views)
    rgb, _ = textured_image(np.random.default_rng(5), (240, 320), [((120, 100), 40), ((130, 220), 45)])
    result = segmenter.predict(rgb)
    assert result.masks.shape[1:] == (240, 320)
    assert len(result) >= 1  # drawn discs are not renders of stones, but two big blobs should not vanish


def test_finetune_on_coco_then_the_evaluate_command(tmp_path, capsys):
    import argparse

    from PIL import Image

    rng = np.random.default_rng(2)
    rgb, instance = textured_image(rng, (64, 96), [((30, 30), 14), ((34, 66), 13)])
    Image.fromarray(rgb).save(tmp_path / "site.png")
    annotations = [{"id": k + 1, "image_id": 1, "category_id": 1, "iscrowd": 0,
                    "segmentation": st.rle_encode(instance == k)} for k in range(2)]
    (tmp_path / "coco.json").write_text(json.dumps({
        "images": [{"id": 1, "file_name": "site.png", "height": 64, "width": 96}], "annotations": annotations}))
    StoneSegmenter(build_network(TINY.widths), config=TINY).save(tmp_path / "base.pt")
    config = st.TrainingConfig(steps=3, batch_size=2, crop_px=(64, 96), threads=1)
    st.finetune(tmp_path / "base.pt", tmp_path / "coco.json", tmp_path, tmp_path / "tuned.pt", config=config)
    tuned = StoneSegmenter.load(tmp_path / "tuned.pt")
    assert tuned.metadata["finetune"]["images"] == 1 and tuned.metadata["trainings"][-1]["steps"] == 3
    folder = tmp_path / "renders"
    folder.mkdir()
    np.savez_compressed(folder / "image_000000.npz", rgb=rgb, instance=instance.astype(np.int16))
    args = argparse.Namespace(dir=folder, model=tmp_path / "tuned.pt", min_area=None, json=tmp_path / "figures.json")
    assert st.segment_evaluate_command(args) == 0
    figures = json.loads((tmp_path / "figures.json").read_text())
    assert figures["images"] == 1 and figures["instances"] == 2
    assert "AP50" in capsys.readouterr().out
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="holds no .npz"):
        st.evaluate(tuned, tmp_path / "empty")


def test_training_continues_a_model_at_another_working_width(tmp_path):
    rng = np.random.default_rng(3)
    folder = tmp_path / "renders"
    folder.mkdir()
    rgb, instance = textured_image(rng, (64, 96), [((30, 30), 14), ((34, 66), 13)])
    np.savez_compressed(folder / "image_000000.npz", rgb=rgb, instance=instance.astype(np.int16))
    base = StoneSegmenter(build_network(TINY.widths), config=TINY, metadata={"dataset": "discs"})
    base.save(tmp_path / "base.pt")
    config = st.TrainingConfig(steps=2, batch_size=2, crop_px=(64, 96), threads=1)
    continued, _ = st.train(folder, tmp_path / "wide.pt", config=config, initial=tmp_path / "base.pt",
                            working_width_px=2 * TINY.working_width_px)
    loaded = StoneSegmenter.load(tmp_path / "wide.pt")
    assert loaded.config.working_width_px == 2 * TINY.working_width_px
    # The area thresholds keep their share of the image: four times the pixels at twice the width.
    assert loaded.config.min_area_px == 4 * TINY.min_area_px
    assert loaded.config.min_seed_area_px == 4 * TINY.min_seed_area_px
    assert loaded.config.widths == TINY.widths and loaded.metadata["dataset"].startswith("discs; then ")
    assert len(loaded.metadata["trainings"]) == 1 and loaded.metadata["trainings"][0]["steps"] == 2
    with pytest.raises(InputError, match="not both"):
        st.train(folder, tmp_path / "x.pt", config=config, initial=base, segmenter_config=TINY)


def test_training_reads_several_folders_and_refuses_a_missing_one(tmp_path):
    rng = np.random.default_rng(4)
    folders = [tmp_path / "seed_a", tmp_path / "seed_b"]
    for k, folder in enumerate(folders):
        folder.mkdir()
        for i in range(k + 1):  # one render in the first folder, two in the second
            rgb, instance = textured_image(rng, (64, 96), [((30, 30 + 10 * i), 14)])
            np.savez_compressed(folder / f"image_{i:06d}.npz", rgb=rgb, instance=instance.astype(np.int16))
    base = StoneSegmenter(build_network(TINY.widths), config=TINY, metadata={"dataset": "discs"})
    config = st.TrainingConfig(steps=2, batch_size=2, crop_px=(64, 96), threads=1)
    st.train(folders, tmp_path / "both.pt", config=config, initial=base)
    loaded = StoneSegmenter.load(tmp_path / "both.pt")
    assert loaded.metadata["trainings"][-1]["samples"] == 3
    assert str(folders[0]) in loaded.metadata["dataset"] and str(folders[1]) in loaded.metadata["dataset"]
    assert len(st.read_dataset(folders, max_samples=2)) == 2
    with pytest.raises(InputError, match="does not exist"):
        st.train([folders[0], tmp_path / "nowhere"], tmp_path / "never.pt", config=config, initial=base)
    assert not (tmp_path / "never.pt").exists()
    # The command line takes the folders the same way.
    from drystone.cli import main

    base.save(tmp_path / "base.pt")
    assert main(["segment", "train", *map(str, folders), "--out", str(tmp_path / "cli.pt"), "--init",
                 str(tmp_path / "base.pt"), "--steps", "1", "--threads", "1"]) == 0
    assert StoneSegmenter.load(tmp_path / "cli.pt").metadata["trainings"][-1]["samples"] == 3


def test_fit_reads_a_generator_once_and_keeps_no_raw_sample(tmp_path):
    """`train` hands `fit` the dataset as a generator: each raw image is turned into its training
    tensors as it is read and then let go, so a large dataset needs half the memory."""
    import gc
    import weakref

    rng = np.random.default_rng(5)
    alive, served = [], []

    def renders(count):
        for i in range(count):
            rgb, instance = textured_image(rng, (64, 96), [((30, 30 + 8 * i), 13)])
            sample = st.Sample(rgb=rgb, instance=instance, name=f"disc {i}")
            alive.append(weakref.ref(sample))
            served.append(i)
            yield sample

    def raw_samples_alive(*_):
        gc.collect()
        counts.append(sum(ref() is not None for ref in alive))

    counts = []
    segmenter = StoneSegmenter(build_network(TINY.widths), config=TINY)
    config = st.TrainingConfig(steps=50, batch_size=2, crop_px=(64, 96), threads=1)
    st.fit(segmenter, renders(4), tmp_path / "gen.pt", config=config, progress=raw_samples_alive)
    assert served == [0, 1, 2, 3] and counts == [0]  # read once, none held while training
    assert StoneSegmenter.load(tmp_path / "gen.pt").metadata["trainings"][-1]["samples"] == 4
    background = (st.Sample(rgb=np.zeros((64, 96, 3), np.uint8), instance=np.full((64, 96), -1)) for _ in range(2))
    with pytest.raises(InputError, match="at least one stone"):
        st.fit(segmenter, background, tmp_path / "none.pt", config=config)
    with pytest.raises(InputError, match="at least one sample"):
        st.fit(segmenter, iter(()), tmp_path / "none.pt", config=config)
    assert not (tmp_path / "none.pt").exists()


def test_small_stones_weigh_more_in_the_loss_by_the_square_root_of_their_area():
    rng = np.random.default_rng(2)
    # Both stones on the middle column, so that the crop's random left-right flip maps each onto itself.
    rgb, instance = textured_image(rng, (96, 128), [((30, 64), 20), ((75, 64), 5)])
    areas = np.bincount(instance[instance >= 0])
    config = st.TrainingConfig(crop_px=(96, 128), scale_range=(1.0, 1.0), rotation_deg=0.0, colour_jitter=0.0,
                               noise_std=0.0, stone_centred=0.0, small_stone_area_px=400.0)
    image = st._prepared(st.Sample(rgb=rgb, instance=instance), 128, config.small_stone_area_px)
    _, foreground, _, weight = st.augment_batch([image], config, torch.Generator().manual_seed(0))
    weight = weight[0, 0].numpy()
    # The crop is the whole image, unzoomed: each stone's core keeps its weight, the ground weighs 1.
    for k in (0, 1):
        core = ndimage.binary_erosion(instance == k, iterations=2)
        expected = np.clip(np.sqrt(400.0 / areas[k]), 1.0, st.MAX_SMALL_STONE_WEIGHT)
        assert np.median(weight[core]) == pytest.approx(expected, rel=0.02)
    assert np.median(weight[ndimage.binary_erosion(instance < 0, iterations=2)]) == pytest.approx(1.0)
    assert areas[1] < 400 < areas[0]  # the big stone is at weight 1, the small one above it
