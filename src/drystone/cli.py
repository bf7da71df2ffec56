"""The ``drystone`` command. Each subcommand parses, calls one library function, writes output.

    drystone run                          the main job on its embedded defaults: a small wall built in simulation
    drystone build --wall DESIGN.toml     build a wall in simulation, closed loop; --resume continues one
    drystone probe | report               stability probing; the checks and the report of a build
    drystone view                         the web viewer of the twin (read-only)
    drystone stones generate|scan         procedural stones and simulated in-hand scans
    drystone digitize SCAN...             scans to stones in the inventory
    drystone inventory simulate|import|list|show|export
    drystone terrain design DESIGN.toml --survey SURVEY.asc   a designed height map
    drystone excavate --survey SURVEY.asc --design DESIGN.toml  plan and dig it on simulated soil, with a report
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path

from drystone import __version__
from drystone.errors import DrystoneError


def _console():
    import shutil

    from rich.console import Console

    # Rich assumes 80 columns when output is not a terminal; tables need more to stay readable.
    return Console(width=max(shutil.get_terminal_size((140, 24)).columns, 120))


def _progress():
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=_console(), transient=False)


def _stage_progress(bar):
    """A ``progress(stage, done, total)`` callback drawing one bar per stage on ``bar``."""
    tasks: dict[str, int] = {}

    def progress(stage: str, done: int, total: int) -> None:
        if stage not in tasks:
            tasks[stage] = bar.add_task(stage, total=total)
        bar.update(tasks[stage], completed=done)

    return progress


def _summary_table(rows: list[dict], title: str):
    from rich.table import Table

    table = Table(title=title)
    for column in ("id", "status", "mass kg", "L x I x S m", "Zingg", "sphericity", "stackability", "meta-faces", "edges"):
        table.add_column(column, justify="left" if column in ("id", "status", "Zingg") else "right")
    for row in rows:
        dims = row.get("dimensions_m") or [row.get("length_m"), row.get("intermediate_m"), row.get("short_m")]
        table.add_row(
            str(row["id"]), str(row.get("status", "")), f"{row['mass_kg']:.0f}",
            " x ".join(f"{d:.2f}" for d in dims), str(row["zingg_class"]),
            f"{row['sphericity']:.2f}" if row.get("sphericity") is not None else "",
            f"{row['stackability']:.2f}" if row.get("stackability") is not None else "",
            str(row.get("meta_faces", row.get("meta_face_count", ""))), str(row.get("edges", row.get("edge_count", ""))),
        )
    return table


def _load_digitize_config(path):
    from drystone.config import load_config
    from drystone.stones.digitize import DigitizeConfig

    return load_config(DigitizeConfig, path)


DEMO = {"wall": "demo", "stones": 48, "size_range": (0.4, 0.65), "inventory_min": 20, "inventory_max": 30,
        "seeds": 3000, "top": 600, "passes": 1, "position_sigma_m": 0.03, "rotation_sigma_deg": 3.0,
        "grasp_planning": False, "spread_seeds": False}
"""The main job's embedded defaults: a 2 m x 0.8 m wall from 48 site stones, in about 10 minutes on 2 cores
(quiet: seed 0 complete in 6.9 min, seed 1 in 6.8 min, on a day this machine ran ~30 % faster than when seed 0
took 9.7 min; with 36 site stones and 24 at most in the inventory seed 0 stopped at 5.6 min, the stones left too
round for the sockets left).
It picks with the stand-in grasp: with planned grasps (``drystone build --wall demo``) a third of the
site stones get no valid grasp on their perceived segment and most wall placements no pick-and-place
plan yet, so the demo wall would stay a few stones high (README, "What works today").
It seeds with the paper's closest pairs (``BuildConfig.spread_seeds`` off): the 2 m wall has no middle
far from its ends to starve, and on the same quiet machine the demo took 8.9 min that way and 11.1 min
with the seeds spread (both complete, 17 stones after 11 planner iterations, every stone at rest)."""


def _build_progress(console):
    """A ``progress(what, figures)`` callback for the construction loop: one status line per event."""
    import math
    import time

    start = time.perf_counter()

    def progress(what: str, figures: dict) -> None:
        elapsed = time.perf_counter() - start
        if what == "placed" and figures.get("skipped"):
            reason = figures.get("reason", "its planned pose runs into a stone placed before it, as built")
            console.print(f"[{elapsed:6.0f} s] skipped {figures['stone']} (step {figures['step']}): {reason}")
        elif what == "placed":
            removed = f", {figures['removed']} taken out" if figures["removed"] else ""
            console.print(f"[{elapsed:6.0f} s] placed {figures['stone']} (step {figures['step']}, error "
                          f"{100 * figures['error_m']:.0f} cm{removed}): {figures['placed']} stones in the wall, highest at "
                          f"{figures['top_m']:.2f} of {figures['design_height_m']:.2f} m")
        elif what == "reached":
            reached, target = figures["fraction"], figures["target"]
            # linear in the share reached; not before a tenth of it (a sliver of the top extrapolates to days)
            eta = f", ETA ~{elapsed * (target - reached) / reached / 60:.0f} min" if 0.1 * target <= reached < target else ""
            # rounded down: 79.96 % must not read as the 80 % that completes the wall
            console.print(f"[{elapsed:6.0f} s] {figures['placed']} stones in the wall; its top reaches the design's over "
                          f"{math.floor(100 * reached)} % of it (complete at {100 * target:.0f} %){eta}")
        elif what == "planned":
            console.print(f"[{elapsed:6.0f} s] planner iteration {figures['iteration']}: {figures['placements']} placements "
                          f"in {figures['seconds']:.0f} s" + (f" ({figures['reason']})" if figures["reason"] else ""))
        elif what == "inventory" and "picking" in figures:
            console.print(f"[{elapsed:6.0f} s] picking, scanning and storing {figures['picking']} stones "
                          f"({figures['inventory']} in the inventory)")
        elif what == "inventory" and "not_picked" in figures:
            console.print(f"[{elapsed:6.0f} s] site stone {figures['not_picked']} left on the site: {figures['reason']}")
        elif what == "wall settled":
            console.print(f"[{elapsed:6.0f} s] the whole wall settled ({figures['stones']} stones, most moved "
                          f"{100 * figures['max_translation_m']:.1f} cm): {figures['fell']} fell and were taken out, "
                          f"{figures['disturbed']} refined again")
        elif what == "taken out":
            console.print(f"[{elapsed:6.0f} s] took out {figures['stone']} (step {figures['step']}) to widen the socket "
                          f"beside it, set aside: {figures['placed']} stones in the wall")
        elif what == "finished":
            console.print(f"[{elapsed:6.0f} s] {figures['status']}: {figures['reason']}")

    return progress


def _run_build(args: argparse.Namespace, *, defaults: dict | None = None) -> int:
    from drystone.construction.assessment import assess_and_report
    from drystone.construction.loop import BuildConfig, build_wall, resume_build
    from drystone.planning.physics_check import ConvexPartsCache
    from drystone.planning.wall import example_design, load_wall_design
    from drystone.sim.execution import ExecutionErrorConfig
    from drystone.twin.database import Inventory

    console = _console()
    defaults = defaults or {}
    parts = ConvexPartsCache(_cache_directory(args.db) / "convex")
    with Inventory(args.db) as database:
        if args.resume is not None:
            build_id = None if args.resume == "latest" else int(args.resume)
            console.print(f"drystone {__version__}: resuming build {args.resume} in {database.url}")
            outcome = resume_build(database, build_id, parts=parts, workers=args.workers, progress=_build_progress(console),
                                   max_iterations=args.max_iterations)
        else:
            wall = getattr(args, "wall", None) or defaults.get("wall")
            if not wall:
                raise DrystoneError("build needs --wall DESIGN.toml (or --resume)")
            design = example_design(wall) if wall in ("demo", "freestanding", "retaining_curved") and not Path(wall).exists() \
                else load_wall_design(wall)
            size = tuple(args.size_range) if args.size_range else defaults.get("size_range", (0.4, 1.0))
            execution = ExecutionErrorConfig(position_sigma_m=args.position_error or defaults.get("position_sigma_m", 0.05),
                                             rotation_sigma_deg=args.rotation_error or defaults.get("rotation_sigma_deg", 5.0))
            config = BuildConfig(site_stones=args.stones or defaults.get("stones", 60), stone_size_range_m=size,
                                 inventory_min=args.inventory_min or defaults.get("inventory_min", 20),
                                 inventory_max=args.inventory_max or defaults.get("inventory_max", 40), seed=args.seed,
                                 planner_seeds=args.seeds or defaults.get("seeds", 20_000),
                                 planner_top=args.top or defaults.get("top", 5_000),
                                 planner_passes=args.passes or defaults.get("passes", 2),
                                 spread_seeds=not getattr(args, "paper_seeds", False) and defaults.get("spread_seeds", True),
                                 core_seeds=bool(getattr(args, "core_seeds", False)) and not getattr(args, "paper_seeds", False),
                                 simulated_scan=not args.perfect_scan, max_iterations=args.max_iterations, execution=execution,
                                 grasp_planning=not getattr(args, "stand_in_grasp", False) and defaults.get("grasp_planning", True),
                                 finding=getattr(args, "finding", None) or defaults.get("finding", "perception"),
                                 site_folder=str(Path(args.import_folder).resolve()) if getattr(args, "import_folder", None) else None,
                                 site_units=getattr(args, "units", None), site_scale=getattr(args, "scale", 1.0))
            supply = f"the meshes in {config.site_folder}" if config.site_folder else f"{config.site_stones} generated site stones"
            console.print(f"drystone {__version__}: building {design.name!r} ({design.max_height_m:.1f} m high) from "
                          f"{supply} into {database.url}")
            outcome = build_wall(design, database=database, config=config, parts=parts, workers=args.workers,
                                 progress=_build_progress(console))
        console.print(f"build {outcome.build_id} {outcome.status}: {outcome.reason}; {outcome.placed} stones in the wall "
                      f"after {outcome.iterations} planner iterations, {outcome.compute_s / 60:.1f} min of compute")
        if args.out:
            paths = assess_and_report(database, outcome.build_id, args.out, parts=parts)
            console.print(f"report: {', '.join(str(p) for p in paths.values())}")
    return 0 if outcome.status != "stopped" else 1


def cmd_build(args: argparse.Namespace) -> int:
    return _run_build(args)


def cmd_run(args: argparse.Namespace) -> int:
    return _run_build(args, defaults=DEMO)


def _build_id(database, build: int | None) -> int:
    builds = database.builds()
    if not builds:
        raise DrystoneError(f"no build in {database.url}")
    return int(builds[-1]["id"]) if build is None else int(build)


def cmd_probe(args: argparse.Namespace) -> int:
    from drystone.construction.assessment import probe_build
    from drystone.construction.probing import ProbeConfig
    from drystone.planning.physics_check import ConvexPartsCache
    from drystone.twin.database import Inventory

    with Inventory(args.db, create=False) as database:
        build_id = _build_id(database, args.build)
        summary = probe_build(database, build_id, parts=ConvexPartsCache(_cache_directory(args.db) / "convex"),
                              config=ProbeConfig(threshold_weight_fraction=args.threshold, directions=args.directions))
    console = _console()
    console.print(f"build {build_id}: probed {summary['probed']} stones in {summary['directions']} directions at "
                  f"{args.threshold:g} x their weight; {summary['moved']} moved ({summary['slip']} slipped, {summary['rock']} rocked)")
    for stone in summary["stones"]:
        console.print(f"  {stone['stone_id']}: {stone['kind']} at {stone['force_N']:.0f} N "
                      f"({stone['force_over_weight']:.2f} x its weight)" if stone["force_N"] is not None else f"  {stone['stone_id']}: {stone['kind']}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from drystone.construction.assessment import assess_and_report
    from drystone.planning.physics_check import ConvexPartsCache
    from drystone.twin.database import Inventory

    with Inventory(args.db, create=False) as database:
        build_id = _build_id(database, args.build)
        paths = assess_and_report(database, build_id, args.out, parts=ConvexPartsCache(_cache_directory(args.db) / "convex"),
                                  probe=not args.no_probe)
    _console().print(f"build {build_id}: wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def cmd_classifier(args: argparse.Namespace) -> int:
    from drystone.planning import training

    console = _console()
    if args.classifier == "dataset":
        with _progress() as bar:
            task = bar.add_task("walls", total=args.walls)
            training.generate_dataset(
                args.dir, config=training.DatasetConfig(walls=args.walls, seed=args.seed), parts_directory=args.parts,
                progress=lambda done, total, k: bar.update(task, completed=done, description=f"walls ({k} candidates)"))
        return 0
    if args.classifier == "train":
        train, test = training.train_from_directory(args.dir, args.out, labels_csv=args.labels,
                                                    config=training.TrainingConfig(**({} if args.epochs is None else
                                                                                     {"epochs": args.epochs})))
        console.print(f"train: {train.summary()}\ntest (held-out walls): {test.summary()}")
        return 0
    console.print(training.evaluate_from_directory(args.dir, model=args.model, labels_csv=args.labels).summary())
    return 0


def cmd_segment(args: argparse.Namespace) -> int:
    from drystone.perception import segment_training

    if args.segment == "dataset":
        from drystone.sim.camera import render_dataset
        from drystone.sim.piles import load_stone_meshes

        width, height = (int(v) for v in args.size.lower().split("x"))
        try:
            hfov = tuple(float(v) for v in args.hfov.split(","))
        except ValueError:
            hfov = ()
        if len(hfov) != 2 or not 0 < hfov[0] <= hfov[1] < 180:
            raise DrystoneError(f"--hfov must be MIN,MAX degrees with 0 < MIN <= MAX < 180, got {args.hfov!r}")
        render_dataset(args.dir, args.count, seed=args.seed, image_size=(width, height), views_per_pile=args.views_per_pile,
                       machine_fraction=args.machine_fraction, hfov_deg_range=hfov,
                       meshes=load_stone_meshes(args.real_stones, units=args.units, scale=args.scale) if args.real_stones else None)
        return 0
    return {"train": segment_training.segment_train_command, "evaluate": segment_training.segment_evaluate_command,
            "finetune": segment_training.segment_finetune_command}[args.segment](args)


def cmd_perceive(args: argparse.Namespace) -> int:
    from drystone.perception.instances import InstanceMapConfig
    from drystone.perception.simulated import SimulatedSiteConfig, perceive_simulated_site, write_outputs

    console = _console()
    folder = None if args.site in ("pile", "scatter") else str(Path(args.site))
    if folder is not None and not Path(folder).is_dir():
        raise DrystoneError(f"--site must be pile, scatter or a folder of stone meshes; {folder} is none of these")
    config = SimulatedSiteConfig(n_stones=args.stones, layout="scatter" if args.site == "scatter" else "pile", seed=args.seed,
                                 views=args.views, meshes_folder=folder, units=args.units, scale=args.scale, oracle=args.oracle,
                                 mapping=InstanceMapConfig(hidden_point_removal=not args.no_hpr, label_diffusion=not args.no_diffusion,
                                                           **({"split": None} if args.no_split else {}),
                                                           **({"merge": None} if args.no_merge else {})))
    segmenter = None
    if args.model and not args.oracle:
        from drystone.perception.segment2d import StoneSegmenter

        segmenter = StoneSegmenter.load(args.model)

    def progress(stage: str, figures: dict) -> None:
        shown = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in figures.items())
        console.print(f"{stage}: {shown}")

    result = perceive_simulated_site(config, segmenter=segmenter, progress=progress)
    paths = write_outputs(result, args.out)
    m = result.metrics
    console.print(f"{m.predicted} instances for {len(result.pile.stones)} stones: AP50 {m.ap50:.2f}, precision {m.precision:.2f}, "
                  f"recall {m.recall:.2f} ({m.recall_visible:.2f} of the {m.visible} more than 30 % visible), mean IoU "
                  f"{m.mean_iou:.2f}; {result.seconds['per_frame']:.2f} s per frame")
    console.print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    try:
        from drystone.viewer import ViewerConfig, run
    except ImportError as error:  # pragma: no cover - the viewer extra is missing
        raise DrystoneError(f"the viewer needs viser: pip install 'drystone[viewer]' ({error})") from None
    return run(args.db, host=args.host, port=args.port, terrain=args.terrain, config=ViewerConfig(second_pass=args.meshes),
               print_url=lambda url: _console().print(f"drystone viewer at {url} (read-only; Ctrl-C stops it)"))


def cmd_inventory_simulate(args: argparse.Namespace) -> int:
    from drystone.construction.inventory import build_simulated_inventory
    from drystone.twin.database import Inventory

    console = _console()
    console.print(f"drystone {__version__}: building a simulated inventory of {args.count} stones "
                  f"(generate, grasp, scan in hand, digitize) into {args.db or 'the default database'}")
    with Inventory(args.db) as database, _progress() as bar:
        task = bar.add_task("digitizing", total=args.count)
        results = build_simulated_inventory(
            args.count, seed=args.seed, database=database, config=_load_digitize_config(args.config),
            workers=args.workers, progress=lambda stone_id, done, total: bar.update(task, completed=done, description=stone_id),
        )
        url = database.url
    rows = [dict(summary, status="in_inventory") for summary, _ in results]
    console.print(_summary_table(rows, f"{len(rows)} stones added to {url}"))
    errors = sorted(truth.volume_error for _, truth in results)
    centroid = sorted(truth.centroid_error_m for _, truth in results)
    console.print(f"against the generated truth: median volume error {100 * errors[len(errors) // 2]:.2f} %, "
                  f"median centroid error {100 * centroid[len(centroid) // 2]:.2f} cm")
    return 0


def cmd_stones_generate(args: argparse.Namespace) -> int:
    from drystone.geometry.io import atomic_write_bytes
    from drystone.sim.stones import generate_stones

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    manifest = []
    for i, stone in enumerate(generate_stones(args.count, seed=args.seed)):
        name = f"stone_{i:03d}.{args.format}"
        atomic_write_bytes(out / name, stone.to_trimesh().export(file_type=args.format))
        manifest.append({"file": name, "form": stone.form, "material": stone.material, "zingg_class": stone.zingg_class,
                         "density_kg_m3": stone.density_kg_m3, "volume_m3": stone.volume_m3,
                         "axes_m": stone.target_axes_m.tolist(), "seed": stone.seed, "units": "m"})
    atomic_write_bytes(out / "manifest.json", json.dumps(manifest, indent=2).encode())
    _console().print(f"wrote {len(manifest)} stones (metres) and manifest.json to {out}")
    return 0


def cmd_stones_scan(args: argparse.Namespace) -> int:
    import numpy as np

    from drystone.geometry.io import read_mesh
    from drystone.sim.inhand_scan import simulate_inhand_scan, write_scan

    out = Path(args.out)
    with _progress() as bar:
        task = bar.add_task("scanning", total=len(args.meshes))
        for i, mesh_path in enumerate(args.meshes):
            vertices, faces, _ = read_mesh(mesh_path, units=args.units)
            scan = simulate_inhand_scan(vertices, faces, rng=np.random.default_rng(args.seed + i))
            write_scan(scan, out / f"{Path(mesh_path).stem}_scan.{args.format}")
            bar.update(task, advance=1, description=Path(mesh_path).name)
    _console().print(f"wrote {len(args.meshes)} scans (end-effector frame, metres, JSON sidecars) to {out}")
    return 0


def _store_each(paths: Sequence[str], make, args: argparse.Namespace, verb: str) -> int:
    """Run ``make(path)`` for each path and store the stones; failures are reported, not stored."""
    from drystone.twin.database import Inventory

    console = _console()
    stored, failed = [], []
    with Inventory(args.db) as database, _progress() as bar:
        task = bar.add_task(verb, total=len(paths))
        for path in paths:
            bar.update(task, description=Path(path).name)
            try:
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    result = make(path)
                for warning in caught:
                    console.print(f"[yellow]warning[/]: {warning.message}")
                database.add(result.stone, status="in_inventory", source=str(path))
                stored.append(dict(result.stone.summary(), status="in_inventory"))
            except DrystoneError as error:
                failed.append((path, error))
                console.print(f"[red]{Path(path).name}: {error}[/] (nothing stored)")
            bar.update(task, advance=1)
        url = database.url
    if stored:
        console.print(_summary_table(stored, f"{len(stored)} stones added to {url}"))
    return 1 if failed else 0


def cmd_digitize(args: argparse.Namespace) -> int:
    from drystone.stones.digitize import digitize_scan_file

    config = _load_digitize_config(args.config)
    if args.id and len(args.scans) > 1:
        raise DrystoneError("--id names one stone; give one scan with it")
    return _store_each(
        args.scans,
        lambda path: digitize_scan_file(path, units=args.units, stone_id=args.id, density_kg_m3=args.density, config=config),
        args, "digitizing",
    )


def cmd_inventory_import(args: argparse.Namespace) -> int:
    from drystone.geometry.io import MESH_SUFFIXES
    from drystone.stones.digitize import import_mesh_file

    folder = Path(args.folder)
    if not folder.is_dir():
        raise DrystoneError(f"{folder} is not a folder")
    paths = sorted(str(p) for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not paths:
        raise DrystoneError(f"no meshes ({', '.join(MESH_SUFFIXES)}) in {folder}")
    config = _load_digitize_config(args.config)
    return _store_each(
        paths,
        lambda path: import_mesh_file(path, units=args.units, scale=args.scale, density_kg_m3=args.density, config=config,
                                      stone_id=f"{args.prefix}{Path(path).stem}"),
        args, "importing",
    )


def cmd_inventory_list(args: argparse.Namespace) -> int:
    from drystone.twin.database import Inventory

    with Inventory(args.db, create=False) as database:
        rows = database.list(status=args.status)
        url = database.url
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
    else:
        _console().print(_summary_table(rows, f"{len(rows)} stones in {url}"))
    return 0


def cmd_inventory_show(args: argparse.Namespace) -> int:
    from drystone.twin.database import Inventory

    with Inventory(args.db, create=False) as database:
        stone = database.get(args.id)
        history = database.history(args.id)
    form = {name: (value.tolist() if hasattr(value, "tolist") else value) for name, value in vars(stone.form).items()}
    info = dict(stone.summary(), form=form, provenance=stone.provenance, history=history)
    print(json.dumps(info, indent=2, default=str))
    return 0


def cmd_inventory_export(args: argparse.Namespace) -> int:
    from drystone.twin.database import Inventory
    from drystone.twin.export import export_stone

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with Inventory(args.db, create=False) as database:
        ids = [row["id"] for row in database.list()] if args.all else args.ids
        if not ids:
            raise DrystoneError("name stones to export, or --all")
        for stone_id in ids:
            export_stone(database.get(stone_id), out / f"{stone_id}.{args.format}", full=not args.low)
    _console().print(f"exported {len(ids)} stones as {args.format} to {out}")
    return 0


def cmd_wall_build(args: argparse.Namespace) -> int:
    from drystone.planning.outputs import write_wall
    from drystone.planning.wall import load_wall

    summary = write_wall(load_wall(args.design, units=args.units), args.out)
    print(json.dumps(summary, indent=2))
    _console().print(f"wrote bounding_volume.ply, centre_surface.ply and wall.json to {args.out}")
    return 0


def _planning_inputs(args: argparse.Namespace):
    """The wall, the scene (default: flat ground at the foundation) and the inventory's stones."""
    from drystone.planning.scene import Scene
    from drystone.planning.wall import load_wall
    from drystone.twin.database import Inventory

    wall = load_wall(args.wall, units=args.units)
    with Inventory(args.db, create=False) as database:
        stones = database.get_all(status="in_inventory")
        if args.scene:
            scene = Scene.load(args.scene, stone_lookup=database.get)
        else:
            lower = wall.volume_vertices[:, :2].min(axis=0) - 3.0
            upper = wall.volume_vertices[:, :2].max(axis=0) + 3.0
            scene = Scene.flat_ground(tuple(lower), tuple(upper), z_m=wall.foundation_z_m)
    if not stones:
        raise DrystoneError("the inventory holds no stones with status in_inventory")
    return wall, scene, stones


