"""Typed, frozen, validated parameters of slot-companion.

The schema holds no defaults: every value comes from ``default.yaml`` (packaged beside this file,
linked as ``config/default.yaml``), overlaid by the user's files and ``--set`` overrides.
Units are in the field names (``_m``, ``_s``, ``_rad``, ``_hz``, ...); frames are world ENU and
body FLU unless a name says otherwise. Vectors are tuples.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from ..geometry.frames import GIMBAL_AXES


class _Section(BaseModel):
    model_config = ConfigDict(strict=True, extra="forbid", frozen=True)


def _finite(x: float) -> float:
    if not math.isfinite(x):
        raise ValueError("must be finite")
    return x


Finite = Annotated[float, AfterValidator(_finite)]
Pos = Annotated[float, Field(gt=0.0), AfterValidator(_finite)]
NonNeg = Annotated[float, Field(ge=0.0), AfterValidator(_finite)]
PosInt = Annotated[int, Field(gt=0)]
Vec3 = tuple[Finite, Finite, Finite]
PosVec3 = tuple[Pos, Pos, Pos]
NonNegVec3 = tuple[NonNeg, NonNeg, NonNeg]
Prob = Annotated[float, Field(gt=0.0, lt=1.0)]


def _rule(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


# --------------------------------------------------------------------------- vehicle & sensors
class VehicleConfig(_Section):
    """Rigid-body parameters of the multirotor, eq. (1)."""

    mass_kg: Pos
    inertia_diag_kg_m2: PosVec3
    gravity_m_s2: Pos
    hover_thrust: Prob
    max_moment_n_m: PosVec3

    @property
    def weight_n(self) -> float:
        return self.mass_kg * self.gravity_m_s2

    @property
    def max_thrust_n(self) -> float:
        """Collective thrust at normalized thrust 1 (linear thrust model through hover_thrust)."""
        return self.weight_n / self.hover_thrust

    def thrust_to_normalized(self, thrust_n: float) -> float:
        """Collective thrust in N to SET_ATTITUDE_TARGET's 0..1 (not clipped)."""
        return thrust_n / self.max_thrust_n


class GimbalJoint(_Section):
    """One gimbal joint: ``tilt`` turns about +y (positive looks down), ``pan`` about +z."""

    axis: Literal["tilt", "pan"]
    min_rad: Finite
    max_rad: Finite
    rate_max_rad_s: Pos
    accel_max_rad_s2: Pos

    @model_validator(mode="after")
    def _check(self) -> GimbalJoint:
        _rule(self.min_rad < self.max_rad, "min_rad must be < max_rad")
        return self


class GimbalConfig(_Section):
    """Gimbal joints from the body outward; n_g = len(joints), eq. (2)."""

    joints: tuple[GimbalJoint, ...] = Field(min_length=1, max_length=2)

    @property
    def n_g(self) -> int:
        return len(self.joints)

    @property
    def axes(self) -> tuple[str, ...]:
        return tuple(j.axis for j in self.joints)

    @model_validator(mode="after")
    def _check(self) -> GimbalConfig:
        _rule(len(set(self.axes)) == len(self.axes), f"joints must have distinct axes from {GIMBAL_AXES}")
        return self


class CameraConfig(_Section):
    """Pinhole RGB-D camera. fov_rad is the half-angle of the visibility cone used in (14)."""

    width_px: PosInt
    height_px: PosInt
    fx_px: Pos
    fy_px: Pos
    cx_px: Finite
    cy_px: Finite
    fov_rad: Annotated[float, Field(gt=0.0, lt=math.pi)]
    depth_min_m: Pos
    depth_max_m: Pos
    rate_hz: Pos

    @model_validator(mode="after")
    def _check(self) -> CameraConfig:
        _rule(self.depth_min_m < self.depth_max_m, "depth_min_m must be < depth_max_m")
        _rule(0 <= self.cx_px < self.width_px, "cx_px must lie inside the image")
        _rule(0 <= self.cy_px < self.height_px, "cy_px must lie inside the image")
        return self


class SensorModelConfig(_Section):
    """Range-bearing noise model V, eq. (6): range variance rho^-2 e_rho, bearing rho^-1 e_beta."""

    e_rho: Pos
    e_beta: Pos


