# slot-companion parameters. Every key is required; user files and --set overrides overlay this.
# Units are in the key names and in the comments. Frames: world ENU (z up), body FLU.
# Each value's comment says where it comes from:
# [paper]            = given by Hua et al. (RA-L 2025), or by the reference it names (rpg_mpc for PAMPC);
# [measured here]    = measured in this project (the figures and commands are in docs/results/);
# [chosen: reason]   = not given by the paper, chosen by us for the reason stated. Shorthands:
#   [chosen: vehicle class] = physically sensible for a ~1.3 kg 330 mm-class quadrotor with a 1-DOF tilt
#                             RGB-D camera (RealSense L515 class), like the paper's NROS-330; sitl/ matches it;
#   [chosen: hand-set]      = picked by hand, no study recorded;
#   [chosen: interface]     = a convention of MAVLink, PX4 or the SITL, not a tuning value.

vehicle:                          # rigid body, eq. (1)
  mass_kg: 1.3                    # kg [chosen: vehicle class]
  inertia_diag_kg_m2: [0.0125, 0.0125, 0.022]   # kg m^2, body FLU principal axes [chosen: vehicle class]
  gravity_m_s2: 9.81              # m/s^2 [chosen: standard gravity]
  hover_thrust: 0.45              # normalized thrust (0..1) that hovers, like PX4 MPC_THR_HOVER [chosen: SITL's]
  max_moment_n_m: [0.5, 0.5, 0.1] # N m, |M_roll|, |M_pitch|, |M_yaw| bounds [chosen: vehicle class]

gimbal:                           # joints from the body outward, eq. (2); n_g = number of joints
  joints:
    - axis: tilt                  # about body +y; positive turns the optical axis down [paper: a tiltable camera]
      min_rad: -0.35              # rad (20 deg up) [chosen: vehicle class]
      max_rad: 1.57               # rad (straight down) [chosen: vehicle class]
      rate_max_rad_s: 2.0         # rad/s [chosen: vehicle class]
      accel_max_rad_s2: 10.0      # rad/s^2 [chosen: vehicle class]

camera:                           # pinhole RGB-D, L515-like [chosen: vehicle class, the paper's L515]
  width_px: 640                   # px [chosen: vehicle class]
  height_px: 480                  # px [chosen: vehicle class]
  fx_px: 457.0                    # px (70 deg horizontal field of view) [chosen: vehicle class]
  fy_px: 457.0                    # px [chosen: vehicle class]
  cx_px: 319.5                    # px [chosen: image centre]
  cy_px: 239.5                    # px [chosen: image centre]
  fov_rad: 0.52                   # rad, half-angle of the visibility cone "fov" in (14) [chosen: ~image half-width]
  depth_min_m: 0.25               # m [chosen: vehicle class; SITL depth valid 0.25-9 m]
  depth_max_m: 9.0                # m [chosen: vehicle class]
  rate_hz: 30.0                   # Hz [chosen: vehicle class]

sensor_model:                     # V = R_beta diag(rho^-2 e_rho, rho^-1 e_beta, rho^-1 e_beta) R_beta^T, eq. (6)
  # [chosen] The paper gives the form of V (6) but prints no values for e_rho, e_beta. These are the range
  # and bearing stds of the objective check in the project's references (range std 0.2 r, lateral std
  # 0.02 sqrt(r)): range much less precise than bearing, as on a real RGB-D camera, and the planners'
  # thresholds (view_planner.trace_min, w_t) are tuned to them. NOT the SITL camera's error: every SITL
  # `eval` and `fly` flight applies slot_companion/config/sitl_sensor.yaml instead, measured by `slot-companion eval
  # calibrate` on the lab scenarios' L515-like camera with the autopilot's attitude error (e_rho ~2e-6,
  # e_beta ~3e-4: range far more precise than bearing). config/sensor_sitl.yaml and
  # sensor_sitl_colour.yaml hold the legacy (error-free) SITL camera's detector noise. On a real vehicle,
  # measure your camera + detector + attitude estimate the same way against a reference (e.g. mocap).
  e_rho: 0.04                     # range variance = r^2 e_rho (std 0.2 r)  [chosen: see above]
  e_beta: 4.0e-4                  # lateral variance = r e_beta (m^2 at r m) [chosen: see above]

