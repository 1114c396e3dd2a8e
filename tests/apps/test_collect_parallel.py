"""Parallel and randomised collection: the same bytes for any split, resume, Ray, randomisation."""

import csv
import filecmp
import importlib.util
import os
import signal

import cv2
import numpy as np
import pytest

from pbts_drake.apps.collect import Collect, CollectionStation, CollectJob, FeatureFrames, TakeSample, _CollectionRig
from pbts_drake.apps.randomisation import MountError, ParseRandomisation, Randomisation, SampleVariant
from pbts_drake.servo.stop_request import Interrupted


def _rows(folder):
    with open(folder / "labels.csv", newline="") as f:
        return list(csv.DictReader(f))


def _same_files(a, b):
    """Every file of the two dataset folders, byte for byte."""
    names = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert names == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    mismatch = [str(n) for n in names if not filecmp.cmp(a / n, b / n, shallow=False)]
    assert not mismatch, mismatch


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial") / "data"
    Collect("edge", 6, seed=11, out_dir=out, progress=False)
    return out


def test_two_workers_give_the_same_bytes_as_one(tmp_path, serial):
    Collect("edge", 6, seed=11, out_dir=tmp_path / "data", progress=False, workers=2)
    _same_files(serial, tmp_path / "data")


def test_an_interrupted_parallel_collection_keeps_its_rows_and_resumes(tmp_path, serial, monkeypatch):
    import pbts_drake.apps.collect as collect

    out = tmp_path / "data"
    write = collect.ReplaceFile

    def write_then_interrupt(path, data):  # Ctrl-C as the third image is written
        write(path, data)
        if path.name == "000002.png":
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(collect, "ReplaceFile", write_then_interrupt)
    with pytest.raises(Interrupted, match="resumes"):
        Collect("edge", 6, seed=11, out_dir=out, progress=False, workers=2)
    monkeypatch.setattr(collect, "ReplaceFile", write)
    kept = _rows(out)
    assert len(kept) == 3 and kept == _rows(serial)[:3]  # nothing written is lost
    Collect("edge", 6, seed=11, out_dir=out, progress=False, workers=2)
    _same_files(serial, out)


@pytest.mark.slow
def test_a_local_ray_cluster_gives_the_same_bytes(tmp_path, serial):
    if importlib.util.find_spec("ray") is None:  # (not imported: --ray local keeps Ray on loopback before it is)
        pytest.skip("Ray is not installed (pip install 'pbts-drake[ray]')")
    Collect("edge", 6, seed=11, out_dir=tmp_path / "data", progress=False, workers=2, ray="local")
    _same_files(serial, tmp_path / "data")


def test_a_randomised_collection_records_its_parameters_per_sample(tmp_path):
    spec = tmp_path / "spec.yaml"
    spec.write_text("pins: [127, 331]\nnoise: [0.0, 6.0]\nstiffness: [1.5, 3.5]\nmounting: [1.0, 2.0]\n")
    randomisation = ParseRandomisation(str(spec))
    for out, workers in ((tmp_path / "a", 1), (tmp_path / "b", 2)):
        Collect("edge", 6, seed=2, out_dir=out, progress=False, randomise=str(spec), workers=workers)
    _same_files(tmp_path / "a", tmp_path / "b")  # the same seed: the same parameters and data, for any split
    rows = _rows(tmp_path / "a")
    import json

    assert json.loads((tmp_path / "a" / "meta.json").read_text())["randomisation"] == randomisation.meta()
    for row in rows:
        drawn = randomisation.draw(2, int(row["index"]))
        assert float(row["dr_pins"]) == drawn.pins and float(row["dr_noise_std"]) == drawn.noise
        assert float(row["dr_falloff_mm"]) == drawn.stiffness
        mount = [float(row[c]) for c in row if c.startswith("dr_mount_")]
        assert mount == pytest.approx(drawn.mounting, abs=1e-6)
        assert np.all(np.abs(mount[:3]) <= 1.0) and np.all(np.abs(mount[3:]) <= 2.0)
    assert len({r["dr_pins"] for r in rows} | {r["dr_noise_std"] for r in rows}) >= 3
    from pbts_drake.posenet.dataset import load_dataset

    assert load_dataset(tmp_path / "a").poses.shape == (6, 6)


def test_the_mounting_error_is_that_of_a_misplaced_sensor():
    """The commanded-offset mounting error senses what a station built with that
    ``mounting_offset`` senses, and the labels are what its arm measures."""
    offset = [0.8, -0.6, 0.4, 1.5, -1.0, 2.0]
    station = CollectionStation("edge")
    job = CollectJob("edge", 3, True, "", None)
    misplaced = CollectionStation("edge")
    misplaced.mount.mounting_offset = list(offset)
    from pbts_drake.station.make_station import MakeKinematics, SensorInFlange

    X_SStrue = MountError(SensorInFlange(MakeKinematics(station)), offset)
    frames = FeatureFrames(station, "edge")
    for index in (0, 1):
        _, png_a, row_a = TakeSample(_CollectionRig(station), job, station, frames, index, SampleVariant(), X_SStrue)
        _, png_b, row_b = TakeSample(_CollectionRig(misplaced), job, misplaced, frames, index, SampleVariant())
        a, b = (cv2.imdecode(np.frombuffer(p, np.uint8), cv2.IMREAD_GRAYSCALE) for p in (png_a, png_b))
        assert np.mean(a != b) < 0.002  # (identical where checked; the arms' joints differ within IK's tolerance)
        assert [float(v) for v in row_a[2:]] == pytest.approx([float(v) for v in row_b[2:]], abs=1e-5)


def test_bad_options_are_refused_clearly(tmp_path):
    with pytest.raises(ValueError, match="--workers must be a positive integer"):
        Collect("edge", 2, seed=0, out_dir=tmp_path / "w", progress=False, workers=0)
    with pytest.raises(ValueError, match="unknown parameter.*stifness.*expected some of stiffness"):
        ParseRandomisation("stifness,pins")
    with pytest.raises(ValueError, match="pin count"):
        Randomisation(pins=(127, 200))
    with pytest.raises(ValueError, match="no sphere model of radius"):
        Randomisation(curvature=(0, 100))
    with pytest.raises(ValueError, match="curvature randomisation is for the surface"):
        Collect("edge", 2, seed=0, out_dir=tmp_path / "c", progress=False, randomise="curvature")
    with pytest.raises(ValueError, match="no such file"):
        ParseRandomisation(str(tmp_path / "missing.yaml"))
    from pbts_drake.apps.cli import main

    assert main(["collect", "--feature", "edge", "--samples", "2", "--out", str(tmp_path / "x"), "--workers", "0"]) != 0
