"""The IRB 120 over LCM, Drake's way (like the iiwa driver's ``lcmt_iiwa_command`` / ``lcmt_iiwa_status``).

A robot-side bridge (or :class:`Irb120LcmEmulator` for tests and dry runs) streams the arm's joint
angles and takes joint targets. :class:`Irb120LcmArm` is the station-side LeafSystem with the arm-driver contract's ports
(``pbts_drake.station.arm_driver``): it turns ``X_BS_command`` into a joint target by inverse
kinematics, checks it and publishes it; it reads the status and outputs what the arm measures.

Channels and message types
--------------------------
=======================  ===================================  =====================================
channel                  type (``from drake import ...``)     content
=======================  ===================================  =====================================
``IRB120_COMMAND``       ``lcmt_iiwa_command``                ``num_joints`` 6, ``joint_position``
                                                              (rad, joints 1..6), ``num_torques`` 0,
                                                              ``utime`` (µs, the diagram's time)
``IRB120_STATUS``        ``lcmt_iiwa_status``                 ``joint_position_measured`` (rad) is
                                                              read; the emulator also fills
                                                              ``joint_velocity_estimated`` (rad/s)
                                                              and ``joint_position_commanded``;
                                                              torques are zeros; ``utime`` (µs, the
                                                              robot's clock)
``TACTIP_IMAGE``         ``lcmt_image``                       grey 8-bit raw image (``PIXEL_FORMAT_
                                                              GRAY``, ``CHANNEL_TYPE_UINT8``, not
                                                              compressed, ``row_stride`` = width),
                                                              ``header.utime`` µs, ``header.seq``
                                                              the frame count, ``frame_name``
                                                              ``"tactip"``
``PBTS_X_FS_ESTIMATED``  ``lcmt_drake_signal``                the estimated sensor pose in the
                                                              feature frame (see below)
``PBTS_X_BS_COMMAND``    ``lcmt_drake_signal``                the commanded sensor pose in B
=======================  ===================================  =====================================

Poses go out as ``lcmt_drake_signal`` (Drake's named float vector: ``dim``, ``val`` (double),
``coord`` (names), ``timestamp``): ``dim`` 6, ``val`` the paper's pose 6-vector (mm, deg,
extrinsic xyz; converted by :mod:`pbts_drake.core.pose`), ``coord`` ``x_mm, y_mm, z_mm, alpha_deg,
beta_deg, gamma_deg`` (so ``lcm-spy`` plots them by name) and ``timestamp`` in microseconds, as
every ``utime`` here. :func:`DecodePoseSignal` turns one back into a RigidTransform.

Design of the driver
--------------------
- One LeafSystem, no sub-diagram: it subscribes with :class:`pydrake.lcm.Subscriber` (the latest
  ``IRB120_STATUS`` message) on the ``DrakeLcm`` passed in and calls ``HandleSubscriptions(0)``
  itself in its periodic unrestricted update (and at initialization), so it needs no
  ``LcmInterfaceSystem``; one in the same diagram on the same ``DrakeLcm`` does no harm (it
  dispatches to the same subscriber). Handling, IK and checks happen in that update; the command
  is published in a periodic publish event (and a forced one) from state, never in an output.
- Each status's ``joint_position_measured`` passes the contract's check (finite, within the joint
  limits give or take encoder noise); one that does not faults the driver, which then publishes
  nothing more (the stream stops, so a bridge's watchdog stops the arm).
- Drake runs a step's publish events before the same instant's updates, so the command published
  at t is the one solved at t - ``period_sec``: one period of latency, as with Drake's
  ``LcmPublisherSystem`` behind a discrete controller. Keep ``period_sec`` well below the
  control period.
- The command is streamed at every period once one has been accepted (the robot-side bridge may
  use a watchdog); nothing is published before the first accepted command. Commands are only
  solved once a status has arrived (the IK starts from, and the step checks compare with, the
  measured joints); before that the outputs hold ``q_initial``.
- A new ``X_BS_command`` (any change) is held to ``safety`` by the contract's
  :meth:`~pbts_drake.station.arm_driver.ArmDriverSystem.CheckCommand`, as every real driver's:
  the workspace box and the Cartesian step from the measured sensor pose and from the last
  accepted command before the IK, then (the IK warm-started from the last command) the joint
  margin of the solution; and, this driver's own, the largest joint step from the measured joints
  (``max_joint_step_rad``: the bridge chases a joint target joint by joint). There is no
  acknowledged move to check the reading against (the arm streams towards its target), so the
  RAPID driver's read-back plausibility check does not apply. A refused command is never
  published. ``on_refusal="raise"`` (the default, as the sim driver) faults the driver and raises
  :class:`~pbts_drake.core.kinematics.UnreachablePoseError` (unreachable) or
  :class:`CommandRefusedError` (a safety limit, a joint step) out of the simulator; ``"hold"``
  logs a warning and keeps streaming the last accepted command (the arm holds).
- The driver sends joint targets only: interpolation to them is the robot's (the emulator moves
  each joint at its speed limit; the sim driver's straight-line MoveL is not reproduced here).
- The subscriber lives in the system, not in the context: one driver serves one running context.

:class:`Irb120LcmEmulator` is the robot end for tests and dry runs (``Step(dt)`` from the caller's
thread, or ``Start(period)`` for a background thread on its own ``DrakeLcm``).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from typing import Optional

import numpy as np
from drake import lcmt_drake_signal, lcmt_iiwa_command, lcmt_iiwa_status, lcmt_image
from pydrake.common.value import AbstractValue
from pydrake.lcm import DrakeLcmInterface, Subscriber
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, DiagramBuilder, EventStatus, LeafSystem, OutputPort, State
from pydrake.systems.sensors import ImageGrey8U

from pbts_drake.core.kinematics import Irb120Kinematics, UnreachablePoseError
from pbts_drake.core.pose import COLUMN_SUFFIXES, format_pose6, from_transform, to_transform
from pbts_drake.station.arm_driver import ArmDriverError, ArmDriverSystem
from pbts_drake.station.config import SafetyLimits

logger = logging.getLogger(__name__)

COMMAND_CHANNEL = "IRB120_COMMAND"
STATUS_CHANNEL = "IRB120_STATUS"
IMAGE_CHANNEL = "TACTIP_IMAGE"
X_FS_ESTIMATED_CHANNEL = "PBTS_X_FS_ESTIMATED"
X_BS_COMMAND_CHANNEL = "PBTS_X_BS_COMMAND"
X_BS_MEASURED_CHANNEL = "PBTS_X_BS_MEASURED"
NUM_JOINTS = 6
#: ``coord`` names of a pose ``lcmt_drake_signal``: the paper's components with their units.
POSE_COORDS: tuple[str, ...] = COLUMN_SUFFIXES


class CommandRefusedError(ArmDriverError):
    """A reachable command the driver will not send: it breaks a safety limit or steps a joint too far."""


def _utime(context: Context) -> int:
    return int(round(context.get_time() * 1e6))


def _joints(values, what: str) -> np.ndarray:
    q = np.asarray(values, dtype=float)
    if q.shape != (NUM_JOINTS,) or not np.all(np.isfinite(q)):
        raise RuntimeError(f"{what}: expected {NUM_JOINTS} finite joint angles, got {q.tolist()}")
    return q


def MakeCommandMessage(q: np.ndarray, utime: int) -> lcmt_iiwa_command:
    """The ``IRB120_COMMAND`` message for joint targets q (rad)."""
    message = lcmt_iiwa_command()
    message.utime = int(utime)
    message.num_joints = NUM_JOINTS
    message.joint_position = [float(v) for v in q]
    message.num_torques = 0
    message.joint_torque = []
    return message


def MakeStatusMessage(q: np.ndarray, utime: int, v: Optional[np.ndarray] = None,
                      q_commanded: Optional[np.ndarray] = None) -> lcmt_iiwa_status:
    """The ``IRB120_STATUS`` message for measured joints q (rad) (torques zero)."""
    zeros = [0.0] * NUM_JOINTS
    message = lcmt_iiwa_status()
    message.utime = int(utime)
    message.num_joints = NUM_JOINTS
    message.joint_position_measured = [float(x) for x in q]
    message.joint_velocity_estimated = zeros if v is None else [float(x) for x in v]
    message.joint_position_commanded = list(message.joint_position_measured) if q_commanded is None \
        else [float(x) for x in q_commanded]
    message.joint_position_ipo = list(message.joint_position_commanded)
    message.joint_torque_measured = zeros
    message.joint_torque_commanded = zeros
    message.joint_torque_external = zeros
    return message


def DecodeCommand(message: lcmt_iiwa_command) -> np.ndarray:
    """The joint targets (rad) of an ``IRB120_COMMAND`` message, checked."""
    if message.num_joints != NUM_JOINTS:
        raise RuntimeError(f"{COMMAND_CHANNEL}: num_joints is {message.num_joints}, expected {NUM_JOINTS}")
    return _joints(message.joint_position, COMMAND_CHANNEL)


def DecodeStatus(message: lcmt_iiwa_status) -> np.ndarray:
    """The measured joints (rad) of an ``IRB120_STATUS`` message, checked."""
    if message.num_joints != NUM_JOINTS:
        raise RuntimeError(f"{STATUS_CHANNEL}: num_joints is {message.num_joints}, expected {NUM_JOINTS}")
    return _joints(message.joint_position_measured, STATUS_CHANNEL)


def MakePoseSignal(X: RigidTransform, utime: int) -> lcmt_drake_signal:
    """A pose as ``lcmt_drake_signal``: the paper's 6-vector (mm, deg) named by ``POSE_COORDS``."""
    message = lcmt_drake_signal()
    message.dim = 6
    message.val = [float(v) for v in from_transform(X)]
    message.coord = list(POSE_COORDS)
    message.timestamp = int(utime)
    return message


