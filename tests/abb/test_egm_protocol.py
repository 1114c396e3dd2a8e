"""The EGM wire (ABB's egm.proto over UDP) and the robot-side emulator, on 127.0.0.1.

What is checked is what is sent, in the emulator's own cycles and stamps: no test asserts how
long anything took on the wall clock (that is for ``pbts bench``); waits only end a hang.
"""

import time

import numpy as np
import pytest

from pbts_drake.abb import egm_pb2
from pbts_drake.abb.egm_emulator import EgmEmulator
from pbts_drake.abb.egm_protocol import (
    EgmProtocolError,
    EgmSocket,
    RobotMessage,
    SensorMessage,
    decode_robot,
    decode_sensor,
    encode_robot,
    encode_sensor,
    seq_diff,
)
from pbts_drake.station.make_station import Irb120ModelOf

pytestmark = pytest.mark.network

Q = np.radians([10.0, -20.0, 30.0, -40.0, 50.0, -60.0])


def test_robot_message_round_trip_in_egm_units():
    message = RobotMessage(seqno=7, tm_ms=1234, q_feedback=Q, q_planned=Q + 0.01, motors="on", mci="running",
                           rapid="running", convergence_met=True,
                           pose_feedback=(np.array([0.375, 0.0, 0.207]), np.array([0.0, 1.0, 0.0, 0.0])))
    data = encode_robot(message)
    raw = egm_pb2.EgmRobot.FromString(data)  # ABB's layout: degrees, mm, MSGTYPE_DATA
    assert raw.header.seqno == 7 and raw.header.tm == 1234 and raw.header.mtype == egm_pb2.EgmHeader.MSGTYPE_DATA
    np.testing.assert_allclose(raw.feedBack.joints.joints, [10, -20, 30, -40, 50, -60])
    assert raw.feedBack.cartesian.pos.x == pytest.approx(375.0) and raw.feedBack.cartesian.orient.u1 == 1.0
    assert raw.mciState.state == egm_pb2.EgmMCIState.MCI_RUNNING
    back = decode_robot(data)
    assert (back.seqno, back.tm_ms, back.motors, back.mci, back.rapid) == (7, 1234, "on", "running", "running")
    assert back.running and back.convergence_met
    np.testing.assert_allclose(back.q_feedback, Q)
    np.testing.assert_allclose(back.q_planned, Q + 0.01)
    np.testing.assert_allclose(back.pose_feedback[0], [0.375, 0.0, 0.207])
    stopped = decode_robot(encode_robot(RobotMessage(8, 1238, Q, motors="off", mci="stopped", rapid="stopped")))
    assert not stopped.running and stopped.describe_state() == "motors off, MCI stopped, RAPID stopped"


def test_sensor_message_round_trip_joints_and_pose():
    data = encode_sensor(SensorMessage(3, 99, q=Q))
    raw = egm_pb2.EgmSensor.FromString(data)
    assert raw.header.mtype == egm_pb2.EgmHeader.MSGTYPE_CORRECTION
    np.testing.assert_allclose(raw.planned.joints.joints, np.degrees(Q))
    np.testing.assert_allclose(decode_sensor(data).q, Q)
    pose = decode_sensor(encode_sensor(SensorMessage(4, 100, position=np.array([0.4, -0.1, 0.2]),
                                                     quaternion=np.array([0.0, 0.0, 1.0, 0.0]))))
    assert pose.q is None
    np.testing.assert_allclose(pose.position, [0.4, -0.1, 0.2])
    np.testing.assert_allclose(pose.quaternion, [0, 0, 1, 0])
    with pytest.raises(ValueError, match="either joints"):
        encode_sensor(SensorMessage(5, 0))


@pytest.mark.parametrize("data, words", [
    (b"\xff\xff\xff", "not an EgmRobot"),
    (egm_pb2.EgmRobot(header=egm_pb2.EgmHeader(seqno=1, tm=2)).SerializeToString(), "no feedBack.joints"),
    (egm_pb2.EgmRobot().SerializeToString(), "without header"),
])
def test_broken_robot_messages_are_refused_by_name(data, words):
    with pytest.raises(EgmProtocolError, match=words):
        decode_robot(data)


def test_non_finite_and_miscounted_joints_are_refused():
    robot = egm_pb2.EgmRobot(header=egm_pb2.EgmHeader(seqno=1, tm=2))
    robot.feedBack.joints.joints.extend([0, 0, float("nan"), 0, 0, 0])
    with pytest.raises(EgmProtocolError, match=r"seqno 1: feedBack.joints \(deg\)\[2\] is nan"):
        decode_robot(robot.SerializeToString())
    del robot.feedBack.joints.joints[:]
    robot.feedBack.joints.joints.extend([0, 0, 0])
    with pytest.raises(EgmProtocolError, match="expected 6 values, got 3"):
        decode_robot(robot.SerializeToString())
    sensor = egm_pb2.EgmSensor(header=egm_pb2.EgmHeader(seqno=1))
    sensor.planned.cartesian.pos.CopyFrom(egm_pb2.EgmCartesian(x=1, y=0, z=0))
    sensor.planned.cartesian.orient.CopyFrom(egm_pb2.EgmQuaternion(u0=2, u1=0, u2=0, u3=0))
    with pytest.raises(EgmProtocolError, match="not normalised"):
        decode_sensor(sensor.SerializeToString())


