"""The station: the one swap point between simulation and hardware.

``MakeStation(config, meshcat=None)`` builds a Diagram from a :class:`~pbts_drake.servo.scenario.StationConfig`
whose exported ports are the same whatever drives the arm and whatever senses:

- input ``irb120.X_BS_command``: the commanded sensor pose in the base frame B;
- outputs ``irb120.X_BS_measured`` (RigidTransform), ``irb120.q_measured`` (6, rad) and
  ``irb120.status`` (:class:`~pbts_drake.station.arm_driver.ArmStatus`): the arm-driver contract;
- outputs ``tactip.camera_image``, ``tactip.tactile_image``, ``tactip.marker_positions``,
  ``tactip.in_contact``, ``tactip.contact_force``: the sensor contract (simulated or real);
- output ``query_object``: SceneGraph queries on the arm, sensor and objects (ground truth);
- output ``tactip.X_BS_true`` (RigidTransform), for evaluation: where the arm or the sensor is
  simulated, where the sensor really is (the plant's sensor frame at the measured joints with the
  physical ``mount.mounting_offset``); on a real rig (real arm and camera), which cannot know
  that, the arm's measured pose.

Two kinematics of the sensor frame S: the arm's (``MakeKinematics``: the nominal mount corrected
by the known ``mount.tcp_calibration``), which the drivers' IK, FK (``X_BS_measured``) and RAPID
TCP use, and the physical one (``physical=True``: ``mount.mounting_offset``), which places the
sensor body in the plant and so decides what the simulated TacTip senses. An offset the
calibration does not cancel is an error of the rig that the arm does not know.

The driver is chosen by the config's type (its YAML tag), one ``_Apply...`` function each:

- ``!Irb120SimDriver``: the simulated IRC5, ``kinematic`` (the joints are the IK solution on the
  straight-line path; no dynamics) or ``dynamic`` (a discrete MultibodyPlant, ``plant_config``,
  tracks the driver's commands through implicit PD controllers on its actuators);
- ``!Irb120RapidDriver``: a real (or emulated) IRB 120 behind its RAPID socket server;
- ``!Irb120LcmDriver``: an IRB 120 behind an LCM bridge, on one of ``lcm_buses``.

The sensor likewise: ``!SimTactip`` (the simulated TacTip on the plant's geometry) or
``!TactipCamera`` (a real TacTip's camera, or a video of one). With hardware the plant only shows
the arm at its measured joints (and carries the objects for ground truth and the simulated sensor).

The station is a :class:`Station` (a Diagram) that owns its devices: ``with MakeStation(config)
as station:`` closes the arm driver's link and releases the sensor's camera when the block ends,
also on an exception, as :meth:`Station.Close` does. Everything a simulation changes lives in its
Context, so one station simulated from two fresh contexts runs the same twice; what lives in the
systems is the devices (a RAPID or EGM socket, an LCM subscriber, a camera) and a driver's fault,
which stops the station until :meth:`~pbts_drake.station.arm_driver.ArmDriverSystem.Reset`.

Inner systems are found by name (``station.GetSubsystemByName``): ``irb120_driver``, ``tactip``,
``scene_graph``, ``sensor_pose_true`` (with ``tactip.X_BS_true``), ``meshcat_visualizer(illustration)``
(with a Meshcat, by Drake's ``ApplyVisualizationConfig``) and, in dynamic mode, ``plant``. Objects are welded to the world at their poses under
model instances named ``object_<i>::<model>``.
"""

from __future__ import annotations

import copy
import logging
from typing import Optional

import numpy as np
from pydrake.geometry import (
    GeometryId,
    Meshcat,
    MeshcatParams,
    MeshcatVisualizer,
    Role,
    SceneGraph,
)
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    ModelInstanceIndex,
    PdControllerGains,
    PrismaticJoint,
    RevoluteJoint,
    SpatialInertia,
)
from pydrake.systems.framework import Diagram, DiagramBuilder, OutputPort
from pydrake.systems.primitives import Multiplexer
from pydrake.systems.rendering import MultibodyPositionToGeometryPose
from pydrake.visualization import ApplyVisualizationConfig, VisualizationConfig

