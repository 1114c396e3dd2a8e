"""Property-based tests of the pose algebra in pbts_drake.core.pose (hypothesis).

Poses are compared as transforms (rotation matrices and translations), not as Euler angles, so that
equal rotations written with different angles compare equal. Random poses keep |beta| below 85 deg,
away from the pitch singularity where the 6-vector of a rotation is not unique.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydrake.math import RigidTransform

from pbts_drake.core.pose import (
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

PROPERTIES = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
TOLERANCE_M = 1e-9  # translations, metres
TOLERANCE_R = 1e-9  # rotation matrix entries

translation = st.floats(-500.0, 500.0, allow_nan=False)
roll_yaw = st.floats(-179.9, 179.9, allow_nan=False)
pitch = st.floats(-85.0, 85.0, allow_nan=False)
poses = st.tuples(translation, translation, translation, roll_yaw, pitch, roll_yaw).map(np.array)
any_float = st.floats(allow_nan=True, allow_infinity=True)


def assert_same_transform(a: RigidTransform, b: RigidTransform) -> None:
    np.testing.assert_allclose(a.translation(), b.translation(), atol=TOLERANCE_M, rtol=0)
    np.testing.assert_allclose(a.rotation().matrix(), b.rotation().matrix(), atol=TOLERANCE_R, rtol=0)


def assert_same_pose(a, b) -> None:
    assert_same_transform(to_transform(a), to_transform(b))


def angle_difference_deg(a, b) -> np.ndarray:
    return (np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0


@PROPERTIES
@given(poses)
def test_pose6_to_transform_and_back_is_the_same_6_vector_away_from_gimbal_lock(p):
    back = from_transform(to_transform(p))
    np.testing.assert_allclose(back[:3], p[:3], atol=1e-9, rtol=0)
    np.testing.assert_allclose(angle_difference_deg(back[3:], p[3:]), 0.0, atol=1e-7)


@PROPERTIES
@given(poses)
def test_transform_to_pose6_and_back_is_the_same_transform(p):
    X = to_transform(p)
    assert_same_transform(to_transform(from_transform(X)), X)


@PROPERTIES
@given(poses)
def test_si_conversion_round_trips_and_is_componentwise(p):
    si = pose6_to_si(p)
    np.testing.assert_allclose(si[:3], p[:3] / 1000.0, rtol=1e-15)
    np.testing.assert_allclose(si[3:], np.radians(p[3:]), rtol=1e-15)
    np.testing.assert_allclose(si_to_pose6(si), p, rtol=1e-12, atol=1e-12)


@PROPERTIES
@given(poses, poses)
def test_compose_is_the_transform_product(a, b):
    assert_same_transform(to_transform(compose(a, b)), to_transform(a) @ to_transform(b))


@PROPERTIES
@given(poses, poses, poses)
def test_compose_is_associative(a, b, c):
    assert_same_pose(compose(compose(a, b), c), compose(a, compose(b, c)))
    assert_same_pose(compose(a, b, c), compose(a, compose(b, c)))


@PROPERTIES
@given(poses)
def test_a_pose_composed_with_its_inverse_is_the_identity(p):
    identity = RigidTransform()
    assert_same_transform(to_transform(compose(p, inverse(p))), identity)
    assert_same_transform(to_transform(compose(inverse(p), p)), identity)


@PROPERTIES
@given(poses)
def test_the_inverse_of_the_inverse_is_the_pose(p):
    assert_same_pose(inverse(inverse(p)), p)


@PROPERTIES
@given(poses, poses)
def test_the_inverse_of_a_product_is_the_reversed_product_of_inverses(a, b):
    assert_same_pose(inverse(compose(a, b)), compose(inverse(b), inverse(a)))


@PROPERTIES
@given(poses)
def test_composing_with_the_identity_changes_nothing(p):
    zero = np.zeros(6)
    assert_same_pose(compose(p, zero), p)
    assert_same_pose(compose(zero, p), p)


@PROPERTIES
@given(poses)
def test_the_error_of_a_pose_with_itself_is_the_identity(p):
    np.testing.assert_allclose(pose_error(p, p), 0.0, atol=1e-9)


@PROPERTIES
@given(poses, poses)
def test_the_error_is_the_inverse_sensor_pose_times_the_reference(s, r):
    """Paper eq. 1, and the reference is the sensor pose times the error (paper eq. 10's step)."""
    E = pose_error(s, r)
    assert_same_pose(E, compose(inverse(s), r))
    assert_same_pose(compose(s, E), r)
    assert_same_transform(pose_error_transform(to_transform(s), to_transform(r)), to_transform(E))


@PROPERTIES
@given(poses, poses)
def test_the_error_of_the_swapped_poses_is_the_inverse_error(s, r):
    assert_same_pose(pose_error(r, s), inverse(pose_error(s, r)))


@PROPERTIES
@given(poses, st.integers(3, 9))
def test_format_then_parse_gives_the_pose_to_the_printed_precision(p, precision):
    text = format_pose6(p, precision=precision)
    parsed = parse_pose6(text.strip("()"))
    np.testing.assert_allclose(parsed, p, atol=0.5 * 10.0 ** -precision + 1e-12, rtol=0)


@PROPERTIES
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False), min_size=6, max_size=6),
       st.lists(st.sampled_from([",", ", ", " ", ";", " ; ", "\t"]), min_size=5, max_size=5))
