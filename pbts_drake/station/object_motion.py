"""The kinematic station's plant positions: the arm's joints and the moving objects' joints."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from pydrake.systems.framework import BasicVector, Context, LeafSystem


class PlantPositions(LeafSystem):
    """The positions of the station's plant at time t: the arm's ``q_measured`` at
    ``arm_indices``, and each moving object's joint i (a turntable's or a twist's revolute or
    prismatic joint) at ``motion_indices[i]``, at ``rate_i t`` (rad or m).

    .. pydrake_system::

        name: PlantPositions
        input_ports:
        - q_measured
        output_ports:
        - positions
    """

    def __init__(self, num_positions: int, arm_indices: Sequence[int], motion_indices: Sequence[int],
                 rates: Sequence[float]):
        super().__init__()
        self._arm_indices = np.asarray(arm_indices, dtype=int)
        self._motion_indices = np.asarray(motion_indices, dtype=int)
        self._rates = np.asarray(rates, dtype=float)
        self._n = int(num_positions)
        self._q_port = self.DeclareVectorInputPort("q_measured", len(self._arm_indices))
        self.DeclareVectorOutputPort("positions", BasicVector(self._n), self._calc,
                                     {self._q_port.ticket(), self.time_ticket()})

    def _calc(self, context: Context, output: BasicVector) -> None:
        q = np.zeros(self._n)
        q[self._arm_indices] = self._q_port.Eval(context)
        q[self._motion_indices] = self._rates * context.get_time()
        output.SetFromVector(q)
