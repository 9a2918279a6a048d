# Range-bearing noise of the bundled SITL camera with the ArUco detector (perception.detector: aruco),
# as measured by tests/test_object_detector.py (NEES) on rendered frames at 1-4 m, object anywhere in
# the image, vehicle at 0.8-2.5 m altitude. Calibrated on 1061 detections (render seed 100), checked
# on others. Use: slot-companion ... --config config/sensor_sitl.yaml
# These are far below the chosen defaults (the paper prints no values): the SITL renderer has no depth bias,
# blur or latency,
# so the error left is the rasterization of the tag (about 1 mm at 1 m, 1.3 mm per axis at 3-4 m).
sensor_model:
  e_rho: 1.7e-7                   # range variance = r^2 e_rho (std 0.041 % of r)  [ours, measured]
  e_beta: 5.4e-7                  # lateral variance = r e_beta (m^2 at r m; 0.73 mm std at 1 m) [ours, measured]
