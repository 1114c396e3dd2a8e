"""Client for the binary socket protocol of the RAPID server that labs run on the IRB 120's IRC5.

This module has no Drake import (stdlib and numpy only), so it can be used, and tested, on its own.

The wire format
---------------
- TCP, server port 5000 by default.
- A request is a big-endian ``uint16`` command code followed by big-endian ``float32`` parameters
  (``set_zone`` alone has a ``uint16`` flag before its three floats).
- A reply is a big-endian ``uint16`` acknowledgement (1 = OK, 0 = error) followed by a payload
  whose size follows from the command. There is no length prefix and no terminator.
- Units on the wire: millimetres and degrees; quaternions are ``(qw, qx, qy, qz)``.
- Motion commands are answered only when the motion has finished, so the reply is the "move
  done" signal. Their receive timeout is therefore a separate, longer one (``move_timeout_s``).
- ``close`` (99) has no reply; the server closes the socket and listens again.
- Every float in a request or a reply is finite: the client refuses to send a non-finite value,
  and a reply carrying one is a :class:`RapidProtocolError` naming the field.

An error reply is the 2-byte ack 0 alone (the server sends no payload with it), so the client
never reads a payload after ack 0.

Deadlines
---------
A command's timeout is a deadline for its whole exchange: it starts before the request is sent,
and the request and every byte of the reply must be through by then, however the bytes arrive.
Bytes trickling in do not extend it, so a server that drips its reply one byte at a time is a
:class:`RapidTimeoutError` at the deadline, like one that does not answer at all.

The length of ``get_info``'s reply
----------------------------------
``get_info`` answers ack 1 followed by ASCII text ("serial, software version, robot type, LAN
ip") with no length prefix and no terminator. The server packs the ack and the text into one
RAPID ``rawbytes`` message and sends it with one ``SocketSend``; a ``rawbytes`` holds at most
1024 bytes (and a RAPID ``string`` at most 80 characters). The client therefore reads:

1. the 2-byte ack;
2. at least one byte of text;
3. further text until the connection has been quiet for ``info_idle_s`` (default 0.1 s) or the
   1024-byte ``rawbytes`` limit (ack included) is reached, whichever comes first;

all of it before the reply deadline. Text still arriving at the deadline (no quiet of
``info_idle_s`` seen yet) is a :class:`RapidTimeoutError` naming get_info: the text is returned
only once it is known to be complete, never in part. Every ``get_info`` therefore costs at least
``info_idle_s`` and needs ``reply_timeout_s`` above it; it is meant for start-up, not for a
control loop. The connection closing while the text is read is a :class:`RapidConnectionError`.

Errors and the FAULTED state
----------------------------
Every failure on the wire raises a subclass of :class:`RapidError`:

- :class:`RapidConnectionError`: cannot connect, not connected, or the peer closed the
  connection (a short read reports "connection closed after k of n bytes");
- :class:`RapidCommandError`: the server answered ack 0; the message names the command;
- :class:`RapidTimeoutError`: no (complete) reply within the timeout; names command and timeout;
- :class:`RapidProtocolError`: an acknowledgement that is neither 0 nor 1, or a reply value that
  is not finite (NaN or infinite).

After any of these the client is FAULTED: the byte stream may be out of step with the server
(a late reply may still arrive), so every later command raises :class:`RapidFaultedError` until
:meth:`RapidClient.reset` (reconnect to the same server) or :meth:`RapidClient.connect`.
Invalid arguments (wrong length, non-finite values) raise ``ValueError`` before anything is sent;
they leave the connection in step and do not fault the client.
"""

from __future__ import annotations

import enum
import logging
import math
import socket
import struct
import threading
import time
from dataclasses import dataclass
from typing import Iterable, Optional, Sequence

import numpy as np

logger = logging.getLogger(__name__)

#: The server's default TCP port.
DEFAULT_PORT = 5000
#: The IRC5 service port address the server usually listens on.
DEFAULT_HOST = "192.168.125.1"

