"""The arm-driver contract: the ports every IRB 120 driver has, whatever moves the arm.

Every driver (the simulated IRC5, RAPID, LCM) derives from :class:`ArmDriverSystem` and so has

- input ``X_BS_command`` (RigidTransform): the commanded sensor pose S in the base frame B;
- output ``q_measured`` (6, rad): the arm's joints as measured (or simulated);
- output ``X_BS_measured`` (RigidTransform): the sensor pose of ``q_measured`` (the model's FK);
- output ``status`` (:class:`ArmStatus`): whether the driver has faulted, and why.

Every joint reading a driver takes from the arm passes :meth:`ArmDriverSystem._CheckedJoints`
before it reaches the state or the kinematics: non-finite joints, or joints past the model's limits
by more than encoder noise, fault the driver. A driver whose arm acknowledges a finished move (the
RAPID driver) also passes the reading back through :meth:`ArmDriverSystem._CheckReadBack`: the FK of
the joints read after the move must lie within the arm's repeatability of the move's target, so
a reading that contradicts the move (offset or frozen encoders, a confused server) faults the
driver instead of steering the next command.

Every real driver holds its commands to one :class:`~pbts_drake.station.config.SafetyLimits`,
checked here alone, before anything is sent: :meth:`ArmDriverSystem.CheckCommand` refuses a command
outside the workspace box, one stepping too far from the measured pose or from the last commanded
one, and one whose IK solution comes within the joint margin of a joint limit, naming the limit.

A driver that refuses a command, loses the arm or reads a broken measurement records the fault
(``status``, :attr:`fault`), sends nothing more and raises out of the simulator, so the run stops where it is and keeps what it
recorded. The fault lives in the system, not the context: it is the link to a robot that is
faulted, and a new context does not mend it (:meth:`Reset` does, once the cause is dealt with).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem

from pbts_drake.core.kinematics import Irb120Kinematics, UnreachablePoseError
from pbts_drake.core.pose import format_pose6, from_transform
from pbts_drake.station.config import SafetyLimits

logger = logging.getLogger(__name__)

ARM_DRIVER_INPUT_PORTS = ("X_BS_command",)
ARM_DRIVER_OUTPUT_PORTS = ("X_BS_measured", "q_measured", "status")
#: How far past a joint limit a measured joint may read (encoder noise) before it is refused.
MEASURED_LIMIT_TOLERANCE_RAD = float(np.radians(0.5))


@dataclass(frozen=True)
class ArmStatus:
    """What a driver reports beside its measurements: ``faulted`` and the fault's ``message``."""

    faulted: bool = False
    message: str = ""


class ArmDriverError(RuntimeError):
    """A driver refused a command or lost the arm; it sends nothing more."""


