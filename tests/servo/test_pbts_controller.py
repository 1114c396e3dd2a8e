"""Tests for PbtsController: the discrete PI servo law on SE(3) (paper eqs. 1, 9, 10).

The controller is driven with fixed input values and forced periodic updates; expected values are
worked out by hand in paper units (mm, deg) or with independent scipy homogeneous matrices.

Output semantics (controller docstring): ``integrated_error`` is the state I after the last update;
``pose_error`` and ``control_correction`` are E and U computed from the present inputs, i.e. what the
next update applies. So :func:`update` reads E and U just before forcing the update, and every test
also checks that the command pose really was ``measured * U``.
"""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from scipy.spatial.transform import Rotation

from pbts_drake.core.features import FeatureConfig, resolve_feature
from pbts_drake.core.pose import from_transform, to_transform
from pbts_drake.servo.pbts_controller import PbtsController

MM = 1e-3
DEG = np.pi / 180
TO_SI = np.array([MM, MM, MM, DEG, DEG, DEG])
# A generic sensor pose in the base frame: tilted and yawed, so sensor axes are not base axes.
B_P_S = np.array([400.0, 20.0, 77.0, 170.0, 10.0, 60.0])


def scipy_matrix(pose6):
    p = np.asarray(pose6, dtype=float)
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("xyz", p[3:], degrees=True).as_matrix()
    M[:3, 3] = p[:3] * MM
    return M


def scipy_pose6(M):
    return np.concatenate([M[:3, 3] / MM, Rotation.from_matrix(M[:3, :3]).as_euler("xyz", degrees=True)])


def make(feature="surface", period=0.1, X0=None, **overrides):
    f = resolve_feature(FeatureConfig(name=feature, **overrides))
    controller = PbtsController(f, period, X0 if X0 is not None else RigidTransform())
    context = controller.CreateDefaultContext()
    return controller, context


def fix(controller, context, estimate6, measured6=(0, 0, 0, 0, 0, 0)):
    controller.GetInputPort("X_FS_estimated").FixValue(context, to_transform(estimate6))
    controller.GetInputPort("X_BS_measured").FixValue(context, to_transform(measured6))


def step(controller, context, n=1):
    for _ in range(n):
        values = controller.EvalUniquePeriodicDiscreteUpdate(context)
        context.SetDiscreteState(values)


def out6(controller, context, name):
    """A 6-vector output converted by hand from SI (m, rad) to paper units (mm, deg)."""
    return controller.GetOutputPort(name).Eval(context) / TO_SI


def command(controller, context):
    return controller.GetOutputPort("X_BS_command").Eval(context)


def update(controller, context):
    """Reads the previewed E and U (mm, deg), forces one update, checks U was applied; returns E, U."""
    E = out6(controller, context, "pose_error")
    U = out6(controller, context, "control_correction")
    measured = controller.GetInputPort("X_BS_measured").Eval(context)
    step(controller, context)
    np.testing.assert_allclose(command(controller, context).GetAsMatrix4(),
                               (measured @ to_transform(U)).GetAsMatrix4(), atol=1e-12)
    return E, U


# --- construction and ports ----------------------------------------------------------------------


def test_ports_and_period():
    controller, context = make(period=0.05)
    assert controller.period_sec == 0.05
    assert controller.feature.name == "surface"
    inputs = [controller.get_input_port(i).get_name() for i in range(controller.num_input_ports())]
    outputs = [controller.get_output_port(i).get_name() for i in range(controller.num_output_ports())]
    assert inputs == ["X_FS_estimated", "X_BS_measured"]
    assert outputs == ["X_BS_command", "pose_error", "control_correction", "integrated_error"]
    for name in ("pose_error", "control_correction", "integrated_error"):
        assert controller.GetOutputPort(name).size() == 6
    assert isinstance(command(controller, context), RigidTransform)
    np.testing.assert_array_equal(controller.GetOutputPort("integrated_error").Eval(context), np.zeros(6))
    attribute = controller.GetUniquePeriodicDiscreteUpdateAttribute()
    assert attribute is not None
    assert attribute.period_sec() == 0.05 and attribute.offset_sec() == 0.0


