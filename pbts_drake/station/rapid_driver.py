"""The IRB 120 over the RAPID socket protocol, with the arm-driver contract's ports.

The driver keeps the user's RAPID server: at initialisation it connects, logs get_info, sets the
TCP to the TacTip apex (frame S in tool0 as the arm's kinematics place it: the nominal mount
corrected by the known ``mount.tcp_calibration``, never the unknown ``mount.mounting_offset``),
the work object to the base frame B, the speed and a fine-point zone, and moves the arm (MoveL)
to the scenario's start pose. Then, at each tick, a new ``X_BS_command`` is

1. checked before a byte is sent: held to the config's ``safety`` limits by the contract's
   :meth:`~pbts_drake.station.arm_driver.ArmDriverSystem.CheckCommand` (the workspace box, the
   step from the measured pose and from the last commanded one, the joint margin of its IK
   solution) and reachable (the model's IK);
2. sent as a MoveL (``move_linear``), whose reply comes when the move is done;
3. followed by ``get_joint_angles``: the measured joints the station reports, once they pass the
   contract's check (finite, within the joint limits) and are plausible: their FK lies within
   ``repeatability_mm`` / ``repeatability_deg`` of the move's target (a fine-point MoveL that was
   acknowledged has arrived), which also catches joints that froze.

Any error (a refused check, ack 0, a timeout, a dropped socket, a truncated reply, a non-finite,
out-of-limit or implausible reply) faults the driver (its ``status`` output says why): it sends
nothing more and raises :class:`RapidDriverError` naming the fault, so the run stops and its
recorded trajectory is written. All network I/O happens in events, never in output calculations.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, State

from pbts_drake.abb.rapid_protocol import RapidClient, RapidError
from pbts_drake.core.kinematics import Irb120Kinematics
from pbts_drake.station.arm_driver import ArmDriverError, ArmDriverSystem
from pbts_drake.station.config import Irb120RapidDriver

logger = logging.getLogger(__name__)


class RapidDriverError(ArmDriverError):
    """The RAPID driver stopped: a safety check refused a command, the robot link failed or the
    robot reported impossible joints."""


def pose7(X: RigidTransform) -> list[float]:
    """(x, y, z mm; qw, qx, qy, qz) of a transform, as on the RAPID wire."""
    return list(X.translation() * 1e3) + list(X.rotation().ToQuaternion().wxyz())


@dataclasses.dataclass
class _Link:
    """What the driver knows of the robot (abstract state)."""

    q_measured: np.ndarray
    X_goal: RigidTransform


class Irb120RapidArm(ArmDriverSystem):
    """Drives a real (or emulated) IRB 120 through its RAPID server (see module docstring).

    .. pydrake_system::

        name: Irb120RapidArm
        input_ports:
        - X_BS_command
        output_ports:
        - q_measured
        - X_BS_measured
        - status
        - X_BS_goal
    """

    fault_error = RapidDriverError

    def __init__(self, kinematics: Irb120Kinematics, X_tool0_S: RigidTransform, X_BS_start: RigidTransform,
                 q_guess: np.ndarray, config: Irb120RapidDriver, client: Optional[RapidClient] = None):
        super().__init__(kinematics, X_BS_start, config.safety)
        self._X_tool0_S = X_tool0_S
        self._X_BS_start = X_BS_start
        self._config = config
        self._client = client or RapidClient(reply_timeout_s=config.reply_timeout_sec,
                                             move_timeout_s=config.move_timeout_sec)
        q_guess = np.asarray(q_guess, dtype=float)
        self._link_index = self.DeclareAbstractState(AbstractValue.Make(_Link(q_guess, X_BS_start)))
        link_ticket = {self.abstract_state_ticket(self._link_index)}
        self._DeclareMeasuredOutputs(lambda c: self._link(c).q_measured, link_ticket)
        self.DeclareAbstractOutputPort("X_BS_goal", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._link(c).X_goal), link_ticket)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period_sec, 0.0, self._tick)

    @property
    def client(self) -> RapidClient:
        return self._client

    def _link(self, context: Context) -> _Link:
        return context.get_abstract_state(self._link_index).get_value()

    def Close(self) -> None:
        """Closes the connection (the server goes back to listening)."""
        self._client.close()

    def _move(self, X_BS: RigidTransform) -> np.ndarray:
        """MoveL to X_BS, then the joints the server reports (rad, not yet checked)."""
        self._client.move_linear(pose7(X_BS))
        return np.radians(self._client.get_joint_angles())

    def _initialize(self, context: Context, state: State) -> None:
        link = self._link(context)
        cfg = self._config
        self._check_not_faulted()
        try:
            self._SolveCheckedCommand(self._X_BS_start, None, None, link.q_measured)
            self._client.connect(cfg.host, cfg.port, cfg.connect_timeout_sec)
            logger.info("RAPID server: %s", self._client.get_info().strip())
            self._client.set_tcp(pose7(self._X_tool0_S))
            self._client.set_work_object(pose7(RigidTransform()))
            self._client.set_speed(cfg.tcp_speed_mm_s, cfg.angular_speed_deg_s)
            self._client.set_zone(True, 0.0, 0.0, 0.0)
            q = self._move(self._X_BS_start)
        except RapidDriverError as e:
            self._fail(RapidDriverError(f"at start-up: {e}"))
        except RapidError as e:
            self._fail(RapidDriverError(f"at start-up: {type(e).__name__}: {e}; nothing more is sent"))
        q = self._CheckedJoints(q, "at start-up: the get_joint_angles reply")
        self._CheckReadBack(self._X_BS_start, q, None, cfg.repeatability_mm, cfg.repeatability_deg,
                            "at start-up: the get_joint_angles reply after the MoveL to the start pose")
        state.get_mutable_abstract_state(self._link_index).set_value(_Link(q, RigidTransform(self._X_BS_start)))

    def _tick(self, context: Context, state: State) -> None:
        link = self._link(context)
        self._check_not_faulted()
        X_command = RigidTransform(self._command_port.Eval(context))
        if X_command.IsNearlyEqualTo(link.X_goal, 1e-12):
            return
        X_now = self._kinematics.CalcSensorPose(link.q_measured)
        cfg = self._config
        try:
            self._SolveCheckedCommand(X_command, X_now, link.X_goal, link.q_measured)
            q = self._move(X_command)
        except RapidDriverError as e:
            self._fail(e)
        except RapidError as e:
            self._fail(RapidDriverError(f"{type(e).__name__}: {e}; nothing more is sent"))
        q = self._CheckedJoints(q, "the get_joint_angles reply")
        self._CheckReadBack(X_command, q, link.q_measured, cfg.repeatability_mm, cfg.repeatability_deg,
                            "the get_joint_angles reply after the MoveL")
        state.get_mutable_abstract_state(self._link_index).set_value(_Link(q, X_command))
