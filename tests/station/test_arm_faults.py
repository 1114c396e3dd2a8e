"""Broken replies and slow peers at the arm boundary: the RAPID and LCM drivers fault by name and
send nothing more; every RAPID reply is bounded by its deadline however its bytes arrive.

Everything runs on 127.0.0.1 (free ports) or a ``memq://`` LCM bus. A deadline is checked by the
error it ends with and by a lower bound (a call does not give up before its deadline), never by an
upper bound on the wall clock: how busy the machine is is for ``pbts bench``.
"""

import math
import socket
import struct
import threading
import time

import numpy as np
import pytest
from drake import lcmt_iiwa_command
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from test_lcm_driver import NEARBY, PERIOD, Rig, _recorder

from pbts_drake.abb import rapid_protocol as rp
from pbts_drake.abb.rapid_emulator import OUT_OF_LIMITS_DEG, RapidEmulator
from pbts_drake.abb.rapid_protocol import Command, RapidClient, RapidFaultedError, RapidProtocolError, RapidTimeoutError
from pbts_drake.core.pose import to_transform
from pbts_drake.servo.scenario import Scenario
from pbts_drake.station.arm_driver import MEASURED_LIMIT_TOLERANCE_RAD, ArmDriverError
from pbts_drake.station.config import Irb120RapidDriver
from pbts_drake.station.lcm_driver import COMMAND_CHANNEL, Irb120LcmEmulator
from pbts_drake.station.make_station import Irb120ModelOf, SensorInFlange
from pbts_drake.station.rapid_driver import Irb120RapidArm, RapidDriverError

START = list(Scenario().station.start_pose)  # mm, deg
RAPID_PERIOD = Irb120RapidDriver().period_sec


@pytest.fixture(scope="module")
def model():
    return Irb120ModelOf()


@pytest.fixture(scope="module")
def kinematics(model):
    return model.kinematics


@pytest.fixture(scope="module")
def q_start(model):
    return model.q_start


@pytest.fixture
def emulator(model):
    server = RapidEmulator(model=model, time_scale=0.0).start()
    yield server
    server.stop()


def _codes(emulator):
    return [struct.unpack(">H", raw[:2])[0] for raw in emulator.wire_log]


def _wait_for_close(emulator, timeout_s=30.0):
    """Waits (bounded) for the emulator's thread to log the client's close (99)."""
    deadline = time.monotonic() + timeout_s
    while _codes(emulator)[-1] != Command.CLOSE:
        assert time.monotonic() < deadline, f"no close (99) on the wire: {_codes(emulator)}"
        time.sleep(0.005)


# ----------------------------------------------------------------------------------------------
# The RAPID driver against the emulator
# ----------------------------------------------------------------------------------------------


class RapidRig:
    """The RAPID driver alone in a diagram, its command input fixed."""

    def __init__(self, kinematics, q_start, emulator, **config):
        host, port = emulator.address
        self.driver = Irb120RapidArm(kinematics, SensorInFlange(kinematics), to_transform(START), q_start,
                                     Irb120RapidDriver(host=host, port=port, **config))
        builder = DiagramBuilder()
        builder.AddNamedSystem("irb120_driver", self.driver)
        builder.ExportInput(self.driver.GetInputPort("X_BS_command"), "X_BS_command")
        builder.ExportOutput(self.driver.GetOutputPort("q_measured"), "q_measured")
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.command(START)

    def command(self, pose6):
        self.diagram.GetInputPort("X_BS_command").FixValue(self.context, to_transform(pose6))

    def q_measured(self):
        return self.diagram.GetOutputPort("q_measured").Eval(self.context).copy()

    def close(self):
        self.driver.Close()


def _assert_nothing_more_is_sent(rig, emulator):
    """Another command and another tick: the driver refuses, the wire and the arm stay as they are."""
    wire, q_arm = list(emulator.wire_log), emulator.joint_angles_deg
    rig.command(list(np.add(START, [-3.0, 0, 0, 0, 0, 0])))
    with pytest.raises(ArmDriverError, match="faulted.*nothing more is sent"):
        rig.simulator.AdvanceTo(rig.context.get_time() + 3 * RAPID_PERIOD)
    assert emulator.wire_log == wire
    np.testing.assert_array_equal(emulator.joint_angles_deg, q_arm)


