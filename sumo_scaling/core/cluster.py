"""Work on a Dask cluster (dask.distributed): a running scheduler, or local worker processes;
and the local default without one, forked processes (:func:`forked_map`).

``address`` is ``tcp://HOST:PORT`` of a scheduler started with ``dask scheduler`` (workers with
``dask worker tcp://HOST:PORT``), or ``local:N`` for N worker processes on this machine. Without
an address the caller keeps its own local default; dask is not imported then.
"""

from __future__ import annotations

import itertools
import multiprocessing as mp
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any

from .errors import InputError

#: Seconds to reach a scheduler before giving up.
CONNECT_TIMEOUT_S = 20
#: Seconds a running scheduler may take to have its first worker.
WORKERS_TIMEOUT_S = 60
#: The dask setting by which a nanny gives its worker glibc's ``MALLOC_TRIM_THRESHOLD_``, which
#: local workers go without: it turns off glibc's adaptive mmap threshold, so that every large
#: numpy temporary is mapped and faulted in anew, and fits ran 1.2-1.3x slower (README).
GLIBC_TRIM_KEY = "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_"
#: Times an item lost with its worker is sent to the cluster again.
LOST_ITEM_RESENDS = 3


def check_address(address: str) -> str:
    """``address`` if it is ``tcp://HOST:PORT``, ``HOST:PORT`` or ``local:N``; else InputError."""
    if address.startswith("local:"):
        n = address.removeprefix("local:")
        if not (n.isdigit() and int(n) >= 1):
            raise InputError(f"cluster address {address!r}: local:N needs N >= 1 workers")
    elif ":" not in address:
        raise InputError(f"cluster address {address!r}: use tcp://HOST:PORT or local:N")
    return address


@contextmanager
def connect(address: str) -> Iterator[Any]:
    """A ``distributed.Client`` for ``address``, closed (with its local cluster) afterwards."""
    try:
        import dask
        import distributed
    except ImportError:
        raise InputError(
            f"--cluster {address} needs dask.distributed: pip install 'sumo-scaling[cluster]'"
        ) from None
    check_address(address)
    cluster, target = None, address
    if address.startswith("local:"):
        with dask.config.set({GLIBC_TRIM_KEY: None}):
            cluster = target = distributed.LocalCluster(
                n_workers=int(address.removeprefix("local:")),
                threads_per_worker=1,
                processes=True,
                dashboard_address=":0",
            )
    try:
        client = distributed.Client(target, timeout=f"{CONNECT_TIMEOUT_S}s")
    except (OSError, TimeoutError) as exc:
        if cluster is not None:
            cluster.close()
        raise InputError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    if cluster is None:
        _wait_for_a_worker(client, address)
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def _wait_for_a_worker(client: Any, address: str) -> None:
    """Return once the scheduler has a worker; InputError (client closed) if none comes within
    :data:`WORKERS_TIMEOUT_S`."""
    try:
        client.wait_for_workers(1, timeout=WORKERS_TIMEOUT_S)
    except TimeoutError:
        client.close()
        raise InputError(
            f"the Dask scheduler at {address} has no workers after {WORKERS_TIMEOUT_S} s:"
            f" start them with 'dask worker {address}'"
        ) from None


def worker_threads(client: Any) -> int:
    """The threads of the cluster's workers, at least 1: how many tasks run at once."""
    return max(1, sum(client.nthreads().values()))


def map_tasks(
    client: Any,
    fn: Callable,
    items: Iterable,
    shared: dict[str, Any],
    per_thread: int | None = None,
    load: Callable | None = None,
) -> Iterator[tuple[int, Any]]:
    """``fn(data, **shared)`` for every item on the cluster, its data the item itself or
    ``load(item)``, made right before it is sent; as ``(index, result)`` in the order they
    finish. ``shared`` is sent to every worker once, each item's data straight to the worker
    that runs it (scattered, outside the task graph), and not held here once sent. With
    ``per_thread``, at most that many items per worker thread are out at a time, taken from
    ``items`` as others finish, the threads counted anew each time (workers that join later get
    work). A task whose worker dies is rerun by Dask; one that the cluster cancels (its data died
    with the worker) is sent again, up to :data:`LOST_ITEM_RESENDS` times, with the shared values
    that died too; one that cannot be run ends in InputError."""
    import distributed

    sent = {k: scattered(client, v, broadcast=True) for k, v in shared.items()}
    source = enumerate(items)
    out: dict[str, tuple[int, Any, int]] = {}  # task key: index, item, resends
    running = distributed.as_completed()

    def send(i: int, item: Any, resends: int = 0) -> None:
        data = scattered(client, item if load is None else load(item))
        future = client.submit(fn, data, pure=False, **sent)
        out[future.key] = i, item, resends
        running.add(future)

    def top_up() -> None:
        n = None if per_thread is None else max(0, per_thread * worker_threads(client) - len(out))
        for i, item in itertools.islice(source, n):
            send(i, item)

    top_up()
    try:
        for future in running:
            i, item, resends = out.pop(future.key)
            try:
                result = future.result()
            except distributed.client.FutureCancelledError:
                # the scheduler cancels a task whose data died with its worker, often before
                # this client learns that the data is lost
                if resends >= LOST_ITEM_RESENDS:
                    raise
                sent.update(_lost_shared_sent_again(client, shared, sent))
                send(i, item, resends + 1)
                continue
            yield i, result
            top_up()
    except distributed.client.FutureCancelledError as exc:
        raise InputError(f"the Dask cluster cancelled a task: {exc}") from None
    except distributed.scheduler.KilledWorker as exc:
        raise InputError(f"Dask workers died running a task: {exc}") from None


