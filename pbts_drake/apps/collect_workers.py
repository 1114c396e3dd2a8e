"""Where ``pbts collect`` takes its samples: in-process, in local worker processes, or on Ray actors.

Every sample is a function of (seed, index) alone (a simulated station starts each from its initial
state), so the indices can be split any way. They are cut into chunks; local worker processes
(``multiprocessing`` with the ``spawn`` start method: forking a process that has rendered can
deadlock) or a Ray ``ActorPool`` take the chunks, each worker on its own station(s), and the
results come back in index order, which the caller writes. Within a chunk a worker takes the
samples grouped by sensor variant (a randomised collection: one station per variant, kept for
later chunks).

The local workers are watched, not pooled: each sends its samples one by one over a pipe of its
own, and the parent waits on those pipes and on the processes themselves, so that a worker that
dies (killed, or crashed) or raises ends the collection at once with a :class:`WorkerFailed`
naming it and what happened, never a wait for a result that cannot come; and a stop request
(Ctrl-C) is seen within :data:`POLL_S`. Workers ignore SIGINT (a terminal's Ctrl-C reaches the
whole process group: it is the parent's to handle); they are ended when the samples are taken or
the caller stops.
"""

from __future__ import annotations

import collections
import ipaddress
import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
from typing import Iterator, Optional, Protocol, Sequence

from pydrake.math import RigidTransform

from pbts_drake.apps.collect import CollectJob, TakeSample, _CollectionRig
from pbts_drake.apps.randomisation import MountError, SampleVariant
from pbts_drake.core.threads import SetComputeThreads

logger = logging.getLogger(__name__)

#: The most samples in one chunk: small enough for an even spread and a smooth progress bar, large
#: enough that a randomised chunk holds several samples of each variant.
MAX_CHUNK = 50
#: The most stations a worker keeps (one per sensor variant; each holds a renderer and a plant).
MAX_STATIONS = 24

#: How often (s) the parent looks at a stop request while it waits for the workers' samples.
POLL_S = 0.1
#: How long (s) finished workers get to close their stations before they are terminated.
JOIN_S = 5.0

Result = tuple[int, bytes, list[str]]


class WorkerFailed(RuntimeError):
    """A local collection worker died or raised: the collection ends (the samples written are kept)."""


class StopFlag(Protocol):
    """What :func:`TakeSamples` watches to stop early (a :class:`~pbts_drake.servo.stop_request.StopRequest`)."""

    signal: Optional[signal.Signals]


class SampleTaker:
    """One worker's share of a collection: its stations (one per sensor variant) and the procedure."""

    def __init__(self, job: CollectJob):
        self.job = job
        self.station = job.station()
        self.frames = job.feature_frames(self.station)
        self._rigs: "collections.OrderedDict[tuple, _CollectionRig]" = collections.OrderedDict()
        self._X_tool0_S: Optional[RigidTransform] = None

    def _rig(self, variant: SampleVariant) -> _CollectionRig:
        key = variant.sensor_key
        if key in self._rigs:
            self._rigs.move_to_end(key)
            return self._rigs[key]
        if len(self._rigs) >= MAX_STATIONS:
            self._rigs.popitem(last=False)[1].close()
        station = self.station
        if any(v is not None for v in key):
            station = self.job.station()
            station.sensor = variant.sensor(station.sensor)
        self._rigs[key] = rig = _CollectionRig(station)
        return rig

    def _mount_error(self, variant: SampleVariant) -> Optional[RigidTransform]:
        if variant.mounting is None:
            return None
        if self._X_tool0_S is None:
            from pbts_drake.station.make_station import MakeKinematics, SensorInFlange

            self._X_tool0_S = SensorInFlange(MakeKinematics(self.station))
        return MountError(self._X_tool0_S, variant.mounting)

    def order(self, indices: Sequence[int]) -> list[int]:
        """``indices`` grouped by sensor variant (each group in index order): the order they are taken in."""
        groups: dict[tuple, list[int]] = {}
        for index in indices:
            groups.setdefault(self.job.variant(index).sensor_key, []).append(index)
        return [index for group in groups.values() for index in group]

    def take_one(self, index: int) -> Result:
        """Sample ``index`` on the station of its sensor variant."""
        variant = self.job.variant(index)
        return TakeSample(self._rig(variant), self.job, self.station, self.frames, index, variant,
                          self._mount_error(variant))

    def take(self, indices: Sequence[int]) -> list[Result]:
        """The samples ``indices``, in that order (taken grouped by sensor variant)."""
        results = {index: self.take_one(index) for index in self.order(indices)}
        return [results[index] for index in indices]

    def close(self) -> None:
        for rig in self._rigs.values():
            rig.close()
        self._rigs.clear()


