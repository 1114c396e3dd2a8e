"""A simulated IRC5 cabinet: MoveL-style straight-line Cartesian motion to commanded sensor poses."""

from __future__ import annotations

import dataclasses
import logging
from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, EventStatus, State

from pbts_drake.core.kinematics import Irb120Kinematics, UnreachablePoseError
from pbts_drake.core.shared_value import SharedWhenCopied
from pbts_drake.station.arm_driver import ArmDriverSystem

logger = logging.getLogger(__name__)

#: How close to the straight line a move's intermediate samples are solved (m, rad); its goal is
#: solved exactly (:data:`~pbts_drake.core.kinematics.POSITION_TOLERANCE_M`).
PATH_POSITION_TOLERANCE_M = 1e-6
PATH_ORIENTATION_TOLERANCE_RAD = 1e-5


@dataclasses.dataclass(frozen=True)
class _Motion(SharedWhenCopied):
    """The straight-line segment being executed (an abstract state value).

    Immutable (it holds its own copies of the poses), so Drake's state copies share it instead
    of deep-copying it on every tick."""

    X_start: RigidTransform
    X_goal: RigidTransform
    t_start: float
    duration: float
    q_start: np.ndarray  # the joints at X_start
    q_goal: np.ndarray  # the joints at X_goal (solved when the move starts)

    def __post_init__(self):
        object.__setattr__(self, "X_start", RigidTransform(self.X_start))
        object.__setattr__(self, "X_goal", RigidTransform(self.X_goal))
        for name in ("q_start", "q_goal"):
            q = np.array(getattr(self, name), dtype=float)
            q.flags.writeable = False
            object.__setattr__(self, name, q)

    def reaches_goal_by(self, t: float) -> bool:
        return t >= self.t_start + self.duration

    def progress(self, t: float) -> float:
        """The fraction of the segment done at t (0..1)."""
        return 1.0 if self.duration <= 0 else min(max((t - self.t_start) / self.duration, 0.0), 1.0)

    def joints_guess(self, t: float) -> np.ndarray:
        """The joints interpolated linearly between the segment's ends: close to the IK solution
        of ``pose_at(t)`` on a short segment."""
        return self.q_start + self.progress(t) * (self.q_goal - self.q_start)

    def pose_at(self, t: float) -> RigidTransform:
        s = self.progress(t)
        p = (1 - s) * self.X_start.translation() + s * self.X_goal.translation()
        R = self.X_start.rotation().ToQuaternion().slerp(s, self.X_goal.rotation().ToQuaternion())
        return RigidTransform(R, p)


def _same_pose(a: RigidTransform, b: RigidTransform) -> bool:
    return a.IsNearlyEqualTo(b, 1e-12)


