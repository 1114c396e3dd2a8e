"""Typed parameters of the simulated TacTip and of the image processing (scenario YAML).

Lengths in millimetres and angles in degrees here, as at every user boundary; the sensor code
converts. Defaults describe the paper's sensor: a 40 mm dome with 127 pins, a 640x480 grey camera.
"""

import math
from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import Optional, Union

from pbts_drake.tactip.markers import MarkerDetectionConfig


def _require(ok: bool, name: str, requirement: str, value) -> None:
    """Raises ValueError ``"<name> must be <requirement>, got <value>"`` unless ``ok``."""
    if not ok:
        raise ValueError(f"{name} must be {requirement}, got {value!r}")


def _is_int(value) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


def _is_finite(value) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value)


def _integer(config, name: str, minimum: int, maximum: Optional[int] = None) -> None:
    value = getattr(config, name)
    if maximum is None:
        _require(_is_int(value) and value >= minimum, name, f"an integer >= {minimum}", value)
    else:
        _require(_is_int(value) and minimum <= value <= maximum, name, f"an integer in [{minimum}, {maximum}]", value)


def _number(config, name: str, requirement: str, test) -> None:
    """Refuses a value of ``name`` that is not a finite number passing ``test``."""
    value = getattr(config, name)
    _require(_is_finite(value) and test(value), name, requirement, value)


#: The paper's TacTip: a 40 mm hemispherical dome (a real sensor's too, where its config has none).
DOME_RADIUS_MM = 20.0

#: The largest sensor images and layouts taken (a larger one would only exhaust memory): camera
#: frames and processed images up to 4096 px a side, the contact probe's depth image up to 512,
#: up to 15 rings of pins (721; the TacTip has 127 or 331).
MAX_IMAGE_PX = 4096
MAX_DEPTH_IMAGE_PX = 512
MAX_PIN_RINGS = 15

#: Every period of the diagram (frames, commands, control, arm ticks) lies in this range (s): at
#: most 10 kHz (a faster tick only stalls the simulation), at least one tick every 10 s.
PERIOD_RANGE_SEC = (1e-4, 10.0)


def CheckPeriods(config, *names: str) -> None:
    """Refuses a period field outside :data:`PERIOD_RANGE_SEC` (a tick of 1e-300 s would never
    end a step), by the field's name; for every config with a period."""
    lo, hi = PERIOD_RANGE_SEC
    for name in names:
        _number(config, name, f"a period in [{lo:g}, {hi:g}] s (at most {1 / lo:g} Hz)", lambda v: lo <= v <= hi)


def _positive(config, *names: str) -> None:
    for name in names:
        _number(config, name, "a finite positive number", lambda v: v > 0)


def _non_negative(config, *names: str) -> None:
    for name in names:
        _number(config, name, "a finite number >= 0", lambda v: v >= 0)


def _boolean(config, name: str) -> None:
    _require(isinstance(getattr(config, name), bool), name, "true or false", getattr(config, name))


def _nested(name: str, config) -> None:
    """Validates a nested config, naming its field in front of the inner field's message."""
    try:
        config.validate()
    except ValueError as e:
        raise ValueError(f"{name}.{e}") from None


@dataclass
class ImageProcessingConfig:
    """The OpenCV pipeline shared by simulated and real frames (see image_processing.py)."""

    crop: list[int] = field(default_factory=lambda: [128, 48, 384, 384])  # x, y, width, height (px)
    size: int = 128  # output is size x size
    threshold_block_size: int = 11  # adaptive mean threshold neighbourhood (px, odd)
    threshold_offset: float = -8.0  # C of cv2.adaptiveThreshold (negative: keep bright blobs)
    mask_radius_fraction: float = 0.93  # circular mask radius, fraction of size / 2

    def validate(self) -> "ImageProcessingConfig":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        crop = self.crop
        _require(isinstance(crop, list) and len(crop) == 4 and all(_is_int(c) for c in crop), "crop",
                 "4 integers [x, y, width, height]", crop)
        _require(min(crop[:2]) >= 0 and min(crop[2:]) > 0, "crop", "[x >= 0, y >= 0, width > 0, height > 0]", crop)
        _integer(self, "size", 8, MAX_IMAGE_PX)
        _integer(self, "threshold_block_size", 3)
        _require(self.threshold_block_size % 2 == 1, "threshold_block_size", "odd", self.threshold_block_size)
        _number(self, "threshold_offset", "a finite number", lambda v: True)
        _positive(self, "mask_radius_fraction")
        return self


