"""The simulated TacTip: images, marker physics, shear as state, indentation accuracy."""

import cv2
import numpy as np
import pytest
from pydrake.math import RigidTransform, RotationMatrix
from unshipped_objects import write_trefoil

from pbts_drake.core.pose import to_transform
from pbts_drake.station.config import ObjectSpec
from pbts_drake.station.tactip_rig import TactipRig
from pbts_drake.tactip.config import SimTactip
from pbts_drake.tactip.pins import pin_directions

R = 0.02
DISK = ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])  # top face at z = 0, r 55 mm
SPHERE = ObjectSpec("package://pbts_drake/objects/sphere.sdf", [0, 0, 0, 0, 0, 0])  # r 150 mm at the origin
ON_TOP = [-20, 0]  # well inside the disk's top face (mm)


@pytest.fixture(scope="module")
def disk_rig():
    return TactipRig([DISK])


@pytest.fixture(scope="module")
def quiet_disk_rig():
    """No gravity sag and no noise: marker positions from contact alone."""
    config = SimTactip(gravity_sag_mm=0.0, noise_std=0.0, brightness_variation=0.0)
    return TactipRig([DISK], config)


def _press(rig, x, y, z, a=0.0, b=0.0, g=0.0):
    return rig.press(to_transform([x, y, z, a, b, g]))


def _rest(rig):
    return _press(rig, *ON_TOP, 30.0)  # 30 mm above the top: no contact


def _blobs(image):
    n, _, stats, _ = cv2.connectedComponentsWithStats(image, connectivity=8)
    return stats[1:]  # without the background


def test_rest_frame_has_127_separate_marker_blobs(disk_rig):
    frame = _rest(disk_rig)
    assert not frame.in_contact
    assert frame.camera_image.shape == (480, 640) and frame.camera_image.dtype == np.uint8
    assert frame.tactile_image.shape == (128, 128)
    assert set(np.unique(frame.tactile_image)) <= {0, 255}
    blobs = _blobs(frame.tactile_image)
    assert len(blobs) == 127
    areas = blobs[:, cv2.CC_STAT_AREA]
    assert areas.min() >= 4 and areas.max() < 80  # compact dots, none merged
    # The raw frame looks like a TacTip: dark dome, bright surround and markers.
    raw = frame.camera_image
    assert raw[240, 320] < 100 or raw[240, 320] > 200  # centre is a marker or the dark dome
    assert raw[5, 5] > 200  # lit surround
    assert np.median(raw[200:280, 200:440]) < 120  # mostly dark dome around the centre


def test_no_contact_image_is_the_rest_image_up_to_noise(disk_rig):
    a, b = _rest(disk_rig), _press(disk_rig, *ON_TOP, 10.0)
    assert not a.in_contact and not b.in_contact
    np.testing.assert_allclose(a.marker_px, b.marker_px, atol=1e-9)
    difference = a.camera_image.astype(int) - b.camera_image.astype(int)
    assert np.abs(difference).mean() < 8  # noise and brightness only
    assert np.abs(difference.mean()) < 10


def _displacement(rig, frame):
    rest = _rest(rig)
    return frame.marker_px - rest.marker_px


def test_pressing_a_plane_grows_monotonically_and_radially(quiet_disk_rig):
    rig = quiet_disk_rig
    rest = _rest(rig).marker_px
    centre = rest[0]
    previous = 0.0
    rings = np.concatenate([[0], np.repeat(np.arange(1, 7), 6 * np.arange(1, 7))])
    for depth in (0.5, 1, 2, 3, 4, 5):
        frame = _press(rig, *ON_TOP, -depth)
        assert frame.in_contact
        d = frame.marker_px - rest
        total = np.linalg.norm(d, axis=1).sum()
        assert total > previous
        previous = total
        radial_dir = (rest - centre) / np.maximum(np.linalg.norm(rest - centre, axis=1, keepdims=True), 1e-9)
        radial = np.sum(d * radial_dir, axis=1)
        tangential = d[:, 0] * -radial_dir[:, 1] + d[:, 1] * radial_dir[:, 0]
        assert np.abs(tangential).max() < 0.02 * max(1.0, np.abs(radial).max())
        for ring in range(1, 7):
            values = radial[rings == ring]
            assert values.std() <= 0.08 * abs(values.mean()) + 0.03  # the same all round the ring (px)




