# Vision test world: the whole ground is textured (feature-rich); a static robot at the origin.
# World ENU, metres, seconds, radians.
name: textured
description: Fully textured ground, static object at the origin (visual-odometry test, good case).
duration_s: 30.0                  # s
seed: 0                           # camera noise seed
world:
  extent_m: [-12.0, 12.0, -12.0, 12.0]   # m
  m_per_px: 0.01                  # m per texture pixel
  base: textured
  seed: 4                         # texture seed
object:
  motion: {type: static, position_m: [0.0, 0.0], yaw_rad: 0.0}   # m, rad
vehicle:
  position_m: [-1.6, 0.0, 0.0]    # m
  yaw_rad: 0.0                    # rad
