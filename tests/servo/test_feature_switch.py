"""Feature switching: the edge detector, the switch, the controller's two laws, the whole explore-then-trace run."""

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch
from pydrake.math import RigidTransform

from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.features import FeatureConfig, resolve_feature
from pbts_drake.core.paths import models_dir, scenarios_file
from pbts_drake.core.pose import to_transform
from pbts_drake.posenet.edge_detector import load_edge_detector, train_edge_detector
from pbts_drake.servo.feature_switch import FeatureSwitch
from pbts_drake.servo.pbts_controller import PbtsController
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import EXPLORE_REFERENCE, FeatureSwitchConfig, LoadScenario, VelocityPi

SURFACE, EDGE = resolve_feature("surface"), resolve_feature("edge")


def _switch_context(probabilities):
    switch = FeatureSwitch([SURFACE, EDGE], 0.1, confidence=0.5, frames=2)
    context = switch.CreateDefaultContext()
    switch.GetInputPort("X_FS_estimated_surface").FixValue(context, RigidTransform([0.0, 0.0, -0.003]))
    switch.GetInputPort("X_FS_estimated_edge").FixValue(context, RigidTransform([-0.004, 0.0, -0.003]))
    states = []
    for p in probabilities:
        switch.GetInputPort("edge_probability").FixValue(context, [p])
        update = switch.EvalUniquePeriodicDiscreteUpdate(context)
        context.SetDiscreteState(update)
        context.SetTime(context.get_time() + 0.1)
        states.append(switch.active_index(context))
    return switch, context, states


def test_switch_needs_the_detections_in_a_row_and_is_one_way():
    switch, context, states = _switch_context([0.9, 0.2, 0.9, 0.6, 0.1, 0.0])
    assert states == [0, 0, 0, 1, 1, 1]  # two in a row at >= 0.5: the 3rd and 4th
    assert switch.switch_time(context) == pytest.approx(0.3)
    X = switch.GetOutputPort("X_FS_estimated").Eval(context)
    assert X.translation()[0] == pytest.approx(-0.004)  # the edge estimate now
    assert switch.GetOutputPort("feature_index").Eval(context)[0] == 1


def test_switch_reads_only_the_active_feature():
    switch = FeatureSwitch([SURFACE, EDGE], 0.1)
    context = switch.CreateDefaultContext()
    switch.GetInputPort("X_FS_estimated_surface").FixValue(context, RigidTransform())
    # The edge estimate is unconnected: exploring must not need it (its estimator does not run).
    assert switch.GetOutputPort("X_FS_estimated").Eval(context).IsExactlyIdentity()


@pytest.mark.parametrize("kwargs, message", [
    (dict(confidence=1.0), "confidence"), (dict(frames=0), "frames")])
def test_switch_refuses_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        FeatureSwitch([SURFACE, EDGE], 0.1, **kwargs)


def test_controller_applies_the_active_feature_and_restarts_the_integral():
    controller = PbtsController([SURFACE, EDGE], 0.1, RigidTransform([0.4, 0.0, 0.2]))
    context = controller.CreateDefaultContext()
    controller.GetInputPort("X_BS_measured").FixValue(context, RigidTransform([0.4, 0.0, 0.2]))
    # 2 mm outward of the edge and 1 mm shallow: the surface law ignores x, the edge law corrects it.
    controller.GetInputPort("X_FS_estimated").FixValue(context, to_transform([2.0, 0.0, -2.0, 0, 0, 0]))
    index = controller.GetInputPort("feature_index")
    index.FixValue(context, [0])
    context.SetDiscreteState(controller.EvalUniquePeriodicDiscreteUpdate(context))
    surface_integral = controller.GetOutputPort("integrated_error").Eval(context).copy()
    assert surface_integral[2] == pytest.approx(-0.001)  # z: the error 1 mm
    assert controller.GetOutputPort("control_correction").Eval(context)[0] == 0.0  # x is the surface's invariant
    index.FixValue(context, [1])
    correction = controller.GetOutputPort("control_correction").Eval(context)
    # The edge law: K_P E + K_I E (a fresh integral), x's error -2 mm.
    assert correction[0] == pytest.approx(-0.002 * (EDGE.kp[0] + EDGE.ki[0]))
    assert correction[2] == pytest.approx(-0.001 * (EDGE.kp[2] + EDGE.ki[2]))


def _disk_explore(steps, **switch):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk_explore")
    scenario.experiment.steps = steps
    for key, value in switch.items():
        setattr(scenario.experiment.switch, key, value)
    return scenario.validate()


def test_explore_the_disk_top_then_trace_its_rim(tmp_path):
    """From the top face's centre the surface servo slides out along x; the shipped detector sees
    the rim and the edge servo takes over, on the rim."""
    summary = RunServo(_disk_explore(110), tmp_path)
    assert summary["completed"], summary["error"]
    switch = summary["switch"]
    assert switch["from"] == "surface" and switch["to"] == "edge"
    assert 45 <= switch["step"] <= 60  # the rim is 55 mm out, seen from a few mm inside it
    assert -8.0 < switch["edge_x_at_switch_mm"] < 0.0
    assert switch["explore_max_abs_depth_error_mm"] < 0.05
    assert summary["feature"] == "edge"
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert list(data["feature"][:switch["step"]]) == ["surface"] * switch["step"]
    assert set(data["feature"][switch["step"]:]) == {"edge"}
    traced = slice(switch["step"] + 15, None)  # x converges from a few mm inside the rim
    assert np.max(np.abs(data["true_x_mm"][traced])) < 0.1  # the oracle holds the sensor on the rim
    assert np.max(np.abs(data["true_z_mm"][traced] + 3)) < 0.1
    radius = np.hypot(data["bs_x_mm"][traced] - 350.0, data["bs_y_mm"][traced])
    assert np.all(np.abs(radius - 55.0) < 0.5)


