"""Collection labels from the stimulus's geometry: the feature frame located on the collision
geometry at its pose, so that a label's depth is the sensor's real depth below the real surface,
on the simulated station and over the RAPID emulator with a camera (a video file)."""

import csv
import json

import cv2
import numpy as np
import pytest

from pbts_drake.apps.cli import main
from pbts_drake.apps.collect import Collect, CollectionStation, FeatureFrames, SamplePoses
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.station.config import ObjectSpec, Turntable

LABEL = ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")
MEASURED = tuple(f"bs_{c}" for c in LABEL)
TILT = float(np.radians(10.0))


def _sdf(path, size_mm=None, pose="0 0 0 0 0 0", geometry=None):
    """A one-link model: a box of ``size_mm`` (or ``geometry``) at ``pose`` (m, rad) in the model frame."""
    geometry = geometry or "<box><size>{} {} {}</size></box>".format(*(v * 1e-3 for v in size_mm))
    inertia = "<ixx>1e-3</ixx><iyy>1e-3</iyy><izz>1e-3</izz><ixy>0</ixy><ixz>0</ixz><iyz>0</iyz>"
    path.write_text(f"""<?xml version="1.0"?>
<sdf version="1.9">
  <model name="{path.stem}">
    <link name="{path.stem}">
      <inertial><mass>1.0</mass><inertia>{inertia}</inertia></inertial>
      <visual name="visual"><pose>{pose}</pose><geometry>{geometry}</geometry></visual>
      <collision name="collision"><pose>{pose}</pose><geometry>{geometry}</geometry></collision>
    </link>
  </model>
</sdf>
""")
    return str(path)


# Each surface stimulus, and its top face in its model frame: a point on it and its outward normal (mm).
SURFACES = {
    # 20 mm thick, centred on its model origin: the top 10 mm above it (the SLAB).
    "raised_box": dict(size=(80, 80, 20), pose="0 0 0 0 0 0", object_pose="350,0,100,0,0,0",
                       top_point=(0, 0, 10), normal=(0, 0, 1)),
    # A 10 mm plate turned 10 deg about x about its centre, 5 mm below the model origin.
    "tilted_plate": dict(size=(100, 100, 10), pose=f"0 0 -0.005 {TILT!r} 0 0", object_pose="350,0,200,0,0,0",
                         top_point=(0, -5 * np.sin(TILT), -5 + 5 * np.cos(TILT)),
                         normal=(0, -np.sin(TILT), np.cos(TILT))),
}


def _rows(folder):
    with open(folder / "labels.csv", newline="") as f:
        return list(csv.DictReader(f))


def _surface_in_B(name):
    """A point of the stimulus's top face and its normal in B (mm), from its known dimensions."""
    spec = SURFACES[name]
    X_BO = to_transform([float(v) for v in spec["object_pose"].split(",")])
    return X_BO @ (np.array(spec["top_point"]) * 1e-3) * 1e3, X_BO.rotation() @ np.array(spec["normal"])


