"""Typed scenarios, loaded from YAML with Drake's ``yaml_load_typed``.

A scenario has two parts:

- ``station`` (:class:`StationConfig`): what is on the bench: the objects, the TacTip on its mount
  and which sensor (``!SimTactip`` or ``!TactipCamera``), the arm driver (``!Irb120SimDriver``,
  ``!Irb120RapidDriver``, ``!Irb120LcmDriver``), the start pose, the plant and the LCM buses;
  ``MakeStation`` reads this part alone (station/config.py);
- ``experiment`` (:class:`Experiment`): what is done with it: the feature and its reference and
  gains, the estimator, the control period, the number of steps and what is recorded.

Poses in a scenario are the paper's 6-vectors (mm, deg). A scenario file may hold one scenario or
a mapping of named scenarios (``LoadScenario(filename=..., scenario_name=...)``).

Validation: ``StationConfig.validate`` and ``Experiment.validate`` first walk their whole tree
(dataclass fields, the ``__fields__`` of Drake's config structs, lists, dicts) and refuse any value
not of its declared type and any non-finite number; then each config type's ``validate`` checks
its own ranges and choices. Every ValueError starts with ``scenario:`` and the field's dotted path,
e.g. ``scenario: station.plant_config.penetration_allowance must be finite, got nan``.
"""

import copy
import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

import numpy as np
import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.visualization import VisualizationConfig

from pbts_drake.core.config_checks import FieldTypesChanged, RefuseDuplicateKeys, check_typed, positive, require, within
from pbts_drake.core.features import FeatureConfig, resolve_feature
from pbts_drake.core.paths import ResolveNetworkFolder
from pbts_drake.posenet import as_mirror_average
from pbts_drake.station.config import Irb120EgmDriver, Irb120SimDriver, StationConfig
from pbts_drake.tactip.config import PERIOD_RANGE_SEC, CheckPeriods, TactipCamera


@dataclass
class FeatureSwitchConfig:
    """Explore with ``experiment.feature`` (the surface, along its reference's invariant x and y)
    until the edge detector sees an edge, then servo on ``to`` (the edge).

    The exploration must head within 45 deg of the sensor's x-axis (r_x > |r_y|): the edge model
    reads the sensor's yaw to the edge within +-45 deg of meeting it head-on."""

    to: FeatureConfig = field(default_factory=lambda: FeatureConfig(name="edge"))
    model: Optional[str] = None  # the PoseNet of ``to`` (default: the shipped models/<to.name>)
    detector: Optional[str] = None  # edge detector folder (default: the shipped models/edge_detector)
    confidence: float = 0.5  # the edge probability that counts as an edge
    frames: int = 2  # control steps in a row at that probability before switching

    def validate(self) -> "FeatureSwitchConfig":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        with within("to."):
            self.to.validate()
        require(self.to.name == "edge", "to.name", "'edge' (the switch goes from a surface to its edge)",
                 self.to.name)
        require(not self.to.vertical, "to.vertical", "false (the vertical mode is not switched to)", self.to.vertical)
        for name in ("model", "detector"):
            require(getattr(self, name) is None or getattr(self, name).strip() != "", name, "a folder or null",
                     getattr(self, name))
        require(0 < self.confidence < 1, "confidence", "a probability in (0, 1)", self.confidence)
        require(self.frames >= 1, "frames", "an integer >= 1", self.frames)
        return self


#: The surface reference of ``pbts servo --switch-to``: explore along the sensor's x-axis at the paper's depth.
EXPLORE_REFERENCE = [1.0, 0.0, -3.0, 0.0, 0.0, 0.0]


@dataclass
class Oracle:
    """The estimator that reads the ground truth (the object's geometry, by SceneGraph queries),
    reduced to the components a tactile image determines: simulation only."""

    def validate(self) -> "Oracle":
        return self


