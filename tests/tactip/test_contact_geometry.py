"""The TacTip's depth probe renders the rays its pixel model says it does."""

import numpy as np
import pytest

from pbts_drake.core.pose import to_transform
from pbts_drake.station.config import ObjectSpec
from pbts_drake.station.tactip_rig import TactipRig
from pbts_drake.tactip.config import SimTactip


@pytest.mark.parametrize("size", [64, 96])
def test_rendered_depth_is_the_plane_along_each_pixel_ray(size):
    """Depth images of the disk's flat top under tilts and yaw are the analytic intersection of
    each pixel's ray (pixel (u, v) centred at (u, v), Drake's documented camera model, the one the
    pins and the contact point use) with the plane, to depth-buffer precision. A renderer whose
    rays sat half a pixel off this model would be off by about 0.1 mm here."""
    rig = TactipRig([ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])],
                    SimTactip(depth_image_size=size))
    probe = rig.sensor.probe
    info = probe.info
    u, v = np.meshgrid(np.arange(size), np.arange(size))
    rays_S = np.stack([(u - info.center_x()) / info.focal_x(), (v - info.center_y()) / info.focal_y(),
                       np.ones((size, size))], axis=-1) * [1.0, -1.0, -1.0]  # z-depth 1 along each ray
    for pose6 in ([0, 0, -3, 10, 0, 0], [0, 0, -3, -10, 0, 0], [0, 0, -3, 0, 10, 0], [0, 0, -3, 8, -6, 40]):
        X_BS = to_transform(pose6)
        depth = probe.render(rig._place(X_BS), X_BS)
        C_B = X_BS @ np.array([0.0, 0.0, probe.radius])
        rays_B = rays_S @ X_BS.rotation().matrix().T
        expected = -C_B[2] / rays_B[..., 2]  # the top face is the plane z = 0
        seen = np.isfinite(depth) & (depth > 0) & (depth < 0.9 * probe.radius) & (expected > 0)
        assert seen.sum() > 0.2 * size * size
        np.testing.assert_allclose(depth[seen], expected[seen], atol=5e-6, err_msg=str(pose6))