@pytest.mark.parametrize("fault, words", [
    ("nan_joints", r"RapidProtocolError: get_joint_angles reply: joint_3 \(deg\) is nan.*nothing more is sent"),
    ("out_of_limits_joints", r"joint_3 is at 75\.00 deg, past its upper limit 70\.0 deg.*nothing more is sent"),
])
def test_rapid_bad_joints_in_a_tick_fault_and_nothing_more_is_sent(kinematics, q_start, emulator, fault, words):
    rig = RapidRig(kinematics, q_start, emulator)
    try:
        rig.simulator.Initialize()
        q_before = rig.q_measured()
        rig.command(NEARBY)
        emulator.inject(fault, joint=3)
        with pytest.raises(RapidDriverError, match=words):
            rig.simulator.AdvanceTo(RAPID_PERIOD)
        status = rig.driver.status
        assert status.faulted and status.message.startswith("RapidDriverError: ")
        assert "joint_3" in status.message and "get_joint_angles" in status.message
        # The move went out and was answered; the corrupted get_joint_angles was the last command.
        assert _codes(emulator)[-2:] == [Command.MOVE_LINEAR, Command.GET_JOINT_ANGLES]
        np.testing.assert_array_equal(rig.q_measured(), q_before)  # the broken reading never reached the state
        _assert_nothing_more_is_sent(rig, emulator)
    finally:
        rig.close()
    _wait_for_close(emulator)
    assert _codes(emulator)[-2:] == [Command.GET_JOINT_ANGLES, Command.CLOSE]  # the close alone came after


def test_rapid_nan_joints_at_start_up_fault_before_any_tick(kinematics, q_start, emulator):
    emulator.inject("nan_joints", joint=1)  # waits for the get_joint_angles after the first MoveL
    rig = RapidRig(kinematics, q_start, emulator)
    try:
        with pytest.raises(RapidDriverError, match=r"at start-up: RapidProtocolError: get_joint_angles reply: "
                                                   r"joint_1 \(deg\) is nan"):
            rig.simulator.Initialize()
        assert rig.driver.status.faulted and "joint_1" in rig.driver.status.message
        assert _codes(emulator) == [Command.GET_INFO, Command.SET_TCP, Command.SET_WORK_OBJECT, Command.SET_SPEED,
                                    Command.SET_ZONE, Command.MOVE_LINEAR, Command.GET_JOINT_ANGLES]
        _assert_nothing_more_is_sent(rig, emulator)
    finally:
        rig.close()


def test_rapid_out_of_limits_at_start_up_names_the_joint_and_limit(kinematics, q_start, emulator):
    emulator.inject("out_of_limits_joints", joint=6)
    rig = RapidRig(kinematics, q_start, emulator)
    try:
        with pytest.raises(RapidDriverError, match=r"at start-up: the get_joint_angles reply: joint_6 is at "
                                                   rf"{400 + OUT_OF_LIMITS_DEG:.2f} deg, past its upper limit 400\.0"):
            rig.simulator.Initialize()
        assert rig.driver.status.faulted
        _assert_nothing_more_is_sent(rig, emulator)
    finally:
        rig.close()


# ----------------------------------------------------------------------------------------------
# The client against the emulator's corrupted replies
# ----------------------------------------------------------------------------------------------


def test_client_refuses_a_nan_reply_by_field_and_faults(emulator):
    with RapidClient().connect(*emulator.address) as client:
        emulator.inject("nan_joints", joint=4)
        assert client.get_pose().shape == (7,)  # other commands are served; the fault waits
        with pytest.raises(RapidProtocolError, match=r"get_joint_angles reply: joint_4 \(deg\) is nan"):
            client.get_joint_angles()
        assert client.faulted
        with pytest.raises(RapidFaultedError):
            client.get_joint_angles()
        client.reset()
        np.testing.assert_allclose(client.get_joint_angles(), emulator.joint_angles_deg, atol=1e-4)


