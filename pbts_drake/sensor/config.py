"""Typed parameters of the simulated TacTip and of the image processing (scenario YAML).

Lengths in millimetres and angles in degrees here, as at every user boundary; the sensor code
converts. Defaults describe the paper's sensor: a 40 mm dome with 127 pins, a 640x480 grey camera.
"""

from dataclasses import dataclass, field
from typing import Optional, Union

from pbts_drake.sensor.markers import MarkerDetectionConfig


@dataclass
class ImageProcessingConfig:
    """The OpenCV pipeline shared by simulated and real frames (see image_processing.py)."""

    crop: list[int] = field(default_factory=lambda: [128, 48, 384, 384])  # x, y, width, height (px)
    size: int = 128  # output is size x size
    threshold_block_size: int = 11  # adaptive mean threshold neighbourhood (px, odd)
    threshold_offset: float = -8.0  # C of cv2.adaptiveThreshold (negative: keep bright blobs)
    mask_radius_fraction: float = 0.93  # circular mask radius, fraction of size / 2


@dataclass
class SimTactip:
    """Physical and optical parameters of the simulated TacTip."""

    frame_period_sec: float = 0.1
    # Frames are taken this long before each multiple of the period (and once at the start), so
    # that a controller sampling at the same period sees the frame of the pose it is at.
    frame_lead_sec: float = 0.001
    simulate_images: bool = True  # False: hold the rest frame (e.g. oracle runs that need no image)
    # Geometry of the dome and pins.
    dome_radius_mm: float = 20.0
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
    # Contact sensing (a depth render from the dome centre, see sensor/contact.py).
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
        positive = ["frame_period_sec", "dome_radius_mm", "pin_length_mm", "marker_radius_mm", "falloff_mm",
                    "focal_length_px", "camera_behind_centre_mm", "depth_fov_deg"]
        for name in positive:
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        for name in ("noise_std", "brightness_variation", "gravity_sag_mm", "shear_limit_per_depth", "stretch_gain",
                     "torsion_limit_deg_per_depth", "shear_relax_time_sec", "contact_threshold_mm"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not 0 <= self.frame_lead_sec < self.frame_period_sec:
            raise ValueError("frame_lead_sec must be in [0, frame_period_sec)")
        if not 0 < self.max_pin_polar_angle_deg < 90:
            raise ValueError("max_pin_polar_angle_deg must be in (0, 90)")
        if not 0 < self.depth_fov_deg < 170:
            raise ValueError("depth_fov_deg must be in (0, 170)")
        if self.pin_rings < 1:
            raise ValueError("pin_rings must be at least 1")
        ip = self.image_processing
        if len(ip.crop) != 4 or min(ip.crop[2:]) <= 0:
            raise ValueError(f"image_processing.crop must be [x, y, width, height], got {ip.crop}")
        x, y, w, h = ip.crop
        if x < 0 or y < 0 or x + w > self.image_width or y + h > self.image_height:
            raise ValueError(f"image_processing.crop {ip.crop} is outside the "
                             f"{self.image_width}x{self.image_height} camera frame")
        if ip.threshold_block_size < 3 or ip.threshold_block_size % 2 == 0:
            raise ValueError("image_processing.threshold_block_size must be odd and >= 3")
        if ip.size < 8:
            raise ValueError("image_processing.size must be >= 8")
        return self


@dataclass
class TactipCamera:
    """A real TacTip: its camera (YAML tag ``!TactipCamera``) and the marker and contact detection.

    ``source`` is a device index (``0``), a device path (``/dev/video0``), a video file (played one
    frame per ``frame_period_sec``, in order) or a stream URL; see hardware/tactip_camera.py.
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
        if not self.frame_period_sec > 0:
            raise ValueError(f"frame_period_sec must be positive, got {self.frame_period_sec}")
        if not 0 <= self.frame_lead_sec < self.frame_period_sec:
            raise ValueError("frame_lead_sec must be in [0, frame_period_sec)")
        if self.num_markers < 1 or self.contact_min_markers < 1 or self.max_drain_grabs < 1:
            raise ValueError("num_markers, contact_min_markers and max_drain_grabs must be at least 1")
        self.markers.validate()
        if not self.contact_displacement_px > 0:
            raise ValueError(f"contact_displacement_px must be positive, got {self.contact_displacement_px}")
        return self
