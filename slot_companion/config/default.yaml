# slot-companion parameters. Every key is required; user files and --set overrides overlay this.
# Units are in the key names and in the comments. Frames: world ENU (z up), body FLU.
# [paper] = value given by Hua et al. (RA-L 2025) or the references it builds on;
# [ours]  = not given there, chosen to be physically sensible for a ~1.3 kg 330 mm-class
#           quadrotor with a 1-DOF tilt RGB-D camera (RealSense L515 class).

vehicle:                          # rigid body, eq. (1)
  mass_kg: 1.3                    # kg [ours]
  inertia_diag_kg_m2: [0.0125, 0.0125, 0.022]   # kg m^2, body FLU principal axes [ours]
  gravity_m_s2: 9.81              # m/s^2
  hover_thrust: 0.45              # normalized thrust (0..1) that hovers the vehicle, like PX4 MPC_THR_HOVER [ours]
  max_moment_n_m: [0.5, 0.5, 0.1] # N m, |M_roll|, |M_pitch|, |M_yaw| bounds [ours]

gimbal:                           # joints from the body outward, eq. (2); n_g = number of joints
  joints:
    - axis: tilt                  # about body +y; positive turns the optical axis down
      min_rad: -0.35              # rad (20 deg up) [ours]
      max_rad: 1.57               # rad (straight down) [ours]
      rate_max_rad_s: 2.0         # rad/s [ours]
      accel_max_rad_s2: 10.0      # rad/s^2 [ours]

camera:                           # pinhole RGB-D, L515-like [ours]
  width_px: 640                   # px
  height_px: 480                  # px
  fx_px: 457.0                    # px (70 deg horizontal field of view)
  fy_px: 457.0                    # px
  cx_px: 319.5                    # px
  cy_px: 239.5                    # px
  fov_rad: 0.52                   # rad, half-angle of the visibility cone "fov" in (14)
  depth_min_m: 0.25               # m
  depth_max_m: 9.0                # m
  rate_hz: 30.0                   # Hz

sensor_model:                     # V = R_beta diag(rho^-2 e_rho, rho^-1 e_beta, rho^-1 e_beta) R_beta^T, eq. (6)
  # Paper-scale values (REFERENCES' Table I check). NOT the SITL camera's noise: the vision NEES test
  # measures 1.7e-7 / 5.4e-7 (ArUco) and 6.2e-7 / 5.8e-7 (colour) there, see config/sensor_sitl*.yaml.
  e_rho: 0.04                     # range variance = r^2 e_rho (std 0.2 r)  [ours, paper-scale]
  e_beta: 4.0e-4                  # lateral variance = r e_beta (m^2 at r m) [ours, paper-scale]

object_estimator:                 # information filter (7) + constant-velocity Kalman predictor (sec. III-C)
  process_noise_m2_s: 0.01        # m^2/s, isotropic Q of the random-walk model (A = 0) [ours]
  initial_var_m2: 1.0             # m^2, prior position variance per axis [ours]
  noise_correlation_s: 0.5        # s, correlation time tau of the object-measurement error; a measurement dt after the previous one carries M min(1, dt / (2 tau)), i.e. (7)/(24b) with V as a density; 0 = white frames [ours]
  predictor_accel_noise_m2_s3: 0.05  # m^2/s^3, white-acceleration PSD of the predictor (ground robot, ~0.2 m/s, gentle turns) [ours]
  predictor_initial_vel_var_m2_s2: 0.25  # (m/s)^2 [ours]
  gate_chi2: 16.27                # chi-square gate on the innovation, 3 dof 99.9 % [ours]
  lost_timeout_s: 2.0             # s without a measurement before the object counts as lost [ours]

