"""The web viewer: a local viser server over a read-only digital twin (paper, Fig. 8J).

``serve(db)`` starts a viser server on loopback and returns a `ViewerServer` (a resource:
``close()`` or ``with``). Its page shows, per browser tab (each has its own controls):

- the wall of a build: the designed bounding volume (transparent), the ground, the stones
  coloured by placement status or by placement error (Eq. 12), the rim path with its seed and key
  points, and the search band above the seed stretches (Eq. 3, 6);
- the candidates of a planner iteration: the chosen subset opaque, the rejected ones translucent
  and filterable by the reason and stage that rejected them, with their approach directions and a
  table of fitness and classifier probability;
- the inventory: stones filtered by status, one at a time in 3D with its meta-faces and edge
  frames, and its properties;
- the history: a step slider over the build's timeline;
- terrain: the height maps of a landscaping run and their difference maps.

Every wall is sent in two passes: first coarse previews (about 60-80 faces per stone, one mesh per
few dozen stones of one colour), then, in the background, the full meshes replace them
(`ViewerConfig.second_pass`), so a wall of a thousand stones is on screen in a few seconds. The viewer polls the twin every `ViewerConfig.poll_s` and redraws what changed; it
never writes (SQLite files are opened read-only). The browser page and its JavaScript come from
the viser wheel: nothing is fetched from the network.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drystone.errors import InputError
from drystone.viewer.meshes import Mesh, MeshReader, RecordMeshes, preview_mesh
from drystone.viewer.state import (
    REJECTION_COLOURS,
    REJECTION_STAGE,
    REJECTIONS,
    CandidateView,
    ViewerConfig,
    approach_segments,
    build_label,
    builds_of,
    ground_of,
    has_construction_records,
    merge_meshes,
    open_twin,
    rim_segments,
    search_band,
    stone_groups,
    timeline_steps,
    twin_fingerprint,
    wall_state,
    wall_target_of,
)

_RECORDS_KEPT = 32  # whole stone records kept for the stone view

VIEWS = ("wall", "stone", "terrain")
"""What the page shows: the wall with its candidates, one inventory stone, the terrain."""

_META_FACE_PALETTE = np.array(
    [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75], [227, 119, 194],
     [127, 127, 127], [188, 189, 34], [23, 190, 207], [174, 199, 232], [255, 187, 120], [152, 223, 138], [255, 152, 150]],
    dtype=np.uint8,
)


def _viser():
    try:
        import viser
    except ImportError as exc:  # the optional extra
        raise ImportError(f"the viewer needs viser ({exc}); pip install 'drystone[viewer]'") from exc
    return viser


# --- what the server knows of the twin ---------------------------------------------------------------


@dataclass
class _Build:
    record: dict
    placements: list
    events: list
    iterations: list[CandidateView]
    wall: Any = None
    ground: tuple[np.ndarray, np.ndarray] | None = None
    rims: dict[int, dict] = field(default_factory=dict)


@dataclass
class _TwinData:
    """A snapshot of the twin as the viewer draws it (replaced whole when the twin changes)."""

    summaries: list[dict]
    builds: dict[str, _Build]
    """By `build_label`, oldest first."""
    fingerprint: tuple
    low: dict[str, Mesh]
    """Low-resolution meshes of the stones the builds name, by id (shared across snapshots: a
    stone's record never changes)."""
    preview: dict[str, Mesh]
    """Their `preview_mesh` decimations (the first pass), by id."""


def _load_twin(twin: Any, low: dict[str, Mesh], preview: dict[str, Mesh], meshes: Any, *, fingerprint: tuple,
               walls: dict[str, Any], config: ViewerConfig) -> _TwinData:
    summaries = twin.list()
    builds: dict[str, _Build] = {}
    for record in builds_of(twin):
        build_id = record["id"]
        recorded = twin.iterations(build_id)
        iterations = [CandidateView.from_iteration(it) for it in recorded]
        rims = {int(it["iteration"]): it.get("rim") for it in recorded}
        if build_id not in walls:
            walls[build_id] = wall_target_of(record)
        builds[build_label(record)] = _Build(record=record, placements=list(twin.placements(build_id)), events=list(twin.events(build_id)),
                                  iterations=iterations, wall=walls[build_id], ground=ground_of(record), rims=rims)
    wanted = {p.stone_id for b in builds.values() for p in b.placements}
    wanted |= {sid for b in builds.values() for it in b.iterations for sid in it.stone_ids}
    known = {s["id"] for s in summaries}
    missing = sorted((wanted & known) - set(low))
    if missing:
        read = meshes.meshes(missing, full=False)
        low.update(read)
        preview.update({k: preview_mesh(mesh, faces=config.preview_faces) for k, mesh in read.items()})
    return _TwinData(summaries=summaries, builds=builds, fingerprint=fingerprint, low=low, preview=preview)


# --- the server --------------------------------------------------------------------------------------


class ViewerServer:
    """A running viewer (from `serve`). ``url`` is the page; ``close()`` stops it."""

    def __init__(self, twin: Any | None, meshes: Any | None, *, host: str, port: int, terrain: str | os.PathLike[str] | None,
                 config: ViewerConfig, owns_twin: bool, terrain_units: str = "m") -> None:
        viser = _viser()
        self.config = config
        self._twin = twin
        self._owns_twin = owns_twin
        self._lock = threading.RLock()
        self._meshes = meshes
        self._low: dict[str, Mesh] = {}
        self._preview: dict[str, Mesh] = {}
        self._records: dict[str, Any] = {}
        self._walls: dict[str, Any] = {}
        self._terrain_folder = None if terrain is None else Path(terrain)
        self._terrain_units = terrain_units
        self._terrain: dict[str, Any] = {}
        self._terrain_stamp: tuple = ()
        self._data = _TwinData(summaries=[], builds={}, fingerprint=(), low=self._low, preview=self._preview)
        self._sessions: dict[int, _Session] = {}
        self._opened = 0
        self.poll_error = ""
        """Why the last look at the twin failed ("" when it did not); shown on every page."""
        self.load_s: dict[str, float] = {}
        """Seconds the server spent reading: ``{"twin": ..., "terrain": ...}`` (last reload)."""
        self._load()
        self._server = viser.ViserServer(host=host, port=port, label="drystone", verbose=False)
        self._server.gui.configure_theme(control_width="large", show_logo=False)
        self._set_initial_camera()
        self._server.on_client_connect(self._connect)
        self._server.on_client_disconnect(self._disconnect)
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, name="drystone-viewer-poll", daemon=True)
        self._poller.start()

    # --- resource ---------------------------------------------------------------------------
    @property
    def host(self) -> str:
        return self._server.get_host()

    @property
    def port(self) -> int:
        return self._server.get_port()

    @property
    def url(self) -> str:
        """The page, e.g. ``http://127.0.0.1:8080``."""
        return f"http://{self.host}:{self.port}"

    @property
    def closed(self) -> bool:
        return self._stop.is_set()

    def close(self) -> None:
        """Stop the server and the polling; close the twin if `serve` opened it. Safe to call twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._poller.join(timeout=5)
        self._server.stop()
        if self._meshes is not None:
            self._meshes.close()
        if self._owns_twin and self._twin is not None:
            self._twin.close()

    def __enter__(self) -> ViewerServer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ViewerServer({self.url!r}{', closed' if self.closed else ''})"

    def _set_initial_camera(self) -> None:
        """Frame the last build's wall (or the terrain) for pages that connect."""
        bounds = None
        builds = list(self._data.builds.values())
        if builds and builds[-1].wall is not None:
            v = builds[-1].wall.volume_vertices
            bounds = v.min(axis=0), v.max(axis=0)
        elif self._terrain:
            first = next(iter(self._terrain.values()))
            xmin, ymin, xmax, ymax = first.bounds_m
            z = first.heights_m[first.valid]
            bounds = np.array([xmin, ymin, z.min()]), np.array([xmax, ymax, z.max()])
        if bounds is None:
            return
        position, look_at = _camera_for(*bounds)
        self._server.initial_camera.position = position
        self._server.initial_camera.look_at = look_at
        self._server.initial_camera.up = (0.0, 0.0, 1.0)

    # --- reading -----------------------------------------------------------------------------
    def _load(self) -> None:
        start = time.perf_counter()
        if self._twin is not None:
            fingerprint = twin_fingerprint(self._twin)
            data = _load_twin(self._twin, self._low, self._preview, self._meshes, fingerprint=fingerprint, walls=self._walls,
                              config=self.config)
            with self._lock:
                self._data = data
        self.load_s["twin"] = time.perf_counter() - start
        start = time.perf_counter()
        self._load_terrain()
        self.load_s["terrain"] = time.perf_counter() - start

    def _load_terrain(self) -> bool:
        if self._terrain_folder is None:
            return False
        from drystone.viewer.terrain import difference_maps, load_terrain

        stamp = tuple(sorted((p.name, p.stat().st_mtime_ns) for p in self._terrain_folder.iterdir() if p.is_file()))
        if stamp == self._terrain_stamp:
            return False
        maps = load_terrain(self._terrain_folder, units=self._terrain_units)
        maps.update(difference_maps(maps))
        with self._lock:
            self._terrain, self._terrain_stamp = maps, stamp
        return True

    def refresh(self) -> bool:
        """Read the twin (and the terrain folder) again if they changed; redraw every page.
        Returns whether anything changed. The server also does this every `ViewerConfig.poll_s`."""
        changed = False
        if self._twin is not None:
            fingerprint = twin_fingerprint(self._twin)
            if fingerprint != self._data.fingerprint:
                data = _load_twin(self._twin, self._low, self._preview, self._meshes, fingerprint=fingerprint,
                                  walls=self._walls, config=self.config)
                with self._lock:
                    self._data = data
                changed = True
        terrain_changed = self._load_terrain()
        if changed or terrain_changed:
            for session in list(self._sessions.values()):
                session.twin_changed(twin=changed, terrain=terrain_changed)
        return changed or terrain_changed

    def _poll(self) -> None:
        while not self._stop.wait(self.config.poll_s):
            try:
                self.refresh()
            except Exception as exc:  # a locked or half-migrated database: try again next time
                self.poll_error = f"{type(exc).__name__}: {exc}"
            else:
                self.poll_error = ""

    # --- pages ------------------------------------------------------------------------------
    def _connect(self, client: Any) -> None:
        session = _Session(self, client)
        self._opened += 1
        session.number = self._opened
        self._sessions[client.client_id] = session
        session.start()

    def _disconnect(self, client: Any) -> None:
        session = self._sessions.pop(client.client_id, None)
        if session is not None:
            session.closed = True

    def sessions(self) -> list[_Session]:
        """The open pages, oldest first."""
        return list(self._sessions.values())

    @property
    def pages_opened(self) -> int:
        """How many pages have connected since the server started."""
        return self._opened

    def wait_for_page(self, *, timeout_s: float = 30.0, second_pass: bool = False, opened_after: int = 0) -> _Session:
        """The newest open page (among those opened after the first ``opened_after``) once its wall
        has been sent (the first pass; with ``second_pass``, the second too). Raises TimeoutError
        when none is ready within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for session in reversed(self.sessions()):
                if session.number > opened_after and (session.second_done if second_pass else session.first_done).is_set():
                    return session
            time.sleep(0.02)
        raise TimeoutError(f"no viewer page drew its wall within {timeout_s} s (pages open: {len(self._sessions)})")

    def full_meshes(self, stone_ids: list[str]) -> dict[str, Mesh]:
        """Full-resolution meshes of ``stone_ids`` (read when asked: they are streamed, not kept)."""
        return self._meshes.meshes(stone_ids, full=True)

    def stone(self, stone_id: str) -> Any:
        """The whole `Stone` record (for the stone view), decoded once and kept for a few."""
        with self._lock:
            if stone_id not in self._records:
                if len(self._records) >= _RECORDS_KEPT:
                    self._records.pop(next(iter(self._records)))
                self._records[stone_id] = self._twin.get(stone_id)
            return self._records[stone_id]

    @property
    def data(self) -> _TwinData:
        """The snapshot of the twin being shown."""
        return self._data

    @property
    def terrain(self) -> dict[str, Any]:
        """The height maps shown, by role or name (differences included)."""
        return self._terrain


def _group_key(group: dict) -> tuple:
    """What a wall node shows: its stones, their poses and its colour."""
    poses = np.ascontiguousarray(np.asarray(group["T_world_stone"], dtype=float))
    return tuple(group["stone_ids"]), hash(poses.tobytes()), tuple(group["colour"]), group["removed"]


def _camera_for(lower: np.ndarray, upper: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Camera position and look-at point that frame the box (lower, upper), z up."""
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    centre = (lower + upper) / 2
    size = float(max(np.linalg.norm(upper - lower), 0.3))
    return tuple(centre + size * np.array([0.2, -0.65, 0.35])), tuple(centre)