def test_counters_wrap():
    assert seq_diff(5, 3) == 2 and seq_diff(3, 5) == -2
    assert seq_diff(1, 2**32 - 2) == 3 and seq_diff(2**32 - 2, 1) == -3


def test_the_socket_stamps_arrival_not_the_read():
    with EgmSocket() as a, EgmSocket() as b:
        # Linux turns receive stamps on a moment after the first socket of the boot asks for them
        # (deferred work, later on a loaded machine); until then a datagram is stamped when it is read.
        deadline = time.monotonic() + 30
        while True:
            b.send(b"hello", a.address)  # on loopback, in a's queue when send returns
            time.sleep(0.1)
            datagram = a.receive(1.0)
            assert datagram.data == b"hello" and datagram.sender == b.address
            if time.time() - datagram.arrival_s > 0.05:  # the kernel's stamp, 0.1 s before the read
                break
            assert time.monotonic() < deadline, "every datagram was stamped when it was read, none on arrival"
        assert a.receive(0.0) is None and a.receive_pending() == []


# ----------------------------------------------------------------------------------------------
# The emulator, against a bare socket as the sensor
#
# What is checked is counted in the emulator's cycles (its seqno and tm stamps), never in the
# seconds a test listens: a loaded machine may run fewer cycles in a second. Each listen ends on
# what it waits for, bounded by a generous deadline that only stops a hang.
# ----------------------------------------------------------------------------------------------

LISTEN_DEADLINE_S = 30.0


@pytest.fixture(scope="module")
def model():
    return Irb120ModelOf()


def _listen(sensor, reply=None, *, count=None, until=None):
    """The RobotMessages received (with arrival times), replying ``reply(message)``, until
    ``count`` of them have come or one satisfies ``until(message)`` (it is the last)."""
    out = []
    deadline = time.monotonic() + LISTEN_DEADLINE_S
    while count is None or len(out) < count:
        assert time.monotonic() < deadline, f"timed out waiting for the emulator after {len(out)} messages"
        datagram = sensor.receive(1.0)
        if datagram is None:
            continue
        message = decode_robot(datagram.data)
        out.append((message, datagram.arrival_s))
        if reply is not None:
            target = reply(message)
            if target is not None:
                sensor.send(encode_sensor(SensorMessage(len(out), 0, q=target)), datagram.sender)
        if until is not None and until(message):
            break
    return out


def test_the_emulator_streams_every_cycle_and_follows_a_joint_target_within_velocity_limits(model):
    q0 = model.q_start
    target = q0 + np.radians([20.0, -5.0, 5.0, 30.0, -10.0, 90.0])
    with EgmSocket() as sensor, EgmEmulator(sensor.address, model=model) as robot:
        messages = _listen(sensor, reply=lambda m: target,
                           until=lambda m: np.allclose(m.q_feedback, target, rtol=0, atol=1e-9))
        messages += _listen(sensor, reply=lambda m: target, count=10)  # and it stays there
        assert robot.address != sensor.address
    seqnos = [m.seqno for m, _ in messages]
    assert seqnos == list(range(seqnos[0], seqnos[0] + len(seqnos)))  # one per cycle, none lost
    # Joint 6, 90 deg at its velocity limit: ~55 cycles of 4 ms at least.
    assert len(messages) > np.max(np.abs(target - q0) / (model.kinematics.velocity_limits * 0.004))
    tm = np.array([m.tm_ms for m, _ in messages])
    assert np.all(np.diff(tm) >= 0)
    assert np.all(tm >= 4 * np.array(seqnos))  # no cycle runs before its time on the 4 ms schedule
    q = np.array([m.q_feedback for m, _ in messages])
    steps = np.abs(np.diff(q, axis=0)).max(axis=0)
    assert np.all(steps <= model.kinematics.velocity_limits * 0.004 + 1e-9)  # one cycle's worth at most
    np.testing.assert_allclose(q[-1], target, atol=1e-9)
    assert messages[-1][0].convergence_met and messages[-1][0].running
    np.testing.assert_allclose(messages[-1][0].q_planned, target)


