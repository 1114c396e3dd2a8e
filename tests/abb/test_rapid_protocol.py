"""The RAPID protocol: exact bytes of every command, and the client against a scripted raw peer.

The expected bytes are written here independently of the module, with ``struct.pack`` and, for a
few, as literal hex. The peer is a plain ``socket`` server in a thread that follows a script, so
the client's handling of ack 0, truncated replies, stalls and closes is tested without the
emulator. Every socket is on 127.0.0.1 and every wait is bounded. A timeout is checked by the
error it raises and by a lower bound (the client does not give up before its deadline), never by
an upper bound on the wall clock (how busy the machine is is for ``pbts bench``).
"""

import math
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from pbts_drake.abb import rapid_protocol as rp
from pbts_drake.abb.rapid_protocol import (
    RapidClient,
    RapidCommandError,
    RapidConnectionError,
    RapidFaultedError,
    RapidProtocolError,
    RapidTimeoutError,
)

pytestmark = pytest.mark.network

POSE_A = (370.0, -12.5, 197.25, 0.0, 0.0, 1.0, 0.0)
POSE_B = (380.5, 10.0, 210.0, 0.5, 0.5, -0.5, 0.5)
JOINTS = (0.0, 25.5, -22.25, 10.0, 42.0, -180.0)


# ----------------------------------------------------------------------------------------------
# Encoding and decoding
# ----------------------------------------------------------------------------------------------

EXPECTED_REQUESTS = [
    ("get_info", (0,), struct.pack(">H", 0)),
    ("move_joints", (1, *JOINTS), struct.pack(">H6f", 1, *JOINTS)),
    ("move_linear", (2, *POSE_A), struct.pack(">H7f", 2, *POSE_A)),
    ("move_circular", (3, *POSE_A, *POSE_B), struct.pack(">H14f", 3, *POSE_A, *POSE_B)),
    ("set_tcp", (4, 0.0, 0.0, 89.1, 1.0, 0.0, 0.0, 0.0), struct.pack(">H7f", 4, 0, 0, 89.1, 1, 0, 0, 0)),
    ("set_work_object", (5, *POSE_B), struct.pack(">H7f", 5, *POSE_B)),
    ("set_speed", (6, 100.0, 50.0), struct.pack(">H2f", 6, 100.0, 50.0)),
    ("set_zone", (7, False, 1.0, 1.5, 0.1), struct.pack(">HH3f", 7, 0, 1.0, 1.5, 0.1)),
    ("set_zone fine", (7, True, 0.0, 0.0, 0.0), struct.pack(">HH3f", 7, 1, 0, 0, 0)),
    ("get_joint_angles", (8,), struct.pack(">H", 8)),
    ("get_pose", (9,), struct.pack(">H", 9)),
    ("close", (99,), struct.pack(">H", 99)),
]


@pytest.mark.parametrize("name, args, expected", EXPECTED_REQUESTS, ids=[r[0] for r in EXPECTED_REQUESTS])
def test_encode_request_matches_hand_packed_bytes(name, args, expected):
    assert rp.encode_request(*args) == expected
    code, params = rp.decode_request(expected)
    assert code == args[0]
    assert np.allclose(np.array(params, dtype=float), np.array(args[1:], dtype=float), atol=1e-5)


def test_literal_bytes_big_endian_mm_deg():
    # 100.0f = 0x42c80000, 50.0f = 0x42480000, 1.0f = 0x3f800000, big-endian, no padding.
    assert rp.encode_request(6, 100.0, 50.0) == bytes.fromhex("0006" "42c80000" "42480000")
    assert rp.encode_request(7, True, 0.0, 0.0, 0.0) == bytes.fromhex("0007" "0001" + "00000000" * 3)
    assert rp.encode_request(4, 0, 0, 0, 1, 0, 0, 0) == bytes.fromhex("0004" + "00000000" * 3 + "3f800000"
                                                                     + "00000000" * 3)
    assert rp.encode_request(99) == b"\x00\x63"