@dataclass
class PoseNet:
    """The learned estimator: PoseNet on the TacTip's processed image.

    ``model``: a model folder or a shipped network's name (default: the shipped models/<feature>);
    ``mirror_average``: test-time mirroring, false (one image), "pair" (the image and its mirror
    through all the feature's mirrors), true (every mirror) or null (the model's default);
    ``threads``: intra-op threads of the network on a CPU, set when the diagram is built."""

    model: Optional[str] = None
    mirror_average: Optional[Union[bool, str]] = None
    threads: int = 1

    def validate(self) -> "PoseNet":
        require(self.model is None or self.model.strip() != "", "model", "a PoseNet model folder or null",
                self.model)
        as_mirror_average(self.mirror_average)
        require(self.threads >= 1, "threads", "a positive integer", self.threads)
        return self


@dataclass
class DiscretePi:
    """The paper's discrete PI controller: one pose command per ``period_sec`` (the feature's
    gains and integral bounds are ``experiment.feature``'s)."""

    period_sec: float = 0.1

    def validate(self) -> "DiscretePi":
        CheckPeriods(self, "period_sec")
        return self


@dataclass
class VelocityPi:
    """The same PI law as a twist of the sensor: joint rates by differential IK, a command each
    tick of the arm interface (the simulated arm's interpolation period, or the EGM cycle).

    ``period_sec`` is the law's time constant and the period of a recorded step; ``speed_mm_s``
    the slide along the reference's invariant direction (default: the discrete law's, K_P r per
    period); ``joint_acceleration_limit_deg_s2`` differential IK's bound."""

    period_sec: float = 0.1
    speed_mm_s: Optional[float] = None
    joint_acceleration_limit_deg_s2: float = 1000.0

    def validate(self) -> "VelocityPi":
        CheckPeriods(self, "period_sec")
        if self.speed_mm_s is not None:
            positive(self, "speed_mm_s")
        positive(self, "joint_acceleration_limit_deg_s2")
        return self


@dataclass
class Recording:
    """What a run records beside the poses: the contact force fills trajectory.csv's ``force_n``
    (the simulated TacTip's; about 1 ms per step)."""

    contact_force: bool = True

    def validate(self) -> "Recording":
        return self


EstimatorConfig = Union[Oracle, PoseNet]
ControllerConfig = Union[DiscretePi, VelocityPi]


@dataclass
class Experiment:
    """The experiment's part of a scenario: the servo task, its estimator and controller (tagged:
    ``estimator: !PoseNet {}``, ``controller: !VelocityPi {speed_mm_s: 20}``) and what is recorded.

    ``lcm_bus`` names one of ``station.lcm_buses``: each step's image, estimate, command and
    measured pose go out on it (lcm-logger records them, ``pbts replay`` replays them).
    Defaults: the paper's sphere experiment with the oracle estimator."""

    feature: FeatureConfig = field(default_factory=FeatureConfig)
    steps: int = 80
    estimator: EstimatorConfig = field(default_factory=Oracle)
    controller: ControllerConfig = field(default_factory=DiscretePi)
    edge_probe_depth_mm: Optional[float] = None
    recording: Recording = field(default_factory=Recording)
    lcm_bus: Optional[str] = None
    switch: Optional[FeatureSwitchConfig] = None  # explore the surface, then trace its edge

    @property
    def period_sec(self) -> float:
        """The period of a step: the discrete controller's, or the velocity law's time constant."""
        return self.controller.period_sec

    @property
    def learned(self) -> bool:
        """Whether the estimate comes from the tactile image (not the ground truth)."""
        return not isinstance(self.estimator, Oracle)

    @property
    def velocity(self) -> bool:
        return isinstance(self.controller, VelocityPi)

    def validate(self) -> "Experiment":
        """Raises ValueError naming the first malformed field (``scenario: experiment...``); returns self."""
        with within("scenario: experiment."):
            check_typed(self, Experiment)
            for name in ("feature", "estimator", "controller", "recording"):
                with within(f"{name}."):
                    getattr(self, name).validate()
            if self.edge_probe_depth_mm is not None:
                positive(self, "edge_probe_depth_mm")
            require(self.steps >= 0, "steps", "an integer >= 0", self.steps)
            require(self.lcm_bus is None or self.lcm_bus != "", "lcm_bus", "the name of one of station.lcm_buses",
                    self.lcm_bus)
            if self.switch is not None:
                with within("switch."):
                    self.switch.validate()
                require(self.feature.name == "surface", "feature.name",
                        "'surface' (a feature switch explores a surface first)", self.feature.name)
                reference = resolve_feature(self.feature).reference
                require(reference[0] > abs(reference[1]), "feature.reference",
                        f"a reference heading within 45 deg of the sensor's x-axis (r_x > |r_y|) under a feature "
                        f"switch, e.g. {EXPLORE_REFERENCE}", list(reference))
                require(isinstance(self.controller, DiscretePi), "controller", "!DiscretePi under a feature switch",
                        type(self.controller).__name__)
            if self.velocity and self.feature.vertical:
                raise ValueError("feature.vertical: the vertical mode is for the discrete controller "
                                 "(controller: !DiscretePi)")
        return self