def test_decode_reply_names_the_non_finite_field():
    with pytest.raises(RapidProtocolError, match=r"get_pose reply: qx is inf"):
        rp.decode_reply(Command.GET_POSE, struct.pack(">7f", 300, 0, 200, 0, math.inf, 1, 0))
    with pytest.raises(RapidProtocolError, match=r"joint_6 \(deg\) is -inf"):
        rp.decode_reply(Command.GET_JOINT_ANGLES, struct.pack(">6f", 0, 0, 0, 0, 0, -math.inf))


# ----------------------------------------------------------------------------------------------
# The LCM driver receiving broken statuses
# ----------------------------------------------------------------------------------------------


def _lcm_rig(kinematics, q_start):
    lcm = DrakeLcm("memq://")
    emulator = Irb120LcmEmulator(lcm, kinematics, q_start)
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    rig = Rig(kinematics, lcm, q_start, to_transform(NEARBY))
    emulator.Step(0.0)
    rig.simulator.Initialize()
    for k in range(1, 4):
        emulator.Step(PERIOD)
        rig.simulator.AdvanceTo(k * PERIOD)
    lcm.HandleSubscriptions(0)
    assert len(commands) >= 3  # streaming
    return lcm, emulator, commands, rig


@pytest.mark.parametrize("index, value, words", [
    (3, math.nan, r"IRB120_STATUS joint_position_measured: joint_4 is nan, not a finite angle"),
    (4, np.radians(125.0), r"IRB120_STATUS joint_position_measured: joint_5 is at 125\.00 deg, past its upper "
                           r"limit 120\.0 deg"),
    (0, np.radians(-170.0), r"joint_1 is at -170\.00 deg, past its lower limit -165\.0 deg"),
])
def test_lcm_bad_status_faults_and_the_command_stream_stops(kinematics, q_start, index, value, words):
    lcm, emulator, commands, rig = _lcm_rig(kinematics, q_start)
    q_before = rig.out("q_measured").copy()
    q_bad = emulator.q
    q_bad[index] = value
    emulator.PublishStatus(q=q_bad)
    with pytest.raises(ArmDriverError, match=words + ".*nothing more is sent"):
        rig.simulator.AdvanceTo(rig.context.get_time() + PERIOD)
    assert rig.driver.status.faulted and f"joint_{index + 1}" in rig.driver.status.message
    np.testing.assert_array_equal(rig.out("q_measured"), q_before)
    lcm.HandleSubscriptions(0)
    sent = len(commands)
    rig.diagram.ForcedPublish(rig.context)  # a publish, forced or periodic, sends nothing once faulted
    with pytest.raises(ArmDriverError, match="faulted"):
        rig.simulator.AdvanceTo(rig.context.get_time() + 3 * PERIOD)
    lcm.HandleSubscriptions(0)
    assert len(commands) == sent
    emulator.Step(PERIOD)
    assert emulator.num_commands == sent


def test_lcm_nan_in_the_first_status_faults_before_any_command(kinematics, q_start):
    lcm = DrakeLcm("memq://")
    emulator = Irb120LcmEmulator(lcm, kinematics, q_start)
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    rig = Rig(kinematics, lcm, q_start, to_transform(NEARBY))
    emulator.PublishStatus(q=np.full(6, math.nan))
    with pytest.raises(ArmDriverError, match="joint_1 is nan"):
        rig.simulator.Initialize()
    lcm.HandleSubscriptions(0)
    assert commands == [] and rig.driver.status.faulted


def test_lcm_encoder_noise_past_a_limit_is_accepted(kinematics, q_start):
    lcm, emulator, commands, rig = _lcm_rig(kinematics, q_start)
    q_noisy = emulator.q
    q_noisy[1] = kinematics.position_upper_limits[1] + 0.6 * MEASURED_LIMIT_TOLERANCE_RAD
    emulator.PublishStatus(q=q_noisy)
    rig.simulator.AdvanceTo(rig.context.get_time() + PERIOD)
    assert not rig.driver.status.faulted
    np.testing.assert_array_equal(rig.out("q_measured"), q_noisy)


