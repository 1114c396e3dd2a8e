"""Bad input of every kind gets a one-line message, never a traceback (issue 30, item 9)."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from pbts_drake.apps.cli import main


def test_a_randomisation_file_that_is_not_yaml_is_named_with_its_line(tmp_path, capsys):
    spec = tmp_path / "levels.yaml"
    spec.write_text("pins: [127\nnoise: {\n")
    assert main(["collect", "--feature", "surface", "--samples", "2", "--randomise", str(spec),
                 "--out", str(tmp_path / "data")]) == 2
    err = capsys.readouterr().err
    assert f"--randomise {spec}: line 2: not valid YAML" in err and "Traceback" not in err


@pytest.mark.parametrize("sensor, words", [
    ("{pin_rings: 400}", "station.sensor.pin_rings must be an integer in [1, 15], got 400"),
    ("{image_width: 100000}", "station.sensor.image_width must be an integer in [1, 4096], got 100000"),
    ("{depth_image_size: 5000}", "station.sensor.depth_image_size must be an integer in [8, 512]"),
], ids=["pin_rings", "image_width", "depth_image"])
def test_a_sensor_too_large_to_simulate_is_refused_by_field(tmp_path, capsys, sensor, words):
    scenario = tmp_path / "huge.yaml"
    scenario.write_text(f"station:\n  sensor: !SimTactip {sensor}\n")
    assert main(["servo", "--scenario-file", str(scenario), "--steps", "2", "--out", str(tmp_path / "run")]) == 2
    assert words in capsys.readouterr().err


def test_a_scenario_file_of_megabytes_is_refused_at_once(tmp_path, capsys):
    scenario = tmp_path / "big.yaml"
    scenario.write_text("experiment:\n  steps: 3\n" + "# padding\n" * 200_000)
    assert main(["servo", "--scenario-file", str(scenario), "--out", str(tmp_path / "run")]) == 2
    assert "MiB, over the 1 MiB a scenario may have" in capsys.readouterr().err


def test_ctrl_c_while_loading_ends_with_one_line(tmp_path):
    """``pbts demo`` says what it runs before it loads Drake; a Ctrl-C then ends it with a line."""
    # (Ctrl-C as in a shell: a worker process may hold SIGINT ignored, which a child would inherit)
    process = subprocess.Popen([sys.executable, "-m", "pbts_drake.apps.cli", "demo", "--out", str(tmp_path / "demo")],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert process.stdout.readline().startswith("pbts demo:")  # ready: loading starts now
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=600)
    finally:
        process.kill()
    assert process.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err