def test_a_target_past_the_joint_limits_is_an_mci_error_and_the_arm_stops(model):
    q0 = model.q_start
    beyond = q0.copy()
    beyond[2] = model.kinematics.position_upper_limits[2] + 0.1
    with EgmSocket() as sensor, EgmEmulator(sensor.address, model=model):
        first = _listen(sensor, reply=lambda m: q0 + np.radians([0, 0, 0, 0, 0, 10.0]), count=25)
        later = _listen(sensor, reply=lambda m: beyond, until=lambda m: m.mci == "error")
        later += _listen(sensor, reply=lambda m: beyond, count=25)
    assert first[-1][0].mci == "running"
    last = later[-1][0]
    assert last.mci == "error" and not last.running
    q = np.array([m.q_feedback for m, _ in later if m.mci == "error"])
    assert len(q) >= 25 and (q == q[0]).all()  # held still
    assert q[0][2] <= model.kinematics.position_upper_limits[2]


def test_the_emulator_takes_a_pose_target(model):
    X = model.kinematics.CalcSensorPose(model.q_start)
    p = X.translation() + [0.002, 0.0, -0.001]
    quaternion = X.rotation().ToQuaternion().wxyz()

    def reply(message):
        sensor.send(encode_sensor(SensorMessage(1, 0, position=p, quaternion=quaternion)), robot.address)

    def there(message):  # the arm on the planned joints of a target other than the start
        return not np.allclose(message.q_planned, model.q_start) and np.array_equal(message.q_feedback,
                                                                                   message.q_planned)

    with EgmSocket() as sensor, EgmEmulator(sensor.address, model=model) as robot:
        message = _listen(sensor, reply=reply, until=there)[-1][0]
    np.testing.assert_allclose(message.pose_feedback[0], p, atol=1e-6)


def test_loss_lateness_and_silence_are_as_set(model):
    with EgmSocket() as sensor, EgmEmulator(sensor.address, model=model, loss=0.1, late_every=50, late_s=0.1,
                                           silent_after_cycles=300, seed=3) as robot:
        # Read as they come (the socket's queue is not for 300 messages), until the emulator has
        # gone silent and every message of its first 300 cycles is out (on loopback a datagram is
        # in the sensor's queue once it is sent).
        datagrams = []
        deadline = time.monotonic() + LISTEN_DEADLINE_S
        while not (robot.cycles > 300 and robot.sent + robot.lost == 300):
            assert time.monotonic() < deadline, f"timed out: {robot.cycles} cycles, {robot.sent} sent"
            datagram = sensor.receive(0.05)
            if datagram is not None:
                datagrams.append(datagram)
        while (datagram := sensor.receive(0.0)) is not None:
            datagrams.append(datagram)
        cycles, lost = robot.cycles, robot.lost
    messages = [(decode_robot(d.data), d.arrival_s) for d in datagrams]
    seqnos = np.array([m.seqno for m, _ in messages])
    assert seqnos.max() == 299 and cycles > 300  # silent from cycle 300 on, while the cycle goes on
    assert len(seqnos) == 300 - lost and 15 < lost < 50  # 10 % of 300 lost (seeded)
    late = [i for i, s in enumerate(seqnos) if s % 50 == 49]
    assert late and all(seqnos[i] < seqnos[i - 1] for i in late if seqnos[i] < 250)  # overtaken by the next ones
    offsets = np.array([arrival - m.tm_ms * 1e-3 for m, arrival in messages])
    assert np.min(offsets[late]) - np.min(offsets) > 0.09  # held back 0.1 s after its cycle (tm to the ms)


def test_an_injected_late_message_comes_even_on_a_lossy_link(model):
    with EgmSocket() as sensor, EgmEmulator(sensor.address, model=model, loss=0.9, seed=5) as robot:
        robot.inject("late", delay_s=0.1)
        datagrams = []
        deadline = time.monotonic() + LISTEN_DEADLINE_S
        while robot.cycles < 200 or robot.sent < 10:  # 9 in 10 lost: ~20 messages come
            assert time.monotonic() < deadline, f"timed out: {robot.cycles} cycles, {robot.sent} sent"
            if (datagram := sensor.receive(0.05)) is not None:
                datagrams.append(datagram)
    offsets = np.array([d.arrival_s - decode_robot(d.data).tm_ms * 1e-3 for d in datagrams])
    assert np.max(offsets) - np.min(offsets) > 0.09  # the late one held back 0.1 s after its cycle (tm to the ms)


def test_injected_stops_say_so(model):
    with EgmSocket() as sensor, EgmEmulator(sensor.address, model=model) as robot:
        _listen(sensor, count=12)
        robot.inject("motors_off")
        _listen(sensor, until=lambda m: m.motors == "off")
        after = [m for m, _ in _listen(sensor, count=10)]
        assert all((m.motors, m.mci) == ("off", "stopped") and not m.running for m in after)
        assert robot.state[0] == "off"
        with pytest.raises(ValueError, match="unknown fault"):
            robot.inject("fire")
