"""The one place stages hand independent work (pairs, tiles, frames) to Dask.

`Executor(None)` starts a `LocalCluster` on first use (processes, so numba and
GDAL work in parallel without the GIL); `Executor("tcp://host:port")` joins an
existing scheduler; `Executor("sync")` runs tasks in-process, in order (tests,
debugging, and jobs too small to be worth a cluster).
"""
from __future__ import annotations

import logging
import threading
from typing import Any, Callable, Iterable, Iterator, Sequence

from crossview.config import ExecutorConfig
from crossview.errors import InputError
from crossview.progress import progress

log = logging.getLogger("crossview.executor")

SYNC = "sync"


class Executor:
    def __init__(self, scheduler: str | None = None, cfg: ExecutorConfig | None = None):
        self.scheduler = scheduler
        self.cfg = cfg or ExecutorConfig()
        self._client = None
        self._cluster = None
        self._start_lock = threading.Lock()     # two overlapping stages must not start two clusters

    # -- lifecycle ---------------------------------------------------------
    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    @property
    def is_sync(self) -> bool:
        return self.scheduler == SYNC

    @property
    def client(self):
        """The Dask client, started lazily so stages with one task never pay for a cluster."""
        if self._client is None and not self.is_sync:
            with self._start_lock:
                if self._client is None:
                    self._start()
        return self._client

    def _start(self) -> None:
        import dask
        from dask.distributed import Client, LocalCluster

        # Tasks carry their own inputs (a keyframe and its neighbours' images, a tile's
        # crops) rather than scattered data: a worker that dies takes scattered data
        # with it, while a self-contained task is simply re-run elsewhere. Dask warns
        # about such graphs from 10 MB on (the medium drive's dense step sends 51 MB).
        dask.config.set({"distributed.admin.large-graph-warning-threshold": "2GB"})
        if self.scheduler in (None, "", "local"):
            # Dask makes glibc return freed memory at once (trim threshold 64 KiB); our
            # tasks allocate and drop large arrays all the time, and that setting turned
            # a third of their time into page faults.
            # Setting that threshold also freezes glibc's mmap threshold at 128 KiB (any of
            # these settings turns its dynamic adjustment off), so every image-sized array
            # came fresh from mmap and was faulted in page by page: a 512 x 320 plane-sweep
            # depth map took 1.5 s instead of 0.4 s. Arrays under 32 MiB come from the heap.
            dask.config.set({"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": 1 << 28,
                             "distributed.nanny.pre-spawn-environ.MALLOC_MMAP_THRESHOLD_": 1 << 25})
            self._cluster = LocalCluster(
                n_workers=self.cfg.n_workers,
                threads_per_worker=self.cfg.threads_per_worker,
                memory_limit=self.cfg.memory_limit,
                processes=True,
                dashboard_address=":0",  # a free port: 8787 may be taken by another cluster
                silence_logs=logging.ERROR,
            )
            self._client = Client(self._cluster)
            log.info("local Dask cluster: %d workers", self.cfg.n_workers)
        else:
            try:
                self._client = Client(self.scheduler, timeout="10s")
            except (OSError, TimeoutError) as err:
                raise InputError(f"cannot reach Dask scheduler ({err.__class__.__name__})",
                                 self.scheduler) from None
            log.info("Dask scheduler %s: %d workers", self.scheduler,
                     len(self._client.scheduler_info().get("workers", {})))

    # -- work --------------------------------------------------------------
    def map(self, fn: Callable[..., Any], items: Sequence[Any] | Iterable[Any], *,
            desc: str = "", unit: str = "task", **kwargs: Any) -> list[Any]:
        """`[fn(item, **kwargs) for item in items]`, in order, in parallel, with progress.

        A task raising an exception is an error of the whole map: the first one is
        re-raised here with its own type (an `InputError` stays exit code 2).
        """
        items = list(items)
        if not items:
            return []
        if self.is_sync or len(items) == 1 and self._client is None:
            return [fn(it, **kwargs) for it in progress(items, desc=desc, unit=unit)]

        from dask.distributed import as_completed

        client = self.client
        futures = client.map(fn, items, pure=False, retries=self.cfg.retries,
                             key=[f"{getattr(fn, '__name__', 'task')}-{i}-{id(items)}" for i in range(len(items))],
                             **kwargs)
        index = {f.key: i for i, f in enumerate(futures)}
        results: list[Any] = [None] * len(items)
        try:
            with progress(total=len(items), desc=desc, unit=unit) as bar:
                for fut in as_completed(futures):
                    results[index[fut.key]] = fut.result()
                    bar.update(1)
        finally:
            for f in futures:
                f.release()
        return results

    def imap(self, fn: Callable[..., Any], items: Sequence[Any] | Iterable[Any], *, in_flight: int | None = None,
             desc: str = "", unit: str = "task", **kwargs: Any) -> Iterator[Any]:
        """Results of `fn` over `items`, yielded in order while later items still run.

        At most `in_flight` tasks (default: 2 per worker) are submitted ahead of the
        consumer, so a stream of large results (video frames) stays bounded in memory.
        """
        items = list(items)
        if self.is_sync or not items:
            for it in progress(items, desc=desc, unit=unit):
                yield fn(it, **kwargs)
            return
        client = self.client
        limit = in_flight or max(2, 2 * len(client.scheduler_info().get("workers", {})) or 2)
        pending: list = []
        nxt = 0
        with progress(total=len(items), desc=desc, unit=unit) as bar:
            try:
                while nxt < len(items) or pending:
                    while nxt < len(items) and len(pending) < limit:
                        pending.append(client.submit(fn, items[nxt], pure=False, retries=self.cfg.retries,
                                                     **kwargs))
                        nxt += 1
                    fut = pending.pop(0)
                    yield fut.result()
                    fut.release()
                    bar.update(1)
            finally:
                for f in pending:
                    f.cancel()

    def info(self) -> dict[str, Any]:
        if self.is_sync:
            return {"scheduler": SYNC, "workers": 1}
        if self._client is None:
            return {"scheduler": self.scheduler or "local", "workers": None}
        workers = self._client.scheduler_info().get("workers", {})
        return {"scheduler": self._client.scheduler.address, "workers": len(workers)}
