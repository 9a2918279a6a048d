"""Bundled SITL: quadrotor + gimbal flight model, PX4-like autopilot over MAVLink, moving object,
rendered RGB-D camera. Never imports slot_companion."""

__version__ = "0.1.0"
