"""Closed-loop oracle servo runs: the paper's sphere and disk experiments, and unshipped objects."""

import json

import numpy as np
import pytest
from unshipped_objects import write_ellipsoid, write_trefoil

from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.paths import scenarios_file
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.station.config import ObjectSpec

SETTLE = 10


def _sphere(reference, steps=80):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    scenario.experiment.feature.reference = list(reference)
    scenario.experiment.steps = steps
    return scenario


def _check_surface_run(data, summary, depth=-3.0, min_path_mm=75.0):
    assert summary["completed"], summary["error"]
    assert summary["contact_path_length_mm"] >= min_path_mm
    z = data["true_z_mm"][SETTLE:]
    assert np.all(np.isfinite(z))
    assert np.max(np.abs(z - depth)) <= 0.05
    # The sensor stays normal to the surface: true roll and pitch stay small after settling.
    assert np.max(np.abs(data["true_alpha_deg"][SETTLE:])) < 0.5
    assert np.max(np.abs(data["true_beta_deg"][SETTLE:])) < 0.5


@pytest.mark.slow
@pytest.mark.parametrize("phi_deg", range(0, 360, 45))
def test_sphere_from_apex_in_eight_directions(tmp_path, phi_deg):
    phi = np.radians(phi_deg)
    summary = RunServo(_sphere([np.cos(phi), np.sin(phi), -3, 0, 0, 0]), tmp_path)
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert len(data["step"]) == 80
    _check_surface_run(data, summary)
    # It moved in the commanded direction over the sphere: the end point lies along phi.
    start = np.array([data["bs_x_mm"][0], data["bs_y_mm"][0]])
    end = np.array([data["bs_x_mm"][-1], data["bs_y_mm"][-1]])
    heading = np.degrees(np.arctan2(*(end - start)[::-1])) % 360
    assert min(abs(heading - phi_deg), 360 - abs(heading - phi_deg)) < 1.0
    # ... and downwards, following the curvature.
    assert data["bs_z_mm"][-1] < data["bs_z_mm"][0] - 20


def test_sphere_reference_run_of_the_issue(tmp_path):
    """80 steps from the apex, reference (1, 0, -3; 0, 0, 0): >= 75 mm, depth within 0.05 mm."""
    summary = RunServo(_sphere([1, 0, -3, 0, 0, 0]), tmp_path)
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    _check_surface_run(data, summary)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["ground_truth_after_settling"]["z_mm"]["mean"] == pytest.approx(-3.0, abs=0.01)
    assert on_disk["max_abs_depth_error_after_settling_mm"] <= 0.05


def test_sphere_depth_reference_is_tracked(tmp_path):
    """A different depth reference gives a proportionally different true depth."""
    scenario = _sphere([1, 0, -2, 0, 0, 0], steps=40)
    scenario.station.start_pose[2] += 1  # start at the reference depth
    summary = RunServo(scenario, tmp_path)
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    _check_surface_run(data, summary, depth=-2.0, min_path_mm=35.0)


def test_disk_edge_goes_all_the_way_round(tmp_path):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    summary = RunServo(scenario, tmp_path)
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert summary["completed"], summary["error"]
    circumference = 2 * np.pi * 55.0
    assert summary["contact_path_length_mm"] >= circumference
    assert summary["loop_closed_at_step"] is not None
    assert summary["loop_closure_mm"] < 1.0
    # Every true pose after settling is on the edge at the reference.
    assert np.max(np.abs(data["true_x_mm"][SETTLE:])) < 0.05
    assert np.max(np.abs(data["true_z_mm"][SETTLE:] + 3)) < 0.05
    assert np.max(np.abs(data["true_gamma_deg"][SETTLE:])) < 0.5
    # The sensor turned a full circle about its axis.
    gamma = np.unwrap(np.radians(data["bs_gamma_deg"]))
    assert np.degrees(gamma[summary["loop_closed_at_step"]] - gamma[0]) == pytest.approx(360, abs=10)


def test_edge_reference_offset_is_tracked(tmp_path):
    """r_x = -2 mm puts the sensor 2 mm inside the rim (linear in its own component)."""
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    scenario.experiment.feature.reference = [-2, 1, -3, 0, 0, 0]
    scenario.experiment.steps = 60
    summary = RunServo(scenario, tmp_path)
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert summary["completed"], summary["error"]
    assert np.max(np.abs(data["true_x_mm"][30:] + 2)) < 0.05


def test_unshipped_surface_object(tmp_path):
    """An ellipsoid, rotated, that exists nowhere in the repo: same accuracy as the sphere."""
    sdf = write_ellipsoid(tmp_path / "objects")
    scenario = _sphere([0.7, 0.7, -3, 0, 0, 0])
    scenario.station.objects = [ObjectSpec(file=str(sdf), pose=[330, -10, 110, 0, 0, 20])]
    scenario.station.start_pose = [330, -10, 167, 0, 0, 0]  # 3 mm into the top (z radius 60 mm)
    summary = RunServo(scenario.validate(), tmp_path / "run")
    data = ReadTrajectory(tmp_path / "run" / "trajectory.csv")
    _check_surface_run(data, summary)


def test_unshipped_flat_topped_mesh_edge(tmp_path):
    """A non-convex trefoil mesh, yawed and offset: the edge is traced all the way round."""
    sdf = write_trefoil(tmp_path / "objects")
    yaw = 25.0
    centre = np.array([340.0, 10.0])
    start_xy = centre + 58 * np.array([np.cos(np.radians(yaw)), np.sin(np.radians(yaw))])
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    scenario.station.objects = [ObjectSpec(file=str(sdf), pose=[*centre, 180, 0, 0, yaw])]
    scenario.station.start_pose = [*start_xy, 177, 0, 0, yaw]
    scenario.experiment.steps = 360
    summary = RunServo(scenario.validate(), tmp_path / "run")
    data = ReadTrajectory(tmp_path / "run" / "trajectory.csv")
    assert summary["completed"], summary["error"]
    assert summary["loop_closed_at_step"] is not None
    assert np.max(np.abs(data["true_z_mm"][SETTLE:] + 3)) < 0.05
    assert np.max(np.abs(data["true_x_mm"][SETTLE:])) < 0.1


def test_dynamic_mode_traces_the_sphere(tmp_path):
    """The arm simulated with dynamics and contact follows as the kinematic mode does."""
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere_dynamic")
    scenario.experiment.steps = 25
    summary = RunServo(scenario, tmp_path)
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert summary["completed"], summary["error"]
    assert summary["contact_path_length_mm"] >= 23
    assert np.max(np.abs(data["true_z_mm"][SETTLE:] + 3)) <= 0.05
