"""Running a sweep: one case on a worker, the store of case records, resumable execution."""

from __future__ import annotations

import contextlib
import copy
import json
import os
import socket
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from cosim import schema
from cosim.errors import UserError
from cosim.files import (atomic_write_bytes, clean_stale_temporary_files, hold_folder, json_safe,
                         read_bytes_bounded)
from cosim.sweep.plan import Case

__all__ = [
    "BLAS_THREADS_PER_CASE", "CHECKED_METRICS", "CaseStore", "MAX_RECORD_BYTES",
    "RECORD_VERSION", "SweepOutcome", "make_record", "record_problem", "run_case", "run_sweep",
]



#: Case statuses; every status but ``ok`` is a failure, redone on resume.
STATUS_OK, STATUS_DIVERGED, STATUS_ERROR = "ok", "diverged", "error"
RECORD_VERSION = 1
#: Largest stored case record read back on resume, bytes.
MAX_RECORD_BYTES = 16 * 1024 * 1024
#: Metrics of a stored record that must be finite numbers (or None) for it to be trusted.
CHECKED_METRICS = ("rise_time_s", "settling_time_s", "overshoot_pct", "rmse_um",
                   "max_abs_error_um", "phase_lag_deg")
#: The metrics a run writes that are not numbers (or None): the others must be, as the tables
#: take them (a record with another type there is not trusted).
NON_NUMERIC_METRICS = {"complete": bool, "configuration": str, "scenario_name": str,
                       "message": str, "first_estimator_error": str,
                       "first_adaptation_error": str, "controller_share": dict, "refusals": dict}
#: BLAS threads a case may use: one worker process a core, so each case runs single-threaded
#: (measured: threaded BLAS on small matrices halves a 2-core machine's throughput).
BLAS_THREADS_PER_CASE = 1




def run_case(task: dict) -> dict:
    """Run one case (a worker's job); never raises for a failing scenario.

    The run uses at most :data:`BLAS_THREADS_PER_CASE` BLAS threads.

    Parameters
    ----------
    task : dict
        ``{"case_hash": str, "scenario": dict, "base_dir": str or None}``: the canonical
        scenario dict and the folder its relative paths resolve against.

    Returns
    -------
    dict
        The case record: ``case_hash``, ``status`` (``ok``, ``diverged`` when the run stopped
        incomplete, ``error`` when it raised), ``error`` (message, empty when ok), ``metrics``
        (the run's metrics.json dict; also kept for a diverged run, for inspection), the
        ``scenario`` and ``execution`` (a unique id, host, pid, start time in s since the epoch,
        elapsed wall time and CPU time of the worker process, in s).
    """
    started_unix_s = time.time()
    clock = time.perf_counter()
    cpu_clock = time.process_time()
    metrics: dict = {}
    try:
        import scipy.linalg  # noqa: F401 - loads scipy's BLAS, so that the limit below covers it
        from threadpoolctl import threadpool_limits

        from cosim.loop.runner import simulate
        from cosim.loop.scenario import parse_scenario

        base_dir = task.get("base_dir")
        _check_named_files(task)
        scenario = parse_scenario(copy.deepcopy(task["scenario"]),
                                  f"sweep case {task['case_hash']}",
                                  base_dir=None if base_dir is None else Path(base_dir))
        # the record keeps estimator_failures, first_estimator_error and first_adaptation_error
        with threadpool_limits(limits=BLAS_THREADS_PER_CASE):
            result = simulate(scenario, progress=False, warn_failures=False)
        _check_named_files(task)  # the run read them as planned (a change now would be stored
        # under the old contents' hash)
        # the scenario and its files' digests are the record's own (its case hash covers them)
        metrics = json_safe({k: v for k, v in result.metrics.items()
                             if k not in ("scenario", "file_sha256")})
        if result.complete:
            status, error = STATUS_OK, ""
        else:
            status, error = STATUS_DIVERGED, str(result.message or "run stopped incomplete")
    except Exception as exc:  # a failing case is recorded, never fatal to the sweep
        status, error = STATUS_ERROR, f"{type(exc).__name__}: {exc}"
    return make_record(task, status, error, metrics, started_unix_s,
                       time.perf_counter() - clock, time.process_time() - cpu_clock)