object_estimator:                 # information filter (7) + constant-velocity Kalman predictor (sec. III-C)
  # process_noise_m2_s [chosen: the filter's mean moves with the predictor's velocity (a known input), so Q covers
  # that velocity's error only; 0.001 makes the filter consistent: NEES 1.4-3.6 over Table I's cells (OT-MPC and
  # naive 1.6-3.6), measured (docs/results/tables.md); 0.01 gave 0.8-1.0 on the ellipse, an estimate 3x more
  # uncertain than it is]
  process_noise_m2_s: 0.001       # m^2/s, isotropic Q of the random walk about the predictor's motion (A = 0) [chosen: see above]
  initial_var_m2: 1.0             # m^2, prior position variance per axis [chosen: hand-set]
  # noise_correlation_s [chosen: a camera's error at one viewpoint repeats frame after frame; with white
  # frames (0) the filter forgets within ~0.5 s and OT-MPC wins only by flying closer, measured here]
  noise_correlation_s: 0.5        # s, correlation time tau of the object-measurement error; a measurement dt after the previous one carries M min(1, dt / (2 tau)), i.e. (7)/(24b) with V as a density; 0 = white frames [chosen: see above]
  predictor_accel_noise_m2_s3: 0.05  # m^2/s^3, white-acceleration PSD of the predictor [chosen: ground robot, ~0.2 m/s, gentle turns]
  predictor_initial_vel_var_m2_s2: 0.25  # (m/s)^2 [chosen: hand-set]
  gate_chi2: 16.27                # chi-square gate on the innovation [chosen: 3 dof 99.9 % quantile]
  lost_timeout_s: 2.0             # s without a measurement before the object counts as lost [chosen: hand-set]

ot_mpc:                           # OCP (11)
  horizon_steps: 10               # N [paper]
  dt_s: 0.1                       # s [paper]
  # objective [chosen: a_optimal = log tr(S^-1) reproduces Table I's gain, measured here (docs/results/table1.md)];
  # trace_info = -log tr(S) [paper; barely beats naive at equal distance]; d_optimal = -log det S
  objective: a_optimal            # [chosen: see above]
  # w_p [paper: w_p = 0 is the naive-chasing baseline; value chosen: the references' objective check, 20]
  w_p: 20.0                       # information weight; 0 gives naive chasing [see above]
  # w_features [not in the paper; chosen: per unit of 1 - cos per stage, so that the far side of the object from
  # the map's features (2 |u_f| w_f ~ 2.4 at |u_f| 0.8) costs about what an orbit's information gain is worth
  # (w_p x 0.1 of log tr P): the chase moves round to look at the object toward the features]
  w_features: 1.5                 # localizability weight w_f (ot_mpc.py); 0 = the paper's chase
  w_v: [0.5, 0.5, 0.5]            # (m/s)^-2, W_v diagonal [chosen: hand-set]
  w_u: [0.1, 0.1, 0.1]            # (m/s^2)^-2, W_u diagonal [chosen: hand-set]
  v_max_m_s: [2.0, 2.0, 1.0]      # m/s, |v| bound per world axis [chosen: vehicle class]
  u_max_m_s2: [3.0, 3.0, 2.0]     # m/s^2, |a| bound per world axis [chosen: vehicle class]
  d_min_m: 1.5                    # m, minimum vehicle-object distance [chosen: Table I distances 1.54-1.74 m]
  d_max_m: 1.8                    # m, maximum vehicle-object distance [chosen: same band for OT-MPC and naive]
  z_min_m: 0.8                    # m, lowest flight altitude [chosen: hand-set]
  z_max_m: 2.0                    # m, highest flight altitude [chosen: hand-set]
  slack_weight: 1000.0            # exact L1 penalty on soft-band violations: per m^2 of d^2 (distance), per m (altitude) [chosen: hand-set]
  integrator_substeps: 2          # RK4 substeps per dt, at least; raised at build so that 2 q |S| h <= 1 ((7) gets stiff with white 30 Hz frames) [chosen: stability]
  mode: rti                       # rti = one SQP iteration per cycle [paper]; converge = iterate to convergence
  # step_damping [chosen: 2.5x the smallest that stopped it, measured here: with 0 (a full step) the plans of the
  # chase's first 0.3-0.5 s flipped from one side of the object to the other every cycle (roll setpoints +-20 deg at
  # 50 Hz, in every lockstep scenario); 0.5 did not stop it, 1-5 did, Table I unchanged (docs/results/fly.md)]
  step_damping: 2.5               # (m/s^2)^-2 per stage, proximal weight on an RTI step's change of the accelerations
  max_iter: 100                   # SQP iterations in converge mode [chosen: hand-set]
  codegen: true                   # compile the OCP linearisation to C once (gcc -O1, ~15 s at the first start, cached on disk by a hash of its structure: the weights and the sensor model are parameters; falls back if no compiler) [chosen: 0.9 -> 0.13 ms per linearisation, docs/results/realtime.md]