from pbts_drake.abb.rapid_emulator import Irb120Model
from pbts_drake.core.kinematics import Irb120Kinematics, UnreachablePoseError
from pbts_drake.core.paths import AddModelsFrom
from pbts_drake.core.pose import format_pose6, to_transform
from pbts_drake.station.arm_driver import ArmDriverSystem
from pbts_drake.station.config import (
    ConstantTwist,
    Irb120EgmDriver,
    Irb120LcmDriver,
    Irb120RapidDriver,
    Irb120SimDriver,
    SensorMount,
    StationConfig,
    Turntable,
)
from pbts_drake.station.egm_driver import Irb120EgmArm
from pbts_drake.station.irb120_sim_driver import Irb120SimArm
from pbts_drake.station.lcm_driver import Irb120LcmArm
from pbts_drake.station.object_motion import PlantPositions
from pbts_drake.station.rapid_driver import Irb120RapidArm
from pbts_drake.station.sensor_pose import SensorPose
from pbts_drake.tactip.config import SimTactip, TactipCamera
from pbts_drake.tactip.contact import TACTIP_RENDERER, EnsureHydroelastic, MakeTactipRenderEngine, primitive_ids
from pbts_drake.tactip.sensor_system import SENSOR_OUTPUT_PORTS, TactileSensorSystem
from pbts_drake.tactip.tactip_camera import TactipCameraSensor
from pbts_drake.tactip.tactip_sensor import TactipSensor

logger = logging.getLogger(__name__)

ARM_JOINTS = [f"joint_{i}" for i in range(1, 7)]
SENSOR_FRAME = "tactip_tip"
OBJECT_PREFIX = "object_"
DRIVER_NAME = "irb120_driver"
SENSOR_NAME = "tactip"
TRUE_POSE_NAME = "sensor_pose_true"
TRUE_POSE_PORT = "tactip.X_BS_true"


def _X_tool0_mount(mount: SensorMount, physical: bool) -> RigidTransform:
    """The TacTip body on tool0: where it really is (``physical``) or where the arm believes it is."""
    return to_transform(mount.mounting_offset if physical else mount.tcp_calibration)


def _add_arm_and_mount(plant: MultibodyPlant, mount: SensorMount,
                       physical: bool) -> tuple[ModelInstanceIndex, ModelInstanceIndex]:
    parser = Parser(plant)
    (arm,) = AddModelsFrom(parser, "package://pbts_drake/irb120/irb120.sdf", "arm")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("base_link", arm))
    sensor_models = AddModelsFrom(parser, mount.file, "sensor")
    if len(sensor_models) != 1:
        raise ValueError(f"sensor file {mount.file} must hold one model, got {len(sensor_models)}")
    tactip = sensor_models[0]
    body = plant.GetBodyByName("tactip_body", tactip).body_frame()
    plant.WeldFrames(plant.GetFrameByName("tool0", arm), body, _X_tool0_mount(mount, physical))
    return arm, tactip