def _check_named_files(task: dict) -> None:
    """Refuse a case whose named files (a CSV reference, an FMU, an ONNX file) are not what the
    sweep was planned with: its record is stored under the planned contents' hash."""
    from cosim.sweep.plan import named_file_digests

    planned = task.get("file_digests")
    if planned is None:
        return
    now = named_file_digests(task["scenario"], task.get("base_dir"))
    changed = sorted(key for key in set(planned) | set(now) if planned.get(key) != now.get(key))
    if changed:
        raise UserError(f"{', '.join(changed)}: the file changed while the sweep ran (the case "
                        "is keyed by the contents it was planned with); run the sweep again")


def make_record(task: dict, status: str, error: str, metrics: dict, started_unix_s: float,
                elapsed_s: float, cpu_s: float = 0.0) -> dict:
    """The stored record of one execution of a case (see :func:`run_case`)."""
    return {
        "record_version": RECORD_VERSION,
        "case_hash": task["case_hash"],
        "status": status,
        "error": " ".join(str(error).split()),
        "metrics": metrics,
        "scenario": task["scenario"],
        "execution": {
            "id": uuid.uuid4().hex,
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "started_unix_s": started_unix_s,
            "elapsed_s": elapsed_s,
            "cpu_s": cpu_s,
        },
    }


def _is_number(value) -> bool:
    """A float, or an int (not a bool) that a float holds: the tables compute in floats, and an
    integer of more than 308 digits raised OverflowError there."""
    return isinstance(value, float) or schema.is_finite_number(value)


def record_problem(record, case_hash: str) -> str | None:
    """Why a stored case record cannot be trusted on resume (None when it can).

    A record is kept only when it has this version's shape: the case hash it is stored under,
    a known status, a string error, a scenario table, a ``metrics`` table whose headline
    metrics (:data:`CHECKED_METRICS`) are finite numbers or None and whose others are numbers
    or None, or of their types (:data:`NON_NUMERIC_METRICS`); an ``ok`` record also needs
    ``rmse_um``.
    """
    if not isinstance(record, dict):
        return "not a JSON object"
    if record.get("record_version") != RECORD_VERSION or record.get("case_hash") != case_hash:
        return "another record version or case"
    if record.get("status") not in (STATUS_OK, STATUS_DIVERGED, STATUS_ERROR):
        return f"status {record.get('status')!r}"
    if not isinstance(record.get("error"), str) or not isinstance(record.get("scenario"), dict):
        return "error or scenario of the wrong type"
    metrics = record.get("metrics")
    if not isinstance(metrics, dict):
        return "metrics is not a table"
    for key in CHECKED_METRICS:
        value = metrics.get(key)
        if value is not None and not schema.is_finite_number(value):
            return f"metrics.{key} = {value!r} is not a finite number"
    for key, value in metrics.items():
        kind = NON_NUMERIC_METRICS.get(key)
        if value is None or (isinstance(value, kind) if kind is not None else _is_number(value)):
            continue
        return f"metrics.{key} = {value!r} is not {kind.__name__ if kind else 'a number'}"
    if record["status"] == STATUS_OK and "rmse_um" not in metrics:
        return "metrics.rmse_um missing from an ok record"
    return None


class CaseStore:
    """``DIR/cases/<hash>.json``: one record a resolved scenario."""

    def __init__(self, out_dir: Path):
        self.folder = Path(out_dir) / "cases"

    def check(self) -> None:
        """Refuse a ``cases`` that is a link or not a folder (UserError; it is not replaced)."""
        folder = self.folder
        if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
            raise UserError(f"{folder}: expected the sweep's folder of case records, found "
                            f"{'a link' if folder.is_symlink() else 'a file'}; not replaced "
                            "(move it away or choose another --out)")

    def path(self, case_hash: str) -> Path:
        return self.folder / f"{case_hash}.json"

    @contextlib.contextmanager
    def running(self) -> Iterator[None]:
        """Held while a sweep runs its cases here: another sweep into the same folder meanwhile
        is refused (the same one started twice ran every case twice; two different ones mixed
        their records).  A ``cases`` folder made here and left empty is removed."""
        made = not self.folder.exists()
        self.folder.mkdir(parents=True, exist_ok=True)
        try:
            holder = hold_folder(self.folder)
        except BlockingIOError:
            raise UserError(f"{self.folder.parent}: another sweep is running its cases there "
                            "now; wait for it to end, or choose another --out") from None
        try:
            yield
        finally:
            os.close(holder)
            if made:
                try:
                    self.folder.rmdir()  # only when empty
                except OSError:
                    pass

    def load(self, case_hash: str) -> dict | None:
        """The stored record, or None when absent, unreadable or malformed (then the case is
        re-run; see :func:`record_problem`)."""
        path = self.path(case_hash)
        if not path.exists():
            return None
        try:
            record = json.loads(read_bytes_bounded(path, MAX_RECORD_BYTES, "case record"))
        except (UserError, ValueError, RecursionError):
            return None
        if record_problem(record, case_hash) is not None:
            return None
        return record

    def save(self, record: dict) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        data = json.dumps(record, indent=1, sort_keys=True).encode("utf-8")
        atomic_write_bytes(self.path(record["case_hash"]), data)


