"""The viewer in headless Chromium: the page loads offline, the wall, a stone, the candidates and the
terrain render, and the page follows the twin.

Needs Debian's ``chromium`` and ``chromium-driver`` and the ``selenium`` package; skips with the
reason otherwise. Screenshots go to ``$DRYSTONE_VIEWER_SCREENSHOTS`` when set (else the test's
temporary folder).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from pathlib import Path

import imageio.v3 as imageio
import numpy as np
import pytest

pytest.importorskip("viser", reason="the viewer needs the optional extra: pip install 'drystone[viewer]'")
webdriver = pytest.importorskip("selenium.webdriver", reason="browser tests need selenium (pip install selenium)")

from drystone.twin.records import EventRecord, PlacementRecord
from drystone.viewer.server import serve
from drystone.viewer.state import ViewerConfig

from .conftest import course_pose
from .test_terrain import write_terrain

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(
    not (CHROMIUM and CHROMEDRIVER),
    reason="headless browser tests need Debian's chromium and chromium-driver (apt-get install -y chromium chromium-driver)",
)
RENDER_HW = (360, 640)


@pytest.fixture(scope="module")
def browser():
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                     "--enable-unsafe-swiftshader", "--window-size=1280,800"):
        options.add_argument(argument)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)  # the Debian driver: no download
    yield driver
    driver.quit()


@pytest.fixture
def screenshots(tmp_path):
    folder = Path(os.environ.get("DRYSTONE_VIEWER_SCREENSHOTS") or tmp_path)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _render(session) -> np.ndarray:
    """(H, W, 3) int RGB of the page's 3D view (lossless), the transparent background made white."""
    time.sleep(0.3)  # let the page apply the last messages
    rgba = session.client.get_render(*RENDER_HW, transport_format="png", timeout=30).astype(float)
    alpha = rgba[..., 3:] / 255.0
    return np.rint(rgba[..., :3] * alpha + 255.0 * (1.0 - alpha)).astype(int)


def _changed(a: np.ndarray, b: np.ndarray) -> int:
    """Pixels whose colour differs by more than 30 (of 255) in some channel."""
    return int((np.abs(a - b).max(axis=2) > 30).sum())


def _toggle(session, prefix: str, visible: bool) -> None:
    session._set_visible(prefix, visible)
    session.client.flush()


@contextlib.contextmanager
def _viewer(browser, db, *, second_pass=True, **options):
    """A server on ``db`` and the browser on its page (server, session); the page is left before the
    server stops, so the websocket closes at once."""
    with serve(db, port=0, **options) as server:
        browser.get("about:blank")
        browser.get_log("browser")
        browser.get(server.url)
        try:
            yield server, server.wait_for_page(timeout_s=60, second_pass=second_pass)
        finally:
            browser.get("about:blank")


def _requests(browser) -> set[str]:
    """Every URL the page loaded: its own address and each resource and fetch (resource timing)."""
    return set(browser.execute_script(
        "return [location.href].concat(performance.getEntriesByType('resource').map(e => e.name));"))


def _plan(writer, stone_id: str, T_planned: np.ndarray) -> None:
    """What the loop writes when it plans one more stone."""
    (build,) = writer.builds()
    step = len(writer.placements(build["id"]))
    writer.commit_step(build["id"], placements=[PlacementRecord(step=step, iteration=1, stone_id=stone_id, status="planned",
                                                                T_planned=T_planned)],
                       events=[EventRecord(step=step, kind="placement", stone_id=stone_id)])