view_planner:                     # COFEE information (12)-(14) and time-based RRT (15)
  # w_t [chosen: the object at ~2 m outweighs ~120 features at 2.5 m; the paper: "rather large"; measured here: with 10
  # a textured floor pulled the object out of view in closed loop, 300 kept it in view in all 4 seeds of a 10 s run]
  w_t: 100.0                      # weight of the object term w_T [chosen: see above]
  vis_a: 10.0                     # steepness a of vis() in (14) [chosen: hand-set]
  trace_min: 2.5e+5               # m^-2, required tr(I_k): the object in view at ~2 m (w_T tr M_T ~ 2.4e5 at 2.1 m) plus some features (tr M ~ 2e3 each at 2.5 m) [chosen: that reason]
  delta_max_rad: 0.15             # rad, max angle between consecutive views (sl_mpc.dt_s apart): 1.5 rad/s, below the yaw and gimbal rate limits [chosen: that reason]
  time_budget_s: 0.004            # s per planning call (runs at runtime.view_planner_rate_hz) [chosen: hand-set]
  max_samples: 400                # views evaluated per call at most (the RRT's sample cap) [chosen: hand-set]
  samples_per_step: 8             # candidate views drawn per extension [chosen: hand-set]
  max_features: 300               # features used per call (nearest first) [chosen: = perception.max_corners]
  seed: 0                         # seed of the planner's numpy Generator [chosen: reproducible runs]

sl_mpc:                           # whole-body NMPC (16)-(20)
  horizon_steps: 10               # N [paper]
  dt_s: 0.1                       # s [paper]
  w_sl: 20.0                      # view weight w_sl in (18) [chosen: hand-set]
  w_pt: [50.0, 50.0, 80.0]        # m^-2, W_pt diagonal (19) [chosen: hand-set]
  w_vel: [1.0, 1.0, 1.0]          # (m/s)^-2, velocity damping [chosen: hand-set]
  w_ur_thrust: 0.01               # N^-2, W_ur thrust entry [chosen: hand-set]
  w_ur_moment: [1.0, 1.0, 1.0]    # (N m)^-2, W_ur moment entries [chosen: hand-set]
  w_ur_gimbal: 0.01               # (rad/s^2)^-2, W_ur gimbal entries [chosen: hand-set]
  max_tilt_rad: 0.6               # rad, |roll| and |pitch| bound [chosen: vehicle class]
  body_rate_max_rad_s: [3.0, 3.0, 2.0]   # rad/s [paper: PAMPC's limits, rpg_mpc]
  thrust_min_n: 2.0               # N [paper: PAMPC's limits, rpg_mpc]
  z_floor_m: 0.75                 # m, world z the plan keeps above; also PAMPC's [chosen: 0.15 m above the failsafe's 0.5 m above home, which is 0.1 m up (a landed vehicle's centre)]
  floor_rate_1_s: 2.0             # 1/s, sink rate allowed per m above z_floor_m (barrier v_z >= -a (z - z_floor)) [chosen: hand-set]
  max_elastic_violation: 2.5      # sum of an elastic QP step's state-bound slacks (rad/s, rad, m/s) beyond which the
                                  # step fails [chosen: 2x the 1.24 of a yaw rate 65 % over its bound, planned back;
                                  # runaway steps on a busy machine measured 3.3-10.8 (planning/sl_mpc.py)]
  attitude_lookahead_s: [0.15, 0.15, 0.36]  # s, roll/pitch/yaw setpoints = the plan this far ahead, ~ 1 / attitude P gain (PX4 MC_*_P 6.5, 6.5, 2.8) [chosen: that reason]
  gimbal_lookahead_s: 0.07        # s, gimbal angle target = the plan this far ahead, ~ 1 / servo gain (2 zeta / omega_n) [chosen: that reason]
  # qp_solver [chosen: daqp; qpOASES (the paper's) aborted with "TQ factorisation" in closed loop, qrqp broke a
  # rate bound and took ~400 ms, measured here]
  qp_solver: daqp                 # QP solver of the condensed Gauss-Newton SQP step: daqp (dual active set) | qpoases (the paper's) | qrqp [chosen: see above]
  mode: rti                       # rti = one SQP step per cycle [paper] | converge (full Gauss-Newton steps); also PAMPC's
  max_iter: 30                    # SQP iterations in converge mode [chosen: hand-set]
  codegen: true                   # compile the QP data function to C (gcc -O1, ~15 s at the first start, cached by a hash; falls back if no compiler); also PAMPC's [chosen: SL-MPC median 2.6 -> 1.6 ms, docs/results/realtime.md]

