"""Marker detection on raw TacTip frames: simulated 127-pin frames against the model's marker
pixels, a real 331-pin frame, and bad input."""

import dataclasses
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from pbts_drake.station.config import ObjectSpec
from pbts_drake.station.tactip_rig import TactipRig, poses
from pbts_drake.tactip.markers import MarkerDetectionConfig, detect_markers

DISK = ObjectSpec("package://pbts_drake/objects/disk.sdf", [0, 0, 0, 0, 0, 0])  # top face at z = 0, radius 55 mm
#: A real TacTip camera frame (640x480 grey) to check the detection on, if the environment names one.
REAL_FRAME = os.environ.get("PBTS_REAL_TACTIP_FRAME", "")
REST, PRESS, TILT, EDGE = [0, 0, 10, 0, 0, 0], [0, 0, -3, 0, 0, 0], [0, 0, -3, 10, 0, 0], [55, 0, -3, 0, 0, 0]


@pytest.fixture(scope="module")
def rig():
    return TactipRig([DISK])


def _match(detected, true):
    """Distance from each detection to its nearest true marker and that marker's index."""
    return cKDTree(true).query(detected)


@pytest.mark.parametrize("pose", [REST, PRESS, TILT], ids=["rest", "press_3mm", "tilted_press"])
def test_all_127_markers_within_a_pixel(rig, pose):
    frame = rig.press(poses(pose)[0])
    detected = detect_markers(frame.camera_image, MarkerDetectionConfig())
    assert detected.shape == (127, 2) and detected.dtype == np.float64
    distance, index = _match(detected, frame.marker_px)
    assert len(set(index)) == 127  # one-to-one
    assert distance.max() < 1.0
    assert np.median(distance) < 0.15 and distance.max() < 0.3  # measured: 0.04-0.05 median, 0.11 max


def test_edge_press_loses_only_a_merged_pair(rig):
    """At the disk's edge the model draws the two central pins 11 px apart, closer than their
    ~14 px diameter: they merge into one blob at their midpoint. Every other pin is found."""
    frame = rig.press(poses(EDGE)[0])
    assert frame.in_contact
    detected = detect_markers(frame.camera_image)
    true = frame.marker_px
    distance, index = _match(detected, true)
    found = distance < 1.0
    assert found.sum() >= 125 and len(set(index[found])) == found.sum()  # measured: 125 of 127
    assert distance[found].max() < 0.3
    # The rest are merged pairs: a blob at the midpoint of two pins that touch, not false blobs.
    pair_distance, pair = cKDTree(true).query(detected[~found], k=2)
    for (i, j), blob in zip(pair, detected[~found]):
        assert np.linalg.norm(true[i] - true[j]) < 14.0
        assert np.linalg.norm(blob - (true[i] + true[j]) / 2) < 1.0
    lost = set(range(len(true))) - set(index[found])
    assert lost <= set(pair.ravel())


def test_sub_pixel_centroids_in_the_simulators_pixel_convention():
    """Discs drawn at known sub-pixel centres (pixel centres at integer coordinates, as in
    TactipCamera) come back as (u, v) = (column, row) within 0.1 px (measured: 0.02 median, 0.06
    max; a half-pixel convention slip would show as 0.7)."""
    image = np.full((480, 640), 40, np.uint8)
    rng = np.random.default_rng(3)
    centres = np.array([[u, v] for u in range(160, 480, 40) for v in range(120, 360, 40)], float)
    centres += rng.uniform(-0.5, 0.5, centres.shape)
    centres[0] = [150.3125, 110.6875]  # u != v, so a swap would show
    centres = np.round(centres * 16) / 16  # what cv2 draws with 4 fractional bits
    for u, v in centres:
        cv2.circle(image, (int(round(u * 16)), int(round(v * 16))), 6 * 16, 240, -1, cv2.LINE_AA, 4)
    detected = detect_markers(image)
    assert detected.shape == centres.shape
    distance, index = _match(detected, centres)
    assert len(set(index)) == len(centres) and distance.max() < 0.1


@pytest.fixture(scope="module")
def real_frame():
    if not REAL_FRAME or not Path(REAL_FRAME).is_file():
        pytest.skip("no real TacTip frame: set PBTS_REAL_TACTIP_FRAME to one (640x480 grey PNG)")
    image = cv2.imread(str(REAL_FRAME), cv2.IMREAD_GRAYSCALE)
    assert image is not None and image.shape == (480, 640)
    return image


