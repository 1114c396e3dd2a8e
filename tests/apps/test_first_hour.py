"""What a new user meets first: fast refusals, versions, defaults in the help, paths that resolve
wherever the user stands, small data that trains, and progress that counts true."""

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from pbts_drake.apps.cli import build_parser, main
from pbts_drake.core.paths import ResolveNetworkFolder, models_dir, sdf_dir

REPO = Path(__file__).resolve().parents[2]

#: Arguments refused before Drake or torch is imported, with what the refusal must name.
REFUSED_EARLY = [
    (["servo", "--start", "1,2,3"], "6 numbers"),
    (["servo", "--steps", "-1"], "--steps"),
    (["servo", "--speed", "0", "--control", "velocity"], "--speed"),
    (["servo", "--robot", "rapid://127.0.0.1:5000", "--control", "velocity"], "egm://"),
    (["servo", "--robot", "ftp://host"], "rapid://HOST:PORT"),
    (["servo", "--robot", "rapid://127.0.0.1:5000", "--mode", "dynamic"], "--mode"),
    (["servo", "--edge-detector", "edge_detector"], "--switch-to"),
    (["servo", "--speed", "20", "--control", "discrete"], "--speed"),
    (["servo", "--model", "no_such_network"], "no_such_network"),
    (["servo", "--object", "no_such_object.sdf"], "no_such_object.sdf"),
    (["servo", "--scenario-file", "no_such.yaml"], "no_such.yaml"),
    (["servo", "--camera", "no_such_video.avi"], "no_such_video.avi"),
    (["collect", "--feature", "edge", "--samples", "0", "--out", "x"], "--samples"),
    (["collect", "--feature", "edge", "--samples", "5", "--out", "x", "--robot", "rapid://127.0.0.1:5000"],
     "--object"),
    (["collect", "--feature", "surface", "--samples", "5", "--out", "x", "--curved", "--object",
      "package://pbts_drake/objects/disk.sdf"],
     "--curved"),
    (["render", "--pose", "0,0,1", "--out", "x"], "6 numbers"),
    (["train", "--data", "no_such_dataset", "--out", "x"], "no_such_dataset"),
    (["train", "--data", ".", "--out", "x", "--init", "no_such_model"], "no_such_model"),
    (["evaluate", "--model", "no_such_model", "--out", "x"], "no_such_model"),
]


@pytest.mark.parametrize("argv, needle", REFUSED_EARLY, ids=[" ".join(a) for a, _ in REFUSED_EARLY])
def test_bad_arguments_are_refused_before_the_heavy_imports(tmp_path, argv, needle):
    """Refused with exit 2, the problem named, and neither Drake nor torch loaded to find it out."""
    script = ("import sys; from pbts_drake.apps.cli import main; code = main(sys.argv[1:]); "
              "heavy = [m for m in ('pydrake', 'torch', 'cv2') if m in sys.modules]; "
              "print('HEAVY', heavy); sys.exit(code)")
    result = subprocess.run([sys.executable, "-c", script, *argv], cwd=tmp_path, capture_output=True, text=True)
    assert result.returncode == 2, result.stderr
    assert needle in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
    assert "HEAVY []" in result.stdout, result.stdout


def test_an_earlier_run_is_refused_before_the_heavy_imports(tmp_path):
    (tmp_path / "summary.json").write_text("{}")
    script = ("import sys; from pbts_drake.apps.cli import main; code = main(sys.argv[1:]); "
              "assert 'pydrake' not in sys.modules; sys.exit(code)")
    result = subprocess.run([sys.executable, "-c", script, "servo", "--out", str(tmp_path)], capture_output=True,
                            text=True)
    assert result.returncode == 2 and "--overwrite" in result.stderr, result.stderr


def test_version(capsys):
    assert main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("pbts 0.") and "drake 1." in out and "torch 2." in out