class ArmDriverSystem(LeafSystem):
    """The contract's ports and fault bookkeeping, shared by every arm driver."""

    #: The error a fault found by this class raises (a driver may name its own subclass).
    fault_error: type[ArmDriverError] = ArmDriverError
    #: The error a command refused by :meth:`CheckCommand` raises (None: :attr:`fault_error`).
    refusal_error: Optional[type[ArmDriverError]] = None

    def __init__(self, kinematics: Irb120Kinematics, X_BS_initial: RigidTransform,
                 safety: Optional[SafetyLimits] = None):
        """``safety``: the limits :meth:`CheckCommand` holds commands to (a real arm's driver);
        None for a driver that checks none (the simulated arm)."""
        super().__init__()
        self._kinematics = kinematics
        self._fault: Optional[str] = None
        if safety is not None:
            safety.validate()
            span = kinematics.position_upper_limits - kinematics.position_lower_limits
            if not np.all(span > 2 * np.radians(safety.joint_margin_deg)):
                i = int(np.argmin(span))
                raise ValueError(f"joint_margin_deg {safety.joint_margin_deg:g} leaves no room for "
                                 f"{kinematics.joint_names[i]}, whose range is {np.degrees(span[i]):.1f} deg")
        self._safety = safety
        self._command_port = self.DeclareAbstractInputPort("X_BS_command", AbstractValue.Make(X_BS_initial))

    def _DeclareMeasuredOutputs(self, q_measured: Callable[[Context], np.ndarray], prerequisites: set) -> None:
        """Declares ``q_measured``, ``X_BS_measured`` (its FK) and ``status``."""
        self.DeclareVectorOutputPort("q_measured", 6, lambda c, o: o.SetFromVector(q_measured(c)), prerequisites)
        self.DeclareAbstractOutputPort(
            "X_BS_measured", lambda: AbstractValue.Make(RigidTransform()),
            lambda c, o: o.set_value(self._kinematics.CalcSensorPose(q_measured(c))), prerequisites)
        # The fault is the system's, not the context's: the port is computed afresh each time.
        status = self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(ArmStatus()),
                                                lambda c, o: o.set_value(self.status), {self.nothing_ticket()})
        status.disable_caching_by_default()

    @property
    def kinematics(self) -> Irb120Kinematics:
        return self._kinematics

    @property
    def safety(self) -> Optional[SafetyLimits]:
        """The limits every command is held to (None: none are checked)."""
        return self._safety

    @property
    def fault(self) -> Optional[str]:
        """What stopped the driver, or None."""
        return self._fault

    @property
    def status(self) -> ArmStatus:
        return ArmStatus(self._fault is not None, self._fault or "")

    def Reset(self) -> None:
        """Clears a fault (after its cause is dealt with)."""
        self._fault = None

    def Close(self) -> None:
        """Releases the link to the arm, if any (the simulated arm has none)."""

    def _fail(self, error: Exception) -> None:
        """Records ``error`` as the fault and raises it."""
        self._fault = f"{type(error).__name__}: {error}"
        logger.error("%s: %s", self.get_name() or type(self).__name__, self._fault)
        raise error

    def _CheckedJoints(self, q_rad, source: str) -> np.ndarray:
        """The joints (rad) the arm reported in ``source``, as a float array (6,), if each is finite
        and within the model's joint limits give or take ``MEASURED_LIMIT_TOLERANCE_RAD``;
        otherwise records a fault naming the joint, its value and the limit, and raises it."""
        names = self._kinematics.joint_names
        try:
            q = np.asarray(q_rad, dtype=float)
        except (TypeError, ValueError) as e:
            self._fail(self.fault_error(f"{source}: joint angles are not numbers ({e}); nothing more is sent"))
        if q.shape != (len(names),):
            self._fail(self.fault_error(
                f"{source}: expected {len(names)} joint angles, got shape {q.shape}; nothing more is sent"))
        finite = np.isfinite(q)
        if not finite.all():
            i = int(np.argmin(finite))
            self._fail(self.fault_error(f"{source}: {names[i]} is {q[i]}, not a finite angle; nothing more is sent"))
        lower, upper = self._kinematics.position_lower_limits, self._kinematics.position_upper_limits
        below, above = q < lower - MEASURED_LIMIT_TOLERANCE_RAD, q > upper + MEASURED_LIMIT_TOLERANCE_RAD
        if below.any() or above.any():
            i = int(np.argmax(below | above))
            side, limit = ("lower", lower[i]) if below[i] else ("upper", upper[i])
            self._fail(self.fault_error(
                f"{source}: {names[i]} is at {np.degrees(q[i]):.2f} deg, past its {side} limit "
                f"{np.degrees(limit):.1f} deg by more than the {np.degrees(MEASURED_LIMIT_TOLERANCE_RAD):.1f} deg "
                "allowed for encoder noise; nothing more is sent"))
        return q

    def CheckCommand(self, X_command: RigidTransform, X_measured: Optional[RigidTransform],
                     X_last_command: Optional[RigidTransform], q_goal: Optional[np.ndarray] = None) -> None:
        """Refuses a command that breaks :attr:`safety`, before anything is sent: raises
        :attr:`refusal_error` (not yet recorded as the fault) naming the first limit broken, in
        order: the workspace box, the step from the measured pose ``X_measured``, the step from the
        last commanded pose ``X_last_command`` (each step skipped where its pose is None), the
        joint margin of the command's IK solution ``q_goal``. Without ``q_goal`` only the pose is
        checked: a driver checks it before solving the IK, then the joints of the solution."""
        if self._safety is None:
            raise RuntimeError(f"{type(self).__name__} has no safety limits to check a command against")
        limits = self._safety
        problem = (WorkspaceProblem(X_command, limits.workspace_min_mm, limits.workspace_max_mm)
                   or StepProblem(X_command, X_measured, X_last_command, limits.max_step_mm, limits.max_step_deg)
                   or (None if q_goal is None else self._JointMarginProblem(q_goal)))
        if problem:
            error = self.refusal_error or self.fault_error
            raise error(f"command {format_pose6(from_transform(X_command), 1)} (mm, deg, in B) is {problem}; "
                        "nothing was sent")

    def _JointMarginProblem(self, q_goal: np.ndarray) -> Optional[str]:
        """Why the joints ``q_goal`` (rad) come within the joint margin of a limit, or None."""
        margin = np.radians(self._safety.joint_margin_deg)
        q = np.asarray(q_goal, dtype=float)
        lower, upper = self._kinematics.position_lower_limits, self._kinematics.position_upper_limits
        # (1e-9 rad: the IK's own slack on a limit, as Irb120Kinematics.CheckLimits)
        below, above = ~(q >= lower + margin - 1e-9), ~(q <= upper - margin + 1e-9)  # NaN is outside
        if not (below.any() or above.any()):
            return None
        i = int(np.argmax(below | above))
        side, limit = ("lower", lower[i]) if below[i] else ("upper", upper[i])
        name, at, limit_deg = self._kinematics.joint_names[i], np.degrees(q[i]), np.degrees(limit)
        if not np.isfinite(q[i]) or (q[i] < lower[i] if below[i] else q[i] > upper[i]):
            return f"solved with {name} at {at:.1f} deg, past its {side} limit {limit_deg:.1f} deg"
        return (f"solved with {name} at {at:.1f} deg, {abs(at - limit_deg):.1f} deg from its {side} limit "
                f"{limit_deg:.1f} deg: inside the joint margin of {self._safety.joint_margin_deg:g} deg")

    def _SolveCheckedCommand(self, X_command: RigidTransform, X_measured: Optional[RigidTransform],
                             X_last_command: Optional[RigidTransform], q_guess: np.ndarray) -> np.ndarray:
        """The IK joints of a command (warm-started from ``q_guess``) that passes
        :meth:`CheckCommand`: its pose first, so that a pose outside the box is refused as such,
        then reachability (:attr:`refusal_error` where the IK has no solution), then the joints."""
        self.CheckCommand(X_command, X_measured, X_last_command)
        try:
            q_goal = self._kinematics.Solve(X_command, q_guess)
        except UnreachablePoseError as e:
            raise (self.refusal_error or self.fault_error)(f"{e}; nothing was sent") from None
        self.CheckCommand(X_command, X_measured, X_last_command, q_goal)
        return q_goal

    def _CheckReadBack(self, X_target: RigidTransform, q_read: np.ndarray, q_before: Optional[np.ndarray],
                       tolerance_mm: float, tolerance_deg: float, what: str) -> None:
        """Faults the driver (records and raises :attr:`fault_error`) unless the sensor pose of the
        joints read back after an acknowledged move, ``q_read`` (already through
        :meth:`_CheckedJoints`), lies within ``tolerance_mm`` / ``tolerance_deg`` (the arm's
        repeatability) of the move's target ``X_target``. ``q_before`` (the joints measured before
        the move, if any) lets the message say when the reading did not change at all: frozen
        joints. ``what`` names the move and the reading, e.g. "the get_joint_angles reply after
        the MoveL"."""
        X_read = self._kinematics.CalcSensorPose(q_read)
        distance_mm, angle_deg = _Distance(X_target, X_read)
        if distance_mm <= tolerance_mm and angle_deg <= tolerance_deg:
            return
        target, read = format_pose6(from_transform(X_target), 2), format_pose6(from_transform(X_read), 2)
        tolerance = f"the repeatability of {tolerance_mm:g} mm / {tolerance_deg:g} deg"
        if q_before is not None and np.array_equal(q_read, q_before):
            due_mm, due_deg = _Distance(X_target, self._kinematics.CalcSensorPose(q_before))
            problem = (f"the joint readings are frozen: the joints read back are identical to those before the "
                       f"move, which should have moved the sensor {due_mm:.2f} mm / {due_deg:.2f} deg, more than "
                       f"{tolerance}; the move's target was {target} (mm, deg, in B), the stale joints put the "
                       f"sensor at {read}")
        else:
            problem = (f"the move's target was {target} (mm, deg, in B), the joints read back put the sensor at "
                       f"{read}, {distance_mm:.2f} mm / {angle_deg:.2f} deg away, more than {tolerance}")
        self._fail(self.fault_error(f"{what} is implausible: {problem}; nothing more is sent"))

    def _check_not_faulted(self) -> None:
        if self._fault:
            raise ArmDriverError(f"the arm driver is faulted ({self._fault}); nothing more is sent")


