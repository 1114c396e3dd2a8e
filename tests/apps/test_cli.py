"""The ``pbts`` command (servo, bench), called in-process through ``pbts_drake.apps.cli.main``.

One test runs the installed console script in a subprocess to prove the entry point works.
"""

import base64
import csv
import json
import math
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pbts_drake.apps.cli import main
from pbts_drake.core.paths import scenarios_file, sdf_dir
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.servo.trajectory_recorder import TRAJECTORY_COLUMNS

SUFFIXES = ["x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg"]
PREFIXES = ["bs", "est", "true", "err", "u"]
EXPECTED_HEADER = ["step", "t_s"] + [f"{p}_{s}" for p in PREFIXES for s in SUFFIXES] + ["force_n", "feature"]
GROUND_TRUTH_KEYS = SUFFIXES  # summary.json names the ground-truth components like the CSV suffixes


def run_cli(capsys, *args):
    """Runs ``pbts ARGS`` in-process; returns (exit code, stdout, stderr)."""
    rc = main([str(a) for a in args])
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def read_trajectory(path: Path):
    """(header, rows as list of dicts of strings) of a trajectory.csv."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader)
        rows = [dict(zip(header, row)) for row in reader]
    return header, rows


def column(rows, name):
    return np.array([float(r[name]) if r[name] != "" else math.nan for r in rows])


def pose_of(row, prefix):
    return np.array([float(row[f"{prefix}_{s}"]) for s in SUFFIXES])


def pose_arg(values):
    return ",".join(f"{v:g}" for v in values)


def paper(name):
    return LoadScenario(filename=scenarios_file(), scenario_name=name)


def servo_ok(capsys, out: Path, *args):
    """Runs ``pbts servo --out OUT ARGS`` expecting success; returns (header, rows, summary, stdout)."""
    rc, stdout, stderr = run_cli(capsys, "servo", "--out", out, *args)
    assert rc == 0, stderr
    header, rows = read_trajectory(out / "trajectory.csv")
    summary = json.loads((out / "summary.json").read_text())
    return header, rows, summary, stdout


def embedded_meshcat_commands(html: str) -> bytes:
    """The msgpack'd scene commands a Meshcat StaticHtml embeds as base64 data URLs, concatenated."""
    blobs = re.findall(r'fetch\("data:application/octet-binary;base64,([A-Za-z0-9+/=]+)"\)', html)
    return b"".join(base64.b64decode(b) for b in blobs)


# --- the default run ------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """``pbts servo --steps 12`` (the paper's sphere), run once for the tests below."""
    out = tmp_path_factory.mktemp("servo_default")
    rc = main(["servo", "--steps", "12", "--out", str(out)])
    assert rc == 0
    header, rows = read_trajectory(out / "trajectory.csv")
    return out, header, rows, json.loads((out / "summary.json").read_text())


def test_trajectory_header_is_exact(default_run):
    _, header, _, _ = default_run
    assert header == EXPECTED_HEADER
    assert TRAJECTORY_COLUMNS == EXPECTED_HEADER
    assert len(EXPECTED_HEADER) == 2 + 5 * 6 + 2  # force_n, feature


def test_trajectory_has_one_row_per_step_at_the_control_period(default_run):
    _, _, rows, summary = default_run
    assert len(rows) == 12
    assert [int(r["step"]) for r in rows] == list(range(12))
    t = column(rows, "t_s")
    assert t[0] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(np.diff(t), 0.1, atol=1e-6)
    # The TacTip's hydroelastic contact force, a few newtons at 3 mm deep.
    forces = [float(r["force_n"]) for r in rows]
    assert all(0.5 < f < 10 for f in forces)
    # Every pose column of every row holds a finite number (the sphere run never loses contact).
    for name in EXPECTED_HEADER[2:-1]:
        assert np.all(np.isfinite(column(rows, name))), name
    assert summary["steps_requested"] == 12
    assert summary["steps_recorded"] == 12
    assert summary["completed"] is True
    assert summary["error"] is None