def _subparsers(parser: argparse.ArgumentParser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def test_every_option_has_help_that_shows_its_default():
    missing = []
    for name, sub in _subparsers(build_parser()):
        help_text = sub.format_help()
        for action in sub._actions:
            if not action.option_strings or action.help == argparse.SUPPRESS or action.dest == "help":
                continue
            if not action.help:
                missing.append(f"{name} {action.option_strings[0]}: no help")
                continue
            shown = action.default is None or action.default is False or "default" in action.help
            if not shown:
                formatted = sub._get_formatter()._get_help_string(action)
                shown = "default" in formatted
            if not shown:
                missing.append(f"{name} {action.option_strings[0]}: default {action.default!r} not shown")
        assert "usage: pbts" in help_text
    assert not missing, missing


def test_render_help_says_where_it_puts_the_object():
    parser = dict(_subparsers(build_parser()))["render"]
    assert "350,0,200" in parser.format_help() and "0,0,0,0,0,0" in parser.format_help()


def test_networks_by_folder_name_and_package(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # away from the repository
    assert ResolveNetworkFolder("edge") == models_dir() / "edge"
    assert ResolveNetworkFolder("package://pbts_drake/models/surface") == models_dir() / "surface"
    shutil.copytree(models_dir() / "edge", tmp_path / "mine" / "edge")
    assert ResolveNetworkFolder("mine/edge").resolve() == (tmp_path / "mine" / "edge").resolve()
    (tmp_path / "edge").mkdir()  # a folder of that name where the user stands comes first
    assert ResolveNetworkFolder("edge").resolve() == (tmp_path / "edge").resolve()
    for bad in ("no_such", "package://pbts_drake/models/../x", "package://pbts_drake/models/", "https://x/y"):
        with pytest.raises(ValueError, match="shipped network"):
            ResolveNetworkFolder(bad)


def test_a_scenario_file_s_paths_are_relative_to_it(tmp_path, monkeypatch):
    from pbts_drake.servo.scenario import LoadScenario

    folder = tmp_path / "lab" / "scenarios"
    folder.mkdir(parents=True)
    shutil.copy(sdf_dir() / "objects" / "disk.sdf", folder / "part.sdf")
    (folder / "my.yaml").write_text(
        "part:\n  station:\n    objects: [{file: part.sdf, pose: [350, 0, 200, 0, 0, 0]}]\n"
        "  experiment:\n    feature: {name: edge}\n    estimator: !PoseNet {model: edge}\n")
    monkeypatch.chdir(tmp_path)
    scenario = LoadScenario(filename="lab/scenarios/my.yaml", scenario_name="part")
    assert Path(scenario.station.objects[0].file) == (folder / "part.sdf").absolute()
    assert Path(scenario.experiment.estimator.model) == models_dir() / "edge"  # a shipped network by name


def test_velocity_control_slides_the_discrete_run_s_path():
    from pbts_drake.core.paths import scenarios_file
    from pbts_drake.servo.scenario import DiscreteSlideSpeed, LoadScenario, WithVelocityControl

    sphere = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    assert DiscreteSlideSpeed(sphere.experiment) == pytest.approx(10.0)  # 1 mm a 0.1 s step
    assert WithVelocityControl(sphere, 20.0, same_path=True).experiment.steps == sphere.experiment.steps // 2
    assert WithVelocityControl(sphere, 20.0).experiment.steps == sphere.experiment.steps


def test_small_data_trains_with_the_defaults(tmp_path, capsys):
    data, model = tmp_path / "data", tmp_path / "model"
    assert main(["collect", "--feature", "surface", "--samples", "30", "--seed", "3", "--out", str(data)]) == 0
    assert main(["train", "--data", str(data), "--out", str(model), "--epochs", "2", "--time-limit", "1e-9"]) == 0
    err = capsys.readouterr().err
    meta = json.loads((model / "meta.json").read_text())
    assert (meta["n_train"], meta["n_val"]) == (24, 6)  # 80/20 of all of it
    # The bar counts batches; the time limit ends it after the first epoch, full at what ran.
    assert "stopped: time_limit" in err and "1/1" in err.split("stopped: time_limit")[0].splitlines()[-1], err


def test_the_servo_bar_counts_every_step(tmp_path, capsys):
    from pbts_drake.core.paths import scenarios_file
    from pbts_drake.servo.run import RunServo
    from pbts_drake.servo.scenario import LoadScenario

    scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    scenario.experiment.steps = 4
    summary = RunServo(scenario, tmp_path, progress=True)
    assert summary["steps_recorded"] == 4
    assert "4/4" in capsys.readouterr().err


def test_meshcat_serves_until_the_end_of_input(tmp_path, capsys, monkeypatch):
    import io

    monkeypatch.setattr("sys.stdin", io.StringIO("\n"))
    assert main(["servo", "--steps", "2", "--out", str(tmp_path), "--meshcat"]) == 0
    out = capsys.readouterr().out
    assert "Meshcat: http://" in out and "press Enter to close it" in out
