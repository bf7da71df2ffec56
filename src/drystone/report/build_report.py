"""The report of one construction run: report.json with every figure, report.html, wall.glb.

- ``report.json``: the wall metrics (`drystone.construction.metrics.WallMetrics`), the simulated
  machine time (`drystone.report.time_model`), the embodied-carbon estimate
  (`drystone.report.carbon`), the probing and global-check results as given, the timings, and
  each of our figures beside the paper's.
- ``report.html``: one self-contained page that opens offline in a browser: the tables, PNG plots
  embedded as data URIs (height and void ratio over the placement steps, error histograms), and
  the final wall in 3D. The 3D view is drystone's own small WebGL viewer
  (``assets/glb_viewer.js``, MIT, about 270 lines, no libraries) reading ``wall.glb`` embedded
  in the page as base64, with the designed volume M_b drawn translucent. Nothing is fetched: the
  page holds no http(s) address, so it works on a site without a network and from ``file://``.
- ``wall.glb``: the as-built stones at their believed poses (`drystone.twin.export.export_scene`),
  for other tools.

Plots are drawn with matplotlib's Agg backend, as in `drystone.excavation.report`; every file is
written atomically.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from drystone.construction.metrics import WallMetrics
from drystone.errors import InputError
from drystone.geometry.io import atomic_write_bytes
from drystone.planning.wall import WallTarget
from drystone.report.carbon import CarbonAssessment, CarbonFactors, wall_carbon
from drystone.report.time_model import CycleCounts, MachineTime, TimeModel, machine_time
from drystone.stones.record import Stone
from drystone.twin.records import EventRecord, PlacementRecord

REPORT_SCHEMA_VERSION = 1

PAPER_FIGURES: dict[str, dict[str, float]] = {
    "freestanding": {
        "stones_placed": 109,  # Results: "109 unique elements"
        "design_height_m": 4.0,  # 10 m x 1.7 m x 4 m
        "void_ratio": 0.422,  # "Multiscalar construction"
        "position_median_m": 0.108,  # planned vs refined as-placed
        "position_mean_m": 0.128,
        "position_std_m": 0.088,
        "orientation_mean": 0.218,
        "orientation_std": 0.172,
        "placement_min": 17.4,  # "17.4 min per stone placement"
        "scan_min": 4.7,  # "The full scanning sequence took 4.7 min per stone"
        "removal_events": 6,  # Discussion: "6 and about 25 such events"
        "carbon_reduction": 0.41,  # Discussion: "a conservative 41% reduction"
    },
    "retaining": {
        "stones_placed": 938,  # "938 unique elements"
        "design_height_m": 6.0,  # "an apex height of 6 m"
        "void_ratio": 0.402,
        "position_median_m": 0.115,
        "position_mean_m": 0.135,
        "position_std_m": 0.089,
        "orientation_mean": 0.089,
        "orientation_std": 0.111,
        "placement_min": 16.25,  # "16.25 +- 6.88 min per stone placement"
        "scan_min": 4.7,
        "removal_events": 25,  # "about 25"
        "carbon_reduction": 0.41,
    },
}
"""The paper's figures for its two walls (Results and Discussion), keyed by wall."""

_ROWS = (
    ("stones_placed", "stones placed", "", 1.0, "{:.0f}"),
    ("design_height_m", "design height", "m", 1.0, "{:.2f}"),
    ("height_reached_m", "height reached", "m", 1.0, "{:.2f}"),
    ("void_ratio", "void ratio inside M_b", "%", 100.0, "{:.1f}"),
    ("position_median_m", "median positional error", "m", 1.0, "{:.3f}"),
    ("position_mean_m", "mean positional error (Eq. 12)", "m", 1.0, "{:.3f}"),
    ("position_std_m", "  std", "m", 1.0, "{:.3f}"),
    ("orientation_mean", "mean orientation error sin(theta) (Eq. 12)", "", 1.0, "{:.3f}"),
    ("orientation_std", "  std", "", 1.0, "{:.3f}"),
    ("placement_min", "machine time per placement", "min", 1.0, "{:.1f}"),
    ("scan_min", "machine time per scan", "min", 1.0, "{:.1f}"),
    ("removal_events", "stones fallen or removed", "", 1.0, "{:.0f}"),
    ("carbon_reduction", "embodied carbon saved against concrete", "%", 100.0, "{:.0f}"),
)

