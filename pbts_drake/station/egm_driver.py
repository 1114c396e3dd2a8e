"""The IRB 120 over ABB's Externally Guided Motion (EGM) joint streaming, with the arm-driver
contract's ports.

The driver is EGM's *sensor*: it binds a UDP socket at ``host:port`` (the controller's UCdevice
points there) and the controller, running ``EGMRunJoint``, sends it an ``EgmRobot`` every EGM
cycle. At initialisation the driver waits (``startup_timeout_sec``) for the first message, checks
that the robot is running and at the scenario's start pose (within the per-command step limits)
and sends the start pose's joints as the first target. Then, at each tick (``period_sec``, the
EGM cycle), it

1. waits for the robot's next message (up to ``receive_timeout_sec``): every datagram already
   there is read, the newest seqno taken and older or repeated ones discarded, so a driver that
   fell behind catches up at once and one that is ahead waits: the simulation is paced by the
   robot's real-time messages;
2. checks the link: a seqno gap (lost messages) over ``max_lost_cycles``, or a message whose
   one-way delay exceeds the smallest seen so far by more than ``max_delay_sec`` (the robot's
   ``tm`` against the kernel's receive time stamp, so that a datagram read late is not taken for
   one that arrived late), faults; smaller losses are tolerated and counted (a message overtaken
   by newer ones is discarded, and not counted lost once it comes);
3. checks the robot's state (motors on, MCI running, RAPID running) and its feedback joints (the
   contract's check: finite, within the joint limits): ``q_measured``;
4. checks a new ``X_BS_command`` against the config's ``safety`` limits by the contract's
   :meth:`~pbts_drake.station.arm_driver.ArmDriverSystem.CheckCommand`, as every real driver does
   (the workspace box, the step from the measured pose and from the last accepted command, the
   joint margin of its IK solution, warm-started from the last target; reachable) and replies
   with an ``EgmSensor`` whose planned joints are its IK (the last target again while the command
   is unchanged).

The robot is the first sender (or the configured ``robot_host``); a datagram from any other
address faults the link unread, and nothing is ever sent to it.

Any fault (no message in time, a loss burst, a late message, the robot stopped, a refused command,
a broken datagram, another sender) is recorded in ``status``; the driver sends nothing more and raises
:class:`EgmDriverError` naming it, so the run stops and keeps what it recorded. All network I/O
happens in events. :meth:`Close` releases the socket and logs the link's counts.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, State

from pbts_drake.abb.egm_protocol import (
    UINT32,
    Datagram,
    EgmError,
    EgmSocket,
    RobotMessage,
    SensorMessage,
    decode_robot,
    encode_sensor,
    seq_diff,
    wall_ms,
)
from pbts_drake.core.kinematics import Irb120Kinematics
from pbts_drake.station.arm_driver import ArmDriverError, ArmDriverSystem
from pbts_drake.station.config import Irb120EgmDriver

logger = logging.getLogger(__name__)

#: How many skipped seqnos are remembered, so that one overtaken (arriving late) is not counted lost.
MISSING_WINDOW = 256


class EgmDriverError(ArmDriverError):
    """The EGM driver stopped: the robot fell silent, lost or delayed messages, stopped, or a safety
    check refused a command."""


@dataclasses.dataclass
class _Link:
    """What the driver knows of the robot (abstract state)."""

    q_measured: np.ndarray
    q_target: np.ndarray
    X_goal: RigidTransform


@dataclasses.dataclass
class _Stream:
    """The EGM link's bookkeeping: the socket, the newest message and the counts."""

    socket: Optional[EgmSocket] = None
    robot: Optional[tuple[str, int]] = None  # where the robot's messages come from, and replies go
    newest: Optional[RobotMessage] = None
    newest_arrival_s: float = 0.0
    tm_unwrapped_ms: int = 0
    best_offset_s: float = float("inf")  # the smallest (arrival - tm) seen: the fastest one-way delay
    worst_extra_delay_s: float = 0.0
    received: int = 0
    lost: int = 0
    stale: int = 0
    missing: set = dataclasses.field(default_factory=set)  # seqnos skipped, in case they arrive late
    overflowed: int = 0
    sent: int = 0
    epoch_s: float = dataclasses.field(default_factory=time.time)