def test_trajectory_starts_at_the_paper_start_pose(default_run):
    _, _, rows, summary = default_run
    sphere = paper("sphere")
    np.testing.assert_allclose(pose_of(rows[0], "bs"), sphere.station.start_pose, atol=1e-5)
    # The start pose is 3 mm deep on the apex: F_P_S = (0, 0, -3; 0, 0, 0).
    np.testing.assert_allclose(pose_of(rows[0], "true"), [0, 0, -3, 0, 0, 0], atol=1e-3)
    # The oracle estimate is the ground truth.
    for row in rows:
        np.testing.assert_allclose(pose_of(row, "est"), pose_of(row, "true"), atol=1e-5)
    assert summary["reference"] == pytest.approx(sphere.experiment.feature.reference)
    assert summary["feature"] == "surface"
    # The controller moves the sensor: its measured pose changes over the run.
    assert np.ptp(column(rows, "bs_x_mm")) > 1.0


def test_summary_statistics_match_the_trajectory(default_run):
    _, _, rows, summary = default_run
    for section, first in (("ground_truth", 0), ("ground_truth_after_settling", summary["settling_steps"])):
        stats = summary[section]
        assert sorted(stats) == sorted(GROUND_TRUTH_KEYS), section
        for key in GROUND_TRUTH_KEYS:
            values = column(rows, f"true_{key}")[first:]
            assert set(stats[key]) == {"mean", "std"}
            assert stats[key]["mean"] == pytest.approx(values.mean(), abs=1e-5), (section, key)
            assert stats[key]["std"] == pytest.approx(values.std(), abs=1e-5), (section, key)
            assert stats[key]["std"] >= 0


# --- flags ----------------------------------------------------------------------------------------

def test_feature_edge_uses_the_disk_scenario(tmp_path, capsys):
    _, rows, summary, _ = servo_ok(capsys, tmp_path, "--feature", "edge", "--steps", "10")
    disk = paper("disk")
    assert summary["feature"] == "edge"
    assert summary["object"].endswith("disk.sdf")
    assert set(summary["predicted_components"]) == {"x", "z", "alpha", "beta", "gamma"}
    assert summary["reference"] == pytest.approx(disk.experiment.feature.reference)
    assert len(rows) == 10
    np.testing.assert_allclose(pose_of(rows[0], "bs"), disk.station.start_pose, atol=1e-5)
    # On the rim 3 mm below the top: the edge ground truth is defined (finite) at every step.
    assert np.all(np.isfinite(column(rows, "true_x_mm")))
    assert column(rows, "true_z_mm")[0] == pytest.approx(-3.0, abs=0.05)


def test_reference_overrides_the_scenario(tmp_path, capsys):
    _, rows, summary, _ = servo_ok(capsys, tmp_path, "--reference", "2,0,-2,0,0,0", "--steps", "5")
    assert summary["reference"] == pytest.approx([2, 0, -2, 0, 0, 0])
    # At step 0, F_P_S = (0, 0, -3; 0, 0, 0), so the pose error E = inv(F_P_S) F_P_R = (2, 0, 1; 0, 0, 0).
    np.testing.assert_allclose(pose_of(rows[0], "err"), [2, 0, 1, 0, 0, 0], atol=1e-3)


def test_start_overrides_the_scenario(tmp_path, capsys):
    start = np.array(paper("sphere").station.start_pose) + [0, 0, -1, 0, 0, 0]  # 4 mm deep
    _, rows, _, _ = servo_ok(capsys, tmp_path, "--start", pose_arg(start), "--steps", "5")
    np.testing.assert_allclose(pose_of(rows[0], "bs"), start, atol=1e-5)
    assert column(rows, "true_z_mm")[0] == pytest.approx(-4.0, abs=1e-3)


def test_object_file_and_pose(tmp_path, capsys):
    sphere_sdf = sdf_dir() / "objects" / "sphere.sdf"
    assert sphere_sdf.is_file()
    shift = np.array([-10, 10, -10, 0, 0, 0], dtype=float)
    scenario = paper("sphere")
    object_pose = np.array(scenario.station.objects[0].pose) + shift
    start = np.array(scenario.station.start_pose) + shift
    _, rows, summary, _ = servo_ok(capsys, tmp_path, "--object", sphere_sdf, "--object-pose", pose_arg(object_pose),
                                   "--start", pose_arg(start), "--steps", "6")
    assert Path(summary["object"]) == sphere_sdf.resolve()
    np.testing.assert_allclose(pose_of(rows[0], "bs"), start, atol=1e-5)
    # The moved sphere is under the moved start: still 3 mm deep on its apex.
    np.testing.assert_allclose(pose_of(rows[0], "true"), [0, 0, -3, 0, 0, 0], atol=1e-3)


