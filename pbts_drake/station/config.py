"""The station's typed config: objects, the TacTip mount and sensor, the arm driver, the plant.

``StationConfig`` is the ``station`` part of a scenario (see servo/scenario.py), loaded from YAML
with Drake's ``yaml_load_typed``; ``MakeStation`` reads it alone. The sensor is ``!SimTactip`` or
``!TactipCamera``, the driver ``!Irb120SimDriver``, ``!Irb120RapidDriver``, ``!Irb120LcmDriver`` or
``!Irb120EgmDriver``. Poses are the paper's 6-vectors (mm, deg) in the robot base B.
"""

import ipaddress
from dataclasses import dataclass, field
from typing import Optional, Union

from pydrake.common.yaml import yaml_dump_typed
from pydrake.lcm import DrakeLcmParams
from pydrake.multibody.plant import MultibodyPlantConfig

from pbts_drake.core.config_checks import (
    check_lcm_url,
    check_model_file,
    check_pose,
    check_typed,
    positive,
    require,
    within,
)
from pbts_drake.tactip.config import CheckPeriods, SimTactip, TactipCamera

DEFAULT_JOINT_GUESS_DEG = [0.0, 10.0, 20.0, 0.0, 60.0, 0.0]
DEFAULT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"


def _joint_guess(config) -> None:
    guess = config.initial_joint_guess_deg
    require(len(guess) == 6, "initial_joint_guess_deg", "6 joint angles (deg)", guess)


def _host(config) -> None:
    require(config.host != "" and not any(c.isspace() for c in config.host), "host", "a host name or address",
             config.host)


def _is_ip_address(text: str) -> bool:
    try:
        ipaddress.ip_address(text)
    except ValueError:
        return False
    return True


def _workspace(config) -> None:
    """A workspace box: 3 values each, min below max on every axis (mm, in B)."""
    for name in ("workspace_min_mm", "workspace_max_mm"):
        require(len(getattr(config, name)) == 3, name, "3 values (x, y, z mm)", getattr(config, name))
    require(all(lo < hi for lo, hi in zip(config.workspace_min_mm, config.workspace_max_mm)), "workspace_min_mm",
             f"below workspace_max_mm {config.workspace_max_mm} on every axis", config.workspace_min_mm)


@dataclass
class SafetyLimits:
    """The limits every real arm driver holds its commands to, checked before anything is sent
    (see ``ArmDriverSystem.CheckCommand``): the commanded sensor pose must lie in the workspace box
    (mm, in B), move at most ``max_step_mm`` / ``max_step_deg`` per command from the measured pose
    and from the last commanded pose (a reading that lags or lies cannot stretch a step), and its IK
    solution must keep every joint ``joint_margin_deg`` inside its limits (0: at most on them)."""

    workspace_min_mm: list[float] = field(default_factory=lambda: [150.0, -300.0, 80.0])
    workspace_max_mm: list[float] = field(default_factory=lambda: [560.0, 300.0, 450.0])
    max_step_mm: float = 10.0
    max_step_deg: float = 10.0
    joint_margin_deg: float = 0.0

    def validate(self) -> "SafetyLimits":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        _workspace(self)
        positive(self, "max_step_mm", "max_step_deg")
        require(self.joint_margin_deg >= 0, "joint_margin_deg", "non-negative", self.joint_margin_deg)
        return self


def _validate_plant_config(config: MultibodyPlantConfig) -> None:
    """The fields of Drake's MultibodyPlantConfig that the dynamic arm reads, and its choices."""
    positive(config, "time_step", "penetration_allowance", "stiction_tolerance")
    require(config.sap_near_rigid_threshold >= 0, "sap_near_rigid_threshold", "non-negative",
             config.sap_near_rigid_threshold)
    choices = {"contact_model": ("point", "hydroelastic", "hydroelastic_with_fallback"),
               "discrete_contact_approximation": ("", "tamsi", "sap", "similar", "lagged"),
               "contact_surface_representation": ("triangle", "polygon")}
    for name, allowed in choices.items():
        require(getattr(config, name) in allowed, name, f"one of {list(allowed)}", getattr(config, name))


