"""Discrete PI controller on SE(3): the pose-based tactile servo law of the paper (eqs. 1, 9, 10)."""

from __future__ import annotations

from typing import Sequence

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import BasicVector, Context, DiscreteValues, LeafSystem, ValueProducer

from pbts_drake.core.features import Feature
from pbts_drake.core.pose import (
    mask_transform,
    pose6_to_si,
    pose_error_transform,
    to_transform,
    transform_to_vector,
    vector_to_transform,
)


def _pack(X: RigidTransform) -> np.ndarray:
    return np.concatenate([X.rotation().ToQuaternion().wxyz(), X.translation()])


def _unpack(packed: np.ndarray) -> RigidTransform:
    q = np.asarray(packed[:4])
    return RigidTransform(Quaternion(q / np.linalg.norm(q)), np.asarray(packed[4:7]))


#: The largest tilt (rad) of a start pose that counts as vertical.
_VERTICAL_TOLERANCE_RAD = 1e-6


def tilt_from_vertical(X_BS: RigidTransform) -> float:
    """The angle (rad) between the sensor's z-axis and B's z-axis: 0 for a sensor pointing straight down."""
    return float(np.arccos(np.clip(X_BS.rotation().matrix()[2, 2], -1.0, 1.0)))


def project_to_vertical(X_BS: RigidTransform) -> RigidTransform:
    """The vertical sensor pose nearest in heading: the same origin, the sensor pointing straight down
    (its z-axis along B's z) and its x-axis along the horizontal heading of the given one."""
    R = X_BS.rotation().matrix()
    yaw = np.arctan2(R[1, 0], R[0, 0])  # for R = Rz(g) Ry(b) Rx(a), the heading of x is g
    return RigidTransform(RotationMatrix.MakeZRotation(yaw), X_BS.translation())


