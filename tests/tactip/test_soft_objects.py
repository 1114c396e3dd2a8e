"""A compliant object's share of the indentation: the TacTip senses the squishy brain shallower."""

import re
import shutil
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from pydrake.geometry import Role

from pbts_drake.core.paths import sdf_dir
from pbts_drake.core.pose import to_transform
from pbts_drake.servo.scenario import LoadScenario
from pbts_drake.station.config import ObjectSpec
from pbts_drake.station.make_station import MakeStation, StationSensor
from pbts_drake.station.tactip_rig import TactipRig
from pbts_drake.tactip.contact import HydroelasticModulus, ObjectModulus

OBJECTS_YAML = Path(str(files("pbts_drake.scenarios"))) / "objects.yaml"

BRAIN_TOP_MM = 42.5  # the brain's start point (top centre) is at model z = 42.5 mm
BRAIN = ObjectSpec("package://pbts_drake/objects/brain.sdf", [0, 0, -BRAIN_TOP_MM, 0, 0, 0])  # top at z = 0
DISK = ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])  # top face at z = 0, r 55 mm
PRESS_3MM = [0, 0, -3, 0, 0, 0]  # 3 mm into the surface, normal to it
COMPLIANT = "<drake:compliant_hydroelastic/><drake:hydroelastic_modulus>{:g}</drake:hydroelastic_modulus>"
# The soft and the rigid brain render the same depth; the soft one's float32 map is that times the
# share, so the ratio is the share up to float32 rounding (1e-7), with margin.
FLOAT32_RTOL = 1e-5


def _rigid_brain(folder) -> ObjectSpec:
    """The brain with the same mesh, but rigid hydroelastic."""
    source = sdf_dir() / "objects"
    shutil.copy(source / "brain.obj", folder / "brain.obj")
    compliant = r"<drake:compliant_hydroelastic/>\s*<drake:hydroelastic_modulus>[^<]*</drake:hydroelastic_modulus>"
    sdf, n = re.subn(compliant, "<drake:rigid_hydroelastic/>", (source / "brain.sdf").read_text())
    assert n == 1
    (folder / "brain_rigid.sdf").write_text(sdf)
    return ObjectSpec(str(folder / "brain_rigid.sdf"), BRAIN.pose)


def _soft_disk(folder, modulus: float, pose) -> ObjectSpec:
    """The disk, compliant hydroelastic of ``modulus`` (Pa)."""
    sdf = (sdf_dir() / "objects" / "disk.sdf").read_text()
    assert "<drake:rigid_hydroelastic/>" in sdf
    path = folder / f"disk_{modulus:g}.sdf"
    path.write_text(sdf.replace("<drake:rigid_hydroelastic/>", COMPLIANT.format(modulus)))
    return ObjectSpec(str(path), pose)


def _inspector(rig):
    """The SceneGraph inspector of the rig's context (where SceneGraph has filled in its defaults)."""
    scene_graph = rig.diagram.GetSubsystemByName("scene_graph")
    return scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(rig.context)).inspector()


def _moduli(rig) -> tuple[float, list]:
    """(the dome's modulus, the objects' moduli: None where rigid), from the rig's SceneGraph."""
    inspector = _inspector(rig)
    geometries = inspector.GetAllGeometryIds(Role.kProximity)
    (dome,) = [g for g in geometries if inspector.GetName(g) == "tactip::dome"]
    return HydroelasticModulus(inspector, dome), [ObjectModulus(inspector, g) for g in geometries if g != dome]


@pytest.fixture(scope="module")
def brain_rig():
    return TactipRig([BRAIN])


@pytest.fixture(scope="module")
def rigid_brain_rig(tmp_path_factory):
    return TactipRig([_rigid_brain(tmp_path_factory.mktemp("rigid_brain"))])


def test_moduli_are_read_from_the_geometry(brain_rig):
    skin, (brain,) = _moduli(brain_rig)
    assert skin == 1e5  # tactip.sdf: a soft silicone skin
    assert brain == 5e4  # brain.sdf: a squishy toy, softer than the skin
    disk_rig = TactipRig([DISK])
    _, (disk,) = _moduli(disk_rig)
    assert disk is None  # rigid
    # ... although in the context SceneGraph has given the rigid disk its default modulus.
    inspector = _inspector(disk_rig)
    assert all(HydroelasticModulus(inspector, g) is not None for g in inspector.GetAllGeometryIds(Role.kProximity))


