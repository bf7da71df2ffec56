"""Embodied carbon (report/carbon.py) and the machine-time model that drives its fuel (report/time_model.py).

Expected values are worked by hand from the documented factors in the comments.
"""

from __future__ import annotations

import numpy as np
import pytest

from drystone.config import load_config
from drystone.errors import InputError
from drystone.planning.wall import example_wall
from drystone.report.carbon import (
    CarbonFactors,
    cantilever_section_m2,
    carbon_assessment,
    concrete_wall_volume_m3,
    wall_carbon,
)
from drystone.report.time_model import CycleCounts, TimeModel, machine_time
from drystone.twin.records import EventRecord, PlacementRecord

# --- the equivalent concrete wall ------------------------------------------------------------


def test_cantilever_section_of_a_4_m_wall_by_hand():
    # H = 4: base slab 0.6 H wide x 0.1 H thick = 2.4 x 0.4 = 0.96 m^2; stem 3.6 m high tapering
    # from 0.3 m to 0.1 H = 0.4 m: 3.6 x 0.35 = 1.26 m^2. Total 2.22 m^2 per metre.
    assert cantilever_section_m2(4.0) == pytest.approx(2.22)
    # H = 2: stem base max(0.3, 0.2) = 0.3 -> stem 1.8 x 0.3 = 0.54; base 1.2 x 0.2 = 0.24.
    assert cantilever_section_m2(2.0) == pytest.approx(0.78)
    assert cantilever_section_m2(0.0) == 0.0
    # Grows faster than linearly: twice the height needs more than twice the concrete.
    assert cantilever_section_m2(8.0) > 2 * cantilever_section_m2(4.0)


def test_concrete_volume_of_stretches_and_by_volume_ratio():
    assert concrete_wall_volume_m3(np.array([10.0]), np.array([4.0])) == pytest.approx(22.2)
    assert concrete_wall_volume_m3(np.array([5.0, 5.0]), np.array([4.0, 2.0])) == pytest.approx(5 * 2.22 + 5 * 0.78)
    ratio = CarbonFactors(concrete_sizing="volume_ratio", concrete_volume_ratio=0.25)
    assert concrete_wall_volume_m3(np.zeros(0), np.zeros(0), designed_volume_m3=68.0, factors=ratio) == pytest.approx(17.0)
    with pytest.raises(InputError, match="needs designed_volume_m3"):
        concrete_wall_volume_m3(np.zeros(0), np.zeros(0), factors=ratio)
    with pytest.raises(InputError, match="same length"):
        concrete_wall_volume_m3(np.ones(2), np.ones(3))


def test_carbon_of_a_freestanding_sized_wall_by_hand():
    result = carbon_assessment(stone_mass_kg=100_000.0, machine_hours=40.0, lengths_m=np.array([10.0]), heights_m=np.array([4.0]))
    # Stone wall: fuel 40 h x 10 L/h x 2.68 kg/L = 1072; haul 100 t x 35 km x 0.107 = 374.5;
    # quarrying 100,000 kg x 0.00747 = 747.
    assert result.stone_wall_parts_kgco2e == pytest.approx({"machine": 1072.0, "transport": 374.5, "production": 747.0})
    assert result.stone_wall_kgco2e == pytest.approx(2193.5)
    # Concrete wall: 22.2 m^3 x 300 = 6660; steel 22.2 x 100 kg = 2220 kg x 1.99 = 4417.8;
    # haul 22.2 x 2.4 t x 20 km x 0.107 = 114.0192; no machine hours.
    assert result.concrete_volume_m3 == pytest.approx(22.2) and result.steel_kg == pytest.approx(2220.0)
    assert result.concrete_wall_parts_kgco2e == pytest.approx(
        {"concrete": 6660.0, "steel": 4417.8, "transport": 114.0192, "machine": 0.0})
    assert result.reduction == pytest.approx(1.0 - 2193.5 / 11191.8192)
    assert result.factors["diesel_kgco2e_per_l"] == 2.68


def test_reclaimed_stone_carries_no_production_burden_and_a_longer_haul_costs_more():
    base = {"stone_mass_kg": 50_000.0, "machine_hours": 10.0, "lengths_m": np.array([10.0]), "heights_m": np.array([4.0])}
    reclaimed = carbon_assessment(**base, factors=CarbonFactors(reclaimed_mass_fraction=0.24))
    assert reclaimed.stone_wall_parts_kgco2e["production"] == pytest.approx(0.76 * 50_000 * 0.00747)
    far = carbon_assessment(**base, factors=CarbonFactors(stone_transport_km=350.0))
    assert far.stone_wall_parts_kgco2e["transport"] == pytest.approx(50 * 350 * 0.107)
    assert far.reduction < carbon_assessment(**base).reduction


def test_wall_carbon_takes_the_profile_and_volume_of_the_design():
    wall = example_wall("freestanding")
    from_wall = wall_carbon(wall, stone_mass_kg=1000.0, machine_hours=1.0)
    assert from_wall.concrete_volume_m3 == pytest.approx(22.2)  # 10 m of the 4 m section
    by_ratio = wall_carbon(wall, stone_mass_kg=1000.0, machine_hours=1.0,
                           factors=CarbonFactors(concrete_sizing="volume_ratio", concrete_volume_ratio=0.5))
    assert by_ratio.concrete_volume_m3 == pytest.approx(34.0)  # half of the 68 m^3 design


