"""Physically impossible input is refused before the run, and a run that crushes the sensor fails
(issue 30, item 5)."""

from __future__ import annotations

import json

import pytest

from pbts_drake.apps.cli import main


@pytest.mark.parametrize("argv, words", [
    (["--reference=1,0,-500,0,0,0"], "its z (-500 mm) must press into the surface by at most the skin's travel"),
    (["--reference=1,0,2,0,0,0"], "must press into the surface"),
    (["--control", "velocity", "--command-rate", "1e7"], "the command rate (1e+07 Hz)"),
    (["--control", "velocity", "--frame-rate", "1e-3"], "must be in [0.1, 10000] Hz"),
], ids=["500_mm_deep", "above_the_surface", "command_rate_1e7", "frame_rate_1e-3"])
def test_an_impossible_servo_is_refused_before_the_run(tmp_path, capsys, argv, words):
    assert main(["servo", *argv, "--steps", "3", "--out", str(tmp_path / "run")]) == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_a_control_period_of_1e_300_is_refused(tmp_path, capsys):
    scenario = tmp_path / "tiny.yaml"
    scenario.write_text("station:\n  objects:\n  - file: package://pbts_drake/objects/sphere.sdf\n"
                        "    pose: [375, 0, 60, 0, 0, 0]\n  start_pose: [375, 0, 207, 0, 0, 0]\n"
                        "experiment:\n  controller: {period_sec: 1e-300}\n  steps: 3\n")
    assert main(["servo", "--scenario-file", str(scenario), "--out", str(tmp_path / "run")]) == 2
    assert "controller.period_sec must be a period in [0.0001, 10] s" in capsys.readouterr().err


def test_a_run_that_presses_the_sensor_past_its_dome_fails_and_keeps_its_steps(tmp_path, capsys):
    # The sphere's apex is at z 210 mm: a start at 188 mm is 22 mm deep, past the 20 mm dome.
    out = tmp_path / "run"
    assert main(["servo", "--start", "375,0,188,0,0,0", "--estimator", "oracle", "--steps", "5",
                 "--out", str(out)]) == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert summary["error"].startswith("TooDeepError: step 0: the sensor is 22.0 mm into the object, past its "
                                       "dome's depth of 20 mm")
    assert summary["steps_recorded"] == 1 == len((out / "trajectory.csv").read_text().splitlines()) - 1


def test_the_seed_reaches_the_simulated_sensor(tmp_path, capsys):
    """``--seed`` seeds the simulated camera's noise: another seed, other images (so other
    estimates); the same seed, the same bytes."""
    def run(seed, name):
        out = tmp_path / name
        assert main(["servo", "--estimator", "posenet", "--steps", "4", "--seed", str(seed),
                     "--out", str(out)]) == 0, capsys.readouterr().err
        return (out / "trajectory.csv").read_bytes()

    three, again, four = run(3, "a"), run(3, "b"), run(4, "c")
    assert three == again and three != four
