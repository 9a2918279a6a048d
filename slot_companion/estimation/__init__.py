"""Measurement model and FIM, object information filter, Kalman predictor, visual odometry."""
