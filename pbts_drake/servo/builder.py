"""The servo loop in front of a station, built one role at a time and dispatched by config type.

``AddServoLoop(builder, station, scenario)`` adds to ``builder`` (which holds the station) the
ground truth, one estimator per feature, the feature switch, the controller, the recorder and
the LCM taps, each by one ``Apply`` function of the role:

- ``ApplyEstimator(config, builder, station, scenario, feature, truth, suffix)`` -> the estimator,
  a system with an ``X_FS_estimated`` output (RigidTransform);
- ``ApplyController(config, builder, station, scenario, features)`` -> the controller, with an
  ``X_FS_estimated`` input, an ``X_BS_command`` output and the ``pose_error`` and
  ``control_correction`` outputs the recorder reads;
- ``ApplyRecorder(config, builder, station, scenario, loop)`` and
  ``ApplyLcmTaps(bus, builder, station, scenario, loop)``.

A new estimator (or controller) type is a config dataclass and one builder function:
``@RegisterEstimator(MyConfig)`` on the function makes ``!MyConfig`` a YAML tag of
``experiment.estimator`` and sends such configs to it. Every block is also a public system that
can be added and connected by hand (notebooks, examples/disk_loop_by_hand.py).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Callable, Optional

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.framework import Diagram, DiagramBuilder, OutputPort, System

from pbts_drake.core.contact_frame_ground_truth import ContactFrameGroundTruth
from pbts_drake.core.features import Feature, resolve_feature
from pbts_drake.core.ground_truth import EdgeGroundTruth, SurfaceGroundTruth
from pbts_drake.core.paths import ResolveNetworkFolder, models_dir
from pbts_drake.core.pose import to_transform
from pbts_drake.servo.edge_detector import EdgeDetector
from pbts_drake.servo.feature_switch import FeatureSwitch
from pbts_drake.servo.oracle_estimator import OracleEstimator
from pbts_drake.servo.pbts_controller import PbtsController
from pbts_drake.servo.pbts_velocity_controller import PbtsVelocityController
from pbts_drake.servo.pose_estimator import PoseEstimator
from pbts_drake.servo.scenario import (
    DiscretePi,
    Oracle,
    PoseNet,
    Recording,
    RegisterControllerType,
    RegisterEstimatorType,
    Scenario,
    VelocityPi,
)
from pbts_drake.servo.servo_visualizer import ServoVisualizer
from pbts_drake.servo.trajectory_recorder import TrajectoryLog, TrajectoryRecorder
from pbts_drake.station.config import CommandPeriod
from pbts_drake.station.make_station import (
    EvaluationSensorPose,
    MakeKinematics,
    MakeStation,
    ObjectGeometryIds,
    SolveStartConfiguration,
)


@dataclasses.dataclass
class ServoLoop:
    """What :func:`AddServoLoop` added: the systems and the ports that later blocks read."""

    features: tuple[Feature, ...]  # every feature servoed on: (feature,) or (explore, trace)
    estimate: OutputPort  # the X_FS_estimated the controller reads
    truth_vector: Optional[OutputPort]  # the ground truth's SI 6-vector (None: not recorded)
    controller: System
    feature_switch: Optional[FeatureSwitch] = None
    recorder: Optional[TrajectoryRecorder] = None
    lcm: Optional[object] = None  # the DrakeLcm of the taps, if any

    @property
    def feature(self) -> Feature:
        return self.features[0]


@dataclasses.dataclass
class ServoDiagram:
    """A built servo diagram and the handles a run needs."""

    diagram: Diagram
    station: Diagram
    loop: ServoLoop
    visualizer: Optional[ServoVisualizer] = None

    @property
    def controller(self) -> System:
        return self.loop.controller

    @property
    def feature(self) -> Feature:
        return self.loop.feature

    @property
    def features(self) -> tuple[Feature, ...]:
        return self.loop.features

    @property
    def feature_switch(self) -> Optional[FeatureSwitch]:
        return self.loop.feature_switch

    @property
    def lcm(self):
        return self.loop.lcm

    def GetLog(self, context) -> Optional[TrajectoryLog]:
        """The rows recorded in ``context`` (the diagram's root context); None for the loop alone."""
        return None if self.loop.recorder is None else self.loop.recorder.GetLog(context)


# --- the estimators -----------------------------------------------------------------------------


def ModelDir(scenario: Scenario, feature: Feature) -> Path:
    """The PoseNet folder of a scenario's feature: the estimator's ``model`` (the switch's
    ``model`` for the feature switched to), else the shipped one for the feature."""
    switch = scenario.experiment.switch
    estimator = scenario.experiment.estimator
    if switch is not None and feature.name == switch.to.name:
        model = switch.model
    else:
        model = estimator.model if isinstance(estimator, PoseNet) else None
    if model:
        return ResolveNetworkFolder(model)
    shipped = models_dir() / feature.name
    if not (shipped / "model.pt").is_file():
        raise ValueError(f"no shipped PoseNet for the {feature.name} feature in {shipped}; give --model DIR")
    return shipped


def DetectorDir(scenario: Scenario) -> Path:
    """The edge detector folder of a feature switch: its ``detector``, else the shipped one."""
    switch = scenario.experiment.switch
    return ResolveNetworkFolder(switch.detector) if switch.detector else models_dir() / "edge_detector"


@functools.singledispatch
def ApplyEstimator(config, builder: DiagramBuilder, station: Diagram, scenario: Scenario, feature: Feature,
                   truth: Optional[ContactFrameGroundTruth], suffix: str) -> System:
    """Adds the estimator of ``feature`` that ``config`` describes, its name ending in ``suffix`` ("" for
    the first feature, "_edge" for the one a switch goes to; module docstring)."""
    raise TypeError(f"no builder for the estimator {type(config).__name__}: register one with RegisterEstimator")


@ApplyEstimator.register
def _ApplyPoseNet(config: PoseNet, builder: DiagramBuilder, station: Diagram, scenario: Scenario, feature: Feature,
                  truth: Optional[ContactFrameGroundTruth], suffix: str) -> System:
    sensor = scenario.station.sensor
    estimator = builder.AddNamedSystem(f"posenet_estimator{suffix}", PoseEstimator(
        ModelDir(scenario, feature), feature.name, sensor if scenario.station.simulated_sensor else None,
        mirror_average=config.mirror_average))
    builder.Connect(station.GetOutputPort("tactip.tactile_image"), estimator.GetInputPort("tactile_image"))
    builder.Connect(station.GetOutputPort("tactip.in_contact"), estimator.GetInputPort("in_contact"))
    return estimator


@ApplyEstimator.register
def _ApplyOracle(config: Oracle, builder: DiagramBuilder, station: Diagram, scenario: Scenario, feature: Feature,
                 truth: Optional[ContactFrameGroundTruth], suffix: str) -> System:
    if truth is None:
        raise ValueError("the oracle estimator reads the ground truth: the loop must be recorded (record=True) "
                         "and the station must hold an object")
    # The ground truth sampled as the estimate would be: each step, or each camera frame under
    # velocity control.
    period = scenario.experiment.period_sec
    if scenario.experiment.velocity:
        period = scenario.station.sensor.frame_period_sec
    estimator = builder.AddNamedSystem(f"oracle_estimator{suffix}", OracleEstimator(feature, period))
    builder.Connect(truth.GetOutputPort("X_FS_true"), estimator.GetInputPort("X_FS_true"))
    return estimator


def RegisterEstimator(config_type: type) -> Callable:
    """Decorates the builder of a new estimator type: ``config_type`` becomes a YAML tag of
    ``experiment.estimator`` and its configs are built by the decorated function (which takes
    :func:`ApplyEstimator`'s arguments)."""
    def register(apply: Callable) -> Callable:
        RegisterEstimatorType(config_type)
        ApplyEstimator.register(config_type, apply)
        return apply
    return register


# --- the controllers ----------------------------------------------------------------------------


@functools.singledispatch
def ApplyController(config, builder: DiagramBuilder, station: Diagram, scenario: Scenario,
                    features: tuple[Feature, ...]) -> System:
    """Adds the controller that ``config`` describes, commanding the station (module docstring)."""
    raise TypeError(f"no builder for the controller {type(config).__name__}: register one with RegisterController")


@ApplyController.register
def _ApplyDiscretePi(config: DiscretePi, builder: DiagramBuilder, station: Diagram, scenario: Scenario,
                     features: tuple[Feature, ...]) -> System:
    controller = builder.AddNamedSystem("pbts_controller", PbtsController(
        features, config.period_sec, to_transform(scenario.station.start_pose)))
    builder.Connect(station.GetOutputPort("irb120.X_BS_measured"), controller.GetInputPort("X_BS_measured"))
    return controller


@ApplyController.register
def _ApplyVelocityPi(config: VelocityPi, builder: DiagramBuilder, station: Diagram, scenario: Scenario,
                     features: tuple[Feature, ...]) -> System:
    kinematics = MakeKinematics(scenario.station)
    return builder.AddNamedSystem("pbts_controller", PbtsVelocityController(
        features[0], CommandPeriod(scenario.station), kinematics,
        SolveStartConfiguration(kinematics, scenario.station), time_constant_sec=config.period_sec,
        speed_mm_s=config.speed_mm_s, joint_acceleration_limit_rad_s2=np.radians(config.joint_acceleration_limit_deg_s2)))


def RegisterController(config_type: type) -> Callable:
    """As :func:`RegisterEstimator`, for ``experiment.controller`` and :func:`ApplyController`."""
    def register(apply: Callable) -> Callable:
        RegisterControllerType(config_type)
        ApplyController.register(config_type, apply)
        return apply
    return register


# --- the recorder and the LCM taps --------------------------------------------------------------


def ApplyRecorder(config: Recording, builder: DiagramBuilder, station: Diagram, scenario: Scenario,
                  loop: ServoLoop) -> TrajectoryRecorder:
    """Adds the recorder of a step's poses, error, correction, force and feature (trajectory.csv)."""
    recorder = builder.AddNamedSystem("trajectory_recorder", TrajectoryRecorder(
        scenario.experiment.period_sec, [f.name for f in loop.features], max_rows=scenario.experiment.steps))
    builder.Connect(station.GetOutputPort("irb120.X_BS_measured"), recorder.GetInputPort("X_BS_measured"))
    builder.Connect(loop.estimate, recorder.GetInputPort("X_FS_estimated"))
    if loop.truth_vector is not None:
        builder.Connect(loop.truth_vector, recorder.GetInputPort("X_FS_true_vector"))
    if loop.feature_switch is not None:
        builder.Connect(loop.feature_switch.GetOutputPort("feature_index"), recorder.GetInputPort("feature_index"))
    for name in ("pose_error", "control_correction"):
        builder.Connect(loop.controller.GetOutputPort(name), recorder.GetInputPort(name))
    if config.contact_force and scenario.station.simulated_sensor:
        builder.Connect(station.GetOutputPort("tactip.contact_force"), recorder.GetInputPort("contact_force"))
    return recorder


def ApplyLcmTaps(bus: str, builder: DiagramBuilder, station: Diagram, scenario: Scenario, loop: ServoLoop):
    """Publishes each step's image, estimate, command and measured pose on the station's LCM bus
    ``bus`` (lcm-logger records them, lcm-spy shows them); returns its DrakeLcm."""
    from pydrake.lcm import DrakeLcm

    from pbts_drake.station.lcm_driver import X_BS_MEASURED_CHANNEL, AddTactipLcmPublishers, PoseLcmPublisher

    lcm = DrakeLcm(scenario.station.lcm_buses[bus])
    period = scenario.experiment.period_sec
    AddTactipLcmPublishers(
        builder, lcm, publish_period_sec=period, tactile_image=station.GetOutputPort("tactip.tactile_image"),
        X_FS_estimated=loop.estimate, X_BS_command=loop.controller.GetOutputPort("X_BS_command"))
    publisher = builder.AddNamedSystem("X_BS_measured_lcm", PoseLcmPublisher(
        lcm, X_BS_MEASURED_CHANNEL, "X_BS_measured", publish_period_sec=period))
    builder.Connect(station.GetOutputPort("irb120.X_BS_measured"), publisher.get_input_port())
    return lcm


# --- the loop -----------------------------------------------------------------------------------


def MakeGroundTruth(scenario: Scenario, station: Diagram, feature: Feature):
    """The surface or edge ground truth of the scenario's first object."""
    ids = ObjectGeometryIds(station, 0)
    if feature.name == "surface":
        return SurfaceGroundTruth(ids)
    top_normal = to_transform(scenario.station.objects[0].pose).rotation().col(2)
    probe_mm = scenario.experiment.edge_probe_depth_mm
    return EdgeGroundTruth(ids, top_normal, None if probe_mm is None else probe_mm * 1e-3)


def AddGroundTruth(builder: DiagramBuilder, station: Diagram, scenario: Scenario, feature: Feature,
                   name: str = "ground_truth") -> ContactFrameGroundTruth:
    """Adds the ground truth of ``feature`` on the station's first object, at the true sensor pose."""
    truth = builder.AddNamedSystem(name, ContactFrameGroundTruth(MakeGroundTruth(scenario, station, feature)))
    builder.Connect(station.GetOutputPort("query_object"), truth.GetInputPort("query_object"))
    # Where the sensor really is (a simulated arm or sensor), not where the arm believes it is.
    builder.Connect(EvaluationSensorPose(station), truth.GetInputPort("X_BS_true"))
    return truth


def _AddFeatureSwitch(builder: DiagramBuilder, station: Diagram, scenario: Scenario, features, estimates,
                      truths) -> FeatureSwitch:
    switch, sensor = scenario.experiment.switch, scenario.station.sensor
    detector = builder.AddNamedSystem("edge_detector", EdgeDetector(
        DetectorDir(scenario), sensor if scenario.station.simulated_sensor else None))
    builder.Connect(station.GetOutputPort("tactip.tactile_image"), detector.GetInputPort("tactile_image"))
    feature_switch = builder.AddNamedSystem("feature_switch", FeatureSwitch(
        features, scenario.experiment.period_sec, confidence=switch.confidence, frames=switch.frames))
    builder.Connect(detector.GetOutputPort("edge_probability"), feature_switch.GetInputPort("edge_probability"))
    for f, estimate in zip(features, estimates):
        builder.Connect(estimate, feature_switch.GetInputPort(f"X_FS_estimated_{f.name}"))
    for f, truth in zip(features, truths):
        builder.Connect(truth, feature_switch.GetInputPort(f"X_FS_true_vector_{f.name}"))
    return feature_switch


def AddServoLoop(builder: DiagramBuilder, station: Diagram, scenario: Scenario, record: bool = True) -> ServoLoop:
    """Adds the servo loop of ``scenario.experiment`` in front of ``station`` (already in ``builder``).

    ``record=False`` adds the loop alone, as it runs on a robot: no ground truth, no recorder, no
    taps. The ground truth is added where the station has an object."""
    experiment = scenario.experiment
    features = (resolve_feature(experiment.feature),)
    if experiment.switch is not None:
        features += (resolve_feature(experiment.switch.to),)
    estimates, truths = [], []
    for i, f in enumerate(features):  # one ground truth and estimator per feature; the first's keep plain names
        suffix = "" if i == 0 else f"_{f.name}"
        truth = None
        if record and scenario.station.objects:
            truth = AddGroundTruth(builder, station, scenario, f, f"ground_truth{suffix}")
            truths.append(truth.GetOutputPort("X_FS_true_vector"))
        estimator = ApplyEstimator(experiment.estimator, builder, station, scenario, f, truth, suffix)
        estimates.append(estimator.GetOutputPort("X_FS_estimated"))
    feature_switch = None
    estimate, truth_vector = estimates[0], (truths[0] if truths else None)
    if experiment.switch is not None:
        feature_switch = _AddFeatureSwitch(builder, station, scenario, features, estimates, truths)
        estimate = feature_switch.GetOutputPort("X_FS_estimated")
        truth_vector = feature_switch.GetOutputPort("X_FS_true_vector") if truths else None

    controller = ApplyController(experiment.controller, builder, station, scenario, features)
    builder.Connect(estimate, controller.GetInputPort("X_FS_estimated"))
    if feature_switch is not None:
        builder.Connect(feature_switch.GetOutputPort("feature_index"), controller.GetInputPort("feature_index"))
    builder.Connect(controller.GetOutputPort("X_BS_command"), station.GetInputPort("irb120.X_BS_command"))
    loop = ServoLoop(features, estimate, truth_vector, controller, feature_switch)
    if record:
        loop.recorder = ApplyRecorder(experiment.recording, builder, station, scenario, loop)
        if experiment.lcm_bus is not None:
            loop.lcm = ApplyLcmTaps(experiment.lcm_bus, builder, station, scenario, loop)
    return loop


def BuildServoDiagram(scenario: Scenario, meshcat: Optional[Meshcat] = None, record: bool = True) -> ServoDiagram:
    """The station of ``scenario`` and its servo loop (:func:`AddServoLoop`) in one diagram, drawn
    in ``meshcat`` if given. Nothing moves until the diagram is simulated."""
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeStation(
        scenario.station, meshcat, control_period_sec=scenario.experiment.period_sec,
        visualization=scenario.visualization))
    loop = AddServoLoop(builder, station, scenario, record)
    visualizer = None
    if meshcat is not None:
        visualizer = builder.AddNamedSystem("servo_visualizer", ServoVisualizer(
            meshcat, scenario.experiment.period_sec, draw_edge_normal=loop.feature.name == "edge"))
        builder.Connect(station.GetOutputPort("irb120.X_BS_measured"), visualizer.GetInputPort("X_BS_measured"))
        builder.Connect(loop.estimate, visualizer.GetInputPort("X_FS_estimated"))
    diagram = builder.Build()
    diagram.set_name("pbts_servo")
    return ServoDiagram(diagram, station, loop, visualizer)
