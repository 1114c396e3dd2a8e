"""Forward kinematics of the sensor frame S from the arm's joint angles."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem

from pbts_drake.kinematics import Irb120Kinematics


class SensorPoseFromJoints(LeafSystem):
    """Computes X_BS, the TacTip frame S in the robot base B, from measured joint angles.

    .. pydrake_system::

        name: SensorPoseFromJoints
        input_ports:
        - q_measured
        output_ports:
        - X_BS_measured
    """

    def __init__(self, kinematics: Irb120Kinematics):
        super().__init__()
        self._kinematics = kinematics
        self._q_port = self.DeclareVectorInputPort("q_measured", 6)
        self.DeclareAbstractOutputPort("X_BS_measured", lambda: AbstractValue.Make(RigidTransform()), self._calc)

    def _calc(self, context: Context, output: AbstractValue) -> None:
        output.set_value(self._kinematics.CalcSensorPose(self._q_port.Eval(context)))