ACK_ERROR = 0
ACK_OK = 1

#: Size of the acknowledgement that starts every reply.
ACK_SIZE = 2
#: The largest message a RAPID ``rawbytes`` can hold (the ``get_info`` reply, ack included).
RAPID_RAWBYTES_MAX = 1024
#: The longest RAPID ``string``.
RAPID_STRING_MAX = 80


class Command(enum.IntEnum):
    """The server's command codes."""

    GET_INFO = 0
    MOVE_JOINTS = 1
    MOVE_LINEAR = 2
    MOVE_CIRCULAR = 3
    SET_TCP = 4
    SET_WORK_OBJECT = 5
    SET_SPEED = 6
    SET_ZONE = 7
    GET_JOINT_ANGLES = 8
    GET_POSE = 9
    CLOSE = 99


@dataclass(frozen=True)
class CommandSpec:
    """One row of the protocol table.

    ``request_format`` and ``reply_format`` are :mod:`struct` formats without the byte-order
    character and without the leading code/ack ``H``. ``reply_format`` is None where the reply
    payload has no fixed size (``get_info``); ``has_reply`` is False for ``close``.
    ``reply_fields`` names the reply's values, for error messages.
    """

    code: int
    name: str
    request_format: str
    reply_format: Optional[str]
    has_reply: bool = True
    is_motion: bool = False
    reply_fields: tuple[str, ...] = ()

    @property
    def request_size(self) -> int:
        """Bytes of a request, code included."""
        return struct.calcsize(">H" + self.request_format)

    @property
    def reply_payload_size(self) -> Optional[int]:
        """Bytes of an OK reply after the ack (None: variable, see get_info; 0 for no payload)."""
        if not self.has_reply:
            return 0
        if self.reply_format is None:
            return None
        return struct.calcsize(">" + self.reply_format)

    @property
    def num_request_values(self) -> int:
        return len(struct.unpack(">" + self.request_format, bytes(struct.calcsize(">" + self.request_format))))


#: The protocol table, by code.
COMMANDS: dict[int, CommandSpec] = {spec.code: spec for spec in (
    CommandSpec(Command.GET_INFO, "get_info", "", None),
    CommandSpec(Command.MOVE_JOINTS, "move_joints", "6f", "", is_motion=True),
    CommandSpec(Command.MOVE_LINEAR, "move_linear", "7f", "", is_motion=True),
    CommandSpec(Command.MOVE_CIRCULAR, "move_circular", "14f", "", is_motion=True),
    CommandSpec(Command.SET_TCP, "set_tcp", "7f", ""),
    CommandSpec(Command.SET_WORK_OBJECT, "set_work_object", "7f", ""),
    CommandSpec(Command.SET_SPEED, "set_speed", "2f", ""),
    CommandSpec(Command.SET_ZONE, "set_zone", "H3f", ""),
    CommandSpec(Command.GET_JOINT_ANGLES, "get_joint_angles", "", "6f",
                reply_fields=tuple(f"joint_{i} (deg)" for i in range(1, 7))),
    CommandSpec(Command.GET_POSE, "get_pose", "", "7f",
                reply_fields=("x (mm)", "y (mm)", "z (mm)", "qw", "qx", "qy", "qz")),
    CommandSpec(Command.CLOSE, "close", "", None, has_reply=False),
)}
#: The protocol table, by command name.
COMMANDS_BY_NAME: dict[str, CommandSpec] = {spec.name: spec for spec in COMMANDS.values()}


def command_spec(code: int) -> CommandSpec:
    """The table row of ``code``; ValueError for a code the protocol does not define."""
    try:
        return COMMANDS[int(code)]
    except KeyError:
        raise ValueError(f"unknown RAPID command code {code}; known: {sorted(COMMANDS)}") from None


def command_name(code: int) -> str:
    spec = COMMANDS.get(int(code))
    return spec.name if spec is not None else f"command {code}"


# ----------------------------------------------------------------------------------------------
# Errors
# ----------------------------------------------------------------------------------------------


