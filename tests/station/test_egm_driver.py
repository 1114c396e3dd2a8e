"""The EGM driver through the station, against the EGM emulator in its own process (as a robot
controller is), on 127.0.0.1: velocity control over a degraded link, and each fault ending the run
by name with nothing sent after it.

The emulator runs as ``python -m pbts_drake.apps.egm_cli`` so that its real-time cycle is not
held up by the simulation's Python; its ``--report`` says what it received. Time bounds are
generous (a loaded machine); the checks are on what was sent and where the sensor went.
"""

import json
import signal
import socket
import subprocess
import sys

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from test_station import EXPORTED_INPUTS, EXPORTED_OUTPUTS, _ports

from pbts_drake.apps.cli import main
from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.paths import scenarios_file
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.servo.builder import BuildServoDiagram
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario, Oracle, WithVelocityControl
from pbts_drake.station.arm_driver import ArmDriverError, ArmStatus
from pbts_drake.station.config import CommandPeriod, Irb120EgmDriver, Irb120RapidDriver
from pbts_drake.station.egm_driver import EgmDriverError
from pbts_drake.station.make_station import MakeStation, StationDriver

pytestmark = pytest.mark.network

#: The degraded link of the velocity runs: 250 Hz, 4 ms latency, 1 ms jitter, 1 % loss.
LINK = ["--latency-ms", "4", "--jitter-ms", "1", "--loss", "0.01", "--seed", "1"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class EmulatorProcess:
    """``pbts egm-emulator`` in a child process, sending to 127.0.0.1:``port``."""

    def __init__(self, port, tmp_path, *flags):
        self.report_path = tmp_path / f"egm_emulator_{port}.json"
        self.log_path = tmp_path / f"egm_emulator_{port}.log"
        self._log = open(self.log_path, "w")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "pbts_drake.apps.egm_cli", "--sensor", f"127.0.0.1:{port}",
             "--report", str(self.report_path), *flags], stdout=self._log, stderr=subprocess.STDOUT)

    def stop(self) -> dict:
        """Stops it (SIGTERM: SIGINT is ignored where the test run was started in the background)
        and returns its report: cycles, sent, lost, received (EgmSensor messages)."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(timeout=30)
        finally:
            self._log.close()
        assert self.process.returncode == 0, self.log_path.read_text()
        return json.loads(self.report_path.read_text())

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait()
        self._log.close()


def egm_scenario(port, steps, **driver):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    scenario.experiment.steps = steps
    scenario.experiment.estimator = Oracle()
    # Generous timing limits: a loaded 2-core machine holds processes up by tens of ms.
    scenario.station.driver = Irb120EgmDriver(port=port, max_delay_sec=0.25, **driver)
    return WithVelocityControl(scenario, speed_mm_s=20.0)


def test_the_egm_station_exports_the_sim_ports_and_builds_without_io():
    scenario = egm_scenario(free_udp_port(), 5)
    inputs, outputs = _ports(MakeStation(scenario.station))  # binds nothing: I/O is in events
    assert inputs == EXPORTED_INPUTS and outputs == EXPORTED_OUTPUTS
    assert StationDriver(MakeStation(scenario.station)).address is None


def test_the_egm_driver_is_a_scenario_tag_and_takes_velocity_control():
    scenario = LoadScenario(data="""
station:
  driver: !Irb120EgmDriver {host: 127.0.0.1, port: 6511, period_sec: 0.008, max_lost_cycles: 3}