def test_parse_reads_six_numbers_with_any_separator_and_sign(values, separators):
    text = repr(values[0]) + "".join(sep + repr(v) for sep, v in zip(separators, values[1:]))
    np.testing.assert_array_equal(parse_pose6(text), values)


@pytest.mark.parametrize("text", ["-1,0,0,0,0,0", "-1, -2, -3; -4, -5, -6", "-.5 -1e-3 +2 0 0 -0"])
def test_parse_reads_a_leading_minus(text):
    values = parse_pose6(text)
    assert values[0] < 0 and values.shape == (6,)


@pytest.mark.parametrize("bad", ["nan", "inf", "-inf", "1e999", "-1e999", "NaN", "Infinity"])
@pytest.mark.parametrize("position", [0, 3, 5])
def test_parse_refuses_a_non_finite_value_naming_the_text(bad, position):
    parts = ["0"] * 6
    parts[position] = bad
    text = ",".join(parts)
    with pytest.raises(ValueError) as info:
        parse_pose6(text)
    message = str(info.value)
    assert repr(text) in message and "finite" in message and COMPONENTS[position] in message


@PROPERTIES
@given(st.text(max_size=60))
def test_parse_of_any_text_gives_six_finite_values_or_a_value_error_naming_it(text):
    try:
        values = parse_pose6(text)
    except ValueError as e:
        assert repr(text) in str(e)
    else:
        assert values.shape == (6,) and np.all(np.isfinite(values))


@PROPERTIES
@given(st.lists(any_float, min_size=0, max_size=8))
def test_as_pose6_accepts_exactly_six_finite_numbers(values):
    ok = len(values) == 6 and all(np.isfinite(values))
    try:
        result = as_pose6(values)
    except ValueError:
        assert not ok
    else:
        assert ok and result.dtype == float
        np.testing.assert_array_equal(result, values)


@PROPERTIES
@given(poses, st.sampled_from(["surface", "edge"]))
def test_masking_keeps_only_the_predicted_components_and_is_idempotent(p, feature):
    mask = predicted_mask(feature)
    masked = mask_pose6(p, mask)
    np.testing.assert_array_equal(masked[mask], p[mask])
    np.testing.assert_array_equal(masked[~mask], 0.0)
    np.testing.assert_array_equal(mask_pose6(masked, mask), masked)
    assert_same_pose(from_transform(mask_transform(to_transform(p), mask)), mask_pose6(from_transform(to_transform(p)),
                                                                                        mask))