@dataclass
class SweepOutcome:
    """What one ``run_sweep`` did."""

    n_cases: int
    n_unique: int
    n_skipped: int
    n_executed: int
    n_failed: int
    records: dict
    interrupted: bool = False


def _progress_bar(total: int, enabled: bool):
    from cosim.progress import progress_bar

    return progress_bar(total=total, desc="sweep", unit="case", disable=not enabled,
                        dynamic_ncols=True)


def run_sweep(cases: Sequence[Case], out_dir: Path, executor, *, progress: bool = True,
              case_function: Callable[[dict], dict] = run_case) -> SweepOutcome:
    """Run the cases not already finished in ``out_dir`` and store each record as it arrives.

    Parameters
    ----------
    cases : sequence of Case
        From :func:`resolve_cases`.  Cases with the same hash run once.
    out_dir : path
        The sweep's output folder; records go to ``out_dir/cases/``.
    executor : CaseExecutor
        Where the cases run (:mod:`cosim.sweep.executors`).
    progress : bool
        Show a tqdm bar (stderr) with done / failed / ETA.
    case_function : callable
        Module-level function task -> record; :func:`run_case` unless a caller wraps it.

    Returns
    -------
    SweepOutcome
        Counts and the records by hash.  On KeyboardInterrupt the pending cases are cancelled,
        what finished is kept, and ``interrupted`` is True.
    """
    from cosim.sweep.executors import refuse_inside_a_spawned_import

    refuse_inside_a_spawned_import()  # a script without a main guard, imported by a worker
    from cosim.files import refuse_shipped_models

    refuse_shipped_models(Path(out_dir))  # before any case, not at the tables after them all
    store = CaseStore(out_dir)
    store.check()  # before any case
    with store.running():
        return _run_cases(cases, store, executor, progress, case_function)


def _run_cases(cases, store: CaseStore, executor, progress: bool, case_function) -> SweepOutcome:
    """:func:`run_sweep` while the store is held."""
    clean_stale_temporary_files(store.folder)  # records a killed run left half-written
    records: dict = {}
    tasks = []
    seen: set = set()
    for case in cases:
        if case.case_hash in seen:
            continue
        seen.add(case.case_hash)
        record = store.load(case.case_hash)
        if record is not None and record.get("status") == STATUS_OK:
            records[case.case_hash] = record
        else:
            path = store.path(case.case_hash)
            if path.is_symlink() or (path.exists() and not path.is_file()):
                raise UserError(f"{path}: expected a case record, found "
                                f"{'a link' if path.is_symlink() else 'a folder'}; not replaced "
                                "(move it away or choose another --out)")
            tasks.append({"case_hash": case.case_hash, "scenario": case.scenario_doc,
                          "base_dir": case.base_dir, "file_digests": case.file_digests})
    n_unique = len(seen)
    n_skipped = len(records)
    n_failed = 0
    n_executed = 0
    interrupted = False
    bar = _progress_bar(len(tasks), progress)
    try:
        for position, outcome in executor.run(case_function, tasks):
            task = tasks[position]
            if isinstance(outcome, BaseException):
                outcome = make_record(task, STATUS_ERROR,
                                      f"worker failed: {type(outcome).__name__}: {outcome}", {},
                                      time.time(), 0.0)
            store.save(outcome)
            records[task["case_hash"]] = outcome
            n_executed += 1
            n_failed += outcome["status"] != STATUS_OK
            bar.set_postfix(done=n_executed, failed=n_failed, refresh=False)
            bar.update(1)  # draws the bar with the counts of this case
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    return SweepOutcome(len(cases), n_unique, n_skipped, n_executed, n_failed, records,
                        interrupted)
