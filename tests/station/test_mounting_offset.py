"""The mounting offset as an error of the rig that the arm does not know (the paper's Fig. 12c).

``mount.mounting_offset`` places the sensor in the simulated plant; the arm's kinematics (IK, FK,
``X_BS_measured``, the RAPID TCP) use the nominal mount and ``mount.tcp_calibration``. The servo's
ground truth comes from where the sensor really is (``tactip.X_BS_true``).
"""

import cv2
import numpy as np
import pytest
from pydrake.common.eigen_geometry import Quaternion
from pydrake.geometry import Role
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator

from pbts_drake.abb.rapid_emulator import RapidEmulator
from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.paths import scenarios_file
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.station.config import Irb120RapidDriver, SensorMount, StationConfig
from pbts_drake.station.make_station import (
    TRUE_POSE_PORT,
    EvaluationSensorPose,
    Irb120ModelOf,
    MakeStation,
    StationDriver,
)
from pbts_drake.tactip.config import TactipCamera

MOUNTING_ERROR = [0.0, 0.0, 0.0, 1.5, 0.0, 0.0]  # a 1.5 deg tilt of the sensor on the flange
SETTLING_STEPS = 20
#: S in the TacTip's mount frame (sdf/tactip/tactip.sdf): 89.1 mm out, pitched half a turn.
X_MS = RigidTransform(RotationMatrix.MakeYRotation(np.pi), [0, 0, 0.0891])
BS = [f"bs_{c}" for c in ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")]


def _disk_run(tmp_path_factory, calibrated: bool) -> dict[str, np.ndarray]:
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")  # the oracle, once round
    scenario.station.mount.mounting_offset = list(MOUNTING_ERROR)
    if calibrated:
        scenario.station.mount.tcp_calibration = list(MOUNTING_ERROR)
    out = tmp_path_factory.mktemp("calibrated" if calibrated else "uncalibrated")
    summary = RunServo(scenario, out)
    assert summary["completed"], summary["error"]
    assert summary["loop_closed_at_step"] is not None  # it went round the disk
    return ReadTrajectory(out / "trajectory.csv")


@pytest.fixture(scope="module")
def uncalibrated(tmp_path_factory):
    return _disk_run(tmp_path_factory, calibrated=False)


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    return _disk_run(tmp_path_factory, calibrated=True)


def _believed_axis(trajectory: dict[str, np.ndarray]) -> np.ndarray:
    """The z-axis in B of the sensor frame the arm believes in (bs_ columns), one row per step."""
    poses = np.stack([trajectory[name] for name in BS], axis=1)
    return np.array([to_transform(pose).rotation().matrix()[:, 2] for pose in poses])


def _tilt_deg(axis: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(axis[:, 2], -1.0, 1.0)))


def test_an_uncalibrated_mounting_error_precesses_the_measured_sensor_axis_round_the_disk(uncalibrated):
    settled = slice(SETTLING_STEPS, None)
    axis = _believed_axis(uncalibrated)[settled]
    # The arm's sensor axis leans 1.5 deg from vertical all the way round ...
    np.testing.assert_allclose(_tilt_deg(axis), 1.5, atol=0.02)
    # ... and the lean turns once round with the wrist: its direction keeps a fixed angle to the
    # sensor's yaw, and each horizontal component swings through +-sin(1.5 deg).
    azimuth = np.degrees(np.unwrap(np.arctan2(axis[:, 1], axis[:, 0])))
    yaw = np.degrees(np.unwrap(np.radians(uncalibrated["bs_gamma_deg"][settled])))
    assert abs(azimuth[-1] - azimuth[0]) > 330
    assert np.ptp(azimuth - yaw) < 1.0
    lean = np.sin(np.radians(1.5))
    for component in (axis[:, 0], axis[:, 1]):
        assert component.max() == pytest.approx(lean, abs=2e-4)
        assert component.min() == pytest.approx(-lean, abs=2e-4)
    # The real sensor stays normal to the top face, on its reference: the servo corrects the mount.
    for name, reference in (("alpha_deg", 0.0), ("beta_deg", 0.0), ("x_mm", 0.0), ("z_mm", -3.0)):
        np.testing.assert_allclose(uncalibrated[f"true_{name}"][settled], reference, atol=0.02, err_msg=name)


def test_a_calibrated_mounting_error_does_not_precess(calibrated):
    settled = slice(SETTLING_STEPS, None)
    assert _tilt_deg(_believed_axis(calibrated)[settled]).max() < 1e-3
    for name in ("alpha_deg", "beta_deg"):
        np.testing.assert_allclose(calibrated[f"true_{name}"][settled], 0.0, atol=0.01, err_msg=name)


def _dome_centre(station, context) -> np.ndarray:
    """Where the plant's dome sphere is in B (its proximity geometry, posed by SceneGraph)."""
    query = station.GetOutputPort("query_object").Eval(context)
    inspector = query.inspector()
    (dome,) = [g for g in inspector.GetAllGeometryIds(Role.kProximity)
               if inspector.GetName(inspector.GetFrameId(g)).startswith("tactip::")]
    return query.GetPoseInWorld(dome).translation()