ot_mpc:                           # OCP (11)
  horizon_steps: 10               # N [paper]
  dt_s: 0.1                       # s [paper]
  objective: a_optimal            # a_optimal = log tr(S^-1) [ours: reproduces Table I's gain]; trace_info = -log tr(S) [paper; barely beats naive at equal distance, see README]; d_optimal = -log det S
  w_p: 20.0                       # information weight; 0 gives naive chasing [paper: w_p = 0 baseline; value ours]
  w_v: [0.5, 0.5, 0.5]            # (m/s)^-2, W_v diagonal [ours]
  w_u: [0.1, 0.1, 0.1]            # (m/s^2)^-2, W_u diagonal [ours]
  v_max_m_s: [2.0, 2.0, 1.0]      # m/s, |v| bound per world axis [ours]
  u_max_m_s2: [3.0, 3.0, 2.0]     # m/s^2, |a| bound per world axis [ours]
  d_min_m: 1.5                    # m, minimum vehicle-object distance [ours; Table I distances 1.54-1.74 m]
  d_max_m: 1.8                    # m, maximum vehicle-object distance [ours; same band for OT-MPC and naive]
  z_min_m: 0.8                    # m, lowest flight altitude [ours]
  z_max_m: 2.0                    # m, highest flight altitude [ours]
  slack_weight: 1000.0            # exact L1 penalty on soft-band violations: per m^2 of d^2 (distance), per m (altitude) [ours]
  integrator_substeps: 2          # RK4 substeps per dt, at least; raised at build so that 2 q |S| h <= 1 ((7) gets stiff with white 30 Hz frames) [ours]
  mode: rti                       # rti = one SQP iteration per cycle [paper]; converge = iterate to convergence
  max_iter: 100                   # SQP iterations in converge mode [ours]
  codegen: false                  # compile the OCP linearisation to C once (20-40 s, cached on disk by a hash; falls back if no compiler) [ours]

view_planner:                     # COFEE information (12)-(14) and time-based RRT (15)
  w_t: 100.0                      # weight of the object term w_T: the object at ~2 m outweighs ~120 features at 2.5 m [ours; the paper: "rather large"; with 10 a textured floor pulled the object out of view in closed loop]
  vis_a: 10.0                     # steepness a of vis() in (14) [ours]
  trace_min: 2.5e+5               # m^-2, required tr(I_k): the object in view at ~2 m (w_T tr M_T ~ 2.4e5 at 2.1 m) plus some features (tr M ~ 2e3 each at 2.5 m) [ours]
  delta_max_rad: 0.15             # rad, max angle between consecutive views (sl_mpc.dt_s apart): 1.5 rad/s, below the yaw and gimbal rate limits [ours]
  time_budget_s: 0.004            # s per planning call (runs at runtime.view_planner_rate_hz) [ours]
  max_samples: 400                # views evaluated per call at most (the RRT's sample cap) [ours]
  samples_per_step: 8             # candidate views drawn per extension [ours]
  max_features: 300               # features used per call (nearest first) [ours]
  seed: 0                         # seed of the planner's numpy Generator

sl_mpc:                           # whole-body NMPC (16)-(20)
  horizon_steps: 10               # N [paper]
  dt_s: 0.1                       # s [paper]
  w_sl: 20.0                      # view weight w_sl in (18) [ours]
  w_pt: [50.0, 50.0, 80.0]        # m^-2, W_pt diagonal (19) [ours]
  w_vel: [1.0, 1.0, 1.0]          # (m/s)^-2, velocity damping [ours]
  w_ur_thrust: 0.01               # N^-2, W_ur thrust entry [ours]
  w_ur_moment: [1.0, 1.0, 1.0]    # (N m)^-2, W_ur moment entries [ours]
  w_ur_gimbal: 0.01               # (rad/s^2)^-2, W_ur gimbal entries [ours]
  max_tilt_rad: 0.6               # rad, |roll| and |pitch| bound [ours]
  body_rate_max_rad_s: [3.0, 3.0, 2.0]   # rad/s [PAMPC's limits]
  thrust_min_n: 2.0               # N [PAMPC's limits]
  attitude_lookahead_s: [0.15, 0.15, 0.36]  # s, roll/pitch/yaw setpoints = the plan this far ahead, ~ 1 / attitude P gain (PX4 MC_*_P 6.5, 6.5, 2.8) [ours]
  gimbal_lookahead_s: 0.07        # s, gimbal angle target = the plan this far ahead, ~ 1 / servo gain (2 zeta / omega_n) [ours]
  qp_solver: daqp                 # QP solver of the condensed Gauss-Newton SQP step: daqp (dual active set) | qpoases (the paper's) | qrqp [ours]
  mode: rti                       # rti = one SQP step per cycle [paper] | converge (full Gauss-Newton steps); also PAMPC's
  max_iter: 30                    # SQP iterations in converge mode [ours]
  codegen: false                  # compile the QP data function to C (gcc, ~10 s once, cached; ~15 % faster); also PAMPC's [ours]

