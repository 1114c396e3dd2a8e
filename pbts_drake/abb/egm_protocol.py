"""ABB Externally Guided Motion (EGM) on the wire: the protobuf messages of ``egm.proto`` over UDP.

This module has no Drake import (stdlib, numpy and protobuf only), so it can be used, and tested,
on its own.

The protocol
------------
- UDP; the robot controller sends an ``EgmRobot`` every EGM cycle (4 ms by default) to the
  sensor's address (the controller's UCdevice, e.g. ``udpuc://HOST:6510``), and takes the newest
  ``EgmSensor`` it has received as its target. The sensor (here: the driver) replies to the
  address the robot's messages come from.
- Each message has a header: ``seqno`` counts the sender's messages (a gap is a lost message)
  and ``tm`` is the sender's clock in ms when it sent it. Both are uint32 and wrap.
- Units on the wire are EGM's: joints in degrees, positions in mm, quaternions (u0..u3) =
  (w, x, y, z). Inside (the dataclasses below) everything is SI: rad, m.

The dataclasses :class:`RobotMessage` (robot -> sensor) and :class:`SensorMessage` (sensor ->
robot) are what the driver and the emulator exchange; :func:`encode_robot`, :func:`decode_robot`,
:func:`encode_sensor` and :func:`decode_sensor` convert them. A datagram that is not a
well-formed message, lacks a field the peer needs, or carries a non-finite value is an
:class:`EgmProtocolError` naming what is wrong.

:class:`EgmSocket` is a small UDP socket that stamps each datagram with its arrival time (the
kernel's receive time stamp where Linux gives one, so a datagram read late is not taken for one
that arrived late) and counts the datagrams the kernel dropped because its receive buffer was full.
"""

from __future__ import annotations

import logging
import math
import socket
import struct
import sys
import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
from google.protobuf.message import DecodeError

from pbts_drake.abb import egm_pb2

logger = logging.getLogger(__name__)

#: The sensor's UDP port in ABB's examples (the UCdevice's remote port).
DEFAULT_PORT = 6510
#: The EGM cycle: the controller sends a message every 4 ms.
DEFAULT_PERIOD_S = 0.004
#: Large enough for any EGM message (they are a few hundred bytes).
MAX_DATAGRAM_BYTES = 65535
#: The socket's requested receive buffer: room for a few seconds of messages while the driver is busy.
RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
UINT32 = 2**32

#: EgmMCIState names (the motion control interface: whether EGM moves the arm).
MCI_STATES = {egm_pb2.EgmMCIState.MCI_UNDEFINED: "undefined", egm_pb2.EgmMCIState.MCI_ERROR: "error",
              egm_pb2.EgmMCIState.MCI_STOPPED: "stopped", egm_pb2.EgmMCIState.MCI_RUNNING: "running"}
MOTOR_STATES = {egm_pb2.EgmMotorState.MOTORS_UNDEFINED: "undefined", egm_pb2.EgmMotorState.MOTORS_ON: "on",
                egm_pb2.EgmMotorState.MOTORS_OFF: "off"}
RAPID_STATES = {egm_pb2.EgmRapidCtrlExecState.RAPID_UNDEFINED: "undefined",
                egm_pb2.EgmRapidCtrlExecState.RAPID_STOPPED: "stopped",
                egm_pb2.EgmRapidCtrlExecState.RAPID_RUNNING: "running"}

# Linux's socket options for receive time stamps and drop counts (Python's socket module lacks them).
_SO_TIMESTAMPNS = 35
_SO_RXQ_OVFL = 40
_TIMESPEC = struct.Struct("@ll")
_UINT32 = struct.Struct("@I")


class EgmError(RuntimeError):
    """Something went wrong on the EGM link."""


class EgmProtocolError(EgmError):
    """A datagram that is not a well-formed EGM message, or a message with a missing or non-finite value."""


def seq_diff(a: int, b: int) -> int:
    """``a - b`` for uint32 counters that wrap (seqno, tm): in [-2**31, 2**31)."""
    return (int(a) - int(b) + 2**31) % UINT32 - 2**31