def test_command_table_sizes():
    requests = {0: 2, 1: 26, 2: 30, 3: 58, 4: 30, 5: 30, 6: 10, 7: 16, 8: 2, 9: 2, 99: 2}
    replies = {0: None, 1: 0, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 7: 0, 8: 24, 9: 28, 99: 0}
    assert set(rp.COMMANDS) == set(requests)
    for code, size in requests.items():
        assert rp.COMMANDS[code].request_size == size, rp.COMMANDS[code].name
        assert rp.COMMANDS[code].reply_payload_size == replies[code], rp.COMMANDS[code].name
    assert not rp.COMMANDS[99].has_reply
    assert {c for c, s in rp.COMMANDS.items() if s.is_motion} == {1, 2, 3}
    assert rp.COMMANDS_BY_NAME["set_zone"].code == rp.Command.SET_ZONE == 7


def test_decode_replies():
    assert rp.decode_ack(b"\x00\x01") == 1 and rp.decode_ack(b"\x00\x00") == 0
    q = rp.decode_reply(8, struct.pack(">6f", *JOINTS))
    assert q.shape == (6,) and np.allclose(q, JOINTS, atol=1e-4)
    pose = rp.decode_reply(9, struct.pack(">7f", *POSE_B))
    assert pose.shape == (7,) and np.allclose(pose, POSE_B, atol=1e-4)
    for code in (1, 2, 3, 4, 5, 6, 7):
        assert rp.decode_reply(code, b"") is None
    assert rp.decode_reply(0, b"120-1, 6.08, IRB 120, 192.168.125.1") == "120-1, 6.08, IRB 120, 192.168.125.1"
    with pytest.raises(ValueError, match="24 bytes"):
        rp.decode_reply(8, struct.pack(">5f", *JOINTS[:5]))
    with pytest.raises(ValueError, match="28 bytes"):
        rp.decode_reply(9, struct.pack(">7f", *POSE_B) + b"\x00")
    with pytest.raises(ValueError):
        rp.decode_reply(2, b"\x00\x01")


def test_encode_replies():
    assert rp.encode_reply(8, *JOINTS) == struct.pack(">H6f", 1, *JOINTS)
    assert rp.encode_reply(9, *POSE_A) == struct.pack(">H7f", 1, *POSE_A)
    assert rp.encode_reply(2) == b"\x00\x01"
    assert rp.encode_reply(0, "abc") == b"\x00\x01abc"
    assert rp.encode_ack(0) == b"\x00\x00"


def test_encode_rejects_bad_requests():
    with pytest.raises(ValueError, match="unknown RAPID command code 42"):
        rp.encode_request(42)
    with pytest.raises(ValueError, match="move_linear takes 7"):
        rp.encode_request(2, 1.0, 2.0)
    with pytest.raises(ValueError, match="finite"):
        rp.encode_request(6, math.nan, 50.0)
    with pytest.raises(ValueError, match="finite"):
        rp.encode_request(6, 1e39, 50.0)
    with pytest.raises(ValueError, match="flag"):
        rp.encode_request(7, 2, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="26 bytes"):
        rp.decode_request(struct.pack(">H5f", 1, *JOINTS[:5]))


def _rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_quaternion_helpers_wxyz():
    h = math.sqrt(0.5)
    assert np.allclose(rp.matrix_to_quaternion(_rot_z(math.pi / 2)), [h, 0, 0, h])
    assert np.allclose(rp.quaternion_to_matrix([h, 0, 0, h]), _rot_z(math.pi / 2))
    # 180 deg about y (a TCP pointing down): w = 0.
    assert np.allclose(rp.matrix_to_quaternion(np.diag([-1.0, 1.0, -1.0])), [0, 0, 1, 0])
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = rp.quaternion_to_matrix(q)
        assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        q2 = rp.matrix_to_quaternion(R)
        assert q2[0] >= 0 and np.allclose(q2, q * np.sign(q[0]))
    T = rp.pose7_to_matrix(POSE_B)
    assert np.allclose(rp.matrix_to_pose7(T), POSE_B)
    with pytest.raises(ValueError, match="7 values"):
        rp.as_pose7([1, 2, 3])
    with pytest.raises(ValueError, match="zero"):
        rp.as_pose7([1, 2, 3, 0, 0, 0, 0])