def test_object_pose_alone_moves_the_scenario_object(tmp_path, capsys):
    scenario = paper("sphere")
    lowered = np.array(scenario.station.objects[0].pose) + [0, 0, -1, 0, 0, 0]
    _, rows, _, _ = servo_ok(capsys, tmp_path, "--object-pose", pose_arg(lowered), "--steps", "3")
    # The object 1 mm lower makes the start pose 2 mm deep instead of 3.
    assert column(rows, "true_z_mm")[0] == pytest.approx(-2.0, abs=1e-3)


SCENARIO_YAML = """\
mine:
  station:
    objects:
    - file: package://pbts_drake/objects/sphere.sdf
      pose: {object_pose}
    start_pose: {start}
  experiment:
    feature: {{name: surface, reference: [0.5, 0, -2, 0, 0, 0]}}
    steps: 7
other:
  experiment: {{steps: 3}}
"""


def test_scenario_file_and_name(tmp_path, capsys):
    scenario = paper("sphere")
    shift = np.array([5, -5, 0, 0, 0, 0], dtype=float)
    object_pose = (np.array(scenario.station.objects[0].pose) + shift).tolist()
    start = (np.array(scenario.station.start_pose) + shift + [0, 0, 1, 0, 0, 0]).tolist()  # 2 mm deep
    path = tmp_path / "mine.yaml"
    path.write_text(SCENARIO_YAML.format(object_pose=object_pose, start=start))
    _, rows, summary, stdout = servo_ok(capsys, tmp_path / "out", "--scenario-file", path, "--scenario-name", "mine")
    assert len(rows) == 7  # the scenario's own step count
    assert summary["steps_requested"] == 7
    assert summary["reference"] == pytest.approx([0.5, 0, -2, 0, 0, 0])
    np.testing.assert_allclose(pose_of(rows[0], "bs"), start, atol=1e-5)
    assert column(rows, "true_z_mm")[0] == pytest.approx(-2.0, abs=1e-3)
    assert "7/7 steps" in stdout


def test_scenario_file_holding_one_unnamed_scenario(tmp_path, capsys):
    start = (np.array(paper("sphere").station.start_pose) + [0, 0, -1, 0, 0, 0]).tolist()
    path = tmp_path / "single.yaml"
    path.write_text(f"experiment: {{steps: 4}}\nstation: {{start_pose: {start}}}\n")
    from pbts_drake.servo.scenario import LoadScenario as load
    assert load(filename=path).experiment.steps == 4  # the library reads it
    _, rows, _, _ = servo_ok(capsys, tmp_path / "out", "--scenario-file", path)
    assert len(rows) == 4


def test_dynamic_mode(tmp_path, capsys):
    _, rows, summary, _ = servo_ok(capsys, tmp_path / "dyn", "--mode", "dynamic", "--steps", "3")
    _, kin_rows, _, _ = servo_ok(capsys, tmp_path / "kin", "--mode", "kinematic", "--steps", "3")
    assert len(rows) == 3 and summary["completed"]
    dyn = np.array([pose_of(r, "bs") for r in rows])
    kin = np.array([pose_of(r, "bs") for r in kin_rows])
    assert np.all(np.isfinite(dyn))
    # The simulated joint servos track the commands closely but not exactly (the kinematic arm is exact).
    difference = np.abs(dyn - kin).max()
    assert 0 < difference < 1.0


def test_diagram(tmp_path, capsys):
    target = tmp_path / "out.svg"
    servo_ok(capsys, tmp_path / "run", "--steps", "3", "--diagram", target)
    if shutil.which("dot"):
        text = target.read_text()
        assert text.startswith("<?xml") or "<svg" in text
        assert "<svg" in text
    else:
        assert not target.exists()
        text = target.with_suffix(".dot").read_text()
        assert "digraph" in text
    for system in ("station", "pbts_controller", "oracle_estimator", "ground_truth"):
        assert system in text, system


def test_diagram_dot_suffix_writes_graphviz_source(tmp_path, capsys):
    target = tmp_path / "out.dot"
    servo_ok(capsys, tmp_path / "run", "--steps", "2", "--diagram", target)
    text = target.read_text()
    assert "digraph" in text and "pbts_controller" in text