def DecodePoseSignal(message: lcmt_drake_signal) -> RigidTransform:
    """The RigidTransform carried by a pose ``lcmt_drake_signal`` (see :func:`MakePoseSignal`)."""
    if message.dim != 6 or tuple(message.coord) != POSE_COORDS:
        raise ValueError(f"not a pose signal: dim {message.dim}, coord {list(message.coord)}")
    return to_transform(message.val)


@dataclasses.dataclass
class _Bookkeeping:
    """The driver's abstract state: what it has heard and accepted."""

    has_status: bool = False
    status_utime: int = 0
    status_count: int = 0
    X_goal: Optional[RigidTransform] = None  # the last accepted command (None: none yet)
    X_last_seen: Optional[RigidTransform] = None  # the last command looked at (accepted or refused)
    waiting_logged: bool = False  # whether this run has said that a command waits for the first status


class Irb120LcmArm(ArmDriverSystem):
    """The IRB 120 behind an LCM bridge: IK commands out on ``IRB120_COMMAND``, joints in from
    ``IRB120_STATUS`` (see the module docstring for the messages, timing and checks).

    .. pydrake_system::

        name: Irb120LcmArm
        input_ports:
        - X_BS_command
        output_ports:
        - q_measured
        - X_BS_measured
        - status
        - q_command
        - X_BS_goal

    ``q_measured`` is the last status's ``joint_position_measured`` (``q_initial`` until one
    arrives); ``q_command`` the last accepted joint target (``q_measured`` until one is accepted);
    ``X_BS_goal`` the last accepted ``X_BS_command`` (the measured sensor pose until then).
    State: discrete group 0 is q_measured (6), group 1 q_command (6); an abstract bookkeeping value.
    """

    refusal_error = CommandRefusedError

    def __init__(self, kinematics: Irb120Kinematics, lcm: DrakeLcmInterface,
                 q_initial: Optional[np.ndarray] = None, *, period_sec: float = 0.01,
                 safety: Optional[SafetyLimits] = None, max_joint_step_rad: float = np.radians(15.0),
                 on_refusal: str = "raise", command_channel: str = COMMAND_CHANNEL,
                 status_channel: str = STATUS_CHANNEL):
        """``safety``: the limits every command is held to (None: the defaults of :class:`SafetyLimits`)."""
        q_initial = np.zeros(NUM_JOINTS) if q_initial is None else _joints(q_initial, "q_initial")
        super().__init__(kinematics, kinematics.CalcSensorPose(q_initial),
                         SafetyLimits() if safety is None else safety)
        if not period_sec > 0:
            raise ValueError(f"period_sec must be positive, got {period_sec}")
        if on_refusal not in ("raise", "hold"):
            raise ValueError(f"on_refusal must be 'raise' or 'hold', got {on_refusal!r}")
        if not max_joint_step_rad > 0:
            raise ValueError(f"max_joint_step_rad must be positive, got {max_joint_step_rad}")
        self._lcm = lcm
        self._period = float(period_sec)
        self._max_joint_step = float(max_joint_step_rad)
        self._on_refusal = on_refusal
        self._command_channel = command_channel
        self._status_channel = status_channel
        self._status = Subscriber(lcm, status_channel, lcmt_iiwa_status)
        problem = kinematics.CheckLimits(q_initial)
        if problem:
            raise ValueError(f"q_initial: {problem}")

        self._q_measured_index = self.DeclareDiscreteState(q_initial)
        self._q_command_index = self.DeclareDiscreteState(q_initial)
        self._book_index = self.DeclareAbstractState(AbstractValue.Make(_Bookkeeping()))
        self._DeclareMeasuredOutputs(lambda c: c.get_discrete_state(self._q_measured_index).get_value(),
                                     {self.discrete_state_ticket(self._q_measured_index)})
        self.DeclareVectorOutputPort(
            "q_command", NUM_JOINTS,
            lambda c, o: o.SetFromVector(c.get_discrete_state(self._q_command_index).get_value()),
            {self.discrete_state_ticket(self._q_command_index)})
        self.DeclareAbstractOutputPort("X_BS_goal", lambda: AbstractValue.Make(RigidTransform()),
                                       self._calc_goal, {self.all_state_ticket()})
        self.DeclareInitializationUnrestrictedUpdateEvent(self._tick)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0, self._tick)
        self.DeclarePeriodicPublishEvent(self._period, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)

    @property
    def lcm(self) -> DrakeLcmInterface:
        """The LCM bus the driver talks on (a robot-side emulator on ``memq://`` shares it)."""
        return self._lcm

    @property
    def period_sec(self) -> float:
        return self._period

    def HasStatus(self, context: Context) -> bool:
        """Whether a status has been received (before that q_measured is ``q_initial``)."""
        return context.get_abstract_state(self._book_index).get_value().has_status

    def HasCommand(self, context: Context) -> bool:
        """Whether a command has been accepted (and is being published)."""
        return context.get_abstract_state(self._book_index).get_value().X_goal is not None

    def _refuse(self, error: RuntimeError) -> None:
        if self._on_refusal == "raise":
            self._fail(error)
        logger.warning("%s; holding the last accepted command", error)

    def _CheckJointStep(self, X_command: RigidTransform, q_goal: np.ndarray, q_measured: np.ndarray) -> None:
        """Refuses a joint target more than ``max_joint_step_rad`` from the measured joints on any joint."""
        steps = np.abs(q_goal - q_measured)
        j = int(np.argmax(steps))
        if steps[j] > self._max_joint_step:
            raise CommandRefusedError(
                f"command {format_pose6(from_transform(X_command), 1)} (mm, deg, in B) would step "
                f"{self._kinematics.joint_names[j]} {np.degrees(steps[j]):.1f} deg, more than the "
                f"{np.degrees(self._max_joint_step):.1f} deg allowed; nothing was sent")

    def _tick(self, context: Context, state: State) -> None:
        self._check_not_faulted()
        self._lcm.HandleSubscriptions(0)
        book: _Bookkeeping = dataclasses.replace(context.get_abstract_state(self._book_index).get_value())
        q_measured = context.get_discrete_state(self._q_measured_index).get_value().copy()
        if self._status.count > book.status_count:
            message = self._status.message
            q_measured = self._CheckedJoints(message.joint_position_measured,
                                             f"{self._status_channel} joint_position_measured")
            book.has_status, book.status_utime, book.status_count = True, int(message.utime), self._status.count
            state.get_mutable_discrete_state(self._q_measured_index).set_value(q_measured)
            if book.X_goal is None:
                state.get_mutable_discrete_state(self._q_command_index).set_value(q_measured)
        X_command = RigidTransform(self._command_port.Eval(context))  # a copy, not the port's cache
        if book.X_last_seen is not None and X_command.IsNearlyEqualTo(book.X_last_seen, 1e-12):
            state.get_mutable_abstract_state(self._book_index).set_value(book)
            return
        if not book.has_status:
            if not book.waiting_logged:
                logger.info("t = %.3f s: no %s yet; the command waits", context.get_time(), self._status_channel)
                book.waiting_logged = True
            state.get_mutable_abstract_state(self._book_index).set_value(book)
            return
        book.X_last_seen = X_command
        state.get_mutable_abstract_state(self._book_index).set_value(book)  # a refusal is looked at once
        q_guess = q_measured if book.X_goal is None else context.get_discrete_state(self._q_command_index).get_value()
        X_measured = self._kinematics.CalcSensorPose(q_measured)
        try:  # the pose's limits before the IK, the joints' after it
            self.CheckCommand(X_command, X_measured, book.X_goal)
            q_goal = self._kinematics.Solve(X_command, q_guess)
            self.CheckCommand(X_command, X_measured, book.X_goal, q_goal)
            self._CheckJointStep(X_command, q_goal, q_measured)
        except (CommandRefusedError, UnreachablePoseError) as e:
            self._refuse(e)
            return
        book.X_goal = X_command
        state.get_mutable_abstract_state(self._book_index).set_value(book)
        state.get_mutable_discrete_state(self._q_command_index).set_value(q_goal)

    def _publish(self, context: Context) -> EventStatus:
        if self.fault is not None or context.get_abstract_state(self._book_index).get_value().X_goal is None:
            return EventStatus.DidNothing()
        q = context.get_discrete_state(self._q_command_index).get_value()
        self._lcm.Publish(self._command_channel, MakeCommandMessage(q, _utime(context)).encode(), context.get_time())
        return EventStatus.Succeeded()

    def _calc_goal(self, context: Context, output: AbstractValue) -> None:
        X_goal = context.get_abstract_state(self._book_index).get_value().X_goal
        if X_goal is None:
            X_goal = self._kinematics.CalcSensorPose(context.get_discrete_state(self._q_measured_index).get_value())
        output.set_value(X_goal)


