"""Embodied carbon of a dry stone wall against a reinforced-concrete wall of equal retaining height.

Paper, Discussion: "a cradle-to-end of construction evaluation of their associated greenhouse gas
emissions in section S4, showing that our process demonstrates a conservative 41% reduction in
embodied carbon equivalents when compared with a similarly performing reinforced concrete wall".
Section S4 is in the supplementary material, which we do not have; its references are ecoinvent
v3 (ref. 119), the UK government's GHG conversion factors 2021 (ref. 120), Dong et al. 2015
(ref. 121), the ICE database v3.0 (ref. 122) and Holian & Pyeon 2017 on off-road equipment
(ref. 123). This module is a simple, explicit model in that spirit, not a reproduction of S4:

Dry stone wall (cradle to end of construction, modules A1-A5 in EN 15978 terms):

- machine: fuel of the excavator over the simulated machine hours (`drystone.report.time_model`),
  ``hours * fuel_l_per_h * diesel_kgco2e_per_l``;
- transport: every tonne of stone hauled ``stone_transport_km`` by road,
  ``t * km * road_freight_kgco2e_per_tkm``;
- production: quarried stone (the share that is not reclaimed), ``kg * stone_kgco2e_per_kg``.

Reinforced-concrete wall: a cantilever retaining wall of the same height along the same length,
proportioned by the usual preliminary rules (below), with concrete, reinforcing steel and the
concrete's haul priced the same way; alternatively (``concrete_sizing = "volume_ratio"``) a given
fraction of the designed stone wall's volume.

Every factor is a field of `CarbonFactors` with its source; override any from TOML with
`drystone.config.load_config(CarbonFactors, path)`. Results are kilograms of CO2 equivalent.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from drystone.errors import InputError

if TYPE_CHECKING:
    from drystone.planning.wall import WallTarget

CONCRETE_SIZINGS = ("cantilever", "volume_ratio")
"""How the equivalent concrete wall's volume is found."""


@dataclass(frozen=True, kw_only=True)
class CarbonFactors:
    """Emission factors and assumptions, each with its source (SI units; kg CO2e)."""

    excavator_fuel_l_per_h: float = 10.0
    """Diesel burnt by a 12-t excavator (HEAP is a 12-t Menzi Muck M545) in mixed work; assumed:
    manufacturers' fuel tables for 12-14 t excavators give roughly 8-13 L/h at medium load."""
    diesel_kgco2e_per_l: float = 2.68
    """Combustion of diesel: IPCC 2006 Guidelines, Vol. 2 Ch. 3, default 74,100 kg CO2/TJ at a
    net calorific value of 43.0 TJ/Gg and 0.84 kg/L (= 2.68 kg CO2/L). The paper's ref. 120
    (GOV.UK 2021) gives about 2.7 kg CO2e/L for mineral diesel."""
    stone_transport_km: float = 35.0
    """Road haul of the stone: the paper's gneiss came "from a quarry in southern Germany (35 km
    from the building site)" (Construction materials). One way, laden."""
    road_freight_kgco2e_per_tkm: float = 0.107
    """Road freight by a diesel heavy goods vehicle, average laden: about 0.107 kg CO2e per
    tonne-km in the UK government's GHG conversion factors 2021 (paper's ref. 120)."""
    stone_kgco2e_per_kg: float = 0.00747
    """Quarried stone: ICE database v3.0 (paper's ref. 122), "aggregates, general", 0.00747 kg
    CO2e/kg; conservative for boulders that are extracted but not crushed."""
    reclaimed_mass_fraction: float = 0.0
    """Share of the stone mass that is reclaimed (demolition concrete, erratics from nearby
    excavations) and carries no production burden (cut-off rule). 0 by default (conservative);
    the paper's walls held 24 % waste concrete (freestanding) and 7 % concrete + 3 % erratics
    (retaining)."""
    concrete_kgco2e_per_m3: float = 300.0
    """Structural concrete (C30/37-C32/40, Portland cement), cradle to gate, reinforcement not
    included: ICE database v3.0 gives about 0.10-0.14 kg CO2e/kg for such mixes, i.e. roughly
    250-330 kg CO2e/m^3 at 2400 kg/m^3; assumed value in that range."""
    concrete_density_kg_m3: float = 2400.0
    """Density of reinforced concrete (EN 1991-1-1 gives 25 kN/m^3 with reinforcement; 2400 plain)."""
    steel_kgco2e_per_kg: float = 1.99
    """Reinforcing steel (rebar), world average: ICE database v3.0, 1.99 kg CO2e/kg."""
    rebar_kg_per_m3: float = 100.0
    """Reinforcement of a cantilever retaining wall, kg of steel per m^3 of concrete; assumed
    (typical 70-150 kg/m^3)."""
    concrete_transport_km: float = 20.0
    """Ready-mix truck haul from the batching plant; assumed."""
    concrete_machine_hours_per_m3: float = 0.0
    """Excavator hours per m^3 of concrete for the concrete wall (footing excavation, backfill);
    0 by default, which favours concrete (conservative for the comparison)."""
    concrete_sizing: str = "cantilever"
    """One of CONCRETE_SIZINGS."""
    stem_top_thickness_m: float = 0.3
    """Cantilever sizing: stem thickness at the top, at least 0.3 m (Das, Principles of
    Foundation Engineering, "Proportioning retaining walls")."""
    stem_base_thickness_per_height: float = 0.1
    """Cantilever sizing: stem thickness at the base as a fraction of the height H (Das: 0.1 H)."""
    base_thickness_per_height: float = 0.1
    """Cantilever sizing: base slab thickness over H (Das: about 0.1 H)."""
    base_width_per_height: float = 0.6
    """Cantilever sizing: base slab width over H (Das: 0.5-0.7 H; the middle)."""
    concrete_volume_ratio: float = 0.3
    """Volume-ratio sizing: concrete volume over the designed stone wall volume; assumed."""

    def __post_init__(self) -> None:
        for item in fields(self):
            value = getattr(self, item.name)
            if item.name == "concrete_sizing":
                if value not in CONCRETE_SIZINGS:
                    raise ValueError(f"concrete_sizing must be one of {CONCRETE_SIZINGS}, got {value!r}")
                continue
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{item.name} must be a non-negative number, got {value!r}")
        if self.reclaimed_mass_fraction > 1:
            raise ValueError(f"reclaimed_mass_fraction must lie in [0, 1], got {self.reclaimed_mass_fraction}")


