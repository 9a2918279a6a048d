# Range-bearing noise of the SITL camera + detector, measured by `slot-companion eval calibrate --scenario lab_ellipse --seeds 3 --views 300 --out slot_companion/config/sitl_sensor.yaml`
# on 345 views (fit) of scenario lab_ellipse; hold-out NEES 3.23 over 344 views
# (95 % band 2.75-3.26). It includes the autopilot's attitude error, as the filter sees it;
# the detector alone: e_rho 2.31e-06, e_beta 8.49e-07.
sensor_model:
  e_rho: 1.985e-06                 # range variance = r^2 e_rho [measured: see above]
  e_beta: 0.0003212                # lateral variance = r e_beta (m^2 at r m) [measured]