@dataclass(frozen=True)
class RobotMessage:
    """What an ``EgmRobot`` says (SI): the robot's state in one EGM cycle.

    ``motors``, ``mci`` and ``rapid`` are the state names of :data:`MOTOR_STATES`,
    :data:`MCI_STATES` and :data:`RAPID_STATES`; ``X_BS_feedback`` is the measured pose of the
    robot's TCP as (position m, quaternion wxyz), if sent."""

    seqno: int
    tm_ms: int
    q_feedback: np.ndarray  # rad
    q_planned: Optional[np.ndarray] = None  # rad
    motors: str = "on"
    mci: str = "running"
    rapid: str = "running"
    convergence_met: bool = False
    pose_feedback: Optional[tuple[np.ndarray, np.ndarray]] = None  # (p m, q wxyz)

    @property
    def running(self) -> bool:
        """Whether EGM is moving the arm: motors on, the MCI running, RAPID running."""
        return self.motors == "on" and self.mci == "running" and self.rapid == "running"

    def describe_state(self) -> str:
        return f"motors {self.motors}, MCI {self.mci}, RAPID {self.rapid}"


@dataclass(frozen=True)
class SensorMessage:
    """What an ``EgmSensor`` says (SI): a joint target ``q`` (rad), or a pose target
    ``position`` (m) and ``quaternion`` (w, x, y, z) of the TCP in the correction frame."""

    seqno: int
    tm_ms: int
    q: Optional[np.ndarray] = None
    position: Optional[np.ndarray] = None
    quaternion: Optional[np.ndarray] = None
    arrival_s: float = field(default=0.0, compare=False)  # set by the receiver (its clock), not on the wire


def _finite(values: Sequence[float], what: str, count: Optional[int] = None) -> np.ndarray:
    v = np.asarray(list(values), dtype=float)
    if count is not None and v.shape != (count,):
        raise EgmProtocolError(f"{what}: expected {count} values, got {len(v)}")
    bad = np.flatnonzero(~np.isfinite(v))
    if len(bad):
        raise EgmProtocolError(f"{what}[{bad[0]}] is {v[bad[0]]}, not a finite number")
    return v


def _header(header: "egm_pb2.EgmHeader", seqno: int, tm_ms: int, mtype: int) -> None:
    header.seqno = int(seqno) % UINT32
    header.tm = int(tm_ms) % UINT32
    header.mtype = mtype


def _set_pose(pose: "egm_pb2.EgmPose", position_m: np.ndarray, quaternion_wxyz: np.ndarray) -> None:
    p = _finite(position_m, "position", 3) * 1e3
    q = _finite(quaternion_wxyz, "quaternion", 4)
    pose.pos.x, pose.pos.y, pose.pos.z = (float(v) for v in p)
    pose.orient.u0, pose.orient.u1, pose.orient.u2, pose.orient.u3 = (float(v) for v in q)


def _get_pose(pose: "egm_pb2.EgmPose", what: str) -> tuple[np.ndarray, np.ndarray]:
    if not (pose.HasField("pos") and pose.HasField("orient")):
        raise EgmProtocolError(f"{what}: a pose needs pos and orient")
    p = _finite([pose.pos.x, pose.pos.y, pose.pos.z], f"{what}.pos") * 1e-3
    q = _finite([pose.orient.u0, pose.orient.u1, pose.orient.u2, pose.orient.u3], f"{what}.orient")
    norm = float(np.linalg.norm(q))
    if not abs(norm - 1.0) < 1e-3:
        raise EgmProtocolError(f"{what}.orient: quaternion {q.tolist()} is not normalised (|q| = {norm:.6g})")
    return p, q / norm


