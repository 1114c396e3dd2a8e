"""Skin mechanics of the TacTip: from the indentation map to 3D marker positions.

Units: metres and radians. Directions are from the dome centre C, in the sensor frame S (apex at
the origin, z into the sensor, C at (0, 0, R)).

Conformity and fall-off
    Where the object presses in, the skin takes the object's shape: its radius along a ray is
    R - delta (delta from the depth probe). Around the contact the elastic membrane falls off
    smoothly: the skin displacement is w = max(delta, G * delta), G a Gaussian of width
    ``falloff`` (the membrane's bending length), so w equals the geometry inside the contact and
    decays smoothly outside it.

Pins and markers
    Each marker is the tip of a pin of length L standing on the inside of the skin along its
    normal. The deformed skin surface r(u) = (R - w(u)) u has normal n = (u + grad_s w) / |.|
    (grad_s: the tangential gradient per unit arc length), so the marker sits at
    ``C + (R - w) u - L n``: it moves inwards with the indentation and sideways, away from the
    contact centre, with the local skin slope (the pins splay, by at most their length), as on
    the real sensor.

Stretch
    The skin is a membrane over an incompressible gel: what the object pushes in flows sideways,
    so skin (and pin bases) move along the dome away from the contact's centre (the
    indentation-weighted mean direction u*) by ``stretch_gain * w * sin(angle(u, u*))``.

Shear (state)
    While in contact the skin sticks to the object: between frames the contact point's motion
    relative to the sensor, projected on the sensor's xy-plane, accumulates as the skin shear s;
    the sensor's twist about its axis accumulates as a torsion tau. Friction limits both (stick,
    then slip): |s| <= shear_limit_per_depth * delta_max and |tau| <= torsion_limit * delta_max.
    Out of contact both relax exponentially with ``shear_relax_time``. Markers shift globally by
    s (and turn by tau), most at the centre and less towards the rim, where the skin is clamped.

Gravity
    The soft dome sags under its own weight: markers shift by ``gravity_sag`` times the component
    of gravity across the sensor axis (zero pointing straight down, largest horizontal).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from pbts_drake.core.shared_value import SharedWhenCopied
from pbts_drake.tactip.config import SimTactip
from pbts_drake.tactip.contact import DepthProbe
from pbts_drake.tactip.pins import pin_directions, tangent_frames

_GRADIENT_STEP = 1.0e-3  # arc length (m) of the finite differences for the skin slope


@dataclasses.dataclass(frozen=True)
class SkinState(SharedWhenCopied):
    """The sensor's mechanical state between frames.

    Immutable (its shear array is read-only and it is never changed in place), so Drake's state
    copies share it instead of deep-copying it on every tick."""

    shear: np.ndarray  # (2,) skin shear in S's xy-plane (m)
    torsion: float  # skin twist about S's z-axis (rad)
    X_BS_previous: RigidTransform
    in_contact: bool

    def __post_init__(self):
        shear = np.array(self.shear, dtype=float)
        shear.flags.writeable = False
        object.__setattr__(self, "shear", shear)

    @staticmethod
    def rest(X_BS: RigidTransform) -> "SkinState":
        return SkinState(np.zeros(2), 0.0, RigidTransform(X_BS), False)


@dataclasses.dataclass
class SkinFrame:
    """What the skin looks like at one instant."""

    markers_S: np.ndarray  # (N, 3) marker positions in S (m)
    indentation_max: float  # deepest indentation (m)
    in_contact: bool
    displacement: np.ndarray  # (N,) skin displacement w at each pin (m)


class SkinModel:
    """Pins on the dome and the mechanics that move them (see module docstring)."""

    def __init__(self, config: SimTactip, probe: DepthProbe):
        self.config = config
        self.probe = probe
        self.radius = config.dome_radius_mm * 1e-3
        self.pin_length = config.pin_length_mm * 1e-3
        self.directions = pin_directions(config.pin_rings, np.radians(config.max_pin_polar_angle_deg))
        self.tangents = tangent_frames(self.directions)
        polar = np.arccos(np.clip(-self.directions[:, 2], -1, 1))
        self.shift_weight = 1.0 - 0.7 * (polar / np.radians(config.max_pin_polar_angle_deg)) ** 2
        # Sample points: each pin and +-h along both tangents, as depth-image pixel maps.
        eps = _GRADIENT_STEP / self.radius
        samples = [self.directions]
        for tangent in self.tangents:
            for sign in (1.0, -1.0):
                d = self.directions + sign * eps * tangent
                samples.append(d / np.linalg.norm(d, axis=1, keepdims=True))
        map_u, map_v = probe.pixels_of(np.concatenate(samples))
        self._map_u = map_u.reshape(1, -1)
        self._map_v = map_v.reshape(1, -1)
        self._n = len(self.directions)
        self._pin_map_u = np.ascontiguousarray(self._map_u[:, :self._n])  # the pins alone
        self._pin_map_v = np.ascontiguousarray(self._map_v[:, :self._n])
        # Gaussian fall-off in pixels (the angular pixel size at the centre).
        self._sigma_px = config.falloff_mm * 1e-3 / self.radius * probe.info.focal_x()
        self._threshold = config.contact_threshold_mm * 1e-3
        # Unit ray directions of the depth image's pixels, in S.
        u = (np.arange(probe.size) - probe.info.center_x()) / probe.info.focal_x()
        v = (np.arange(probe.size) - probe.info.center_y()) / probe.info.focal_y()
        uu, vv = np.meshgrid(u, v)
        self._rays_S = np.stack([uu, -vv, -np.ones_like(uu)], axis=-1)  # (H, W, 3), not normalised
        # Normalised, as (H W, 3) rows for the stretch's centre.
        self._pixel_rays_flat_S = (self._rays_S / np.linalg.norm(self._rays_S, axis=-1, keepdims=True)).reshape(-1, 3)
        self._centre_S = np.array([0.0, 0.0, self.radius])
        self._centre_S.flags.writeable = False
        self._sag = config.gravity_sag_mm * 1e-3
        self._torsion_limit_rad_per_depth = np.radians(config.torsion_limit_deg_per_depth)  # per mm of depth

    @property
    def num_pins(self) -> int:
        return self._n

    def displacement_map(self, indentation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(w, G * delta): w = max(delta, G * delta) is conformity inside the contact and fall-off
        outside it; G * delta is the fall-off alone."""
        if not np.any(indentation > 0):
            return indentation, indentation
        blurred = cv2.GaussianBlur(indentation, (0, 0), self._sigma_px, borderType=cv2.BORDER_CONSTANT)
        return np.maximum(indentation, blurred), blurred

    def sample(self, field: np.ndarray) -> np.ndarray:
        """Bilinear samples of a depth-image-sized field at the pins and their gradient points."""
        values = cv2.remap(field, self._map_u, self._map_v, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        return values.reshape(5, self._n)

    def sample_pins(self, field: np.ndarray) -> np.ndarray:
        """Bilinear samples of a depth-image-sized field at the pins alone ((N,), the first row of
        :meth:`sample`)."""
        return cv2.remap(field, self._pin_map_u, self._pin_map_v, cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)[0]

    def contact_point_S(self, indentation: np.ndarray) -> np.ndarray:
        """The deepest skin point (in S, m) of an indentation map."""
        deepest = int(np.argmax(indentation))
        v, u = divmod(deepest, indentation.shape[1])
        ray_S = self._rays_S[v, u]
        ray_S = ray_S / np.linalg.norm(ray_S)
        return self._centre_S + (self.radius - float(indentation.flat[deepest])) * ray_S

    def _stretch(self, indentation: np.ndarray, w: np.ndarray) -> np.ndarray:
        """(N, 3) lateral skin flow away from the contact centre (see module docstring)."""
        total = float(indentation.sum())
        if total <= 0 or self.config.stretch_gain == 0:
            return np.zeros_like(self.directions)
        # np.tensordot's own product: a (1, H W) row times the (H W, 3) rays.
        centre = np.dot(indentation.reshape(1, -1), self._pixel_rays_flat_S).reshape(3)
        centre /= np.linalg.norm(centre)
        cosine = self.directions @ centre
        away = self.directions * cosine[:, None] - centre  # tangent at u, pointing away from u*
        sine = np.linalg.norm(away, axis=1)
        away /= np.maximum(sine, 1e-12)[:, None]
        return (self.config.stretch_gain * w * sine)[:, None] * away

    def update_state(self, state: SkinState, indentation: np.ndarray, X_BS: RigidTransform, dt: float) -> SkinState:
        """Advances the shear by one frame (stick/slip in contact, relaxation out of it)."""
        depth = float(indentation.max()) if indentation.size else 0.0
        in_contact = depth > self._threshold
        shear, torsion = state.shear.copy(), state.torsion
        if in_contact and state.in_contact:
            c_S = self.contact_point_S(indentation)
            c_B = X_BS @ c_S
            c_S_previous = state.X_BS_previous.inverse() @ c_B
            shear += (c_S - c_S_previous)[:2]  # the skin stays with the object
            R_rel = state.X_BS_previous.rotation().inverse() @ X_BS.rotation()
            torsion -= RollPitchYaw(R_rel).yaw_angle()
            limit = self.config.shear_limit_per_depth * depth
            norm = np.linalg.norm(shear)
            if norm > limit:  # slip at the friction limit
                shear *= limit / norm
            torsion_limit = self._torsion_limit_rad_per_depth * depth * 1e3
            torsion = float(min(max(torsion, -torsion_limit), torsion_limit))
        elif not in_contact:
            tau = self.config.shear_relax_time_sec
            decay = 0.0 if tau <= 0 else float(np.exp(-dt / tau))
            shear *= decay
            torsion *= decay
        return SkinState(shear, torsion, RigidTransform(X_BS), in_contact)  # a copy: X_BS may be a port's cache

    def pin_share(self, share: np.ndarray) -> np.ndarray:
        """A per-pixel share map (see contact.ObjectCompliance) at the pins: the nearest pixel's,
        so that a pin takes the share of one object."""
        return cv2.remap(share, self._pin_map_u, self._pin_map_v, cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=1.0)[0]

    def pin_indentation(self, indentation: np.ndarray) -> np.ndarray:
        """The indentation map sampled along each pin's ray (m)."""
        return self.sample_pins(indentation)

    def markers(self, indentation: np.ndarray, state: SkinState, X_BS: RigidTransform,
                pin_indentation: "np.ndarray | None" = None) -> SkinFrame:
        """3D marker positions in S for an indentation map and skin state; ``pin_indentation``
        (exact values along the pins' rays, where known) overrides the map at the pins."""
        w_map, blurred = self.displacement_map(indentation)
        samples = self.sample(w_map)
        w = samples[0]
        if pin_indentation is not None:
            w = np.maximum(pin_indentation, self.sample_pins(blurred))
        grad = ((samples[1] - samples[2]) / (2 * _GRADIENT_STEP))[:, None] * self.tangents[0] \
            + ((samples[3] - samples[4]) / (2 * _GRADIENT_STEP))[:, None] * self.tangents[1]
        # The pin stands along the deformed skin's inward normal -n, n = (u + grad w) / |u + grad w|.
        normal = self.directions + grad
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        markers = self._centre_S + (self.radius - w)[:, None] * self.directions - self.pin_length * normal
        markers += self._stretch(indentation, w)
        # Global shifts: shear and gravity sag, weighted towards the centre; torsion about z.
        gravity_S = -X_BS.rotation().matrix()[2]  # R_BS^T (0, 0, -1): the third row of R_BS, negated
        shift = state.shear + self._sag * gravity_S[:2]
        if state.torsion:
            c, s = np.cos(state.torsion * self.shift_weight), np.sin(state.torsion * self.shift_weight)
            x, y = markers[:, 0].copy(), markers[:, 1].copy()
            markers[:, 0], markers[:, 1] = c * x - s * y, s * x + c * y
        markers[:, :2] += self.shift_weight[:, None] * shift
        depth = float(indentation.max()) if indentation.size else 0.0
        return SkinFrame(markers, depth, depth > self._threshold, w)
