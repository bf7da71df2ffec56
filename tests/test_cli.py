"""The drystone command: the main job, the inventory commands, and refusal of bad input."""

import json

import numpy as np
import pytest
import trimesh

from drystone.cli import main
from drystone.geometry.io import write_points
from drystone.twin.database import Inventory


def test_inventory_simulate_builds_an_inventory(tmp_path, capsys):
    db = tmp_path / "site.db"
    assert main(["inventory", "simulate", "--count", "2", "--seed", "3", "--workers", "1", "--db", str(db)]) == 0
    out = capsys.readouterr().out
    assert "2 stones added" in out and "median volume error" in out
    with Inventory(db) as inventory:
        assert inventory.count(status="in_inventory") == 2


def test_generate_scan_digitize_and_export(tmp_path, capsys):
    db = str(tmp_path / "site.db")
    assert main(["stones", "generate", "--count", "1", "--seed", "1", "--out", str(tmp_path / "stones")]) == 0
    manifest = json.loads((tmp_path / "stones" / "manifest.json").read_text())
    mesh = tmp_path / "stones" / manifest[0]["file"]
    assert main(["stones", "scan", str(mesh), "--out", str(tmp_path / "scans"), "--units", "m"]) == 0
    scan = tmp_path / "scans" / f"{mesh.stem}_scan.ply"
    assert scan.is_file() and scan.with_suffix(".json").is_file()
    assert main(["digitize", str(scan), "--db", db]) == 0
    capsys.readouterr()
    assert main(["inventory", "list", "--json", "--db", db]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [row["id"] for row in rows] == [scan.stem]
    assert main(["inventory", "show", scan.stem, "--db", db]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["id"] == scan.stem and shown["history"][-1]["status"] == "in_inventory"
    assert abs(shown["volume_m3"] - manifest[0]["volume_m3"]) < 0.05 * manifest[0]["volume_m3"]
    assert main(["inventory", "export", "--all", "--format", "glb", "--out", str(tmp_path / "export"), "--db", db]) == 0
    exported = trimesh.load(tmp_path / "export" / f"{scan.stem}.glb", force="mesh")
    assert exported.is_watertight


@pytest.mark.parametrize(
    "points, reason",
    [
        (np.zeros((0, 3)), "no finite points"),
        (np.full((2000, 3), np.nan), "no finite points"),
        (np.random.default_rng(0).normal(size=(150, 3)) * 0.3, "at least 500"),
    ],
)
def test_bad_scans_write_nothing(tmp_path, capsys, points, reason):
    db = tmp_path / "site.db"
    path = write_points(tmp_path / "bad.npy", points)
    assert main(["digitize", str(path), "--units", "m", "--db", str(db)]) == 1
    assert reason in capsys.readouterr().out
    with Inventory(db) as inventory:
        assert len(inventory) == 0


def test_mesh_in_millimetres_as_metres_writes_nothing(tmp_path, capsys):
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.box(extents=[600.0, 450.0, 300.0]).export(folder / "block.stl")
    db = tmp_path / "site.db"
    assert main(["inventory", "import", str(folder), "--units", "m", "--db", str(db)]) == 1
    assert "600 m across" in capsys.readouterr().out
    with Inventory(db) as inventory:
        assert len(inventory) == 0
    assert main(["inventory", "import", str(folder), "--units", "mm", "--db", str(db)]) == 0
    with Inventory(db) as inventory:
        assert inventory.list()[0]["volume_m3"] == pytest.approx(0.6 * 0.45 * 0.3)


def test_unknown_stone_is_a_clear_error(tmp_path, capsys):
    db = tmp_path / "site.db"
    Inventory(db).close()
    assert main(["inventory", "show", "nope", "--db", str(db)]) == 2
    assert "nope" in capsys.readouterr().err


def test_wall_build_and_seed_planning(tmp_path, capsys):
    from importlib.resources import files

    design = str(files("drystone.planning") / "walls" / "freestanding.toml")
    assert main(["wall", "build", design, "--out", str(tmp_path / "wall")]) == 0
    summary = json.loads((tmp_path / "wall" / "wall.json").read_text())
    assert summary["watertight"] and summary["volume_m3"] == pytest.approx(68.0, rel=1e-6)
    assert trimesh.load(tmp_path / "wall" / "bounding_volume.ply").is_watertight
    db = str(tmp_path / "site.db")
    assert main(["inventory", "simulate", "--count", "2", "--workers", "1", "--db", db]) == 0
    capsys.readouterr()
    assert main(["plan", "seeds", "--wall", design, "--db", db, "--out", str(tmp_path / "seeds")]) == 0
    assert "seeds from 2 stones" in capsys.readouterr().out
    seeds = np.load(tmp_path / "seeds" / "seeds.npz")
    assert len(seeds["T_world_stone"]) > 0 and set(seeds["stone_ids"]) == {"stone-0000", "stone-0001"}
    assert len(trimesh.load(tmp_path / "seeds" / "seeding.glb").geometry) > 3
    capsys.readouterr()
    out = tmp_path / "candidates"
    assert main(["plan", "register", "--wall", design, "--db", db, "--seeds", "60", "--top", "20", "--passes", "1",
                 "--workers", "1", "--out", str(out)]) == 0
    assert "candidates survived the physics check" in capsys.readouterr().out
    candidates = np.load(out / "candidates.npz")
    assert 0 < len(candidates["rmse_m"]) <= 20 and set(candidates["stone_ids"]) <= {"stone-0000", "stone-0001"}
    assert list((tmp_path / ".drystone-cache" / "convex").glob("stone-0000-*.npz"))
    capsys.readouterr()
    assert main(["plan", "--wall", design, "--inventory", db, "--seeds", "60", "--top", "20", "--passes", "1",
                 "--workers", "1", "--grasps", "--out", str(tmp_path / "plan")]) in (0, 1)
    record = json.loads((tmp_path / "plan" / "placements.json").read_text())
    assert set(record) >= {"placements", "timings_s", "counts", "rejections"} and record["counts"]["seeds"] > 0
    asked = record["counts"]["chosen"] + record["counts"]["no grasp"]  # placements the --grasps check was asked about
    assert record["counts"]["no grasp"] == record["rejections"]["no grasp"] and (record["timings_s"]["grasps"] > 0) == (asked > 0)
    for placement in record["placements"]:
        assert len(placement["quaternion_wxyz"]) == 4 and len(placement["T_world_stone"]) == 4
    assert trimesh.load(tmp_path / "plan" / "plan.glb").geometry


def test_plan_without_a_wall_is_a_clear_error(tmp_path, capsys):
    assert main(["plan", "--db", str(tmp_path / "none.db")]) == 2
    assert "--wall" in capsys.readouterr().err


def test_build_then_report_and_probe(tmp_path, capsys):
    db, out = str(tmp_path / "twin.db"), tmp_path / "report"
    args = ["build", "--wall", "demo", "--stones", "5", "--size-range", "0.3", "0.45", "--inventory-min", "4",
            "--inventory-max", "5", "--seeds", "300", "--top", "60", "--passes", "1", "--perfect-scan", "--stand-in-grasp",
            "--max-iterations", "1",
            "--workers", "1", "--db", db, "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "build 1 running" in printed and "planner iteration 0" in printed
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["build_id"] == 1 and report["metrics"]["stones_placed"] >= 1
    assert report["probing"]["rest_check"]["at_rest"] is True
    assert (out / "report.html").is_file() and (out / "wall.glb").is_file()
    assert main(["probe", "--db", db, "--directions", "4"]) == 0
    assert "probed" in capsys.readouterr().out
    with Inventory(db) as inventory:
        assert [e.kind for e in inventory.events(1)].count("probe") >= 2  # one from the report, one from probe


def test_perceive_a_scattered_site_with_the_truth_masks(tmp_path, capsys):
    out = tmp_path / "perceived"
    assert main(["perceive", "--site", "scatter", "--stones", "6", "--views", "2", "--oracle", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "instances for 6 stones" in printed
    figures = json.loads((out / "metrics.json").read_text())
    assert figures["stones"] == 6 and figures["frames"] == 2
    # scattered stones seen with perfect masks: most are found, and found instances are mostly right
    assert figures["metrics"]["recall"] >= 0.5 and figures["metrics"]["precision"] >= 0.5
    assert (out / "instances.ply").read_bytes().startswith(b"ply") and (out / "frames.png").is_file()
    assert main(["perceive", "--site", str(tmp_path / "nowhere"), "--out", str(out)]) == 2


def test_segment_dataset_then_evaluate_the_shipped_model(tmp_path, capsys):
    data = tmp_path / "renders"
    assert main(["segment", "dataset", str(data), "--count", "2", "--seed", "5", "--size", "160x120",
                 "--views-per-pile", "2", "--hfov", "65,75"]) == 0
    assert len(list(data.glob("*.npz"))) == 2 and (data / "dataset.json").is_file()
    assert json.loads((data / "dataset.json").read_text())["hfov_deg_range"] == [65.0, 75.0]
    assert main(["segment", "dataset", str(tmp_path / "bad"), "--count", "1", "--hfov", "75"]) == 2
    capsys.readouterr()
    assert main(["segment", "evaluate", str(data), "--json", str(tmp_path / "eval.json")]) == 0
    figures = json.loads((tmp_path / "eval.json").read_text())
    assert 0.0 <= figures["precision"] <= 1.0 and 0.0 <= figures["recall"] <= 1.0
