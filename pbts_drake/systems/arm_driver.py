"""The arm-driver contract: the ports every IRB 120 driver has, whatever moves the arm.

Every driver (the simulated IRC5, RAPID, LCM) derives from :class:`ArmDriverSystem` and so has

- input ``X_BS_command`` (RigidTransform): the commanded sensor pose S in the base frame B;
- output ``q_measured`` (6, rad): the arm's joints as measured (or simulated);
- output ``X_BS_measured`` (RigidTransform): the sensor pose of ``q_measured`` (the model's FK);
- output ``status`` (:class:`ArmStatus`): whether the driver has faulted, and why.

Every joint reading a driver takes from the arm passes :meth:`ArmDriverSystem._CheckedJoints`
before it reaches the state or the kinematics: non-finite joints, or joints past the model's limits
by more than encoder noise, fault the driver.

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

from pbts_drake.kinematics import Irb120Kinematics, UnreachablePoseError
from pbts_drake.pose import format_pose6, from_transform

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

    def __init__(self, kinematics: Irb120Kinematics, X_BS_initial: RigidTransform):
        super().__init__()
        self._kinematics = kinematics
        self._fault: Optional[str] = None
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

    def _CheckCommand(self, X_BS: RigidTransform, X_from: Optional[RigidTransform], q_guess: np.ndarray,
                      limits) -> np.ndarray:
        """The safety checks of a real arm's command, before anything is sent: inside ``limits``'
        workspace box (``workspace_min_mm``/``workspace_max_mm``, in B), at most ``max_step_mm`` /
        ``max_step_deg`` from ``X_from`` (if given) and reachable within the joint limits. Returns
        the IK joints (warm-started from ``q_guess``), or raises :attr:`fault_error` (not yet
        recorded) naming the check."""
        p = X_BS.translation()
        lo, hi = np.array(limits.workspace_min_mm) * 1e-3, np.array(limits.workspace_max_mm) * 1e-3
        if np.any(p < lo) or np.any(p > hi):
            raise self.fault_error(f"command {format_pose6(from_transform(X_BS), 1)} is outside the workspace box "
                                   f"{list(limits.workspace_min_mm)}..{list(limits.workspace_max_mm)} mm; "
                                   "nothing was sent")
        if X_from is not None:
            step = np.linalg.norm(p - X_from.translation()) * 1e3
            turn = np.degrees((X_from.rotation().inverse() @ X_BS.rotation()).ToAngleAxis().angle())
            if step > limits.max_step_mm or turn > limits.max_step_deg:
                raise self.fault_error(
                    f"command {format_pose6(from_transform(X_BS), 1)} is a step of {step:.1f} mm / {turn:.1f} deg "
                    f"from the measured pose, over the limit of {limits.max_step_mm} mm / {limits.max_step_deg} deg "
                    "per command; nothing was sent")
        try:
            return self._kinematics.Solve(X_BS, q_guess)
        except UnreachablePoseError as e:
            raise self.fault_error(f"{e}; nothing was sent") from None

    def _check_not_faulted(self) -> None:
        if self._fault:
            raise ArmDriverError(f"the arm driver is faulted ({self._fault}); nothing more is sent")
