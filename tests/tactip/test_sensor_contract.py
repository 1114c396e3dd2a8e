"""The sensor contract: the simulated TacTip and the camera behind one base class, and collection on either."""

import inspect

import cv2
import numpy as np
import pytest
from pydrake.common.yaml import yaml_dump_typed
from pydrake.systems.analysis import Simulator

from pbts_drake.apps.collect import (
    CollectionStation,
    CollectJob,
    FeatureFrames,
    LabelColumns,
    TakeSample,
    _CollectionRig,
)
from pbts_drake.apps.randomisation import SampleVariant
from pbts_drake.station import make_station
from pbts_drake.station.config import ObjectSpec, StationConfig
from pbts_drake.station.make_station import MakeStation, StationSensor
from pbts_drake.tactip import sensor_system
from pbts_drake.tactip.config import ImageProcessingConfig, TactipCamera
from pbts_drake.tactip.image_processing import process_frame
from pbts_drake.tactip.sensor_system import SENSOR_OUTPUT_PORTS, SensorFrame, TactileSensorSystem
from pbts_drake.tactip.tactip_camera import CameraStreamEnded, TactipCameraSensor
from pbts_drake.tactip.tactip_sensor import TactipSensor

SENSORS = (TactipSensor, TactipCameraSensor)
DISK = ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])  # top face at z = 0


def _stations(video):
    """A station on each sensor (the simulated arm), its sensor taking frames on demand."""
    simulated = StationConfig()
    simulated.sensor.simulate_images = False
    camera = StationConfig(sensor=TactipCamera(source=str(video), capture_on_demand=True))
    return [MakeStation(simulated), MakeStation(camera)]


def test_both_sensors_derive_from_the_contract_and_export_its_ports_in_order(video):
    assert make_station.SENSOR_OUTPUT_PORTS is sensor_system.SENSOR_OUTPUT_PORTS
    kinds = set()
    for station in _stations(video):
        with station:
            sensor = StationSensor(station)
            kinds.add(type(sensor))
            assert isinstance(sensor, TactileSensorSystem)
            names = tuple(sensor.get_output_port(i).get_name() for i in range(sensor.num_output_ports()))
            assert names == SENSOR_OUTPUT_PORTS == TactileSensorSystem.OUTPUT_PORTS
    assert kinds == set(SENSORS)


def test_both_sensors_define_capture_frame_with_the_contract_signature():
    contract = inspect.signature(TactileSensorSystem.CaptureFrame)
    assert list(contract.parameters) == ["self", "context", "draw", "noise_key"]
    for sensor in SENSORS:
        assert sensor.CaptureFrame is not TactileSensorSystem.CaptureFrame
        assert inspect.signature(sensor.CaptureFrame) == contract  # names, defaults and annotations
        assert sensor.GetFrame is not TactileSensorSystem.GetFrame
        assert list(inspect.signature(sensor.GetFrame).parameters) == ["self", "context"]
        for name in ("Close", "RelaxSkin", "GetSkinShear", "__enter__", "__exit__"):
            assert callable(getattr(sensor, name))


def test_capture_frame_takes_a_frame_into_the_context_on_either_sensor(video, video_frames):
    simulated, camera = _stations(video)
    for station in (simulated, camera):
        with station:
            sensor = StationSensor(station)
            context = sensor.GetMyMutableContextFromRoot(station.CreateDefaultContext())
            rest = sensor.GetFrame(context)
            assert isinstance(rest, SensorFrame) and rest.index == 0
            frame = sensor.CaptureFrame(context)
            assert isinstance(frame, SensorFrame) and frame.index == 1
            assert sensor.GetFrame(context) is frame
            # The outputs show the frame taken.
            tactile = sensor.GetOutputPort("tactile_image").Eval(context).data[:, :, 0]
            np.testing.assert_array_equal(tactile, frame.tactile_image)
            camera_image = sensor.GetOutputPort("camera_image").Eval(context).data[:, :, 0]
            np.testing.assert_array_equal(camera_image, frame.camera_image)
            markers = sensor.GetOutputPort("marker_positions").Eval(context).reshape(-1, 2)
            np.testing.assert_array_equal(markers, frame.marker_px)
            assert sensor.GetOutputPort("in_contact").Eval(context)[0] == float(frame.in_contact)
            # draw=False takes no frame: the one held is returned, and kept.
            assert sensor.CaptureFrame(context, draw=False, noise_key=7) is frame
            assert sensor.GetFrame(context) is frame
            sensor.RelaxSkin(context)
            second = sensor.CaptureFrame(context, noise_key=7)
            assert second.index == 2
            shear = sensor.GetSkinShear(context)
            if sensor is StationSensor(camera):
                assert shear is None
                # The video's frames in order: no frame was read for draw=False.
                np.testing.assert_array_equal(frame.camera_image, video_frames[1])
                np.testing.assert_array_equal(second.camera_image, video_frames[2])
                assert np.all(np.isnan(sensor.GetOutputPort("contact_force").Eval(context)))
            else:
                assert shear.shape == (3,) and np.all(np.isfinite(shear))
                assert frame.in_contact  # the default station starts 3 mm deep on the sphere


def test_the_camera_is_released_by_close_and_closing_twice_is_harmless(video):
    with TactipCameraSensor(TactipCamera(source=str(video), capture_on_demand=True)) as camera:
        context = camera.CreateDefaultContext()
        camera.CaptureFrame(context)
    with pytest.raises(CameraStreamEnded, match="not open"):
        camera.CaptureFrame(context)
    camera.Close()
    simulated = StationSensor(_stations(video)[0])
    with simulated as sensor:  # nothing to release: the contract's no-op
        assert sensor is simulated
    simulated.Close()


def test_a_camera_replays_a_video_from_the_frame_each_context_is_at(video, video_frames):
    """A video's k-th frame in a context is the file's frame k, however the file was read before."""
    with TactipCameraSensor(TactipCamera(source=str(video), frame_period_sec=0.1)) as camera:
        for _ in range(2):
            simulator = Simulator(camera, camera.CreateDefaultContext())
            simulator.Initialize()  # the first frame after the rest frame
            simulator.AdvanceTo(0.15)  # and the next
            np.testing.assert_array_equal(camera.GetFrame(simulator.get_context()).camera_image, video_frames[2])
        with pytest.raises(CameraStreamEnded, match=r"tactip\.avi.*ended.*after 4 frames"):
            simulator.AdvanceTo(0.35)


def test_collection_takes_a_sample_on_either_sensor(video, video_frames):
    """The collection procedure through the contract alone: the same calls on both sensors."""
    simulated = CollectionStation("surface")
    camera = CollectionStation("surface")
    camera.sensor = TactipCamera(source=str(video), capture_on_demand=True)
    for config, has_skin in ((simulated, True), (camera, False)):
        job = CollectJob("surface", 3, True, yaml_dump_typed(config))
        rig = _CollectionRig(config)
        try:
            index, png, row = TakeSample(rig, job, config, FeatureFrames(config, "surface"), 0, SampleVariant())
        finally:
            rig.close()
        assert index == 0
        assert len(row) == len(LabelColumns(has_skin))
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert image.shape == (config.sensor.image_processing.size,) * 2
        if not has_skin:  # the video's first frame after the rest frame, processed as the camera does
            np.testing.assert_array_equal(image, process_frame(video_frames[1], ImageProcessingConfig()))
        assert rig.station.closed
