"""Velocity-based PBTS control: the PI law as a twist, joint rates by differential IK (issue 22)."""

import json
from pathlib import Path

import numpy as np
import pytest

from pbts_drake.apps.cli import main
from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.features import resolve_feature
from pbts_drake.core.kinematics import UnreachablePoseError
from pbts_drake.core.paths import scenarios_file
from pbts_drake.core.pose import pose6_to_si, to_transform
from pbts_drake.servo.pbts_velocity_controller import PbtsVelocityController, twist_in_sensor_frame
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import EstimatorNamed, LoadScenario, VelocityPi, WithVelocityControl
from pbts_drake.station.config import Irb120RapidDriver
from pbts_drake.station.make_station import MakeKinematics, SolveStartConfiguration


def velocity_scenario(name, speed=20.0, steps=60, estimator="oracle"):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name=name)
    scenario.experiment.steps = steps
    scenario.experiment.estimator = EstimatorNamed(estimator)
    return WithVelocityControl(scenario, speed_mm_s=speed)


def test_the_twist_makes_the_correction_in_the_time_constant():
    move = pose6_to_si([2, -1, 0.5, 0, 0, 0])
    np.testing.assert_allclose(twist_in_sensor_frame(move, 0.1), [0, 0, 0, 0.02, -0.01, 0.005])
    turn = pose6_to_si([0, 0, 0, 0, 0, 3])
    np.testing.assert_allclose(twist_in_sensor_frame(turn, 0.1), [0, 0, np.radians(30), 0, 0, 0], atol=1e-12)


def test_with_velocity_control_sets_the_rates_and_leaves_the_original():
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    velocity = WithVelocityControl(scenario, speed_mm_s=15, command_rate_hz=250, frame_rate_hz=60)
    assert velocity.experiment.velocity and velocity.experiment.controller.speed_mm_s == 15
    assert velocity.station.driver.interpolation_period_sec == pytest.approx(0.004)
    assert velocity.station.sensor.frame_period_sec == pytest.approx(1 / 60)
    assert not scenario.experiment.velocity  # a copy
    with pytest.raises(ValueError, match="frame rate"):
        WithVelocityControl(scenario, frame_rate_hz=0)


@pytest.mark.parametrize("change, fragment", [
    (lambda s: setattr(s.experiment, "controller", "torque"), "experiment.controller"),
    (lambda s: setattr(s.experiment.controller, "speed_mm_s", -5.0), "controller.speed_mm_s"),
    (lambda s: setattr(s.experiment.controller, "joint_acceleration_limit_deg_s2", 0.0),
     "controller.joint_acceleration_limit_deg_s2"),
    (lambda s: setattr(s.station, "driver", Irb120RapidDriver()), "only the simulated arm"),
    (lambda s: setattr(s.experiment.feature, "vertical", True), "vertical"),
])
def test_bad_velocity_scenarios_are_refused_by_name(change, fragment):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    scenario.experiment.controller = VelocityPi()
    change(scenario)
    with pytest.raises(ValueError, match=fragment):
        scenario.validate()


def test_the_oracle_loop_slides_round_the_disk_at_the_set_speed(tmp_path):
    summary = RunServo(velocity_scenario("disk", speed=20.0, steps=60), tmp_path / "run")
    assert summary["status"] == "completed"
    rows = ReadTrajectory(tmp_path / "run" / "trajectory.csv")
    settled = rows["step"] > 15  # the start's transient: x -0.07 mm at step 11, 0 by step 15
    assert np.abs(rows["true_x_mm"][settled]).max() < 0.05
    assert np.abs(rows["true_z_mm"][settled] + 3).max() < 0.01
    assert np.abs(rows["true_gamma_deg"][settled]).max() < 0.5
    # 5.9 s of sliding at 20 mm/s, less the start's acceleration
    assert 100 < summary["contact_path_length_mm"] < 120


def test_the_oracle_loop_holds_the_depth_over_the_sphere(tmp_path):
    summary = RunServo(velocity_scenario("sphere", speed=20.0, steps=40), tmp_path / "run")
    rows = ReadTrajectory(tmp_path / "run" / "trajectory.csv")
    settled = rows["step"] > 15  # the start's transient: 0.027 mm deep at step 11, 0.001 by step 15
    assert np.abs(rows["true_z_mm"][settled] + 3).max() < 0.01
    assert np.abs(rows["true_alpha_deg"][settled]).max() < 0.5 and np.abs(rows["true_beta_deg"][settled]).max() < 0.5
    assert summary["contact_path_length_mm"] > 60