def _add_objects(plant: MultibodyPlant, config: StationConfig) -> tuple[list[ModelInstanceIndex], list]:
    """Adds the scenario's objects; returns their instances and the moving ones' joints with their
    rates (rad/s or m/s), which ``PlantPositions`` drives with time."""
    instances, motion_joints = [], []
    for i, spec in enumerate(config.objects):
        models = AddModelsFrom(Parser(plant, f"{OBJECT_PREFIX}{i}"), spec.file, f"object {i}")
        if len(models) != 1:
            raise ValueError(f"object file {spec.file!r} must hold exactly one model, it holds {len(models)}")
        (instance,) = models
        X_BO = to_transform(spec.pose)
        model_frame = plant.GetFrameByName("__model__", instance)
        if spec.motion is None:
            plant.WeldFrames(plant.world_frame(), model_frame, X_BO)
        elif isinstance(spec.motion, Turntable):  # a revolute joint about B's z through the axis
            X_BA = RigidTransform([spec.motion.axis_mm[0] * 1e-3, spec.motion.axis_mm[1] * 1e-3, X_BO.translation()[2]])
            axis_in_world = plant.AddFrame(FixedOffsetFrame(f"turntable_{i}_axis", plant.world_frame(), X_BA))
            axis_on_object = plant.AddFrame(FixedOffsetFrame(f"turntable_{i}_axis", model_frame,
                                                             X_BO.InvertAndCompose(X_BA), instance))
            joint = plant.AddJoint(RevoluteJoint(f"turntable_{i}", axis_in_world, axis_on_object, [0.0, 0.0, 1.0]))
            motion_joints.append((joint, np.radians(spec.motion.speed_deg_s)))
        else:
            motion_joints += _add_twist(plant, instance, model_frame, X_BO, spec.motion, f"twist_{i}")
        instances.append(instance)
    return instances, motion_joints


def _add_twist(plant: MultibodyPlant, instance: ModelInstanceIndex, model_frame, X_BO: RigidTransform,
               twist: ConstantTwist, name: str) -> list:
    """A constant twist as joints: a prismatic joint along the linear velocity, then a revolute
    joint about the angular velocity through the object's origin (frames of B's orientation at the
    origin); a zero part has no joint. Returns the joints with their rates."""
    v, w = np.array(twist.linear_mm_s) * 1e-3, np.radians(twist.angular_deg_s)
    X_BF = RigidTransform(X_BO.translation())  # B's orientation, at the object's origin
    parent = plant.AddFrame(FixedOffsetFrame(f"{name}_origin", plant.world_frame(), X_BF))
    on_object = plant.AddFrame(FixedOffsetFrame(f"{name}_origin", model_frame, X_BO.InvertAndCompose(X_BF), instance))
    moves = [(PrismaticJoint, v), (RevoluteJoint, w)]
    moves = [(kind, rate) for kind, rate in moves if np.linalg.norm(rate) > 0]
    if not moves:
        plant.WeldFrames(parent, on_object)
        return []
    joints = []
    for k, (kind, rate) in enumerate(moves):
        if k + 1 < len(moves):  # a massless carriage between the two joints
            carriage = plant.AddRigidBody(f"{name}_carriage", instance, SpatialInertia.Zero())
            child = carriage.body_frame()
        else:
            child = on_object
        joint = plant.AddJoint(kind(f"{name}_{kind.__name__}", parent, child, rate / np.linalg.norm(rate)))
        joints.append((joint, float(np.linalg.norm(rate))))
        parent = child
    return joints


def _collision_ids(plant: MultibodyPlant, instances: list[ModelInstanceIndex]) -> list[GeometryId]:
    return [g for instance in instances for b in plant.GetBodyIndices(instance)
            for g in plant.GetCollisionGeometriesForBody(plant.get_body(b))]


def MakeControlPlant(config: StationConfig, *, physical: bool = False) -> MultibodyPlant:
    """The arm and sensor alone (no objects), the sensor where the arm believes it is (the nominal
    mount and ``tcp_calibration``: the model for IK), or, ``physical``, where it really is."""
    plant = MultibodyPlant(0.0)
    _add_arm_and_mount(plant, config.mount, physical)
    plant.Finalize()
    return plant


def MakeKinematics(config: StationConfig, *, physical: bool = False) -> Irb120Kinematics:
    """Kinematics of S as the arm knows them (the drivers'), or, ``physical``, as they really are."""
    plant = MakeControlPlant(config, physical=physical)
    return Irb120Kinematics(plant, plant.GetFrameByName(SENSOR_FRAME), ARM_JOINTS)


def SensorInFlange(kinematics: Irb120Kinematics) -> RigidTransform:
    """X_tool0_S: the sensor frame S in ABB's flange frame tool0, as ``kinematics`` place it (the
    arm's: the TCP, ``tcp_calibration`` included)."""
    plant = kinematics.plant
    return plant.CalcRelativeTransform(plant.CreateDefaultContext(), plant.GetFrameByName("tool0"),
                                       plant.GetFrameByName(SENSOR_FRAME))


