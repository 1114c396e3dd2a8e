"""Ground truth of F_P_S from SceneGraph queries, against analytic geometry."""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder
from unshipped_objects import write_trefoil

from pbts_drake.core.contact_frame_ground_truth import ContactFrameGroundTruth, IsDefined
from pbts_drake.core.ground_truth import EdgeGroundTruth, NoGroundTruth, SurfaceGroundTruth
from pbts_drake.core.paths import add_package
from pbts_drake.core.pose import from_transform, to_transform

_KEEP_ALIVE = []


def _scene(url_or_file, X_BO):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    parser = Parser(plant)
    add_package(parser.package_map())
    (model,) = parser.AddModels(url=url_or_file) if "://" in url_or_file else parser.AddModels(file_name=url_or_file)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("__model__", model), X_BO)
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    _KEEP_ALIVE.append((diagram, context))  # a QueryObject is valid only while its context lives
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    ids = [g for b in plant.GetBodyIndices(model) for g in plant.GetCollisionGeometriesForBody(plant.get_body(b))]
    return query, ids


def _F_P_S(truth, query, X_BS):
    X_BF = truth.CalcContactFrame(query, X_BS)
    return None if X_BF is None else from_transform(X_BF.InvertAndCompose(X_BS))


SPHERE_CENTRE = np.array([0.37, 0.0, 0.1])


@pytest.fixture(scope="module")
def sphere():
    return _scene("package://pbts_drake/objects/sphere.sdf", RigidTransform(SPHERE_CENTRE))


@pytest.fixture(scope="module")
def disk():
    return _scene("package://pbts_drake/objects/disk.sdf", RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.35, 0.02, 0.2]))


def test_surface_on_sphere_matches_analytic_depth_and_tilt(sphere):
    query, ids = sphere
    truth = SurfaceGroundTruth(ids)
    rng = np.random.default_rng(3)
    for _ in range(30):
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2]) + 0.5
        direction /= np.linalg.norm(direction)
        depth = rng.uniform(-5, 2) * 1e-3
        p = SPHERE_CENTRE + (0.15 + depth) * direction
        R = RotationMatrix(RollPitchYaw(rng.normal(size=3) * np.array([0.3, 0.3, 1.0])))  # tilt and yaw
        X_BS = RigidTransform(R, p)
        pose = _F_P_S(truth, query, X_BS)
        assert pose[2] == pytest.approx(depth * 1e3, abs=1e-6)
        np.testing.assert_allclose(pose[[0, 1, 5]], 0, atol=1e-6)  # x, y, gamma are zero by construction
        # Tilt between the sensor axis and the surface normal, from roll and pitch.
        tilt = np.degrees(np.arccos(np.clip(R.col(2).dot(direction), -1, 1)))
        a, b = np.radians(pose[3:5])
        assert np.degrees(np.arccos(np.cos(a) * np.cos(b))) == pytest.approx(tilt, abs=1e-6)


def test_surface_signs_on_a_flat_top(disk):
    """On a plane: F_P_S = (0, 0, z; alpha, beta, 0) for the sensor at (z; alpha, beta) in F."""
    query, ids = disk
    truth = SurfaceGroundTruth(ids)
    X_BO = RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.35, 0.02, 0.2])
    for pose_in_F in ([0, 0, -3, 10, 0, 0], [0, 0, -2, 0, -12, 0], [0, 0, -4, 7, 9, 0], [5, 8, -1, -5, 5, 30]):
        X_BS = X_BO @ to_transform(pose_in_F)
        expected = np.array(pose_in_F, dtype=float)
        expected[[0, 1, 5]] = 0
        got = _F_P_S(truth, query, X_BS)
        np.testing.assert_allclose(got, expected, atol=1e-6)


def test_edge_on_disk_matches_analytic(disk):
    query, ids = disk
    centre, radius, top = np.array([0.35, 0.02]), 0.055, 0.2
    truth = EdgeGroundTruth(ids, np.array([0, 0, 1.0]))
    assert truth.CalcTopHeight(query) == pytest.approx(top, abs=1e-9)
    rng = np.random.default_rng(5)
    for _ in range(30):
        theta = rng.uniform(-np.pi, np.pi)
        x, z = rng.uniform(-5, 5), rng.uniform(-5, 0)
        a, b, g = rng.uniform(-15, 15), rng.uniform(-15, 15), rng.uniform(-45, 45)
        # The edge frame at angle theta: x radial, y tangent (counter-clockwise), z up.
        X_BF = RigidTransform(RotationMatrix.MakeZRotation(theta),
                              [*(centre + radius * np.array([np.cos(theta), np.sin(theta)])), top])
        X_BS = X_BF @ to_transform([x, 0, z, a, b, g])
        np.testing.assert_allclose(_F_P_S(truth, query, X_BS), [x, 0, z, a, b, g], atol=1e-5)


