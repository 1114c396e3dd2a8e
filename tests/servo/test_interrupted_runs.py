"""Interrupted and refused runs keep every recorded step and destroy nothing (issue 19).

Each run is a real ``pbts`` process, stopped as a user would stop it: Ctrl-C (SIGINT), SIGTERM or
SIGKILL, on the simulated arm and over RAPID (the loopback emulator of the IRC5 server).
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pbts_drake.abb.rapid_emulator import RapidEmulator
from pbts_drake.abb.rapid_protocol import Command
from pbts_drake.apps.cli import main
from pbts_drake.station.make_station import Irb120ModelOf

SERVO = [sys.executable, "-m", "pbts_drake.apps.cli", "servo"]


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


@pytest.mark.slow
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


@pytest.mark.slow
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_a_run_over_rapid_with_no_further_move(tmp_path, sig, code):
    with RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()) as server:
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
    with RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()) as server:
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
    command = [sys.executable, "-m", "pbts_drake.apps.cli", "collect", "--feature", "surface", "--samples", "400",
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


# --- parallel collection: Ctrl-C and dead workers; training: Ctrl-C --------------------------------------------

COLLECT = [sys.executable, "-m", "pbts_drake.apps.cli", "collect", "--feature", "surface", "--seed", "3", "--workers", "2"]


def _wait_for(condition, process, what: str, timeout_s: float = 120.0) -> None:
    """Waits until ``condition()`` holds (the process has announced it), failing if it ends first."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert process.poll() is None, f"the run ended before {what}: {process.returncode}"
        assert time.monotonic() < deadline, f"no {what} within {timeout_s} s"
        time.sleep(0.02)


def _row_count(out: Path) -> int:
    labels = out / "labels.csv"
    return max(0, len(labels.read_text().splitlines()) - 1) if labels.exists() else 0


def _workers_of(process) -> list:
    """The collection's worker processes (spawned children; not multiprocessing's resource tracker)."""
    import psutil

    children = psutil.Process(process.pid).children()
    return [c for c in children if "spawn_main" in " ".join(c.cmdline()) and "resource_tracker" not in
            " ".join(c.cmdline())]


def _importing_drake(workers: list) -> bool:
    """Whether both workers run and one has begun to load Drake (it is starting up)."""
    import psutil

    try:
        return len(workers) == 2 and any("pydrake" in m.path for w in workers for m in w.memory_maps())
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return False


def _check_kept_and_resume(out: Path) -> None:
    """The rows kept are whole samples 0..n-1, and the same collection resumes from them."""
    from pbts_drake.apps.collect import Collect

    kept = _rows(out / "labels.csv")
    assert [int(r["index"]) for r in kept] == list(range(len(kept)))
    assert all((out / r["image"]).is_file() for r in kept)
    Collect("surface", len(kept) + 2, seed=3, out_dir=out, progress=False, workers=2)
    resumed = _rows(out / "labels.csv")
    assert len(resumed) == len(kept) + 2 and resumed[:len(kept)] == kept


@pytest.mark.slow
@pytest.mark.parametrize("when", ["as the workers start", "mid-collection"])
def test_ctrl_c_stops_a_parallel_collection_once_and_promptly(tmp_path, when):
    """A terminal's Ctrl-C reaches the whole process group (the workers too), here as they start
    up; or the collection alone, mid-way. Either way: one stop, the signal's status, no traceback
    (from the collection or its workers), at most a few more samples written after it, and the
    samples kept resume."""
    out, log = tmp_path / "data", tmp_path / "stderr.txt"
    with open(log, "w") as stderr:
        process = subprocess.Popen(COLLECT + ["--samples", "400", "--out", str(out)], stdout=subprocess.DEVNULL,
                                   stderr=stderr, start_new_session=True)
    try:
        if when == "as the workers start":  # (they used to take it mid-import: a traceback each)
            _wait_for(lambda: _importing_drake(_workers_of(process)), process, "the workers' start")
            os.killpg(process.pid, signal.SIGINT)
            seen = 0
        else:
            _wait_for(lambda: _row_count(out) >= 3, process, "3 samples")
            seen = _row_count(out)
            process.send_signal(signal.SIGINT)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    stderr = log.read_text()
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    assert stderr.count("the collection was interrupted (SIGINT)") == 1, stderr
    assert "the same command resumes it" in stderr
    assert seen <= _row_count(out) <= seen + 10  # stopped between samples, not at the end of a chunk
    _check_kept_and_resume(out)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_a_killed_worker_ends_the_collection_by_name_and_keeps_the_samples(tmp_path):
    out, log = tmp_path / "data", tmp_path / "stderr.txt"
    with open(log, "w") as stderr:
        process = subprocess.Popen(COLLECT + ["--samples", "400", "--out", str(out)], stdout=subprocess.DEVNULL,
                                   stderr=stderr, start_new_session=True)
    try:
        _wait_for(lambda: _row_count(out) >= 3, process, "3 samples")
        workers = _workers_of(process)
        assert len(workers) == 2, workers
        victim = workers[0].pid
        os.kill(victim, signal.SIGKILL)
        process.wait(timeout=60)  # (it used to wait for the dead worker's samples for ever)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    stderr = log.read_text()
    assert process.returncode == 2, stderr
    assert "Traceback" not in stderr, stderr
    assert re.search(rf"error: WorkerFailed: collection worker \d \(pid {victim}\) was killed by SIGKILL while "
                     r"taking samples \d+-\d+.*: the collection stopped with \d+ of 400 samples in .*; the same "
                     r"command resumes it", stderr), stderr
    import psutil

    _, alive = psutil.wait_procs([w for w in workers if w.pid != victim], timeout=10)
    assert not alive  # the other worker was ended with the collection
    _check_kept_and_resume(out)


