"""The sensor pose at the arm's joints, by a kinematic model's forward kinematics."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem

from pbts_drake.core.kinematics import Irb120Kinematics


class SensorPose(LeafSystem):
    """The pose X_BS of the sensor frame at the arm's joints, by ``kinematics``' FK: with the
    physical kinematics (``MakeKinematics(config, physical=True)``), where the sensor really is.

    .. pydrake_system::

        name: SensorPose
        input_ports:
        - q
        output_ports:
        - X_BS
    """

    def __init__(self, kinematics: Irb120Kinematics):
        super().__init__()
        self._kinematics = kinematics
        self._q = self.DeclareVectorInputPort("q", len(kinematics.joint_names))
        self.DeclareAbstractOutputPort("X_BS", lambda: AbstractValue.Make(RigidTransform()), self._calc,
                                       {self.all_input_ports_ticket()})

    def _calc(self, context: Context, output: AbstractValue) -> None:
        output.set_value(self._kinematics.CalcSensorPose(self._q.Eval(context)))
