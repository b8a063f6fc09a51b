"""Sensor calibration: depth conversion, intrinsics, IR noise and response."""
