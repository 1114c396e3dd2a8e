"""Ground-truth sensor pose in the contact frame, from SceneGraph queries on the object."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import QueryObject
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import BasicVector, Context, LeafSystem, ValueProducer

from pbts_drake.core.ground_truth import EdgeGroundTruth, SurfaceGroundTruth
from pbts_drake.core.pose import transform_to_vector


def UndefinedTransform() -> RigidTransform:
    """The transform every entry of whose rotation and translation is NaN: "no ground truth"."""
    return RigidTransform(RotationMatrix(np.full((3, 3), np.nan)), np.full(3, np.nan))


def IsDefined(X: RigidTransform) -> bool:
    """False for :func:`UndefinedTransform` (any NaN), True for a real transform."""
    return not np.isnan(X.GetAsMatrix34()).any()


class ContactFrameGroundTruth(LeafSystem):
    """The true F_P_S of the sensor at ``X_BS_true`` (where it really is) on the object's surface or edge.

    The ground truth is for evaluation: it never stops a run. Where the geometry does not define
    the contact frame (see :mod:`pbts_drake.core.ground_truth`: e.g. the sensor far in over an edge
    object's top), ``ground_truth_defined`` is 0 (else 1), ``X_FS_true`` and ``X_BF_true`` are
    :func:`UndefinedTransform` (all NaN; test with :func:`IsDefined`) and ``X_FS_true_vector``
    (x, y, z [m]; roll, pitch, yaw [rad]) is NaN. ``X_BF_true`` is the contact frame itself.

    .. pydrake_system::

        name: ContactFrameGroundTruth
        input_ports:
        - query_object
        - X_BS_true
        output_ports:
        - X_FS_true
        - X_FS_true_vector
        - X_BF_true
        - ground_truth_defined
    """

    def __init__(self, ground_truth: "SurfaceGroundTruth | EdgeGroundTruth"):
        super().__init__()
        self._ground_truth = ground_truth
        self._query_port = self.DeclareAbstractInputPort("query_object", AbstractValue.Make(QueryObject()))
        self._pose_port = self.DeclareAbstractInputPort("X_BS_true", AbstractValue.Make(RigidTransform()))
        # [X_BF, X_FS], each UndefinedTransform() where there is no contact frame.
        frame_cache = self.DeclareCacheEntry(
            "contact frame", ValueProducer(allocate=lambda: AbstractValue.Make([RigidTransform(), RigidTransform()]),
                                           calc=self._calc_frame_cache),
            {self.all_input_ports_ticket()})
        self._frame_cache = frame_cache
        self.DeclareAbstractOutputPort("X_FS_true", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._frame_cache.Eval(c)[1]), {frame_cache.ticket()})
        self.DeclareVectorOutputPort("X_FS_true_vector", 6, self._calc_vector, {frame_cache.ticket()})
        self.DeclareAbstractOutputPort("X_BF_true", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._frame_cache.Eval(c)[0]), {frame_cache.ticket()})
        self.DeclareVectorOutputPort("ground_truth_defined", BasicVector(1), self._calc_defined, {frame_cache.ticket()})

    def _calc_frame_cache(self, context: Context, value: AbstractValue) -> None:
        X_BS = self._pose_port.Eval(context)
        X_BF = self._ground_truth.CalcContactFrame(self._query_port.Eval(context), X_BS)
        if X_BF is None:
            value.set_value([UndefinedTransform(), UndefinedTransform()])
        else:
            value.set_value([X_BF, X_BF.InvertAndCompose(X_BS)])

    def _calc_vector(self, context: Context, output: BasicVector) -> None:
        X_FS = self._frame_cache.Eval(context)[1]
        output.SetFromVector(transform_to_vector(X_FS) if IsDefined(X_FS) else np.full(6, np.nan))

    def _calc_defined(self, context: Context, output: BasicVector) -> None:
        output.SetAtIndex(0, float(IsDefined(self._frame_cache.Eval(context)[1])))
