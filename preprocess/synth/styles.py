"""World styles: the scene statistics that differ between cities (and so between domains).

A style fixes ranges; every world draws its own values inside them from its seed. Lengths in
metres, densities per 100 m of street side unless said otherwise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from adaptlps.preprocess.synth.trajectory import BodyMotion
from adaptlps.shared.errors import ConfigError


@dataclass(frozen=True)
class Style:
    """Scene statistics of one kind of city.

    Attributes:
        name: style name.
        lanes: (min, max) driving lanes of the main road (both directions together).
        lane_width_m: width of one lane.
        parking_lane_prob: chance that a side of a street has a parking lane.
        sidewalk_m: (min, max) sidewalk width.
        curb_m: (min, max) curb height (sidewalk above the road).
        median_prob: chance that the main road has a raised median (other-flat) where it has 4+
            lanes.
        block_m: (min, max) distance between cross streets along the main road.
        curve_prob: share of main-road segments that are curves.
        setback_m: (min, max) distance from the sidewalk to a building front.
        building_width_m, building_depth_m: (min, max) footprint along / across the street.
        building_gap_m: (min, max) gap between neighbouring buildings.
        storeys: (min, max) storeys (3 m each).
        gable_prob: chance of a gable roof.
        building_rows: rows of buildings behind each street side.
        street_trees: trees per 100 m of sidewalk.
        sidewalk_bushes: bushes per 100 m of sidewalk (urban: in pits near the curb; suburban:
            in the verge behind the sidewalk).
        yard_trees: trees and bushes per building lot (suburban yards).
        verge: street trees and bushes stand in a lawn verge behind the sidewalk (suburban),
            else in pits in the sidewalk (urban); also: wide gaps between building rows.
        forest_density: extra trees per hectare of free terrain.
        front_fence_prob: chance that a lot has a fence or hedge along its front.
        moving_vehicles: moving cars per 100 m of lane.
        parked_cars: parked cars per 100 m of parking lane or curb.
        heavy_share: share of moving vehicles that are trucks / buses.
        pedestrians: pedestrians per 100 m of sidewalk.
        cyclists: cyclists per 100 m of street.
        poles: street lights per 100 m of sidewalk.
        signs: signs per 100 m of sidewalk.
        construction_zones: (min, max) construction zones per world.
        paved_m: ground within this distance beyond a sidewalk is paved (plazas, forecourts:
            sidewalk class) instead of terrain.
        terrain_rise: slope of the terrain away from the streets (hills behind the blocks).
        speed_mps: (min, max) ego speed.
        body: the ego body's motion on its suspension (pitch, roll): its sensors are not level.
    """

    name: str
    lanes: tuple[int, int]
    lane_width_m: float
    parking_lane_prob: float
    sidewalk_m: tuple[float, float]
    curb_m: tuple[float, float]
    median_prob: float
    block_m: tuple[float, float]
    curve_prob: float
    setback_m: tuple[float, float]
    building_width_m: tuple[float, float]
    building_depth_m: tuple[float, float]
    building_gap_m: tuple[float, float]
    storeys: tuple[int, int]
    gable_prob: float
    building_rows: int
    street_trees: float
    sidewalk_bushes: float
    yard_trees: float
    verge: bool
    forest_density: float
    front_fence_prob: float
    moving_vehicles: float
    parked_cars: float
    heavy_share: float
    pedestrians: float
    cyclists: float
    poles: float
    signs: float
    construction_zones: tuple[int, int]
    paved_m: float
    terrain_rise: float
    speed_mps: tuple[float, float]
    body: BodyMotion = BodyMotion()

    def to_dict(self) -> dict:
        """All fields as JSON values."""
        return asdict(self)


STYLES: dict[str, Style] = {
    # Low houses with front yards, narrow streets, much vegetation, little traffic (Karlsruhe's
    # residential areas in SemanticKITTI).
    "suburban": Style(
        name="suburban",
        lanes=(2, 2),
        lane_width_m=3.1,
        parking_lane_prob=0.35,
        sidewalk_m=(1.8, 2.6),
        curb_m=(0.15, 0.18),
        median_prob=0.0,
        block_m=(90.0, 150.0),
        curve_prob=0.4,
        setback_m=(4.0, 9.0),
        building_width_m=(9.0, 15.0),
        building_depth_m=(8.0, 13.0),
        building_gap_m=(5.0, 12.0),
        storeys=(1, 3),
        gable_prob=0.7,
        building_rows=2,
        street_trees=10.0,
        sidewalk_bushes=12.0,
        yard_trees=4.0,
        verge=True,
        forest_density=60.0,
        front_fence_prob=0.85,
        moving_vehicles=1.2,
        parked_cars=3.0,
        heavy_share=0.1,
        pedestrians=2.0,
        cyclists=0.6,
        poles=3.0,
        signs=1.5,
        construction_zones=(1, 1),
        paved_m=0.0,
        terrain_rise=0.12,
        speed_mps=(6.0, 9.0),
    ),
    # Continuous frontages of tall buildings, wide streets with parking lanes, few trees, dense
    # traffic and many pedestrians (Boston / Singapore in nuScenes, San Francisco in PandaSet).
    "urban": Style(
        name="urban",
        lanes=(2, 4),
        lane_width_m=3.4,
        parking_lane_prob=0.8,
        sidewalk_m=(2.5, 3.5),
        curb_m=(0.15, 0.18),
        median_prob=0.4,
        block_m=(70.0, 110.0),
        curve_prob=0.2,
        setback_m=(0.0, 0.5),
        building_width_m=(12.0, 30.0),
        building_depth_m=(15.0, 28.0),
        building_gap_m=(0.0, 1.5),
        storeys=(4, 12),
        gable_prob=0.0,
        building_rows=3,
        street_trees=8.0,
        sidewalk_bushes=4.0,
        yard_trees=0.0,
        verge=False,
        forest_density=12.0,
        front_fence_prob=0.0,
        moving_vehicles=2.5,
        parked_cars=6.0,
        heavy_share=0.22,
        pedestrians=6.0,
        cyclists=1.2,
        poles=3.5,
        signs=3.0,
        construction_zones=(1, 2),
        paved_m=6.0,
        terrain_rise=0.05,
        speed_mps=(5.0, 8.0),
    ),
}


def get_style(name: str) -> Style:
    """A style by name ("suburban", "urban")."""
    try:
        return STYLES[name]
    except KeyError:
        raise ConfigError(f"unknown world style {name!r}; styles: {sorted(STYLES)}") from None
