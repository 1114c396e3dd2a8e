"""Inverse kinematics of the IRB 120 with the TacTip frame S as the tool point.

``Irb120Kinematics.Solve`` puts S at a target pose within the joint limits. The fast path is a
damped Newton iteration on Drake's spatial Jacobian of S, warm-started from the current joint
angles (servo steps are small, so it converges in two or three iterations). Where it stops at
the limit of joint 6 (+-400 deg, more than a full turn), the solution a full turn back is taken.
Where it fails otherwise (a large jump, a branch change, a limit in the way) Newton restarts from
the wrist's other branches, then Drake's ``InverseKinematics`` with joint limits is solved from
several starting points. A target that neither reaches raises
:class:`UnreachablePoseError`, naming the pose and the reason.
"""

from __future__ import annotations

import logging
from typing import Optional, Sequence

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import Frame, JacobianWrtVariable
from pydrake.solvers import Solve

from pbts_drake.core.pose import format_pose6, from_transform

logger = logging.getLogger(__name__)

POSITION_TOLERANCE_M = 1e-9
ORIENTATION_TOLERANCE_RAD = 1e-8
# A solve that can no longer reduce its error is accepted within these (rounding near singularities).
STALL_POSITION_TOLERANCE_M = 1e-7
STALL_ORIENTATION_TOLERANCE_RAD = 1e-6


class UnreachablePoseError(RuntimeError):
    """A commanded sensor pose that the arm cannot reach within its joint limits."""


def _pose_residual(R_target: RotationMatrix, p_target: np.ndarray, X_now: RigidTransform) -> np.ndarray:
    """Spatial error [rotation vector; translation] taking X_now to the target (R, p), in the base frame."""
    angle_axis = (R_target @ X_now.rotation().inverse()).ToAngleAxis()
    return np.concatenate([angle_axis.axis() * angle_axis.angle(), p_target - X_now.translation()])