pampc:                            # PAMPC baseline (Falanga et al. 2018; uzh-rpg/rpg_mpc weights); bounds, mode, lookahead from sl_mpc
  horizon_steps: 10               # N; with dt 0.2 s, rpg_mpc's 2 s horizon (rpg_mpc: 20 x 0.1 s, here 4x the solve time) [chosen: that reason]
  dt_s: 0.2                       # s [chosen: rpg_mpc's 2 s horizon in 10 steps; rpg_mpc 0.1]
  q_pos_xy: 200.0                 # m^-2, horizontal position [paper: rpg_mpc]
  q_pos_z: 500.0                  # m^-2, altitude [paper: rpg_mpc]
  q_attitude: 50.0                # -, horizontal part of the body z axis (level attitude; yaw free) [paper: rpg_mpc Q_attitude]
  q_velocity: 10.0                # (m/s)^-2 [paper: rpg_mpc]
  r_thrust: 1.0                   # (m/s^2)^-2, mass-normalized thrust about hover [paper: rpg_mpc]
  r_moment: 1.0                   # (rad/s)^-2, body rates (rpg_mpc's inputs, R_pitchroll = R_yaw = 1) [paper: rpg_mpc]
  r_gimbal: 1.0                   # (rad/s^2)^-2, gimbal joint acceleration [chosen: hand-set; rpg_mpc has no gimbal]
  w_projection: 50.0              # -, object's normalized image offset (y_c/x_c, z_c/x_c) [chosen: hand-set]
  w_projection_velocity: 5.0      # s^2, its image-plane velocity [chosen: hand-set]

perception:                       # object detector, features, feature map, visual odometry
  detector: aruco                 # aruco | colour [chosen: the SITL robot carries a tag]
  aruco_dictionary: DICT_4X4_50   # OpenCV predefined dictionary name [chosen: interface, the SITL robot's tag]
  aruco_id: 0                     # tag id on the object [chosen: interface, the SITL robot's tag]
  colour_hsv_low: [0, 150, 80]    # OpenCV HSV (H 0..179), lower bound of the object's colour [chosen: SITL robot's red]
  colour_hsv_high: [10, 255, 255] # OpenCV HSV, upper bound [chosen: SITL robot's red]
  object_centre_below_top_m: 0.1  # m, the object's reference point p_T (its centre) below the detected top face / tag [chosen: SITL robot 0.2 m tall]
  object_radius_m: 0.2            # m, radius of a sphere bounding the object; its image is kept free of localization features [chosen: hand-set]
  max_corners: 300                # features per frame [chosen: hand-set]
  corner_quality: 0.01            # Shi-Tomasi quality level (0..1) [chosen: hand-set]
  corner_min_distance_px: 8.0     # px [chosen: hand-set]
  corner_min_eigenvalue: 1.0e-3   # absolute corner floor, cv2.cornerMinEigenVal units (block 5, Sobel 3); blank ground with 2 DN noise < 1e-4, SITL texture > 4e-3 [measured here; chosen between]
  map_voxel_m: 0.1                # m, feature-map voxel size [chosen: hand-set]
  map_max_features: 2000          # features kept in the map [chosen: hand-set]
  map_max_age_s: 10.0             # s, features unseen this long are dropped [chosen: hand-set]
  vo_min_inliers: 15              # PnP inliers below which tracking is lost [chosen: hand-set]
  vo_ransac_reproj_px: 2.0        # px, RANSAC reprojection threshold [chosen: hand-set]
  vo_keyframe_min_tracked: 80     # tracks below which a new keyframe is taken [chosen: hand-set]
  vo_attitude_prior_std_rad: [0.01, 0.03]  # rad, std of the autopilot attitude fused into VO: tilt (roll/pitch), yaw [chosen: hand-set]
  vo_lost_pos_psd_m2_s: 0.25      # m^2/s, position variance growth per axis while tracking is lost [chosen: hand-set]
  frame_timeout_s: 0.5            # s without a frame before the source counts as stalled [chosen: hand-set]

