"""The IRB 120 LCM driver, its loopback emulator and the TacTip/pose LCM publishers."""

import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from drake import lcmt_drake_signal, lcmt_iiwa_command, lcmt_iiwa_status, lcmt_image
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcm, Subscriber
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource
from pydrake.systems.sensors import ImageGrey8U

from pbts_drake.core.kinematics import UnreachablePoseError
from pbts_drake.core.pose import to_transform
from pbts_drake.servo.scenario import Scenario
from pbts_drake.station.config import SafetyLimits
from pbts_drake.station.lcm_driver import (
    COMMAND_CHANNEL,
    IMAGE_CHANNEL,
    POSE_COORDS,
    STATUS_CHANNEL,
    X_BS_COMMAND_CHANNEL,
    X_FS_ESTIMATED_CHANNEL,
    AddTactipLcmPublishers,
    CommandRefusedError,
    DecodeCommand,
    DecodeImageMessage,
    DecodePoseSignal,
    DecodeStatus,
    Irb120LcmArm,
    Irb120LcmEmulator,
    MakeCommandMessage,
)
from pbts_drake.station.make_station import MakeKinematics, SolveStartConfiguration

pytestmark = pytest.mark.network

PERIOD = 0.01
START = list(Scenario().station.start_pose)  # the default scenario's start pose (mm, deg)
NEARBY = list(np.add(START, [4.0, 2.0, -3.0, 3.0, -2.0, 4.0]))  # a few mm and degrees away: an allowed step
UDPM_URL = "udpm://239.255.76.67:7667?ttl=0"


@pytest.fixture(scope="module")
def kinematics():
    return MakeKinematics(Scenario().station)


@pytest.fixture(scope="module")
def q_start(kinematics):
    return SolveStartConfiguration(kinematics, Scenario().station)


class Rig:
    """The driver in a diagram, its ports exported."""

    def __init__(self, kinematics, lcm, q_initial, X_command, **driver_options):
        builder = DiagramBuilder()
        self.driver = builder.AddNamedSystem("irb120_driver", Irb120LcmArm(
            kinematics, lcm, q_initial, period_sec=PERIOD, **driver_options))
        builder.ExportInput(self.driver.GetInputPort("X_BS_command"), "X_BS_command")
        for name in ("q_measured", "q_command", "X_BS_goal", "X_BS_measured", "status"):
            builder.ExportOutput(self.driver.GetOutputPort(name), name)
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self.command(X_command)

    def command(self, X):
        self.diagram.GetInputPort("X_BS_command").FixValue(self.context, X)

    def out(self, name):
        return self.diagram.GetOutputPort(name).Eval(self.context)


def _recorder(lcm, channel, lcm_type):
    messages = []
    lcm.Subscribe(channel, lambda data: messages.append(lcm_type.decode(data)))
    return messages


