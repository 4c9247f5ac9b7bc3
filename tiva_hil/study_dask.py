"""The study's tasks on a dask.distributed cluster: a local one on this machine (``--jobs N``)
or an existing one (``--scheduler ADDRESS``), through the same code.

:func:`open_client` starts the local cluster (N worker processes of one thread each, its
scheduler, nannies and workers on 127.0.0.1, no dashboard unless asked for, and then on
127.0.0.1 too) or connects to the named scheduler. :func:`map_unordered` runs a top-level function
on every item, a bounded number of tasks in flight (the client's memory does not grow with the
population), and yields each result as it arrives: the caller writes it to disk and drops it.

A worker that dies takes its running task with it; the scheduler gives that task to another
worker. When the scheduler gives up on a task (``KilledWorker``: it was running on
``distributed.scheduler.allowed-failures`` + 1 workers that died) or loses it (its future
cancelled, a closed connection), the task is submitted again, at most ``attempts`` times in
all; an exception raised by the function itself is not retried (the same patient would raise
again) and reaches the caller as it was raised.

:class:`Warmup` is a worker plugin: it calls a function once in each worker process when the
worker joins (now or later, a restarted worker included), e.g. to build or load the compiled NLP
solvers before the first task.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import uuid
from collections.abc import Callable, Hashable, Iterable, Iterator
from typing import Any

from distributed import Client, Future, LocalCluster, WorkerPlugin, as_completed
from distributed.client import FutureCancelledError
from distributed.comm.core import CommClosedError
from distributed.scheduler import KilledWorker

from protocols.errors import TivaHilError

#: How long a connection to a named scheduler may take, in s.
CONNECT_TIMEOUT_S = 30.0
#: The host every server of a local cluster binds.
LOCAL_HOST = "127.0.0.1"
_SCHEMES = ("tcp://", "tls://", "ws://", "wss://", "ucx://", "inproc://")
#: What a task lost with its worker (or with the scheduler's record of it) raises.
_LOST = (KilledWorker, FutureCancelledError, CommClosedError)


class ClusterError(TivaHilError, RuntimeError):
    """A cluster that cannot be reached, or a task lost more often than allowed."""


class Warmup(WorkerPlugin):
    """Call ``function(*args)`` once in every worker process, when it joins the cluster."""

    def __init__(self, name: str, function: Callable[..., object], *args: object) -> None:
        self.name = name
        self._function = function
        self._args = args

    def setup(self, worker: Any) -> None:
        self._function(*self._args)


def check_scheduler_address(address: str) -> str:
    """``address`` if it names a protocol and a host and port, else a :class:`ClusterError`."""
    scheme = next((s for s in _SCHEMES if address.startswith(s)), None)
    rest = address[len(scheme) :] if scheme else ""
    if scheme is None or (scheme != "inproc://" and ":" not in rest.rstrip("/")):
        raise ClusterError(
            f"scheduler: expected an address PROTOCOL://HOST:PORT (protocol one of "
            f"{', '.join(s[:-3] for s in _SCHEMES)}), got {address!r}"
        )
    return address


@contextlib.contextmanager
def open_client(
    jobs: int | None,
    scheduler: str | None,
    *,
    dashboard: bool = False,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> Iterator[Client]:
    """A client of the named scheduler, or of a local cluster of ``jobs`` worker processes
    (one thread each, every server on 127.0.0.1 at a free port; the dashboard's pages only when
    ``dashboard``), closed (the local cluster shut down) on leaving."""
    if scheduler is not None:
        check_scheduler_address(scheduler)
        try:
            client = Client(scheduler, timeout=connect_timeout_s, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ClusterError(
                f"scheduler: cannot connect to {scheduler} within {connect_timeout_s:g} s "
                f"({type(exc).__name__})"
            ) from None
        with client:
            yield client
        return
    if jobs is None or jobs < 1:
        raise ClusterError(f"jobs: a local cluster needs >= 1 worker, got {jobs!r}")
    cluster = LocalCluster(
        n_workers=jobs,
        threads_per_worker=1,
        processes=True,
        host=LOCAL_HOST,
        protocol="tcp://",
        # the scheduler's HTTP server (health and metrics; the dashboard's pages only when
        # asked for) at a free port of 127.0.0.1, not at dask's fixed default :8787
        dashboard_address=f"{LOCAL_HOST}:0",
        scheduler_kwargs={"dashboard": dashboard},
        worker_dashboard_address=None,  # the workers' HTTP servers: on their host, 127.0.0.1
        silence_logs=logging.ERROR,
    )
    with cluster, Client(cluster, set_as_default=False) as client:
        yield client


def map_unordered(
    client: Client,
    function: Callable[..., Any],
    items: Iterable[tuple[Hashable, tuple[Any, ...]]],
    *,
    window: int,
    attempts: int = 3,
    key_prefix: str = "task",
) -> Iterator[tuple[Hashable, Any]]:
    """``(name, function(*args))`` for every ``(name, args)`` of ``items``, in the order they
    finish; at most ``window`` tasks submitted and not yet yielded. A task lost with its worker
    is submitted again (module docstring), at most ``attempts`` times in all."""
    if window < 1:
        raise ClusterError(f"window: must be >= 1, got {window}")
    pending = iter(items)
    running: dict[Future, tuple[Hashable, tuple[Any, ...], int]] = {}
    done = as_completed(loop=client.loop)
    serial = itertools.count()
    token = uuid.uuid4().hex[:12]  # another client's study on the same scheduler has other keys

    def submit(name: Hashable, args: tuple[Any, ...], attempt: int) -> None:
        key = f"{key_prefix}-{token}-{name}-{attempt}-{next(serial)}"
        future = client.submit(function, *args, key=key, pure=False)
        running[future] = (name, args, attempt)
        done.add(future)

    def refill() -> None:
        while len(running) < window:
            item = next(pending, None)
            if item is None:
                return
            submit(item[0], item[1], 1)

    try:
        refill()
        while running:
            future = next(done)
            name, args, attempt = running.pop(future)
            try:
                result = future.result()
            except _LOST as exc:
                if attempt >= attempts:
                    raise ClusterError(
                        f"attempts: task {name} was lost {attempt} times (limit {attempts}), "
                        f"last with {type(exc).__name__}: {exc}"
                    ) from exc
                submit(name, args, attempt + 1)
                continue
            finally:
                future.release()
            refill()
            yield name, result
    finally:
        if running:
            client.cancel(list(running), force=True)