@pytest.mark.timeout(300)
def test_a_worker_that_raises_ends_the_collection_with_its_error():
    from pydrake.common.yaml import yaml_dump_typed

    from pbts_drake.apps.collect import CollectionStation, CollectJob
    from pbts_drake.apps.collect_workers import TakeSamples, WorkerFailed

    station = yaml_dump_typed(CollectionStation("edge"))
    broken = CollectJob("edge", 0, True, "not a station: [", None)
    with pytest.raises(WorkerFailed, match=r"collection worker \d \(pid \d+\) failed while starting its station: "):
        list(TakeSamples(broken, range(4), workers=2))
    far = CollectJob("edge", 0, True, station, None, ((1, 0, 0, 10.0, 0, 1, 0, 0, 0, 0, 1, 0),))  # 10 m off
    with pytest.raises(WorkerFailed, match=r"collection worker \d \(pid \d+\) failed on sample \d: ValueError: a "
                                           r"collection move of \d+ mm .* is longer than the limit"):
        list(TakeSamples(far, range(4), workers=2))


def test_ctrl_c_during_training_writes_the_best_model_so_far(tmp_path):
    from test_learning import write_dataset

    from pbts_drake.posenet.predictor import PosePredictor

    data, out, log = tmp_path / "data", tmp_path / "model", tmp_path / "stderr.txt"
    write_dataset(data, n=30, seed=3)
    command = [sys.executable, "-m", "pbts_drake.apps.cli", "train", "--data", str(data), "--out", str(out),
               "--n-train", "20", "--n-val", "10", "--epochs", "100000", "--set", "patience=100000",
               "--set", "conv_layers=3", "--set", "filters=4", "--set", "dense_units=8"]
    with open(log, "w") as stderr:
        process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr)
    try:  # the progress bar's description announces each epoch: the first is done once the second starts
        _wait_for(lambda: re.search(r"epoch ([2-9]|\d\d+)/100000", log.read_text()), process, "a second epoch")
        process.send_signal(signal.SIGINT)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    stderr = log.read_text()
    assert process.returncode == 130, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("pbts train:")]
    assert len(lines) == 1 and re.match(r"pbts train: interrupted \(SIGINT\) in epoch \d+: wrote the best model so "
                                        rf"far \(epoch \d+, validation loss .*\) to {re.escape(str(out))}$", lines[0])
    meta = json.loads((out / "meta.json").read_text())
    assert meta["stop_reason"] == "interrupted" and meta["interrupted"]["signal"] == "SIGINT"
    assert 1 <= meta["best_epoch"] <= meta["epochs_run"] < 100000
    assert meta["best_val_loss"] == min(h["val_loss"] for h in meta["history"])
    assert (out / "loss.png").is_file()
    assert PosePredictor(out).feature == "surface"  # a model that loads


def test_a_stop_request_ends_library_training_after_the_batch(tmp_path):
    """train(stop=...) stops once the flag is set (here after the second epoch) and saves the best weights."""
    from types import SimpleNamespace

    from test_learning import write_dataset

    from pbts_drake.posenet.dataset import load_dataset, split
    from pbts_drake.posenet.model import preset
    from pbts_drake.posenet.train import train

    write_dataset(tmp_path / "data", n=30, seed=3)
    train_set, val_set = split(load_dataset(tmp_path / "data"), 20, 10, seed=0)
    stop = SimpleNamespace(signal=None)

    def after_epoch(epoch, train_loss, val_loss):
        if epoch == 2:
            stop.signal = signal.SIGTERM

    config = preset("cpu", "surface").replace(max_epochs=50, patience=50, conv_layers=3, filters=4, dense_units=8)
    metrics = train(train_set, val_set, config, tmp_path / "model", progress=False, epoch_callback=after_epoch,
                    stop=stop)
    assert metrics["stop_reason"] == "interrupted" and metrics["epochs_run"] == 2
    assert metrics["interrupted"] == {"signal": "SIGTERM", "epoch": 3, "batches": 0,
                                      "of_batches": math.ceil(20 / config.batch_size)}
    assert json.loads((tmp_path / "model" / "meta.json").read_text())["stop_reason"] == "interrupted"
