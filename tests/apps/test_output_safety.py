"""Outputs never go through a planted link, and a full disk cuts nothing in half (issue 30, item 4).

The full disk is the kernel's own: a file-size limit (RLIMIT_FSIZE) on a ``pbts servo`` child
process makes its writes fail part-way, as ENOSPC does (Python ignores SIGXFSZ, so the write
returns the error).
"""

from __future__ import annotations

import csv
import json
import resource
import subprocess
import sys

import pytest

from pbts_drake.apps import egm_cli
from pbts_drake.apps.cli import main
from pbts_drake.core.outputs import (
    DiskWriteError,
    LineWriter,
    OpenNew,
    OutputExistsError,
    ReplaceFile,
    RewriteInPlace,
    WriteResultFile,
)
from pbts_drake.servo.trajectory_recorder import TRAJECTORY_COLUMNS


@pytest.fixture
def victim(tmp_path):
    path = tmp_path / "precious.txt"
    path.write_text("keep me")
    return path


def test_bench_and_soak_refuse_a_link_at_their_outputs_before_running(tmp_path, victim, capsys):
    link = tmp_path / "link.json"
    link.symlink_to(victim)
    for argv in (["bench", "--soak", "3", "--out", str(link)], ["bench", "--out", str(link)],
                 ["bench", "--out", str(tmp_path / "b.json"), "--report", str(link)]):
        assert main(argv) == 2
        assert f"{link} is a symbolic link; nothing is written through it" in capsys.readouterr().err
    assert victim.read_text() == "keep me" and link.is_symlink() and not (tmp_path / "b.json").exists()


def test_the_egm_emulator_refuses_a_link_as_its_report(tmp_path, victim, caplog):
    link = tmp_path / "report.json"
    link.symlink_to(victim)
    assert egm_cli.main(["--sensor", "127.0.0.1:9", "--report", str(link)]) == 2
    assert "--report" in caplog.text and "is a symbolic link" in caplog.text
    assert victim.read_text() == "keep me"


def test_a_results_file_replaces_a_plain_file_and_a_link_only_when_asked(tmp_path, victim):
    plain = tmp_path / "bench.json"
    plain.write_text("{}")
    WriteResultFile(plain, '{"run": 2}')  # each run rewrites its results file
    assert json.loads(plain.read_text()) == {"run": 2}
    link = tmp_path / "link.json"
    link.symlink_to(victim)
    with pytest.raises(OutputExistsError, match="symbolic link"):
        WriteResultFile(link, "{}")
    WriteResultFile(link, '{"run": 3}', overwrite=True)
    assert not link.is_symlink() and json.loads(link.read_text()) == {"run": 3}
    assert victim.read_text() == "keep me"


def test_a_search_refuses_a_link_at_its_best_parameters_before_any_trial(tmp_path, victim):
    import torch

    from pbts_drake.posenet.dataset import TactileDataset
    from pbts_drake.posenet.model import CPU_DEFAULT
    from pbts_drake.posenet.search import BEST_PARAMS_FILE, search

    data = TactileDataset(images=torch.zeros((2, 1, 128, 128), dtype=torch.uint8), poses=torch.zeros((2, 6)),
                          displacements=torch.zeros((2, 6)), indices=torch.arange(2), meta={"feature": "surface", "components": ["z", "alpha", "beta"],
                                                                  "label_ranges": {c: [-1.0, 1.0] for c in "x y z alpha beta gamma".split()},
                                                                  "image_size": 128})
    out = tmp_path / "trials"
    out.mkdir()
    (out / BEST_PARAMS_FILE).symlink_to(victim)
    with pytest.raises(OutputExistsError, match="symbolic link"):
        search(data, data, CPU_DEFAULT["surface"], 1, storage=f"sqlite:///{tmp_path / 'study.db'}", out_dir=out)
    assert victim.read_text() == "keep me" and sorted(p.name for p in out.iterdir()) == [BEST_PARAMS_FILE]


def _run_servo_with_file_size_limit(out, limit_bytes, steps=40):
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return subprocess.run([sys.executable, "-m", "pbts_drake.apps.cli", "servo", "--estimator", "oracle", "--steps",
                           str(steps), "--out", str(out)], preexec_fn=limit, capture_output=True, text=True,
                          timeout=600)