def Chunks(indices: Sequence[int], workers: int) -> list[range]:
    """``indices`` (consecutive) cut into about four chunks per worker, at most :data:`MAX_CHUNK`."""
    n = len(indices)
    size = max(1, min(MAX_CHUNK, math.ceil(n / (4 * workers))))
    first = indices[0] if n else 0
    return [range(first + i, first + min(i + size, n)) for i in range(0, n, size)]


def _one_line(error: Exception) -> str:
    """An error as one line of a message: its type and its text (an array's line breaks folded)."""
    return f"{type(error).__name__}: {' '.join(str(error).split())}"


def _worker_main(job: CollectJob, connection) -> None:
    """A local worker process: takes the chunks it is sent, sending each sample as it is taken
    (``("sample", result)``), until it is sent None; an error is sent as ``("failed", index,
    text)`` (index None: the station could not be made) and ends it. SIGINT is ignored (from the
    start, see :func:`_start_workers`): Ctrl-C is the parent's to handle."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    SetComputeThreads(torch_threads=None)
    index = None
    try:
        taker = SampleTaker(job)
    except Exception as e:
        try:
            connection.send(("failed", None, _one_line(e)))
        except OSError:  # the parent has gone
            pass
        return
    try:
        while True:
            try:
                chunk = connection.recv()
            except EOFError:  # the parent has gone
                return
            if chunk is None:
                return
            for index in taker.order(chunk):
                connection.send(("sample", taker.take_one(index)))
    except (BrokenPipeError, ConnectionResetError):  # the parent has gone
        return
    except Exception as e:
        try:
            connection.send(("failed", index, _one_line(e)))
        except OSError:  # the parent has gone
            pass
    finally:
        taker.close()


class _Worker:
    """A local worker process, its end of the pipe and the chunk it is taking."""

    def __init__(self, number: int, process, connection):
        self.number, self.process, self.connection = number, process, connection
        self.chunk: Optional[range] = None
        self.left = 0  # samples of the chunk still to come

    @property
    def name(self) -> str:
        return f"collection worker {self.number} (pid {self.process.pid})"

    def doing(self) -> str:
        if self.chunk is None:
            return "between chunks"
        taken = len(self.chunk) - self.left
        return (f"while taking samples {self.chunk.start}-{self.chunk.stop - 1}"
                + (f" ({taken} of them taken)" if taken else ""))

    def death(self) -> str:
        """How the process ended, for a message (waits a moment for it to be reaped)."""
        self.process.join(timeout=1.0)
        code = self.process.exitcode
        if code is None:
            return "closed its pipe"
        if code < 0:
            try:
                return f"was killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"was killed by signal {-code}"
        return f"exited with status {code}"


def _start_workers(job: CollectJob, count: int) -> list[_Worker]:
    """``count`` spawned worker processes that ignore SIGINT from their first instruction, so that a
    terminal's Ctrl-C (sent to the whole process group) never interrupts one mid-import, with a
    traceback. They are started while SIGINT is ignored here, which a new Python keeps (it installs
    its KeyboardInterrupt handler only over the default disposition); SIGINT is blocked in this
    thread meanwhile, so that a Ctrl-C in those milliseconds is mostly kept pending for the
    handler restored afterwards (one taken by another thread of this process is lost: a second
    Ctrl-C then stops the collection as a first one)."""
    context = multiprocessing.get_context("spawn")
    workers = []
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    handler = None
    if threading.current_thread() is threading.main_thread():
        handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        for number in range(count):
            parent_end, child_end = context.Pipe()
            process = context.Process(target=_worker_main, args=(job, child_end), daemon=True,
                                      name=f"pbts-collect-worker-{number}")
            workers.append(_Worker(number, process, parent_end))
            process.start()
            child_end.close()
    except BaseException:
        _stop_workers(workers, graceful=False)
        raise
    finally:
        if handler is not None:
            signal.signal(signal.SIGINT, handler)
        if signal.SIGINT not in blocked:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    return workers


def _stop_workers(workers: Sequence[_Worker], graceful: bool) -> None:
    """Ends the workers: ``graceful`` (all taken), they are asked to close their stations first;
    else (a stop, a failure) they are terminated at once."""
    for worker in workers:
        if graceful and worker.process.is_alive():
            try:
                worker.connection.send(None)
            except OSError:
                pass
    for worker in workers:
        if graceful:
            worker.process.join(timeout=JOIN_S)
        if worker.process.is_alive():
            worker.process.terminate()
    for worker in workers:
        worker.process.join(timeout=JOIN_S)
        if worker.process.is_alive():
            worker.process.kill()
            worker.process.join()
        worker.connection.close()


def _take_in_processes(job: CollectJob, indices: range, count: int,
                       stop: Optional[StopFlag]) -> Iterator[Result]:
    """The samples of ``indices`` from ``count`` local worker processes, in index order (see the
    module docstring); ends early, with no error, once ``stop.signal`` is set."""
    chunks = collections.deque(Chunks(indices, count))
    workers = _start_workers(job, count)
    logger.info("collecting with %d worker processes (pids %s)", count,
                ", ".join(str(w.process.pid) for w in workers))
    by_connection = {w.connection: w for w in workers}
    by_sentinel = {w.process.sentinel: w for w in workers}
    finished = False

    def stopping() -> bool:
        return stop is not None and stop.signal is not None

    def hand_out(worker: _Worker) -> None:
        worker.chunk, worker.left = None, 0
        if chunks:
            chunk = chunks.popleft()
            try:
                worker.connection.send(chunk)
            except OSError:
                raise WorkerFailed(f"{worker.name} {worker.death()} before it took samples "
                                   f"{chunk.start}-{chunk.stop - 1}") from None
            worker.chunk, worker.left = chunk, len(chunk)

    def receive(worker: _Worker, waiting: dict[int, Result]) -> None:
        try:
            message = worker.connection.recv()
        except (EOFError, OSError):
            raise WorkerFailed(f"{worker.name} {worker.death()} {worker.doing()}") from None
        if message[0] == "failed":
            _, index, error = message
            where = "while starting its station" if index is None else f"on sample {index}"
            raise WorkerFailed(f"{worker.name} failed {where}: {error}")
        result = message[1]
        waiting[result[0]] = result
        worker.left -= 1
        if worker.left == 0:
            hand_out(worker)

    try:
        for worker in workers:
            hand_out(worker)
        waiting: dict[int, Result] = {}
        due = indices.start
        while due < indices.stop:
            while due in waiting:
                yield waiting.pop(due)
                due += 1
            if due >= indices.stop or stopping():
                break
            ready = multiprocessing.connection.wait(list(by_connection) + list(by_sentinel), timeout=POLL_S)
            if stopping():  # a worker that took the signal too is no failure
                break
            for item in ready:
                if item in by_connection:
                    receive(by_connection[item], waiting)
            for item in ready:
                worker = by_sentinel.get(item)
                if worker is not None and not worker.connection.poll():
                    raise WorkerFailed(f"{worker.name} {worker.death()} {worker.doing()}")
        finished = due >= indices.stop
    finally:
        _stop_workers(workers, graceful=finished)


class RayCollector:
    """A Ray actor's body: one worker's stations (``ray.remote`` is applied when Ray is used)."""

    def __init__(self, job: CollectJob):
        self.taker = SampleTaker(job)

    def take(self, indices: range) -> list[Result]:
        return self.taker.take(indices)


def _import_ray():
    try:
        import ray
    except ImportError as e:
        raise ValueError("--ray needs Ray: pip install 'pbts-drake[ray]'") from e
    return ray


#: Ray's single-machine mode: set to 0 before Ray is imported, every Ray server of a local
#: cluster listens on loopback; "1" (the user's choice) opens them to the network.
RAY_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def _import_ray_on_loopback():
    """Ray, with a local cluster's servers kept on loopback unless the user set ``RAY_CLUSTER_ENV``
    (Ray has no authentication: a cluster on every interface lets anyone on the network run code)."""
    os.environ.setdefault(RAY_CLUSTER_ENV, "0")
    return _import_ray()


def _check_ray_on_loopback(ray) -> None:
    """Refuses a local cluster that listens beyond loopback, unless the user asked for it."""
    node = ray.util.get_node_ip_address()
    if ipaddress.ip_address(node).is_loopback:
        return
    if os.environ.get(RAY_CLUSTER_ENV) == "1":
        logger.warning("the local Ray cluster listens on %s, beyond loopback (%s=1): Ray has no authentication",
                       node, RAY_CLUSTER_ENV)
        return
    ray.shutdown()
    raise ValueError(f"--ray local: Ray started on {node}, not loopback (Ray was imported before pbts could keep "
                     f"it on loopback, or {RAY_CLUSTER_ENV} is {os.environ.get(RAY_CLUSTER_ENV)!r}); set "
                     f"{RAY_CLUSTER_ENV}=1 to open it to the network, or start a cluster with `ray start` "
                     "and pass --ray auto")


def TakeSamples(job: CollectJob, indices: range, *, workers: Optional[int] = None,
                ray: Optional[str] = None, stop: Optional[StopFlag] = None) -> Iterator[Result]:
    """The samples ``indices`` in index order, taken in this process (one worker, no Ray), by
    ``workers`` local processes, or by ``workers`` Ray actors (``ray``: ``"local"`` starts a local
    cluster of ``workers`` CPUs, else it is the address of a running cluster, e.g. ``"auto"``;
    ``workers`` defaults to the cluster's CPUs). Closing the generator ends the workers. Local
    processes end it early once ``stop.signal`` is set (the others are stopped between samples by
    the caller); a local worker that dies or raises raises :class:`WorkerFailed`."""
    if ray is not None:
        yield from _take_on_ray(job, indices, workers, ray)
    elif (workers or 1) == 1:
        taker = SampleTaker(job)
        try:
            for index in indices:  # one at a time: a sample taken is kept if a later one fails
                yield from taker.take([index])
        finally:
            taker.close()
    else:
        yield from _take_in_processes(job, indices, min(workers, max(1, len(indices))), stop)


def _take_on_ray(job: CollectJob, indices: range, workers: Optional[int], address: str) -> Iterator[Result]:
    started = False
    if address == "local":
        ray = _import_ray_on_loopback()
    else:
        ray = _import_ray()
    from ray.util import ActorPool

    if not ray.is_initialized():
        if address == "local":
            ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, logging_level=logging.WARNING)
            _check_ray_on_loopback(ray)
        else:
            ray.init(address=address, logging_level=logging.WARNING)
        started = True
    if workers is None:
        workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
    Collector = ray.remote(num_cpus=1)(RayCollector)
    actors = [Collector.remote(job) for _ in range(min(workers, max(1, len(indices))))]
    logger.info("collecting with %d Ray actors", len(actors))
    try:
        pool = ActorPool(actors)
        for results in pool.map(lambda actor, chunk: actor.take.remote(chunk), Chunks(indices, len(actors))):
            yield from results
    finally:
        for actor in actors:
            ray.kill(actor)
        if started:
            ray.shutdown()