class PiLaw:
    """The paper's PI law on the SE(3) pose error of a feature (eqs. 1, 9 and the anti-windup f),
    shared by the discrete and the velocity controllers: E of the estimate's predicted components,
    the integral clipped to the bounds, and U = K_P E + K_I I (6-vectors, m and rad, in S)."""

    def __init__(self, feature: Feature):
        self.free = feature.free.copy()  # the components the sensor may move in
        self._mask = feature.predicted & self.free
        self._X_FR = to_transform(feature.reference)
        self._kp = feature.kp.copy()
        self._ki = feature.ki.copy()
        self._bounds = pose6_to_si(feature.integral_bounds)

    def __call__(self, X_FS_estimated: RigidTransform, integral: np.ndarray,
                 weight: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """E, the integral after adding ``weight`` E to ``integral``, and U."""
        X_FS = mask_transform(X_FS_estimated, self._mask)
        error = np.where(self.free, transform_to_vector(pose_error_transform(X_FS, self._X_FR)), 0.0)
        integral = np.clip(integral + weight * error, -self._bounds, self._bounds)
        return error, integral, self._kp * error + self._ki * integral


class PbtsController(LeafSystem):
    """Pose-based tactile servo controller (discrete PI on the SE(3) pose error).

    At every ``period_sec`` it computes, with F_P_S the estimated sensor pose in the contact frame
    (only the feature's predicted components are used, the others are zero as in paper eq. 4/5)::

        E(t) = inverse(F_P_S(t)) * F_P_R                           (eq. 1)
        I(t) = clip(I(t-1) + E(t), -bounds, +bounds)               (anti-windup f)
        U(t) = K_P E(t) + K_I I(t)                                 (eq. 9, as 6-vectors)
        B_P_S_command = B_P_S_measured(t) * U(t)                   (eq. 10)

    E, I and U are 6-vectors (x, y, z [m]; roll, pitch, yaw [rad]) in the sensor frame; the gains
    are dimensionless, so they equal the paper's values in mm/deg.

    With ``feature.vertical`` (the paper's 2D mode for planar edges) the sensor is kept pointing
    straight down in B: the estimate's and the error's roll and pitch are dropped (their integrals
    stay zero), and eq. 10 starts from the measured pose projected to its yaw about B's z
    (:func:`project_to_vertical`), so the command is vertical and a tilt of the arm cannot
    accumulate. The start pose must then be vertical.

    .. pydrake_system::

        name: PbtsController
        input_ports:
        - X_FS_estimated
        - X_BS_measured
        - feature_index (with several features)
        output_ports:
        - X_BS_command
        - pose_error
        - control_correction
        - integrated_error

    Given several features (a :class:`~pbts_drake.servo.feature_switch.FeatureSwitch` picks one
    by ``feature_index``), it applies the active feature's law; the integral restarts from zero
    when the feature changes.

    State: discrete group 0 is the integrated error I (6), group 1 the held command pose, group 2
    the index of the feature I belongs to. The
    ``pose_error`` and ``control_correction`` outputs are E and U computed from the present inputs,
    i.e. what the next update applies (a logger sampling at the control period records them).
    """

    def __init__(self, feature: "Feature | Sequence[Feature]", period_sec: float, X_BS_initial: RigidTransform):
        super().__init__()
        features = (feature,) if isinstance(feature, Feature) else tuple(feature)
        if not period_sec > 0:
            raise ValueError(f"controller period must be positive, got {period_sec}")
        if any(f.vertical for f in features) and tilt_from_vertical(X_BS_initial) > _VERTICAL_TOLERANCE_RAD:
            raise ValueError(
                "the vertical mode needs a vertical start pose (the sensor pointing straight down, "
                f"alpha = beta = 0), got one tilted {np.degrees(tilt_from_vertical(X_BS_initial)):.3g} deg")
        self._features = features
        self._feature = features[0]
        self._period_sec = float(period_sec)
        self._pi_laws = [PiLaw(f) for f in features]

        self._estimate_port = self.DeclareAbstractInputPort("X_FS_estimated", AbstractValue.Make(RigidTransform()))
        self._measured_port = self.DeclareAbstractInputPort("X_BS_measured", AbstractValue.Make(RigidTransform()))
        self._feature_index_port = (self.DeclareVectorInputPort("feature_index", 1) if len(features) > 1 else None)

        self._integral_index = self.DeclareDiscreteState(6)
        self._command_index = self.DeclareDiscreteState(BasicVector(_pack(X_BS_initial)))
        self._active_index = self.DeclareDiscreteState(1)  # the feature the integral belongs to
        # E, the clipped integral and U from the present inputs: what the next update applies.
        self._law = self.DeclareCacheEntry(
            "control law", ValueProducer(allocate=lambda: AbstractValue.Make(np.zeros((3, 6))),
                                         calc=self._calc_law),
            {self.all_input_ports_ticket(), self.discrete_state_ticket(self._integral_index),
             self.discrete_state_ticket(self._active_index)})

        self.DeclareAbstractOutputPort(
            "X_BS_command",
            lambda: AbstractValue.Make(RigidTransform()),
            self._calc_command,
            prerequisites_of_calc={self.discrete_state_ticket(self._command_index)},
        )
        law_ticket = {self._law.ticket()}
        self.DeclareVectorOutputPort("pose_error", 6, lambda c, o: o.SetFromVector(self._law.Eval(c)[0]), law_ticket)
        self.DeclareVectorOutputPort("control_correction", 6,
                                     lambda c, o: o.SetFromVector(self._law.Eval(c)[2]), law_ticket)
        self.DeclareStateOutputPort("integrated_error", self._integral_index)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period_sec, 0.0, self._update)

    @property
    def feature(self) -> Feature:
        return self._feature

    @property
    def period_sec(self) -> float:
        return self._period_sec

    def reset_integral(self, context: Context) -> None:
        """Zeroes the integrated error (e.g. after re-establishing contact)."""
        context.SetDiscreteState(self._integral_index, np.zeros(6))

    def set_command(self, context: Context, X_BS: RigidTransform) -> None:
        """Sets the held command pose (e.g. the start pose before the first update)."""
        context.SetDiscreteState(self._command_index, _pack(X_BS))

    @property
    def features(self) -> tuple[Feature, ...]:
        """The features it servos on: one, or those a feature switch chooses among (``feature_index``)."""
        return self._features

    def active_feature_index(self, context: Context) -> int:
        """The feature the present inputs select (0 without a switch)."""
        if self._feature_index_port is None:
            return 0
        return int(round(self._feature_index_port.Eval(context)[0]))

    def _calc_law(self, context: Context, value: AbstractValue) -> None:
        index = self.active_feature_index(context)
        integral = context.get_discrete_state(self._integral_index).get_value()
        if index != int(context.get_discrete_state(self._active_index).get_value()[0]):
            integral = np.zeros(6)  # a new feature: its integral starts from zero
        value.set_value(np.array(self._pi_laws[index](self._estimate_port.Eval(context), integral)))

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        _, integral, correction = self._law.Eval(context)
        X_BS = self._measured_port.Eval(context)
        discrete_state.set_value(self._active_index, [self.active_feature_index(context)])
        if self._features[self.active_feature_index(context)].vertical:
            X_BS = project_to_vertical(X_BS)
        X_BS_command = X_BS @ vector_to_transform(correction)
        discrete_state.set_value(self._integral_index, integral)
        discrete_state.set_value(self._command_index, _pack(X_BS_command))

    def _calc_command(self, context: Context, output: AbstractValue) -> None:
        output.set_value(_unpack(context.get_discrete_state(self._command_index).get_value()))