@pytest.mark.parametrize("period", [0.0, -0.1, float("nan")])
def test_non_positive_period_raises(period):
    with pytest.raises(ValueError, match="period"):
        PbtsController(resolve_feature("surface"), period, RigidTransform())


# --- (f) held command before any update ----------------------------------------------------------


def test_command_before_update_is_initial_pose_and_set_command_changes_it():
    X0 = to_transform(B_P_S)
    controller, context = make(X0=X0)
    np.testing.assert_allclose(command(controller, context).GetAsMatrix4(), X0.GetAsMatrix4(), atol=1e-12)
    X1 = to_transform([300.0, -50.0, 120.0, 180.0, 0.0, -30.0])
    controller.set_command(context, X1)
    np.testing.assert_allclose(command(controller, context).GetAsMatrix4(), X1.GetAsMatrix4(), atol=1e-12)
    # the integral is untouched
    np.testing.assert_array_equal(controller.GetOutputPort("integrated_error").Eval(context), np.zeros(6))


def test_command_and_integral_are_held_between_updates():
    controller, context = make(X0=RigidTransform())
    fix(controller, context, [0, 0, -2, 0, 0, 0], B_P_S)
    update(controller, context)
    held = command(controller, context).GetAsMatrix4()
    held_I = controller.GetOutputPort("integrated_error").Eval(context).copy()
    # new inputs change the preview of E and U, but not the command or I until the next update
    fix(controller, context, [0, 0, 0, 10, 0, 0], [0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(command(controller, context).GetAsMatrix4(), held)
    np.testing.assert_array_equal(controller.GetOutputPort("integrated_error").Eval(context), held_I)
    assert out6(controller, context, "pose_error")[3] == pytest.approx(-10.0)


# --- (a) estimate equal to the reference: only the exploration step remains -----------------------


def test_estimate_at_reference_moves_one_mm_along_sensor_y():
    controller, context = make()
    fix(controller, context, [0, 1, -3, 0, 0, 0], B_P_S)  # y=1 is not predicted: masked to 0
    E, U = update(controller, context)
    np.testing.assert_allclose(E, [0, 1, 0, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(U, [0, 1, 0, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(out6(controller, context, "integrated_error"), np.zeros(6), atol=1e-9)

    M = scipy_matrix(B_P_S)
    sensor_y_in_base = M[:3, 1]
    X = command(controller, context)
    np.testing.assert_allclose(X.translation(), M[:3, 3] + 1 * MM * sensor_y_in_base, atol=1e-12)
    np.testing.assert_allclose(X.rotation().matrix(), M[:3, :3], atol=1e-12)
    # and NOT along the base y axis
    assert np.linalg.norm(X.translation() - (M[:3, 3] + [0, 1 * MM, 0])) > 0.5 * MM


def test_outputs_are_si():
    controller, context = make()
    fix(controller, context, [0, 0, -2, 4, 0, 0])
    E = controller.GetOutputPort("pose_error").Eval(context)
    # rotation error -4 deg about x; translation (0, 1, -1) mm rotated by Rx(-4 deg)
    c, s = np.cos(4 * DEG), np.sin(4 * DEG)
    expected_E = np.array([0, (c * 1 + s * -1) * MM, (-s * 1 + c * -1) * MM, -4 * DEG, 0, 0])
    np.testing.assert_allclose(E, expected_E, atol=1e-12)
    assert abs(E[3]) < 0.1  # radians, not degrees
    assert abs(E[2]) < 0.01  # metres, not millimetres
    kp = np.array([1, 1, 0.5, 0.5, 0.5, 1])
    ki = np.array([0, 0, 0.3, 0.1, 0.1, 0])
    I = np.clip(expected_E, -np.array([0, 0, 5, 15, 15, 0]) * TO_SI, np.array([0, 0, 5, 15, 15, 0]) * TO_SI)
    np.testing.assert_allclose(controller.GetOutputPort("control_correction").Eval(context),
                               kp * expected_E + ki * I, atol=1e-12)
    step(controller, context)
    np.testing.assert_allclose(controller.GetOutputPort("integrated_error").Eval(context), I, atol=1e-12)


# --- (b) pure depth error ------------------------------------------------------------------------


def test_depth_error_with_reference_on_the_axis():
    controller, context = make(reference=[0, 0, -3, 0, 0, 0])
    fix(controller, context, [0, 0, -2, 0, 0, 0])
    E, U = update(controller, context)
    np.testing.assert_allclose(E, [0, 0, -1, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, -1, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(U, [0, 0, 0.5 * -1 + 0.3 * -1, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(command(controller, context).translation(), [0, 0, -0.8 * MM], atol=1e-12)
    E, U = update(controller, context)
    np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, -2, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(U, [0, 0, 0.5 * -1 + 0.3 * -2, 0, 0, 0], atol=1e-9)
    # measured is fixed at the identity, so the command is U itself (not accumulated)
    np.testing.assert_allclose(command(controller, context).translation(), [0, 0, -1.1 * MM], atol=1e-12)


def test_depth_error_with_paper_reference():
    controller, context = make()  # reference (0, 1, -3; 0, 0, 0)
    fix(controller, context, [0, 0, -2, 0, 0, 0])
    E, U = update(controller, context)
    np.testing.assert_allclose(E, [0, 1, -1, 0, 0, 0], atol=1e-9)
    # the y integral is bounded at 0 (and K_I y = 0)
    np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, -1, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(U, [0, 1, -0.8, 0, 0, 0], atol=1e-9)
    E, U = update(controller, context)
    np.testing.assert_allclose(U, [0, 1, -1.1, 0, 0, 0], atol=1e-9)


def test_simulator_runs_one_update_per_period():
    controller, context = make(reference=[0, 0, -3, 0, 0, 0], period=0.1)
    fix(controller, context, [0, 0, -2, 0, 0, 0])
    simulator = Simulator(controller, context)
    simulator.AdvanceTo(0.25)  # updates at t = 0, 0.1, 0.2
    np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, -3, 0, 0, 0], atol=1e-9)
    # the command holds U of the update at t = 0.2
    np.testing.assert_allclose(from_transform(command(controller, context)),
                               [0, 0, 0.5 * -1 + 0.3 * -3, 0, 0, 0], atol=1e-9)


# --- (c) anti-windup -----------------------------------------------------------------------------


def test_integral_saturates_at_depth_bound():
    controller, context = make(reference=[0, 0, -3, 0, 0, 0])
    fix(controller, context, [0, 0, 1, 0, 0, 0])  # E_z = -4 mm every update
    for I_z in [-4, -5, -5, -5, -5]:
        E, U = update(controller, context)
        np.testing.assert_allclose(E, [0, 0, -4, 0, 0, 0], atol=1e-9)
        np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, I_z, 0, 0, 0], atol=1e-9)
        np.testing.assert_allclose(U, [0, 0, 0.5 * -4 + 0.3 * I_z, 0, 0, 0], atol=1e-9)
    assert controller.GetOutputPort("integrated_error").Eval(context)[2] == pytest.approx(-5 * MM)


def test_integral_saturates_at_angle_bound():
    controller, context = make(reference=[0, 0, -3, 0, 0, 0])
    fix(controller, context, [0, 0, -3, 10, -12, 0])
    E_expected = scipy_pose6(np.linalg.inv(scipy_matrix([0, 0, -3, 10, -12, 0])) @ scipy_matrix([0, 0, -3, 0, 0, 0]))
    assert E_expected[3] < -9 and E_expected[4] > 11  # about (-10, +12) deg
    I = np.zeros(6)
    bounds = np.array([0, 0, 5, 15, 15, 0])
    for _ in range(4):
        E, U = update(controller, context)
        I = np.clip(I + E_expected, -bounds, bounds)
        np.testing.assert_allclose(E, E_expected, atol=1e-8)
        np.testing.assert_allclose(out6(controller, context, "integrated_error"), I, atol=1e-8)
        np.testing.assert_allclose(U, np.array([1, 1, 0.5, 0.5, 0.5, 1]) * E_expected
                                   + np.array([0, 0, 0.3, 0.1, 0.1, 0]) * I, atol=1e-8)
    np.testing.assert_allclose(out6(controller, context, "integrated_error")[3:5], [-15, 15], atol=1e-9)
    _, u_saturated = update(controller, context)
    for _ in range(3):
        _, U = update(controller, context)
        np.testing.assert_allclose(U, u_saturated, atol=1e-9)  # U stops growing


def test_integral_unwinds_from_the_bound_immediately():
    controller, context = make(reference=[0, 0, -3, 0, 0, 0])
    fix(controller, context, [0, 0, 1, 0, 0, 0])
    step(controller, context, 10)  # saturated at -5 mm
    fix(controller, context, [0, 0, -5, 0, 0, 0])  # now E_z = +2 mm
    update(controller, context)
    np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, -3, 0, 0, 0], atol=1e-9)


# --- (d) reset ---------------------------------------------------------------------------------


def test_reset_integral():
    controller, context = make(reference=[0, 0, -3, 0, 0, 0])
    fix(controller, context, [0, 0, -2, 0, 0, 0])
    step(controller, context, 3)
    np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, -3, 0, 0, 0], atol=1e-9)
    controller.reset_integral(context)
    np.testing.assert_array_equal(controller.GetOutputPort("integrated_error").Eval(context), np.zeros(6))
    E, U = update(controller, context)
    np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, -1, 0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(U, [0, 0, -0.8, 0, 0, 0], atol=1e-9)


# --- (e) components the feature cannot predict are ignored ---------------------------------------


@pytest.mark.parametrize(
    "feature, clean, dirty",
    [
        ("surface", [0, 0, -2, 5, -3, 0], [7, -4, -2, 5, -3, 25]),
        ("edge", [1.5, 0, -2, 5, -3, 20], [1.5, 6, -2, 5, -3, 20]),
    ],
)
def test_unpredicted_components_of_the_estimate_are_ignored(feature, clean, dirty):
    results = []
    for estimate in (clean, dirty):
        controller, context = make(feature)
        fix(controller, context, estimate, B_P_S)
        E1, U1 = update(controller, context)
        E2, U2 = update(controller, context)
        results.append([E1, U1, E2, U2, out6(controller, context, "integrated_error"),
                        command(controller, context).GetAsMatrix4()])
    for a, b in zip(*results):
        np.testing.assert_allclose(a, b, atol=1e-9)
    assert np.max(np.abs(results[0][1])) > 0.5  # the case is not trivially zero


# --- (g) edge feature with yaw -------------------------------------------------------------------


def test_edge_yaw_error_and_bound():
    controller, context = make("edge", reference=[0, 0, -3, 0, 0, 0])
    fix(controller, context, [0, 0, -3, 0, 0, 30])
    for I_g in [-30, -45, -45]:
        E, U = update(controller, context)
        np.testing.assert_allclose(E, [0, 0, 0, 0, 0, -30], atol=1e-9)
        np.testing.assert_allclose(out6(controller, context, "integrated_error"), [0, 0, 0, 0, 0, I_g], atol=1e-9)
        np.testing.assert_allclose(U, [0, 0, 0, 0, 0, 0.5 * -30 + 0.1 * I_g], atol=1e-9)
    np.testing.assert_allclose(from_transform(command(controller, context)), [0, 0, 0, 0, 0, -19.5], atol=1e-9)


def test_surface_ignores_yaw_that_edge_corrects():
    estimate = [0, 0, -3, 0, 0, 30]
    s_controller, s_context = make("surface", reference=[0, 0, -3, 0, 0, 0])
    fix(s_controller, s_context, estimate)
    _, U = update(s_controller, s_context)
    np.testing.assert_allclose(U, np.zeros(6), atol=1e-9)


def test_edge_general_case_against_scipy():
    estimate = np.array([1.5, 0.0, -2.0, 4.0, -6.0, 20.0])
    reference = np.array([0.0, 1.0, -3.0, 0.0, 0.0, 0.0])
    controller, context = make("edge")
    fix(controller, context, estimate, B_P_S)
    kp = np.array([1 / 2, 1, 1 / 2, 1 / 2, 1 / 2, 1 / 2])
    ki = np.array([3 / 10, 0, 3 / 10, 1 / 10, 1 / 10, 1 / 10])
    bounds = np.array([5, 0, 5, 15, 15, 45])
    E_expected = scipy_pose6(np.linalg.inv(scipy_matrix(estimate)) @ scipy_matrix(reference))
    I = np.zeros(6)
    for _ in range(3):
        E, U = update(controller, context)
        I = np.clip(I + E_expected, -bounds, bounds)
        U_expected = kp * E_expected + ki * I
        np.testing.assert_allclose(E, E_expected, atol=1e-8)
        np.testing.assert_allclose(out6(controller, context, "integrated_error"), I, atol=1e-8)
        np.testing.assert_allclose(U, U_expected, atol=1e-8)
        np.testing.assert_allclose(command(controller, context).GetAsMatrix4(),
                                   scipy_matrix(B_P_S) @ scipy_matrix(U_expected), atol=1e-12)
    assert I[0] == pytest.approx(3 * E_expected[0]) and abs(I[0]) < 5  # x integrates (edge K_I x = 3/10)


# --- (h) eq. 10 is a right multiplication --------------------------------------------------------


def test_command_is_measured_times_correction():
    estimate = np.array([0.0, 0.0, -2.0, 5.0, -7.0, 0.0])
    reference = np.array([0.0, 1.0, -3.0, 0.0, 0.0, 0.0])
    controller, context = make()
    fix(controller, context, estimate, B_P_S)
    step(controller, context)
    E = scipy_pose6(np.linalg.inv(scipy_matrix(estimate)) @ scipy_matrix(reference))
    I = np.clip(E, -np.array([0, 0, 5, 15, 15, 0]), [0, 0, 5, 15, 15, 0])
    U = np.array([1, 1, 0.5, 0.5, 0.5, 1]) * E + np.array([0, 0, 0.3, 0.1, 0.1, 0]) * I
    right = scipy_matrix(B_P_S) @ scipy_matrix(U)
    left = scipy_matrix(U) @ scipy_matrix(B_P_S)
    X = command(controller, context).GetAsMatrix4()
    np.testing.assert_allclose(X, right, atol=1e-12)
    assert np.max(np.abs(X - left)) > 1e-3


def test_command_follows_the_measured_pose_not_the_previous_command():
    controller, context = make(X0=to_transform([0, 0, 500, 0, 0, 0]))
    fix(controller, context, [0, 1, -3, 0, 0, 0], [100, 0, 0, 0, 0, 0])
    step(controller, context)
    np.testing.assert_allclose(from_transform(command(controller, context)), [100, 1, 0, 0, 0, 0], atol=1e-9)
    fix(controller, context, [0, 1, -3, 0, 0, 0], [200, 0, 0, 0, 0, 0])
    step(controller, context)
    np.testing.assert_allclose(from_transform(command(controller, context)), [200, 1, 0, 0, 0, 0], atol=1e-9)


def test_fix_value_accepts_abstract_value():
    controller, context = make()
    controller.GetInputPort("X_FS_estimated").FixValue(context, AbstractValue.Make(to_transform([0, 0, -3, 0, 0, 0])))
    controller.GetInputPort("X_BS_measured").FixValue(context, AbstractValue.Make(RigidTransform()))
    step(controller, context)
    np.testing.assert_allclose(from_transform(command(controller, context)), [0, 1, 0, 0, 0, 0], atol=1e-9)
