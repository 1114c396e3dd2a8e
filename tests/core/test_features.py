"""Tests for pbts_drake.core.features: the paper's controller table and scenario overrides."""

import numpy as np
import pytest

from pbts_drake.core.features import PAPER_FEATURES, Feature, FeatureConfig, resolve_feature

# The paper's Table "Pose-based servo control parameters", typed in again here (mm, mm, mm; deg).
TABLE = {
    "surface": dict(
        reference=[0, 1, -3, 0, 0, 0],
        kp=[1, 1, 1 / 2, 1 / 2, 1 / 2, 1],
        ki=[0, 0, 3 / 10, 1 / 10, 1 / 10, 0],
        integral_bounds=[0, 0, 5, 15, 15, 0],
        predicted=("z", "alpha", "beta"),
        invariant=("x", "y", "gamma"),
    ),
    "edge": dict(
        reference=[0, 1, -3, 0, 0, 0],
        kp=[1 / 2, 1, 1 / 2, 1 / 2, 1 / 2, 1 / 2],
        ki=[3 / 10, 0, 3 / 10, 1 / 10, 1 / 10, 1 / 10],
        integral_bounds=[5, 0, 5, 15, 15, 45],
        predicted=("x", "z", "alpha", "beta", "gamma"),
        invariant=("y",),
    ),
}


@pytest.mark.parametrize("name", ["surface", "edge"])
@pytest.mark.parametrize("field", ["reference", "kp", "ki", "integral_bounds"])
def test_paper_table_values_exactly(name, field):
    value = getattr(resolve_feature(name), field)
    assert value.shape == (6,) and value.dtype == float
    np.testing.assert_array_equal(value, TABLE[name][field])
    np.testing.assert_array_equal(getattr(PAPER_FEATURES[name], field), TABLE[name][field])


def test_only_surface_and_edge_are_defined():
    assert sorted(PAPER_FEATURES) == ["edge", "surface"]


@pytest.mark.parametrize("name", ["surface", "edge"])
def test_predicted_and_invariant_components(name):
    f = resolve_feature(name)
    assert f.name == name
    assert f.predicted_components == TABLE[name]["predicted"]
    assert f.invariant_components == TABLE[name]["invariant"]
    expected = np.array([c in TABLE[name]["predicted"] for c in ("x", "y", "z", "alpha", "beta", "gamma")])
    np.testing.assert_array_equal(f.predicted, expected)
    np.testing.assert_array_equal(f.invariant, ~expected)
    assert f.predicted.dtype == bool


@pytest.mark.parametrize("name", ["surface", "edge"])
def test_exploration_happens_only_in_invariant_components(name):
    """The table is consistent: no integral action or bound on a component that is not predicted."""
    f = resolve_feature(name)
    assert f.reference[1] == 1.0 and f.invariant[1]  # 1 mm step along y, an invariant component
    np.testing.assert_array_equal(f.ki[f.invariant], 0.0)
    np.testing.assert_array_equal(f.integral_bounds[f.invariant], 0.0)


def test_resolve_feature_accepts_a_name_or_config():
    a = resolve_feature("edge")
    b = resolve_feature(FeatureConfig(name="edge"))
    assert isinstance(a, Feature) and isinstance(b, Feature)
    for field in ("reference", "kp", "ki", "integral_bounds"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))


def test_default_feature_config_is_surface():
    assert FeatureConfig().name == "surface"
    np.testing.assert_array_equal(resolve_feature(FeatureConfig()).kp, TABLE["surface"]["kp"])


def test_overrides_replace_only_the_given_fields():
    cfg = FeatureConfig(name="edge", reference=[2, 1, -4, 0, 0, 0], kp=[1, 1, 1, 1, 1, 1])
    f = resolve_feature(cfg)
    np.testing.assert_array_equal(f.reference, [2, 1, -4, 0, 0, 0])
    np.testing.assert_array_equal(f.kp, [1, 1, 1, 1, 1, 1])
    assert f.kp.dtype == float
    np.testing.assert_array_equal(f.ki, TABLE["edge"]["ki"])
    np.testing.assert_array_equal(f.integral_bounds, TABLE["edge"]["integral_bounds"])
    # The paper defaults are untouched.
    np.testing.assert_array_equal(PAPER_FEATURES["edge"].reference, TABLE["edge"]["reference"])
    np.testing.assert_array_equal(PAPER_FEATURES["edge"].kp, TABLE["edge"]["kp"])


def test_override_ki_and_bounds():
    f = resolve_feature(FeatureConfig(name="surface", ki=[0, 0, 0.5, 0, 0, 0], integral_bounds=[0, 0, 2, 5, 5, 0]))
    np.testing.assert_array_equal(f.ki, [0, 0, 0.5, 0, 0, 0])
    np.testing.assert_array_equal(f.integral_bounds, [0, 0, 2, 5, 5, 0])
    np.testing.assert_array_equal(f.kp, TABLE["surface"]["kp"])


@pytest.mark.parametrize(
    "cfg, fragments",
    [
        (FeatureConfig(name="surface", kp=[1, 2, 3]), ["kp", "6 values"]),
        (FeatureConfig(name="edge", ki=[0] * 7), ["ki", "6 values"]),
        (FeatureConfig(name="surface", reference=[0, 1, float("nan"), 0, 0, 0]), ["reference", "finite"]),
        (FeatureConfig(name="surface", reference=[0, 1, "deep", 0, 0, 0]), ["reference"]),
        (FeatureConfig(name="edge", integral_bounds=[5, 0, 5, 15, 15]), ["integral_bounds", "6 values"]),
        (FeatureConfig(name="edge", integral_bounds=[5, 0, -5, 15, 15, 45]), ["integral_bounds", "non-negative"]),
        (FeatureConfig(name="corner"), ["unknown feature", "corner"]),
    ],
)
def test_bad_overrides_raise_value_error_naming_the_field(cfg, fragments):
    with pytest.raises(ValueError) as info:
        resolve_feature(cfg)
    for fragment in fragments:
        assert fragment in str(info.value)


def test_unknown_feature_name_as_string():
    with pytest.raises(ValueError, match="unknown feature 'Surface'"):
        resolve_feature("Surface")


def test_resolved_feature_does_not_alias_paper_defaults():
    original = PAPER_FEATURES["surface"].kp.copy()
    f = resolve_feature("surface")
    try:
        try:
            f.kp[2] = 99.0  # either refused (read-only array) or a private copy
        except ValueError:
            pass
        np.testing.assert_array_equal(PAPER_FEATURES["surface"].kp, original)
        np.testing.assert_array_equal(resolve_feature("surface").kp, original)
    finally:
        kp = PAPER_FEATURES["surface"].kp
        if kp.flags.writeable and not np.array_equal(kp, original):
            kp[:] = original  # never leak the mutation into other tests
