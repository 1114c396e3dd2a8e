"""Tests for the SDF models shipped in pbts_drake/sdf (arm, TacTip, objects)."""

from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from pydrake.geometry import HydroelasticContactRepresentation, Role
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import PackageMap, Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import RevoluteJoint
from pydrake.systems.framework import DiagramBuilder

SDF_DIR = Path(str(files("pbts_drake.sdf")))

# ABB's published IRB 120 data: (axis, lower deg, upper deg, max speed deg/s).
IRB120_JOINTS = {
    "joint_1": ([0, 0, 1], -165, 165, 250),
    "joint_2": ([0, 1, 0], -110, 110, 250),
    "joint_3": ([0, 1, 0], -110, 70, 250),
    "joint_4": ([1, 0, 0], -160, 160, 320),
    "joint_5": ([0, 1, 0], -120, 120, 320),
    "joint_6": ([1, 0, 0], -400, 400, 420),
}
IRB120_MASSES = {
    "base_link": 6.215,
    "link_1": 3.067,
    "link_2": 3.909,
    "link_3": 2.944,
    "link_4": 1.328,
    "link_5": 0.546,
    "link_6": 0.137,
}
TCP = 0.0891  # TacTip apex along tool0 z, m.

_KEEP_ALIVE = []


def _make_parser(plant):
    parser = Parser(plant)
    parser.SetStrictParsing()  # any parser warning fails the test
    parser.package_map().Add("pbts_drake", str(SDF_DIR))
    return parser


