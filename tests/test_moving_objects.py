"""Moving objects: a disk on a turntable, its geometry and ground truth turning with it (issue 22)."""

import numpy as np
import pytest

from pbts_drake.experiments.plots import ReadTrajectory
from pbts_drake.experiments.servo import RunServo
from pbts_drake.paths import scenarios_file
from pbts_drake.scenario import LoadScenario, Turntable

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
    scenario.experiment.estimator = estimator
    if speed is not None:
        pose = scenario.station.objects[0].pose
        scenario.station.objects[0].motion = Turntable(speed, [pose[0] + 20.0, pose[1]])
    return scenario.validate()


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


def test_the_servo_follows_the_rim_of_a_turning_disk(tmp_path):
    """The oracle loop holds the edge while the disk turns 12 deg about an axis 20 mm off its
    centre, and its path differs from the one round the disk at rest by the disk's motion."""
    turning = RunServo(disk(2.0), tmp_path / "turning")
    still = RunServo(disk(None), tmp_path / "still")
    assert turning["status"] == still["status"] == "completed"
    moving, resting = ReadTrajectory(tmp_path / "turning/trajectory.csv"), ReadTrajectory(tmp_path / "still/trajectory.csv")
    settled = moving["step"] > 10
    assert np.abs(moving["true_x_mm"][settled]).max() < 0.05
    assert np.abs(moving["true_z_mm"][settled] + 3).max() < 0.01
    end = np.array([moving["bs_x_mm"][-1] - resting["bs_x_mm"][-1], moving["bs_y_mm"][-1] - resting["bs_y_mm"][-1]])
    assert np.linalg.norm(end) > 2.0  # 5.9 s at 2 deg/s about an axis 20-60 mm away


def test_the_moving_disk_experiment_runs_a_static_and_a_turning_disk(tmp_path):
    from pbts_drake.experiments.paper import EXPERIMENTS, Context, RunExperiments

    assert EXPERIMENTS["moving-disk"].beyond_paper
    results = RunExperiments(["moving-disk"], Context(tmp_path, quick=True, estimator="oracle"))["moving-disk"]
    assert [r["name"] for r in results["runs"]] == ["static", "turntable_2_deg_s"] and results["traced"] == "2/2"
