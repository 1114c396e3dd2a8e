"""The ground truth at corners: the nearest feature's frame, NaN and a flag only where it is truly
undefined, and never what stops a servo run (pbts_drake/core/ground_truth.py)."""

import importlib.util
import sys
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from test_object_library import _scene as object_scene
from unshipped_objects import write_extruded_mesh

from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.contact_frame_ground_truth import ContactFrameGroundTruth, IsDefined, UndefinedTransform
from pbts_drake.core.features import resolve_feature
from pbts_drake.core.ground_truth import EdgeGroundTruth
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.servo.oracle_estimator import OracleEstimator
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario, PoseNet

REPO = Path(__file__).resolve().parents[2]
OBJECTS_YAML = Path(str(files("pbts_drake.scenarios"))) / "objects.yaml"
UP = np.array([0, 0, 1.0])
TOP_MM = 200.0  # the planar edge objects' tops in objects.yaml
TEARDROP_MM = np.array([325.0, 0.0])  # objects.yaml: the teardrop's origin in B; its point at (-100, 0)
VOLUTE_MM = np.array([317.5, 0.0])
TIP_STEP = 181  # where the ground truth used to stop the oracle run: the sensor on the point

def _generator():
    spec = importlib.util.spec_from_file_location("make_objects", REPO / "scripts" / "make_objects.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("make_objects", module)  # (its dataclasses look their module up)
    spec.loader.exec_module(module)
    return module


def _scene(url_or_file, p_BO_mm):
    X_BO = RigidTransform([p_BO_mm[0] * 1e-3, p_BO_mm[1] * 1e-3, TOP_MM * 1e-3])
    _, _, query, ids = object_scene(url_or_file, X_WO=X_BO)
    return query, EdgeGroundTruth(ids, UP)


def _sensor(p_mm, yaw_deg=0.0):
    """The sensor pointing straight down, 3 mm below the top, its apex over p (mm, in B)."""
    return RigidTransform(RotationMatrix.MakeZRotation(np.radians(yaw_deg)), [p_mm[0] * 1e-3, p_mm[1] * 1e-3, 0.197])


def _nearest_on_outline(outline, p):
    """(nearest point, distance, inside) of the closed polygon ``outline`` (n, 2) to p, in mm."""
    a, b = outline, np.roll(outline, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
    feet = a + t[:, None] * ab
    distances = np.linalg.norm(feet - p, axis=1)
    k = int(np.argmin(distances))
    crossing = (a[:, 1] > p[1]) != (b[:, 1] > p[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (p[1] - a[:, 1]) / (b[:, 1] - a[:, 1]) * ab[:, 0]
    inside = bool(np.count_nonzero(crossing & (x_cross > p[0])) % 2)
    return feet[k], distances[k], inside


def _assert_nearest_feature_frame(query, truth, outline_B, p_mm, yaw_deg=0.0):
    """F is at the outline's point nearest to p, its x-axis the outward normal there: from that
    point to p outside, from p to it inside; F_P_S = (+-distance, 0, -3; 0, 0, gamma)."""
    foot, distance, inside = _nearest_on_outline(outline_B, np.asarray(p_mm, dtype=float))
    X_BS = _sensor(p_mm, yaw_deg)
    X_BF = truth.CalcContactFrame(query, X_BS)
    assert X_BF is not None, f"no ground truth at {p_mm}"
    np.testing.assert_allclose(X_BF.translation() * 1e3, [*foot, TOP_MM], atol=0.01)
    normal = (foot - p_mm if inside else p_mm - foot) / distance
    np.testing.assert_allclose(X_BF.rotation().col(0), [*normal, 0], atol=np.radians(0.3))
    np.testing.assert_allclose(X_BF.rotation().col(2), UP, atol=1e-9)
    pose = from_transform(X_BF.InvertAndCompose(X_BS))
    np.testing.assert_allclose(pose[[0, 2, 3, 4]], [-distance if inside else distance, -3, 0, 0], atol=0.01)
    return X_BF


@pytest.fixture(scope="module")
def teardrop():
    query, truth = _scene("package://pbts_drake/objects/teardrop.sdf", TEARDROP_MM)
    return query, truth, _generator().teardrop_outline(520) + TEARDROP_MM


@pytest.fixture(scope="module")
def volute():
    generator = _generator()
    query, truth = _scene("package://pbts_drake/objects/volute.sdf", VOLUTE_MM)
    return query, truth, generator.polar_outline(generator.volute_radius, 520) + VOLUTE_MM


STAR_N = 240  # outline samples: a multiple of 10, so that every tip and valley is a vertex
STAR_MM = np.array([330.0, 0.0])


def _star_radius(theta, tip=50.0, valley=25.0, points=5):
    """A five-pointed star with straight sides: tips on theta = 0 (mod 72 deg), valleys between."""
    half = np.pi / points
    phi = np.mod(theta, 2 * half)
    phi = np.where(phi > half, 2 * half - phi, phi)  # symmetric about each tip
    a, b = np.array([tip, 0.0]), valley * np.array([np.cos(half), np.sin(half)])
    cross = lambda u, v: u[0] * v[1] - u[1] * v[0]
    return cross(a, b - a) / (np.cos(phi) * (b - a)[1] - np.sin(phi) * (b - a)[0])


@pytest.fixture(scope="module")
def star(tmp_path_factory):
    """Sharp convex tips and sharp concave valleys (a true concave corner, unlike the library's)."""
    sdf = write_extruded_mesh(tmp_path_factory.mktemp("star"), "star", _star_radius, 20.0, n=STAR_N)
    query, truth = _scene(str(sdf), STAR_MM)
    theta = np.linspace(0, 2 * np.pi, STAR_N, endpoint=False)
    outline = _star_radius(theta)[:, None] * np.column_stack([np.cos(theta), np.sin(theta)])
    return query, truth, outline + STAR_MM


def _around(corner_mm, radii=(0.5, 1.5, 3.0)):
    """Points about a corner, off its bisector by 15 deg at least (where the nearest wall is clear)."""
    return [corner_mm + r * np.array([np.cos(a), np.sin(a)]) for r in radii for a in np.radians(np.arange(15, 360, 30))]


def test_teardrop_point_itself_is_the_bisector_frame(teardrop):
    """On the point, where the two flanks meet, F is at the point with x along the bisector."""
    query, truth, _ = teardrop
    tip = TEARDROP_MM + [-100, 0]
    for yaw_deg in (116.7, 180.0, -116.7):
        X_BS = _sensor(tip, yaw_deg)
        X_BF = truth.CalcContactFrame(query, X_BS)
        np.testing.assert_allclose(X_BF.translation() * 1e3, [*tip, TOP_MM], atol=1e-6)
        np.testing.assert_allclose(X_BF.rotation().col(0), [-1, 0, 0], atol=1e-6)
        pose = from_transform(X_BF.InvertAndCompose(X_BS))
        np.testing.assert_allclose(pose[:5], [0, 0, -3, 0, 0], atol=1e-6)
        assert pose[5] == pytest.approx((yaw_deg - 180 + 180) % 360 - 180, abs=1e-4)  # F's x is B's -x


def test_teardrop_point_is_the_nearest_features_frame_all_round(teardrop):
    """Outside the point F turns with the sensor about the point; inside it is the nearer flank's,
    up to where the flank meets the point (the top there is narrower than the usual insets)."""
    query, truth, outline = teardrop
    tip = TEARDROP_MM + [-100, 0]
    for p in _around(tip):
        _assert_nearest_feature_frame(query, truth, outline, p)
    upper_flank_normal = np.array([-0.45, np.sqrt(1 - 0.45 ** 2)])  # R / D = 45 / 100
    along_flank = np.array([-upper_flank_normal[1], upper_flank_normal[0]])  # towards the point
    for distance_from_tip in (0.3, 1.0, 2.0):  # on the flank, clear of the averaging ring at the point
        on_flank = tip - distance_from_tip * along_flank
        X_BF = truth.CalcContactFrame(query, _sensor(on_flank))
        np.testing.assert_allclose(X_BF.translation() * 1e3, [*on_flank, TOP_MM], atol=1e-4)
        np.testing.assert_allclose(X_BF.rotation().col(0)[:2], upper_flank_normal, atol=1e-4)


def test_volute_concave_corner_is_the_nearest_features_frame(volute):
    query, truth, outline = volute
    corner = outline[329]  # the tight concave corner, where the return meets the start of the scroll
    for p in _around(corner):
        _assert_nearest_feature_frame(query, truth, outline, p)


def test_sharp_concave_and_convex_corners_of_a_star(star):
    query, truth, outline = star
    valleys = outline[STAR_N // 10::STAR_N // 5]
    tips = outline[::STAR_N // 5]
    for corner in (*valleys, *tips):
        for p in _around(corner):
            _assert_nearest_feature_frame(query, truth, outline, p)
    # On the valley itself F's x-axis bisects the corner: radially out, into the notch.
    valley = outline[STAR_N // 2]  # at 180 deg
    X_BF = truth.CalcContactFrame(query, _sensor(valley))
    np.testing.assert_allclose(X_BF.translation() * 1e3, [*valley, TOP_MM], atol=1e-6)
    np.testing.assert_allclose(X_BF.rotation().col(0), [-1, 0, 0], atol=1e-6)


def test_defined_far_outside_undefined_far_inside(teardrop):
    """Far outside, the nearest edge is still a fact (x is the distance to it); far in over the top,
    more than the probe depth from every wall, there is no edge to refer to."""
    query, truth, outline = teardrop
    _assert_nearest_feature_frame(query, truth, outline, TEARDROP_MM + [75, 0])  # 30 mm out
    assert truth.CalcContactFrame(query, _sensor(TEARDROP_MM)) is None
    assert truth.CalcContactFrame(query, _sensor(TEARDROP_MM + [30, 0])) is None  # 15 mm in
    # However low the sensor dips, the probe stays in the slab: on the rim at the object's bottom.
    X_BS = RigidTransform([(TEARDROP_MM[0] + 45) * 1e-3, 0, 0.180])
    np.testing.assert_allclose(from_transform(truth.CalcContactFrame(query, X_BS).InvertAndCompose(X_BS))[[0, 2]],
                               [0, -20], atol=0.01)


def test_the_system_gives_nan_and_the_flag_off_where_undefined(teardrop):
    query, truth, _ = teardrop
    system = ContactFrameGroundTruth(truth)
    context = system.CreateDefaultContext()
    system.GetInputPort("query_object").FixValue(context, query)
    for p, defined in ((TEARDROP_MM + [-100, 0], True), (TEARDROP_MM, False), (TEARDROP_MM + [-99.5, 0.2], True)):
        system.GetInputPort("X_BS_true").FixValue(context, _sensor(p))
        assert system.GetOutputPort("ground_truth_defined").Eval(context)[0] == float(defined)
        vector = system.GetOutputPort("X_FS_true_vector").Eval(context)
        X_FS = system.GetOutputPort("X_FS_true").Eval(context)
        X_BF = system.GetOutputPort("X_BF_true").Eval(context)
        assert IsDefined(X_FS) == IsDefined(X_BF) == defined
        assert np.all(np.isfinite(vector)) if defined else np.all(np.isnan(vector))


def _oracle_context(oracle, X_FS):
    context = oracle.CreateDefaultContext()
    oracle.GetInputPort("X_FS_true").FixValue(context, X_FS)
    return context


@pytest.mark.parametrize("period_sec", [None, 0.1])
def test_oracle_holds_its_last_estimate_through_a_dropout(period_sec):
    feature = resolve_feature("edge")
    oracle = OracleEstimator(feature, period_sec)
    port = oracle.GetOutputPort("X_FS_estimated")
    first, second = [1.5, 4.0, -2.5, 3.0, -2.0, 20.0], [-0.5, 2.0, -3.5, -1.0, 1.0, -10.0]
    masked = lambda pose: np.where(feature.predicted, pose, 0.0)
    simulator = Simulator(oracle, _oracle_context(oracle, to_transform(first)))
    context = simulator.get_mutable_context()
    simulator.AdvanceTo(0.15)  # latches the first estimate
    np.testing.assert_allclose(from_transform(port.Eval(context)), masked(first), atol=1e-9)
    oracle.GetInputPort("X_FS_true").FixValue(context, UndefinedTransform())
    simulator.AdvanceTo(0.35)
    np.testing.assert_allclose(from_transform(port.Eval(context)), masked(first), atol=1e-9)
    oracle.GetInputPort("X_FS_true").FixValue(context, to_transform(second))
    np.testing.assert_allclose(from_transform(port.Eval(context)), masked(second), atol=1e-9)  # no delay
    simulator.AdvanceTo(0.55)
    oracle.GetInputPort("X_FS_true").FixValue(context, UndefinedTransform())
    np.testing.assert_allclose(from_transform(port.Eval(context)), masked(second), atol=1e-9)


def test_oracle_gives_the_reference_before_any_ground_truth():
    feature = resolve_feature("edge")
    oracle = OracleEstimator(feature)
    context = _oracle_context(oracle, UndefinedTransform())
    estimate = from_transform(oracle.GetOutputPort("X_FS_estimated").Eval(context))
    np.testing.assert_allclose(estimate, np.where(feature.predicted, feature.reference, 0.0), atol=1e-9)
    assert estimate[2] == pytest.approx(-3)  # "on target": the controller moves along, not in


def test_oracle_servo_goes_round_the_teardrop_point(tmp_path):
    """The whole teardrop, with the oracle: the truth is defined at every step, also on the point
    where the sensor turns on the spot, and the loop closes."""
    scenario = LoadScenario(filename=OBJECTS_YAML, scenario_name="teardrop")
    summary = RunServo(scenario, tmp_path)
    assert summary["status"] == "completed", summary["error"]
    assert summary["steps_recorded"] == scenario.experiment.steps
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert np.all(np.isfinite(data["true_x_mm"])) and np.all(np.isfinite(data["true_gamma_deg"]))
    assert np.max(np.abs(data["true_z_mm"] + 3)) < 0.01
    at_point = np.hypot(data["bs_x_mm"] - 225, data["bs_y_mm"]) < 1.0
    assert np.count_nonzero(at_point) >= 1
    assert summary["loop_closed_at_step"] is not None


def test_learned_servo_on_the_teardrop_is_not_stopped_by_the_ground_truth(tmp_path):
    """PoseNet round the teardrop: whatever ends the run (the model loses the edge at the point and
    the arm runs out of wrist), it is not the ground truth, which is recorded past the point."""
    scenario = LoadScenario(filename=OBJECTS_YAML, scenario_name="teardrop")
    scenario.experiment.estimator = PoseNet()
    summary = RunServo(scenario, tmp_path)
    assert "GroundTruth" not in (summary["error"] or ""), summary["error"]
    assert summary["steps_recorded"] > TIP_STEP + 20
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert np.all(np.isfinite(data["true_x_mm"][: TIP_STEP + 20]))
