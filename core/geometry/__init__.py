"""Geometry: marker board, KinectFusion tracking and fusion, point sampling, sphere fit."""