@dataclass(frozen=True, kw_only=True)
class CarbonAssessment:
    """Embodied carbon of the stone wall and of the equivalent concrete wall, kg CO2e."""

    stone_wall_kgco2e: float
    """Total for the dry stone wall."""
    stone_wall_parts_kgco2e: dict[str, float]
    """machine, transport, production."""
    concrete_wall_kgco2e: float
    """Total for the reinforced-concrete wall."""
    concrete_wall_parts_kgco2e: dict[str, float]
    """concrete, steel, transport, machine."""
    reduction: float
    """1 - stone / concrete: the share saved (the paper's conservative 0.41)."""
    stone_mass_kg: float
    """Mass of stone in the wall."""
    machine_hours: float
    """Excavator hours priced for the stone wall."""
    concrete_volume_m3: float
    """Volume of the equivalent concrete wall."""
    steel_kg: float
    """Reinforcing steel in it."""
    factors: dict[str, Any]
    """The CarbonFactors used (so a report says what it assumed)."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def cantilever_section_m2(height_m: np.ndarray | float, factors: CarbonFactors = CarbonFactors()) -> np.ndarray:
    """Cross-section area (m^2 per metre of wall) of a cantilever retaining wall of height H.

    Stem from the top of the base slab to H, tapering from ``stem_top_thickness_m`` to
    ``max(top, stem_base_thickness_per_height * H)``; base slab ``base_width_per_height * H`` wide
    and ``base_thickness_per_height * H`` thick.
    """
    H = np.asarray(height_m, dtype=float)
    if np.any(~np.isfinite(H)) or np.any(H < 0):
        raise InputError(f"height_m must be finite and non-negative, got {np.atleast_1d(H)[:5].tolist()}")
    base_t = factors.base_thickness_per_height * H
    stem_top = np.where(H > 0, factors.stem_top_thickness_m, 0.0)
    stem_base = np.maximum(stem_top, factors.stem_base_thickness_per_height * H)
    stem_height = np.maximum(H - base_t, 0.0)
    return 0.5 * (stem_top + stem_base) * stem_height + factors.base_width_per_height * H * base_t


def concrete_wall_volume_m3(
    lengths_m: np.ndarray, heights_m: np.ndarray, *, designed_volume_m3: float | None = None,
    factors: CarbonFactors = CarbonFactors(),
) -> float:
    """Volume of the equivalent concrete wall over stretches of plan length ``lengths_m`` and height ``heights_m``."""
    if factors.concrete_sizing == "volume_ratio":
        if designed_volume_m3 is None or not designed_volume_m3 >= 0:
            raise InputError(f"volume_ratio sizing needs designed_volume_m3 >= 0, got {designed_volume_m3!r}")
        return float(factors.concrete_volume_ratio * designed_volume_m3)
    lengths = np.asarray(lengths_m, dtype=float).reshape(-1)
    heights = np.asarray(heights_m, dtype=float).reshape(-1)
    if lengths.shape != heights.shape:
        raise InputError(f"lengths_m and heights_m must have the same length, got {lengths.shape} and {heights.shape}")
    if np.any(~np.isfinite(lengths)) or np.any(lengths < 0):
        raise InputError(f"lengths_m must be finite and non-negative, got {lengths[:5].tolist()}")
    return float(np.sum(lengths * cantilever_section_m2(heights, factors)))


def carbon_assessment(
    *,
    stone_mass_kg: float,
    machine_hours: float,
    lengths_m: np.ndarray,
    heights_m: np.ndarray,
    designed_volume_m3: float | None = None,
    factors: CarbonFactors = CarbonFactors(),
) -> CarbonAssessment:
    """Embodied carbon of a dry stone wall and of its reinforced-concrete equivalent (module docstring).

    stone_mass_kg: stone in the wall. machine_hours: simulated excavator hours (`MachineTime`).
    lengths_m, heights_m: plan length and height of each stretch of the wall
    (`drystone.construction.metrics.wall_profile`), for the cantilever sizing.
    designed_volume_m3: the designed wall volume M_b, for the volume-ratio sizing.
    """
    for name, value in (("stone_mass_kg", stone_mass_kg), ("machine_hours", machine_hours)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
            raise InputError(f"{name} must be a non-negative number, got {value!r}")
    f = factors
    tonnes = stone_mass_kg / 1000.0
    stone_parts = {
        "machine": machine_hours * f.excavator_fuel_l_per_h * f.diesel_kgco2e_per_l,
        "transport": tonnes * f.stone_transport_km * f.road_freight_kgco2e_per_tkm,
        "production": (1.0 - f.reclaimed_mass_fraction) * stone_mass_kg * f.stone_kgco2e_per_kg,
    }
    volume = concrete_wall_volume_m3(lengths_m, heights_m, designed_volume_m3=designed_volume_m3, factors=f)
    steel_kg = volume * f.rebar_kg_per_m3
    concrete_tonnes = volume * f.concrete_density_kg_m3 / 1000.0
    concrete_parts = {
        "concrete": volume * f.concrete_kgco2e_per_m3,
        "steel": steel_kg * f.steel_kgco2e_per_kg,
        "transport": concrete_tonnes * f.concrete_transport_km * f.road_freight_kgco2e_per_tkm,
        "machine": volume * f.concrete_machine_hours_per_m3 * f.excavator_fuel_l_per_h * f.diesel_kgco2e_per_l,
    }
    stone_total = float(sum(stone_parts.values()))
    concrete_total = float(sum(concrete_parts.values()))
    return CarbonAssessment(
        stone_wall_kgco2e=stone_total,
        stone_wall_parts_kgco2e={k: float(v) for k, v in stone_parts.items()},
        concrete_wall_kgco2e=concrete_total,
        concrete_wall_parts_kgco2e={k: float(v) for k, v in concrete_parts.items()},
        reduction=1.0 - stone_total / concrete_total if concrete_total > 0 else float("nan"),
        stone_mass_kg=float(stone_mass_kg),
        machine_hours=float(machine_hours),
        concrete_volume_m3=volume,
        steel_kg=float(steel_kg),
        factors=asdict(f),
    )


def wall_carbon(
    wall: WallTarget, *, stone_mass_kg: float, machine_hours: float, factors: CarbonFactors = CarbonFactors()
) -> CarbonAssessment:
    """`carbon_assessment` for a designed wall: its profile and volume from the `WallTarget`."""
    from drystone.construction.metrics import wall_profile

    lengths, heights = wall_profile(wall)
    return carbon_assessment(
        stone_mass_kg=stone_mass_kg, machine_hours=machine_hours, lengths_m=lengths, heights_m=heights,
        designed_volume_m3=float(abs(wall.to_trimesh().volume)), factors=factors,
    )


__all__ = [
    "CONCRETE_SIZINGS", "CarbonAssessment", "CarbonFactors", "cantilever_section_m2", "carbon_assessment",
    "concrete_wall_volume_m3", "wall_carbon",
]