def _check_real_detections(detected):
    # 331 pins; measured: all 331 found, no false blobs on the rim glare or the bright surround.
    assert 325 <= len(detected) <= 331
    spacing = cKDTree(detected).query(detected, k=2)[0][:, 1]
    assert spacing.min() > 8.0 and 14.0 < np.median(spacing) < 22.0  # one blob per marker
    radius = np.linalg.norm(detected - detected.mean(axis=0), axis=1)
    assert radius.max() < 200.0  # all inside the dome (its rim images at ~205 px)


def test_real_331_pin_frame(real_frame):
    _check_real_detections(detect_markers(real_frame))


@pytest.mark.parametrize("gain", [0.5, 1.5])
def test_real_frame_under_other_exposures(real_frame, gain):
    exposed = cv2.convertScaleAbs(real_frame, alpha=gain)
    detected = detect_markers(exposed)
    _check_real_detections(detected)
    distance, _ = _match(detected, detect_markers(real_frame))
    assert np.median(distance) < 0.2


def test_region_of_interest(rig):
    frame = rig.press(poses(REST)[0])
    centre = np.array([319.5, 239.5])  # the image centre, where the camera axis meets the frame
    radial = np.sort(np.linalg.norm(frame.marker_px - centre, axis=1))
    gaps = np.diff(radial)
    middle = (radial[:-1] > 50) & (radial[1:] < 150)
    k = np.flatnonzero(middle)[np.argmax(gaps[middle])]  # a radius between two rings of pins
    assert gaps[k] > 4.0
    radius = (radial[k] + radial[k + 1]) / 2
    config = MarkerDetectionConfig(roi_centre=(float(centre[0]), float(centre[1])), roi_radius=float(radius))
    detected = detect_markers(frame.camera_image, config)
    assert len(detected) == k + 1
    assert np.linalg.norm(detected - centre, axis=1).max() < radius


@pytest.mark.parametrize("image", [np.zeros((480, 640, 3), np.uint8), np.zeros((480, 640), np.float32),
                                   np.zeros((480, 640), np.uint16), np.zeros(640, np.uint8), [[0, 255]]],
                         ids=["3_channel", "float", "uint16", "1d", "list"])
def test_bad_input(image):
    with pytest.raises(ValueError, match="2-D uint8"):
        detect_markers(image)


@pytest.mark.parametrize("value", [0, 255], ids=["black", "white"])
def test_featureless_frames_give_no_markers(value):
    detected = detect_markers(np.full((480, 640), value, np.uint8))
    assert detected.shape == (0, 2)


def test_noise_alone_gives_no_markers():
    rng = np.random.default_rng(0)
    noise = np.clip(rng.normal(60, 4, (480, 640)), 0, 255).astype(np.uint8)
    assert detect_markers(noise).shape == (0, 2)


@pytest.mark.parametrize("field, value", [
    ("block_size", 30), ("block_size", 1), ("block_size", 31.0), ("offset", -1.0), ("offset", math.nan),
    ("min_contrast", math.inf), ("min_relative_contrast", 1.5), ("min_relative_contrast", math.nan),
    ("min_area", 0.0), ("min_area", math.inf), ("max_area", 10.0), ("max_area", math.inf),
    ("min_inertia_ratio", -0.1), ("min_inertia_ratio", math.nan), ("roi_centre", (320.0, 240.0)),
    ("roi_radius", 100.0)])
def test_config_validation_names_the_field(field, value):
    config = dataclasses.replace(MarkerDetectionConfig(), **{field: value})
    with pytest.raises(ValueError, match=field):
        config.validate()
    with pytest.raises(ValueError, match=field):
        detect_markers(np.zeros((480, 640), np.uint8), config)


@pytest.mark.parametrize("roi_centre, roi_radius, field", [
    ((320.0, math.nan), 100.0, "roi_centre"), ((320.0,), 100.0, "roi_centre"), ((320.0, 240.0), -5.0, "roi_radius"),
    ((320.0, 240.0), math.inf, "roi_radius")])
def test_bad_region_of_interest(roi_centre, roi_radius, field):
    with pytest.raises(ValueError, match=field):
        MarkerDetectionConfig(roi_centre=roi_centre, roi_radius=roi_radius).validate()


def test_defaults_validate():
    config = MarkerDetectionConfig()
    assert config.validate() is config