def _build(*urls, weld_arm=False, weld_tactip=False, weld_objects=False):
    """Returns (diagram, plant, scene_graph, {model name: instance})."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    parser = _make_parser(plant)
    instances = {}
    for url in urls:
        (instance,) = parser.AddModelsFromUrl(f"package://pbts_drake/{url}")
        instances[plant.GetModelInstanceName(instance)] = instance
    if weld_arm:
        plant.WeldFrames(plant.world_frame(),
                         plant.GetFrameByName("base_link", instances["irb120"]))
    if weld_tactip:
        plant.WeldFrames(plant.GetFrameByName("tool0", instances["irb120"]),
                         plant.GetFrameByName("tactip_body", instances["tactip"]))
    if weld_objects:
        for name in ("sphere", "disk"):
            if name in instances:
                plant.WeldFrames(plant.world_frame(),
                                 plant.GetFrameByName(name, instances[name]))
    plant.Finalize()
    diagram = builder.Build()
    return diagram, plant, scene_graph, instances


def _arm_pose(plant, instance, q, frame_name):
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, instance, np.asarray(q, dtype=float))
    return plant.GetFrameByName(frame_name, instance).CalcPoseInWorld(context)


def _rot(axis, angle):
    c, s = np.cos(angle), np.sin(angle)
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


# ------------------------------------------------------------------ package

def test_package_xml_names_the_sdf_folder():
    package_map = PackageMap.MakeEmpty()
    package_map.AddPackageXml(str(SDF_DIR / "package.xml"))
    assert package_map.Contains("pbts_drake")
    assert Path(package_map.GetPath("pbts_drake")).resolve() == SDF_DIR.resolve()


@pytest.mark.parametrize("url,model", [
    ("irb120/irb120.sdf", "irb120"),
    ("tactip/tactip.sdf", "tactip"),
    ("objects/sphere.sdf", "sphere"),
    ("objects/disk.sdf", "disk"),
])
def test_models_parse_strictly(url, model):
    _, plant, _, instances = _build(url)
    assert list(instances) == [model]


# ---------------------------------------------------------------------- arm

def test_arm_joints_match_reference():
    _, plant, _, inst = _build("irb120/irb120.sdf", weld_arm=True)
    arm = inst["irb120"]
    joints = [plant.get_joint(j) for j in plant.GetJointIndices(arm)]
    revolute = [j for j in joints if isinstance(j, RevoluteJoint)]
    assert sorted(j.name() for j in revolute) == sorted(IRB120_JOINTS)
    assert plant.num_positions(arm) == 6
    assert plant.num_actuated_dofs(arm) == 6
    chain = ["base_link"] + [f"link_{i}" for i in range(1, 7)]
    for i, name in enumerate(sorted(IRB120_JOINTS)):
        axis, lo, hi, vmax = IRB120_JOINTS[name]
        joint = plant.GetJointByName(name, arm)
        assert joint.parent_body().name() == chain[i]
        assert joint.child_body().name() == chain[i + 1]
        np.testing.assert_allclose(joint.revolute_axis(), axis, atol=1e-12)
        np.testing.assert_allclose(joint.position_lower_limits(), [np.radians(lo)], rtol=1e-12)
        np.testing.assert_allclose(joint.position_upper_limits(), [np.radians(hi)], rtol=1e-12)
        np.testing.assert_allclose(joint.velocity_lower_limits(), [-np.radians(vmax)], rtol=1e-12)
        np.testing.assert_allclose(joint.velocity_upper_limits(), [np.radians(vmax)], rtol=1e-12)
        assert joint.default_damping() > 0
        actuator = plant.GetJointActuatorByName(name, arm)
        assert 0 < actuator.effort_limit() < 1000


def test_arm_mass_matches_reference():
    _, plant, _, inst = _build("irb120/irb120.sdf", weld_arm=True)
    arm = inst["irb120"]
    context = plant.CreateDefaultContext()
    assert plant.CalcTotalMass(context, [arm]) == pytest.approx(sum(IRB120_MASSES.values()))
    for name, mass in IRB120_MASSES.items():
        body = plant.GetBodyByName(name, arm)
        assert body.default_mass() == pytest.approx(mass)
        # Rotational inertia about the body's own COM must be physically valid.
        assert body.default_spatial_inertia().IsPhysicallyValid()


def test_arm_has_no_collision_geometry_but_has_visuals():
    _, plant, scene_graph, inst = _build("irb120/irb120.sdf", weld_arm=True)
    arm = inst["irb120"]
    inspector = scene_graph.model_inspector()
    for name in IRB120_MASSES:
        body = plant.GetBodyByName(name, arm)
        assert plant.GetCollisionGeometriesForBody(body) == []
        frame_id = plant.GetBodyFrameIdOrThrow(body.index())
        assert inspector.NumGeometriesForFrameWithRole(frame_id, Role.kIllustration) >= 1


def test_arm_forward_kinematics_at_zero():
    _, plant, _, inst = _build("irb120/irb120.sdf", weld_arm=True)
    arm = inst["irb120"]
    X_BF = _arm_pose(plant, arm, np.zeros(6), "flange")
    np.testing.assert_allclose(X_BF.translation(), [0.374, 0, 0.630], atol=1e-12)
    np.testing.assert_allclose(X_BF.rotation().matrix(), np.eye(3), atol=1e-12)
    X_BT = _arm_pose(plant, arm, np.zeros(6), "tool0")
    np.testing.assert_allclose(X_BT.translation(), [0.374, 0, 0.630], atol=1e-12)
    R_BT = X_BT.rotation().matrix()
    np.testing.assert_allclose(R_BT[:, 2], [1, 0, 0], atol=1e-12)  # tool0 z out of flange (+x)
    np.testing.assert_allclose(R_BT[:, 1], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R_BT[:, 0], [0, 0, -1], atol=1e-12)


def test_arm_forward_kinematics_wrist_down():
    _, plant, _, inst = _build("irb120/irb120.sdf", weld_arm=True)
    arm = inst["irb120"]
    q = [0, 0, 0, 0, np.pi / 2, 0]
    X_BT = _arm_pose(plant, arm, q, "tool0")
    np.testing.assert_allclose(X_BT.rotation().matrix()[:, 2], [0, 0, -1], atol=1e-12)
    # By hand: wrist centre (joint 5) at (0.302, 0, 0.29 + 0.27 + 0.07); the 0.072 m wrist
    # offset along link_5's x, which Ry(+90 deg) turns to -z: flange at (0.302, 0, 0.558).
    np.testing.assert_allclose(X_BT.translation(), [0.302, 0, 0.558], atol=1e-12)
    X_BF = _arm_pose(plant, arm, q, "flange")
    np.testing.assert_allclose(X_BF.translation(), [0.302, 0, 0.558], atol=1e-12)


def test_arm_forward_kinematics_general_configuration():
    """Drake FK agrees with a product of the table's transforms for an arbitrary q."""
    _, plant, _, inst = _build("irb120/irb120.sdf", weld_arm=True)
    arm = inst["irb120"]
    q = np.radians([30, -20, 40, 50, -60, 120])
    origins = [[0, 0, 0], [0, 0, 0.290], [0, 0, 0.270], [0, 0, 0.070], [0.302, 0, 0], [0.072, 0, 0]]
    axes = "zyyxyx"
    R, p = np.eye(3), np.zeros(3)
    for origin, axis, qi in zip(origins, axes, q):
        p = p + R @ np.asarray(origin)
        R = R @ _rot(axis, qi)
    X_BF = _arm_pose(plant, arm, q, "flange")
    np.testing.assert_allclose(X_BF.translation(), p, atol=1e-12)
    np.testing.assert_allclose(X_BF.rotation().matrix(), R, atol=1e-12)
    X_BT = _arm_pose(plant, arm, q, "tool0")
    np.testing.assert_allclose(X_BT.rotation().matrix(), R @ _rot("y", np.pi / 2), atol=1e-12)


