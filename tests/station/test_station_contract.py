"""The station as a contract: every arm driver and both sensors behind the same ports.

Each driver (the simulated IRC5 kinematic and dynamic, RAPID, LCM and EGM each against its
emulator) goes through the same checks: the contract's port names, types and sizes, a move and
its measurement, and a fault. Each sensor (simulated, or the camera reading a video) gives the
station the same sensor ports.
"""

import cv2
import numpy as np
import pytest
from pydrake.lcm import DrakeLcmParams
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import PortDataType
from pydrake.systems.sensors import ImageGrey8U
from test_egm_driver import free_udp_port

from pbts_drake.abb.egm_emulator import EgmEmulator
from pbts_drake.abb.rapid_emulator import RapidEmulator
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.station.arm_driver import ARM_DRIVER_INPUT_PORTS, ARM_DRIVER_OUTPUT_PORTS, ArmStatus
from pbts_drake.station.config import (
    Irb120EgmDriver,
    Irb120LcmDriver,
    Irb120RapidDriver,
    Irb120SimDriver,
    ObjectSpec,
    StationConfig,
)
from pbts_drake.station.lcm_driver import Irb120LcmEmulator
from pbts_drake.station.make_station import (
    Irb120ModelOf,
    MakeStation,
    SolveStartConfiguration,
    StationDriver,
    StationSensor,
)
from pbts_drake.station.tactip_rig import TactipRig
from pbts_drake.tactip.config import TactipCamera

DRIVERS = ["sim_kinematic", "sim_dynamic", "rapid", "lcm", "egm"]
STATION_PORTS = ({"irb120.X_BS_command"},
                 {"irb120.X_BS_measured", "irb120.q_measured", "irb120.status", "tactip.camera_image",
                  "tactip.tactile_image", "tactip.marker_positions", "tactip.in_contact", "tactip.contact_force",
                  "query_object", "tactip.X_BS_true"})  # (the true pose: a simulated arm or sensor)
#: How close a move's measurement comes to its command: exact for the kinematic sim, the tracking
#: error of stiff PD joints for the dynamic one, the wire's float32 and the emulator's IK otherwise.
MOVE_TOLERANCE_M = {"sim_kinematic": 1e-7, "sim_dynamic": 5e-5, "rapid": 1e-5, "lcm": 1e-5, "egm": 1e-5}
PERIOD = 0.01


class Rig:
    """A station on one driver, with its peer (an emulator) where it has one."""

    def __init__(self, driver: str, sensor=None):
        self.name = driver
        self.config = StationConfig()
        if sensor is not None:
            self.config.sensor = sensor
        self.rapid = self.lcm_emulator = self.egm = None
        if driver == "sim_dynamic":
            self.config.driver = Irb120SimDriver(mode="dynamic")
        elif driver == "rapid":
            self.rapid = RapidEmulator("127.0.0.1", 0, time_scale=0.0, model=Irb120ModelOf()).start()
            host, port = self.rapid.address
            self.config.driver = Irb120RapidDriver(host=host, port=port, period_sec=PERIOD)
        elif driver == "lcm":
            self.config.driver = Irb120LcmDriver(period_sec=PERIOD)
            self.config.lcm_buses = {"default": DrakeLcmParams(lcm_url="memq://")}
        elif driver == "egm":  # the robot streams from its own thread; generous timing for a loaded machine
            port = free_udp_port()
            self.config.driver = Irb120EgmDriver(port=port, receive_timeout_sec=2.0, max_delay_sec=1.0)
            self.egm = EgmEmulator(("127.0.0.1", port), model=Irb120ModelOf()).start()
        self.station = MakeStation(self.config)
        self.driver = StationDriver(self.station)
        if driver == "lcm":  # the robot end, on the driver's own memq bus
            kinematics = self.driver.kinematics
            self.lcm_emulator = Irb120LcmEmulator(self.driver.lcm, kinematics,
                                                  SolveStartConfiguration(kinematics, self.config))
            self.lcm_emulator.Step(0.0)
        self.simulator = Simulator(self.station)
        self.context = self.simulator.get_mutable_context()
        self.command(to_transform(self.config.start_pose))
        self.simulator.Initialize()

    def command(self, X: RigidTransform) -> None:
        self.station.GetInputPort("irb120.X_BS_command").FixValue(self.context, X)

    def advance(self, seconds: float) -> None:
        t_end = self.context.get_time() + seconds
        while self.context.get_time() < t_end - 1e-9:
            self.simulator.AdvanceTo(min(self.context.get_time() + PERIOD, t_end))
            if self.lcm_emulator is not None:
                self.lcm_emulator.Step(PERIOD)

    def out(self, name: str):
        return self.station.GetOutputPort(name).Eval(self.context)

    def close(self) -> None:
        self.driver.Close()
        if self.rapid is not None:
            self.rapid.stop()
        if self.egm is not None:
            self.egm.stop()


