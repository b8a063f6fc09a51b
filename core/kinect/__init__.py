"""Kinect v1 driver: USB protocol, isochronous streams, frame assembly, decoding, emulator."""
