# Test airframe: the default quad330 with 10 % weaker rotors, so that it hovers at normalized thrust
# 0.495 (MPC_THR_HOVER) instead of 0.45: omega_max is 1100 / sqrt(1.1) rad/s, everything else (mass,
# inertia, gains) is the default's. For companion tests whose thrust map is seeded 10 % off the vehicle's
# hover thrust: `slot-sitl --airframe hover_plus10`, or RunnerOptions(airframe="hover_plus10").
# Every value has its unit. Frames: world ENU (z up), body FLU (x forward, y left, z up).

name: quad330-hover-plus10          # airframe name
mass_kg: 1.3                        # kg, take-off mass
inertia_diag_kg_m2: [0.0125, 0.0125, 0.022]   # kg m^2, principal moments about body x, y, z (FLU)
gravity_m_s2: 9.81                  # m/s^2
drag_n_s_m: [0.15, 0.15, 0.25]      # N s/m, linear body drag F_b = -diag(d) v_b (per body axis)
angular_drag_n_m_s_rad: [0.002, 0.002, 0.003] # N m s/rad, rotational damping M = -diag(c) omega_b
ground_clearance_m: 0.1             # m, height of the centre of mass above the ground when landed

rotors:                             # PX4 Quadrotor x order; pos_b_m in body FLU; spin seen from above
  - {pos_b_m: [0.1167, -0.1167], spin: ccw}   # 1 front right, m (165 mm arm at 45 deg)
  - {pos_b_m: [-0.1167, 0.1167], spin: ccw}   # 2 rear left, m
  - {pos_b_m: [0.1167, 0.1167], spin: cw}     # 3 front left, m
  - {pos_b_m: [-0.1167, -0.1167], spin: cw}   # 4 rear right, m
kf_n_s2_rad2: 5.855e-6              # N/(rad/s)^2, rotor thrust T = kf omega^2 (max 6.44 N per rotor)
km_m: 0.016                         # m, drag-torque to thrust ratio: yaw reaction |Q| = km T
motor_tau_s: 0.033                  # s, first-order motor (ESC + rotor) time constant
omega_idle_rad_s: 200.0             # rad/s, armed idle speed (lowest commanded speed when armed)
omega_max_rad_s: 1048.809            # rad/s, rotor speed limit (-> hover_thrust = m g / (4 kf omega_max^2) = 0.495)

gimbal:                             # joints from the body outward; tilt about +y (positive looks down), pan about +z (positive left)
  natural_freq_rad_s: 25.0          # rad/s, second-order joint response omega_n
  damping_ratio: 0.9                # -, zeta
  joints:
    - {axis: tilt, min_rad: -0.35, max_rad: 1.57, rate_max_rad_s: 2.0, accel_max_rad_s2: 10.0}   # rad, rad, rad/s, rad/s^2

imu:                                # seeded IMU noise, body FLU
  rate_hz: 250.0                    # Hz, sample rate
  gyro_noise_density_rad_s_rthz: 2.0e-4       # rad/s/sqrt(Hz), white noise
  gyro_bias_walk_rad_s2_rthz: 2.0e-5          # rad/s^2/sqrt(Hz), bias random walk
  accel_noise_density_m_s2_rthz: 2.0e-3       # m/s^2/sqrt(Hz), white noise
  accel_bias_walk_m_s3_rthz: 3.0e-4           # m/s^3/sqrt(Hz), bias random walk

controller:                         # PX4-like cascaded controllers (true state as position source)
  physics_rate_hz: 500.0            # Hz, RK4 step rate (>= 500)
  att_p: [6.5, 6.5, 2.8]            # 1/s, attitude P (MC_ROLL_P, MC_PITCH_P, MC_YAW_P)
  rate_p: [25.0, 25.0, 8.0]         # 1/s, rate loop P: M = J (rate_p e + rate_i int e - rate_d dw/dt) + w x J w
  rate_i: [6.0, 6.0, 3.0]           # 1/s^2, rate loop I
  rate_d: [0.2, 0.2, 0.0]           # -, rate loop D (on the measured rate)
  rate_max_rad_s: [3.84, 3.84, 3.49] # rad/s, rate limits (MC_ROLLRATE_MAX 220, MC_PITCHRATE_MAX 220, MC_YAWRATE_MAX 200 deg/s)
  pos_p: [0.95, 0.95, 1.0]          # 1/s, position P (MPC_XY_P, MPC_Z_P)
  vel_p: [1.8, 1.8, 4.0]            # 1/s, velocity P (MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC)
  vel_i: [0.4, 0.4, 2.0]            # 1/s^2, velocity I (MPC_XY_VEL_I_ACC, MPC_Z_VEL_I_ACC)
  vel_d: [0.2, 0.2, 0.0]            # -, velocity D (MPC_XY_VEL_D_ACC, MPC_Z_VEL_D_ACC)
  tilt_max_rad: 0.785               # rad, tilt limit of the position controller (MPC_TILTMAX_AIR 45 deg)
