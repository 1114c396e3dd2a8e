"""The vertical (2D) mode for planar edges: the sensor is kept pointing straight down in B and the
controller acts on x, z and yaw only, as in the paper's trace of the volute, teardrop, clover and
spiral (where full 3D control fails at the teardrop's point and the spiral's inner tip).

The controller tests drive it with fixed inputs and forced updates; the servo runs close the loop
on the shipped edge PoseNet round each planar object."""

import numpy as np
import pytest
from pydrake.math import RigidTransform
from scipy.spatial.transform import Rotation
from test_pbts_controller import command, out6

from pbts_drake.apps.plots import ReadTrajectory
from pbts_drake.core.features import FeatureConfig, resolve_feature
from pbts_drake.core.paths import scenarios_file
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.servo.pbts_controller import PbtsController, project_to_vertical, tilt_from_vertical
from pbts_drake.servo.run import RunServo
from pbts_drake.servo.scenario import LoadScenario, PoseNet

MM = 1e-3
DEG = np.pi / 180
SETTLE = 10
# A vertical sensor pose in B (pointing straight down, yawed) and a tilted one.
B_P_S_VERTICAL = np.array([400.0, 20.0, 200.0, 0.0, 0.0, 60.0])
B_P_S_TILTED = np.array([400.0, 20.0, 200.0, 5.0, -3.0, 40.0])
# An edge estimate with every predicted component off the reference, and the same without tilt.
TILTED_ESTIMATE = np.array([1.5, 0.0, -2.0, 4.0, -6.0, 20.0])
LEVEL_ESTIMATE = np.array([1.5, 0.0, -2.0, 0.0, 0.0, 20.0])


def make(vertical=True, X0=None, **overrides):
    feature = resolve_feature(FeatureConfig(name="edge", vertical=vertical, **overrides))
    controller = PbtsController(feature, 0.1, X0 if X0 is not None else RigidTransform())
    return controller, controller.CreateDefaultContext()


def fix(controller, context, estimate6, measured6):
    controller.GetInputPort("X_FS_estimated").FixValue(context, to_transform(estimate6))
    controller.GetInputPort("X_BS_measured").FixValue(context, to_transform(measured6))


def update(controller, context):
    """Reads the previewed E and U (mm, deg), forces one update; returns E, U."""
    E = out6(controller, context, "pose_error")
    U = out6(controller, context, "control_correction")
    context.SetDiscreteState(controller.EvalUniquePeriodicDiscreteUpdate(context))
    return E, U


def run(controller, context, n):
    """n updates; returns E, U, I and the command matrix after each."""
    history = []
    for _ in range(n):
        E, U = update(controller, context)
        history.append((E, U, out6(controller, context, "integrated_error"),
                        command(controller, context).GetAsMatrix4()))
    return history


def sensor_z_tilt_deg(X_BS):
    """The angle between the sensor's z-axis and B's +z, computed from the matrix (deg)."""
    return np.degrees(np.arccos(np.clip(X_BS.rotation().matrix()[:, 2] @ [0, 0, 1], -1, 1)))


# --- the feature ---------------------------------------------------------------------------------


def test_vertical_is_off_by_default_and_carried_into_the_feature():
    assert FeatureConfig().vertical is False
    assert resolve_feature("edge").vertical is False
    f = resolve_feature(FeatureConfig(name="edge", vertical=True))
    assert f.vertical is True
    np.testing.assert_array_equal(f.free, [True, True, True, False, False, True])
    np.testing.assert_array_equal(resolve_feature("edge").free, np.ones(6, dtype=bool))
    # The gains and reference stay the paper's edge values, and PoseNet still predicts all five.
    np.testing.assert_array_equal(f.kp, resolve_feature("edge").kp)
    assert f.predicted_components == ("x", "z", "alpha", "beta", "gamma")


