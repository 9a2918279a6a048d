# Paper case "straight-line" (Table I row 2): the robot drives 6 m east at 0.25 m/s
# (TurtleBot3-like speed), starting after 10 s so the vehicle can take off first, then stops.
# White floor; textured strips 2.3-5 m to the side of the track (north and south)
# and a patch beyond its end.
# World ENU, metres, seconds, radians.
name: line
description: Object drives 6 m east at 0.25 m/s from t = 10 s on white ground; textured strips beside the track.
duration_s: 50.0                  # s (10 s wait + 24 s driving + 16 s stopped)
seed: 0                           # camera noise seed
world:
  extent_m: [-12.0, 12.0, -12.0, 12.0]   # m
  m_per_px: 0.01                  # m per texture pixel
  base: white
  seed: 2                         # texture seed
  areas:
    - {kind: textured, rect_m: [-6.0, 2.5, 2.3, 5.0]}     # m, north strip, west part
    - {kind: textured, rect_m: [-1.0, 7.5, -5.0, -2.3]}   # m, south strip, east part
    - {kind: textured, rect_m: [5.5, 8.0, -1.5, 2.3]}     # m, beyond the end of the track
object:
  size_m: [0.25, 0.25, 0.2]       # m
  colour_rgb: [220, 30, 20]
  aruco: {dictionary: DICT_4X4_50, id: 0, size_m: 0.2}
  motion:
    type: line
    start_m: [-3.0, 0.0]          # m
    heading_rad: 0.0              # rad, east
    speed_m_s: 0.25               # m/s
    length_m: 6.0                 # m, then it stops
    t_start_s: 10.0               # s, waits at the start until then
vehicle:
  position_m: [-4.6, 0.0, 0.0]    # m, landed 1.6 m behind the object
  yaw_rad: 0.0                    # rad
