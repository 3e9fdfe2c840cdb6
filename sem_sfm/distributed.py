"""Matching on a Ray cluster (``--executor ray``): Ray actors match chunks of pairs, the driver writes them.

:func:`run_on_ray` is called by :func:`sem_sfm.match.run_match` only when ``MatchConfig.executor == "ray"``; it
knows nothing of SEM: it is given the worker class (:class:`sem_sfm.match.PairMatcher`) and its arguments, so this
module imports no pipeline stage (imports point down, ``tests/test_imports.py``).

- Each actor builds ONE worker (SEM loaded once, on the CPU, or on one GPU: ``num_gpus=1`` when the cluster has
  GPUs and the device is not ``cpu``) and matches chunks of consecutive pairs of :func:`sem_sfm.match.pair_orders`
  (each image's pairs together, so the actor's encoding cache hits). A chunk returns its finished per-pair results
  (``name0, name1, keypoints0, keypoints1, scores``) to the driver.
- The driver hands every chunk's results to ``write`` as they arrive: it is the only writer of
  ``matches_raw.h5`` (resume and the config-keyed cache are those of the in-process run).
- A chunk whose actor died (killed, out of memory, node lost: ``RayActorError``) goes back to the queue and a new
  actor replaces the dead one, at most ``2 * workers + 2`` times in a run. An error inside the worker (a bad image)
  stops the run, as in-process.
- ``address``: join a running cluster (``ray start --head`` on one machine, ``ray start --address HEAD:PORT`` on the
  others); the workers read the images (and masks) from the same path as the driver, which must be visible to every
  node (a shared file system). ``""``: a local cluster of ``num_workers`` CPUs is started and shut down at the end.
  When Ray is already initialised in this process (a test, a notebook) that session is used and left running.
"""

from __future__ import annotations

import logging
import os
from typing import Callable, Sequence

from .errors import SemSfmError

logger = logging.getLogger(__name__)

#: for tests only: called by the driver as ``AFTER_RESULT(pool)`` after each chunk's results are written
#: (``pool.actors``, ``pool.pids``, ``pool.in_flight``: the running cluster's actors, as they are)
AFTER_RESULT: Callable | None = None

INSTALL_HINT = "--executor ray needs Ray: pip install -e '.[ray]' (or pip install 'ray>=2.50,<3')"


def import_ray():
    try:
        import ray
    except ImportError:
        raise SemSfmError(INSTALL_HINT) from None
    return ray


class _Worker:
    """The body of a Ray actor: one ``factory(*args)`` (a :class:`sem_sfm.match.PairMatcher`) for its lifetime."""

    def __init__(self, factory, args, threads: int):
        if threads > 0:  # Ray sets OMP_NUM_THREADS to the actor's CPUs; torch follows it unless told otherwise
            import torch

            torch.set_num_threads(threads)
        self.worker, self.error = None, None
        try:
            self.worker = factory(*args)
        except SemSfmError as e:  # a bad checkpoint, no CUDA: reported by info(), raised by the driver
            self.error = str(e)

    def info(self) -> tuple[int, str, str]:
        import ray

        if self.error is not None:
            raise SemSfmError(self.error)
        return os.getpid(), str(getattr(self.worker, "device", "")), ray.get_runtime_context().get_node_id()

    def run(self, chunk):
        return self.worker.match_chunk(chunk)