@dataclass
class Turntable:
    """An object's motion: turning at ``speed_deg_s`` about the vertical axis (B's z) through
    ``axis_mm`` (x, y in B, mm), from its pose at t = 0."""

    speed_deg_s: float = 2.0
    axis_mm: list[float] = field(default_factory=lambda: [350.0, 0.0])

    def validate(self) -> "Turntable":
        require(len(self.axis_mm) == 2, "axis_mm", "[x, y] in mm", self.axis_mm)
        return self


@dataclass
class ConstantTwist:
    """An object's motion: its model frame's origin moving at ``linear_mm_s`` and the object
    turning at ``angular_deg_s`` about that origin (both vectors in B), from its pose at t = 0."""

    linear_mm_s: list[float] = field(default_factory=lambda: [0.0, 1.0, 0.0])
    angular_deg_s: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def validate(self) -> "ConstantTwist":
        for name in ("linear_mm_s", "angular_deg_s"):
            require(len(getattr(self, name)) == 3, name, "3 values (x, y, z in B)", getattr(self, name))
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
        with within("file: "):
            check_model_file(self.file)
        check_pose("pose", self.pose)
        if self.motion is not None:
            with within("motion."):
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
        with within("file: "):
            check_model_file(self.file, is_object=False)
        check_pose("mounting_offset", self.mounting_offset)
        check_pose("tcp_calibration", self.tcp_calibration)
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
        require(self.mode in ("kinematic", "dynamic"), "mode", "'kinematic' or 'dynamic'", self.mode)
        CheckPeriods(self, "interpolation_period_sec")
        positive(self, "tcp_speed_mm_s", "angular_speed_deg_s", "joint_stiffness",
                  "joint_damping")
        _joint_guess(self)
        return self


@dataclass
class Irb120RapidDriver:
    """A real (or emulated) IRB 120 behind its RAPID socket server.

    Every command is held to ``safety`` (:class:`SafetyLimits`) and must be reachable before
    anything is sent. After each acknowledged move the joints read back must put the sensor within
    ``repeatability_mm`` / ``repeatability_deg`` of the move's target, or the driver faults
    (default 0.1 mm / 0.05 deg: ten times the IRB 120's 0.01 mm pose repeatability, and the
    collection's arrival tolerance).
    """

    host: str = "127.0.0.1"
    port: int = 5000
    period_sec: float = 0.02  # how often the driver looks for a new command
    tcp_speed_mm_s: float = 100.0
    angular_speed_deg_s: float = 100.0
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    connect_timeout_sec: float = 3.0
    reply_timeout_sec: float = 2.0
    move_timeout_sec: float = 10.0
    repeatability_mm: float = 0.1  # how far a read-back pose may lie from an acknowledged move's target
    repeatability_deg: float = 0.05
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))

    def validate(self) -> "Irb120RapidDriver":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        _host(self)
        require(0 < self.port < 65536, "port", "a TCP port in [1, 65535]", self.port)
        CheckPeriods(self, "period_sec")
        positive(self, "tcp_speed_mm_s", "angular_speed_deg_s", "connect_timeout_sec", "reply_timeout_sec",
                  "move_timeout_sec", "repeatability_mm", "repeatability_deg")
        with within("safety."):
            self.safety.validate()
        _joint_guess(self)
        return self


@dataclass
class Irb120LcmDriver:
    """The IRB 120 over LCM: joint commands on ``command_channel`` (lcmt_iiwa_command), status on
    ``status_channel`` (lcmt_iiwa_status), on the station's LCM bus ``lcm_bus``; every command held
    to ``safety`` (:class:`SafetyLimits`), and its joint target at most ``max_joint_step_deg`` from
    the measured joints (the bridge chases the target joint by joint); see station/lcm_driver.py."""

    lcm_bus: str = "default"
    period_sec: float = 0.01
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    max_joint_step_deg: float = 15.0
    command_channel: str = "IRB120_COMMAND"
    status_channel: str = "IRB120_STATUS"
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))

    def validate(self) -> "Irb120LcmDriver":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        require(self.lcm_bus != "", "lcm_bus", "the name of one of station.lcm_buses", self.lcm_bus)
        CheckPeriods(self, "period_sec")
        with within("safety."):
            self.safety.validate()
        positive(self, "max_joint_step_deg")
        for name in ("command_channel", "status_channel"):
            require(getattr(self, name).strip() != "", name, "an LCM channel name", getattr(self, name))
        require(self.status_channel != self.command_channel, "status_channel",
                 f"other than command_channel {self.command_channel!r}", self.status_channel)
        _joint_guess(self)
        return self


