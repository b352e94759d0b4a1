"""Estimation configuration: frozen pydantic models, units in field names, loaded from TOML.

The thesis's Table 5.2 values are the defaults of the urban canyon (artificial pose); scenario files set
their own. A misspelt key is an error naming the key and the file (extra="forbid").
The simulation part of a scenario lives in georef_fg.sim.config (ScenarioConfig composes both).
"""
from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from georef_fg.errors import ConfigError


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class InitialSigmas(_Frozen):
    """Sigma_xx,0: standard deviations of the initial state (Table 5.2)."""

    position_m: float = Field(0.5, gt=0)
    orientation_deg: float = Field(0.2, gt=0)
    velocity_mps: float = Field(1.0, gt=0)
    angular_velocity_degps: float = Field(1.0, gt=0)


class ProcessNoise(_Frozen):
    """Sigma_ww: process noise per epoch (Table 5.2); `form` = "diagonal" (thesis) or "white_acceleration"."""

    position_m: float = Field(0.002, gt=0)
    orientation_deg: float = Field(0.002, gt=0)
    velocity_mps: float = Field(0.005, gt=0)
    angular_velocity_degps: float = Field(0.005, gt=0)
    plane: float = Field(1e-5, gt=0)
    form: Literal["diagonal", "white_acceleration"] = "diagonal"


class MeasurementNoise(_Frozen):
    """Sigma_ll: laser points (building model / DTM) and pose information (Table 5.2)."""

    sigma_ls_model_m: float = Field(0.20, gt=0)
    sigma_ls_dtm_m: float = Field(0.30, gt=0)
    sigma_position_m: float = Field(1.0, gt=0)
    sigma_orientation_deg: float = Field(5.0, gt=0)