def chunk_pairs(pairs: Sequence, workers: int, max_chunk: int = 32) -> list[list]:
    """``pairs`` (in :func:`pair_orders` order) cut into consecutive chunks: about three per worker, at most
    ``max_chunk`` pairs each (a dead actor loses one chunk's work)."""
    n = len(pairs)
    size = max(1, min(max_chunk, -(-n // max(1, 3 * workers))))
    return [list(pairs[i : i + size]) for i in range(0, n, size)]


def _start(ray, actor) -> tuple[int, str, str]:
    """``actor.info()`` once it has started; its constructor's error (a bad checkpoint, no CUDA) as SemSfmError."""
    try:
        return ray.get(actor.info.remote())
    except ray.exceptions.RayTaskError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, SemSfmError):
            raise SemSfmError(str(cause)) from None
        raise SemSfmError(f"match (ray): a Ray worker could not start SEM: {cause or e}") from None
    except ray.exceptions.RayActorError as e:
        cause = getattr(e, "cause", None) or getattr(e, "creation_task_error", None)
        cause = getattr(cause, "cause", cause)
        if isinstance(cause, SemSfmError):
            raise cause from None
        raise SemSfmError(f"match (ray): a Ray worker could not start SEM: {cause or e}") from None


class _Pool:
    def __init__(self, ray, actor_cls, make_args, workers: int):
        self.ray, self.actor_cls, self.make_args = ray, actor_cls, make_args
        self.actors: dict[int, object] = {}
        self.pids: dict[int, int] = {}
        self.devices: dict[int, str] = {}
        self.nodes: dict[int, str] = {}
        self.in_flight: dict = {}  # ObjectRef -> (actor slot, chunk)
        self.replacements = 0
        self.max_replacements = 2 * workers + 2
        for i in range(workers):
            self.actors[i] = actor_cls.remote(*make_args)
        for i, a in list(self.actors.items()):  # wait until every actor has loaded SEM
            self.pids[i], self.devices[i], self.nodes[i] = _start(ray, a)
        logger.info("match (ray): %d workers on %d node(s), device %s", workers, len(set(self.nodes.values())),
                    ",".join(sorted(set(self.devices.values()))))

    def replace(self, slot: int) -> None:
        self.replacements += 1
        if self.replacements > self.max_replacements:
            raise SemSfmError(f"match (ray): {self.replacements} Ray workers died in this run; giving up "
                              "(the pairs finished so far are kept: re-run to resume)")
        logger.warning("match (ray): worker %d (pid %s) died; its chunk goes to a new worker", slot,
                       self.pids.get(slot))
        try:
            self.ray.kill(self.actors[slot], no_restart=True)
        except Exception:  # noqa: BLE001 - already gone
            pass
        a = self.actor_cls.remote(*self.make_args)
        self.actors[slot] = a
        self.pids[slot], self.devices[slot], self.nodes[slot] = _start(self.ray, a)

    def close(self) -> None:
        for a in self.actors.values():
            try:
                self.ray.kill(a, no_restart=True)
            except Exception:  # noqa: BLE001
                pass


def run_on_ray(factory, args: tuple, pairs: Sequence, write: Callable, num_workers: int = 0, address: str = "",
               want_gpu: bool = True, merge: Callable | None = None, threads: int = 0) -> tuple[str, dict]:
    """Match ``pairs`` on Ray actors, each running ``factory(*args).match_chunk(chunk) -> (results, stats)``;
    ``write(results)`` is called in the driver for every finished chunk. Returns ``(device, merge(stats of every
    actor))``; see the module docstring."""
    ray = import_ray()
    started = False
    if not ray.is_initialized():
        os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
        kw = dict(include_dashboard=False, logging_level=logging.WARNING, log_to_driver=True)
        if address:
            ray.init(address=address, **kw)
        else:
            ray.init(num_cpus=num_workers or os.cpu_count() or 1, **kw)
        started = True
    pool = None
    try:
        res = ray.cluster_resources()
        gpus = int(res.get("GPU", 0)) if want_gpu else 0
        workers = num_workers or (gpus or max(1, int(res.get("CPU", 1))))
        workers = max(1, min(workers, len(pairs)))
        actor_cls = ray.remote(num_cpus=1, num_gpus=1 if gpus else 0, max_restarts=0)(_Worker)
        chunks = chunk_pairs(pairs, workers)
        logger.info("match (ray): %d pairs in %d chunks on %d workers%s", len(pairs), len(chunks), workers,
                    " (one GPU each)" if gpus else "")
        pool = _Pool(ray, actor_cls, (factory, args, threads), workers)
        queue = list(reversed(chunks))
        stats: dict[int, dict] = {}  # last stats of each actor (its counters are cumulative)
        done_stats: list[dict] = []  # of the actors that died (their last reported stats)
        idle = list(pool.actors)

        def submit():
            while queue and idle:
                slot = idle.pop(0)
                chunk = queue.pop()
                pool.in_flight[pool.actors[slot].run.remote(chunk)] = (slot, chunk)

        submit()
        while pool.in_flight:
            ready, _ = ray.wait(list(pool.in_flight), num_returns=1)
            ref = ready[0]
            slot, chunk = pool.in_flight.pop(ref)
            try:
                results, st = ray.get(ref)
            except ray.exceptions.RayActorError:
                if slot in stats:
                    done_stats.append(stats.pop(slot))
                queue.append(chunk)
                pool.replace(slot)
                idle.append(slot)
                submit()
                continue
            except ray.exceptions.RayTaskError as e:
                cause = e.cause if getattr(e, "cause", None) is not None else e
                if isinstance(cause, SemSfmError):
                    raise cause from None
                raise SemSfmError(f"match (ray): a worker failed: {cause!r}") from None
            stats[slot] = st
            write(results)
            idle.append(slot)
            submit()
            if AFTER_RESULT is not None:
                AFTER_RESULT(pool)
        parts = done_stats + list(stats.values())
        devices = sorted(set(pool.devices.values()))
        return ",".join(devices), (merge(parts) if merge else {"parts": parts})
    finally:
        if pool is not None:
            pool.close()
        if started:
            ray.shutdown()