class RapidError(RuntimeError):
    """Base of every error of the RAPID client."""


class RapidConnectionError(RapidError, ConnectionError):
    """Cannot connect, not connected, or the server closed the connection."""


class RapidCommandError(RapidError):
    """The server answered a command with ack 0."""

    def __init__(self, message: str, command: str = ""):
        super().__init__(message)
        self.command = command


class RapidTimeoutError(RapidError, TimeoutError):
    """No complete reply within the timeout."""

    def __init__(self, message: str, command: str = "", timeout_s: float = math.nan):
        super().__init__(message)
        self.command = command
        self.timeout_s = timeout_s


class RapidProtocolError(RapidError):
    """A reply that does not follow the protocol (an ack neither 0 nor 1)."""


class RapidFaultedError(RapidError):
    """The client is FAULTED by an earlier error and refuses commands until reset()/connect()."""


# ----------------------------------------------------------------------------------------------
# Pure encoding and decoding
# ----------------------------------------------------------------------------------------------


def _check_float32(values: Sequence[float], what: str) -> list[float]:
    out = []
    for v in values:
        f = float(v)
        if not math.isfinite(f) or abs(f) > 3.4028234663852886e38:
            raise ValueError(f"{what}: {f!r} is not a finite float32")
        out.append(f)
    return out


def encode_request(code: int, *params) -> bytes:
    """The bytes of one request: ``>H`` code, then the command's parameters.

    ``params`` are the flat values of the command's ``request_format`` (for ``set_zone``: the
    point-motion flag (bool or 0/1), then three floats). ValueError on a wrong count or value.
    """
    spec = command_spec(code)
    if len(params) != spec.num_request_values:
        raise ValueError(f"{spec.name} takes {spec.num_request_values} parameters, got {len(params)}")
    if spec.code == Command.SET_ZONE:
        flag = params[0]
        if flag not in (0, 1) and not isinstance(flag, (bool, np.bool_)):
            raise ValueError(f"set_zone: point_motion flag must be 0/1 or a bool, got {flag!r}")
        values = [int(bool(flag))] + _check_float32(params[1:], spec.name)
    else:
        values = _check_float32(params, spec.name)
    return struct.pack(">H" + spec.request_format, spec.code, *values)


def decode_request(data: bytes) -> tuple[int, tuple]:
    """Inverse of :func:`encode_request` for a known code: ``(code, params)``.

    ValueError for an unknown code or a size that is not the command's request size.
    """
    if len(data) < 2:
        raise ValueError(f"a request has at least 2 bytes, got {len(data)}")
    (code,) = struct.unpack_from(">H", data)
    spec = command_spec(code)
    if len(data) != spec.request_size:
        raise ValueError(f"{spec.name} request has {spec.request_size} bytes, got {len(data)}")
    return code, struct.unpack_from(">" + spec.request_format, data, 2)


def encode_ack(ack: int) -> bytes:
    return struct.pack(">H", int(ack))


def decode_ack(data: bytes) -> int:
    if len(data) != ACK_SIZE:
        raise ValueError(f"an ack is {ACK_SIZE} bytes, got {len(data)}")
    return struct.unpack(">H", data)[0]


def encode_reply(code: int, *values) -> bytes:
    """An OK reply (ack 1 and payload) to ``code``; for get_info pass the text."""
    spec = command_spec(code)
    if not spec.has_reply:
        raise ValueError(f"{spec.name} has no reply")
    if spec.reply_format is None:  # get_info
        (text,) = values
        raw = text.encode("ascii")
        if ACK_SIZE + len(raw) > RAPID_RAWBYTES_MAX:
            raise ValueError(f"get_info text longer than a RAPID rawbytes ({len(raw)} bytes)")
        return encode_ack(ACK_OK) + raw
    return struct.pack(">H" + spec.reply_format, ACK_OK, *_check_float32(values, spec.name))