_VIEWER_ASSET = "glb_viewer.js"


def paper_figures_for(name: str, comparison: Mapping[str, Any] = PAPER_FIGURES) -> tuple[str, dict[str, float]]:
    """The paper's wall to compare a design named ``name`` with, and its figures.

    ``comparison`` is either keyed by wall (like PAPER_FIGURES: "retaining" when the name says so,
    else "freestanding" or the first key) or already one flat dict of figures.
    """
    if comparison and all(isinstance(v, Mapping) for v in comparison.values()):
        keys = list(comparison)
        chosen = next((k for k in keys if k in (name or "").lower()), "freestanding" if "freestanding" in keys else keys[0])
        return chosen, dict(comparison[chosen])
    return "given", dict(comparison or {})


def our_figures(metrics: WallMetrics, time: MachineTime | None, carbon: CarbonAssessment | None) -> dict[str, Any]:
    """Our run's values under the keys of PAPER_FIGURES (plus the height reached).

    Errors are planned vs refined, as the paper measured them, when the run refined its poses,
    else planned vs settled (the simulation's truth); ``error_pair`` says which.
    """
    pair = "planned_vs_refined" if metrics.errors["planned_vs_refined"].n else "planned_vs_settled"
    stats = metrics.errors[pair]
    figures: dict[str, Any] = {
        "stones_placed": metrics.stones_placed, "design_height_m": metrics.design_height_m,
        "height_reached_m": metrics.height_reached_m, "void_ratio": metrics.void_ratio,
        "position_median_m": stats.position_median_m, "position_mean_m": stats.position_mean_m,
        "position_std_m": stats.position_std_m, "orientation_mean": stats.orientation_mean,
        "orientation_std": stats.orientation_std, "removal_events": metrics.removal_events, "error_pair": pair,
    }
    if time is not None:
        figures["placement_min"] = time.per_placement_s / 60.0
        figures["scan_min"] = time.per_scan_s / 60.0
    if carbon is not None:
        figures["carbon_reduction"] = carbon.reduction
    return figures


# ---------------------------------------------------------------------------------------------
# Plots


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _figure_bytes(figure) -> bytes:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    return buffer.getvalue()


def plot_history(metrics: WallMetrics) -> bytes:
    """PNG: height reached and void ratio after each placement step."""
    plt = _pyplot()
    history = metrics.history
    figure, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.6), sharex=True)
    top.plot(history.steps, history.height_m, "-", color="#4477aa", label="height reached")
    top.axhline(metrics.design_height_m, color="k", ls="--", lw=1, label="design height")
    top.set_ylabel("height above foundation (m)")
    top.legend(loc="lower right")
    bottom.plot(history.steps, 100 * history.void_ratio, "-", color="#cc6677", label="whole designed volume")
    bottom.plot(history.steps, 100 * history.void_ratio_below_height, "-", color="#228833", label="below the height reached")
    bottom.set_ylabel("void ratio inside M_b (%)")
    bottom.set_xlabel("placement step")
    bottom.set_ylim(0, 100)
    bottom.legend(loc="lower left")
    data = _figure_bytes(figure)
    plt.close(figure)
    return data


