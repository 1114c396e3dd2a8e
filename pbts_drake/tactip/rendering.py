"""The camera inside the TacTip: a pinhole behind the dome imaging the white marker tips.

The camera sits on the sensor axis ``camera_behind_centre`` behind the dome centre C, looking out
towards the apex. The frame is what the real sensor's camera gives: a bright surround (the lit
casing), the dark dome with a faint rim, and the white marker tips as discs tangent to the skin,
foreshortened into ellipses towards the rim. Nuisances: a per-frame brightness gain and additive
Gaussian noise, both seeded (the noise is drawn from a bank of pre-generated frames).
"""

from __future__ import annotations

import cv2
import numpy as np

from pbts_drake.tactip.config import SimTactip

_SHIFT = 4  # cv2 sub-pixel bits
_SURROUND, _DOME, _RIM, _MARKER = 232, 38, 85, 240


class CameraRenderer:
    """Projects markers (in S) to pixels and draws the raw grey frame.

    Markers and nuisances are drawn into the region ``crop`` (which must hold the dome); the rest
    of the frame is the constant surround, pasted in by ``full_frame`` when a whole frame is read.
    """

    def __init__(self, config: SimTactip, noise_bank_size: int = 16):
        x, y, w, h = config.image_processing.crop
        self.crop = (x, y, w, h)
        self.config = config
        self.width, self.height = config.image_width, config.image_height
        self.f = config.focal_length_px
        self.cx, self.cy = (self.width - 1) / 2, (self.height - 1) / 2
        self.radius = config.dome_radius_mm * 1e-3
        self.camera_z = self.radius + config.camera_behind_centre_mm * 1e-3  # camera position in S
        self._camera_S = np.array([0.0, 0.0, self.camera_z])
        self._camera_S.flags.writeable = False
        self.marker_radius = config.marker_radius_mm * 1e-3
        self.rim_px = self.f * self.radius / (config.camera_behind_centre_mm * 1e-3)
        self._base = self._draw_base()
        self._base_crop = np.ascontiguousarray(self._base[y:y + h, x:x + w])
        rng = np.random.default_rng(config.seed + 7919)
        # Each noise frame as its positive and negative parts (uint8): adding one and subtracting the
        # other with saturation is the signed addition, in uint8 throughout.
        self._noise = []
        for _ in range(noise_bank_size if config.noise_std > 0 else 0):
            noise = np.clip(rng.normal(0, config.noise_std, (h, w)), -127, 127).astype(np.int16)
            self._noise.append((np.maximum(noise, 0).astype(np.uint8), np.maximum(-noise, 0).astype(np.uint8)))

    def _draw_base(self) -> np.ndarray:
        image = np.full((self.height, self.width), _SURROUND, np.uint8)
        centre = (int(round(self.cx * 16)), int(round(self.cy * 16)))
        rim = int(round(self.rim_px * 16))
        cv2.circle(image, centre, rim, _RIM, -1, cv2.LINE_AA, _SHIFT)
        cv2.circle(image, centre, int(round((self.rim_px - 6) * 16)), _DOME, -1, cv2.LINE_AA, _SHIFT)
        return image

    def project(self, points_S: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates (u right, v down) of points in S."""
        depth = self.camera_z - points_S[:, 2]
        u = self.cx + self.f * points_S[:, 0] / depth
        v = self.cy - self.f * points_S[:, 1] / depth
        return np.column_stack([u, v])

    def draw(self, markers_S: np.ndarray, normals_S: np.ndarray,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The crop region of the raw frame (uint8) and the marker pixel positions (N, 2) in the
        whole frame."""
        pixels = self.project(markers_S)
        view = markers_S - self._camera_S
        depth = -view[:, 2]
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        foreshortening = np.abs(np.sum(view * normals_S, axis=1))
        radius_px = self.f * self.marker_radius / depth
        # The minor axis lies along the normal's projection in the image.
        angle = np.degrees(np.arctan2(-normals_S[:, 1], normals_S[:, 0])).tolist()
        x0, y0 = self.crop[:2]
        scale = 1 << _SHIFT
        centres = np.rint((pixels - [x0, y0]) * scale).astype(int).tolist()
        minor = np.maximum(1, (radius_px * foreshortening * scale).astype(int)).tolist()
        major = np.maximum(1, (radius_px * scale).astype(int)).tolist()
        image = self._base_crop.copy()
        ellipse, aa = cv2.ellipse, cv2.LINE_AA
        for centre, a, b, theta in zip(centres, minor, major, angle):
            ellipse(image, centre, (a, b), theta, 0, 360, _MARKER, -1, aa, _SHIFT)
        gain = 1.0 + self.config.brightness_variation * rng.standard_normal()
        if self._noise:
            brighter, darker = self._noise[int(rng.integers(len(self._noise)))]
            cv2.add(image, brighter, dst=image)
            cv2.subtract(image, darker, dst=image)
        if gain != 1.0:  # in place: one crop-sized buffer per frame, not two, passes through the caches
            cv2.convertScaleAbs(image, dst=image, alpha=gain)
        return image, pixels

    def full_frame(self, crop_image: np.ndarray, out: "np.ndarray | None" = None) -> np.ndarray:
        """The whole raw camera frame around a drawn crop region; written into ``out`` ((H, W)
        uint8, e.g. an output port's image) where given, else into a new array."""
        if out is None:
            out = self._base.copy()
        else:
            out[...] = self._base
        x, y, w, h = self.crop
        out[y:y + h, x:x + w] = crop_image
        return out