def test_driver_publishes_the_ik_command_and_reports_the_status(kinematics, q_start):
    lcm = DrakeLcm("memq://")
    emulator = Irb120LcmEmulator(lcm, kinematics, q_start)
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    statuses = Subscriber(lcm, STATUS_CHANNEL, lcmt_iiwa_status)
    X_command = to_transform(NEARBY)
    rig = Rig(kinematics, lcm, q_start, X_command)

    emulator.Step(0.0)  # the robot reports where it is
    rig.simulator.Initialize()  # the driver reads the status, solves the command and publishes it
    lcm.HandleSubscriptions(0)
    assert len(commands) == 1
    message = commands[0]
    assert message.num_joints == 6 and len(message.joint_position) == 6 and message.utime == 0
    q = DecodeCommand(message)
    assert kinematics.CalcSensorPose(q).IsNearlyEqualTo(X_command, 1e-7)
    np.testing.assert_allclose(rig.out("q_command"), q)
    assert rig.out("X_BS_goal").IsNearlyEqualTo(X_command, 1e-12)
    np.testing.assert_allclose(rig.out("q_measured"), q_start)

    # Lockstep: the robot moves for one period, the driver reads its status.
    moving = False
    for k in range(1, 40):
        emulator.Step(PERIOD)
        rig.simulator.AdvanceTo(k * PERIOD)
        q_measured = rig.out("q_measured")
        np.testing.assert_array_equal(q_measured, DecodeStatus(statuses.message))
        np.testing.assert_array_equal(q_measured, emulator.q)
        assert rig.out("X_BS_measured").IsNearlyEqualTo(kinematics.CalcSensorPose(q_measured), 1e-12)
        moving |= 0 < np.max(np.abs(q_measured - q_start)) < np.max(np.abs(q - q_start)) - 1e-6
    assert moving  # seen part way
    np.testing.assert_allclose(rig.out("q_measured"), q, atol=1e-12)
    assert rig.out("X_BS_measured").IsNearlyEqualTo(X_command, 1e-7)
    lcm.HandleSubscriptions(0)
    assert len(commands) > 30  # streamed every period
    assert all(np.array_equal(DecodeCommand(m), q) for m in commands)
    assert commands[-1].utime == int(round(rig.context.get_time() * 1e6))

    # A second command is solved from the first and streamed in its place.
    X_next = to_transform(list(np.add(NEARBY, [2.0, 0, 0, 0, 0, 0])))
    rig.command(X_next)
    emulator.Step(PERIOD)
    rig.simulator.AdvanceTo(rig.context.get_time() + 2 * PERIOD)
    lcm.HandleSubscriptions(0)
    assert kinematics.CalcSensorPose(DecodeCommand(commands[-1])).IsNearlyEqualTo(X_next, 1e-7)
    assert rig.out("X_BS_goal").IsNearlyEqualTo(X_next, 1e-12)


def test_no_command_goes_out_before_a_status(kinematics, q_start):
    lcm = DrakeLcm("memq://")
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    rig = Rig(kinematics, lcm, q_start, to_transform(NEARBY))
    rig.simulator.AdvanceTo(5 * PERIOD)
    lcm.HandleSubscriptions(0)
    assert commands == []
    assert not rig.driver.HasStatus(rig.driver.GetMyContextFromRoot(rig.context))
    np.testing.assert_array_equal(rig.out("q_measured"), q_start)
    np.testing.assert_array_equal(rig.out("q_command"), q_start)


def test_drakes_command_publisher_would_send_before_a_status():
    """Why the driver publishes itself: Drake's IiwaCommandSender behind an LcmPublisherSystem sends
    a command every period whatever it holds, where the driver sends none before a status."""
    from pydrake.manipulation import IiwaCommandSender
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.lcm import LcmPublisherSystem
    from pydrake.systems.primitives import ConstantVectorSource

    lcm = DrakeLcm("memq://")
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    builder = DiagramBuilder()
    joints = builder.AddSystem(ConstantVectorSource(np.zeros(6)))
    sender = builder.AddSystem(IiwaCommandSender(6))
    publisher = builder.AddSystem(LcmPublisherSystem.Make(
        channel=COMMAND_CHANNEL, lcm_type=lcmt_iiwa_command, lcm=lcm, publish_period=PERIOD, use_cpp_serializer=True))
    builder.Connect(joints.get_output_port(), sender.get_position_input_port())
    builder.Connect(sender.get_output_port(), publisher.get_input_port())
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(5 * PERIOD)
    lcm.HandleSubscriptions(0)
    assert len(commands) == 6  # at t = 0, 1, ..., 5 periods, no status ever received


#: Limits that let any pose through to the IK.
WIDE_OPEN = SafetyLimits(workspace_min_mm=[-1000.0, -1000.0, -1000.0], workspace_max_mm=[1000.0, 1000.0, 1000.0],
                         max_step_mm=1000.0, max_step_deg=180.0)


