"""The real rig end to end, against the RAPID emulator and a camera playing a video of simulated frames."""

import csv
import json
import struct

import cv2
import numpy as np
import pytest

from pbts_drake.abb.rapid_emulator import RapidEmulator
from pbts_drake.abb.rapid_protocol import Command, decode_reply
from pbts_drake.apps.cli import main
from pbts_drake.apps.collect import SamplePoses
from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.paths import models_dir
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.station.config import ObjectSpec, StationConfig
from pbts_drake.station.make_station import Irb120ModelOf, MakeKinematics
from pbts_drake.station.tactip_rig import TactipRig

pytestmark = pytest.mark.network

DISK = ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])  # top face at z = 0
DEPTHS_MM = [-1.5, -2.0, -2.5, -3.0, -3.5, -4.0]  # of the frames after the rest frame


def write_video(path, frames):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (640, 480), False)
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path


@pytest.fixture(scope="module")
def rig():
    return TactipRig([DISK])


@pytest.fixture(scope="module")
def edge_video(rig, tmp_path_factory):
    """Raw frames on the disk's edge: at rest, then at known depths (each slid 2 mm along the edge)."""
    frames = [rig.press(to_transform([55.0, 0.0, 10.0, 0, 0, 0])).camera_image]
    for depth in DEPTHS_MM:
        frames.append(rig.slide(to_transform([55.0, -2.0, depth, 0, 0, 0]),
                                to_transform([55.0, 0.0, depth, 0, 0, 0])).camera_image)
    return write_video(tmp_path_factory.mktemp("video") / "edge.avi", frames)


def test_servo_on_the_real_rig_reads_the_video_frame_by_frame(emulator, edge_video, tmp_path, capsys):
    host, port = emulator.address
    out = tmp_path / "run"
    rc = main(["servo", "--robot", f"rapid://{host}:{port}", "--camera", str(edge_video), "--feature", "edge",
               "--estimator", "posenet", "--steps", "50", "--out", str(out)])
    stdout = capsys.readouterr().out
    assert rc == 0
    assert "video has ended" in stdout
    rows = ReadTrajectory(out / "trajectory.csv")
    assert len(rows["step"]) == len(DEPTHS_MM)  # one step per frame, every step kept
    z_mae = json.loads((models_dir() / "edge" / "test_metrics.json").read_text())["mae"]["z_mm"]
    np.testing.assert_allclose(rows["est_z_mm"], DEPTHS_MM, atol=3 * z_mae)
    assert np.all(np.isnan(rows["true_z_mm"]))  # no stimulus model: no ground truth
    summary = json.loads((out / "summary.json").read_text())
    assert summary["error"] is None and "ended" in summary["ended_by"]
    moves = [raw for raw in emulator.wire_log if struct.unpack(">H", raw[:2])[0] == Command.MOVE_LINEAR]
    assert len(moves) >= len(DEPTHS_MM)  # the arm followed the estimates


def _joints_after_move_to(emulator, X_BS) -> np.ndarray:
    """The joint angles (deg) the emulator reported right after the last MoveL to X_BS."""
    requests = [raw for raw in emulator.wire_log if struct.unpack(">H", raw[:2])[0] != Command.CLOSE]
    assert len(requests) == len(emulator.reply_log)
    target = np.concatenate([X_BS.translation() * 1e3, X_BS.rotation().ToQuaternion().wxyz()]).astype(np.float32)
    found = None
    for i, raw in enumerate(requests[:-1]):
        if struct.unpack(">H", raw[:2])[0] == Command.MOVE_LINEAR and \
                np.array_equal(np.array(struct.unpack(">7f", raw[2:]), np.float32), target):
            assert struct.unpack(">H", requests[i + 1][:2])[0] == Command.GET_JOINT_ANGLES
            found = decode_reply(Command.GET_JOINT_ANGLES, emulator.reply_log[i + 1][2:])
    assert found is not None, "no move to the labelled pose on the wire"
    return found


def _labels(folder):
    with open(folder / "labels.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    return rows


COLLECT = ["--object", "package://pbts_drake/objects/disk.sdf", "--object-pose", "350,0,200,0,0,0",
           "--feature", "surface", "--seed", "3"]


def test_collect_on_the_real_rig_labels_the_measured_pose(rig, emulator, tmp_path):
    frames = [rig.press(to_transform([0.0, 0.0, 10.0 + k, 0, 0, 0])).camera_image for k in range(5)]
    video = write_video(tmp_path / "collect.avi", frames)
    host, port = emulator.address
    robot = ["--robot", f"rapid://{host}:{port}"]
    out = tmp_path / "data"
    assert main(["collect", *robot, "--camera", str(video), *COLLECT, "--samples", "4", "--out", str(out)]) == 0
    rows = _labels(out)
    assert len(rows) == 4 and "shear_x_mm" not in rows[0]  # a real sensor: no skin state
    # The label is the emulator's own measured pose at the capture (its third move of a sample), in F.
    kinematics = MakeKinematics(StationConfig())
    X_BF = to_transform([350, 0, 200, 0, 0, 0])
    for k, row in enumerate(rows):
        label_sampled, _ = SamplePoses("surface", 3, k)
        X_BS = kinematics.CalcSensorPose(np.radians(_joints_after_move_to(emulator, X_BF @ to_transform(label_sampled))))
        expected = from_transform(X_BF.inverse() @ X_BS)
        label = [float(row[c]) for c in ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")]
        np.testing.assert_allclose(label[:3], expected[:3], atol=0.01)
        np.testing.assert_allclose(label[3:], expected[3:], atol=0.01)
        measured = [float(row[f"bs_{c}"]) for c in ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")]
        np.testing.assert_allclose(measured, from_transform(X_BS), atol=0.01)
    # The images are the video's frames after the rest frame, processed as the camera does.
    from pbts_drake.tactip.config import ImageProcessingConfig
    from pbts_drake.tactip.image_processing import process_frame
    for k in range(4):
        image = cv2.imread(str(out / f"images/{k:06d}.png"), cv2.IMREAD_GRAYSCALE)
        np.testing.assert_array_equal(image, process_frame(frames[k + 1], ImageProcessingConfig()))


def test_collect_on_the_real_rig_resumes_after_the_camera_is_lost(rig, tmp_path):
    frames = [rig.press(to_transform([0.0, 0.0, 10.0 + k, 0, 0, 0])).camera_image for k in range(7)]
    whole = write_video(tmp_path / "whole.avi", frames)
    first = write_video(tmp_path / "first.avi", frames[:4])  # the camera is lost after three samples
    rest = write_video(tmp_path / "rest.avi", frames[:1] + frames[4:])
    for name, videos in (("uninterrupted", [whole]), ("resumed", [first, rest])):
        for video, expected_rc in zip(videos, [2, 0] if len(videos) == 2 else [0]):
            with RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()) as server:
                host, port = server.address
                rc = main(["collect", "--robot", f"rapid://{host}:{port}", "--camera", str(video), *COLLECT,
                           "--samples", "6", "--out", str(tmp_path / name)])
                assert rc == expected_rc
        assert len(_labels(tmp_path / name)) == 6
    assert (tmp_path / "resumed" / "labels.csv").read_bytes() == (tmp_path / "uninterrupted" / "labels.csv").read_bytes()
    for k in range(6):
        name = f"images/{k:06d}.png"
        assert (tmp_path / "resumed" / name).read_bytes() == (tmp_path / "uninterrupted" / name).read_bytes()
