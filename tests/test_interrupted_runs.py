"""Interrupted and refused runs keep every recorded step and destroy nothing (issue 19).

Each run is a real ``pbts`` process, stopped as a user would stop it: Ctrl-C (SIGINT), SIGTERM or
SIGKILL, on the simulated arm and over RAPID (the loopback emulator of the IRC5 server).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pbts_drake.cli import main
from pbts_drake.hardware.rapid_emulator import RapidEmulator
from pbts_drake.hardware.rapid_protocol import Command

SERVO = [sys.executable, "-m", "pbts_drake.cli", "servo"]


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _start_and_signal(args: list[str], out: Path, sig: signal.Signals, after_rows: int = 4,
                      timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """Starts ``pbts servo``, sends ``sig`` once ``after_rows`` rows are on disk, waits for the end."""
    process = subprocess.Popen(SERVO + args + ["--out", str(out)], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout_s
    csv_path = out / "trajectory.csv"
    while time.monotonic() < deadline and process.poll() is None:
        if csv_path.exists() and len(csv_path.read_text().splitlines()) > after_rows:
            break
        time.sleep(0.05)
    assert process.poll() is None, f"the run ended before the signal: {process.communicate()}"
    process.send_signal(sig)
    stdout, stderr = process.communicate(timeout=60)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_a_simulated_run_at_a_step_and_keeps_every_step(tmp_path, sig, code):
    out = tmp_path / "run"
    result = _start_and_signal(["--steps", "2000"], out, sig)
    assert result.returncode == code, result.stderr
    assert f"interrupted ({sig.name})" in result.stderr
    rows = _rows(out / "trajectory.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["signal"] == sig.name
    assert sig.name in summary["ended_by"]
    assert 4 <= summary["steps_recorded"] == len(rows) < 2000
    assert [int(r["step"]) for r in rows] == list(range(len(rows)))
    assert all(r["bs_z_mm"] != "" for r in rows)  # every row complete: the loop stopped between steps


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_a_run_over_rapid_with_no_further_move(tmp_path, sig, code):
    with RapidEmulator("127.0.0.1", 0, time_scale=0.0) as server:
        host, port = server.address
        out = tmp_path / "run"
        result = _start_and_signal(["--robot", f"rapid://{host}:{port}", "--steps", "2000"], out, sig)
        time.sleep(0.2)
        requests = list(server.wire_log)
    assert result.returncode == code, result.stderr
    rows = _rows(out / "trajectory.csv")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["signal"] == sig.name and summary["steps_recorded"] == len(rows) >= 4
    codes = [int.from_bytes(r[:2], "big") for r in requests]
    moves = codes.count(Command.MOVE_LINEAR)
    # One MoveL to the start, then at most one per recorded step: no move went unrecorded.
    assert 2 <= moves <= len(rows) + 1
    assert codes[-1] == Command.CLOSE  # the driver closed the link; nothing was sent after it


def test_a_killed_run_keeps_the_rows_it_flushed(tmp_path):
    out = tmp_path / "run"
    result = _start_and_signal(["--steps", "2000"], out, signal.SIGKILL)
    assert result.returncode == -signal.SIGKILL
    rows = _rows(out / "trajectory.csv")
    assert len(rows) >= 4
    assert [int(r["step"]) for r in rows[:-1]] == list(range(len(rows) - 1))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "running"  # the summary written at the start says the run never ended


def test_an_unwritable_output_is_found_before_the_arm_moves(tmp_path, capsys):
    out = tmp_path / "run"
    (out / "trajectory.csv").mkdir(parents=True)
    with RapidEmulator("127.0.0.1", 0, time_scale=0.0) as server:
        host, port = server.address
        code = main(["servo", "--robot", f"rapid://{host}:{port}", "--steps", "5", "--out", str(out)])
        connections = server.connections
    assert code == 2
    assert "trajectory.csv is a folder" in capsys.readouterr().err
    assert connections == 0


def test_a_rerun_into_a_used_folder_destroys_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["servo", "--steps", "3", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["servo", "--steps", "5", "--out", str(out)]) == 2
    assert "give --overwrite" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert main(["servo", "--steps", "5", "--out", str(out), "--overwrite"]) == 0
    assert len(_rows(out / "trajectory.csv")) == 5


def test_outputs_are_not_written_through_symbolic_links(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me")
    for name in ("trajectory.csv", "summary.json"):
        (out / name).symlink_to(victim)
    html = tmp_path / "replay.html"
    html.symlink_to(victim)
    assert main(["servo", "--steps", "3", "--out", str(out)]) == 2
    assert "symbolic link" in capsys.readouterr().err
    assert main(["servo", "--steps", "3", "--out", str(out), "--html", str(html), "--overwrite"]) == 0
    assert victim.read_text() == "keep me"
    for path in (out / "trajectory.csv", out / "summary.json", html):
        assert path.is_file() and not path.is_symlink()
    assert "<html" in html.read_text().lower()


def test_an_interrupted_collection_exits_with_the_signal_and_resumes(tmp_path):
    out = tmp_path / "data"
    command = [sys.executable, "-m", "pbts_drake.cli", "collect", "--feature", "surface", "--samples", "400",
               "--seed", "3", "--out", str(out)]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        if (out / "labels.csv").exists() and len((out / "labels.csv").read_text().splitlines()) > 3:
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 130, stderr
    assert "the same command resumes it" in stderr
    kept = _rows(out / "labels.csv")
    assert 3 <= len(kept) < 400
    assert all((out / row["image"]).is_file() for row in kept)