def SolveStartConfiguration(kinematics: Irb120Kinematics, config: StationConfig) -> np.ndarray:
    """Joint angles putting the sensor at the station's start pose."""
    q_guess = np.radians(config.driver.initial_joint_guess_deg)
    try:
        return kinematics.Solve(to_transform(config.start_pose), q_guess)
    except UnreachablePoseError as e:
        raise UnreachablePoseError(f"start pose {format_pose6(config.start_pose, 1)}: {e}") from None


def Irb120ModelOf(config: Optional[StationConfig] = None) -> Irb120Model:
    """The arm an emulator (RAPID, EGM) plays: the station's IRB 120 and TacTip mount (default: the
    default station's), at its start configuration."""
    config = StationConfig() if config is None else config
    kinematics = MakeKinematics(config)
    return Irb120Model(kinematics, SensorInFlange(kinematics), SolveStartConfiguration(kinematics, config))


def ObjectGeometryIds(station: Diagram, object_index: int = 0) -> list[GeometryId]:
    """Proximity geometries of one of the station's objects (in config order)."""
    inspector = station.GetSubsystemByName("scene_graph").model_inspector()
    found: dict[int, list[GeometryId]] = {}
    for geometry_id in inspector.GetAllGeometryIds(Role.kProximity):
        frame = inspector.GetName(inspector.GetFrameId(geometry_id))
        if frame.startswith(OBJECT_PREFIX) and "::" in frame:
            found.setdefault(int(frame[len(OBJECT_PREFIX):frame.index("::")]), []).append(geometry_id)
    if object_index not in found:
        raise IndexError(f"the station has {len(found)} object(s), no object {object_index}")
    return found[object_index]


def StationDriver(station: Diagram) -> ArmDriverSystem:
    """The station's arm driver (simulated, RAPID or LCM): ``irb120_driver``."""
    return station.GetSubsystemByName(DRIVER_NAME)


def EvaluationSensorPose(station: Diagram) -> OutputPort:
    """The sensor pose to evaluate against (``tactip.X_BS_true``, see module docstring)."""
    return station.GetOutputPort(TRUE_POSE_PORT)


def StationSensor(station: Diagram) -> TactileSensorSystem:
    """The station's TacTip system (simulated ``TactipSensor`` or real ``TactipCameraSensor``)."""
    return station.GetSubsystemByName(SENSOR_NAME)


class Station(Diagram):
    """The station Diagram (see the module docstring), which owns its devices: :meth:`Close` (or
    leaving a ``with`` block) closes the arm driver's link and releases the sensor."""

    def __init__(self, builder: DiagramBuilder):
        super().__init__()
        builder.BuildInto(self)
        self._closed = False
        self.visualization_lcm = None  # the in-process bus of Drake's visualisers, with a Meshcat

    def GetDriver(self) -> ArmDriverSystem:
        """The arm driver (see :func:`StationDriver`)."""
        return StationDriver(self)

    def GetSensor(self) -> TactileSensorSystem:
        """The TacTip system (see :func:`StationSensor`)."""
        return StationSensor(self)

    def GetEvaluationSensorPose(self) -> OutputPort:
        """The sensor pose to evaluate against (see :func:`EvaluationSensorPose`)."""
        return EvaluationSensorPose(self)

    @property
    def closed(self) -> bool:
        return self._closed

    def Close(self) -> None:
        """Closes the arm driver's link (a RAPID server goes back to listening) and releases the
        sensor (a camera), the sensor even when closing the driver raises; a second call does nothing."""
        if self._closed:
            return
        self._closed = True
        try:
            self.GetDriver().Close()
        finally:
            self.GetSensor().Close()

    def __enter__(self) -> "Station":
        return self

    def __exit__(self, *exc) -> None:
        self.Close()