@pytest.fixture(params=DRIVERS)
def rig(request):
    rig = Rig(request.param)
    yield rig
    rig.close()


def _ports(system):
    return ({system.get_input_port(i).get_name() for i in range(system.num_input_ports())},
            {system.get_output_port(i).get_name() for i in range(system.num_output_ports())})


def test_every_driver_has_the_contract_ports(rig):
    driver = rig.driver
    for name in ARM_DRIVER_INPUT_PORTS:
        port = driver.GetInputPort(name)
        assert port.get_data_type() == PortDataType.kAbstractValued
        assert isinstance(port.Allocate().get_value(), RigidTransform)
    q = driver.GetOutputPort("q_measured")
    assert q.get_data_type() == PortDataType.kVectorValued and q.size() == 6
    assert isinstance(driver.GetOutputPort("X_BS_measured").Allocate().get_value(), RigidTransform)
    assert isinstance(driver.GetOutputPort("status").Allocate().get_value(), ArmStatus)
    assert set(ARM_DRIVER_OUTPUT_PORTS) <= _ports(driver)[1]
    assert _ports(rig.station) == STATION_PORTS


def test_every_driver_moves_and_measures(rig):
    start = to_transform(rig.config.start_pose)
    np.testing.assert_allclose(from_transform(rig.out("irb120.X_BS_measured")), rig.config.start_pose, atol=1e-3)
    target = start @ RigidTransform([0.002, -0.001, 0.0])
    rig.command(target)
    rig.advance(0.5)
    X = rig.out("irb120.X_BS_measured")
    assert np.linalg.norm(X.translation() - target.translation()) < MOVE_TOLERANCE_M[rig.name]
    assert (X.rotation().inverse() @ target.rotation()).ToAngleAxis().angle() < 1e-4
    # The measured joints are those of the measured pose.
    assert rig.driver.kinematics.CalcSensorPose(rig.out("irb120.q_measured")).IsNearlyEqualTo(X, 1e-9)
    assert rig.out("irb120.status") == ArmStatus()


def test_every_driver_faults_on_an_unreachable_command_and_says_so(rig):
    rig.advance(0.05)
    before = rig.out("irb120.q_measured").copy()
    moves_before = None if rig.rapid is None else len(rig.rapid.wire_log)
    rig.command(to_transform([900.0, 0.0, 200.0, 0.0, 0.0, 0.0]))  # beyond the arm's reach
    with pytest.raises(RuntimeError, match="unreachable|outside the workspace"):
        rig.advance(0.3)
    status = rig.out("irb120.status")
    assert status.faulted and status.message
    assert rig.driver.fault == status.message
    np.testing.assert_allclose(rig.out("irb120.q_measured"), before, atol=1e-3)  # the arm held still
    if rig.rapid is not None:
        assert len(rig.rapid.wire_log) == moves_before  # nothing was sent
    with pytest.raises(RuntimeError, match="faulted"):  # and nothing is sent after the fault
        rig.command(to_transform(rig.config.start_pose))
        rig.simulator.Initialize()
        rig.advance(0.1)
    if rig.rapid is not None:
        assert len(rig.rapid.wire_log) == moves_before


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """A short lossless video of simulated camera frames: at rest, then pressed into a disk."""
    rig = TactipRig([ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])])
    path = tmp_path_factory.mktemp("video") / "tactip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10.0, (640, 480), False)
    for z in (10.0, 10.0, -2.0, -3.0):
        writer.write(rig.press(to_transform([0.0, 0.0, z, 0.0, 0.0, 0.0])).camera_image)
    writer.release()
    return path


def test_both_sensors_give_the_station_the_same_ports(video):
    stations = [MakeStation(StationConfig()), MakeStation(StationConfig(sensor=TactipCamera(source=str(video))))]
    assert _ports(stations[0]) == _ports(stations[1]) == STATION_PORTS
    contexts = [s.CreateDefaultContext() for s in stations]
    for name in ("camera_image", "tactile_image", "marker_positions", "in_contact", "contact_force"):
        ports = [s.GetOutputPort(f"tactip.{name}") for s in stations]
        assert ports[0].get_data_type() == ports[1].get_data_type()
        if ports[0].get_data_type() == PortDataType.kVectorValued:
            assert ports[0].size() == ports[1].size()
        else:
            images = [p.Allocate().get_value() for p in ports]
            assert all(isinstance(i, ImageGrey8U) for i in images)
            assert (images[0].width(), images[0].height()) == (images[1].width(), images[1].height())
    assert np.all(np.isnan(stations[1].GetOutputPort("tactip.contact_force").Eval(contexts[1])))
    assert type(StationSensor(stations[1])).__name__ == "TactipCameraSensor"
    StationSensor(stations[1]).Close()