def encode_robot(message: RobotMessage) -> bytes:
    """The ``EgmRobot`` bytes of ``message`` (joints in deg on the wire)."""
    robot = egm_pb2.EgmRobot()
    _header(robot.header, message.seqno, message.tm_ms, egm_pb2.EgmHeader.MSGTYPE_DATA)
    robot.feedBack.joints.joints.extend(np.degrees(_finite(message.q_feedback, "q_feedback", 6)).tolist())
    if message.pose_feedback is not None:
        _set_pose(robot.feedBack.cartesian, *message.pose_feedback)
    if message.q_planned is not None:
        robot.planned.joints.joints.extend(np.degrees(_finite(message.q_planned, "q_planned", 6)).tolist())
    robot.motorState.state = _code(MOTOR_STATES, message.motors, "motors")
    robot.mciState.state = _code(MCI_STATES, message.mci, "mci")
    robot.rapidExecState.state = _code(RAPID_STATES, message.rapid, "rapid")
    robot.mciConvergenceMet = bool(message.convergence_met)
    return robot.SerializeToString()


def _code(names: dict, name: str, what: str) -> int:
    for code, n in names.items():
        if n == name:
            return code
    raise ValueError(f"{what} must be one of {sorted(names.values())}, got {name!r}")


def _parse(message, data: bytes):
    """``message`` parsed from ``data``; EgmProtocolError if the bytes are not one."""
    try:
        message.ParseFromString(data)
    except DecodeError as e:
        raise EgmProtocolError(f"{len(data)} bytes that are not an {message.DESCRIPTOR.name} message ({e})") from None
    return message


def decode_robot(data: bytes) -> RobotMessage:
    """The :class:`RobotMessage` of an ``EgmRobot`` datagram; EgmProtocolError naming what is wrong."""
    robot = _parse(egm_pb2.EgmRobot(), data)
    if not (robot.HasField("header") and robot.header.HasField("seqno") and robot.header.HasField("tm")):
        raise EgmProtocolError("an EgmRobot message without header seqno and tm")
    seqno = robot.header.seqno
    if not (robot.HasField("feedBack") and robot.feedBack.HasField("joints")):
        raise EgmProtocolError(f"EgmRobot seqno {seqno}: no feedBack.joints")
    q = np.radians(_finite(robot.feedBack.joints.joints, f"EgmRobot seqno {seqno}: feedBack.joints (deg)", 6))
    planned = None
    if robot.HasField("planned") and robot.planned.HasField("joints"):
        planned = np.radians(_finite(robot.planned.joints.joints, f"EgmRobot seqno {seqno}: planned.joints (deg)", 6))
    pose = None
    if robot.feedBack.HasField("cartesian"):
        pose = _get_pose(robot.feedBack.cartesian, f"EgmRobot seqno {seqno}: feedBack.cartesian")
    return RobotMessage(
        seqno=seqno, tm_ms=robot.header.tm, q_feedback=q, q_planned=planned,
        motors=MOTOR_STATES.get(robot.motorState.state, "undefined") if robot.HasField("motorState") else "undefined",
        mci=MCI_STATES.get(robot.mciState.state, "undefined") if robot.HasField("mciState") else "undefined",
        rapid=(RAPID_STATES.get(robot.rapidExecState.state, "undefined") if robot.HasField("rapidExecState")
               else "undefined"),
        convergence_met=robot.mciConvergenceMet, pose_feedback=pose)


def encode_sensor(message: SensorMessage) -> bytes:
    """The ``EgmSensor`` bytes of ``message``: its joint target (deg), or its pose target (mm, quaternion)."""
    if (message.q is None) == (message.position is None):
        raise ValueError("an EgmSensor target is either joints (q) or a pose (position, quaternion)")
    sensor = egm_pb2.EgmSensor()
    _header(sensor.header, message.seqno, message.tm_ms, egm_pb2.EgmHeader.MSGTYPE_CORRECTION)
    if message.q is not None:
        sensor.planned.joints.joints.extend(np.degrees(_finite(message.q, "q", 6)).tolist())
    else:
        if message.quaternion is None:
            raise ValueError("a pose target needs a quaternion (w, x, y, z)")
        _set_pose(sensor.planned.cartesian, message.position, message.quaternion)
    return sensor.SerializeToString()