class Irb120LcmEmulator:
    """A loopback IRB 120 for tests and dry runs: takes ``IRB120_COMMAND``, publishes ``IRB120_STATUS``.

    Each :meth:`Step` handles the LCM subscriptions, moves every joint toward the latest command
    at its speed limit (times ``speed_scale``) for ``dt`` seconds and publishes the status. A
    command with the wrong number of joints, non-finite values or targets outside the joint limits
    is ignored (logged) and the arm keeps its previous target, as the robot's controller would.

    ``Step`` runs on the caller's thread, which may share the driver's ``DrakeLcm`` (``memq://``
    needs that: a memq bus is one ``DrakeLcm`` instance). :meth:`Start` steps in a background
    thread in real time instead; give it its own ``DrakeLcm`` (``udpm://...``), since a
    ``DrakeLcm`` must not handle subscriptions on two threads.
    """

    def __init__(self, lcm: DrakeLcmInterface, kinematics: Irb120Kinematics, q_initial: np.ndarray, *,
                 speed_scale: float = 1.0, command_channel: str = COMMAND_CHANNEL,
                 status_channel: str = STATUS_CHANNEL):
        if not speed_scale > 0:
            raise ValueError(f"speed_scale must be positive, got {speed_scale}")
        self._lcm = lcm
        self._kinematics = kinematics
        self._v_max = kinematics.velocity_limits * float(speed_scale)
        self._q = _joints(q_initial, "q_initial").copy()
        self._v = np.zeros(NUM_JOINTS)
        self._target = self._q.copy()
        self._time = 0.0
        self._status_channel = status_channel
        self._commands = Subscriber(lcm, command_channel, lcmt_iiwa_command)
        self._seen = 0
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._lock = threading.Lock()

    @property
    def q(self) -> np.ndarray:
        with self._lock:
            return self._q.copy()

    @property
    def q_target(self) -> np.ndarray:
        with self._lock:
            return self._target.copy()

    @property
    def time(self) -> float:
        return self._time

    @property
    def num_commands(self) -> int:
        """How many commands have been received."""
        return self._seen

    def _take_command(self) -> None:
        if self._commands.count <= self._seen:
            return
        self._seen = self._commands.count
        try:
            q = DecodeCommand(self._commands.message)
        except RuntimeError as e:
            logger.warning("emulator: ignoring a command: %s", e)
            return
        problem = self._kinematics.CheckLimits(q)
        if problem:
            logger.warning("emulator: ignoring a command: %s", problem)
            return
        self._target = q

    def Step(self, dt: float) -> np.ndarray:
        """Takes commands, moves for ``dt`` s (0: just reports) and publishes the status; returns q."""
        if not dt >= 0:
            raise ValueError(f"dt must be non-negative, got {dt}")
        self._lcm.HandleSubscriptions(0)
        with self._lock:
            self._take_command()
            if dt > 0:
                step = np.clip(self._target - self._q, -self._v_max * dt, self._v_max * dt)
                self._q = self._q + step
                self._v = step / dt
            self._time += dt
            q, v, target = self._q.copy(), self._v.copy(), self._target.copy()
        self.PublishStatus(q, v, target)
        return q

    def PublishStatus(self, q=None, v=None, target=None) -> None:
        """Publishes the present status (or the one given)."""
        q = self.q if q is None else q
        message = MakeStatusMessage(q, int(round(self._time * 1e6)), self._v if v is None else v,
                                    self.q_target if target is None else target)
        self._lcm.Publish(self._status_channel, message.encode())

    def Start(self, period_sec: float = 0.004) -> None:
        """Steps every ``period_sec`` in real time on a background thread until :meth:`Stop`."""
        if self._thread is not None:
            raise RuntimeError("the emulator is already running")
        self._stop.clear()

        def run():
            last = time.monotonic()
            while not self._stop.wait(period_sec):
                now = time.monotonic()
                self.Step(now - last)
                last = now

        self._thread = threading.Thread(target=run, name="irb120-lcm-emulator", daemon=True)
        self._thread.start()

    def Stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None


