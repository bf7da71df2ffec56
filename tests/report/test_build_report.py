"""The run report: report.json holds every figure, report.html is self-contained, wall.glb is the as-built wall."""

from __future__ import annotations

import base64
import dataclasses
import json
import re
import shutil
import subprocess
from importlib import resources

import numpy as np
import pytest
import trimesh

from drystone.construction.metrics import wall_metrics
from drystone.errors import InputError
from drystone.geometry.transforms import make_transform, rotation_about_axis
from drystone.planning.wall import WallDesign, wall_design_toml, wall_from_design
from drystone.report.build_report import (
    PAPER_FIGURES,
    paper_figures_for,
    write_build_report,
    write_build_report_from_database,
)
from drystone.twin.database import Inventory
from drystone.twin.records import EventRecord, PlacementRecord

DENSITY = 2650.0


DESIGN = WallDesign(name="freestanding_box", path_xy_m=((0.0, 0.0), (2.0, 0.0)), height_m=1.0, mean_thickness_m=1.0,
                    rake_deg=(0.0, 0.0), segment_length_m=0.5, layer_height_m=0.5)


def pose(x: float, y: float, z: float, yaw_rad: float = 0.0) -> np.ndarray:
    return make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), yaw_rad), np.array([x, y, z]))


@pytest.fixture(scope="module")
def run(tmp_path_factory, make_stone):
    """A three-placement build of a 2 x 1 x 1 m box design, one stone removed, and its report."""
    wall = wall_from_design(DESIGN)
    stones = {"a": make_stone("a", extents_m=(1.0, 0.9, 0.5), n_edges=0), "b": make_stone("b", extents_m=(0.9, 0.8, 0.5), n_edges=0), "c": make_stone("c", extents_m=(0.5, 0.4, 0.3), n_edges=0)}
    records = [
        PlacementRecord(step=0, iteration=0, stone_id="a", status="refined", T_planned=pose(0.5, 0.0, 0.25),
                        T_settled=pose(0.52, 0.0, 0.25), T_refined=pose(0.51, 0.0, 0.25, 0.05)),
        PlacementRecord(step=1, iteration=1, stone_id="c", status="removed", T_planned=pose(1.5, 0.0, 0.65),
                        T_settled=pose(1.6, 0.0, 0.15)),
        PlacementRecord(step=2, iteration=1, stone_id="b", status="refined", T_planned=pose(1.5, 0.0, 0.25),
                        T_settled=pose(1.45, 0.05, 0.25, 0.1), T_refined=pose(1.46, 0.04, 0.25, 0.1)),
    ]
    events = [EventRecord(step=0, kind="inventory", detail={"scanned": 3}),
              EventRecord(step=0, kind="iteration", detail={"compute_s": 30.0}),
              EventRecord(step=0, kind="placement", stone_id="a", detail={"reoriented": False}),
              EventRecord(step=1, kind="iteration", detail={"compute_s": 50.0}),
              EventRecord(step=1, kind="placement", stone_id="c", detail={"reoriented": True}),
              EventRecord(step=2, kind="fell", stone_id="c"),
              EventRecord(step=2, kind="placement", stone_id="b", detail={"reoriented": False}),
              EventRecord(step=3, kind="finished")]
    metrics = wall_metrics(wall, stones, records, events)
    probing = {"probed": 2, "slipped": 0, "threshold_N": 2000.0}
    checks = {"sliding_safety_factor": 2.1, "overturning_safety_factor": 3.4}
    out = tmp_path_factory.mktemp("report")
    paths = write_build_report(out, metrics=metrics, records=records, events=events, wall=wall, stones=stones,
                               timings={"plan_s": [30.0, 50.0]}, probing=probing, checks=checks)
    return {"wall": wall, "stones": stones, "records": records, "events": events, "metrics": metrics, "paths": paths,
            "probing": probing, "checks": checks, "out": out}


def test_the_report_writes_its_three_files(run):
    paths = run["paths"]
    assert set(paths) == {"json", "html", "glb"}
    assert sorted(p.name for p in run["out"].iterdir()) == ["report.html", "report.json", "wall.glb"]


def test_json_holds_every_figure(run):
    document = json.loads(run["paths"]["json"].read_text())
    metrics = run["metrics"].to_dict()
    assert document["metrics"] == json.loads(json.dumps(metrics))
    for key in ("stones_placed", "height_reached_m", "void_ratio", "void_ratio_below_height", "removal_events",
                "compute_s_per_iteration", "compute_s_per_placed_stone", "errors", "history"):
        assert key in document["metrics"], key
    assert document["metrics"]["stones_placed"] == 2 and document["metrics"]["removal_events"] == 1
    assert document["probing"] == run["probing"] and document["checks"] == run["checks"]
    assert document["timings"] == {"plan_s": [30.0, 50.0]}
    # Machine time: 2 direct (11.8) + 1 reoriented (21.8) placements, 3 scans (4.7), one removal (15 min).
    assert document["machine_time"]["total_s"] == pytest.approx((2 * 11.8 + 21.8 + 3 * 4.7 + 15.0) * 60)
    carbon = document["carbon"]
    assert carbon["stone_mass_kg"] == pytest.approx((0.45 + 0.36) * DENSITY)
    assert carbon["reduction"] == pytest.approx(1 - carbon["stone_wall_kgco2e"] / carbon["concrete_wall_kgco2e"])
    comparison = document["comparison"]
    assert comparison["paper_wall"] == "freestanding"
    assert comparison["paper"] == PAPER_FIGURES["freestanding"]
    assert set(PAPER_FIGURES["freestanding"]) <= set(comparison["ours"])
    assert comparison["ours"]["error_pair"] == "planned_vs_refined"
    assert comparison["ours"]["position_median_m"] == pytest.approx(metrics["errors"]["planned_vs_refined"]["position_median_m"])


