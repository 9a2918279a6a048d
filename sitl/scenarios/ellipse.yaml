# Paper case "ellipse" (Table I row 3, Table II scenarios 2-3): the robot drives an ellipse of
# 2.0 m x 1.2 m semi-axes counter-clockwise at a constant 0.25 m/s (period ~41 s), starting after
# 10 s. White floor inside and around the ellipse; textured patches 3.2-7 m from the centre
# on four sides.
# World ENU, metres, seconds, radians.
name: ellipse
description: Object drives a 4 m x 2.4 m ellipse at 0.25 m/s from t = 10 s on white ground; textured patches outside.
duration_s: 92.0                  # s (10 s wait + 2 laps)
seed: 0                           # camera noise seed
world:
  extent_m: [-12.0, 12.0, -12.0, 12.0]   # m
  m_per_px: 0.01                  # m per texture pixel
  base: white
  seed: 3                         # texture seed
  areas:
    - {kind: textured, rect_m: [3.8, 7.0, -0.5, 4.5]}     # m, east / north-east patch
    - {kind: textured, rect_m: [-7.0, -3.8, -4.5, 0.5]}   # m, west / south-west patch
    - {kind: textured, rect_m: [-2.5, 2.0, 3.2, 6.0]}     # m, north patch
    - {kind: textured, rect_m: [-1.0, 3.5, -6.0, -3.2]}   # m, south patch
object:
  size_m: [0.25, 0.25, 0.2]       # m
  colour_rgb: [220, 30, 20]
  aruco: {dictionary: DICT_4X4_50, id: 0, size_m: 0.2}
  motion:
    type: ellipse
    centre_m: [0.0, 0.0]          # m
    semi_axes_m: [2.0, 1.2]       # m, along x and y
    rotation_rad: 0.0             # rad
    speed_m_s: 0.25               # m/s, constant along the path
    phase_rad: 0.0                # rad, starts at (2, 0)
    clockwise: false
    t_start_s: 10.0               # s
vehicle:
  position_m: [0.4, 0.0, 0.0]     # m, landed 1.6 m west of the object's start
  yaw_rad: 0.0                    # rad
