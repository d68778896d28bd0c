"""One way for every campaign to fan its tasks out: here (serial), in a local pool of
spawned processes (``--workers N``, as before), or as Ray tasks on a cluster (``--ray
auto|ADDRESS``).

A campaign hands :meth:`Executor.map_unordered` a module-level function, its items, one
label per item (which episode or target it is: a failure names it) and an optional
per-process initializer (run once in every process that runs tasks: here, in each pool
process, in each Ray worker). Results come back as ``(position, result)`` in the order
they finish; the campaign writes its checkpoint as they arrive and assembles its output
in item order, so the result does not depend on the executor: every task is seeded by
the campaign's seed and its own index, never by the process or the order it ran in.

Ray is an optional extra (``pip install 'g1reach[ray]'``): it is imported only when a
campaign is asked to run on Ray. ``auto`` connects to the cluster Ray itself finds
(``RAY_ADDRESS``, else the cluster ``ray start --head`` started on this machine);
``HOST:PORT`` to the head node's GCS address. A driver already connected (``ray.init``
called earlier in this process) is used as it is. Worker output is not forwarded to the
driver (``log_to_driver=False``): the campaign's own progress bar is the output; a task
that fails raises :class:`CampaignTaskError` naming its item.
"""

from __future__ import annotations

import logging
import multiprocessing
import traceback
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

#: ``--ray auto``: the cluster Ray finds by itself (``ray.init(address="auto")``, Ray's own term).
RAY_AUTO = "auto"
#: The start method of the local pool [-] (spawn: a fresh interpreter per worker, no forked
#: MuJoCo/Pinocchio state; the pools this module replaces used it).
POOL_START_METHOD = "spawn"
#: CPUs one Ray task reserves [-] (a task is one single-threaded episode chunk or solve).
RAY_TASK_CPUS = 1


class CampaignTaskError(RuntimeError):
    """A campaign's task failed. Attributes: ``campaign`` (its name), ``task`` (the item's
    label, e.g. ``"target 12"``), ``position`` (the item's index in the campaign's list),
    ``error_type`` and ``error_message`` (the task's exception), ``remote_traceback`` (the
    worker's traceback text; None when it ran here and is chained as ``__cause__``)."""

    def __init__(self, campaign: str, task: str, position: int, error_type: str, error_message: str,
                 remote_traceback: str | None = None) -> None:
        self.campaign, self.task, self.position = campaign, task, position
        self.error_type, self.error_message, self.remote_traceback = error_type, error_message, remote_traceback
        tail = f"\n--- the task's traceback ---\n{remote_traceback}" if remote_traceback else ""
        super().__init__(f"{campaign}: {task} failed: {error_type}: {error_message}{tail}")


class RayNotInstalled(ImportError):
    """``--ray`` was given but ``ray`` does not import. Attributes: ``address`` (as asked),
    ``reason`` (the import error)."""

    def __init__(self, address: str, reason: str) -> None:
        self.address, self.reason = address, reason
        super().__init__(f"--ray {address}: Ray is not installed ({reason}); install the optional extra: "
                         f"pip install 'g1reach[ray]' (ray==2.61.0)")


class RayConnectError(ConnectionError):
    """No Ray cluster at ``address``. Attributes: ``address``, ``reason`` (Ray's message)."""

    def __init__(self, address: str, reason: str) -> None:
        self.address, self.reason = address, reason
        hint = ("start one on this machine with `ray start --head` (or set RAY_ADDRESS)" if address == RAY_AUTO
                else "give the head node's address as `ray start --head` printed it (HOST:PORT)")
        super().__init__(f"--ray {address}: could not connect to a Ray cluster ({reason}); {hint}")


class WorkersInvalid(ValueError):
    """``workers`` below 1. Attribute: ``workers``."""

    def __init__(self, workers: int) -> None:
        self.workers = workers
        super().__init__(f"workers must be >= 1, got {workers}")


class Executor(Protocol):
    """Where a campaign's tasks run. Used as a context manager (``with make_executor(...) as ex``)."""

    name: str

    @property
    def parallelism(self) -> int:
        """Tasks that can run at once [-] (for the campaign's chunk size; never its results)."""

    def map_unordered(self, campaign: str, fn: Callable[[Any], Any], items: Sequence, labels: Sequence[str],
                      initializer: Callable | None = None, initargs: tuple = ()) -> Iterator[tuple[int, Any]]:
        """``(position, fn(items[position]))`` for every item, as they finish."""

    def __enter__(self) -> "Executor": ...

    def __exit__(self, *exc) -> None: ...


def _check(items: Sequence, labels: Sequence[str]) -> None:
    if len(items) != len(labels):
        raise ValueError(f"{len(items)} items but {len(labels)} labels")