experiment: {controller: !VelocityPi {}}
""")
    driver = scenario.station.driver
    assert isinstance(driver, Irb120EgmDriver) and (driver.port, driver.max_lost_cycles) == (6511, 3)
    assert CommandPeriod(scenario.station) == 0.008
    assert WithVelocityControl(scenario, command_rate_hz=250).station.driver.period_sec == pytest.approx(0.004)
    scenario.station.driver = Irb120RapidDriver()
    with pytest.raises(ValueError, match="only the simulated arm"):
        scenario.validate()


@pytest.mark.parametrize("field, value", [("port", 70000), ("max_lost_cycles", -1), ("max_delay_sec", 0.0),
                                          ("safety.workspace_min_mm", [0.0, 0.0]), ("host", "")])
def test_bad_egm_settings_are_refused_by_name(field, value):
    scenario = egm_scenario(6510, 5)
    *parents, name = field.split(".")
    owner = scenario.station.driver
    for parent in parents:
        owner = getattr(owner, parent)
    setattr(owner, name, value)
    with pytest.raises(ValueError, match=f"station.driver.{field}"):
        scenario.validate()


def test_the_egm_station_moves_measures_and_refuses_an_unreachable_command(tmp_path):
    """The station contract's checks (tests/station/test_station_contract.py) on the EGM driver."""
    port = free_udp_port()
    config = egm_scenario(port, 5).station
    with EmulatorProcess(port, tmp_path) as emulator:
        station = MakeStation(config)
        driver = StationDriver(station)
        simulator = Simulator(station)
        context = simulator.get_mutable_context()
        command = station.GetInputPort("irb120.X_BS_command")
        start = to_transform(config.start_pose)
        command.FixValue(context, start)
        try:
            simulator.Initialize()
            np.testing.assert_allclose(from_transform(station.GetOutputPort("irb120.X_BS_measured").Eval(context)),
                                       config.start_pose, atol=1e-3)
            target = start @ RigidTransform([0.002, -0.001, 0.0])
            command.FixValue(context, target)
            simulator.AdvanceTo(0.3)
            X = station.GetOutputPort("irb120.X_BS_measured").Eval(context)
            assert np.linalg.norm(X.translation() - target.translation()) < 1e-5
            assert station.GetOutputPort("irb120.status").Eval(context) == ArmStatus()
            sent = driver.counts["sent"]
            command.FixValue(context, to_transform([900.0, 0.0, 200.0, 0.0, 0.0, 0.0]))  # beyond reach
            with pytest.raises(EgmDriverError, match="outside the workspace box.*nothing was sent"):
                simulator.AdvanceTo(0.4)
            status = station.GetOutputPort("irb120.status").Eval(context)
            assert status.faulted and driver.fault == status.message
            assert driver.counts["sent"] == sent
        finally:
            driver.Close()
        report = emulator.stop()
    assert report["received"] == sent
    assert driver.address is None  # the socket is released


@pytest.mark.slow
def test_velocity_control_over_a_degraded_egm_link_slides_over_the_sphere(tmp_path):
    port = free_udp_port()
    with EmulatorProcess(port, tmp_path, *LINK) as emulator:
        summary = RunServo(egm_scenario(port, 40), tmp_path / "egm")
        report = emulator.stop()
    assert summary["status"] == "completed", summary["error"]
    assert summary["station"]["arm"] == "Irb120EgmArm"
    egm = ReadTrajectory(tmp_path / "egm" / "trajectory.csv")
    sim_scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    sim_scenario.experiment.steps = 40
    RunServo(WithVelocityControl(sim_scenario, speed_mm_s=20.0), tmp_path / "sim")
    sim = ReadTrajectory(tmp_path / "sim" / "trajectory.csv")
    settled = egm["step"] > 15
    # The sim arm holds 3 mm within 0.01 mm; the link's few ms of lag cost a few hundredths more.
    assert np.abs(egm["true_z_mm"][settled] + 3).max() < 0.1
    assert np.abs(egm["true_z_mm"][settled] + 3).max() < np.abs(sim["true_z_mm"][settled] + 3).max() + 0.1
    assert np.abs(egm["true_alpha_deg"][settled]).max() < 0.5 and np.abs(egm["true_beta_deg"][settled]).max() < 0.5
    assert summary["contact_path_length_mm"] > 60
    np.testing.assert_allclose(egm["bs_x_mm"], sim["bs_x_mm"], atol=1.0)  # the same slide, a few ms behind
    # 1 % of the robot's messages were lost and tolerated; every target the driver sent arrived.
    assert report["lost"] > 0 and report["received"] > 900  # ~4 s at 250 Hz
    assert report["last_received_seqno"] == report["received"]


@pytest.mark.parametrize("fault, words", [
    (["--inject", "silent"], r"no EgmRobot message .* within receive_timeout_sec 0.3 s .*a silent peer"),
    (["--inject", "loss_burst", "--burst-cycles", "30"], r"lost 30 EgmRobot messages in a row .* max_lost_cycles 10"),
    (["--inject", "late", "--delay-ms", "600"], r"arrived \d+\.\d ms later than the fastest .* \(a late packet\)"),
    (["--inject", "motors_off"], r"the robot stopped: .* reports motors off, MCI stopped"),
    (["--inject", "mci_error"], r"the robot stopped: .* reports motors on, MCI error"),
    (["--inject", "rapid_stopped"], r"the robot stopped: .* RAPID stopped"),
], ids=["silent", "loss_burst", "late", "motors_off", "mci_error", "rapid_stopped"])
@pytest.mark.slow
def test_each_link_fault_ends_the_run_by_name_and_nothing_more_is_sent(tmp_path, fault, words):
    port = free_udp_port()
    with EmulatorProcess(port, tmp_path, *LINK, *fault, "--inject-after", "100") as emulator:
        scenario = egm_scenario(port, 30, receive_timeout_sec=0.3)
        servo = BuildServoDiagram(scenario)
        simulator = Simulator(servo.diagram)
        driver = StationDriver(servo.station)
        try:
            with pytest.raises(EgmDriverError, match=words):
                simulator.Initialize()
                for k in range(1, scenario.experiment.steps):
                    simulator.AdvanceTo(k * scenario.experiment.period_sec)
            assert driver.status.faulted and driver.status.message.startswith("EgmDriverError: ")
            sent = driver.counts["sent"]
            assert sent >= 100  # the fault came 100 replies in
            log = servo.GetLog(simulator.get_context())
            assert 2 <= len(log) < scenario.experiment.steps  # the steps before it are kept, the run cut short
            print(f"{sent} targets sent, {len(log)} steps recorded")
            with pytest.raises(ArmDriverError, match="faulted.*nothing more is sent"):
                simulator.Initialize()
            assert driver.counts["sent"] == sent
        finally:
            driver.Close()
        report = emulator.stop()
    assert report["received"] == sent  # the robot got every target the driver sent, and none after the fault


