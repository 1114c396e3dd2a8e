"""The station and the simulated IRC5: IK within limits, straight-line moves, clear errors."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator

from pbts_drake.core.kinematics import UnreachablePoseError
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.servo.scenario import Scenario
from pbts_drake.station.irb120_sim_driver import PATH_ORIENTATION_TOLERANCE_RAD, PATH_POSITION_TOLERANCE_M
from pbts_drake.station.make_station import MakeKinematics, MakeStation, ObjectGeometryIds, StationDriver

EXPORTED_INPUTS = {"irb120.X_BS_command"}
EXPORTED_OUTPUTS = {"irb120.X_BS_measured", "irb120.q_measured", "irb120.status",
                    "tactip.camera_image", "tactip.tactile_image", "tactip.marker_positions",
                    "tactip.in_contact", "tactip.contact_force", "query_object", "tactip.X_BS_true"}


def _ports(system):
    inputs = {system.get_input_port(i).get_name() for i in range(system.num_input_ports())}
    outputs = {system.get_output_port(i).get_name() for i in range(system.num_output_ports())}
    return inputs, outputs


@pytest.fixture(scope="module")
def kinematics():
    return MakeKinematics(Scenario().station)


def _station_sim(scenario):
    station = MakeStation(scenario.station)
    simulator = Simulator(station)
    context = simulator.get_mutable_context()
    command = station.GetInputPort("irb120.X_BS_command")
    command.FixValue(context, to_transform(scenario.station.start_pose))
    simulator.Initialize()
    return station, simulator, context, command


def _measured(station, context):
    return from_transform(station.GetOutputPort("irb120.X_BS_measured").Eval(context))


@pytest.mark.parametrize("mode", ["kinematic", "dynamic"])
def test_station_ports_are_the_same_in_both_modes(mode):
    scenario = Scenario()
    scenario.station.driver.mode = mode
    inputs, outputs = _ports(MakeStation(scenario.station))
    assert inputs == EXPORTED_INPUTS
    assert outputs == EXPORTED_OUTPUTS


@pytest.mark.parametrize("mode", ["kinematic", "dynamic"])
def test_station_starts_at_the_start_pose(mode):
    scenario = Scenario()
    scenario.station.driver.mode = mode
    station = MakeStation(scenario.station)
    context = station.CreateDefaultContext()
    np.testing.assert_allclose(_measured(station, context), scenario.station.start_pose, atol=1e-5)
    q = station.GetOutputPort("irb120.q_measured").Eval(context)
    kin = StationDriver(station).kinematics
    assert kin.CheckLimits(q) is None


def test_objects_have_proximity_geometry():
    station = MakeStation(Scenario().station)
    assert len(ObjectGeometryIds(station, 0)) == 1
    with pytest.raises(IndexError, match="no object 1"):
        ObjectGeometryIds(station, 1)


def test_ik_solution_is_exact_and_within_limits(kinematics):
    q_guess = np.radians([0, 10, 20, 0, 60, 0])
    for pose in ([370, 0, 197, 0, 0, 0], [320, 60, 230, 20, -15, 40], [420, -40, 180, -30, 25, -120]):
        q = kinematics.Solve(to_transform(pose), q_guess)
        assert kinematics.CheckLimits(q) is None
        np.testing.assert_allclose(from_transform(kinematics.CalcSensorPose(q)), pose, atol=1e-5)


def test_ik_far_jump_uses_the_global_solver(kinematics):
    """A target far from the guess still solves (Drake's InverseKinematics fallback)."""
    q = kinematics.Solve(to_transform([250, -250, 300, 0, 40, -60]), np.zeros(6))
    np.testing.assert_allclose(from_transform(kinematics.CalcSensorPose(q)), [250, -250, 300, 0, 40, -60], atol=1e-5)


def test_unreachable_pose_names_the_pose(kinematics):
    with pytest.raises(UnreachablePoseError, match=r"\(900\.0, 0\.0, 200\.0.*out of the arm's reach"):
        kinematics.Solve(to_transform([900, 0, 200, 0, 0, 0]), np.radians([0, 10, 20, 0, 60, 0]))


def test_joint_limit_violation_is_named(kinematics):
    """A pose the chain reaches only with joint 3 past its +70 deg limit."""
    q_beyond = np.radians([0, -30, 85, 0, 40, 0])
    X = kinematics.CalcSensorPose(q_beyond)
    with pytest.raises(UnreachablePoseError, match="joint_3 would be at"):
        kinematics.Solve(X, np.radians([0, -30, 65, 0, 40, 0]))


def test_unreachable_start_pose_is_refused():
    scenario = Scenario()
    scenario.station.start_pose = [900, 0, 200, 0, 0, 0]
    with pytest.raises(UnreachablePoseError, match="start pose"):
        MakeStation(scenario.station)


def test_straight_line_motion_at_tcp_speed():
    """A 20 mm MoveL at 100 mm/s: on the line, monotonic, done after 0.2 s, orientation slerped."""
    scenario = Scenario()
    station, simulator, context, command = _station_sim(scenario)
    start = np.array(scenario.station.start_pose)
    goal = start + [20, 0, 0, 0, 0, 10]
    command.FixValue(context, to_transform(goal))
    samples = []
    for t in np.arange(0.01, 0.32, 0.02):  # sample between driver ticks
        simulator.AdvanceTo(t)
        samples.append((t, _measured(station, context)))
    progress = []
    for t, pose in samples:
        offset = pose[:3] - start[:3]
        s = offset[0] / 20
        progress.append(s)
        # On the straight line between the start and goal positions, to the driver's path
        # tolerance (1 um; its goals are solved exactly).
        np.testing.assert_allclose(offset[1:], 0, atol=PATH_POSITION_TOLERANCE_M * 1e3)
        # The orientation is interpolated with the position (same fraction of the move).
        assert pose[5] == pytest.approx(10 * s, abs=np.degrees(PATH_ORIENTATION_TOLERANCE_RAD) + 1e-4)
    assert np.all(np.diff(progress) >= -1e-12)
    # 20 mm at 100 mm/s: 0.2 s from the tick at t = 0 that saw the command; the tick at 0.18 s
    # already holds the pose for 0.2 s.
    moving = [t for (t, _), s in zip(samples, progress) if s < 1 - 1e-6]
    assert 0.16 <= max(moving) <= 0.2
    np.testing.assert_allclose(samples[-1][1], goal, atol=1e-5)


def test_joint_speed_limits_are_respected():
    """A large yaw turn is slowed to joint 6's 420 deg/s, as the IRC5 would."""
    scenario = Scenario()
    scenario.station.driver.angular_speed_deg_s = 5000
    station, simulator, context, command = _station_sim(scenario)
    h = scenario.station.driver.interpolation_period_sec
    command.FixValue(context, to_transform(np.array(scenario.station.start_pose) + [0, 0, 0, 0, 0, 150]))
    q_prev = station.GetOutputPort("irb120.q_measured").Eval(context).copy()
    limits = StationDriver(station).kinematics.velocity_limits
    for k in range(1, 40):
        simulator.AdvanceTo(k * h)
        q = station.GetOutputPort("irb120.q_measured").Eval(context).copy()
        assert np.all(np.abs(q - q_prev) / h <= limits * 1.05)
        q_prev = q
    assert _measured(station, context)[5] == pytest.approx(150, abs=1e-3)


@pytest.mark.parametrize("mode", ["kinematic", "dynamic"])
def test_unreachable_command_raises_and_the_arm_holds_still(mode):
    scenario = Scenario()
    scenario.station.driver.mode = mode
    station, simulator, context, command = _station_sim(scenario)
    simulator.AdvanceTo(0.1)
    before = _measured(station, context)
    command.FixValue(context, to_transform([900, 0, 200, 0, 0, 0]))
    with pytest.raises(UnreachablePoseError, match="unreachable"):
        simulator.AdvanceTo(0.3)
    np.testing.assert_allclose(_measured(station, context), before, atol=1e-3)
    driver = StationDriver(station)
    np.testing.assert_allclose(driver.GetOutputPort("X_BS_goal").Eval(driver.GetMyContextFromRoot(context))
                               .translation(), np.array(before[:3]) * 1e-3, atol=2e-5)  # dynamic: gravity sag of microns
    status = station.GetOutputPort("irb120.status").Eval(context)
    assert status.faulted and "unreachable" in status.message


def test_mounting_offset_moves_the_physical_sensor_frame_and_calibration_the_arms():
    """With a 5 mm / 2 deg mounting offset the same joint angles put the real S elsewhere; the
    arm's kinematics move only by the TCP calibration."""
    plain = MakeKinematics(Scenario().station)
    offset = Scenario()
    offset.station.mount.mounting_offset = [0, 5, 0, 2, 0, 0]
    q = np.radians([0, 10, 20, 0, 60, 0])
    X_MS = RigidTransform(RotationMatrix.MakeYRotation(np.pi), [0, 0, 0.0891])  # S in the mount frame
    expected = X_MS.inverse() @ to_transform(offset.station.mount.mounting_offset) @ X_MS
    physical = MakeKinematics(offset.station, physical=True)
    delta = plain.CalcSensorPose(q).inverse() @ physical.CalcSensorPose(q)
    assert delta.IsNearlyEqualTo(expected, 1e-9)
    assert np.linalg.norm(delta.translation()) > 1e-3
    assert MakeKinematics(offset.station).CalcSensorPose(q).IsNearlyEqualTo(plain.CalcSensorPose(q), 1e-12)
    offset.station.mount.tcp_calibration = list(offset.station.mount.mounting_offset)
    calibrated = MakeKinematics(offset.station)
    assert calibrated.CalcSensorPose(q).IsNearlyEqualTo(physical.CalcSensorPose(q), 1e-12)


def test_ik_through_the_wrist_singularity(kinematics):
    """At joint 5 ~ 0 a tiny roll needs joints 4 and 6 to swing ~90 deg: still solved."""
    q_singular = kinematics.Solve(to_transform([302.1, 0, 187.6, 0, -28.8, 0]), np.radians([0, 10, 20, 0, 60, 0]))
    assert abs(np.degrees(q_singular[4])) < 1
    target = to_transform([302.1, -0.1, 187.6, -0.3, -28.8, 0.2])
    q = kinematics.Solve(target, q_singular)
    assert kinematics.CalcSensorPose(q).IsNearlyEqualTo(target, 1e-6)


def test_ik_past_joint_6s_limit_turns_it_a_full_turn_back(kinematics, monkeypatch):
    """Turning the sensor on past joint 6's +-400 deg limit (a servo going round twice): the
    solution a full turn back inside the range, found without the global solver."""
    q_guess = np.radians([0, 30, 15, 0, 45, -399.0])
    target = kinematics.CalcSensorPose(np.radians([0, 30, 15, 0, 45, -401.0]))

    def no_global_solver(*args):
        raise AssertionError("the global solver ran")

    monkeypatch.setattr(kinematics, "_drake_ik", no_global_solver)
    q = kinematics.Solve(target, q_guess)
    assert kinematics.CheckLimits(q) is None
    assert np.degrees(q[5]) == pytest.approx(-41.0, abs=1e-3)
    assert kinematics.CalcSensorPose(q).IsNearlyEqualTo(target, 1e-8)
