# The paper's lab (Figs. 4, 6): a white, featureless floor and white walls, with a textured wall and
# textured boxes (cabinets, crates) along the north side only: a camera centred on the object sees
# white; it finds features by turning its view north. Camera errors on (L515-like, docs/sitl.md).
# World ENU, metres, seconds, radians.
name: lab_station
description: Lab room, static object at the origin; white floor and walls, textured wall and boxes to the north (2.6-5 m).
duration_s: 60.0                  # s
seed: 0                           # camera noise seed
world:                            # the lab room: 14 m x 10 m, walls 3 m high
  extent_m: [-12.0, 12.0, -12.0, 12.0]   # m, the floor
  m_per_px: 0.02                  # m per texture pixel (the floor is uniform)
  base: white                     # a white, featureless floor (paper Figs. 4, 6)
  seed: 11
  walls:                          # axis-aligned thin boxes: position = footprint centre, size along x, y, z
    - {position_m: [0.0, 5.1], size_m: [14.4, 0.2, 3.0], texture: textured, seed: 21}   # north: textured
    - {position_m: [0.0, -5.1], size_m: [14.4, 0.2, 3.0], texture: white, seed: 22}    # south
    - {position_m: [7.1, 0.0], size_m: [0.2, 10.0, 3.0], texture: white, seed: 23}     # east
    - {position_m: [-7.1, 0.0], size_m: [0.2, 10.0, 3.0], texture: white, seed: 24}    # west
  boxes:                          # textured clutter along the north side (cabinets, crates, a desk)
    - {position_m: [-5.0, 4.3], size_m: [1.6, 0.8, 1.2], texture: textured, seed: 31}
    - {position_m: [-2.6, 4.0], size_m: [0.8, 0.8, 0.8], texture: textured, seed: 32}
    - {position_m: [-0.8, 4.4], size_m: [1.2, 0.6, 1.0], texture: textured, seed: 33}
    - {position_m: [1.4, 3.9], size_m: [0.6, 0.6, 0.5], texture: textured, seed: 34}
    - {position_m: [3.2, 4.2], size_m: [1.4, 1.0, 1.1], texture: textured, seed: 35}
    - {position_m: [5.6, 4.3], size_m: [1.0, 0.8, 0.7], texture: textured, seed: 36}
camera_errors: l515               # the documented L515-like error model, every source on (docs/sitl.md)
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