def test_tilt_moves_the_pattern_centre(quiet_disk_rig):
    rig = quiet_disk_rig
    rest = _rest(rig).marker_px

    def centre(frame):
        weight = np.linalg.norm(frame.marker_px - rest, axis=1)
        return (rest * weight[:, None]).sum(axis=0) / weight.sum()

    level = centre(_press(rig, *ON_TOP, -3))
    # Image axes: u along +x_S, v along -y_S. Roll +alpha puts the contact towards -y_S (down in
    # the image); pitch +beta towards +x_S (right).
    roll = centre(_press(rig, *ON_TOP, -3, a=10)) - level
    pitch = centre(_press(rig, *ON_TOP, -3, b=10)) - level
    assert roll[1] > 5 and abs(roll[0]) < 0.3 * roll[1]
    assert pitch[0] > 5 and abs(pitch[1]) < 0.3 * pitch[0]
    assert (centre(_press(rig, *ON_TOP, -3, a=-10)) - level)[1] < -5
    assert (centre(_press(rig, *ON_TOP, -3, b=-10)) - level)[0] < -5


def test_edge_pattern_is_one_sided_and_turns_with_yaw(quiet_disk_rig):
    rig = quiet_disk_rig
    rest = _rest(rig).marker_px
    angles = []
    for gamma in (0, 30, 60):
        frame = _press(rig, 55, 0, -3, g=gamma)  # apex on the rim at +x of the disk
        d = np.linalg.norm(frame.marker_px - rest, axis=1)
        moved = d > 0.5
        offset = rest[moved].mean(axis=0) - rest[0]
        # One-sided: the moved markers lie on one side of the centre, towards the top face (-x_F).
        assert np.linalg.norm(offset) > 20
        assert 0.1 < moved.mean() < 0.8
        angles.append(np.degrees(np.arctan2(-offset[1], offset[0])))  # the offset's angle in S
    # In S the top face lies at -x_F, i.e. at angle 180 - gamma.
    for gamma, angle in zip((0, 30, 60), angles):
        assert ((angle - (180 - gamma) + 180) % 360) - 180 == pytest.approx(0, abs=8)


def test_sliding_shears_the_skin_within_the_friction_limit_and_lift_off_removes_it(quiet_disk_rig):
    rig = quiet_disk_rig
    config = rig.config
    target = to_transform([*ON_TOP, -3, 0, 0, 0])
    pressed = rig.press(target)
    slid = rig.slide(to_transform([ON_TOP[0] + 3, ON_TOP[1], -3, 0, 0, 0]), target)
    shift = slid.marker_px - pressed.marker_px
    assert np.abs(slid.camera_image.astype(int) - pressed.camera_image.astype(int)).mean() > 3
    # A global shift: every marker moves the same way (the sensor moved -x, the skin lags: +x_S
    # is +u in the image).
    assert np.all(shift[:, 0] > 0.3)
    assert np.abs(shift[:, 1]).max() < 0.3 * shift[:, 0].max()
    shear = rig.state.shear
    limit = config.shear_limit_per_depth * 3e-3
    assert np.linalg.norm(shear) == pytest.approx(limit, rel=0.02)  # slipped: at the friction limit
    # A shorter slide sticks (below the limit).
    rig.slide(to_transform([ON_TOP[0] + 0.5, ON_TOP[1], -3, 0, 0, 0]), target)
    assert np.linalg.norm(rig.state.shear) == pytest.approx(0.5e-3, rel=0.05)
    # Lift off, then press again: the shear is gone.
    rig.frame(to_transform([*ON_TOP, 10, 0, 0, 0]))
    again = rig.frame(target)
    np.testing.assert_allclose(again.marker_px, pressed.marker_px, atol=0.05)


def test_twisting_in_contact_turns_the_markers(quiet_disk_rig):
    rig = quiet_disk_rig
    pressed = rig.press(to_transform([*ON_TOP, -3, 0, 0, 0]))
    twisted = rig.slide(to_transform([*ON_TOP, -3, 0, 0, -4]), to_transform([*ON_TOP, -3, 0, 0, 0]))
    # The sensor turned +4 deg about its axis; the skin stuck to the object: it turned -4 deg
    # relative to the sensor (within the torsion limit of 1.5 deg/mm at 3 mm).
    assert np.degrees(rig.state.torsion) == pytest.approx(-4, abs=0.05)
    rest_ring = np.pad(pressed.marker_px[1:7] - pressed.marker_px[0], ((0, 0), (0, 1)))
    new_ring = np.pad(twisted.marker_px[1:7] - twisted.marker_px[0], ((0, 0), (0, 1)))
    turn = np.degrees(np.arctan2(np.cross(rest_ring, new_ring)[:, 2], np.sum(rest_ring * new_ring, axis=1)))
    assert np.all(turn > 0.5)  # the image v axis is flipped: a -z_S turn reads positive


