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

Validation: ``StationConfig.validate`` and ``Experiment.validate`` first walk their whole tree
(dataclass fields, the ``__fields__`` of Drake's config structs, lists, dicts) and refuse any value
not of its declared type and any non-finite number; then each config type's ``validate`` checks
its own ranges and choices. Every ValueError starts with ``scenario:`` and the field's dotted path,
e.g. ``scenario: station.plant_config.penetration_allowance must be finite, got nan``.
"""

import copy
import dataclasses
import functools
import ipaddress
import math
import types
import typing
from contextlib import contextmanager
from dataclasses import dataclass, field
from numbers import Integral, Real
from pathlib import Path
from typing import Optional, Union
from urllib.parse import parse_qsl, urlsplit

import numpy as np
import yaml
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.lcm import DrakeLcmParams
from pydrake.multibody.plant import MultibodyPlantConfig

from pbts_drake.features import FeatureConfig, resolve_feature
from pbts_drake.learning import as_mirror_average
from pbts_drake.object_files import CheckModelFile
from pbts_drake.paths import ResolveNetworkFolder
from pbts_drake.pose import as_pose6
from pbts_drake.sensor.config import PERIOD_RANGE_SEC, CheckPeriods, SimTactip, TactipCamera

DEFAULT_JOINT_GUESS_DEG = [0.0, 10.0, 20.0, 0.0, 60.0, 0.0]
DEFAULT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"
LCM_URL_FORMS = "udpm://GROUP:PORT[?ttl=N] (GROUP an IPv4 multicast address) or memq://"
_UDPM_OPTIONS = {"ttl": 255, "recv_buf_size": 2**31 - 1}  # the options LCM's udpm provider reads, and their maxima


# --- validation helpers --------------------------------------------------------------------------


@contextmanager
def _within(prefix: str):
    """Puts ``prefix`` (the path of the field being checked) in front of a ValueError raised inside."""
    try:
        yield
    except ValueError as e:
        raise ValueError(f"{prefix}{e}") from None


def _require(ok: bool, name: str, requirement: str, value) -> None:
    """Raises ValueError ``"<name> must be <requirement>, got <value>"`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{name} must be {requirement}, got {value!r}")


def _positive(config, *names: str) -> None:
    for name in names:
        value = getattr(config, name)
        _require(value > 0, name, "a finite positive number", value)  # (finite: checked by _check_typed)


def _pose(name: str, pose) -> None:
    with _within(f"{name}: "):
        as_pose6(pose)


def _joint_guess(config) -> None:
    guess = config.initial_joint_guess_deg
    _require(len(guess) == 6, "initial_joint_guess_deg", "6 joint angles (deg)", guess)


def _host(config) -> None:
    _require(config.host != "" and not any(c.isspace() for c in config.host), "host", "a host name or address",
             config.host)


def _is_ip_address(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _workspace(config) -> None:
    """The workspace box of a real driver: 3 values each, min below max on every axis (mm, in B)."""
    for name in ("workspace_min_mm", "workspace_max_mm"):
        _require(len(getattr(config, name)) == 3, name, "3 values (x, y, z mm)", getattr(config, name))
    _require(all(lo < hi for lo, hi in zip(config.workspace_min_mm, config.workspace_max_mm)), "workspace_min_mm",
             f"below workspace_max_mm {config.workspace_max_mm} on every axis", config.workspace_min_mm)


def _model_file(file: str, is_object: bool = True) -> None:
    """Refuses a model path or URI that names no file, or a broken one (object_files.CheckModelFile)."""
    try:
        CheckModelFile(file, is_object=is_object)
    except ValueError as e:
        raise ValueError(f"cannot load {file!r}: {e}") from None


@functools.cache
def _field_types(cls) -> list[tuple[str, object]]:
    """(name, declared type) of the fields of a dataclass or of a Drake config struct."""
    if dataclasses.is_dataclass(cls):
        hints = typing.get_type_hints(cls)
        return [(f.name, hints[f.name]) for f in dataclasses.fields(cls)]
    return [(f.name, f.type) for f in cls.__fields__]


def _is_a(value, hint) -> bool:
    """Whether ``value`` has the (non-union) type ``hint``; bools are not numbers here."""
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, Real) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, Integral) and not isinstance(value, bool)
    origin = typing.get_origin(hint)
    return isinstance(value, origin if origin is not None else hint)


def _describe(hint) -> str:
    if typing.get_origin(hint) in (Union, types.UnionType):
        return " or ".join(_describe(arg) for arg in typing.get_args(hint))
    names = {type(None): "null", float: "a number", int: "an integer", bool: "true or false", str: "a string",
             list: "a list", dict: "a mapping"}
    hint = typing.get_origin(hint) or hint
    return names.get(hint, f"!{getattr(hint, '__name__', hint)}")


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def _check_typed(value, hint, path: str = "") -> None:
    """Refuses, naming its dotted path, the first value under ``value`` that is not of its declared
    type, and any non-finite number: the generic check run before each type's own ``validate``."""
    if typing.get_origin(hint) in (Union, types.UnionType):
        for arg in typing.get_args(hint):
            if _is_a(value, arg):
                return _check_typed(value, arg, path)
        raise ValueError(f"{path} must be {_describe(hint)}, got {value!r}")
    if not _is_a(value, hint):
        raise ValueError(f"{path or 'the scenario'} must be {_describe(hint)}, got {value!r}")
    if hint is float and not math.isfinite(value):
        raise ValueError(f"{path} must be finite, got {value!r}")
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is list:
        for i, item in enumerate(value):
            _check_typed(item, args[0], f"{path}[{i}]")
    elif origin is dict:
        for key, item in value.items():
            _check_typed(key, args[0], f"{path} key {key!r}")
            _check_typed(item, args[1], f"{path}[{key!r}]")
    elif dataclasses.is_dataclass(hint) or hasattr(hint, "__fields__"):
        for name, field_hint in _field_types(hint):
            _check_typed(getattr(value, name), field_hint, _join(path, name))


def check_lcm_url(url: str) -> str:
    """Returns ``url`` if DrakeLcm can open it (``LCM_URL_FORMS``); raises ValueError naming it otherwise."""
    scheme, separator, rest = url.partition("://")
    if not separator:
        raise ValueError(f"{url!r} is not an LCM URL; expected {LCM_URL_FORMS}")
    if scheme == "memq":
        _require(rest == "", "a memq:// URL", "just 'memq://' (it takes no address)", url)
        return url
    if scheme != "udpm":
        raise ValueError(f"{url!r}: DrakeLcm has no {scheme!r} transport; expected {LCM_URL_FORMS}")
    parts = urlsplit(url)
    try:
        group = ipaddress.IPv4Address(parts.hostname or "")
    except ValueError:
        group = None
    if group is None or not group.is_multicast or parts.username is not None:
        raise ValueError(f"{url!r}: {parts.hostname!r} is not an IPv4 multicast group (224.0.0.0/4); "
                         f"expected {LCM_URL_FORMS}")
    try:
        port = parts.port
    except ValueError:
        port = None
    if not port or parts.path or parts.fragment:
        raise ValueError(f"{url!r}: expected {LCM_URL_FORMS}, with a PORT in [1, 65535] and nothing after it "
                         "but options")
    for option, value in parse_qsl(parts.query, keep_blank_values=True):
        if option not in _UDPM_OPTIONS:
            raise ValueError(f"{url!r}: unknown udpm option {option!r} (LCM reads {sorted(_UDPM_OPTIONS)})")
        if not (value.isdigit() and int(value) <= _UDPM_OPTIONS[option]):
            raise ValueError(f"{url!r}: {option} must be an integer in [0, {_UDPM_OPTIONS[option]}], got {value!r}")
    return url


def _validate_plant_config(config: MultibodyPlantConfig) -> None:
    """The fields of Drake's MultibodyPlantConfig that the dynamic arm reads, and its choices."""
    _positive(config, "time_step", "penetration_allowance", "stiction_tolerance")
    _require(config.sap_near_rigid_threshold >= 0, "sap_near_rigid_threshold", "non-negative",
             config.sap_near_rigid_threshold)
    choices = {"contact_model": ("point", "hydroelastic", "hydroelastic_with_fallback"),
               "discrete_contact_approximation": ("", "tamsi", "sap", "similar", "lagged"),
               "contact_surface_representation": ("triangle", "polygon")}
    for name, allowed in choices.items():
        _require(getattr(config, name) in allowed, name, f"one of {list(allowed)}", getattr(config, name))


@dataclass
class Turntable:
    """An object's motion: turning at ``speed_deg_s`` about the vertical axis (B's z) through
    ``axis_mm`` (x, y in B, mm), from its pose at t = 0."""

    speed_deg_s: float = 2.0
    axis_mm: list[float] = field(default_factory=lambda: [350.0, 0.0])

    def validate(self) -> "Turntable":
        _require(len(self.axis_mm) == 2, "axis_mm", "[x, y] in mm", self.axis_mm)
        return self


@dataclass
class ConstantTwist:
    """An object's motion: its model frame's origin moving at ``linear_mm_s`` and the object
    turning at ``angular_deg_s`` about that origin (both vectors in B), from its pose at t = 0."""

    linear_mm_s: list[float] = field(default_factory=lambda: [0.0, 1.0, 0.0])
    angular_deg_s: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def validate(self) -> "ConstantTwist":
        for name in ("linear_mm_s", "angular_deg_s"):
            _require(len(getattr(self, name)) == 3, name, "3 values (x, y, z in B)", getattr(self, name))
        return self


@dataclass
class ObjectSpec:
    """An object to touch: an SDF file (path or package:// URI) holding one model, posed in B;
    ``motion`` (optional, the kinematic sim arm only) moves it: on a :class:`Turntable` (the
    default of an untagged ``motion:``) or at a ``!ConstantTwist``."""

    file: str = "package://pbts_drake/objects/sphere.sdf"
    pose: list[float] = field(default_factory=lambda: [375.0, 0.0, 60.0, 0.0, 0.0, 0.0])
    motion: Optional[Union[Turntable, ConstantTwist]] = None

    def validate(self) -> "ObjectSpec":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        with _within("file: "):
            _model_file(self.file)
        _pose("pose", self.pose)
        if self.motion is not None:
            with _within("motion."):
                self.motion.validate()
        return self


@dataclass
class SensorMount:
    """The TacTip's body on the flange tool0: its model, where it really sits and what the arm knows.

    Both 6-vectors (mm, deg) pose the TacTip body's mount frame in tool0; zero is the nominal
    mount (the model's frames as they are, the default sensor's apex 89.1 mm out of the flange):

    - ``mounting_offset``: where the sensor physically sits, an error of the rig that the arm does
      not know. Only the simulated plant uses it (the body's geometry, so what the simulated
      TacTip senses, and the station's ``tactip.X_BS_true``);
    - ``tcp_calibration``: the measured correction the user enters. The arm's kinematics use the
      nominal mount corrected by it: the drivers' IK and FK (``X_BS_measured``) and the TCP that
      the RAPID driver sets.

    With the two equal the error is cancelled. A ``mounting_offset`` left uncalibrated is what the
    paper's Fig. 12c shows: the servo keeps the real sensor on its reference, so the measured
    sensor pose precesses by the error's tilt as the wrist turns."""

    file: str = "package://pbts_drake/tactip/tactip.sdf"
    mounting_offset: list[float] = field(default_factory=lambda: [0.0] * 6)
    tcp_calibration: list[float] = field(default_factory=lambda: [0.0] * 6)

    def validate(self) -> "SensorMount":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        with _within("file: "):
            _model_file(self.file, is_object=False)
        _pose("mounting_offset", self.mounting_offset)
        _pose("tcp_calibration", self.tcp_calibration)
        return self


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

    def validate(self) -> "Irb120SimDriver":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        _require(self.mode in ("kinematic", "dynamic"), "mode", "'kinematic' or 'dynamic'", self.mode)
        CheckPeriods(self, "interpolation_period_sec")
        _positive(self, "tcp_speed_mm_s", "angular_speed_deg_s", "joint_stiffness",
                  "joint_damping")
        _joint_guess(self)
        return self


@dataclass
class Irb120RapidDriver:
    """A real (or emulated) IRB 120 behind its RAPID socket server.

    Safety limits are checked before anything is sent: the commanded sensor pose must lie in the
    workspace box (mm, in B), move at most ``max_step_mm`` / ``max_step_deg`` per command (from
    the measured and from the last commanded pose), and be reachable within the joint limits.
    After each acknowledged move the joints read back must put the sensor within
    ``repeatability_mm`` / ``repeatability_deg`` of the move's target, or the driver faults
    (default 0.1 mm / 0.05 deg: ten times the IRB 120's 0.01 mm pose repeatability, and the
    collection's arrival tolerance).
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
    repeatability_mm: float = 0.1  # how far a read-back pose may lie from an acknowledged move's target
    repeatability_deg: float = 0.05
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))

    def validate(self) -> "Irb120RapidDriver":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        _host(self)
        _require(0 < self.port < 65536, "port", "a TCP port in [1, 65535]", self.port)
        CheckPeriods(self, "period_sec")
        _positive(self, "tcp_speed_mm_s", "angular_speed_deg_s", "max_step_mm", "max_step_deg",
                  "connect_timeout_sec", "reply_timeout_sec", "move_timeout_sec", "repeatability_mm",
                  "repeatability_deg")
        _workspace(self)
        _joint_guess(self)
        return self


@dataclass
class Irb120LcmDriver:
    """The IRB 120 over LCM: joint commands on ``command_channel`` (lcmt_iiwa_command), status on
    ``status_channel`` (lcmt_iiwa_status), on the station's LCM bus ``lcm_bus``; the RAPID driver's
    workspace box and step limits; see hardware/lcm_driver.py."""

    lcm_bus: str = "default"
    period_sec: float = 0.01
    max_step_mm: float = 10.0
    max_step_deg: float = 10.0
    max_joint_step_deg: float = 15.0
    workspace_min_mm: list[float] = field(default_factory=lambda: [150.0, -300.0, 80.0])
    workspace_max_mm: list[float] = field(default_factory=lambda: [560.0, 300.0, 450.0])
    command_channel: str = "IRB120_COMMAND"
    status_channel: str = "IRB120_STATUS"
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))

    def validate(self) -> "Irb120LcmDriver":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        _require(self.lcm_bus != "", "lcm_bus", "the name of one of station.lcm_buses", self.lcm_bus)
        CheckPeriods(self, "period_sec")
        _positive(self, "max_step_mm", "max_step_deg", "max_joint_step_deg")
        _workspace(self)
        for name in ("command_channel", "status_channel"):
            _require(getattr(self, name).strip() != "", name, "an LCM channel name", getattr(self, name))
        _require(self.status_channel != self.command_channel, "status_channel",
                 f"other than command_channel {self.command_channel!r}", self.status_channel)
        _joint_guess(self)
        return self


@dataclass
class Irb120EgmDriver:
    """A real (or emulated) IRB 120 streaming joints over ABB's Externally Guided Motion (EGM).

    The driver is EGM's sensor: it binds UDP ``host:port`` (the controller's UCdevice sends there)
    and answers each of the robot's messages, one EGM cycle (``period_sec``) per tick, with the IK
    of the command. Safety limits as the RAPID driver's (workspace box, step per command from the
    measured pose, reachability); the link faults where the robot is silent for
    ``receive_timeout_sec``, loses more than ``max_lost_cycles`` messages in a row, or one arrives
    ``max_delay_sec`` later than the fastest (see hardware/egm_driver.py).
    """

    host: str = "127.0.0.1"  # the address the driver binds (the PC's, on the robot's network)
    port: int = 6510
    robot_host: str = ""  # the controller's IP address; empty: the first sender is the robot
    period_sec: float = 0.004  # the EGM cycle
    startup_timeout_sec: float = 10.0  # how long to wait for the robot's first message
    receive_timeout_sec: float = 0.5
    max_lost_cycles: int = 10
    max_delay_sec: float = 0.05
    workspace_min_mm: list[float] = field(default_factory=lambda: [150.0, -300.0, 80.0])
    workspace_max_mm: list[float] = field(default_factory=lambda: [560.0, 300.0, 450.0])
    max_step_mm: float = 5.0
    max_step_deg: float = 5.0
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))

    def validate(self) -> "Irb120EgmDriver":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        _host(self)
        _require(0 <= self.port < 65536, "port", "a UDP port in [0, 65535] (0 picks a free one)", self.port)
        _require(self.robot_host == "" or _is_ip_address(self.robot_host), "robot_host",
                 "an IP address, or empty (the first sender is the robot)", self.robot_host)
        CheckPeriods(self, "period_sec")
        _positive(self, "startup_timeout_sec", "receive_timeout_sec", "max_delay_sec", "max_step_mm",
                  "max_step_deg")
        _require(self.max_lost_cycles >= 0, "max_lost_cycles", "an integer >= 0", self.max_lost_cycles)
        _workspace(self)
        _joint_guess(self)
        return self


ArmDriver = Union[Irb120SimDriver, Irb120RapidDriver, Irb120LcmDriver, Irb120EgmDriver]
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
        """Raises ValueError naming the first malformed field (``scenario: station...``); returns self."""
        with _within("scenario: station."):
            _check_typed(self, StationConfig)
            for i, spec in enumerate(self.objects):
                with _within(f"objects[{i}]."):
                    spec.validate()
            for name in ("mount", "sensor", "driver"):
                with _within(f"{name}."):
                    getattr(self, name).validate()
            _pose("start_pose", self.start_pose)
            with _within("plant_config."):
                _validate_plant_config(self.plant_config)
            _require("" not in self.lcm_buses, "lcm_buses", "keyed by non-empty bus names", sorted(self.lcm_buses))
            for bus, params in self.lcm_buses.items():
                if params.lcm_url:  # (empty: DrakeLcm's default URL)
                    with _within(f"lcm_buses[{bus!r}].lcm_url: "):
                        check_lcm_url(params.lcm_url)
            moving = [i for i, spec in enumerate(self.objects) if spec.motion is not None]
            if moving and not (isinstance(self.driver, Irb120SimDriver) and self.driver.mode == "kinematic"):
                raise ValueError(f"objects[{moving[0]}].motion: a moving object needs the kinematic simulated "
                                 "arm (driver: !Irb120SimDriver, mode: kinematic)")
            if isinstance(self.driver, Irb120LcmDriver) and self.driver.lcm_bus not in self.lcm_buses:
                raise ValueError(f"driver.lcm_bus {self.driver.lcm_bus!r} is not among station.lcm_buses "
                                 f"{sorted(self.lcm_buses)}")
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
        with _within("to."):
            self.to.validate()
        _require(self.to.name == "edge", "to.name", "'edge' (the switch goes from a surface to its edge)",
                 self.to.name)
        _require(not self.to.vertical, "to.vertical", "false (the vertical mode is not switched to)", self.to.vertical)
        for name in ("model", "detector"):
            _require(getattr(self, name) is None or getattr(self, name).strip() != "", name, "a folder or null",
                     getattr(self, name))
        _require(0 < self.confidence < 1, "confidence", "a probability in (0, 1)", self.confidence)
        _require(self.frames >= 1, "frames", "an integer >= 1", self.frames)
        return self


#: The surface reference of ``pbts servo --switch-to``: explore along the sensor's x-axis at the paper's depth.
EXPLORE_REFERENCE = [1.0, 0.0, -3.0, 0.0, 0.0, 0.0]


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
    edge_probe_depth_mm: Optional[float] = None
    record_contact_force: bool = True  # fill trajectory.csv's force_n (about 1 ms per step)
    lcm_url: Optional[str] = None  # publish TACTIP_IMAGE, PBTS_X_FS_ESTIMATED, PBTS_X_BS_COMMAND here
    # "discrete": the paper's PI controller, one pose command per control period; "velocity": the
    # same law as a twist, joint rates by differential IK, a command per tick of the arm interface
    # (the sim arm's interpolation period), control_period_sec its time constant
    control: str = "discrete"
    speed_mm_s: Optional[float] = None  # velocity control: the slide's speed (default: K_P r / period)
    joint_acceleration_limit_deg_s2: float = 1000.0  # velocity control: differential IK's bound
    switch: Optional[FeatureSwitchConfig] = None  # explore the surface, then trace its edge

    def validate(self) -> "Experiment":
        """Raises ValueError naming the first malformed field (``scenario: experiment...``); returns self."""
        with _within("scenario: experiment."):
            _check_typed(self, Experiment)
            with _within("feature."):
                self.feature.validate()
            CheckPeriods(self, "control_period_sec")
            if self.edge_probe_depth_mm is not None:
                _positive(self, "edge_probe_depth_mm")
            _require(self.steps >= 0, "steps", "an integer >= 0", self.steps)
            _require(self.estimator in ("oracle", "posenet"), "estimator", "'oracle' or 'posenet'", self.estimator)
            _require(self.model is None or self.model.strip() != "", "model", "a PoseNet model folder or null",
                     self.model)
            as_mirror_average(self.mirror_average)
            _require(self.estimator_threads >= 1, "estimator_threads", "a positive integer", self.estimator_threads)
            _require(self.control in ("discrete", "velocity"), "control", "'discrete' or 'velocity'", self.control)
            if self.speed_mm_s is not None:
                _positive(self, "speed_mm_s")
            _positive(self, "joint_acceleration_limit_deg_s2")
            if self.switch is not None:
                with _within("switch."):
                    self.switch.validate()
                _require(self.feature.name == "surface", "feature.name",
                         "'surface' (a feature switch explores a surface first)", self.feature.name)
                reference = resolve_feature(self.feature).reference
                _require(reference[0] > abs(reference[1]), "feature.reference",
                         f"a reference heading within 45 deg of the sensor's x-axis (r_x > |r_y|) under a feature "
                         f"switch, e.g. {EXPLORE_REFERENCE}", list(reference))
                _require(self.control == "discrete", "control", "'discrete' under a feature switch", self.control)
            if self.lcm_url is not None:
                with _within("lcm_url: "):
                    check_lcm_url(self.lcm_url)
        return self


@dataclass
class Scenario:
    """Everything one servo run needs: the station and the experiment (see module docstring)."""

    station: StationConfig = field(default_factory=StationConfig)
    experiment: Experiment = field(default_factory=Experiment)

    def validate(self) -> "Scenario":
        """Raises ValueError naming the first malformed field (``scenario: ...``); returns self."""
        with _within("scenario: "):
            _check_typed(self, Scenario)  # every value's type and finiteness, before any range
        self.station.validate()
        self.experiment.validate()
        if not self.station.objects and self.station.simulated_sensor:
            raise ValueError("scenario: station.objects: the simulated TacTip needs at least one object")
        if self.experiment.estimator == "oracle" and not self.station.objects:
            raise ValueError("scenario: the oracle estimator reads the ground truth, which needs an object "
                             "(station.objects)")
        if self.experiment.control == "velocity":
            if not isinstance(self.station.driver, (Irb120SimDriver, Irb120EgmDriver)):
                raise ValueError("scenario: experiment.control: velocity control streams a command every tick of "
                                 "the arm interface; of the drivers, only the simulated arm (!Irb120SimDriver) "
                                 "and EGM streaming (!Irb120EgmDriver) take it")
            if self.experiment.feature.vertical:
                raise ValueError("scenario: experiment.feature.vertical: the vertical mode is for the discrete "
                                 "controller (experiment.control: discrete)")
        if not self.station.simulated_sensor and self.experiment.estimator == "oracle":
            raise ValueError("scenario: a real TacTip (!TactipCamera) needs the learned estimator "
                             "(experiment.estimator: posenet)")
        return self


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader that refuses a mapping giving a key twice, and takes any ``!Tag``."""


def _unique_mapping(loader: yaml.SafeLoader, node: yaml.MappingNode) -> dict:
    seen = set()
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge" or not isinstance(key_node, yaml.ScalarNode):
            continue  # "<<: *anchor" merges a mapping, whose keys its own entries may override
        key = key_node.value
        if key in seen:
            raise ValueError(f"line {key_node.start_mark.line + 1}: the key {key!r} is given twice (one would "
                             "silently replace the other)")
        seen.add(key)
    return loader.construct_mapping(node, deep=True)


def _tagged(loader: yaml.SafeLoader, suffix: str, node: yaml.Node):
    if isinstance(node, yaml.MappingNode):
        return _unique_mapping(loader, node)
    return loader.construct_sequence(node) if isinstance(node, yaml.SequenceNode) else loader.construct_scalar(node)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)
_UniqueKeyLoader.add_multi_constructor("!", _tagged)


def RefuseDuplicateKeys(text: str) -> None:
    """Raises ValueError naming the line of a key that a YAML mapping gives twice: Drake's reader
    keeps the last, so a typo'd copy would change a scenario unseen."""
    yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: it constructs plain data only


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
    experiment.model = _NetworkInFolder(folder, experiment.model)
    if experiment.switch is not None:
        experiment.switch.model = _NetworkInFolder(folder, experiment.switch.model)
        experiment.switch.detector = _NetworkInFolder(folder, experiment.switch.detector)
    return scenario


#: The largest scenario YAML read: the paper's whole file is 3 KB; a larger one is not a scenario.
MAX_SCENARIO_BYTES = 2**20


def LoadScenario(*, filename: "str | Path | None" = None, data: "str | None" = None,
                 scenario_name: "str | None" = None) -> Scenario:
    """Loads a :class:`Scenario` from a YAML file or string, optionally a named child of it. A
    file's relative paths are relative to its folder (:func:`ResolvePathsAgainst`); a string's, to
    the current folder."""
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
    return scenario.validate()


def replace(scenario: Scenario, **changes) -> Scenario:
    """A copy of ``scenario`` with fields replaced (validated)."""
    return dataclasses.replace(scenario, **changes).validate()


def CommandPeriod(station: StationConfig) -> float:
    """The period (s) of the arm interface's ticks, at which velocity control commands: the
    simulated arm's interpolation period, or the EGM cycle."""
    driver = station.driver
    if isinstance(driver, Irb120SimDriver):
        return driver.interpolation_period_sec
    if isinstance(driver, Irb120EgmDriver):
        return driver.period_sec
    raise ValueError(f"velocity control needs the simulated arm or EGM streaming, not {type(driver).__name__}")


def DiscreteSlideSpeed(experiment: Experiment) -> float:
    """The speed (mm/s) at which the discrete law slides along the feature: K_P r of the reference's
    invariant translation per control period."""
    feature = resolve_feature(experiment.feature)
    slide = np.where(feature.invariant, feature.kp * feature.reference, 0.0)[:3]
    return float(np.linalg.norm(slide)) / experiment.control_period_sec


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
    if same_path and speed_mm_s is not None and scenario.experiment.control == "discrete":
        discrete_speed = DiscreteSlideSpeed(scenario.experiment)
        if discrete_speed > 0:
            scenario.experiment.steps = math.ceil(scenario.experiment.steps * discrete_speed / speed_mm_s)
    scenario.experiment.control = "velocity"
    scenario.experiment.speed_mm_s = speed_mm_s
    if isinstance(scenario.station.driver, Irb120SimDriver):
        scenario.station.driver.interpolation_period_sec = 1.0 / command_rate_hz
    elif isinstance(scenario.station.driver, Irb120EgmDriver):
        scenario.station.driver.period_sec = 1.0 / command_rate_hz
    sensor = scenario.station.sensor
    sensor.frame_period_sec = 1.0 / frame_rate_hz
    sensor.frame_lead_sec = min(sensor.frame_lead_sec, 0.5 * sensor.frame_period_sec)
    return scenario.validate()