class Irb120SimArm(ArmDriverSystem):
    """Moves the arm's joints as the IRC5 does for a MoveL to each new ``X_BS_command``.

    Every ``interpolation_period_sec`` the driver checks the command; a new one starts a
    straight-line segment (linear in position, slerp in orientation) from the current sensor pose,
    timed by the TCP and angular speeds and stretched where a joint would exceed its speed limit.
    Each tick at time t it solves IK for the pose the segment reaches at t + h and holds that joint
    command until the next tick (the interpolator leads the servo by one sample), so the pose read
    at a control instant is where the arm is then.
    The target is solved first: an unreachable target (or a joint-limit violation on the way)
    faults the driver and raises :class:`~pbts_drake.core.kinematics.UnreachablePoseError`; the arm
    holds still.

    Kinematic (``measured_from_plant`` false): the joints are the command. Dynamic: a
    MultibodyPlant tracks ``q_command``/``v_command`` and its state comes back on
    ``joint_state_measured`` (12: q, v), which ``q_measured`` reports.

    .. pydrake_system::

        name: Irb120SimArm
        input_ports:
        - X_BS_command
        - joint_state_measured (dynamic only)
        output_ports:
        - q_measured
        - X_BS_measured
        - status
        - q_command
        - v_command
        - X_BS_goal

    State: discrete group 0 is [q_command; v_command] (12); abstract state is the active segment
    and whether the run has warned that a move outlasts ``control_period_sec``.
    """

    def __init__(self, kinematics: Irb120Kinematics, q_initial: np.ndarray, *, tcp_speed: float,
                 angular_speed: float, interpolation_period_sec: float,
                 control_period_sec: Optional[float] = None, measured_from_plant: bool = False):
        q_initial = np.asarray(q_initial, dtype=float)
        X_initial = kinematics.CalcSensorPose(q_initial)
        super().__init__(kinematics, X_initial)
        self._tcp_speed = float(tcp_speed)
        self._angular_speed = float(angular_speed)
        self._h = float(interpolation_period_sec)
        self._control_period = control_period_sec
        self._state_index = self.DeclareDiscreteState(np.concatenate([q_initial, np.zeros(6)]))
        self._motion_index = self.DeclareAbstractState(
            AbstractValue.Make(_Motion(X_initial, X_initial, 0.0, 0.0, q_initial, q_initial)))
        # Whether this run has warned that a move outlasts the control period (once a run).
        self._warned_slow_index = self.DeclareAbstractState(AbstractValue.Make(False))
        if measured_from_plant:
            plant_state = self.DeclareVectorInputPort("joint_state_measured", 12)
            self._DeclareMeasuredOutputs(lambda c: plant_state.Eval(c)[:6], {plant_state.ticket()})
        else:
            self._DeclareMeasuredOutputs(self._q, {self.xd_ticket()})
        self.DeclareVectorOutputPort("q_command", 6, self._calc_q, {self.xd_ticket()})
        self.DeclareVectorOutputPort("v_command", 6, self._calc_v, {self.xd_ticket()})
        self.DeclareAbstractOutputPort("X_BS_goal", lambda: AbstractValue.Make(RigidTransform()),
                                       self._calc_goal, {self.all_state_ticket()})
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._h, 0.0, self._tick)

    def SetJointPositions(self, context: Context, q: np.ndarray) -> None:
        """Places the arm at q (rad) at rest, with no motion pending."""
        q = np.asarray(q, dtype=float)
        problem = self._kinematics.CheckLimits(q)
        if problem:
            raise UnreachablePoseError(f"initial joint angles: {problem}")
        context.SetDiscreteState(self._state_index, np.concatenate([q, np.zeros(6)]))
        X = self._kinematics.CalcSensorPose(q)
        context.SetAbstractState(self._motion_index, _Motion(X, X, context.get_time(), 0.0, q, q))

    def _duration(self, X_from: RigidTransform, X_to: RigidTransform, q_from: np.ndarray,
                  q_to: np.ndarray) -> tuple[float, str]:
        """The move's duration and what limits it."""
        distance = np.linalg.norm(X_to.translation() - X_from.translation())
        angle = (X_from.rotation().inverse() @ X_to.rotation()).ToAngleAxis().angle()
        candidates = [(distance / self._tcp_speed, "the TCP speed"), (angle / self._angular_speed, "the angular speed")]
        # The IRC5 slows a move down where an axis would exceed its speed limit (e.g. near a
        # wrist singularity, where joints 4 and 6 swing fast for a small Cartesian step).
        joint_times = np.abs(q_to - q_from) / self._kinematics.velocity_limits
        j = int(np.argmax(joint_times))
        candidates.append((float(joint_times[j]), f"the speed limit of {self._kinematics.joint_names[j]}"))
        return max(candidates)

    def _tick(self, context: Context, state: State) -> Optional[EventStatus]:
        self._check_not_faulted()
        t = context.get_time()
        qv = context.get_discrete_state(self._state_index).get_value()
        q = qv[:6]
        motion: _Motion = context.get_abstract_state(self._motion_index).get_value()
        X_command = self._command_port.Eval(context)
        new_move = not _same_pose(X_command, motion.X_goal)
        if new_move:
            X_command = RigidTransform(X_command)  # a copy, not the port's cache
            X_now = self._kinematics.CalcSensorPose(q)
            try:
                q_goal = self._kinematics.Solve(X_command, q)  # before anything moves
            except UnreachablePoseError as e:
                self._fail(e)
            duration, limited_by = self._duration(X_now, X_command, q, q_goal)
            budget = None if self._control_period is None else self._control_period - self._h
            if budget is not None and duration > budget and not context.get_abstract_state(
                    self._warned_slow_index).get_value():
                logger.warning("at t = %.2f s a move takes %.3f s (limited by %s), longer than the %.3f s "
                               "left in the control period: the arm lags its commands", t, duration,
                               limited_by, budget)
                state.get_mutable_abstract_state(self._warned_slow_index).set_value(True)
            motion = _Motion(X_now, X_command, t, duration, q, q_goal)
            state.get_mutable_abstract_state(self._motion_index).set_value(motion)
        if motion.reaches_goal_by(t):  # q is already on the goal: come to rest
            if qv[6:].any():
                state.get_mutable_discrete_state(self._state_index).set_value(np.concatenate([q, np.zeros(6)]))
            elif not new_move:
                return EventStatus.DidNothing()  # at rest on the goal: the simulator keeps the state as it is
            return None
        # The last sample of a move is its goal, solved already; the others are refined from the
        # joints interpolated between the ends (within a micron of the line), or solved afresh.
        if motion.reaches_goal_by(t + self._h):
            q_next = motion.q_goal
        else:
            X_next = motion.pose_at(t + self._h)
            q_next = self._kinematics.Refine(X_next, motion.joints_guess(t + self._h), PATH_POSITION_TOLERANCE_M,
                                             PATH_ORIENTATION_TOLERANCE_RAD)
            if q_next is None:
                try:
                    q_next = self._kinematics.Solve(X_next, q)
                except UnreachablePoseError as e:
                    self._fail(e)
        state.get_mutable_discrete_state(self._state_index).set_value(np.concatenate([q_next, (q_next - q) / self._h]))

    def _q(self, context: Context) -> np.ndarray:
        return context.get_discrete_state(self._state_index).get_value()[:6]

    def _calc_q(self, context: Context, output) -> None:
        output.SetFromVector(self._q(context))

    def _calc_v(self, context: Context, output) -> None:
        output.SetFromVector(context.get_discrete_state(self._state_index).get_value()[6:])

    def _calc_goal(self, context: Context, output: AbstractValue) -> None:
        output.set_value(context.get_abstract_state(self._motion_index).get_value().X_goal)
