"""Hardware-in-the-loop: the servo over the RAPID protocol against the emulator."""

import struct

import numpy as np
import pytest
from test_station import EXPORTED_INPUTS, EXPORTED_OUTPUTS, _ports

from pbts_drake.abb.rapid_emulator import RapidEmulator
from pbts_drake.abb.rapid_protocol import Command
from pbts_drake.apps.cli import main
from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.paths import scenarios_file
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.station.config import Irb120RapidDriver
from pbts_drake.station.make_station import Irb120ModelOf, MakeStation

pytestmark = pytest.mark.network


@pytest.fixture
def emulator():
    server = RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf())
    server.start()
    yield server
    server.stop()


def _scenario(emulator, steps=30):
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    host, port = emulator.address
    scenario.station.driver = Irb120RapidDriver(host=host, port=port)
    scenario.experiment.steps = steps
    return scenario.validate()


def _moves(emulator):
    return [raw for raw in emulator.wire_log if struct.unpack(">H", raw[:2])[0] == Command.MOVE_LINEAR]


def test_hardware_station_exports_the_sim_ports(emulator):
    inputs, outputs = _ports(MakeStation(_scenario(emulator).station))
    assert inputs == EXPORTED_INPUTS and outputs == EXPORTED_OUTPUTS


def test_servo_over_rapid_traces_the_sphere_as_the_simulation_does(emulator, tmp_path):
    summary = RunServo(_scenario(emulator, 40), tmp_path / "hil")
    assert summary["completed"], summary["error"]
    hil = ReadTrajectory(tmp_path / "hil" / "trajectory.csv")
    sim_scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    sim_scenario.experiment.steps = 40
    RunServo(sim_scenario, tmp_path / "sim")
    sim = ReadTrajectory(tmp_path / "sim" / "trajectory.csv")
    assert np.max(np.abs(hil["true_z_mm"][10:] + 3)) < 0.05
    np.testing.assert_allclose(hil["bs_x_mm"], sim["bs_x_mm"], atol=0.01)
    np.testing.assert_allclose(hil["true_z_mm"], sim["true_z_mm"], atol=0.01)
    # The bytes on the wire: set-up, then one MoveL (code 2, 7 big-endian float32) per step.
    codes = [struct.unpack(">H", raw[:2])[0] for raw in emulator.wire_log]
    assert codes[:5] == [Command.GET_INFO, Command.SET_TCP, Command.SET_WORK_OBJECT, Command.SET_SPEED,
                         Command.SET_ZONE]
    moves = _moves(emulator)
    assert all(len(raw) == 2 + 7 * 4 for raw in moves)
    assert len(moves) >= 40
    x, y, z, qw, qx, qy, qz = struct.unpack(">7f", moves[-1][2:])
    assert np.isclose(qw ** 2 + qx ** 2 + qy ** 2 + qz ** 2, 1, atol=1e-5)
    assert codes[-1] == Command.CLOSE


@pytest.mark.parametrize("fault", ["close_mid_move", "ack0_next", "truncate_next_reply"])
def test_each_fault_stops_the_run_and_keeps_the_trajectory(emulator, tmp_path, fault):
    scenario = _scenario(emulator, 30)
    scenario.station.driver.move_timeout_sec = 1.0

    def arm_fault_after_moves(n):
        import threading
        import time

        def watch():
            deadline = time.monotonic() + 30
            while len(_moves(emulator)) < n and time.monotonic() < deadline:
                time.sleep(0.001)
            emulator.inject(fault)
        threading.Thread(target=watch, daemon=True).start()

    arm_fault_after_moves(10)
    summary = RunServo(scenario, tmp_path)
    assert not summary["completed"]
    assert "RapidDriverError" in summary["error"]
    rows = ReadTrajectory(tmp_path / "trajectory.csv")
    assert 5 <= len(rows["step"]) < 30
    # The faulted request is the last command: after it the wire carries at most a close (99).
    codes = [struct.unpack(">H", raw[:2])[0] for raw in emulator.wire_log]
    last_command = max(i for i, c in enumerate(codes) if c != Command.CLOSE)
    assert codes[last_command] in (Command.MOVE_LINEAR, Command.GET_JOINT_ANGLES)
    assert len(_moves(emulator)) >= 10
    assert fault.split("_")[0] in summary["error"].lower() or "connection closed" in summary["error"] \
        or "ack 0" in summary["error"].lower() or "refused" in summary["error"].lower()


def test_stall_past_the_timeout_stops_the_run(emulator, tmp_path):
    scenario = _scenario(emulator, 20)
    scenario.station.driver.move_timeout_sec = 0.3
    emulator.inject("stall_next", stall_s=2.0)  # the very first move (to the start pose) stalls
    summary = RunServo(scenario, tmp_path)
    assert "timed out" in summary["error"] or "Timeout" in summary["error"]


def test_workspace_violation_is_refused_before_a_byte_is_sent(emulator, tmp_path):
    scenario = _scenario(emulator, 60)
    scenario.station.driver.safety.workspace_max_mm = [560.0, 300.0, 450.0]
    scenario.station.driver.safety.workspace_min_mm = [150.0, -300.0, 200.0]  # the sphere run goes below 200 mm
    summary = RunServo(scenario, tmp_path)
    assert "outside the workspace box" in summary["error"]
    for raw in _moves(emulator):
        assert struct.unpack(">7f", raw[2:])[2] >= 200.0 - 1e-3  # no move below the box was sent


def test_cli_robot_flag(emulator, tmp_path, capsys):
    host, port = emulator.address
    rc = main(["servo", "--robot", f"rapid://{host}:{port}", "--steps", "12", "--out", str(tmp_path)])
    assert rc == 0, capsys.readouterr().err
    assert len(ReadTrajectory(tmp_path / "trajectory.csv")["step"]) == 12
    assert main(["servo", "--robot", "tcp://x:1", "--steps", "2", "--out", str(tmp_path)]) == 2