@pytest.mark.parametrize(
    "cfg, fragments",
    [
        (FeatureConfig(name="surface", vertical=True), ["vertical", "edge feature only", "surface"]),
        (FeatureConfig(name="edge", vertical="yes"), ["vertical", "true or false"]),
        (FeatureConfig(name="edge", vertical=True, reference=[0, 1, -3, 5, 0, 0]), ["vertical", "alpha and beta"]),
    ],
)
def test_bad_vertical_configs_raise_naming_the_field(cfg, fragments):
    with pytest.raises(ValueError) as info:
        cfg.validate()
    assert str(info.value).startswith("vertical")
    for fragment in fragments:
        assert fragment in str(info.value)


def test_vertical_is_read_from_a_scenario_yaml_and_refused_for_a_surface():
    scenario = LoadScenario(data="experiment: {feature: {name: edge, vertical: true}}")
    assert scenario.experiment.feature.vertical is True
    with pytest.raises(ValueError, match="experiment.feature.vertical: .*edge feature only"):
        LoadScenario(data="experiment: {feature: {name: surface, vertical: true}}")


def test_the_start_pose_must_be_vertical():
    with pytest.raises(ValueError, match="vertical start pose"):
        make(X0=to_transform(B_P_S_TILTED))
    make(X0=to_transform(B_P_S_VERTICAL))  # a yawed vertical pose is fine
    make(vertical=False, X0=to_transform(B_P_S_TILTED))  # and 3D mode takes any start pose


# --- projection to vertical ----------------------------------------------------------------------


def test_project_to_vertical_keeps_the_origin_and_the_heading():
    X = to_transform(B_P_S_TILTED)
    V = project_to_vertical(X)
    np.testing.assert_array_equal(V.translation(), X.translation())
    assert tilt_from_vertical(V) == pytest.approx(0.0, abs=1e-12)
    R_expected = Rotation.from_euler("z", 40, degrees=True).as_matrix()  # extrinsic xyz: yaw is the heading
    np.testing.assert_allclose(V.rotation().matrix(), R_expected, atol=1e-12)
    assert tilt_from_vertical(X) == pytest.approx(np.arccos(np.cos(5 * DEG) * np.cos(3 * DEG)), abs=1e-12)


# --- the controller in vertical mode -------------------------------------------------------------


def test_a_tilted_estimate_produces_no_roll_or_pitch():
    controller, context = make()
    fix(controller, context, TILTED_ESTIMATE, B_P_S_VERTICAL)
    for E, U, I, X in run(controller, context, 5):
        np.testing.assert_array_equal(E[3:5], 0.0)
        np.testing.assert_array_equal(U[3:5], 0.0)
        np.testing.assert_array_equal(I[3:5], 0.0)  # the roll/pitch integrals stay at zero
        assert sensor_z_tilt_deg(RigidTransform(X)) < 1e-9
    # ... while x, z and yaw were corrected.
    assert abs(U[0]) > 0.5 and abs(U[2]) > 0.3 and abs(U[5]) > 5


def test_a_tilted_measured_pose_is_commanded_back_to_vertical():
    controller, context = make()
    fix(controller, context, [0, 0, -3, 0, 0, 0], B_P_S_TILTED)  # at the reference: only the 1 mm step
    _, U = update(controller, context)
    np.testing.assert_allclose(U, [0, 1, 0, 0, 0, 0], atol=1e-9)
    X = command(controller, context)
    assert sensor_z_tilt_deg(X) < 1e-9
    # The heading is kept and the step is horizontal, along the vertical sensor's y.
    np.testing.assert_allclose(from_transform(X)[3:], [0, 0, 40], atol=1e-9)
    heading_y = np.array([-np.sin(40 * DEG), np.cos(40 * DEG), 0])
    np.testing.assert_allclose(X.translation(), to_transform(B_P_S_TILTED).translation() + 1 * MM * heading_y,
                               atol=1e-12)
    # 3D mode would have kept the tilt.
    controller_3d, context_3d = make(vertical=False)
    fix(controller_3d, context_3d, [0, 0, -3, 0, 0, 0], B_P_S_TILTED)
    update(controller_3d, context_3d)
    assert sensor_z_tilt_deg(command(controller_3d, context_3d)) > 5