def cmd_plan_seeds(args: argparse.Namespace) -> int:
    import time

    from drystone.planning.outputs import write_seeding
    from drystone.planning.rim import RimConfig, find_rim
    from drystone.planning.seeding import seed_candidates

    console = _console()
    wall, scene, stones = _planning_inputs(args)
    start = time.perf_counter()
    rim = find_rim(wall, scene, config=RimConfig(core_frames=args.core_seeds))
    if not rim.ok:
        console.print(f"no rim: {rim.reason}")
        return 1
    seeds = seed_candidates(wall, rim, stones, seed=args.seed)
    elapsed = time.perf_counter() - start
    paths = write_seeding(args.out, wall, scene, rim, seeds, stones, sample=args.sample)
    console.print(f"{len(rim.points)} rim frames ({int(rim.is_key.sum())} key, {int(rim.is_seed.sum())} seed), "
                  f"{len(rim.core_points)} core frames, "
                  f"{len(seeds)} seeds from {len(stones)} stones in {elapsed:.2f} s; wrote {', '.join(p.name for p in paths)} to {args.out}")
    return 0


def cmd_plan_register(args: argparse.Namespace) -> int:
    import time

    from drystone.planning.outputs import write_candidates
    from drystone.planning.physics_check import (
        ConvexPartsCache,
        physics_world,
        register_and_check,
    )
    from drystone.planning.registration import search_space
    from drystone.planning.rim import find_rim
    from drystone.planning.seeding import SeedingConfig, seed_candidates

    console = _console()
    wall, scene, stones = _planning_inputs(args)
    start = time.perf_counter()
    rim = find_rim(wall, scene)
    if not rim.ok:
        console.print(f"no rim: {rim.reason}")
        return 1
    seeds = seed_candidates(wall, rim, stones, seed=args.seed, config=SeedingConfig(max_seeds=args.seeds))
    console.print(f"{len(seeds)} seeds from {len(stones)} stones in {time.perf_counter() - start:.1f} s")
    parts = ConvexPartsCache(_cache_directory(args.db) / "convex")
    with _progress() as bar:
        task = bar.add_task("convex parts", total=len(stones) + len(scene.placed))
        for stone in list(stones) + [p.stone for p in scene.placed]:
            parts(stone)
            bar.advance(task)
        space = search_space(wall, scene)
        world = physics_world(scene, parts)
        progress = _stage_progress(bar)
        start = time.perf_counter()
        checked = register_and_check(stones, seeds.stone_index, seeds.T_world_stone, space, world, parts, top=args.top,
                                     passes=args.passes, workers=args.workers or (os.cpu_count() or 1), progress=progress)
    elapsed = time.perf_counter() - start
    paths = write_candidates(args.out, wall, scene, checked, stones, sample=args.sample)
    console.print(f"{int(checked.survived.sum())} of the top {len(checked)} candidates survived the physics check "
                  f"({elapsed:.0f} s); wrote {', '.join(p.name for p in paths)} to {args.out}")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from drystone.planning.executor import LocalExecutor
    from drystone.planning.outputs import write_plan
    from drystone.planning.physics_check import ConvexPartsCache
    from drystone.planning.planner import PlannerConfig, plan
    from drystone.planning.seeding import SeedingConfig

    if not args.wall:
        raise DrystoneError("plan needs --wall (or a stage: plan seeds | plan register)")
    console = _console()
    wall, scene, stones = _planning_inputs(args)
    config = PlannerConfig(seeding=SeedingConfig(max_seeds=args.seeds), top=args.top, passes=args.passes, seed=args.seed)
    parts = ConvexPartsCache(_cache_directory(args.db) / "convex")
    graspable = None
    if args.grasps:
        import numpy as np

        from drystone.construction.handling import GraspAtTarget
        graspable = GraspAtTarget(scene, rng=np.random.default_rng([args.seed, 6]))
    with _progress() as bar:
        progress = _stage_progress(bar)
        result = plan(scene, wall, stones, config=config, parts=parts, executor=LocalExecutor(args.workers),
                      progress=progress, graspable=graspable)
    paths = write_plan(args.out, wall, scene, result, stones)
    timings = ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in result.timings_s.items())
    counts = ", ".join(f"{name} {value}" for name, value in result.counts.items())
    if not result.ok:
        console.print(f"no placement: {result.reason} ({counts}; {timings})")
        return 1
    console.print(f"{len(result.placements)} placements ({counts}); {timings}; subset by {result.subset_method} "
                  f"(gap {100 * result.subset_gap:.2f} %); wrote {', '.join(p.name for p in paths)} to {args.out}")
    return 0