# --------------------------------------------------------------------------- estimation
class ObjectEstimatorConfig(_Section):
    """Information filter (7) on the object position and the constant-velocity Kalman predictor."""

    process_noise_m2_s: Pos
    initial_var_m2: Pos
    noise_correlation_s: NonNeg
    predictor_accel_noise_m2_s3: Pos
    predictor_initial_vel_var_m2_s2: Pos
    gate_chi2: Pos
    lost_timeout_s: Pos


# --------------------------------------------------------------------------- planning
class OtMpcConfig(_Section):
    """OT-MPC (11): point-mass + information matrix, chasing path for the object."""

    horizon_steps: PosInt
    dt_s: Pos
    objective: Literal["trace_info", "a_optimal", "d_optimal"]
    w_p: NonNeg
    w_features: NonNeg
    w_v: NonNegVec3
    w_u: NonNegVec3
    v_max_m_s: PosVec3
    u_max_m_s2: PosVec3
    d_min_m: Pos
    d_max_m: Pos
    z_min_m: Finite
    z_max_m: Finite
    slack_weight: Pos
    integrator_substeps: PosInt
    mode: Literal["rti", "converge"]
    step_damping: NonNeg  # (m/s^2)^-2 per stage: proximal weight on an RTI step's change of the accelerations
    max_iter: PosInt
    codegen: bool

    @model_validator(mode="after")
    def _check(self) -> OtMpcConfig:
        _rule(self.d_min_m < self.d_max_m, "d_min_m must be < d_max_m")
        _rule(self.z_min_m < self.z_max_m, "z_min_m must be < z_max_m")
        return self


class ViewPlannerConfig(_Section):
    """View sequence (12)-(15): COFEE information and the time-based RRT."""

    w_t: NonNeg
    vis_a: Pos
    trace_min: NonNeg
    delta_max_rad: Annotated[float, Field(gt=0.0, le=math.pi)]
    time_budget_s: Pos
    max_samples: PosInt
    samples_per_step: PosInt
    max_features: PosInt
    seed: int


class SlMpcConfig(_Section):
    """Whole-body NMPC (16)-(20) of quadrotor + gimbal."""

    horizon_steps: PosInt
    dt_s: Pos
    w_sl: NonNeg
    w_pt: NonNegVec3
    w_vel: NonNegVec3
    w_ur_thrust: NonNeg
    w_ur_moment: NonNegVec3
    w_ur_gimbal: NonNeg
    max_tilt_rad: Annotated[float, Field(gt=0.0, lt=math.pi / 2)]
    body_rate_max_rad_s: PosVec3
    thrust_min_n: NonNeg
    z_floor_m: NonNeg
    floor_rate_1_s: Pos
    max_elastic_violation: Pos
    attitude_lookahead_s: PosVec3
    gimbal_lookahead_s: Pos
    qp_solver: Literal["daqp", "qpoases", "qrqp"]
    mode: Literal["rti", "converge"]
    max_iter: PosInt
    codegen: bool


class PampcConfig(_Section):
    """PAMPC baseline (Falanga et al. 2018): object centred in the image, low image-plane velocity."""

    horizon_steps: PosInt
    dt_s: Pos
    q_pos_xy: NonNeg
    q_pos_z: NonNeg
    q_attitude: NonNeg
    q_velocity: NonNeg
    r_thrust: NonNeg
    r_moment: NonNeg
    r_gimbal: NonNeg
    w_projection: NonNeg
    w_projection_velocity: NonNeg


# --------------------------------------------------------------------------- perception
class PerceptionConfig(_Section):
    """Object detection, image features, feature map and visual odometry."""

    detector: Literal["aruco", "colour"]
    aruco_dictionary: str
    aruco_id: Annotated[int, Field(ge=0)]
    colour_hsv_low: tuple[int, int, int]
    colour_hsv_high: tuple[int, int, int]
    object_centre_below_top_m: NonNeg
    object_radius_m: Pos
    max_corners: PosInt
    corner_quality: Prob
    corner_min_distance_px: Pos
    corner_min_eigenvalue: NonNeg
    map_voxel_m: Pos
    map_max_features: PosInt
    map_max_age_s: Pos
    vo_min_inliers: PosInt
    vo_ransac_reproj_px: Pos
    vo_keyframe_min_tracked: PosInt
    vo_attitude_prior_std_rad: tuple[Pos, Pos]
    vo_lost_pos_psd_m2_s: Pos
    frame_timeout_s: Pos


