"""Lighting: mirror-ball environment capture and RGB white calibration."""
