"""One safety contract for every real arm driver: the RAPID, LCM and EGM drivers, each against its
emulator, refuse a command outside the workspace box, a step too large and an IK goal inside the
joint margin by the same base-class check (``ArmDriverSystem.CheckCommand``), in the same words,
and send nothing for it; a malformed ``safety`` is refused by its field path.
"""

import re

import numpy as np
import pytest
from drake import lcmt_iiwa_command
from pydrake.lcm import DrakeLcmParams
from pydrake.systems.analysis import Simulator
from test_egm_driver import free_udp_port
from test_lcm_driver import _recorder

from pbts_drake.abb.egm_emulator import EgmEmulator
from pbts_drake.abb.rapid_emulator import RapidEmulator
from pbts_drake.abb.rapid_protocol import Command
from pbts_drake.core.pose import format_pose6, from_transform, to_transform
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.station.arm_driver import ArmDriverError, ArmDriverSystem, ArmStatus
from pbts_drake.station.config import (
    Irb120EgmDriver,
    Irb120LcmDriver,
    Irb120RapidDriver,
    SafetyLimits,
    StationConfig,
)
from pbts_drake.station.lcm_driver import COMMAND_CHANNEL, DecodeCommand, Irb120LcmEmulator
from pbts_drake.station.make_station import (
    Irb120ModelOf,
    MakeKinematics,
    MakeStation,
    SolveStartConfiguration,
    StationDriver,
)

pytestmark = pytest.mark.network

DRIVERS = ["rapid", "lcm", "egm"]
PERIOD = 0.01
START = list(StationConfig().start_pose)
#: The box's top 1 mm above the start pose: a 3 mm rise leaves it.
BOX_TOP_MM = START[2] + 1.0


class Rig:
    """A station on one real driver held to ``safety``, with the driver's emulator, and what went out."""

    def __init__(self, driver: str, safety: SafetyLimits):
        self.name = driver
        self.config = StationConfig()
        self.rapid = self.lcm_emulator = self.egm = None
        if driver == "rapid":
            self.rapid = RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()).start()
            host, port = self.rapid.address
            self.config.driver = Irb120RapidDriver(host=host, port=port, period_sec=PERIOD, safety=safety)
        elif driver == "lcm":
            self.config.driver = Irb120LcmDriver(period_sec=PERIOD, safety=safety)
            self.config.lcm_buses = {"default": DrakeLcmParams(lcm_url="memq://")}
        else:  # the robot streams from its own thread; generous timing for a loaded machine
            port = free_udp_port()
            self.config.driver = Irb120EgmDriver(port=port, receive_timeout_sec=2.0, max_delay_sec=1.0, safety=safety)
            self.egm = EgmEmulator(("127.0.0.1", port), model=Irb120ModelOf()).start()
        self.station = MakeStation(self.config)
        self.driver = StationDriver(self.station)
        if driver == "lcm":  # the robot end, on the driver's own memq bus
            kinematics = self.driver.kinematics
            self.lcm_emulator = Irb120LcmEmulator(self.driver.lcm, kinematics,
                                                  SolveStartConfiguration(kinematics, self.config))
            self.lcm_commands = _recorder(self.driver.lcm, COMMAND_CHANNEL, lcmt_iiwa_command)
            self.lcm_emulator.Step(0.0)
        self.simulator = Simulator(self.station)
        self.context = self.simulator.get_mutable_context()
        self.command(START)
        self.simulator.Initialize()

    def command(self, pose6) -> None:
        self.station.GetInputPort("irb120.X_BS_command").FixValue(self.context, to_transform(pose6))

    def advance(self, seconds: float) -> None:
        t_end = self.context.get_time() + seconds
        while self.context.get_time() < t_end - 1e-9:
            self.simulator.AdvanceTo(min(self.context.get_time() + PERIOD, t_end))
            if self.lcm_emulator is not None:
                self.lcm_emulator.Step(PERIOD)

    def sent(self) -> list[np.ndarray]:
        """What the arm has received: the MoveL poses (x, y, z mm; quaternion), or the joint targets (rad)."""
        if self.rapid is not None:
            return [np.frombuffer(raw[2:], ">f4").astype(float) for raw in self.rapid.wire_log
                    if int.from_bytes(raw[:2], "big") == Command.MOVE_LINEAR]
        if self.lcm_emulator is not None:
            self.driver.lcm.HandleSubscriptions(0)
            return [DecodeCommand(m) for m in self.lcm_commands]
        return [np.asarray(m.q) for m in self.egm.received]

    def sent_count(self) -> int:
        """How many commands the driver has sent (EGM's own count: datagrams may still be on their way)."""
        return self.driver.counts["sent"] if self.egm is not None else len(self.sent())

    def close(self) -> None:
        self.driver.Close()
        if self.rapid is not None:
            self.rapid.stop()
        if self.egm is not None:
            self.egm.stop()