def _lost_shared_sent_again(client: Any, shared: dict[str, Any], sent: dict[str, Any]) -> dict:
    """The shared values that no worker holds any more (all their workers died), sent again."""
    held = client.who_has()  # of all keys: a lost future's own query raises
    return {
        k: scattered(client, shared[k], broadcast=True)
        for k, future in sent.items()
        if not held.get(future.key)
    }


def scattered(client: Any, item: Any, broadcast: bool = False) -> Any:
    """``item`` scattered to a worker (or to all), tried again while workers die under it."""
    for attempt in range(LOST_ITEM_RESENDS + 1):
        try:
            # unhashed: a second scatter of the same data must not share a released one's key
            return client.scatter(item, broadcast=broadcast, hash=False)
        except OSError as exc:  # the worker chosen died: its connection closed
            if attempt == LOST_ITEM_RESENDS:
                raise InputError(f"cannot send a task to the Dask workers: {exc}") from None
            time.sleep(1.0)


_FORKED: list[Callable] = []  # the functions of running forked_maps, inherited by their workers


def forked_map(
    fn: Callable, items: Iterable, workers: int, ahead: int | None = None
) -> Iterator[Any]:
    """``fn(item)`` for every item, in the items' order: in ``workers`` forked processes, which
    inherit ``fn`` and all it holds (only the items and the results travel), at most ``ahead``
    items out at a time (None: all); with one worker, here. Items whose process died are run
    again (:class:`_ForkedPool`)."""
    if workers <= 1:
        yield from map(fn, items)
        return
    with _ForkedPool.open(fn, workers) as pool:
        out: deque = deque()
        for item in items:
            out.append(pool.submit(item))
            if ahead is not None and len(out) >= ahead:
                yield pool.result(out.popleft())
        while out:
            yield pool.result(out.popleft())


def forked_as_completed(
    fn: Callable, items: Iterable, workers: int, ahead: int
) -> Iterator[tuple[int, Any]]:
    """``(index, fn(item))`` for every item, in the order they finish: as :func:`forked_map`,
    with ``ahead`` items out at a time."""
    if workers <= 1:
        yield from enumerate(map(fn, items))
        return
    source = enumerate(items)
    with _ForkedPool.open(fn, workers) as pool:
        pending = {pool.submit(item): i for i, item in itertools.islice(source, ahead)}
        while pending:
            done = pool.first_done(list(pending))
            yield pending.pop(done), pool.result(done)
            for i, item in itertools.islice(source, 1):
                pending[pool.submit(item)] = i


class _Task:
    """An item sent to a :class:`_ForkedPool` and its future there (replaced when resent)."""

    def __init__(self, item: Any, future: Future):
        self.item, self.future = item, future


class _ForkedPool:
    """Forked processes running ``fn``: when one dies (a crash in a native library, the
    out-of-memory killer), the pool is started again and every unfinished item is sent again,
    up to :data:`LOST_ITEM_RESENDS` times in all; then InputError."""

    def __init__(self, at: int, workers: int):
        self.at, self.workers, self.restarts = at, workers, 0
        self.tasks: dict[_Task, None] = {}  # unfinished, in the order sent
        self.pool = self._start()

    @classmethod
    @contextmanager
    def open(cls, fn: Callable, workers: int) -> Iterator[_ForkedPool]:
        _FORKED.append(fn)
        pool = cls(len(_FORKED) - 1, workers)
        try:
            yield pool
        finally:
            pool.pool.shutdown(cancel_futures=True)
            _FORKED.pop()

    def _start(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, mp.get_context("fork"))

    def submit(self, item: Any) -> _Task:
        task = _Task(item, self.pool.submit(_call_forked, self.at, item))
        self.tasks[task] = None
        return task

    def result(self, task: _Task) -> Any:
        while True:
            try:
                out = task.future.result()
            except BrokenProcessPool:
                self._restart()
                continue
            del self.tasks[task]
            return out

    def first_done(self, tasks: list[_Task]) -> _Task:
        done, _ = wait([t.future for t in tasks], return_when=FIRST_COMPLETED)
        return next(t for t in tasks if t.future in done)

    def _restart(self) -> None:
        if self.restarts >= LOST_ITEM_RESENDS:
            raise InputError(
                f"local worker processes died {self.restarts + 1} times; the run stopped"
            )
        self.restarts += 1
        self.pool.shutdown(cancel_futures=True)
        self.pool = self._start()
        for task in self.tasks:
            if not (task.future.done() and task.future.exception() is None):
                task.future = self.pool.submit(_call_forked, self.at, task.item)


def _call_forked(at: int, item: Any) -> Any:
    return _FORKED[at](item)
