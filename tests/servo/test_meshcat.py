"""Meshcat drawing of a servo run: the station's scene, the ServoVisualizer's path and triads, and a
headless-Chromium screenshot of the static HTML."""

import inspect
import shutil
import struct
import subprocess

import numpy as np
import pytest
from pydrake.geometry import Cylinder, Sphere
from pydrake.systems.analysis import Simulator

from pbts_drake.core.paths import scenarios_file
from pbts_drake.servo.builder import BuildServoDiagram
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.servo.servo_visualizer import ServoVisualizer
from pbts_drake.station.make_station import MakeMeshcat, ObjectGeometryIds

pytestmark = pytest.mark.network

STEPS = 10
# The arrow length BuildServoDiagram's ServoVisualizer draws with (its default, m).
NORMAL_LENGTH = inspect.signature(ServoVisualizer).parameters["normal_length"].default


@pytest.fixture(scope="module")
def meshcat():
    return MakeMeshcat()


def run(meshcat, name: str, steps: int = STEPS):
    """Clears Meshcat and simulates ``steps`` control steps of a paper scenario drawn into it."""
    scenario = LoadScenario(filename=scenarios_file(), scenario_name=name)
    scenario.experiment.steps = steps
    meshcat.Delete()
    servo = BuildServoDiagram(scenario, meshcat)
    assert servo.visualizer is not None
    simulator = Simulator(servo.diagram)
    simulator.Initialize()
    simulator.AdvanceTo((steps - 1) * scenario.experiment.period_sec)
    return scenario, servo


def frame_path(step: int, arrow: str) -> str:
    return f"/drake/servo/frames/{step:05d}/{arrow}"


def packed_transform(meshcat, path: str) -> np.ndarray:
    """The 4x4 matrix Meshcat holds for ``path`` (decoded from its msgpack set_transform message)."""
    packed = meshcat._GetPackedTransform(path)
    key = b"\xa6matrix\xdc\x00\x10"  # "matrix": array of 16
    assert key in packed, packed[:80]
    i = packed.index(key) + len(key)
    values = []
    for _ in range(16):
        assert packed[i] == 0xCB, "expected a msgpack float64"
        values.append(struct.unpack(">d", packed[i + 1:i + 9])[0])
        i += 9
    return np.array(values).reshape(4, 4).T  # column-major


def object_geometry(servo):
    """(shape, X_BG) of the scenario object's one collision geometry, as the station's SceneGraph holds it."""
    station = servo.station
    inspector = station.GetSubsystemByName("scene_graph").model_inspector()
    (geometry,) = ObjectGeometryIds(station, 0)
    X_BG = station.GetOutputPort("query_object").Eval(station.CreateDefaultContext()).GetPoseInWorld(geometry)
    return inspector.GetShape(geometry), X_BG


def test_packed_transform_decoder(meshcat):
    from pydrake.math import RigidTransform, RollPitchYaw

    X = RigidTransform(RollPitchYaw(0.1, -0.2, 0.3), [0.1, 0.2, 0.3])
    meshcat.SetTransform("decoder_check", X)
    np.testing.assert_allclose(packed_transform(meshcat, "/drake/decoder_check"), X.GetAsMatrix4(), atol=1e-12)
    meshcat.Delete("decoder_check")


def test_station_scene(meshcat):
    run(meshcat, "sphere")
    for path in ("/drake/illustration", "/drake/illustration/irb120/base_link", "/drake/illustration/irb120/link_6",
                 "/drake/illustration/tactip/tactip_body", "/drake/illustration/object_0/sphere",
                 "/drake/proximity/object_0/sphere"):
        assert meshcat.HasPath(path), path
    assert not meshcat.HasPath("/drake/illustration/object_0/disk")
    run(meshcat, "disk")
    assert meshcat.HasPath("/drake/illustration/object_0/disk")
    assert not meshcat.HasPath("/drake/illustration/object_0/sphere")


def test_servo_path_and_surface_triads(meshcat):
    scenario, servo = run(meshcat, "sphere")
    assert meshcat.HasPath("/drake/servo/path")
    for step in range(STEPS):
        assert meshcat.HasPath(frame_path(step, "surface_normal")), step
        assert not meshcat.HasPath(frame_path(step, "edge_normal")), step
    assert not meshcat.HasPath(frame_path(STEPS, "surface_normal"))

    # Each red arrow starts on the sphere's surface and points along its outward normal.
    shape, X_BG = object_geometry(servo)
    assert isinstance(shape, Sphere)
    radius = shape.radius()
    centre = X_BG.translation()
    np.testing.assert_allclose(centre, np.array(scenario.station.objects[0].pose[:3]) * 1e-3, atol=1e-12)
    origins = []
    for step in range(STEPS):
        X = packed_transform(meshcat, frame_path(step, "surface_normal"))
        axis = X[:3, 2]
        origin = X[:3, 3] - axis * NORMAL_LENGTH / 2
        origins.append(origin)
        offset = origin - centre
        assert np.linalg.norm(offset) == pytest.approx(radius, abs=1e-5), step
        assert np.dot(axis, offset / np.linalg.norm(offset)) == pytest.approx(1.0, abs=1e-6), step
    # The contact point moves along the surface during the run.
    assert np.linalg.norm(origins[-1] - origins[0]) > 5e-3


