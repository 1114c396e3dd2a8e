"""The loop closed on the shipped PoseNets (the paper's learned servo experiments).

The bounds are the issue's targets, which the shipped models meet (measured values in the
comments; see the README's PoseNet results)."""

import numpy as np
import pytest

from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.paths import models_dir, scenarios_file
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario, Oracle, PoseNet

SETTLE = 10


def _scenario(name, reference=None, steps=None):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name=name)
    scenario.experiment.estimator = PoseNet()
    if reference is not None:
        scenario.experiment.feature.reference = list(reference)
    if steps is not None:
        scenario.experiment.steps = steps
    return scenario.validate()


def test_shipped_models_exist_with_metrics():
    """Each shipped model is tested on 2000 fresh samples, as it is used (its own choice of
    test-time mirroring), and meets the paper's MAE in every component."""
    import json

    from pbts_drake.posenet.predictor import PosePredictor

    for feature in ("surface", "edge"):
        folder = models_dir() / feature
        assert (folder / "model.pt").is_file() and (folder / "meta.json").is_file(), folder
        metrics = json.loads((folder / "meta.json").read_text())["test_metrics"]
        assert metrics["n"] >= 2000 and metrics["feature"] == feature
        assert metrics["mirror_average"] == PosePredictor(folder).mirror_average
        assert all(metrics["meets_paper"].values()) and len(metrics["meets_paper"]) == len(metrics["mae"]), metrics


@pytest.mark.slow
@pytest.mark.parametrize("phi_deg", range(0, 360, 45))
def test_learned_loop_traces_the_sphere(tmp_path, phi_deg):
    phi = np.radians(phi_deg)
    summary = RunServo(_scenario("sphere", [np.cos(phi), np.sin(phi), -3, 0, 0, 0], steps=100), tmp_path)
    assert summary["completed"], summary["error"]
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert summary["contact_path_length_mm"] > 85
    # The target; measured 0.11-0.17 mm (the surface model is trained on flat and curved
    # surfaces: trained on the flat disk alone it reads the sphere 0.1-0.2 mm too shallow).
    assert np.max(np.abs(data["true_z_mm"][SETTLE:] + 3)) < 0.2
    tilt = np.degrees(np.arccos(np.cos(np.radians(data["true_alpha_deg"])) * np.cos(np.radians(data["true_beta_deg"]))))
    assert np.max(tilt[SETTLE:]) < 5


def test_learned_loop_goes_round_the_disk(tmp_path):
    summary = RunServo(_scenario("disk"), tmp_path)
    assert summary["completed"], summary["error"]
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert summary["loop_closed_at_step"] is not None
    assert np.max(np.abs(data["true_x_mm"][SETTLE:])) < 0.5  # the target; measured 0.33
    assert np.max(np.abs(data["true_gamma_deg"][SETTLE:])) < 5  # the target; measured 2.4


def test_the_loop_alone_runs_without_ground_truth_or_recorder():
    from pydrake.systems.analysis import Simulator

    from pbts_drake.core.pose import transform_to_vector
    from pbts_drake.servo.builder import BuildServoDiagram

    scenario = _scenario("sphere", steps=5)
    servo = BuildServoDiagram(scenario, record=False)
    assert servo.GetLog(servo.diagram.CreateDefaultContext()) is None
    assert not servo.diagram.HasSubsystemNamed("ground_truth")
    simulator = Simulator(servo.diagram)
    simulator.Initialize()
    measured = servo.station.GetOutputPort("irb120.X_BS_measured")
    station_context = servo.station.GetMyContextFromRoot(simulator.get_context())
    start = transform_to_vector(measured.Eval(station_context))
    simulator.AdvanceTo(4 * scenario.experiment.period_sec)
    moved = transform_to_vector(measured.Eval(station_context))
    assert np.linalg.norm(moved[:3] - start[:3]) > 1e-3  # the loop slid the sensor (>1 mm)


def test_the_oracle_loop_needs_the_ground_truth():
    from pbts_drake.servo.builder import BuildServoDiagram

    scenario = _scenario("sphere", steps=5)
    scenario.experiment.estimator = Oracle()
    with pytest.raises(ValueError, match="ground truth"):
        BuildServoDiagram(scenario, record=False)
