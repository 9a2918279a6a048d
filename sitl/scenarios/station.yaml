# Paper case "station" (Table I row 1, Table II scenario 1): a static ground robot on a white,
# featureless floor. Textured patches lie 2.2-6.5 m away to the north, south-east and west: a camera centred
# on the robot sees mostly white; it finds features by turning its view to the side (paper Fig. 6).
# World ENU, metres, seconds, radians.
name: station
description: Static object at the origin on white ground; textured patches 2.2-6.5 m away to the north, south-east and west.
duration_s: 60.0                  # s
seed: 0                           # camera noise seed
world:
  extent_m: [-12.0, 12.0, -12.0, 12.0]   # m, ground image [x_min, x_max, y_min, y_max]
  m_per_px: 0.01                  # m per texture pixel
  base: white
  seed: 1                         # texture seed
  areas:
    - {kind: textured, rect_m: [-3.5, 3.5, 2.5, 6.0]}     # m, north patch
    - {kind: textured, rect_m: [1.5, 5.5, -6.0, -2.2]}    # m, south-east patch
    - {kind: textured, rect_m: [-6.5, -3.2, -3.0, 1.0]}   # m, west patch
object:
  size_m: [0.25, 0.25, 0.2]       # m, length, width, height
  colour_rgb: [220, 30, 20]       # saturated red sides
  aruco: {dictionary: DICT_4X4_50, id: 0, size_m: 0.2}   # m, tag side
  motion:
    type: static
    position_m: [0.0, 0.0]        # m
    yaw_rad: 0.0                  # rad
vehicle:
  position_m: [-1.6, 0.0, 0.0]    # m, landed 1.6 m west of the object
  yaw_rad: 0.0                    # rad, facing east (the object)