def test_html_uses_only_embedded_resources(run):
    page = run["paths"]["html"].read_text()
    assert not re.search(r"https?:", page, flags=re.IGNORECASE)
    assert "//cdn" not in page.lower()
    sources = re.findall(r"""\b(?:src|href)\s*=\s*['"]([^'"]*)""", page)
    assert sources and all(s.startswith("data:") for s in sources), sources
    assert page.count("<img") == 2 and "drystoneViewer" in page
    # Our figures and the paper's stand side by side.
    assert "42.2" in page and "0.108" in page and "17.4" in page


def test_glb_is_the_as_built_wall(run):
    scene = trimesh.load(run["paths"]["glb"])
    assert sorted(scene.graph.nodes_geometry) == ["a", "b"]
    for record in run["records"]:
        if record.status == "removed":
            continue
        T, _ = scene.graph[record.stone_id]
        np.testing.assert_allclose(T, record.T_refined, atol=1e-6)


def _viewer_triangles(page: str) -> dict:
    """Run the page's own viewer code (node) on the page's embedded GLB: triangle count and bounds."""
    viewer = resources.files("drystone.report").joinpath("assets", "glb_viewer.js").read_text()
    glb = re.search(r"<script id='wallGlb'[^>]*>([^<]*)</script>", page).group(1).strip()
    script = viewer + (
        f"\nvar v = globalThis.drystoneViewer, g = v.parseGlb(v.decodeBase64('{glb}'));"
        "\nvar t = v.collectTriangles(g.json, g.bin, {}, [0, 0, 0]), p = t.positions, lo = [1e9, 1e9, 1e9], hi = [-1e9, -1e9, -1e9];"
        "\nfor (var i = 0; i < p.length; i++) { lo[i % 3] = Math.min(lo[i % 3], p[i]); hi[i % 3] = Math.max(hi[i % 3], p[i]); }"
        "\nconsole.log(JSON.stringify({triangles: p.length / 9, low: lo, high: hi}));"
    )
    result = subprocess.run(["node", "-e", script], capture_output=True, text=True, timeout=30, check=False)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


@pytest.mark.skipif(shutil.which("node") is None, reason="node.js is not installed: cannot run the viewer's JavaScript")
def test_the_embedded_viewer_reads_the_wall_at_its_poses(run):
    page = run["paths"]["html"].read_text()
    embedded = re.search(r"<script id='wallGlb'[^>]*>([^<]*)</script>", page).group(1).strip()
    assert base64.b64decode(embedded) == run["paths"]["glb"].read_bytes()
    seen = _viewer_triangles(page)
    world = np.concatenate([
        run["stones"][r.stone_id].low_vertices @ r.T_refined[:3, :3].T + r.T_refined[:3, 3]
        for r in run["records"] if r.status == "refined"
    ])
    assert seen["triangles"] == 2 * 12
    np.testing.assert_allclose(seen["low"], world.min(axis=0), atol=1e-5)
    np.testing.assert_allclose(seen["high"], world.max(axis=0), atol=1e-5)


def test_paper_figures_follow_the_wall_name():
    assert paper_figures_for("retaining_curved")[0] == "retaining"
    assert paper_figures_for("freestanding")[1]["void_ratio"] == 0.422
    assert paper_figures_for("my wall")[0] == "freestanding"
    assert paper_figures_for("x", {"void_ratio": 0.3}) == ("given", {"void_ratio": 0.3})


def test_bad_report_input_is_refused(run, tmp_path):
    common = {"records": run["records"], "events": run["events"], "wall": run["wall"], "stones": run["stones"]}
    with pytest.raises(InputError, match="metrics must be a WallMetrics"):
        write_build_report(tmp_path, metrics={}, **common)
    with pytest.raises(InputError, match="probing must be a JSON-ready dict"):
        write_build_report(tmp_path, metrics=run["metrics"], probing=[1, 2], **common)
    with pytest.raises(InputError, match="JSON cannot store"):
        write_build_report(tmp_path, metrics=run["metrics"], checks={"when": object()}, **common)
    assert list(tmp_path.iterdir()) == []  # refused before any file was written


def test_a_build_stored_in_the_twin_is_reported(run, tmp_path):
    inventory = Inventory(tmp_path / "twin.db")
    try:
        for stone in run["stones"].values():
            inventory.add(stone)
        ground = np.array([[-5.0, -5.0, 0.0], [5.0, -5.0, 0.0], [5.0, 5.0, 0.0], [-5.0, 5.0, 0.0]])
        build_id = inventory.start_build(name=DESIGN.name, wall_design_toml=wall_design_toml(DESIGN), config={},
                                         ground_vertices=ground, ground_faces=np.array([[0, 1, 2], [0, 2, 3]]))
        stored = [dataclasses.replace(r, fitness=0.5) for r in run["records"]]  # the twin needs a finite fitness
        inventory.commit_step(build_id, placements=stored, events=run["events"])
    finally:
        inventory.close()
    paths = write_build_report_from_database(tmp_path / "twin.db", tmp_path / "out")
    document = json.loads(paths["json"].read_text())
    assert document["run"]["build_id"] == build_id and document["run"]["status"] == "running"
    expected = json.loads(run["paths"]["json"].read_text())
    assert document["metrics"] == expected["metrics"]  # the same figures as from the records in memory
    assert document["machine_time"] == expected["machine_time"] and document["carbon"] == expected["carbon"]
    with pytest.raises(InputError, match="no build with id 99"):
        write_build_report_from_database(tmp_path / "twin.db", tmp_path / "out", build_id=99)
