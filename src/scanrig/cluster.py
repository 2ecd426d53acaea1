"""Many independent tasks on a Dask cluster: a LocalCluster of worker processes by
default, or the cluster at a scheduler address (the same code path for both). Used by
`scanrig synth` and `scanrig batch`.
"""
from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Callable, Iterable, Iterator

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
# threads in each worker process (OpenMP, BLAS): the processes are the
# parallelism, and rig() on 2 threads is no faster than on 1 (0.734 against 0.720 s a
# scan, benchmarks/batch.py's body), while a second thread per worker fights the others
WORKER_THREADS = 1


def limit_threads(threads: int = WORKER_THREADS) -> None:
    """This process's BLAS and OpenMP thread pools (numpy's, scipy's) to `threads`,
    from now on (the environment variables act only on pools not yet started)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(threads)


@contextlib.contextmanager
def dask_client(workers: int = 2, scheduler: str | None = None, setup: Callable[[], None] | None = None):
    """A connected `distributed.Client`, closed (with its LocalCluster) on exit.

    workers: local worker processes when no scheduler address is given; setup: run once
    in every worker process (now and in workers that join or restart later), e.g. to
    load the models.
    """
    import dask
    from dask.distributed import Client, LocalCluster

    cluster, settings = None, contextlib.ExitStack()
    if scheduler is None:
        # Settings the nannies give the workers they start: WORKER_THREADS, and not two
        # of Dask's defaults, which made each scan 1.7x slower (measured on rig()): its
        # sampling profiler (the GIL every 10 ms) and MALLOC_TRIM_THRESHOLD_=64k
        # (memory handed back to the OS after every big array).
        settings.enter_context(dask.config.set({
            # a task whose worker dies is tried once more, then reported (a scan that kills
            # every worker it lands on must not take the whole cluster down in turn)
            "distributed.scheduler.allowed-failures": 1,
            "distributed.worker.profile.enabled": False,
            "distributed.nanny.pre-spawn-environ": {name: WORKER_THREADS for name in THREAD_VARIABLES}}))
        with warnings.catch_warnings():  # "port 8787 is in use" is no concern of ours
            warnings.simplefilter("ignore", UserWarning)
            cluster = LocalCluster(n_workers=max(1, workers), threads_per_worker=1, processes=True,
                                   dashboard_address=None, silence_logs=logging.ERROR)
    try:
        client = Client(scheduler or cluster, timeout=10)
    except OSError as error:
        if cluster is not None:
            cluster.close()
        settings.close()
        raise ConnectionError(f"cannot reach the Dask scheduler at {scheduler} ({error})") from None
    try:
        if setup is not None:
            client.register_plugin(_setup_plugin(setup), name="scanrig-setup")
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
        settings.close()


def _setup_plugin(function):
    """A Dask worker plugin that runs `function` once in each worker as it starts."""
    from dask.distributed import WorkerPlugin

    class Setup(WorkerPlugin):
        def setup(self, worker):
            function()

    return Setup()


def map_unordered(client, function: Callable, items: Iterable, *args) -> Iterator[tuple[object, object, Exception | None]]:
    """Run `function(item, *args)` for every item on the cluster and yield
    (item, result, None) or (item, None, error) as each finishes, in finishing order.
    A task whose worker dies is retried once on another (Dask's allowed-failures, set
    for a local cluster; a running scheduler keeps its own), then reported as failed;
    one failure never stops the others."""
    from dask.distributed import as_completed

    items = list(items)
    futures = [client.submit(function, item, *args, pure=False) for item in items]
    item_of = {future.key: item for future, item in zip(futures, items)}
    try:
        for future in as_completed(futures):
            try:
                yield item_of[future.key], future.result(), None
            except Exception as error:
                yield item_of[future.key], None, error
    finally:  # on Ctrl-C or an early stop, nothing is left queued on the cluster
        client.cancel([f for f in futures if not f.done()])
