"""Typed scenarios, loaded from YAML with Drake's ``yaml_load_typed``.

Poses in a scenario are the paper's 6-vectors (mm, deg). A scenario file may hold one scenario or
a mapping of named scenarios (``LoadScenario(filename=..., scenario_name=...)``).
"""


import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
import yaml
from pydrake.common.yaml import yaml_load_typed

from pbts_drake.features import FeatureConfig, resolve_feature
from pbts_drake.learning import as_mirror_average
from pbts_drake.pose import as_pose6
from pbts_drake.sensor.config import TactipSensorConfig


@dataclass
class ObjectSpec:
    """An object to touch: an SDF file (path or package:// URI) holding one model, posed in B."""

    file: str = "package://pbts_drake/objects/sphere.sdf"
    pose: list[float] = field(default_factory=lambda: [375.0, 0.0, 60.0, 0.0, 0.0, 0.0])


@dataclass
class SensorMount:
    """The TacTip on the flange: its model, an optional mounting offset (mm, deg) on tool0, and
    the simulated sensor's parameters."""

    file: str = "package://pbts_drake/tactip/tactip.sdf"
    mounting_offset: list[float] = field(default_factory=lambda: [0.0] * 6)
    tactip: TactipSensorConfig = field(default_factory=TactipSensorConfig)


@dataclass
class Irb120SimDriver:
    """Simulated IRC5: straight-line Cartesian moves at a set TCP speed, via inverse kinematics.

    ``mode`` is ``kinematic`` (joints follow the IK solution exactly) or ``dynamic`` (a discrete
    MultibodyPlant with position-controlled joints tracks it).
    """

    mode: str = "kinematic"
    tcp_speed_mm_s: float = 100.0
    angular_speed_deg_s: float = 100.0
    interpolation_period_sec: float = 0.02
    plant_time_step_sec: float = 0.001
    joint_stiffness: float = 1.0e6  # N m / rad, dynamic mode
    joint_damping: float = 2.0e3  # N m s / rad, dynamic mode
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: [0.0, 10.0, 20.0, 0.0, 60.0, 0.0])


@dataclass
class Irb120RapidDriver:
    """A real (or emulated) IRB 120 behind its RAPID socket server (YAML tag ``!Irb120RapidDriver``).

    Safety limits are checked before anything is sent: the commanded sensor pose must lie in the
    workspace box (mm, in B), move at most ``max_step_mm`` / ``max_step_deg`` per command, and be
    reachable within the joint limits.
    """

    host: str = "127.0.0.1"
    port: int = 5000
    period_sec: float = 0.02  # how often the driver looks for a new command
    tcp_speed_mm_s: float = 100.0
    angular_speed_deg_s: float = 100.0
    workspace_min_mm: list[float] = field(default_factory=lambda: [150.0, -300.0, 80.0])
    workspace_max_mm: list[float] = field(default_factory=lambda: [560.0, 300.0, 450.0])
    max_step_mm: float = 10.0
    max_step_deg: float = 10.0
    connect_timeout_sec: float = 3.0
    reply_timeout_sec: float = 2.0
    move_timeout_sec: float = 10.0
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: [0.0, 10.0, 20.0, 0.0, 60.0, 0.0])


@dataclass
class Irb120LcmDriver:
    """The IRB 120 over LCM (YAML tag ``!Irb120LcmDriver``): joint commands on IRB120_COMMAND
    (lcmt_iiwa_command), status on IRB120_STATUS (lcmt_iiwa_status); see hardware/lcm_driver.py."""

    lcm_url: str = "udpm://239.255.76.67:7667?ttl=0"
    period_sec: float = 0.01
    max_step_mm: float = 10.0
    max_step_deg: float = 10.0
    max_joint_step_deg: float = 15.0
    command_channel: str = "IRB120_COMMAND"
    status_channel: str = "IRB120_STATUS"