def test_protocol_module_does_not_import_drake():
    code = ("import sys, pbts_drake.abb.rapid_protocol; "
            "bad = [m for m in sys.modules if m.startswith(('pydrake', 'drake'))]; "
            "assert not bad, bad")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr


# ----------------------------------------------------------------------------------------------
# A scripted raw peer
# ----------------------------------------------------------------------------------------------


class Peer:
    """A one-thread TCP server on 127.0.0.1 that runs a script per accepted connection.

    Script steps: ("recv", n) reads exactly n bytes (recorded in ``received``), ("send", data),
    ("sleep", s), ("close",), ("drain",) reads until EOF (recorded). Bounded by ``limit_s``.
    """

    def __init__(self, *scripts, limit_s=5.0):
        self.scripts = list(scripts)
        self.received: list[bytes] = []
        self.errors: list[BaseException] = []
        self.limit_s = limit_s
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(2)
        self.listener.settimeout(limit_s)
        self.port = self.listener.getsockname()[1]
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _recv_exact(self, conn, n):
        data = b""
        while len(data) < n:
            chunk = conn.recv(n - len(data))
            if not chunk:
                break
            data += chunk
        return data

    def _run(self):
        try:
            for script in self.scripts:
                conn, _ = self.listener.accept()
                conn.settimeout(self.limit_s)
                with conn:
                    for step in script:
                        if step[0] == "recv":
                            self.received.append(self._recv_exact(conn, step[1]))
                        elif step[0] == "send":
                            conn.sendall(step[1])
                        elif step[0] == "sleep":
                            time.sleep(step[1])
                        elif step[0] == "drain":
                            data = b""
                            while True:
                                chunk = conn.recv(1024)
                                if not chunk:
                                    break
                                data += chunk
                            self.received.append(data)
                        elif step[0] == "close":
                            break
        except BaseException as e:  # reported by join()
            self.errors.append(e)
        finally:
            self.listener.close()

    def join(self):
        self.thread.join(self.limit_s + 1)
        assert not self.thread.is_alive(), "the peer did not finish its script"
        assert not self.errors, self.errors


def _client(peer, **kwargs):
    kwargs.setdefault("reply_timeout_s", 1.0)
    kwargs.setdefault("move_timeout_s", 2.0)
    return RapidClient(**kwargs).connect("127.0.0.1", peer.port, timeout_s=2.0)


OK = b"\x00\x01"
ERR = b"\x00\x00"


def test_client_round_trip_with_split_replies():
    reply = struct.pack(">H6f", 1, *JOINTS)
    peer = Peer([("recv", 2), ("send", reply[:1]), ("sleep", 0.02), ("send", reply[1:9]), ("sleep", 0.02),
                 ("send", reply[9:]), ("recv", 2), ("send", struct.pack(">H7f", 1, *POSE_A)), ("drain",)])
    with _client(peer) as client:
        assert np.allclose(client.get_joint_angles(), JOINTS, atol=1e-4)
        assert np.allclose(client.get_pose(), POSE_A, atol=1e-4)
    peer.join()
    assert peer.received == [b"\x00\x08", b"\x00\x09", b"\x00\x63"]  # close sends 99, expects no reply


def test_every_client_command_sends_the_expected_bytes():
    steps = []
    for size in (26, 30, 58, 30, 30, 10, 16):
        steps += [("recv", size), ("send", OK)]
    peer = Peer(steps + [("drain",)])
    client = _client(peer)
    client.move_joints(JOINTS)
    client.move_linear(POSE_A)
    client.move_circular(POSE_A, POSE_B)
    client.set_tcp((0, 0, 89.1, 1, 0, 0, 0))
    client.set_work_object(POSE_B)
    client.set_speed(100, 50)
    client.set_zone(False, 1.0, 1.5, 0.1)
    client.close()
    peer.join()
    assert peer.received == [
        struct.pack(">H6f", 1, *JOINTS), struct.pack(">H7f", 2, *POSE_A),
        struct.pack(">H14f", 3, *POSE_A, *POSE_B), struct.pack(">H7f", 4, 0, 0, 89.1, 1, 0, 0, 0),
        struct.pack(">H7f", 5, *POSE_B), struct.pack(">H2f", 6, 100, 50),
        struct.pack(">HH3f", 7, 0, 1.0, 1.5, 0.1), struct.pack(">H", 99)]


