"""An emulator of the IRC5's EGM joint streaming (the robot side), backed by the IRB 120 model.

``EgmEmulator`` plays the robot controller of :mod:`pbts_drake.abb.egm_protocol` on the
loopback interface by default, so that the EGM driver and whole experiments can run without an
IRC5. As the controller does under ``EGMRunJoint``:

- every cycle (``period_s``, 4 ms by default; a real-time schedule in its own thread) it takes the
  newest ``EgmSensor`` target received so far (joints in deg, or a pose of the sensor frame S in
  the base B in mm and a quaternion, solved by the model's IK), moves each joint toward it by at
  most its velocity limit times the period, and sends an ``EgmRobot`` to the sensor's address:
  header ``seqno`` (from 0) and ``tm`` (ms since the emulator started), the feedback joints and
  pose, the planned (target) joints, the motor, MCI and RAPID states and whether the arm has
  converged on its target;
- a target past the joint limits (or an unreachable pose) is refused: the MCI state becomes
  ``error`` and the arm stops where it is, as EGM stops with an error; the messages go on.

Its sends can be degraded (a seeded RNG, ``seed``): each message leaves ``latency_s`` plus a
uniform jitter in [-``jitter_s``, ``jitter_s``] (at least 0) after its cycle, never before the
message ahead of it (one network path keeps the order); with probability
``loss`` it is lost; every ``late_every``-th message is held back ``late_s`` more (the ones after
it overtake it); after ``silent_after_cycles`` cycles or ``silent_after_s`` seconds it sends
nothing more (a silent peer; the arm still follows its last target).

``inject(fault)`` arms one more, from the next cycle on (or once the sensor has replied so many times): ``"loss_burst"`` (the next ``cycles``
messages are lost), ``"late"`` (the next message is held back ``delay_s``, and never lost), ``"silent"`` (nothing
more is sent), ``"motors_off"``, ``"mci_error"``, ``"mci_stopped"``, ``"rapid_stopped"`` (the
robot stops: its state says so and the arm holds still).

Every ``EgmSensor`` received is appended to ``received`` (a :class:`SensorMessage` with its
arrival time), so a test can count what the sensor sent.
"""

from __future__ import annotations

import heapq
import logging
import math
import random
import select
import threading
import time
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RigidTransform, RotationMatrix

from pbts_drake.abb.egm_protocol import (
    DEFAULT_PERIOD_S,
    EgmProtocolError,
    EgmSocket,
    RobotMessage,
    SensorMessage,
    decode_sensor,
    encode_robot,
    seq_diff,
)
from pbts_drake.abb.rapid_emulator import Irb120Model
from pbts_drake.core.kinematics import UnreachablePoseError

logger = logging.getLogger(__name__)

FAULTS = ("loss_burst", "late", "silent", "motors_off", "mci_error", "mci_stopped", "rapid_stopped")
#: The joints are converged on the target within this (deg), as EGM's MaxSpeedDeviation-free convergence check.
CONVERGENCE_DEG = 0.1
#: Cycles the schedule may fall behind before it skips ahead (the thread was held up).
MAX_CATCH_UP_CYCLES = 5


@dataclass(frozen=True)
class _Stop:
    """How the robot stopped (its states)."""

    motors: str = "on"
    mci: str = "running"
    rapid: str = "running"


_STOPS = {"motors_off": _Stop(motors="off", mci="stopped"), "mci_error": _Stop(mci="error"),
          "mci_stopped": _Stop(mci="stopped"), "rapid_stopped": _Stop(mci="stopped", rapid="stopped")}