def test_edge_unknown_far_inside_the_top_face(disk):
    query, ids = disk
    truth = EdgeGroundTruth(ids, np.array([0, 0, 1.0]))
    X_BS = RigidTransform([0.35, 0.02, 0.197])  # over the centre: 55 mm from the rim, disk 20 mm thick
    assert truth.CalcContactFrame(query, X_BS) is None


def test_edge_probe_depth_outside_object_is_an_error(disk):
    query, ids = disk
    truth = EdgeGroundTruth(ids, np.array([0, 0, 1.0]), probe_depth=0.05)
    with pytest.raises(NoGroundTruth, match="thickness"):
        truth.CalcTopHeight(query)


def _trefoil_distance_mm(p_xy_mm, samples=20000):
    theta = np.linspace(0, 2 * np.pi, samples, endpoint=False)
    r = 50 + 8 * np.cos(3 * theta)
    curve = np.column_stack([r * np.cos(theta), r * np.sin(theta)])
    return np.min(np.linalg.norm(curve - p_xy_mm, axis=1))


def test_non_convex_mesh_is_sensed_as_its_true_surface(tmp_path):
    """In a concave bay of the trefoil the true edge distance differs from the convex hull's."""
    sdf = write_trefoil(tmp_path)
    query, ids = _scene(str(sdf), RigidTransform([0.3, 0.0, 0.1]))
    truth = EdgeGroundTruth(ids, np.array([0, 0, 1.0]))
    theta = np.pi / 3  # the middle of a concave bay: r = 42 mm
    for r_mm in (42 + 2.0, 42 - 1.5, 42 + 4.0):
        p_xy = r_mm * np.array([np.cos(theta), np.sin(theta)])
        X_BS = RigidTransform(RotationMatrix.MakeZRotation(theta), [0.3 + p_xy[0] * 1e-3, p_xy[1] * 1e-3, 0.097])
        pose = _F_P_S(truth, query, X_BS)
        expected = _trefoil_distance_mm(p_xy) * np.sign(r_mm - 42)
        assert pose[0] == pytest.approx(expected, abs=0.05)  # mesh facets: 240 around
        assert pose[2] == pytest.approx(-3.0, abs=1e-6)
        # The convex hull would put the rim ~7 mm further out here: the sensor would be "inside".
        assert pose[0] > -3


def test_surface_on_a_non_convex_mesh_wall(tmp_path):
    """Surface ground truth on the trefoil's concave side wall (a true-mesh signed distance)."""
    sdf = write_trefoil(tmp_path)
    query, ids = _scene(str(sdf), RigidTransform([0.3, 0.0, 0.1]))
    truth = SurfaceGroundTruth(ids)
    theta = np.pi / 3
    p_xy = 45.0 * np.array([np.cos(theta), np.sin(theta)])
    X_BS = RigidTransform([0.3 + p_xy[0] * 1e-3, p_xy[1] * 1e-3, 0.085])  # mid-height of the wall
    pose = _F_P_S(truth, query, X_BS)
    assert pose[2] == pytest.approx(_trefoil_distance_mm(p_xy), abs=0.05)


def test_ground_truth_system_reports_nan_and_a_flag_where_unknown(disk):
    query, ids = disk
    system = ContactFrameGroundTruth(EdgeGroundTruth(ids, np.array([0, 0, 1.0])))
    context = system.CreateDefaultContext()
    system.GetInputPort("query_object").FixValue(context, query)
    system.GetInputPort("X_BS_true").FixValue(context, RigidTransform([0.35, 0.02, 0.197]))
    assert np.all(np.isnan(system.GetOutputPort("X_FS_true_vector").Eval(context)))
    assert system.GetOutputPort("ground_truth_defined").Eval(context)[0] == 0.0
    # The poses are all NaN, not an exception: the ground truth never stops a run.
    for port in ("X_FS_true", "X_BF_true"):
        X = system.GetOutputPort(port).Eval(context)
        assert not IsDefined(X) and np.all(np.isnan(X.GetAsMatrix34()))
    # On the rim it is defined.
    system.GetInputPort("X_BS_true").FixValue(
        context, RigidTransform(RotationMatrix.MakeZRotation(0.3), [0.35 + 0.055 * np.cos(0.3), 0.02 + 0.055 * np.sin(0.3), 0.197]))
    np.testing.assert_allclose(system.GetOutputPort("X_FS_true_vector").Eval(context), [0, 0, -0.003, 0, 0, 0], atol=1e-8)
    assert system.GetOutputPort("ground_truth_defined").Eval(context)[0] == 1.0
    X_FS = system.GetOutputPort("X_FS_true").Eval(context)
    np.testing.assert_allclose(from_transform(X_FS), [0, 0, -3, 0, 0, 0], atol=1e-5)
    rim = [0.35 + 0.055 * np.cos(0.3), 0.02 + 0.055 * np.sin(0.3), 0.2]
    np.testing.assert_allclose(system.GetOutputPort("X_BF_true").Eval(context).translation(), rim, atol=1e-8)
