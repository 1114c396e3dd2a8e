"""Geometry, poses, kinematics, features, ground truth, files: what every layer uses."""
