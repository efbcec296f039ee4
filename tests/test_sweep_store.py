"""The sweep's store and its run loop, in-process: what is skipped, re-run, counted, stored.

The executor here runs the tasks one after the other in this process (the protocol of
:mod:`cosim.sweep.executors`, outcomes in completion order); the case function is a module-level
function of this file that returns a record as :func:`cosim.sweep.run.run_case` does.
"""

from __future__ import annotations

import json

import pytest

from cosim.errors import UserError
from cosim.sweep import run as sweep_run
from cosim.sweep.plan import Case


class InProcessExecutor:
    """Runs ``function`` over the tasks here, in reverse order (completion order is not task
    order); an exception ends its task only.  ``interrupt_after`` raises KeyboardInterrupt
    once that many outcomes were handed out (Ctrl-C between two cases)."""

    def __init__(self, interrupt_after: int | None = None):
        self.interrupt_after = interrupt_after
        self.calls = []
        self.tasks = []

    def run(self, function, tasks):
        for position in reversed(range(len(tasks))):
            if self.interrupt_after is not None and len(self.calls) >= self.interrupt_after:
                raise KeyboardInterrupt
            self.calls.append(tasks[position]["case_hash"])
            self.tasks.append(tasks[position])
            try:
                outcome = function(tasks[position])
            except Exception as exc:  # noqa: BLE001 - the executor protocol
                outcome = exc
            yield position, outcome


def record_of(task: dict) -> dict:
    """A case function: ok, diverged or raising by the scenario's ``behaviour``."""
    behaviour = task["scenario"]["behaviour"]
    if behaviour == "raise":
        raise ValueError("no such plant")
    status = sweep_run.STATUS_OK if behaviour == "ok" else sweep_run.STATUS_DIVERGED
    return sweep_run.make_record(task, status, "", {"rmse_um": 1.0}, 100.0, 2.0, 1.5)


def case(case_hash: str, behaviour: str = "ok", index: int = 0) -> Case:
    return Case(index, case_hash, "s", "c", {}, {"behaviour": behaviour}, f"/data/{case_hash}")


def test_a_record_holds_exactly_the_documented_keys():
    task = {"case_hash": "h1", "scenario": {"name": "x"}}
    record = sweep_run.make_record(task, "error", "bad\n   input\tthere", {"a": 1}, 10.0, 2.0)
    assert set(record) == {"record_version", "case_hash", "status", "error", "metrics",
                           "scenario", "execution"}
    assert record["record_version"] == sweep_run.RECORD_VERSION == 1
    assert (record["case_hash"], record["status"], record["metrics"]) == ("h1", "error", {"a": 1})
    assert record["error"] == "bad input there"  # whitespace collapsed to single spaces
    assert record["scenario"] == {"name": "x"}
    execution = record["execution"]
    assert set(execution) == {"id", "host", "pid", "started_unix_s", "elapsed_s", "cpu_s"}
    assert (execution["started_unix_s"], execution["elapsed_s"], execution["cpu_s"]) == \
        (10.0, 2.0, 0.0)
    assert len(execution["id"]) == 32 and isinstance(execution["pid"], int)
    assert execution["id"] != sweep_run.make_record(task, "ok", "", {}, 0, 0)["execution"]["id"]


def test_the_store_writes_sorted_indented_json_under_cases_creating_its_folders(tmp_path):
    store = sweep_run.CaseStore(tmp_path / "a" / "b")
    assert store.folder == tmp_path / "a" / "b" / "cases"
    record = sweep_run.make_record({"case_hash": "h1", "scenario": {"z": 1, "a": [1, 2]}},
                                   "ok", "", {"rmse_um": 0.5}, 1.0, 2.0)
    store.save(record)
    path = tmp_path / "a" / "b" / "cases" / "h1.json"
    assert store.path("h1") == path
    assert path.read_bytes() == json.dumps(record, indent=1, sort_keys=True).encode("utf-8")
    assert store.load("h1") == record
    assert sorted(p.name for p in store.folder.iterdir()) == ["h1.json"]  # no temporary file


@pytest.mark.parametrize("content", ["[1, 2]", '{"case_hash": "other"}', "{not json", '"h1"'])
def test_the_store_treats_a_foreign_or_broken_record_as_absent(tmp_path, content):
    store = sweep_run.CaseStore(tmp_path)
    store.folder.mkdir()
    store.path("h1").write_text(content)
    assert store.load("h1") is None
    assert store.load("missing") is None


