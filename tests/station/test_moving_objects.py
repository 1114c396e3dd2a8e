"""Moving objects: a disk on a turntable or at a constant twist, its geometry and ground truth moving with it."""

import numpy as np
import pytest
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform, RotationMatrix

from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.paths import scenarios_file
from pbts_drake.core.pose import to_transform
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import EstimatorNamed, LoadScenario
from pbts_drake.station.config import ConstantTwist, Turntable
from pbts_drake.station.make_station import MakeStation, ObjectGeometryIds

YAML = """
turning_disk:
  station:
    objects:
      - file: package://pbts_drake/objects/disk.sdf
        pose: [350, 0, 200, 0, 0, 0]
        motion: {speed_deg_s: 2.0, axis_mm: [370, 0]}
    start_pose: [405, 0, 197, 0, 0, 0]
  experiment:
    feature: {name: edge, reference: [0, 1, -3, 0, 0, 0]}
    steps: 60
"""


def disk(speed=None, steps=60, estimator="oracle"):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    scenario.experiment.steps = steps
    scenario.experiment.estimator = EstimatorNamed(estimator)
    if speed is not None:
        pose = scenario.station.objects[0].pose
        scenario.station.objects[0].motion = Turntable(speed, [pose[0] + 20.0, pose[1]])
    return scenario.validate()


@pytest.fixture(scope="module")
def resting(tmp_path_factory):
    """The trajectory of the oracle loop round the disk at rest."""
    out = tmp_path_factory.mktemp("still")
    assert RunServo(disk(None), out)["status"] == "completed"
    return ReadTrajectory(out / "trajectory.csv")


def _run_moving(scenario, out):
    """The trajectory of the oracle loop round ``scenario``'s moving disk, and the rows past settling."""
    assert RunServo(scenario, out)["status"] == "completed"
    moving = ReadTrajectory(out / "trajectory.csv")
    settled = moving["step"] > 10
    assert np.abs(moving["true_z_mm"][settled] + 3).max() < 0.01
    return moving, settled


def test_a_turntable_is_read_from_yaml_and_checked():
    scenario = LoadScenario(data=YAML, scenario_name="turning_disk")
    assert scenario.station.objects[0].motion == Turntable(2.0, [370.0, 0.0])
    with pytest.raises(ValueError, match="axis_mm"):
        LoadScenario(data=YAML.replace("[370, 0]", "[370, 0, 1]"), scenario_name="turning_disk")
    with pytest.raises(ValueError, match="speed_deg_s"):
        LoadScenario(data=YAML.replace("2.0", ".nan"), scenario_name="turning_disk")
    dynamic = disk(2.0)
    dynamic.station.driver.mode = "dynamic"
    with pytest.raises(ValueError, match="kinematic"):
        dynamic.validate()


def test_the_servo_follows_the_rim_of_a_turning_disk(tmp_path, resting):
    """The oracle loop holds the edge while the disk turns 12 deg about an axis 20 mm off its
    centre, and its path differs from the one round the disk at rest by the disk's motion."""
    moving, settled = _run_moving(disk(2.0), tmp_path)
    assert np.abs(moving["true_x_mm"][settled]).max() < 0.05
    end = np.array([moving["bs_x_mm"][-1] - resting["bs_x_mm"][-1], moving["bs_y_mm"][-1] - resting["bs_y_mm"][-1]])
    assert np.linalg.norm(end) > 2.0  # 5.9 s at 2 deg/s about an axis 20-60 mm away


def test_the_moving_disk_experiment_runs_a_static_and_a_turning_disk(tmp_path):
    from pbts_drake.apps.paper import EXPERIMENTS, ExperimentSettings, RunExperiments

    assert EXPERIMENTS["moving-disk"].beyond_paper
    results = RunExperiments(["moving-disk"], ExperimentSettings(tmp_path, quick=True, estimator="oracle"))["moving-disk"]
    assert [r["name"] for r in results["runs"]] == ["static", "turntable_2_deg_s", "sliding_1_mm_s"]
    assert results["traced"] == "3/3"


def _geometry_pose_at(scenario, t):
    """X_BG of object 0's first geometry as the station's scene graph places it at time t."""
    station = MakeStation(scenario.station)
    context = station.CreateDefaultContext()
    context.SetTime(t)
    query = station.GetOutputPort("query_object").Eval(context)
    return query.GetPoseInWorld(ObjectGeometryIds(station, 0)[0])


@pytest.mark.parametrize("twist", [
    ConstantTwist([2.0, -1.0, 0.5], [0.0, 0.0, 0.0]),
    ConstantTwist([0.0, 0.0, 0.0], [0.0, 0.0, 3.0]),
    ConstantTwist([1.0, 2.0, 0.0], [1.0, -2.0, 4.0]),
])
def test_a_constant_twist_moves_the_origin_and_turns_about_it(twist):
    scenario = disk()
    scenario.station.objects[0].motion = twist
    scenario.validate()
    t = 5.0
    X_BO0 = to_transform(scenario.station.objects[0].pose)
    X_OG = X_BO0.InvertAndCompose(_geometry_pose_at(scenario, 0.0))
    w = np.radians(twist.angular_deg_s)
    turn = RotationMatrix(AngleAxis(np.linalg.norm(w) * t, w / np.linalg.norm(w))) if np.any(w) else RotationMatrix()
    X_BO = RigidTransform(turn @ X_BO0.rotation(), X_BO0.translation() + np.array(twist.linear_mm_s) * 1e-3 * t)
    assert (X_BO @ X_OG).IsNearlyEqualTo(_geometry_pose_at(scenario, t), 1e-9)


def test_the_servo_tracks_the_rim_of_a_sliding_disk(tmp_path, resting):
    """The disk slides along B's x at 1 mm/s under the oracle loop: the sensor holds its moving
    rim, and its path is not the one round the disk at rest."""
    scenario = disk()
    scenario.station.objects[0].motion = ConstantTwist([1.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    moving, settled = _run_moving(scenario.validate(), tmp_path)
    assert np.abs(moving["true_x_mm"][settled]).max() < 0.2
    centre_x = 350.0 + 1.0 * moving["t_s"]  # the disk's centre, moving at 1 mm/s
    radius = np.hypot(moving["bs_x_mm"] - centre_x, moving["bs_y_mm"])
    assert np.abs(radius[settled] - 55.0).max() < 0.2
    assert abs(moving["bs_x_mm"][-1] - resting["bs_x_mm"][-1]) > 2.0


def test_a_twist_is_read_from_yaml_by_its_tag():
    text = YAML.replace("motion: {speed_deg_s: 2.0, axis_mm: [370, 0]}",
                        "motion: !ConstantTwist {linear_mm_s: [0, 1, 0], angular_deg_s: [0, 0, 1]}")
    assert LoadScenario(data=text, scenario_name="turning_disk").station.objects[0].motion == ConstantTwist(
        [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="linear_mm_s"):
        LoadScenario(data=text.replace("[0, 1, 0]", "[0, 1]"), scenario_name="turning_disk")
