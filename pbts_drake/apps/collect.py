"""``pbts collect``: shear-insensitive PoseNet training data, collected as on the real robot.

For each sample the labelled pose F_P_S is drawn uniformly over the paper's ranges and an
unlabelled displacement D over its ranges (:data:`LABEL_RANGES`, :data:`DISPLACEMENT_RANGES`). The arm, driven
through the station's ports exactly as the real IRB 120 would be, then

1. moves above the touch pose and takes a frame out of contact (the skin relaxes);
2. descends to the touch pose F_P_S * D and takes a frame (contact, no shear yet);
3. slides in contact to the labelled pose F_P_S: the skin's shear comes from this motion;
4. captures the processed tactile image there, and lifts off.

The data are those of the paper: a flat disk's top face (surface) or its rim (edge). With
``curved=True`` (surface only) each sample is taken, at random, on the flat disk or on the apex
of one of two spheres (radius 80 and 250 mm), so that the network sees curvature as a nuisance
too. Each sample's random draws come from (seed, index), so the same seed gives the same data
and an interrupted run resumes where it stopped. The folder holds ``images/{index:06d}.png``,
``labels.csv`` (the label, the displacement, the simulated skin's shear and twist at capture, and
the arm's measured pose in B at capture) and ``meta.json``.

A simulated station starts every sample from its initial state, so a sample depends on (seed,
index) alone: ``workers`` local processes or Ray actors (:mod:`~pbts_drake.apps.collect_workers`)
take shares of the samples and the folder holds the same bytes for any split. ``randomise`` draws
sensor, mount and object parameters per sample (:mod:`~pbts_drake.apps.randomisation`),
recorded in extra ``dr_*`` columns.

The drawn pose is pressed, and the label (the measured pose at capture) expressed, in a feature
frame F located once per object, before anything starts, on the stimulus's collision geometry at
its pose by the run-time ground truth's queries (:func:`FeatureFrames`), so that a label's z is
the sensor's real depth below the real surface wherever the model frame is: for a surface where
the model's +z axis meets it from above; for an edge (a prism, walls parallel to +z) on the rim
above where the model's x-axis, the probe depth below the top, leaves the side wall. A stimulus
where that finds nothing is refused with a ValueError naming it (docs/posenet.md lists the rules).

The same procedure runs on the real rig: the station's driver and sensor are whatever the config
names (e.g. ``!Irb120RapidDriver`` and ``!TactipCamera``), moved and read through the station's
ports alone, and F is located on the stimulus's model (its SDF at its pose) as in simulation. The
label is the measured pose, so a real arm's positioning error does not enter the labels. A camera
takes one frame per sample, at capture (a video file: the next frame).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import io
import json
import logging
import signal
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.geometry import ProximityProperties, RoleAssign
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

import pbts_drake
from pbts_drake.apps.randomisation import SPHERE_FILES, ParseRandomisation, Randomisation, SampleVariant
from pbts_drake.core.ground_truth import (
    EdgeGroundTruth,
    ExtentAlong,
    FirstSurfaceAlong,
    NearestSurface,
    NoGroundTruth,
    SurfaceGroundTruth,
)
from pbts_drake.core.outputs import LineWriter, MakeSubfolder, OpenForAppend, ReplaceFile, WriteAtomically
from pbts_drake.core.paths import AddModelsFrom, scenarios_file
from pbts_drake.core.pose import (
    COLUMN_SUFFIXES,
    COMPONENTS,
    PREDICTED_COMPONENTS,
    format_pose6,
    from_transform,
    to_transform,
)
from pbts_drake.core.threads import SetComputeThreads
from pbts_drake.posenet import MEASURED_COLUMNS, SKIN_COLUMNS
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.servo.stop_request import Interrupted, StopNow, StopRequest
from pbts_drake.station.config import Irb120SimDriver, ObjectSpec, StationConfig
from pbts_drake.station.make_station import MakeStation
from pbts_drake.tactip.sensor_system import SensorFrame

logger = logging.getLogger(__name__)

#: The paper's training-data ranges (mm, deg): labelled poses and unlabelled displacements.
LABEL_RANGES = {
    "surface": {"x": [0, 0], "y": [0, 0], "z": [-5, -1], "alpha": [-15, 15], "beta": [-15, 15], "gamma": [0, 0]},
    "edge": {"x": [-5, 5], "y": [0, 0], "z": [-5, -1], "alpha": [-15, 15], "beta": [-15, 15], "gamma": [-45, 45]},
}
DISPLACEMENT_RANGES = {"x": [-5, 5], "y": [-5, 5], "z": [0, 0], "alpha": [-5, 5], "beta": [-5, 5], "gamma": [-5, 5]}
NO_DISPLACEMENT = {c: [0, 0] for c in COMPONENTS}
LIFT_MM = 8.0  # clearance above the touch pose between samples
#: The label and the displacement, then (a simulated sensor) the skin's shear (mm, in S) and twist
#: (deg) at capture, then the arm's measured sensor pose in B at capture.
POSE_COLUMNS = ["index", "image"] + list(COLUMN_SUFFIXES) + [f"d{s}" for s in COLUMN_SUFFIXES]
#: Bumped whenever the simulated sensor's images or the labels' columns change (2: the depth render
#: aligned with the pins' rays, half a depth pixel; 3: the skin's state recorded; 4: labels from
#: the measured pose, which is recorded; 5: a simulated station starts every sample from its initial
#: state, so a sample no longer depends on the arm's joints left by the one before, to the last
#: printed digit, and any sharding over workers gives the same bytes). A collection resumes only into
#: a folder of the same version.
DATASET_VERSION = "5"


def LabelColumns(simulated_sensor: bool, randomisation: Optional[Randomisation] = None) -> list[str]:
    """labels.csv's header: the skin's state is known of a simulated sensor only; a randomised
    collection's parameters come last."""
    return (POSE_COLUMNS + (list(SKIN_COLUMNS) if simulated_sensor else []) + list(MEASURED_COLUMNS)
            + (randomisation.columns() if randomisation is not None else []))