@dataclass
class Scenario:
    """Everything one servo run needs.

    Defaults: the paper's sphere experiment (150 mm-radius sphere, apex 210 mm above the base, the
    sensor starting on the apex 3 mm deep). Poses are paper 6-vectors (mm, deg) in B.
    """

    objects: list[ObjectSpec] = field(default_factory=lambda: [ObjectSpec()])
    sensor: SensorMount = field(default_factory=SensorMount)
    driver: Union[Irb120SimDriver, Irb120RapidDriver, Irb120LcmDriver] = field(default_factory=Irb120SimDriver)
    feature: FeatureConfig = field(default_factory=FeatureConfig)
    start_pose: list[float] = field(default_factory=lambda: [375.0, 0.0, 207.0, 0.0, 0.0, 0.0])
    control_period_sec: float = 0.1
    steps: int = 80
    estimator: str = "oracle"  # or "posenet"
    model: Optional[str] = None  # PoseNet model folder (default: the shipped models/<feature>)
    # PoseNet test-time mirroring: false (one image), "pair" (the image and its mirror through all the
    # feature's mirrors), true (every mirror); default "pair" for a network trained with mirrors
    mirror_average: Optional[Union[bool, str]] = None
    estimator_threads: int = 1  # PoseNet intra-op threads on a CPU (more help only on idle physical cores)
    seed: int = 0
    edge_probe_depth_mm: Optional[float] = None
    record_contact_force: bool = True  # fill trajectory.csv's force_n (about 1 ms per step)
    lcm_url: Optional[str] = None  # publish TACTIP_IMAGE, PBTS_X_FS_ESTIMATED, PBTS_X_BS_COMMAND here

    def validate(self) -> "Scenario":
        """Raises ValueError naming the first malformed field; returns self."""
        poses = [("start_pose", self.start_pose), ("sensor.mounting_offset", self.sensor.mounting_offset)]
        poses += [(f"objects[{i}].pose", obj.pose) for i, obj in enumerate(self.objects)]
        for name, pose in poses:
            try:
                as_pose6(pose)
            except ValueError as e:
                raise ValueError(f"scenario: {name}: {e}") from None
        try:
            resolve_feature(self.feature)
        except ValueError as e:
            raise ValueError(f"scenario: feature: {e}") from None
        try:
            self.sensor.tactip.validate()
        except ValueError as e:
            raise ValueError(f"scenario: {e}") from None
        if not self.objects:
            raise ValueError("scenario: objects: at least one object is needed")
        if not self.control_period_sec > 0 or not np.isfinite(self.control_period_sec):
            raise ValueError(f"scenario: control_period_sec must be positive, got {self.control_period_sec}")
        if self.edge_probe_depth_mm is not None and not self.edge_probe_depth_mm > 0:
            raise ValueError(f"scenario: edge_probe_depth_mm must be positive, got {self.edge_probe_depth_mm}")
        if self.steps < 0:
            raise ValueError(f"scenario: steps must be >= 0, got {self.steps}")
        if not isinstance(self.estimator_threads, int) or self.estimator_threads < 1:
            raise ValueError(f"scenario: estimator_threads must be a positive integer, got {self.estimator_threads!r}")
        try:
            as_mirror_average(self.mirror_average)
        except ValueError as e:
            raise ValueError(f"scenario: {e}") from None
        if self.estimator not in ("oracle", "posenet"):
            raise ValueError(f"scenario: estimator {self.estimator!r} is unknown (expected 'oracle' or 'posenet')")
        d = self.driver
        if isinstance(d, Irb120LcmDriver):
            for name in ("period_sec", "max_step_mm", "max_step_deg", "max_joint_step_deg"):
                if not getattr(d, name) > 0:
                    raise ValueError(f"scenario: driver.{name} must be positive, got {getattr(d, name)}")
            return self
        if isinstance(d, Irb120RapidDriver):
            for name in ("period_sec", "tcp_speed_mm_s", "angular_speed_deg_s", "max_step_mm", "max_step_deg",
                         "connect_timeout_sec", "reply_timeout_sec", "move_timeout_sec"):
                if not getattr(d, name) > 0:
                    raise ValueError(f"scenario: driver.{name} must be positive, got {getattr(d, name)}")
            if len(d.workspace_min_mm) != 3 or len(d.workspace_max_mm) != 3 or any(
                    lo >= hi for lo, hi in zip(d.workspace_min_mm, d.workspace_max_mm)):
                raise ValueError("scenario: driver.workspace_min_mm/max_mm must be 3 values each, min < max")
            if not 0 < d.port < 65536:
                raise ValueError(f"scenario: driver.port must be a TCP port, got {d.port}")
            return self
        if d.mode not in ("kinematic", "dynamic"):
            raise ValueError(f"scenario: driver.mode must be 'kinematic' or 'dynamic', got {d.mode!r}")
        for name in ("tcp_speed_mm_s", "angular_speed_deg_s", "interpolation_period_sec", "plant_time_step_sec",
                     "joint_stiffness", "joint_damping"):
            if not getattr(d, name) > 0 or not np.isfinite(getattr(d, name)):
                raise ValueError(f"scenario: driver.{name} must be positive, got {getattr(d, name)}")
        if len(d.initial_joint_guess_deg) != 6:
            raise ValueError("scenario: driver.initial_joint_guess_deg needs 6 joint angles")
        return self


def LoadScenario(*, filename: "str | Path | None" = None, data: "str | None" = None,
                 scenario_name: "str | None" = None) -> Scenario:
    """Loads a :class:`Scenario` from a YAML file or string, optionally a named child of it."""
    if (filename is None) == (data is None):
        raise ValueError("LoadScenario needs exactly one of filename= or data=")
    source = f"file {filename}" if filename is not None else "YAML text"
    if filename is not None and not Path(filename).is_file():
        raise ValueError(f"scenario file {filename} does not exist")
    if data is not None and not data.strip():
        raise ValueError("the scenario YAML text is empty")
    try:
        kwargs = dict(schema=Scenario, child_name=scenario_name, defaults=Scenario())
        if filename is not None:
            scenario = yaml_load_typed(filename=str(filename), **kwargs)
        else:
            scenario = yaml_load_typed(data=data, **kwargs)
    except (RuntimeError, KeyError, TypeError, ValueError, AssertionError, yaml.YAMLError) as e:
        where = f" (scenario {scenario_name!r})" if scenario_name else ""
        detail = str(e) or type(e).__name__
        if isinstance(e, KeyError) and scenario_name:
            detail = f"no scenario named {scenario_name!r}"
        raise ValueError(f"malformed scenario in {source}{where}: {detail}") from None
    return scenario.validate()


def replace(scenario: Scenario, **changes) -> Scenario:
    """A copy of ``scenario`` with fields replaced (validated)."""
    return dataclasses.replace(scenario, **changes).validate()
