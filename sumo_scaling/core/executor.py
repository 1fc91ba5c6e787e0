"""Where independent tasks run: in this process, in forked local processes, or on a Dask
cluster (:mod:`.cluster`). Placement, fitting, writing and the fleet sweep all hand their tasks
to one :class:`Executor`, and get the same results wherever they ran."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import partial
from typing import Any

from .cluster import connect, forked_as_completed, forked_map, map_tasks


@dataclass(frozen=True)
class Executor:
    """``client``: a ``distributed.Client`` (tasks on its cluster), else ``workers`` forked
    processes (1: this process); ``progress``: whether the work shows progress on stderr."""

    workers: int = 1
    client: Any = None
    progress: bool = False

    @classmethod
    @contextmanager
    def open(cls, cluster: str = "", jobs: int = 1, progress: bool = False) -> Iterator[Executor]:
        """An executor on the Dask cluster at ``cluster`` (see :func:`.cluster.connect`), closed
        afterwards; without one, ``jobs`` local processes (0: one per core)."""
        if cluster:
            with connect(cluster) as client:
                yield cls(1, client, progress)
        else:
            yield cls(jobs or os.cpu_count() or 1, None, progress)

    @property
    def on_cluster(self) -> bool:
        return self.client is not None

    def local(self, workers: int | None = None) -> Executor:
        """The same progress in local processes (``workers``; None: as many as this one)."""
        return Executor(self.workers if workers is None else workers, None, self.progress)

    def as_completed(
        self,
        fn: Callable,
        items: Iterable,
        shared: dict[str, Any],
        ahead: int,
        load: Callable | None = None,
    ) -> Iterator[tuple[int, Any]]:
        """``(index, fn(data, **shared))`` for every item, in the order they finish; ``data``
        is the item or ``load(item)``, made where the task runs (here: in its process) or just
        before it is sent; ``ahead`` items per worker (thread) out at a time."""
        if self.client is not None:
            yield from map_tasks(self.client, fn, items, shared, per_thread=ahead, load=load)
            return
        run = partial(_call, fn=fn, shared=shared, load=load)
        yield from forked_as_completed(run, items, self.workers, ahead=ahead * self.workers)

    def map(
        self, fn: Callable, items: Iterable, shared: dict[str, Any], ahead: int | None = None
    ) -> Iterator[Any]:
        """``fn(item, **shared)`` for every item, in the items' order; ``ahead`` items per
        worker (thread) out at a time (None: all)."""
        if self.client is not None:
            done = dict(map_tasks(self.client, fn, items, shared, per_thread=ahead))
            yield from (done.pop(i) for i in range(len(done)))
            return
        run = partial(_call, fn=fn, shared=shared, load=None)
        yield from forked_map(
            run, items, self.workers, None if ahead is None else ahead * self.workers
        )


def _call(item: Any, fn: Callable, shared: dict[str, Any], load: Callable | None) -> Any:
    return fn(item if load is None else load(item), **shared)