def plot_error_histograms(metrics: WallMetrics) -> bytes:
    """PNG: histograms of the Eq. 12 position and orientation errors for each pose pair that has data."""
    plt = _pyplot()
    pairs = [stats for stats in metrics.errors.values() if stats.n] or list(metrics.errors.values())[:1]
    figure, axes = plt.subplots(len(pairs), 2, figsize=(9, 2.8 * len(pairs)), squeeze=False)
    for row, stats in zip(axes, pairs):
        row[0].hist(stats.positions_m, bins=20, color="#4477aa", edgecolor="white")
        row[0].set_xlabel(f"{stats.pair.replace('_', ' ')}: position error (m)")
        row[0].set_ylabel("placements")
        row[1].hist(stats.orientations, bins=20, range=(0, 1), color="#ee7733", edgecolor="white")
        row[1].set_xlabel(f"{stats.pair.replace('_', ' ')}: orientation error sin(theta)")
        if stats.n:
            row[0].set_title(f"median {stats.position_median_m:.3f} m, mean {stats.position_mean_m:.3f} +- {stats.position_std_m:.3f} m")
            row[1].set_title(f"mean {stats.orientation_mean:.3f} +- {stats.orientation_std:.3f}")
    figure.tight_layout()
    data = _figure_bytes(figure)
    plt.close(figure)
    return data


# ---------------------------------------------------------------------------------------------
# HTML


def _json_ready(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_ready(value.tolist())
    if isinstance(value, np.generic):
        return _json_ready(value.item())
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "to_dict"):
        return _json_ready(value.to_dict())
    return value


def _format(value: Any, scale: float = 1.0, pattern: str = "{:.4g}") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, (int, float, np.number)) and not isinstance(value, bool):
        value = float(value) * scale
        if pattern == "{:.4g}" and abs(value) >= 1000:
            return f"{value:,.0f}"  # no exponent notation for large figures in the tables
        return pattern.format(value)
    return html.escape(str(value))


def _table(rows: Sequence[Sequence[str]], header: Sequence[str]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{cell}</td>" for cell in row) + "</tr>" for row in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _dict_rows(data: Mapping[str, Any], prefix: str = "") -> list[list[str]]:
    rows = []
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            rows.extend(_dict_rows(value, prefix=name + "."))
        elif isinstance(value, (list, tuple)) and len(value) > 12:
            rows.append([html.escape(name), f"{len(value)} values (in report.json)"])
        else:
            rows.append([html.escape(name), _format(value) if not isinstance(value, (list, tuple)) else html.escape(json.dumps(_json_ready(value)))])
    return rows


def _stone_colours(records: Sequence[PlacementRecord]) -> dict[str, list[float]]:
    """Stones coloured by placement order, from dark (first) to light (last)."""
    placed = sorted((r for r in records if r.status in ("placed", "refined")), key=lambda r: r.step)
    colours = {}
    for rank, record in enumerate(placed):
        t = rank / max(len(placed) - 1, 1)
        colours[record.stone_id] = [0.45 + 0.35 * t, 0.47 + 0.3 * t, 0.5 + 0.2 * t]
    return colours


def _script_json(value: Any) -> str:
    """JSON for inside a <script> element ("</" would end the element early)."""
    return json.dumps(value).replace("</", "<\\/")


def _html_page(*, title: str, summary_rows, comparison_rows, comparison_name: str, images: Mapping[str, bytes],
               sections: Mapping[str, Mapping[str, Any] | None], glb: bytes | None, wall: WallTarget,
               colours: Mapping[str, list[float]]) -> str:
    style = (
        "body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222}"
        "table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}"
        "th{background:#eee}td:nth-child(n+2){font-variant-numeric:tabular-nums}img{max-width:100%}"
        "#wall3d{width:100%;height:560px;border:1px solid #bbb;cursor:grab}"
    )
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             f"<style>{style}</style></head><body><h1>{html.escape(title)}</h1>",
             "<h2>Summary</h2>", _table(summary_rows, ("figure", "value")),
             f"<h2>Against the paper ({html.escape(comparison_name)} wall)</h2>",
             _table(comparison_rows, ("figure", "this run", "paper", "unit"))]
    if glb is not None:
        viewer = resources.files("drystone.report").joinpath("assets", _VIEWER_ASSET).read_text(encoding="utf-8")
        overlay = {"vertices": np.round(wall.volume_vertices, 4).tolist(), "faces": wall.volume_faces.tolist()}
        parts.append(
            "<h2>The final wall</h2><p>Stones at their as-built poses (shaded by placement order) inside the "
            "designed volume M_b (translucent). Drag to orbit, shift-drag to pan, wheel to zoom, double-click to "
            "reset. <label><input type='checkbox' id='showOverlay' checked> show M_b</label></p>"
            "<canvas id='wall3d'></canvas>"
            f"<script>{viewer}</script>"
            f"<script id='wallGlb' type='application/octet-stream'>{base64.b64encode(glb).decode()}</script>"
            f"<script>(function(){{var v=drystoneViewer(document.getElementById('wall3d'),"
            f"document.getElementById('wallGlb').textContent.trim(),{{colours:{_script_json(colours)},"
            f"overlay:{_script_json(overlay)}}});var box=document.getElementById('showOverlay');"
            "if(v)box.addEventListener('change',function(){v.setOverlay(box.checked);});})();</script>"
        )
    for caption, png in images.items():
        encoded = base64.b64encode(png).decode()
        parts.append(f"<h2>{html.escape(caption)}</h2><img alt='{html.escape(caption)}' src='data:image/png;base64,{encoded}'>")
    for heading, data in sections.items():
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        parts.append(_table(_dict_rows(data), ("field", "value")) if data else "<p>Not given for this run.</p>")
    parts.append("</body></html>")
    return "".join(parts)