class TactipImageLcmPublisher(LeafSystem):
    """Publishes a grey 8-bit image (the tactile image by default) as ``lcmt_image`` on ``channel``.

    Every ``publish_period_sec`` (and on a forced publish). The message is raw (not compressed),
    ``PIXEL_FORMAT_GRAY`` / ``CHANNEL_TYPE_UINT8``, ``row_stride`` = width, ``header.utime`` the
    diagram time (µs) and ``header.seq`` the number of the publication.

    .. pydrake_system::

        name: TactipImageLcmPublisher
        input_ports:
        - image
    """

    def __init__(self, lcm: DrakeLcmInterface, *, channel: str = IMAGE_CHANNEL, publish_period_sec: float = 0.1,
                 width: int = 128, height: int = 128, frame_name: str = "tactip"):
        super().__init__()
        self._lcm, self._channel, self._frame_name = lcm, channel, frame_name
        self._period = float(publish_period_sec)
        self._image_port = self.DeclareAbstractInputPort("image", AbstractValue.Make(ImageGrey8U(width, height)))
        self.DeclarePeriodicPublishEvent(self._period, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)

    def _publish(self, context: Context) -> EventStatus:
        image: ImageGrey8U = self._image_port.Eval(context)
        self._lcm.Publish(self._channel, MakeImageMessage(
            image.data[:, :, 0], _utime(context), int(round(context.get_time() / self._period)),
            self._frame_name).encode(), context.get_time())
        return EventStatus.Succeeded()


