"""Scene presets: road cross-section, what lines the road, traffic, weather, and the random motion."""
from __future__ import annotations

from dataclasses import dataclass

from pointdifformer_ros.errors import UserError
from pointdifformer_ros.simulator.trajectory import MotionProfile


@dataclass(frozen=True)
class Rain:
    """Rain as the Boreas rain sequences show it: spurious near returns, dropouts, wet (dark) road."""

    drop_probability: float = 0.012   # per beam: a return from a raindrop in front of the target
    drop_range: float = 4.0           # m, mean range of drop returns (exponential, from min range)
    extra_dropout: float = 0.08       # per beam, returns lost to scattering
    wet_ground: float = 0.45          # factor on road reflectivity (specular film, fewer far returns)
    attenuation: float = 0.006        # 1/m, two-way loss exp(-2 a r) on received power


@dataclass(frozen=True)
class Preset:
    """Procedural layout, all lateral distances in metres from the road centreline."""

    name: str
    motion: MotionProfile
    road_half_width: float            # centreline to curb, parking lanes included
    lane_offset: float                # ego lane centre, to the right of the centreline
    oncoming_offset: float            # oncoming lane centre, to the left
    markings: tuple[tuple[float, bool], ...]  # (|d| of a painted line, dashed)
    crown: float = 0.02               # cross slope from the crown to the gutter
    curb_height: float = 0.13
    sidewalk: tuple[float, float] = (2.0, 3.5)
    ground_extent: float = 60.0
    terrain: tuple[tuple[float, float], ...] = ((0.0, 0.0), (100.0, 0.0))  # (beyond sidewalk, height) knots
    terrain_relief: float = 0.15      # amplitude of rolling terrain beyond the sidewalk
    # Buildings facing the street (None: none).
    building_prob: float = 0.85
    frontage: tuple[float, float] = (8.0, 20.0)
    gap: tuple[float, float] = (2.0, 8.0)
    setback: tuple[float, float] = (0.5, 6.0)
    depth: tuple[float, float] = (9.0, 16.0)
    height: tuple[float, float] = (6.0, 17.0)
    window_prob: float = 0.7
    back_row: bool = True
    # Street furniture and vegetation.
    parked_prob: float = 0.45
    parked_offset: float = 1.2        # parked car centre inside the curb
    tree_spacing: float = 8.0         # mean, along each side (0: none)
    yard_trees: float = 1.2           # mean per building lot with a front yard
    hedge_prob: float = 0.45          # per lot: a hedge on the lot line
    fence_prob: float = 0.3           # per lot: a fence on the lot line
    bush_density: float = 0.2         # bushes per metre of side
    pole_spacing: float = 32.0
    sign_prob: float = 0.3            # per pole position: an extra sign post
    # Long structures.
    walls: float = 0.0                # continuous wall height at the back of the sidewalk (0: none)
    tunnel_fraction: float = 0.0
    tunnel_height: float = 5.5
    guard_rails: bool = False
    median_barrier: bool = False
    noise_wall_prob: float = 0.0
    gantry_spacing: float = 0.0
    niche_spacing: float = 0.0
    # Traffic.
    oncoming_per_100m: float = 0.8
    same_direction_per_100m: float = 0.0   # in lanes other than the ego's (multi-lane roads)
    lead_car_prob: float = 0.3
    traffic_speed: tuple[float, float] = (6.0, 12.0)
    rain: Rain | None = None


_URBAN_MOTION = MotionProfile(speed_min=4.0, speed_max=12.0, turn_spacing=220.0, stop_spacing=700.0)

PRESETS: dict[str, Preset] = {
    "urban": Preset(
        name="urban", motion=_URBAN_MOTION, road_half_width=7.0, lane_offset=1.0, oncoming_offset=1.9,
        markings=((0.0, True),),
    ),
    "highway": Preset(
        name="highway",
        motion=MotionProfile(speed_min=15.0, speed_max=20.0, accel_max=1.0, decel_max=1.5, lateral_accel_max=2.0,
                             curvature_std=0.0012, turn_spacing=0.0, grade_std=0.015),
        road_half_width=12.0, lane_offset=5.75, oncoming_offset=5.75,
        markings=((0.6, False), (4.0, True), (7.5, True), (11.2, False)),
        crown=0.025, curb_height=0.0, sidewalk=(1.5, 2.5), ground_extent=90.0,
        terrain=((0.0, 0.0), (3.0, -0.7), (7.0, -1.0), (15.0, 0.8), (40.0, 2.5), (120.0, 4.0)),
        terrain_relief=0.6,
        building_prob=0.08, frontage=(20.0, 60.0), gap=(40.0, 200.0), setback=(25.0, 60.0), depth=(15.0, 40.0),
        height=(6.0, 14.0), window_prob=0.2, back_row=False,
        parked_prob=0.0, tree_spacing=35.0, yard_trees=0.0, hedge_prob=0.0, fence_prob=0.0, bush_density=0.03,
        pole_spacing=50.0, sign_prob=0.1, guard_rails=True, median_barrier=True, noise_wall_prob=0.25,
        gantry_spacing=450.0,
        oncoming_per_100m=1.5, same_direction_per_100m=0.8, lead_car_prob=0.0, traffic_speed=(14.0, 25.0),
    ),
    "corridor": Preset(
        name="corridor",
        motion=MotionProfile(speed_min=4.0, speed_max=10.0, curvature_std=0.0008, turn_spacing=0.0,
                             grade_std=0.01),
        road_half_width=3.8, lane_offset=1.7, oncoming_offset=1.7, markings=((0.0, False),),
        curb_height=0.15, sidewalk=(0.8, 1.2), ground_extent=12.0, terrain_relief=0.0,
        building_prob=0.0, back_row=False, parked_prob=0.0, tree_spacing=0.0, yard_trees=0.0, hedge_prob=0.0,
        fence_prob=0.0, bush_density=0.0, pole_spacing=0.0, sign_prob=0.0,
        walls=7.0, tunnel_fraction=0.6, niche_spacing=50.0,
        oncoming_per_100m=0.4, lead_car_prob=0.0, traffic_speed=(5.0, 10.0),
    ),
    "rain": Preset(
        name="rain", motion=MotionProfile(speed_min=3.0, speed_max=10.0, turn_spacing=220.0, stop_spacing=700.0),
        road_half_width=7.0, lane_offset=1.0, oncoming_offset=1.9, markings=((0.0, True),),
        rain=Rain(),
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise UserError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}") from None