#: Meshcat's server listens here unless asked otherwise: it has no authentication.
MESHCAT_HOST = "localhost"


def MakeMeshcat(host: str = MESHCAT_HOST, port: Optional[int] = None) -> Meshcat:
    """A Meshcat server on ``host`` (loopback by default; ``"*"`` opens it to every interface)."""
    params = MeshcatParams()
    params.host = host
    params.port = port
    return Meshcat(params)


def StationVisualizer(station: Diagram) -> Optional[MeshcatVisualizer]:
    """The station's MeshcatVisualizer of its illustration geometry, if it was built with a Meshcat."""
    name = "meshcat_visualizer(illustration)"
    return station.GetSubsystemByName(name) if station.HasSubsystemNamed(name) else None


# -- the drivers ---------------------------------------------------------------------------------

def _ApplySimDriver(config: Irb120SimDriver, station_config: StationConfig, builder: DiagramBuilder,
                    plant: MultibodyPlant, arm: ModelInstanceIndex, kinematics: Irb120Kinematics,
                    q_start: np.ndarray, control_period_sec: Optional[float]) -> ArmDriverSystem:
    dynamic = config.mode == "dynamic"
    driver = builder.AddNamedSystem(DRIVER_NAME, Irb120SimArm(
        kinematics, q_start, tcp_speed=config.tcp_speed_mm_s * 1e-3,
        angular_speed=np.radians(config.angular_speed_deg_s),
        interpolation_period_sec=config.interpolation_period_sec,
        control_period_sec=control_period_sec, measured_from_plant=dynamic))
    if dynamic:
        # The IRC5's joint servos are stiff: implicit PD on every actuator tracks the driver.
        desired = builder.AddNamedSystem("desired_state", Multiplexer([6, 6]))
        builder.Connect(driver.GetOutputPort("q_command"), desired.get_input_port(0))
        builder.Connect(driver.GetOutputPort("v_command"), desired.get_input_port(1))
        builder.Connect(desired.get_output_port(), plant.get_desired_state_input_port(arm))
        builder.Connect(plant.get_state_output_port(arm), driver.GetInputPort("joint_state_measured"))
        plant.SetDefaultPositions(arm, q_start)
    return driver


def _ApplyRapidDriver(config: Irb120RapidDriver, station_config: StationConfig, builder: DiagramBuilder,
                      plant: MultibodyPlant, arm: ModelInstanceIndex, kinematics: Irb120Kinematics,
                      q_start: np.ndarray, control_period_sec: Optional[float]) -> ArmDriverSystem:
    return builder.AddNamedSystem(DRIVER_NAME, Irb120RapidArm(
        kinematics, SensorInFlange(kinematics), to_transform(station_config.start_pose), q_start, config))


def _ApplyLcmDriver(config: Irb120LcmDriver, station_config: StationConfig, builder: DiagramBuilder,
                    plant: MultibodyPlant, arm: ModelInstanceIndex, kinematics: Irb120Kinematics,
                    q_start: np.ndarray, control_period_sec: Optional[float]) -> ArmDriverSystem:
    lcm = DrakeLcm(station_config.lcm_buses[config.lcm_bus])
    return builder.AddNamedSystem(DRIVER_NAME, Irb120LcmArm(
        kinematics, lcm, q_start, period_sec=config.period_sec, safety=config.safety,
        max_joint_step_rad=np.radians(config.max_joint_step_deg),
        command_channel=config.command_channel, status_channel=config.status_channel))


def _ApplyEgmDriver(config: Irb120EgmDriver, station_config: StationConfig, builder: DiagramBuilder,
                    plant: MultibodyPlant, arm: ModelInstanceIndex, kinematics: Irb120Kinematics,
                    q_start: np.ndarray, control_period_sec: Optional[float]) -> ArmDriverSystem:
    return builder.AddNamedSystem(DRIVER_NAME, Irb120EgmArm(
        kinematics, to_transform(station_config.start_pose), q_start, config))


