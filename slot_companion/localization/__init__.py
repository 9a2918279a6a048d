"""Own-pose estimation: RGB-D visual odometry and the state-source selection (autopilot or vision)."""