class Irb120EgmArm(ArmDriverSystem):
    """Drives a real (or emulated) IRB 120 through EGM joint streaming (see module docstring).

    .. pydrake_system::

        name: Irb120EgmArm
        input_ports:
        - X_BS_command
        output_ports:
        - q_measured
        - X_BS_measured
        - status
        - X_BS_goal
    """

    fault_error = EgmDriverError

    def __init__(self, kinematics: Irb120Kinematics, X_BS_start: RigidTransform, q_guess: np.ndarray,
                 config: Irb120EgmDriver):
        super().__init__(kinematics, X_BS_start, config.safety)
        self._X_BS_start = X_BS_start
        self._config = config
        self._stream = _Stream()
        q_guess = np.asarray(q_guess, dtype=float)
        self._link_index = self.DeclareAbstractState(AbstractValue.Make(_Link(q_guess, q_guess, X_BS_start)))
        link_ticket = {self.abstract_state_ticket(self._link_index)}
        self._DeclareMeasuredOutputs(lambda c: self._link(c).q_measured, link_ticket)
        self.DeclareAbstractOutputPort("X_BS_goal", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda c, o: o.set_value(self._link(c).X_goal), link_ticket)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period_sec, 0.0, self._tick)

    def _link(self, context: Context) -> _Link:
        return context.get_abstract_state(self._link_index).get_value()

    @property
    def address(self) -> Optional[tuple[str, int]]:
        """(host, port) the driver's socket is bound to, once initialised (port 0 picks one)."""
        sock = self._stream.socket
        return None if sock is None or sock.closed else sock.address

    @property
    def counts(self) -> dict:
        """The link's counts: messages received, lost, stale (discarded), dropped by a full buffer,
        targets sent, and the worst extra one-way delay (s)."""
        s = self._stream
        return {"received": s.received, "lost": s.lost, "stale": s.stale, "overflowed": s.overflowed,
                "sent": s.sent, "worst_extra_delay_s": s.worst_extra_delay_s}

    def Close(self) -> None:
        """Releases the socket; logs the link's counts."""
        s = self._stream
        if s.socket is not None and not s.socket.closed:
            s.socket.close()
            share = 100.0 * s.lost / max(1, s.received + s.lost)
            logger.info("EGM link closed: %d messages received, %d lost (%.2f %%), %d stale, %d dropped by a full "
                        "buffer, %d targets sent; worst extra delay %.1f ms", s.received, s.lost, share, s.stale,
                        s.overflowed, s.sent, s.worst_extra_delay_s * 1e3)

    # -- checks --------------------------------------------------------------------------------

    def _take(self, datagram: Datagram) -> bool:
        """Accounts for one datagram; True if it is the newest message from the robot. The robot is
        the first sender (from ``robot_host``, if set): a datagram from any other faults the link
        unread, and is never answered."""
        s, cfg = self._stream, self._config
        if s.robot is not None and datagram.sender != s.robot:
            raise EgmDriverError(f"a datagram from {datagram.sender[0]}:{datagram.sender[1]}, not the robot at "
                                 f"{s.robot[0]}:{s.robot[1]}: another sender on the EGM link")
        if s.robot is None and cfg.robot_host and datagram.sender[0] != cfg.robot_host:
            raise EgmDriverError(f"a datagram from {datagram.sender[0]}:{datagram.sender[1]}, not from robot_host "
                                 f"{cfg.robot_host}: another sender on the EGM link")
        try:
            message = decode_robot(datagram.data)
        except EgmError as e:
            raise EgmDriverError(f"a datagram from {datagram.sender[0]}:{datagram.sender[1]}: {e}") from None
        s.received += 1
        if s.newest is None:
            s.tm_unwrapped_ms = message.tm_ms
            ahead = 1
        else:
            ahead = seq_diff(message.seqno, s.newest.seqno)
        tm_ms = s.tm_unwrapped_ms + seq_diff(message.tm_ms, s.newest.tm_ms if s.newest else message.tm_ms)
        offset = datagram.arrival_s - tm_ms * 1e-3
        s.best_offset_s = min(s.best_offset_s, offset)
        extra = offset - s.best_offset_s
        s.worst_extra_delay_s = max(s.worst_extra_delay_s, extra)
        if extra > cfg.max_delay_sec:
            raise EgmDriverError(
                f"EgmRobot seqno {message.seqno} arrived {extra * 1e3:.1f} ms later than the fastest message so far, "
                f"over max_delay_sec {cfg.max_delay_sec} s (a late packet)")
        if ahead <= 0:
            if message.seqno in s.missing:  # counted lost, but only overtaken: it arrived after all
                s.missing.discard(message.seqno)
                s.lost -= 1
            s.stale += 1
            logger.debug("EGM: discarded stale EgmRobot seqno %d (newest %d)", message.seqno, s.newest.seqno)
            return False
        if ahead - 1 > cfg.max_lost_cycles:
            raise EgmDriverError(
                f"lost {ahead - 1} EgmRobot messages in a row (seqno {message.seqno} after {s.newest.seqno}), "
                f"over max_lost_cycles {cfg.max_lost_cycles}")
        if ahead > 1:
            logger.debug("EGM: %d message(s) lost before seqno %d", ahead - 1, message.seqno)
        s.lost += ahead - 1
        s.missing.update((s.newest.seqno + i) % UINT32 for i in range(1, ahead))
        if len(s.missing) > MISSING_WINDOW:  # the oldest will not come now
            s.missing = {n for n in s.missing if 0 < seq_diff(message.seqno, n) <= MISSING_WINDOW // 2}
        s.newest, s.newest_arrival_s, s.tm_unwrapped_ms = message, datagram.arrival_s, tm_ms
        s.robot = datagram.sender
        return True

    def _receive(self, timeout_s: float, what: str) -> RobotMessage:
        """The robot's next message (the newest seqno), waiting up to ``timeout_s``; EgmDriverError otherwise."""
        s = self._stream
        newer = False
        for datagram in s.socket.receive_pending():
            newer |= self._take(datagram)
        deadline = time.monotonic() + timeout_s
        while not newer:
            datagram = s.socket.receive(deadline - time.monotonic())
            if datagram is None:
                last = "none yet" if s.newest is None else (
                    f"the last, seqno {s.newest.seqno}, {time.time() - s.newest_arrival_s:.3f} s ago")
                raise EgmDriverError(f"no EgmRobot message on {s.socket.address[0]}:{s.socket.address[1]} within "
                                     f"{what} {timeout_s:g} s ({last}): a silent peer")
            newer = self._take(datagram)
            for datagram in s.socket.receive_pending():
                newer |= self._take(datagram)
        if s.socket.dropped > s.overflowed:
            logger.warning("EGM: the receive buffer overflowed (%d messages dropped): the driver fell behind",
                           s.socket.dropped - s.overflowed)
            s.overflowed = s.socket.dropped
        message = s.newest
        if not message.running:
            raise EgmDriverError(f"the robot stopped: EgmRobot seqno {message.seqno} reports "
                                 f"{message.describe_state()}")
        return message

    def _send(self, q_target: np.ndarray) -> None:
        s = self._stream
        s.sent += 1
        s.socket.send(encode_sensor(SensorMessage(s.sent, wall_ms(s.epoch_s), q=q_target)), s.robot)

    # -- events --------------------------------------------------------------------------------

    def _initialize(self, context: Context, state: State) -> None:
        cfg = self._config
        self._check_not_faulted()
        s = self._stream
        try:
            if s.socket is None or s.socket.closed:
                self._stream = s = _Stream(socket=EgmSocket(cfg.host, cfg.port))
            message = self._receive(cfg.startup_timeout_sec, "startup_timeout_sec")
        except EgmDriverError as e:
            self._fail(EgmDriverError(f"at start-up: {e}; nothing more is sent"))
        except OSError as e:
            self._fail(EgmDriverError(f"at start-up: on {cfg.host}:{cfg.port}: {type(e).__name__}: {e}; "
                                      "nothing more is sent"))
        q = self._CheckedJoints(message.q_feedback, f"at start-up: EgmRobot seqno {message.seqno} feedBack.joints")
        try:
            q_target = self._SolveCheckedCommand(self._X_BS_start, self._kinematics.CalcSensorPose(q), None, q)
            self._send(q_target)
        except EgmDriverError as e:
            self._fail(EgmDriverError(f"at start-up: the scenario's start pose: {e}"))
        except OSError as e:
            self._fail(EgmDriverError(f"at start-up: sending to the robot at {s.robot}: {type(e).__name__}: {e}; "
                                      "nothing more is sent"))
        logger.info("EGM: robot at %s:%d streaming (seqno %d); driver on %s:%d", *s.robot, message.seqno,
                    *s.socket.address)
        state.get_mutable_abstract_state(self._link_index).set_value(
            _Link(q, q_target, RigidTransform(self._X_BS_start)))

    def _tick(self, context: Context, state: State) -> None:
        link = self._link(context)
        cfg = self._config
        self._check_not_faulted()
        try:
            message = self._receive(cfg.receive_timeout_sec, "receive_timeout_sec")
        except EgmDriverError as e:
            self._fail(EgmDriverError(f"{e}; nothing more is sent"))
        q = self._CheckedJoints(message.q_feedback, f"EgmRobot seqno {message.seqno} feedBack.joints")
        X_command = RigidTransform(self._command_port.Eval(context))
        q_target, X_goal = link.q_target, link.X_goal
        try:
            if not X_command.IsNearlyEqualTo(link.X_goal, 1e-12):
                q_target = self._SolveCheckedCommand(X_command, self._kinematics.CalcSensorPose(q), link.X_goal,
                                                     link.q_target)
                X_goal = X_command
            self._send(q_target)
        except EgmDriverError as e:
            self._fail(e)
        except OSError as e:
            self._fail(EgmDriverError(f"sending to the robot at {self._stream.robot}: {type(e).__name__}: {e}; "
                                      "nothing more is sent"))
        state.get_mutable_abstract_state(self._link_index).set_value(_Link(q, q_target, X_goal))
