"""The RAPID client against the RAPID server emulator (IRB 120 model), including injected faults.

Everything runs on 127.0.0.1 with free ports; moves use a small ``time_scale`` except where their
duration is the point. Durations are checked on the emulator's own clock (its record of each move,
``RapidEmulator.moves``); the wall clock only gives lower bounds that the emulator's waits
guarantee, never an upper bound (how busy the machine is is for ``pbts bench``).
"""

import math
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from pbts_drake.abb.rapid_emulator import FAULTS, RapidEmulator
from pbts_drake.abb.rapid_protocol import (
    RapidClient,
    RapidCommandError,
    RapidConnectionError,
    RapidFaultedError,
    RapidTimeoutError,
    matrix_to_pose7,
    pose7_to_matrix,
)
from pbts_drake.apps import rapid_cli
from pbts_drake.servo.scenario import Scenario
from pbts_drake.station.make_station import Irb120ModelOf

pytestmark = pytest.mark.network

TCP = (0.0, 0.0, 89.1, 1.0, 0.0, 0.0, 0.0)  # the TacTip apex, z out of the flange (tool0)
DOWN = (0.0, 0.0, 1.0, 0.0)  # tool z pointing down: 180 deg about y
START_APEX = tuple(Scenario().station.start_pose[:3])  # the default scenario's start pose of the apex


@pytest.fixture(scope="module")
def model():
    return Irb120ModelOf()


@pytest.fixture
def emulator(model):
    em = RapidEmulator(model=model, time_scale=0.0).start()
    yield em
    em.stop()


@pytest.fixture
def client(emulator):
    c = RapidClient(reply_timeout_s=2.0, move_timeout_s=10.0).connect(*emulator.address, timeout_s=2.0)
    yield c
    c.close()


