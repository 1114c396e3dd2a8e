"""Typed scenarios, loaded from YAML with Drake's ``yaml_load_typed``.

A scenario has two parts:

- ``station`` (:class:`StationConfig`): what is on the bench: the objects, the TacTip on its mount
  and which sensor (``!SimTactip`` or ``!TactipCamera``), the arm driver (``!Irb120SimDriver``,
  ``!Irb120RapidDriver``, ``!Irb120LcmDriver``), the start pose, the plant and the LCM buses;
  ``MakeStation`` reads this part alone;
- ``experiment`` (:class:`Experiment`): what is done with it: the feature and its reference and
  gains, the estimator, the control period, the number of steps and what is recorded.

Poses in a scenario are the paper's 6-vectors (mm, deg). A scenario file may hold one scenario or
a mapping of named scenarios (``LoadScenario(filename=..., scenario_name=...)``).
"""

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.lcm import DrakeLcmParams
from pydrake.multibody.plant import MultibodyPlantConfig

from pbts_drake.features import FeatureConfig, resolve_feature
from pbts_drake.learning import as_mirror_average
from pbts_drake.pose import as_pose6
from pbts_drake.sensor.config import SimTactip, TactipCamera

DEFAULT_JOINT_GUESS_DEG = [0.0, 10.0, 20.0, 0.0, 60.0, 0.0]
DEFAULT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"


def _positive(where: str, names, config) -> None:
    """Raises ValueError naming the first of ``names`` that is not a finite positive number."""
    for name in names:
        value = getattr(config, name)
        if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
            raise ValueError(f"scenario: {where}.{name} must be a finite positive number, got {value!r}")


def _finite_vector(where: str, values, size: int) -> None:
    if len(values) != size or not np.all(np.isfinite(np.asarray(values, dtype=float))):
        raise ValueError(f"scenario: {where} needs {size} finite values, got {list(values)}")


@dataclass
class ObjectSpec:
    """An object to touch: an SDF file (path or package:// URI) holding one model, posed in B."""

    file: str = "package://pbts_drake/objects/sphere.sdf"
    pose: list[float] = field(default_factory=lambda: [375.0, 0.0, 60.0, 0.0, 0.0, 0.0])


@dataclass
class SensorMount:
    """The TacTip's body on the flange: its model and an optional mounting offset (mm, deg) on tool0.

    The same for the simulated and the real sensor: the kinematics of the sensor frame S use it."""

    file: str = "package://pbts_drake/tactip/tactip.sdf"
    mounting_offset: list[float] = field(default_factory=lambda: [0.0] * 6)


@dataclass
class Irb120SimDriver:
    """Simulated IRC5: straight-line Cartesian moves at a set TCP speed, via inverse kinematics.

    ``mode`` is ``kinematic`` (joints follow the IK solution exactly) or ``dynamic`` (a discrete
    MultibodyPlant, ``StationConfig.plant_config``, with position-controlled joints tracks it).
    """

    mode: str = "kinematic"
    tcp_speed_mm_s: float = 100.0
    angular_speed_deg_s: float = 100.0
    interpolation_period_sec: float = 0.02
    joint_stiffness: float = 1.0e6  # N m / rad, dynamic mode
    joint_damping: float = 2.0e3  # N m s / rad, dynamic mode
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))