def test_gravity_sag_grows_with_tilt():
    rig = TactipRig([DISK], SimTactip(noise_std=0.0, brightness_variation=0.0))
    down = _press(rig, *ON_TOP, 30).marker_px
    sideways = rig.press(RigidTransform(RotationMatrix.MakeYRotation(np.radians(45)), [-0.02, 0, 0.05])).marker_px
    horizontal = rig.press(RigidTransform(RotationMatrix.MakeYRotation(np.radians(90)), [-0.02, 0, 0.05])).marker_px
    quiet = TactipRig([DISK], SimTactip(noise_std=0.0, brightness_variation=0.0, gravity_sag_mm=0.0))
    reference = _press(quiet, *ON_TOP, 30).marker_px
    sag = [np.abs(m - reference).mean() for m in (down, sideways, horizontal)]
    assert sag[0] < 1e-6 < sag[1] < sag[2]


def _ray_plane(C, u, z0=0.0):
    t = (z0 - C[2]) / u[:, 2]
    return np.where(t > 0, t, np.inf)


def _pin_rays(X_BS, config=SimTactip()):
    d_S = pin_directions(config.pin_rings, np.radians(config.max_pin_polar_angle_deg))
    C = X_BS @ np.array([0, 0, R])
    return C, (X_BS.rotation().matrix() @ d_S.T).T


@pytest.mark.parametrize("pose", [[-20, 0, -3, 0, 0, 0], [-20, 5, -2, 8, -6, 20], [-10, -5, -4.5, -12, 10, 0]])
def test_indentation_matches_a_plane(disk_rig, pose):
    X = to_transform(pose)
    measured = disk_rig.indentation_at_pins(X)
    C, u = _pin_rays(X)
    analytic = np.clip(R - _ray_plane(C, u), 0, None)
    inside = analytic > 0.2e-3  # away from the contact boundary's kink
    assert inside.sum() > 10
    assert np.abs(measured[inside] - analytic[inside]).max() < 0.05e-3
    assert np.all(measured[analytic == 0] < 0.05e-3)


def test_indentation_matches_a_sphere():
    rig = TactipRig([SPHERE])
    for pose in ([0, 0, 147, 0, 0, 0], [30, -10, 0, 0, 0, 0]):
        X = to_transform(pose)
        if pose[0]:  # on the sphere's flank, normal to it, 3 mm deep
            p = np.array([30, -10, 0.0])
            n = p / np.linalg.norm(p)
            z = n
            x = np.cross([0, 1.0, 0], z)
            x /= np.linalg.norm(x)
            X = RigidTransform(RotationMatrix(np.column_stack([x, np.cross(z, x), z])), (150 - 3) * 1e-3 * n)
        C, u = _pin_rays(X)
        # Ray from C (outside... or inside the big sphere) to the sphere |p| = 0.15: nearest t > 0.
        b = np.sum(u * C, axis=1)
        c = C.dot(C) - 0.15 ** 2
        disc = b ** 2 - c
        t = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
        t = np.where(t > 0, t, np.inf)
        analytic = np.clip(R - t, 0, None)
        measured = rig.indentation_at_pins(X)
        inside = analytic > 0.2e-3
        assert inside.sum() > 10
        assert np.abs(measured[inside] - analytic[inside]).max() < 0.05e-3


def test_indentation_matches_an_edge(disk_rig):
    """Apex on the rim: rays hit the top face inside the rim, or the side wall, or nothing."""
    X = to_transform([55, 0, -3, 0, 0, 30])
    measured = disk_rig.indentation_at_pins(X)
    C, u = _pin_rays(X)
    t_top = _ray_plane(C, u)
    hit = C + t_top[:, None] * u
    on_top = np.hypot(hit[:, 0], hit[:, 1]) < 0.055
    analytic = np.where(on_top, np.clip(R - t_top, 0, None), np.nan)
    # Side wall x^2 + y^2 = r^2 below the top: solve for t.
    a = u[:, 0] ** 2 + u[:, 1] ** 2
    b = 2 * (C[0] * u[:, 0] + C[1] * u[:, 1])
    c = C[0] ** 2 + C[1] ** 2 - 0.055 ** 2
    disc = b ** 2 - 4 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):  # a = 0 for a vertical ray
        t_side = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
    z_side = C[2] + t_side * u[:, 2]
    side = ~on_top & (t_side > 0) & (z_side < 0) & (z_side > -0.02)
    analytic = np.where(side, np.clip(R - t_side, 0, None), analytic)
    analytic = np.where(np.isnan(analytic), 0.0, analytic)
    inside = analytic > 0.2e-3
    assert inside.sum() > 5
    # Exclude rays within a pixel of the rim (where the depth image interpolates across it).
    rim_distance = np.abs(np.hypot(hit[:, 0], hit[:, 1]) - 0.055)
    clean = inside & (rim_distance > 1.0e-3)
    assert np.abs(measured[clean] - analytic[clean]).max() < 0.05e-3


