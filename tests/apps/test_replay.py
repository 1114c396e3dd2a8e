"""An LCM run recorded by lcm-logger replays to the same estimates and commands."""

import shutil
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
from pydrake.lcm import DrakeLcmParams

from pbts_drake.apps.replay import ReplayLog
from pbts_drake.core.paths import scenarios_file
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario, PoseNet

UDPM = "udpm://239.255.76.67:7667?ttl=0"


def test_recorded_run_replays_to_the_same_estimates(tiny_model, tmp_path):
    pytest.importorskip("lcm", reason="the PyPI lcm package (lcm-logger) is not installed")
    logger_exe = shutil.which("lcm-logger", path=str(Path(sys.executable).parent)) or shutil.which("lcm-logger")
    if logger_exe is None:
        pytest.skip("lcm-logger is not on the PATH")
    model_dir, _ = tiny_model
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="disk")
    scenario.experiment.estimator, scenario.experiment.steps = PoseNet(model=str(model_dir)), 8
    scenario.station.driver.tcp_speed_mm_s = scenario.station.driver.angular_speed_deg_s = 500.0  # moves end within a step
    port = 7667 + int(uuid.uuid4().int % 500)  # a private port: other runs may share the group
    url = UDPM.replace("7667", str(port))
    scenario.station.lcm_buses["taps"] = DrakeLcmParams(lcm_url=url)
    scenario.experiment.lcm_bus = "taps"
    log = tmp_path / "run.lcmlog"
    recorder = subprocess.Popen([logger_exe, f"--lcm-url={url}", "-f", "-q", "--flush-interval=20",
                                 str(log)], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        time.sleep(0.5)
        scenario.validate()
        summary = RunServo(scenario, tmp_path / "run")
        time.sleep(0.5)
    finally:
        recorder.send_signal(signal.SIGINT)
        try:
            recorder.wait(timeout=5)
        except subprocess.TimeoutExpired:
            recorder.kill()
    assert summary["steps_recorded"] >= 3, summary["error"]
    result = ReplayLog(log, scenario, model_dir, tmp_path / "replay")
    assert result["steps"] >= 3
    assert result["max_estimate_difference"] < 1e-6  # mm / deg: the same estimates
    assert result["max_command_difference"] < 1e-6
    assert (tmp_path / "replay" / "replay.csv").is_file()