def test_a_full_disk_mid_run_keeps_whole_rows_and_fails_the_summary_by_name(tmp_path):
    out = tmp_path / "run"
    result = _run_servo_with_file_size_limit(out, 4000)  # the header and about 11 rows fit
    assert result.returncode == 1, result.stderr
    assert f"cannot write {out / 'trajectory.csv'}: File too large" in result.stderr
    assert "Traceback" not in result.stderr
    raw = (out / "trajectory.csv").read_bytes()
    assert raw.endswith(b"\r\n")  # no half row
    rows = list(csv.reader(raw.decode().splitlines()))
    assert rows[0] == TRAJECTORY_COLUMNS and all(len(row) == len(TRAJECTORY_COLUMNS) for row in rows)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "trajectory.csv" in summary["error"]
    assert summary["steps_recorded"] == len(rows) - 1 and 5 <= len(rows) - 1 < 40


def test_a_disk_full_before_the_run_names_the_summary_and_moves_nothing(tmp_path):
    out = tmp_path / "run"
    result = _run_servo_with_file_size_limit(out, 1000)  # the header fits, the running summary does not
    assert result.returncode == 2, result.stderr
    assert f"cannot write {out / 'summary.json'}: File too large" in result.stderr
    assert "Traceback" not in result.stderr
    assert (out / "trajectory.csv").read_text().splitlines() == [",".join(TRAJECTORY_COLUMNS)]


def test_a_summary_the_disk_cannot_take_is_rewritten_in_place_never_left_running(tmp_path, monkeypatch):
    from pbts_drake.core.paths import scenarios_file
    from pbts_drake.servo import run as servo
    from pbts_drake.servo.scenario import LoadScenario, Oracle

    write = servo.WriteAtomically
    writes = []

    def full_after_the_first(path, data):
        writes.append(path)
        if len(writes) > 1:
            raise DiskWriteError(f"cannot write {path}: No space left on device")
        return write(path, data)

    monkeypatch.setattr(servo, "WriteAtomically", full_after_the_first)
    scenario = LoadScenario(filename=scenarios_file(), scenario_name="sphere")
    scenario.experiment.steps, scenario.experiment.estimator = 4, Oracle()
    summary = servo.RunServo(scenario, tmp_path / "run")
    saved = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert saved["status"] == summary["status"] == "failed"
    assert saved["error"] == f"cannot write {tmp_path / 'run' / 'summary.json'}: No space left on device"
    assert saved["steps_recorded"] == 4


def test_rewrite_in_place_falls_back_to_the_essentials_and_names_the_file(tmp_path):
    path = tmp_path / "summary.json"
    path.write_text(json.dumps({"status": "running"}))
    RewriteInPlace(path, json.dumps({"status": "failed", "big": "x" * 100_000}), json.dumps({"status": "failed"}))
    assert json.loads(path.read_text()) == {"status": "failed"}
    with pytest.raises(DiskWriteError, match=f"cannot write {path}: no room"):
        RewriteInPlace(path, "x" * 100_000, "y" * 100_000)


def test_a_line_the_disk_refuses_is_cut_off_whole(tmp_path):
    path = tmp_path / "rows.csv"
    with OpenNew(path) as f:
        lines = LineWriter(f, path)
        lines.WriteLine("a,b\r\n")
        resource_limit = resource.getrlimit(resource.RLIMIT_FSIZE)
        try:
            resource.setrlimit(resource.RLIMIT_FSIZE, (8, resource_limit[1]))
            with pytest.raises(DiskWriteError, match=rf"cannot write {path}: File too large; the 1 whole lines"):
                lines.WriteLine("1,2,3,4\r\n")  # 3 of its bytes would fit
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, resource_limit)
    assert path.read_bytes() == b"a,b\r\n"


def test_a_file_the_disk_refuses_is_not_left_half_written(tmp_path):
    path = tmp_path / "000000.png"
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)
    try:
        resource.setrlimit(resource.RLIMIT_FSIZE, (8, limit[1]))
        with pytest.raises(DiskWriteError, match=rf"cannot write {path}: File too large"):
            ReplaceFile(path, b"\x89PNG" + bytes(100))
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, limit)
    assert not path.exists()