# ------------------------------------------------------------------- tactip

@pytest.mark.parametrize("q_deg", [[0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 90, 0], [10, 20, -30, 40, 50, 60]])
def test_tactip_sensor_frame_on_tool0(q_deg):
    _, plant, _, inst = _build("irb120/irb120.sdf", "tactip/tactip.sdf",
                               weld_arm=True, weld_tactip=True)
    arm = inst["irb120"]
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, arm, np.radians(q_deg))
    X_BF = plant.GetFrameByName("flange", arm).CalcPoseInWorld(context)
    X_BT = plant.GetFrameByName("tool0", arm).CalcPoseInWorld(context)
    X_BS = plant.GetFrameByName("tactip_tip", inst["tactip"]).CalcPoseInWorld(context)
    z_T = X_BT.rotation().matrix()[:, 2]
    np.testing.assert_allclose(X_BS.translation(), X_BF.translation() + TCP * z_T, atol=1e-12)
    R_TS = (X_BT.rotation().inverse() @ X_BS.rotation()).matrix()
    np.testing.assert_allclose(R_TS, np.diag([-1.0, 1.0, -1.0]), atol=1e-12)


def test_tactip_frames_mass_and_dome():
    _, plant, scene_graph, inst = _build("tactip/tactip.sdf")
    tactip = inst["tactip"]
    body = plant.GetBodyByName("tactip_body", tactip)
    assert body.default_mass() == pytest.approx(0.2)
    assert body.default_spatial_inertia().IsPhysicallyValid()
    X_MS = plant.GetFrameByName("tactip_tip", tactip).GetFixedPoseInBodyFrame()
    assert X_MS.IsNearlyEqualTo(
        RigidTransform(RotationMatrix.MakeYRotation(np.pi), [0, 0, TCP]), 1e-12)

    (dome,) = plant.GetCollisionGeometriesForBody(body)
    inspector = scene_graph.model_inspector()
    shape = inspector.GetShape(dome)
    assert type(shape).__name__ == "Sphere"
    assert shape.radius() == pytest.approx(0.02)
    X_MG = inspector.GetPoseInFrame(dome)
    np.testing.assert_allclose(X_MG.translation(), [0, 0, 0.0691], atol=1e-12)
    assert X_MG.translation()[2] + shape.radius() == pytest.approx(TCP)
    props = inspector.GetProximityProperties(dome)
    # (compliance_type's value type is not bound in pydrake; compliance is tested by
    # behaviour in test_dome_is_compliant_and_objects_are_rigid.)
    assert props.HasProperty("hydroelastic", "compliance_type")
    assert props.GetProperty("hydroelastic", "hydroelastic_modulus") == pytest.approx(1e5)
    assert props.GetProperty("hydroelastic", "resolution_hint") == pytest.approx(0.005)
    assert props.GetProperty("material", "hunt_crossley_dissipation") == pytest.approx(1.0)
    friction = props.GetProperty("material", "coulomb_friction")
    assert friction.dynamic_friction() == pytest.approx(0.5)
    assert friction.static_friction() == pytest.approx(0.6)


# ------------------------------------------------------------------ objects

def _distance_to_point(url, p_WQ):
    diagram, plant, scene_graph, inst = _build(url, weld_objects=True)
    context = diagram.CreateDefaultContext()
    sg_context = scene_graph.GetMyContextFromRoot(context)
    query = scene_graph.get_query_output_port().Eval(sg_context)
    (result,) = query.ComputeSignedDistanceToPoint(np.asarray(p_WQ, dtype=float))
    return result, scene_graph.model_inspector()


