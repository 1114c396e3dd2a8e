"""Mirror augmentation: the label transforms, and the symmetry itself on the simulated TacTip."""

import numpy as np
import pytest
import torch
from pydrake.math import RigidTransform

from pbts_drake.apps.collect import CollectionStation, FeatureFrame, _CollectionRig
from pbts_drake.core.pose import to_transform
from pbts_drake.posenet.augment import FEATURE_MIRRORS, MirrorAugmentation


def test_mirrors_flip_the_image_axis_and_negate_the_right_components():
    components = ("x", "z", "alpha", "beta", "gamma")
    augment = MirrorAugmentation("edge", components, np.zeros(5))
    images = torch.arange(2 * 4 * 4, dtype=torch.uint8).view(2, 1, 4, 4).repeat(200, 1, 1, 1)
    targets = torch.tensor([[0.1, -0.2, 0.3, 0.4, 0.5]]).repeat(400, 1)
    out_images, out_targets = augment(images, targets, torch.Generator().manual_seed(0))
    flipped = (out_targets[:, 2] < 0)
    assert 0.4 < flipped.float().mean() < 0.6
    expected = torch.tensor([0.1, -0.2, -0.3, 0.4, -0.5])  # y -> -y: alpha and gamma change sign
    assert torch.equal(out_targets[flipped], expected.repeat(int(flipped.sum()), 1))
    assert torch.equal(out_images[flipped], images[flipped].flip(2))  # rows reversed
    assert torch.equal(out_images[~flipped], images[~flipped])
    assert torch.equal(out_targets[~flipped], targets[~flipped])


def test_surface_uses_both_mirrors_and_off_centre_ranges_are_refused():
    augment = MirrorAugmentation("surface", ("z", "alpha", "beta"), np.array([-3.0, 0.0, 0.0]))
    targets = torch.tensor([[0.5, 0.5, 0.5]]).repeat(1000, 1)
    images = torch.zeros((1000, 1, 8, 8), dtype=torch.uint8)
    _, out = augment(images, targets, torch.Generator().manual_seed(1))
    assert torch.all(out[:, 0] == 0.5)  # z never changes sign
    signs = {tuple(row) for row in torch.sign(out[:, 1:]).tolist()}
    assert signs == {(1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)}
    with pytest.raises(ValueError, match="centred on zero.*alpha"):
        MirrorAugmentation("surface", ("z", "alpha", "beta"), np.array([-3.0, 2.0, 0.0]))


def _mirrored(mirror_signs, label, shift):
    s = np.array(mirror_signs, dtype=float)
    return np.array(label) * s, np.array(shift) * s


@pytest.mark.parametrize("feature", ["edge", "surface"])
def test_the_simulated_sensor_is_mirror_symmetric(feature):
    """A mirrored touch (pose and displacement) gives the mirrored image, up to a few pixels
    (the noise-free sensor; 0.2 % of the pixels)."""
    config = CollectionStation(feature)
    config.sensor.noise_std = 0.0
    config.sensor.brightness_variation = 0.0
    station = _CollectionRig(config)
    X_BF = FeatureFrame(config, feature)
    up = X_BF.rotation().col(2)

    def touch(label, shift):  # the collection procedure: touch down displaced, slide, capture, lift
        X_BS_label = X_BF @ to_transform(np.asarray(label, float))
        X_BS_touch = X_BS_label @ to_transform(np.asarray(shift, float))
        station.move(RigidTransform(X_BS_touch.rotation(), X_BS_touch.translation() + 0.008 * up))
        station.frame(draw=False)
        station.move(X_BS_touch)
        station.frame(draw=False)
        station.move(X_BS_label)
        image = station.frame(draw=True).tactile_image.copy()
        station.move(RigidTransform(X_BS_label.rotation(), X_BS_label.translation() + 0.008 * up))
        return image

    # Off-centre and yawed: a sensing grid offset from the pins' rays (the depth render had been half
    # a pixel off) shows here as an edge shifted across itself, differently in the mirror.
    x, gamma = (1.4, 40.0) if feature == "edge" else (0.0, 0.0)
    label, shift = [x, 0, -3, 8, -6, gamma], [1, 2, 0, 1, 2, 3]
    image = touch(label, shift)
    for mirror in FEATURE_MIRRORS[feature]:
        mirrored = touch(*_mirrored(mirror.signs, label, shift))
        flipped_back = np.flip(mirrored, axis=mirror.image_dim - 2)
        assert np.mean(image != flipped_back) < 0.002, mirror.name
        assert np.mean(image != mirrored) > 0.1, mirror.name  # the pose matters: not trivially equal
    if feature == "edge":  # ... where the same touch 0.3 mm further out is clearly another image
        further = touch([x + 0.3] + label[1:], shift)
        assert np.mean(image != further) > 0.002
