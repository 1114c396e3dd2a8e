"""Tests for pbts_drake.core.pose: the paper 6-vector <-> RigidTransform conversion and pose algebra.

Every expected value is computed independently of Drake, with scipy rotations and plain 4x4
homogeneous matrices (mm -> m, deg -> rad by hand), so a convention slip in the library shows up.
"""

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from scipy.spatial.transform import Rotation

from pbts_drake.core.pose import (
    COLUMN_SUFFIXES,
    COMPONENTS,
    as_pose6,
    compose,
    format_pose6,
    from_transform,
    inverse,
    mask_pose6,
    mask_transform,
    parse_pose6,
    pose6_to_si,
    pose_error,
    pose_error_transform,
    predicted_mask,
    si_to_pose6,
    to_transform,
)

LARGE = np.array([12.0, -34.0, 56.0, 30.0, -50.0, 120.0])


def scipy_matrix(pose6):
    """Independent 4x4 homogeneous matrix (m) of a paper pose (mm, deg, extrinsic xyz)."""
    p = np.asarray(pose6, dtype=float)
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("xyz", p[3:], degrees=True).as_matrix()
    M[:3, 3] = p[:3] / 1000.0
    return M


def scipy_pose6(M):
    """Independent inverse of :func:`scipy_matrix`."""
    return np.concatenate([M[:3, 3] * 1000.0, Rotation.from_matrix(M[:3, :3]).as_euler("xyz", degrees=True)])