def test_run_sweep_skips_done_cases_reruns_failed_ones_and_counts(tmp_path):
    store = sweep_run.CaseStore(tmp_path)
    done = sweep_run.make_record({"case_hash": "done", "scenario": {}}, "ok", "",
                                 {"rmse_um": 1.0}, 0, 0)
    failed = sweep_run.make_record({"case_hash": "again", "scenario": {}}, "diverged", "",
                                   {"rmse_um": None}, 0, 0)
    store.save(done)
    store.save(failed)
    cases = [case("done"), case("again"), case("new"), case("new", index=1),
             case("bad", "diverged"), case("boom", "raise")]
    executor = InProcessExecutor()
    outcome = sweep_run.run_sweep(cases, tmp_path, executor, progress=False,
                                  case_function=record_of)
    assert sorted(executor.calls) == ["again", "bad", "boom", "new"]  # "new" once, "done" not
    for task in executor.tasks:  # each task carries what run_case needs, the base folder too
        assert task == {"case_hash": task["case_hash"], "scenario": task["scenario"],
                        "base_dir": f"/data/{task['case_hash']}", "file_digests": None}
    assert (outcome.n_cases, outcome.n_unique, outcome.n_skipped, outcome.n_executed,
            outcome.n_failed, outcome.interrupted) == (6, 5, 1, 4, 2, False)
    assert outcome.records["done"] == done
    assert set(outcome.records) == {"done", "again", "new", "bad", "boom"}
    assert outcome.records["again"]["status"] == "ok"
    boom = store.load("boom")
    assert boom["status"] == sweep_run.STATUS_ERROR
    assert boom["error"] == "worker failed: ValueError: no such plant"
    assert boom["metrics"] == {} and boom["scenario"] == {"behaviour": "raise"}
    assert boom["execution"]["elapsed_s"] == 0.0 and boom["execution"]["cpu_s"] == 0.0
    assert isinstance(boom["execution"]["started_unix_s"], float)
    for key in ("again", "new", "bad", "boom"):  # every outcome stored as it arrived
        assert store.load(key) == outcome.records[key]


def test_run_sweep_interrupted_keeps_what_finished(tmp_path):
    cases = [case(f"h{i}", index=i) for i in range(5)]
    outcome = sweep_run.run_sweep(cases, tmp_path, InProcessExecutor(interrupt_after=2),
                                  progress=False, case_function=record_of)
    assert outcome.interrupted is True
    assert (outcome.n_executed, outcome.n_failed, outcome.n_skipped) == (2, 0, 0)
    assert sorted(outcome.records) == ["h3", "h4"]
    assert sorted(p.stem for p in sweep_run.CaseStore(tmp_path).folder.glob("*.json")) == \
        ["h3", "h4"]
    again = sweep_run.run_sweep(cases, tmp_path, InProcessExecutor(), progress=False,
                                case_function=record_of)
    assert (again.n_skipped, again.n_executed, again.interrupted) == (2, 3, False)


def _sound_record(case_hash: str = "h1") -> dict:
    return {"record_version": sweep_run.RECORD_VERSION, "case_hash": case_hash,
            "status": sweep_run.STATUS_OK, "error": "", "scenario": {"name": "s"},
            "metrics": {"rmse_um": 0.5, "overshoot_pct": None}}


@pytest.mark.parametrize("change, reason", [
    ({"record_version": sweep_run.RECORD_VERSION + 1}, "another record version or case"),
    ({"case_hash": "h2"}, "another record version or case"),
    ({"status": "done"}, "status 'done'"),
    ({"status": None}, "status None"),
    ({"error": None}, "error or scenario of the wrong type"),
    ({"scenario": []}, "error or scenario of the wrong type"),
    ({"metrics": [0.5]}, "metrics is not a table"),
    ({"metrics": {"rmse_um": float("nan")}}, "metrics.rmse_um = nan is not a finite number"),
    ({"metrics": {"rmse_um": 0.5, "overshoot_pct": "6.4"}},
     "metrics.overshoot_pct = '6.4' is not a finite number"),
    ({"metrics": {"rmse_um": 0.5, "phase_lag_deg": float("inf")}},
     "metrics.phase_lag_deg = inf is not a finite number"),
    ({"metrics": {"overshoot_pct": 6.4}}, "metrics.rmse_um missing from an ok record"),
    # every other metric is a number, or of the type this version writes there (the tables
    # average the numbers: a string there ended every resume in a traceback)
    ({"metrics": {"rmse_um": 0.5, "model_updates": "abc"}},
     "metrics.model_updates = 'abc' is not a number"),
    ({"metrics": {"rmse_um": 0.5, "model_updates": [1, 2]}},
     "metrics.model_updates = [1, 2] is not a number"),
    ({"metrics": {"rmse_um": 0.5, "switch_count": True}},
     "metrics.switch_count = True is not a number"),
    ({"metrics": {"rmse_um": 0.5, "complete": "yes"}}, "metrics.complete = 'yes' is not bool"),
    ({"metrics": {"rmse_um": 0.5, "refusals": 3}}, "metrics.refusals = 3 is not dict"),
    # an integer no float holds (JSON allows one): a traceback of OverflowError on resume
    ({"metrics": {"rmse_um": 10**400}}, f"metrics.rmse_um = {10**400} is not a finite number"),
    ({"metrics": {"rmse_um": 0.5, "switch_count": -10**400}},
     f"metrics.switch_count = {-10**400} is not a number"),
])
def test_record_problem_names_each_defect_of_a_stored_record(change, reason):
    """One defect at a time on an otherwise sound record: the reason says which."""
    record = {**_sound_record(), **change}
    assert sweep_run.record_problem(record, "h1") == reason
    assert sweep_run.record_problem(_sound_record(), "h1") is None
    assert sweep_run.record_problem([record], "h1") == "not a JSON object"