def decode_reply(code: int, payload: bytes):
    """The payload of an OK reply (after the ack) to ``code``, decoded.

    get_info: str; get_joint_angles: (6,) deg; get_pose: (7,) (x, y, z mm, qw, qx, qy, qz);
    other commands: None (their payload must be empty). ValueError for a payload of the wrong
    size; :class:`RapidProtocolError` for a non-finite value, naming its field.
    """
    spec = command_spec(code)
    if spec.reply_format is None:
        if not spec.has_reply:
            raise ValueError(f"{spec.name} has no reply")
        return payload.decode("ascii", errors="replace").strip()
    size = spec.reply_payload_size
    if len(payload) != size:
        raise ValueError(f"{spec.name} reply payload has {size} bytes, got {len(payload)}")
    if size == 0:
        return None
    values = np.array(struct.unpack(">" + spec.reply_format, payload), dtype=float)
    bad = ~np.isfinite(values)
    if bad.any():
        i = int(np.argmax(bad))
        raise RapidProtocolError(f"{spec.name} reply: {spec.reply_fields[i]} is {values[i]}, not a finite number")
    return values


# ----------------------------------------------------------------------------------------------
# Quaternions (w, x, y, z) and 7-vector poses (x, y, z mm, qw, qx, qy, qz)
# ----------------------------------------------------------------------------------------------


def normalize_quaternion(q_wxyz: Iterable[float]) -> np.ndarray:
    q = np.asarray(list(q_wxyz), dtype=float)
    if q.shape != (4,):
        raise ValueError(f"a quaternion has 4 values (w, x, y, z), got {q.shape}")
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"cannot normalise the quaternion {q.tolist()}")
    return q / norm


def quaternion_to_matrix(q_wxyz: Iterable[float]) -> np.ndarray:
    """3x3 rotation matrix of a (w, x, y, z) quaternion (normalised first)."""
    w, x, y, z = normalize_quaternion(q_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) quaternion of a rotation matrix, with w >= 0."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"a rotation matrix is 3x3, got {R.shape}")
    trace = np.trace(R)
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = normalize_quaternion(q)
    return -q if q[0] < 0 else q


def as_pose7(pose: Iterable[float], what: str = "pose") -> np.ndarray:
    """``pose`` as a float array (7,): (x, y, z mm, qw, qx, qy, qz); ValueError otherwise."""
    if isinstance(pose, (str, bytes)):
        raise ValueError(f"{what}: expected 7 numbers, got the string {pose!r}")
    p = np.asarray(list(pose) if not isinstance(pose, np.ndarray) else pose, dtype=float).ravel()
    if p.shape != (7,):
        raise ValueError(f"{what} needs 7 values (x, y, z mm, qw, qx, qy, qz), got {p.shape[0]}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{what} values must be finite, got {p.tolist()}")
    if np.linalg.norm(p[3:]) < 1e-9:
        raise ValueError(f"{what}: the quaternion (qw, qx, qy, qz) is zero")
    return p


def pose7_to_matrix(pose: Iterable[float]) -> np.ndarray:
    """4x4 homogeneous transform (translation in mm) of a 7-vector pose."""
    p = as_pose7(pose)
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(p[3:])
    T[:3, 3] = p[:3]
    return T