def _cache_directory(db: str | None) -> Path:
    """Where derived data (convex decompositions) is kept: beside a SQLite database file, else ./."""
    from drystone.twin.database import database_url

    url = database_url(db)
    if not url.startswith("sqlite:///"):
        return Path(".drystone-cache")
    return Path(url.removeprefix("sqlite:///")).resolve().parent / ".drystone-cache"


def cmd_terrain_design(args: argparse.Namespace) -> int:
    from drystone.excavation.design import design_terrain
    from drystone.excavation.heightmap import read_heightmap, write_heightmap
    from drystone.geometry.io import atomic_write_bytes

    survey = read_heightmap(args.survey, units=args.units, cell_size_m=args.cell)
    design = design_terrain(args.design, survey)
    out = Path(args.out)
    write_heightmap(out, design.heights)
    sidecar = {"design": design.name, "mode": design.mode, "units": "m", "design_line_m": design.design_line_m.tolist(),
               "designed_area_m2": float(design.area.sum() * survey.cell_area_m2)}
    atomic_write_bytes(out.with_suffix(".json"), json.dumps(sidecar, indent=2).encode())
    change = (design.heights.heights_m - survey.heights_m)[design.area]
    area = survey.cell_area_m2
    _console().print(f"designed {sidecar['designed_area_m2']:.0f} m^2 ({design.mode}): cut {-change[change < 0].sum() * area:.1f} m^3, "
                     f"fill {change[change > 0].sum() * area:.1f} m^3; wrote {out} and {out.with_suffix('.json')} (design line)")
    return 0