def test_a_record_with_the_runs_error_texts_is_trusted():
    """The text metrics a run writes (its message, the estimator's and the adaptation's first
    error) are of their type, not defects: such a case is not run again on resume."""
    texts = {"message": "run diverged at t = 1 s", "first_estimator_error": "t = 0.05 s: boom",
             "first_adaptation_error": "t = 0.01 s: adaptation to G: unstable"}
    record = {**_sound_record(), "metrics": {"rmse_um": 0.5, **texts}}
    assert sweep_run.record_problem(record, "h1") is None


def test_a_diverged_or_failed_record_needs_no_rmse():
    for status in (sweep_run.STATUS_DIVERGED, sweep_run.STATUS_ERROR):
        record = {**_sound_record(), "status": status, "error": "stopped", "metrics": {}}
        assert sweep_run.record_problem(record, "h1") is None


def test_a_record_path_that_is_a_folder_is_refused_before_any_case(tmp_path):
    """It was found only when the case's record was saved, after the case ran, and the cases
    after it were not run."""
    (tmp_path / "cases" / "h2.json").mkdir(parents=True)
    executor = InProcessExecutor()
    with pytest.raises(UserError, match=r"h2.json: expected a case record, found a folder"):
        sweep_run.run_sweep([case("h1"), case("h2")], tmp_path, executor, progress=False,
                            case_function=record_of)
    assert executor.calls == []


def test_a_named_file_changed_after_planning_or_during_the_run_gives_an_error_record(
        tmp_path, monkeypatch):
    """A case is keyed by the contents of the files it names as planned: a worker that reads
    other contents (the file edited before or while it runs) records an error, which the next
    run repeats, instead of results stored under the planned contents' hash."""
    import cosim.loop.runner as runner
    from cosim.sweep.plan import named_file_digests

    table = tmp_path / "r.csv"
    table.write_text("0,0\n0.05,5\n0.2,5\n")
    scenario = {"name": "csv_case", "duration_s": 0.1,
                "reference": {"kind": "csv", "path": "r.csv"}, "plant": {"kind": "lti"}}
    planned = named_file_digests(scenario, str(tmp_path))
    assert set(planned) == {"reference.path"}
    task = {"case_hash": "h1", "scenario": scenario, "base_dir": str(tmp_path),
            "file_digests": planned}
    assert sweep_run.run_case(task)["status"] == sweep_run.STATUS_OK
    real = runner.simulate

    def edited_while_running(*args, **kwargs):
        table.write_text("0,0\n0.05,8\n0.2,8\n")
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "simulate", edited_while_running)
    during = sweep_run.run_case(task)
    assert during["status"] == sweep_run.STATUS_ERROR
    assert ("reference.path: the file changed while the sweep ran (the case is keyed by the "
            "contents it was planned with); run the sweep again") in during["error"]
    monkeypatch.setattr(runner, "simulate", real)
    before = sweep_run.run_case(task)  # the file now differs from the plan before the run
    assert before["status"] == sweep_run.STATUS_ERROR and "reference.path" in before["error"]


def test_a_second_sweep_into_a_folder_whose_cases_are_running_is_refused(tmp_path):
    """The same sweep started twice at once ran every case twice (each looked its records up
    at its start), and two different ones mixed their records: while one runs its cases, a
    second is refused, and it may run once the first has ended."""
    import os

    from cosim.files import hold_folder

    (tmp_path / "cases").mkdir()
    holder = hold_folder(tmp_path / "cases")  # a sweep running there now
    executor = InProcessExecutor()
    try:
        with pytest.raises(UserError, match="another sweep is running its cases there now"):
            sweep_run.run_sweep([case("h1")], tmp_path, executor, progress=False,
                                case_function=record_of)
    finally:
        os.close(holder)
    assert executor.calls == []
    outcome = sweep_run.run_sweep([case("h1")], tmp_path, executor, progress=False,
                                  case_function=record_of)
    assert outcome.n_executed == 1
    empty = tmp_path / "nothing"
    sweep_run.run_sweep([], empty, InProcessExecutor(), progress=False, case_function=record_of)
    assert not (empty / "cases").exists()  # made for the run and left empty: removed