def random_poses(n, seed=1234):
    """Seeded random poses away from the pitch singularity (|beta| < 85 deg)."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(-300, 300, size=(n, 3))
    a = rng.uniform(-179, 179, size=(n, 1))
    b = rng.uniform(-85, 85, size=(n, 1))
    g = rng.uniform(-179, 179, size=(n, 1))
    return np.hstack([t, a, b, g])


def assert_pose6_close(actual, expected, tol=1e-9):
    """Compares 6-vectors, wrapping angle differences to (-180, 180]."""
    actual = np.asarray(actual, dtype=float)
    expected = np.asarray(expected, dtype=float)
    np.testing.assert_allclose(actual[:3], expected[:3], atol=tol)
    dangle = (actual[3:] - expected[3:] + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(dangle, 0.0, atol=tol)


# --- constants -----------------------------------------------------------------------------------


def test_component_names_and_csv_suffixes():
    assert COMPONENTS == ("x", "y", "z", "alpha", "beta", "gamma")
    assert COLUMN_SUFFIXES == ("x_mm", "y_mm", "z_mm", "alpha_deg", "beta_deg", "gamma_deg")


def test_unit_conversion_is_mm_and_degrees():
    si = pose6_to_si([1000.0, -2.0, 3.0, 180.0, -90.0, 45.0])
    np.testing.assert_allclose(si, [1.0, -0.002, 0.003, np.pi, -np.pi / 2, np.pi / 4], rtol=0, atol=1e-15)
    np.testing.assert_allclose(si_to_pose6(si), [1000.0, -2.0, 3.0, 180.0, -90.0, 45.0], atol=1e-12)


# --- to_transform / from_transform ---------------------------------------------------------------


def test_to_transform_matches_scipy_at_large_non_commuting_angles():
    X = to_transform(LARGE)
    np.testing.assert_allclose(X.GetAsMatrix4(), scipy_matrix(LARGE), atol=1e-12)


def test_to_transform_is_extrinsic_xyz_rz_ry_rx():
    """Built by hand from elementary rotations: R = Rz(gamma) Ry(beta) Rx(alpha)."""
    a, b, g = np.radians(LARGE[3:])
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    Rz = np.array([[np.cos(g), -np.sin(g), 0], [np.sin(g), np.cos(g), 0], [0, 0, 1]])
    X = to_transform(LARGE)
    np.testing.assert_allclose(X.rotation().matrix(), Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(X.translation(), LARGE[:3] / 1000.0, atol=1e-15)
    # At these angles the order matters: the intrinsic XYZ reading is a different rotation.
    intrinsic = Rotation.from_euler("XYZ", LARGE[3:], degrees=True).as_matrix()
    assert np.max(np.abs(X.rotation().matrix() - intrinsic)) > 0.3


@pytest.mark.parametrize("pose6", list(random_poses(25)))
def test_to_transform_matches_scipy_random(pose6):
    np.testing.assert_allclose(to_transform(pose6).GetAsMatrix4(), scipy_matrix(pose6), atol=1e-12)


@pytest.mark.parametrize("pose6", [LARGE] + list(random_poses(25, seed=7)))
def test_from_transform_round_trip(pose6):
    back = from_transform(to_transform(pose6))
    assert back.shape == (6,)
    np.testing.assert_allclose(back, pose6, atol=1e-9)


def test_from_transform_matches_scipy_on_random_rigid_transforms():
    rng = np.random.default_rng(99)
    for q in Rotation.random(20, random_state=5):
        t = rng.uniform(-0.5, 0.5, 3)
        X = RigidTransform(RotationMatrix(q.as_matrix()), t)
        p = from_transform(X)
        M = X.GetAsMatrix4()
        assert_pose6_close(p, scipy_pose6(M), tol=1e-8)
        # and back to the same transform
        np.testing.assert_allclose(to_transform(p).GetAsMatrix4(), M, atol=1e-12)


def test_from_transform_uses_drake_roll_pitch_yaw():
    X = RigidTransform(RollPitchYaw(np.radians([30, -50, 120])), [0.012, -0.034, 0.056])
    np.testing.assert_allclose(from_transform(X), LARGE, atol=1e-9)


# --- compose / inverse ---------------------------------------------------------------------------


def test_compose_matches_scipy_matrix_product():
    a, b, c = random_poses(3, seed=3)
    np.testing.assert_allclose(scipy_matrix(compose(a, b)), scipy_matrix(a) @ scipy_matrix(b), atol=1e-12)
    np.testing.assert_allclose(
        scipy_matrix(compose(a, b, c)), scipy_matrix(a) @ scipy_matrix(b) @ scipy_matrix(c), atol=1e-12
    )


def test_compose_order_matters_and_is_left_to_right():
    a = np.array([10.0, 0.0, 0.0, 0.0, 0.0, 90.0])
    b = np.array([5.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    # a * b: move 5 mm along a's x axis, which is base y after a's 90 deg yaw.
    np.testing.assert_allclose(compose(a, b), [10.0, 5.0, 0.0, 0.0, 0.0, 90.0], atol=1e-9)
    np.testing.assert_allclose(compose(b, a), [15.0, 0.0, 0.0, 0.0, 0.0, 90.0], atol=1e-9)


def test_compose_of_nothing_and_identity():
    np.testing.assert_allclose(compose(), np.zeros(6), atol=0)
    np.testing.assert_allclose(compose(LARGE, np.zeros(6)), LARGE, atol=1e-9)


@pytest.mark.parametrize("pose6", [LARGE] + list(random_poses(10, seed=11)))
def test_inverse_matches_scipy_matrix_inverse(pose6):
    np.testing.assert_allclose(scipy_matrix(inverse(pose6)), np.linalg.inv(scipy_matrix(pose6)), atol=1e-12)
    np.testing.assert_allclose(compose(pose6, inverse(pose6)), np.zeros(6), atol=1e-9)


def test_inverse_is_not_negation():
    assert np.max(np.abs(inverse(LARGE) - (-LARGE))) > 10.0


# --- pose error (paper eq. 1) --------------------------------------------------------------------


@pytest.mark.parametrize("s, r", [(LARGE, np.array([0.0, 1.0, -3.0, 0.0, 0.0, 0.0]))]
                         + [tuple(p) for p in random_poses(20, seed=21).reshape(10, 2, 6)])
def test_pose_error_matches_scipy(s, r):
    expected = scipy_pose6(np.linalg.inv(scipy_matrix(s)) @ scipy_matrix(r))
    e = pose_error(s, r)
    assert_pose6_close(e, expected, tol=1e-8)
    np.testing.assert_allclose(scipy_matrix(e), np.linalg.inv(scipy_matrix(s)) @ scipy_matrix(r), atol=1e-12)


def test_pose_error_transform_is_inverse_times_reference():
    s, r = random_poses(2, seed=31)
    E = pose_error_transform(to_transform(s), to_transform(r))
    expected = to_transform(s).inverse() @ to_transform(r)
    np.testing.assert_allclose(E.GetAsMatrix4(), expected.GetAsMatrix4(), atol=1e-12)


def test_pose_error_hand_computed_yawed_sensor():
    # Sensor yawed 90 deg, 10 mm along base x; reference at (0, 1, -3). In the sensor frame the
    # offset (-10, 1, 0) mm becomes Rz(-90) (-10, 1, 0) = (1, 10, 0) mm, and the yaw error is -90.
    s = [10.0, 0.0, -3.0, 0.0, 0.0, 90.0]
    r = [0.0, 1.0, -3.0, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(pose_error(s, r), [1.0, 10.0, 0.0, 0.0, 0.0, -90.0], atol=1e-9)


def test_componentwise_subtraction_is_wrong_for_large_rotation_and_translation():
    s = np.array([10.0, 0.0, -3.0, 0.0, 0.0, 90.0])
    r = np.array([0.0, 1.0, -3.0, 0.0, 0.0, 0.0])
    e = pose_error(s, r)
    naive = r - s  # (-10, 1, 0; 0, 0, -90)
    assert np.linalg.norm(e[:3] - naive[:3]) > 10.0  # mm

    s2 = np.array([2.0, -1.0, -2.0, 40.0, 30.0, 0.0])
    r2 = np.array([0.0, 1.0, -3.0, 0.0, 0.0, 0.0])
    e2 = pose_error(s2, r2)
    naive2 = r2 - s2
    assert np.max(np.abs(e2[:3] - naive2[:3])) > 1.0  # mm
    assert np.max(np.abs(e2[3:] - naive2[3:])) > 5.0  # deg: rotation errors do not subtract either


def test_componentwise_subtraction_is_approximately_right_for_tiny_angles():
    s = np.array([0.01, 0.02, -2.9, 0.05, -0.03, 0.02])
    r = np.array([0.0, 0.0, -3.0, 0.0, 0.0, 0.0])
    e = pose_error(s, r)
    np.testing.assert_allclose(e, r - s, atol=2e-3)  # mm / deg, second-order small
    assert not np.allclose(e, r - s, atol=1e-9)  # but not exactly


@pytest.mark.parametrize("s", [np.zeros(6), LARGE] + list(random_poses(5, seed=41)))
def test_pose_error_of_pose_with_itself_is_zero(s):
    np.testing.assert_allclose(pose_error(s, s), np.zeros(6), atol=1e-9)


def test_pose_error_equals_compose_of_inverse_and_reference():
    s, r = random_poses(2, seed=51)
    assert_pose6_close(pose_error(s, r), compose(inverse(s), r), tol=1e-8)


# --- parsing and validation ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        ("1,2,3,4,5,6", [1, 2, 3, 4, 5, 6]),
        (" 0, 1, -3 ; 0, 0, 0 ", [0, 1, -3, 0, 0, 0]),
        ("0.5,-1e1,3.25,-30,50.5,120", [0.5, -10, 3.25, -30, 50.5, 120]),
    ],
)
def test_parse_pose6_good(text, expected):
    v = parse_pose6(text)
    assert v.dtype == float and v.shape == (6,)
    np.testing.assert_array_equal(v, expected)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("1,2,3,4,5", "got 5"),
        ("1,2,3,4,5,6,7", "got 7"),
        ("", "got 0"),
        ("1,2,three,4,5,6", "expected 6 numbers"),
        ("1,2,3,4,5,x", "cannot read pose"),
        ("1,2,nan,4,5,6", "finite"),
        ("1,2,3,4,5,inf", "finite"),
    ],
)
def test_parse_pose6_bad(text, fragment):
    with pytest.raises(ValueError, match=fragment):
        parse_pose6(text)


@pytest.mark.parametrize("bad", [[1, 2, 3], [[1, 2, 3], [4, 5, 6]], [1, 2, 3, 4, 5, float("nan")]])
def test_as_pose6_rejects_bad_shapes_and_nan(bad):
    with pytest.raises(ValueError, match="pose"):
        as_pose6(bad)


def test_to_transform_rejects_bad_poses():
    with pytest.raises(ValueError, match="6 values"):
        to_transform([1, 2, 3])
    with pytest.raises(ValueError, match="finite"):
        to_transform([0, 0, 0, 0, float("nan"), 0])


def test_format_pose6():
    assert format_pose6([0, 1, -3, 0, 0, 0], precision=1) == "(0.0, 1.0, -3.0; 0.0, 0.0, 0.0)"


# --- feature masks -------------------------------------------------------------------------------


def test_predicted_mask_surface():
    np.testing.assert_array_equal(predicted_mask("surface"), [False, False, True, True, True, False])
    assert predicted_mask("surface").dtype == bool


def test_predicted_mask_edge():
    np.testing.assert_array_equal(predicted_mask("edge"), [True, False, True, True, True, True])


def test_predicted_mask_unknown_feature():
    with pytest.raises(ValueError, match="unknown feature 'corner'"):
        predicted_mask("corner")


def test_mask_pose6():
    p = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    np.testing.assert_array_equal(mask_pose6(p, predicted_mask("surface")), [0, 0, 3, 4, 5, 0])
    np.testing.assert_array_equal(mask_pose6(p, predicted_mask("edge")), [1, 0, 3, 4, 5, 6])
    with pytest.raises(ValueError):
        mask_pose6([1, 2, 3], predicted_mask("edge"))


def test_mask_transform_keeps_only_masked_components():
    X = to_transform([7.0, -4.0, -2.5, 10.0, -20.0, 35.0])
    Xs = mask_transform(X, predicted_mask("surface"))
    np.testing.assert_allclose(from_transform(Xs), [0, 0, -2.5, 10.0, -20.0, 0], atol=1e-9)
    np.testing.assert_allclose(Xs.GetAsMatrix4(), scipy_matrix([0, 0, -2.5, 10.0, -20.0, 0]), atol=1e-12)
    Xe = mask_transform(X, predicted_mask("edge"))
    np.testing.assert_allclose(from_transform(Xe), [7.0, 0, -2.5, 10.0, -20.0, 35.0], atol=1e-9)
    assert isinstance(Xe, RigidTransform)
