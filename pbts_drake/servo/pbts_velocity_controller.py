"""Velocity-based PBTS control: the paper's PI law as a twist, joint rates by differential IK."""

from __future__ import annotations

from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import (
    DifferentialInverseKinematicsParameters,
    DifferentialInverseKinematicsStatus,
    DoDifferentialInverseKinematics,
)
from pydrake.systems.framework import Context, DiscreteValues, LeafSystem

from pbts_drake.core.features import Feature
from pbts_drake.core.kinematics import Irb120Kinematics, UnreachablePoseError
from pbts_drake.core.pose import pose6_to_si, vector_to_transform
from pbts_drake.servo.pbts_controller import PiLaw


def twist_in_sensor_frame(correction: np.ndarray, time_constant_sec: float) -> np.ndarray:
    """The twist [w; v] (rad/s, m/s, in S) that makes the correction U (an SE(3) 6-vector in S,
    m and rad) in ``time_constant_sec``: U's rotation vector and translation over that time."""
    U = vector_to_transform(correction)
    angle_axis = U.rotation().ToAngleAxis()
    return np.concatenate([angle_axis.axis() * angle_axis.angle(), U.translation()]) / time_constant_sec


class PbtsVelocityController(LeafSystem):
    """Pose-based tactile servoing in velocity: the paper's PI law on the SE(3) pose error, applied
    as a twist of the sensor and mapped to joint rates by Drake's differential inverse kinematics.

    Every ``command_period_sec`` (the arm interface's rate) it computes, with E the pose error of
    the latest estimate (as :class:`~pbts_drake.servo.pbts_controller.PbtsController`) and T the
    ``time_constant_sec`` (the paper's 0.1 s control period by default, so that the gains keep
    their meaning)::

        I  <- clip(I + E h / T, -bounds, +bounds)
        U   = K_P E + K_I I                       (the discrete law's correction per T)
        V_S = U / T                               (a twist in S; the slide at ``speed_mm_s``)
        V  <- V + (R_BS V_S - V) h / tau           (smoothed over ``twist_smoothing_sec``)
        v   = DoDifferentialInverseKinematics(q, v, V, J(q))   (joint position, velocity and
                                                                 acceleration limits)
        q  <- q + v h,   X_BS_command = FK(q)

    q is the commanded joints, integrated from ``q_initial`` (as Drake's
    DifferentialInverseKinematicsIntegrator does): a dynamic arm that lags its command still gets
    the whole motion, and the tactile estimate closes the loop on where the sensor really is.

    ``speed_mm_s`` (optional) replaces the slide's speed: the reference's invariant components
    (the direction of exploration) move at that speed instead of K_P r / T. The command is a pose
    every tick, so any arm driver of the station contract follows it.

    .. pydrake_system::

        name: PbtsVelocityController
        input_ports:
        - X_FS_estimated
        output_ports:
        - X_BS_command
        - V_BS_command
        - pose_error
        - control_correction
        - integrated_error

    Where differential IK finds no motion (a joint at its limit, a singularity) the arm holds
    still; after ``time_constant_sec`` of that it raises
    :class:`~pbts_drake.core.kinematics.UnreachablePoseError` naming the joint nearest its limit.

    The smoothing spreads the step of each new estimate (a camera frame) over a few ticks, so
    that the joint accelerations it asks for stay within their limits.

    State: discrete group 0 is I (6), group 1 [q_command; v_command; stalled ticks] (13), group 2
    the commanded twist V_BS (6).
    ``pose_error`` and ``control_correction`` are E and U (m, rad) of the present inputs.
    """

    def __init__(self, feature: Feature, command_period_sec: float, kinematics: Irb120Kinematics,
                 q_initial: np.ndarray, *, time_constant_sec: float = 0.1, speed_mm_s: Optional[float] = None,
                 joint_acceleration_limit_rad_s2: float = 20.0, twist_smoothing_sec: float = 0.02):
        super().__init__()
        if not command_period_sec > 0 or not time_constant_sec > 0:
            raise ValueError(f"PbtsVelocityController: the command period ({command_period_sec}) and the time "
                             f"constant ({time_constant_sec}) must be positive")
        if feature.vertical:
            raise ValueError("the vertical mode is for the discrete controller; velocity control keeps all "
                             "the feature's components")
        if not twist_smoothing_sec >= 0:
            raise ValueError(f"PbtsVelocityController: twist_smoothing_sec must be >= 0, got {twist_smoothing_sec}")
        if speed_mm_s is not None and not speed_mm_s > 0:
            raise ValueError(f"PbtsVelocityController: speed_mm_s must be positive, got {speed_mm_s}")
        self._h = float(command_period_sec)
        self._T = float(time_constant_sec)
        self._smoothing = min(1.0, self._h / twist_smoothing_sec) if twist_smoothing_sec > 0 else 1.0
        self._kinematics = kinematics
        self._pi_law = PiLaw(feature)
        reference = pose6_to_si(feature.reference)
        slide = np.where(feature.invariant, reference, 0.0)
        self._slide_velocity = None  # the invariant components' velocity (m/s, rad/s), if set by the speed
        if speed_mm_s is not None:
            length = np.linalg.norm(slide[:3])
            if length == 0:
                raise ValueError("a speed needs a reference that slides (a non-zero invariant translation)")
            self._slide_velocity = np.where(feature.invariant, slide / length * speed_mm_s * 1e-3, 0.0)
        self._params = DifferentialInverseKinematicsParameters(6, 6)
        self._params.set_time_step(self._h)
        self._params.set_joint_position_limits((kinematics.position_lower_limits, kinematics.position_upper_limits))
        v_max = kinematics.velocity_limits
        self._params.set_joint_velocity_limits((-v_max, v_max))
        a_max = np.full(6, float(joint_acceleration_limit_rad_s2))
        self._params.set_joint_acceleration_limits((-a_max, a_max))
        self._params.set_nominal_joint_position(np.asarray(q_initial, dtype=float))
        self._params.set_joint_centering_gain(np.zeros((6, 6)))

        self._estimate_port = self.DeclareAbstractInputPort("X_FS_estimated", AbstractValue.Make(RigidTransform()))
        self._integral_index = self.DeclareDiscreteState(6)
        # [q_command; v_command; how many ticks in a row differential IK has found no motion]
        self._joint_index = self.DeclareDiscreteState(np.concatenate([q_initial, np.zeros(7)]))
        self._twist_index = self.DeclareDiscreteState(6)  # the commanded twist V_BS, smoothed
        joints = {self.discrete_state_ticket(self._joint_index)}
        self.DeclareAbstractOutputPort("X_BS_command", lambda: AbstractValue.Make(RigidTransform()),
                                       self._calc_command, joints)
        self.DeclareStateOutputPort("V_BS_command", self._twist_index)
        law = {self.all_input_ports_ticket(), self.discrete_state_ticket(self._integral_index)}
        self.DeclareVectorOutputPort("pose_error", 6, lambda c, o: o.SetFromVector(self._law(c)[0]), law)
        self.DeclareVectorOutputPort("control_correction", 6, lambda c, o: o.SetFromVector(self._law(c)[2]), law)
        self.DeclareStateOutputPort("integrated_error", self._integral_index)
        self.DeclarePeriodicDiscreteUpdateEvent(self._h, 0.0, self._update)

    @property
    def command_period_sec(self) -> float:
        return self._h

    def _law(self, context: Context) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """E, the integral after this tick and U (m, rad)."""
        return self._pi_law(self._estimate_port.Eval(context),
                            context.get_discrete_state(self._integral_index).get_value(), self._h / self._T)

    def _twist(self, correction: np.ndarray, q: np.ndarray) -> np.ndarray:
        """The commanded twist of S in B, [w; v] (rad/s, m/s)."""
        V_S = twist_in_sensor_frame(correction, self._T)
        if self._slide_velocity is not None:  # the slide's components at the set speed
            slides = self._slide_velocity[:3] != 0
            V_S[3:][slides] = self._slide_velocity[:3][slides]
        R_BS = self._kinematics.CalcSensorPose(q).rotation().matrix()
        return np.concatenate([R_BS @ V_S[:3], R_BS @ V_S[3:]])

    def _update(self, context: Context, discrete_state: DiscreteValues) -> None:
        _, integral, correction = self._law(context)
        state = context.get_discrete_state(self._joint_index).get_value()
        q, v_last, stalled = state[:6], state[6:12], state[12]
        V_BS = context.get_discrete_state(self._twist_index).get_value()
        V_BS = V_BS + self._smoothing * (self._twist(correction, q) - V_BS)
        result = DoDifferentialInverseKinematics(q, v_last, V_BS, self._kinematics.CalcJacobian(q), self._params)
        if result.status == DifferentialInverseKinematicsStatus.kSolutionFound and result.joint_velocities is not None:
            v, stalled = np.asarray(result.joint_velocities, dtype=float), 0
        else:  # hold still for now; for longer than the time constant, give up
            v, stalled = np.zeros(6), stalled + 1
            if stalled * self._h > self._T:
                raise UnreachablePoseError(self._stall_message(context, q, result.status))
        discrete_state.set_value(self._integral_index, integral)
        discrete_state.set_value(self._twist_index, V_BS)
        discrete_state.set_value(self._joint_index, np.concatenate([q + v * self._h, v, [stalled]]))

    def _stall_message(self, context: Context, q: np.ndarray, status) -> str:
        lower, upper = self._kinematics.position_lower_limits, self._kinematics.position_upper_limits
        margin = np.minimum(q - lower, upper - q)
        i = int(np.argmin(margin))
        near = (f"; {self._kinematics.joint_names[i]} is at {np.degrees(q[i]):.1f} deg, "
                f"{np.degrees(margin[i]):.1f} deg from its limit") if margin[i] < np.radians(5) else ""
        return (f"t = {context.get_time():.3f} s: differential IK found no joint velocity for the commanded twist "
                f"for {self._T:g} s ({status}){near}")

    def _calc_command(self, context: Context, output: AbstractValue) -> None:
        q_command = context.get_discrete_state(self._joint_index).get_value()[:6]
        output.set_value(self._kinematics.CalcSensorPose(q_command))
