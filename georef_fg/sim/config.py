"""Scenario configuration: frozen pydantic models loaded from a scenario TOML file.

A scenario file has three parts: `name`, `seed`, a `[simulation]` table (this module) and an `[estimation]`
table (georef_fg.config.EstimationConfig, the thesis's Table 5.2 values). Unknown keys are errors naming the
key and the file. Units are in the field names (_m, _deg, _s, _hz); angles are degrees in files.

Every effect by which the true world differs from the LoD-2 model is a field here with a documented default
(docs/dataset-format.md, section "Simulation"), so a study can switch it off or scale it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator

from georef_fg.config import EstimationConfig, parse_model, read_toml
from georef_fg.errors import ConfigError


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Vec3 = tuple[float, float, float]


class FrameConfig(_Frozen):
    """Project CRS and the local ENU origin (project CRS coordinates) the world is built around."""

    crs: str = "EPSG:25832+7837"          # ETRS89 / UTM 32N + DHHN2016 height (NRW)
    origin: Vec3 = (364560.0, 5621380.0, 55.0)  # a plausible spot in Bonn (NRW), metres


class WorldEffects(_Frozen):
    """How the true world differs from the LoD-2 model (all sizes in metres/degrees).

    Sizes given as (lo, hi) are drawn uniformly per object. Object counts (trees, cars, ...) are per world;
    the defaults here are the urban canyon's, the other worlds override them (InnerCourtyardWorld,
    CityGMLWorld). `WorldEffects.none()` switches every effect off (true world = model + smooth terrain).
    """

    facade_offset_sigma_m: float = Field(0.03, ge=0)      # per-wall shift along its normal, N(0, sigma)
    facade_tilt_sigma_deg: float = Field(0.2, ge=0)       # per-wall tilt about its bottom edge, N(0, sigma)
    floor_height_m: float = Field(3.0, gt=0)
    window_width_m: float = Field(1.3, gt=0)
    window_height_m: float = Field(1.7, gt=0)
    window_sill_m: float = Field(0.9, ge=0)               # above the floor level
    window_spacing_m: float = Field(2.6, gt=0)            # centre to centre along the wall
    window_recess_m: float = Field(0.15, ge=0)            # depth of window/door reveals (0: no openings)
    # share of the windows whose glass lets the beam into the room (no curtain/blind): returns from the
    # interior, room_depth_m behind the facade; the others return from the glass/curtain at the reveal depth
    window_interior_probability: float = Field(0.6, ge=0, le=1)
    room_depth_m: tuple[float, float] = (2.5, 5.0)
    door_width_m: float = Field(1.1, gt=0)
    door_height_m: float = Field(2.2, gt=0)
    door_probability: float = Field(0.3, ge=0, le=1)      # ground-floor window slot becomes a door
    # a door is a recessed entrance (porch, not in LoD-2: the footprint is the outer wall line)
    entrance_recess_probability: float = Field(0.5, ge=0, le=1)
    entrance_recess_depth_m: tuple[float, float] = (1.0, 2.0)
    entrance_recess_width_m: float = Field(2.2, gt=0)
    balcony_probability: float = Field(0.3, ge=0, le=1)   # per upper-floor window slot
    balcony_depth_m: float = Field(1.2, gt=0)
    balcony_width_m: float = Field(2.2, gt=0)
    balcony_height_m: float = Field(1.1, gt=0)            # solid parapet box (slab + railing)
    # loggias (recessed balconies, not in LoD-2): per wall with openings (>= 2 floors, >= 5 m) a column of
    # them over the upper floors, 1 m parapet
    loggia_probability: float = Field(0.1, ge=0, le=1)
    loggia_width_m: float = Field(3.0, gt=0)
    loggia_depth_m: tuple[float, float] = (1.2, 1.8)
    # oriel (bay window on the upper floors, Erker): not in LoD-2 (the footprint is the ground floor's);
    # per wall with openings that is at least 7 m long and 3 floors high
    oriel_probability: float = Field(0.3, ge=0, le=1)
    oriel_depth_m: tuple[float, float] = (0.5, 0.9)
    oriel_width_m: tuple[float, float] = (2.4, 3.6)
    # shop front: per wall with openings (>= 2 slots, >= 2 floors) the ground floor is shop windows (2.1 m
    # wide, 0.5 m to 0.4 m below the first floor) with the shop behind, one door, half of them an awning
    shop_front_probability: float = Field(0.4, ge=0, le=1)
    shop_depth_m: tuple[float, float] = (4.0, 8.0)
    # facade relief of period facades (plinth, floor cornices, main cornice, pilasters between the window
    # axes), per wall with openings; depths U(relief_depth_m) (main cornice up to twice the upper bound).
    # Off by default: it widens the per-plane MAD test, so more off-plane points are kept (biased planes)
    relief_probability: float = Field(0.0, ge=0, le=1)
    relief_depth_m: tuple[float, float] = (0.1, 0.2)
    downpipe_probability: float = Field(0.5, ge=0, le=1)  # per wall with openings: a 10 cm rain pipe near one end
    roof_overhang_m: float = Field(0.4, ge=0)             # eaves and gable ends beyond the walls
    terrain_roughness_sigma_m: float = Field(0.01, ge=0)  # white noise on the true terrain nodes
    terrain_true_resolution_m: float = Field(0.25, gt=0)  # node spacing of the true terrain mesh
    curb_height_m: float = Field(0.12, ge=0)              # sidewalk above the road (urban canyon)
    sidewalk_width_m: float = Field(2.5, ge=0)
    parked_cars: int = Field(22, ge=0)
    van_share: float = Field(0.25, ge=0, le=1)            # of the parked cars: vans (5.2 x 2.0 x 2.4 m)
    clutter_objects: int = Field(20, ge=0)                # posts, signs, bins, cabinets, bollards (urban canyon)
    bicycles: int = Field(6, ge=0)
    containers: int = Field(0, ge=0)                      # courtyard
    material_stacks: int = Field(0, ge=0)                 # courtyard: stored material
    # trees: a trunk and a crown of randomly oriented leaves (triangles) in an ellipsoid; the leaf area
    # density (m^2 of leaf per m^3 of crown) sets how much of the crown a beam passes (about
    # exp(-0.5 LAD path) through the crown)
    trees: int = Field(12, ge=0)
    tree_crown_radius_m: tuple[float, float] = (2.5, 3.5)
    tree_crown_base_m: tuple[float, float] = (4.5, 5.5)   # above the ground (4.5 m: clearance over a roadway)
    tree_crown_height_m: tuple[float, float] = (5.0, 8.0)
    leaf_area_density: float = Field(0.7, ge=0)           # summer crowns (LAI ~4 over 5-8 m of crown)
    leaf_size_m: float = Field(0.3, gt=0)                 # side of the (equilateral) leaf triangles
    bushes: int = Field(0, ge=0)                          # shrubs (leaf clouds, 0.6-1.8 m high)

    @classmethod
    def none(cls) -> "WorldEffects":
        """Every effect off: walls exactly on the model, no openings, overhangs, roughness or objects."""
        return cls(facade_offset_sigma_m=0.0, facade_tilt_sigma_deg=0.0, window_recess_m=0.0,
                   window_interior_probability=0.0, entrance_recess_probability=0.0, balcony_probability=0.0,
                   loggia_probability=0.0, oriel_probability=0.0, shop_front_probability=0.0,
                   relief_probability=0.0, downpipe_probability=0.0, roof_overhang_m=0.0,
                   terrain_roughness_sigma_m=0.0, parked_cars=0, clutter_objects=0, bicycles=0, containers=0,
                   material_stacks=0, trees=0, bushes=0)


class UrbanCanyonWorld(_Frozen):
    """A straight street with continuous rows of row houses; facades almost all parallel to the street.

    Each house is its own LoD-2 building (own walls, as in the NRW tiles: a row of 5-9.5 m wide houses, not
    one long block); the east row has house edges (setbacks) and protruding bays: the transverse facades.
    """

    kind: Literal["urban_canyon"] = "urban_canyon"
    street_azimuth_deg: float = 8.0        # street direction, clockwise from north (world ENU frame)
    street_width_m: float = Field(17.0, gt=0)   # facade to facade
    slope_percent: float = 1.0             # terrain rises along the street
    cross_slope_percent: float = 0.5
    # buildings along the street (lengths along the street, m); row starts at s = -8 m. The first west
    # building (UC_W00, 38 m: an apartment block) carries the constraint facade UC_W00_wall0.
    west_building_lengths_m: tuple[float, ...] = (38.0, 6.5, 5.5, 7.0, 6.0, 8.0)
    east_building_lengths_m: tuple[float, ...] = (6.5, 5.5, 6.0, 5.0, 7.0, 5.5, 6.0, 6.5, 5.0, 6.5, 5.5, 6.0)
    east_setbacks_m: tuple[float, ...] = (0.0, 1.2, 0.0, -0.8, 0.5, 0.0, 1.5, 0.4, 0.0, -0.6, 0.3, 0.0)  # house edges
    east_jutties: int = Field(4, ge=0)     # protruding bays (risalits) on the east facades
    building_depth_m: tuple[float, float] = (11.0, 14.0)
    eave_height_m: tuple[float, float] = (13.0, 19.0)
    gable_probability: float = Field(0.6, ge=0, le=1)
    roof_pitch_deg: tuple[float, float] = (30.0, 45.0)
    row_start_m: float = -8.0
    street_tree_sides: Literal["east", "west", "both"] = "both"   # parking lanes with tree pits
    effects: WorldEffects = WorldEffects()


class InnerCourtyardWorld(_Frozen):
    """A closed, extensive courtyard: a ring of LoD-2 row houses around a yard with a gently sloping terrain.

    The yard sides of the houses carry annexes: in the model narrow stair towers up to below the eave and
    one-storey extensions (BuildingParts); not in the model steel balcony towers added later, trees in the
    middle of the yard, shrubs, cars, bicycle stands, containers, material (optional: garages, sheds, hedges).
    """

    kind: Literal["inner_courtyard"] = "inner_courtyard"
    yard_size_m: tuple[float, float] = (40.0, 32.0)   # east-west, north-south inner extent
    buildings_per_side: tuple[int, int] = (7, 5)       # along east-west sides (incl. the corners), north-south
    building_depth_m: tuple[float, float] = (10.0, 14.0)
    eave_height_m: tuple[float, float] = (9.0, 15.0)
    setback_m: float = Field(1.5, ge=0)                # max house-edge step
    gable_probability: float = Field(0.4, ge=0, le=1)
    roof_pitch_deg: tuple[float, float] = (30.0, 45.0)
    slope_percent: tuple[float, float] = (1.5, -0.8)   # terrain slope east, north
    annex_probability: float = Field(0.7, ge=0, le=1)  # per ring house: a stair tower or extension on the yard side
    # of the annexes: steel balcony towers added after the survey, missing in the model
    annex_unmodelled_probability: float = Field(0.4, ge=0, le=1)
    # garages in a row on the north side of the yard (off by default: under the drone's loop their roofs hide
    # the ground the courtyard's height rests on -- the DTM is its only vertical information)
    garages: int = Field(0, ge=0)
    # sheds / bicycle shelters in the yard, not in the model (off by default: a flat shed roof seen from the
    # drone is a second "ground" 2.2-2.6 m up that a poorly predicted height can lock onto)
    sheds: int = Field(0, ge=0)
    yard_parking: int = Field(10, ge=0)                # cars parked along the south, west and east walls
    hedges: int = Field(0, ge=0)                       # hedges in the yard (4-8 m long, 1.2-1.8 m high)
    # trees in the middle of the yard (east, north m), clear of the drone's loop; effects.trees of them are planted
    tree_positions_m: tuple[tuple[float, float], ...] = ((-6.5, 1.0), (6.0, -1.5), (0.0, 4.5), (-1.0, -3.5),
                                                         (11.0, 3.0))
    effects: WorldEffects = WorldEffects(
        curb_height_m=0.0, sidewalk_width_m=0.0, shop_front_probability=0.0, window_interior_probability=0.8,
        balcony_probability=0.35, loggia_probability=0.35, parked_cars=3, clutter_objects=0, bicycles=8,
        containers=2, material_stacks=5, trees=3, bushes=12, tree_crown_radius_m=(3.0, 4.0),
        tree_crown_base_m=(2.5, 3.5), tree_crown_height_m=(6.0, 8.0))


class CityGMLWorld(_Frozen):
    """A real LoD-2 model as the model; the true world adds the effects to its walls and roofs.

    `model_path` may be absolute, relative to the scenario file, or start with `$GEOREF_FG_DATA/`.
    """

    kind: Literal["citygml"] = "citygml"
    model_path: str
    aoi_margin_m: float = Field(60.0, gt=0)            # model clipped to the waypoint bbox + margin
    dtm_resolution_m: float = Field(1.0, gt=0)
    effects: WorldEffects = WorldEffects(parked_cars=8, clutter_objects=10, bicycles=0, trees=0,
                                         terrain_true_resolution_m=0.5)


WorldConfig = Annotated[Union[UrbanCanyonWorld, InnerCourtyardWorld, CityGMLWorld], Field(discriminator="kind")]


class PlatformConfig(_Frozen):
    """Platform and trajectory. Epoch k is at time start_time_s + k / rate_hz."""

    kind: Literal["car", "drone"] = "car"
    rate_hz: float = Field(100.0, gt=0)
    epochs: int = Field(2482, ge=2)
    start_time_s: float = 0.0
    length_m: float = Field(44.1, gt=0)                 # 3-D length of the trajectory (sum over epochs)
    start_along_m: float = 6.0                           # car: start position along the street
    lateral_offset_m: float = -2.5                       # car: + left of the street axis
    body_height_m: float = Field(1.0, gt=0)              # car: body origin above the road
    speed_variation: float = Field(0.15, ge=0, lt=1)     # relative amplitude of the speed changes
    lateral_wiggle_m: float = Field(0.10, ge=0)
    bump_time_s: tuple[float, float] = (8.3, 8.7)        # car: bump (vertical jolt + pitch)
    bump_height_m: float = 0.03
    bump_pitch_deg: float = 0.3
    altitude_m: tuple[float, float] = (5.0, 9.0)         # drone: min/max height above the yard
    yard_inset_m: float = Field(5.0, gt=0)               # drone: distance of the loop from the walls
    heading_amplitude_deg: float = Field(40.0, ge=0)     # drone: heading deviation from the track
    waypoints: tuple[tuple[float, float], ...] = ()      # citygml world: project-CRS x, y of the route


class ScannerConfig(_Frozen):
    """One scanner: type, mount (lever arm t_bs in the body frame, boresight angles deg) and error model.

    Riegl VQ-250: 2-D profiler, rays in the scanner y-z plane, `points_per_profile` per profile, one profile
    per scanner per epoch at 100 Hz. Velodyne VLP-16: 16 channels over vertical_fov_deg, 360 deg, azimuth step
    from `points_per_profile` per channel and rotation.
    """

    type: Literal["riegl_vq250", "vlp16"]
    name: str
    lever_arm_m: Vec3
    boresight_deg: Vec3 = (0.0, 0.0, 0.0)               # R_bs = R(omega, phi, kappa) per conventions
    points_per_profile: int = Field(3000, ge=8)         # VQ-250: per profile; VLP-16: per channel
    range_noise_m: float = Field(0.005, ge=0)
    angle_noise_deg: float = Field(0.001, ge=0)
    max_range_m: float = Field(200.0, gt=0)
    min_range_m: float = Field(1.5, ge=0)
    channels: int = Field(16, ge=1)                     # VLP-16
    vertical_fov_deg: tuple[float, float] = (-15.0, 15.0)


def _default_scanners() -> tuple[ScannerConfig, ...]:
    return ()


class RieglPoseConfig(_Frozen):
    """GNSS/IMU pose = truth + systematic deviation (growing in east and up, constant in north) + a jump + noise.

    Deviation per axis (e, n, u): start + (end - start) * (tau ** exponent), tau = time fraction 0..1;
    at jump_time_s the deviation jumps by jump_m (east down, north/up up: the thesis's bump).

    Defaults from the thesis text (section 5.5.2; docs/decisions.md entry 13): the deviations from the laser
    tracker "tend to increase over time and can reach up to 17 cm" "except for the northern component (which
    corresponds approximately to the direction of driving)"; "only for the altitude component, the deviations
    are virtually zero at the beginning" (Fig. 5.15b). North is not small but constant: in Fig. 5.17(a) "in the
    driving direction (north direction), the IEKF provides a more accurate estimation compared to the Riegl
    solution. The difference between the two solutions is about 10 cm for the first 8 seconds", so the Riegl
    pose's north RMSE is at least ~10 cm from the start: a constant north deviation of 10 cm.
    """

    enabled: bool = True
    deviation_start_m: Vec3 = (0.03, 0.10, 0.0)
    deviation_end_m: Vec3 = (0.17, 0.10, 0.15)
    deviation_exponent: Vec3 = (1.0, 1.0, 1.6)
    jump_time_s: float = 8.5
    jump_m: Vec3 = (-0.015, 0.015, 0.015)
    orientation_drift_deg: Vec3 = (0.01, 0.01, 0.03)
    noise_position_m: float = Field(0.003, ge=0)
    noise_orientation_deg: float = Field(0.005, ge=0)


class ArtificialPoseConfig(_Frozen):
    """Thesis Eq. 5.21/5.22: Riegl pose + N(0, sigma) per epoch; position sigma multiplied for a share of epochs."""

    sigma_position_m: float = Field(1.0, ge=0)
    sigma_orientation_deg: float = Field(5.0, ge=0)
    bad_epoch_share: float = Field(0.85, ge=0, le=1)
    bad_sigma_position_m: float = Field(3.0, ge=0)


class TrackerConfig(_Frozen):
    """Laser tracker: 3-D position of a CCR on the platform (lever arm in the body frame)."""

    enabled: bool = True
    lever_arm_m: Vec3 = (0.2, 0.0, 1.35)
    noise_m: float = Field(0.001, ge=0)


class InitialPoseConfig(_Frozen):
    """Start pose given to the estimators: truth at epoch 0 perturbed with Sigma_xx,0 (scaled), or given."""

    mode: Literal["perturbed_truth", "truth", "given"] = "perturbed_truth"
    sigma_scale: float = Field(1.0, ge=0)
    position: Vec3 | None = None           # mode "given": project CRS
    theta_deg: Vec3 | None = None


class PosesConfig(_Frozen):
    pose_information: Literal["none", "riegl", "artificial"] = "riegl"
    riegl: RieglPoseConfig = RieglPoseConfig()
    artificial: ArtificialPoseConfig = ArtificialPoseConfig()
    tracker: TrackerConfig = TrackerConfig()
    initial: InitialPoseConfig = InitialPoseConfig()


class FaultsConfig(_Frozen):
    """Controlled faults (issue 8): each default means "no fault", so a scenario without [simulation.faults]
    gives byte-identical datasets. Model faults (missing building, moved/tilted facade) change only the LoD-2
    model the estimators get, not the true world the scanners see; clutter adds points to the scans; the pose
    outlier burst is added to the written pose information (riegl or artificial). Applied in georef_fg/sim/faults.py.
    """

    clutter_share: float = Field(0.0, ge=0, le=5)          # extra points per epoch and scanner / reference count:
    clutter_share_of: Literal["all", "facade"] = "all"      # all measured points, or those near model walls
    clutter_offset_m: tuple[float, float] = (0.2, 1.0)      # U(a, b) distance in front of the wall (sensor side)
    clutter_near_facade_m: float = Field(0.3, gt=0)         # clutter is seeded at points this close to a model wall
    # "objects": panels in front of the walls occlude the rays (points replaced, share of all / wall points);
    # "scatter": points added along the wall normal (the first model; 25 cm voxels keep most of them)
    clutter_kind: Literal["objects", "scatter"] = "objects"
    clutter_object_size_m: tuple[float, float] = (0.6, 2.5)  # objects: panel width and height U(a, b)
    missing_building: str = ""                              # building id dropped from the model (with its parts)
    moved_facade: str = ""                                  # facade id moved in the model ...
    moved_facade_m: float = 0.0                             # ... along its outward normal by this (m)
    tilted_facade: str = ""                                 # facade id tilted in the model ...
    tilted_facade_deg: float = 0.0                          # ... about its bottom edge (+: top leans outward)
    pose_outlier_m: Vec3 = (0.0, 0.0, 0.0)                  # offset (e, n, u) added to the pose information ...
    pose_outlier_start_s: float = 0.0                       # ... for epochs with start <= t < start + duration
    pose_outlier_duration_s: float = Field(0.0, ge=0)

    @property
    def active(self) -> bool:
        return self != FaultsConfig()


class SimulationConfig(_Frozen):
    frame: FrameConfig = FrameConfig()
    world: WorldConfig
    platform: PlatformConfig = PlatformConfig()
    scanners: tuple[ScannerConfig, ...] = Field(min_length=1)
    poses: PosesConfig = PosesConfig()
    faults: FaultsConfig = FaultsConfig()
    laz_scale_m: float = Field(1e-4, gt=0)

    @field_validator("scanners")
    @classmethod
    def _unique_scanner_names(cls, v: tuple[ScannerConfig, ...]) -> tuple[ScannerConfig, ...]:
        """Each scanner writes scans/<name>.laz: two scanners of one name would write into one file."""
        names = [s.name for s in v]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"scanner names must be unique (each writes scans/<name>.laz): {', '.join(dup)}")
        for n in names:
            if not n or n != n.strip() or any(c in n for c in '/\\:*?"<>|'):
                raise ValueError(f"scanner name {n!r} is not usable as a file name")
        return v


class ScenarioConfig(_Frozen):
    name: str
    seed: int = Field(ge=0)
    description: str = ""
    simulation: SimulationConfig
    estimation: EstimationConfig = EstimationConfig()


def load_scenario(path: str | Path) -> ScenarioConfig:
    """Read a scenario TOML file; errors are ConfigError naming the key and the file."""
    data = read_toml(path)
    if "simulation" not in data:
        raise ConfigError("simulation: missing table [simulation] (is this a scenario file?)", path)
    return parse_model(ScenarioConfig, data, path)


def resolve_model_path(world: CityGMLWorld, scenario_path: str | Path) -> Path:
    """`$GEOREF_FG_DATA/...` (default ../shared/data next to the project), absolute, or scenario-relative."""
    import os

    p = world.model_path
    if p.startswith("$GEOREF_FG_DATA"):
        default = Path(__file__).resolve().parents[2].parent / "shared" / "data"
        base = Path(os.environ.get("GEOREF_FG_DATA", str(default)))
        return base / p[len("$GEOREF_FG_DATA"):].lstrip("/\\")
    q = Path(p)
    return q if q.is_absolute() else Path(scenario_path).resolve().parent / q