def test_brain_is_sensed_shallower_than_a_rigid_copy_by_its_share(brain_rig, rigid_brain_rig):
    """Two springs in series: the skin takes E_brain / (E_skin + E_brain) of the overlap."""
    skin, (brain,) = _moduli(brain_rig)
    share = brain / (skin + brain)
    assert share == pytest.approx(1 / 3)
    X = to_transform(PRESS_3MM)
    soft, rigid = brain_rig.indentation_at_pins(X), rigid_brain_rig.indentation_at_pins(X)
    assert rigid.max() == pytest.approx(3e-3, abs=0.05e-3)  # the rigid copy is sensed 3 mm deep
    assert soft.max() / rigid.max() == pytest.approx(share, rel=FLOAT32_RTOL)
    np.testing.assert_allclose(soft, share * rigid, rtol=FLOAT32_RTOL, atol=1e-12)
    soft_frame, rigid_frame = brain_rig.press(X), rigid_brain_rig.press(X)
    assert soft_frame.in_contact and rigid_frame.in_contact
    assert soft_frame.indentation_max / rigid_frame.indentation_max == pytest.approx(share, rel=FLOAT32_RTOL)
    # The markers move less on the soft brain.
    rest = brain_rig.press(to_transform([0, 0, 30, 0, 0, 0])).marker_px
    moved_soft = np.linalg.norm(soft_frame.marker_px - rest, axis=1).max()
    moved_rigid = np.linalg.norm(rigid_frame.marker_px - rest, axis=1).max()
    assert moved_soft < 0.6 * moved_rigid


def test_rigid_disk_is_sensed_as_before():
    """The indentation on a rigid object is what it was before objects' compliance was modelled
    (values recorded then; the shipped PoseNets were trained on them)."""
    rig = TactipRig([DISK])
    pins = rig.indentation_at_pins(to_transform([-20, 0, -3, 0, 0, 0]))
    assert pins.max() == pytest.approx(0.003000000026077032, rel=1e-6)  # refined: exact on primitives
    pins = rig.indentation_at_pins(to_transform([-10, 5, -2, 10, -5, 0]))
    assert pins.max() == pytest.approx(0.002368548884987831, rel=1e-6)
    frame = rig.press(to_transform([-10, 5, -2, 10, -5, 0]))
    assert frame.indentation_max == pytest.approx(0.002371758222579956, rel=1e-6)  # rendered


def test_each_pin_takes_the_share_of_the_object_it_touches(tmp_path):
    """The dome pressed across the gap between a rigid and a soft disk (the label image says
    which pixel sees which); a rigid disk's sensing is untouched by a soft object in the scene."""
    gap_mm = 1.0
    left = ObjectSpec(DISK.file, [-55 - gap_mm / 2, 0, 0, 0, 0, 0])
    right = ObjectSpec(DISK.file, [55 + gap_mm / 2, 0, 0, 0, 0, 0])
    soft_right = _soft_disk(tmp_path, 2e5, right.pose)
    X = to_transform(PRESS_3MM)
    rigid = TactipRig([left, right]).indentation_at_pins(X)
    mixed_rig = TactipRig([left, soft_right])
    skin, moduli = _moduli(mixed_rig)
    share = 2e5 / (skin + 2e5)
    assert sorted(moduli, key=lambda m: m or 0) == [None, 2e5]
    mixed = mixed_rig.indentation_at_pins(X)
    # Where each pin's ray meets the top face (z = 0), away from the gap by more than a pixel.
    d_S = mixed_rig.sensor.skin.directions
    C = np.array([0.0, 0.0, 0.02 - 3e-3])
    hit_x = C[0] + (-C[2] / d_S[:, 2]) * d_S[:, 0]
    touching = rigid > 0.2e-3
    on_left = touching & (hit_x < -(gap_mm / 2 + 1.5) * 1e-3)
    on_right = touching & (hit_x > (gap_mm / 2 + 1.5) * 1e-3)
    assert on_left.sum() >= 5 and on_right.sum() >= 5
    np.testing.assert_array_equal(mixed[on_left], rigid[on_left])
    np.testing.assert_allclose(mixed[on_right], share * rigid[on_right], rtol=FLOAT32_RTOL)

    # Beside the soft brain, the disk is sensed as beside a rigid copy (both unrefined: a mesh is there).
    far = [200, 0, -BRAIN_TOP_MM, 0, 0, 0]
    beside_rigid = TactipRig([DISK, ObjectSpec(_rigid_brain(tmp_path).file, far)])
    beside_soft = TactipRig([DISK, ObjectSpec(BRAIN.file, far)])
    X = to_transform([-10, 5, -2, 10, -5, 0])
    np.testing.assert_array_equal(beside_soft.indentation_at_pins(X), beside_rigid.indentation_at_pins(X))
    a, b = beside_rigid.press(X), beside_soft.press(X)
    assert a.in_contact and a.indentation_max == b.indentation_max
    np.testing.assert_array_equal(a.marker_px, b.marker_px)


def test_station_senses_the_brain_with_its_share(brain_rig, rigid_brain_rig):
    """The brain scenario's station (its start pose 3 mm into the brain) senses what the rig does."""
    scenario = LoadScenario(filename=str(OBJECTS_YAML), scenario_name="brain")
    station = MakeStation(scenario.station)
    context = station.CreateDefaultContext()
    station.GetInputPort("irb120.X_BS_command").FixValue(context, to_transform(scenario.station.start_pose))
    sensor = StationSensor(station)
    frame = sensor.CaptureFrame(sensor.GetMyMutableContextFromRoot(context))
    X = to_transform(PRESS_3MM)  # the same pose relative to the brain
    assert frame.indentation_max == pytest.approx(brain_rig.press(X).indentation_max, rel=1e-3)
    assert frame.indentation_max == pytest.approx(rigid_brain_rig.press(X).indentation_max / 3, rel=1e-3)