def test_x_z_and_yaw_act_as_in_3d_mode():
    """From a vertical pose, vertical mode on a tilted estimate equals 3D mode on its level part."""
    vertical, v_context = make()
    fix(vertical, v_context, TILTED_ESTIMATE, B_P_S_VERTICAL)
    full, f_context = make(vertical=False)
    fix(full, f_context, LEVEL_ESTIMATE, B_P_S_VERTICAL)
    for a, b in zip(run(vertical, v_context, 4), run(full, f_context, 4)):
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, y, atol=1e-9)
    # ... and it is the paper's PI law on x, z and yaw.
    controller, context = make()
    fix(controller, context, LEVEL_ESTIMATE, B_P_S_VERTICAL)
    E, U = update(controller, context)
    E_expected = from_transform(to_transform(LEVEL_ESTIMATE).inverse() @ to_transform([0, 1, -3, 0, 0, 0]))
    np.testing.assert_allclose(E, E_expected, atol=1e-9)
    assert np.all(E_expected[3:5] == 0) and np.all(np.abs(E_expected[[0, 2, 5]]) > 0.5)
    kp, ki = np.array([1 / 2, 1, 1 / 2, 1 / 2, 1 / 2, 1 / 2]), np.array([3 / 10, 0, 3 / 10, 1 / 10, 1 / 10, 1 / 10])
    np.testing.assert_allclose(U, kp * E_expected + ki * E_expected, atol=1e-9)  # I = E after one update


def test_3d_mode_still_acts_on_roll_and_pitch():
    controller, context = make(vertical=False)
    fix(controller, context, TILTED_ESTIMATE, B_P_S_VERTICAL)
    _, U = update(controller, context)
    assert abs(U[3]) > 1 and abs(U[4]) > 1
    assert sensor_z_tilt_deg(command(controller, context)) > 2


# --- the learned loop round the planar objects ---------------------------------------------------

OBJECTS_FILE = scenarios_file().with_name("objects.yaml")

# (file, scenario, steps): the perimeter plus a margin for the first steps onto the edge (the
# objects.yaml comments give the perimeters: disk 346 mm, volute 353, teardrop 362, clover 363,
# spiral 952).
PLANAR_EDGES = [
    (scenarios_file(), "disk", 360),
    (OBJECTS_FILE, "volute", 368),
    (OBJECTS_FILE, "teardrop", 380),
    (OBJECTS_FILE, "clover", 376),
    (OBJECTS_FILE, "spiral", 965),
]


@pytest.mark.slow
@pytest.mark.parametrize("filename, name, steps", PLANAR_EDGES, ids=[p[1] for p in PLANAR_EDGES])
def test_learned_vertical_loop_goes_all_the_way_round(tmp_path, filename, name, steps):
    scenario = LoadScenario(filename=filename, scenario_name=name)
    start = np.asarray(scenario.station.start_pose)
    assert start[3] == 0 and start[4] == 0, "a vertical run starts vertical"
    scenario.experiment.estimator = PoseNet()
    scenario.experiment.feature.vertical = True
    scenario.experiment.steps = steps
    summary = RunServo(scenario.validate(), tmp_path)
    assert summary["completed"], summary["error"]
    data = ReadTrajectory(tmp_path / "trajectory.csv")
    assert summary["loop_closed_at_step"] is not None, summary["loop_closure_mm"]
    # The sensor points straight down at every step.
    tilt = np.degrees(np.arccos(np.cos(np.radians(data["bs_alpha_deg"])) * np.cos(np.radians(data["bs_beta_deg"]))))
    assert np.max(tilt) < 1.0
    # It follows the edge at the reference depth away from the corners (where the edge normal,
    # and so the ground truth, is ill-defined): the median over the lap.
    x, z = data["true_x_mm"][SETTLE:], data["true_z_mm"][SETTLE:]
    assert np.nanmedian(np.abs(x)) < 0.5
    assert np.nanmedian(np.abs(z + 3)) < 0.5
