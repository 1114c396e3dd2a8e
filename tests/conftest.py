import sys
from pathlib import Path

# The tests mirror the package (tests/core, tests/station, ...); the shared helpers (e.g.
# unshipped_objects) live here, and a test imports another folder's helpers by module name.
sys.path.insert(0, str(Path(__file__).parent))
sys.path[1:1] = [str(folder) for folder in sorted(Path(__file__).parent.iterdir())
                 if folder.is_dir() and folder.name != "__pycache__"]


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """A PoseNet trained for a moment on a few edge samples collected through the station
    (for plumbing tests; it is not accurate)."""
    from pbts_drake.apps.collect import Collect
    from pbts_drake.posenet.dataset import load_dataset, split
    from pbts_drake.posenet.model import preset
    from pbts_drake.posenet.train import train

    root = tmp_path_factory.mktemp("posenet")
    Collect("edge", 24, seed=5, out_dir=root / "data", progress=False)
    train_set, val_set = split(load_dataset(root / "data"), 16, 8, seed=0)
    config = preset("cpu", "edge").replace(max_epochs=1, batch_size=8)
    train(train_set, val_set, config, root / "model", progress=False)
    return root / "model", load_dataset(root / "data")


@pytest.fixture
def emulator():
    """A RAPID emulator on loopback whose moves take no time (the real rig's tests)."""
    from pbts_drake.abb.rapid_emulator import RapidEmulator
    from pbts_drake.station.make_station import Irb120ModelOf

    server = RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()).start()
    yield server
    server.stop()


@pytest.fixture(scope="session")
def video_frames():
    """Raw simulated frames: at rest, then pressed ever deeper into a disk."""
    from pbts_drake.core.pose import to_transform
    from pbts_drake.station.config import ObjectSpec
    from pbts_drake.station.tactip_rig import TactipRig

    rig = TactipRig([ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])])
    return [rig.press(to_transform([0.0, 0.0, z, 0.0, 0.0, 0.0])).camera_image for z in (10.0, -1.0, -2.0, -3.0)]


@pytest.fixture(scope="session")
def video(video_frames, tmp_path_factory):
    """The frames as a lossless video (decoded, the same bytes)."""
    import cv2

    path = tmp_path_factory.mktemp("video") / "tactip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (640, 480), False)
    for frame in video_frames:
        writer.write(frame)
    writer.release()
    return path