class EgmEmulator:
    """The robot side of EGM joint streaming (see module docstring).

    Args:
        sensor: (host, port) the messages go to (the driver's address).
        host, port: the robot's own address, which the sensor replies to (port 0 picks one).
        period_s: the EGM cycle.
        latency_s, jitter_s, loss, late_every, late_s, silent_after_cycles, silent_after_s, seed:
            the degraded link (module docstring).
        model: the arm model (a station's: ``station.make_station.Irb120ModelOf``).
        q_start_deg: initial joint angles (default: the model's start configuration).
    """

    def __init__(self, sensor: tuple[str, int], host: str = "127.0.0.1", port: int = 0, *,
                 period_s: float = DEFAULT_PERIOD_S, latency_s: float = 0.0, jitter_s: float = 0.0,
                 loss: float = 0.0, late_every: int = 0, late_s: float = 0.0,
                 silent_after_cycles: Optional[int] = None, silent_after_s: Optional[float] = None,
                 seed: int = 0, model: Irb120Model,
                 q_start_deg: Optional[Sequence[float]] = None):
        for name, value in (("period_s", period_s),):
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite positive duration, got {value}")
        for name, value in (("latency_s", latency_s), ("jitter_s", jitter_s), ("late_s", late_s)):
            if not (value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite duration >= 0, got {value}")
        if not 0 <= loss < 1:
            raise ValueError(f"loss must be a probability in [0, 1), got {loss}")
        if late_every < 0 or (silent_after_cycles is not None and silent_after_cycles < 0):
            raise ValueError("late_every and silent_after_cycles must be >= 0")
        if silent_after_s is not None and not silent_after_s >= 0:
            raise ValueError(f"silent_after_s must be >= 0, got {silent_after_s}")
        self._sensor = (sensor[0], int(sensor[1]))
        self._host, self._requested_port = host, int(port)
        self.period_s, self.latency_s, self.jitter_s = float(period_s), float(latency_s), float(jitter_s)
        self.loss, self.late_every, self.late_s = float(loss), int(late_every), float(late_s)
        self.silent_after_cycles, self.silent_after_s = silent_after_cycles, silent_after_s
        self._rng = random.Random(seed)
        self._model = model
        self._kin = self._model.kinematics
        q0 = self._model.q_start if q_start_deg is None else np.radians(np.asarray(q_start_deg, dtype=float))
        if q0.shape != (6,) or self._kin.CheckLimits(q0) is not None:
            raise ValueError(f"bad start joint angles {np.degrees(q0).tolist()}: {self._kin.CheckLimits(q0)}")

        self._lock = threading.Lock()
        self._q = np.array(q0, dtype=float)
        self._q_target = self._q.copy()
        self._target: Optional[SensorMessage] = None  # the newest received, not yet applied
        self._stop_state = _Stop()
        self._armed: list[tuple[str, dict]] = []
        self._lose_next = 0
        self._silent = False
        #: Every EgmSensor received, in order of arrival.
        self.received: list[SensorMessage] = []
        self.rejected_datagrams = 0
        self.cycles = 0
        self.sent = 0
        self.lost = 0

        self._stop = threading.Event()
        self._socket: Optional[EgmSocket] = None
        self._thread: Optional[threading.Thread] = None

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> "EgmEmulator":
        """Binds and runs the cycle in a background thread; returns self."""
        if self._thread is not None:
            raise RuntimeError("the emulator is already started")
        self._socket = EgmSocket(self._host, self._requested_port)
        self._stop.clear()
        self._thread = threading.Thread(target=self._serve, name="egm-emulator", daemon=True)
        self._thread.start()
        logger.info("EGM emulator on %s:%d sending to %s:%d every %g ms (latency %g ms, jitter %g ms, loss %g)",
                    *self.address, *self._sensor, self.period_s * 1e3, self.latency_s * 1e3, self.jitter_s * 1e3,
                    self.loss)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stops the cycle and closes the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                logger.warning("the EGM emulator thread did not stop within %g s", timeout_s)
            self._thread = None
        if self._socket is not None:
            self._socket.close()
            self._socket = None
        logger.info("EGM emulator stopped after %d cycles: %d messages sent, %d lost, %d EgmSensor received",
                    self.cycles, self.sent, self.lost, len(self.received))

    def __enter__(self) -> "EgmEmulator":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the robot sends from and the sensor replies to (after start())."""
        if self._socket is None:
            raise RuntimeError("the emulator is not started")
        return self._socket.address

    def inject(self, fault: str, *, cycles: int = 1, delay_s: float = 0.1, after_replies: int = 0) -> None:
        """Arms ``fault`` (one of FAULTS) from the next cycle on, or from the first cycle after
        ``after_replies`` EgmSensor messages have been received (that far into a run);
        ``cycles`` is for loss_burst, ``delay_s`` for late."""
        if fault not in FAULTS:
            raise ValueError(f"unknown fault {fault!r}; expected one of {FAULTS}")
        if fault == "loss_burst" and not cycles >= 1:
            raise ValueError(f"loss_burst needs cycles >= 1, got {cycles}")
        if fault == "late" and not delay_s > 0:
            raise ValueError(f"late needs delay_s > 0, got {delay_s}")
        with self._lock:
            self._armed.append((fault, {"cycles": int(cycles), "delay_s": float(delay_s),
                                        "after_replies": int(after_replies)}))

    # -- state (for tests and users) ---------------------------------------------------------

    @property
    def joint_angles_deg(self) -> np.ndarray:
        with self._lock:
            return np.degrees(self._q)

    @property
    def target_deg(self) -> np.ndarray:
        with self._lock:
            return np.degrees(self._q_target)

    @property
    def state(self) -> tuple[str, str, str]:
        """(motors, MCI, RAPID) states."""
        with self._lock:
            return self._stop_state.motors, self._stop_state.mci, self._stop_state.rapid

    # -- the cycle ---------------------------------------------------------------------------

    def _serve(self) -> None:
        sock = self._socket
        outbox: list[tuple[float, int, bytes]] = []  # (send time, seqno, bytes)
        t0 = time.monotonic()
        next_cycle = t0
        fifo_at = -math.inf  # the last in-order message's send time
        while not self._stop.is_set():
            now = time.monotonic()
            deadline = min(next_cycle, outbox[0][0] if outbox else math.inf)
            try:
                ready, _, _ = select.select([sock], [], [], max(0.0, min(deadline - now, 0.05)))
                if ready:
                    for datagram in sock.receive_pending():
                        self._take(datagram)
                now = time.monotonic()
                while outbox and outbox[0][0] <= now:
                    _, _, data = heapq.heappop(outbox)
                    sock.send(data, self._sensor)
                    self.sent += 1
            except OSError as e:
                if self._stop.is_set():
                    return
                logger.debug("EGM emulator: %s", e)
            if now < next_cycle:
                continue
            behind = int((now - next_cycle) / self.period_s)
            if behind > MAX_CATCH_UP_CYCLES:
                logger.debug("EGM emulator: %d cycles late; skipping ahead", behind)
                next_cycle += behind * self.period_s
            message = self._cycle(now - t0)  # (time stamped when it runs, as the controller's tm)
            if message is not None:
                delay, seqno, data, late = message
                send_at = now + delay
                if not late:  # one network path: messages keep their order, unless held back on purpose
                    send_at = max(send_at, fifo_at)
                    fifo_at = send_at
                heapq.heappush(outbox, (send_at, seqno, data))
            next_cycle += self.period_s

    def _take(self, datagram) -> None:
        try:
            message = decode_sensor(datagram.data)
        except EgmProtocolError as e:
            self.rejected_datagrams += 1
            logger.warning("EGM emulator: ignored a datagram from %s:%d: %s", *datagram.sender, e)
            return
        message = SensorMessage(message.seqno, message.tm_ms, message.q, message.position, message.quaternion,
                                arrival_s=datagram.arrival_s)
        with self._lock:
            self.received.append(message)
            if self._target is None or seq_diff(message.seqno, self._target.seqno) > 0:
                self._target = message

    def _target_joints(self, message: SensorMessage, q: np.ndarray) -> np.ndarray:
        """The target joints of an EgmSensor (rad); ValueError where they are out of reach."""
        if message.q is not None:
            q_target = np.asarray(message.q, dtype=float)
        else:
            X_BS = RigidTransform(RotationMatrix(Quaternion(message.quaternion)), message.position)
            try:
                q_target = self._kin.Solve(X_BS, q)
            except UnreachablePoseError as e:
                raise ValueError(f"the pose target is unreachable: {e}") from None
        reason = self._kin.CheckLimits(q_target)
        if reason is not None:
            raise ValueError(f"joint target {np.round(np.degrees(q_target), 2).tolist()} deg: {reason}")
        return q_target

    def _arm_faults(self, seqno: int, elapsed_s: float) -> Optional[float]:
        """Applies the armed faults that are due; returns an extra delay for this cycle's message, if any."""
        extra = None
        waiting = []
        for fault, options in self._armed:
            if len(self.received) < options["after_replies"]:
                waiting.append((fault, options))
                continue
            if fault == "loss_burst":
                self._lose_next += options["cycles"]
            elif fault == "late":
                extra = options["delay_s"]
            elif fault == "silent":
                self._silent = True
            else:
                self._stop_state = _STOPS[fault]
            logger.info("EGM emulator: injected %s at cycle %d (t = %.3f s)", fault, seqno, elapsed_s)
        self._armed = waiting
        return extra

    def _cycle(self, elapsed_s: float) -> Optional[tuple[float, int, bytes]]:
        """One EGM cycle: move, then the message (delay after the cycle, seqno, bytes, held back on
        purpose) or None."""
        with self._lock:
            seqno = self.cycles
            self.cycles += 1
            extra = self._arm_faults(seqno, elapsed_s)
            target, self._target = self._target, None
            if target is not None and self._stop_state.mci == "running":
                try:
                    self._q_target = self._target_joints(target, self._q)
                except ValueError as e:
                    logger.error("EGM emulator: EgmSensor seqno %d refused (MCI error; the arm stops): %s",
                                 target.seqno, e)
                    self._stop_state = _Stop(mci="error")
                    self._q_target = self._q.copy()
            if self._stop_state.mci == "running":
                step = self._kin.velocity_limits * self.period_s
                self._q = self._q + np.clip(self._q_target - self._q, -step, step)
            q, q_target, stop = self._q.copy(), self._q_target.copy(), self._stop_state
            X_BS = self._kin.CalcSensorPose(q)
        silent = self._silent or (self.silent_after_cycles is not None and seqno >= self.silent_after_cycles) or (
            self.silent_after_s is not None and elapsed_s >= self.silent_after_s)
        if silent:
            if not self._silent:
                logger.info("EGM emulator: silent from cycle %d (t = %.3f s)", seqno, elapsed_s)
                self._silent = True
            return None
        lost_by_chance = self.loss > 0 and self._rng.random() < self.loss
        if self._lose_next > 0 or (lost_by_chance and extra is None):  # an injected late message always comes
            self._lose_next = max(0, self._lose_next - 1)
            self.lost += 1
            return None
        delay = max(0.0, self.latency_s + (self._rng.uniform(-self.jitter_s, self.jitter_s) if self.jitter_s else 0.0))
        late = False
        if self.late_every and seqno % self.late_every == self.late_every - 1:
            delay += self.late_s
            late = self.late_s > 0
        if extra is not None:
            delay += extra
            late = True
        quaternion = X_BS.rotation().ToQuaternion().wxyz()
        message = RobotMessage(
            seqno=seqno, tm_ms=int(round(elapsed_s * 1e3)), q_feedback=q, q_planned=q_target, motors=stop.motors,
            mci=stop.mci, rapid=stop.rapid,
            convergence_met=bool(np.max(np.abs(np.degrees(q_target - q))) < CONVERGENCE_DEG),
            pose_feedback=(X_BS.translation(), quaternion if quaternion[0] >= 0 else -quaternion))
        return delay, seqno, encode_robot(message), late