def matrix_to_pose7(T: np.ndarray) -> np.ndarray:
    """7-vector pose (mm; qw >= 0) of a 4x4 homogeneous transform (translation in mm)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"a homogeneous transform is 4x4, got {T.shape}")
    return np.concatenate([T[:3, 3], matrix_to_quaternion(T[:3, :3])])


# ----------------------------------------------------------------------------------------------
# The client
# ----------------------------------------------------------------------------------------------


class RapidClient:
    """Blocking client of the RAPID socket server; one command at a time (thread-safe).

    ``reply_timeout_s`` bounds the reply to every non-motion command; ``move_timeout_s`` bounds
    the reply to a motion command, which comes only when the move has finished (pass
    ``timeout_s`` to a move method to override it for one move). Each is a deadline for the whole
    exchange, not a per-byte timeout. ``info_idle_s`` is the quiet interval that ends get_info's
    text (see the module docstring).

    Usage::

        with RapidClient().connect("192.168.125.1", 5000) as robot:
            robot.set_tcp((0, 0, 89.1, 1, 0, 0, 0))
            robot.move_linear((370, 0, 200, 0, 0, 1, 0))
    """

    def __init__(self, reply_timeout_s: float = 2.0, move_timeout_s: float = 60.0, info_idle_s: float = 0.1):
        for name, value in (("reply_timeout_s", reply_timeout_s), ("move_timeout_s", move_timeout_s),
                            ("info_idle_s", info_idle_s)):
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        self.reply_timeout_s = float(reply_timeout_s)
        self.move_timeout_s = float(move_timeout_s)
        self.info_idle_s = float(info_idle_s)
        self._sock: Optional[socket.socket] = None
        self._address: Optional[tuple[str, int]] = None
        self._connect_timeout_s = 2.5
        self._fault: Optional[RapidError] = None
        self._lock = threading.RLock()

    # -- connection ---------------------------------------------------------------------------

    @property
    def address(self) -> Optional[tuple[str, int]]:
        """(host, port) of the last connect(), or None."""
        return self._address

    @property
    def connected(self) -> bool:
        return self._sock is not None

    @property
    def faulted(self) -> bool:
        return self._fault is not None

    @property
    def fault(self) -> Optional[RapidError]:
        """The error that faulted the client, or None."""
        return self._fault

    def connect(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, timeout_s: float = 2.5) -> "RapidClient":
        """Connects (closing any previous connection) and clears a fault; returns self.

        A refused connection is retried until ``timeout_s`` has passed: the server restarts its
        listener after every close, so it may briefly refuse. RapidConnectionError on failure.
        """
        if not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        with self._lock:
            self._drop_socket(send_close=True)
            self._fault = None
            self._address = (host, int(port))
            self._connect_timeout_s = float(timeout_s)
            deadline = time.monotonic() + timeout_s
            last_error: Optional[Exception] = None
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise RapidConnectionError(
                        f"cannot connect to the RAPID server at {host}:{port} within {timeout_s:g} s"
                        + (f": {last_error}" if last_error else "")) from last_error
                try:
                    sock = socket.create_connection((host, int(port)), timeout=remaining)
                    break
                except ConnectionRefusedError as e:
                    last_error = e
                    time.sleep(min(0.05, max(0.0, deadline - time.monotonic())))
                except (socket.timeout, TimeoutError) as e:
                    last_error = e
                except OSError as e:
                    raise RapidConnectionError(f"cannot connect to the RAPID server at {host}:{port}: {e}") from e
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._sock = sock
            logger.info("connected to the RAPID server at %s:%d", host, port)
            return self

    def close(self) -> None:
        """Sends close (99, no reply) and closes the socket. Safe to call twice."""
        with self._lock:
            if self._sock is not None:
                self._drop_socket(send_close=True)
                logger.info("closed the connection to the RAPID server at %s:%d", *self._address)

    def reset(self) -> "RapidClient":
        """Clears a fault by closing the connection and reconnecting to the same server."""
        with self._lock:
            if self._address is None:
                raise RapidConnectionError("reset(): the client was never connected")
            logger.info("resetting the RAPID connection%s",
                        f" after: {self._fault}" if self._fault is not None else "")
            self._drop_socket(send_close=True)
            self._fault = None
            return self.connect(*self._address, timeout_s=self._connect_timeout_s)

    def __enter__(self) -> "RapidClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _drop_socket(self, send_close: bool) -> None:
        sock, self._sock = self._sock, None
        if sock is None:
            return
        try:
            if send_close:  # best effort: a request is never sent in part, so 99 is in step
                sock.settimeout(0.5)
                sock.sendall(encode_request(Command.CLOSE))
        except OSError as e:
            logger.debug("could not send close (99): %s", e)
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        sock.close()

    # -- commands ----------------------------------------------------------------------------

    def get_info(self) -> str:
        """The server's info text: serial, software version, robot type, LAN ip."""
        return self._transact(Command.GET_INFO, ())

    def move_joints(self, q_deg: Sequence[float], timeout_s: Optional[float] = None) -> None:
        """Moves to joint angles (deg); returns when the move is done."""
        q = np.asarray(q_deg, dtype=float).ravel()
        if q.shape != (6,):
            raise ValueError(f"move_joints needs 6 joint angles (deg), got {q.shape[0]}")
        self._transact(Command.MOVE_JOINTS, tuple(q), timeout_s)

    def move_linear(self, pose: Sequence[float], timeout_s: Optional[float] = None) -> None:
        """Straight-line move of the TCP to ``pose`` (x, y, z mm, qw, qx, qy, qz) in the work object."""
        self._transact(Command.MOVE_LINEAR, tuple(as_pose7(pose, "move_linear pose")), timeout_s)

    def move_circular(self, via: Sequence[float], end: Sequence[float], timeout_s: Optional[float] = None) -> None:
        """Circular move of the TCP through ``via`` to ``end`` (7-vector poses in the work object)."""
        params = tuple(as_pose7(via, "move_circular via pose")) + tuple(as_pose7(end, "move_circular end pose"))
        self._transact(Command.MOVE_CIRCULAR, params, timeout_s)

    def set_tcp(self, pose: Sequence[float]) -> None:
        """Sets the tool frame (TCP) in the flange (tool0) frame, as a 7-vector pose."""
        self._transact(Command.SET_TCP, tuple(as_pose7(pose, "set_tcp pose")))

    def set_work_object(self, pose: Sequence[float]) -> None:
        """Sets the work object frame (in the robot base frame), as a 7-vector pose."""
        self._transact(Command.SET_WORK_OBJECT, tuple(as_pose7(pose, "set_work_object pose")))

    def set_speed(self, linear_mm_s: float, angular_deg_s: float) -> None:
        """Sets the TCP speed (mm/s) and reorientation speed (deg/s)."""
        self._transact(Command.SET_SPEED, (float(linear_mm_s), float(angular_deg_s)))

    def set_zone(self, point_motion: bool = True, pzone_tcp: float = 0.0, pzone_ori: float = 0.0,
                 zone_ori: float = 0.0) -> None:
        """Sets the zone: fine point (``point_motion``) or fly-by radii (mm, mm, deg)."""
        self._transact(Command.SET_ZONE, (bool(point_motion), float(pzone_tcp), float(pzone_ori), float(zone_ori)))

    def get_joint_angles(self) -> np.ndarray:
        """The joint angles (6,), deg."""
        return self._transact(Command.GET_JOINT_ANGLES, ())

    def get_pose(self) -> np.ndarray:
        """The TCP pose in the work object (7,): x, y, z mm, qw, qx, qy, qz."""
        return self._transact(Command.GET_POSE, ())

    # -- transport ---------------------------------------------------------------------------

    def _transact(self, code: int, params: tuple, timeout_s: Optional[float] = None):
        spec = COMMANDS[code]
        request = encode_request(code, *params)  # ValueError before anything is sent
        if timeout_s is None:
            timeout_s = self.move_timeout_s if spec.is_motion else self.reply_timeout_s
        elif not timeout_s > 0:
            raise ValueError(f"timeout_s must be positive, got {timeout_s}")
        with self._lock:
            if self._fault is not None:
                raise RapidFaultedError(
                    f"{spec.name} refused: the RAPID client is FAULTED by an earlier error ({self._fault}); "
                    "call reset() or connect()")
            if self._sock is None:
                raise RapidConnectionError(f"{spec.name}: not connected to a RAPID server")
            try:
                return self._exchange(spec, request, timeout_s)
            except RapidError as e:
                self._set_fault(e)
                raise
            except OSError as e:  # reset by peer, broken pipe, ...
                error = RapidConnectionError(f"{spec.name}: connection to the RAPID server lost: {e}")
                self._set_fault(error)
                raise error from e

    def _set_fault(self, error: RapidError) -> None:
        self._fault = error
        logger.warning("RAPID client FAULTED: %s", error)

    def _exchange(self, spec: CommandSpec, request: bytes, timeout_s: float):
        """Sends ``request`` and reads its reply, all before one deadline ``timeout_s`` from now."""
        sock = self._sock
        deadline = time.monotonic() + timeout_s
        logger.debug("-> %s %s", spec.name, request.hex())
        sock.settimeout(timeout_s)  # since Python 3.5 a bound on the whole sendall
        try:
            sock.sendall(request)
        except (socket.timeout, TimeoutError):
            raise RapidTimeoutError(f"{spec.name}: could not send the request within {timeout_s:g} s",
                                    spec.name, timeout_s) from None
        if not spec.has_reply:
            return None
        ack = decode_ack(self._recv_exact(ACK_SIZE, spec.name, "ack", deadline, timeout_s))
        if ack == ACK_ERROR:
            raise RapidCommandError(f"{spec.name}: the RAPID server answered ack 0 (command failed)", spec.name)
        if ack != ACK_OK:
            raise RapidProtocolError(f"{spec.name}: acknowledgement {ack} is neither 0 nor 1")
        if spec.reply_format is None:  # get_info
            payload = self._recv_info_text(spec.name, deadline, timeout_s)
        else:
            payload = self._recv_exact(spec.reply_payload_size, spec.name, "payload", deadline, timeout_s)
        result = decode_reply(spec.code, payload)
        logger.debug("<- %s ack 1 %s", spec.name, payload.hex())
        return result

    def _recv_exact(self, n: int, name: str, what: str, deadline: float, timeout_s: float) -> bytes:
        """Exactly n bytes before ``deadline``; short read at EOF -> RapidConnectionError."""
        chunks = bytearray()
        sock = self._sock
        while len(chunks) < n:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise self._timeout(name, what, len(chunks), n, timeout_s)
            sock.settimeout(remaining)
            try:
                chunk = sock.recv(n - len(chunks))
            except (socket.timeout, TimeoutError):
                raise self._timeout(name, what, len(chunks), n, timeout_s) from None
            if not chunk:
                raise RapidConnectionError(
                    f"{name}: connection closed after {len(chunks)} of {n} bytes ({what} of the reply)")
            chunks += chunk
        return bytes(chunks)

    @staticmethod
    def _timeout(name: str, what: str, k: int, n: int, timeout_s: float) -> RapidTimeoutError:
        return RapidTimeoutError(
            f"{name}: no complete reply within the {timeout_s:g} s timeout (got {k} of {n} bytes of the {what})",
            name, timeout_s)

    def _recv_info_text(self, name: str, deadline: float, timeout_s: float) -> bytes:
        """get_info's text: at least one byte, then more until quiet for info_idle_s, all before
        ``deadline`` (see the module docstring)."""
        limit = RAPID_RAWBYTES_MAX - ACK_SIZE
        text = bytearray(self._recv_exact(1, name, "info text", deadline, timeout_s))
        sock = self._sock
        while len(text) < limit:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise RapidTimeoutError(
                    f"{name}: the info text was still arriving at the {timeout_s:g} s timeout (got {len(text)} "
                    f"bytes, and not the {self.info_idle_s:g} s of quiet that ends it)", name, timeout_s)
            wait = min(self.info_idle_s, remaining)
            sock.settimeout(wait)
            try:
                chunk = sock.recv(limit - len(text))
            except (socket.timeout, TimeoutError):
                if wait >= self.info_idle_s:
                    break  # quiet for info_idle_s: the text is complete
                continue  # the deadline came first
            if not chunk:
                raise RapidConnectionError(
                    f"{name}: connection closed while reading the info text (after {len(text)} bytes)")
            text += chunk
        return bytes(text)