@pytest.fixture(scope="module")
def margin_case():
    """A joint margin the start pose keeps and a small, in-box command whose IK solution breaks it:
    (the command, the margin, the joint that comes too close)."""
    config = StationConfig()
    kinematics = MakeKinematics(config)
    q_start = SolveStartConfiguration(kinematics, config)
    lower, upper = np.degrees(kinematics.position_lower_limits), np.degrees(kinematics.position_upper_limits)

    def clearances(q):
        return np.minimum(np.degrees(q) - lower, upper - np.degrees(q))

    candidates = [list(np.add(START, sign * step)) for step in np.eye(6) * 3.0 for sign in (1, -1)]
    q_goals = [kinematics.Solve(to_transform(pose), q_start) for pose in candidates]
    best = int(np.argmin([clearances(q).min() for q in q_goals]))
    start_clearance, goal_clearance = clearances(q_start).min(), clearances(q_goals[best]).min()
    assert start_clearance - goal_clearance > 1.0
    margin = round(0.5 * (start_clearance + goal_clearance), 1)
    return candidates[best], margin, kinematics.joint_names[int(np.argmin(clearances(q_goals[best])))]


def _words(pose6, problem: str) -> str:
    """A refusal's words: every driver's, for every limit."""
    return f"command {format_pose6(from_transform(to_transform(pose6)), 1)} (mm, deg, in B) is {problem}; " \
           "nothing was sent"


def _cases(margin_case):
    """(safety, refused command, a regular expression for the whole refusal) of each limit."""
    margin_pose, margin, joint = margin_case
    box = SafetyLimits(workspace_max_mm=[560.0, 300.0, BOX_TOP_MM])
    before, after = map(re.escape, _words(margin_pose, "@").split("@"))  # around the problem, which has numbers
    margin_words = (before + rf"solved with {joint} at -?\d+\.\d deg, \d+\.\d deg from its (lower|upper) limit "
                    rf"-?\d+\.\d deg: inside the joint margin of {re.escape(f'{margin:g}')} deg" + after)
    return {
        "box": (box, list(np.add(START, [0, 0, 3.0, 0, 0, 0])),
                re.escape(_words(np.add(START, [0, 0, 3.0, 0, 0, 0]),
                                 f"outside the workspace box [150.0, -300.0, 80.0]..[560.0, 300.0, {BOX_TOP_MM}] mm"))),
        "step": (SafetyLimits(), list(np.add(START, [12.0, 0, 0, 0, 0, 0])),
                 re.escape(_words(np.add(START, [12.0, 0, 0, 0, 0, 0]),
                                  "a step of 12.0 mm / 0.0 deg from the measured pose, over the limit of 10 mm / "
                                  "10 deg per command"))),
        "joint_margin": (SafetyLimits(joint_margin_deg=margin), margin_pose, margin_words),
    }


@pytest.fixture
def spy(monkeypatch):
    """The refusals ``ArmDriverSystem.CheckCommand`` raises, in order."""
    raised = []
    check = ArmDriverSystem.CheckCommand

    def recording(self, *args, **kwargs):
        try:
            return check(self, *args, **kwargs)
        except ArmDriverError as e:
            raised.append(e)
            raise

    monkeypatch.setattr(ArmDriverSystem, "CheckCommand", recording)
    return raised