def test_factors_load_from_toml_and_bad_factors_are_refused(tmp_path):
    path = tmp_path / "carbon.toml"
    path.write_text("stone_transport_km = 5.0\nconcrete_sizing = 'volume_ratio'\n")
    factors = load_config(CarbonFactors, path)
    assert factors.stone_transport_km == 5.0 and factors.concrete_sizing == "volume_ratio"
    with pytest.raises(ValueError, match="diesel_kgco2e_per_l must be a non-negative"):
        CarbonFactors(diesel_kgco2e_per_l=-1.0)
    with pytest.raises(ValueError, match="reclaimed_mass_fraction must lie in"):
        CarbonFactors(reclaimed_mass_fraction=1.5)
    with pytest.raises(ValueError, match="concrete_sizing must be one of"):
        CarbonFactors(concrete_sizing="guess")
    with pytest.raises(InputError, match="machine_hours must be a non-negative"):
        carbon_assessment(stone_mass_kg=1.0, machine_hours=float("nan"), lengths_m=np.ones(1), heights_m=np.ones(1))


# --- machine time ------------------------------------------------------------------------------


def test_paper_durations_reproduce_its_per_stone_rates():
    # Retaining wall: 16.25 min per placement + 4.7 min scan = 20.95, the paper's "21 min per stone placement".
    time = machine_time(CycleCounts(placements=300, scans=300), TimeModel(placement_mean_min=16.25))
    assert time.per_placed_stone_s / 60 == pytest.approx(20.95)
    assert time.per_scan_s / 60 == pytest.approx(4.7)
    # Freestanding: 109 placements at 17.4 min and 109 scans at 4.7 min.
    time = machine_time(CycleCounts(placements=109, scans=109))
    assert time.total_s == pytest.approx(109 * (17.4 + 4.7) * 60)
    assert time.machine_hours == pytest.approx(109 * 22.1 / 60)


def test_direct_and_reoriented_placements_average_to_the_paper_mean():
    # 11.8 (1 - r) + 21.8 r = 17.4 at r = 0.56: 56 of 100 placements reoriented give the mean exactly.
    time = machine_time(CycleCounts(placements=100, reoriented=56))
    assert time.per_placement_s / 60 == pytest.approx(17.4)
    assert np.isnan(time.per_scan_s)


def test_interventions_and_planning_time_are_priced_by_their_settings():
    counts = CycleCounts(placements=2, reoriented=0, failed_grasps=3, removals=1, probes=4, planning_s=600.0)
    model = TimeModel(failed_grasp_min=2.0, removal_min=10.0, probe_min=1.5)
    time = machine_time(counts, model)
    assert time.parts_s == pytest.approx({"placements": 2 * 11.8 * 60, "scans": 0.0, "failed_grasps": 360.0,
                                          "removals": 600.0, "probes": 360.0, "planning": 0.0})
    with_planning = machine_time(counts, TimeModel(failed_grasp_min=2.0, removal_min=10.0, probe_min=1.5, add_planning_time=True))
    assert with_planning.total_s == pytest.approx(time.total_s + 600.0)


def test_counts_from_the_loop_log():
    T = np.eye(4)
    records = [PlacementRecord(step=i, iteration=0, stone_id=f"s{i}", status=s, T_planned=T,
                               T_executed=None if s == "planned" else T)
               for i, s in enumerate(("refined", "placed", "removed", "planned"))]
    # a placement skipped before release (no grasp held) never reached the wall
    records.append(PlacementRecord(step=4, iteration=0, stone_id="s4", status="removed", T_planned=T, note="skipped"))
    events = [EventRecord(step=0, kind="inventory", detail={"scanned": 20}),
              EventRecord(step=0, kind="placement", stone_id="s0", detail={"reoriented": True, "failed_grasps": 2}),
              EventRecord(step=1, kind="placement", stone_id="s1", detail={"reoriented": False}),
              EventRecord(step=2, kind="placement", stone_id="s2", detail={"reoriented": False}),
              EventRecord(step=3, kind="settled badly", stone_id="s2"), EventRecord(step=3, kind="removed", stone_id="s2"),
              EventRecord(step=3, kind="probe", stone_id="s0"), EventRecord(step=3, kind="iteration", detail={"compute_s": 12.5}),
              EventRecord(step=4, kind="skipped", stone_id="s4", detail={"failed_grasps": 3})]
    counts = CycleCounts.from_log(records, events)
    assert (counts.placements, counts.reoriented, counts.scans, counts.failed_grasps, counts.removals, counts.probes) == (3, 1, 20, 5, 1, 1)
    assert counts.planning_s == 12.5
    # Without reorientation flags or scan counts: the mean placement time, one scan per stone placed.
    plain = CycleCounts.from_log(records, [EventRecord(step=0, kind="placement", stone_id="s0")])
    assert plain.reoriented is None and plain.scans == 3
    # The loop's own log: one "inventory" event per stone scanned, per-stage planner timings.
    loop_log = [EventRecord(step=0, kind="inventory", stone_id=f"s{i}") for i in range(7)]
    loop_log.append(EventRecord(step=0, kind="iteration", detail={"timings_s": {"seeding": 3.0, "registration": 9.0}}))
    counts = CycleCounts.from_log(records, loop_log)
    assert counts.scans == 7 and counts.planning_s == 12.0


def test_bad_counts_and_durations_are_refused():
    with pytest.raises(ValueError, match="reoriented must be None or an integer"):
        CycleCounts(placements=2, reoriented=3)
    with pytest.raises(ValueError, match="placements must be a non-negative integer"):
        CycleCounts(placements=-1)
    with pytest.raises(ValueError, match="scan_min must be a non-negative number of minutes"):
        TimeModel(scan_min=-4.7)
    with pytest.raises(InputError, match="counts must be a CycleCounts"):
        machine_time({"placements": 3})
