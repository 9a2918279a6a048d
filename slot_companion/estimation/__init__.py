"""Object estimation: measurement model and FIM (3)-(6), object information filter (7), Kalman predictor."""