def test_wall_stone_candidates_and_terrain_render_offline(browser, twin_path, writer, tmp_path, screenshots):
    terrain = write_terrain(tmp_path / "run", offsets=(0.0, -0.5, -0.3))
    with _viewer(browser, twin_path, terrain=terrain, config=ViewerConfig(poll_s=60.0)) as (server, session):
        names = set(session.nodes)
        for expected in ("/wall/volume", "/wall/ground", "/wall/rim/path", "/wall/rim/seeds", "/wall/rim/keys",
                         "/wall/rim/search_area", "/wall/stones/refined-0", "/wall/stones/placed-0", "/wall/stones/planned-0",
                         "/wall/stones/removed-0", "/candidates/chosen", "/candidates/conflict", "/candidates/physics",
                         "/candidates/approach"):
            assert expected in names, f"{expected} missing from {sorted(names)}"
        assert "/candidates/classifier" not in names  # filtered out by default

        # Nothing came from outside the machine: the page, its scripts, the websocket are local.
        port = server.port
        local = (f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", "data:", "blob:")
        loaded = _requests(browser)
        outside = sorted(u for u in loaded if not u.startswith(local))
        assert not outside, f"the page fetched from outside: {outside[:5]}"
        assert f"http://127.0.0.1:{port}/" in loaded
        errors = [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]
        assert not errors, f"console errors: {errors[:3]}"

        # The GUI shows the wall's counts and the candidates' table.
        body = browser.find_element("tag name", "body").text
        assert "Candidates" in body and "Inventory" in body
        assert "2 refined, 1 placed, 1 removed, 1 planned" in body
        browser.save_screenshot(str(screenshots / "wall.png"))

        # Each part draws pixels: hiding it changes the picture, showing it again restores it.
        everything = _render(session)
        for prefix in ("/wall/stones", "/candidates/chosen", "/wall/volume"):
            _toggle(session, prefix, False)
            without = _render(session)
            _toggle(session, prefix, True)
            assert _changed(everything, without) > 300, f"{prefix} drew (almost) nothing"
        chosen = (everything[..., 1] > 150) & (everything[..., 0] < 110) & (everything[..., 2] < 130)
        assert chosen.sum() > 100  # the chosen candidates' green

        # One stone at a time: its meta-faces and edge frames replace the wall.
        session.select_stone("s1")
        session.view.value = "stone"  # what the "Show" dropdown does
        assert {f"/inspect/meta_faces/{k}" for k in range(6)} <= set(session.nodes)
        assert "/inspect/edge_frames" in session.nodes
        stone = _render(session)
        assert _changed(everything, stone) > 1000
        assert "Zingg class" in browser.find_element("tag name", "body").text
        imageio.imwrite(screenshots / "stone.png", stone.astype(np.uint8))
        session.view.value = "wall"

        # Removed stones are hidden until asked for.
        assert session.nodes["/wall/stones/removed-0"].visible is False
        session.show_removed.value = True
        assert session.nodes["/wall/stones/removed-0"].visible is True
        session.show_removed.value = False

        # Rejected candidates are filterable by reason: ticking "classifier" draws them.
        session.reasons["classifier"].value = True
        assert "/candidates/classifier" in session.nodes
        assert not [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]

        # The page follows the loop: it plans a sixth stone, well clear of the others.
        session.reasons["classifier"].value = False  # back to the picture of `everything`
        T = course_pose(0)
        T[:3, 3] = [1.5, -0.9, 0.06]
        kept = session.nodes["/wall/stones/refined-0"]
        _plan(writer, "c5", T)
        assert server.refresh() is True  # what the server's poll does every poll_s
        assert session.nodes["/wall/stones/refined-0"] is kept  # only what changed is sent again
        assert "2 planned" in session.wall_text.content
        assert int(session.step.value) == 6  # the timeline grew and the page follows it
        assert _changed(everything, _render(session)) > 100
        # Stepping back in history hides it again.
        session.step.value = 5
        assert session.live.value is False and "1 planned" in session.wall_text.content

        # Terrain: the height maps and their differences, coloured on the ground.
        session.view.value = "terrain"
        assert "/terrain/surface" in session.nodes
        surveyed = _render(session)
        session.terrain_layer.value = "current - designed"
        assert "RMSE 0.200 m" in session.terrain_text.content
        difference = _render(session)
        assert _changed(surveyed, difference) > 500  # another colouring of the same ground
        imageio.imwrite(screenshots / "terrain.png", difference.astype(np.uint8))
        assert not [e for e in browser.get_log("browser") if e["level"] == "SEVERE"]


def test_previews_are_drawn_before_the_full_meshes_are_sent(browser, twin_path, monkeypatch):
    """The first pass reaches the page alone: the server sends no full mesh before the page has
    said (by answering a render request) that it has drawn the previews."""
    from drystone.viewer.server import _Session

    events: list[tuple[str, str]] = []
    draw_group, wait_until_drawn = _Session._draw_group, _Session._wait_until_drawn

    def recording_draw(self, name, group, *, second_pass):
        events.append(("full" if second_pass else "preview", name))
        return draw_group(self, name, group, second_pass=second_pass)

    def recording_wait(self, **options):
        drawn = wait_until_drawn(self, **options)
        events.append(("drawn" if drawn else "no answer", ""))
        return drawn

    monkeypatch.setattr(_Session, "_draw_group", recording_draw)
    monkeypatch.setattr(_Session, "_wait_until_drawn", recording_wait)
    with _viewer(browser, twin_path, config=ViewerConfig(poll_s=60.0)) as (_, session):
        kinds = [kind for kind, _ in events]
        assert "drawn" in kinds, f"the page never acknowledged the first pass: {events}"
        drawn = kinds.index("drawn")
        assert {name for kind, name in events[:drawn] if kind == "preview"} >= {"refined-0", "placed-0", "planned-0"}
        assert "full" not in kinds[:drawn]
        full = [name for kind, name in events[drawn:] if kind == "full"]
        assert set(full) == {name for kind, name in events[:drawn] if kind == "preview"}  # every group, once
        assert session.second_done.is_set() and all(second for _, second in session._drawn.values())