def MakeImageMessage(array: np.ndarray, utime: int, seq: int = 0, frame_name: str = "tactip") -> lcmt_image:
    """An ``lcmt_image`` of a (height, width) uint8 grey array, raw."""
    array = np.ascontiguousarray(array, dtype=np.uint8)
    if array.ndim != 2:
        raise ValueError(f"expected a (height, width) grey image, got shape {array.shape}")
    message = lcmt_image()
    message.header.utime = int(utime)
    message.header.seq = int(seq)
    message.header.frame_name = frame_name
    message.height, message.width = array.shape
    message.row_stride = array.shape[1]
    message.bigendian = False
    message.pixel_format = lcmt_image.PIXEL_FORMAT_GRAY
    message.channel_type = lcmt_image.CHANNEL_TYPE_UINT8
    message.compression_method = lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED
    message.data = array.tobytes()
    message.size = len(message.data)
    return message


def DecodeImageMessage(message: lcmt_image) -> np.ndarray:
    """The (height, width) uint8 array of a raw grey ``lcmt_image``."""
    if (message.pixel_format != lcmt_image.PIXEL_FORMAT_GRAY or message.channel_type != lcmt_image.CHANNEL_TYPE_UINT8
            or message.compression_method != lcmt_image.COMPRESSION_METHOD_NOT_COMPRESSED):
        raise ValueError("not a raw grey 8-bit lcmt_image")
    rows = np.frombuffer(message.data, np.uint8, message.height * message.row_stride)
    return rows.reshape(message.height, message.row_stride)[:, :message.width].copy()