def test_html_replay(tmp_path, capsys):
    target = tmp_path / "replay.html"
    _, _, _, stdout = servo_ok(capsys, tmp_path / "run", "--steps", "5", "--html", target)
    assert f"wrote {target}" in stdout
    html = target.read_text()
    assert len(html) > 50_000
    assert "<html" in html.lower() and "meshcat" in html.lower()
    commands = embedded_meshcat_commands(html)
    assert commands, "the replay embeds no Meshcat scene commands"
    # The replay holds the robot, the servo path, one triad per step, and the recorded animation.
    for needle in (b"/drake/illustration/irb120", b"/drake/illustration/tactip", b"/drake/servo/path",
                   b"/drake/servo/frames/00000/surface_normal", b"/drake/servo/frames/00004/surface_normal",
                   b"set_animation"):
        assert needle in commands, needle
    assert b"/drake/servo/frames/00005" not in commands


# --- bad input ------------------------------------------------------------------------------------

def assert_clean_error(rc, out, err, *needles):
    assert rc == 2, (out, err)
    assert err.startswith("error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle.lower() in err.lower(), (needle, err)


def assert_argument_error(rc, err, option, *needles):
    """argparse's refusal of one option's value: the usage, then the option and what is wrong."""
    assert rc == 2, err
    assert "Traceback" not in err
    assert f"error: argument {option}: " in err, err
    for needle in needles:
        assert needle.lower() in err.lower(), (needle, err)


@pytest.mark.parametrize("flag", ["--start", "--reference", "--object-pose"])
def test_malformed_pose_string(tmp_path, capsys, flag):
    rc, out, err = run_cli(capsys, "servo", "--out", tmp_path, "--steps", "3", flag, "1,2,3")
    assert_argument_error(rc, err, flag, "'1,2,3'", "6 numbers")
    assert not (tmp_path / "trajectory.csv").exists()


def test_non_numeric_pose_string(tmp_path, capsys):
    rc, out, err = run_cli(capsys, "servo", "--out", tmp_path, "--steps", "3", "--start", "350,0,abc,0,0,0")
    assert_argument_error(rc, err, "--start", "cannot read pose", "abc")


def test_missing_object_file(tmp_path, capsys):
    missing = tmp_path / "no_such_object.sdf"
    rc, out, err = run_cli(capsys, "servo", "--out", tmp_path / "run", "--steps", "3", "--object", missing)
    assert_clean_error(rc, out, err, "no_such_object.sdf", "cannot load")
    assert not (tmp_path / "run" / "trajectory.csv").exists()


@pytest.mark.parametrize("text", [
    "mine:\n  experiment: {steps: [1, 2}\n",  # YAML syntax error
    "mine:\n  experiment: {steps: many}\n",   # wrong type
    "mine:\n  no_such_field: 3\n",            # unknown field
], ids=["syntax", "type", "unknown-field"])
def test_malformed_scenario_yaml(tmp_path, capsys, text):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    rc, out, err = run_cli(capsys, "servo", "--out", tmp_path / "run", "--scenario-file", path,
                           "--scenario-name", "mine")
    assert_clean_error(rc, out, err, "malformed scenario", "bad.yaml")


def test_missing_scenario_file(tmp_path, capsys):
    rc, out, err = run_cli(capsys, "servo", "--out", tmp_path / "run", "--scenario-file", tmp_path / "nope.yaml")
    assert_clean_error(rc, out, err, "nope.yaml", "does not exist")


def test_unknown_scenario_name(tmp_path, capsys):
    rc, out, err = run_cli(capsys, "servo", "--out", tmp_path / "run", "--scenario-name", "no_such_scenario")
    assert_clean_error(rc, out, err, "no scenario named 'no_such_scenario'")


def test_unreachable_start(tmp_path, capsys):
    rc, out, err = run_cli(capsys, "servo", "--out", tmp_path / "run", "--steps", "3",
                           "--start", "900,0,200,0,0,0")
    assert_clean_error(rc, out, err, "unreachable", "start pose", "900.0")
    assert not (tmp_path / "run" / "trajectory.csv").exists()


def test_unreachable_mid_run_keeps_the_recorded_rows(tmp_path, capsys):
    # 30 mm tangential steps walk the sensor around the sphere until the arm cannot follow.
    rc, out, err = run_cli(capsys, "servo", "--out", tmp_path, "--reference", "30,0,-3,0,0,0", "--steps", "60")
    assert rc == 1, (out, err)
    assert "UnreachablePoseError" in err and "stopped early" in err
    header, rows = read_trajectory(tmp_path / "trajectory.csv")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert header == EXPECTED_HEADER
    assert summary["completed"] is False
    assert summary["error"].startswith("UnreachablePoseError")
    assert "unreachable" in summary["error"]
    assert summary["steps_requested"] == 60
    assert 2 <= summary["steps_recorded"] < 60
    assert len(rows) == summary["steps_recorded"]
    assert [int(r["step"]) for r in rows] == list(range(len(rows)))
    # The rows before the failure are complete: the sensor really moved along x before it stopped.
    bs_x = column(rows, "bs_x_mm")
    assert np.all(np.isfinite(bs_x))
    assert bs_x[-1] - bs_x[0] > 30.0
    assert f"{len(rows)}/60 steps" in out


# --- bench ----------------------------------------------------------------------------------------

@pytest.mark.slow
def test_bench(tmp_path, capsys):
    target = tmp_path / "sub" / "bench.json"  # the folder does not exist yet
    speed_paths = tmp_path / "speed_paths.json"
    speed_paths.write_text(json.dumps({"method": "alternating runs", "paths": [
        {"path": "a table", "decision": "removed", "change": "abc1234",
         "sphere": {"with_ms": 3.0, "without_ms": 3.03}, "disk": {"with_ms": 4.0, "without_ms": 3.96}}]}))
    report = tmp_path / "docs" / "performance.md"
    rc, out, err = run_cli(capsys, "bench", "--repeats", "1", "--out", target, "--report", report,
                           "--speed-paths", speed_paths)
    assert rc == 0, err
    results = json.loads(target.read_text())
    figures = {f["name"]: f for f in results["figures"]}
    assert isinstance(results["figures"], list) and len(figures) == len(results["figures"])
    bare = "oracle servo step, sphere, kinematic (no images, no force)"
    step = figures[bare]
    assert step["unit"] == "ms"
    assert math.isfinite(step["value"]) and step["value"] > 0
    assert math.isfinite(step["first_steps"]) and step["first_steps"] > 0  # a fresh diagram's first steps
    for figure in results["figures"]:
        assert math.isfinite(figure["value"]) and figure["value"] > 0, figure
    assert figures["TacTip frames/s, sphere (primitive)"]["unit"] == "frames/s"
    assert figures["TacTip frames/s, head (11k-triangle mesh)"]["unit"] == "frames/s"
    assert results["machine"]["cpu"] and results["machine"]["cpus"] >= 1
    assert bare in out and f"wrote {target}" in out
    text = report.read_text()
    assert results["machine"]["cpu"] in text and bare in text
    assert "| a table | removed | 3.000 -> 3.030 (+1.0 %) | 4.000 -> 3.960 (-1.0 %) | abc1234 |" in text


def test_bench_times_a_peer_environment_first_steps_apart():
    """The peer's step is timed through the gym interface, its first steps apart from the rest."""
    from pbts_drake.apps.bench import FIRST_STEPS, PeerStepMs

    class SlowStart:
        """A loopback stand-in for a gym environment: its first steps take 20 ms, later ones 2 ms."""

        class action_space:
            @staticmethod
            def sample():
                return 0

        def __init__(self):
            self.steps = 0

        def reset(self):
            self.steps = 0

        def step(self, action):
            self.steps += 1
            time.sleep(0.02 if self.steps <= FIRST_STEPS else 0.002)

        def close(self):
            pass

    first, steady = PeerStepMs(SlowStart, repeats=1, steps=10)
    assert first > 15 and 1.5 < steady < first / 3


# --- the console script ---------------------------------------------------------------------------

@pytest.mark.slow
def test_console_entry_point(tmp_path):
    script = Path(sys.executable).with_name("pbts")
    command = [str(script)] if script.exists() else [sys.executable, "-m", "pbts_drake.apps.cli"]
    result = subprocess.run(command + ["servo", "--steps", "5", "--out", str(tmp_path / "run")],
                            cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "5/5 steps" in result.stdout
    _, rows = read_trajectory(tmp_path / "run" / "trajectory.csv")
    assert len(rows) == 5
