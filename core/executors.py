"""Where the embarrassingly parallel work runs: a ``concurrent.futures.Executor`` and a keyed map.

:func:`make_executor` gives a local process pool (no scheduler: the embedded default) or, for
``scheduler="tcp://HOST:PORT"`` (or the environment variable :data:`SCHEDULER_ENV`), an
executor on an existing Dask distributed cluster. ``core`` has no hard Dask import: it is
imported inside :func:`make_executor`, only when a scheduler is asked for.

:func:`run_keyed` runs ``fn`` over a mapping ``{key: args}`` on such an executor, with a tqdm
bar fed by ``as_completed``, and returns ``{key: result}``: the results are keyed by task,
never by completion order, so a run on a cluster gives the same result as a local run.
Every task runs with single-threaded BLAS (the processes are the parallelism, and one BLAS
thread makes a task's numbers independent of where it ran).
"""

from __future__ import annotations

import copy
import os
import re
from collections.abc import Callable, Hashable, Mapping
from concurrent.futures import Executor, Future, ProcessPoolExecutor, as_completed
from typing import Any, TypeVar

from shapespace.core.errors import InvalidInputError

SCHEDULER_ENV = "SHAPESPACE_SCHEDULER"
_ADDRESS = re.compile(r"^(tcp|tls)://[^\s/:]+(:\d{1,5})?$")

K = TypeVar("K", bound=Hashable)
R = TypeVar("R")


def resolve_scheduler(scheduler: str | None = None) -> str | None:
    """The scheduler address to use: ``scheduler``, else ``$SHAPESPACE_SCHEDULER``, else None.

    An empty string means "no scheduler" (so ``--scheduler ''`` overrides the variable).
    ``InvalidInputError`` for anything but ``tcp://HOST[:PORT]`` / ``tls://HOST[:PORT]``.
    """
    value = scheduler if scheduler is not None else os.environ.get(SCHEDULER_ENV)
    if value is None or not value.strip():
        return None
    value = value.strip()
    if not _ADDRESS.match(value):
        raise InvalidInputError(
            f"scheduler {value!r}: expected tcp://HOST:PORT (a Dask distributed scheduler)"
        )
    return value


class ClusterExecutor(Executor):
    """A Dask ``Client.get_executor()`` that owns its client (closed on :meth:`shutdown`).

    ``scatter`` sends one value to every worker once; the returned handle can be passed to
    :meth:`submit` in place of the value (Dask resolves it on the worker).
    """

    def __init__(self, client: Any) -> None:
        self.client = client
        # pure=False: no hashing of the (large) array arguments to build task keys
        self._inner = client.get_executor(pure=False)

    def submit(self, fn: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future:
        return self._inner.submit(fn, *args, **kwargs)

    def scatter(self, value: Any) -> Any:
        return self.client.scatter(value, broadcast=True, hash=False)

    @property
    def workers(self) -> int:
        """Worker threads on the cluster now (its capacity for concurrent tasks)."""
        info = self.client.scheduler_info()
        return sum(int(w.get("nthreads", 1)) for w in info.get("workers", {}).values())

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        try:
            self._inner.shutdown(wait=wait and not cancel_futures)
        finally:
            self.client.close()


def make_executor(
    scheduler: str | None = None, workers: int | None = None, *, timeout: float = 10.0
) -> Executor:
    """A local process pool of ``workers`` processes (``None``: ``os.cpu_count()``) when no
    scheduler is given (argument or ``$SHAPESPACE_SCHEDULER``), else a :class:`ClusterExecutor`
    on the Dask scheduler at that address (``workers`` is then the cluster's business and
    ignored). ``InvalidInputError`` for a bad address or a scheduler that does not answer
    within ``timeout`` seconds."""
    address = resolve_scheduler(scheduler)
    if address is None:
        n = int(workers) if workers is not None else (os.cpu_count() or 1)
        if n < 1:
            raise InvalidInputError("workers must be at least 1")
        return ProcessPoolExecutor(max_workers=n, initializer=single_threaded_blas)
    try:
        from distributed import Client
    except ImportError:  # pragma: no cover - dask is a main dependency
        raise InvalidInputError(
            f"scheduler {address}: needs dask[distributed] (pip install 'dask[distributed]')"
        ) from None
    try:
        client = Client(address, timeout=timeout, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise InvalidInputError(f"scheduler {address}: cannot connect ({exc})") from None
    return ClusterExecutor(client)


def single_threaded_blas() -> None:
    """Limit BLAS to one thread in this process.

    With several worker processes each running multi-threaded BLAS, a 2-core machine
    oversubscribes and busy-waits (measured: the 10-instance drill trained in 32.9 s with
    2 workers x 2 BLAS threads, 2.3 s with 2 x 1). Also the same BLAS path for every task,
    wherever it runs.
    """
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1, user_api="blas")


def _call(fn: Callable[..., R], shared: Any, has_shared: bool, args: tuple) -> R:
    """One task on a worker: single-threaded BLAS, then ``fn([shared,] *args)`` on copies.

    The copies own fresh, aligned memory: Dask hands over arrays as views into its receive
    buffers at any byte offset (measured: 42, 47 and 63 mod 64), and unaligned data takes
    other numpy/BLAS paths, which changed a CPD energy in its last bit against the local pool
    (whose unpickled arrays are fresh allocations). Copying makes both the same.
    """
    single_threaded_blas()
    args = copy.deepcopy(args)
    return fn(copy.deepcopy(shared), *args) if has_shared else fn(*args)


_NOTHING = object()


def run_keyed(
    fn: Callable[..., R],
    tasks: Mapping[K, tuple],
    *,
    executor: Executor | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    shared: Any = _NOTHING,
    desc: str = "",
    unit: str = "task",
    progress: bool = True,
) -> dict[K, R]:
    """``{key: fn(*args)}`` for ``tasks = {key: args}``, run on ``executor``.

    Without an ``executor``, one is made with :func:`make_executor` (``scheduler``,
    ``workers`` capped at the task count) and shut down at the end. ``shared``: a value every
    task needs, passed as ``fn``'s first argument; sent once per worker on a cluster (scatter)
    instead of with every task. ``fn`` must be importable at top level of a module (worker
    processes import it). The first task that raises cancels the others and is re-raised.
    """
    from tqdm import tqdm

    if not tasks:
        return {}
    own = executor is None
    if own:
        n = workers if workers is not None else (os.cpu_count() or 1)
        executor = make_executor(scheduler, max(1, min(int(n), len(tasks))))
    assert executor is not None
    out: dict[K, R] = {}
    bar = tqdm(total=len(tasks), desc=desc, unit=unit, disable=not progress, leave=False)
    futures: dict[Future, K] = {}
    try:
        has_shared = shared is not _NOTHING
        ref = None
        if has_shared:
            scatter = getattr(executor, "scatter", None)
            ref = scatter(shared) if callable(scatter) else shared
        for key, args in tasks.items():
            futures[executor.submit(_call, fn, ref, has_shared, tuple(args))] = key
        for fut in as_completed(futures):
            out[futures[fut]] = fut.result()
            bar.update()
    except BaseException:
        for fut in futures:
            fut.cancel()
        raise
    finally:
        bar.close()
        if own:
            executor.shutdown(wait=True, cancel_futures=True)
    return {key: out[key] for key in tasks}  # in task order, whatever the completion order