class SerialExecutor:
    """Every task here, one after another (``--workers 1``)."""

    name = "serial"
    parallelism = 1

    def __enter__(self) -> "SerialExecutor":
        return self

    def __exit__(self, *exc) -> None:
        return None

    def map_unordered(self, campaign, fn, items, labels, initializer=None, initargs=()):
        _check(items, labels)
        if not items:
            return
        if initializer is not None:
            initializer(*initargs)
        for i, item in enumerate(items):
            try:
                result = fn(item)
            except Exception as exc:
                raise CampaignTaskError(campaign, labels[i], i, type(exc).__name__, str(exc)) from exc
            yield i, result


def _pool_call(args: tuple) -> tuple[int, bool, Any]:
    """In a pool process: (position, ok, result or (type, message, traceback))."""
    fn, i, item = args
    try:
        return i, True, fn(item)
    except Exception as exc:
        return i, False, (type(exc).__name__, str(exc), traceback.format_exc())


class ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes on this machine (``--workers N``), terminated
    when the campaign stops consuming (Ctrl-C, an error): its checkpoint keeps what finished."""

    name = "process_pool"

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise WorkersInvalid(workers)
        self.workers = workers

    @property
    def parallelism(self) -> int:
        return self.workers

    def __enter__(self) -> "ProcessPoolExecutor":
        return self

    def __exit__(self, *exc) -> None:
        return None

    def map_unordered(self, campaign, fn, items, labels, initializer=None, initargs=()):
        _check(items, labels)
        if not items:
            return
        pool = multiprocessing.get_context(POOL_START_METHOD).Pool(self.workers, initializer=initializer,
                                                                  initargs=initargs)
        try:
            for i, ok, result in pool.imap_unordered(_pool_call, [(fn, i, item) for i, item in enumerate(items)]):
                if not ok:
                    raise CampaignTaskError(campaign, labels[i], i, *result)
                yield i, result
        finally:
            pool.terminate()
            pool.join()


#: Initializer tokens already run in this process (a Ray worker runs many tasks).
_INITIALISED: set[str] = set()


def _ray_call(fn, initializer, initargs, token: str, item):
    """In a Ray worker: the campaign's initializer once per process and token, then the task."""
    if initializer is not None and token not in _INITIALISED:
        initializer(*initargs)
        _INITIALISED.add(token)
    return fn(item)


def import_ray(address: str):
    """``ray``, or :class:`RayNotInstalled` naming the extra."""
    try:
        import ray
    except ImportError as exc:
        raise RayNotInstalled(address, str(exc)) from exc
    return ray


class RayExecutor:
    """Ray tasks on the cluster at ``address`` (``auto`` or ``HOST:PORT``). Connects on enter
    (unless this process is connected already) and disconnects on exit if it connected."""

    name = "ray"

    def __init__(self, address: str) -> None:
        self.address = address
        self.ray = import_ray(address)
        self._connected_here = False

    def __enter__(self) -> "RayExecutor":
        ray = self.ray
        if not ray.is_initialized():
            try:
                ray.init(address=self.address, log_to_driver=False, logging_level=logging.WARNING)
            except ConnectionError as exc:
                raise RayConnectError(self.address, str(exc)) from exc
            self._connected_here = True
        return self

    def __exit__(self, *exc) -> None:
        if self._connected_here:
            self.ray.shutdown()
            self._connected_here = False

    @property
    def parallelism(self) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)))

    def map_unordered(self, campaign, fn, items, labels, initializer=None, initargs=()):
        _check(items, labels)
        if not items:
            return
        ray = self.ray
        remote = ray.remote(num_cpus=RAY_TASK_CPUS)(_ray_call)
        token = uuid.uuid4().hex
        fn_ref, init_ref, args_ref = ray.put(fn), ray.put(initializer), ray.put(initargs)
        pending = {remote.remote(fn_ref, init_ref, args_ref, token, item): i for i, item in enumerate(items)}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    i = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        cause = getattr(exc, "cause", None) or exc
                        remote_tb = getattr(exc, "traceback_str", None) or str(exc)  # the worker's traceback
                        raise CampaignTaskError(campaign, labels[i], i, type(cause).__name__, str(cause),
                                                remote_tb) from None
                    except ray.exceptions.RayError as exc:  # the worker died, the task was cancelled, ...
                        raise CampaignTaskError(campaign, labels[i], i, type(exc).__name__, str(exc)) from None
                    yield i, result
        finally:
            for ref in pending:
                ray.cancel(ref)


def make_executor(workers: int = 1, ray_address: str | None = None) -> Executor:
    """Ray tasks when ``ray_address`` is given, else a pool of ``workers`` processes, else
    (``workers`` 1) here."""
    if ray_address is not None:
        return RayExecutor(ray_address)
    if workers < 1:
        raise WorkersInvalid(workers)
    return SerialExecutor() if workers == 1 else ProcessPoolExecutor(workers)


def ordered(results: Iterator[tuple[int, Any]], n: int) -> list:
    """The results of :meth:`Executor.map_unordered` in item order (all ``n`` of them)."""
    out: list = [None] * n
    for i, r in results:
        out[i] = r
    return out
