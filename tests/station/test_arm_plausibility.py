"""Plausibility of what the arm reports: a reading that contradicts the move just acknowledged
(offset, or frozen joints) faults the driver by name and nothing more is sent; step limits count
from the last command as well as from the measured pose.

Everything runs against the RAPID emulator on 127.0.0.1 (moves take no time) or a ``memq://`` LCM bus.
"""

import json
import re
import socket
import struct
import threading

import numpy as np
import pytest
from drake import lcmt_iiwa_command
from pydrake.lcm import DrakeLcm
from test_arm_faults import RAPID_PERIOD, START, RapidRig, _assert_nothing_more_is_sent
from test_lcm_driver import Rig, _recorder

from pbts_drake.abb.rapid_emulator import READING_FAULTS
from pbts_drake.abb.rapid_protocol import Command, RapidClient
from pbts_drake.apps import rapid_cli
from pbts_drake.apps.cli import main
from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.station.arm_driver import StepProblem
from pbts_drake.station.config import SafetyLimits
from pbts_drake.station.lcm_driver import COMMAND_CHANNEL, CommandRefusedError, DecodeCommand, Irb120LcmEmulator
from pbts_drake.station.make_station import Irb120ModelOf
from pbts_drake.station.rapid_driver import RapidDriverError

pytestmark = pytest.mark.network

#: The three lying servers: the fault, its options, and what the driver's fault must say.
CASES = {
    "offset_pose": ({"offset_mm": (0.0, 30.0, 0.0)},
                    r"get_joint_angles reply after the MoveL is implausible: .*30\.00 mm / 0\.00 deg away, more than "
                    r"the repeatability of 0\.1 mm / 0\.05 deg; nothing more is sent"),
    "offset_joints": ({"joint": 1, "offset_deg": 1.2},
                      r"get_joint_angles reply after the MoveL is implausible: .* 1\.20 deg away, more than the "
                      r"repeatability of 0\.1 mm / 0\.05 deg; nothing more is sent"),
    "freeze_joints": ({}, r"get_joint_angles reply after the MoveL is implausible: the joint readings are frozen: "
                          r"the joints read back are identical to those before the move, which should have moved "
                          r"the sensor 1\.00 mm"),
}


@pytest.fixture(scope="module")
def model():
    return Irb120ModelOf()


def _move_count(emulator):
    return sum(1 for raw in emulator.wire_log if struct.unpack(">H", raw[:2])[0] == Command.MOVE_LINEAR)


# ----------------------------------------------------------------------------------------------
# The RAPID driver alone
# ----------------------------------------------------------------------------------------------


def _lying_move(fault, after_moves):
    """The move whose read-back lies: the ``after_moves``-th for an offset; the next one for frozen
    joints (those of the ``after_moves``-th move's end are read back right, then stay)."""
    return after_moves + (fault == "freeze_joints")


@pytest.mark.parametrize("fault", list(CASES))
def test_a_reading_that_contradicts_the_move_faults_the_driver(model, emulator, fault):
    options, words = CASES[fault]
    emulator.inject(fault, after_moves=4, **options)
    lied = _lying_move(fault, 4)
    rig = RapidRig(model.kinematics, model.q_start, emulator)
    try:
        rig.simulator.Initialize()  # move 1: to the start pose
        for k in range(1, lied - 1):  # moves 2 .. lied - 1: 1 mm steps along x, read back where commanded
            rig.command(list(np.add(START, [k, 0, 0, 0, 0, 0])))
            rig.simulator.AdvanceTo(k * RAPID_PERIOD)
            assert not rig.driver.status.faulted
        q_good = rig.q_measured()
        rig.command(list(np.add(START, [lied - 1, 0, 0, 0, 0, 0])))
        with pytest.raises(RapidDriverError, match=words):
            rig.simulator.AdvanceTo(rig.context.get_time() + RAPID_PERIOD)
        status = rig.driver.status
        assert status.faulted and status.message.startswith("RapidDriverError: ") and "implausible" in status.message
        assert emulator.moves_done == lied == _move_count(emulator)  # the move read back wrong was the last one sent
        np.testing.assert_array_equal(rig.q_measured(), q_good)  # the implausible reading never reached the state
        _assert_nothing_more_is_sent(rig, emulator)
        assert emulator.moves_done == lied
    finally:
        rig.close()


