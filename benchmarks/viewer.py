"""Viewer benchmark: load a twin of a 1000-stone wall in headless Chromium.

    python benchmarks/viewer.py [--stones 1000] [--unique 8] [--candidates 300] [--seed 5] [--keep DIR] [--repeat N]

Digitizes ``--unique`` generated boulders (I = 0.4-1.0 m, 4,000 faces, as in the planner's
tests), stores ``--stones`` of them in a fresh SQLite twin (copies under their own ids: a copy
costs the viewer what a distinct stone does), and writes one build of the paper's freestanding
wall with every stone placed (most refined, some placed, a few planned and removed), plus one
planner iteration of ``--candidates`` candidates, through `Inventory.commit_step` as the loop
does. Then serves it with `drystone.viewer.serve` and opens the page in a fresh headless
Chromium (software WebGL: this machine has no GPU): once with previews only, once with the full
meshes streamed after them, and once on an empty twin (what the page costs by itself). Prints
seconds from navigation until the server has sent the first pass (the previews of every stone),
until the page's own canvas has drawn the wall's previews (what the user sees: the first animation
frame that drew 90 % of their triangles), until the page returns a rendered frame showing them
(`get_render`, queued behind whatever the server sent before it: with full meshes, the whole
second pass), until the second pass has been sent, and the time of one frame then. Each line also
gives the CPU seconds Chromium (all its processes) spent until that frame, and the load average:
on a shared machine wall-clock figures move with the load, the CPU seconds much less.
``--repeat N`` runs each case N times.

Needs the viewer extra (viser), selenium and Debian's chromium and chromium-driver.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def build_twin(path: Path, *, n_stones: int, n_unique: int, n_candidates: int, seed: int) -> dict:
    from drystone.construction.inventory import digitize_generated
    from drystone.geometry.transforms import make_transform, rotation_about_axis
    from drystone.planning.wall import example_design, wall_design_toml
    from drystone.sim.stones import StoneGeneratorConfig, generate_stones
    from drystone.twin.database import Inventory
    from drystone.twin.records import EventRecord, PlacementRecord

    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    generated = generate_stones(n_unique, seed=seed, config=StoneGeneratorConfig(intermediate_axis_range_m=(0.4, 1.0), target_faces=4000))
    unique = digitize_generated(generated, id_prefix="u", workers=min(2, os.cpu_count() or 1))
    digitize_s = time.perf_counter() - start
    stones = [replace(unique[k % n_unique], id=f"stone-{k:04d}") for k in range(n_stones + n_candidates)]

    start = time.perf_counter()
    design = example_design("freestanding")
    with Inventory(path) as inventory:
        inventory.add_many(stones)
        ground = np.array([[-2.0, -4.0, 0.0], [12.0, -4.0, 0.0], [12.0, 4.0, 0.0], [-2.0, 4.0, 0.0]])
        build_id = inventory.start_build(name=design.name, wall_design_toml=wall_design_toml(design), config={"seed": seed},
                                         ground_vertices=ground, ground_faces=np.array([[0, 1, 2], [0, 2, 3]]))
        placements, statuses, events = [], [], []
        for k in range(n_stones):
            i, j, level = k % 20, (k // 20) % 3, k // 60
            T_planned = make_transform(rotation_about_axis(np.array([0.0, 0.0, 1.0]), rng.uniform(0, np.pi)),
                                       np.array([0.25 + 0.5 * i, -0.55 + 0.55 * j, 0.2 + 0.24 * level]))
            status = "refined" if k < 0.9 * n_stones else ("placed" if k < 0.97 * n_stones else ("planned" if k % 2 else "removed"))
            error = np.append(rng.normal(0.0, 0.08, 2), rng.normal(0.0, 0.03))
            T_built = T_planned.copy()
            T_built[:3, 3] += error
            poses = {} if status == "planned" else {"T_executed": T_built, "T_settled": T_built}
            if status in ("refined", "removed"):
                poses["T_refined"] = T_built
            placements.append(PlacementRecord(step=k, iteration=k // 10, stone_id=stones[k].id, status=status,
                                              T_planned=T_planned, fitness=float(rng.uniform()), **poses))
            events.append(EventRecord(step=k, kind="placement", stone_id=stones[k].id))
            if status != "planned":
                statuses.append((stones[k].id, "placed", ""))
        inventory.commit_step(build_id, placements=placements, events=events, statuses=statuses)
        ids = [s.id for s in stones[n_stones:]]
        poses = np.stack([make_transform(t=np.array([rng.uniform(0, 10), rng.uniform(-0.8, 0.8), 4.2])) for _ in ids]) \
            if ids else np.zeros((0, 4, 4))
        rejection = rng.choice(["chosen", "not in top n_top", "physics", "classifier", "conflict"], size=len(ids),
                               p=[0.02, 0.5, 0.2, 0.18, 0.1])
        rim_x = np.linspace(0.0, 10.0, 200)
        arrays = {"candidate_stone_id": np.array(ids, dtype=str), "candidate_T_world_stone": poses,
                  "candidate_rejection": rejection.astype(str), "candidate_fitness": rng.uniform(size=len(ids)),
                  "candidate_probability": rng.uniform(size=len(ids)), "candidate_n_place": np.tile([0.0, 0.0, 1.0], (len(ids), 1)),
                  "rim_points": np.stack([rim_x, np.full(200, 0.8), np.full(200, 4.0)], axis=1),
                  "rim_seed": rim_x < 3.0, "rim_key": np.isin(np.arange(200), [0, 60])}
        inventory.commit_step(build_id, iteration={"iteration": n_stones // 10, "step": n_stones, "timings_s": {},
                                                   "counts": {"seeds": len(ids)}, "arrays": arrays})
    return {"digitize_s": digitize_s, "store_s": time.perf_counter() - start, "faces_full": len(unique[0].faces),
            "faces_low": int(np.mean([len(s.low_faces) for s in unique])), "db_mb": path.stat().st_size / 1e6}


def browser_open():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--use-angle=swiftshader",
                     "--enable-unsafe-swiftshader", "--window-size=1280,800"):
        options.add_argument(argument)
    return webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=options)


def process_tree_cpu_s(root_pid: int) -> float:
    """User + system CPU seconds of a process and all its descendants (Linux /proc; 0 elsewhere)."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc") if os.path.isdir("/proc") else ():
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    total, stack = 0.0, [root_pid]
    while stack:
        pid = stack.pop()
        stack.extend(children.get(pid, []))
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            continue
    return total