@dataclass
class Scenario:
    """Everything one servo run needs: the station and the experiment (see module docstring)."""

    station: StationConfig = field(default_factory=StationConfig)
    experiment: Experiment = field(default_factory=Experiment)
    visualization: VisualizationConfig = field(default_factory=VisualizationConfig)  # how Meshcat draws the station

    def __eq__(self, other) -> bool:  # Drake's config types (visualization, the station's) have no __eq__
        return isinstance(other, Scenario) and yaml_dump_typed(self) == yaml_dump_typed(other)

    def validate(self) -> "Scenario":
        """Raises ValueError naming the first malformed field (``scenario: ...``); returns self; each
        rule that ties the experiment to the station is checked here."""
        with within("scenario: "):
            check_typed(self, Scenario)  # every value's type and finiteness, before any range
        self.station.validate()
        self.experiment.validate()
        with within("scenario: visualization."):
            positive(self.visualization, "publish_period")
        experiment, station = self.experiment, self.station
        if not station.objects and station.simulated_sensor:
            raise ValueError("scenario: station.objects: the simulated TacTip needs at least one object")
        if not experiment.learned and not station.objects:
            raise ValueError("scenario: the oracle estimator reads the ground truth, which needs an object "
                             "(station.objects)")
        if experiment.velocity and not isinstance(station.driver, (Irb120SimDriver, Irb120EgmDriver)):
            raise ValueError("scenario: experiment.controller: velocity control streams a command every tick of "
                             "the arm interface; of the drivers, only the simulated arm (!Irb120SimDriver) "
                             "and EGM streaming (!Irb120EgmDriver) take it")
        if not station.simulated_sensor and not experiment.learned:
            raise ValueError("scenario: a real TacTip (!TactipCamera) needs the learned estimator "
                             "(experiment.estimator: !PoseNet)")
        if experiment.lcm_bus is not None and experiment.lcm_bus not in station.lcm_buses:
            raise ValueError(f"scenario: experiment.lcm_bus {experiment.lcm_bus!r} is not among station.lcm_buses "
                             f"{sorted(station.lcm_buses)}")
        return self


def RegisterEstimatorType(config_type: type) -> None:
    """Lets ``experiment.estimator`` take ``!<config_type's name>`` in YAML (and in code): a new
    estimator is a config dataclass with a ``validate`` and a builder (servo/builder.py's
    ``RegisterEstimator``)."""
    _AddToUnion(Experiment, "estimator", config_type)


def RegisterControllerType(config_type: type) -> None:
    """As :func:`RegisterEstimatorType`, for ``experiment.controller``."""
    _AddToUnion(Experiment, "controller", config_type)


def _AddToUnion(cls: type, name: str, config_type: type) -> None:
    if not (dataclasses.is_dataclass(config_type) and callable(getattr(config_type, "validate", None))):
        raise TypeError(f"{config_type!r} must be a dataclass with a validate() method")
    member = next(f for f in dataclasses.fields(cls) if f.name == name)
    if config_type in typing.get_args(member.type):
        return
    member.type = Union[tuple(typing.get_args(member.type)) + (config_type,)]
    cls.__annotations__[name] = member.type
    FieldTypesChanged()


def _InFolder(folder: Path, path: str) -> str:
    """A file's relative ``path`` as written in a YAML file in ``folder``: relative to that folder
    (URIs and absolute paths as they are)."""
    if not isinstance(path, str) or not path.strip() or "://" in path or Path(path).expanduser().is_absolute():
        return path
    return str(folder / path)