@pytest.mark.parametrize("pose, safety, error, words", [
    ([900.0, 0.0, 197.0, 0.0, 0.0, 0.0], None, CommandRefusedError, "outside the workspace box"),
    ([900.0, 0.0, 197.0, 0.0, 0.0, 0.0], WIDE_OPEN, UnreachablePoseError, "unreachable"),
    (list(np.add(START, [30.0, 0, 0, 0, 0, 0])), None, CommandRefusedError, "30.0 mm"),  # reachable, too far
    (list(np.add(START, [0, 0, 0, 0, 0, 25.0])), None, CommandRefusedError, "deg"),  # a 25 deg twist
])
def test_refused_commands_are_never_published(kinematics, q_start, pose, safety, error, words):
    lcm = DrakeLcm("memq://")
    emulator = Irb120LcmEmulator(lcm, kinematics, q_start)
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    rig = Rig(kinematics, lcm, q_start, to_transform(pose), safety=safety)
    emulator.Step(0.0)
    with pytest.raises(error, match=words):
        rig.simulator.Initialize()
    lcm.HandleSubscriptions(0)
    assert commands == []


def test_hold_mode_keeps_streaming_the_last_accepted_command(kinematics, q_start):
    lcm = DrakeLcm("memq://")
    emulator = Irb120LcmEmulator(lcm, kinematics, q_start)
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    X_good = to_transform(list(np.add(START, [2.0, 0, -1.0, 0, 0, 1.0])))
    rig = Rig(kinematics, lcm, q_start, X_good, on_refusal="hold", max_joint_step_rad=np.radians(5.0))
    emulator.Step(0.0)
    rig.simulator.Initialize()
    q_good = rig.out("q_command").copy()
    rig.command(to_transform(list(np.add(START, [0, 0, 0, 0, 0, 9.0]))))  # a 9 deg twist: joint 6 steps > 5 deg
    for k in range(1, 6):
        emulator.Step(PERIOD)
        rig.simulator.AdvanceTo(k * PERIOD)
    lcm.HandleSubscriptions(0)
    assert len(commands) == 6
    assert all(np.array_equal(DecodeCommand(m), q_good) for m in commands)
    np.testing.assert_array_equal(rig.out("q_command"), q_good)
    assert rig.out("X_BS_goal").IsNearlyEqualTo(X_good, 1e-12)


def test_emulator_moves_at_the_joint_speed_limits_and_ignores_bad_commands(kinematics, q_start):
    lcm = DrakeLcm("memq://")
    emulator = Irb120LcmEmulator(lcm, kinematics, q_start)
    statuses = Subscriber(lcm, STATUS_CHANNEL, lcmt_iiwa_status)
    target = q_start + np.radians([10.0, 0, 0, 0, 0, -10.0])
    lcm.Publish(COMMAND_CHANNEL, MakeCommandMessage(target, 0).encode())
    q = emulator.Step(0.01)
    np.testing.assert_allclose(q - q_start, np.sign(target - q_start) * np.where(
        target != q_start, kinematics.velocity_limits * 0.01, 0.0), atol=1e-12)
    lcm.HandleSubscriptions(0)
    assert statuses.message.utime == 10000
    np.testing.assert_allclose(statuses.message.joint_position_commanded, target)
    outside = kinematics.position_upper_limits + 0.1
    lcm.Publish(COMMAND_CHANNEL, MakeCommandMessage(outside, 0).encode())
    for _ in range(50):
        emulator.Step(0.02)
    np.testing.assert_allclose(emulator.q, target, atol=1e-12)  # the bad command was ignored