def cmd_excavate(args: argparse.Namespace) -> int:
    from drystone.config import load_config
    from drystone.excavation.design import design_terrain
    from drystone.excavation.heightmap import read_heightmap
    from drystone.excavation.metrics import surface_error
    from drystone.excavation.report import write_report
    from drystone.sim.soil import SimulatedExcavationConfig, simulate_excavation

    config = load_config(SimulatedExcavationConfig, args.config)
    if args.max_cycles is not None:
        import dataclasses

        config = dataclasses.replace(config, planner=dataclasses.replace(config.planner, max_cycles=args.max_cycles))
    survey = read_heightmap(args.survey, units=args.units, cell_size_m=args.cell)
    design = design_terrain(args.design, survey)
    console = _console()
    console.print(f"excavating {design.name or args.design} on simulated soil (seed {args.seed}): "
                  f"{design.area.sum() * survey.cell_area_m2:.0f} m^2 designed")
    with _progress() as bar:
        task = bar.add_task("cycles", total=config.planner.max_cycles)
        result, site = simulate_excavation(survey, design, seed=args.seed, config=config, progress=lambda entry: bar.update(
            task, completed=entry["cycle"] + 1, description=f"removed {entry['volume_removed_m3']:6.1f} m^3, "
                                                           f"mean |error| {entry['mean_abs_error_m']:.3f} m"))
    error = surface_error(result.final, design)
    paths = write_report(args.out, result, error, extra={"true_ground_error": surface_error(site.truth(), design).to_dict(),
                                                         "seed": args.seed})
    console.print(f"{result.reason} after {result.cycles} cycles: {result.volume_removed_m3:.1f} m^3 removed; final survey vs design "
                  f"MAE {error.mae_m:.3f} +- {error.abs_std_m:.3f} m, RMSE {error.rmse_m:.3f} m; report in {paths['report'].parent}")
    return 0 if result.ok else 1


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="drystone", description="Robotic dry stone construction: plan and simulate.")
    parser.add_argument("--version", action="version", version=f"drystone {__version__}")
    commands = parser.add_subparsers(dest="command", required=True)

    def with_db(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
        p.add_argument("--db", help="database URL or SQLite file (default: $DRYSTONE_DB or ./drystone.db)")
        return p

    def with_build(p: argparse.ArgumentParser, *, main_job: bool) -> argparse.ArgumentParser:
        with_db(p)
        if not main_job:
            p.add_argument("--wall", help="the wall design (TOML), or a shipped one: demo, freestanding, retaining_curved")
            p.add_argument("--import", dest="import_folder", default=None, metavar="FOLDER",
                           help="meshes of real stones to lie on the site instead of generated ones")
            p.add_argument("--units", default=None, help="units of the imported meshes (m, cm, mm, ...)")
            p.add_argument("--scale", type=float, default=1.0, help="scale of the imported meshes (e.g. 5 for hand-sized scans)")
        p.add_argument("--stones", type=int, default=None, help="generated stones on the site (default 60; demo 48)")
        p.add_argument("--size-range", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None,
                       help="range of the stones' intermediate axis, metres (default 0.4 1.0; demo 0.4 0.65)")
        p.add_argument("--inventory-min", type=int, default=None, help="inventory topped up to this before each iteration (20)")
        p.add_argument("--inventory-max", type=int, default=None, help="and to this when the planner finds nothing (40; demo 30)")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--seeds", type=int, default=None, help="planner seeds per iteration (default 20000; demo 3000)")
        p.add_argument("--top", type=int, default=None, help="n_top sent to physics (default 5000; demo 600)")
        p.add_argument("--passes", type=int, choices=(1, 2), default=None, help="registration+physics passes (2; demo 1)")
        p.add_argument("--paper-seeds", action="store_true",
                       help="seed with the paper's n closest descriptor pairs instead of every socket of the rim "
                            "(BuildConfig.spread_seeds; the demo always does)")
        p.add_argument("--core-seeds", action="store_true",
                       help="seed the hollows of the wall's core too (BuildConfig.core_seeds; not in the paper, off: "
                            "measured, it did not fill the core)")
        p.add_argument("--perfect-scan", action="store_true", help="digitize from the true meshes instead of simulated scans")
        p.add_argument("--finding", choices=("perception", "truth"), default=None,
                       help="find site stones with the perception pipeline (default) or by the simulation's truth")
        p.add_argument("--stand-in-grasp", action="store_true",
                       help="pick with the stand-in grasp that always holds, instead of planned grasps executed in MuJoCo "
                            "(drystone run always does)")
        p.add_argument("--position-error", type=float, default=None,
                       help="machine release error, std per horizontal axis, metres (0.05; demo 0.03)")
        p.add_argument("--rotation-error", type=float, default=None,
                       help="machine release error, std of the rotation angle, degrees (5; demo 3)")
        p.add_argument("--max-iterations", type=int, default=200,
                       help="planner iterations in this run (200); a build that reaches it can be resumed")
        p.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
        p.add_argument("--resume", nargs="?", const="latest", default=None, metavar="BUILD_ID",
                       help="continue an interrupted build (default: the latest running one)")
        p.add_argument("--out", default="drystone-run" if main_job else None, help="folder for the report")
        return p

    run = with_build(commands.add_parser(
        "run", help="the main job on its embedded defaults: build a 2 m x 0.8 m wall in simulation, with its report"),
        main_job=True)
    run.set_defaults(func=cmd_run)
    build_command = with_build(commands.add_parser("build", help="build a wall in simulation, closed loop (resumable)"),
                       main_job=False)
    build_command.set_defaults(func=cmd_build)
    classifier = commands.add_parser("classifier", help="the placeability classifier: dataset, train, evaluate") \
        .add_subparsers(dest="classifier", required=True)
    dataset = classifier.add_parser("dataset", help="generate walls and label their stable candidates (resumable)")
    dataset.add_argument("dir")
    dataset.add_argument("--walls", type=int, default=40)
    dataset.add_argument("--seed", type=int, default=0)
    dataset.add_argument("--parts", default=None, help="folder to keep convex decompositions in")
    train = classifier.add_parser("train", help="train on every wall but the held-out ones")
    train.add_argument("dir")
    train.add_argument("--out", required=True, help="the model file to write")
    train.add_argument("--labels", help="CSV of candidate_id,0|1: your own labels")
    train.add_argument("--epochs", type=int, default=None, help="passes over the training set (default: TrainingConfig's)")
    evaluate = classifier.add_parser("evaluate", help="accuracy, precision and recall of a model")
    evaluate.add_argument("dir")
    evaluate.add_argument("--model", help="model file (default: the shipped one)")
    evaluate.add_argument("--labels", help="CSV of candidate_id,0|1: your own labels")
    for sub in (dataset, train, evaluate):
        sub.set_defaults(func=cmd_classifier)
    segment = commands.add_parser("segment", help="the 2D stone segmenter: dataset, train, evaluate, finetune") \
        .add_subparsers(dest="segment", required=True)
    seg_dataset = segment.add_parser("dataset", help="render simulated stone piles with per-pixel instance truth (resumable)")
    seg_dataset.add_argument("dir")
    seg_dataset.add_argument("--count", type=int, default=600)
    seg_dataset.add_argument("--seed", type=int, default=1)
    seg_dataset.add_argument("--size", default="320x240", help="WIDTHxHEIGHT (default 320x240)")
    seg_dataset.add_argument("--views-per-pile", type=int, default=8)
    seg_dataset.add_argument("--machine-fraction", type=float, default=0.0, help="share of views from the cabin, the arm in sight")
    seg_dataset.add_argument("--hfov", default="55,75",
                             help="MIN,MAX horizontal field of view of the views, degrees (default 55,75; "
                                  "the shipped model's cabin views: 65,75)")
    seg_dataset.add_argument("--real-stones", default=None, help="folder of stone meshes to pile instead of generated ones")
    seg_dataset.add_argument("--units", default="cm", help="units of --real-stones (default cm)")
    seg_dataset.add_argument("--scale", type=float, default=5.0, help="scale of --real-stones (default 5: boulders)")
    seg_train = segment.add_parser("train", help="train a new segmenter on folders of .npz renders (checkpoints as it goes)")
    seg_train.add_argument("dir", nargs="+", help="one or more folders of .npz renders, read one after the other")
    seg_train.add_argument("--out", required=True, help="the model file to write")
    seg_train.add_argument("--test", default=None, help="held-out folder of .npz to evaluate on afterwards")
    seg_train.add_argument("--max-samples", type=int, default=None)
    seg_train.add_argument("--init", default=None, help="continue from this model's weights and settings (default: new weights)")
    seg_train.add_argument("--working-width", type=int, default=None,
                           help="run the network at this image width (with --init: its area thresholds scale along)")
    seg_train.add_argument("--learning-rate", type=float, default=None, help="peak learning rate (default 3e-3)")
    seg_train.add_argument("--small-stone-area", type=float, default=None, dest="small_stone_area_px",
                           help="stones under this many pixels weigh (this / area)^0.5 in the loss, up to 4x (default 0: off)")
    seg_evaluate = segment.add_parser("evaluate", help="mask precision, recall, AP50 at IoU 0.5 on a folder of .npz")
    seg_evaluate.add_argument("dir")
    seg_evaluate.add_argument("--model", default=None, help="model file (default: the shipped one)")
    seg_evaluate.add_argument("--min-area", type=int, default=None, help="true stones under this many pixels are ignored")
    seg_evaluate.add_argument("--json", default=None, help="also write the figures to this file")
    seg_finetune = segment.add_parser("finetune", help="fine-tune on your own labelled images (COCO instance JSON)")
    seg_finetune.add_argument("coco")
    seg_finetune.add_argument("images", help="folder of the images the JSON names")
    seg_finetune.add_argument("--out", required=True)
    seg_finetune.add_argument("--model", default=None, help="model to start from (default: the shipped one)")
    seg_finetune.add_argument("--mix", default=None, help="folder of .npz renders to mix in")
    for sub in (seg_train, seg_finetune):
        sub.add_argument("--minutes", type=float, default=None)
        sub.add_argument("--steps", type=int, default=None)
        sub.add_argument("--threads", type=int, default=None)
        sub.add_argument("--seed", type=int, default=None)
    for sub in (seg_dataset, seg_train, seg_evaluate, seg_finetune):
        sub.set_defaults(func=cmd_segment)
    perceive_command = commands.add_parser("perceive", help="find the stones of a simulated site: camera masks to a 3D instance map")
    perceive_command.add_argument("--site", default="pile",
                                  help='"pile" (heaped, default), "scatter", or a folder of stone meshes to pile (see --units, --scale)')
    perceive_command.add_argument("--stones", type=int, default=25, help="stones on the site (default 25)")
    perceive_command.add_argument("--views", type=int, default=4, help="machine poses it is observed from (default 4)")
    perceive_command.add_argument("--seed", type=int, default=0)
    perceive_command.add_argument("--units", default="cm", help="units of the --site meshes (default cm)")
    perceive_command.add_argument("--scale", type=float, default=5.0, help="scale of the --site meshes (default 5: boulders)")
    perceive_command.add_argument("--model", help="segmenter weights (default: the shipped model)")
    perceive_command.add_argument("--oracle", action="store_true", help="segment with the truth masks (the 3D stage's upper bound)")
    perceive_command.add_argument("--no-hpr", action="store_true", help="without hidden point removal")
    perceive_command.add_argument("--no-diffusion", action="store_true", help="without label diffusion")
    perceive_command.add_argument("--no-split", action="store_true", help="without splitting instances that join touching stones")
    perceive_command.add_argument("--no-merge", action="store_true", help="without merging instances that are fragments of one stone")
    perceive_command.add_argument("--out", default="drystone-perceive", help="folder for instances.ply, metrics.json, frames.png")
    perceive_command.set_defaults(func=cmd_perceive)
    view = with_db(commands.add_parser("view", help="web viewer of the twin: wall, candidates, inventory, history, terrain"))
    view.add_argument("--terrain", metavar="DIR", help="folder of height maps (drystone excavate --out; survey/design maps too)")
    view.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback only)")
    view.add_argument("--port", type=int, default=8080, help="port (a taken one moves to the next free; 0: any)")
    view.add_argument("--meshes", choices=("full", "low", "none"), default="full",
                      help="what replaces the coarse first pass: full meshes, low ones, or nothing (machines without a GPU)")
    view.set_defaults(func=cmd_view)
    probe = with_db(commands.add_parser("probe", help="push a build's stones in physics; report those that slip or rock"))
    probe.add_argument("--build", type=int, default=None, help="build id (default: the latest)")
    probe.add_argument("--threshold", type=float, default=0.3, help="push force as a fraction of each stone's weight (0.3)")
    probe.add_argument("--directions", type=int, default=8, help="horizontal push directions (8)")
    probe.set_defaults(func=cmd_probe)
    report = with_db(commands.add_parser("report", help="check a build (at rest, probing, global checks) and write its report"))
    report.add_argument("--build", type=int, default=None, help="build id (default: the latest)")
    report.add_argument("--out", default="drystone-report", help="folder for report.json, report.html, wall.glb")
    report.add_argument("--no-probe", action="store_true", help="skip stability probing")
    report.set_defaults(func=cmd_report)

    stones = commands.add_parser("stones", help="procedural stones and simulated scans").add_subparsers(dest="stones", required=True)
    generate = stones.add_parser("generate", help="write procedural stone meshes (metres) and a manifest")
    generate.add_argument("--count", type=int, default=10)
    generate.add_argument("--seed", type=int, default=0)
    generate.add_argument("--out", default="stones")
    generate.add_argument("--format", choices=("obj", "ply", "stl"), default="ply")
    generate.set_defaults(func=cmd_stones_generate)
    scan = stones.add_parser("scan", help="simulate in-hand scans of meshes (raw clouds in the end-effector frame)")
    scan.add_argument("meshes", nargs="+")
    scan.add_argument("--units", help="units of the meshes (m, cm, mm, ...; inferred when omitted)")
    scan.add_argument("--seed", type=int, default=0)
    scan.add_argument("--out", default="scans")
    scan.add_argument("--format", choices=("ply", "npy"), default="ply")
    scan.set_defaults(func=cmd_stones_scan)

    digitize = with_db(commands.add_parser("digitize", help="digitize in-hand scans into stones of the inventory"))
    digitize.add_argument("scans", nargs="+", help="PLY, PCD, XYZ or NPY point clouds (a .json sidecar may give units and jaws)")
    digitize.add_argument("--units", help="units of the scans (inferred with a warning when omitted)")
    digitize.add_argument("--density", type=float, help="kg/m^3 (default 2700, gneiss)")
    digitize.add_argument("--id", help="stone id (default: the file name)")
    digitize.add_argument("--config", help="TOML file overriding digitization settings")
    digitize.set_defaults(func=cmd_digitize)

    wall = commands.add_parser("wall", help="target walls").add_subparsers(dest="wall", required=True)
    build = wall.add_parser("build", help="build a wall's bounding volume from a design (TOML) or a centre mesh")
    build.add_argument("design", help="wall design TOML, or an OBJ/PLY centre surface (settings in a .toml beside it)")
    build.add_argument("--units", help="units of a centre mesh")
    build.add_argument("--out", default="wall")
    build.set_defaults(func=cmd_wall_build)
    planner = with_db(commands.add_parser(
        "plan", help="the geometric planner: one iteration (placements to build next), or one of its stages",
        description="Without a stage: one full planner iteration (seeding, TICR, physics, subset, approach) writing "
                    "placements.json for a robot controller and plan.glb for a person."))
    planner.add_argument("--wall", help="wall design TOML or centre mesh (required without a stage)")
    planner.add_argument("--inventory", dest="db", help="the inventory database (same as --db)")
    planner.add_argument("--units", help="units of a centre mesh")
    planner.add_argument("--scene", help="scene JSON (ground and placed stones); default: flat ground at the foundation")
    planner.add_argument("--seed", type=int, default=0)
    planner.add_argument("--seeds", type=int, default=20_000, help="n: seeds kept (paper: about 2x10^4)")
    planner.add_argument("--top", type=int, default=5_000, help="n_top: registered candidates physics-checked (paper: 5x10^3)")
    planner.add_argument("--passes", type=int, default=2, choices=(1, 2), help="registration-plus-physics passes (paper: 2)")
    planner.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    planner.add_argument("--grasps", action="store_true",
                         help="return only placements the gripper (grasping/heap.toml) can grasp at the target")
    planner.add_argument("--out", default="plan")
    planner.set_defaults(func=cmd_plan)
    plan = planner.add_subparsers(dest="plan", required=False, metavar="{seeds,register}")
    seeds = with_db(plan.add_parser("seeds", help="seed candidate placements of the inventory's stones on the wall's rim"))
    seeds.add_argument("--wall", required=True, help="wall design TOML or centre mesh")
    seeds.add_argument("--units", help="units of a centre mesh")
    seeds.add_argument("--scene", help="scene JSON (ground and placed stones); default: flat ground at the foundation")
    seeds.add_argument("--seed", type=int, default=0)
    seeds.add_argument("--sample", type=int, default=20, help="seeded stones drawn in seeding.glb")
    seeds.add_argument("--core-seeds", action="store_true",
                       help="seed the hollows of the wall's core too (RimConfig.core_frames; not in the paper)")
    seeds.add_argument("--out", default="seeds")
    seeds.set_defaults(func=cmd_plan_seeds)
    register = with_db(plan.add_parser("register", help="seed, register by TICR and physics-check candidate placements"))
    register.add_argument("--wall", required=True, help="wall design TOML or centre mesh")
    register.add_argument("--units", help="units of a centre mesh")
    register.add_argument("--scene", help="scene JSON (ground and placed stones); default: flat ground at the foundation")
    register.add_argument("--seed", type=int, default=0)
    register.add_argument("--seeds", type=int, default=20_000, help="n: seeds kept (paper: about 2x10^4)")
    register.add_argument("--top", type=int, default=5_000, help="n_top: registered candidates physics-checked (paper: 5x10^3)")
    register.add_argument("--passes", type=int, default=2, choices=(1, 2), help="registration-plus-physics passes (paper: 2)")
    register.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    register.add_argument("--sample", type=int, default=20, help="surviving candidates drawn in candidates.glb")
    register.add_argument("--out", default="candidates")
    register.set_defaults(func=cmd_plan_register)

    inventory = commands.add_parser("inventory", help="the stone inventory").add_subparsers(dest="inventory", required=True)
    simulate = with_db(inventory.add_parser("simulate", help="generate, scan in hand, digitize and store stones"))
    simulate.add_argument("--count", type=int, default=6, help="stones to generate, scan and digitize (default 6)")
    simulate.add_argument("--seed", type=int, default=0)
    simulate.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    simulate.add_argument("--config", help="TOML file overriding digitization settings")
    simulate.set_defaults(func=cmd_inventory_simulate)
    imp = with_db(inventory.add_parser("import", help="import a folder of meshes (OBJ, PLY, STL, ...) as stones"))
    imp.add_argument("folder")
    imp.add_argument("--units", help="units of the meshes (inferred with a warning when omitted)")
    imp.add_argument("--scale", type=float, default=1.0, help="uniform scale after unit conversion (e.g. 5 for lab-scale stones)")
    imp.add_argument("--density", type=float)
    imp.add_argument("--prefix", default="", help="prefix of the stone ids (ids are the file names)")
    imp.add_argument("--config", help="TOML file overriding digitization settings")
    imp.set_defaults(func=cmd_inventory_import)
    ls = with_db(inventory.add_parser("list", help="list the stones"))
    ls.add_argument("--status", choices=("scanned", "in_inventory", "placed", "removed"))
    ls.add_argument("--json", action="store_true")
    ls.set_defaults(func=cmd_inventory_list)
    show = with_db(inventory.add_parser("show", help="one stone's properties, provenance and history (JSON)"))
    show.add_argument("id")
    show.set_defaults(func=cmd_inventory_show)
    export = with_db(inventory.add_parser("export", help="export stones as PLY, glTF (GLB) or JSON"))
    export.add_argument("ids", nargs="*")
    export.add_argument("--all", action="store_true")
    export.add_argument("--format", choices=("ply", "glb", "gltf", "json"), default="ply")
    export.add_argument("--low", action="store_true", help="export the low-resolution meshes")
    export.add_argument("--out", default="export")
    export.set_defaults(func=cmd_inventory_export)
    terrain = commands.add_parser("terrain", help="terrain design on height maps").add_subparsers(dest="terrain", required=True)
    terrain_design = terrain.add_parser("design", help="apply a design (TOML of operators) to a surveyed height map")
    terrain_design.add_argument("design", help="design TOML (see examples/terraces.toml)")
    terrain_design.add_argument("--survey", required=True, help="surveyed terrain: .asc, .tif, or a point cloud (.ply, .las, .laz)")
    terrain_design.add_argument("--units", help="units of the survey file (m, ft, ...; GeoTIFF: from its CRS)")
    terrain_design.add_argument("--cell", type=float, help="cell size in metres, to grid a point cloud")
    terrain_design.add_argument("--out", default="design.asc", help="designed height map (.asc, .tif, .ply, .las); a .json beside it")
    terrain_design.set_defaults(func=cmd_terrain_design)
    excavate = commands.add_parser("excavate", help="plan and run the excavation of a design on simulated soil, with a report")
    excavate.add_argument("--survey", required=True, help="surveyed terrain: .asc, .tif, or a point cloud (.ply, .las, .laz)")
    excavate.add_argument("--design", required=True, help="design TOML (see examples/terraces.toml)")
    excavate.add_argument("--units", help="units of the survey file (m, ft, ...; GeoTIFF: from its CRS)")
    excavate.add_argument("--cell", type=float, help="cell size in metres, to grid a point cloud")
    excavate.add_argument("--config", help="TOML overriding [machine], [planner] and [soil] settings")
    excavate.add_argument("--max-cycles", type=int, help="stop after this many cycles")
    excavate.add_argument("--seed", type=int, default=0)
    excavate.add_argument("--out", default="excavation", help="folder for final.asc, cycles.csv, report.json and the images")
    excavate.set_defaults(func=cmd_excavate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (DrystoneError, KeyError) as error:
        print(f"drystone: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
