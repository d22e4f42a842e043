"""Where a corpus run's per-clip tasks execute: this process, a process pool, or Ray.

An executor maps a picklable function over a lazy stream of tasks, keeping at most
``workers`` in flight, and yields ``(task, outcome)`` as each finishes, in any order;
``outcome`` is the result or the exception the task raised. The stream is pulled only
when a worker is free, so a corpus run claims a clip just before it starts on it, and a
killed run holds no more than ``workers`` claims.

Executors are found by name in the ``executors`` registry (``local``, ``process``, ``ray``,
or a plugin through the ``skytrace.executors`` entry point).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from typing import Any, Protocol, TypeVar

from skytrace.types import SkytraceError

log = logging.getLogger(__name__)

T = TypeVar("T")
_WORKER_DIED = "a worker process died while labelling this clip"
Outcome = Any  # the task's result, or the BaseException it raised


class Executor(Protocol):
    name: str
    workers: int

    def map_unordered(
        self, fn: Callable[[T], Any], tasks: Iterator[T]
    ) -> Iterator[tuple[T, Outcome]]: ...

    def close(self) -> None: ...


def _single_threaded_libraries() -> None:
    """One thread per worker for OpenCV and BLAS: the workers already fill the cores, and
    oversubscribed thread pools made 2 workers on 2 cores slower than 1."""
    from skytrace.io.video import DECODE_THREADS_ENV

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", DECODE_THREADS_ENV):
        os.environ.setdefault(var, "1")
    try:
        import cv2

        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover - cv2 is a dependency
        pass


def _top_up(
    running: dict[Any, T], source: Iterator[T], workers: int, submit: Callable[[T], Any]
) -> bool:
    """Submit tasks from ``source`` until ``workers`` are in flight or it is exhausted (it
    is pulled only here, when a worker is free). False when nothing is left to wait for."""
    while len(running) < workers:
        task = next(source, None)
        if task is None:
            break
        running[submit(task)] = task
    return bool(running)


class LocalExecutor:
    """Tasks one after another in this process (the default; easiest to debug)."""

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        if workers not in (None, 1):
            raise SkytraceError("--executor local runs one task at a time; use --executor process")
        self.workers = 1

    def map_unordered(
        self, fn: Callable[[T], Any], tasks: Iterator[T]
    ) -> Iterator[tuple[T, Outcome]]:
        for task in tasks:
            try:
                yield task, fn(task)
            except Exception as exc:
                yield task, exc

    def close(self) -> None:
        pass


class ProcessExecutor:
    """A pool of ``workers`` processes on this machine (spawned: no inherited threads)."""

    name = "process"

    def __init__(self, workers: int | None = None) -> None:
        import concurrent.futures
        import multiprocessing

        self.workers = workers or os.cpu_count() or 1
        self._new_pool = lambda: concurrent.futures.ProcessPoolExecutor(
            self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_single_threaded_libraries,
        )
        self._pool = self._new_pool()

    def map_unordered(
        self, fn: Callable[[T], Any], tasks: Iterator[T]
    ) -> Iterator[tuple[T, Outcome]]:
        import concurrent.futures as cf
        from concurrent.futures.process import BrokenProcessPool

        running: dict[cf.Future[Any], T] = {}
        source = iter(tasks)
        while _top_up(running, source, self.workers, lambda t: self._pool.submit(fn, t)):
            done, _ = cf.wait(running, return_when=cf.FIRST_COMPLETED)
            broken = False
            for future in done:
                task = running.pop(future)
                exc = future.exception()
                if isinstance(exc, BrokenProcessPool):
                    # A worker died (a crash in native code, the OOM killer): every task in
                    # flight is lost with it. They fail with this reason; the run goes on
                    # in a fresh pool.
                    broken = True
                    exc = SkytraceError(_WORKER_DIED)
                yield task, exc if exc is not None else future.result()
            if broken:
                for future, task in list(running.items()):
                    running.pop(future)
                    yield task, SkytraceError(_WORKER_DIED)
                self._pool.shutdown(cancel_futures=True)
                self._pool = self._new_pool()

    def close(self) -> None:
        self._pool.shutdown(cancel_futures=True)


class RayExecutor:
    """Ray tasks (``num_cpus=1`` each) on a cluster (``address``) or a local instance.

    If Ray is already initialised in this process, that instance is used and left
    running; otherwise one is started (``address`` None: a local instance with
    ``workers`` CPUs) and shut down by :meth:`close`.
    """

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        from skytrace.io.video import DECODE_THREADS_ENV

        try:
            import ray
        except ImportError:
            raise SkytraceError("--executor ray needs Ray: pip install 'skytrace[ray]'") from None
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            try:
                ray.init(
                    address=address,
                    num_cpus=None if address else (workers or os.cpu_count()),
                    include_dashboard=False,
                    log_to_driver=False,
                    runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", DECODE_THREADS_ENV: "1"}},
                )
            except ConnectionError as exc:
                raise SkytraceError(f"--address {address}: no Ray cluster there ({exc})") from None
        self.workers = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))

    def map_unordered(
        self, fn: Callable[[T], Any], tasks: Iterator[T]
    ) -> Iterator[tuple[T, Outcome]]:
        ray = self._ray
        remote = ray.remote(num_cpus=1, max_retries=0)(_in_ray_worker(fn))
        running: dict[Any, T] = {}
        source = iter(tasks)
        while _top_up(running, source, self.workers, remote.remote):
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                task = running.pop(ref)
                try:
                    yield task, ray.get(ref)
                except ray.exceptions.RayTaskError as exc:
                    yield task, exc.as_instanceof_cause()
                except Exception as exc:  # a worker died, or the object was lost
                    yield task, exc

    def serve_classifier(
        self, name: str, options: tuple[tuple[str, Any], ...], num_gpus: float | None
    ) -> Any:
        """One actor holding classifier ``name`` for every task (:mod:`skytrace.run.serving`)."""
        from skytrace.run.serving import start_server

        if num_gpus is None:
            num_gpus = 1.0 if self._ray.cluster_resources().get("GPU", 0) >= 1 else 0.0
        log.info("serving classifier %s from one actor (%g GPU)", name, num_gpus)
        return start_server(name, options, num_gpus=num_gpus)

    def close(self) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()


def _in_ray_worker(fn: Callable[[T], Any]) -> Callable[[T], Any]:
    def run(task: T) -> Any:
        _single_threaded_libraries()
        return fn(task)

    run.__name__ = getattr(fn, "__name__", "task")
    return run


def make_executor(name: str, workers: int | None = None, address: str | None = None) -> Executor:
    """The executor called ``name`` (``address``: an existing Ray cluster, Ray only)."""
    from skytrace import registry

    if address and name != "ray":
        raise SkytraceError("--address names a Ray cluster; use it with --executor ray")
    if workers is not None and workers < 1:
        raise SkytraceError(f"--workers must be at least 1, got {workers}")
    kwargs: dict[str, Any] = {"workers": workers}
    if address:
        kwargs["address"] = address
    executor: Executor = registry.create("executors", name, **kwargs)
    return executor
