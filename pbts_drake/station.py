"""The station: the one swap point between simulation and hardware.

``MakeStation(scenario, meshcat=None)`` returns a Diagram with the same exported ports whatever
drives the arm:

- input ``irb120.X_BS_command``: the commanded sensor pose in the base frame B;
- outputs ``irb120.X_BS_measured`` (RigidTransform), ``irb120.q_measured`` (6, rad),
  ``irb120.q_command`` (6, rad), ``irb120.X_BS_goal`` (the pose the arm is moving to),
  ``tactip.camera_image``, ``tactip.tactile_image``, ``tactip.marker_positions``,
  ``tactip.in_contact``, ``tactip.contact_force`` (the TacTip) and ``query_object`` (SceneGraph
  queries on the arm, sensor and objects, for ground truth).

The simulated IRC5 (``Irb120SimDriver``) runs in one of two modes chosen by the scenario:

- ``kinematic``: the joints are exactly the IK solution on the straight-line path; SceneGraph is
  fed by ``MultibodyPositionToGeometryPose`` and no dynamics is integrated (fast);
- ``dynamic``: a discrete MultibodyPlant (SAP) simulates the arm, sensor and contact; each joint
  tracks the driver's commands through an implicit PD controller on its actuator (stiff, like the
  IRC5's joint servos).

With ``driver: !Irb120RapidDriver {host, port}`` the arm is a real (or emulated) IRB 120 behind its
RAPID socket server (``pbts_drake.hardware.rapid_driver``): the plant then only shows the arm at
its measured joints and carries the simulated TacTip and objects (hardware-in-the-loop), and the
exported ports are the same.

Objects are welded to the world at their scenario poses under model instances prefixed
``object_<i>``.
"""

from __future__ import annotations

import logging
from typing import Optional