def wait_until(condition, timeout_s=30.0):
    """Waits (bounded) for something the emulator's thread does after the client has moved on."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting for the emulator"
        time.sleep(0.005)


def assert_pose_close(actual, expected, atol_mm=1e-3, atol_rot=1e-5):
    actual, expected = np.asarray(actual, float), np.asarray(expected, float)
    assert np.allclose(actual[:3], expected[:3], atol=atol_mm), (actual, expected)
    dot = abs(float(np.dot(actual[3:], expected[3:])))
    assert dot > 1 - atol_rot, (actual, expected)


def test_get_info_and_wire_bytes(emulator, client):
    info = client.get_info()
    assert "IRB 120" in info and info.endswith("127.0.0.1") and len(info) <= 80
    assert emulator.wire_log == [b"\x00\x00"]
    assert emulator.reply_log == [b"\x00\x01" + info.encode()]


def test_server_defaults(emulator, client):
    assert emulator.speed == (100.0, 50.0)
    assert emulator.zone == (True, 0.0, 0.0, 0.0)
    # TCP = tool0 at the start: 89.1 mm above the apex, z down.
    assert_pose_close(client.get_pose(), (*START_APEX[:2], START_APEX[2] + 89.1, *DOWN))
    assert np.allclose(client.get_joint_angles(), emulator.joint_angles_deg, atol=1e-4)


def test_setters_change_state_and_bytes_on_the_wire(emulator, client):
    client.set_speed(150, 30)
    client.set_zone(False, 1.0, 1.5, 0.1)
    client.set_tcp(TCP)
    client.set_work_object((100, 0, 50, 1, 0, 0, 0))
    assert emulator.speed == (150.0, 30.0)
    assert emulator.zone[0] is False and np.allclose(emulator.zone[1:], (1.0, 1.5, 0.1))
    client.set_zone(True)
    assert emulator.zone == (True, 0.0, 0.0, 0.0)
    assert emulator.wire_log == [
        struct.pack(">H2f", 6, 150, 30), struct.pack(">HH3f", 7, 0, 1.0, 1.5, 0.1),
        struct.pack(">H7f", 4, *TCP), struct.pack(">H7f", 5, 100, 0, 50, 1, 0, 0, 0),
        struct.pack(">HH3f", 7, 1, 0, 0, 0)]
    assert emulator.reply_log == [b"\x00\x01"] * 5


def test_set_tcp_and_work_object_frame_conventions(emulator, client):
    tool0 = client.get_pose()
    client.set_tcp(TCP)
    apex = client.get_pose()
    assert_pose_close(apex, (*START_APEX, *DOWN))
    # TCP offset along tool0's z: apex = tool0 * TCP.
    assert_pose_close(apex, matrix_to_pose7(pose7_to_matrix(tool0) @ pose7_to_matrix(TCP)))
    # A rotated TCP: 90 deg about tool z.
    h = math.sqrt(0.5)
    client.set_tcp((0, 0, 89.1, h, 0, 0, h))
    assert_pose_close(client.get_pose(), matrix_to_pose7(pose7_to_matrix(tool0) @ pose7_to_matrix((0, 0, 89.1, h, 0, 0, h))))
    client.set_tcp(TCP)
    # Work object 90 deg about z at (100, 20, 50): get_pose = inverse(W) * X_BT.
    wobj = (100.0, 20.0, 50.0, h, 0.0, 0.0, h)
    client.set_work_object(wobj)
    expected = matrix_to_pose7(np.linalg.inv(pose7_to_matrix(wobj)) @ pose7_to_matrix(apex))
    assert_pose_close(client.get_pose(), expected)


def test_move_linear_then_get_pose_returns_the_target(emulator, client):
    client.set_tcp(TCP)
    target = (380.0, 15.0, 215.0, *DOWN)
    client.move_linear(target)
    assert_pose_close(client.get_pose(), target)
    # Tilted 10 deg about x, in a shifted work object: the target is reached in W.
    client.set_work_object((300, 0, 100, 1, 0, 0, 0))
    c, s = math.cos(math.radians(5)), math.sin(math.radians(5))
    tilted = matrix_to_pose7(pose7_to_matrix((0, 0, 0, c, s, 0, 0)) @ pose7_to_matrix((0, 0, 0, *DOWN)))
    target_w = (70.0, -10.0, 105.0, *tilted[3:])
    client.move_linear(target_w)
    assert_pose_close(client.get_pose(), target_w)
    assert emulator.wire_log[-2] == struct.pack(">H7f", 2, *target_w)


def test_move_joints_then_get_joint_angles(emulator, client):
    q = (10.0, 20.0, 15.0, -5.0, 50.0, 30.0)
    client.move_joints(q)
    assert np.allclose(client.get_joint_angles(), q, atol=1e-4)
    assert emulator.wire_log[0] == struct.pack(">H6f", 1, *q)


def timed(call, *args):
    """Runs ``call(*args)``; the wall-clock seconds it took (for lower bounds only)."""
    start = time.monotonic()
    call(*args)
    return time.monotonic() - start


def test_move_circular_follows_the_arc(model):
    with RapidEmulator(model=model, time_scale=1.0) as em:
        with RapidClient(move_timeout_s=30.0).connect(*em.address) as c:
            c.set_tcp(TCP)
            c.set_speed(200, 100)
            x0, y0, z0 = START_APEX
            via, end = (x0 + 10, y0 + 10, z0, *DOWN), (x0 + 20, y0, z0, *DOWN)  # half circle, r = 10
            elapsed = timed(c.move_circular, via, end)
            assert_pose_close(c.get_pose(), end)
    (move,) = em.moves
    assert move.name == "move_circular" and move.completed
    # pi * 10 mm at 200 mm/s = 0.157 s (along 5 mm chords of the arc: 1 % shorter).
    assert move.duration_s == pytest.approx(math.pi * 10 / 200, rel=0.02)
    assert elapsed >= move.duration_s - 1e-3  # the reply waits for the move (a lower bound, whatever the load)
    centre = np.array([x0 + 10, y0, z0])
    radii = np.linalg.norm(move.tcp_path_mm - centre, axis=1)
    assert len(radii) > 5 and np.allclose(radii, 10.0, atol=0.05)
    assert move.tcp_path_mm[:, 1].max() > 9.0  # it went round through y = +10 (the via side)
    assert_pose_close(em.tcp_pose, end)  # the last waypoint is where the arm is


def test_moves_take_distance_over_speed(model):
    with RapidEmulator(model=model, time_scale=1.0) as em:
        with RapidClient(move_timeout_s=30.0).connect(*em.address) as c:
            c.set_tcp(TCP)
            c.set_speed(200, 50)
            x0, y0, z0 = START_APEX
            elapsed = [timed(c.move_linear, (x0 + 30, y0, z0, *DOWN))]  # 30 mm at 200 mm/s: 0.15 s
            # A pure reorientation: 20 deg about x at 50 deg/s: 0.4 s.
            c20, s20 = math.cos(math.radians(10)), math.sin(math.radians(10))
            tilted = matrix_to_pose7(pose7_to_matrix((0, 0, 0, c20, s20, 0, 0)) @ pose7_to_matrix((0, 0, 0, *DOWN)))
            elapsed.append(timed(c.move_linear, (x0 + 30, y0, z0, *tilted[3:])))
            # Joint-speed limited: joint 1 by 50 deg at 250 deg/s: 0.2 s (TCP speeds set high).
            c.set_speed(5000, 5000)
            q = c.get_joint_angles()
            elapsed.append(timed(c.move_joints, q + np.array([50.0, 0, 0, 0, 0, 0])))
            em.time_scale = 0.25
            c.set_speed(200, 50)
            here = c.get_pose()
            elapsed.append(timed(c.move_linear, (here[0] - 30, *here[1:])))  # 30 mm again: 0.15 s * 0.25
    assert [m.name for m in em.moves] == ["move_linear", "move_linear", "move_joints", "move_linear"]
    assert all(m.completed for m in em.moves)
    durations = [m.duration_s for m in em.moves]
    assert durations == pytest.approx([0.15, 0.4, 0.2, 0.0375], rel=1e-3), durations
    # Each reply came once its move's time had passed (a lower bound, whatever the load).
    assert all(e >= d - 1e-3 for e, d in zip(elapsed, durations)), (elapsed, durations)


def test_reply_comes_only_when_the_move_is_done(model):
    with RapidEmulator(model=model, time_scale=1.0) as em:
        with RapidClient(reply_timeout_s=0.1, move_timeout_s=5.0).connect(*em.address) as c:
            c.set_tcp(TCP)
            target = (START_APEX[0], START_APEX[1] + 40, START_APEX[2], *DOWN)  # 0.4 s at 100 mm/s
            c.move_linear(target)  # longer than reply_timeout_s: the move timeout applies
            assert_pose_close(em.tcp_pose, target)


def test_unreachable_target_ack0_and_the_arm_stays(emulator, client):
    q_before = client.get_joint_angles()
    with pytest.raises(RapidCommandError, match="move_linear"):
        client.move_linear((2000.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    assert np.allclose(emulator.joint_angles_deg, q_before, atol=1e-6)
    with pytest.raises(RapidFaultedError):
        client.get_joint_angles()
    client.reset()
    assert np.allclose(client.get_joint_angles(), q_before, atol=1e-4)
    with pytest.raises(RapidCommandError, match="move_joints"):
        client.move_joints((0, 0, 100, 0, 0, 0))  # joint 3 upper limit is 70 deg
    client.reset()
    assert np.allclose(client.get_joint_angles(), q_before, atol=1e-4)
    with pytest.raises(RapidCommandError, match="set_tcp"):
        client.set_tcp((0, 0, 0, 2, 0, 0, 0))  # not a unit quaternion
    client.reset()
    with pytest.raises(RapidCommandError, match="set_speed"):
        client.set_speed(0, 50)
    client.reset()
    assert emulator.speed == (100.0, 50.0)


def _raw_request(address, data, reply_size, timeout=2.0):
    with socket.create_connection(address, timeout=timeout) as s:
        s.sendall(data)
        reply = b""
        while len(reply) < reply_size:
            chunk = s.recv(reply_size - len(reply))
            if not chunk:
                break
            reply += chunk
        s.sendall(b"\x00\x08")  # the connection is still in step after ack 0
        angles = b""
        while len(angles) < 26:
            chunk = s.recv(26 - len(angles))
            if not chunk:
                break
            angles += chunk
        s.sendall(b"\x00\x63")
        return reply, angles


def test_unknown_command_gets_ack0(emulator):
    reply, angles = _raw_request(emulator.address, struct.pack(">H", 42), 2)
    assert reply == b"\x00\x00"
    assert angles[:2] == b"\x00\x01" and len(angles) == 26
    reply, _ = _raw_request(emulator.address, struct.pack(">H3f", 77, 1, 2, 3), 2)
    assert reply == b"\x00\x00"
    assert emulator.wire_log[0] == b"\x00\x2a"
    assert emulator.wire_log[3] == struct.pack(">H3f", 77, 1, 2, 3)  # drained with its code


def test_close_then_reconnect(emulator, client):
    client.set_speed(120, 40)
    client.close()
    wait_until(lambda: emulator.wire_log[-1] == b"\x00\x63")
    client.connect(*emulator.address, timeout_s=2.0)
    assert client.get_joint_angles().shape == (6,)
    with RapidClient().connect(*emulator.address) as other:  # after the first closes, in turn
        client.close()
        assert other.get_info()
    assert emulator.speed == (120.0, 40.0)  # server state outlives connections
    wait_until(lambda: emulator.connections == 3)


def test_fault_ack0_next(emulator, client):
    emulator.inject("ack0_next")
    with pytest.raises(RapidCommandError, match="set_speed.*ack 0"):
        client.set_speed(10, 10)
    assert emulator.speed == (100.0, 50.0)  # not executed
    assert emulator.reply_log[-1] == b"\x00\x00"
    client.reset()
    client.set_speed(10, 10)  # the fault applied to one command only
    assert emulator.speed == (10.0, 10.0)


def test_fault_truncated_reply(emulator, client):
    emulator.inject("truncate_next_reply")
    with pytest.raises(RapidConnectionError, match=r"get_pose: connection closed after 13 of 28 bytes"):
        client.get_pose()
    client.reset()
    client.set_tcp(TCP)
    target = (START_APEX[0] + 5, START_APEX[1], START_APEX[2], *DOWN)
    emulator.inject("truncate_next_reply")
    with pytest.raises(RapidConnectionError, match="move_linear: connection closed after 1 of 2 bytes"):
        client.move_linear(target)
    client.reset()
    assert_pose_close(client.get_pose(), target)  # the move itself was done


def test_fault_close_mid_move(model):
    with RapidEmulator(model=model, time_scale=1.0) as em:
        with RapidClient(move_timeout_s=5.0).connect(*em.address) as c:
            c.set_tcp(TCP)
            start_pose = c.get_pose()
            target = (START_APEX[0], START_APEX[1] + 40, START_APEX[2], *DOWN)  # 0.4 s
            em.inject("close_mid_move")
            t0 = time.monotonic()
            with pytest.raises(RapidConnectionError, match="move_linear: connection closed after 0 of 2 bytes"):
                c.move_linear(target)
            elapsed = time.monotonic() - t0
            c.reset()
            stopped = c.get_pose()
    (move,) = em.moves
    assert not move.completed and move.duration_s == pytest.approx(0.4, rel=1e-3)
    assert move.stopped_at_s == pytest.approx(0.2)  # half way, on the emulator's clock
    assert elapsed >= move.stopped_at_s - 1e-3  # the close came after it (a lower bound)
    # The arm stopped part way along the line, where its record ends.
    assert 5.0 < stopped[1] - start_pose[1] < 35.0, stopped
    assert np.allclose(stopped[[0, 2]], start_pose[[0, 2]], atol=1e-3)
    np.testing.assert_allclose(move.tcp_path_mm[-1], stopped[:3], atol=1e-3)


def test_fault_stall_past_the_timeout(emulator):
    with RapidClient(reply_timeout_s=0.3).connect(*emulator.address) as c:
        emulator.inject("stall_next")
        t0 = time.monotonic()
        with pytest.raises(RapidTimeoutError, match=r"get_joint_angles: no complete reply within the 0\.3 s"):
            c.get_joint_angles()
        assert time.monotonic() - t0 >= 0.3 - 1e-3  # not before its deadline (a lower bound)
        with pytest.raises(RapidFaultedError):
            c.get_pose()
        c.reset()  # the hung connection is dropped; the server serves the new one
        assert c.get_joint_angles().shape == (6,)


def test_fault_stall_then_late_reply(model):
    with RapidEmulator(model=model, time_scale=0.0) as em:
        with RapidClient(reply_timeout_s=3.0, move_timeout_s=0.2).connect(*em.address) as c:
            c.set_tcp(TCP)
            target = (START_APEX[0] + 10, START_APEX[1], START_APEX[2], *DOWN)
            em.inject("stall_next", stall_s=0.6)
            with pytest.raises(RapidTimeoutError, match=r"move_linear.*0\.2 s"):
                c.move_linear(target)
            c.reset()  # waits in the backlog until the stalled move has replied (late) and closed
            assert_pose_close(c.get_pose(), target)


def test_inject_validates(emulator):
    with pytest.raises(ValueError, match="unknown fault"):
        emulator.inject("explode")
    with pytest.raises(ValueError, match="stall_s"):
        emulator.inject("ack0_next", stall_s=1.0)
    with pytest.raises(ValueError, match="drip_s"):
        emulator.inject("stall_next", drip_s=0.1)
    with pytest.raises(ValueError, match="drip_s"):
        emulator.inject("drip", drip_s=0.0)
    with pytest.raises(ValueError, match="joint"):
        emulator.inject("nan_joints", joint=7)
    with pytest.raises(ValueError, match="joint"):
        emulator.inject("drip", joint=1)
    assert set(FAULTS) == {"close_mid_move", "ack0_next", "truncate_next_reply", "stall_next", "nan_joints",
                           "out_of_limits_joints", "drip"}


def test_wire_log_equals_the_expected_encoding(emulator, client):
    q = (0.0, 20.0, 20.0, 0.0, 50.0, 0.0)
    client.get_info()
    client.set_speed(100, 50)
    client.set_zone(True)
    client.set_tcp(TCP)
    client.set_work_object((0, 0, 0, 1, 0, 0, 0))
    client.move_joints(q)
    pose = client.get_pose()
    client.move_linear(pose)
    client.move_circular((pose[0] + 5, pose[1] + 5, *pose[2:]), (pose[0] + 10, *pose[1:]))
    client.get_joint_angles()
    client.close()
    wait_until(lambda: len(emulator.wire_log) == 11)
    assert emulator.wire_log == [
        struct.pack(">H", 0), struct.pack(">H2f", 6, 100, 50), struct.pack(">HH3f", 7, 1, 0, 0, 0),
        struct.pack(">H7f", 4, *TCP), struct.pack(">H7f", 5, 0, 0, 0, 1, 0, 0, 0),
        struct.pack(">H6f", 1, *q), struct.pack(">H", 9), struct.pack(">H7f", 2, *pose),
        struct.pack(">H14f", 3, pose[0] + 5, pose[1] + 5, *pose[2:], pose[0] + 10, *pose[1:]),
        struct.pack(">H", 8), struct.pack(">H", 99)]


def test_cli_serves_until_interrupted(caplog):
    class InterruptAfterServing:
        def wait(self, timeout):
            raise KeyboardInterrupt

    with caplog.at_level("INFO"):
        assert rapid_cli.main(["--port", "0", "--time-scale", "0"], stop_event=InterruptAfterServing()) == 0
    messages = " ".join(r.getMessage() for r in caplog.records)
    assert "serving on 127.0.0.1:" in messages and "interrupted" in messages and "stopped" in messages
    assert rapid_cli.main(["--time-scale", "-1"]) == 2
    with socket.socket() as busy:  # a port in use: an error status, no traceback
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        assert rapid_cli.main(["--port", str(busy.getsockname()[1])]) == 2


def test_the_command_stops_on_sigterm():
    """``pbts rapid-emulator`` in its own process ends cleanly (status 0) on SIGTERM, as on Ctrl-C."""
    process = subprocess.Popen([sys.executable, "-m", "pbts_drake.apps.cli", "rapid-emulator", "--port", "0"],
                               stderr=subprocess.PIPE, text=True)
    try:
        for line in process.stderr:
            if "serving on" in line:
                break
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=30) == 0
    finally:
        process.kill()
        process.stderr.close()


def test_cli_serves_a_client():
    stop = threading.Event()
    port_holder = {}

    class Capture:
        def wait(self, timeout):
            return stop.wait(timeout)

    def find_port():
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    port = find_port()
    thread = threading.Thread(target=lambda: port_holder.setdefault(
        "rc", rapid_cli.main(["--port", str(port), "--time-scale", "0"], stop_event=Capture())), daemon=True)
    thread.start()
    try:
        with RapidClient().connect("127.0.0.1", port, timeout_s=10.0) as c:
            assert "IRB 120" in c.get_info()
    finally:
        stop.set()
        thread.join(10)
    assert port_holder["rc"] == 0