def test_image_and_pose_publishers(kinematics):
    lcm = DrakeLcm("memq://")
    images = _recorder(lcm, IMAGE_CHANNEL, lcmt_image)
    estimates = _recorder(lcm, X_FS_ESTIMATED_CHANNEL, lcmt_drake_signal)
    command_poses = _recorder(lcm, X_BS_COMMAND_CHANNEL, lcmt_drake_signal)
    pixels = np.random.default_rng(0).integers(0, 256, (128, 128), dtype=np.uint8)
    image = ImageGrey8U(128, 128)
    image.mutable_data[:, :, 0] = pixels
    X_FS = to_transform([0.5, -1.0, -3.0, 2.0, -4.0, 1.5])
    X_BS = to_transform(START)
    builder = DiagramBuilder()
    source_image = builder.AddSystem(ConstantValueSource(AbstractValue.Make(image)))
    source_estimate = builder.AddSystem(ConstantValueSource(AbstractValue.Make(X_FS)))
    source_command = builder.AddSystem(ConstantValueSource(AbstractValue.Make(X_BS)))
    added = AddTactipLcmPublishers(builder, lcm, publish_period_sec=0.1,
                                   tactile_image=source_image.get_output_port(),
                                   X_FS_estimated=source_estimate.get_output_port(),
                                   X_BS_command=source_command.get_output_port())
    assert set(added) == {IMAGE_CHANNEL, X_FS_ESTIMATED_CHANNEL, X_BS_COMMAND_CHANNEL}
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(0.25)  # publications at 0, 0.1 and 0.2 s
    lcm.HandleSubscriptions(0)
    assert len(images) == len(estimates) == len(command_poses) == 3

    message = images[-1]
    assert (message.width, message.height, message.row_stride, message.size) == (128, 128, 128, 128 * 128)
    assert message.pixel_format == lcmt_image.PIXEL_FORMAT_GRAY
    assert message.channel_type == lcmt_image.CHANNEL_TYPE_UINT8
    assert message.compression_method == lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED
    assert message.header.utime == 200000 and message.header.seq == 2 and message.header.frame_name == "tactip"
    np.testing.assert_array_equal(DecodeImageMessage(message), pixels)
    np.testing.assert_array_equal(np.frombuffer(message.data, np.uint8).reshape(128, 128), pixels)

    for messages, X in ((estimates, X_FS), (command_poses, X_BS)):
        signal_message = messages[-1]
        assert signal_message.dim == 6 and tuple(signal_message.coord) == POSE_COORDS
        assert signal_message.timestamp == 200000
        assert DecodePoseSignal(signal_message).IsNearlyEqualTo(X, 1e-9)
    np.testing.assert_allclose(command_poses[-1].val, START, atol=1e-9)  # mm and degrees


def _multicast_works(url: str, channel: str) -> bool:
    lcm = DrakeLcm(url)
    received = []
    lcm.Subscribe(channel, received.append)
    deadline = time.monotonic() + 1.0
    while not received and time.monotonic() < deadline:
        lcm.Publish(channel, b"probe")
        lcm.HandleSubscriptions(50)
    return bool(received)