def test_get_info_reads_text_until_quiet():
    text = b"120-505213, 6.08.00.00, IRB 120-3/0.58, 192.168.125.1"
    peer = Peer([("recv", 2), ("send", OK + text[:10]), ("sleep", 0.03), ("send", text[10:]),
                 ("recv", 2), ("send", struct.pack(">H6f", 1, *JOINTS)), ("drain",)])
    client = _client(peer, info_idle_s=0.5, reply_timeout_s=10.0)  # a quiet far longer than the 0.03 s gap
    start = time.monotonic()
    assert client.get_info() == text.decode()
    elapsed = time.monotonic() - start
    assert elapsed >= 0.5 - 1e-3  # the text ended only after 0.5 s of quiet (a lower bound)
    # Nothing of the info is left in the stream: the next reply decodes.
    assert np.allclose(client.get_joint_angles(), JOINTS, atol=1e-4)
    client.close()
    peer.join()


def test_motion_replies_use_the_longer_move_timeout():
    peer = Peer([("recv", 30), ("sleep", 0.4), ("send", OK), ("drain",)])
    client = _client(peer, reply_timeout_s=0.1, move_timeout_s=30.0)
    start = time.monotonic()
    client.move_linear(POSE_A)  # answered after 0.4 s > reply timeout, < move timeout
    assert time.monotonic() - start >= 0.4 - 1e-3
    client.close()
    peer.join()


def test_ack_zero_raises_naming_the_command_then_refuses():
    peer = Peer([("recv", 30), ("send", ERR), ("drain",)])
    client = _client(peer)
    with pytest.raises(RapidCommandError, match="move_linear.*ack 0") as info:
        client.move_linear(POSE_A)
    assert info.value.command == "move_linear"
    assert client.faulted and client.fault is info.value
    with pytest.raises(RapidFaultedError, match="get_pose refused.*FAULTED.*reset"):
        client.get_pose()
    client.close()
    peer.join()
    # The refused command never reached the wire.
    assert peer.received == [struct.pack(">H7f", 2, *POSE_A), b"\x00\x63"]


def test_truncated_reply_times_out_with_byte_count():
    peer = Peer([("recv", 2), ("send", OK + struct.pack(">3f", 1, 2, 3)), ("sleep", 0.6), ("drain",)])
    client = _client(peer, reply_timeout_s=0.3)
    start = time.monotonic()
    with pytest.raises(RapidTimeoutError, match=r"get_pose.*0\.3 s.*12 of 28 bytes") as info:
        client.get_pose()
    assert time.monotonic() - start >= 0.3 - 1e-3  # not before its deadline
    assert info.value.command == "get_pose" and info.value.timeout_s == 0.3
    assert client.faulted
    client.close()
    peer.join()


def test_peer_closing_mid_reply_is_a_connection_error():
    peer = Peer([("recv", 2), ("send", OK + struct.pack(">2f", 1, 2)), ("close",)])
    client = _client(peer)
    with pytest.raises(RapidConnectionError, match="get_joint_angles: connection closed after 8 of 24 bytes"):
        client.get_joint_angles()
    assert client.faulted
    with pytest.raises(RapidFaultedError):
        client.get_joint_angles()
    client.close()
    peer.join()


def test_peer_closing_before_the_ack():
    peer = Peer([("recv", 26), ("send", b"\x00"), ("close",)])
    client = _client(peer)
    with pytest.raises(RapidConnectionError, match="move_joints: connection closed after 1 of 2 bytes"):
        client.move_joints(JOINTS)
    client.close()
    peer.join()


def test_stall_past_the_timeout():
    peer = Peer([("recv", 2), ("drain",)])
    client = _client(peer, reply_timeout_s=0.2)
    start = time.monotonic()
    with pytest.raises(RapidTimeoutError, match=r"get_joint_angles: no complete reply within the 0\.2 s"):
        client.get_joint_angles()
    assert time.monotonic() - start >= 0.2 - 1e-3  # not before its deadline
    client.close()
    peer.join()