def test_non_convex_mesh_is_sensed_as_its_true_surface(tmp_path):
    """Pressing the trefoil's top over a concave bay: rays over the bay (inside the convex hull,
    outside the shape) see no contact; rays over the shape see the plane."""
    sdf = write_trefoil(tmp_path)
    rig = TactipRig([ObjectSpec(str(sdf), [0, 0, 0, 0, 0, 0])])
    theta = np.pi / 3  # the middle of a bay: r = 42 mm there, the hull passes ~49 mm out
    X = to_transform([42 * np.cos(theta), 42 * np.sin(theta), -4, 0, 0, 0])
    measured = rig.indentation_at_pins(X)
    C, u = _pin_rays(X)
    t = _ray_plane(C, u)
    hit = C + t[:, None] * u
    r_hit = np.hypot(hit[:, 0], hit[:, 1]) * 1e3
    phi = np.arctan2(hit[:, 1], hit[:, 0])
    r_shape = 50 + 8 * np.cos(3 * phi)
    plane = np.clip(R - t, 0, None)
    in_shape = (r_hit < r_shape - 1.0) & (plane > 0.2e-3)
    in_bay = (r_hit > r_shape + 1.0) & (r_hit < 47.0) & (plane > 0.5e-3)  # a convex hull would press here
    assert in_shape.sum() > 5 and in_bay.sum() > 3
    assert np.abs(measured[in_shape] - plane[in_shape]).max() < 0.05e-3
    assert np.all(measured[in_bay] < 0.5 * plane[in_bay])


def test_contact_force_grows_with_depth(disk_rig):
    forces = [disk_rig.force(to_transform([*ON_TOP, -d, 0, 0, 0])) for d in (0.5, 1, 2, 3, 4, 5)]
    normal = [f[2] for f in forces]
    assert all(b > a for a, b in zip(normal, normal[1:]))
    assert 0.5 < normal[3] < 10  # a few newtons at 3 mm, as the real sensor
    assert np.allclose(disk_rig.force(to_transform([*ON_TOP, 5, 0, 0, 0])), 0)


def test_frames_are_seeded():
    a = TactipRig([DISK], SimTactip(seed=3))
    b = TactipRig([DISK], SimTactip(seed=3))
    c = TactipRig([DISK], SimTactip(seed=4))
    fa, fb, fc = (_press(r, *ON_TOP, -2) for r in (a, b, c))
    assert np.array_equal(fa.camera_image, fb.camera_image)
    assert not np.array_equal(fa.camera_image, fc.camera_image)


def test_the_application_sets_the_threads_and_the_sensor_leaves_them():
    """Compute threads are process-wide: SetComputeThreads (the applications') sets OpenCV's and
    torch's; making a TacTip or a PoseNet estimator changes neither."""
    import torch

    from pbts_drake.core.paths import models_dir
    from pbts_drake.core.threads import SetComputeThreads
    from pbts_drake.servo.pose_estimator import PoseEstimator
    from pbts_drake.tactip.tactip_sensor import TactipSensor

    before = cv2.getNumThreads(), torch.get_num_threads()
    try:
        cv2.setNumThreads(2)
        torch.set_num_threads(2)
        other = cv2.getNumThreads(), torch.get_num_threads()  # (1 where OpenCV has no parallel backend)
        TactipSensor(SimTactip(), [])
        PoseEstimator(models_dir() / "surface", "surface", SimTactip())
        assert (cv2.getNumThreads(), torch.get_num_threads()) == other
        SetComputeThreads(torch_threads=1, opencv_threads=1)
        assert (cv2.getNumThreads(), torch.get_num_threads()) == (1, 1)
        SetComputeThreads(torch_threads=None, opencv_threads=None)
        assert (cv2.getNumThreads(), torch.get_num_threads()) == (1, 1)
    finally:
        cv2.setNumThreads(before[0])
        torch.set_num_threads(before[1])