def _Distance(X_a: RigidTransform, X_b: RigidTransform) -> tuple[float, float]:
    """(mm, deg) between two poses: the distance of their origins and the angle of the rotation between them."""
    distance_mm = float(np.linalg.norm(X_b.translation() - X_a.translation()) * 1e3)
    angle_deg = float(np.degrees((X_a.rotation().inverse() @ X_b.rotation()).ToAngleAxis().angle()))
    return distance_mm, angle_deg


def WorkspaceProblem(X_BS: RigidTransform, workspace_min_mm, workspace_max_mm) -> Optional[str]:
    """Why a command ``X_BS`` lies outside a real driver's workspace box (mm, in B), or None."""
    p_mm = X_BS.translation() * 1e3
    if np.any(p_mm < np.asarray(workspace_min_mm)) or np.any(p_mm > np.asarray(workspace_max_mm)):
        return f"outside the workspace box {list(workspace_min_mm)}..{list(workspace_max_mm)} mm"
    return None


def StepProblem(X_BS: RigidTransform, X_measured: Optional[RigidTransform], X_commanded: Optional[RigidTransform],
                max_step_mm: float, max_step_deg: float) -> Optional[str]:
    """Why a command ``X_BS`` steps too far, or None: more than ``max_step_mm`` / ``max_step_deg``
    from the measured pose or from the last commanded pose (each skipped where None). Both count:
    a reading that lags the arm, or lies, must not stretch a step the arm will really take."""
    for name, X_from in (("the measured pose", X_measured), ("the last commanded pose", X_commanded)):
        if X_from is None:
            continue
        step, turn = _Distance(X_from, X_BS)
        if step > max_step_mm or turn > max_step_deg:
            return (f"a step of {step:.1f} mm / {turn:.1f} deg from {name}, over the limit of {max_step_mm:g} mm / "
                    f"{max_step_deg:g} deg per command")
    return None
