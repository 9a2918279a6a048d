# Range-bearing noise of the bundled SITL camera with the colour-blob detector, as measured by
# tests/test_object_detector.py (NEES) on rendered frames at 1-4 m (1195 detections, render seed 100).
# Its error is nearly constant in range (a 1.3-1.6 mm range bias toward the camera, from the
# rasterization of the top face), which the paper's V form (6) cannot follow: it is optimistic at
# 1-2 m (NEES ~7) and pessimistic at 3-4 m (NEES ~2), right on average.
# Use: slot-companion ... --config config/sensor_sitl_colour.yaml
perception:
  detector: colour
sensor_model:
  e_rho: 6.2e-7                   # range variance = r^2 e_rho  [ours, measured]
  e_beta: 5.8e-7                  # lateral variance = r e_beta (m^2 at r m) [ours, measured]
