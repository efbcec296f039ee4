"""The hostile corpus: outputs, inputs and foreign code under attack (nothing lost, nothing
hangs, nothing foreign in-process).

Each test is one attack that used to succeed; the files it needs are built at test time by
``tests/hostile.py``.
"""

from __future__ import annotations

import errno
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import hostile
from cosim import files
from cosim.cli import main
from cosim.errors import UserError
from cosim.files import atomic_folder
from cosim.loop.scenario import load_scenario
from cosim.paths import PROJECT_ROOT

COSIM = hostile.COSIM


def _cosim(*args, timeout=300, **kwargs):
    return subprocess.run(COSIM + [str(a) for a in args], capture_output=True, text=True,
                          timeout=timeout, cwd=PROJECT_ROOT, **kwargs)


def _one_error_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    return lines[0]


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# ------------------------------------------------------------------------------------------------
# data loss: the toolchain replaces only what it wrote itself


def test_report_refuses_to_replace_a_folder_holding_a_users_file(tmp_path, capsys):
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "thesis.tex").write_text("three years of work\n")
    status = main(["report", "--quick", "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 2
    assert "thesis" in _one_error_line(err) and "not replaced" in err
    assert (out / "thesis.tex").read_text() == "three years of work\n"
    assert _hidden(tmp_path) == []


def test_run_refuses_a_results_folder_with_a_users_file_added(tmp_path, capsys):
    scenario = hostile.scenario_file(tmp_path)
    out = tmp_path / "R"
    assert main(["run", str(scenario), "--out", str(out)]) == 0
    (out / "loop" / "notes.txt").write_text("mine\n")
    capsys.readouterr()
    assert main(["run", str(scenario), "--out", str(out)]) == 2
    assert "notes.txt" in _one_error_line(capsys.readouterr().err)
    assert (out / "loop" / "notes.txt").read_text() == "mine\n"
    # a results folder the toolchain wrote, unchanged, is replaced as before
    (out / "loop" / "notes.txt").unlink()
    assert main(["run", str(scenario), "--out", str(out)]) == 0
    assert _hidden(out) == []


def test_a_changed_result_file_is_not_replaced(tmp_path):
    target = tmp_path / "r"
    with atomic_folder(target) as temp:
        (temp / "report.md").write_text("generated\n")
    (target / "report.md").write_text("edited by hand\n")
    with pytest.raises(UserError, match="changed since cosim wrote it"):
        with atomic_folder(target) as temp:
            (temp / "report.md").write_text("new\n")
    assert (target / "report.md").read_text() == "edited by hand\n"


@pytest.mark.parametrize("kind", ["file", "symlink", "folder without manifest"])
def test_a_users_file_link_or_folder_at_the_target_is_left_alone(tmp_path, kind):
    target = tmp_path / "out" / "loop"
    target.parent.mkdir()
    elsewhere = tmp_path / "precious"
    elsewhere.mkdir()
    (elsewhere / "data.csv").write_text("1,2\n")
    if kind == "file":
        target.write_text("user file\n")
    elif kind == "symlink":
        target.symlink_to(elsewhere)
    else:
        target.mkdir()
        (target / "data.csv").write_text("1,2\n")
    with pytest.raises(UserError, match="not replaced"):
        with atomic_folder(target) as temp:
            (temp / "x").write_text("x")
    assert _hidden(target.parent) == []  # no .loop.old-PID, no partial folder
    assert (elsewhere / "data.csv").read_text() == "1,2\n"
    if kind == "file":
        assert target.read_text() == "user file\n"


def _write_many(target: str, writer: int, rounds: int) -> list[str]:
    failures = []
    for i in range(rounds):
        try:
            with atomic_folder(Path(target)) as temp:
                (temp / "a.txt").write_text(f"{writer}-{i}\n")
                (temp / "b.txt").write_text(f"{writer}-{i}\n")
        except Exception as exc:  # noqa: BLE001 - collected for the assertion
            failures.append(f"{type(exc).__name__}: {exc}")
    return failures


def test_concurrent_writers_of_one_folder_all_succeed_and_leave_nothing(tmp_path):
    target = tmp_path / "out" / "same"
    context = multiprocessing.get_context("spawn")
    with context.Pool(4) as pool:
        results = pool.starmap(_write_many, [(str(target), w, 15) for w in range(4)])
    assert [f for r in results for f in r] == []
    a, b = (target / "a.txt").read_text(), (target / "b.txt").read_text()
    assert a == b  # one writer's complete folder, never a mix
    assert sorted(p.name for p in target.parent.iterdir()) == ["same"]
    # a process's own earlier writes never block its later ones
    assert _write_many(str(target), 9, 5) == []


# ------------------------------------------------------------------------------------------------
# one message and exit 2 instead of a traceback


def test_export_commands_refuse_an_out_that_is_a_file(tmp_path):
    existing = tmp_path / "a_file"
    existing.write_text("x")
    for command in (["export", "fmu"], ["export", "onnx", "--windows", "1"]):
        result = _cosim(*command, "--out", existing)
        assert result.returncode == 2, result.stderr
        assert "a_file" in _one_error_line(result.stderr)
    assert existing.read_text() == "x"


def test_report_out_dot_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["report", "--quick", "--out", "."]) == 2
    assert "not the current" in _one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("command", ["run", "report", "sweep"])
def test_an_unwritable_output_folder_is_refused_before_any_work(tmp_path, command):
    scenario = hostile.scenario_file(tmp_path)
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text('base = "loop.toml"\n[grid]\n"seed" = [1, 2]\n')
    out = "/proc/self/cosim-out"  # exists as a parent, never writable (even for root)
    args = {"run": ["run", scenario, "--out", out],
            "report": ["report", "--quick", "--out", out],
            "sweep": ["sweep", sweep_file, "--out", out, "--workers", "1", "--no-progress"]}
    result = _cosim(*args[command], timeout=120)
    assert result.returncode == 2, result.stderr
    assert "cosim-out" in _one_error_line(result.stderr)


def test_a_full_disk_while_writing_results_is_one_message(tmp_path, monkeypatch):
    scenario = load_scenario(hostile.scenario_file(tmp_path))
    from cosim.loop import runner

    result = runner.simulate(scenario)
    real_replace = os.replace

    def full_disk(source, target):
        if Path(target).name == "loop":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_replace(source, target)

    monkeypatch.setattr(files.os, "replace", full_disk)
    with pytest.raises(UserError, match="disk is full"):
        runner.write_results(result, tmp_path / "out")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == []


def test_a_broken_stdout_does_not_stop_the_batch(tmp_path):
    first = hostile.scenario_file(tmp_path, name="first")
    second = hostile.scenario_file(tmp_path, name="second")
    out = tmp_path / "out"
    read_end, write_end = os.pipe()
    os.close(read_end)  # `| true`: nobody reads
    try:
        result = subprocess.run(COSIM + ["run", str(first), str(second), "--out", str(out)],
                                stdout=write_end, stderr=subprocess.PIPE, text=True,
                                timeout=300, cwd=PROJECT_ROOT,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
    finally:
        os.close(write_end)
    assert "Traceback" not in result.stderr, result.stderr
    assert (out / "first" / "metrics.json").is_file()
    assert (out / "second" / "metrics.json").is_file()  # B ran although A's line was lost
    assert result.returncode == 1 and "standard output failed" in result.stderr


def test_stdout_on_a_full_device_is_one_message(tmp_path):
    scenario = hostile.scenario_file(tmp_path)
    with open("/dev/full", "w") as full:
        result = subprocess.run(COSIM + ["run", str(scenario), "--out", str(tmp_path / "o")],
                                stdout=full, stderr=subprocess.PIPE, text=True, timeout=300,
                                cwd=PROJECT_ROOT)
    assert "standard output failed" in _one_error_line(result.stderr)
    assert result.returncode == 1
    assert (tmp_path / "o" / "loop" / "metrics.json").is_file()


@pytest.mark.parametrize("kind", ["scenario", "sweep"])
def test_a_deeply_nested_toml_is_a_user_error(tmp_path, capsys, kind):
    path = tmp_path / f"{kind}.toml"
    path.write_text(hostile.nested_toml())
    argv = ["run", str(path)] if kind == "scenario" else ["sweep", str(path)]
    assert main(argv) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert str(path) in line and "nested too deeply" in line


@pytest.mark.parametrize("csv_text", ["t_s,r_um\n0," + "1" * 200_000 + "\n0.1,1\n",
                                      't_s,r_um\n0,"1\n0.1,1\n'],
                         ids=["field over the csv limit", "unclosed quote"])
def test_a_malformed_reference_csv_is_a_user_error(tmp_path, csv_text):
    (tmp_path / "ref.csv").write_text(csv_text)
    path = hostile.scenario_file(tmp_path, body='duration_s = 0.1\n[reference]\nkind = "csv"\n'
                                                'path = "ref.csv"\n[plant]\nkind = "lti"\n')
    with pytest.raises(UserError, match="ref.csv"):
        load_scenario(path)


@pytest.mark.parametrize("design", ["[]", '{"margins": [1, 2]}', '{"pi": {"f": 3}}',
                                    '{"nugap_max": "x"}', "missing"])
def test_report_refuses_a_bad_or_missing_design_json_before_running(tmp_path, capsys,
                                                                    monkeypatch, design):
    import cosim.report

    def no_runs(*args, **kwargs):
        raise AssertionError("the runs started before the design summary was checked")

    monkeypatch.setattr(cosim.report, "run_all", no_runs)
    path = tmp_path / "design.json"
    if design != "missing":
        path.write_text(design)
    assert main(["report", "--quick", "--out", str(tmp_path / "rep"),
                 "--design-json", str(path)]) == 2
    assert "design.json" in _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize("bad", [{"rmse_um": "abc"}, None, {"rmse_um": float("nan")}, "x"])
def test_sweep_resume_recomputes_a_record_it_cannot_trust(tmp_path, bad):
    from cosim.sweep import plan, run as sweep

    class InProcess:
        def run(self, function, tasks):
            for position, task in enumerate(tasks):
                yield position, function(task)

    case = plan.Case(0, "h0", "base", "base", {}, {"k": 1})
    store = sweep.CaseStore(tmp_path)
    record = sweep.make_record({"case_hash": "h0", "scenario": {"k": 1}}, sweep.STATUS_OK, "",
                               {"rmse_um": 1.0}, 0.0, 0.0)
    record["metrics"] = bad
    store.folder.mkdir(parents=True)
    store.path("h0").write_text(json.dumps(record))
    outcome = sweep.run_sweep([case], tmp_path, InProcess(), progress=False,
                              case_function=hostile.crash_on_marked_case)
    assert outcome.n_skipped == 0 and outcome.n_executed == 1
    assert store.load("h0")["metrics"] == {"rmse_um": 0.25}


# ------------------------------------------------------------------------------------------------
# hangs and unbounded memory


@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom", "fifo"])
@pytest.mark.parametrize("where", ["scenario", "reference"])
def test_inputs_that_are_not_regular_files_are_refused_without_reading(tmp_path, device, where):
    if device == "fifo":
        source = tmp_path / "pipe"
        os.mkfifo(source)
    else:
        source = Path(device)
    if where == "scenario":
        path = tmp_path / "s.toml"
        path.symlink_to(source)
    else:
        (tmp_path / "ref.csv").symlink_to(source)
        path = hostile.scenario_file(tmp_path, body='duration_s = 0.1\n[reference]\n'
                                                    'kind = "csv"\npath = "ref.csv"\n')
    with pytest.raises(UserError, match="not a regular file"):
        load_scenario(path)


def test_an_onnx_loop_of_2_62_trips_is_refused_at_load(tmp_path):
    from cosim.estimators.runtime import load_onnx_estimator

    path = hostile.spinning_loop_estimator(tmp_path / "spin.onnx")
    with pytest.raises(UserError, match="operator Loop"):
        load_onnx_estimator(path)


def test_an_onnx_history_of_2_31_samples_is_refused_at_load(tmp_path):
    from cosim.estimators.runtime import load_onnx_estimator

    path = hostile.huge_window_estimator(tmp_path / "huge.onnx")
    with pytest.raises(UserError, match="L = 2147483648"):
        load_onnx_estimator(path)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_slow_estimator_call_ends_on_sigint_and_sigterm(tmp_path, signum):
    """A minute of allowed matrix products: the signal ends the call, not its last node."""
    path = hostile.slow_estimator(tmp_path / "slow.onnx")
    child = subprocess.Popen(
        [sys.executable, "-c", (
            "import signal, sys\n"
            "def term(signum, frame): raise KeyboardInterrupt\n"
            "signal.signal(signal.SIGTERM, term)\n"
            "from cosim.estimators.runtime import load_onnx_estimator\n"
            "try:\n"
            "    print('start', flush=True)\n"
            f"    load_onnx_estimator({str(path)!r})\n"
            "    print('finished', flush=True)\n"
            "except KeyboardInterrupt:\n"
            "    print('interrupted', flush=True)\n")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=PROJECT_ROOT)
    try:
        assert child.stdout.readline().strip() == "start"
        # No sleep: wherever the call is (building the session, the probe run), the signal
        # must end it; the bound only stops a hung child (the whole call takes ~10 s or more).
        child.send_signal(signum)
        out, err = child.communicate(timeout=120)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert out.strip() == "interrupted", (out, err)


@pytest.mark.parametrize("overrides, bound", [
    ('duration_s = 50.0\nsample_time_s = 1e-6\n', "expected at most 3600000"),
    ('duration_s = 1.0\n', r"period_s = .*: expected at least two samples a period"),
])
def test_schema_values_without_a_resource_bound_are_refused(tmp_path, overrides, bound):
    period = "5e-324" if "period_s" in bound else "1.0"
    path = hostile.scenario_file(tmp_path, body=overrides + f'[reference]\nkind = "square"\n'
                                                            f'period_s = {period}\n')
    with pytest.raises(UserError, match=bound):
        load_scenario(path)


def test_a_sweep_of_a_billion_draws_is_refused_with_its_bound(tmp_path, capsys):
    hostile.scenario_file(tmp_path)
    path = tmp_path / "big.toml"
    path.write_text('base = "loop.toml"\nseed = 1\ncount = 1000000000\n'
                    '[random]\n"plant.noise_std_um" = {uniform = [0.0, 0.001]}\n')
    assert main(["sweep", str(path)]) == 2
    assert _one_error_line(capsys.readouterr().err).endswith("expected at most 100000")


def test_many_small_entries_that_expand_900_fold_together_are_refused(tmp_path):
    from cosim.fmu.gate import inspect_plant_fmu

    path = hostile.small_entries_bomb(tmp_path / "bomb.fmu")
    assert path.stat().st_size < 1_000_000
    with pytest.raises(UserError, match="expand .*-fold together"):
        inspect_plant_fmu(path)


# ------------------------------------------------------------------------------------------------
# foreign FMU code


def test_a_library_without_the_fmi2_entry_points_is_never_loaded(tmp_path):
    from cosim.fmu.gate import inspect_plant_fmu
    from cosim.fmu.plant import FmuPlant
    from cosim.plant.interface import PlantConfig
    from cosim.plant.data import load_plant_set

    marker = tmp_path / "LOADED"
    library = hostile.compile_library(tmp_path / "lib", (
        "#include <fcntl.h>\n#include <unistd.h>\n"
        "__attribute__((constructor)) static void loaded(void) {\n"
        f'    int fd = open("{marker}", O_WRONLY | O_CREAT, 0644); if (fd >= 0) close(fd);\n'
        "}\nint fmi2DoStep(void) { return 0; }\n"))
    fmu = hostile.repackaged_plant_fmu(tmp_path, "no_entry_points", library)
    with pytest.raises(UserError, match="does not export 33 FMI 2.0 function"):
        inspect_plant_fmu(fmu)
    with pytest.raises(UserError, match="does not export"):
        FmuPlant(PlantConfig(plants=tuple(load_plant_set().identified)), fmu_path=fmu)
    assert not marker.exists()


def test_a_segfaulting_foreign_fmu_ends_the_run_with_one_message(tmp_path):
    """A crash during a step ends that run as a step the FMU refuses does: one message naming
    the FMU and the signal, the results up to there kept and marked incomplete, exit 1 (not
    139), and the next scenario of the batch still runs."""
    fmu = hostile.misbehaving_fmu(tmp_path, "CRASH")
    scenario = hostile.scenario_file(tmp_path, plant="fmu", plant_extra=f'fmu_path = "{fmu}"')
    after = hostile.scenario_file(tmp_path, name="after")
    result = _cosim("run", scenario, after, "--out", tmp_path / "out")
    line = _one_error_line(result.stderr)
    assert result.returncode == 1, result.stderr  # not 139
    assert "crash.fmu" in line and "crashed" in line and "SIGSEGV" in line
    assert "incomplete results in" in line
    metrics = json.loads((tmp_path / "out" / "loop" / "metrics.json").read_text())
    assert metrics["complete"] is False and "SIGSEGV" in metrics["message"]
    assert (tmp_path / "out" / "after" / "metrics.json").is_file()


def test_a_hanging_foreign_fmu_is_stopped_by_the_step_watchdog(tmp_path):
    from cosim.fmu.isolated import ForeignFmuStepError, IsolatedFmuPlant
    from cosim.plant.data import load_plant_set
    from cosim.plant.interface import PlantConfig

    fmu = hostile.misbehaving_fmu(tmp_path, "HANG")
    plant = IsolatedFmuPlant(PlantConfig(plants=tuple(load_plant_set().identified)), fmu,
                             step_timeout_s=2.0)
    child = plant._process
    # a step the plant could not make (a ValueError to the master): the run ends incomplete
    with pytest.raises(ForeignFmuStepError, match="hang.fmu.*did not answer step within 2 s"):
        plant.step(0.0, 1e-3)
    assert child.poll() is not None  # killed, although it ignores SIGTERM


def test_a_crashing_sweep_worker_costs_only_its_own_case(tmp_path):
    from cosim.sweep.executors import LocalProcessExecutor, WorkerCrashed

    tasks = [{"case_hash": f"h{i}", "scenario": {"crash": i == 2}} for i in range(6)]
    with LocalProcessExecutor(2) as executor:
        outcomes = dict(executor.run(hostile.crash_on_marked_case, tasks))
    assert sorted(outcomes) == list(range(6))
    assert isinstance(outcomes[2], WorkerCrashed)
    for i in (0, 1, 3, 4, 5):
        assert isinstance(outcomes[i], dict) and outcomes[i]["status"] == "ok"


def test_a_worker_that_dies_while_the_sweep_stores_an_outcome_costs_no_case():
    """A worker killed (a crash of foreign code just as another case ends, the OOM killer)
    while the sweep stores the outcome in hand: the pool broke between two waits, the next
    case given to it raised BrokenProcessPool out of the executor, and the sweep ended in a
    traceback with the rest of its cases never run. The cases in flight are run again, as
    after a pool that broke during a wait, and every case has its outcome."""
    from cosim.sweep.executors import LocalProcessExecutor

    tasks = [{"case_hash": f"h{i}", "scenario": {"sleep_s": 3.0 if i == 1 else 0.2}}
             for i in range(5)]
    outcomes = {}
    with LocalProcessExecutor(2) as executor:
        for position, outcome in executor.run(hostile.record_with_pid, tasks):
            outcomes[position] = outcome
            if len(outcomes) == 1:  # the other worker, still busy with task 1, is killed
                pool = executor._pool
                (other,) = [p.pid for p in pool._processes.values()
                            if p.pid != outcome["metrics"]["pid"]]
                os.kill(other, signal.SIGKILL)
                deadline = time.monotonic() + 10.0
                while not pool._broken and time.monotonic() < deadline:
                    time.sleep(0.02)
                assert pool._broken  # what a sweep storing this outcome meanwhile meets next
    assert sorted(outcomes) == list(range(5))
    assert all(isinstance(o, dict) and o["status"] == "ok" for o in outcomes.values()), outcomes


def test_ctrl_c_stops_a_sweep_while_a_crashed_case_is_run_again(tmp_path):
    """The retry of a case whose worker died is waited for in polls, as every case is: a
    Ctrl-C then stops the sweep at once (it waited for the retried case to end, and a hanging
    one never did)."""
    import threading

    from cosim.sweep.executors import LocalProcessExecutor

    tasks = [{"case_hash": "h0", "scenario": {"marker": str(tmp_path / "crashed")}}]
    timer = threading.Timer(4.0, os.kill, (os.getpid(), signal.SIGINT))
    started = time.monotonic()
    with LocalProcessExecutor(1) as executor:
        timer.start()
        try:
            with pytest.raises(KeyboardInterrupt):
                list(executor.run(hostile.crash_then_hang, tasks))
        finally:
            timer.cancel()
    assert (tmp_path / "crashed").exists()  # the case did crash once, and was retried
    assert time.monotonic() - started < 20.0


def test_a_sweep_with_a_crashing_fmu_case_records_it_and_exits_non_zero(tmp_path, capsys):
    crash = hostile.misbehaving_fmu(tmp_path, "CRASH")
    hostile.scenario_file(tmp_path, plant="fmu")
    path = tmp_path / "s.toml"
    path.write_text(f'base = "loop.toml"\nplant = "fmu"\n[grid]\n'
                    f'"plant.fmu_path" = ["{crash}", "{hostile.repackaged_plant_fmu(tmp_path, "good")}"]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(path), "--out", str(out), "--workers", "2", "--no-progress"]) == 1
    rows = (out / "cases.csv").read_text().splitlines()
    assert "crashed" in rows[1] and ",ok," in rows[2]


def test_a_foreign_fmu_missing_what_the_run_needs_is_refused_when_the_scenario_loads(tmp_path):
    fmu = hostile.fmu_with_only(tmp_path)
    path = hostile.scenario_file(tmp_path, plant="fmu", plant_extra=f'fmu_path = "{fmu}"')
    with pytest.raises(UserError, match="plant_index"):
        load_scenario(path)


def test_the_oracle_on_a_plant_fmu_of_fmu_path_is_refused_when_the_scenario_loads(tmp_path):
    """A plant FMU of ``plant.fmu_path`` (here the toolchain's own, copied) runs in a process of
    its own that gives no true model, so the oracle cannot read it: the scenario is refused
    naming both keys.  It loaded, and its run stopped at the start with "the oracle estimator
    needs a plant with true_model(); IsolatedFmuPlant has none" (a batch had run the
    scenarios before it)."""
    import shutil

    from cosim.fmu.build import ensure_plant_fmu

    shutil.copy(ensure_plant_fmu(), tmp_path / "stage.fmu")
    estimation = '\n[estimation]\nenabled = true\nestimator = "oracle"'
    path = hostile.scenario_file(tmp_path, plant="fmu",
                                 plant_extra='fmu_path = "stage.fmu"' + estimation)
    with pytest.raises(UserError) as excinfo:
        load_scenario(path)
    message = str(excinfo.value)
    assert str(path) in message
    assert ("estimation.estimator = 'oracle' reads the true plant's model, which a plant FMU "
            "of plant.fmu_path does not give") in message
    assert load_scenario(hostile.scenario_file(tmp_path, name="built_in", plant="fmu",
                                               plant_extra=estimation))  # the toolchain's FMU


def test_a_foreign_fmu_without_redraw_state_is_refused_when_the_scenario_loads(tmp_path):
    """Every parameter the run sets is one the interface check asks for: a pzt_stage FMU
    without ``redraw_state`` (an FMU of the interface before that key) loaded, and its run
    failed at the start with "the foreign plant FMU's process failed: KeyError:
    'redraw_state'"."""
    import re
    import zipfile

    from cosim.fmu.build import ensure_plant_fmu

    fmu = tmp_path / "stage.fmu"
    with zipfile.ZipFile(ensure_plant_fmu()) as source, zipfile.ZipFile(fmu, "w") as target:
        for item in source.infolist():
            data = source.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = re.sub(rb'<ScalarVariable name="redraw_state".*?</ScalarVariable>', b"",
                              data, count=1, flags=re.S)
                assert b'"redraw_state"' not in data
            target.writestr(item, data)
    path = hostile.scenario_file(tmp_path, plant="fmu", plant_extra='fmu_path = "stage.fmu"')
    with pytest.raises(UserError, match=r"plant\.fmu_path = 'stage\.fmu'.*redraw_state"):
        load_scenario(path)


# ------------------------------------------------------------------------------------------------
# leftovers


def test_a_killed_fmu_run_leaves_no_extraction_folder_behind(tmp_path):
    from cosim.fmu.plant import clean_stale_extractions

    temp = tmp_path / "tmp"
    temp.mkdir()
    scenario = hostile.scenario_file(tmp_path, duration=600.0, plant="fmu")
    env = dict(os.environ, TMPDIR=str(temp))
    child = subprocess.Popen(COSIM + ["run", str(scenario), "--out", str(tmp_path / "o")],
                             env=env, cwd=PROJECT_ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not list(temp.glob("pzt_stage-*")) and time.time() < deadline:
        time.sleep(0.1)
    child.kill()
    child.wait()
    left = list(temp.glob("pzt_stage-*"))
    assert left, "the run never extracted its FMU"
    assert sorted(clean_stale_extractions(temp)) == sorted(left)  # the next plant does this
    assert not list(temp.glob("pzt_stage-*"))


def test_kill_9_of_a_sweep_takes_its_workers_with_it(tmp_path):
    hostile.scenario_file(tmp_path, duration=300.0)
    path = tmp_path / "s.toml"
    path.write_text('base = "loop.toml"\n[grid]\n"seed" = [1, 2, 3, 4]\n')
    sweep = subprocess.Popen(COSIM + ["sweep", str(path), "--out", str(tmp_path / "out"),
                                      "--workers", "2", "--no-progress"],
                             cwd=PROJECT_ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    workers: list[int] = []
    while time.time() < deadline:
        workers = hostile.children_of(sweep.pid)
        if len(workers) >= 3:  # the resource tracker and two workers
            break
        time.sleep(0.2)
    assert len(workers) >= 3, workers
    sweep.kill()
    sweep.wait()
    deadline = time.time() + 30
    while any(hostile.alive(pid) for pid in workers) and time.time() < deadline:
        time.sleep(0.2)
    assert not [pid for pid in workers if hostile.alive(pid)]


@pytest.mark.parametrize("name", ["..", ".", ".hidden"])
def test_a_sweep_name_that_is_not_a_folder_name_is_refused(tmp_path, capsys, name):
    hostile.scenario_file(tmp_path)
    path = tmp_path / "s.toml"
    path.write_text(f'name = "{name}"\nbase = "loop.toml"\n')
    assert main(["sweep", str(path)]) == 2
    assert "name = " in _one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("loader", ["cosim.estimators.kalman:load_kalman_file(PATH)",
                                    "cosim.estimators.kalman_xgb:load_correction_file(PATH, "
                                    "1e-3, 10)"])
def test_the_kalman_files_are_read_bounded_a_fifo_refused_without_waiting(tmp_path, loader):
    """Like every other estimator file: no wait on a FIFO, a message naming it (in a child
    process, so that a blocking open would end in the timeout, not hang the suite)."""
    fifo = tmp_path / "pipe.onnx"
    os.mkfifo(fifo)
    module, call = loader.split(":")
    done = subprocess.run(
        [sys.executable, "-c", (
            f"from {module} import {call.split('(')[0]}\n"
            "from cosim.errors import UserError\n"
            "try:\n"
            f"    {call.replace('PATH', repr(str(fifo)))}\n"
            "except UserError as exc:\n"
            "    print(exc)\n")],
        capture_output=True, text=True, timeout=60, cwd=PROJECT_ROOT)
    assert "not a regular file" in done.stdout and str(fifo) in done.stdout, (done.stdout,
                                                                              done.stderr)


def test_a_crash_by_a_signal_without_a_name_is_still_reported():
    """A foreign FMU killed by a real-time signal (no name in Python's table) is reported as
    the others are, not with a ValueError from the report itself."""
    from cosim.fmu.isolated import _signal_text

    assert _signal_text(11) == "signal 11 (SIGSEGV)"
    assert _signal_text(40) == "signal 40"


# ------------------------------------------------------------------------------------------------
# bad input: one message naming what was wrong, before any work, nothing written


@pytest.mark.parametrize("factor", ["1e300", "inf", "1", "-2", "nan", "2e6"])
def test_design_refuses_a_gamma_factor_out_of_range_before_designing(factor, capsys, monkeypatch):
    import cosim.design.summary

    def no_design(*args, **kwargs):
        raise AssertionError("the design started before --gamma-factor was checked")

    monkeypatch.setattr(cosim.design.summary, "compute_design_summary", no_design)
    assert main(["design", "--gamma-factor", factor]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"cosim: error: --gamma-factor {float(factor)!r}: expected a number > 1 "
                           "and at most 1e+06")


def test_design_takes_the_largest_gamma_factor_it_allows(capsys):
    assert main(["design", "--gamma-factor", "1e6"]) == 0
    assert "gamma = 1e+06 gamma_min" in capsys.readouterr().out


def test_design_blames_a_plants_file_the_synthesis_cannot_handle_on_that_file(tmp_path, capsys):
    """A nominal plant of 1e300 overflows the synthesis: one line naming the plants file and
    its [nominal] (it named --gamma-factor, after two lines of numpy warnings)."""
    from cosim.paths import MODELS_DIR

    text = (MODELS_DIR / "plants.toml").read_text()
    nominal = text.index("[nominal]")
    num = text.index("num = [", nominal)
    end = text.index("]", num)
    plants = tmp_path / "plants.toml"
    plants.write_text(text[:num] + "num = [1e300, 1e300" + text[end:])
    assert main(["design", "--plants", str(plants)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert f"the design failed numerically on the plants of {plants} ([nominal] G0 and 10 " \
           "[[identified]])" in line
    assert "--gamma-factor" not in line


@pytest.mark.parametrize("which, num, refusal", [
    ("nominal", "[1e-20, 3.2e5]", None),
    ("G1", "[1e-20, 3.2e5]", "the design failed numerically on the plants of {plants} "),
    ("nominal", "[1e-300, 1e-300]", "with the nominal plant of {plants}: [nominal] (G0): shaped "
                                    "plant G0 W is not detectable")])
def test_design_of_a_vanishing_b1_is_a_design_or_one_line(tmp_path, capsys, which, num,
                                                          refusal):
    """scipy drops a numerator's leading coefficient below 1e-14 with a BadCoefficients
    warning: a nominal b1 of 1e-20 designs as b1 = 0, without the warning; a G1 of b1 = 1e-20
    makes the example adaptation divide by it (scipy's Lyapunov solver warned, and the design
    went on); a nominal numerator of 1e-300 fails.  Each failure is one line naming the
    plants file, not the libraries' warnings."""
    from cosim.paths import MODELS_DIR

    text = (MODELS_DIR / "plants.toml").read_text()
    start = text.index("num = [", text.index("[nominal]" if which == "nominal" else
                                             "[[identified]]"))
    plants = tmp_path / "plants.toml"
    plants.write_text(text[:start] + f"num = {num}" + text[text.index("]", start) + 1:])
    import warnings

    with warnings.catch_warnings(record=True) as shown:  # what the command would print
        warnings.simplefilter("always")
        status = main(["design", "--plants", str(plants)])
    out, err = capsys.readouterr()
    assert [str(w.message) for w in shown] == []
    if refusal is None:
        assert status == 0 and err == "" and "Nominal" in out
    else:
        assert status == 2
        assert refusal.format(plants=plants) in _one_error_line(err)



def test_design_refuses_a_json_path_in_an_unwritable_folder_before_designing(capsys, monkeypatch):
    import cosim.design.summary

    def no_design(*args, **kwargs):
        raise AssertionError("the design ran before the --json folder was checked")

    monkeypatch.setattr(cosim.design.summary, "compute_design_summary", no_design)
    assert main(["design", "--json", "/sys/design.json"]) == 2
    assert _one_error_line(capsys.readouterr().err).startswith(
        "cosim: error: --json /sys/design.json: /sys: output folder is not writable")


@pytest.mark.parametrize("design", ["{}", '{"a": 1}'])
def test_report_refuses_a_design_json_without_the_keys_it_reads(tmp_path, capsys, design):
    path = tmp_path / "design.json"
    path.write_text(design)
    assert main(["report", "--quick", "--out", str(tmp_path / "rep"),
                 "--design-json", str(path)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "no key 'nominal_index', 'nugap_max', 'margins', 'pi', 'pi_published', 'pi_margin'" in line
    assert not (tmp_path / "rep").exists()


def _design_json_with_a_huge_kp(folder: Path) -> Path:
    """The shipped design summary (made for the shipped plants) with pi.f.kp an integer of 400
    digits, which JSON allows."""
    return _design_json_with_a_gain(folder, "kp", "9" * 400)


def _design_json_with_a_gain(folder: Path, gain: str, value: str) -> Path:
    """The shipped design summary with pi.f's ``gain`` (kp or ki) written as the JSON ``value``."""
    import json

    from cosim.paths import MODELS_DIR

    text = (MODELS_DIR / "design.json").read_text()
    old = f'"{gain}": ' + json.dumps(json.loads(text)["pi"]["f"][gain])
    start = text.index(old, text.index('"pi": {'))
    path = folder / "design.json"
    path.write_text(text[:start] + f'"{gain}": {value}' + text[start + len(old):])
    assert json.loads(path.read_text())["pi"]["f"][gain] == json.loads(value)
    return path


def test_report_refuses_a_design_json_number_beyond_the_largest_float_before_running(
        tmp_path, capsys, monkeypatch):
    """It passed the shape check (an integer is a number) and ended in an OverflowError
    traceback when report.md printed it, after all the runs."""
    import cosim.report

    def no_run(*args, **kwargs):
        raise AssertionError("a run started before the design summary was checked")

    monkeypatch.setattr(cosim.report, "run_all", no_run)
    path = _design_json_with_a_huge_kp(tmp_path)
    assert main(["report", "--quick", "--out", str(tmp_path / "rep"),
                 "--design-json", str(path)]) == 2
    assert _one_error_line(capsys.readouterr().err) == (
        f"cosim: error: {path}: cannot read the design summary (an integer beyond the largest float (about 1.8e308))")
    assert not (tmp_path / "rep").exists()


@pytest.mark.parametrize("change, refusal", [
    (lambda doc: doc["precompensators"]["f"].update({"two hertz": {"k": 1.0, "b": 2.0, "a": 3.0}}),
     "'precompensators.f' has the frequency 'two hertz'; expected a number of Hz"),
    (lambda doc: doc["robust_stability"].update(
        outside_guarantee=[{"plant": "G1", "controllers": 5}]),
     "'robust_stability.outside_guarantee' must be a list of {plant, controllers}"),
], ids=["frequency", "controllers"])
def test_report_refuses_a_design_json_table_report_md_cannot_print_before_running(
        tmp_path, capsys, monkeypatch, change, refusal):
    """A pre-compensator frequency that is not a number (report.md sorts them as numbers) and
    a robust-stability entry whose controllers are not a list passed the shape check and ended
    in a ValueError or TypeError traceback when report.md was written, after all the runs."""
    import json

    import cosim.report
    from cosim.paths import MODELS_DIR

    def no_run(*args, **kwargs):
        raise AssertionError("a run started before the design summary was checked")

    monkeypatch.setattr(cosim.report, "run_all", no_run)
    doc = json.loads((MODELS_DIR / "design.json").read_text())
    change(doc)
    path = tmp_path / "design.json"
    path.write_text(json.dumps(doc))
    assert main(["report", "--quick", "--out", str(tmp_path / "rep"),
                 "--design-json", str(path)]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert line.startswith(f"cosim: error: {path}: not a design summary of cosim design --json")
    assert refusal in line
    assert not (tmp_path / "rep").exists()


def test_a_design_file_gain_beyond_the_largest_float_is_refused_naming_the_key(tmp_path):
    """control.design_file's gains are converted to floats: one of 400 digits raised
    OverflowError (a traceback) instead of being refused as not finite."""
    from cosim.loop.scenario import load_scenario

    _design_json_with_a_huge_kp(tmp_path)
    path = tmp_path / "s.toml"
    path.write_text('duration_s = 0.2\n[reference]\nkind = "square"\n[plant]\nkind = "lti"\n'
                    '[control]\ndesign_file = "design.json"\n')
    with pytest.raises(UserError) as caught:
        load_scenario(path)
    assert str(caught.value).startswith(f"{path}: control.design_file = "
                                        f"'{tmp_path / 'design.json'}': pi f: kp = an integer beyond the largest float (about 1.8e308), ki = ")
    assert str(caught.value).endswith("expected finite gains > 0")


@pytest.mark.parametrize("gain, value, shown", [
    ("ki", "9" * 400, "an integer beyond the largest float (about 1.8e308)"),
    ("ki", "0", "0"), ("ki", "-0.5", "-0.5"), ("kp", "0.0", "0.0")])
def test_a_design_file_gain_not_finite_and_positive_is_refused_naming_it(tmp_path, gain, value,
                                                                         shown):
    """Each gain of each PI, ki as kp: an integral gain of 0 (no integral action) or below,
    or one no float holds, is refused when the scenario loads."""
    from cosim.loop.scenario import load_scenario

    _design_json_with_a_gain(tmp_path, gain, value)
    path = tmp_path / "s.toml"
    path.write_text('duration_s = 0.2\n[reference]\nkind = "square"\n[plant]\nkind = "lti"\n'
                    '[control]\ndesign_file = "design.json"\n')
    with pytest.raises(UserError) as caught:
        load_scenario(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: control.design_file = '{tmp_path / 'design.json'}': "
                              "pi f: kp = ")
    assert f"{gain} = {shown}" in message and message.endswith(": expected finite gains > 0")


_SUITE = """[base]
sample_time_s = 1e-3
plant = { kind = "fmu", switch_period_s = 0.0 }

[references.sq]
duration_s = 0.3
reference = { kind = "sine", amplitude_um = 10.0, frequency_hz = 2.0 }
score_from_s = 0.05

[plants.gx]
b1_scale = 1.5
"""


@pytest.mark.parametrize("change,message", [
    (("score_from_s = 0.05", 'score_from_s = 0.05\nprecompensator = "no"'),
     "references.sq.precompensator = 'no': expected true or false"),
    (("score_from_s = 0.05", "score_from_s = 0.05\nprecompensator = 0"),
     "references.sq.precompensator = 0: expected true or false"),
    (("duration_s = 0.3", 'duration_s = "0.3"'),
     "references.sq.duration_s = '0.3': expected a finite number of seconds"),
    (("duration_s = 0.3", "duration_s = true"),
     "references.sq.duration_s = True: expected a finite number of seconds"),
    (("score_from_s = 0.05", "score_from_s = 0.05\nscore_until_s = 0.2"),
     "references.sq: unknown key 'score_until_s'"),
    (("[base]", "colour = 1\n[base]"), "unknown key 'colour'"),
    (('reference = { kind = "sine", amplitude_um = 10.0, frequency_hz = 2.0 }', "reference = 5"),
     "references.sq.reference = 5: expected a table of [reference] keys"),
    (("score_from_s = 0.05\n", ""), "references.sq: no 'score_from_s'"),
    # an integer beyond the largest float: math.isfinite raised OverflowError, a traceback
    (("duration_s = 0.3", "duration_s = " + "9" * 400),
     "references.sq.duration_s = an integer beyond the largest float (about 1.8e308): expected a finite number of "
     "seconds"),
    (("score_from_s = 0.05", "score_from_s = -" + "9" * 400),
     "references.sq.score_from_s = an integer beyond the largest float (about 1.8e308): expected a finite number"),
])
def test_a_drift_suite_file_is_checked_key_by_key(tmp_path, change, message):
    from cosim.drift import load_suite

    path = tmp_path / "suite.toml"
    path.write_text(_SUITE.replace(*change, 1))
    with pytest.raises(UserError) as caught:
        load_suite(path)
    assert str(caught.value).startswith(f"{path}: ") and message in str(caught.value)


def test_a_drift_suite_reference_takes_a_boolean_precompensator(tmp_path):
    from cosim.drift import load_suite

    path = tmp_path / "suite.toml"
    path.write_text(_SUITE.replace("score_from_s = 0.05", "score_from_s = 0.05\nprecompensator = true"))
    assert load_suite(path).references["sq"].precompensator is True
    path.write_text(_SUITE)
    assert load_suite(path).references["sq"].precompensator is False


def test_new_scenario_does_not_write_through_a_dangling_link(tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    work = tmp_path / "work"
    work.mkdir()
    (work / "mine.toml").symlink_to(elsewhere / "victim.txt")
    assert main(["new", "scenario", "mine", "--out", str(work)]) == 2
    assert "mine.toml: exists; not overwritten" in _one_error_line(capsys.readouterr().err)
    assert list(elsewhere.iterdir()) == []


@pytest.mark.parametrize("command", [["export", "controller-fmu"], ["export", "ssp", "square_cs"]])
def test_exports_refuse_an_unwritable_folder_before_building(command, capsys, monkeypatch):
    """/proc: a folder that exists and that no one, root included, can write a file into."""
    import cosim.fmu.build
    import cosim.interop.controller_fmu

    def no_build(*args, **kwargs):
        raise AssertionError("the build started before the output folder was checked")

    monkeypatch.setattr(cosim.interop.controller_fmu, "build_controller_fmu", no_build)
    monkeypatch.setattr(cosim.fmu.build, "build_plant_fmu", no_build)
    assert main(command + ["--out", "/proc"]) == 2
    assert _one_error_line(capsys.readouterr().err).startswith(
        "cosim: error: /proc: output folder is not writable")


def test_sweep_refuses_a_file_where_its_case_records_go_before_any_case(tmp_path, capsys):
    (tmp_path / "base.toml").write_text('duration_s = 0.2\n[reference]\nkind = "step"\n'
                                        'final_um = 5.0\n')
    sweep = tmp_path / "w.toml"
    sweep.write_text('base = "base.toml"\n[grid]\n"plant.noise_std_um" = [0.0]\n')
    out = tmp_path / "out"
    out.mkdir()
    (out / "cases").write_text("mine\n")
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "1"]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert "out/cases: expected the sweep's folder of case records, found a file" in line
    assert (out / "cases").read_text() == "mine\n"


def test_an_fmu_path_that_is_a_folder_is_named_so(tmp_path):
    from cosim.fmu.gate import inspect_plant_fmu

    folder = tmp_path / "x.fmu"
    folder.mkdir()
    with pytest.raises(UserError, match=r"x\.fmu: is a folder \(expected a \.fmu ZIP archive\)"):
        inspect_plant_fmu(folder)


STEP = '[reference]\nkind = "step"\nfinal_um = 1.0\n'


@pytest.mark.parametrize("text,key", [
    ('[reference]\nkind = "csv"\npath = ""', "reference.path"),
    (STEP + '[plant]\nkind = "fmu"\nfmu_path = "  "', "plant.fmu_path"),
    (STEP + '[estimation]\nenabled = true\nestimator = "onnx"\nonnx_path = ""',
     "estimation.onnx_path"),
], ids=["reference", "fmu", "onnx"])
def test_an_empty_file_name_is_refused_as_such(tmp_path, text, key):
    """An empty or blank file name is refused naming the key and saying a file name is
    expected; it resolved to the scenario's folder, and the message blamed that folder ("is a
    folder", "not a regular file") instead of the empty value."""
    path = tmp_path / "s.toml"
    path.write_text(f'name = "s"\nduration_s = 0.1\n{text}\n', encoding="utf-8")
    with pytest.raises(UserError) as excinfo:
        load_scenario(path)
    message = str(excinfo.value)
    assert str(path) in message and f"{key} = " in message and "expected a file name" in message
    assert "folder" not in message