def _draw(ranges: dict, rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(*ranges[c]) if ranges[c][0] != ranges[c][1] else ranges[c][0] for c in COMPONENTS])


def SamplePoses(feature: str, seed: int, index: int, displacement: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The labelled pose and the displacement (paper 6-vectors) of sample ``index``."""
    rng = np.random.default_rng([seed, index])
    label = _draw(LABEL_RANGES[feature], rng)
    shift = _draw(DISPLACEMENT_RANGES if displacement else NO_DISPLACEMENT, rng)
    return label, shift


#: The curved surfaces of ``curved`` surface collections, beside the disk: apex-origin spheres
#: (apex at the disk's height, clear of the disk and of each other).
CURVED_OBJECTS = [
    ObjectSpec("package://pbts_drake/objects/ball_r80.sdf", [350.0, 150.0, 200.0, 0.0, 0.0, 0.0]),
    ObjectSpec("package://pbts_drake/objects/ball_r250.sdf", [350.0, -170.0, 200.0, 0.0, 0.0, 0.0]),
]


def SampleObject(seed: int, index: int, n_objects: int) -> int:
    """Which of ``n_objects`` sample ``index`` is taken on (0 when there is one)."""
    if n_objects <= 1:
        return 0
    return int(np.random.default_rng([seed, index, 1]).integers(n_objects))


def CollectionStation(feature: str, curved: bool = False) -> StationConfig:
    """The paper's collection set-up: the flat disk (and, ``curved``, two spheres), a stiff fast
    arm, frames taken on demand."""
    if curved and feature != "surface":
        raise ValueError("curved collection is for the surface feature (the edge data are the disk's rim)")
    station = LoadScenario(filename=scenarios_file(), scenario_name="disk").station
    if curved:
        station.objects += [ObjectSpec(o.file, list(o.pose)) for o in CURVED_OBJECTS]
    station.driver.interpolation_period_sec = 0.05
    station.driver.tcp_speed_mm_s = 200.0
    station.driver.angular_speed_deg_s = 200.0
    station.sensor.simulate_images = False  # no periodic frames: the procedure takes them
    return station.validate()


#: The surface probe starts this far above the object's highest point (m).
PROBE_CLEARANCE_M = 0.01
#: The surface frame is the ground truth's for a point this far above where the probe meets the
#: surface (m): off the surface, where the signed distance's gradient is the nearest point's normal.
SURFACE_STANDOFF_M = 1e-4
#: A surface frame tilted further than this from the model's +z (deg) is refused: the probe grazed
#: a side of the object.
MAX_SURFACE_TILT_DEG = 60.0
#: The edge's side wall must be parallel to the model's +z to this (|grad . n|, the ground truth's
#: own limit), from this far outside the wall (m).
WALL_PARALLEL_TOLERANCE = 1e-3
WALL_CHECK_OFFSET_M = 5e-4
#: An edge stimulus's model origin may lie this far outside its rim (m): traced back along -x.
EDGE_TRACE_BACK_M = 0.005
#: Feature frames recorded in meta.json agree on resume to this (mm, deg).
FRAME_RESUME_TOLERANCE = 1e-3


class StimulusGeometry:
    """The station's objects alone, welded at their poses in a SceneGraph of their own: their
    collision geometry, queried to locate the feature frames before a station (and so a robot)
    is started. The same files and poses as the station's objects; their proximity properties
    are dropped (signed distances need none), so that no hydroelastic mesh is kept or copied."""

    def __init__(self, objects: Sequence[ObjectSpec]):
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        self.ids = []
        for i, spec in enumerate(objects):
            models = AddModelsFrom(Parser(plant, f"object_{i}"), spec.file, f"object {i}")
            if len(models) != 1:
                raise ValueError(f"object file {spec.file!r} must hold exactly one model, it holds {len(models)}")
            plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("__model__", models[0]), to_transform(spec.pose))
            bodies = [plant.get_body(b) for b in plant.GetBodyIndices(models[0])]
            ids = [g for body in bodies for g in plant.GetCollisionGeometriesForBody(body)]
            for geometry_id in ids:
                scene_graph.AssignRole(plant.get_source_id(), geometry_id, ProximityProperties(), RoleAssign.kReplace)
            self.ids.append(ids)
        plant.Finalize()
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()  # the query object lives as long as this
        self.query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(self._context))


def _name(spec: ObjectSpec, index: int) -> str:
    return f"object {index} ({spec.file} at {format_pose6(spec.pose, 1)})"


def LocateFeatureFrame(geometry: StimulusGeometry, spec: ObjectSpec, index: int, feature: str) -> RigidTransform:
    """X_BF of the feature samples are taken on, found on object ``index``'s collision geometry
    (see :func:`FeatureFrames`); a ValueError naming the object where it cannot be found."""
    name = _name(spec, index)
    if spec.motion is not None:
        raise ValueError(f"{name} moves: a collection's stimulus must stand still (its labels are in a frame "
                         "located on it once)")
    query, ids = geometry.query, geometry.ids[index]
    X_BO = to_transform(spec.pose)
    try:
        if feature == "surface":
            return _locate_surface(query, ids, X_BO, name)
        return _locate_edge(query, ids, X_BO, name)
    except NoGroundTruth as e:
        raise ValueError(f"{name}: no {feature} frame can be located on it: {e}") from None


def _locate_surface(query, ids, X_BO: RigidTransform, name: str) -> RigidTransform:
    R_BO, o = X_BO.rotation(), X_BO.translation()
    up = R_BO.col(2)
    truth = SurfaceGroundTruth(ids)
    low, high = ExtentAlong(query, ids, up)
    start = o + (high + PROBE_CLEARANCE_M - o.dot(up)) * up
    hit = FirstSurfaceAlong(query, ids, start, -up, high - low + 2 * PROBE_CLEARANCE_M)
    if hit is None:
        raise ValueError(f"{name}: no surface to collect on: its model's +z axis through its origin meets none of "
                         "its geometry (a surface stimulus is pressed where that axis meets it from above)")
    X_BF = truth.CalcContactFrame(query, RigidTransform(R_BO, hit + SURFACE_STANDOFF_M * up))
    if X_BF is None:
        raise ValueError(f"{name}: the surface ground truth gives no normal at {np.round(hit * 1e3, 2)} mm, where "
                         "its model's +z axis meets it")
    tilt = np.degrees(np.arccos(np.clip(X_BF.rotation().col(2).dot(up), -1.0, 1.0)))
    if tilt > MAX_SURFACE_TILT_DEG:
        raise ValueError(f"{name}: the surface its model's +z axis meets at {np.round(hit * 1e3, 2)} mm is tilted "
                         f"{tilt:.0f} deg from that axis (at most {MAX_SURFACE_TILT_DEG:g}): the axis grazes a side")
    return X_BF


def _locate_edge(query, ids, X_BO: RigidTransform, name: str) -> RigidTransform:
    R_BO, o = X_BO.rotation(), X_BO.translation()
    n, x = R_BO.col(2), R_BO.col(0)
    truth = EdgeGroundTruth(ids, n)
    top, probe = truth.CalcTopHeight(query), truth.CalcProbeHeight(query)
    start = o + (probe - o.dot(n)) * n  # the model's origin, at the probe depth below the top
    nearest = NearestSurface(query, start, ids)
    if nearest is None:
        raise ValueError(f"{name}: it has no geometry to find its edge on")
    depth_mm = (top - probe) * 1e3
    if nearest.distance > EDGE_TRACE_BACK_M:
        raise ValueError(f"{name}: no edge to collect on: {depth_mm:.1f} mm below its top its model's origin is "
                         f"{nearest.distance * 1e3:.1f} mm outside it (an edge stimulus's model origin is over its top "
                         f"face, or on its rim or at most {EDGE_TRACE_BACK_M * 1e3:g} mm outside, +x the outward edge "
                         "normal)")
    if nearest.distance <= 0:  # inside (or on the wall): the wall is where +x leaves the object
        lows, highs = zip(*(ExtentAlong(query, ids, R_BO.col(k)) for k in range(3)))
        wall = FirstSurfaceAlong(query, ids, start, x, float(np.linalg.norm(np.subtract(highs, lows))))
    else:  # just outside: where -x enters it
        wall = FirstSurfaceAlong(query, ids, start, -x, EDGE_TRACE_BACK_M)
    if wall is None:
        raise ValueError(f"{name}: no edge to collect on: its model's x-axis {depth_mm:.1f} mm below its top meets "
                         "no side wall (an edge stimulus's model origin is over its top face, or on or just outside "
                         "its rim, +x the outward edge normal)")
    X_BF = truth.CalcContactFrame(query, RigidTransform(R_BO, wall + (top - wall.dot(n)) * n))
    if X_BF is None:
        raise ValueError(f"{name}: the edge ground truth finds no rim above {np.round(wall * 1e3, 2)} mm, where "
                         "its model's x-axis leaves the side wall")
    outside = NearestSurface(query, wall + WALL_CHECK_OFFSET_M * X_BF.rotation().col(0), ids)
    slope = abs(np.asarray(outside.grad_W).reshape(3).dot(n))
    if slope > WALL_PARALLEL_TOLERANCE:
        raise ValueError(f"{name}: where its model's x-axis, {depth_mm:.1f} mm below its top, leaves it (at "
                         f"{np.round(wall * 1e3, 2)} mm) there is no side wall parallel to its model's +z (the surface "
                         f"is tilted {np.degrees(np.arcsin(min(1.0, slope))):.1f} deg towards it): an edge stimulus "
                         "is a prism, side walls parallel to +z")
    return X_BF


def FeatureFrames(station_config: StationConfig, feature: str) -> list[RigidTransform]:
    """X_BF of the features samples are taken on, located on the station's objects' geometry:
    every object's surface (the surface ground truth's frame where the model's +z axis through its
    origin, cast down from above, meets it) or the first object's edge (the edge ground truth's
    frame on the rim above where the model's x-axis, the probe depth below the top, leaves the
    side wall; the origin over the top, on the rim or up to 5 mm outside it). A stimulus on which
    they cannot be found is refused with a ValueError naming it."""
    if feature not in LABEL_RANGES:
        raise ValueError(f"unknown feature {feature!r}; expected 'surface' or 'edge'")
    if not station_config.objects:
        raise ValueError("the collection station has no object to collect on")
    objects = station_config.objects if feature == "surface" else station_config.objects[:1]
    geometry = StimulusGeometry(objects)
    return [LocateFeatureFrame(geometry, spec, i, feature) for i, spec in enumerate(objects)]


def FeatureFrame(station_config: StationConfig, feature: str, object_index: int = 0) -> RigidTransform:
    """X_BF of the feature of object ``object_index`` (see :func:`FeatureFrames`): the disk's
    top-face centre or a sphere's apex for the surface, the disk's rim at +x for the edge."""
    if feature == "edge" and object_index != 0:
        raise ValueError(f"the edge is the first object's: there is no edge frame of object {object_index}")
    return FeatureFrames(station_config, feature)[object_index]


#: How near the measured pose must come to a command for a move to be done: the simulated arm
#: reaches it exactly (to its IK tolerance), a real one to its repeatability.
SIM_ARRIVAL_TOLERANCE_M = 1e-7
ARM_ARRIVAL_TOLERANCE_M = 1e-4
ARM_ARRIVAL_TOLERANCE_RAD = np.radians(0.05)
#: The longest straight move of a collection: longer than any within the IRB 120's reach.
MAX_MOVE_MM = 1000.0


class _CollectionRig:
    """The station (simulated or real); the arm moved and read through its exported ports only, the
    sensor through the sensor contract alone (:class:`~pbts_drake.tactip.sensor_system.TactileSensorSystem`)."""

    def __init__(self, station_config: StationConfig):
        self.station = MakeStation(station_config)
        self.simulator = Simulator(self.station)
        self.context = self.simulator.get_mutable_context()
        self.command = self.station.GetInputPort("irb120.X_BS_command")
        self.measured = self.station.GetOutputPort("irb120.X_BS_measured")
        self.tactip = self.station.GetSensor()
        self.tactip_context = self.tactip.GetMyContextFromRoot(self.context)
        self.simulated_sensor = station_config.simulated_sensor
        driver = station_config.driver
        self.simulated_arm = isinstance(driver, Irb120SimDriver)
        self.h = driver.interpolation_period_sec if self.simulated_arm else driver.period_sec
        # A real arm's driver refuses long steps (a safety limit): long moves go in shorter ones.
        self.max_step = None if self.simulated_arm else (
            0.9e-3 * driver.safety.max_step_mm, np.radians(0.9 * driver.safety.max_step_deg))
        self._start = to_transform(station_config.start_pose)
        self.command.FixValue(self.context, self._start)
        self.simulator.Initialize()
        # A fully simulated station can start every sample from the same state (see reset).
        self._initial = self.context.Clone() if self.simulated_arm and self.simulated_sensor else None

    def reset(self) -> None:
        """Puts a simulated station back in its initial state (the arm at the start pose, time 0):
        a sample then depends on its own draws only, not on the joints (IK's starting point) that
        the previous sample left, so any split of the samples over stations gives the same data.
        A real rig cannot be reset: nothing happens."""
        if self._initial is None:
            return
        # The state alone: the parameters never change, and copying them would copy SceneGraph's
        # geometry (its renderer included).
        initial = self._initial
        self.context.SetTime(initial.get_time())
        if initial.num_continuous_states():
            self.context.SetContinuousState(initial.get_continuous_state_vector().CopyToVector())
        if initial.num_discrete_state_groups():
            self.context.SetDiscreteState(initial.get_discrete_state())
        for k in range(initial.num_abstract_states()):
            self.context.get_mutable_abstract_state(k).SetFrom(initial.get_abstract_state(k))
        self.command.FixValue(self.context, self._start)
        self.simulator.Initialize()

    def close(self) -> None:
        """Closes the arm's link and releases the sensor (:meth:`~pbts_drake.station.make_station.Station.Close`)."""
        self.station.Close()

    def _arrived(self, X_BS: RigidTransform) -> bool:
        X = self.measured.Eval(self.context)
        if self.simulated_arm:
            return X.IsNearlyEqualTo(X_BS, SIM_ARRIVAL_TOLERANCE_M)
        angle = (X.rotation().inverse() @ X_BS.rotation()).ToAngleAxis().angle()
        return (np.linalg.norm(X.translation() - X_BS.translation()) <= ARM_ARRIVAL_TOLERANCE_M
                and angle <= ARM_ARRIVAL_TOLERANCE_RAD)

    def move(self, X_BS: RigidTransform, max_seconds: float = 10.0) -> None:
        """Commands a MoveL and waits until the arm is there (in steps within a real driver's limits).

        A move longer than ``MAX_MOVE_MM`` is refused before it starts."""
        X_from = self.measured_pose()
        distance = np.linalg.norm(X_BS.translation() - X_from.translation())
        if distance * 1e3 > MAX_MOVE_MM:
            raise ValueError(f"a collection move of {distance * 1e3:.0f} mm to {from_transform(X_BS).round(1)} is longer "
                             f"than the limit of {MAX_MOVE_MM:g} mm: is the stimulus's pose (--object-pose) right?")
        if self.max_step is not None:
            angle = (X_from.rotation().inverse() @ X_BS.rotation()).ToAngleAxis().angle()
            n = int(np.ceil(max(distance / self.max_step[0], angle / self.max_step[1])))
            q0, q1 = X_from.rotation().ToQuaternion(), X_BS.rotation().ToQuaternion()
            for k in range(1, n):
                s = k / n
                self._move(RigidTransform(q0.slerp(s, q1), (1 - s) * X_from.translation() + s * X_BS.translation()),
                           max_seconds)
        self._move(X_BS, max_seconds)

    def _move(self, X_BS: RigidTransform, max_seconds: float) -> None:
        self.command.FixValue(self.context, X_BS)
        t_end = self.context.get_time() + max_seconds
        while True:
            self.simulator.AdvanceTo(self.context.get_time() + self.h)
            if self._arrived(X_BS):
                return
            if self.context.get_time() > t_end:
                raise RuntimeError(f"the arm did not reach {from_transform(X_BS).round(2)} within {max_seconds} s")

    def measured_pose(self) -> RigidTransform:
        return RigidTransform(self.measured.Eval(self.context))

    def frame(self, draw: bool, noise_key: Optional[int] = None) -> SensorFrame:
        """Takes a frame now (``draw=False``: none, the simulated skin's state advances alone)."""
        return self.tactip.CaptureFrame(self.tactip_context, draw=draw, noise_key=noise_key)

    def relax(self) -> None:
        """Lets the simulated skin come fully to rest (out of contact). A frame out of contact
        leaves e^-10 of the shear, which would carry one sample's history into the next (and a
        resumed run's first sample would differ from the uninterrupted run's by that much)."""
        self.tactip.RelaxSkin(self.tactip_context)

    def skin_values(self) -> list[float]:
        """The simulated skin's shear (mm) and twist (deg), or nothing for a real sensor."""
        shear = self.tactip.GetSkinShear(self.tactip_context)
        if shear is None:
            return []
        return [shear[0] * 1e3, shear[1] * 1e3, np.degrees(shear[2])]


def _meta(feature: str, samples: int, seed: int, displacement: bool, station_config: StationConfig) -> dict:
    return {
        "feature": feature,
        "components": list(PREDICTED_COMPONENTS[feature]),
        "samples": samples,
        "seed": seed,
        "label_ranges": LABEL_RANGES[feature],
        "displacement_ranges": DISPLACEMENT_RANGES if displacement else NO_DISPLACEMENT,
        "image_size": station_config.sensor.image_processing.size,
        "sensor": _sensor_meta(station_config),
        "arm": type(station_config.driver).__name__,
        "object": station_config.objects[0].file,
        "object_pose": list(station_config.objects[0].pose),
        "version": f"pbts-drake {pbts_drake.__version__}, dataset {DATASET_VERSION}",
        "dataset_version": DATASET_VERSION,
    } | ({"objects": [o.file for o in station_config.objects]} if feature == "surface" and len(station_config.objects) > 1
         else {})


def _sensor_meta(station_config: StationConfig) -> dict:
    """The sensor's parameters (a camera's source is where it was, not what it is: left out)."""
    sensor = dataclasses.asdict(station_config.sensor)
    if not station_config.simulated_sensor:
        sensor = {"type": "TactipCamera"} | {k: v for k, v in sensor.items() if k != "source"}
    return sensor


def _comparable(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k not in ("samples", "version", "feature_frames")}


def _frame_record(X_BF: RigidTransform) -> list[float]:
    """A feature frame as meta.json records it: X_BF as a paper 6-vector (mm, deg)."""
    return [round(float(v), 6) + 0.0 for v in from_transform(X_BF)]


def _check_resumed_frames(previous: dict, frames: list[RigidTransform], out_dir: Path, columns: list[str],
                          job: CollectJob, station_config: StationConfig) -> None:
    """A collection resumes only into a folder whose labels are in the same feature frames: those
    its meta.json records or, in a folder written before frames were located on the geometry
    (none recorded), those in which its rows' measured poses give their labels."""
    recorded = previous.get("feature_frames")
    located = [_frame_record(X) for X in frames]
    if recorded is not None:
        if len(recorded) != len(located) or not np.allclose(recorded, located, atol=FRAME_RESUME_TOLERANCE):
            raise ValueError(f"{out_dir} holds labels in other feature frames ({recorded} against {located} "
                             "located on the stimulus now, mm and deg in B); use another --out")
        return
    labels = out_dir / "labels.csv"
    if not labels.exists():
        return
    with open(labels, newline="") as f:
        rows = [row for row in list(csv.reader(f))[1:] if len(row) == len(columns)]
    measured = [columns.index(c) for c in MEASURED_COLUMNS]
    for row in rows:
        try:  # (a row that is no sample's is refused by _check_resumed_rows, with what is wrong with it)
            index = int(row[0])
            label = np.array([float(v) for v in row[2:8]])
            pose = [float(row[k]) for k in measured]
        except ValueError:
            continue
        if not (np.all(np.isfinite(label)) and np.all(np.isfinite(pose))):
            continue
        X_BF = frames[_sample_object(job, station_config, index, job.variant(index), len(frames))]
        expected = from_transform(X_BF.inverse() @ to_transform(pose))
        if not np.allclose(label, expected, atol=FRAME_RESUME_TOLERANCE):
            raise ValueError(f"{out_dir} was collected with its labels in another feature frame than the one "
                             f"located on the stimulus's geometry (sample {index}: {np.round(label, 3).tolist()} "
                             f"against {np.round(expected, 3).tolist()}): an earlier version labelled in the "
                             "model frame; use another --out")


def _read_rows(out_dir: Path, columns: list[str]) -> list[list[str]]:
    """labels.csv's rows (none if it is missing); a header other than ``columns`` is refused."""
    labels = out_dir / "labels.csv"
    if not labels.exists():
        return []
    with open(labels, newline="") as f:
        rows = list(csv.reader(f))
    if rows and rows[0] != columns:
        raise ValueError(f"{labels} has another header than this collection's ({len(rows[0])} columns "
                         f"{','.join(rows[0][:3])},... against {len(columns)} {','.join(columns[:3])},...); "
                         "use another --out")
    return rows[1:]


def _written(out_dir: Path, row: list[str], columns: list[str]) -> bool:
    """Whether a row was written whole: all its fields, and its image (written before it) there."""
    return len(row) == len(columns) and (out_dir / row[1]).is_file()


def _completed(out_dir: Path, columns: list[str]) -> int:
    """How many samples a previous run wrote completely (rows whose image exists), unchecked."""
    rows = _read_rows(out_dir, columns)
    done = 0
    while done < len(rows) and _written(out_dir, rows[done], columns):
        done += 1
    return done


def _check_resumed_rows(out_dir: Path, columns: list[str], label_ranges: dict) -> tuple[int, int]:
    """The rows a resume keeps, checked: (complete rows, all rows). A run stopped mid-sample leaves
    at most a tail of incomplete rows (a row short of fields, or whose image is missing), which
    the resume takes again; a kept row must be sample k on line k + 2 with its image
    ``images/{k:06d}.png`` a file (not a link), every number finite and the label within
    ``label_ranges`` (:func:`~pbts_drake.posenet.dataset.label_range_error`). Anything else is
    refused with a ValueError naming the file, the line and the sample: appending to it would
    make a dataset that training refuses, or trains on wrong labels."""
    labels = out_dir / "labels.csv"
    rows = _read_rows(out_dir, columns)
    if not rows:
        return 0, 0
    from pbts_drake.posenet.dataset import image_filename, label_range_error

    done = _completed(out_dir, columns)
    fix = (f"the collection in {out_dir} cannot be resumed over it: fix or remove that row (and those after it), "
           "or use another --out")
    if any(_written(out_dir, row, columns) for row in rows[done + 1:]):
        row = rows[done]
        problem = (f"it has {len(row)} fields, not {len(columns)}" if len(row) != len(columns)
                   else f"its image {out_dir / row[1]} is missing")
        raise ValueError(f"{labels} line {done + 2} (sample {row[0] if row else '?'}): {problem}, but later rows "
                         f"are complete; {fix}")
    for k, row in enumerate(rows[:done]):
        where = f"{labels} line {k + 2} (sample {row[0]})"
        if row[0] != str(k) or row[1] != image_filename(k):
            raise ValueError(f"{where}: sample {k} with the image {image_filename(k)} was due there, not "
                             f"{row[0]!r} with {row[1]!r}; {fix}")
        if (out_dir / row[1]).is_symlink():
            raise ValueError(f"{where}: its image {out_dir / row[1]} is a symbolic link, not a file written by "
                             f"the collection; {fix}")
        try:
            values = [float(v) for v in row[2:]]
        except ValueError as e:
            raise ValueError(f"{where}: {e}; {fix}") from None
        error = label_range_error(values[:6], label_ranges) or next(
            (f"{c} = {v} is not a finite number" for c, v in zip(columns[2:], values) if not np.isfinite(v)), None)
        if error is not None:
            raise ValueError(f"{where}: {error}; {fix}")
    return done, len(rows)


def _drop_tail(out_dir: Path, columns: list[str], done: int) -> None:
    """Rewrites labels.csv with its first ``done`` rows: the half-written tail dropped."""
    kept = io.StringIO()
    writer = csv.writer(kept)
    writer.writerow(columns)
    writer.writerows(_read_rows(out_dir, columns)[:done])
    WriteAtomically(out_dir / "labels.csv", kept.getvalue())


@dataclasses.dataclass(frozen=True)
class CollectJob:
    """What every worker of one collection needs to take any of its samples (picklable: the
    station as YAML)."""

    feature: str
    seed: int
    displacement: bool
    station_yaml: str
    randomisation: Optional[Randomisation] = None
    #: The located feature frames X_BF (each its 3x4 matrix, row by row), so that workers need not
    #: locate them again; empty: each worker locates them (:func:`FeatureFrames`).
    frames: tuple[tuple[float, ...], ...] = ()

    def station(self) -> StationConfig:
        return yaml_load_typed(schema=StationConfig, data=self.station_yaml)

    def feature_frames(self, station_config: StationConfig) -> list[RigidTransform]:
        """X_BF of the features samples are taken on (those located when the job was made)."""
        if not self.frames:
            return FeatureFrames(station_config, self.feature)
        return [RigidTransform(np.reshape(X, (3, 4))) for X in self.frames]

    def variant(self, index: int) -> SampleVariant:
        return self.randomisation.draw(self.seed, index) if self.randomisation is not None else SampleVariant()


def TakeSample(rig: _CollectionRig, job: CollectJob, station_config: StationConfig, frames: list[RigidTransform], index: int,
               variant: SampleVariant, mount_error: Optional[RigidTransform] = None) -> tuple[int, bytes, list[str]]:
    """The touch-slide-capture procedure of sample ``index``: its PNG and its labels.csv row.

    ``frames`` are the feature frames of the station's objects; ``mount_error`` (X_S_Strue, see
    :func:`~pbts_drake.apps.randomisation.MountError`) misplaces the sensor on the flange."""
    feature, seed = job.feature, job.seed
    label, shift = SamplePoses(feature, seed, index, job.displacement)
    X_BF = frames[_sample_object(job, station_config, index, variant, len(frames))]
    up = X_BF.rotation().col(2)
    X_SStrue = mount_error if mount_error is not None else RigidTransform()
    rig.reset()  # a simulated station: from its initial state

    def move(X_BS: RigidTransform) -> None:  # the arm at X_BS: the (nominally mounted) sensor where S really is
        rig.move(X_BS @ X_SStrue)

    X_BS_label = X_BF @ to_transform(label)
    X_BS_touch = X_BS_label @ to_transform(shift)
    move(RigidTransform(X_BS_touch.rotation(), X_BS_touch.translation() + LIFT_MM * 1e-3 * up))
    rig.relax()  # out of contact: the skin at rest
    move(X_BS_touch)
    rig.frame(draw=False)  # touch down: contact, no shear yet
    move(X_BS_label)  # slide in contact to the labelled pose
    frame = rig.frame(draw=True, noise_key=10_000_000 + index)
    X_BS_measured = rig.measured_pose() @ X_SStrue.inverse()  # what the arm measures
    if not frame.in_contact:  # possible far off the edge: kept, as the robot would
        logger.debug("sample %d: no contact at the labelled pose %s", index, label.round(2))
    measured_label = from_transform(X_BF.inverse() @ X_BS_measured)
    row = ([str(index), f"images/{index:06d}.png"] + [f"{v:.6f}" for v in measured_label] + [f"{v:.6f}" for v in shift]
           + [f"{v:.6f}" for v in rig.skin_values()] + [f"{v:.6f}" for v in from_transform(X_BS_measured)]
           + [f"{v:.6f}" for v in variant.values()])
    move(RigidTransform(X_BS_label.rotation(), X_BS_label.translation() + LIFT_MM * 1e-3 * up))
    return index, cv2.imencode(".png", frame.tactile_image)[1].tobytes(), row


def _sample_object(job: CollectJob, station_config: StationConfig, index: int, variant: SampleVariant, n_frames: int) -> int:
    """Which of the station's objects (feature frames) sample ``index`` is taken on."""
    if variant.curvature is not None:
        return _object_of_radius(station_config, variant.curvature)
    return SampleObject(job.seed, index, n_frames)


def _object_of_radius(station_config: StationConfig, radius: float) -> int:
    """The station's object of a randomised curvature: the disk (radius 0) or a shipped sphere."""
    file = "package://pbts_drake/objects/disk.sdf" if radius == 0 else SPHERE_FILES[radius]
    for i, spec in enumerate(station_config.objects):
        if spec.file == file:
            return i
    raise ValueError(f"the collection station has no object {file} for the curvature radius {radius:g} mm")


def _write(results, out_dir: Path, columns: list[str], start: int, samples: int, feature: str, progress: bool,
           stop: StopRequest) -> None:
    """Appends the samples (in index order) to labels.csv, each image written before its row; a
    stop request ends it between samples."""
    labels_path = out_dir / "labels.csv"
    if not labels_path.exists() or start == 0:
        header = io.StringIO()
        csv.writer(header).writerow(columns)
        WriteAtomically(labels_path, header.getvalue())
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(desc=f"collect {feature}", unit="sample", initial=start, total=samples)
    expected = start
    try:
        with OpenForAppend(labels_path) as f:
            rows = LineWriter(f, labels_path)  # a full disk cuts no row in half
            for index, png, row in results:
                if index != expected:
                    raise RuntimeError(f"collection: sample {index} arrived where {expected} was due")
                ReplaceFile(out_dir / row[1], png)
                rows.WriteRow(row)
                expected += 1
                if bar is not None:
                    bar.update()
                if stop.signal is not None:
                    break
    finally:
        if bar is not None:
            bar.close()


def Collect(feature: str, samples: int, seed: int, out_dir: Path, *, displacement: bool = True,
            station: Optional[StationConfig] = None, progress: bool = True, curved: bool = False,
            workers: Optional[int] = None, ray: Optional[str] = None,
            randomise: "Randomisation | str | None" = None) -> dict:
    """Collects (or resumes collecting) ``samples`` labelled tactile images into ``out_dir``.

    ``station`` is the bench (default :func:`CollectionStation`). Surface samples are spread at
    random over its objects (each in the frame located on its geometry, :func:`FeatureFrames`,
    which refuses a stimulus it cannot locate before anything starts); ``curved`` uses
    :func:`CollectionStation` with the curved objects. ``workers`` local processes (or, ``ray``, a
    Ray cluster's actors: ``"local"`` starts one, else its address) each take a share of the
    samples on a station of their own; the data are the same bytes for any split. ``randomise``
    draws sensor, mount and object parameters per sample (see
    :mod:`~pbts_drake.apps.randomisation`)."""
    SetComputeThreads(torch_threads=None)
    if feature not in LABEL_RANGES:
        raise ValueError(f"unknown feature {feature!r}; expected 'surface' or 'edge'")
    if samples < 1:
        raise ValueError(f"--samples must be positive, got {samples}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"--workers must be a positive integer, got {workers!r}")
    if station is not None and curved:
        raise ValueError("Collect: give either a station or curved=True, not both")
    randomisation = ParseRandomisation(randomise) if isinstance(randomise, str) else randomise
    if randomisation is not None and not randomisation.enabled:
        randomisation = None
    if randomisation is not None and randomisation.curvature is not None:
        if feature != "surface":
            raise ValueError("curvature randomisation is for the surface feature (the edge data are the disk's rim)")
        if station is not None:
            raise ValueError("curvature randomisation uses the collection station's disk and spheres: "
                             "give no station (--object) with it")
        curved = True
    station = copy.deepcopy(station) if station is not None else CollectionStation(feature, curved)
    simulated = station.simulated_sensor and isinstance(station.driver, Irb120SimDriver)
    if not simulated and ((workers or 1) > 1 or ray is not None):
        raise ValueError("--workers and --ray are for a simulated station: a real rig is one arm and one sensor")
    if not simulated and randomisation is not None:
        raise ValueError("--randomise is for a simulated station: a real sensor's parameters cannot be drawn")
    if randomisation is not None and randomisation.mounting is not None and (
            any(station.mount.mounting_offset) or any(station.mount.tcp_calibration)):
        raise ValueError("mounting randomisation draws the sensor's mounting error: the station's mount must be "
                         "nominal (mounting_offset and tcp_calibration zero)")
    frames = FeatureFrames(station, feature)  # a stimulus it cannot locate is refused before anything starts
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = _meta(feature, samples, seed, displacement, station) | (
        {"randomisation": randomisation.meta()} if randomisation is not None else {}) | {
        "feature_frames": [_frame_record(X) for X in frames]}
    columns = LabelColumns(station.simulated_sensor, randomisation)
    job = CollectJob(feature, seed, displacement, yaml_dump_typed(station), randomisation,
                     tuple(tuple(float(v) for v in X.GetAsMatrix34().ravel()) for X in frames))
    meta_path = out_dir / "meta.json"
    if meta_path.exists():
        try:
            previous = json.loads(meta_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"cannot read {meta_path}: {e}; use another --out") from None
        if not isinstance(previous, dict) or _comparable(previous) != _comparable(json.loads(json.dumps(meta))):
            version = previous.get("dataset_version", "1") if isinstance(previous, dict) else "?"
            raise ValueError(f"{out_dir} holds a different collection (feature, seed, ranges, sensor or dataset "
                             f"version {version} against {DATASET_VERSION} differ); use another --out")
        _check_resumed_frames(previous, frames, out_dir, columns, job, station)
    elif (out_dir / "labels.csv").exists():
        raise ValueError(f"{out_dir} holds a labels.csv but no meta.json: not a collection this command can "
                         "resume; use another --out")
    start, rows = _check_resumed_rows(out_dir, columns, meta["label_ranges"])
    if start > samples:  # meta.json must say what the folder holds: refused, nothing changed
        raise ValueError(f"{out_dir} already holds {start} samples, more than --samples {samples}: give "
                         f"--samples {start} or more (to keep them, or add to them), or use another --out")
    if start < rows:
        logger.info("%s: dropping %d half-written rows after sample %d", out_dir, rows - start, start - 1)
        _drop_tail(out_dir, columns, start)
    MakeSubfolder(out_dir, "images")  # (a link there refused: its target's files would be replaced)
    WriteAtomically(meta_path, json.dumps(meta, indent=2))
    if start >= samples:
        logger.info("%s already holds %d samples", out_dir, start)
        return meta
    if start:
        logger.info("resuming %s at sample %d of %d", out_dir, start, samples)
    from pbts_drake.apps.collect_workers import TakeSamples, WorkerFailed

    def kept() -> str:
        return f"{_completed(out_dir, columns)} of {samples} samples in {out_dir}; the same command resumes it"

    stop = StopRequest()
    try:
        with stop:
            results = TakeSamples(job, range(start, samples), workers=workers, ray=ray, stop=stop)
            try:
                _write(results, out_dir, columns, start, samples, feature, progress, stop)
            finally:
                results.close()  # ends the workers
    except WorkerFailed as e:
        raise WorkerFailed(f"{e}: the collection stopped with {kept()}") from None
    except KeyboardInterrupt as e:  # a second signal (or Ctrl-C outside a StopRequest): stopped at once
        received = e.signal if isinstance(e, StopNow) else stop.signal or signal.SIGINT
        raise Interrupted(received, f"the collection was stopped at once ({received.name}) with {kept()}") from None
    except BaseException:
        logger.error("collection stopped with %s", kept())
        raise
    if stop.signal is not None:
        raise Interrupted(stop.signal, f"the collection was interrupted ({stop.signal.name}) with {kept()}")
    return meta