@dataclass
class Irb120EgmDriver:
    """A real (or emulated) IRB 120 streaming joints over ABB's Externally Guided Motion (EGM).

    The driver is EGM's sensor: it binds UDP ``host:port`` (the controller's UCdevice sends there)
    and answers each of the robot's messages, one EGM cycle (``period_sec``) per tick, with the IK
    of the command. Every command is held to ``safety`` (:class:`SafetyLimits`; 5 mm / 5 deg steps
    by default, a command being one cycle's target) and must be reachable; the link faults where
    the robot is silent for ``receive_timeout_sec``, loses more than ``max_lost_cycles`` messages in
    a row, or one arrives ``max_delay_sec`` later than the fastest (see station/egm_driver.py).
    """

    host: str = "127.0.0.1"  # the address the driver binds (the PC's, on the robot's network)
    port: int = 6510
    robot_host: str = ""  # the controller's IP address; empty: the first sender is the robot
    period_sec: float = 0.004  # the EGM cycle
    startup_timeout_sec: float = 10.0  # how long to wait for the robot's first message
    receive_timeout_sec: float = 0.5
    max_lost_cycles: int = 10
    max_delay_sec: float = 0.05
    safety: SafetyLimits = field(default_factory=lambda: SafetyLimits(max_step_mm=5.0, max_step_deg=5.0))
    initial_joint_guess_deg: list[float] = field(default_factory=lambda: list(DEFAULT_JOINT_GUESS_DEG))

    def validate(self) -> "Irb120EgmDriver":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        _host(self)
        require(0 <= self.port < 65536, "port", "a UDP port in [0, 65535] (0 picks a free one)", self.port)
        require(self.robot_host == "" or _is_ip_address(self.robot_host), "robot_host",
                 "an IP address, or empty (the first sender is the robot)", self.robot_host)
        CheckPeriods(self, "period_sec")
        positive(self, "startup_timeout_sec", "receive_timeout_sec", "max_delay_sec")
        require(self.max_lost_cycles >= 0, "max_lost_cycles", "an integer >= 0", self.max_lost_cycles)
        with within("safety."):
            self.safety.validate()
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
        with within("scenario: station."):
            check_typed(self, StationConfig)
            for i, spec in enumerate(self.objects):
                with within(f"objects[{i}]."):
                    spec.validate()
            for name in ("mount", "sensor", "driver"):
                with within(f"{name}."):
                    getattr(self, name).validate()
            check_pose("start_pose", self.start_pose)
            with within("plant_config."):
                _validate_plant_config(self.plant_config)
            require("" not in self.lcm_buses, "lcm_buses", "keyed by non-empty bus names", sorted(self.lcm_buses))
            for bus, params in self.lcm_buses.items():
                if params.lcm_url:  # (empty: DrakeLcm's default URL)
                    with within(f"lcm_buses[{bus!r}].lcm_url: "):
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


def CommandPeriod(station_config: StationConfig) -> float:
    """The period (s) of the arm interface's ticks, at which velocity control commands: the
    simulated arm's interpolation period, or the EGM cycle."""
    driver = station_config.driver
    if isinstance(driver, Irb120SimDriver):
        return driver.interpolation_period_sec
    if isinstance(driver, Irb120EgmDriver):
        return driver.period_sec
    raise ValueError(f"velocity control needs the simulated arm or EGM streaming, not {type(driver).__name__}")
