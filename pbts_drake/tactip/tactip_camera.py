"""The real TacTip: an OpenCV camera (or a recorded video) with the simulated sensor's output ports.

:class:`TactipCameraSensor` is a LeafSystem that grabs a frame every ``frame_period_sec`` (and once at
initialization) from a ``cv2.VideoCapture``, converts it to grey and processes it with
:func:`pbts_drake.tactip.image_processing.process_frame`, the pipeline the simulated frames go
through. Its output ports are exactly :class:`~pbts_drake.tactip.tactip_sensor.TactipSensor`'s
(``camera_image``, ``tactile_image``, ``marker_positions``, ``in_contact``, ``contact_force``); it
has no input ports.

Sources
-------
``source`` is a device index (an ``int``, or a string of digits, e.g. ``"0"`` from YAML), a video
file path, or any other string ``cv2.VideoCapture`` opens (``/dev/video0``, a stream URL or a
GStreamer pipeline; those count as live).

- Live devices: ``CAP_PROP_BUFFERSIZE`` is set to 1 where the backend allows it, and each capture
  drains what is still queued: it ``grab()``s until a grab blocks for a fresh frame (it takes
  longer than a quarter of the device's frame interval) or ``max_drain_grabs`` grabs were made,
  then ``retrieve()``s, so the frame is at most one frame interval old. A requested
  ``frame_width`` x ``frame_height`` and ``exposure`` (``CAP_PROP_EXPOSURE``, in the backend's
  units; V4L2 may also need auto exposure off via ``auto_exposure``) are set at opening; what the
  backend does not take is logged as a warning, not an error.
- Video files: every capture reads the next frame (a recording is replayed frame by frame, one
  per period, whatever its own frame rate): the context's k-th frame is the video's frame k (the
  file is sought there when it is elsewhere), so every run from a fresh context replays the same
  frames.
- A source that does not open, or a read that fails (a camera unplugged), raises ``RuntimeError``
  naming the source; the end of a video raises :class:`CameraStreamEnded`.

The capture is a side effect in the periodic unrestricted update (or, with
``capture_on_demand``, in :meth:`CaptureFrame` alone); outputs are computed from the
frame held in abstract state. The ``VideoCapture`` lives in the system, not the context: it is
the device, and one live camera serves one running context (a cloned context shares it). Call
:meth:`Close` (or use the system as a context manager) to release it.

Outputs
-------
- ``camera_image``: the grey frame (ImageGrey8U, the source's size; 640x480 like the simulator's
  when the camera gives that).
- ``tactile_image``: ``process_frame`` of it (ImageGrey8U, ``size`` x ``size``, 0/255).
- ``marker_positions``: 2 N values (N = ``num_markers``, 127), (u, v) camera-frame pixels per
  marker as the simulator's. Markers are the bright blobs of the raw frame
  (:func:`pbts_drake.tactip.markers.detect_markers`, ``markers``). The rest frame (below) is the
  *reference*: its blobs, the N nearest the image centre, ordered by distance from the centre and
  then by angle (centre first, ring by ring, as the simulator's pins roughly are), fix the
  markers' order. In each later frame every reference marker takes the nearest blob within half
  the reference's median nearest-neighbour spacing (a blob claimed twice goes to the nearer
  marker). Entries without a blob (lost or merged markers, or fewer than N reference blobs) are
  NaN. The simulator's pin order is not reproduced: markers are matched frame to frame, not
  identified.
- The rest frame: the first frame, read when the system is made (the sensor must be out of
  contact then, before the arm moves; a video's first frame), is the markers' reference; the
  first frame the outputs show after it is read at initialization, then one every period
  (``frame_lead_sec`` before each multiple of it, as the simulated sensor's).
- ``in_contact``: 1 when at least ``contact_min_markers`` reference markers have moved more than
  ``contact_displacement_px`` (camera pixels) from the reference, or were lost; else 0. So the
  sensor must be out of contact at start (or :meth:`SetReference` be called when it is).
- ``contact_force``: NaN (3): a camera measures no force.
"""

from __future__ import annotations

import logging
import os
import stat
import time
from dataclasses import dataclass
from typing import Optional, Union

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, State
from pydrake.systems.sensors import ImageGrey8U

from pbts_drake.core.grey_image import write_grey_image
from pbts_drake.tactip.config import TactipCamera
from pbts_drake.tactip.image_processing import process_frame
from pbts_drake.tactip.markers import detect_markers
from pbts_drake.tactip.sensor_system import SensorFrame, TactileSensorSystem

logger = logging.getLogger(__name__)


