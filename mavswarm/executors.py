"""Where a plan's Monte Carlo chunks run: in this process, a local process pool, or a Dask cluster.

Every executor has the same small interface: :meth:`~Executor.run_unordered`
takes an iterator of ``(key, fn, args)`` tasks, keeps at most ``window`` of
them in flight, and yields ``(key, result)`` as they finish, in any order;
its wait never blocks for long (signals are handled within a fraction of a
second). Used as a context manager it owns its workers: leaving the ``with``
block by an exception (Ctrl-C, SIGTERM, an error) terminates them, so that no
worker outlives the plan.

* :class:`InProcess` — one worker, this process (tests, ``--workers 1``).
* :class:`LocalPool` — a :mod:`multiprocessing` pool of forked processes (the default).
* :class:`DaskExecutor` — a Dask ``distributed`` cluster: an existing scheduler
  (``tcp://HOST:8786``) or a :class:`distributed.LocalCluster` it starts and stops.
  Dask's own machinery does the work: futures, :func:`distributed.as_completed`,
  rescheduling the tasks of a lost worker, retries; the nanny restarts a worker
  process that died. Needs the ``dask`` extra (``pip install 'mavswarm[dask]'``).
"""

from __future__ import annotations

import contextlib
import os
import queue
from typing import Any, Callable, Iterable, Iterator

__all__ = ["Executor", "InProcess", "LocalPool", "DaskExecutor", "make_executor", "executor_for", "ExecutorError"]

Task = tuple[Any, Callable[..., Any], tuple]


class ExecutorError(RuntimeError):
    """The executor cannot be set up (e.g. the Dask scheduler cannot be reached, Dask not installed)."""


class Executor:
    """Interface (see the module docstring)."""

    workers: int = 1
    name: str = "executor"

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()

    def run_unordered(self, tasks: Iterable[Task], window: int) -> Iterator[tuple[Any, Any]]:  # pragma: no cover
        raise NotImplementedError

    def close(self) -> None:
        """Finish normally: release the workers."""

    def terminate(self) -> None:
        """Stop now: no worker outlives this call."""

    def describe(self) -> str:
        return f"{self.workers} {'process' if self.workers == 1 else 'processes'}"


class InProcess(Executor):
    """Run each task in this process, in order."""

    name = "in-process"

    def run_unordered(self, tasks, window):
        for key, fn, args in tasks:
            yield key, fn(*args)

    def describe(self) -> str:
        return "1 process (this one)"