pampc:                            # PAMPC baseline (Falanga et al. 2018; uzh-rpg/rpg_mpc weights); bounds, mode, lookahead from sl_mpc
  horizon_steps: 10               # N; with dt 0.2 s, rpg_mpc's 2 s horizon (rpg_mpc: 20 x 0.1 s, here 4x the solve time) [ours]
  dt_s: 0.2                       # s [ours; rpg_mpc 0.1]
  q_pos_xy: 200.0                 # m^-2, horizontal position [rpg_mpc]
  q_pos_z: 500.0                  # m^-2, altitude [rpg_mpc]
  q_attitude: 50.0                # -, horizontal part of the body z axis (level attitude; yaw free) [rpg_mpc Q_attitude]
  q_velocity: 10.0                # (m/s)^-2 [rpg_mpc]
  r_thrust: 1.0                   # (m/s^2)^-2, mass-normalized thrust about hover [rpg_mpc]
  r_moment: 1.0                   # (rad/s)^-2, body rates (rpg_mpc's rate inputs, R_pitchroll = R_yaw = 1) [rpg_mpc]
  r_gimbal: 1.0                   # (rad/s^2)^-2, gimbal joint acceleration [ours]
  w_projection: 50.0              # -, object's normalized image offset (y_c/x_c, z_c/x_c; rpg_mpc's x/z, y/z) [ours]
  w_projection_velocity: 5.0      # s^2, its image-plane velocity [ours]

perception:                       # object detector, features, feature map, visual odometry [ours]
  detector: aruco                 # aruco | colour
  aruco_dictionary: DICT_4X4_50   # OpenCV predefined dictionary name
  aruco_id: 0                     # tag id on the object
  colour_hsv_low: [0, 150, 80]    # OpenCV HSV (H 0..179), lower bound of the object's colour
  colour_hsv_high: [10, 255, 255] # OpenCV HSV, upper bound
  object_centre_below_top_m: 0.1  # m, the object's reference point p_T (its centre) below the detected top face / tag [ours; SITL robot 0.2 m tall]
  object_radius_m: 0.2            # m, radius of a sphere bounding the object; its image is kept free of localization features [ours]
  max_corners: 300                # features per frame
  corner_quality: 0.01            # Shi-Tomasi quality level (0..1)
  corner_min_distance_px: 8.0     # px
  corner_min_eigenvalue: 1.0e-3   # absolute corner floor, cv2.cornerMinEigenVal units (block 5, Sobel 3); blank ground with 2 DN noise < 1e-4, SITL texture > 4e-3 [ours]
  map_voxel_m: 0.1                # m, feature-map voxel size
  map_max_features: 2000          # features kept in the map
  map_max_age_s: 10.0             # s, features unseen this long are dropped
  vo_min_inliers: 15              # PnP inliers below which tracking is lost
  vo_ransac_reproj_px: 2.0        # px, RANSAC reprojection threshold
  vo_keyframe_min_tracked: 80     # tracks below which a new keyframe is taken
  vo_attitude_prior_std_rad: [0.01, 0.03]  # rad, std of the autopilot attitude fused into VO: tilt (roll/pitch), yaw [ours]
  vo_lost_pos_psd_m2_s: 0.25      # m^2/s, growth of the position variance per axis while tracking is lost [ours]
  frame_timeout_s: 0.5            # s without a frame before the source counts as stalled

runtime:
  control_rate_hz: 100.0          # Hz, OT-MPC + SL-MPC loop and setpoint stream [paper]
  view_planner_rate_hz: 10.0      # Hz [ours]
  low_level: sl_mpc               # sl_mpc | pampc (baseline)
  state_source: autopilot         # autopilot (MAVLink telemetry) | vision (VO estimate)
  setpoint_type: attitude         # attitude (type_mask 7) | body_rate (type_mask 128)
  flight_altitude_m: 1.5          # m, takeoff and initial altitude [ours]
  log_dir: logs                   # flight logs, relative to the working directory

mavlink:
  url: "udpin:0.0.0.0:14540"      # pymavlink connection string; PX4 SITL's offboard port
  system_id: 1                    # our system id (the vehicle's)
  component_id: 191               # MAV_COMP_ID_ONBOARD_COMPUTER
  target_system: 1
  target_component: 1
  heartbeat_hz: 1.0               # Hz
  setpoint_rate_hz: 100.0         # Hz
  gimbal_device_id: 0             # 0 = all gimbal devices of the manager
  connect_timeout_s: 10.0         # s
  signing_key_hex: ""             # 64 hex digits to sign MAVLink 2 frames, "" = unsigned

failsafe:
  heartbeat_timeout_s: 3.0        # s without an autopilot heartbeat
  state_timeout_s: 0.5            # s without vehicle state
  object_lost_action: hold        # hold | land
  max_consecutive_solver_failures: 10   # failed solves in a row before the fallback
  max_tilt_rad: 0.7               # rad, setpoints beyond are clipped
  min_altitude_m: 0.5             # m above home
  geofence_radius_m: 20.0         # m around home
