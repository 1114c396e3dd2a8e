"""The oracle pose estimator: ground truth seen through what a tactile image can tell."""

from __future__ import annotations

import logging
from typing import Optional

from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, Context, DiscreteValues, LeafSystem

from pbts_drake.core.contact_frame_ground_truth import IsDefined
from pbts_drake.core.features import Feature
from pbts_drake.core.pose import mask_pose6, mask_transform, pose6_to_si, transform_to_vector, vector_to_transform

logger = logging.getLogger(__name__)


class OracleEstimator(LeafSystem):
    """Passes the true F_P_S on, keeping only the feature's predicted components (others zero).

    It stands where PoseNet will, so the loop is closed on exactly the information an ideal
    estimator could extract from a tactile image (paper eqs. 4, 5).

    Where the ground truth is undefined (``X_FS_true`` is NaN, see
    :class:`~pbts_drake.core.contact_frame_ground_truth.ContactFrameGroundTruth`) it acts as a
    sensor dropout: it holds the last defined estimate, so that the run goes on. Before any
    defined estimate it gives the feature's reference (masked), i.e. "on target": the controller
    then corrects nothing it would have estimated and only moves the sensor on along the feature,
    rather than driving it by the whole reference from an invented pose.

    The last defined estimate is latched every ``period_sec`` (the rate at which the estimate is
    read, e.g. the controller's period), or at every simulator step if that is None (each step
    then evaluates the ground truth).

    .. pydrake_system::

        name: OracleEstimator
        input_ports:
        - X_FS_true
        output_ports:
        - X_FS_estimated

    State: one discrete group, the last defined estimate as a 6-vector (x, y, z [m]; roll, pitch,
    yaw [rad]), initially the masked reference.
    """

    def __init__(self, feature: Feature, period_sec: Optional[float] = None):
        super().__init__()
        self._mask = feature.predicted.copy()
        self._true_port = self.DeclareAbstractInputPort("X_FS_true", AbstractValue.Make(RigidTransform()))
        on_target = pose6_to_si(mask_pose6(feature.reference, self._mask))
        self._held_index = self.DeclareDiscreteState(BasicVector(on_target))
        self.DeclareAbstractOutputPort("X_FS_estimated", lambda: AbstractValue.Make(RigidTransform()), self._calc,
                                       {self.all_input_ports_ticket(), self.discrete_state_ticket(self._held_index)})
        if period_sec is None:
            self.DeclarePerStepDiscreteUpdateEvent(self._latch)
        else:
            if not period_sec > 0:
                raise ValueError(f"oracle latch period must be positive, got {period_sec}")
            self.DeclarePeriodicDiscreteUpdateEvent(float(period_sec), 0.0, self._latch)

    def _calc(self, context: Context, output: AbstractValue) -> None:
        X_FS_true = self._true_port.Eval(context)
        if IsDefined(X_FS_true):
            output.set_value(mask_transform(X_FS_true, self._mask))
        else:
            output.set_value(vector_to_transform(context.get_discrete_state(self._held_index).get_value()))

    def _latch(self, context: Context, discrete_state: DiscreteValues) -> None:
        X_FS_true = self._true_port.Eval(context)
        if IsDefined(X_FS_true):
            discrete_state.get_mutable_vector(self._held_index).SetFromVector(
                transform_to_vector(mask_transform(X_FS_true, self._mask)))
        else:
            logger.debug("no ground truth at t = %.3f s: the oracle holds its last estimate", context.get_time())