def _pool_worker_init() -> None:
    """Pool workers leave Ctrl-C to the plan (which then terminates them) and die on SIGTERM."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):  # started with both held back (see hold_signals)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})


def hold_signals() -> Callable[[], None]:
    """Hold Ctrl-C and SIGTERM back (POSIX); the returned function lets them through again, and a
    signal that arrived meanwhile is then handled (at that call)."""
    import signal

    if not hasattr(signal, "pthread_sigmask"):
        return lambda: None
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    return lambda: signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def deferred_signals() -> Iterator[None]:
    """Ctrl-C and SIGTERM wait until the block is done, then are handled as they would have been.

    For a few calls that must not be cut in half by the exception a handler raises: ``Client.submit``
    interrupted inside ``Future.__init__`` leaves a half-made Future whose ``__del__`` prints a traceback.
    (Unlike :func:`hold_signals`, this works with other threads about: their mask does not matter.)"""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    sigs = (signal.SIGINT, signal.SIGTERM)
    old = {sig: signal.signal(sig, lambda signum, _frame: caught.append(signum)) for sig in sigs}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        for signum in caught[:1]:  # the first is enough: it ends the work
            handler = old[signum]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), signum)


class LocalPool(Executor):
    """A pool of ``workers`` forked processes (spawned where fork is not available)."""

    name = "local"

    def __init__(self, workers: int, poll_s: float = 0.2) -> None:
        import multiprocessing as mp

        self.workers = workers
        self._poll_s = poll_s
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
        # a signal while the workers start is handled once the pool exists (and can be terminated): held back
        # in this thread (the workers are forked with it blocked until their initializer), and deferred for the
        # process, since another thread (a live view's, pytest-xdist's) may take a process-directed signal and
        # the handler would then raise inside Pool() and orphan the workers already forked
        release = hold_signals()
        self._pool = None
        try:
            with deferred_signals():
                self._pool = ctx.Pool(workers, initializer=_pool_worker_init)
                release()
            # a signal that came meanwhile is raised here, where the pool can be terminated
        except BaseException:
            self.terminate()
            raise
        finally:
            release()

    def run_unordered(self, tasks, window):
        done: queue.SimpleQueue = queue.SimpleQueue()
        it = iter(tasks)
        in_flight = 0
        exhausted = False
        while True:
            while not exhausted and in_flight < window:
                try:
                    key, fn, args = next(it)
                except StopIteration:
                    exhausted = True
                    break
                self._pool.apply_async(fn, args, callback=lambda r, k=key: done.put((k, r, None)),
                                       error_callback=lambda e, k=key: done.put((k, None, e)))
                in_flight += 1
            if in_flight == 0:
                return
            try:
                key, res, err = done.get(timeout=self._poll_s)  # short waits: signals get through
            except queue.Empty:
                continue
            in_flight -= 1
            if err is not None:
                raise err
            yield key, res

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool.join()
            self._pool = None

    def terminate(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()
            self._pool = None


# Dask worker settings for pure-Python CPU-bound tasks: the statistical profiler samples every thread's
# stack every 10 ms and the GIL monitor every 1 ms; each needs the GIL the dry runs hold (together
# ~30 % of a 2-worker LocalCluster's time in bench/plan.py). For a cluster started by hand:
# DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__GIL__ENABLED=False
WORKER_CONFIG = {"distributed.worker.profile.enabled": False,
                 "distributed.admin.system-monitor.gil.enabled": False}



def _probe_scheduler(scheduler: str, timeout_s: float) -> None:
    """Fail at once where nothing listens: Dask's own client retries a refused connection until its timeout
    (10 s of silence before 'cannot reach'); one TCP connect tells a refused port or an unknown host now."""
    import socket
    from urllib.parse import urlsplit

    u = urlsplit(scheduler)
    if u.scheme != "tcp" or not u.hostname or u.port is None:
        return  # another transport: Dask's client says what it finds
    try:
        socket.create_connection((u.hostname, u.port), timeout=timeout_s).close()
    except OSError as exc:
        raise ExecutorError(f"cannot reach the Dask scheduler at {scheduler}: "
                            f"{exc.strerror or exc.__class__.__name__}") from None

class DaskExecutor(Executor):
    """Tasks as Dask futures on a ``distributed`` cluster.

    Parameters
    ----------
    scheduler : str or None
        ``tcp://HOST:8786`` of a running scheduler (its workers must have mavswarm installed), or
        ``None`` / ``"local"`` for a :class:`distributed.LocalCluster` of ``workers`` processes on
        127.0.0.1, one thread each, started here and closed with the executor.
    workers : int, optional
        Worker processes of the local cluster (default: the machine's cores).
    retries : int
        Times a task that raised is tried again. A task whose worker was lost is rescheduled by the
        scheduler on its own (``distributed.scheduler.allowed-failures``); its result is counted once.
    """

    name = "dask"

    def __init__(self, scheduler: str | None = None, workers: int | None = None, retries: int = 2,
                 connect_timeout_s: float = 10.0) -> None:
        try:
            import distributed
        except ImportError as exc:
            raise ExecutorError("the Dask executor needs the dask extra: pip install 'mavswarm[dask]' "
                                f"({exc.name} is not installed)") from None
        self._distributed = distributed
        self._retries = retries
        self._cluster = None
        self._client = None
        import multiprocessing

        self._children_before = {c.pid for c in multiprocessing.active_children()}
        release = hold_signals()  # as for the pool: a signal while the cluster starts waits for it to exist
        try:
            if scheduler in (None, "local"):
                import dask

                n = workers or os.cpu_count() or 1
                with dask.config.set(WORKER_CONFIG):  # passed on to the worker processes by their nannies
                    self._cluster = distributed.LocalCluster(
                        n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                        dashboard_address="127.0.0.1:0", worker_dashboard_address=None, silence_logs=40)
                self._client = distributed.Client(self._cluster, timeout=connect_timeout_s)
                self.address = self._cluster.scheduler_address
            else:
                _probe_scheduler(scheduler, connect_timeout_s)
                try:
                    self._client = distributed.Client(scheduler, timeout=connect_timeout_s)
                except (OSError, TimeoutError) as exc:
                    raise ExecutorError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
                self.address = scheduler
                try:
                    self._client.wait_for_workers(1, timeout=connect_timeout_s)
                except (TimeoutError, OSError):
                    raise ExecutorError(f"the Dask scheduler at {scheduler} has no workers "
                                        f"(start some: dask worker {scheduler} --nthreads 1)") from None
            release()
        except BaseException:
            self.terminate()
            raise
        finally:
            release()
        self.workers = max(1, sum(self._client.nthreads().values()))

    @property
    def client(self):
        return self._client

    def describe(self) -> str:
        where = "a local Dask cluster" if self._cluster is not None else f"the Dask cluster at {self.address}"
        return f"{self.workers} worker threads on {where}"

    def run_unordered(self, tasks, window):
        d = self._distributed
        it = iter(tasks)
        keys: dict[str, Any] = {}
        ac = d.as_completed()
        exhausted = False

        def fill() -> None:
            nonlocal exhausted
            while not exhausted and ac.count() < window:
                try:
                    key, fn, args = next(it)
                except StopIteration:
                    exhausted = True
                    return
                with deferred_signals():  # a Future is made whole, and tracked, or not at all
                    fut = self._client.submit(fn, *args, pure=False, retries=self._retries)
                    keys[fut.key] = key
                    ac.add(fut)

        fill()
        for fut in ac:  # waits in short steps (signals are handled between them)
            res = fut.result()
            key = keys.pop(fut.key)
            fut.release()
            yield key, res
            fill()

    def close(self) -> None:
        self._shutdown()

    def terminate(self) -> None:
        """Stop now. A local cluster's worker processes (children of this one) are killed first: a worker
        busy in a chunk would not hear its nanny's close request before the chunk ends. On a remote
        cluster the plan's pending chunks are released (the client closes) and its workers stay up."""
        import logging

        # what distributed says of the comms this closes on purpose (CommClosedError from its batched
        # sender, with a traceback) is not the user's business: the plan prints its own one line
        logging.getLogger("distributed").setLevel(logging.CRITICAL + 1)
        if self._cluster is not None:
            import multiprocessing

            from distributed.core import Status

            for nanny in list(self._cluster.workers.values()):  # a killed worker is not restarted: its nanny
                nanny.status = Status.closing_gracefully       # closes instead (Nanny._on_worker_exit)
            mine = [c for c in multiprocessing.active_children() if c.pid not in self._children_before]
            for child in mine:
                try:
                    child.kill()
                except (OSError, ValueError):  # already gone
                    pass
            for child in mine:
                child.join(timeout=1.0)  # reaped: no zombie outlives the plan
        self._shutdown(timeout_s=2.0)

    def _shutdown(self, timeout_s: float = 5.0) -> None:
        client, cluster = self._client, self._cluster
        self._client = self._cluster = None
        if cluster is not None:  # first: with its workers gone the client has nothing to wait for
            try:
                cluster.close(timeout=timeout_s)
            except Exception:  # noqa: BLE001 - workers already gone are closed enough
                pass
        if client is not None:
            try:
                client.close(timeout=timeout_s)
            except Exception:  # noqa: BLE001 - a scheduler already gone is closed enough
                pass


def make_executor(workers: int | None = None, scheduler: str | None = None, tasks: int | None = None) -> Executor:
    """The executor a plan asks for: Dask when ``scheduler`` is given (an address or ``"local"``), else a
    local pool of ``workers`` processes (default: the cores; never more than ``tasks``), or this process
    for one worker."""
    if scheduler is not None:
        return DaskExecutor(scheduler, workers)
    n = max(1, min(workers or os.cpu_count() or 1, tasks if tasks else 1 << 30))
    return InProcess() if n == 1 else LocalPool(n)


@contextlib.contextmanager
def executor_for(executor: Executor | None, make: Callable[[], Executor]) -> Iterator[Executor]:
    """The caller's ``executor`` as it is, or one made by ``make()`` for this work alone: closed when the
    work ends, terminated at once when it raises (a signal included)."""
    if executor is not None:
        yield executor
        return
    ex = make()
    try:
        yield ex
    except BaseException:
        ex.terminate()
        raise
    else:
        ex.close()