@dataclass
class SimTactip:
    """Physical and optical parameters of the simulated TacTip."""

    frame_period_sec: float = 0.1
    # Frames are taken this long before each multiple of the period (and once at the start), so
    # that a controller sampling at the same period sees the frame of the pose it is at.
    frame_lead_sec: float = 0.001
    simulate_images: bool = True  # False: hold the rest frame (e.g. oracle runs that need no image)
    # Geometry of the dome and pins.
    dome_radius_mm: float = DOME_RADIUS_MM
    pin_rings: int = 6  # rings around the centre pin: 1 + 3 r (r + 1) pins, 127 for 6
    max_pin_polar_angle_deg: float = 78.0
    pin_length_mm: float = 3.0
    marker_radius_mm: float = 1.0
    # Skin mechanics.
    falloff_mm: float = 2.5  # width of the elastic fall-off around a contact
    stretch_gain: float = 1.5  # lateral skin flow away from the contact per unit of indentation
    contact_threshold_mm: float = 0.02  # indentation below this is "no contact"
    shear_limit_per_depth: float = 0.35  # friction limit: max skin shear (mm) per mm of indentation
    torsion_limit_deg_per_depth: float = 1.5  # max skin twist (deg) per mm of indentation
    shear_relax_time_sec: float = 0.01  # the free skin springs back within milliseconds
    gravity_sag_mm: float = 0.25  # marker sag with the sensor axis horizontal (0 disables)
    # Contact sensing (a depth render from the dome centre, see tactip/contact.py).
    depth_image_size: int = 64
    depth_fov_deg: float = 124.0
    # Camera.
    image_width: int = 640
    image_height: int = 480
    focal_length_px: float = 470.0  # the dome's rim images at a radius of 188 px
    camera_behind_centre_mm: float = 50.0
    # Nuisances.
    noise_std: float = 3.0  # grey levels
    brightness_variation: float = 0.04  # frame-to-frame gain spread (fraction)
    seed: int = 0
    image_processing: ImageProcessingConfig = field(default_factory=ImageProcessingConfig)

    def validate(self) -> "SimTactip":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        CheckPeriods(self, "frame_period_sec")
        _positive(self, "dome_radius_mm", "pin_length_mm", "marker_radius_mm", "falloff_mm",
                  "focal_length_px", "camera_behind_centre_mm")
        _non_negative(self, "noise_std", "brightness_variation", "gravity_sag_mm", "shear_limit_per_depth",
                      "stretch_gain", "torsion_limit_deg_per_depth", "shear_relax_time_sec", "contact_threshold_mm")
        _number(self, "frame_lead_sec", "in [0, frame_period_sec)", lambda v: 0 <= v < self.frame_period_sec)
        _number(self, "max_pin_polar_angle_deg", "in (0, 90)", lambda v: 0 < v < 90)
        _number(self, "depth_fov_deg", "in (0, 170)", lambda v: 0 < v < 170)
        _boolean(self, "simulate_images")
        _integer(self, "pin_rings", 1, MAX_PIN_RINGS)
        _integer(self, "depth_image_size", 8, MAX_DEPTH_IMAGE_PX)
        _integer(self, "image_width", 1, MAX_IMAGE_PX)
        _integer(self, "image_height", 1, MAX_IMAGE_PX)
        _integer(self, "seed", 0)
        _nested("image_processing", self.image_processing)
        x, y, w, h = self.image_processing.crop
        _require(x + w <= self.image_width and y + h <= self.image_height, "image_processing.crop",
                 f"inside the {self.image_width}x{self.image_height} camera frame", self.image_processing.crop)
        return self


@dataclass
class TactipCamera:
    """A real TacTip: its camera (YAML tag ``!TactipCamera``) and the marker and contact detection.

    ``source`` is a device index (``0``), a device path (``/dev/video0``), a video file (played one
    frame per ``frame_period_sec``, in order) or a stream URL; see tactip/tactip_camera.py.
    """

    source: Union[int, str] = 0
    frame_period_sec: float = 0.1
    # Frames are read this long before each multiple of the period, as the simulated sensor's,
    # so that a controller (and a logger) at the same period sees the frame of that instant.
    frame_lead_sec: float = 0.001
    frame_width: Optional[int] = 640  # requested of a live device (None: the device's default)
    frame_height: Optional[int] = 480
    exposure: Optional[float] = None  # CAP_PROP_EXPOSURE of a live device (backend units; None: leave it)
    auto_exposure: Optional[float] = None  # CAP_PROP_AUTO_EXPOSURE (e.g. V4L2: 1 manual, 3 auto; None: leave it)
    max_drain_grabs: int = 5  # stale frames dropped at most per capture (live devices)
    capture_on_demand: bool = False  # no periodic frames: only CaptureFrame takes one (data collection)
    num_markers: int = 127  # the sensor's pins (331 for the larger TacTip)
    markers: MarkerDetectionConfig = field(default_factory=MarkerDetectionConfig)
    contact_displacement_px: float = 2.0  # camera pixels
    contact_min_markers: int = 3
    image_processing: ImageProcessingConfig = field(default_factory=ImageProcessingConfig)

    def validate(self) -> "TactipCamera":
        """Raises ValueError whose message starts with the bad field's name; returns self."""
        source = self.source
        _require((_is_int(source) and source >= 0) or (isinstance(source, str) and source.strip() != ""), "source",
                 "a device index >= 0, a device path, a video file or a stream URL", source)
        CheckPeriods(self, "frame_period_sec")
        _positive(self, "contact_displacement_px")
        _number(self, "frame_lead_sec", "in [0, frame_period_sec)", lambda v: 0 <= v < self.frame_period_sec)
        for name in ("frame_width", "frame_height"):
            if getattr(self, name) is not None:
                _integer(self, name, 1, MAX_IMAGE_PX)
        for name in ("exposure", "auto_exposure"):
            if getattr(self, name) is not None:
                _number(self, name, "a finite number or null", lambda v: True)
        _integer(self, "max_drain_grabs", 1)
        _boolean(self, "capture_on_demand")
        _integer(self, "num_markers", 1)
        _integer(self, "contact_min_markers", 1)
        _require(self.contact_min_markers <= self.num_markers, "contact_min_markers",
                 f"at most num_markers ({self.num_markers})", self.contact_min_markers)
        _nested("markers", self.markers)
        _nested("image_processing", self.image_processing)
        return self
