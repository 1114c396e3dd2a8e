"""The simulated TacTip: camera frame, processed tactile image, markers, contact and force."""

from __future__ import annotations

from typing import Optional

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import GeometryId, QueryObject
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, State
from pydrake.systems.sensors import ImageGrey8U

from pbts_drake.core.grey_image import write_grey_image
from pbts_drake.tactip.config import SimTactip
from pbts_drake.tactip.contact import DepthProbe, ObjectCompliance, contact_force, refine_along_rays
from pbts_drake.tactip.image_processing import process_cropped
from pbts_drake.tactip.rendering import CameraRenderer
from pbts_drake.tactip.sensor_system import SensorFrame, TactileSensorSystem
from pbts_drake.tactip.skin import SkinModel, SkinState


class TactipFrame(SensorFrame):
    """One simulated frame (see :class:`~pbts_drake.tactip.sensor_system.SensorFrame`): the raw
    frame is kept as its drawn crop region, and the skin's deepest indentation beside it."""

    def __init__(self, camera_crop, tactile_image, marker_px, in_contact, indentation_max, index, camera):
        self.camera_crop = camera_crop  # the drawn crop region of the raw frame, uint8
        self.tactile_image = tactile_image  # (size, size) uint8 0/255
        self.marker_px = marker_px  # (N, 2)
        self.in_contact = in_contact
        self.indentation_max = indentation_max  # m
        self.index = index
        self._camera = camera

    @property
    def camera_image(self) -> np.ndarray:
        """The whole raw camera frame (H, W) uint8."""
        return self._camera.full_frame(self.camera_crop)


