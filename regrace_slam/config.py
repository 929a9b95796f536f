"""One typed configuration tree for every stage, with the defaults of DESIGN.md section 4.

Load with ``load_config(path)``, dump with ``dump_config(cfg)``. Unknown keys and bad values raise
``ConfigError`` naming the dotted key.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from regrace_slam.errors import InputError


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class InputConfig(Section):
    labels: Literal["auto", "gt", "predicted", "none"] = Field(
        "auto", description="auto: the sequence's own labels when it has them, else the label-free mode"
    )
    predicted_dir: str = Field(
        "predictions", description="folder (beside velodyne/) of predicted labels, for labels=predicted"
    )
    elevation_correction_deg: float | None = Field(
        None,
        description="added to every point's elevation as a scan is read; unset: 0.205 for KITTI-layout "
        "sequences (KITTI's HDL-64E reads that much low; KISS-ICP's KITTI loader corrects it too, and "
        "the simulator models it), 0 for a plain folder of scans",
    )

    def reader_options(self) -> dict:
        """How to read a sequence: the keyword arguments of ``open_sequence`` and ``KittiSequence``."""
        return {
            "labels": self.labels,
            "predicted_dir": self.predicted_dir,
            "elevation_correction_deg": self.elevation_correction_deg,
        }


class OdometryConfig(Section):
    """KISS-ICP settings (its own defaults), and the grid its poses are snapped to."""

    max_range: float = Field(100.0, gt=0)
    min_range: float = Field(0.0, ge=0)
    deskew: bool | None = Field(
        None,
        description="undo each scan's motion distortion with KISS-ICP's constant-velocity prediction "
        "before registering it; unset: decided per sequence, like submaps.deskew",
    )
    voxel_size: float | None = Field(None, gt=0)
    max_points_per_voxel: int = Field(20, ge=1)
    initial_threshold: float = Field(2.0, gt=0)
    min_motion_th: float = Field(0.1, ge=0)
    max_num_iterations: int = Field(500, ge=1)
    convergence_criterion: float = Field(1e-4, gt=0)
    max_num_threads: int = Field(
        0,
        ge=0,
        description="KISS-ICP threads (0: all cores). KISS-ICP applies the count of the first "
        "registration a process creates to every later one (a static TBB limit): the front-end and "
        "reader, each a process of its own, get theirs; a second value in one process is ignored",
    )
    snap_m: float = Field(
        1e-5,
        ge=0,
        description="grid of the odometry's translations (m). KISS-ICP's thread pool sums in a varying "
        "order, so the last bits of its poses change from run to run, and voxel and cluster "
        "boundaries downstream would turn that into other objects and loops. Each pose is snapped to "
        "this grid before it enters KISS-ICP's state or anything else, which removes the difference "
        "unless a value falls within that noise of a grid boundary (docs/performance.md). snap_m and "
        "snap_rad 0 turn it off; then only max_num_threads 1 keeps runs reproducible",
    )
    snap_rad: float = Field(1e-7, ge=0, description="grid of the rotation vectors (rad); see snap_m")


class SubmapConfig(Section):
    window_m: float = Field(20.0, gt=0, description="3D distance from the window's first scan that closes it")
    voxel_m: float = Field(0.1, gt=0)
    stride_m: float = Field(
        10.0, ge=0, description="distance between the first scans of consecutive submaps; 0: one per scan"
    )
    max_scans: int = Field(400, ge=1, description="a window also closes after this many scans (a parked car)")
    deskew: bool | None = Field(
        None,
        description="undo each scan's motion distortion (constant velocity between consecutive poses) "
        "before fusing it; unset: on, unless the sequence's scans are known to be motion-compensated "
        "(KITTI odometry scans are; the simulator's and a plain folder's are taken as raw)",
    )


class ObjectConfig(Section):
    eps_m: float = Field(0.5, gt=0)
    min_samples: int = Field(2, ge=1)
    min_voxels: int = Field(800, ge=1)
    excluded_classes: list[int] = [0, 1, 40, 44, 48, 49, 60, 72, 70, 99]
    points_per_object: int = Field(1024, ge=8)
    normal_neighbours: int = Field(32, ge=3)
    normal_ambiguous_m: float = Field(
        0.05,
        ge=0,
        description="normals point away from the object's centre, except where the tangent plane "
        "passes within this of the centre (and on flat objects, see normal_flat_ratio): there they "
        "point towards the submap origin (the sensor)",
    )
    normal_flat_ratio: float = Field(
        0.1, ge=0, description="flat object: RMS thickness under this fraction of its RMS width"
    )
    ground_threshold_m: float = Field(
        0.25,
        gt=0,
        description="label-free mode (ground removal on a morphological ground surface, then "
        "Euclidean clustering of the rest, every cluster one object): ground is the points less "
        "than this above the surface",
    )
    ground_cell_m: float = Field(1.0, gt=0, description="grid cell of the ground surface")
    ground_window_m: float = Field(
        8.0, gt=0, description="objects narrower than this are removed from the ground surface"
    )
    labelfree_eps_m: float = Field(0.5, gt=0)
    labelfree_min_voxels: int = Field(800, ge=1, description="per submap; single scans need far fewer")


class ModelConfig(Section):
    points_per_object: int = Field(1024, ge=8, description="points fed to RIConv++ per object")
    stage_points: list[int] = [1024, 512]
    stage_neighbours: list[int] = [8, 16]
    stage_channels: list[int] = [32, 64, 128]
    graph_k: int = Field(30, ge=1, description="kNN graph; fully connected for graph_k + 1 objects or fewer")
    edge_channels: int = Field(64, ge=1)
    egnn_hidden: list[int] = [128, 256]
    egnn_channels: list[int] = [256, 512]
    descriptor_dim: int = Field(256, ge=8)
    gem_p: float = Field(3.0, gt=0, description="initial GeM exponent (learned)")
    weights: str | None = Field(None, description="path to weights; None: the shipped ones")


class TrainingConfig(Section):
    positive_m: float = Field(3.0, gt=0)
    positive_min_gap_s: float = Field(
        0.0, ge=0, description="positives at least this far apart in time; 30 trains on revisits only"
    )
    negative_m: float = Field(20.0, gt=0)
    margin: float = Field(1.0, gt=0)
    lr: float = Field(1e-4, gt=0)
    refine_lr: float = Field(1e-5, gt=0)
    epochs: int = Field(20, ge=1)
    refine_epochs: int = Field(0, ge=0)
    batch_pairs: int = Field(8, ge=2, description="(query, random positive) pairs per batch")
    triplet_swap: bool = True
    seed: int = Field(0, ge=0)
    rotation_augmentation: bool = True
    submap_stride_m: float = Field(
        2.0, gt=0, description="training submaps start this often, so every submap has positives"
    )
    max_batches_per_epoch: int | None = Field(None, ge=1, description="None: every query once per epoch")
    validation_batch_submaps: int = Field(16, ge=1)


# Default revisit thresholds on the consistency score, per matching (LoopConfig.threshold = None).
REVISIT_THRESHOLD = {"mutual": 5.0, "nearest": 40.0}
# Across sessions (LoopConfig.session_threshold = None), this share of the in-session threshold.
SESSION_THRESHOLD_SHARE = 0.5
# What ``loops.method: paper`` fixes: the REGRACE paper's loop stage (and its reference code's).
PAPER_LOOPS = {"matching": "mutual", "object_features": "riconv", "nearest_within": 1.0}


class LoopConfig(Section):
    method: Literal["tuned", "paper"] = Field(
        "tuned",
        description="paper: the REGRACE paper's loop stage as a whole (mutual nearest neighbours on "
        "RIConv++ features, RANSAC on the object centres, the highest consistency score wins); it "
        "sets matching, object_features and nearest_within, and refuses other values for them. "
        "tuned: those three as set (docs/loop-closure.md compares the two)",
    )
    time_exclusion_s: float = Field(30.0, ge=0)
    top_k: int = Field(20, ge=1)
    matching: Literal["nearest", "mutual"] = Field(
        "nearest",
        description="object matches: each object's match_k nearest of its class both ways (nearest), "
        "or the reference's mutual nearest neighbours, found by random RANSAC samples (mutual)",
    )
    object_features: Literal["riconv", "node"] = Field(
        "riconv",
        description="features objects are matched on: riconv, each object's RIConv++ encoding (the "
        "paper's), or node, the post-EGNN node-head outputs that the global descriptor pools",
    )
    match_k: int = Field(2, ge=1, description="neighbours per object for matching: nearest")
    max_edges: int = Field(16, ge=1, description="nearest: best-supported compatible pairs made triangles")
    max_triangles: int = Field(32, ge=1, description="nearest: best-supported triangles solved per candidate")
    ransac_iterations: int = Field(1000, ge=1, description="samples drawn per candidate")
    ransac_max_models: int = Field(256, ge=1, description="passing samples solved per candidate")
    ransac_sample: int = Field(4, ge=3)
    edge_ratio: float = Field(0.8, gt=0, le=1)
    inlier_m: float = Field(1.0, gt=0)
    consistency_tolerance_m: float = Field(1.0, gt=0, description="d_t of the consistency score")
    threshold: float | None = Field(
        None,
        ge=0,
        description="a revisit if the consistency score exceeds this; None: the matching's own "
        "(mutual 5, nearest 40: its right matches give several times more consistent pairs)",
    )
    nearest_within: float = Field(
        0.5,
        ge=0,
        le=1,
        description="of the candidates scoring at least this fraction of the best score, the one the "
        "model places nearest wins; 1: the highest score alone (the reference's rule)",
    )
    seed: int = Field(0, ge=0)
    session_threshold: float | None = Field(
        None,
        ge=0,
        description="multi-session: a cross-session revisit if its consistency score exceeds this; "
        "None: half the in-session threshold (nearest: 20). A later drive meets other parked vehicles "
        "and often keeps the other lane, so its true revisits score lower than in-session ones, and "
        "what it accepts must also agree (session_agreeing) before it moves the session "
        "(docs/multi-session.md has the scores measured)",
    )
    session_agreeing: int = Field(
        2, ge=1,
        description="multi-session: cross-session loops that must agree with each other (through the "
        "odometry between them, within the back-end's drift budget) before a session is placed in a "
        "prior map; one wrong loop alone then never moves it",
    )
    session_joint: bool = Field(
        False,
        description="multi-session: optimise the prior maps' submap poses together with this session's "
        "(each prior's chain of submaps, its first one anchored, joined by the cross-session loops); "
        "False: the prior maps are held fixed",
    )

    @model_validator(mode="after")
    def _paper_method(self) -> LoopConfig:
        if self.method != "paper":
            return self
        for key, value in PAPER_LOOPS.items():
            if key in self.model_fields_set and getattr(self, key) != value:
                raise ValueError(f"method paper fixes {key} to {value!r}; leave it out or use method tuned")
            object.__setattr__(self, key, value)  # not an assignment: no validation again
        return self

    @property
    def revisit_threshold(self) -> float:
        """The consistency score a revisit must exceed."""
        if self.threshold is not None:
            return self.threshold
        return REVISIT_THRESHOLD[self.matching]

    def across_sessions(self) -> LoopConfig:
        """These settings with the cross-session revisit threshold as the revisit threshold."""
        threshold = self.session_threshold
        if threshold is None:
            threshold = SESSION_THRESHOLD_SHARE * self.revisit_threshold
        return self.model_copy(update={"threshold": threshold})


class RegistrationConfig(Section):
    method: Literal["point_to_point", "point_to_plane"] = "point_to_plane"
    threshold_m: float = Field(0.5, gt=0)
    max_iterations: int = Field(50, ge=1)
    source_points_per_object: int = Field(128, ge=1, description="candidate points per object (ICP source)")
    target_points_per_object: int = Field(512, ge=1, description="query points per object (ICP target)")
    min_fitness: float = Field(0.3, ge=0, le=1, description="reject: fewer source points matched than this")
    max_rmse_m: float = Field(0.3, gt=0, description="reject: a larger RMSE over the matched points")
    information_max_points: int = Field(
        50,
        ge=1,
        description="neighbouring points' errors are correlated, so a loop's information matrix counts "
        "at most this many correspondences, each with the noise of the fit's RMSE: at a 0.12 m RMSE "
        "about 2 cm / 0.1 deg standard deviations, the errors of registration on real scans",
    )
    information_min_sigma_m: float = Field(0.05, gt=0, description="floor of that per-point noise (m)")


class BackendConfig(Section):
    prior_sigmas: list[float] = Field([1e-3] * 6, min_length=6, max_length=6)
    odometry_noise: Literal["drift", "fixed"] = Field(
        "drift",
        description="drift: each odometry edge's sigmas are the drift budget over its length "
        "(drift_translation_pct, drift_rotation_deg_100m), so a long chain can bend as far as real "
        "odometry drifts; fixed: odometry_sigmas per edge (optionally scaled with distance)",
    )
    drift_translation_pct: float = Field(
        2.0,
        gt=0,
        description="odometry translation drift budget, % of the distance travelled: KISS-ICP "
        "averages 0.5 % on real KITTI (00-10), S-PTAM 1.5 % on KITTI 00; the budget covers both with "
        "room to spare",
    )
    drift_rotation_deg_100m: float = Field(
        1.0,
        gt=0,
        description="odometry rotation drift budget, deg per 100 m (S-PTAM 0.56 and ORB-SLAM2 0.25 on "
        "KITTI 00; KISS-ICP about 0.2 over KITTI)",
    )
    drift_scale_pct: float = Field(
        0.6,
        gt=0,
        description="odometry path-length error budget, % of each edge's length: most translational "
        "drift is heading error integrated over the path, which the rotation sigmas carry; the real "
        "KITTI 00 estimates in ../shared err in path length by 0.2-0.5 % over 500-frame stretches",
    )
    pcm_verification: bool = Field(
        True,
        description="before GNC, keep only loops that agree with the odometry and with each other to "
        "within the drift budget over the distance between them (pairwise consistency, "
        "backend.consistency); loops set aside come back when they agree again",
    )
    consistency_gate: float = Field(
        3.0,
        gt=0,
        description="the consistency check allows this many times the drift budget: the budget is a "
        "typical rate, and drift over one stretch can run several times the average",
    )
    consistency_floor_m: float = Field(
        0.5, gt=0, description="translation disagreement allowed at zero distance (registration error)"
    )
    consistency_floor_deg: float = Field(
        1.0, gt=0, description="rotation disagreement allowed at zero distance (registration error)"
    )
    odometry_sigmas: list[float] = Field(
        [0.0044, 0.0018, 0.0008, 0.046, 0.032, 0.036],
        min_length=6,
        max_length=6,
        description="odometry edge sigmas (roll, pitch, yaw in rad, x, y, z in m: GTSAM's Pose3 "
        "order) per edge of one submap stride: twice the spread of KISS-ICP's errors over a stride "
        "(benchmarks/bench_loop_bound.py prints them for any run with ground truth). A spinning "
        "LiDAR pins yaw best and roll worst (its vertical field of view is narrow), and travel (x) "
        "worst of the translations; an isotropic model spreads a loop's correction into the wrong "
        "axes. Much looser sigmas let loops that are right to within 2 m / 5 deg but off by "
        "decimetres pass GNC",
    )
    odometry_scale_with_distance: bool = Field(
        False,
        description="odometry_sigmas hold for odometry_reference_m of travel and grow with "
        "sqrt(distance / odometry_reference_m) (random-walk drift), never below "
        "odometry_min_distance_m",
    )
    odometry_reference_m: float = Field(5.0, gt=0)
    odometry_min_distance_m: float = Field(0.5, gt=0)
    robust_kernel: Literal["none", "cauchy", "huber", "dcs", "geman_mcclure"] = Field(
        "dcs", description="kernel on loop factors"
    )
    kernel_parameter: float = Field(
        1.0, gt=0, description="its parameter, in whitened units (for DCS: Phi of Agarwal et al. 2013)"
    )
    gnc_verification: bool = Field(
        True,
        description="re-solve with GNC after each update that brought new loops; drop loops of weight 0 "
        "(false: loops stay under robust_kernel alone, which, scaled to a loop's centimetre noise, mutes "
        "every loop that has to close more drift than that: the run then removes no long drift)",
    )
    gnc_loss: Literal["gm", "tls"] = "tls"
    gnc_start: Literal["least_squares", "estimate"] = Field(
        "least_squares",
        description="where GNC starts: the plain least-squares solution with the loops that passed so "
        "far, or the current (kernel-weighted, incremental) estimate. A kernel scaled to a loop's "
        "centimetre noise mutes a loop that closes metres of drift, so from the estimate GNC judges "
        "true loops at a map that never moved towards them and drops them (evaluate drift: no true "
        "loop of the demo town survives 2 % drift that way)",
    )
    gnc_inlier_probability: float = Field(0.99, gt=0, lt=1, description="chi2 quantile of an inlier's cost")
    gnc_max_iterations: int = Field(100, ge=1)
    gnc_gate_min_loops: int = Field(
        50,
        ge=0,
        description="a batch of more unverified loops than this is first gated: loops whose cost at "
        "the current estimate exceeds gnc_gate_factor times the inlier threshold are set aside "
        "before GNC and come back only if the verified solution satisfies them",
    )
    gnc_gate_factor: float = Field(100.0, gt=1, description="see gnc_gate_min_loops")
    gnc_inner_iterations: int = Field(100, ge=1, description="Levenberg-Marquardt iterations per GNC step")
    gnc_weight_threshold: float = Field(
        0.5, gt=0, lt=1, description="a loop whose GNC weight ends below this is removed (TLS: 0 or 1)"
    )
    relinearize_threshold: float = Field(
        0.1, gt=0, description="iSAM2 relinearizes variables whose update exceeds this"
    )
    relinearize_skip: int = Field(10, ge=1, description="iSAM2 relinearizes every this many updates")
    extra_iterations: int = Field(0, ge=0, description="further iSAM2 iterations after each update")

    def drift_sigmas(self, distance_m: float) -> np.ndarray:
        """Sigmas (rotation rad x3, translation m x3) of an odometry edge of this length under the
        drift budget (never shorter than odometry_min_distance_m)."""
        d = max(distance_m, self.odometry_min_distance_m)
        rot = np.radians(self.drift_rotation_deg_100m) / 100.0 * d
        trans = self.drift_scale_pct / 100.0 * d
        return np.array([rot] * 3 + [trans] * 3)

    def drift_budget(self):
        """The drift budget as the consistency check takes it."""
        from regrace_slam.backend.consistency import DriftBudget

        return DriftBudget(
            translation_rate=self.consistency_gate * self.drift_translation_pct / 100.0,
            rotation_rate=self.consistency_gate * np.radians(self.drift_rotation_deg_100m) / 100.0,
            floor_m=self.consistency_floor_m,
            floor_rad=np.radians(self.consistency_floor_deg),
        )


class SimulationConfig(Section):
    """Simulated KITTI-format sequences: a procedural city and an HDL-64E (DESIGN.md section 8)."""

    seed: int = Field(0, ge=0)
    route: str = Field("town", description="preset route: tiny, town, revisits, kitti-like")
    sequence: str = Field("00", pattern=r"^[A-Za-z0-9_.-]+$",
                          description="a folder name (letters, digits, '_', '-', '.'), not a path")
    azimuth_steps: int = Field(2083, ge=64, description="columns per revolution")
    rate_hz: float = Field(10.0, gt=0)
    max_range_m: float = Field(120.0, gt=0)
    min_range_m: float = Field(2.5, ge=0)
    range_noise_m: float = Field(0.02, ge=0)
    beam_range_bias_m: float = Field(0.01, ge=0, description="sigma of each beam's constant range offset")
    vertical_bias_deg: float = Field(0.205, description="mean error of the calibrated beam elevations")
    vertical_bias_spread_deg: float = Field(0.03, ge=0)
    azimuth_bias_spread_deg: float = Field(
        0.0, ge=0, description="beam-to-beam spread of the error in the beams' calibrated azimuth offsets "
        "(each beam fires that much to the side of where its points are written)")
    dropout: float = Field(0.015, ge=0, lt=1, description="random loss of returns")
    detection_threshold: float = Field(
        0.012, gt=0,
        description="the return power detected half the time, as reflectivity * sqrt(cos incidence) / "
        "(range / 50 m)^2: 0.012 detects a 10 % surface facing the sensor out to 144 m; the HDL-64E's "
        "datasheet range, 50 m for pavement (about 10 %), is 0.1",
    )
    foliage_depth_m: float = Field(
        0.5, ge=0,
        description="mean depth inside foliage at which a return comes back, drawn anew each sweep "
        "(0: leaves are solid surfaces). A beam's mean free path in a leafy crown is about 2 m (leaf "
        "area density 1 m2/m3, G = 0.5); the simulator's leaf clumps are the crown's dense parts",
    )
    glazing: float = Field(
        0.3, ge=0, le=0.5,
        description="share of facade area that is window glass (residential streets: 0.2-0.4): half of "
        "its hits return nothing, the rest come back from the room behind (0: no glass)",
    )
    beam_divergence_mrad: float = Field(
        0.0, ge=0, le=10,
        description="full width of each beam's footprint (mrad; the HDL-64E's is about 2): where it "
        "straddles a depth edge, echoes within a pulse length blend into a range between the surfaces, "
        "farther apart the stronger one returns (0: rays, the scans as before)",
    )
    car_shadow: bool = Field(
        False,
        description="the car's own roof, camera rig and rack hide the ground near it from the lowest "
        "beams, by the profile measured on KITTI's scans (benchmarks/bench_car_shadow.py; false: every "
        "beam sees past the car, the scans as before)",
    )
    verge_planting: float = Field(
        0.0, ge=0, le=1,
        description="share of every street's frontage lined with hedges (70 %) and garden fences (30 %) at "
        "the back of the sidewalk, where the plot is free ground (0: none, the city as drawn before)",
    )
    road_crossfall_pct: float = Field(
        0.0, ge=0, le=8,
        description="slope (%) at which every street falls from the crown on its centreline to the "
        "gutters, and the sidewalks rise again towards the plots (urban streets: 2-2.5 %; 0: flat "
        "across, the city as drawn before)",
    )
    sweep_compensation: float | None = Field(
        None, ge=0, le=1.5,
        description="scans as a recording compensated from its own motion estimate, as KITTI's are: the "
        "share of each sweep's motion it removed (1: all of it; None: raw sweeps, which a run deskews)",
    )
    sweep_compensation_spread: float = Field(
        0.0, ge=0, description="how far that share wanders from scan to scan (a standard deviation)"
    )
    traffic: bool = Field(True, description="oncoming moving vehicles")
    plot: bool = Field(True, description="write a top-down PNG of the world and route")

    @field_validator("sequence")
    @classmethod
    def _folder_name(cls, name: str) -> str:
        if set(name) == {"."}:
            raise ValueError(f"{name!r} is not a folder name")
        return name


class Config(Section):
    input: InputConfig = InputConfig()
    odometry: OdometryConfig = OdometryConfig()
    submaps: SubmapConfig = SubmapConfig()
    objects: ObjectConfig = ObjectConfig()
    model: ModelConfig = ModelConfig()
    training: TrainingConfig = TrainingConfig()
    loops: LoopConfig = LoopConfig()
    registration: RegistrationConfig = RegistrationConfig()
    backend: BackendConfig = BackendConfig()
    simulation: SimulationConfig = SimulationConfig()


class ConfigError(InputError):
    pass


def _format_validation(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        msg = "unknown key" if e["type"] == "extra_forbidden" else e["msg"]
        parts.append(f"{key}: {msg}")
    return "; ".join(parts)


def config_from_dict(data: dict | None, source: str | Path | None = None) -> Config:
    try:
        return Config.model_validate(data or {})
    except ValidationError as err:
        raise ConfigError(source, _format_validation(err)) from None


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for key, value in over.items():
        out[key] = (
            _merge(base[key], value) if isinstance(value, dict) and isinstance(base.get(key), dict) else value
        )
    return out


def with_overrides(cfg: Config, overrides: dict[str, object], source: str = "command line") -> Config:
    """``cfg`` with dotted keys set (``{"simulation.seed": 3}``; a None value leaves a key as it is),
    validated as a whole: a command-line value breaks the same rules as one in a file, and says so
    with its dotted key."""
    tree: dict = {}
    for key, value in overrides.items():
        if value is None:
            continue
        *parents, leaf = key.split(".")
        node = tree
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    if not tree:
        return cfg
    return config_from_dict(_merge(cfg.model_dump(mode="json"), tree), source)


def load_config(path: str | Path | None, base: Config | None = None) -> Config:
    """The configuration in ``path`` (YAML) over ``base`` (the defaults when None); ``base`` alone
    when ``path`` is None."""
    if path is None:
        return base if base is not None else Config()
    path = Path(path)
    if not path.is_file():
        raise ConfigError(path, "configuration file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except UnicodeDecodeError:
        raise ConfigError(path, "not a text file (a configuration is YAML)") from None
    except yaml.YAMLError as err:
        raise ConfigError(path, f"not valid YAML ({err})") from None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(path, "top level must be a mapping of sections")
    if base is not None:
        data = _merge(base.model_dump(mode="json"), data or {})
    return config_from_dict(data, path)


def decide_deskew(setting: bool | None, motion_compensated: bool | None) -> bool:
    """A deskew setting decided for a sequence: as set, or, when unset, on unless the sequence's
    scans are known to be motion-compensated (deskewing those again would smear them)."""
    return (not motion_compensated) if setting is None else setting


def resolve_deskew(cfg: Config, motion_compensated: bool | None) -> Config:
    """``cfg`` with ``odometry.deskew`` and ``submaps.deskew`` decided for a sequence."""
    sections = {name: getattr(cfg, name) for name in ("odometry", "submaps")}
    decided = {
        name: section.model_copy(update={"deskew": decide_deskew(section.deskew, motion_compensated)})
        for name, section in sections.items()
    }
    return cfg.model_copy(update=decided)


def uses_labels(sequence, cfg: InputConfig) -> bool:
    """Whether a sequence's objects come from its labels: it has them and ``input.labels`` is not
    "none". The one rule for SLAM, evaluation and training."""
    return bool(getattr(sequence, "has_labels", False)) and cfg.labels != "none"


def dump_config(cfg: Config, comments: bool = True) -> str:
    """``cfg`` as YAML that loads back to the same configuration; with ``comments`` every section
    is headed by its docstring and every setting by its description, so a dumped file documents
    itself."""
    if not comments:
        return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
    lines: list[str] = []
    for name in type(cfg).model_fields:
        section = getattr(cfg, name)
        doc = " ".join((type(section).__doc__ or "").split())
        lines += [f"# {chunk}" for chunk in _wrap(doc)] + [f"{name}:"]
        fields = type(section).model_fields
        for line in yaml.safe_dump(section.model_dump(mode="json"), sort_keys=False).splitlines():
            key = line.split(":", 1)[0]
            if not line.startswith((" ", "-")) and key in fields:
                lines += [f"  # {chunk}" for chunk in _wrap(fields[key].description or "", 96)]
            lines.append(f"  {line}")
    return "\n".join(lines) + "\n"


def _wrap(text: str, width: int = 98) -> list[str]:
    import textwrap

    return textwrap.wrap(text, width) if text else []


def config_reference(cfg: Config, other: Config | None = None, other_name: str = "cpu preset") -> str:
    """Markdown reference of the configuration: per section its docstring and a table of every
    setting with its value in ``cfg``, its value in ``other`` where that differs, and its description.
    docs/configuration.md is this text (``regrace-slam config --reference``; a test keeps it so)."""

    def value(v) -> str:
        return "`" + json.dumps(v) + "`"

    lines = [
        "# Configuration reference",
        "",
        "Every setting of the configuration tree, with the reference preset's value, the cpu preset's "
        "where it differs (`run` uses the cpu preset unless `--preset reference`), and what it means. "
        "Generated by `regrace-slam config --reference`; `regrace-slam config` writes the same as "
        "YAML with comments, and a file given with `--config` holds only the keys it changes.",
    ]
    for name in type(cfg).model_fields:
        section = getattr(cfg, name)
        theirs = getattr(other, name).model_dump(mode="json") if other is not None else {}
        doc = " ".join((type(section).__doc__ or "").split())
        lines += ["", f"## `{name}`", ""] + ([doc, ""] if doc else [])
        lines += [f"| key | default | {other_name} | meaning |", "|---|---|---|---|"]
        fields = type(section).model_fields
        for key, v in section.model_dump(mode="json").items():
            alt = value(theirs[key]) if key in theirs and theirs[key] != v else ""
            meaning = " ".join((fields[key].description or "").split()).replace("|", "\\|")
            lines.append(f"| `{key}` | {value(v)} | {alt} | {meaning} |")
    return "\n".join(lines) + "\n"