def _video(path, frames):
    """A video of ``frames`` grey 640 x 480 frames of a few bright blobs (the camera's stand-in)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (640, 480), False)
    assert writer.isOpened()
    image = np.zeros((480, 640), np.uint8)
    for u in range(200, 441, 30):
        for v in range(120, 361, 30):
            cv2.circle(image, (u, v), 5, 255, -1)
    for _ in range(frames):
        writer.write(image)
    writer.release()
    return str(path)


def _collect(tmp_path, argv, rig, samples):
    """``pbts collect`` ``argv``, on the simulated station or (``rig``, an emulator) the RAPID
    emulator with a video as the camera."""
    if rig is not None:
        host, port = rig.address
        argv = argv + ["--robot", f"rapid://{host}:{port}", "--camera", _video(tmp_path / "camera.avi", samples + 2)]
    return main(["collect", *argv, "--samples", str(samples), "--seed", "3"])


@pytest.mark.parametrize("arm", ["simulated", "rapid"])
@pytest.mark.parametrize("name", sorted(SURFACES))
def test_a_surface_label_is_the_depth_below_the_real_surface(tmp_path, name, arm, request):
    spec = SURFACES[name]
    rig = request.getfixturevalue("emulator") if arm == "rapid" else None
    sdf = _sdf(tmp_path / f"{name}.sdf", spec["size"], spec["pose"])
    out = tmp_path / "data"
    samples = 3
    argv = ["--object", sdf, "--object-pose", spec["object_pose"], "--feature", "surface", "--out", str(out)]
    assert _collect(tmp_path, argv, rig, samples) == 0
    rows = _rows(out)
    assert len(rows) == samples
    point, normal = _surface_in_B(name)
    for k, row in enumerate(rows):
        label = np.array([float(row[c]) for c in LABEL])
        X_BS = to_transform([float(row[c]) for c in MEASURED])
        # The sensor's signed distance below the real top face, from the box's dimensions.
        depth = (X_BS.translation() * 1e3 - point).dot(normal)
        assert label[2] == pytest.approx(depth, abs=0.01)
        # Its tilt from the real normal is the label's (alpha, beta).
        tilt = np.degrees(np.arccos(np.clip(X_BS.rotation().col(2).dot(normal), -1, 1)))
        a, b = np.radians(label[3:5])
        assert np.degrees(np.arccos(np.cos(a) * np.cos(b))) == pytest.approx(tilt, abs=0.01)
        # The press was planned in that frame: the arm reached the drawn label (to its repeatability).
        drawn, _ = SamplePoses("surface", 3, k)
        np.testing.assert_allclose(label, drawn, atol=0.01)
        assert -5 - 0.01 <= depth <= -1 + 0.01
    (frame,) = json.loads((out / "meta.json").read_text())["feature_frames"]  # X_BF, recorded
    assert (np.array(frame[:3]) - point).dot(normal) == pytest.approx(0, abs=1e-6)  # on the real surface


PRISM = dict(size=(60, 60, 20), pose="0 0 0.015 0 0 0")  # top 25 mm above the model origin, side walls at +-30 mm
PRISM_POSE = [320.0, 0.0, 175.0, 0.0, 0.0, 20.0]


def test_an_edge_label_is_the_pose_from_the_real_rim(tmp_path):
    """A prism whose model origin is below it (its top at z = 25 mm): the rim where its model's
    x-axis leaves the side wall, at (30, 0, 25) mm in the model frame."""
    station = CollectionStation("edge")
    X_BF = to_transform(PRISM_POSE) @ to_transform([30.0, 0.0, 25.0, 0, 0, 0])
    # The model origin on the rim (the box centred 30 mm behind it) or 2 mm outside: the same frame.
    for behind_mm in (30.0, 32.0):
        shifted = _sdf(tmp_path / f"shifted_{behind_mm:g}.sdf", PRISM["size"], f"{-behind_mm * 1e-3} 0 0.015 0 0 0")
        pose = from_transform(to_transform(PRISM_POSE) @ to_transform([behind_mm, 0, 0, 0, 0, 0]))
        station.objects = [ObjectSpec(shifted, list(pose))]
        assert FeatureFrames(station, "edge")[0].IsNearlyEqualTo(X_BF, 1e-9), behind_mm
    station.objects = [ObjectSpec(_sdf(tmp_path / "prism.sdf", PRISM["size"], PRISM["pose"]), list(PRISM_POSE))]
    (located,) = FeatureFrames(station, "edge")
    assert located.IsNearlyEqualTo(X_BF, 1e-9)
    out = tmp_path / "data"
    Collect("edge", 3, seed=5, out_dir=out, station=station, progress=False)
    for k, row in enumerate(_rows(out)):
        label = np.array([float(row[c]) for c in LABEL])
        expected = from_transform(X_BF.inverse() @ to_transform([float(row[c]) for c in MEASURED]))
        np.testing.assert_allclose(label, expected, atol=0.01)
        drawn, _ = SamplePoses("edge", 5, k)
        np.testing.assert_allclose(label, drawn, atol=1e-3)
        assert label[2] < 0  # below the real top, which is 25 mm above the model frame


def _station_with(*objects):
    station = CollectionStation("surface")
    station.objects = list(objects)
    return station


def test_a_stimulus_the_press_cannot_find_is_refused_by_name(tmp_path):
    # A box 200 mm out along its model's x: its model's z-axis meets none of it.
    off_axis = _sdf(tmp_path / "off_axis.sdf", (40, 40, 20), "0.2 0 0 0 0 0")
    with pytest.raises(ValueError, match=r"object 0 \(.*off_axis.sdf at .*\): no surface to collect on"):
        FeatureFrames(_station_with(ObjectSpec(off_axis, [350, 0, 200, 0, 0, 0])), "surface")
    with pytest.raises(ValueError, match=r"object 0 .*: no edge to collect on: .* origin is .* mm outside it"):
        FeatureFrames(_station_with(ObjectSpec(off_axis, [350, 0, 200, 0, 0, 0])), "edge")
    # An edge stimulus's origin 20 mm outside its rim (2 mm is traced back: the edge test).
    beyond = _sdf(tmp_path / "beyond.sdf", (40, 40, 20), "-0.04 0 -0.01 0 0 0")
    with pytest.raises(ValueError, match=r"object 0 .*beyond.sdf.*origin is 20.0 mm outside it"):
        FeatureFrames(_station_with(ObjectSpec(beyond, [350, 0, 200, 0, 0, 0])), "edge")
    # A ball has no side wall parallel to +z: it is no edge stimulus.
    ball = _sdf(tmp_path / "ball.sdf", pose="0 0 -0.05 0 0 0", geometry="<sphere><radius>0.05</radius></sphere>")
    with pytest.raises(ValueError, match=r"object 0 .*ball.sdf.*no side wall parallel to .* tilted .* a prism"):
        FeatureFrames(_station_with(ObjectSpec(ball, [350, 0, 200, 0, 0, 0])), "edge")
    # The second object of a surface collection is named too; a moving one is refused.
    disk = ObjectSpec("package://pbts_drake/objects/disk.sdf", [350, 0, 200, 0, 0, 0])
    with pytest.raises(ValueError, match=r"object 1 \(.*off_axis.sdf"):
        FeatureFrames(_station_with(disk, ObjectSpec(off_axis, [350, 200, 200, 0, 0, 0])), "surface")
    with pytest.raises(ValueError, match=r"object 0 .* moves"):
        FeatureFrames(_station_with(ObjectSpec(disk.file, disk.pose, Turntable())), "surface")


def test_an_unlocatable_stimulus_is_refused_before_anything_reaches_the_robot(tmp_path, emulator, capsys):
    off_axis = _sdf(tmp_path / "off_axis.sdf", (40, 40, 20), "0.2 0 0 0 0 0")
    out = tmp_path / "data"
    argv = ["--object", off_axis, "--object-pose", "350,0,200,0,0,0", "--feature", "surface", "--out", str(out)]
    assert _collect(tmp_path, argv, emulator, 2) == 2
    error = capsys.readouterr().err
    assert "off_axis.sdf" in error and "no surface to collect on" in error
    assert emulator.wire_log == []  # nothing was sent: not even a connection's first request
    assert not out.exists()


def test_a_collection_resumes_only_into_labels_in_the_same_frame(tmp_path):
    spec = SURFACES["raised_box"]
    sdf = _sdf(tmp_path / "box.sdf", spec["size"], spec["pose"])
    station = _station_with(ObjectSpec(sdf, [350.0, 0.0, 100.0, 0.0, 0.0, 0.0]))
    out = tmp_path / "data"
    Collect("surface", 2, seed=1, out_dir=out, station=station, progress=False)
    meta_path, labels = out / "meta.json", out / "labels.csv"
    meta = json.loads(meta_path.read_text())
    # A folder written before the frames were recorded: its rows say which frame its labels are in.
    meta_path.write_text(json.dumps({k: v for k, v in meta.items() if k != "feature_frames"}))
    good = labels.read_text()
    rows = list(csv.reader(good.splitlines()))
    rows[2][4] = f"{float(rows[2][4]) - 10.0:.6f}"  # z in the model frame, as the model-frame convention had it
    with open(labels, "w", newline="") as f:
        csv.writer(f).writerows(rows)
    with pytest.raises(ValueError, match="another feature frame"):
        Collect("surface", 3, seed=1, out_dir=out, station=station, progress=False)
    labels.write_text(good)
    Collect("surface", 3, seed=1, out_dir=out, station=station, progress=False)
    assert len(_rows(out)) == 3 and json.loads(meta_path.read_text())["feature_frames"] == meta["feature_frames"]
    # A recorded frame other than the one located now.
    moved = json.loads(meta_path.read_text())
    moved["feature_frames"][0][2] += 1.0
    meta_path.write_text(json.dumps(moved))
    with pytest.raises(ValueError, match="other feature frames"):
        Collect("surface", 4, seed=1, out_dir=out, station=station, progress=False)