def test_a_reading_off_at_start_up_faults_before_any_tick(model, emulator):
    emulator.inject("offset_pose", after_moves=1)  # the move to the start pose reads 30 mm to the side
    rig = RapidRig(model.kinematics, model.q_start, emulator)
    try:
        with pytest.raises(RapidDriverError, match=r"at start-up: the get_joint_angles reply after the MoveL to the "
                                                   r"start pose is implausible: .*30\.00 mm"):
            rig.simulator.Initialize()
        assert emulator.moves_done == 1
        _assert_nothing_more_is_sent(rig, emulator)
    finally:
        rig.close()


def test_readings_within_the_repeatability_are_accepted(model, emulator):
    # 0.2 deg on joint 6 turns the sensor about its own axis: 0.2 deg off, inside a 0.5 deg repeatability.
    emulator.inject("offset_joints", joint=6, offset_deg=0.2)
    rig = RapidRig(model.kinematics, model.q_start, emulator, repeatability_deg=0.5)
    try:
        rig.simulator.Initialize()
        rig.command(list(np.add(START, [1, 0, 0, 0, 0, 0])))
        rig.simulator.AdvanceTo(RAPID_PERIOD)
        assert not rig.driver.status.faulted
        np.testing.assert_allclose(rig.q_measured()[5], np.radians(emulator.joint_angles_deg[5] + 0.2), atol=1e-6)
    finally:
        rig.close()


def test_the_step_limit_counts_from_the_last_command_too(model, emulator):
    """A emulator whose readings lie 30 mm to the side, within a (loose) repeatability: a command
    2 mm from the reading is 30 mm from where the arm was sent, and is refused before it is sent."""
    emulator.inject("offset_pose", after_moves=1)
    rig = RapidRig(model.kinematics, model.q_start, emulator, repeatability_mm=50.0)
    try:
        rig.simulator.Initialize()
        X_read = model.kinematics.CalcSensorPose(rig.q_measured())
        np.testing.assert_allclose(X_read.translation()[1] * 1e3, START[1] + 30.0, atol=1e-3)
        rig.command(list(np.add(from_transform(X_read), [2, 0, 0, 0, 0, 0])))
        with pytest.raises(RapidDriverError, match=r"is a step of 30\.1 mm / 0\.0 deg from the last commanded pose, "
                                                   r"over the limit of 10 mm / 10 deg per command; nothing was sent"):
            rig.simulator.AdvanceTo(RAPID_PERIOD)
        assert emulator.moves_done == 1 == _move_count(emulator)  # only the start-up move
    finally:
        rig.close()


def test_step_problem_names_the_pose_it_counts_from():
    X = to_transform(START)
    near = to_transform(list(np.add(START, [4, 0, 0, 0, 0, 0])))
    far = to_transform(list(np.add(START, [-8, 0, 0, 0, 0, 0])))
    assert StepProblem(X, near, near, 10, 10) is None
    assert StepProblem(X, near, None, 10, 10) is None
    assert "12.0 mm / 0.0 deg from the last commanded pose" in StepProblem(near, near, far, 10, 10)
    assert "12.0 mm / 0.0 deg from the measured pose" in StepProblem(near, far, near, 10, 10)
    turned = to_transform(list(np.add(START, [0, 0, 0, 0, 0, 12])))
    assert "0.0 mm / 12.0 deg from the last commanded pose" in StepProblem(X, X, turned, 10, 10)


# ----------------------------------------------------------------------------------------------
# The LCM driver: the same step limit from its last accepted command
# ----------------------------------------------------------------------------------------------


