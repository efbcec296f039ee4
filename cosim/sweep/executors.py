"""Where the cases of a sweep run: local worker processes or a Dask distributed cluster.

An executor runs one module-level function over a list of picklable tasks and yields each
outcome as it completes, as ``(position, outcome)``: ``position`` is the task's index in the list
and ``outcome`` the function's return value, or the exception that ended the task (a worker that
died included).  Nothing else in the toolchain knows which executor runs.

- :class:`LocalProcessExecutor` -- a ``concurrent.futures.ProcessPoolExecutor`` of ``N`` spawned
  processes (the default, ``cosim sweep --workers N``).
- :class:`DaskExecutor` -- a ``distributed.Client`` on a running scheduler
  (``--dask tcp://host:8786``) or on a ``LocalCluster`` that it starts on the loopback interface
  and stops again (``--dask local:N``).

The function must be importable at module level (``package.module.function``): the workers are
separate processes that unpickle it by name.  Heavy imports (dask) happen only when an executor
is made.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Protocol, runtime_checkable

from cosim.errors import UserError

__all__ = [
    "CaseExecutor", "DASK_CONNECT_TIMEOUT_S", "DaskExecutor", "INTERRUPT_POLL_S",
    "LocalProcessExecutor", "UNGUARDED_SCRIPT", "WorkerCrashed", "default_worker_count",
    "make_executor", "parse_dask_option", "refuse_inside_a_spawned_import",
]

#: Seconds to wait for a running Dask scheduler to answer before giving up.
DASK_CONNECT_TIMEOUT_S = 10.0

_DASK_ADDRESS = re.compile(r"(tcp|tls|ws|wss)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(\d{1,5})")
_DASK_LOCAL = re.compile(r"^local:(\d+)$")

#: The most worker processes one machine is asked to start (``--workers``, ``--dask local:N``):
#: a typo of a digit too many started a cluster that filled the memory before its first worker
#: came up, and could not be interrupted.  More workers than this: a scheduler's address.
MAX_LOCAL_WORKERS = 256


@runtime_checkable
class CaseExecutor(Protocol):
    """Runs a function over tasks on some workers; used as a context manager."""

    #: One line saying what runs the cases (for progress messages, never for results).
    description: str
    #: Number of worker processes.
    n_workers: int

    def run(self, function: Callable, tasks: Sequence) -> Iterator[tuple[int, object]]:
        """Yield ``(position, outcome)`` for every task, in completion order.

        ``outcome`` is ``function(tasks[position])`` or the exception that ended that task.
        Closing the executor (or leaving the ``with`` block) while iterating cancels the tasks
        not yet started.
        """

    def close(self) -> None:
        """Cancel what has not started and release the workers (idempotent)."""

    def __enter__(self) -> CaseExecutor: ...

    def __exit__(self, *exc_info) -> None: ...


#: Seconds between two looks at a deferred Ctrl-C while waiting for local workers.
INTERRUPT_POLL_S = 0.2
#: Seconds the workers get, together, to end the cases in flight when the executor closes
#: (after a Ctrl-C: their results are not kept); a worker still busy then is killed.
CLOSE_GRACE_S = 5.0


class _DeferredInterrupt:
    """Ctrl-C (SIGINT) or SIGTERM recorded by a handler and raised as KeyboardInterrupt only at
    :meth:`raise_if_requested`, a point where no lock of ``concurrent.futures`` is held (an
    interrupt inside its waiting code can leave a future's lock taken and hang the shutdown).

    A no-op outside the main thread (only the main thread may install signal handlers).
    """

    def __init__(self, signals=(signal.SIGINT, signal.SIGTERM)) -> None:
        self.requested = False
        self._signals = tuple(signals)
        self._previous = None

    def __enter__(self) -> _DeferredInterrupt:
        if threading.current_thread() is threading.main_thread():
            from cosim.files import handled_signals

            self._previous = {signum: signal.signal(signum, self._record)
                              for signum in handled_signals(self._signals)}
        return self

    def _record(self, signum, frame) -> None:  # noqa: ARG002 - signal handler signature
        self.requested = True

    def raise_if_requested(self) -> None:
        if self.requested:
            self.requested = False
            raise KeyboardInterrupt()

    def __exit__(self, *exc_info) -> None:
        if self._previous is not None:
            for signum, previous in self._previous.items():
                signal.signal(signum, previous)
            self._previous = None


@contextlib.contextmanager
def _sigint_held_from_children():
    """SIGINT kept from the processes a local Dask cluster starts: a Ctrl-C at the terminal
    reaches the whole process group, and Dask's nannies and workers printed tracebacks of their
    own while this process cancelled the sweep and stopped them (the local executor's workers
    ignore SIGINT, to the same end).  Yields what records a SIGTERM or a Ctrl-C meanwhile
    (:meth:`_DeferredInterrupt.raise_if_requested` takes it once the cluster is up: raised in
    its start, it left a half-made cluster whose exit hook printed tracebacks).  A no-op off
    the main thread (only the main thread may install signal handlers).  The workers keep a
    Ctrl-C pending, blocked, for good: nothing in them unblocks SIGINT."""
    if threading.current_thread() is not threading.main_thread():
        with _DeferredInterrupt(signals=(signal.SIGTERM,)) as terminated:
            yield terminated
        return
    from multiprocessing import resource_tracker

    # multiprocessing unblocks SIGINT in the thread that first starts its resource tracker:
    # started now, before the mask below is set
    resource_tracker.ensure_running()
    with _DeferredInterrupt(signals=(signal.SIGTERM, signal.SIGINT)) as interrupted:
        # the processes the start spawns inherit SIGINT blocked (a handler is not inherited
        # through exec, a mask is): a Ctrl-C at the terminal never reaches them.  This process
        # records it (in whichever of its threads the kernel delivers it to) and the caller
        # takes it once the cluster is up
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            yield interrupted
        finally:
            if signal.SIGINT in signal.sigpending():
                if hasattr(signal, "sigtimedwait"):  # Linux; elsewhere delivered on unblocking
                    signal.sigtimedwait({signal.SIGINT}, 0)  # pending on a blocked thread: taken
                interrupted.requested = True
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)


_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (a ``kill -9`` of the sweep)."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the worker outlives a SIGKILLed parent
        return


#: Why a sweep cannot start inside a worker that is importing the user's script.
UNGUARDED_SCRIPT = (
    "a sweep was started while a worker process was importing the script that starts it: "
    "the workers are spawned, and each imports the main script again, so a script that "
    "starts a sweep at its top level starts it in every worker; put the sweep under "
    "`if __name__ == \"__main__\":`")


def refuse_inside_a_spawned_import() -> None:
    """Raise :class:`RuntimeError` (:data:`UNGUARDED_SCRIPT`) when called while a spawned
    worker imports the main script: a sweep or an executor made there would run in every
    worker, and wait on the sweep that spawned it.  multiprocessing runs that import as the
    module ``__mp_main__`` and makes it ``__main__`` only once it is done (its
    ``parent_process()`` is not set yet either), so the import is the time when the two
    differ; a parent process has no ``__mp_main__``."""
    import sys

    importing = sys.modules.get("__mp_main__")
    if importing is not None and sys.modules.get("__main__") is not importing:
        raise RuntimeError(UNGUARDED_SCRIPT)


def _worker_initializer(parent_pid: int) -> None:
    """Worker start: leave Ctrl-C to the parent, die with the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent()
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


class WorkerCrashed(RuntimeError):
    """A case's worker process died (a crash in foreign code), in its run and in its retry."""


class LocalProcessExecutor:
    """``n_workers`` spawned local processes (``concurrent.futures.ProcessPoolExecutor``).

    A worker that dies (a segfaulting foreign FMU) breaks a process pool; the executor then
    starts a new pool and runs each case that was in flight again, alone, so that an innocent
    case is not blamed: a case whose worker dies in that retry too ends with
    :class:`WorkerCrashed`, and the others go on.  Workers die with the parent process
    (Linux ``PR_SET_PDEATHSIG``), so a ``kill -9`` of the sweep leaves none behind.

    Parameters
    ----------
    n_workers : int
        Number of worker processes, at least 1.
    """

    def __init__(self, n_workers: int):
        refuse_inside_a_spawned_import()
        _check_local_workers(n_workers, f"--workers {n_workers}")
        self.n_workers = int(n_workers)
        self.description = f"{self.n_workers} local process{'es' if self.n_workers > 1 else ''}"
        self._pool = None
        self._new_pool()

    def _new_pool(self) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self._pool = ProcessPoolExecutor(
            max_workers=self.n_workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_initializer,
            initargs=(os.getpid(),),
        )

    def _replace_broken_pool(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
        self._new_pool()

    def run(self, function: Callable, tasks: Sequence) -> Iterator[tuple[int, object]]:
        """See :class:`CaseExecutor`.  Ctrl-C is taken at a safe point (after each wait of at
        most ``INTERRUPT_POLL_S``, and after each outcome handed out) and raised there as
        KeyboardInterrupt: never inside ``concurrent.futures``' own waiting code."""
        with _DeferredInterrupt() as interrupt:
            for item in self._run(function, tasks, interrupt):
                yield item
                interrupt.raise_if_requested()

    def _run(self, function: Callable, tasks: Sequence, interrupt: _DeferredInterrupt):
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        waiting = list(range(len(tasks)))[::-1]  # a stack: pop() gives the lowest position
        suspects: list[int] = []
        running: dict = {}
        while waiting or suspects or running:
            if suspects and not running:  # a retry runs alone: a crash then is its own
                position = suspects.pop()
                future = self._submit(function, tasks[position])
                while not wait([future], timeout=INTERRUPT_POLL_S).done:
                    interrupt.raise_if_requested()  # a retried case is waited for as any
                try:
                    outcome = future.result()
                except BrokenProcessPool:
                    self._replace_broken_pool()
                    outcome = WorkerCrashed(
                        "the worker process died while running this case, twice (a crash "
                        "of foreign code, e.g. a plant FMU; or, run from a script of your "
                        "own, a sweep started there without `if __name__ == \"__main__\":`, "
                        "which every worker then imports and runs again)")
                except Exception as exc:  # noqa: BLE001 - the task raised
                    outcome = exc
                yield position, outcome
                continue
            while not suspects and waiting and len(running) < self.n_workers:
                position = waiting.pop()
                try:
                    future = self._pool.submit(function, tasks[position])
                except BrokenProcessPool:
                    # a worker died since the last wait (a crash just as another case ended,
                    # a worker killed): the pool takes no more work, and the cases in flight
                    # are run again as those of a pool that broke in the wait
                    waiting.append(position)
                    yield from self._salvage(running, suspects)
                    break
                running[future] = position
            if not running:
                continue
            done, _ = wait(running, timeout=INTERRUPT_POLL_S, return_when=FIRST_COMPLETED)
            interrupt.raise_if_requested()
            broken = False
            for future in done:
                position = running.pop(future)
                try:
                    outcome = future.result()
                except BrokenProcessPool:
                    broken = True
                    suspects.append(position)
                    continue
                except Exception as exc:  # noqa: BLE001 - the task raised
                    outcome = exc
                yield position, outcome
            if broken:
                yield from self._salvage(running, suspects)

    def _salvage(self, running: dict, suspects: list[int]):
        """After the pool broke: yield the cases in flight that had finished, make the others
        suspects (each run again alone) and start a new pool."""
        for future, position in list(running.items()):
            if future.done() and future.exception() is None:
                yield position, future.result()
            else:
                suspects.append(position)
        running.clear()
        suspects.sort(reverse=True)
        self._replace_broken_pool()

    def _submit(self, function: Callable, task):
        """Submit ``task`` alone (a retry); a pool that broke while idle is replaced first."""
        from concurrent.futures.process import BrokenProcessPool

        try:
            return self._pool.submit(function, task)
        except BrokenProcessPool:
            self._replace_broken_pool()
            return self._pool.submit(function, task)

    def close(self) -> None:
        """Cancel the cases not started, give the busy workers :data:`CLOSE_GRACE_S` together,
        then kill those still busy.  A Ctrl-C or SIGTERM meanwhile (a second one, after the one
        that stopped the sweep) ends the grace at once and is raised once the workers are
        gone: raised inside the wait, it left them running their cases, and the process's exit
        waited for those to end."""
        if self._pool is not None:
            with _DeferredInterrupt() as interrupt:
                pool, self._pool = self._pool, None
                processes = list(getattr(pool, "_processes", {}).values())
                pool.shutdown(wait=False, cancel_futures=True)
                deadline_s = time.monotonic() + CLOSE_GRACE_S  # one grace for all the workers
                for process in processes:  # a case stuck in foreign code must not hold the exit
                    while not interrupt.requested and time.monotonic() < deadline_s:
                        process.join(timeout=min(INTERRUPT_POLL_S,
                                                 max(0.0, deadline_s - time.monotonic())))
                        if not process.is_alive():
                            break
                    if process.is_alive():
                        process.kill()
                        process.join()
            interrupt.raise_if_requested()

    def __enter__(self) -> LocalProcessExecutor:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _connect(client_type, address: str, timeout_s: float):
    """A Dask client of the scheduler at ``address``, or a UserError within about
    ``timeout_s`` + 5 s: the connection is made on a helper thread, so that a server there that
    accepts and never answers as a scheduler does (an HTTP server) cannot hold the sweep, and
    whatever it answers instead (a refusal, garbage read as a frame's length, a security
    setting it needs) is one message."""
    import threading

    box: list = []

    def connect() -> None:
        try:
            box.append(("ok", client_type(address, timeout=timeout_s)))
        except BaseException as exc:  # noqa: BLE001 - reported below, whatever it is
            box.append(("error", exc))

    helper = threading.Thread(target=connect, name="dask-connect", daemon=True)
    helper.start()
    helper.join(timeout_s + 5.0)
    if not box:
        raise UserError(f"--dask {address}: no Dask scheduler answered within "
                        f"{timeout_s + 5.0:g} s (is it a scheduler's address?)")
    kind, value = box[0]
    if kind == "error":
        if isinstance(value, KeyboardInterrupt):
            raise value
        raise UserError(f"--dask {address}: cannot reach a Dask scheduler there "
                        f"({type(value).__name__}: {str(value)[:200]})")
    return value


class DaskExecutor:
    """Cases on a Dask distributed cluster: a running one, or a ``LocalCluster`` started here.

    Parameters
    ----------
    address : str, optional
        Scheduler address of a running cluster (``tcp://host:8786``).
    local_workers : int, optional
        Instead of ``address``: start ``LocalCluster(n_workers=local_workers,
        threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None)``
        (the scheduler's HTTP server on a free loopback port) and stop it on :meth:`close`.
    connect_timeout_s : float
        Seconds to wait for a running scheduler at ``address``.
    """

    def __init__(self, address: str | None = None, local_workers: int | None = None,
                 connect_timeout_s: float = DASK_CONNECT_TIMEOUT_S):
        from cosim.errors import import_optional

        import_optional("distributed", "dask")
        from distributed import Client, LocalCluster

        if (address is None) == (local_workers is None):
            raise ValueError("give exactly one of address and local_workers")
        self._cluster = None
        self._address = address
        self._futures: list = []
        self._client_log_level: int | None = None  # while a lost scheduler's log is held
        if local_workers is not None:
            _check_local_workers(local_workers, f"--dask local:{local_workers}")
            try:
                with _sigint_held_from_children() as start:
                    self._cluster = LocalCluster(
                        n_workers=int(local_workers),
                        threads_per_worker=1,
                        processes=True,
                        host="127.0.0.1",
                        dashboard_address=None,
                        # no dashboard, but the scheduler serves HTTP all the same: on the
                        # fixed port 8787 unless told otherwise, and beside a cluster already
                        # running there (the one a --dask tcp:// sweep uses) it printed
                        # Dask's "Port 8787 is already in use" warning on every sweep
                        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                        # its processes' warnings of the tasks this process cancels on Ctrl-C,
                        # and the ERROR a worker may log with a traceback when its heartbeat
                        # meets the scheduler closing at the end of a sweep (seen once in ten
                        # local:2 sweeps); a task's own failure reaches the sweep as its result
                        silence_logs=logging.CRITICAL,
                    )
                start.raise_if_requested()  # a SIGTERM or Ctrl-C during the start, taken now
                self._client = Client(self._cluster)
            except BaseException:
                # also an interrupt that lands between the start's end and the client: the
                # cluster, once made, is never left running
                if self._cluster is not None:
                    self._cluster.close()
                raise
            self.description = f"Dask LocalCluster of {local_workers} processes"
        else:
            self._client = _connect(Client, address, connect_timeout_s)
            self.description = f"Dask cluster at {address}"
        self.n_workers = max(1, sum(self._client.nthreads().values()))

    def run(self, function: Callable, tasks: Sequence) -> Iterator[tuple[int, object]]:
        from distributed import as_completed

        futures = self._client.map(function, list(tasks), pure=False)
        self._futures = futures
        positions = {future.key: position for position, future in enumerate(futures)}
        for future in as_completed(futures):
            try:
                outcome = future.result()
            except Exception as exc:  # the task raised, or its worker was killed
                if self._scheduler_lost(exc):
                    # not the case's failure: every case still pending was cancelled at once,
                    # and recording each as an error case wrote tables of cases that never ran
                    raise self._lost_error() from None
                outcome = exc
            yield positions[future.key], outcome

    def _scheduler_lost(self, exc: BaseException) -> bool:
        """Whether ``exc`` is the client's loss of the scheduler, not a failure of the task or
        of its worker: Dask's ``FutureCancelledError`` with reason
        ``scheduler-connection-lost``, or a cancelled task or a closed connection
        (``CommClosedError``, an ``OSError``) met while fetching a result once the client is
        no longer running."""
        from concurrent.futures import CancelledError

        if isinstance(exc, CancelledError) and (
                getattr(exc, "reason", None) == "scheduler-connection-lost"):
            return True
        return (isinstance(exc, (CancelledError, OSError))
                and getattr(self._client, "status", "running") != "running")

    def _lost_error(self) -> UserError:
        # the client's reconnection, given up when it is closed, logs an ERROR with two chained
        # tracebacks of Dask's; the message below says all of it (the level is put back by
        # close, once the client is closed: the process's logging is not this sweep's)
        client_log = logging.getLogger("distributed.client")
        if self._client_log_level is None:
            self._client_log_level = client_log.level
        client_log.setLevel(logging.CRITICAL)
        where = f"--dask {self._address}" if self._address else self.description
        return UserError(f"{where}: lost the connection to the Dask scheduler while the sweep "
                         "ran; the cases that finished are kept: run the same command again "
                         "to run the rest")

    def close(self) -> None:
        if self._futures:
            try:
                self._client.cancel(self._futures)
            except Exception:  # the cluster may already be gone; nothing left to cancel
                pass
            self._futures = []
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._client_log_level is not None:
            logging.getLogger("distributed.client").setLevel(self._client_log_level)
            self._client_log_level = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def __enter__(self) -> DaskExecutor:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def default_worker_count() -> int:
    """Local worker processes by default: the CPUs this process may use, at most
    :data:`MAX_LOCAL_WORKERS`."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count() or 1
    return min(max(1, usable), MAX_LOCAL_WORKERS)


def parse_dask_option(value: str) -> tuple[str | None, int | None]:
    """Split ``--dask`` into ``(address, None)`` or ``(None, n_local_workers)``.

    Raises
    ------
    UserError
        Neither ``local:N`` (N >= 1) nor a scheduler address ``tcp://host:port``.
    """
    match = _DASK_LOCAL.fullmatch(value)
    if match:
        n_workers = int(match.group(1))
        _check_local_workers(n_workers, f"--dask {value}")
        return None, n_workers
    address = _DASK_ADDRESS.fullmatch(value)
    if address and 1 <= int(address.group(3)) <= 65535:
        return value, None
    raise UserError(
        f"--dask {value!r}: expected a scheduler address such as tcp://host:8786, or local:N "
        "to start a local cluster of N worker processes"
    )


def check_executor_options(workers: int | None = None, dask: str | None = None) -> None:
    """Refuse bad ``--workers`` / ``--dask`` values before anything is made or started (the
    errors :func:`make_executor` would raise)."""
    if dask is not None:
        if workers is not None:
            raise UserError(
                "--workers and --dask exclude each other (the Dask cluster has its own workers; "
                "use --dask local:N for N local Dask workers)"
            )
        parse_dask_option(dask)
    elif workers is not None:
        _check_local_workers(workers, f"--workers {workers}")


def _check_local_workers(n_workers: int, option: str) -> None:
    """Refuse a number of local worker processes outside 1 .. :data:`MAX_LOCAL_WORKERS`."""
    if not 1 <= n_workers <= MAX_LOCAL_WORKERS:
        raise UserError(f"{option}: expected a number of worker processes from 1 to "
                        f"{MAX_LOCAL_WORKERS} on this machine (a larger cluster: the address of "
                        "its scheduler, --dask tcp://host:8786)")


def make_executor(workers: int | None = None, dask: str | None = None,
                  connect_timeout_s: float = DASK_CONNECT_TIMEOUT_S) -> CaseExecutor:
    """The executor the command-line options ask for.

    Parameters
    ----------
    workers : int, optional
        Local worker processes (default: the usable CPUs).  Not allowed with ``dask``.
    dask : str, optional
        ``tcp://host:port`` of a running scheduler, or ``local:N``.
    connect_timeout_s : float
        Seconds to wait for a running scheduler.

    Returns
    -------
    CaseExecutor
        To be used as a context manager (it owns processes or a cluster connection).
    """
    refuse_inside_a_spawned_import()  # a script without a main guard, imported by a worker
    check_executor_options(workers, dask)
    if dask is not None:
        address, n_local = parse_dask_option(dask)
        return DaskExecutor(address=address, local_workers=n_local,
                            connect_timeout_s=connect_timeout_s)
    return LocalProcessExecutor(workers if workers is not None else default_worker_count())