class _Session:
    """One browser page: its controls, its scene, what it has drawn."""

    def __init__(self, server: ViewerServer, client: Any) -> None:
        self.server = server
        self.client = client
        self.config = server.config
        self.closed = False
        self.error = ""
        """Why drawing this page failed ("" while it has not)."""
        self.number = 0
        """1 for the first page the server saw, 2 for the next, ..."""
        self.nodes: dict[str, Any] = {}
        """Scene nodes drawn for this page, by name."""
        self.first_done = threading.Event()
        self.second_done = threading.Event()
        self.timings_s: dict[str, float] = {}
        """Seconds from connection until the first pass (previews) and the second pass were sent:
        ``{"first": ..., "second": ...}``."""
        self._lock = threading.RLock()
        self._generation = 0
        self._group_meshes: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]] = {}
        """Per wall node: world vertices, faces, the owner of each face, the stone ids (for picking)."""
        self._drawn: dict[str, tuple[tuple, bool]] = {}
        """Per wall node: what it shows (`_group_key`) and whether at second-pass resolution."""
        self._inventory_ids: list[str] = []
        self._muted = threading.local()

    # --- set-up -----------------------------------------------------------------------------
    def start(self) -> None:
        self._t0 = time.perf_counter()
        self.client.scene.set_up_direction("+z")
        self.client.scene.configure_default_lights(True, cast_shadow=self.config.shadows)
        # No environment map: its image-based lighting costs software renderers (headless browsers,
        # machines without a GPU) 15-20 s before the first frame; a hemisphere light fills instead.
        self.client.scene.configure_environment_map(None)
        self.client.scene.add_light_hemisphere("/lights/sky", sky_color=(255, 255, 255), ground_color=(120, 110, 100),
                                               intensity=1.6)
        self._build_gui()
        threading.Thread(target=self._draw_all, name=f"drystone-viewer-{self.client.client_id}", daemon=True).start()

    def _build_gui(self) -> None:
        gui = self.client.gui
        data = self.server.data
        views = [v for v in VIEWS if v != "terrain" or self.server.terrain] or ["wall"]
        initial = "wall" if data.builds or not self.server.terrain else "terrain"
        self.view = gui.add_dropdown("Show", views, initial_value=initial)
        self._on(self.view, lambda _: self._show_view())
        self.summary = gui.add_markdown(self._summary_text())

        with gui.add_folder("Wall"):
            build_ids = list(data.builds) or ["(none)"]
            self.build = gui.add_dropdown("Build", build_ids, initial_value=build_ids[-1])
            self.colour_by = gui.add_dropdown("Colour by", ("status", "error"), initial_value="status")
            n_steps = self._n_steps()
            self.step = gui.add_slider("Step", min=0, max=max(n_steps, 1), step=1, initial_value=max(n_steps, 1))
            self.live = gui.add_checkbox("Follow the loop", initial_value=True)
            self.show_volume = gui.add_checkbox("Bounding volume", initial_value=True)
            self.show_ground = gui.add_checkbox("Ground", initial_value=True)
            self.show_rim = gui.add_checkbox("Rim and search area", initial_value=True)
            self.show_removed = gui.add_checkbox("Removed stones", initial_value=False)
            self.wall_text = gui.add_markdown("")
        with gui.add_folder("Candidates"):
            n_iter = max(len(self._build().iterations) if self._build() else 0, 1)
            self.iteration = gui.add_slider("Iteration", min=0, max=max(n_iter - 1, 1), step=1, initial_value=n_iter - 1)
            stages = tuple(dict.fromkeys(stage for stage in REJECTION_STAGE.values() if stage))
            self.stage = gui.add_dropdown("Rejected at", ("any stage", *stages), initial_value="any stage")
            self.reasons = {reason: gui.add_checkbox(reason, initial_value=reason in ("chosen", "conflict", "physics"))
                            for reason in REJECTIONS}
            self.show_approach = gui.add_checkbox("Approach directions", initial_value=True)
            self.candidate_text = gui.add_markdown("")
        with gui.add_folder("Inventory"):
            self.inventory_status = gui.add_dropdown("Status", ("any", "scanned", "in_inventory", "placed", "removed"), initial_value="any")
            self.inventory_stone = gui.add_dropdown("Stone", ["(none)"], initial_value="(none)")
            previous, following = gui.add_button("Previous"), gui.add_button("Next")
            self.full_mesh = gui.add_checkbox("Full-resolution mesh", initial_value=False)
            self.show_frames = gui.add_checkbox("Edge frames", initial_value=True)
            self.stone_text = gui.add_markdown("")
        if self.server.terrain:
            with gui.add_folder("Terrain"):
                layers = list(self.server.terrain)
                self.terrain_layer = gui.add_dropdown("Layer", layers, initial_value=layers[0])
                self.terrain_text = gui.add_markdown("")
            self._on(self.terrain_layer, lambda _: self._draw_terrain())

        for handle in (self.build, self.colour_by):
            self._on(handle, lambda _: self._redraw_wall())
        self._on(self.step, lambda _: self._step_moved())
        self._on(self.live, lambda _: self._follow())
        for handle in (self.show_volume, self.show_ground, self.show_rim, self.show_removed):
            self._on(handle, lambda _: self._show_view(frame=False))
        for handle in (self.iteration, self.stage, self.show_approach, *self.reasons.values()):
            self._on(handle, lambda _: self._draw_candidates())
        self._on(self.inventory_status, lambda _: self._fill_inventory())
        self._on(self.inventory_stone, lambda _: self._draw_stone())
        self._on(self.full_mesh, lambda _: self._draw_stone())
        self._on(self.show_frames, lambda _: self._draw_stone())
        previous.on_click(lambda _: self._browse(-1))
        following.on_click(lambda _: self._browse(+1))
        self._fill_inventory(draw=False)

    # --- helpers ----------------------------------------------------------------------------
    def _on(self, handle: Any, callback: Callable[[Any], None]) -> None:
        """Call ``callback`` when the user changes ``handle``, not when this session sets it (viser
        runs update callbacks for server-side assignments too)."""

        def guarded(event: Any) -> None:
            if not getattr(self._muted, "on", False) and not self.closed:
                callback(event)

        handle.on_update(guarded)

    def _set(self, handle: Any, **values: Any) -> None:
        """Assign GUI attributes (options, max, value, ...) without triggering this session's callbacks."""
        self._muted.on = True
        try:
            for name, value in values.items():
                setattr(handle, name, value)
        finally:
            self._muted.on = False

    def _build(self) -> _Build | None:
        return self.server.data.builds.get(self.build.value)

    def _n_steps(self) -> int:
        builds = self.server.data.builds
        build = self._build() if hasattr(self, "build") else None
        if build is None and builds:
            build = list(builds.values())[-1]
        return timeline_steps(build.placements) if build else 0

    def _summary_text(self) -> str:
        data = self.server.data
        counts: dict[str, int] = {}
        for summary in data.summaries:
            counts[summary["status"]] = counts.get(summary["status"], 0) + 1
        stones = ", ".join(f"{n} {status}" for status, n in sorted(counts.items())) or "none"
        twin = "no twin" if self.server._twin is None else f"{len(data.builds)} build(s)"
        if self.server._twin is not None and not has_construction_records(self.server._twin):
            twin = "inventory only (no construction records in this database)"
        text = f"**drystone** viewer (read-only): {twin}; stones: {stones}"
        if self.server.poll_error:
            text += f"\n\n**could not read the twin**: {self.server.poll_error}"
        return text

    def _put(self, name: str, handle: Any) -> Any:
        self.nodes[name] = handle
        return handle

    def _remove(self, prefix: str) -> None:
        for name in [n for n in self.nodes if n == prefix or n.startswith(prefix + "/")]:
            self._drawn.pop(name, None)
            self._group_meshes.pop(name, None)
            handle = self.nodes.pop(name)
            try:
                handle.remove()
            except Exception:  # the page may be gone already
                pass

    def _set_visible(self, prefix: str, visible: bool) -> None:
        for name, handle in list(self.nodes.items()):
            if name == prefix or name.startswith(prefix + "/"):
                handle.visible = visible

    def _frame_camera(self, lower: np.ndarray, upper: np.ndarray) -> None:
        """Look at the box (lower, upper) from the front left, once the page has reported its camera."""
        camera = self.client.camera
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not self.closed:
            try:
                _ = camera.position  # raises until the page's first camera report has arrived
                break
            except AssertionError:
                time.sleep(0.02)
        else:
            return
        position, look_at = _camera_for(lower, upper)
        camera.position = position  # moves look_at along with it; set look_at after (viser)
        camera.look_at = look_at
        camera.up_direction = (0.0, 0.0, 1.0)

    # --- drawing ----------------------------------------------------------------------------
    def _draw_all(self) -> None:
        try:
            # Atomic: the page gets the whole first pass in one go and renders it once. Sent
            # piecemeal, each partial batch costs a frame, and a software renderer (a machine
            # without a GPU) spends about half a second on each frame of a thousand-stone wall.
            with self._lock, self.client.atomic():
                self._draw_static()
                generation = self._draw_stones(second_pass=False)
                self._draw_candidates()
                self._draw_terrain()
                self._show_view(frame=False)  # the server's initial camera already frames the first view
            self.client.flush()
            self.timings_s["first"] = time.perf_counter() - self._t0
            self.first_done.set()
            if self.config.second_pass != "none":
                self._wait_until_drawn()
            self._stream_second(generation)
            self.timings_s["second"] = time.perf_counter() - self._t0
            self.second_done.set()
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            if not self.closed:
                raise

    def _wait_until_drawn(self, *, timeout_s: float = 30.0) -> bool:
        """Wait until the page has drawn what it was sent; False when it did not say so within
        ``timeout_s`` (a hidden tab does not draw) or has left.

        The page answers a render request only after it has applied every message before it, so a
        one-pixel render is the acknowledgement. Without it the second pass's first meshes reach
        the page before it has drawn the previews, and the first frame waits for them."""
        if self.closed:
            return False
        try:
            self.client.get_render(1, 1, timeout=timeout_s)
        except (TimeoutError, RuntimeError):  # hidden and not drawing, left, or could not capture: stream anyway
            return False
        return True

    def _draw_static(self) -> None:
        scene = self.client.scene
        self._remove("/wall/volume")
        self._remove("/wall/ground")
        self._remove("/wall/rim")
        build = self._build()
        if build is None:
            return
        if build.wall is not None:
            self._put("/wall/volume", scene.add_mesh_simple(
                "/wall/volume", build.wall.volume_vertices, build.wall.volume_faces, color=(120, 190, 255), opacity=0.12,
                side="double", cast_shadow=False, receive_shadow=False, visible=self.view.value == "wall" and self.show_volume.value))
        if build.ground is not None:
            self._put("/wall/ground", scene.add_mesh_simple(
                "/wall/ground", build.ground[0], build.ground[1], color=(150, 140, 120), side="double",
                visible=self.view.value == "wall" and self.show_ground.value))
        self._draw_rim(build)

    def _draw_rim(self, build: _Build) -> None:
        scene = self.client.scene
        self._remove("/wall/rim")
        rim = build.rims.get(int(self.iteration.value)) if build.iterations else None
        parts = rim_segments(rim)
        visible = self.view.value == "wall" and self.show_rim.value
        if len(parts["segments"]):
            self._put("/wall/rim/path", scene.add_line_segments("/wall/rim/path", parts["segments"], (20, 20, 20), thickness=0.02,
                                                                visible=visible))
        if len(parts["seeds"]):
            self._put("/wall/rim/seeds", scene.add_point_cloud("/wall/rim/seeds", parts["seeds"], (255, 150, 0), point_size=0.05,
                                                               point_shape="circle", visible=visible))
        if len(parts["keys"]):
            self._put("/wall/rim/keys", scene.add_point_cloud("/wall/rim/keys", parts["keys"], (200, 0, 200), point_size=0.1,
                                                              point_shape="diamond", visible=visible))
        vertices, faces = search_band(rim, band_height_m=self.config.band_height_m)
        if len(faces):
            self._put("/wall/rim/search_area", scene.add_mesh_simple("/wall/rim/search_area", vertices, faces, color=(255, 200, 0),
                                                                     opacity=0.3, side="double", visible=visible))

    def _states(self):
        build = self._build()
        if build is None:
            return []
        step = None if self.live.value else int(self.step.value)
        return wall_state(build.placements, build.events, step=step)

    def _groups(self) -> tuple[list, dict[str, dict]]:
        states = self._states()
        low = self.server.data.low
        groups = stone_groups([s for s in states if s.stone_id in low], colour_by=self.colour_by.value, config=self.config)
        return states, groups

    def _draw_stones(self, *, second_pass: bool) -> int:
        """Draw the wall's stones grouped by colour (previews, or the second pass); returns the generation.

        Only groups whose stones, poses or colour changed are sent again, so a page that follows a
        running loop receives the new stones, not the whole wall, at every step."""
        self._generation += 1
        states, groups = self._groups()
        wanted = {f"/wall/stones/{name}": (name, group) for name, group in groups.items()}
        for node in [n for n in self._drawn if n not in wanted]:
            self._remove(node)
        for node, (name, group) in wanted.items():
            drawn = self._drawn.get(node)
            if drawn is not None and drawn[0] == _group_key(group) and (drawn[1] or not second_pass):
                continue  # the same stones, already drawn at least this well
            self._draw_group(name, group, second_pass=second_pass)
        low = self.server.data.low
        missing = sorted({s.stone_id for s in states} - set(low))
        counts: dict[str, int] = {}
        for s in states:
            counts[s.status] = counts.get(s.status, 0) + 1
        errors = np.array([s.position_error_m for s in states if np.isfinite(s.position_error_m)])
        text = ", ".join(f"{n} {k}" for k, n in counts.items()) or "no stones yet"
        if errors.size:
            text += f"; placement error (Eq. 12) median {np.median(errors):.3f} m, mean {errors.mean():.3f} m"
        if missing:
            text += f"; {len(missing)} stone(s) not in the inventory: {missing[:3]}"
        self.wall_text.content = text
        return self._generation

    def _draw_group(self, name: str, group: dict, *, second_pass: bool) -> None:
        if not second_pass:
            source = self.server.data.preview
        elif self.config.second_pass == "full":
            source = self.server.full_meshes(group["stone_ids"])
        else:
            source = self.server.data.low
        meshes = [source[i] for i in group["stone_ids"]]
        vertices, faces, owner = merge_meshes(meshes, group["T_world_stone"])
        node = f"/wall/stones/{name}"
        visible = self.view.value == "wall" and (self.show_removed.value if group["removed"] else True)
        handle = self.client.scene.add_mesh_simple(node, vertices, faces, color=group["colour"], flat_shading=not second_pass,
                                                   opacity=0.45 if group["removed"] else None, visible=visible)
        self._group_meshes[node] = (vertices, faces, owner, group["stone_ids"])
        self._drawn[node] = (_group_key(group), second_pass)
        handle.on_click(lambda event, node=node: self._picked(node, event))
        self._put(node, handle)

    def _stream_second(self, generation: int) -> None:
        """Replace the preview groups by the second pass, one group at a time, unless redrawn meanwhile."""
        if self.config.second_pass == "none":
            return
        with self._lock:
            _, groups = self._groups()
        for name, group in groups.items():
            node = f"/wall/stones/{name}"
            with self._lock:
                if self.closed or self.server.closed or generation != self._generation:
                    return
                if self._drawn.get(node) == (_group_key(group), True):
                    continue
                self._draw_group(name, group, second_pass=True)
            self.client.flush()

    def _picked(self, node: str, event: Any) -> None:
        """A click on a wall mesh: select the stone whose face the ray hits first."""
        import trimesh

        if node not in self._group_meshes:
            return
        vertices, faces, owner, ids = self._group_meshes[node]
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        hits = mesh.ray.intersects_first(np.array([event.ray_origin]), np.array([event.ray_direction]))
        if len(hits) and hits[0] >= 0:
            self.select_stone(ids[int(owner[hits[0]])])

    def select_stone(self, stone_id: str) -> None:
        """Show ``stone_id``'s properties (and its model in the "stone" view)."""
        if stone_id not in self._inventory_ids:
            self._set(self.inventory_status, value="any")
            self._fill_inventory(draw=False)
        if stone_id in self._inventory_ids:
            self._set(self.inventory_stone, value=stone_id)
            self._draw_stone()

    def _redraw_wall(self) -> None:
        with self._lock:
            self._draw_static()
            generation = self._draw_stones(second_pass=False)
        self.client.flush()
        threading.Thread(target=self._stream_second, args=(generation,), daemon=True).start()

    def _step_moved(self) -> None:
        if self.live.value and int(self.step.value) < self._n_steps():
            self._set(self.live, value=False)  # scrubbing the timeline leaves live mode
        with self._lock:
            self._draw_stones(second_pass=False)  # history is browsed in previews

    def _follow(self) -> None:
        if self.live.value:
            self._set(self.step, max=max(self._n_steps(), 1), value=max(self._n_steps(), 1))
        self._redraw_wall()

    def twin_changed(self, *, twin: bool, terrain: bool) -> None:
        """The twin or the terrain changed: update the controls, redraw what follows the loop."""
        if self.closed:
            return
        with self._lock:
            self.summary.content = self._summary_text()
            if twin:
                build_ids = list(self.server.data.builds) or ["(none)"]
                current = self.build.value
                self._set(self.build, options=build_ids, value=current if current in build_ids else build_ids[-1])
                self._fill_inventory(draw=False)
                build = self._build()
                n_iter = max(len(build.iterations) if build else 0, 1)
                follow_iteration = int(self.iteration.value) >= int(self.iteration.max)
                self._set(self.iteration, max=max(n_iter - 1, 1))
                if follow_iteration:
                    self._set(self.iteration, value=n_iter - 1)
                if self.live.value:
                    self._set(self.step, max=max(self._n_steps(), 1), value=max(self._n_steps(), 1))
                    self._redraw_wall()
                self._draw_candidates()
            if terrain and self.server.terrain:
                self._draw_terrain()

    # --- candidates -------------------------------------------------------------------------
    def _draw_candidates(self) -> None:
        with self._lock:
            self._remove("/candidates")
            build = self._build()
            if build is None or not build.iterations:
                self.candidate_text.content = "no planner iterations recorded"
                return
            index = min(int(self.iteration.value), len(build.iterations) - 1)
            view = build.iterations[index]
            self._draw_rim(build)
            stages = None if self.stage.value == "any stage" else [self.stage.value]
            reasons = [r for r, box in self.reasons.items() if box.value]
            low = self.server.data.low
            shown: list[int] = []
            for reason in REJECTIONS:
                if reason not in reasons:
                    continue
                picked = [i for i in view.select(reasons=[reason], stages=stages, limit_per_reason=self.config.max_candidates_per_reason)
                          if view.stone_ids[i] in low]
                if not picked:
                    continue
                shown.extend(picked)
                chosen = reason == "chosen"
                meshes = [(low if chosen else self.server.data.preview)[view.stone_ids[i]] for i in picked]
                vertices, faces, _ = merge_meshes(meshes, view.T_world_stone[picked])
                node = "/candidates/" + reason.replace(" ", "_")
                self._put(node, self.client.scene.add_mesh_simple(
                    node, vertices, faces, color=REJECTION_COLOURS[reason], opacity=None if chosen else 0.35,
                    flat_shading=True, cast_shadow=chosen))
            if self.show_approach.value:
                segments = approach_segments(view, shown, length_m=self.config.approach_length_m)
                if len(segments):
                    self._put("/candidates/approach", self.client.scene.add_line_segments(
                        "/candidates/approach", segments, (0, 120, 255), thickness=0.015))
            counts = view.reason_counts()
            rows = view.table(view.select(reasons=reasons, stages=stages, limit_per_reason=5))
            lines = [f"iteration {view.iteration} at step {view.step}: {len(view)} candidates; "
                     + ", ".join(f"{r} {n}" for r, n in counts.items() if n),
                     "", "| stone | reason | stage | fitness | p |", "|---|---|---|---|---|"]
            lines += [f"| {r['stone_id']} | {r['rejection']} | {r['stage'] or '-'} | {r['fitness']:.3f} | {r['probability']:.2f} |"
                      for r in rows[:15]]
            if view.timings_s:
                lines += ["", "timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in view.timings_s.items())]
            self.candidate_text.content = "\n".join(lines)
            if self.view.value != "wall":
                self._set_visible("/candidates", False)

    # --- inventory --------------------------------------------------------------------------
    def _fill_inventory(self, *, draw: bool = True) -> None:
        status = self.inventory_status.value
        ids = [s["id"] for s in self.server.data.summaries if status == "any" or s["status"] == status]
        self._inventory_ids = ids
        current = self.inventory_stone.value
        self._set(self.inventory_stone, options=ids or ["(none)"], value=current if current in ids else (ids[0] if ids else "(none)"))
        if draw:
            self._draw_stone()

    def _browse(self, delta: int) -> None:
        if not self._inventory_ids:
            return
        current = self.inventory_stone.value
        k = self._inventory_ids.index(current) if current in self._inventory_ids else -1
        self._set(self.inventory_stone, value=self._inventory_ids[(k + delta) % len(self._inventory_ids)])
        self._draw_stone()

    def _stone(self, stone_id: str) -> Any:
        return self.server.stone(stone_id)

    def _draw_stone(self) -> None:
        viser = _viser()
        with self._lock:
            self._remove("/inspect")
            stone_id = self.inventory_stone.value
            if stone_id not in self._inventory_ids or self.server._twin is None:
                self.stone_text.content = "no stone selected"
                return
            stone = self._stone(stone_id)
            scene = self.client.scene
            visible = self.view.value == "stone"
            if self.full_mesh.value:
                self._put("/inspect/mesh", scene.add_mesh_simple("/inspect/mesh", stone.vertices, stone.faces, color=(205, 170, 120),
                                                                 visible=visible))
            else:
                labels = stone.meta_faces.face_labels
                for k in range(stone.meta_faces.count):
                    faces = stone.low_faces[labels == k]
                    if len(faces):
                        name = f"/inspect/meta_faces/{k}"
                        colour = tuple(int(c) for c in _META_FACE_PALETTE[k % len(_META_FACE_PALETTE)])
                        self._put(name, scene.add_mesh_simple(name, stone.low_vertices, faces, color=colour, flat_shading=True,
                                                              visible=visible))
            if self.show_frames.value and stone.edges.count:
                frames = stone.edges.T_stone_edge.reshape(-1, 4, 4)
                wxyz = np.array([viser.transforms.SO3.from_matrix(T[:3, :3]).wxyz for T in frames])
                size = float(stone.form.dimensions_m[2])
                self._put("/inspect/edge_frames", scene.add_batched_axes(
                    "/inspect/edge_frames", wxyz, frames[:, :3, 3], axes_length=0.3 * size, axes_radius=0.02 * size, visible=visible))
            summary = next((s for s in self.server.data.summaries if s["id"] == stone_id), {})
            L, I, S = (float(x) for x in stone.form.dimensions_m)
            self.stone_text.content = "\n".join([
                f"**{stone_id}** ({summary.get('status', '?')}, {len(self._inventory_ids)} listed)", "",
                "| property | value |", "|---|---|",
                f"| mass | {stone.mass.mass_kg:.1f} kg |",
                f"| dimensions L x I x S | {L:.3f} x {I:.3f} x {S:.3f} m |",
                f"| Zingg class | {stone.form.zingg_class} |",
                f"| sphericity | {stone.form.sphericity:.3f} |",
                f"| stackability | {stone.form.stackability:.3f} |",
                f"| meta-faces | {stone.meta_faces.count} |",
                f"| edges (2 frames each) | {stone.edges.count} |",
                f"| faces full / low | {len(stone.faces)} / {len(stone.low_faces)} |",
            ])
            if visible:
                extent = np.abs(stone.vertices).max(axis=0)
                self._frame_camera(-extent, extent)

    # --- terrain ----------------------------------------------------------------------------
    def _draw_terrain(self) -> None:
        with self._lock:
            self._remove("/terrain")
            maps = self.server.terrain
            if not maps or not hasattr(self, "terrain_layer"):
                return
            # Imported here, not above: a page without terrain does not wait for these.
            import trimesh

            from drystone.excavation.report import DIFFERENCE_RANGE_M
            from drystone.viewer.terrain import (
                DIFFERENCES,
                difference_summary,
                terrain_mesh,
            )

            layers = list(maps)
            if list(self.terrain_layer.options) != layers:
                self._set(self.terrain_layer, options=layers)
            name = self.terrain_layer.value if self.terrain_layer.value in maps else layers[0]
            heightmap = maps[name]
            if name in DIFFERENCES:
                base = maps[DIFFERENCES[name][0]]
                vertices, faces, colours = terrain_mesh(base, values=heightmap.heights_m, colormap="RdBu_r",
                                                        value_range=(-DIFFERENCE_RANGE_M, DIFFERENCE_RANGE_M))
                stats = difference_summary(heightmap)
                self.terrain_text.content = (
                    f"**{name}** (colour +- {DIFFERENCE_RANGE_M} m, red above): mean {stats['mean_m']:.3f} m, RMSE "
                    f"{stats['rmse_m']:.3f} m, max |d| {stats['max_abs_m']:.3f} m; above {stats['above_m3']:.1f} m^3, "
                    f"below {stats['below_m3']:.1f} m^3")
            else:
                heights = [m.heights_m[m.valid] for k, m in maps.items() if k not in DIFFERENCES]
                low, high = min(float(h.min()) for h in heights), max(float(h.max()) for h in heights)
                vertices, faces, colours = terrain_mesh(heightmap, value_range=(low, high))
                ny, nx = heightmap.shape
                self.terrain_text.content = (f"**{name}**: {nx} x {ny} cells of {heightmap.cell_size_m:.3f} m; heights "
                                             f"{np.nanmin(heightmap.heights_m):.2f} to {np.nanmax(heightmap.heights_m):.2f} m")
            mesh = trimesh.Trimesh(vertices, faces, vertex_colors=colours, process=False)
            self._put("/terrain/surface", self.client.scene.add_mesh_trimesh("/terrain/surface", mesh,
                                                                             visible=self.view.value == "terrain"))

    # --- views ------------------------------------------------------------------------------
    def _show_view(self, *, frame: bool = True) -> None:
        view = self.view.value
        switches = {"/wall/stones/removed": self.show_removed, "/wall/volume": self.show_volume,
                    "/wall/ground": self.show_ground, "/wall/rim": self.show_rim}
        for name, handle in self.nodes.items():
            if name.startswith("/wall"):
                box = next((b for prefix, b in switches.items() if name.startswith(prefix)), None)
                handle.visible = view == "wall" and (box is None or box.value)
        self._set_visible("/candidates", view == "wall")
        self._set_visible("/inspect", view == "stone")
        self._set_visible("/terrain", view == "terrain")
        if not frame:
            return
        if view == "stone":
            self._draw_stone()
        elif view == "terrain" and self.server.terrain:
            first = next(iter(self.server.terrain.values()))
            xmin, ymin, xmax, ymax = first.bounds_m
            z = first.heights_m[first.valid]
            self._frame_camera(np.array([xmin, ymin, float(z.min())]), np.array([xmax, ymax, float(z.max())]))
        elif view == "wall":
            bounds = self._wall_bounds()
            if bounds is not None:
                self._frame_camera(*bounds)

    def _wall_bounds(self) -> tuple[np.ndarray, np.ndarray] | None:
        build = self._build()
        if build is None:
            return None
        if build.wall is not None:
            v = build.wall.volume_vertices
            return v.min(axis=0), v.max(axis=0)
        points = [s.T_world_stone[:3, 3] for s in self._states()]
        if not points:
            return None
        points = np.array(points)
        return points.min(axis=0) - 0.5, points.max(axis=0) + 0.5


def serve(
    db: str | os.PathLike[str] | Any | None = None,
    *,
    host: str = "127.0.0.1",
    port: int = 8080,
    terrain: str | os.PathLike[str] | None = None,
    terrain_units: str = "m",
    config: ViewerConfig = ViewerConfig(),
) -> ViewerServer:
    """Start the viewer on ``host:port`` (port 0: any free port; a taken port moves to the next free
    one) and return the running `ViewerServer`; its ``url`` is the page.

    db: the twin: a path or SQLAlchemy URL (opened read-only; None: the default database), or an
    object with the read methods of `drystone.twin.database.Inventory` (`TwinReader`), which the
    caller keeps and closes. With ``terrain`` given and ``db`` None, a missing default database is
    no error: the viewer shows the terrain alone.
    terrain: a folder of height maps (`drystone.viewer.terrain.load_terrain`), e.g. the ``--out``
    folder of ``drystone excavate``; terrain_units: their unit.
    """
    if not isinstance(config, ViewerConfig):
        raise InputError(f"config must be a ViewerConfig, got {type(config).__name__}")
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise InputError(f"port must be an integer in [0, 65535], got {port!r}")
    if terrain is not None and not Path(terrain).is_dir():
        raise InputError(f"terrain must be a folder of height maps, got {str(terrain)!r} (not a folder)")
    owns = isinstance(db, (str, os.PathLike)) or db is None
    twin: Any | None = None
    meshes: Any | None = None
    if owns:
        from drystone.errors import StorageError
        from drystone.twin.database import database_url

        try:
            twin = open_twin(db)
            meshes = MeshReader(database_url(db))
        except StorageError:
            if not (db is None and terrain is not None):
                raise
    else:
        if not (callable(getattr(db, "list", None)) and callable(getattr(db, "get", None))):
            raise InputError(f"db must be a path, a URL, None or an object with list() and get(), got {type(db).__name__}")
        twin, meshes = db, RecordMeshes(db)
    try:
        return ViewerServer(twin, meshes, host=host, port=port, terrain=terrain, config=config, owns_twin=owns,
                            terrain_units=terrain_units)
    except BaseException:
        if meshes is not None:
            meshes.close()
        if owns and twin is not None:
            twin.close()
        raise


def run(db: str | os.PathLike[str] | None = None, *, host: str = "127.0.0.1", port: int = 8080,
        terrain: str | os.PathLike[str] | None = None, terrain_units: str = "m", config: ViewerConfig = ViewerConfig(),
        print_url: Callable[[str], None] = print) -> int:
    """``drystone view``: `serve`, print the page's URL, serve until interrupted (Ctrl-C); returns 0."""
    with serve(db, host=host, port=port, terrain=terrain, terrain_units=terrain_units, config=config) as server:
        print_url(server.url)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0


__all__ = ["VIEWS", "ViewerServer", "run", "serve"]
