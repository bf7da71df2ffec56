"""The viewer server without a browser: where it listens, what it reads, that it follows the twin."""

from __future__ import annotations

import hashlib
import time
import urllib.request

import numpy as np
import pytest

pytest.importorskip("viser", reason="the viewer needs the optional extra: pip install 'drystone[viewer]'")

from drystone.errors import InputError, StorageError
from drystone.twin.database import Inventory
from drystone.twin.records import EventRecord, PlacementRecord
from drystone.viewer.server import serve
from drystone.viewer.state import ViewerConfig

from .conftest import CANDIDATES, COURSE, course_pose
from .test_terrain import write_terrain

FAST = ViewerConfig(poll_s=0.1)


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_serves_the_page_on_loopback_from_the_wheel(twin_path):
    before = _digest(twin_path)
    with serve(twin_path, port=0, config=FAST) as server:
        assert server.url.startswith("http://127.0.0.1:") and server.port > 0
        with urllib.request.urlopen(server.url, timeout=10) as response:
            page = response.read()
        assert response.status == 200 and b"<html" in page[:200].lower()
        (label,) = server.data.builds
        build = server.data.builds[label]
        assert label.endswith(": short") and len(build.placements) == len(COURSE)
        assert build.wall is not None and build.ground is not None and len(build.iterations) == 1
        # the low-resolution mesh of every stone a placement or a candidate names is read once, up front
        assert set(server.data.low) == {s for s, _, _ in COURSE} | set(CANDIDATES)
        twin = server._twin
        with pytest.raises(StorageError, match="readonly"):
            twin.set_status("s4", "placed")
    assert server.closed and twin.closed
    server.close()  # twice is fine
    assert _digest(twin_path) == before  # the viewer wrote nothing


def test_follows_the_loop_when_it_writes(twin_path, writer):
    with serve(twin_path, port=0, config=ViewerConfig(poll_s=60.0)) as server:
        assert server.refresh() is False
        (build,) = writer.builds()
        writer.commit_step(build["id"], placements=[PlacementRecord(step=5, iteration=1, stone_id="c0", status="planned",
                                                                    T_planned=course_pose(5))],
                           events=[EventRecord(step=5, kind="placement", stone_id="c0")])
        assert server.refresh() is True
        (shown,) = server.data.builds.values()
        assert shown.placements[-1].stone_id == "c0"
        assert server.refresh() is False


def test_polls_the_twin(twin_path, writer):
    with serve(twin_path, port=0, config=ViewerConfig(poll_s=0.1)) as server:
        (build,) = writer.builds()
        writer.commit_step(build["id"], statuses=[("s4", "placed", "")])
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and next(s for s in server.data.summaries if s["id"] == "s4")["status"] != "placed":
            time.sleep(0.05)
        assert next(s for s in server.data.summaries if s["id"] == "s4")["status"] == "placed"


def test_an_inventory_without_builds(tmp_path, make_stone):
    path = tmp_path / "site.db"
    with Inventory(path) as inventory:
        inventory.add(make_stone("only"))
    with serve(path, port=0, config=FAST) as server:
        assert [s["id"] for s in server.data.summaries] == ["only"]
        assert server.data.builds == {}


def test_terrain_alone_and_bad_arguments(tmp_path, monkeypatch):
    folder = write_terrain(tmp_path / "run")
    monkeypatch.setenv("DRYSTONE_DB", str(tmp_path / "absent.db"))
    with serve(None, port=0, terrain=folder, config=FAST) as server:
        assert set(server.terrain) == {"surveyed", "designed", "current", "current - designed", "designed - surveyed",
                                       "current - surveyed"}
        np.testing.assert_allclose(server.terrain["current - designed"].heights_m, 0.1, atol=1e-9)
    assert not (tmp_path / "absent.db").exists()  # the viewer never creates a database
    with pytest.raises(StorageError, match="does not exist"):
        serve(tmp_path / "absent.db", port=0)
    with pytest.raises(InputError, match="terrain must be a folder"):
        serve(None, terrain=tmp_path / "nowhere")
    with pytest.raises(InputError, match="port must be"):
        serve(None, port=70000)
    with pytest.raises(InputError, match="db must be"):
        serve(42, port=0)