@dataclass
class Irb120RapidDriver:
    """A real (or emulated) IRB 120 behind its RAPID socket server.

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
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))


@dataclass
class Irb120LcmDriver:
    """The IRB 120 over LCM: joint commands on ``command_channel`` (lcmt_iiwa_command), status on
    ``status_channel`` (lcmt_iiwa_status), on the station's LCM bus ``lcm_bus``; see
    hardware/lcm_driver.py."""

    lcm_bus: str = "default"
    period_sec: float = 0.01
    max_step_mm: float = 10.0
    max_step_deg: float = 10.0
    max_joint_step_deg: float = 15.0
    command_channel: str = "IRB120_COMMAND"
    status_channel: str = "IRB120_STATUS"
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))


ArmDriver = Union[Irb120SimDriver, Irb120RapidDriver, Irb120LcmDriver]
TactipConfig = Union[SimTactip, TactipCamera]


@dataclass
class StationConfig:
    """The station's part of a scenario: everything ``MakeStation`` builds (see module docstring).

    Defaults: the paper's sphere (150 mm radius, apex 210 mm above the base), the simulated TacTip
    and arm, the sensor starting on the apex 3 mm deep."""

    objects: list[ObjectSpec] = field(default_factory=lambda: [ObjectSpec()])
    mount: SensorMount = field(default_factory=SensorMount)
    sensor: TactipConfig = field(default_factory=SimTactip)
    driver: ArmDriver = field(default_factory=Irb120SimDriver)
    start_pose: list[float] = field(default_factory=lambda: [375.0, 0.0, 207.0, 0.0, 0.0, 0.0])
    plant_config: MultibodyPlantConfig = field(default_factory=MultibodyPlantConfig)  # the dynamic sim arm
    lcm_buses: dict[str, DrakeLcmParams] = field(
        default_factory=lambda: {"default": DrakeLcmParams(lcm_url=DEFAULT_LCM_URL)})

    def validate(self) -> "StationConfig":
        """Raises ValueError naming the first malformed field; returns self."""
        poses = [("station.start_pose", self.start_pose), ("station.mount.mounting_offset", self.mount.mounting_offset)]
        poses += [(f"station.objects[{i}].pose", obj.pose) for i, obj in enumerate(self.objects)]
        for name, pose in poses:
            try:
                as_pose6(pose)
            except ValueError as e:
                raise ValueError(f"scenario: {name}: {e}") from None
        try:
            self.sensor.validate()
        except ValueError as e:
            raise ValueError(f"scenario: station.sensor: {e}") from None
        _positive("station.plant_config", ["time_step"], self.plant_config)
        d = self.driver
        _finite_vector("station.driver.initial_joint_guess_deg", d.initial_joint_guess_deg, 6)
        if isinstance(d, Irb120LcmDriver):
            _positive("station.driver", ["period_sec", "max_step_mm", "max_step_deg", "max_joint_step_deg"], d)
            if d.lcm_bus not in self.lcm_buses:
                raise ValueError(f"scenario: station.driver.lcm_bus {d.lcm_bus!r} is not among station.lcm_buses "
                                 f"{sorted(self.lcm_buses)}")
        elif isinstance(d, Irb120RapidDriver):
            _positive("station.driver", ["period_sec", "tcp_speed_mm_s", "angular_speed_deg_s", "max_step_mm",
                                         "max_step_deg", "connect_timeout_sec", "reply_timeout_sec",
                                         "move_timeout_sec"], d)
            _finite_vector("station.driver.workspace_min_mm", d.workspace_min_mm, 3)
            _finite_vector("station.driver.workspace_max_mm", d.workspace_max_mm, 3)
            if any(lo >= hi for lo, hi in zip(d.workspace_min_mm, d.workspace_max_mm)):
                raise ValueError("scenario: station.driver.workspace_min_mm must be below workspace_max_mm")
            if not 0 < d.port < 65536:
                raise ValueError(f"scenario: station.driver.port must be a TCP port, got {d.port}")
        else:
            if d.mode not in ("kinematic", "dynamic"):
                raise ValueError(f"scenario: station.driver.mode must be 'kinematic' or 'dynamic', got {d.mode!r}")
            _positive("station.driver", ["tcp_speed_mm_s", "angular_speed_deg_s", "interpolation_period_sec",
                                         "joint_stiffness", "joint_damping"], d)
        return self

    def __eq__(self, other) -> bool:  # Drake's config types (plant_config, lcm_buses) have no __eq__
        return isinstance(other, StationConfig) and yaml_dump_typed(self) == yaml_dump_typed(other)

    @property
    def simulated_sensor(self) -> bool:
        return isinstance(self.sensor, SimTactip)

    @property
    def simulated_arm(self) -> bool:
        return isinstance(self.driver, Irb120SimDriver)


@dataclass
class Experiment:
    """The experiment's part of a scenario: the servo task and what is recorded.

    Defaults: the paper's sphere experiment with the oracle estimator."""

    feature: FeatureConfig = field(default_factory=FeatureConfig)
    control_period_sec: float = 0.1
    steps: int = 80
    estimator: str = "oracle"  # or "posenet"
    model: Optional[str] = None  # PoseNet model folder (default: the shipped models/<feature>)
    # PoseNet test-time mirroring: false (one image), "pair" (the image and its mirror through all the
    # feature's mirrors), true (every mirror); default "pair" for a network trained with mirrors
    mirror_average: Optional[Union[bool, str]] = None
    estimator_threads: int = 1  # PoseNet intra-op threads on a CPU
    seed: int = 0
    edge_probe_depth_mm: Optional[float] = None
    record_contact_force: bool = True  # fill trajectory.csv's force_n (about 1 ms per step)
    lcm_url: Optional[str] = None  # publish TACTIP_IMAGE, PBTS_X_FS_ESTIMATED, PBTS_X_BS_COMMAND here

    def validate(self) -> "Experiment":
        """Raises ValueError naming the first malformed field; returns self."""
        try:
            resolve_feature(self.feature)
        except ValueError as e:
            raise ValueError(f"scenario: experiment.feature: {e}") from None
        _positive("experiment", ["control_period_sec"], self)
        if self.edge_probe_depth_mm is not None:
            _positive("experiment", ["edge_probe_depth_mm"], self)
        if not isinstance(self.steps, int) or self.steps < 0:
            raise ValueError(f"scenario: experiment.steps must be an integer >= 0, got {self.steps!r}")
        if not isinstance(self.estimator_threads, int) or self.estimator_threads < 1:
            raise ValueError("scenario: experiment.estimator_threads must be a positive integer, "
                             f"got {self.estimator_threads!r}")
        try:
            as_mirror_average(self.mirror_average)
        except ValueError as e:
            raise ValueError(f"scenario: experiment.{e}") from None
        if self.estimator not in ("oracle", "posenet"):
            raise ValueError(f"scenario: experiment.estimator {self.estimator!r} is unknown "
                             "(expected 'oracle' or 'posenet')")
        return self


@dataclass
class Scenario:
    """Everything one servo run needs: the station and the experiment (see module docstring)."""

    station: StationConfig = field(default_factory=StationConfig)
    experiment: Experiment = field(default_factory=Experiment)

    def validate(self) -> "Scenario":
        """Raises ValueError naming the first malformed field; returns self."""
        self.station.validate()
        self.experiment.validate()
        if not self.station.objects and self.station.simulated_sensor:
            raise ValueError("scenario: station.objects: the simulated TacTip needs at least one object")
        if self.experiment.estimator == "oracle" and not self.station.objects:
            raise ValueError("scenario: the oracle estimator reads the ground truth, which needs an object "
                             "(station.objects)")
        if not self.station.simulated_sensor and self.experiment.estimator == "oracle":
            raise ValueError("scenario: a real TacTip (!TactipCamera) needs the learned estimator "
                             "(experiment.estimator: posenet)")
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