def test_udpm_bus_with_lcm_logger(kinematics, q_start, tmp_path):
    """A real UDP multicast bus (ttl=0: this host only): the emulator on its own thread and
    DrakeLcm, the driver in a real-time simulation, ``lcm-logger`` recording the traffic."""
    lcm_module = pytest.importorskip("lcm", reason="the PyPI `lcm` package (lcm-logger, EventLog) is not installed")
    logger_exe = shutil.which("lcm-logger", path=str(Path(sys.executable).parent)) or shutil.which("lcm-logger")
    if logger_exe is None:
        pytest.skip("lcm-logger is not on the PATH (pip install lcm)")
    suffix = uuid.uuid4().hex[:8]  # private channels: other processes may share the group
    command_channel, status_channel = f"IRB120_COMMAND_{suffix}", f"IRB120_STATUS_{suffix}"
    try:
        works = _multicast_works(UDPM_URL, f"PROBE_{suffix}")
    except RuntimeError as e:
        pytest.skip(f"cannot open an LCM udpm socket here ({e})")
    if not works:
        pytest.skip("UDP multicast on loopback does not deliver here (no multicast route?)")

    log_path = tmp_path / "irb120.lcmlog"
    logger = subprocess.Popen([logger_exe, f"--lcm-url={UDPM_URL}", f"--channel=IRB120_.*_{suffix}", "-f", "-q",
                               "--flush-interval=20", str(log_path)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    emulator = Irb120LcmEmulator(DrakeLcm(UDPM_URL), kinematics, q_start, command_channel=command_channel,
                                 status_channel=status_channel)
    try:
        time.sleep(0.3)  # the logger joins the group
        lcm = DrakeLcm(UDPM_URL)
        X_command = to_transform(NEARBY)
        rig = Rig(kinematics, lcm, q_start, X_command, command_channel=command_channel, status_channel=status_channel)
        emulator.Start(0.005)
        rig.simulator.set_target_realtime_rate(1.0)
        rig.simulator.AdvanceTo(0.4)
        emulator.Stop()
        rig.simulator.AdvanceTo(0.45)
        time.sleep(0.2)  # the logger flushes
    finally:
        emulator.Stop()
        logger.send_signal(signal.SIGINT)
        try:
            logger.wait(timeout=5)
        except subprocess.TimeoutExpired:
            logger.kill()
            logger.wait()
    assert emulator.num_commands > 5
    assert rig.out("X_BS_measured").IsNearlyEqualTo(X_command, 1e-7)

    events = list(lcm_module.EventLog(str(log_path), "r"))
    commands = [lcmt_iiwa_command.decode(e.data) for e in events if e.channel == command_channel]
    statuses = [lcmt_iiwa_status.decode(e.data) for e in events if e.channel == status_channel]
    assert len(commands) >= 5 and len(statuses) >= 5, logger.stderr.read().decode()
    for message in commands:
        assert kinematics.CalcSensorPose(DecodeCommand(message)).IsNearlyEqualTo(X_command, 1e-7)
    np.testing.assert_allclose(DecodeStatus(statuses[-1]), DecodeCommand(commands[-1]), atol=1e-9)


def test_lcm_station_exports_the_sim_ports():
    from pydrake.lcm import DrakeLcmParams
    from test_station import EXPORTED_INPUTS, EXPORTED_OUTPUTS, _ports

    from pbts_drake.servo.scenario import Scenario
    from pbts_drake.station.config import Irb120LcmDriver
    from pbts_drake.station.make_station import MakeStation

    scenario = Scenario()
    scenario.station.driver = Irb120LcmDriver()
    scenario.station.lcm_buses = {"default": DrakeLcmParams(lcm_url="memq://")}
    inputs, outputs = _ports(MakeStation(scenario.validate().station))
    assert inputs == EXPORTED_INPUTS and outputs == EXPORTED_OUTPUTS


def test_servo_publishes_image_estimate_and_command_on_lcm(tmp_path):
    from pydrake.lcm import DrakeLcm, DrakeLcmParams
    from pydrake.systems.analysis import Simulator

    from pbts_drake.core.paths import scenarios_file
    from pbts_drake.servo.builder import BuildServoDiagram
    from pbts_drake.servo.scenario import LoadScenario

    scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    scenario.station.lcm_buses["taps"] = DrakeLcmParams(lcm_url="memq://")
    scenario.experiment.lcm_bus = "taps"
    servo = BuildServoDiagram(scenario)
    lcm = servo.lcm
    received = {"TACTIP_IMAGE": 0, "PBTS_X_FS_ESTIMATED": 0, "PBTS_X_BS_COMMAND": 0}
    for channel in received:
        lcm.Subscribe(channel, lambda data, c=channel: received.__setitem__(c, received[c] + 1))
    simulator = Simulator(servo.diagram)
    simulator.AdvanceTo(0.45)
    lcm.HandleSubscriptions(0)
    assert all(n >= 4 for n in received.values()), received
    assert isinstance(lcm, DrakeLcm)