# Runs in the page from its first script on: the time (ms since navigation) of the first animation
# frame after the page's own renderer drew at least `min_triangles` (its canvas, as the user sees it).
_WATCH_FIRST_DRAW = """
window.__drystoneDrawn = null;
(function watch() {
  const points = window.__viserTestpoints;
  if (points && points.rendererInfo.render.triangles >= %d) { window.__drystoneDrawn = performance.now(); return; }
  requestAnimationFrame(watch);
})();
"""


def wall_preview_faces(server) -> int:
    """Faces of the first pass of the last build's wall as the page shows it (removed stones hidden)."""
    from drystone.viewer.state import wall_state

    builds = list(server.data.builds.values())
    if not builds:
        return 0
    states = wall_state(builds[-1].placements, builds[-1].events)
    return sum(len(server.data.preview[s.stone_id][1]) for s in states if s.status != "removed" and s.stone_id in server.data.preview)


def time_page(db: Path, *, second_pass: str) -> str:
    """Serve ``db``, open it in a fresh headless Chromium, return the timings as one line."""
    from drystone.viewer.server import serve
    from drystone.viewer.state import ViewerConfig

    start = time.perf_counter()
    server = serve(db, port=0, config=ViewerConfig(poll_s=60.0, second_pass=second_pass))
    served = time.perf_counter() - start
    browser = browser_open()
    try:
        wall_faces = wall_preview_faces(server)
        if wall_faces:  # 90 %: a group the camera does not see is not drawn
            browser.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": _WATCH_FIRST_DRAW % int(0.9 * wall_faces)})
        chromium = browser.service.process.pid
        cpu_before = process_tree_cpu_s(chromium)
        start = time.perf_counter()
        browser.get(server.url)
        session = server.wait_for_page(timeout_s=300)
        first = time.perf_counter() - start
        session.client.get_render(360, 640, timeout=300)
        frame = time.perf_counter() - start
        cpu = process_tree_cpu_s(chromium) - cpu_before
        line = f"serve {served:.2f} s; page: first pass sent {first:.2f} s, "
        if wall_faces:
            drawn = None
            while drawn is None and time.perf_counter() - start < 300:
                drawn = browser.execute_script("return window.__drystoneDrawn;")
                time.sleep(0.05)
            line += f"wall drawn in the page {drawn / 1000:.2f} s, " if drawn is not None else "wall not drawn in 300 s, "
        line += f"first frame {frame:.2f} s (Chromium CPU {cpu:.1f} s, load {os.getloadavg()[0]:.1f})"
        if second_pass != "none":
            server.wait_for_page(timeout_s=300, second_pass=True)
            second = time.perf_counter() - start
            before = time.perf_counter()
            session.client.get_render(360, 640, timeout=300)
            line += f", second pass sent {second:.2f} s, then one frame {time.perf_counter() - before:.2f} s"
        else:
            before = time.perf_counter()
            session.client.get_render(360, 640, timeout=300)
            line += f", next frame {time.perf_counter() - before:.2f} s"
        faces = sum(len(m[1]) for m in server.data.preview.values())
        return line + f" ({len(server.data.preview)} stones, {faces} preview faces)"
    finally:
        browser.get("about:blank")
        browser.quit()
        server.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--stones", type=int, default=1000)
    parser.add_argument("--unique", type=int, default=8)
    parser.add_argument("--candidates", type=int, default=300)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--keep", type=Path, default=None, help="keep the twin in this folder (and reuse one made there before)")
    parser.add_argument("--repeat", type=int, default=1, help="time each case this many times")
    args = parser.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    from drystone.twin.database import Inventory

    folder = args.keep or Path(tempfile.mkdtemp(prefix="drystone-viewer-"))
    folder.mkdir(parents=True, exist_ok=True)
    path, empty = folder / f"twin_{args.stones}_{args.candidates}_{args.seed}.db", folder / "empty.db"
    try:
        if not path.exists():
            made = build_twin(path, n_stones=args.stones, n_unique=args.unique, n_candidates=args.candidates, seed=args.seed)
            print(f"twin: {args.stones} placed stones + {args.candidates} candidates ({made['faces_full']} faces full, "
                  f"~{made['faces_low']} low each), {made['db_mb']:.0f} MB; digitized {args.unique} in "
                  f"{made['digitize_s']:.1f} s, stored in {made['store_s']:.1f} s")
        Inventory(empty).close()
        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; Chromium renders in software (SwiftShader)")
        for _ in range(max(args.repeat, 1)):
            print("empty twin (the page's own cost):", time_page(empty, second_pass="none"), flush=True)
            print("wall, previews only:             ", time_page(path, second_pass="none"), flush=True)
            print("wall, full meshes streamed after:", time_page(path, second_pass="full"), flush=True)
    finally:
        if args.keep is None:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