# ---------------------------------------------------------------------------------------------
# The report


def _as_dict(value: Any, name: str) -> Mapping[str, Any] | None:
    """A results record as a dict: itself, or its ``to_dict()`` / ``summary()``."""
    if value is None or isinstance(value, Mapping):
        return value
    for method in ("to_dict", "summary"):
        if callable(getattr(value, method, None)):
            result = getattr(value, method)()
            if isinstance(result, Mapping):
                return result
    raise InputError(f"{name} must be a JSON-ready dict (or have to_dict()/summary()) or None, got {type(value).__name__}")


def write_build_report(
    out_dir: str | os.PathLike,
    *,
    metrics: WallMetrics,
    records: Sequence[PlacementRecord],
    events: Sequence[EventRecord],
    wall: WallTarget,
    stones: Mapping[str, Stone],
    timings: Mapping[str, Any] | Sequence[float] | None = None,
    probing: Mapping[str, Any] | None = None,
    checks: Mapping[str, Any] | None = None,
    comparison: Mapping[str, Any] = PAPER_FIGURES,
    time_model: TimeModel = TimeModel(),
    carbon_factors: CarbonFactors = CarbonFactors(),
    full_meshes: bool = False,
    run: Mapping[str, Any] | None = None,
) -> dict[str, Path]:
    """Write report.json, report.html and wall.glb (module docstring) into ``out_dir``; returns their paths.

    metrics: `wall_metrics` of the run. records, events: the loop's log (machine time from
    `CycleCounts.from_log`). wall, stones: the design and every stone the records name.
    timings: any JSON-ready timings to keep (stage seconds, per-iteration compute).
    probing, checks: results of stability probing and the global wall checks: JSON-ready dicts,
        or records with ``to_dict()`` or ``summary()`` (e.g. `GlobalChecks.summary`); without
        ``probing``, the "probe" events of the log are listed.
    comparison: the paper's figures (PAPER_FIGURES, or one flat dict).
    full_meshes: full-resolution stone meshes in wall.glb and the page (large) or the low ones.
    run: JSON-ready facts about the run (build id, status, seed, ...), kept as they are.
    """
    if not isinstance(metrics, WallMetrics):
        raise InputError(f"metrics must be a WallMetrics (from wall_metrics), got {type(metrics).__name__}")
    if not isinstance(wall, WallTarget):
        raise InputError(f"wall must be a WallTarget, got {type(wall).__name__}")
    probing, checks = (_as_dict(value, name) for name, value in (("probing", probing), ("checks", checks)))
    records = list(records)
    events = list(events)
    probe_events = [e for e in events if e.kind == "probe"]
    if probing is None and probe_events:  # the loop's own probe log, when no summary was given
        probing = {"probes": len(probe_events), "from": "probe events of the log",
                   "results": [{"step": e.step, "stone_id": e.stone_id, **e.detail} for e in probe_events]}
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    counts = CycleCounts.from_log(records, events)
    time = machine_time(counts, time_model)
    carbon = wall_carbon(wall, stone_mass_kg=metrics.stone_mass_kg, machine_hours=time.machine_hours, factors=carbon_factors)
    ours = our_figures(metrics, time, carbon)
    comparison_name, paper = paper_figures_for(wall.name, comparison)

    in_wall = sorted((r for r in records if r.status in ("placed", "refined")), key=lambda r: r.step)
    # The JSON first: a value it cannot hold fails before any file is written.
    document = {
        "schema_version": REPORT_SCHEMA_VERSION,
        "run": dict(run) if run else None,
        "wall": {"name": wall.name, "rake_deg": list(wall.rake_deg), "free_faces": list(wall.free_faces),
                 "foundation_z_m": wall.foundation_z_m},
        "metrics": metrics.to_dict(),
        "cycle_counts": {k: getattr(counts, k) for k in counts.__dataclass_fields__},
        "time_model": {k: getattr(time_model, k) for k in time_model.__dataclass_fields__},
        "machine_time": time.to_dict(),
        "carbon": carbon.to_dict(),
        "probing": probing,
        "checks": checks,
        "timings": timings,
        "comparison": {"paper_wall": comparison_name, "ours": ours, "paper": paper},
        "files": {"html": "report.html", "glb": "wall.glb" if in_wall else None},
    }
    try:
        payload = json.dumps(_json_ready(document), indent=2, allow_nan=False).encode()
    except (TypeError, ValueError) as error:
        raise InputError(f"the report holds a value JSON cannot store, probably in probing, checks or timings ({error})") from None

    paths: dict[str, Path] = {}
    glb: bytes | None = None
    if in_wall:
        from drystone.twin.export import export_scene

        missing = sorted({r.stone_id for r in in_wall} - set(stones))
        if missing:
            raise InputError(f"stones has no Stone for the recorded ids {missing[:5]}")
        latest = {r.stone_id: r for r in in_wall}  # a stone placed twice is where it was last put
        scene = [(stones[stone_id], record.T_believed) for stone_id, record in latest.items()]
        paths["glb"] = export_scene(scene, out / "wall.glb", full=full_meshes)
        glb = paths["glb"].read_bytes()

    paths["json"] = atomic_write_bytes(out / "report.json", payload)

    summary_rows = [
        ["stones in the wall / placements made", f"{metrics.stones_placed} / {metrics.placements}"],
        ["height reached / design", f"{_format(metrics.height_reached_m, 1, '{:.2f}')} m / {_format(metrics.design_height_m, 1, '{:.2f}')} m"],
        ["void ratio inside M_b (whole design / below the height reached)",
         f"{_format(metrics.void_ratio, 100, '{:.1f}')} % / {_format(metrics.void_ratio_below_height, 100, '{:.1f}')} %"],
        ["designed volume, stone inside it", f"{_format(metrics.designed_volume_m3, 1, '{:.2f}')} m³, {_format(metrics.stone_volume_in_design_m3, 1, '{:.2f}')} m³ (cells of {metrics.cell_m} m)"],
        ["stone mass", f"{_format(metrics.stone_mass_kg / 1000, 1, '{:.2f}')} t"],
        ["events", html.escape(", ".join(f"{k}: {v}" for k, v in sorted(metrics.event_counts.items())) or "none")],
        ["stones found by", html.escape("; ".join(sorted({str(s.provenance.get("finding", "not recorded")) for s in stones.values()})) or "-")],
        ["stones grasped with", html.escape("; ".join(sorted({str(s.provenance.get("grasp", "not recorded")) for s in stones.values()})) or "-")],
        ["failed grasps (each planned afresh) / placements with a reorientation",
         f"{counts.failed_grasps} / {'not recorded' if counts.reoriented is None else counts.reoriented}"],
        ["planner compute per iteration / per placed stone",
         f"{_format(metrics.compute_s_per_iteration, 1, '{:.2f}')} s / {_format(metrics.compute_s_per_placed_stone, 1, '{:.2f}')} s"],
        ["simulated machine time (total, per placement incl. scans)",
         f"{_format(time.total_s / 3600, 1, '{:.2f}')} h, {_format(time.per_placed_stone_s / 60, 1, '{:.1f}')} min"],
        ["embodied carbon: stone wall / concrete wall",
         (f"{_format(carbon.stone_wall_kgco2e / 1000, 1, '{:.2f}')} t / {_format(carbon.concrete_wall_kgco2e / 1000, 1, '{:.2f}')} t CO2e"
          f" (concrete {_format(carbon.concrete_volume_m3, 1, '{:.1f}')} m³)")],
    ]
    comparison_rows = [[html.escape(label), _format(ours.get(key), scale, pattern), _format(paper.get(key), scale, pattern), unit]
                       for key, label, unit, scale, pattern in _ROWS]
    comparison_rows.append(["errors compared", html.escape(ours["error_pair"].replace("_", " ")), "planned vs refined", ""])
    images = {"Height and void ratio over the placements": plot_history(metrics),
              "Placement errors (Eq. 12)": plot_error_histograms(metrics)}
    sections = {"Stability probing": probing, "Global wall checks": checks,
                "Machine time (simulated)": time.to_dict(), "Embodied carbon": {k: v for k, v in carbon.to_dict().items() if k != "factors"},
                "Carbon factors": carbon.factors}
    page = _html_page(title=f"drystone build report: {wall.name or 'wall'}", summary_rows=summary_rows,
                      comparison_rows=comparison_rows, comparison_name=comparison_name, images=images, sections=sections,
                      glb=glb, wall=wall, colours=_stone_colours(records))
    paths["html"] = atomic_write_bytes(out / "report.html", page.encode("utf-8"))
    return paths