vio:                              # visual-inertial odometry (ESKF), docs/design/visual-inertial.md; front end = perception.vo_*
  # IMU noise: continuous-time densities, body FLU; the values of sitl/airframes/default.yaml imu:
  gyro_noise_density_rad_s_rthz: 2.0e-4    # rad/s/sqrt(Hz), gyro white noise [chosen: SITL airframe's, BMI088-class]
  gyro_bias_walk_rad_s2_rthz: 2.0e-5       # rad/s^2/sqrt(Hz), gyro bias random walk [chosen: SITL airframe's, BMI088-class]
  accel_noise_density_m_s2_rthz: 2.0e-3    # m/s^2/sqrt(Hz), accel white noise [chosen: SITL airframe's, BMI088-class]
  accel_bias_walk_m_s3_rthz: 3.0e-4        # m/s^3/sqrt(Hz), accel bias random walk [chosen: SITL airframe's, BMI088-class]
  init_still_s: 1.0               # s of still IMU that initializes gravity and gyro bias on the ground [chosen: the issue's first still second]
  init_still_gyro_std_rad_s: 0.01 # rad/s, max per-axis gyro std over that window: 3x the noise per 250 Hz sample (3.2e-3) [chosen: that reason]
  init_still_accel_std_m_s2: 0.1  # m/s^2, max per-axis accel std over that window: 3x the noise per 250 Hz sample (0.032) [chosen: that reason]
  init_pos_std_m: 1.0e-3          # m, initial position std: the start point defines the frame [chosen: that reason]
  init_vel_std_m_s: 0.02          # m/s, initial velocity std (still on the ground) [chosen: hand-set]
  init_yaw_std_rad: 1.0e-3        # rad, initial yaw std: the start heading defines the frame [chosen: that reason]
  init_accel_bias_std_m_s2: 0.02  # m/s^2, accel bias std (unobservable while still: it becomes tilt std / g) [chosen: hand-set, a calibrated accel]
  init_gyro_bias_std_rad_s: 1.0e-3  # rad/s, gyro bias std of an explicit initialize() (the still start measures it) [chosen: hand-set]
  keyframe_max_travel_m: 0.3      # m, new keyframe after this travel: relative-pose error 0.5 mm at 0.15 m, ~7 mm at 0.9 m; ATE 3.5 mm vs 5 mm without [measured here: NEES calibration on SITL renders]
  vision_cov_scale: 16.0          # -, PnP covariance multiplier (landmark depth + KLT errors the pixel-noise model omits) [measured here: NEES calibration on SITL renders]
  vision_pos_std_floor_m: 5.0e-4  # m, relative-position std floor per axis [chosen: hand-set]
  vision_pos_std_per_m: 0.02      # m per m travelled from the keyframe, relative-position std (KLT drift) [measured here: NEES calibration on SITL renders]
  vision_rot_std_floor_rad: 2.0e-4  # rad, relative-rotation std floor per axis [chosen: hand-set]
  vision_rot_std_per_m: 4.0e-3    # rad per m travelled from the keyframe, relative-rotation std [measured here: NEES calibration on SITL renders]
  gate_chi2: 40.0                 # 6-dof innovation gate, chi2_6 quantile 1 - 1e-7 [chosen: rejects only gross outliers]
  frame_max_lag_s: 0.02           # s, a frame older than the filter state by more is ignored [chosen: below a 30 Hz frame period]
  frame_timeout_s: 0.5            # s without a frame before the estimate counts as lost [chosen: = perception.frame_timeout_s]
  max_imu_dt_s: 0.05              # s, a longer IMU gap is bridged with the last sample held, and counted [chosen: hand-set, 12 samples at 250 Hz]
  # 1 sigma error of the sample held across such a gap, in the covariance: m/s^2 and rad/s (2.0 and 0.5, about
  # OT-MPC's acceleration bound and the manoeuvres' rates, ride out a 1.5 s IMU dropout on vision in the orbit
  # test). [measured here: 0 = off by default; with 2.0 / 0.5 the VIO flight kept the object in view 47-96 %
  # (3 runs) against 96 % (2 runs) without, not explained by IMU gaps (none in the daemon): docs/results/vio.md]
  gap_accel_std_m_s2: 0.0
  gap_gyro_std_rad_s: 0.0

