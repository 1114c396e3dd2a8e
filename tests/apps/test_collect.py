"""Data collection through the station: labels, determinism, resume, images."""

import csv
import json

import cv2
import numpy as np
import pytest

from pbts_drake.apps.collect import LABEL_RANGES, Collect, SamplePoses


def _rows(folder):
    with open(folder / "labels.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("feature", ["surface", "edge"])
def test_collect_writes_labelled_images_within_the_paper_ranges(tmp_path, feature):
    out = tmp_path / feature
    Collect(feature, 6, seed=3, out_dir=out, progress=False)
    rows = _rows(out)
    assert len(rows) == 6
    meta = json.loads((out / "meta.json").read_text())
    assert meta["feature"] == feature and meta["seed"] == 3 and meta["image_size"] == 128
    assert meta["label_ranges"] == LABEL_RANGES[feature]
    for row in rows:
        image = cv2.imread(str(out / row["image"]), cv2.IMREAD_GRAYSCALE)
        assert image.shape == (128, 128) and set(np.unique(image)) <= {0, 255}
        for c, unit in zip(("x", "y", "z", "alpha", "beta", "gamma"), ("mm", "mm", "mm", "deg", "deg", "deg")):
            lo, hi = LABEL_RANGES[feature][c]
            assert lo - 1e-9 <= float(row[f"{c}_{unit}"]) <= hi + 1e-9
        assert abs(float(row["dx_mm"])) <= 5 and float(row["dz_mm"]) == 0
    # Different samples give different images.
    images = [cv2.imread(str(out / r["image"]), cv2.IMREAD_GRAYSCALE) for r in rows]
    assert not np.array_equal(images[0], images[1])


def test_same_seed_same_data_and_interrupted_runs_resume(tmp_path):
    whole, part = tmp_path / "whole", tmp_path / "part"
    Collect("surface", 5, seed=7, out_dir=whole, progress=False)
    Collect("surface", 2, seed=7, out_dir=part, progress=False)  # "interrupted" after 2
    Collect("surface", 5, seed=7, out_dir=part, progress=False)  # resumes at 2
    assert _rows(whole) == _rows(part)
    for row in _rows(whole):
        assert np.array_equal(cv2.imread(str(whole / row["image"])), cv2.imread(str(part / row["image"])))
    other = tmp_path / "other"
    Collect("surface", 2, seed=8, out_dir=other, progress=False)
    assert _rows(other)[0]["z_mm"] != _rows(whole)[0]["z_mm"]


def test_resume_refuses_a_different_collection(tmp_path):
    Collect("surface", 2, seed=1, out_dir=tmp_path, progress=False)
    with pytest.raises(ValueError, match="different collection"):
        Collect("surface", 3, seed=2, out_dir=tmp_path, progress=False)


def test_half_written_tail_is_redone(tmp_path):
    Collect("edge", 3, seed=1, out_dir=tmp_path, progress=False)
    expected = _rows(tmp_path)
    (tmp_path / expected[-1]["image"]).unlink()  # the last image never reached the disk
    Collect("edge", 3, seed=1, out_dir=tmp_path, progress=False)
    assert _rows(tmp_path) == expected


def test_without_displacement_there_is_no_slide():
    label, shift = SamplePoses("edge", 1, 0, displacement=False)
    assert np.all(shift == 0) and np.any(label != 0)
    _, shift = SamplePoses("edge", 1, 0, displacement=True)
    assert np.any(shift != 0)


@pytest.mark.slow
def test_curved_collection_spreads_samples_over_the_disk_and_two_spheres(tmp_path):
    from pbts_drake.apps.collect import CURVED_OBJECTS, SampleObject

    curved, flat = tmp_path / "curved", tmp_path / "flat"
    n = 8
    Collect("surface", n, seed=4, out_dir=curved, progress=False, curved=True)
    Collect("surface", n, seed=4, out_dir=flat, progress=False)
    meta = json.loads((curved / "meta.json").read_text())
    assert meta["objects"][0].endswith("disk.sdf") and meta["objects"][1:] == [o.file for o in CURVED_OBJECTS]
    assert "objects" not in json.loads((flat / "meta.json").read_text())
    on = [SampleObject(4, i, 3) for i in range(n)]
    assert len(set(on)) >= 2
    # The same labels and displacements, on other objects (the skin's recorded state and where the
    # arm was differ; the labels, from the measured pose, agree to the arm's IK tolerance).
    from pbts_drake.posenet import MEASURED_COLUMNS
    from pbts_drake.posenet import SKIN_COLUMNS as skin

    assert all(name in _rows(flat)[0] for name in skin + MEASURED_COLUMNS)
    for a, b in zip(_rows(curved), _rows(flat)):
        assert a["index"] == b["index"] and a["image"] == b["image"]
        for k in a:
            if k not in skin + MEASURED_COLUMNS + ("index", "image"):
                assert float(a[k]) == pytest.approx(float(b[k]), abs=1e-4), k
    changes = []
    for i, row in enumerate(_rows(curved)):
        a = cv2.imread(str(curved / row["image"]), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(flat / row["image"]), cv2.IMREAD_GRAYSCALE)
        changes.append((on[i], float(np.mean(a != b))))
    disk = [c for o, c in changes if o == 0]
    spheres = [c for o, c in changes if o != 0]
    assert disk and spheres
    # On the disk the flat collection's image (but for the skin's history); on a sphere a smaller,
    # rounder contact.
    assert max(disk) < min(spheres), changes
    with pytest.raises(ValueError, match="surface"):
        Collect("edge", 2, seed=4, out_dir=tmp_path / "edge", progress=False, curved=True)


def test_the_skin_state_at_capture_is_recorded_and_read_as_the_skin_targets(tmp_path):
    from pbts_drake.posenet.dataset import load_dataset

    Collect("edge", 6, seed=5, out_dir=tmp_path, progress=False)
    data = load_dataset(tmp_path)
    assert data.skin is not None and data.skin.shape == (6, 3)
    skin = data.skin.numpy()
    displacement = data.displacements.numpy()
    depth = np.abs(data.poses.numpy()[:, 2])
    # Within the friction limits for (about) the label's depth, and left by the slide back from the
    # touch-down: the twist has the yaw displacement's sign, and so has the shear where it is large.
    assert np.all(np.linalg.norm(skin[:, :2], axis=1) <= 0.35 * (depth + 0.5))
    assert np.all(np.abs(skin[:, 2]) <= 1.5 * (depth + 0.5))
    moved = np.abs(displacement[:, 5]) > 1
    assert np.all(np.sign(skin[moved, 2]) == np.sign(displacement[moved, 5]))
    targets = data.skin_targets().numpy()
    np.testing.assert_allclose(targets[:, 2], skin[:, 2] / (1.5 * 5), rtol=1e-5)