_DRIVERS = {Irb120SimDriver: _ApplySimDriver, Irb120RapidDriver: _ApplyRapidDriver, Irb120LcmDriver: _ApplyLcmDriver,
            Irb120EgmDriver: _ApplyEgmDriver}


# -- the sensors ---------------------------------------------------------------------------------

def _ApplySimTactip(config: SimTactip, station_config: StationConfig, builder: DiagramBuilder, plant: MultibodyPlant,
                    scene_graph: SceneGraph, tactip: ModelInstanceIndex, objects: list[ModelInstanceIndex],
                    X_BS_true: OutputPort, X_BS_true_start: RigidTransform) -> TactileSensorSystem:
    """The simulated TacTip senses where it really is: at ``X_BS_true`` (mounting offset included)."""
    dome_ids = _collision_ids(plant, [tactip])
    object_ids = _collision_ids(plant, objects)
    EnsureHydroelastic(scene_graph, plant.get_source_id(), object_ids)
    sensor = builder.AddNamedSystem(SENSOR_NAME, TactipSensor(
        config, dome_ids, X_BS_true_start, refine_on=primitive_ids(scene_graph.model_inspector(), object_ids)))
    builder.Connect(scene_graph.get_query_output_port(), sensor.GetInputPort("query_object"))
    builder.Connect(X_BS_true, sensor.GetInputPort("X_BS_true"))
    return sensor


def _ApplyTactipCamera(config: TactipCamera, station_config: StationConfig, builder: DiagramBuilder,
                       plant: MultibodyPlant, scene_graph: SceneGraph, tactip: ModelInstanceIndex,
                       objects: list[ModelInstanceIndex], X_BS_true: Optional[OutputPort],
                       X_BS_true_start: Optional[RigidTransform]) -> TactileSensorSystem:
    return builder.AddNamedSystem(SENSOR_NAME, TactipCameraSensor(config))


_SENSORS = {SimTactip: _ApplySimTactip, TactipCamera: _ApplyTactipCamera}


def _ApplyVisualization(config: VisualizationConfig, builder: DiagramBuilder, plant: MultibodyPlant,
                        scene_graph: SceneGraph, meshcat: Meshcat, dynamic: bool) -> DrakeLcm:
    """Drake's visualisation of the station in ``meshcat`` (``ApplyVisualizationConfig``). Contacts and
    inertia are drawn for the dynamic plant only: the kinematic station's plant is not simulated.
    The messages for Meldis stay in the process (a memq:// bus): the station's LCM buses are its
    devices'. Returns that bus, which must live as long as the station."""
    config = copy.copy(config)
    config.publish_contacts = config.publish_contacts and dynamic
    config.publish_inertia = config.publish_inertia and dynamic
    in_process = DrakeLcm("memq://")
    ApplyVisualizationConfig(config, builder, plant=plant, scene_graph=scene_graph, meshcat=meshcat, lcm=in_process)
    return in_process