@pytest.mark.parametrize("url,p_WQ,distance", [
    ("objects/sphere.sdf", [0, 0, 0.2], 0.05),
    ("objects/sphere.sdf", [0.17, 0, 0], 0.02),
    ("objects/sphere.sdf", [0, 0, 0.14], -0.01),
    ("objects/disk.sdf", [0, 0, 0.2], 0.2),
    ("objects/disk.sdf", [0.03, 0.02, 0.005], 0.005),
    ("objects/disk.sdf", [0.055 + 0.03, 0, -0.01], 0.03),  # beside the rim
    ("objects/disk.sdf", [0, 0, -0.025], 0.005),           # below the bottom face
])
def test_object_geometry_signed_distance(url, p_WQ, distance):
    result, _ = _distance_to_point(url, p_WQ)
    assert result.distance == pytest.approx(distance, abs=1e-9)


@pytest.mark.parametrize("url", ["objects/sphere.sdf", "objects/disk.sdf"])
def test_objects_are_rigid_hydroelastic(url):
    result, inspector = _distance_to_point(url, [0, 0, 0.2])
    props = inspector.GetProximityProperties(result.id_G)
    assert props.HasProperty("hydroelastic", "compliance_type")
    assert not props.HasProperty("hydroelastic", "hydroelastic_modulus")
    assert props.GetProperty("hydroelastic", "resolution_hint") == pytest.approx(0.005)
    friction = props.GetProperty("material", "coulomb_friction")
    assert friction.dynamic_friction() == pytest.approx(0.5)
    assert friction.static_friction() == pytest.approx(0.6)
    # The top of the object, reached from above, has outward normal +z.
    np.testing.assert_allclose(result.grad_W, [0, 0, 1], atol=1e-12)


def _contact_query(fixed, free, X_WFree):
    """Welds model `fixed` to the world, places model `free` (floating) at X_WFree."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    parser = _make_parser(plant)
    (fixed_instance,) = parser.AddModelsFromUrl(f"package://pbts_drake/{fixed[0]}")
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(fixed[1], fixed_instance))
    (free_instance,) = parser.AddModelsFromUrl(f"package://pbts_drake/{free[0]}")
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant.SetFreeBodyPose(plant.GetMyContextFromRoot(context),
                          plant.GetBodyByName(free[1], free_instance), X_WFree)
    _KEEP_ALIVE.append((diagram, context))  # a QueryObject is valid only while its context lives
    return scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))


@pytest.mark.parametrize("obj,top_z", [(("objects/sphere.sdf", "sphere"), 0.15),
                                       (("objects/disk.sdf", "disk"), 0.0)])
def test_dome_is_compliant_and_objects_are_rigid(obj, top_z):
    # Sensor pointing straight down, dome apex pressed 3 mm into the object's top.
    depth = 0.003
    X_WM = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0, 0, top_z + TCP - depth])
    query = _contact_query(obj, ("tactip/tactip.sdf", "tactip_body"), X_WM)
    (pair,) = query.ComputePointPairPenetration()
    assert pair.depth == pytest.approx(depth, abs=1e-9)
    # Compliant dome vs rigid object: one hydroelastic contact surface, its area of the
    # order of the dome's cap at 3 mm depth (pi (r^2 - (r - d)^2) for a rigid plane).
    (surface,) = query.ComputeContactSurfaces(HydroelasticContactRepresentation.kPolygon)
    cap_area = np.pi * (0.02**2 - (0.02 - depth) ** 2)
    assert 0.5 * cap_area < surface.total_area() < 1.5 * cap_area


def test_objects_are_rigid_against_each_other():
    # Two rigid hydroelastic geometries cannot make a hydroelastic contact surface.
    query = _contact_query(("objects/sphere.sdf", "sphere"), ("objects/disk.sdf", "disk"),
                           RigidTransform([0, 0, 0.155]))
    with pytest.raises(RuntimeError, match="two rigid objects"):
        query.ComputeContactSurfaces(HydroelasticContactRepresentation.kPolygon)
    (pair,) = query.ComputePointPairPenetration()
    assert pair.depth == pytest.approx(0.015, abs=1e-9)
