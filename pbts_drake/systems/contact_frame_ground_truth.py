"""Ground-truth sensor pose in the contact frame, from SceneGraph queries on the object."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import QueryObject
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem, ValueProducer

from pbts_drake.ground_truth import EdgeGroundTruth, NoGroundTruth, SurfaceGroundTruth
from pbts_drake.pose import format_pose6, from_transform, transform_to_vector


class ContactFrameGroundTruth(LeafSystem):
    """The true F_P_S of the sensor at ``X_BS_measured`` on the object's surface or edge.

    ``X_FS_true`` raises :class:`~pbts_drake.ground_truth.NoGroundTruth` where the geometry does not
    define the contact frame; ``X_FS_true_vector`` (x, y, z [m]; roll, pitch, yaw [rad]) is NaN
    there instead, for logging. ``X_BF_true`` is the contact frame itself.

    .. pydrake_system::

        name: ContactFrameGroundTruth
        input_ports:
        - query_object
        - X_BS_measured
        output_ports:
        - X_FS_true
        - X_FS_true_vector
        - X_BF_true
    """

    def __init__(self, ground_truth: "SurfaceGroundTruth | EdgeGroundTruth"):
        super().__init__()
        self._ground_truth = ground_truth
        self._query_port = self.DeclareAbstractInputPort("query_object", AbstractValue.Make(QueryObject()))
        self._pose_port = self.DeclareAbstractInputPort("X_BS_measured", AbstractValue.Make(RigidTransform()))
        frame_cache = self.DeclareCacheEntry(
            "contact frame", ValueProducer(allocate=lambda: AbstractValue.Make([None, None]),
                                           calc=self._calc_frame_cache),
            {self.all_input_ports_ticket()})
        self._frame_cache = frame_cache
        self.DeclareAbstractOutputPort("X_FS_true", lambda: AbstractValue.Make(RigidTransform()),
                                       self._calc_X_FS, {frame_cache.ticket()})
        self.DeclareVectorOutputPort("X_FS_true_vector", 6, self._calc_vector, {frame_cache.ticket()})
        self.DeclareAbstractOutputPort("X_BF_true", lambda: AbstractValue.Make(RigidTransform()),
                                       self._calc_X_BF, {frame_cache.ticket()})

    def _calc_frame_cache(self, context: Context, value: AbstractValue) -> None:
        X_BS = RigidTransform(self._pose_port.Eval(context))  # a copy, not the port's cache
        X_BF = self._ground_truth.CalcContactFrame(self._query_port.Eval(context), X_BS)
        value.set_value([X_BF, X_BS])

    def _frames(self, context: Context):
        return self._frame_cache.Eval(context)

    def _require(self, context: Context):
        X_BF, X_BS = self._frames(context)
        if X_BF is None:
            raise NoGroundTruth(f"no contact frame is defined for the sensor at "
                                f"{format_pose6(from_transform(X_BS), 1)} (mm, deg, in B)")
        return X_BF, X_BS

    def _calc_X_FS(self, context: Context, output: AbstractValue) -> None:
        X_BF, X_BS = self._require(context)
        output.set_value(X_BF.InvertAndCompose(X_BS))

    def _calc_X_BF(self, context: Context, output: AbstractValue) -> None:
        output.set_value(self._require(context)[0])

    def _calc_vector(self, context: Context, output) -> None:
        X_BF, X_BS = self._frames(context)
        output.SetFromVector(np.full(6, np.nan) if X_BF is None else transform_to_vector(X_BF.InvertAndCompose(X_BS)))