def test_move_stall_uses_the_move_timeout_and_per_call_override():
    peer = Peer([("recv", 30), ("drain",)])
    client = _client(peer, reply_timeout_s=0.1, move_timeout_s=5.0)
    with pytest.raises(RapidTimeoutError, match=r"move_linear.*0\.25 s") as info:
        client.move_linear(POSE_A, timeout_s=0.25)
    assert info.value.timeout_s == 0.25
    client.close()
    peer.join()


def test_bad_ack_is_a_protocol_error():
    peer = Peer([("recv", 10), ("send", b"\x00\x07"), ("drain",)])
    client = _client(peer)
    with pytest.raises(RapidProtocolError, match="set_speed: acknowledgement 7"):
        client.set_speed(100, 50)
    assert client.faulted
    client.close()
    peer.join()


def test_reset_reconnects_and_clears_the_fault():
    first = [("recv", 2), ("send", ERR), ("drain",)]
    second = [("recv", 2), ("send", struct.pack(">H6f", 1, *JOINTS)), ("drain",)]
    peer = Peer(first, second)
    client = _client(peer)
    with pytest.raises(RapidCommandError):
        client.get_joint_angles()
    client.reset()
    assert not client.faulted and client.connected
    assert np.allclose(client.get_joint_angles(), JOINTS, atol=1e-4)
    client.close()
    assert not client.connected
    client.close()  # twice is fine
    peer.join()
    assert peer.received == [b"\x00\x08", b"\x00\x63", b"\x00\x08", b"\x00\x63"]


def test_connect_again_after_close():
    peer = Peer([("recv", 2), ("send", struct.pack(">H6f", 1, *JOINTS)), ("drain",)],
                [("recv", 2), ("send", struct.pack(">H6f", 1, *JOINTS)), ("drain",)])
    client = _client(peer)
    client.get_joint_angles()
    client.close()
    client.connect("127.0.0.1", peer.port, timeout_s=2.0)
    assert np.allclose(client.get_joint_angles(), JOINTS, atol=1e-4)
    client.close()
    peer.join()


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_timeout_and_not_connected():
    port = _free_port()
    client = RapidClient()
    with pytest.raises(RapidConnectionError, match=f"127.0.0.1:{port} within 0.3 s"):
        client.connect("127.0.0.1", port, timeout_s=0.3)  # gave up, by its timeout, naming it
    assert not client.connected
    fresh = RapidClient()
    with pytest.raises(RapidConnectionError, match="get_pose: not connected"):
        fresh.get_pose()
    assert not fresh.faulted
    with pytest.raises(RapidConnectionError, match="never connected"):
        fresh.reset()


def test_connect_retries_while_the_listener_restarts():
    port = _free_port()
    started = threading.Event()

    def late_listener():
        time.sleep(0.3)
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(("127.0.0.1", port))
            s.listen(1)
            s.settimeout(30.0)
            started.set()
            conn, _ = s.accept()
            conn.close()

    thread = threading.Thread(target=late_listener, daemon=True)
    thread.start()
    client = RapidClient().connect("127.0.0.1", port, timeout_s=30.0)  # retries until the listener is up
    assert started.is_set() and client.connected
    client.close()
    thread.join(5)


def test_invalid_arguments_do_not_fault_or_send():
    peer = Peer([("recv", 2), ("send", struct.pack(">H6f", 1, *JOINTS)), ("drain",)])
    client = _client(peer)
    with pytest.raises(ValueError, match="6 joint angles"):
        client.move_joints([1, 2, 3])
    with pytest.raises(ValueError, match="finite"):
        client.move_linear([1, 2, 3, math.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="timeout_s"):
        client.move_linear(POSE_A, timeout_s=0)
    assert not client.faulted
    assert np.allclose(client.get_joint_angles(), JOINTS, atol=1e-4)
    client.close()
    peer.join()
    assert peer.received == [b"\x00\x08", b"\x00\x63"]


def test_error_hierarchy():
    assert issubclass(RapidTimeoutError, TimeoutError) and issubclass(RapidConnectionError, ConnectionError)
    for cls in (RapidCommandError, RapidConnectionError, RapidTimeoutError, RapidFaultedError, RapidProtocolError):
        assert issubclass(cls, rp.RapidError)