class VioConfig(_Section):
    """Visual-inertial odometry (ESKF on the IMU, keyframe-relative RGB-D poses); front end from ``perception``.

    IMU terms are continuous-time densities, body FLU; gravity is ``vehicle.gravity_m_s2``.
    """

    gyro_noise_density_rad_s_rthz: Pos
    gyro_bias_walk_rad_s2_rthz: Pos
    accel_noise_density_m_s2_rthz: Pos
    accel_bias_walk_m_s3_rthz: Pos
    init_still_s: Pos
    init_still_gyro_std_rad_s: Pos
    init_still_accel_std_m_s2: Pos
    init_pos_std_m: Pos
    init_vel_std_m_s: Pos
    init_yaw_std_rad: Pos
    init_accel_bias_std_m_s2: Pos
    init_gyro_bias_std_rad_s: Pos
    keyframe_max_travel_m: Pos
    vision_cov_scale: Pos
    vision_pos_std_floor_m: NonNeg
    vision_pos_std_per_m: NonNeg
    vision_rot_std_floor_rad: NonNeg
    vision_rot_std_per_m: NonNeg
    gate_chi2: Pos
    frame_max_lag_s: NonNeg
    frame_timeout_s: Pos
    max_imu_dt_s: Pos
    gap_accel_std_m_s2: NonNeg
    gap_gyro_std_rad_s: NonNeg


# --------------------------------------------------------------------------- runtime & links
class OverloadConfig(_Section):
    """When the control loop counts as overloaded, and what it then sheds (``runtime.overload``)."""

    window_s: Pos
    enter_late_fraction: Annotated[float, Field(gt=0.0, le=1.0)]
    leave_late_fraction: Annotated[float, Field(ge=0.0, lt=1.0)]
    leave_windows: PosInt
    max_leave_windows: PosInt
    view_rate_divisor: PosInt
    ot_mpc_divisor: PosInt
    frame_stride: PosInt

    @model_validator(mode="after")
    def _check(self) -> OverloadConfig:
        _rule(self.leave_late_fraction < self.enter_late_fraction,
              "leave_late_fraction must be < enter_late_fraction")  # fmt: skip
        _rule(self.leave_windows <= self.max_leave_windows, "leave_windows must be <= max_leave_windows")
        return self


class RuntimeConfig(_Section):
    """Loop rates, low-level planner and state source. Naive chasing is ``ot_mpc.w_p: 0``."""

    control_rate_hz: Pos
    view_planner_rate_hz: Pos
    low_level: Literal["sl_mpc", "pampc"]
    state_source: Literal["autopilot", "vision"]
    vision_estimator: Literal["auto", "vo", "vio"]  # auto is resolved to vo or vio before validation (_estimator)
    setpoint_type: Literal["attitude", "body_rate"]
    flight_altitude_m: Pos
    log_dir: str
    start_mode: Literal["pilot", "auto"]
    state_dir: str
    solve_time_s: NonNeg
    perception_latency_s: NonNeg
    control_priority: Annotated[int, Field(ge=0, le=49)]  # SCHED_FIFO priority of the event loop's thread, 0 = off
    control_cpus: tuple[Annotated[int, Field(ge=0, le=1023)], ...]  # CPUs of the control threads, [] = not pinned
    overload: OverloadConfig

    @model_validator(mode="before")
    @classmethod
    def _estimator(cls, data):
        """``vision_estimator: auto`` is ``vio`` while the vehicle flies on vision (``state_source: vision``) and
        ``vo`` otherwise (only the feature map is used then); the validated config holds ``vo`` or ``vio``."""
        if isinstance(data, dict) and data.get("vision_estimator") == "auto":
            data = {**data, "vision_estimator": "vio" if data.get("state_source") == "vision" else "vo"}
        return data

    @model_validator(mode="after")
    def _check(self) -> RuntimeConfig:
        _rule(
            self.view_planner_rate_hz <= self.control_rate_hz,
            "view_planner_rate_hz must be <= control_rate_hz",
        )
        _rule(len(set(self.control_cpus)) == len(self.control_cpus), "control_cpus must not repeat a CPU")
        return self