# ----------------------------------------------------------------------------------------------
# Deadlines: slow drips end at the reply's deadline
# ----------------------------------------------------------------------------------------------


def test_get_info_dripping_one_byte_every_90_ms_ends_at_the_reply_deadline(emulator):
    # A quiet of 1 s ends the text: a byte held up by a loaded machine is still "arriving".
    with RapidClient(reply_timeout_s=2.0, info_idle_s=1.0).connect(*emulator.address) as client:
        emulator.inject("drip", drip_s=0.09)  # ~60 bytes: ~5 s, each byte well inside the info quiet
        start = time.monotonic()
        with pytest.raises(RapidTimeoutError, match=r"get_info: the info text was still arriving at the 2 s "
                                                    r"timeout") as info:
            client.get_info()
        elapsed = time.monotonic() - start
        assert info.value.command == "get_info" and info.value.timeout_s == 2.0 and client.faulted
        assert elapsed >= 2.0 - 1e-3  # not before the deadline (a lower bound)


def test_get_info_from_a_server_that_never_stops_dripping():
    """A peer that drips text until the 1024-byte rawbytes limit (~95 s at 0.09 s a byte)."""
    listener = socket.create_server(("127.0.0.1", 0))
    listener.settimeout(5.0)
    done = threading.Event()

    def serve():
        conn, _ = listener.accept()
        with conn:
            conn.recv(2)
            conn.sendall(rp.encode_ack(rp.ACK_OK))
            try:
                for _ in range(rp.RAPID_RAWBYTES_MAX):
                    if done.wait(0.09):
                        return
                    conn.sendall(b"x")
            except OSError:
                return  # the client went away

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    try:
        with RapidClient(reply_timeout_s=2.0, info_idle_s=1.0).connect(*listener.getsockname()) as client:
            start = time.monotonic()
            with pytest.raises(RapidTimeoutError, match="get_info: the info text was still arriving at the 2 s"):
                client.get_info()  # ended by its deadline, ~90 s before the text would end
            assert time.monotonic() - start >= 2.0 - 1e-3
    finally:
        done.set()
        thread.join(5.0)
        listener.close()
    assert not thread.is_alive()


def test_dripping_move_reply_ends_at_the_move_deadline(emulator):
    # The 2-byte ack, a byte every 0.5 s: the second cannot come before 1 s, after the 0.9 s deadline;
    # the first has 0.4 s to spare.
    with RapidClient(move_timeout_s=0.9).connect(*emulator.address) as client:
        emulator.inject("drip", drip_s=0.5)
        start = time.monotonic()
        with pytest.raises(RapidTimeoutError, match=r"move_linear: no complete reply within the 0\.9 s timeout "
                                                    r"\(got 1 of 2 bytes of the ack\)"):
            client.move_linear(emulator.tcp_pose)
        assert time.monotonic() - start >= 0.9 - 1e-3


def test_dripping_joint_reply_ends_at_the_reply_deadline(emulator):
    with RapidClient(reply_timeout_s=1.0).connect(*emulator.address) as client:
        emulator.inject("drip", drip_s=0.09)  # 26 bytes: ~2.3 s
        start = time.monotonic()
        with pytest.raises(RapidTimeoutError, match=r"get_joint_angles: no complete reply within the 1 s .*payload"):
            client.get_joint_angles()
        assert time.monotonic() - start >= 1.0 - 1e-3


def test_a_drip_inside_the_deadline_is_a_normal_reply(emulator):
    # Generous: the drip ends inside them however a loaded machine holds a byte up.
    with RapidClient(reply_timeout_s=10.0, info_idle_s=0.5).connect(*emulator.address) as client:
        expected_info = client.get_info()
        emulator.inject("drip", drip_s=0.01)
        np.testing.assert_allclose(client.get_joint_angles(), emulator.joint_angles_deg, atol=1e-4)
        emulator.inject("drip", drip_s=0.01)
        assert client.get_info() == expected_info
    assert emulator.reply_log[-1] == rp.encode_ack(rp.ACK_OK) + expected_info.encode()