def _NetworkInFolder(folder: Path, name: Optional[str]) -> Optional[str]:
    """A network named in a YAML file in ``folder``: a folder relative to it, or a shipped network's name."""
    if name is None:
        return None
    try:
        return str(ResolveNetworkFolder(name, base=folder))
    except ValueError:  # named when the scenario is run
        return _InFolder(folder, name)


def ResolvePathsAgainst(scenario: Scenario, folder: Path) -> Scenario:
    """Takes the scenario's relative file paths (objects, sensor, camera video, networks) as relative
    to ``folder``, the folder of the YAML file that holds them; returns the scenario."""
    folder = Path(folder).absolute()
    station = scenario.station
    for spec in station.objects:
        spec.file = _InFolder(folder, spec.file)
    station.mount.file = _InFolder(folder, station.mount.file)
    sensor = station.sensor
    if isinstance(sensor, TactipCamera) and isinstance(sensor.source, str) and not sensor.source.strip().isdigit():
        sensor.source = _InFolder(folder, sensor.source)
    experiment = scenario.experiment
    if isinstance(experiment.estimator, PoseNet):
        experiment.estimator.model = _NetworkInFolder(folder, experiment.estimator.model)
    if experiment.switch is not None:
        experiment.switch.model = _NetworkInFolder(folder, experiment.switch.model)
        experiment.switch.detector = _NetworkInFolder(folder, experiment.switch.detector)
    return scenario


#: The largest scenario YAML read: the paper's whole file is 3 KB; a larger one is not a scenario.
MAX_SCENARIO_BYTES = 2**20


def LoadScenario(*, filename: "str | Path | None" = None, data: "str | None" = None,
                 scenario_name: "str | None" = None, scenario_text: "str | None" = None) -> Scenario:
    """Loads a :class:`Scenario` from a YAML file or string, optionally a named child of it, with
    ``scenario_text`` (a YAML snippet, as Drake's hardware_sim takes) layered on it. A file's
    relative paths are relative to its folder (:func:`ResolvePathsAgainst`); a string's, to the
    current folder."""
    if (filename is None) == (data is None):
        raise ValueError("LoadScenario needs exactly one of filename= or data=")
    source = f"file {filename}" if filename is not None else "YAML text"
    if filename is not None and not Path(filename).is_file():
        raise ValueError(f"scenario: file {filename} does not exist")
    if data is not None and not data.strip():
        raise ValueError("scenario: the YAML text is empty")
    size = Path(filename).stat().st_size if filename is not None else len(data.encode())
    if size > MAX_SCENARIO_BYTES:
        raise ValueError(f"scenario: {source} is {size / 2**20:.1f} MiB, over the {MAX_SCENARIO_BYTES // 2**20} MiB "
                         "a scenario may have (a scenario names its objects' files; it does not hold them)")
    try:
        RefuseDuplicateKeys(Path(filename).read_text() if filename is not None else data)
        kwargs = dict(schema=Scenario, child_name=scenario_name, defaults=Scenario())
        if filename is not None:
            scenario = yaml_load_typed(filename=str(filename), **kwargs)
        else:
            scenario = yaml_load_typed(data=data, **kwargs)
    except (RuntimeError, KeyError, TypeError, ValueError, AttributeError, AssertionError, yaml.YAMLError) as e:
        where = f" (scenario {scenario_name!r})" if scenario_name else ""
        detail = str(e) or type(e).__name__
        if isinstance(e, KeyError) and scenario_name:
            detail = f"no scenario named {scenario_name!r}"
        elif isinstance(e, AttributeError):  # Drake's reader meets a key that is not text
            detail = "every key must be a name"
        raise ValueError(f"malformed scenario in {source}{where}: {detail}") from None
    if filename is not None:
        ResolvePathsAgainst(scenario, Path(filename).parent)
    if scenario_text is not None:
        scenario = _Layered(scenario, scenario_text)
    return scenario.validate()