def test_lcm_step_limit_counts_from_the_last_accepted_command(model):
    lcm = DrakeLcm("memq://")
    emulator = Irb120LcmEmulator(lcm, model.kinematics, model.q_start)
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    rig = Rig(model.kinematics, lcm, model.q_start, to_transform(list(np.add(START, [8, 0, 0, 0, 0, 0]))))
    emulator.Step(0.0)
    rig.simulator.Initialize()  # accepted: 8 mm from the measured pose
    q_first = rig.out("q_command").copy()
    # 5 mm from where the arm still is, 13 mm from where it was sent.
    rig.command(to_transform(list(np.add(START, [-5, 0, 0, 0, 0, 0]))))
    with pytest.raises(CommandRefusedError, match=r"a step of 13\.0 mm / 0\.0 deg from the last commanded pose"):
        rig.simulator.AdvanceTo(0.01)
    lcm.HandleSubscriptions(0)
    assert commands and all(np.array_equal(DecodeCommand(m), q_first) for m in commands)


def test_the_lcm_driver_refuses_a_command_outside_its_workspace_box_before_publishing(model):
    lcm = DrakeLcm("memq://")
    emulator = Irb120LcmEmulator(lcm, model.kinematics, model.q_start)
    commands = _recorder(lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
    # The start pose is 207 mm up: a box whose top is at 205 mm leaves it out.
    rig = Rig(model.kinematics, lcm, model.q_start, to_transform(START),
              safety=SafetyLimits(workspace_max_mm=[560.0, 300.0, 205.0]))
    emulator.Step(0.0)
    with pytest.raises(CommandRefusedError, match=r"outside the workspace box \[150\.0, -300\.0, 80\.0\]\.\."
                                                  r"\[560\.0, 300\.0, 205\.0\] mm"):
        rig.simulator.Initialize()
    lcm.HandleSubscriptions(0)
    assert commands == [] and rig.driver.status.faulted  # nothing was ever published


# ----------------------------------------------------------------------------------------------
# The emulator's reading faults
# ----------------------------------------------------------------------------------------------


def test_emulator_reading_faults_lie_about_the_joints_not_the_arm(model, emulator):
    kinematics = model.kinematics
    with RapidClient().connect(*emulator.address) as client:
        pose = client.get_pose()  # of tool0, in the base frame (the emulator's defaults)
        emulator.inject("offset_joints", after_moves=1, joint=2, offset_deg=1.5)
        np.testing.assert_allclose(client.get_joint_angles(), emulator.joint_angles_deg, atol=1e-4)  # not yet
        client.move_linear([pose[0] + 2, *pose[1:]])
        q_true = emulator.joint_angles_deg
        np.testing.assert_allclose(client.get_joint_angles(), q_true + [0, 1.5, 0, 0, 0, 0], atol=1e-4)

        emulator.inject("offset_pose", offset_mm=(0, 0, -5))  # replaces the first, at once
        X_true = kinematics.CalcSensorPose(np.radians(emulator.joint_angles_deg))
        X_read = kinematics.CalcSensorPose(np.radians(client.get_joint_angles()))
        np.testing.assert_allclose((X_read.translation() - X_true.translation()) * 1e3, [0, 0, -5], atol=1e-3)
        np.testing.assert_allclose(X_read.rotation().matrix(), X_true.rotation().matrix(), atol=1e-5)
        np.testing.assert_allclose(client.get_pose()[:3] - emulator.tcp_pose[:3], [0, 0, -5], atol=1e-3)

        emulator.inject("freeze_joints", after_moves=1)
        client.move_linear([pose[0] + 4, *pose[1:]])
        q_frozen = client.get_joint_angles()
        np.testing.assert_allclose(q_frozen, emulator.joint_angles_deg, atol=1e-4)  # right at the end of move 1
        client.move_linear([pose[0] + 9, *pose[1:]])
        np.testing.assert_array_equal(client.get_joint_angles(), q_frozen)  # and ever after
        assert not np.allclose(emulator.joint_angles_deg, q_frozen, atol=0.1)  # the arm moved on

        emulator.clear_reading_fault()
        np.testing.assert_allclose(client.get_joint_angles(), emulator.joint_angles_deg, atol=1e-4)


@pytest.mark.parametrize("fault, options", [
    ("offset_pose", {"after_moves": -1}),
    ("offset_pose", {"joint": 2}),
    ("offset_pose", {"offset_mm": (1, 2)}),
    ("offset_joints", {"offset_deg": float("nan")}),
    ("freeze_joints", {"offset_deg": 1.0}),
    ("ack0_next", {"after_moves": 1}),
])
def test_emulator_refuses_bad_reading_fault_options(emulator, fault, options):
    with pytest.raises(ValueError):
        emulator.inject(fault, **options)


def test_emulator_cli_injects_a_reading_fault():
    stop = threading.Event()
    result = {}

    class Capture:
        def wait(self, timeout):
            return stop.wait(timeout)

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["--port", str(port), "--time-scale", "0", "--inject", "offset_joints", "--inject-after", "1",
            "--joint", "2", "--offset-deg", "1.5"]
    thread = threading.Thread(target=lambda: result.setdefault("rc", rapid_cli.main(argv, stop_event=Capture())),
                              daemon=True)
    thread.start()
    try:
        with RapidClient().connect("127.0.0.1", port, timeout_s=30.0) as client:
            q0 = client.get_joint_angles()
            client.move_linear(client.get_pose())  # to where it is: the true joints stay put
            np.testing.assert_allclose(client.get_joint_angles(), q0 + [0, 1.5, 0, 0, 0, 0], atol=1e-3)
    finally:
        stop.set()
        thread.join(30)
    assert result["rc"] == 0
    assert rapid_cli.INJECTABLE == READING_FAULTS
    assert rapid_cli.main(["--offset-deg", "1"]) == 2  # an option without --inject
    assert rapid_cli.main(["--port", "0", "--inject", "offset_joints", "--offset-mm", "1,2,3"]) == 2


# ----------------------------------------------------------------------------------------------
# End to end: pbts servo against a lying emulator
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fault", list(CASES))
def test_servo_against_a_lying_server_fails_naming_the_fault(emulator, tmp_path, capsys, fault):
    options, words = CASES[fault]
    emulator.inject(fault, after_moves=4, **options)
    host, port = emulator.address
    out = tmp_path / "run"
    rc = main(["servo", "--robot", f"rapid://{host}:{port}", "--steps", "12", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1
    assert "error: the run stopped early: RapidDriverError" in err and "implausible" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and not summary["completed"]
    assert summary["error"].startswith("RapidDriverError: ")
    assert summary["station"]["arm_status"] == {"faulted": True, "message": summary["error"]}
    assert re.search(words, summary["error"]), summary["error"]
    # The moves: the start pose and a step per servo tick until the reading lied; none after it.
    lied = _lying_move(fault, 4)
    assert emulator.moves_done == lied == _move_count(emulator)
    codes = [struct.unpack(">H", raw[:2])[0] for raw in emulator.wire_log]
    last_move = max(i for i, c in enumerate(codes) if c == Command.MOVE_LINEAR)
    assert codes[last_move + 1:] == [Command.GET_JOINT_ANGLES, Command.CLOSE]
    # The steps before the fault are kept, measured where the arm really was (no 30 mm, no 8 mm jump).
    rows = ReadTrajectory(out / "trajectory.csv")
    assert len(rows["step"]) == summary["steps_recorded"] == lied - 1  # step 0 at the start pose, then a move each
    assert np.all(np.abs(np.asarray(rows["bs_y_mm"]) - rows["bs_y_mm"][0]) < 0.5)
    p_mm = np.column_stack([rows["bs_x_mm"], rows["bs_y_mm"], rows["bs_z_mm"]])
    assert np.all(np.linalg.norm(np.diff(p_mm, axis=0), axis=1) < 1.5)