def write_build_report_from_database(
    database: Any,
    out_dir: str | os.PathLike,
    *,
    build_id: int | None = None,
    cell_m: float | None = None,
    probing: Mapping[str, Any] | None = None,
    checks: Mapping[str, Any] | None = None,
    time_model: TimeModel = TimeModel(),
    carbon_factors: CarbonFactors = CarbonFactors(),
    full_meshes: bool = False,
) -> dict[str, Path]:
    """The report of a build stored in the twin: what ``drystone report`` calls.

    database: an open `drystone.twin.database.Inventory`, or a URL / SQLite path to open read-only.
    build_id: the build to report (default: the latest). The design comes from the build's stored
    TOML, the stones from the database; compute time from the "iteration" events.
    """
    from drystone.construction.metrics import DEFAULT_CELL_M, wall_metrics
    from drystone.planning.wall import parse_wall_design, wall_from_design
    from drystone.twin.database import Inventory

    owned = not isinstance(database, Inventory)
    inventory = Inventory(database, create=False) if owned else database
    try:
        builds = inventory.builds()
        if not builds:
            raise InputError(f"no build in the database {inventory.url}: nothing to report")
        build = inventory.build(int(builds[-1]["id"]) if build_id is None else int(build_id))
        wall = wall_from_design(parse_wall_design(build["wall_design_toml"], name=build["name"] or "wall"))
        records = inventory.placements(int(build["id"]))
        events = inventory.events(int(build["id"]))
        stones = {stone_id: inventory.get(stone_id) for stone_id in sorted({r.stone_id for r in records})}
        metrics = wall_metrics(wall, stones, records, events, cell_m=DEFAULT_CELL_M if cell_m is None else cell_m)
        return write_build_report(
            out_dir, metrics=metrics, records=records, events=events, wall=wall, stones=stones,
            run={"build_id": int(build["id"]), "name": build["name"], "status": build["status"], "reason": build["reason"],
                 "created_at": str(build["created_at"]), "database": inventory.url},
            probing=probing, checks=checks, time_model=time_model, carbon_factors=carbon_factors, full_meshes=full_meshes,
        )
    finally:
        if owned:
            inventory.close()


__all__ = ["PAPER_FIGURES", "REPORT_SCHEMA_VERSION", "our_figures", "paper_figures_for", "plot_error_histograms",
           "plot_history", "write_build_report", "write_build_report_from_database"]