class AssignmentConfig(_Frozen):
    """Points -> planes (METHOD.md section 5). Gate = k_sigma * sigma(predicted point) + allowance."""

    voxel_size_m: float = Field(0.25, gt=0)
    gate_k_sigma: float = Field(3.0, gt=0)
    generalisation_allowance_m: float = Field(0.15, ge=0)
    max_gate_m: float = Field(1.0, gt=0)
    # state-uncertainty gate cap (objectspace/assignment.py, "Gate cap"; docs/decisions.md #24; 0 = off):
    # max_gate_m caps the gates the process noise widens; when the state itself is uncertain before the
    # prediction (Sigma_xx,0 at the first epoch, a long stretch without planes) the cap is raised to
    # min(max_state_gate_m, gate_k_sigma * sigma_state + generalisation_allowance_m)
    max_state_gate_m: float = Field(1.5, ge=0)
    polygon_buffer_m: float = Field(0.2, ge=0)
    min_points_per_plane: int = Field(5, ge=1)
    mad_k: float = Field(3.0, gt=0)
    # per-plane surface test (objectspace/assignment.py, step 5): a plane's points whose residuals trend across
    # them by more than 2 * generalisation_allowance_m at more than this angle to the plane lie on another
    # surface (balcony slab, reveal, the ground); 90 disables the test
    max_surface_angle_deg: float = Field(20.0, gt=0, le=90)
    # a point that passes gate and buffered polygon of two facades (e.g. parallel transverse walls closer than
    # the gate of an uncertain prediction) is assigned to neither
    reject_ambiguous: bool = True
    # line-of-sight test (objectspace/visibility.py; decision #27): a point whose ray from the scanner meets a
    # model surface (not on the point's own plane) more than line_of_sight_margin_m before the point is hidden
    # by the model (a room behind a window, a loggia) and is not assigned; only hits at least
    # line_of_sight_buffer_m inside the hit surface's polygon count (its generalised edges do not hide)
    line_of_sight_test: bool = True
    line_of_sight_margin_m: float = Field(0.3, gt=0)
    line_of_sight_buffer_m: float = Field(0.3, ge=0)
    use_roofs: bool = False
    use_dtm: bool = True
    dtm_gate_m: float = Field(0.5, gt=0)
    min_dtm_points_per_cell: int = Field(3, ge=1)
    # DTM cell-border buffer (m, plan view): a point within this distance of its cell's border is not assigned
    # to the DTM (objectspace/assignment.py step 3; the grid structure of the thesis's Fig. 5.16); 0 = off
    dtm_cell_buffer_m: float = Field(0.0, ge=0)
    # robust gates against clutter and model errors (issue 8; georef_fg/objectspace/robust_gates.py), opt-in:
    # occluder test: per facade the wall is located from the back (at this quantile, at least the 2nd point, of
    # the distances towards the sensor) and points clearly in front of it (objects between sensor and wall) are
    # dropped before the MAD test
    occluder_test: bool = False
    occluder_quantile: float = Field(0.25, gt=0, lt=0.5)
    # facade consensus: per epoch a robust pose correction in which every facade counts as at most
    # consensus_points points; facades whose mean residual then exceeds the allowance + k sigma are dropped
    facade_consensus: bool = False
    consensus_points: int = Field(10, ge=1)
    # temporal facade test (the batch smoother's re-assignment rounds; robust_gates.py step 3): every facade's
    # sightings (epoch, facade) seen from the trajectory estimated without that facade; a sighting whose mean
    # residual lies IN FRONT of the facade's own wall (located from the back over its sightings) by more than
    # max(generalisation_allowance_m, temporal_k * sqrt(scale^2 + pose variance)) is an occluder and dropped
    # (facades with at least temporal_min_sightings sightings; one elimination of the graph per facade)
    temporal_test: bool = False
    # ... with each sighting in front of its facade's wall compared with the wall sighting nearest in time
    # (the variance of the difference from the joint leave-out marginal; robust_gates.py step 3, decision #28)
    temporal_relative: bool = True
    # ... leaving out, with each facade, the facades of nearly the same normal (within this angle, either sense)
    # seen during its sightings, so that two contaminated facades cannot mask each other (0 = the facade alone)
    temporal_group_deg: float = Field(30.0, ge=0, lt=90)
    temporal_k: float = Field(3.0, gt=0)
    temporal_min_sightings: int = Field(5, ge=2)


class ConstraintConfig(_Frozen):
    """Constraint facades: plane states with |n| = 1 and a geometric relation (thesis Eqs. 5.18, 5.20)."""

    facades: tuple[str, ...] = ()
    relation: Literal["vertical", "parallel", "orthogonal", "none"] = "vertical"     # none: |n| = 1 only
    reference_facade: str | None = None
    method: Literal["projection", "perfect_measurement"] = "projection"


class IEKFConfig(_Frozen):
    max_iterations: int = Field(10, ge=1)
    tolerance: float = Field(1e-4, gt=0)
    innovation_gate_k: float | None = Field(None, gt=0)
    # how the gate tests a pose-information block (estimators.innovation_gate.gate_pose): "components" (each
    # component within k sigma) or "chi2" (the block's normalised innovation squared within the chi-square
    # quantile of the k-sigma probability, 3 dof)
    pose_gate: Literal["components", "chi2"] = "components"
    # LoD-2 model planes as plane states with a prior at the model plane (as graph.model_plane_sigma_m,
    # decisions #31); None = fixed planes (the thesis's)
    model_plane_sigma_m: float | None = Field(None, gt=0)
    model_plane_sigma_normal_deg: float = Field(0.001, gt=0)