import numpy as np
from pydrake.geometry import (
    GeometryId, Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Role,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.multibody.tree import PdControllerGains
from pydrake.multibody.tree import ModelInstanceIndex
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import Demultiplexer, Multiplexer
from pydrake.systems.rendering import MultibodyPositionToGeometryPose

from pbts_drake.kinematics import Irb120Kinematics, UnreachablePoseError
from pbts_drake.paths import add_package
from pbts_drake.pose import format_pose6, to_transform
from pbts_drake.hardware.lcm_driver import Irb120LcmDriver
from pbts_drake.hardware.rapid_driver import Irb120RapidDriver
from pbts_drake.scenario import Irb120LcmDriver as Irb120LcmDriverConfig
from pbts_drake.scenario import Irb120RapidDriver as Irb120RapidDriverConfig
from pbts_drake.scenario import Scenario
from pbts_drake.systems.irb120_sim_driver import Irb120SimDriver
from pbts_drake.sensor.contact import TACTIP_RENDERER, EnsureHydroelastic, MakeTactipRenderEngine, primitive_ids
from pbts_drake.systems.sensor_pose import SensorPoseFromJoints
from pbts_drake.systems.tactip_sensor import TactipSensor

logger = logging.getLogger(__name__)

ARM_JOINTS = [f"joint_{i}" for i in range(1, 7)]
SENSOR_FRAME = "tactip_tip"
OBJECT_PREFIX = "object_"


def _add_arm_and_sensor(plant: MultibodyPlant, scenario: Scenario) -> tuple[ModelInstanceIndex, ModelInstanceIndex]:
    parser = Parser(plant)
    add_package(parser.package_map())
    (arm,) = parser.AddModels(url="package://pbts_drake/irb120/irb120.sdf")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", arm))
    sensor_models = _add_models(parser, scenario.sensor.file, "sensor")
    if len(sensor_models) != 1:
        raise ValueError(f"sensor file {scenario.sensor.file} must hold one model, got {len(sensor_models)}")
    tactip = sensor_models[0]
    mount = plant.GetBodyByName("tactip_body", tactip).body_frame()
    plant.WeldFrames(plant.GetFrameByName("tool0", arm), mount, to_transform(scenario.sensor.mounting_offset))
    return arm, tactip


def _add_models(parser: Parser, file: str, what: str) -> list[ModelInstanceIndex]:
    try:
        if "://" in file:
            return parser.AddModels(url=file)
        return parser.AddModels(file_name=file)
    except RuntimeError as e:
        raise ValueError(f"cannot load the {what} model {file!r}: {e}") from None


def _add_objects(plant: MultibodyPlant, scenario: Scenario) -> list[ModelInstanceIndex]:
    instances = []
    for i, spec in enumerate(scenario.objects):
        parser = Parser(plant, f"{OBJECT_PREFIX}{i}")
        add_package(parser.package_map())
        models = _add_models(parser, spec.file, f"object {i}")
        if len(models) != 1:
            raise ValueError(f"object file {spec.file!r} must hold exactly one model, it holds {len(models)}")
        (instance,) = models
        model_frame = plant.GetFrameByName("__model__", instance)
        plant.WeldFrames(plant.world_frame(), model_frame, to_transform(spec.pose))
        instances.append(instance)
    return instances


def MakeControlPlant(scenario: Scenario) -> MultibodyPlant:
    """The arm and sensor alone (no objects): the model for IK and the tracking controller."""
    plant = MultibodyPlant(0.0)
    _add_arm_and_sensor(plant, scenario)
    plant.Finalize()
    return plant


def MakeKinematics(scenario: Scenario) -> Irb120Kinematics:
    plant = MakeControlPlant(scenario)
    return Irb120Kinematics(plant, plant.GetFrameByName(SENSOR_FRAME), ARM_JOINTS)


def SolveStartConfiguration(kinematics: Irb120Kinematics, scenario: Scenario) -> np.ndarray:
    """Joint angles putting the sensor at the scenario's start pose."""
    q_guess = np.radians(getattr(scenario.driver, "initial_joint_guess_deg", [0.0, 10.0, 20.0, 0.0, 60.0, 0.0]))
    try:
        return kinematics.Solve(to_transform(scenario.start_pose), q_guess)
    except UnreachablePoseError as e:
        raise UnreachablePoseError(f"start pose {format_pose6(scenario.start_pose, 1)}: {e}") from None


def ObjectInstances(plant: MultibodyPlant) -> list[ModelInstanceIndex]:
    """The model instances of the scenario's objects, in scenario order."""
    found = []
    for index in range(plant.num_model_instances()):
        instance = ModelInstanceIndex(index)
        name = plant.GetModelInstanceName(instance)
        if name.startswith(OBJECT_PREFIX) and "::" in name:
            found.append((int(name[len(OBJECT_PREFIX):name.index("::")]), instance))
    return [instance for _, instance in sorted(found)]


def ObjectGeometryIds(plant: MultibodyPlant, object_index: int = 0) -> list[GeometryId]:
    """Proximity geometries of one scenario object."""
    instances = ObjectInstances(plant)
    if not 0 <= object_index < len(instances):
        raise IndexError(f"the station has {len(instances)} object(s), no object {object_index}")
    ids = []
    for body_index in plant.GetBodyIndices(instances[object_index]):
        ids.extend(plant.GetCollisionGeometriesForBody(plant.get_body(body_index)))
    return ids


def StationPlant(station: Diagram) -> MultibodyPlant:
    """The station's MultibodyPlant (simulated, or for visuals and geometry on hardware)."""
    return station._pbts_plant


def StationVisualizer(station: Diagram) -> Optional[MeshcatVisualizer]:
    """The station's MeshcatVisualizer, if it was built with a Meshcat."""
    return station._pbts_visualizer


def StationTactip(station: Diagram) -> TactipSensor:
    """The station's simulated TacTip system."""
    return station._pbts_tactip


def StationDriver(station: Diagram):
    """The station's arm driver system (simulated, RAPID or LCM)."""
    return station._pbts_driver


def StationKinematics(station: Diagram) -> Irb120Kinematics:
    """The IK/FK model the station's driver uses."""
    return station._pbts_kinematics


def MakeStation(scenario: Scenario, meshcat: Optional[Meshcat] = None) -> Diagram:
    """Builds the simulated station Diagram for ``scenario`` (see module docstring)."""
    scenario.validate()
    driver_config = scenario.driver
    builder = DiagramBuilder()
    hardware = isinstance(driver_config, (Irb120RapidDriverConfig, Irb120LcmDriverConfig))
    dynamic = not hardware and driver_config.mode == "dynamic"

    if dynamic:
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=driver_config.plant_time_step_sec)
    else:
        scene_graph = builder.AddSystem(SceneGraph())
        plant = MultibodyPlant(0.0)
        plant.RegisterAsSourceForSceneGraph(scene_graph)
    plant.set_name("plant")
    scene_graph.set_name("scene_graph")
    scene_graph.AddRenderer(TACTIP_RENDERER, MakeTactipRenderEngine())
    arm, tactip = _add_arm_and_sensor(plant, scenario)
    # The TacTip's contact renderer must see the objects alone: the arm and sensor keep their
    # illustration role (Meshcat) but lose the perception role.
    for instance in (arm, tactip):
        for body_index in plant.GetBodyIndices(instance):
            for frame_id in [plant.GetBodyFrameIdOrThrow(body_index)]:
                for geometry_id in scene_graph.model_inspector().GetGeometries(frame_id, Role.kPerception):
                    scene_graph.RemoveRole(plant.get_source_id(), geometry_id, Role.kPerception)
    _add_objects(plant, scenario)
    if dynamic:
        for joint_name in ARM_JOINTS:  # (GetJointActuatorIndices is empty before Finalize)
            actuator = plant.GetJointActuatorByName(joint_name, arm)
            plant.get_mutable_joint_actuator(actuator.index()).set_controller_gains(
                PdControllerGains(p=driver_config.joint_stiffness, d=driver_config.joint_damping))
    plant.Finalize()

    kinematics = MakeKinematics(scenario)
    q_start = SolveStartConfiguration(kinematics, scenario)
    if isinstance(driver_config, Irb120LcmDriverConfig):
        from pydrake.lcm import DrakeLcm

        lcm = DrakeLcm(driver_config.lcm_url)
        driver = builder.AddNamedSystem("irb120_driver", Irb120LcmDriver(
            kinematics, lcm, q_start, period_sec=driver_config.period_sec,
            max_joint_step_rad=np.radians(driver_config.max_joint_step_deg),
            max_step_m=driver_config.max_step_mm * 1e-3, max_step_rad=np.radians(driver_config.max_step_deg),
            command_channel=driver_config.command_channel, status_channel=driver_config.status_channel))
        driver._pbts_lcm = lcm  # kept alive with the driver
    elif hardware:
        # The real (or emulated) arm; the plant is for visuals and the simulated TacTip only.
        control_plant = kinematics.plant
        X_tool0_S = control_plant.CalcRelativeTransform(
            control_plant.CreateDefaultContext(), control_plant.GetFrameByName("tool0"),
            control_plant.GetFrameByName(SENSOR_FRAME))
        driver = builder.AddNamedSystem("irb120_driver", Irb120RapidDriver(
            kinematics, X_tool0_S, to_transform(scenario.start_pose), q_start, driver_config))
    else:
        driver = builder.AddNamedSystem("irb120_driver", Irb120SimDriver(
            kinematics, q_start,
            tcp_speed=driver_config.tcp_speed_mm_s * 1e-3,
            angular_speed=np.radians(driver_config.angular_speed_deg_s),
            interpolation_period_sec=driver_config.interpolation_period_sec,
            control_period_sec=scenario.control_period_sec))
    sensor_pose = builder.AddNamedSystem("sensor_pose", SensorPoseFromJoints(kinematics))

    if dynamic:
        # The IRC5's joint servos are stiff: implicit PD (SAP) on every actuator, no gravity sag
        # worth the name at these gains.
        desired = builder.AddNamedSystem("desired_state", Multiplexer([6, 6]))
        builder.Connect(driver.GetOutputPort("q_command"), desired.get_input_port(0))
        builder.Connect(driver.GetOutputPort("v_command"), desired.get_input_port(1))
        builder.Connect(desired.get_output_port(), plant.get_desired_state_input_port(arm))
        split = builder.AddNamedSystem("measured_state", Demultiplexer([6, 6]))
        builder.Connect(plant.get_state_output_port(arm), split.get_input_port())
        q_measured = split.get_output_port(0)
        plant.SetDefaultPositions(arm, q_start)
    else:
        to_geometry = builder.AddNamedSystem("plant_geometry", MultibodyPositionToGeometryPose(plant))
        # The LCM driver reports the robot's measured joints; the others' commanded joints are where
        # the arm is (kinematic sim, or the RAPID driver, which reads them back after each move).
        q_measured = driver.GetOutputPort("q_measured" if driver.HasOutputPort("q_measured") else "q_command")
        builder.Connect(q_measured, to_geometry.get_input_port())
        builder.Connect(to_geometry.get_output_port(), scene_graph.get_source_pose_port(plant.get_source_id()))

    builder.Connect(q_measured, sensor_pose.get_input_port())
    dome_ids = [g for b in plant.GetBodyIndices(tactip) for g in plant.GetCollisionGeometriesForBody(plant.get_body(b))]
    object_ids = [g for i in range(len(scenario.objects)) for g in ObjectGeometryIds(plant, i)]
    EnsureHydroelastic(scene_graph, plant.get_source_id(), object_ids)
    sensor = builder.AddNamedSystem("tactip", TactipSensor(
        scenario.sensor.tactip, dome_ids, to_transform(scenario.start_pose),
        refine_on=primitive_ids(scene_graph.model_inspector(), object_ids)))
    builder.Connect(scene_graph.get_query_output_port(), sensor.GetInputPort("query_object"))
    builder.Connect(sensor_pose.get_output_port(), sensor.GetInputPort("X_BS_measured"))
    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(role=Role.kIllustration, prefix="station"))

    builder.ExportInput(driver.GetInputPort("X_BS_command"), "irb120.X_BS_command")
    builder.ExportOutput(sensor_pose.get_output_port(), "irb120.X_BS_measured")
    builder.ExportOutput(q_measured, "irb120.q_measured")
    builder.ExportOutput(driver.GetOutputPort("q_command"), "irb120.q_command")
    builder.ExportOutput(driver.GetOutputPort("X_BS_goal"), "irb120.X_BS_goal")
    for name in ("camera_image", "tactile_image", "marker_positions", "in_contact", "contact_force"):
        builder.ExportOutput(sensor.GetOutputPort(name), f"tactip.{name}")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    station = builder.Build()
    station.set_name("station")
    # Kept on the Python object: MultibodyPositionToGeometryPose does not own the plant.
    station._pbts_plant = plant
    station._pbts_kinematics = kinematics
    station._pbts_visualizer = visualizer
    station._pbts_tactip = sensor
    station._pbts_driver = driver
    return station