class TactipSensor(TactileSensorSystem):
    """A BRL TacTip simulated from SceneGraph geometry (see ``pbts_drake.tactip``), with the
    sensor contract (:class:`~pbts_drake.tactip.sensor_system.TactileSensorSystem`).

    At the start and every ``frame_period_sec`` (``frame_lead_sec`` ahead of the period's
    multiples, so that a controller at the same period reads the frame of where the arm now is)
    it renders the object's depth from the dome centre, turns it into skin indentation (the
    skin's share of the overlap, against a compliant object), advances the skin's shear state,
    moves the 127 markers, draws the camera frame and processes it with the shared OpenCV
    pipeline. The image outputs hold the last frame. ``X_BS_true`` is where the sensor really is
    (the simulated arm's pose, not a measurement of it).
    With ``simulate_images`` false it has no periodic frames: it holds the rest frame until
    :meth:`CaptureFrame` takes one. ``contact_force`` is the hydroelastic force on the dome (N, in
    S), evaluated from the current geometry when asked for.

    .. pydrake_system::

        name: TactipSensor
        input_ports:
        - query_object
        - X_BS_true
        output_ports:
        - camera_image
        - tactile_image
        - marker_positions
        - in_contact
        - contact_force
    """

    def __init__(self, config: SimTactip, dome_geometry_ids: list[GeometryId],
                 X_BS_initial: RigidTransform = RigidTransform(),
                 refine_on: "list[GeometryId] | None" = None):
        """``refine_on``: the objects' proximity geometries, when all are primitives (their
        rendered depth is then refined to the exact surface along the pins' rays). OpenCV's
        threads are the application's to set (core/threads.py)."""
        super().__init__()
        self._config = config.validate()
        self._probe = DepthProbe(config.dome_radius_mm * 1e-3, config.depth_image_size, config.depth_fov_deg)
        self._skin = SkinModel(config, self._probe)
        self._camera = CameraRenderer(config)
        self._dome_ids = list(dome_geometry_ids)
        self._refine_ids = frozenset(refine_on) if refine_on else None
        self._compliance = ObjectCompliance(self._probe, self._dome_ids)
        self._period = config.frame_period_sec
        n = self._skin.num_pins
        self._query_port = self.DeclareAbstractInputPort("query_object", AbstractValue.Make(QueryObject()))
        self._pose_port = self.DeclareAbstractInputPort("X_BS_true", AbstractValue.Make(RigidTransform()))
        rest = self._render(None, SkinState.rest(X_BS_initial), X_BS_initial, index=0)
        self._skin_index = self.DeclareAbstractState(AbstractValue.Make(SkinState.rest(X_BS_initial)))
        self._frame_index = self.DeclareAbstractState(AbstractValue.Make(rest))
        frame_ticket = {self.abstract_state_ticket(self._frame_index)}
        self.DeclareAbstractOutputPort(
            "camera_image", lambda: AbstractValue.Make(ImageGrey8U(config.image_width, config.image_height)),
            self._calc_camera_image, frame_ticket)
        size = config.image_processing.size
        self.DeclareAbstractOutputPort(
            "tactile_image", lambda: AbstractValue.Make(ImageGrey8U(size, size)),
            lambda c, o: write_grey_image(o, self._frame(c).tactile_image), frame_ticket)
        self.DeclareVectorOutputPort("marker_positions", 2 * n,
                                     lambda c, o: o.SetFromVector(self._frame(c).marker_px.reshape(-1)), frame_ticket)
        self.DeclareVectorOutputPort("in_contact", 1,
                                     lambda c, o: o.SetFromVector([float(self._frame(c).in_contact)]), frame_ticket)
        self.DeclareVectorOutputPort("contact_force", 3, self._calc_force, {self.all_input_ports_ticket()})
        if config.simulate_images:  # else frames are taken only when asked for (CaptureFrame)
            self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, self._period - config.frame_lead_sec,
                                                        self._update)
            self.DeclareInitializationUnrestrictedUpdateEvent(self._update)

    @property
    def config(self) -> SimTactip:
        return self._config

    @property
    def skin(self) -> SkinModel:
        return self._skin

    @property
    def probe(self) -> DepthProbe:
        return self._probe

    def _frame(self, context: Context) -> TactipFrame:
        return context.get_abstract_state(self._frame_index).get_value()

    def GetFrame(self, context: Context) -> TactipFrame:
        """The last frame (images, markers, contact flag) held in ``context``."""
        return self._frame(context)

    def GetSkinState(self, context: Context) -> SkinState:
        return context.get_abstract_state(self._skin_index).get_value()

    def GetSkinShear(self, context: Context) -> np.ndarray:
        """(shear x, shear y in S (m), twist (rad)) of the skin state held in ``context``."""
        skin = self.GetSkinState(context)
        return np.array([skin.shear[0], skin.shear[1], skin.torsion], dtype=float)

    def RelaxSkin(self, context: Context) -> None:
        """Puts the skin at rest at the present pose (no shear), e.g. after teleporting the arm."""
        context.SetAbstractState(self._skin_index, SkinState.rest(self._pose_port.Eval(context)))

    ResetSkin = RelaxSkin

    def _render(self, indentation, skin_state: SkinState, X_BS: RigidTransform, index: int,
                pin_indentation=None) -> TactipFrame:
        if indentation is None:
            indentation = np.zeros((self._probe.size, self._probe.size), np.float32)
        skin_frame = self._skin.markers(indentation, skin_state, X_BS, pin_indentation)
        rng = np.random.default_rng([self._config.seed, index])
        crop, pixels = self._camera.draw(skin_frame.markers_S, self._skin.directions, rng)
        tactile = process_cropped(crop, self._config.image_processing)
        return TactipFrame(crop, tactile, pixels, skin_frame.in_contact, skin_frame.indentation_max, index,
                           self._camera)

    def CalcFrame(self, query_object: QueryObject, X_BS: RigidTransform, skin_state: SkinState,
                  index: int) -> tuple[TactipFrame, SkinState]:
        """One frame from the geometry: the new frame and the advanced skin state."""
        geometric, share = self._overlap(query_object, X_BS)
        indentation = self._sensed(geometric, share)
        pins = self.PinIndentation(query_object, X_BS, geometric, share)
        new_state = self._skin.update_state(skin_state, indentation, X_BS, self._period)
        return self._render(indentation, new_state, X_BS, index, pins), new_state

    def _overlap(self, query_object: QueryObject, X_BS: RigidTransform) -> tuple[np.ndarray, "float | np.ndarray"]:
        """The geometric indentation map (m) and the skin's share of it (see ObjectCompliance)."""
        geometric = self._probe.indentation(self._probe.render(query_object, X_BS))
        share = self._compliance.share(query_object, X_BS) if np.any(geometric > 0) else 1.0
        return geometric, share

    @staticmethod
    def _sensed(geometric: np.ndarray, share: "float | np.ndarray") -> np.ndarray:
        """The skin's indentation map: its share of the geometric one (that array itself on rigid
        objects, so that their numbers are untouched)."""
        if isinstance(share, float) and share == 1.0:
            return geometric
        return (geometric * share).astype(np.float32, copy=False)

    def SensedIndentation(self, query_object: QueryObject, X_BS: RigidTransform) -> tuple[np.ndarray, np.ndarray]:
        """The skin's indentation (m): the map over the depth image and the values along the pins'
        rays."""
        geometric, share = self._overlap(query_object, X_BS)
        return self._sensed(geometric, share), self.PinIndentation(query_object, X_BS, geometric, share)

    def PinIndentation(self, query_object: QueryObject, X_BS: RigidTransform, geometric: np.ndarray,
                       share: "float | np.ndarray" = 1.0) -> np.ndarray:
        """The skin's indentation along each pin's ray (m): the geometric map, refined on
        primitives, times the skin's ``share`` there (one number, or a map like ``geometric``)."""
        pins = self._skin.pin_indentation(geometric)
        if self._refine_ids is not None and np.any(pins > 0):
            C_B = X_BS @ np.array([0.0, 0.0, self._probe.radius])
            directions_B = self._skin.directions @ X_BS.rotation().matrix().T
            pins = refine_along_rays(query_object, self._refine_ids, C_B, directions_B, pins, self._probe.radius)
        if isinstance(share, float):
            return pins if share == 1.0 else pins * share
        return pins * self._skin.pin_share(share)

    def CaptureFrame(self, context: Context, draw: bool = True, noise_key: Optional[int] = None) -> SensorFrame:
        """Takes a frame now, from the present inputs, into ``context`` (for procedures that
        grab frames at chosen instants, like data collection; the periodic frames are the same
        computation). ``draw=False`` advances the skin state only (no image is drawn; the held
        frame is kept). ``noise_key`` seeds this frame's camera noise (default: the frame index)."""
        query_object, X_BS = self._query_port.Eval(context), self._pose_port.Eval(context)
        previous = self._frame(context)
        geometric, share = self._overlap(query_object, X_BS)
        indentation = self._sensed(geometric, share)
        skin_state = self._skin.update_state(self.GetSkinState(context), indentation, X_BS, self._period)
        context.SetAbstractState(self._skin_index, skin_state)
        if not draw:
            return previous
        pins = self.PinIndentation(query_object, X_BS, geometric, share)
        index = previous.index + 1
        frame = self._render(indentation, skin_state, X_BS, index if noise_key is None else noise_key, pins)
        frame.index = index
        context.SetAbstractState(self._frame_index, frame)
        return frame

    def _update(self, context: Context, state: State) -> None:
        previous = self._frame(context)
        frame, skin_state = self.CalcFrame(self._query_port.Eval(context), self._pose_port.Eval(context),
                                           self.GetSkinState(context), previous.index + 1)
        state.get_mutable_abstract_state(self._skin_index).set_value(skin_state)
        state.get_mutable_abstract_state(self._frame_index).set_value(frame)

    def _calc_camera_image(self, context: Context, output: AbstractValue) -> None:
        # The whole frame straight into the port's image (allocated at the camera's size), not
        # made as a new frame and then copied.
        self._camera.full_frame(self._frame(context).camera_crop, out=output.get_mutable_value().mutable_data[:, :, 0])

    def _calc_force(self, context: Context, output) -> None:
        force_B = contact_force(self._query_port.Eval(context), self._dome_ids)
        R_BS = self._pose_port.Eval(context).rotation()
        output.SetFromVector(R_BS.inverse() @ force_B)