runtime:
  control_rate_hz: 100.0          # Hz, OT-MPC + SL-MPC loop and setpoint stream [paper]
  view_planner_rate_hz: 10.0      # Hz [chosen: hand-set]
  low_level: sl_mpc               # sl_mpc | pampc (baseline) [paper: SL-MPC is the method]
  state_source: autopilot         # autopilot (MAVLink telemetry) | vision (the visual estimate) [chosen: VO is lost over white floor]
  # vision_estimator [chosen: auto = vo while the state comes from the autopilot (only its feature map is used),
  # vio when the vehicle flies on vision: in the daemon (HIGHRES_IMU forwarded to the perception process) a 10 s
  # fly on ellipse had a VIO position error median 0.05-0.07 m against VO's 0.25 m]
  vision_estimator: auto          # auto | vo (RGB-D visual odometry) | vio (visual-inertial, needs the IMU) [chosen: see above]
  setpoint_type: attitude         # attitude (type_mask 7) | body_rate (type_mask 128) [chosen: hand-set]
  flight_altitude_m: 1.5          # m, takeoff and initial altitude [chosen: hand-set]
  log_dir: logs                   # flight logs, relative to the working directory [chosen: interface]
  start_mode: pilot               # pilot: fly only once the pilot armed, took off and selected OFFBOARD; auto: arm,
                                  # take off, OFFBOARD, land by itself (SITL and tests only) [chosen: safety]
  state_dir: .slot-companion      # flight markers (refuse to re-arm a vehicle flown since boot) [chosen: interface]
  solve_time_s: 0.004             # s, expected solve time added to the state's age when predicting it forward
                                  # [measured here: bench cycle median 3.7 ms]
  perception_latency_s: 0.01      # s, lockstep's model of the perception worker: frame -> snapshot in the control
                                  # cycle [measured here: bench perception median 3.4-3.7 ms, one control period]
  control_priority: 10            # SCHED_FIFO priority of the event loop's thread (the control worker stays at
                                  # normal scheduling), 0 = normal scheduling; only with control_cpus
                                  # (runtime.cpu_scheduling; needs root, CAP_SYS_NICE or LimitRTPRIO; refused:
                                  # logged, flown at normal scheduling) [measured here: 6 + 6 alternating 40 s
                                  # `fly` runs, setpoint interval p99 10.7-10.9 ms against 11.4-12.8 ms at 0:
                                  # docs/results/realtime.md]
  control_cpus: [0]               # CPUs of the event loop and the control worker; the perception process (and
                                  # fly's SITL) run on the others (runtime.cpu_scheduling); [] = not pinned; a CPU
                                  # this process may not use, or none left for perception: logged, not pinned
                                  # [measured here: [0] on 2 cores, 4 + 4 fly runs of 40 s: event-loop lag p99
                                  # 1.1-1.5 ms against 2.2-5.2 ms, setpoint interval p99 11.3-12.7 against
                                  # 13.2-14.5 ms, perception unchanged: docs/results/realtime.md]
  overload:                       # the control loop's own timing says the computer is overloaded (runtime.overload)
    window_s: 1.0                 # s of control ticks judged together [chosen: hand-set]
    enter_late_fraction: 0.5      # late ticks (skipped, or woken > half a period late) that enter overload: half
                                  # the control ticks lost [chosen: above a quiet 20 s fly here, 8-43 % per second]
    leave_late_fraction: 0.3      # at most this many late in a window leaves it [chosen: hysteresis, below that]
    leave_windows: 2              # ... in every window over this many windows' worth of ticks [chosen: one quiet window under load flickered in a CI run]
    max_leave_windows: 8          # a relapse (overload again within 10 windows of leaving) doubles that dwell, up to
                                  # this [chosen: shedding absorbed a busy process per core and the state flapped]
    view_rate_divisor: 4          # overloaded: view planner at view_planner_rate_hz / this [chosen: hand-set]
    ot_mpc_divisor: 2             # overloaded: OT-MPC on every this-th control cycle, its path shifted in between
                                  # (SL-MPC keeps every cycle) [chosen: OT-MPC is half the cycle; its 0.1 s stages
                                  # change little in 20 ms]
    frame_stride: 2               # overloaded: perceive every this-th camera frame; never while flying on vision
                                  # (state_source: vision: perception is the navigation) [chosen: hand-set]