def MakeStation(config: StationConfig, meshcat: Optional[Meshcat] = None, *,
                control_period_sec: Optional[float] = None,
                visualization: Optional[VisualizationConfig] = None) -> Station:
    """Builds the station for ``config`` (see module docstring): a :class:`Station`, whose
    devices ``with MakeStation(config) as station:`` closes at the end of the block.

    ``control_period_sec``: the period of whatever commands the arm, if known (the simulated IRC5
    warns once when a move outlasts it); ``visualization``: how the station is drawn in ``meshcat``
    (Drake's VisualizationConfig; default: its defaults)."""
    config.validate()
    builder = DiagramBuilder()
    dynamic = isinstance(config.driver, Irb120SimDriver) and config.driver.mode == "dynamic"
    if dynamic:
        plant, scene_graph = AddMultibodyPlant(config.plant_config, builder)
    else:  # the plant only poses the geometry: it is not simulated
        scene_graph = builder.AddSystem(SceneGraph())
        plant = MultibodyPlant(0.0)
        plant.RegisterAsSourceForSceneGraph(scene_graph)
    plant.set_name("plant")
    scene_graph.set_name("scene_graph")
    scene_graph.AddRenderer(TACTIP_RENDERER, MakeTactipRenderEngine())
    arm, tactip = _add_arm_and_mount(plant, config.mount, physical=True)
    # The TacTip's contact renderer must see the objects alone: the arm and sensor keep their
    # illustration role (Meshcat) but lose the perception role.
    for instance in (arm, tactip):
        for body_index in plant.GetBodyIndices(instance):
            frame_id = plant.GetBodyFrameIdOrThrow(body_index)
            for geometry_id in scene_graph.model_inspector().GetGeometries(frame_id, Role.kPerception):
                scene_graph.RemoveRole(plant.get_source_id(), geometry_id, Role.kPerception)
    objects, motion_joints = _add_objects(plant, config)
    if dynamic:
        for joint_name in ARM_JOINTS:  # (GetJointActuatorIndices is empty before Finalize)
            actuator = plant.GetJointActuatorByName(joint_name, arm)
            plant.get_mutable_joint_actuator(actuator.index()).set_controller_gains(
                PdControllerGains(p=config.driver.joint_stiffness, d=config.driver.joint_damping))
    plant.Finalize()

    kinematics = MakeKinematics(config)
    q_start = SolveStartConfiguration(kinematics, config)
    driver = _DRIVERS[type(config.driver)](config.driver, config, builder, plant, arm, kinematics, q_start,
                                           control_period_sec)
    if not dynamic:
        to_geometry = builder.AddNamedSystem("plant_geometry", MultibodyPositionToGeometryPose(plant))
        positions = driver.GetOutputPort("q_measured")
        if motion_joints:  # the moving objects' joints, driven with time
            arm_indices = [plant.GetJointByName(name, arm).position_start() for name in ARM_JOINTS]
            plant_positions = builder.AddNamedSystem("plant_positions", PlantPositions(
                plant.num_positions(), arm_indices, [joint.position_start() for joint, _ in motion_joints],
                [rate for _, rate in motion_joints]))
            builder.Connect(positions, plant_positions.get_input_port())
            positions = plant_positions.get_output_port()
        builder.Connect(positions, to_geometry.get_input_port())
        builder.Connect(to_geometry.get_output_port(), scene_graph.get_source_pose_port(plant.get_source_id()))
    # Where the plant is the arm or the sensor it knows where the sensor really is; a real rig does not.
    physical = MakeKinematics(config, physical=config.simulated_arm or config.simulated_sensor)
    true_pose = builder.AddNamedSystem(TRUE_POSE_NAME, SensorPose(physical))
    builder.Connect(driver.GetOutputPort("q_measured"), true_pose.get_input_port())
    X_BS_true, X_BS_true_start = true_pose.get_output_port(), physical.CalcSensorPose(q_start)
    sensor = visualization_lcm = None
    try:  # the devices are the station's once it is built; until then, a failure releases them here
        sensor = _SENSORS[type(config.sensor)](config.sensor, config, builder, plant, scene_graph, tactip, objects,
                                               X_BS_true, X_BS_true_start)
        if meshcat is not None:
            visualization_lcm = _ApplyVisualization(visualization or VisualizationConfig(), builder, plant,
                                                    scene_graph, meshcat, dynamic)

        builder.ExportInput(driver.GetInputPort("X_BS_command"), "irb120.X_BS_command")
        for name in ("X_BS_measured", "q_measured", "status"):
            builder.ExportOutput(driver.GetOutputPort(name), f"irb120.{name}")
        for name in SENSOR_OUTPUT_PORTS:
            builder.ExportOutput(sensor.GetOutputPort(name), f"tactip.{name}")
        builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
        builder.ExportOutput(X_BS_true, TRUE_POSE_PORT)
        station = Station(builder)
        station.visualization_lcm = visualization_lcm  # (Drake's visualisers keep a reference to it)
    except BaseException:
        driver.Close()
        if sensor is not None:
            sensor.Close()
        raise
    station.set_name("station")
    return station
