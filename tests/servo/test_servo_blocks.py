"""The servo loop as building blocks: built by hand, built twice, extended from outside."""

import csv
import runpy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import LeafSystem

from pbts_drake.apps.cli import main
from pbts_drake.core.paths import scenarios_file
from pbts_drake.core.pose import to_transform
from pbts_drake.servo.builder import BuildServoDiagram, RegisterEstimator
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario, PoseNet

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "disk_loop_by_hand.py"


@pytest.mark.slow
def test_the_disk_loop_built_by_hand_writes_the_commands_trajectory(tmp_path):
    by_hand = runpy.run_path(str(EXAMPLE))["RunDiskLoop"](tmp_path / "by_hand", 25)
    assert main(["servo", "--scenario-name", "disk", "--estimator", "posenet", "--steps", "25",
                 "--out", str(tmp_path / "command")]) == 0
    command = tmp_path / "command" / "trajectory.csv"
    rows, hand_rows = list(csv.DictReader(command.open())), list(csv.DictReader(by_hand.open()))
    assert len(rows) == len(hand_rows) == 25 and all(row["est_x_mm"] and row["true_x_mm"] for row in rows)
    assert rows[0].keys() == hand_rows[0].keys()
    # To float rounding: each PoseNet picks its faster first layer by timing, and the two layers'
    # sums round differently in the last bits (the CSV's sixth decimal, at most).
    for row, hand_row in zip(rows, hand_rows):
        assert row["feature"] == hand_row["feature"]
        numbers = [key for key in row if key != "feature" and row[key]]
        assert [key for key in row if not row[key]] == [key for key in hand_row if not hand_row[key]]
        np.testing.assert_allclose([float(hand_row[k]) for k in numbers], [float(row[k]) for k in numbers],
                                   rtol=0, atol=1e-4)


def _recorded_twice(scenario):
    servo = BuildServoDiagram(scenario)
    runs = []
    for _ in range(2):
        simulator = Simulator(servo.diagram)  # a fresh context each time
        simulator.Initialize()
        for k in range(1, scenario.experiment.steps):
            simulator.AdvanceTo(k * scenario.experiment.period_sec)
        runs.append(servo.GetLog(simulator.get_context()).Recorded())
    return runs


@pytest.mark.parametrize("name, learned", [("sphere", False), ("disk", True)], ids=["oracle-sphere", "posenet-disk"])
def test_one_diagram_simulated_twice_from_fresh_contexts_records_the_same_run(name, learned):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name=name)
    scenario.experiment.steps = 8
    scenario.station.sensor.noise_std = 5.0  # noisy images: the noise must come again, not go on
    if learned:
        scenario.experiment.estimator = PoseNet()
    first, second = _recorded_twice(scenario)
    assert len(first["t"]) == len(second["t"]) == 8
    for key in ("t", "bs", "est", "true", "err", "u", "force"):
        np.testing.assert_array_equal(first[key], second[key], err_msg=key)
    assert np.linalg.norm(np.ptp(first["bs"][:, :3], axis=0)) > 1.0  # the sensor moved: the run is not trivially the same


# --- an estimator type from outside the package --------------------------------------------------


class _HeldEstimate(LeafSystem):
    """A test-only estimator: the same F_P_S whatever the sensor sees."""

    def __init__(self, X_FS: RigidTransform):
        super().__init__()
        self.DeclareAbstractOutputPort("X_FS_estimated", lambda: AbstractValue.Make(RigidTransform()),
                                       lambda context, output: output.set_value(X_FS))


@dataclass
class HeldEstimate:
    pose: list[float] = field(default_factory=lambda: [0.0, 0.0, -3.0, 0.0, 0.0, 0.0])

    def validate(self):
        if len(self.pose) != 6:
            raise ValueError(f"pose must be 6 values, got {self.pose}")
        return self


def test_an_estimator_type_registered_from_outside_runs_from_yaml(tmp_path):
    text = "experiment: {steps: 6, estimator: !HeldEstimate {pose: [0, 0, -2, 0, 0, 0]}}"
    with pytest.raises(ValueError, match="HeldEstimate"):
        LoadScenario(data=text)  # not an estimator yet

    built = []

    @RegisterEstimator(HeldEstimate)
    def _ApplyHeldEstimate(config, builder, station, scenario, feature, truth, suffix):
        built.append((feature.name, suffix))
        return builder.AddNamedSystem(f"held_estimate{suffix}", _HeldEstimate(to_transform(config.pose)))

    scenario = LoadScenario(data=text)
    assert isinstance(scenario.experiment.estimator, HeldEstimate)
    assert scenario.experiment.estimator.pose == [0, 0, -2, 0, 0, 0]
    summary = RunServo(scenario, tmp_path / "run")
    assert built == [("surface", "")]
    assert summary["completed"] and summary["estimator"] == "heldestimate"
    rows = list(csv.DictReader((tmp_path / "run" / "trajectory.csv").open()))
    assert [float(row["est_z_mm"]) for row in rows] == [-2.0] * 6
    # The estimate says 1 mm too shallow against the -3 mm reference: the controller presses in.
    assert float(rows[-1]["bs_z_mm"]) < float(rows[0]["bs_z_mm"])


def test_a_type_without_validate_is_refused():
    @dataclass
    class NoValidate:
        gain: float = 1.0

    with pytest.raises(TypeError, match="validate"):
        RegisterEstimator(NoValidate)(lambda *args: None)


def test_scenario_text_layers_a_snippet_on_the_scenario(tmp_path):
    assert main(["servo", "--steps", "3", "--out", str(tmp_path / "run"), "--scenario-text",
                 "{experiment: {estimator: !PoseNet {mirror_average: false}, controller: !DiscretePi "
                 "{period_sec: 0.2}}}"]) == 0
    rows = list(csv.DictReader((tmp_path / "run" / "trajectory.csv").open()))
    assert [float(row["t_s"]) for row in rows] == pytest.approx([0.0, 0.2, 0.4])
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk",
                            scenario_text="{experiment: {steps: 7}}")
    assert scenario.experiment.steps == 7 and scenario.experiment.feature.name == "edge"  # the rest kept


def test_a_malformed_scenario_text_is_named(capsys):
    assert main(["servo", "--scenario-text", "{experiment: {estimator: !Magic {}}}"]) == 2
    assert "--scenario-text" in capsys.readouterr().err
