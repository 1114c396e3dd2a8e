"""The paper's pose 6-vector and its conversion to Drake transforms.

At the user boundary (CLI, YAML, CSV, plots, network labels) a pose is the paper's 6-vector
``(x, y, z [mm]; alpha, beta, gamma [deg])`` with extrinsic-xyz Euler angles. Inside the diagram a
pose is a :class:`~pydrake.math.RigidTransform` in metres and radians. Drake's
``RollPitchYaw(alpha, beta, gamma)`` is exactly the paper's extrinsic xyz convention
(``Rz(gamma) Ry(beta) Rx(alpha)``), so the conversion is only a change of units.

This is the one module that converts between the two; everything else calls it.

Poses compose as transformations, never by subtraction: the pose error of paper eq. 1 is
``E = inverse(F_P_S) * F_P_R``.
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from pbts_drake.core.pose_vector import (  # noqa: F401
    COLUMN_SUFFIXES,
    COMPONENTS,
    PREDICTED_COMPONENTS,
    UNITS,
    as_pose6,
    format_pose6,
    mask_pose6,
    parse_pose6,
    predicted_mask,
)

#: Multiply a paper 6-vector by this to get SI units (m, rad).
_TO_SI = np.array([1e-3, 1e-3, 1e-3, np.pi / 180, np.pi / 180, np.pi / 180])


def pose6_to_si(pose6: Iterable[float]) -> np.ndarray:
    """Converts a paper 6-vector (mm, deg) to (m, rad) componentwise."""
    return as_pose6(pose6) * _TO_SI


def si_to_pose6(vector_si: Iterable[float]) -> np.ndarray:
    """Converts an (m, rad) 6-vector to the paper's (mm, deg) componentwise."""
    return np.asarray(vector_si, dtype=float) / _TO_SI


def vector_to_transform(vector_si: Sequence[float]) -> RigidTransform:
    """(x, y, z [m]; roll, pitch, yaw [rad]) extrinsic xyz -> RigidTransform."""
    v = np.asarray(vector_si, dtype=float)
    return RigidTransform(RollPitchYaw(v[3], v[4], v[5]), v[:3])


def transform_to_vector(X: RigidTransform) -> np.ndarray:
    """RigidTransform -> (x, y, z [m]; roll, pitch, yaw [rad]) extrinsic xyz."""
    rpy = RollPitchYaw(X.rotation())
    return np.concatenate([X.translation(), rpy.vector()])


def to_transform(pose6: Iterable[float]) -> RigidTransform:
    """Paper 6-vector (mm, deg, extrinsic xyz) -> RigidTransform (m, rad)."""
    return vector_to_transform(pose6_to_si(pose6))


def from_transform(X: RigidTransform) -> np.ndarray:
    """RigidTransform (m, rad) -> paper 6-vector (mm, deg, extrinsic xyz)."""
    return si_to_pose6(transform_to_vector(X))


def compose(*poses6: Iterable[float]) -> np.ndarray:
    """Composes poses left to right as transformations: ``compose(a, b) = a * b``."""
    X = RigidTransform()
    for pose6 in poses6:
        X = X @ to_transform(pose6)
    return from_transform(X)


def inverse(pose6: Iterable[float]) -> np.ndarray:
    """The inverse transformation of a pose 6-vector."""
    return from_transform(to_transform(pose6).inverse())


def pose_error_transform(X_FS: RigidTransform, X_FR: RigidTransform) -> RigidTransform:
    """Paper eq. 1 on transforms: ``S_E_R = inverse(F_P_S) * F_P_R``."""
    return X_FS.InvertAndCompose(X_FR)


def pose_error(sensor_pose6: Iterable[float], reference_pose6: Iterable[float]) -> np.ndarray:
    """Paper eq. 1 on 6-vectors: the reference pose seen from the sensor frame (mm, deg)."""
    return from_transform(pose_error_transform(to_transform(sensor_pose6), to_transform(reference_pose6)))


def mask_transform(X: RigidTransform, mask: Sequence[bool]) -> RigidTransform:
    """The transform whose 6-vector keeps only the components in ``mask`` (others zero)."""
    return vector_to_transform(np.where(np.asarray(mask, dtype=bool), transform_to_vector(X), 0.0))