def decode_sensor(data: bytes) -> SensorMessage:
    """The :class:`SensorMessage` of an ``EgmSensor`` datagram; EgmProtocolError naming what is wrong."""
    sensor = _parse(egm_pb2.EgmSensor(), data)
    if not (sensor.HasField("header") and sensor.header.HasField("seqno")):
        raise EgmProtocolError("an EgmSensor message without header seqno")
    seqno, tm = sensor.header.seqno, sensor.header.tm
    planned = sensor.planned
    if planned.HasField("joints"):
        q = np.radians(_finite(planned.joints.joints, f"EgmSensor seqno {seqno}: planned.joints (deg)", 6))
        return SensorMessage(seqno, tm, q=q)
    if planned.HasField("cartesian"):
        p, quaternion = _get_pose(planned.cartesian, f"EgmSensor seqno {seqno}: planned.cartesian")
        return SensorMessage(seqno, tm, position=p, quaternion=quaternion)
    raise EgmProtocolError(f"EgmSensor seqno {seqno}: no planned joints or cartesian target")


@dataclass(frozen=True)
class Datagram:
    """One received datagram: its bytes, its sender and its arrival time (s, the wall clock)."""

    data: bytes
    sender: tuple[str, int]
    arrival_s: float


class EgmSocket:
    """A UDP socket bound to ``host:port`` (loopback by default; port 0 picks a free one).

    Each received :class:`Datagram` carries its arrival time: the kernel's receive time stamp on
    Linux, else the time it was read (both ``time.time()``'s clock). ``dropped`` counts the
    datagrams the kernel dropped for want of buffer (Linux only; 0 elsewhere)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *,
                 receive_buffer_bytes: int = RECEIVE_BUFFER_BYTES):
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(receive_buffer_bytes))
            self._sock.bind((host, int(port)))
        except OSError:
            self._sock.close()
            raise
        self._stamped = False
        self._dropped = 0
        if sys.platform.startswith("linux"):
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_RXQ_OVFL, 1)
                self._stamped = True
            except OSError:
                logger.debug("no kernel receive time stamps: arrival is the time a datagram is read")
        self._ancillary = socket.CMSG_SPACE(_TIMESPEC.size) + socket.CMSG_SPACE(_UINT32.size)

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()[:2]

    @property
    def dropped(self) -> int:
        """Datagrams the kernel dropped since the socket opened because its buffer was full."""
        return self._dropped

    @property
    def closed(self) -> bool:
        return self._sock.fileno() < 0

    def fileno(self) -> int:
        """The socket's file descriptor (for ``select``)."""
        return self._sock.fileno()

    def send(self, data: bytes, address: tuple[str, int]) -> None:
        self._sock.sendto(data, address)

    def receive(self, timeout_s: Optional[float]) -> Optional[Datagram]:
        """The next datagram, waiting up to ``timeout_s`` (0: only one already there); None if none came."""
        self._sock.settimeout(None if timeout_s is None else max(0.0, float(timeout_s)))
        try:
            if self._stamped:
                data, ancillary, _, sender = self._sock.recvmsg(MAX_DATAGRAM_BYTES, self._ancillary)
            else:
                data, sender = self._sock.recvfrom(MAX_DATAGRAM_BYTES)
                ancillary = []
        except (socket.timeout, BlockingIOError):
            return None
        arrival = None
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= _TIMESPEC.size:
                sec, nsec = _TIMESPEC.unpack_from(payload)
                arrival = sec + nsec * 1e-9
            elif level == socket.SOL_SOCKET and kind == _SO_RXQ_OVFL and len(payload) >= _UINT32.size:
                self._dropped = _UINT32.unpack_from(payload)[0]
        return Datagram(data, sender[:2], time.time() if arrival is None else arrival)

    def receive_pending(self) -> list[Datagram]:
        """Every datagram already received, oldest first, without waiting."""
        out = []
        while (datagram := self.receive(0.0)) is not None:
            out.append(datagram)
        return out

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> "EgmSocket":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wall_ms(epoch_s: float, now_s: Optional[float] = None) -> int:
    """Milliseconds since ``epoch_s`` (``time.time()``'s clock), as a uint32 ``tm``."""
    now = time.time() if now_s is None else now_s
    return int(math.floor((now - epoch_s) * 1e3)) % UINT32