def test_the_station_exports_where_the_sensor_really_is():
    """The arm measures the pose it commanded; the sensor's geometry, and X_BS_true, are off by
    the mounting error, which the calibration takes off the arm's side."""
    config = StationConfig(mount=SensorMount(mounting_offset=[0, 5, 0, 2, 0, 0]))
    station = MakeStation(config)
    context = station.CreateDefaultContext()
    X_BS_measured = station.GetOutputPort("irb120.X_BS_measured").Eval(context)
    X_BS_true = station.GetOutputPort(TRUE_POSE_PORT).Eval(context)
    np.testing.assert_allclose(from_transform(X_BS_measured), config.start_pose, atol=1e-6)
    error = X_MS.inverse() @ to_transform(config.mount.mounting_offset) @ X_MS  # in S
    assert X_BS_true.IsNearlyEqualTo(X_BS_measured @ error, 1e-9)
    np.testing.assert_allclose(_dome_centre(station, context), X_BS_true @ np.array([0, 0, 0.02]), atol=1e-9)
    assert EvaluationSensorPose(station).get_name() == TRUE_POSE_PORT

    config.mount.tcp_calibration = list(config.mount.mounting_offset)
    calibrated = MakeStation(config)
    context = calibrated.CreateDefaultContext()
    X_BS_true = calibrated.GetOutputPort(TRUE_POSE_PORT).Eval(context)
    np.testing.assert_allclose(from_transform(X_BS_true), config.start_pose, atol=1e-6)


def test_a_real_rig_is_evaluated_on_the_arms_measured_pose(tmp_path):
    video = tmp_path / "grey.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (640, 480), False)
    for _ in range(2):
        writer.write(np.full((480, 640), 128, np.uint8))
    writer.release()
    mount = SensorMount(mounting_offset=[0.0, 0.0, 0.0, 1.5, 0.0, 0.0])  # a sim parameter: a real rig cannot know it
    station = MakeStation(StationConfig(sensor=TactipCamera(source=str(video)), mount=mount,
                                        driver=Irb120RapidDriver(host="127.0.0.1", port=1)))
    assert EvaluationSensorPose(station).get_name() == TRUE_POSE_PORT  # the same ports as every station
    context = station.CreateDefaultContext()
    X_BS_true = EvaluationSensorPose(station).Eval(context)
    assert X_BS_true.IsNearlyEqualTo(station.GetOutputPort("irb120.X_BS_measured").Eval(context), 1e-12)


def test_the_rapid_driver_sets_the_calibrated_tcp_not_the_mounting_error():
    offset = [0.0, 5.0, 0.0, 2.0, 0.0, 0.0]
    calibration = [1.0, -2.0, 0.5, 0.0, -1.0, 3.0]
    with RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()) as emulator:
        host, port = emulator.address
        config = StationConfig(mount=SensorMount(mounting_offset=offset, tcp_calibration=calibration),
                               driver=Irb120RapidDriver(host=host, port=port))
        station = MakeStation(config)
        simulator = Simulator(station)
        context = simulator.get_mutable_context()
        station.GetInputPort("irb120.X_BS_command").FixValue(context, to_transform(config.start_pose))
        try:
            simulator.Initialize()
            tcp = emulator.tcp  # (x, y, z mm; qw, qx, qy, qz): what set_tcp sent
            X_tool0_T = RigidTransform(Quaternion(tcp[3:] / np.linalg.norm(tcp[3:])), tcp[:3] * 1e-3)
            assert X_tool0_T.IsNearlyEqualTo(to_transform(calibration) @ X_MS, 1e-6)
            assert not X_tool0_T.IsNearlyEqualTo(to_transform(offset) @ X_MS, 1e-3)
            # The arm reached the start pose as it knows it; the simulated sensor sits off by the
            # part of the mounting error that the calibration does not cancel.
            X_BS_measured = station.GetOutputPort("irb120.X_BS_measured").Eval(context)
            np.testing.assert_allclose(from_transform(X_BS_measured), config.start_pose, atol=1e-3)
            uncancelled = (X_MS.inverse() @ to_transform(calibration).inverse() @ to_transform(offset) @ X_MS)
            X_BS_true = station.GetOutputPort(TRUE_POSE_PORT).Eval(context)
            assert X_BS_true.IsNearlyEqualTo(X_BS_measured @ uncancelled, 1e-9)
        finally:
            StationDriver(station).Close()


@pytest.mark.parametrize("value, message", [
    ([0, 0], "scenario: station.mount.tcp_calibration: "),
    ([0, 0, 0, float("nan"), 0, 0], "scenario: station.mount.tcp_calibration\\[3\\] must be finite"),
])
def test_a_malformed_tcp_calibration_is_refused_by_name(value, message):
    with pytest.raises(ValueError, match=message):
        StationConfig(mount=SensorMount(tcp_calibration=value)).validate()
