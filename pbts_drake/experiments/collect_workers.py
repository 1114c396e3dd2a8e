"""Where ``pbts collect`` takes its samples: in-process, in local worker processes, or on Ray actors.

Every sample is a function of (seed, index) alone (a simulated station starts each from its initial
state), so the indices can be split any way. They are cut into chunks; a local pool
(``multiprocessing`` with the ``spawn`` start method: forking a process that has rendered can
deadlock) or a Ray ``ActorPool`` hands the chunks to workers that each hold their own station(s),
and gives the results back in index order, which the caller writes. Within a chunk a worker takes
the samples grouped by sensor variant (a randomised collection: one station per variant, kept for
later chunks), and returns them in index order.
"""

from __future__ import annotations

import collections
import logging
import math
import multiprocessing
import os
import signal
from typing import Iterator, Optional, Sequence

from pydrake.math import RigidTransform

from pbts_drake.experiments.collect import CollectJob, TakeSample, _Station
from pbts_drake.experiments.randomisation import MountError, SampleVariant

logger = logging.getLogger(__name__)

#: The most samples in one chunk: small enough for an even spread and a smooth progress bar, large
#: enough that a randomised chunk holds several samples of each variant.
MAX_CHUNK = 50
#: The most stations a worker keeps (one per sensor variant; each holds a renderer and a plant).
MAX_STATIONS = 24

Result = tuple[int, bytes, list[str]]


class SampleTaker:
    """One worker's share of a collection: its stations (one per sensor variant) and the procedure."""

    def __init__(self, job: CollectJob):
        self.job = job
        self.station = job.station()
        self.frames = job.feature_frames(self.station)
        self._rigs: "collections.OrderedDict[tuple, _Station]" = collections.OrderedDict()
        self._X_tool0_S: Optional[RigidTransform] = None

    def _rig(self, variant: SampleVariant) -> _Station:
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
        self._rigs[key] = rig = _Station(station)
        return rig

    def _mount_error(self, variant: SampleVariant) -> Optional[RigidTransform]:
        if variant.mounting is None:
            return None
        if self._X_tool0_S is None:
            from pbts_drake.station import MakeKinematics, SensorInFlange

            self._X_tool0_S = SensorInFlange(MakeKinematics(self.station))
        return MountError(self._X_tool0_S, variant.mounting)

    def take(self, indices: Sequence[int]) -> list[Result]:
        """The samples ``indices``, in that order (taken grouped by sensor variant)."""
        variants = {index: self.job.variant(index) for index in indices}
        groups: dict[tuple, list[int]] = {}
        for index in indices:
            groups.setdefault(variants[index].sensor_key, []).append(index)
        results = {}
        for group in groups.values():
            rig = self._rig(variants[group[0]])
            for index in group:
                variant = variants[index]
                results[index] = TakeSample(rig, self.job, self.station, self.frames, index, variant,
                                            self._mount_error(variant))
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


_TAKER: Optional[SampleTaker] = None


def _init_worker(job: CollectJob) -> None:
    """A pool process: Ctrl-C is the parent's to handle (it stops between samples and ends the pool)."""
    global _TAKER
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _TAKER = SampleTaker(job)


def _take_chunk(indices: range) -> list[Result]:
    return _TAKER.take(indices)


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


def TakeSamples(job: CollectJob, indices: range, *, workers: Optional[int] = None,
                ray: Optional[str] = None) -> Iterator[Result]:
    """The samples ``indices`` in index order, taken in this process (one worker, no Ray), by
    ``workers`` local processes, or by ``workers`` Ray actors (``ray``: ``"local"`` starts a local
    cluster of ``workers`` CPUs, else it is the address of a running cluster, e.g. ``"auto"``;
    ``workers`` defaults to the cluster's CPUs). Closing the generator ends the workers."""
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
        workers = min(workers, max(1, len(indices)))
        context = multiprocessing.get_context("spawn")
        logger.info("collecting with %d worker processes", workers)
        with context.Pool(workers, initializer=_init_worker, initargs=(job,)) as pool:  # exit: terminate
            for results in pool.imap(_take_chunk, Chunks(indices, workers)):
                yield from results


def _take_on_ray(job: CollectJob, indices: range, workers: Optional[int], address: str) -> Iterator[Result]:
    ray = _import_ray()
    from ray.util import ActorPool

    started = False
    if not ray.is_initialized():
        if address == "local":
            ray.init(num_cpus=workers or os.cpu_count(), include_dashboard=False, logging_level=logging.WARNING)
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