class GraphConfig(_Frozen):
    """GTSAM settings (ECOSYSTEM.md: iSAM2 defaults under-iterate cm-level point-to-plane problems)."""

    relinearize_threshold: float = Field(0.01, gt=0)
    relinearize_skip: int = Field(1, ge=1)
    factorization: Literal["CHOLESKY", "QR"] = "CHOLESKY"
    max_extra_updates: int = Field(5, ge=0)
    tolerance: float = Field(1e-4, gt=0)
    robust_kernel: Literal["none", "huber", "cauchy"] = "none"
    robust_k: float = Field(1.345, gt=0)
    robust_pose_prior: bool = False
    # innovation gate of the incremental loops (iSAM2 filter, fixed-lag smoother) at the prediction, the IEKF's
    # rule (estimators.innovation_gate); None = off
    innovation_gate_k: float | None = Field(None, gt=0)
    pose_gate: Literal["components", "chi2"] = "components"       # as IEKFConfig.pose_gate
    # LoD-2 model planes as variables (issue 4, decisions #31): each model facade a plane with a prior at its
    # model plane (offset sigma m, normal sigma deg) instead of a fixed plane; None = fixed (the thesis's model)
    model_plane_sigma_m: float | None = Field(None, gt=0)
    model_plane_sigma_normal_deg: float = Field(0.001, gt=0)
    smoother_max_rounds: int = Field(3, ge=1)
    smoother_assignment_change: float = Field(0.01, gt=0)
    fixed_lag_s: float = Field(1.0, gt=0)


class EstimationConfig(_Frozen):
    """Everything the estimators need besides the data."""

    estimators: tuple[str, ...] = ("lkf", "iekf", "isam2", "smoother", "fixed-lag")
    use_pose_information: bool = True
    initial: InitialSigmas = InitialSigmas()
    process: ProcessNoise = ProcessNoise()
    measurement: MeasurementNoise = MeasurementNoise()
    assignment: AssignmentConfig = AssignmentConfig()
    constraints: ConstraintConfig = ConstraintConfig()
    iekf: IEKFConfig = IEKFConfig()
    graph: GraphConfig = GraphConfig()
    # epoch checkpoints of the LKF and the IEKF every N epochs in <out>/.checkpoints (georef_fg.checkpoint),
    # continued by `georef-fg run --resume`; 0 disables them. Does not change any result (not fingerprinted).
    checkpoint_every_epochs: int = Field(500, ge=0)

    @field_validator("estimators")
    @classmethod
    def _known_estimators(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if not v:
            raise ValueError("at least one estimator is needed")
        from georef_fg.estimators.registry import ESTIMATORS   # lazy: the registry imports the estimators

        bad = [e for e in v if e not in ESTIMATORS]
        if bad:
            raise ValueError(f"unknown estimator {bad[0]!r} (known: {', '.join(ESTIMATORS)})")
        return v


def deg(x: float) -> float:
    """Degrees -> radians (config values are in degrees, the core works in radians)."""
    return x * math.pi / 180.0


def format_validation_error(err: ValidationError) -> str:
    """One line naming the dotted key path(s) and the problem."""
    parts = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = "unknown key" if e["type"] == "extra_forbidden" else e["msg"]
        if e["type"] == "value_error":                   # our validators' own message, without pydantic's prefix
            msg = msg.removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}")
    return "; ".join(parts)


def read_toml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError("file not found", p) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"not valid TOML ({e})", p) from None


def parse_model(cls: type[BaseModel], data: dict[str, Any], source: str | Path) -> Any:
    """Validate `data` as `cls`; a failure is a ConfigError naming the key and the file."""
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e), source) from None


def load_estimation_config(path: str | Path, base: EstimationConfig | None = None) -> EstimationConfig:
    """An [estimation] table (or a whole file of estimation settings) -> EstimationConfig. With `base`, the
    file overlays it: the keys the file sets replace base's, table by table (nested tables merged, lists and
    values replaced); keys it does not set keep base's values, not the defaults. Misspelt keys or bad values
    are a ConfigError naming the file."""
    data = read_toml(path)
    table = data.get("estimation", data)
    if base is not None:
        table = _merged(base.model_dump(mode="json"), table)
    return parse_model(EstimationConfig, table, path)


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merged(out[key], value)
        else:
            out[key] = value
    return out