class Irb120Kinematics:
    """Forward and inverse kinematics of sensor frame S for the arm's joints in ``plant``."""

    def __init__(self, plant: MultibodyPlant, sensor_frame: Frame, joint_names: Sequence[str]):
        self._plant = plant
        self._frame_S = sensor_frame
        self._context = plant.CreateDefaultContext()
        self._joints = [plant.GetJointByName(name) for name in joint_names]
        self._q_lower = np.array([j.position_lower_limits()[0] for j in self._joints])
        self._q_upper = np.array([j.position_upper_limits()[0] for j in self._joints])
        self._v_max = np.array([j.velocity_upper_limits()[0] for j in self._joints])
        self._indices = [j.position_start() for j in self._joints]
        self._joint_names = [j.name() for j in self._joints]
        if plant.num_positions() != len(self._joints):
            raise ValueError("the kinematics plant must have only the arm's joints as positions")
        self._origin = np.zeros(3)
        self._world = plant.world_frame()
        # Joints whose range is more than a full turn (the IRB 120's joint 6, +-400 deg).
        self._full_turn = (self._q_upper - self._q_lower) > 2 * np.pi
        self._identity = np.eye(6)  # the damping of J J^T, whose size is the spatial velocity's

    @property
    def plant(self) -> MultibodyPlant:
        """The arm-and-sensor plant these kinematics are of."""
        return self._plant

    @property
    def joint_names(self) -> list[str]:
        return list(self._joint_names)

    @property
    def position_lower_limits(self) -> np.ndarray:
        return self._q_lower.copy()

    @property
    def position_upper_limits(self) -> np.ndarray:
        return self._q_upper.copy()

    @property
    def velocity_limits(self) -> np.ndarray:
        return self._v_max.copy()

    def _set(self, q: np.ndarray) -> None:
        """Puts the joints q in the plant's context."""
        positions = np.zeros(self._plant.num_positions())
        positions[self._indices] = q
        self._plant.SetPositions(self._context, positions)

    def CalcSensorPose(self, q: np.ndarray) -> RigidTransform:
        """X_BS at joint angles q (rad)."""
        self._set(np.asarray(q, dtype=float))
        return self._frame_S.CalcPoseInWorld(self._context)

    def CalcJacobian(self, q: np.ndarray) -> np.ndarray:
        """J (6x6) at joint angles q: the spatial velocity [w; v] of S in B per joint rate."""
        self._set(np.asarray(q, dtype=float))
        J = self._plant.CalcJacobianSpatialVelocity(
            self._context, JacobianWrtVariable.kQDot, self._frame_S, self._origin, self._world, self._world)
        return J[:, self._indices]

    def CheckLimits(self, q: np.ndarray) -> Optional[str]:
        """None within the joint limits, else a message naming the violated joint."""
        q = np.asarray(q, dtype=float)
        if q.shape != self._q_lower.shape:
            raise ValueError(f"CheckLimits: expected {len(self._q_lower)} joint angles, got shape {q.shape}")
        outside = ~((q >= self._q_lower - 1e-9) & (q <= self._q_upper + 1e-9))  # NaN is outside
        if not outside.any():
            return None
        i = int(np.argmax(outside))
        return (f"{self._joint_names[i]} would be at {np.degrees(q[i]):.1f} deg, outside its limits "
                f"[{np.degrees(self._q_lower[i]):.0f}, {np.degrees(self._q_upper[i]):.0f}] deg")

    def _newton(self, X_target: RigidTransform, q_guess: np.ndarray, clamp: bool, max_iterations: int = 30,
                position_tolerance: float = POSITION_TOLERANCE_M,
                orientation_tolerance: float = ORIENTATION_TOLERANCE_RAD) -> tuple[np.ndarray, bool]:
        """Damped Newton (Levenberg-Marquardt): a step that does not reduce the pose error is
        retried with ten times the damping, which keeps it converging next to the wrist
        singularity, where the plain step overshoots along the near-singular direction."""
        q = np.array(q_guess, dtype=float)
        world = self._world
        R_target, p_target = X_target.rotation(), X_target.translation()
        damping = 1e-6
        residual = self._residual(R_target, p_target, q)
        error = np.linalg.norm(residual)
        for _ in range(max_iterations):
            if np.linalg.norm(residual[3:]) < position_tolerance and np.linalg.norm(residual[:3]) < orientation_tolerance:
                return q, True
            # The context holds q (its residual was the last one evaluated).
            J = self._plant.CalcJacobianSpatialVelocity(
                self._context, JacobianWrtVariable.kQDot, self._frame_S, self._origin, world, world)
            J = J[:, self._indices]
            JJt = J @ J.T
            while True:
                dq = J.T @ np.linalg.solve(JJt + damping * self._identity, residual)
                step = abs(dq).max()
                if step > 0.3:  # keep each Newton step in the region where linearisation holds
                    dq *= 0.3 / step
                q_next = q + dq
                if clamp:
                    q_next = np.clip(q_next, self._q_lower, self._q_upper)
                residual_next = self._residual(R_target, p_target, q_next)
                error_next = np.linalg.norm(residual_next)
                if error_next < error or damping > 1.0:
                    break
                damping *= 10.0
            if not error_next < error:
                # No step reduces the error: converged to rounding, or stalled.
                return q, bool(np.linalg.norm(residual[3:]) < STALL_POSITION_TOLERANCE_M
                               and np.linalg.norm(residual[:3]) < STALL_ORIENTATION_TOLERANCE_RAD)
            q, residual, error = q_next, residual_next, error_next
            damping = max(1e-12, damping / 10.0)
        return q, False

    def _residual(self, R_target: RotationMatrix, p_target: np.ndarray, q: np.ndarray) -> np.ndarray:
        self._set(q)
        return _pose_residual(R_target, p_target, self._frame_S.CalcPoseInWorld(self._context))

    def _drake_ik(self, X_target: RigidTransform, q_guess: np.ndarray) -> Optional[np.ndarray]:
        ik = InverseKinematics(self._plant, with_joint_limits=True)
        world = self._world
        p = X_target.translation()
        ik.AddPositionConstraint(self._frame_S, np.zeros(3), world, p - 1e-6, p + 1e-6)
        ik.AddOrientationConstraint(self._frame_S, RotationMatrix(), world, X_target.rotation(), 1e-5)
        prog = ik.get_mutable_prog()
        prog.AddQuadraticErrorCost(np.eye(len(q_guess)), q_guess, ik.q())
        prog.SetInitialGuess(ik.q(), q_guess)
        result = Solve(prog)
        if not result.is_success():
            return None
        return np.clip(result.GetSolution(ik.q()), self._q_lower, self._q_upper)

    def Refine(self, X_target: RigidTransform, q_guess: np.ndarray, position_tolerance: float,
               orientation_tolerance: float) -> Optional[np.ndarray]:
        """Newton from a guess already close to X_target, to the given tolerances (m, rad): the
        joints within limits, or None where that does not converge (then use :meth:`Solve`)."""
        q, ok = self._newton(X_target, np.clip(np.asarray(q_guess, dtype=float), self._q_lower, self._q_upper),
                             clamp=True, max_iterations=10, position_tolerance=position_tolerance,
                             orientation_tolerance=orientation_tolerance)
        return q if ok and self.CheckLimits(q) is None else None

    def _full_turn_away(self, X_target: RigidTransform, q_guess: np.ndarray,
                        q_stopped: np.ndarray) -> Optional[np.ndarray]:
        """Where Newton stopped at the limit of a joint that turns more than a full turn (joint 6:
        +-400 deg), the solution it was heading for lies past that limit and, a full turn back,
        inside it (the same pose: the joint is revolute). Those joints, or None.

        This is what happens when a servo keeps turning the sensor one way (going round the
        disk twice): one unclamped Newton instead of the restarts and the global solver."""
        at_limit = self._full_turn & ((q_stopped <= self._q_lower + 1e-9) | (q_stopped >= self._q_upper - 1e-9))
        if not at_limit.any():
            return None
        q_free, ok = self._newton(X_target, q_guess, clamp=False)
        if not ok:
            return None
        turn = 2 * np.pi
        above = np.ceil(np.maximum(0.0, q_free - self._q_upper) / turn)  # full turns to take off
        below = np.ceil(np.maximum(0.0, self._q_lower - q_free) / turn)  # ... or to add
        q_free = q_free + turn * np.where(at_limit, below - above, 0.0)
        if self.CheckLimits(q_free) is not None:
            return None
        q, ok = self._newton(X_target, q_free, clamp=True, max_iterations=5)  # the pose, to rounding
        return q if ok and self.CheckLimits(q) is None else None

    def Solve(self, X_target: RigidTransform, q_guess: np.ndarray) -> np.ndarray:
        """Joint angles (rad, within limits) putting S at X_target, near q_guess."""
        q_guess = np.clip(np.asarray(q_guess, dtype=float), self._q_lower, self._q_upper)
        q, ok = self._newton(X_target, q_guess, clamp=True)
        if ok and self.CheckLimits(q) is None:
            return q
        q_turned = self._full_turn_away(X_target, q_guess, q)
        if q_turned is not None:
            return q_turned
        # Near the wrist singularity (joint 5 ~ 0) a small roll needs joints 4 and 6 to swing far
        # in opposite directions: Newton from the guess stalls, so restart it there, nearest first.
        swings = [q_guess + np.array([0, 0, 0, a, 0, -a]) for a in np.radians([45, -45, 90, -90, 135, -135])]
        # ... or the wrist flips (joint 4 turns half a turn, joint 5 changes sign) when joint 4
        # would pass its limit.
        flip = q_guess.copy()
        flip[3] -= np.copysign(np.pi, q_guess[3])
        flip[4] = -q_guess[4]
        flip[5] -= np.copysign(np.pi, q_guess[5] if q_guess[5] != 0 else 1.0)
        for start in swings + [flip]:
            q, ok = self._newton(X_target, np.clip(start, self._q_lower, self._q_upper), clamp=True,
                                 max_iterations=100)
            if ok and self.CheckLimits(q) is None:
                return q
        starts = [q_guess, 0.5 * (self._q_lower + self._q_upper), np.radians([0, 20, 20, 0, 50, 0])]
        for start in starts:
            q = self._drake_ik(X_target, start)
            if q is not None:
                q, ok = self._newton(X_target, q, clamp=True, max_iterations=5)
                if ok:
                    return q
        # Diagnose: does an unconstrained solution exist that violates a joint limit?
        q_free, ok = self._newton(X_target, q_guess, clamp=False, max_iterations=60)
        reason = self.CheckLimits(q_free) if ok else None
        reason = reason or "it is out of the arm's reach"
        raise UnreachablePoseError(
            f"sensor pose {format_pose6(from_transform(X_target), 1)} (mm, deg, in B) is unreachable: {reason}")
