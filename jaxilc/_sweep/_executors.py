"""Where a sweep's chunks run: in this process, or on a Dask cluster."""

from __future__ import annotations

import warnings


class InProcess:
    """The default executor: every chunk in this process, one after the other."""

    workers = 1

    def check(self) -> None:
        """Nothing to reach."""

    def run(self, fn, shared, tasks):
        """``(index, fn(shared, task))`` for each task, in order."""
        for i, task in enumerate(tasks):
            yield i, fn(shared, task)


class DaskExecutor:
    """Chunks on a Dask cluster: ``client`` is a ``dask.distributed.Client`` or a scheduler
    address (``"tcp://host:8786"``). The shared part of the sweep (policies, plants) is sent
    to every worker once; chunks go out as workers free up and come back in any order.

    Run one worker per machine with one thread (``dask worker ADDRESS --nthreads 1``, or
    ``LocalCluster(n_workers=1, threads_per_worker=1)``): XLA already uses all of a
    process's cores for one chunk, and several chunks at once in one process contend for
    them. Workers need jaxilc and the code of the plants and models (import them from an
    installed package, or let cloudpickle carry functions defined in the driver)."""

    def __init__(self, client, timeout: float = 10.0):
        self._client, self._timeout = client, timeout
        self.workers = 1

    def check(self) -> None:
        """Connect (for an address) and count the workers; ``ValueError`` if unreachable."""
        try:
            from dask.distributed import Client
        except ImportError as err:
            raise ValueError("executor: DaskExecutor needs dask.distributed (pip install 'dask[distributed]')") from err
        if isinstance(self._client, str):
            try:
                self._client = Client(self._client, timeout=self._timeout)
            except (OSError, TimeoutError) as err:
                raise ValueError(f"executor: cannot reach the Dask scheduler at {self._client}: {err}") from err
        if not isinstance(self._client, Client) or self._client.status != "running":
            raise ValueError("executor: DaskExecutor needs a running dask.distributed.Client or an address")
        try:
            try:
                workers = self._client.scheduler_info(n_workers=-1)["workers"]
            except TypeError:  # dask.distributed before 2025 lists every worker anyway
                workers = self._client.scheduler_info()["workers"]
        except (OSError, TimeoutError) as err:
            raise ValueError(f"executor: the Dask scheduler does not answer: {err}") from err
        if not workers:
            raise ValueError("executor: the Dask cluster has no workers")
        threads = {w.get("nthreads", 1) for w in workers.values()}
        if max(threads) > 1:
            warnings.warn(f"executor: Dask workers with {max(threads)} threads run chunks at once, which contend "
                          "for XLA's threads: one thread per worker keeps the cores busy", stacklevel=3)
        self.workers = len(workers)

    def run(self, fn, shared, tasks):
        """``(index, result)`` as chunks finish, in any order."""
        from dask.distributed import as_completed

        shared = self._client.scatter(shared, broadcast=True, hash=False)
        futures = {self._client.submit(fn, shared, task, pure=False): i for i, task in enumerate(tasks)}
        try:
            for future in as_completed(futures):
                yield futures[future], future.result()
        finally:  # a failed chunk or an interrupted driver: stop the rest
            self._client.cancel(list(futures))