@pytest.mark.parametrize("limit", ["box", "step", "joint_margin"])
@pytest.mark.parametrize("driver", DRIVERS)
def test_every_real_driver_refuses_by_the_same_check_in_the_same_words_and_sends_nothing(
        driver, limit, margin_case, spy):
    safety, refused, words = _cases(margin_case)[limit]
    rig = Rig(driver, safety)
    try:
        rig.advance(3 * PERIOD)
        assert rig.station.GetOutputPort("irb120.status").Eval(rig.context) == ArmStatus()
        accepted, count_before = rig.sent()[-1], rig.sent_count()  # the start pose went out
        assert spy == []
        rig.command(refused)
        error_type = type(rig.driver).refusal_error or type(rig.driver).fault_error
        with pytest.raises(error_type) as info:
            rig.advance(0.2)
        assert re.fullmatch(words, str(info.value)), str(info.value)
        assert spy and info.value is spy[-1]  # the base class's check raised it
        assert rig.driver.fault == f"{error_type.__name__}: {info.value}"
        status = rig.station.GetOutputPort("irb120.status").Eval(rig.context)
        assert status.faulted and status.message == rig.driver.fault
        # Nothing for the refused command: only the accepted one before it (which the LCM driver
        # streams once more, its publication running before the same instant's refusing update).
        assert rig.sent_count() <= count_before + (1 if driver == "lcm" else 0)
        for sent in rig.sent():
            np.testing.assert_array_equal(sent, accepted)
    finally:
        rig.close()


@pytest.mark.parametrize("tag", ["Irb120RapidDriver", "Irb120LcmDriver", "Irb120EgmDriver"])
@pytest.mark.parametrize("safety, message", [
    ("{workspace_min_mm: [0, 0, 500]}", ("safety.workspace_min_mm must be below workspace_max_mm "
                                         "[560.0, 300.0, 450.0] on every axis, got [0.0, 0.0, 500.0]")),
    ("{workspace_max_mm: [1, 2]}", "safety.workspace_max_mm must be 3 values (x, y, z mm), got [1.0, 2.0]"),
    ("{max_step_mm: -1}", "safety.max_step_mm must be a finite positive number, got -1.0"),
    ("{max_step_deg: 0}", "safety.max_step_deg must be a finite positive number, got 0.0"),
    ("{joint_margin_deg: -0.5}", "safety.joint_margin_deg must be non-negative, got -0.5"),
    ("{max_step_deg: .nan}", "safety.max_step_deg must be finite, got nan"),
])
def test_a_malformed_safety_is_refused_by_its_field_path(tag, safety, message):
    with pytest.raises(ValueError) as info:
        LoadScenario(data=f"station: {{driver: !{tag} {{safety: {safety}}}}}\n")
    assert str(info.value) == f"scenario: station.driver.{message}"


def test_safety_in_yaml_keeps_each_drivers_other_defaults():
    egm = LoadScenario(data="station: {driver: !Irb120EgmDriver {safety: {max_step_mm: 3}}}\n").station.driver
    assert egm.safety == SafetyLimits(max_step_mm=3.0, max_step_deg=5.0)  # EGM's smaller steps stay
    rapid = LoadScenario(data="station: {driver: !Irb120RapidDriver {host: 127.0.0.1, safety: {max_step_mm: 5}}}\n")
    assert rapid.station.driver.safety == SafetyLimits(max_step_mm=5.0)
    assert Irb120EgmDriver().safety == SafetyLimits(max_step_mm=5.0, max_step_deg=5.0)
    assert Irb120RapidDriver().safety == Irb120LcmDriver().safety == SafetyLimits()


def test_a_joint_margin_that_leaves_a_joint_no_room_is_refused_when_the_driver_is_built():
    config = StationConfig(driver=Irb120RapidDriver(safety=SafetyLimits(joint_margin_deg=95.0)))
    with pytest.raises(ValueError, match=r"joint_margin_deg 95 leaves no room for joint_3, whose range is 180\.0 deg"):
        MakeStation(config)
