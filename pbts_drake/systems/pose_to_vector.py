"""Turns a pose into the 6-vector that Drake's vector loggers record."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem

from pbts_drake.pose import transform_to_vector


class PoseToVector(LeafSystem):
    """RigidTransform -> (x, y, z [m]; roll, pitch, yaw [rad]), extrinsic xyz.

    .. pydrake_system::

        name: PoseToVector
        input_ports:
        - X
        output_ports:
        - vector
    """

    def __init__(self):
        super().__init__()
        self._input = self.DeclareAbstractInputPort("X", AbstractValue.Make(RigidTransform()))
        self.DeclareVectorOutputPort("vector", 6, self._calc)

    def _calc(self, context: Context, output) -> None:
        output.SetFromVector(transform_to_vector(self._input.Eval(context)))