class PoseLcmPublisher(LeafSystem):
    """Publishes a RigidTransform input as a pose ``lcmt_drake_signal`` (see :func:`MakePoseSignal`).

    Every ``publish_period_sec`` (and on a forced publish); the input port is named by
    ``input_name`` (e.g. ``X_FS_estimated`` on ``PBTS_X_FS_ESTIMATED``, ``X_BS_command`` on
    ``PBTS_X_BS_COMMAND``).

    .. pydrake_system::

        name: PoseLcmPublisher
        input_ports:
        - X (named by input_name)
    """

    def __init__(self, lcm: DrakeLcmInterface, channel: str, input_name: str, *, publish_period_sec: float = 0.1):
        super().__init__()
        self._lcm, self._channel = lcm, channel
        self._pose_port = self.DeclareAbstractInputPort(input_name, AbstractValue.Make(RigidTransform()))
        self.DeclarePeriodicPublishEvent(float(publish_period_sec), 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)

    def _publish(self, context: Context) -> EventStatus:
        message = MakePoseSignal(self._pose_port.Eval(context), _utime(context))
        self._lcm.Publish(self._channel, message.encode(), context.get_time())
        return EventStatus.Succeeded()


def AddTactipLcmPublishers(builder: DiagramBuilder, lcm: DrakeLcmInterface, *, publish_period_sec: float,
                           tactile_image: Optional[OutputPort] = None, X_FS_estimated: Optional[OutputPort] = None,
                           X_BS_command: Optional[OutputPort] = None) -> dict[str, LeafSystem]:
    """Adds and connects publishers for the ports given: ``TACTIP_IMAGE``, ``PBTS_X_FS_ESTIMATED``,
    ``PBTS_X_BS_COMMAND``. Returns the systems added, keyed by channel."""
    added: dict[str, LeafSystem] = {}
    if tactile_image is not None:
        size = tactile_image.Allocate().get_value()
        system = builder.AddNamedSystem("tactip_image_lcm", TactipImageLcmPublisher(
            lcm, publish_period_sec=publish_period_sec, width=size.width(), height=size.height()))
        builder.Connect(tactile_image, system.get_input_port())
        added[IMAGE_CHANNEL] = system
    for port, channel, name in ((X_FS_estimated, X_FS_ESTIMATED_CHANNEL, "X_FS_estimated"),
                                (X_BS_command, X_BS_COMMAND_CHANNEL, "X_BS_command")):
        if port is not None:
            system = builder.AddNamedSystem(f"{name}_lcm", PoseLcmPublisher(
                lcm, channel, name, publish_period_sec=publish_period_sec))
            builder.Connect(port, system.get_input_port())
            added[channel] = system
    return added
