"""The kinematic station's plant positions: the arm's joints and the moving objects' turntables."""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, Context, LeafSystem


class PlantPositions(LeafSystem):
    """The positions of the station's plant at time t: the arm's ``q_measured`` followed by each
    turntable's angle, ``speed_i t`` (rad), in the order the turntables' joints were added.

    .. pydrake_system::

        name: PlantPositions
        input_ports:
        - q_measured
        output_ports:
        - positions
    """

    def __init__(self, num_arm_joints: int, turntable_speeds_rad_s: list[float]):
        super().__init__()
        self._n = int(num_arm_joints)
        self._speeds = np.asarray(turntable_speeds_rad_s, dtype=float)
        self._q_port = self.DeclareVectorInputPort("q_measured", self._n)
        self.DeclareVectorOutputPort("positions", BasicVector(self._n + len(self._speeds)), self._calc,
                                     {self._q_port.ticket(), self.time_ticket()})

    def _calc(self, context: Context, output: BasicVector) -> None:
        output.SetFromVector(np.concatenate([self._q_port.Eval(context), self._speeds * context.get_time()]))
