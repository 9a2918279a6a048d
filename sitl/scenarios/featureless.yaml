# Vision test world: 90 % of the ground is white (featureless); the only texture is a 2 m strip at
# the east edge (x 8..10 m of a 20 m x 20 m ground), far from the origin where the camera flies.
# World ENU, metres, seconds, radians.
name: featureless
description: 90 % white ground (textured strip only at x > 8 m), static object at the origin (VO test, bad case).
duration_s: 30.0                  # s
seed: 0                           # camera noise seed
world:
  extent_m: [-10.0, 10.0, -10.0, 10.0]   # m
  m_per_px: 0.01                  # m per texture pixel
  base: white
  seed: 5                         # texture seed
  areas:
    - {kind: textured, rect_m: [8.0, 10.0, -10.0, 10.0]}  # m, 40 m^2 of 400 m^2
object:
  motion: {type: static, position_m: [0.0, 0.0], yaw_rad: 0.0}   # m, rad
vehicle:
  position_m: [-1.6, 0.0, 0.0]    # m
  yaw_rad: 0.0                    # rad