@pytest.mark.slow
def test_the_learned_loop_goes_round_the_disk_at_20_mm_s(tmp_path):
    summary = RunServo(velocity_scenario("disk", speed=20.0, steps=185, estimator="posenet"), tmp_path / "run")
    assert summary["status"] == "completed"
    assert summary["loop_closed_at_step"] is not None
    rows = ReadTrajectory(tmp_path / "run" / "trajectory.csv")
    settled = rows["step"] > 10
    # within the discrete learned loop's bounds on the disk (docs/results.md)
    assert np.abs(rows["true_x_mm"][settled]).max() < 0.33
    assert np.abs(rows["true_z_mm"][settled] + 3).max() < 0.35
    assert np.abs(rows["true_gamma_deg"][settled]).max() < 2.4


def test_a_twist_that_no_joint_rate_makes_stops_the_run_naming_the_joint():
    """Joint 6 at its limit and a twist turning it further: the arm holds still for the time
    constant, then the controller gives up, naming the joint."""
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    kinematics = MakeKinematics(scenario.station)
    q = SolveStartConfiguration(kinematics, scenario.station)
    q[5] = kinematics.position_upper_limits[5] - 1e-6
    feature = resolve_feature("edge")
    controller = PbtsVelocityController(feature, 0.004, kinematics, q, time_constant_sec=0.1)
    context = controller.CreateDefaultContext()
    # The estimate yawed -10 deg: the law turns the sensor +yaw about its axis, joint 6 upwards.
    estimate = to_transform([0, 0, -3, 0, 0, -10])
    controller.GetInputPort("X_FS_estimated").FixValue(context, estimate)
    sign = np.sign(kinematics.CalcJacobian(q)[:3, 5] @ kinematics.CalcSensorPose(q).rotation().matrix()[:, 2])
    if sign < 0:
        controller.GetInputPort("X_FS_estimated").FixValue(context, to_transform([0, 0, -3, 0, 0, 10]))
    with pytest.raises(UnreachablePoseError, match="joint_6"):
        for _ in range(40):
            state = controller.EvalUniquePeriodicDiscreteUpdate(context)
            context.SetDiscreteState(state)
            assert np.all(state.get_vector(1).get_value()[:6] <= kinematics.position_upper_limits + 1e-9)


def test_the_command_line_runs_velocity_control_and_refuses_a_speed_without_it(tmp_path, capsys):
    rc = main(["servo", "--feature", "edge", "--control", "velocity", "--speed", "15", "--steps", "20",
               "--out", str(tmp_path / "run")])
    assert rc == 0
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["status"] == "completed"
    assert main(["servo", "--speed", "15", "--steps", "3", "--out", str(tmp_path / "other")]) == 2
    assert "--control velocity" in capsys.readouterr().err


def test_the_fastest_speed_within_the_discrete_loop_is_judged_on_depth_and_edge_position():
    from pbts_drake.apps.paper import FastestWithinDiscrete

    def run(name, speed, x, z, gamma, traced=True):
        return {"name": name, "traced": traced, "swept": None if speed is None else {"component": "speed", "value": speed},
                "max_abs_deviation_after_settling": {"x_mm": x, "z_mm": z, "gamma_deg": gamma}}

    runs = [run("discrete", None, 0.3, 0.3, 2.0), run("speed_10", 10, 0.2, 0.25, 3.0), run("speed_20", 20, 0.29, 0.3, 1.0),
            run("speed_40", 40, 0.35, 0.2, 1.0), run("speed_80", 80, 0.1, 0.1, 1.0, traced=False)]
    assert FastestWithinDiscrete(runs) == 20  # 40 is off the edge by more; 80 did not finish
    assert FastestWithinDiscrete(runs[1:]) is None  # no discrete run to judge by


def test_the_velocity_disk_experiment_compares_with_the_discrete_loop(tmp_path):
    from pbts_drake.apps.paper import EXPERIMENTS, ExperimentSettings, RunExperiments

    assert EXPERIMENTS["velocity-disk"].beyond_paper and not EXPERIMENTS["disk"].beyond_paper
    results = RunExperiments(["velocity-disk"], ExperimentSettings(tmp_path, quick=True, estimator="oracle"))["velocity-disk"]
    names = [r["name"] for r in results["runs"]]
    assert names == ["discrete", "speed_20"] and results["traced"] == "2/2"
    assert results["fastest_speed_within_discrete_mm_s"] in (None, 20.0)
    assert all(Path(f).is_file() for f in results["figures"])


@pytest.mark.slow
def test_the_dynamic_arm_follows_velocity_control(tmp_path):
    """The commanded joints are integrated, not reset to the lagging measured ones, so the PD-servoed
    arm of the dynamic mode slides at the set speed too."""
    summary = RunServo(velocity_scenario("sphere_dynamic", speed=20.0, steps=30), tmp_path / "run")
    rows = ReadTrajectory(tmp_path / "run" / "trajectory.csv")
    settled = rows["step"] > 15
    assert np.abs(rows["true_z_mm"][settled] + 3).max() < 0.05
    assert 50 < summary["contact_path_length_mm"] < 62  # 2.9 s at 20 mm/s