class MavlinkConfig(_Section):
    """MAVLink link of the companion (the autopilot's offboard port)."""

    url: str = Field(min_length=1)
    system_id: Annotated[int, Field(ge=1, le=255)]
    component_id: Annotated[int, Field(ge=1, le=255)]
    target_system: Annotated[int, Field(ge=0, le=255)]
    target_component: Annotated[int, Field(ge=0, le=255)]
    heartbeat_hz: Pos
    setpoint_rate_hz: Pos
    imu_rate_hz: Pos  # HIGHRES_IMU rate asked of the autopilot with runtime.vision_estimator: vio
    gimbal_device_id: Annotated[int, Field(ge=0, le=255)]
    connect_timeout_s: Pos
    signing_key_file: str  # path of the 64-hex-digit key, mode 0600; "" = unsigned. Never the key itself
    signing_timestamp_file: str  # path of the persisted signing timestamp; "" = signing_key_file + ".timestamp"
    tlog: bool  # write a MAVLink telemetry log (.tlog) beside the flight log

    @model_validator(mode="before")
    @classmethod
    def _no_inline_key(cls, data):
        if isinstance(data, dict) and "signing_key_hex" in data:
            raise ValueError("signing_key_hex is no longer read: put the key (64 hex digits) in a file "
                             "readable by its owner only (chmod 600) and name it in mavlink.signing_key_file")
        path = data.get("signing_key_file") if isinstance(data, dict) else None
        path = path.strip() if isinstance(path, str) else ""
        if len(path) >= 32 and all(c in "0123456789abcdefABCDEF" for c in path):
            raise ValueError("signing_key_file looks like a key, not a path: keep the key in a file (chmod 600) "
                             "and name the file here, so the key never reaches a log")
        return data


class FailsafeConfig(_Section):
    """Supervisor limits: what counts as lost, and what to do then."""

    heartbeat_timeout_s: Pos
    state_timeout_s: Pos
    object_lost_action: Literal["hold", "land"]
    max_consecutive_solver_failures: PosInt
    max_tilt_rad: Annotated[float, Field(gt=0.0, lt=math.pi / 2)]
    min_altitude_m: NonNeg
    geofence_radius_m: Pos
    max_offboard_loss_timeout_s: Pos
    offboard_loss_actions: tuple[Annotated[int, Field(ge=0, le=7)], ...] = Field(min_length=1)


class HoverThrustConfig(_Section):
    """Online hover-thrust estimator (as PX4's mc_hover_thrust_estimator), seeded by MPC_THR_HOVER."""

    band: Annotated[float, Field(gt=0.0, lt=1.0)]
    initial_std: Pos
    process_std_per_s: Pos
    accel_noise_std_m_s2: Pos
    max_accel_m_s2: Pos
    min_height_m: NonNeg


class Config(_Section):
    """All parameters of slot-companion."""

    vehicle: VehicleConfig
    gimbal: GimbalConfig
    camera: CameraConfig
    sensor_model: SensorModelConfig
    object_estimator: ObjectEstimatorConfig
    ot_mpc: OtMpcConfig
    view_planner: ViewPlannerConfig
    sl_mpc: SlMpcConfig
    pampc: PampcConfig
    perception: PerceptionConfig
    vio: VioConfig
    runtime: RuntimeConfig
    mavlink: MavlinkConfig
    failsafe: FailsafeConfig
    hover_thrust: HoverThrustConfig

    @model_validator(mode="after")
    def _check(self) -> Config:
        _rule(
            self.sl_mpc.thrust_min_n < self.vehicle.weight_n,
            "sl_mpc.thrust_min_n must be below the vehicle's weight",
        )
        _rule(
            self.ot_mpc.z_min_m <= self.runtime.flight_altitude_m <= self.ot_mpc.z_max_m,
            "runtime.flight_altitude_m must lie in [ot_mpc.z_min_m, ot_mpc.z_max_m]",
        )
        _rule(
            self.failsafe.min_altitude_m <= self.sl_mpc.z_floor_m < self.ot_mpc.z_min_m,
            "sl_mpc.z_floor_m must lie in [failsafe.min_altitude_m, ot_mpc.z_min_m)",
        )
        return self