def _Layered(scenario: Scenario, text: str) -> Scenario:
    """``scenario`` with the fields that the YAML ``text`` gives replaced (a tagged field whole)."""
    try:
        RefuseDuplicateKeys(text)
        return ResolvePathsAgainst(yaml_load_typed(schema=Scenario, data=text, defaults=scenario), Path.cwd())
    except (RuntimeError, KeyError, TypeError, ValueError, AttributeError, AssertionError, yaml.YAMLError) as e:
        raise ValueError(f"malformed --scenario-text {text!r}: {str(e) or type(e).__name__}") from None


def replace(scenario: Scenario, **changes) -> Scenario:
    """A copy of ``scenario`` with fields replaced (validated)."""
    return dataclasses.replace(scenario, **changes).validate()


def DiscreteSlideSpeed(experiment: Experiment) -> float:
    """The speed (mm/s) at which the discrete law slides along the feature: K_P r of the reference's
    invariant translation per control period."""
    feature = resolve_feature(experiment.feature)
    slide = np.where(feature.invariant, feature.kp * feature.reference, 0.0)[:3]
    return float(np.linalg.norm(slide)) / experiment.period_sec


def WithVelocityControl(scenario: Scenario, speed_mm_s: Optional[float] = None, command_rate_hz: float = 250.0,
                        frame_rate_hz: float = 60.0, same_path: bool = False) -> Scenario:
    """A copy of ``scenario`` under velocity control: a command every tick of the simulated arm at
    ``command_rate_hz`` (its interpolation period), the TacTip (and so the estimate) at
    ``frame_rate_hz``, the slide at ``speed_mm_s`` (default: the discrete law's, K_P r per control
    period). ``same_path`` scales the steps so that the run slides as far as the discrete run of
    ``scenario`` would (a faster slide in fewer steps: a sphere's arc stays within the arm's reach)."""
    lo, hi = 1.0 / PERIOD_RANGE_SEC[1], 1.0 / PERIOD_RANGE_SEC[0]
    if not (lo <= command_rate_hz <= hi and lo <= frame_rate_hz <= hi):
        raise ValueError(f"velocity control: the command rate ({command_rate_hz:g} Hz) and the frame rate "
                         f"({frame_rate_hz:g} Hz) must be in [{lo:g}, {hi:g}] Hz")
    scenario = copy.deepcopy(scenario)
    experiment = scenario.experiment
    if same_path and speed_mm_s is not None and not experiment.velocity:
        discrete_speed = DiscreteSlideSpeed(experiment)
        if discrete_speed > 0:
            experiment.steps = math.ceil(experiment.steps * discrete_speed / speed_mm_s)
    controller = experiment.controller
    experiment.controller = VelocityPi(
        period_sec=controller.period_sec, speed_mm_s=speed_mm_s,
        joint_acceleration_limit_deg_s2=getattr(controller, "joint_acceleration_limit_deg_s2", VelocityPi.joint_acceleration_limit_deg_s2))
    if isinstance(scenario.station.driver, Irb120SimDriver):
        scenario.station.driver.interpolation_period_sec = 1.0 / command_rate_hz
    elif isinstance(scenario.station.driver, Irb120EgmDriver):
        scenario.station.driver.period_sec = 1.0 / command_rate_hz
    sensor = scenario.station.sensor
    sensor.frame_period_sec = 1.0 / frame_rate_hz
    sensor.frame_lead_sec = min(sensor.frame_lead_sec, 0.5 * sensor.frame_period_sec)
    return scenario.validate()


#: The estimators by the names the command line takes (``--estimator``) and summaries give.
ESTIMATOR_NAMES = {"oracle": Oracle, "posenet": PoseNet}


def EstimatorNamed(name: str) -> EstimatorConfig:
    """The default config of the estimator called ``name`` (``ESTIMATOR_NAMES``)."""
    if name not in ESTIMATOR_NAMES:
        raise ValueError(f"unknown estimator {name!r}; expected one of {sorted(ESTIMATOR_NAMES)}")
    return ESTIMATOR_NAMES[name]()


def EstimatorName(config) -> str:
    """What a summary calls the estimator: its config type's name, lower case (oracle, posenet)."""
    return type(config).__name__.lower()