class CameraStreamEnded(RuntimeError):
    """A video file has no more frames: a run on it ends here (what was recorded is kept)."""


class CameraFrame(SensorFrame):
    """One captured frame and what was measured on it (see
    :class:`~pbts_drake.tactip.sensor_system.SensorFrame`)."""

    def __init__(self, camera_image: np.ndarray, tactile_image: np.ndarray, marker_px: np.ndarray,
                 in_contact: bool, index: int):
        self.camera_image = camera_image  # (H, W) uint8 grey
        self.tactile_image = tactile_image  # (size, size) uint8 0/255
        self.marker_px = marker_px  # (N, 2) camera pixels, NaN where not found
        self.in_contact = in_contact
        self.index = index


@dataclass(frozen=True)
class _Reference:
    markers: np.ndarray  # (N, 2) camera pixels, NaN-padded
    gate_px: float


def _to_grey(frame: np.ndarray) -> np.ndarray:
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[:, :, 0]
    elif frame.ndim == 3:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGRA2GRAY if frame.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if frame.dtype == np.uint16:  # 16-bit cameras: the high byte (a fixed scale, not per frame)
        frame = (frame >> 8).astype(np.uint8)
    elif frame.dtype != np.uint8:
        frame = np.clip(frame, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(frame)


def _reference(blobs: np.ndarray, config: TactipCamera) -> _Reference:
    x, y, w, h = config.image_processing.crop
    centre = np.array([x + (w - 1) / 2, y + (h - 1) / 2])
    offset = blobs - centre
    radius = np.hypot(offset[:, 0], offset[:, 1])
    angle = np.mod(np.arctan2(offset[:, 1], offset[:, 0]), 2 * np.pi)
    # Ring by ring: radii rounded to a pixel keep a ring's markers together under small noise.
    order = np.lexsort((angle, np.round(radius)))[:config.num_markers]
    markers = np.full((config.num_markers, 2), np.nan)
    markers[:len(order)] = blobs[order]
    if len(order) >= 2:
        d = np.linalg.norm(blobs[order][:, None] - blobs[order][None], axis=2)
        np.fill_diagonal(d, np.inf)
        gate = 0.5 * float(np.median(d.min(axis=1)))
    else:
        gate = 0.5 * min(w, h)
    return _Reference(markers, gate)


def _match(reference: _Reference, blobs: np.ndarray) -> np.ndarray:
    """Each reference marker's nearest blob within the gate (NaN otherwise; one blob, one marker)."""
    out = np.full_like(reference.markers, np.nan)
    valid = np.flatnonzero(np.isfinite(reference.markers[:, 0]))
    if len(blobs) == 0 or len(valid) == 0:
        return out
    d = np.linalg.norm(reference.markers[valid][:, None] - blobs[None], axis=2)
    nearest = np.argmin(d, axis=1)
    distance = d[np.arange(len(valid)), nearest]
    claimed: dict[int, int] = {}
    for i in np.argsort(distance):
        if distance[i] > reference.gate_px or nearest[i] in claimed:
            continue
        claimed[nearest[i]] = i
        out[valid[i]] = blobs[nearest[i]]
    return out


def _in_contact(reference: _Reference, markers: np.ndarray, config: TactipCamera) -> bool:
    valid = np.isfinite(reference.markers[:, 0])
    displacement = np.linalg.norm(markers[valid] - reference.markers[valid], axis=1)
    moved = np.count_nonzero(~np.isfinite(displacement) | (displacement > config.contact_displacement_px))
    return moved >= config.contact_min_markers


def _parse_source(source: Union[int, str]) -> tuple[Union[int, str], bool]:
    """(what cv2.VideoCapture opens, whether it is live)."""
    if isinstance(source, (int, np.integer)):
        return int(source), True
    text = str(source)
    if text.strip().isdigit():
        return int(text), True
    if os.path.exists(text):
        return text, stat.S_ISCHR(os.stat(text).st_mode)  # /dev/video0 is a live device
    if "://" in text or "!" in text:  # a stream URL or a GStreamer pipeline
        return text, True
    raise RuntimeError(f"TacTip camera source {text!r}: no such file or device")


class TactipCameraSensor(TactileSensorSystem):
    """A real TacTip through OpenCV, with the sensor contract
    (:class:`~pbts_drake.tactip.sensor_system.TactileSensorSystem`; see the module docstring for
    sources, staleness, markers and contact).

    .. pydrake_system::

        name: TactipCameraSensor
        output_ports:
        - camera_image
        - tactile_image
        - marker_positions
        - in_contact
        - contact_force
    """

    def __init__(self, config: TactipCamera):
        super().__init__()
        self._config = config.validate()
        source = config.source
        self._source_text = repr(source) if isinstance(source, str) else f"device {source}"
        target, self._live = _parse_source(source)
        self._capture = cv2.VideoCapture(target)
        if not self._capture.isOpened():
            self._capture.release()
            raise RuntimeError(f"TacTip camera source {self._source_text}: cannot open it")
        if self._live:
            self._configure_live()
        width = int(self._capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(self._capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if width <= 0 or height <= 0:
            self.Close()
            raise RuntimeError(f"TacTip camera source {self._source_text}: the backend reports no frame size")
        ip = self._config.image_processing
        x, y, w, h = ip.crop
        if x < 0 or y < 0 or x + w > width or y + h > height:
            self.Close()
            raise ValueError(f"TacTip camera source {self._source_text}: crop {ip.crop} is outside its "
                             f"{width}x{height} frame")
        fps = self._capture.get(cv2.CAP_PROP_FPS)
        self._fresh_grab_sec = 0.25 / (fps if fps and fps > 0 else 30.0)
        self._width, self._height = width, height
        n = self._config.num_markers

        # The rest frame, taken now (the sensor must be out of contact when the station is built,
        # before the arm moves): the first frame of a video.
        rest, reference = self.ProcessFrame(self.Read(0), None, 0)
        found = np.count_nonzero(np.isfinite(reference.markers[:, 0]))
        if found < n:
            logger.warning("TacTip camera source %s: %d of %d markers found in the rest frame",
                           self._source_text, found, n)
        self._frame_index = self.DeclareAbstractState(AbstractValue.Make(rest))
        self._reference_index = self.DeclareAbstractState(AbstractValue.Make(reference))
        ticket = {self.abstract_state_ticket(self._frame_index)}
        self.DeclareAbstractOutputPort(
            "camera_image", lambda: AbstractValue.Make(ImageGrey8U(width, height)),
            lambda c, o: write_grey_image(o, self._frame(c).camera_image), ticket)
        self.DeclareAbstractOutputPort(
            "tactile_image", lambda: AbstractValue.Make(ImageGrey8U(ip.size, ip.size)),
            lambda c, o: write_grey_image(o, self._frame(c).tactile_image), ticket)
        self.DeclareVectorOutputPort("marker_positions", 2 * n,
                                     lambda c, o: o.SetFromVector(self._frame(c).marker_px.reshape(-1)), ticket)
        self.DeclareVectorOutputPort("in_contact", 1,
                                     lambda c, o: o.SetFromVector([float(self._frame(c).in_contact)]), ticket)
        self.DeclareVectorOutputPort("contact_force", 3, lambda c, o: o.SetFromVector(np.full(3, np.nan)),
                                     {self.nothing_ticket()})
        if not self._config.capture_on_demand:  # the first frame at the start, then one a period
            self.DeclareInitializationUnrestrictedUpdateEvent(self._update)
            period = self._config.frame_period_sec
            self.DeclarePeriodicUnrestrictedUpdateEvent(period, period - self._config.frame_lead_sec, self._update)

    # -- the device ---------------------------------------------------------------------------

    def _configure_live(self) -> None:
        c = self._config
        settings = [(cv2.CAP_PROP_BUFFERSIZE, 1, "buffer size")]
        if c.frame_width is not None:
            settings.append((cv2.CAP_PROP_FRAME_WIDTH, c.frame_width, "frame width"))
        if c.frame_height is not None:
            settings.append((cv2.CAP_PROP_FRAME_HEIGHT, c.frame_height, "frame height"))
        if c.auto_exposure is not None:
            settings.append((cv2.CAP_PROP_AUTO_EXPOSURE, c.auto_exposure, "auto exposure"))
        if c.exposure is not None:
            settings.append((cv2.CAP_PROP_EXPOSURE, c.exposure, "exposure"))
        for prop, value, what in settings:
            if not self._capture.set(prop, value):
                logger.warning("TacTip camera source %s: the backend does not support setting the %s (to %s)",
                               self._source_text, what, value)
            else:
                got = self._capture.get(prop)
                if prop != cv2.CAP_PROP_BUFFERSIZE and abs(got - value) > 1e-6 * max(1.0, abs(value)):
                    logger.warning("TacTip camera source %s: asked for %s %s, the device reports %s",
                                   self._source_text, what, value, got)

    @property
    def source(self) -> str:
        return self._source_text

    @property
    def config(self) -> TactipCamera:
        return self._config

    @property
    def is_live(self) -> bool:
        return self._live

    def Close(self) -> None:
        """Releases the camera (or file); safe to call twice."""
        if self._capture is not None:
            self._capture.release()

    def _lost(self, what: str, frame_number: Optional[int] = None) -> RuntimeError:
        if not self._live:
            after = "" if frame_number is None else f" after {frame_number} frames"
            return CameraStreamEnded(f"TacTip camera source {self._source_text}: the video has ended ({what}){after}")
        return RuntimeError(f"TacTip camera source {self._source_text}: {what} (camera lost)")

    def Read(self, frame_number: Optional[int] = None) -> np.ndarray:
        """Takes the next frame (live: the freshest) as a grey uint8 array; raises RuntimeError on failure.

        ``frame_number``: a video file's frame to read (it is sought where the file is elsewhere);
        a live source ignores it."""
        if not self._capture.isOpened():
            raise self._lost("not open")
        if not self._live:
            position = int(self._capture.get(cv2.CAP_PROP_POS_FRAMES))
            if frame_number is None:
                frame_number = position
            elif position != frame_number and not self._capture.set(cv2.CAP_PROP_POS_FRAMES, frame_number):
                logger.warning("TacTip camera source %s: cannot seek frame %d (at %d): reading on from there",
                               self._source_text, frame_number, position)
        if self._live:
            for _ in range(self._config.max_drain_grabs):
                start = time.monotonic()
                if not self._capture.grab():
                    raise self._lost("grab() failed")
                if time.monotonic() - start > self._fresh_grab_sec:
                    break  # this grab waited for a new frame: the queue is drained
            ok, frame = self._capture.retrieve()
        else:
            ok, frame = self._capture.read()
        if not ok or frame is None or frame.size == 0:
            raise self._lost("no frame could be read", frame_number)
        grey = _to_grey(frame)
        if grey.shape != (self._height, self._width):
            raise RuntimeError(f"TacTip camera source {self._source_text}: a {grey.shape[1]}x{grey.shape[0]} frame, "
                               f"expected {self._width}x{self._height}")
        return grey

    # -- the system ---------------------------------------------------------------------------

    def _frame(self, context: Context) -> CameraFrame:
        return context.get_abstract_state(self._frame_index).get_value()

    def GetFrame(self, context: Context) -> CameraFrame:
        """The last frame held in ``context``."""
        return self._frame(context)

    def GetReferenceMarkers(self, context: Context) -> np.ndarray:
        """(N, 2) reference marker positions (camera pixels, NaN-padded)."""
        return context.get_abstract_state(self._reference_index).get_value().markers.copy()

    def ProcessFrame(self, grey: np.ndarray, reference: Optional[_Reference],
                     index: int) -> tuple[CameraFrame, _Reference]:
        """The outputs for one grey frame (``reference`` None: the frame becomes the reference)."""
        tactile = process_frame(grey, self._config.image_processing)
        blobs = detect_markers(grey, self._config.markers)
        if reference is None:
            reference = _reference(blobs, self._config)
            markers = reference.markers.copy()
        else:
            markers = _match(reference, blobs)
        return CameraFrame(grey, tactile, markers, _in_contact(reference, markers, self._config), index), reference

    def SetReference(self, context: Context) -> None:
        """Makes the frame held in ``context`` the reference (the sensor must be out of contact)."""
        frame = self._frame(context)
        new, reference = self.ProcessFrame(frame.camera_image, None, frame.index)
        context.SetAbstractState(self._reference_index, reference)
        context.SetAbstractState(self._frame_index, new)

    def _next_frame(self, context: Context) -> CameraFrame:
        reference = context.get_abstract_state(self._reference_index).get_value()
        index = self._frame(context).index + 1  # a video's frame number: the rest frame was its first
        frame, _ = self.ProcessFrame(self.Read(index), reference, index)
        return frame

    def CaptureFrame(self, context: Context, draw: bool = True, noise_key: Optional[int] = None) -> SensorFrame:
        """Takes the next frame now into ``context`` (for procedures that grab frames at chosen
        instants, like data collection) and returns it. ``draw=False`` takes none (a camera keeps
        nothing between frames) and returns the frame held; ``noise_key`` is ignored (a real
        camera's noise is its own)."""
        if not draw:
            return self._frame(context)
        frame = self._next_frame(context)
        context.SetAbstractState(self._frame_index, frame)
        return frame

    def _update(self, context: Context, state: State) -> None:
        state.get_mutable_abstract_state(self._frame_index).set_value(self._next_frame(context))
