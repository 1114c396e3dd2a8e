"""The learned edge loop round the paper's disk, built by hand from the public blocks.

The station, the ground truth, PoseNet, the discrete PI controller and the recorder are added to
a DiagramBuilder and connected port by port: what ``pbts servo --scenario-name disk --estimator
posenet`` builds, without its builder. The trajectory.csv it writes is that command's, row for row.

    python examples/disk_loop_by_hand.py --steps 40 --out runs/disk_by_hand
"""

import argparse
from pathlib import Path

from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from pbts_drake.core.contact_frame_ground_truth import ContactFrameGroundTruth
from pbts_drake.core.features import resolve_feature
from pbts_drake.core.ground_truth import EdgeGroundTruth
from pbts_drake.core.outputs import LineWriter, OpenNew
from pbts_drake.core.paths import models_dir, scenarios_file
from pbts_drake.core.pose import to_transform
from pbts_drake.servo.pbts_controller import PbtsController
from pbts_drake.servo.pose_estimator import PoseEstimator
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.servo.trajectory_recorder import TrajectoryRecorder
from pbts_drake.station.make_station import EvaluationSensorPose, MakeStation, ObjectGeometryIds


def BuildDiskLoop(steps: int):
    """The disk's learned loop as one diagram; returns (diagram, recorder)."""
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    period = scenario.experiment.period_sec
    edge = resolve_feature(scenario.experiment.feature)
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeStation(scenario.station, control_period_sec=period))

    # The ground truth: the edge of the disk at the sensor's true pose (recorded, not fed back).
    disk_top_normal = to_transform(scenario.station.objects[0].pose).rotation().matrix()[:, 2]
    truth = builder.AddNamedSystem("ground_truth", ContactFrameGroundTruth(
        EdgeGroundTruth(ObjectGeometryIds(station, 0), disk_top_normal)))
    builder.Connect(station.GetOutputPort("query_object"), truth.GetInputPort("query_object"))
    builder.Connect(EvaluationSensorPose(station), truth.GetInputPort("X_BS_true"))

    # PoseNet on the TacTip's processed image.
    estimator = builder.AddNamedSystem("posenet_estimator", PoseEstimator(
        models_dir() / "edge", "edge", scenario.station.sensor))
    builder.Connect(station.GetOutputPort("tactip.tactile_image"), estimator.GetInputPort("tactile_image"))
    builder.Connect(station.GetOutputPort("tactip.in_contact"), estimator.GetInputPort("in_contact"))

    # The paper's discrete PI controller commands the arm.
    controller = builder.AddNamedSystem("pbts_controller", PbtsController(
        (edge,), period, to_transform(scenario.station.start_pose)))
    builder.Connect(station.GetOutputPort("irb120.X_BS_measured"), controller.GetInputPort("X_BS_measured"))
    builder.Connect(estimator.GetOutputPort("X_FS_estimated"), controller.GetInputPort("X_FS_estimated"))
    builder.Connect(controller.GetOutputPort("X_BS_command"), station.GetInputPort("irb120.X_BS_command"))

    # The recorder samples every step.
    recorder = builder.AddNamedSystem("trajectory_recorder", TrajectoryRecorder(period, ["edge"], max_rows=steps))
    builder.Connect(station.GetOutputPort("irb120.X_BS_measured"), recorder.GetInputPort("X_BS_measured"))
    builder.Connect(estimator.GetOutputPort("X_FS_estimated"), recorder.GetInputPort("X_FS_estimated"))
    builder.Connect(truth.GetOutputPort("X_FS_true_vector"), recorder.GetInputPort("X_FS_true_vector"))
    builder.Connect(controller.GetOutputPort("pose_error"), recorder.GetInputPort("pose_error"))
    builder.Connect(controller.GetOutputPort("control_correction"), recorder.GetInputPort("control_correction"))
    builder.Connect(station.GetOutputPort("tactip.contact_force"), recorder.GetInputPort("contact_force"))
    diagram = builder.Build()
    diagram.set_name("disk_loop_by_hand")
    return diagram, recorder


def RunDiskLoop(out: Path, steps: int) -> Path:
    """Simulates ``steps`` control steps, writing each row to ``out``/trajectory.csv as it comes."""
    diagram, recorder = BuildDiskLoop(steps)
    simulator = Simulator(diagram)
    log = recorder.GetLog(simulator.get_context())
    period = LoadScenario(filename=scenarios_file(), scenario_name="disk").experiment.period_sec
    out.mkdir(parents=True, exist_ok=True)
    path = out / "trajectory.csv"
    with OpenNew(path) as file:
        log.WriteTo(LineWriter(file, path))
        simulator.Initialize()  # step 0
        for k in range(1, steps):
            simulator.AdvanceTo(k * period)
    return path


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=360)
    parser.add_argument("--out", type=Path, default=Path("runs/disk_by_hand"))
    arguments = parser.parse_args()
    print(RunDiskLoop(arguments.out, arguments.steps))