def test_pbts_servo_over_egm_from_the_command_line(tmp_path, capsys):
    port = free_udp_port()
    with EmulatorProcess(port, tmp_path, *LINK) as emulator:
        rc = main(["servo", "--robot", f"egm://127.0.0.1:{port}", "--control", "velocity", "--speed", "20",
                   "--estimator", "oracle", "--steps", "12", "--out", str(tmp_path / "run")])
        emulator.stop()
    assert rc == 0, capsys.readouterr().err
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["status"] == "completed" and saved["station"]["arm"] == "Irb120EgmArm"
    # A robot that stops part-way: exit 1, its steps kept, the summary naming the fault.
    port = free_udp_port()
    with EmulatorProcess(port, tmp_path, *LINK, "--inject", "motors_off", "--inject-after", "200") as emulator:
        rc = main(["servo", "--robot", f"egm://127.0.0.1:{port}", "--control", "velocity", "--estimator", "oracle",
                   "--steps", "30", "--out", str(tmp_path / "stopped")])
        emulator.stop()
    assert rc == 1
    saved = json.loads((tmp_path / "stopped" / "summary.json").read_text())
    assert saved["status"] == "failed" and "motors off" in saved["error"]
    assert saved["station"]["arm_status"]["faulted"]
    assert 5 <= len(ReadTrajectory(tmp_path / "stopped" / "trajectory.csv")["step"]) < 30
    assert main(["servo", "--robot", "egm:/nowhere", "--steps", "3", "--out", str(tmp_path / "bad")]) == 2
    assert "egm://HOST:PORT" in capsys.readouterr().err


@pytest.mark.parametrize("datagram", [b"robot", b"\x00garbage"], ids=["robot_message", "garbage"])
def test_a_second_sender_faults_the_run_unanswered(tmp_path, datagram):
    """Once the robot has spoken, a datagram from any other address (an EgmRobot message with the
    robot's joints, or garbage) faults the link: nothing more goes to the robot, nothing to the intruder."""
    from pbts_drake.abb.egm_protocol import RobotMessage, encode_robot

    port = free_udp_port()
    scenario = egm_scenario(port, 12)
    payload = encode_robot(RobotMessage(10_000, 4, np.zeros(6))) if datagram == b"robot" else datagram
    with EmulatorProcess(port, tmp_path) as emulator, \
            socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as intruder:
        intruder.bind(("127.0.0.1", 0))
        intruder.settimeout(0.0)
        servo = BuildServoDiagram(scenario)
        simulator = Simulator(servo.diagram)
        driver = StationDriver(servo.station)
        try:
            simulator.Initialize()
            simulator.AdvanceTo(2 * scenario.experiment.period_sec)
            intruder.sendto(payload, ("127.0.0.1", port))
            with pytest.raises(EgmDriverError, match=rf"a datagram from 127.0.0.1:{intruder.getsockname()[1]}, "
                                                     r"not the robot at 127.0.0.1:\d+: another sender"):
                for k in range(3, scenario.experiment.steps):
                    simulator.AdvanceTo(k * scenario.experiment.period_sec)
            assert driver.status.faulted
            sent = driver.counts["sent"]
            with pytest.raises(BlockingIOError):
                intruder.recv(4096)  # no joint target came back to it
        finally:
            driver.Close()
        report = emulator.stop()
    assert report["received"] == sent  # the robot got every target sent, and none after the fault


def test_a_pinned_robot_host_refuses_any_other_first_sender(tmp_path):
    port = free_udp_port()
    scenario = egm_scenario(port, 5, robot_host="127.0.0.2")
    with EmulatorProcess(port, tmp_path) as emulator:
        servo = BuildServoDiagram(scenario)
        driver = StationDriver(servo.station)
        try:
            with pytest.raises(EgmDriverError, match=r"at start-up: a datagram from 127.0.0.1:\d+, not from "
                                                     r"robot_host 127.0.0.2: another sender.*nothing more is sent"):
                Simulator(servo.diagram).Initialize()
            assert driver.counts["sent"] == 0
        finally:
            driver.Close()
        assert emulator.stop()["received"] == 0
    with pytest.raises(ValueError, match="robot_host"):
        Irb120EgmDriver(robot_host="robot.local").validate()
