"""Teleoperation: operator sources, the VR-to-robot mapping and the teleop service."""