def test_edge_triads(meshcat):
    _, servo = run(meshcat, "disk")
    assert meshcat.HasPath("/drake/servo/path")
    for step in range(STEPS):
        assert meshcat.HasPath(frame_path(step, "surface_normal")), step
        assert meshcat.HasPath(frame_path(step, "edge_normal")), step
    assert not meshcat.HasPath(frame_path(STEPS, "edge_normal"))

    # Each blue arrow starts on the disk's top rim and points radially outwards in the top face;
    # each red arrow starts at the same point and points up (the top face's normal).
    shape, X_BG = object_geometry(servo)
    assert isinstance(shape, Cylinder)
    radius = shape.radius()
    np.testing.assert_allclose(X_BG.rotation().col(2), [0, 0, 1], atol=1e-12)  # the paper's disk lies flat
    centre = X_BG.translation() + [0, 0, shape.length() / 2]  # centre of the top face
    for step in range(STEPS):
        edge = packed_transform(meshcat, frame_path(step, "edge_normal"))
        normal = packed_transform(meshcat, frame_path(step, "surface_normal"))
        edge_axis, up = edge[:3, 2], normal[:3, 2]
        origin = edge[:3, 3] - edge_axis * NORMAL_LENGTH / 2
        np.testing.assert_allclose(normal[:3, 3] - up * NORMAL_LENGTH / 2, origin, atol=1e-9)
        np.testing.assert_allclose(up, [0, 0, 1], atol=1e-6)
        offset = origin - centre
        assert offset[2] == pytest.approx(0.0, abs=1e-6), step
        assert np.linalg.norm(offset[:2]) == pytest.approx(radius, abs=1e-5), step
        assert np.dot(edge_axis, offset / np.linalg.norm(offset)) == pytest.approx(1.0, abs=1e-6), step


def test_triads_every_n_steps(meshcat):
    from pydrake.common.value import AbstractValue
    from pydrake.math import RigidTransform
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantValueSource

    meshcat.Delete()
    builder = DiagramBuilder()
    visualizer = builder.AddSystem(ServoVisualizer(meshcat, 0.1, draw_edge_normal=False, prefix="every",
                                                   every_n_steps=3))
    for port, x in (("X_BS_measured", 0.35), ("X_FS_estimated", 0.0)):
        source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(RigidTransform([x, 0, 0.2]))))
        builder.Connect(source.get_output_port(), visualizer.GetInputPort(port))
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(0.95)  # publishes at 0.0, 0.1, ..., 0.9: steps 0..9
    drawn = [k for k in range(12) if meshcat.HasPath(f"/drake/every/frames/{k:05d}/surface_normal")]
    assert drawn == [0, 3, 6, 9]
    assert meshcat.HasPath("/drake/every/path")


def test_static_html_screenshot(meshcat, tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("headless Chromium is not installed (make sysdeps installs it)")
    cv2 = pytest.importorskip("cv2")
    run(meshcat, "disk")
    html = tmp_path / "scene.html"
    html.write_text(meshcat.StaticHtml())
    png = tmp_path / "scene.png"
    profile = tmp_path / "chromium-profile"
    profile.mkdir()
    command = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
               "--disable-background-networking", "--disable-component-update", "--disable-sync",
               "--no-first-run", f"--user-data-dir={profile}", f"--screenshot={png}", "--window-size=800,600",
               "--virtual-time-budget=8000", html.resolve().as_uri()]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert png.is_file(), f"chromium wrote no screenshot (rc {result.returncode}): {result.stderr[-2000:]}"
    image = cv2.imread(str(png))
    assert image is not None and image.shape == (600, 800, 3)
    # Not a blank page: the pixels vary and take many distinct colours.
    assert image.std() > 10.0
    colours = np.unique(image.reshape(-1, 3), axis=0)
    assert len(colours) > 50
    # The background and the grid are grey; saturated pixels come from the drawn models (the orange
    # arm, the red and blue triads), so the scene itself was rendered.
    saturation = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)[..., 1]
    assert (saturation > 100).sum() > 200
