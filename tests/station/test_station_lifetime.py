"""The station owns its devices (``with MakeStation(...) as station`` closes them), and keeps every
per-run value in the Context (one station simulated twice from fresh contexts runs the same)."""

import logging
import struct

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator

from pbts_drake.abb.rapid_protocol import Command, RapidClient
from pbts_drake.core.pose import to_transform
from pbts_drake.station import irb120_sim_driver
from pbts_drake.station.config import Irb120RapidDriver, ObjectSpec, StationConfig
from pbts_drake.station.make_station import MakeStation, Station, StationDriver, StationSensor
from pbts_drake.station.rapid_driver import Irb120RapidArm
from pbts_drake.tactip.config import TactipCamera
from pbts_drake.tactip.tactip_camera import CameraStreamEnded

pytestmark = pytest.mark.network

DISK = ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])  # top face at z = 0
PERIOD = 0.1


def _rig_config(emulator, video) -> StationConfig:
    """The real rig: the arm behind the RAPID emulator, the camera playing a video."""
    host, port = emulator.address
    return StationConfig(driver=Irb120RapidDriver(host=host, port=port),
                         sensor=TactipCamera(source=str(video), capture_on_demand=True))


def _start(station: Station, config: StationConfig) -> Simulator:
    """Initialises a simulation: the RAPID driver connects and moves to the start pose."""
    simulator = Simulator(station)
    station.GetInputPort("irb120.X_BS_command").FixValue(simulator.get_mutable_context(),
                                                         to_transform(config.start_pose))
    simulator.Initialize()
    return simulator


def _codes(emulator) -> list[int]:
    return [struct.unpack(">H", raw[:2])[0] for raw in emulator.wire_log]


def _assert_released(station: Station, emulator) -> None:
    """The driver closed its connection (the server serves another client) and the camera is released."""
    assert station.closed
    assert not StationDriver(station).client.connected
    with RapidClient(reply_timeout_s=5.0).connect(*emulator.address) as other:  # served once the first has gone
        assert other.get_info()
        # The station's close (99) came before the other client's request.
        assert _codes(emulator)[-2:] == [Command.CLOSE, Command.GET_INFO]
    assert emulator.connections == 2
    sensor = StationSensor(station)
    with pytest.raises(CameraStreamEnded, match="not open"):
        sensor.CaptureFrame(sensor.GetMyMutableContextFromRoot(station.CreateDefaultContext()))


def test_the_with_block_closes_the_arm_link_and_the_camera(emulator, video):
    config = _rig_config(emulator, video)
    with MakeStation(config) as station:
        assert isinstance(station, Station) and not station.closed
        simulator = _start(station, config)
        assert StationDriver(station).client.connected
        sensor = StationSensor(station)
        assert sensor.CaptureFrame(sensor.GetMyMutableContextFromRoot(simulator.get_mutable_context())).index == 1
    _assert_released(station, emulator)


def test_an_exception_in_the_block_still_closes_the_station(emulator, video):
    config = _rig_config(emulator, video)
    with pytest.raises(KeyError, match="raised in the block"), MakeStation(config) as station:
        _start(station, config)
        raise KeyError("raised in the block")
    _assert_released(station, emulator)


def test_close_is_idempotent_and_releases_the_sensor_when_the_driver_fails_to_close(emulator, video, monkeypatch):
    config = _rig_config(emulator, video)
    calls = []
    close = Irb120RapidArm.Close

    def failing_close(driver):
        calls.append(driver)
        close(driver)
        raise OSError("the link broke while closing")

    monkeypatch.setattr(Irb120RapidArm, "Close", failing_close)
    station = MakeStation(config)
    _start(station, config)
    with pytest.raises(OSError, match="while closing"):
        station.Close()
    station.Close()  # closed already: nothing more happens
    assert len(calls) == 1
    _assert_released(station, emulator)


def _run(station: Station, context, steps: int = 5):
    """Commands ``steps`` moves of 2 mm across the sphere's apex, one per frame period; returns what
    the sensor showed and the arm measured after each."""
    simulator = Simulator(station, context)
    command = station.GetInputPort("irb120.X_BS_command")
    X_start = station.GetOutputPort("irb120.X_BS_measured").Eval(context)
    command.FixValue(context, X_start)
    simulator.Initialize()
    seen = []
    for k in range(1, steps + 1):
        command.FixValue(context, X_start @ RigidTransform([0.0, 0.002 * k, 0.0]))
        simulator.AdvanceTo(k * PERIOD)
        out = {name: station.GetOutputPort(name).Eval(context) for name in (
            "tactip.camera_image", "tactip.tactile_image", "tactip.marker_positions", "tactip.in_contact",
            "irb120.X_BS_measured", "irb120.q_measured")}
        seen.append({"camera_image": out["tactip.camera_image"].data.tobytes(),
                     "tactile_image": out["tactip.tactile_image"].data.tobytes(),
                     "markers": out["tactip.marker_positions"].copy(), "in_contact": out["tactip.in_contact"][0],
                     "X_BS": out["irb120.X_BS_measured"].GetAsMatrix4(), "q": out["irb120.q_measured"].copy()})
    return seen


def test_a_station_simulated_twice_from_fresh_contexts_runs_the_same(caplog):
    """The simulated arm and sensor: the same images (bytes, camera noise included) and measured
    poses in both runs, and the arm's once-a-run warning (a move outlasting the control period)
    given in each run."""
    config = StationConfig()
    assert config.sensor.noise_std > 0  # the noise comes from the sensor's seed
    with MakeStation(config, control_period_sec=0.03) as station:
        runs = []
        for _ in range(2):
            with caplog.at_level(logging.WARNING, logger=irb120_sim_driver.__name__):
                caplog.clear()
                runs.append(_run(station, station.CreateDefaultContext()))
                lags = [r for r in caplog.records if "the arm lags its commands" in r.getMessage()]
            assert len(lags) == 1
    first, second = runs
    assert len({step["camera_image"] for step in first}) == len(first)  # the frames change as the arm moves
    assert all(step["in_contact"] == 1.0 for step in first)
    for a, b in zip(first, second):
        assert a["camera_image"] == b["camera_image"] and a["tactile_image"] == b["tactile_image"]
        np.testing.assert_array_equal(a["markers"], b["markers"])
        np.testing.assert_array_equal(a["X_BS"], b["X_BS"])
        np.testing.assert_array_equal(a["q"], b["q"])


def test_a_camera_station_simulated_twice_from_fresh_contexts_replays_the_same_frames(video, video_frames):
    """The video's position follows the context: each run sees the video from its first frame on."""
    config = StationConfig(sensor=TactipCamera(source=str(video), frame_period_sec=PERIOD))
    with MakeStation(config) as station:
        runs = [_run(station, station.CreateDefaultContext(), steps=2) for _ in range(2)]
        with pytest.raises(CameraStreamEnded):  # a third period's frame would be past the video's end
            _run(station, station.CreateDefaultContext(), steps=3)
    for run in runs:
        assert [step["camera_image"] for step in run] == [f.tobytes() for f in video_frames[2:4]]
    np.testing.assert_array_equal(runs[0][-1]["X_BS"], runs[1][-1]["X_BS"])
