"""Datasets are checked where they are reused: a collection's resume, its meta.json, training.

A resume keeps only rows a collection could have written (finite labels within the dataset's
label ranges, the image beside each); meta.json never says other than what the folder holds;
training refuses labels outside the dataset's own ranges; and the images folder is never a link
that would carry the images elsewhere. Each refusal names the file, the row or sample and what
is wrong, and changes nothing.
"""

import csv
import re
import shutil

import pytest
from test_learning import write_dataset

from pbts_drake.apps.cli import main
from pbts_drake.apps.collect import Collect
from pbts_drake.posenet.dataset import load_dataset, split
from pbts_drake.posenet.model import preset
from pbts_drake.posenet.train import train

#: A small network for the synthetic data (30 samples), as in test_learning_faults.
SMALL = ["--n-train", "20", "--n-val", "10", "--epochs", "1", "--quiet",
         "--set", "conv_layers=3", "--set", "filters=4", "--set", "dense_units=8"]


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A simulated surface collection of 10 samples."""
    out = tmp_path_factory.mktemp("collected") / "data"
    Collect("surface", 10, seed=1, out_dir=out, progress=False)
    return out


def _copy(source, tmp_path):
    target = tmp_path / "data"
    shutil.copytree(source, target)
    return target


def _set(folder, sample, column, value):
    """Writes ``value`` into sample ``sample``'s ``column`` of labels.csv."""
    path = folder / "labels.csv"
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    rows[sample + 1][rows[0].index(column)] = value
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(rows)


def _files(folder):
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _collect(folder, samples, capsys):
    """``pbts collect`` resuming the fixture's collection: exit status and stderr (no traceback)."""
    status = main(["collect", "--feature", "surface", "--samples", str(samples), "--seed", "1", "--out", str(folder)])
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return status, err


@pytest.mark.parametrize("value, message", [
    ("nan", r"line 5 \(sample 3\): z_mm = nan is not a finite number"),
    ("1e300", r"line 5 \(sample 3\): z_mm = 1e\+300 is outside the label range \[-5, -1\]"),
])
def test_a_resume_over_a_bad_label_is_refused_by_row_and_file(collected, tmp_path, value, message, capsys):
    folder = _copy(collected, tmp_path)
    _set(folder, 3, "z_mm", value)
    before = _files(folder)
    status, err = _collect(folder, 12, capsys)
    assert status == 2
    assert re.search(re.escape(f"{folder / 'labels.csv'} ") + message, err), err
    assert "cannot be resumed" in err
    assert _files(folder) == before  # nothing appended, meta.json as it was


def test_a_resume_refuses_a_non_finite_recorded_value_and_a_hole(collected, tmp_path):
    folder = _copy(collected, tmp_path)
    _set(folder, 6, "shear_x_mm", "inf")
    with pytest.raises(ValueError, match=r"line 8 \(sample 6\): shear_x_mm = inf is not a finite number"):
        Collect("surface", 12, seed=1, out_dir=folder, progress=False)
    folder = _copy(collected, tmp_path / "hole")
    (folder / "images" / "000004.png").unlink()  # not the tail: later rows are complete
    with pytest.raises(ValueError, match=r"line 6 \(sample 4\): its image .*000004.png is missing, but later rows"):
        Collect("surface", 12, seed=1, out_dir=folder, progress=False)
    assert len(load_dataset(collected)) == 10


def test_fewer_samples_than_the_folder_holds_is_refused_and_meta_stays_true(collected, tmp_path, capsys):
    folder = _copy(collected, tmp_path)
    before = _files(folder)
    status, err = _collect(folder, 6, capsys)
    assert status == 2
    assert f"{folder} already holds 10 samples, more than --samples 6: give --samples 10 or more" in err
    assert _files(folder) == before  # meta.json still says 10, as the 10 rows are
    status, _ = _collect(folder, 10, capsys)  # the same count: nothing to do, nothing changed
    assert status == 0 and _files(folder) == before


def test_a_resume_over_good_rows_still_carries_on(collected, tmp_path):
    folder = _copy(collected, tmp_path)
    meta = Collect("surface", 11, seed=1, out_dir=folder, progress=False)
    assert meta["samples"] == 11 and len(load_dataset(folder)) == 11


def test_training_refuses_labels_outside_the_datasets_ranges(tmp_path, capsys):
    data = tmp_path / "data"
    write_dataset(data, n=30, seed=3)
    _set(data, 7, "z_mm", "-400")
    out = tmp_path / "model"
    status = main(["train", "--data", str(data), "--out", str(out), *SMALL])
    err = capsys.readouterr().err
    assert status == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("pbts train: ")
    assert "sample 7" in err and "labels.csv" in err and "z_mm = -400 is outside the label range [-5, -1]" in err
    assert not out.exists()
    # The library's train() refuses it too (a dataset made in memory, e.g.).
    train_set, val_set = split(load_dataset(data), 20, 10, seed=0)
    bad = train_set if 7 in train_set.indices.tolist() else val_set
    with pytest.raises(ValueError, match=r"sample 7 .*z_mm = -400 is outside the label range \[-5, -1\]"):
        config = preset("cpu", "surface").replace(max_epochs=1, conv_layers=3, filters=4, dense_units=8)
        train(train_set, val_set, config, tmp_path / "library", progress=False)
    assert 7 in bad.indices.tolist() and not (tmp_path / "library").exists()


def test_a_collection_never_writes_through_a_linked_images_folder(tmp_path, capsys):
    victim = tmp_path / "precious"
    victim.mkdir()
    (victim / "000000.png").write_bytes(b"keep me")
    out = tmp_path / "data"
    out.mkdir()
    (out / "images").symlink_to(victim, target_is_directory=True)
    status, err = _collect(out, 2, capsys)
    assert status == 2 and f"{out / 'images'} is a symbolic link" in err, err
    assert {p.name: p.read_bytes() for p in victim.iterdir()} == {"000000.png": b"keep me"}
    assert not (out / "labels.csv").exists() and not (out / "meta.json").exists()
