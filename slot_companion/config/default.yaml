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
  e_rho: 0.04                     # range variance = r^2 e_rho (std 0.2 r)  [ours; checked by the vision NEES test]
  e_beta: 4.0e-4                  # lateral variance = r e_beta (m^2 at r m) [ours; checked by the vision NEES test]

object_estimator:                 # information filter (7) + constant-velocity Kalman predictor (sec. III-C)
  process_noise_m2_s: 0.01        # m^2/s, isotropic Q of the random-walk model (A = 0) [ours]
  initial_var_m2: 1.0             # m^2, prior position variance per axis [ours]
  predictor_accel_noise_m2_s3: 0.5   # m^2/s^3, white-acceleration PSD of the predictor [ours]
  predictor_initial_vel_var_m2_s2: 0.25  # (m/s)^2 [ours]
  gate_chi2: 16.27                # chi-square gate on the innovation, 3 dof 99.9 % [ours]
  lost_timeout_s: 2.0             # s without a measurement before the object counts as lost [ours]

ot_mpc:                           # OCP (11)
  horizon_steps: 10               # N [paper]
  dt_s: 0.1                       # s [paper]
  objective: trace_info           # trace_info = -log tr(S) [paper]; a_optimal = log tr(S^-1); d_optimal = -log det S
  w_p: 1.0                        # information weight; 0 gives naive chasing [paper: w_p = 0 baseline]
  w_v: [0.5, 0.5, 0.5]            # (m/s)^-2, W_v diagonal [ours]
  w_u: [0.1, 0.1, 0.1]            # (m/s^2)^-2, W_u diagonal [ours]
  v_max_m_s: [2.0, 2.0, 1.0]      # m/s, |v| bound per world axis [ours]
  u_max_m_s2: [3.0, 3.0, 2.0]     # m/s^2, |a| bound per world axis [ours]
  d_min_m: 1.2                    # m, minimum vehicle-object distance [ours; Table I distances 1.5-1.7 m]
  d_max_m: 2.0                    # m, maximum vehicle-object distance [ours]
  z_min_m: 0.8                    # m, lowest flight altitude [ours]
  z_max_m: 2.0                    # m, highest flight altitude [ours]
  mode: rti                       # rti = one SQP iteration per cycle [paper]; converge = iterate to convergence
  max_iter: 30                    # SQP iterations in converge mode [ours]
  codegen: false                  # compile the solver to C (cached on disk) [ours]

view_planner:                     # COFEE information (12)-(14) and time-based RRT (15)
  w_t: 10.0                       # weight of the object term w_T [ours; the paper: "rather large"]
  vis_a: 10.0                     # steepness a of vis() in (14) [ours]
  trace_min: 2.0e+4               # m^-2, required tr(I_k) [ours]
  delta_max_rad: 0.15             # rad, max angle between consecutive views (dt apart) [ours]
  time_budget_s: 0.004            # s per planning call [ours]
  max_samples: 400                # RRT samples per call [ours]
  samples_per_step: 8             # candidate views drawn per extension [ours]
  max_features: 300               # features used per call (nearest first) [ours]
  seed: 0                         # RNG seed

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
  mode: rti                       # rti [paper] or converge
  max_iter: 30                    # SQP iterations in converge mode [ours]
  codegen: false                  # compile the solver to C (cached on disk) [ours]

pampc:                            # PAMPC baseline (Falanga et al. 2018; uzh-rpg/rpg_mpc weights)
  horizon_steps: 20               # N, 2 s horizon [rpg_mpc]
  dt_s: 0.1                       # s [rpg_mpc]
  q_pos_xy: 200.0                 # [rpg_mpc]
  q_pos_z: 500.0                  # [rpg_mpc]
  q_attitude: 50.0                # [rpg_mpc]
  q_velocity: 10.0                # [rpg_mpc]
  r_thrust: 1.0                   # [rpg_mpc]
  r_moment: 1.0                   # [rpg_mpc, R_pitchroll = R_yaw = 1]
  r_gimbal: 1.0                   # [ours]
  w_projection: 50.0              # weight of the object's image-plane offset (x/z, y/z) [ours]
  w_projection_velocity: 5.0      # weight of its image-plane velocity [ours]

perception:                       # object detector, features, feature map, visual odometry [ours]
  detector: aruco                 # aruco | colour
  aruco_dictionary: DICT_4X4_50   # OpenCV predefined dictionary name
  aruco_id: 0                     # tag id on the object
  colour_hsv_low: [0, 150, 80]    # OpenCV HSV (H 0..179), lower bound of the object's colour
  colour_hsv_high: [10, 255, 255] # OpenCV HSV, upper bound
  object_height_m: 0.2            # m, height of the object's centre above its tag/top is subtracted
  max_corners: 300                # features per frame
  corner_quality: 0.01            # Shi-Tomasi quality level (0..1)
  corner_min_distance_px: 8.0     # px
  map_voxel_m: 0.1                # m, feature-map voxel size
  map_max_features: 2000          # features kept in the map
  map_max_age_s: 10.0             # s, features unseen this long are dropped
  vo_min_inliers: 15              # PnP inliers below which tracking is lost
  vo_ransac_reproj_px: 2.0        # px, RANSAC reprojection threshold
  vo_keyframe_min_tracked: 80     # tracks below which a new keyframe is taken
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
