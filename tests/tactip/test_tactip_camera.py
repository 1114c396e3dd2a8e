"""The real-TacTip camera system, fed by a recorded video of simulated TacTip frames."""

import logging

import cv2
import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from pbts_drake.core.pose import to_transform
from pbts_drake.station.config import ObjectSpec
from pbts_drake.station.tactip_rig import TactipRig
from pbts_drake.tactip import tactip_camera
from pbts_drake.tactip.config import ImageProcessingConfig, TactipCamera
from pbts_drake.tactip.image_processing import process_frame
from pbts_drake.tactip.tactip_camera import TactipCameraSensor

DISK = ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])  # top face at z = 0
DEPTHS_MM = [None, None, None, 1.5, 3.0, None]  # None: 30 mm above the disk (rest); else pressed this deep
PERIOD = 0.1


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A short MJPG video of rest and pressed frames, the rig's frames and the rig."""
    rig = TactipRig([DISK])
    frames = [rig.press(to_transform([-20.0, 0.0, 30.0 if d is None else -d, 0.0, 0.0, 0.0])) for d in DEPTHS_MM]
    assert [f.in_contact for f in frames] == [d is not None for d in DEPTHS_MM]
    path = tmp_path_factory.mktemp("video") / "tactip.avi"
    height, width = frames[0].camera_image.shape
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (width, height), False)
    assert writer.isOpened()
    for frame in frames:
        writer.write(frame.camera_image)
    writer.release()
    return path, frames, rig


def _decoded_grey_frames(path):
    capture = cv2.VideoCapture(str(path))
    grey = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        grey.append(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY) if frame.ndim == 3 else frame)
    capture.release()
    return grey


def test_ports_match_the_simulated_sensor(recording):
    path, _, rig = recording
    with TactipCameraSensor(TactipCamera(source=str(path))) as camera:
        assert camera.num_input_ports() == 0
        names = [camera.get_output_port(i).get_name() for i in range(camera.num_output_ports())]
        sim = rig.sensor
        assert names == [sim.get_output_port(i).get_name() for i in range(sim.num_output_ports())]
        for name in ("marker_positions", "in_contact", "contact_force"):
            assert camera.GetOutputPort(name).size() == sim.GetOutputPort(name).size()
        context = camera.CreateDefaultContext()
        for name in ("camera_image", "tactile_image"):
            mine = camera.GetOutputPort(name).Allocate().get_value()
            theirs = sim.GetOutputPort(name).Allocate().get_value()
            assert (mine.width(), mine.height()) == (theirs.width(), theirs.height())
        assert np.all(np.isnan(camera.GetOutputPort("contact_force").Eval(context)))


def test_video_frames_through_the_pipeline(recording):
    path, frames, _ = recording
    grey = _decoded_grey_frames(path)
    assert len(grey) == len(frames)
    config = TactipCamera(source=str(path), frame_period_sec=PERIOD)
    with TactipCameraSensor(config) as camera:
        assert not camera.is_live
        simulator = Simulator(camera)
        context = simulator.get_mutable_context()
        simulator.Initialize()  # frame 0 was read when the camera was made: the reference; now frame 1
        for k, depth in enumerate(DEPTHS_MM[1:]):
            if k:
                simulator.AdvanceTo(k * PERIOD + PERIOD / 2)  # the update at k * PERIOD has run
            camera_image = camera.GetOutputPort("camera_image").Eval(context).data[:, :, 0]
            np.testing.assert_array_equal(camera_image, grey[k + 1])
            tactile = camera.GetOutputPort("tactile_image").Eval(context).data[:, :, 0]
            np.testing.assert_array_equal(tactile, process_frame(grey[k + 1], ImageProcessingConfig()))
            markers = camera.GetOutputPort("marker_positions").Eval(context).reshape(-1, 2)
            found = np.isfinite(markers[:, 0])
            in_contact = camera.GetOutputPort("in_contact").Eval(context)[0]
            assert in_contact == (1.0 if depth is not None else 0.0), f"frame {k}"
            assert np.all(np.isnan(camera.GetOutputPort("contact_force").Eval(context)))
            if depth is None:
                assert found.sum() >= 125  # ~ all 127 markers at rest
                # Mapped back to camera pixels, every blob sits on a true marker of the simulated frame.
                truth = frames[k + 1].marker_px
                error = np.linalg.norm(markers[found][:, None] - truth[None], axis=2).min(axis=1)
                assert np.max(error) < 1.5
            else:
                assert found.sum() >= 100  # most markers are still tracked while pressed
        # The reference is the first frame's markers, centre first.
        reference = camera.GetReferenceMarkers(context)
        assert np.linalg.norm(reference[0] - [319.5, 239.5]) < 2.0

        # Past the end of the video: the stream has ended, and the error names the source.
        with pytest.raises(tactip_camera.CameraStreamEnded, match=r"tactip\.avi.*ended"):
            simulator.AdvanceTo((len(DEPTHS_MM) - 1) * PERIOD + PERIOD / 2)


def test_a_bogus_source_raises_naming_it(tmp_path):
    missing = tmp_path / "no_such_video.avi"
    with pytest.raises(RuntimeError, match="no_such_video.avi"):
        TactipCameraSensor(TactipCamera(source=str(missing)))
    not_video = tmp_path / "not_a_video.avi"
    not_video.write_bytes(b"this is not a video")
    with pytest.raises(RuntimeError, match="not_a_video.avi"):
        TactipCameraSensor(TactipCamera(source=str(not_video)))


class _FakeDevice:
    """A live camera that has queued stale frames: grab() returns at once while frames are queued,
    then blocks for a fresh one; ``fail`` makes grab() fail (unplugged)."""

    instances = []

    def __init__(self, target):
        self.target, self.fail, self.settings = target, False, {}
        self.queue = [np.full((480, 640, 3), 10 * i, np.uint8) for i in range(1, 4)]  # stale: 10, 20, 30
        self.last = None
        _FakeDevice.instances.append(self)

    def isOpened(self):
        return True

    def set(self, prop, value):
        if prop == cv2.CAP_PROP_EXPOSURE:
            return False  # unsupported
        self.settings[prop] = value
        return True

    def get(self, prop):
        return {cv2.CAP_PROP_FRAME_WIDTH: 640, cv2.CAP_PROP_FRAME_HEIGHT: 480, cv2.CAP_PROP_FPS: 30.0}.get(
            prop, self.settings.get(prop, 0.0))

    def grab(self):
        if self.fail:
            return False
        if self.queue:
            self.last = self.queue.pop(0)
        else:
            import time
            time.sleep(1 / 30)
            self.last = np.full((480, 640, 3), 200, np.uint8)  # fresh
        return True

    def retrieve(self):
        return True, self.last

    def release(self):
        pass


def test_live_device_drains_stale_frames_and_reports_a_lost_camera(monkeypatch, caplog):
    monkeypatch.setattr(tactip_camera.cv2, "VideoCapture", _FakeDevice)
    with caplog.at_level(logging.WARNING, logger=tactip_camera.__name__):
        camera = TactipCameraSensor(TactipCamera(source=0, exposure=-6.0, max_drain_grabs=10))
    assert camera.is_live
    assert "exposure" in caplog.text and "device 0" in caplog.text
    device = _FakeDevice.instances[-1]
    assert device.settings[cv2.CAP_PROP_BUFFERSIZE] == 1
    grey = camera.Read()
    assert grey.shape == (480, 640) and np.all(grey == 200)  # the three stale frames were dropped
    device.fail = True
    with pytest.raises(RuntimeError, match="device 0"):
        camera.Read()
