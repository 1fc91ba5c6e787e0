"""Work on a Dask cluster (dask.distributed): a running scheduler, or local worker processes.

``address`` is ``tcp://HOST:PORT`` of a scheduler started with ``dask scheduler`` (workers with
``dask worker tcp://HOST:PORT``), or ``local:N`` for N worker processes on this machine. Without
an address the caller keeps its own local default; nothing here is imported then.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

from .errors import InputError

#: Seconds to reach a scheduler before giving up.
CONNECT_TIMEOUT_S = 20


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
        import distributed
    except ImportError:
        raise InputError(
            f"--cluster {address} needs dask.distributed: pip install 'sumo-scaling[cluster]'"
        ) from None
    check_address(address)
    cluster, target = None, address
    if address.startswith("local:"):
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
    try:
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def map_tasks(
    client: Any,
    fn: Callable,
    items: Iterable,
    shared: dict[str, Any],
    window: int | None = None,
) -> Iterator[tuple[int, Any]]:
    """``fn(item, **shared)`` for every item on the cluster, as ``(index, result)`` in the order
    they finish; ``shared`` is sent to every worker once. With ``window``, at most that many
    items are out at a time, taken from ``items`` as others finish. A task whose worker dies is
    rerun by Dask; one that cannot be run ends in InputError."""
    import distributed

    # unhashed: a second scatter of the same data must not share the key of a released first one
    sent = {k: client.scatter(v, broadcast=True, hash=False) for k, v in shared.items()}
    source = enumerate(items)
    index: dict[str, int] = {}
    running = distributed.as_completed()

    def submit(n: int | None) -> None:
        for i, item in itertools.islice(source, n):
            future = client.submit(fn, item, pure=False, **sent)
            index[future.key] = i
            running.add(future)

    submit(window)
    try:
        for future in running:
            yield index[future.key], future.result()
            if window is not None:
                submit(1)
    except distributed.client.FutureCancelledError as exc:
        raise InputError(f"the Dask cluster cancelled a task: {exc}") from None
    except distributed.scheduler.KilledWorker as exc:
        raise InputError(f"Dask workers died running a task: {exc}") from None