mavlink:
  url: "udpin:0.0.0.0:14540"      # pymavlink connection string; PX4 SITL's offboard port [chosen: interface]
  system_id: 1                    # our system id (the vehicle's) [chosen: interface]
  component_id: 191               # MAV_COMP_ID_ONBOARD_COMPUTER [chosen: interface]
  target_system: 1                # [chosen: interface, PX4's]
  target_component: 1             # [chosen: interface, PX4's]
  heartbeat_hz: 1.0               # Hz [chosen: interface, MAVLink's convention]
  setpoint_rate_hz: 100.0         # Hz [paper: the 100 Hz control loop]
  imu_rate_hz: 250.0              # Hz, HIGHRES_IMU asked of the autopilot (SET_MESSAGE_INTERVAL) for the VIO when
                                  # runtime.vision_estimator is vio [chosen: >= 200 Hz for preintegration; the SITL's IMU rate]
  gimbal_device_id: 0             # 0 = all gimbal devices of the manager [chosen: interface]
  connect_timeout_s: 10.0         # s [chosen: hand-set]
  signing_key_file: ""            # file of the 64-hex-digit signing key, mode 0600; "" = unsigned [chosen: interface]
  signing_timestamp_file: ""      # persisted signing timestamp; "" = signing_key_file + ".timestamp" [chosen: interface]
  tlog: true                      # write a MAVLink telemetry log (.tlog) into the log directory [chosen: interface]

failsafe:
  heartbeat_timeout_s: 3.0        # s without an autopilot heartbeat [chosen: as MAVSDK, 3 s]
  state_timeout_s: 0.5            # s without vehicle state [chosen: hand-set]
  object_lost_action: hold        # hold | land [chosen: hand-set]
  max_consecutive_solver_failures: 10   # failed solves in a row before the fallback [chosen: hand-set]
  max_tilt_rad: 0.7               # rad, setpoints beyond are clipped [chosen: vehicle class]
  min_altitude_m: 0.5             # m above home [chosen: hand-set]
  geofence_radius_m: 20.0         # m around home [chosen: hand-set]
  max_offboard_loss_timeout_s: 0.5  # s, offboard refused if the autopilot's COM_OF_LOSS_T is longer: for
                                  # that long after a lost link the autopilot flies our last attitude setpoint
                                  # (1 s lost up to 1.1 m of height in the SITL's fault flights) [chosen: safety;
                                  # PX4 1.14+ defaults to 1 s: set COM_OF_LOSS_T 0.5 on the vehicle]
  offboard_loss_actions: [0, 1, 4, 5]   # COM_OBL_RC_ACT values accepted: 0 position, 1 altitude, 4 land,
                                  # 5 hold; 2 stabilized, 3 return, 6 terminate, 7 disarm refused [chosen: safety]

hover_thrust:                     # online estimator, seeded by the autopilot's MPC_THR_HOVER
  band: 0.2                       # estimate clamped to seed * (1 +- band) [chosen: a 20 % error is a mis-set airframe]
  initial_std: 0.05               # normalized thrust, std of the seed [chosen: PX4's estimator uses 0.05]
  process_std_per_s: 0.01         # normalized thrust / sqrt(s), random walk (battery sag) [chosen: hand-set]
  accel_noise_std_m_s2: 1.0       # m/s^2, vertical-acceleration measurement noise [chosen: hand-set]
  max_accel_m_s2: 2.0             # m/s^2, frozen above this vertical acceleration [chosen: hand-set]
  min_height_m: 0.3               # m above home: frozen below (on the ground, in ground effect) [chosen: hand-set]
