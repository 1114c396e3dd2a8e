"""An emulator of the RAPID socket server, backed by the IRB 120 model, for dry runs and tests.

``RapidEmulator`` speaks the server side of the protocol in
:mod:`pbts_drake.abb.rapid_protocol` (the lab's binary RAPID protocol) over TCP on the loopback interface by default, so that the
client, the RAPID driver and whole experiments can be run without an IRC5.

Behaviour (as the RAPID server):

- one client at a time; the listener keeps accepting after a client closes (99), disconnects or
  is dropped (the real server closes and re-creates its listening socket; keeping it open is the
  same for a client, minus the moment of refused connections, which the client retries anyway);
- the server's defaults: speed 100 mm/s and 50 deg/s, fine-point zone, TCP = tool0, work
  object = the base frame; the arm starts at the scenario's start configuration;
- motion replies (ack 1) are sent only when the move has finished; a move takes the time the set
  speeds imply (see *Timing*), multiplied by ``time_scale`` (0 makes moves instantaneous);
- an unreachable Cartesian target, a path through an unreachable pose, joint targets outside the
  joint limits, a non-unit quaternion (| |q| - 1 | > 1e-3), non-positive speeds or negative zone
  sizes are answered with ack 0 and change nothing (the arm does not move);
- an unknown command code is answered with ack 0 (after draining what the client sent with it,
  as the server reads one chunk per request);
- close (99) gets no reply; the connection is closed and the next client is accepted.

Frames (the TCP convention)
---------------------------
- ``B``: the robot base frame (the model's world frame).
- ``tool0``: ABB's flange frame ``tool0``: the model's ``link_6`` flange frame rotated +90 deg
  about y, so its z-axis points out of the flange (ABB's published IRB 120 frames; frame ``tool0``
  of ``sdf/irb120/irb120.sdf``).
- ``T``: the tool centre point. ``set_tcp(x, y, z, qw, qx, qy, qz)`` sets ``X_tool0_T`` (the tool
  frame in tool0, mm), as RAPID's ``tooldata.tframe``; the default is the identity (TCP = tool0).
  The lab's TacTip TCP is ``(0, 0, 89.1, 1, 0, 0, 0)``: the dome apex, z out of the flange.
- ``W``: the work object. ``set_work_object`` sets ``X_BW`` (as RAPID's ``wobjdata.oframe`` with
  ``uframe`` the identity); the default is the identity (``wobj0``).
- ``S``: the model's TacTip apex frame (``tactip_tip``), the frame the model's kinematics
  (``pbts_drake.station.make_station.MakeKinematics``) solves for; ``X_tool0_S`` is fixed by the model
  (including the scenario's sensor mounting offset).

The arm state is its joint angles q. ``get_pose`` returns ``X_WT = X_BW^-1 X_B_tool0(q) X_tool0_T``;
a Cartesian target ``X_WT`` is reached by solving the model's IK for
``X_BS = X_BW X_WT X_tool0_T^-1 X_tool0_S``.

Timing
------
Paths are cut into segments of at most 5 mm and 2 deg (2 deg per joint for ``move_joints``),
each solved by IK warm-started from the previous one, so the arm follows the path (straight line
for ``move_linear``, a circular arc for ``move_circular``, joint-space interpolation for
``move_joints``) and an unreachable pose on the way is found before anything moves. Each segment
takes ``max(tcp distance / linear speed, tcp reorientation / angular speed, max_i |dq_i| /
joint speed limit_i)``: the TCP speeds apply to ``move_joints`` too (RAPID's speeddata governs
MoveAbsJ as well), and the joint speed limits slow Cartesian moves near singularities. Orientation
is interpolated from the start to the end orientation by the shortest rotation (for MoveC the via
orientation is not used, as on the controller it only matters for the direction of reorientation).

Fault injection
---------------
``inject(fault)`` arms one fault for the next command only (a later inject replaces it; the
joint faults wait for the next ``get_joint_angles``, serving other commands normally):

- ``"close_mid_move"``: a motion command moves for half its duration, then the connection is
  closed with no reply and the arm stops where it is; another command: closed at once, unexecuted;
- ``"ack0_next"``: the command is not executed and answered with ack 0 (the 2-byte ack alone);
- ``"truncate_next_reply"``: the command is executed, then only the first half of its reply (at
  least one byte, never all) is sent and the connection is closed;
- ``"stall_next"``: no reply; with ``stall_s=None`` the server hangs on that connection (reading
  and discarding what arrives) until the client disconnects; with ``stall_s`` seconds it waits that
  long, then executes the command and replies late;
- ``"nan_joints"``: the next ``get_joint_angles`` is answered (ack 1) with NaN for joint
  ``joint`` (1..6, default 1) and the true angles for the others; the arm is unchanged;
- ``"out_of_limits_joints"``: likewise, with joint ``joint`` reported 5 deg past its upper limit;
- ``"drip"``: the command is executed, then its reply is sent one byte every ``drip_s`` seconds
  (default 0.1; each byte is preceded by the wait).

The reading faults are a lying encoder rather than a broken reply: well-formed, finite joints
within the limits that contradict where the arm is. They are not one-shot: armed with
``inject(fault, after_moves=N)``, they hold from the end of the Nth move after the inject (0: at
once) until :meth:`RapidEmulator.clear_reading_fault` or another reading fault, beside any one-shot
fault; ``get_joint_angles`` and ``get_pose`` report them, while the arm moves as commanded (its
true joints are :attr:`RapidEmulator.joint_angles_deg`):

- ``"offset_pose"``: the joints reported are the IK of the true sensor pose shifted by
  ``offset_mm`` (x, y, z in B; default ``(0, 30, 0)``: 30 mm to the side);
- ``"offset_joints"``: joint ``joint`` (1..6, default 1) reported ``offset_deg`` (default 1.2) off;
- ``"freeze_joints"``: the joints reported stay those at the end of the Nth move, however the arm
  moves after it.

A close (99) consumes an armed fault without effect. Every received request is appended, as its
raw bytes, to ``wire_log``, and every reply sent (in full or truncated) to ``reply_log``. Every
move the arm made (or began) is appended to ``moves`` (the last ``MOVE_LOG_LENGTH``), as a
:class:`MoveRecord`: its duration on the emulator's own clock (the speeds' times ``time_scale``,
not how long the machine took to serve it), the TCP's waypoints and whether it was completed.
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis, Quaternion
from pydrake.math import RigidTransform, RotationMatrix

from pbts_drake.abb.rapid_protocol import (
    ACK_ERROR,
    ACK_OK,
    COMMANDS,
    RAPID_RAWBYTES_MAX,
    RAPID_STRING_MAX,
    Command,
    CommandSpec,
    encode_ack,
    encode_reply,
)
from pbts_drake.core.kinematics import Irb120Kinematics, UnreachablePoseError

logger = logging.getLogger(__name__)

#: The one-shot faults (the next command, or the next get_joint_angles).
FAULTS = ("close_mid_move", "ack0_next", "truncate_next_reply", "stall_next", "nan_joints",
          "out_of_limits_joints", "drip")
#: The faults that persist from the Nth move on: the joints read back contradict the arm.
READING_FAULTS = ("offset_pose", "offset_joints", "freeze_joints")
#: The faults that corrupt the next get_joint_angles reply, however many commands come before it.
JOINT_FAULTS = ("nan_joints", "out_of_limits_joints")
#: The defaults of the reading faults: where ``offset_pose`` puts the sensor (mm, in B), how far
#: ``offset_joints`` turns its joint (deg).
DEFAULT_OFFSET_MM = (0.0, 30.0, 0.0)
DEFAULT_OFFSET_DEG = 1.2
#: How far past its upper limit ``out_of_limits_joints`` reports the joint.
OUT_OF_LIMITS_DEG = 5.0
DEFAULT_DRIP_S = 0.1

DEFAULT_LINEAR_SPEED_MM_S = 100.0
DEFAULT_ANGULAR_SPEED_DEG_S = 50.0
MAX_SEGMENT_MM = 5.0
MAX_SEGMENT_DEG = 2.0
MAX_SEGMENTS = 2000
QUATERNION_NORM_TOLERANCE = 1e-3
#: How many moves ``RapidEmulator.moves`` keeps (the newest).
MOVE_LOG_LENGTH = 10000
_POLL_S = 0.05


@dataclass(frozen=True)
class MoveRecord:
    """One move of the emulated arm (``RapidEmulator.moves``).

    ``duration_s`` is the move's planned duration, on the emulator's clock: each segment's time at
    the set speeds and joint speed limits, times ``time_scale`` (the reply waits for it in real
    time, so a move's exchange takes at least this long however loaded the machine is).
    ``tcp_path_mm`` holds the TCP position in the work object after each segment the arm reached
    (k x 3, mm; every segment when completed), ``completed`` is False for a move stopped part way
    (``close_mid_move``, ``stop()``), and then ``stopped_at_s`` says when, on the same clock
    (``duration_s`` when completed)."""

    name: str
    duration_s: float
    tcp_path_mm: np.ndarray
    completed: bool
    stopped_at_s: float


@dataclass
class Irb120Model:
    """The emulator's arm model: IK/FK of S and the fixed pose of S in tool0.

    One model may serve several emulators one after the other, not at the same time (the
    kinematics keeps a context).
    """

    kinematics: Irb120Kinematics
    X_tool0_S: RigidTransform
    q_start: np.ndarray  # rad


class _CommandRejected(Exception):
    """A command the server answers with ack 0."""


@dataclass(frozen=True)
class _Fault:
    """An armed fault and its options (see the module docstring)."""

    name: str
    stall_s: Optional[float] = None
    drip_s: float = DEFAULT_DRIP_S
    joint: int = 1


@dataclass
class _ReadingFault:
    """An armed reading fault (see the module docstring): active once ``moves_done >= start``."""

    name: str
    start: int  # the emulator's move count from which the readings are false
    joint: int = 1
    offset_deg: float = DEFAULT_OFFSET_DEG
    offset_mm: tuple[float, float, float] = DEFAULT_OFFSET_MM
    frozen_q: Optional[np.ndarray] = None  # freeze_joints: the joints reported once active (rad)
    logged: bool = False


def _pose_from_wire(values: Sequence[float], what: str) -> RigidTransform:
    """(x, y, z mm, qw, qx, qy, qz) -> RigidTransform (m); _CommandRejected on a non-unit quaternion."""
    v = np.asarray(values, dtype=float)
    q = v[3:7]
    norm = float(np.linalg.norm(q))
    if not abs(norm - 1.0) <= QUATERNION_NORM_TOLERANCE:
        raise _CommandRejected(f"{what}: quaternion {q.tolist()} is not normalised (|q| = {norm:.6g})")
    return RigidTransform(RotationMatrix(Quaternion(q / norm)), v[:3] * 1e-3)


def _pose_to_wire(X: RigidTransform) -> list[float]:
    q = X.rotation().ToQuaternion().wxyz()
    if q[0] < 0:
        q = -q
    return list(X.translation() * 1e3) + list(q)


def _angle_between(R_a: RotationMatrix, R_b: RotationMatrix) -> float:
    """Angle (rad) of the rotation taking R_a to R_b."""
    return (R_a.inverse() @ R_b).ToAngleAxis().angle()


class RapidEmulator:
    """TCP server emulating the IRC5's RAPID socket server (see module docstring).

    Args:
        host, port: where to listen (port 0 picks a free port; see ``address`` after start()).
        time_scale: multiplies every move's duration (1 = real time, 0 = instantaneous).
        model: the arm model (a station's: ``station.make_station.Irb120ModelOf``).
        q_start_deg: initial joint angles (default: the model's start configuration).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, time_scale: float = 1.0,
                 model: Irb120Model,
                 q_start_deg: Optional[Sequence[float]] = None,
                 serial: str = "120-EMULATOR", software_version: str = "6.99.00 pbts-drake emulator"):
        if not time_scale >= 0 or not math.isfinite(time_scale):
            raise ValueError(f"time_scale must be finite and >= 0, got {time_scale}")
        self._host = host
        self._requested_port = int(port)
        self.time_scale = float(time_scale)
        self._model = model
        self._kin = self._model.kinematics
        q0 = self._model.q_start if q_start_deg is None else np.radians(np.asarray(q_start_deg, dtype=float))
        if q0.shape != (6,) or self._kin.CheckLimits(q0) is not None:
            raise ValueError(f"bad start joint angles {np.degrees(q0).tolist()}: {self._kin.CheckLimits(q0)}")
        self._serial = serial
        self._software_version = software_version

        self._lock = threading.RLock()
        self._q = np.array(q0, dtype=float)
        self._X_tool0_T = RigidTransform()
        self._X_BW = RigidTransform()
        self._speed = (DEFAULT_LINEAR_SPEED_MM_S, DEFAULT_ANGULAR_SPEED_DEG_S)
        self._zone = (True, 0.0, 0.0, 0.0)
        self._fault: Optional[_Fault] = None
        self._reading_fault: Optional[_ReadingFault] = None
        self._moves_done = 0

        #: Raw bytes of every request received, in order.
        self.wire_log: list[bytes] = []
        #: Raw bytes of every reply sent (truncated ones as sent), in order.
        self.reply_log: list[bytes] = []
        #: The arm's moves, in order (see MoveRecord; the newest MOVE_LOG_LENGTH).
        self.moves: deque[MoveRecord] = deque(maxlen=MOVE_LOG_LENGTH)
        self.connections = 0

        self._stop = threading.Event()
        self._listener: Optional[socket.socket] = None
        self._thread: Optional[threading.Thread] = None
        self._conn: Optional[socket.socket] = None
        self._local_ip = host

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> "RapidEmulator":
        """Binds, listens and serves in a background thread; returns self."""
        if self._thread is not None:
            raise RuntimeError("the emulator is already started")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            listener.bind((self._host, self._requested_port))
        except OSError:
            listener.close()
            raise
        listener.listen(4)
        listener.settimeout(_POLL_S)
        self._listener = listener
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve_forever, name="rapid-emulator", daemon=True)
        self._thread.start()
        logger.info("RAPID emulator listening on %s:%d (time scale %g)", *self.address, self.time_scale)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stops serving (aborting a move in progress) and closes every socket."""
        self._stop.set()
        conn = self._conn
        if conn is not None:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("the RAPID emulator thread did not stop within %g s", timeout_s)
            self._thread = None
        if self._listener is not None:
            self._listener.close()
            self._listener = None
        logger.info("RAPID emulator stopped")

    def __enter__(self) -> "RapidEmulator":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the emulator listens on (after start())."""
        if self._listener is None:
            raise RuntimeError("the emulator is not started")
        host, port = self._listener.getsockname()[:2]
        return host, port

    def inject(self, fault: str, *, stall_s: Optional[float] = None, drip_s: Optional[float] = None,
               joint: Optional[int] = None, after_moves: Optional[int] = None,
               offset_mm: Optional[Sequence[float]] = None, offset_deg: Optional[float] = None) -> None:
        """Arms ``fault``: one of FAULTS for the next command only (the joint faults: for the next
        get_joint_angles), or one of READING_FAULTS from the end of the ``after_moves``-th move on
        (see the module docstring). ``stall_s`` is for stall_next, ``drip_s`` for drip, ``joint``
        (1..6) for the joint faults and offset_joints, ``offset_mm`` for offset_pose,
        ``offset_deg`` for offset_joints."""
        if fault not in FAULTS + READING_FAULTS:
            raise ValueError(f"unknown fault {fault!r}; expected one of {FAULTS + READING_FAULTS}")
        if fault in READING_FAULTS:
            self._inject_reading(fault, joint, after_moves, offset_mm, offset_deg)
            return
        if after_moves is not None or offset_mm is not None or offset_deg is not None:
            raise ValueError(f"after_moves, offset_mm and offset_deg are for {', '.join(READING_FAULTS)} only")
        if stall_s is not None and (fault != "stall_next" or not stall_s >= 0):
            raise ValueError("stall_s is a non-negative duration, for stall_next only")
        if drip_s is not None and (fault != "drip" or not 0 < drip_s < math.inf):
            raise ValueError("drip_s is a positive duration, for drip only")
        if joint is not None and (fault not in JOINT_FAULTS or joint not in range(1, 7)):
            raise ValueError(f"joint is 1..6, for {' and '.join(JOINT_FAULTS)} only")
        armed = _Fault(fault, stall_s, DEFAULT_DRIP_S if drip_s is None else float(drip_s),
                       1 if joint is None else int(joint))
        with self._lock:
            if self._fault is not None:
                logger.warning("fault %s replaces the armed fault %s", fault, self._fault.name)
            self._fault = armed

    def _inject_reading(self, fault: str, joint: Optional[int], after_moves: Optional[int],
                        offset_mm: Optional[Sequence[float]], offset_deg: Optional[float]) -> None:
        """Arms a reading fault (see :meth:`inject`), checking its options."""
        after_moves = 0 if after_moves is None else after_moves
        if isinstance(after_moves, bool) or not isinstance(after_moves, (int, np.integer)) or after_moves < 0:
            raise ValueError(f"after_moves is a move count >= 0, got {after_moves!r}")
        if joint is not None and (fault != "offset_joints" or joint not in range(1, 7)):
            raise ValueError(f"joint is 1..6, for {' and '.join(JOINT_FAULTS)} and offset_joints only")
        if offset_deg is not None and (fault != "offset_joints" or not math.isfinite(offset_deg)):
            raise ValueError("offset_deg is a finite angle (deg), for offset_joints only")
        if offset_mm is not None:
            offset_mm = tuple(float(v) for v in offset_mm)
            if fault != "offset_pose" or len(offset_mm) != 3 or not all(map(math.isfinite, offset_mm)):
                raise ValueError("offset_mm is 3 finite values (x, y, z mm in B), for offset_pose only")
        with self._lock:
            if self._reading_fault is not None:
                logger.warning("reading fault %s replaces %s", fault, self._reading_fault.name)
            armed = _ReadingFault(fault, self._moves_done + int(after_moves), 1 if joint is None else int(joint),
                                  DEFAULT_OFFSET_DEG if offset_deg is None else float(offset_deg),
                                  DEFAULT_OFFSET_MM if offset_mm is None else offset_mm)
            if fault == "freeze_joints" and after_moves == 0:
                armed.frozen_q = self._q.copy()
            self._reading_fault = armed
        logger.info("RAPID emulator: reading fault %s armed from move %d on", fault, armed.start)

    def clear_reading_fault(self) -> None:
        """Disarms the reading fault, if any: the joints read back are the arm's again."""
        with self._lock:
            self._reading_fault = None

    @property
    def moves_done(self) -> int:
        """How many moves the arm has made (or begun), all told (``moves`` keeps the newest only)."""
        return self._moves_done

    def _reported_q(self) -> np.ndarray:
        """The joints (rad) get_joint_angles and get_pose report: the arm's, or a reading fault's."""
        with self._lock:
            fault = self._reading_fault
            if fault is None or self._moves_done < fault.start:
                return self._q.copy()
            if fault.name == "freeze_joints":
                q = fault.frozen_q.copy()
            elif fault.name == "offset_joints":
                q = self._q.copy()
                q[fault.joint - 1] += math.radians(fault.offset_deg)
            else:
                X = self._kin.CalcSensorPose(self._q)
                X_offset = RigidTransform(X.rotation(), X.translation() + np.array(fault.offset_mm) * 1e-3)
                q = self._kin.Solve(X_offset, self._q)
            if not fault.logged:
                fault.logged = True
                logger.info("RAPID emulator: injected %s: the arm is at %s deg, the joints read %s deg", fault.name,
                            np.round(np.degrees(self._q), 3).tolist(), np.round(np.degrees(q), 3).tolist())
            return q

    # -- state (for tests and users) ---------------------------------------------------------

    @property
    def joint_angles_deg(self) -> np.ndarray:
        with self._lock:
            return np.degrees(self._q)

    @property
    def tcp_pose(self) -> np.ndarray:
        """The TCP pose in the work object, (x, y, z mm, qw, qx, qy, qz)."""
        with self._lock:
            return np.array(_pose_to_wire(self._X_WT(self._q)))

    @property
    def speed(self) -> tuple[float, float]:
        return self._speed

    @property
    def zone(self) -> tuple[bool, float, float, float]:
        return self._zone

    @property
    def tcp(self) -> np.ndarray:
        return np.array(_pose_to_wire(self._X_tool0_T))

    @property
    def work_object(self) -> np.ndarray:
        return np.array(_pose_to_wire(self._X_BW))

    # -- frames ------------------------------------------------------------------------------

    def _X_BT(self, q: np.ndarray) -> RigidTransform:
        X_BS = self._kin.CalcSensorPose(q)
        return X_BS @ self._model.X_tool0_S.inverse() @ self._X_tool0_T

    def _X_WT(self, q: np.ndarray) -> RigidTransform:
        return self._X_BW.inverse() @ self._X_BT(q)

    # -- serving -----------------------------------------------------------------------------

    def _serve_forever(self) -> None:
        while not self._stop.is_set():
            try:
                conn, peer = self._listener.accept()
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                break
            self.connections += 1
            logger.info("RAPID emulator: client connected from %s:%d", *peer[:2])
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(_POLL_S)
            self._local_ip = conn.getsockname()[0]
            self._conn = conn
            try:
                self._serve_connection(conn)
            except OSError as e:
                logger.info("RAPID emulator: connection lost: %s", e)
            finally:
                self._conn = None
                try:
                    conn.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                conn.close()
                logger.info("RAPID emulator: connection closed; listening again")

    def _recv_exact(self, conn: socket.socket, n: int) -> Optional[bytes]:
        """n bytes, or None at EOF or stop (the server waits for requests without a timeout)."""
        data = bytearray()
        while len(data) < n:
            if self._stop.is_set():
                return None
            try:
                chunk = conn.recv(n - len(data))
            except (socket.timeout, TimeoutError):
                continue
            except OSError:
                return None
            if not chunk:
                if data:
                    logger.warning("RAPID emulator: client closed after %d of %d request bytes", len(data), n)
                return None
            data += chunk
        return bytes(data)

    def _drain(self, conn: socket.socket) -> bytes:
        """What the client sent along with an unknown code (one chunk, as RAPID's SocketReceive)."""
        data = bytearray()
        while len(data) < RAPID_RAWBYTES_MAX:
            ready, _, _ = select.select([conn], [], [], 0.02)
            if not ready:
                break
            try:
                chunk = conn.recv(RAPID_RAWBYTES_MAX - len(data))
            except (socket.timeout, TimeoutError):
                break
            if not chunk:
                break
            data += chunk
        return bytes(data)

    def _send(self, conn: socket.socket, reply: bytes) -> None:
        self.reply_log.append(reply)
        conn.sendall(reply)

    def _send_dripping(self, conn: socket.socket, reply: bytes, drip_s: float) -> None:
        """Sends ``reply`` one byte every ``drip_s`` (until stop()); logs what was sent."""
        logger.info("RAPID emulator: injected drip: %d bytes, one every %g s", len(reply), drip_s)
        sent = 0
        try:
            for sent in range(len(reply)):
                if self._stop.wait(drip_s):
                    return
                conn.sendall(reply[sent:sent + 1])
            sent = len(reply)
        finally:
            self.reply_log.append(reply[:sent])

    def _take_fault(self, spec: Optional[CommandSpec]) -> Optional[_Fault]:
        """The armed fault, disarmed, if it applies to a request for ``spec`` (None: unknown code)."""
        with self._lock:
            fault = self._fault
            if fault is not None and fault.name in JOINT_FAULTS \
                    and (spec is None or spec.code not in (Command.GET_JOINT_ANGLES, Command.CLOSE)):
                return None  # waits for the next get_joint_angles
            self._fault = None
        return fault

    def _corrupt_joints(self, fault: _Fault) -> bytes:
        """An OK get_joint_angles reply with joint ``fault.joint`` corrupted (see the module docstring)."""
        q_deg = self.joint_angles_deg
        i = fault.joint - 1
        q_deg[i] = math.nan if fault.name == "nan_joints" else \
            math.degrees(self._kin.position_upper_limits[i]) + OUT_OF_LIMITS_DEG
        logger.info("RAPID emulator: injected %s: get_joint_angles answers %s", fault.name, q_deg.tolist())
        return struct.pack(">H" + COMMANDS[Command.GET_JOINT_ANGLES].reply_format, ACK_OK, *q_deg)

    def _serve_connection(self, conn: socket.socket) -> None:
        while not self._stop.is_set():
            head = self._recv_exact(conn, 2)
            if head is None:
                return
            (code,) = struct.unpack(">H", head)
            spec = COMMANDS.get(code)
            if spec is None:
                raw = head + self._drain(conn)
            else:
                body = self._recv_exact(conn, spec.request_size - 2)
                if body is None:
                    return
                raw = head + body
            self.wire_log.append(raw)
            armed = self._take_fault(spec)
            fault = armed.name if armed is not None else None
            if spec is None:
                logger.warning("RAPID emulator: unknown command %d (%d bytes): ack 0", code, len(raw))
                self._send(conn, encode_ack(ACK_ERROR))
                continue
            if spec.code == Command.CLOSE:
                logger.info("RAPID emulator: client sent close (99)")
                return
            params = struct.unpack_from(">" + spec.request_format, raw, 2)
            logger.debug("RAPID emulator: %s %s%s", spec.name, np.round(params, 4).tolist(),
                         f" [fault {fault}]" if fault else "")
            if fault == "ack0_next":
                self._send(conn, encode_ack(ACK_ERROR))
                continue
            if fault == "close_mid_move":
                if spec.is_motion:
                    self._execute(spec, params, abort_fraction=0.5)
                logger.info("RAPID emulator: injected close during %s", spec.name)
                return
            if fault == "stall_next":
                if armed.stall_s is None:
                    self._hang(conn, spec)
                    return
                if self._stop.wait(armed.stall_s):
                    return
            if fault in JOINT_FAULTS:
                self._send(conn, self._corrupt_joints(armed))
                continue
            reply = self._execute(spec, params)
            if fault == "drip":
                self._send_dripping(conn, reply, armed.drip_s)
                continue
            if fault == "truncate_next_reply":
                cut = max(1, min(len(reply) - 1, len(reply) // 2))
                logger.info("RAPID emulator: injected truncated reply to %s (%d of %d bytes)",
                            spec.name, cut, len(reply))
                self._send(conn, reply[:cut])
                return
            self._send(conn, reply)

    def _hang(self, conn: socket.socket, spec: CommandSpec) -> None:
        logger.info("RAPID emulator: injected stall: %s is never answered", spec.name)
        while not self._stop.is_set():
            ready, _, _ = select.select([conn], [], [], _POLL_S)
            if ready:
                try:
                    data = conn.recv(RAPID_RAWBYTES_MAX)
                except OSError:
                    return
                if not data:
                    return
                logger.debug("RAPID emulator (stalled): discarded %d bytes", len(data))

    # -- commands ----------------------------------------------------------------------------

    def _execute(self, spec: CommandSpec, params: tuple, abort_fraction: Optional[float] = None) -> bytes:
        """Performs one command and returns its reply bytes (ack 0 if it is rejected)."""
        try:
            values = self._perform(spec, params, abort_fraction)
        except _CommandRejected as e:
            logger.warning("RAPID emulator: %s rejected (ack 0): %s", spec.name, e)
            return encode_ack(ACK_ERROR)
        return encode_reply(spec.code, *values)

    def _perform(self, spec: CommandSpec, p: tuple, abort_fraction: Optional[float]) -> tuple:
        code = spec.code
        if code == Command.GET_INFO:
            info = f"{self._serial}, {self._software_version}, IRB 120-3/0.58, {self._local_ip}"
            return (info.encode("ascii", "replace")[:RAPID_STRING_MAX].decode("ascii"),)
        if code == Command.GET_JOINT_ANGLES:
            return tuple(np.degrees(self._reported_q()))
        if code == Command.GET_POSE:
            q = self._reported_q()
            with self._lock:
                return tuple(_pose_to_wire(self._X_WT(q)))
        if code == Command.SET_TCP:
            X = _pose_from_wire(p, "set_tcp")
            with self._lock:
                self._X_tool0_T = X
            return ()
        if code == Command.SET_WORK_OBJECT:
            X = _pose_from_wire(p, "set_work_object")
            with self._lock:
                self._X_BW = X
            return ()
        if code == Command.SET_SPEED:
            linear, angular = p
            if not (linear > 0 and angular > 0 and math.isfinite(linear) and math.isfinite(angular)):
                raise _CommandRejected(f"speeds must be positive, got {linear} mm/s, {angular} deg/s")
            with self._lock:
                self._speed = (float(linear), float(angular))
            return ()
        if code == Command.SET_ZONE:
            flag, pzone_tcp, pzone_ori, zone_ori = p
            if flag == 1:
                zone = (True, 0.0, 0.0, 0.0)
            else:
                if not min(pzone_tcp, pzone_ori, zone_ori) >= 0:
                    raise _CommandRejected(f"zone sizes must be >= 0, got {pzone_tcp}, {pzone_ori}, {zone_ori}")
                zone = (False, float(pzone_tcp), float(pzone_ori), float(zone_ori))
            with self._lock:
                self._zone = zone
            return ()
        if code == Command.MOVE_JOINTS:
            qs, durations = self._plan_joints(np.radians(np.asarray(p, dtype=float)))
        elif code == Command.MOVE_LINEAR:
            qs, durations = self._plan_linear(_pose_from_wire(p, "move_linear"))
        elif code == Command.MOVE_CIRCULAR:
            qs, durations = self._plan_circular(_pose_from_wire(p[:7], "move_circular via"),
                                                _pose_from_wire(p[7:], "move_circular end"))
        else:  # pragma: no cover (every code of the table is handled above)
            raise _CommandRejected(f"{spec.name} is not implemented")
        self._run(spec.name, qs, durations, abort_fraction)
        return ()

    # -- motion ------------------------------------------------------------------------------

    def _segment_duration(self, X_a: RigidTransform, X_b: RigidTransform, q_a: np.ndarray, q_b: np.ndarray) -> float:
        linear, angular = self._speed
        distance_mm = np.linalg.norm(X_b.translation() - X_a.translation()) * 1e3
        angle_deg = math.degrees(_angle_between(X_a.rotation(), X_b.rotation()))
        joint_s = float(np.max(np.abs(q_b - q_a) / self._kin.velocity_limits))
        return self.time_scale * max(distance_mm / linear, angle_deg / angular, joint_s)

    def _plan_cartesian(self, path: Callable[[float], RigidTransform], length_mm: float,
                        angle_deg: float, what: str) -> tuple[list[np.ndarray], list[float]]:
        """IK along ``path(s)`` (X_BT for s in [0, 1]); _CommandRejected where it is unreachable."""
        with self._lock:  # the kinematics' context is shared with the state properties
            return self._plan_cartesian_locked(path, length_mm, angle_deg, what)

    def _plan_cartesian_locked(self, path, length_mm, angle_deg, what):
        n = int(min(MAX_SEGMENTS, max(1, math.ceil(max(length_mm / MAX_SEGMENT_MM, angle_deg / MAX_SEGMENT_DEG)))))
        q = self._q.copy()
        X_T_S = self._X_tool0_T.inverse() @ self._model.X_tool0_S
        try:  # the target first: a clear message, and no path search for a target out of reach
            self._kin.Solve(path(1.0) @ X_T_S, q)
        except UnreachablePoseError as e:
            raise _CommandRejected(f"{what}: the target is unreachable: {e}") from None
        X_prev = path(0.0)
        qs, durations = [], []
        for i in range(1, n + 1):
            X_BT = path(i / n)
            try:
                q_next = self._kin.Solve(X_BT @ X_T_S, q)
            except UnreachablePoseError as e:
                where = "the target" if i == n else f"a pose {100.0 * i / n:.0f}% along the path"
                raise _CommandRejected(f"{what}: {where} is unreachable: {e}") from None
            durations.append(self._segment_duration(X_prev, X_BT, q, q_next))
            qs.append(q_next)
            q, X_prev = q_next, X_BT
        return qs, durations

    def _orientation_path(self, R0: RotationMatrix, R1: RotationMatrix) -> tuple[Callable[[float], RotationMatrix], float]:
        aa = (R0.inverse() @ R1).ToAngleAxis()
        angle, axis = aa.angle(), aa.axis()
        return (lambda s: R0 @ RotationMatrix(AngleAxis(s * angle, axis))), math.degrees(angle)

    def _plan_linear(self, X_WT_target: RigidTransform):
        with self._lock:
            X_B0 = self._X_BT(self._q)
            X_B1 = self._X_BW @ X_WT_target
        p0, p1 = X_B0.translation(), X_B1.translation()
        rotation, angle_deg = self._orientation_path(X_B0.rotation(), X_B1.rotation())

        def path(s: float) -> RigidTransform:
            if s >= 1.0:
                return X_B1
            return RigidTransform(rotation(s), p0 + s * (p1 - p0))

        return self._plan_cartesian(path, np.linalg.norm(p1 - p0) * 1e3, angle_deg, "move_linear")

    def _plan_circular(self, X_W_via: RigidTransform, X_W_end: RigidTransform):
        with self._lock:
            X_B0 = self._X_BT(self._q)
            X_Bv = self._X_BW @ X_W_via
            X_B1 = self._X_BW @ X_W_end
        p0, pv, p1 = X_B0.translation(), X_Bv.translation(), X_B1.translation()
        a, b = pv - p0, p1 - p0
        if min(np.linalg.norm(a), np.linalg.norm(b), np.linalg.norm(p1 - pv)) < 1e-4:
            raise _CommandRejected("move_circular: start, via and end points must be at least 0.1 mm apart")
        normal = np.cross(a, b)
        if np.linalg.norm(normal) < 1e-4 * np.linalg.norm(a) * np.linalg.norm(b):
            raise _CommandRejected("move_circular: start, via and end points are collinear: no circle")
        normal /= np.linalg.norm(normal)
        # Circumcentre of the triangle (p0, pv, p1).
        axb = np.cross(a, b)
        center = p0 + (np.dot(a, a) * np.cross(b, axb) + np.dot(b, b) * np.cross(axb, a)) / (2.0 * np.dot(axb, axb))
        radius = np.linalg.norm(p0 - center)
        u = (p0 - center) / radius
        w = np.cross(normal, u)

        def angle_of(p: np.ndarray) -> float:
            d = p - center
            return math.atan2(np.dot(d, w), np.dot(d, u)) % (2.0 * math.pi)

        sweep = angle_of(p1)  # p0 -> pv -> p1 runs counter-clockwise about `normal`
        rotation, angle_deg = self._orientation_path(X_B0.rotation(), X_B1.rotation())

        def path(s: float) -> RigidTransform:
            if s >= 1.0:
                return X_B1
            phi = s * sweep
            return RigidTransform(rotation(s), center + radius * (math.cos(phi) * u + math.sin(phi) * w))

        return self._plan_cartesian(path, radius * sweep * 1e3, angle_deg, "move_circular")

    def _plan_joints(self, q_target: np.ndarray):
        reason = self._kin.CheckLimits(q_target)
        if reason is not None:
            raise _CommandRejected(f"move_joints: {reason}")
        with self._lock:  # the kinematics' context is shared with the state properties
            return self._plan_joints_locked(q_target)

    def _plan_joints_locked(self, q_target: np.ndarray):
        q0 = self._q.copy()
        X_T_S = self._X_tool0_T.inverse() @ self._model.X_tool0_S
        max_step_deg = float(np.max(np.abs(np.degrees(q_target - q0))))
        n = int(min(MAX_SEGMENTS, max(1, math.ceil(max_step_deg / MAX_SEGMENT_DEG))))
        qs, durations = [], []
        q_prev = q0
        X_prev = self._kin.CalcSensorPose(q0) @ X_T_S.inverse()
        for i in range(1, n + 1):
            q = q_target if i == n else q0 + (i / n) * (q_target - q0)
            X = self._kin.CalcSensorPose(q) @ X_T_S.inverse()
            durations.append(self._segment_duration(X_prev, X, q_prev, q))
            qs.append(np.array(q, dtype=float))
            q_prev, X_prev = q, X
        return qs, durations

    def _run(self, name: str, qs: list[np.ndarray], durations: list[float], abort_fraction: Optional[float]) -> None:
        """Moves along ``qs`` in real time (scaled); stops early at ``abort_fraction`` of the duration."""
        total = float(sum(durations))
        abort_at = None if abort_fraction is None else abort_fraction * total
        logger.debug("RAPID emulator: %s takes %.3f s in %d segments", name, total, len(qs))
        with self._lock:  # the kinematics' context is shared with the state properties
            path_mm = np.array([self._X_WT(q).translation() * 1e3 for q in qs]).reshape(-1, 3)

        def record(segments_done: int, stopped_at_s: float) -> None:
            self.moves.append(MoveRecord(name, total, path_mm[:segments_done], segments_done == len(qs),
                                         stopped_at_s))
            with self._lock:
                self._moves_done += 1
                fault = self._reading_fault
                if fault is not None and fault.name == "freeze_joints" and fault.frozen_q is None \
                        and self._moves_done >= fault.start:
                    fault.frozen_q = self._q.copy()  # freeze_joints: the joints at the end of the Nth move

        t0 = time.monotonic()
        elapsed = 0.0
        for i, (q, dt) in enumerate(zip(qs, durations)):
            before = elapsed
            elapsed += dt
            if abort_at is not None and elapsed > abort_at:
                self._stop.wait(max(0.0, t0 + abort_at - time.monotonic()))
                logger.info("RAPID emulator: %s stopped after %.3f of %.3f s", name, abort_at, total)
                record(i, abort_at)
                return
            if self._stop.wait(max(0.0, t0 + elapsed - time.monotonic())):
                logger.info("RAPID emulator: %s aborted by stop()", name)
                record(i, before)
                return
            with self._lock:
                self._q = q
        record(len(qs), total)
