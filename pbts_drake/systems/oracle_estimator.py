"""The oracle pose estimator: ground truth seen through what a tactile image can tell."""

from __future__ import annotations

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem

from pbts_drake.features import Feature
from pbts_drake.pose import mask_transform


class OracleEstimator(LeafSystem):
    """Passes the true F_P_S on, keeping only the feature's predicted components (others zero).

    It stands where PoseNet will, so the loop is closed on exactly the information an ideal
    estimator could extract from a tactile image (paper eqs. 4, 5).

    .. pydrake_system::

        name: OracleEstimator
        input_ports:
        - X_FS_true
        output_ports:
        - X_FS_estimated
    """

    def __init__(self, feature: Feature):
        super().__init__()
        self._mask = feature.predicted.copy()
        self._true_port = self.DeclareAbstractInputPort("X_FS_true", AbstractValue.Make(RigidTransform()))
        self.DeclareAbstractOutputPort("X_FS_estimated", lambda: AbstractValue.Make(RigidTransform()), self._calc)

    def _calc(self, context: Context, output: AbstractValue) -> None:
        output.set_value(mask_transform(self._true_port.Eval(context), self._mask))