def test_a_detector_that_never_fires_keeps_exploring(tmp_path):
    summary = RunServo(_disk_explore(30, confidence=0.999999), tmp_path)
    assert summary["switch"]["step"] is None
    assert summary["feature"] == "surface"


@pytest.mark.parametrize("change, message", [
    (lambda e: setattr(e.feature, "reference", [0, 1, -3, 0, 0, 0]), "within 45 deg of the sensor's x-axis"),
    (lambda e: setattr(e, "feature", FeatureConfig(name="edge")), "a feature switch explores a surface first"),
    (lambda e: setattr(e, "controller", VelocityPi()), "!DiscretePi under a feature switch"),
    (lambda e: setattr(e.switch, "to", FeatureConfig(name="surface")), "switch.to.name"),
    (lambda e: setattr(e.switch, "frames", 0), "switch.frames"),
])
def test_scenario_refuses_a_switch_it_cannot_run(change, message):
    scenario = _disk_explore(10)
    change(scenario.experiment)
    with pytest.raises(ValueError, match=message):
        scenario.validate()


@pytest.fixture(scope="module")
def collections(tmp_path_factory):
    """Six fresh surface and six fresh edge samples, collected through the station."""
    from pbts_drake.apps.collect import Collect

    root = tmp_path_factory.mktemp("switch_data")
    for feature in ("surface", "edge"):
        Collect(feature, 6, seed=11, out_dir=root / feature, progress=False)
    return root


def test_the_shipped_detector_tells_surface_from_edge(collections):
    from pbts_drake.posenet.dataset import load_dataset

    detector = load_edge_detector(models_dir() / "edge_detector")
    for feature, edge in (("surface", False), ("edge", True)):
        p = detector.probability(load_dataset(collections / feature).images[:, 0].numpy())
        assert np.sum((p >= detector.threshold) == edge) >= 5, (feature, p)
    assert detector.meta["validation"]["accuracy"] >= 0.9


def test_a_corrupt_or_foreign_detector_is_refused(tmp_path):
    shipped = models_dir() / "edge_detector"
    broken = tmp_path / "broken"
    shutil.copytree(shipped, broken)
    (broken / "model.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match="model.pt"):
        load_edge_detector(broken)
    pose_model = tmp_path / "posenet"
    shutil.copytree(models_dir() / "edge", pose_model)
    with pytest.raises(ValueError, match="is not an edge detector's"):
        load_edge_detector(pose_model)
    pickled = tmp_path / "pickled"
    shutil.copytree(shipped, pickled)
    torch.save(FeatureSwitchConfig(), pickled / "model.pt")  # an arbitrary object: never unpickled
    with pytest.raises(ValueError, match="model.pt"):
        load_edge_detector(pickled)


def test_train_a_detector_on_tiny_collections(collections, tmp_path):
    surface, edge = collections / "surface", collections / "edge"
    meta = train_edge_detector([surface], [edge], [surface], [edge], tmp_path / "detector", epochs=1)
    assert meta["validation"]["samples"] == 12
    detector = load_edge_detector(tmp_path / "detector")
    assert detector.probability(np.zeros((128, 128), np.uint8)) == pytest.approx(
        detector.probability(np.zeros((1, 128, 128), np.uint8))[0])
    with pytest.raises(ValueError, match="is a edge collection, given as a surface one"):
        train_edge_detector([edge], [edge], [surface], [edge], tmp_path / "bad")


def test_cli_switch_to_edge(tmp_path):
    out = tmp_path / "run"
    result = subprocess.run([sys.executable, "-m", "pbts_drake.apps.cli", "servo", "--scenario-name", "disk",
                             "--feature", "surface", "--switch-to", "edge", "--start", "350,0,197,0,0,0",
                             "--steps", "70", "--out", str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["switch"]["step"] is not None
    assert summary["reference"] == [0, 1, -3, 0, 0, 0]  # the edge's, traced after the switch
    bad = subprocess.run([sys.executable, "-m", "pbts_drake.apps.cli", "servo", "--edge-detector", str(tmp_path),
                          "--steps", "2", "--out", str(tmp_path / "bad")], capture_output=True, text=True)
    assert bad.returncode != 0 and "--switch-to" in bad.stderr
    assert EXPLORE_REFERENCE[0] > 0 and FeatureSwitchConfig().to.name == "edge"


def test_explore_then_trace_experiment_quick(tmp_path):
    from pbts_drake.apps.paper import EXPERIMENTS, ExperimentSettings, RunExperiments

    assert EXPERIMENTS["explore-then-trace"].beyond_paper
    results = RunExperiments(["explore-then-trace"], ExperimentSettings(tmp_path, quick=True, estimator="oracle"))
    runs = results["explore-then-trace"]["runs"]
    assert [r["name"] for r in runs] == ["disk_centre_0deg", "disk_offcentre_135deg"]
    for run in runs:
        assert run["traced"] and run["switch"]["step"] is not None, run
        assert run["feature"] == "edge" and run["reference"] == [0, 1, -3, 0, 0, 0]
        assert set(run["max_abs_deviation_after_settling"]) == {"x_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg"}
    # The off-centre start is nearer the rim along its heading: it switches sooner.
    assert runs[1]["switch"]["step"] < runs[0]["switch"]["step"]
    assert (tmp_path / "explore-then-trace" / "trajectories.png").is_file()
