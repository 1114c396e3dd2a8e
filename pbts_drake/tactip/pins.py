"""The TacTip's marker pins: concentric hexagonal rings on the hemispherical dome.

Pins are counted as on a hexagonal lattice, a centre pin and rings of 6 k pins (k = 1..rings:
127 pins for six rings), and laid on the dome as the real sensor's are: ring k at the polar angle
``max_polar_angle * k / rings`` from the sensor axis, its 6 k pins evenly spaced in azimuth (every
other ring turned by half a spacing, as the hexagonal packing alternates). Directions are unit
vectors from the dome centre C, in the sensor frame S (apex at the origin, z into the sensor, so
the apex direction is -z).
"""

from __future__ import annotations

import numpy as np


def hex_lattice(rings: int) -> np.ndarray:
    """(N, 2) points of a unit-spaced hexagonal lattice: the centre, then rings of 6 k points."""
    points = [np.zeros(2)]
    corners = [np.array([np.cos(a), np.sin(a)]) for a in np.radians(np.arange(0, 360, 60))]
    for k in range(1, rings + 1):
        for side in range(6):
            start, end = k * corners[side], k * corners[(side + 1) % 6]
            for step in range(k):
                points.append(start + (end - start) * step / k)
    return np.array(points)


def pin_directions(rings: int, max_polar_angle: float) -> np.ndarray:
    """(N, 3) unit directions from the dome centre to each pin's skin point, in S."""
    polar, azimuth = [0.0], [0.0]
    for k in range(1, rings + 1):
        offset = 0.0 if k % 2 else np.pi / (6 * k)
        for j in range(6 * k):
            polar.append(max_polar_angle * k / rings)
            azimuth.append(offset + 2 * np.pi * j / (6 * k))
    polar, azimuth = np.array(polar), np.array(azimuth)
    return np.column_stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), -np.cos(polar)])


def tangent_frames(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents (N, 3) at each direction: along the polar and the azimuthal angle."""
    z = np.array([0.0, 0.0, 1.0])
    azimuthal = np.cross(z, directions)
    norm = np.linalg.norm(azimuthal, axis=1)
    azimuthal[norm < 1e-9] = [0.0, 1.0, 0.0]  # the centre pin: any tangent pair
    azimuthal /= np.linalg.norm(azimuthal, axis=1, keepdims=True)
    polar = np.cross(azimuthal, directions)
    return polar / np.linalg.norm(polar, axis=1, keepdims=True), azimuthal
