"""Writes that stay whole: SIGTERM in every command, the swap of a result folder, a live
writer the pid cannot show, sets of outputs written one file at a time, a user's empty folder,
names that cannot be written, and a resumed sweep after the shipped files changed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from cosim import files
from cosim.cli import main
from cosim.errors import UserError
from hostile import writers_leftover

COSIM = [sys.executable, "-m", "cosim.cli"]


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def _signal_when(proc, ready, timeout_s: float = 120.0) -> None:
    """Wait for ``ready()`` (an event of the command's own, not a guessed delay), then SIGTERM."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError("the command ended before the event")
        if ready():
            proc.send_signal(signal.SIGTERM)
            return
        time.sleep(0.02)
    raise AssertionError("the event never came")


def test_sigterm_stops_an_export_like_ctrl_c_leaving_nothing_half_written(tmp_path):
    """SIGTERM used to kill `cosim export fmu` where it stood, leaving its hidden build folder
    (136 KB of sources) in the user's folder; it is now Ctrl-C for every command."""
    out = tmp_path / "exports"
    out.mkdir()
    (out / "notes.txt").write_text("the user's")
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "wb") as stderr:
        proc = subprocess.Popen(COSIM + ["export", "fmu", "--out", str(out)],
                                stdout=subprocess.DEVNULL, stderr=stderr,
                                env={**os.environ, "COSIM_CACHE_DIR": str(tmp_path / "cache")})
        try:
            _signal_when(proc, lambda: any(".partial-" in n for n in _hidden(out)))
            status = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    message = stderr_path.read_text(errors="replace")
    assert status == 130, message
    assert "cosim: interrupted" in message and "Traceback" not in message
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "the user's"


def test_an_interrupt_between_the_two_renames_of_a_swap_puts_the_old_folder_back(tmp_path,
                                                                              monkeypatch):
    """A signal handled just after the old folder was moved aside used to skip the restore,
    and the clean-up then deleted old and new results alike."""
    target = tmp_path / "square_cs"
    with files.atomic_folder(target) as temp:
        (temp / "metrics.json").write_text('{"old": 1}')
    real_replace = os.replace

    def replace_then_interrupt(src, dst):
        real_replace(src, dst)
        if Path(dst).name.startswith(".square_cs.old-"):
            raise KeyboardInterrupt()

    monkeypatch.setattr(files.os, "replace", replace_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        with files.atomic_folder(target) as temp:
            (temp / "metrics.json").write_text('{"new": 1}')
    monkeypatch.setattr(files.os, "replace", real_replace)
    assert json.loads((target / "metrics.json").read_text()) == {"old": 1}
    assert _hidden(tmp_path) == []


def test_a_partial_folder_whose_writer_holds_its_lock_is_kept_whatever_its_pid(tmp_path):
    """A writer in another PID namespace (another container on the same results volume) has a
    pid that looks dead from here; its lock on the folder shows it alive."""
    dead_pid = 2**22 + 12345  # above pid_max: no process has it
    partial = writers_leftover(tmp_path / f".square_cs.partial-{dead_pid}-0badc0de")
    holder = files.hold_folder(partial)  # what atomic_folder does for its writer
    try:
        files.clean_stale_folders(tmp_path)
        assert partial.is_dir()
        with files.atomic_folder(tmp_path / "sine2_cs") as temp:  # cleans on its way in
            (temp / "metrics.json").write_text("{}")
        assert partial.is_dir()
    finally:
        os.close(holder)
    files.clean_stale_folders(tmp_path)
    assert not partial.exists()  # released: a dead writer's, removed


def test_a_whole_folder_write_holds_its_partial_folder_while_it_works(tmp_path):
    target = tmp_path / "square_cs"
    with files.atomic_folder(target) as temp:
        assert files._held(temp)  # noqa: SLF001
    assert not files._held(target)  # noqa: SLF001


def test_a_signal_inside_a_deferred_block_is_raised_when_the_set_is_written(tmp_path):
    written = []
    with pytest.raises(KeyboardInterrupt):
        with files.interrupts_deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)
            written.append("cases.csv")
            os.kill(os.getpid(), signal.SIGINT)
            written.append("summary.json")
    assert written == ["cases.csv", "summary.json"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored


def test_a_users_empty_folder_inside_a_result_folder_is_not_deleted(tmp_path):
    """An empty folder holds no file, and was let through; replacing the result folder then
    deleted the user's folders."""
    target = tmp_path / "square_cs"
    with files.atomic_folder(target) as temp:
        (temp / "metrics.json").write_text("{}")
    (target / "my_analysis" / "figs").mkdir(parents=True)
    assert files.ownership_problem(target) == (
        "holds the folder my_analysis/, which cosim did not write")
    with pytest.raises(UserError, match="my_analysis/"):
        with files.atomic_folder(target) as temp:
            (temp / "metrics.json").write_text("{}")
    assert (target / "my_analysis" / "figs").is_dir()


def test_an_output_name_too_long_for_its_hidden_sibling_is_refused_before_the_work(tmp_path,
                                                                                capsys,
                                                                                monkeypatch):
    """`cosim report --out <240 characters>` ran all its runs, then failed writing the hidden
    `.<name>.partial-...` folder; it is refused at once."""
    from cosim import report

    def no_runs(*args, **kwargs):
        raise AssertionError("the runs started before the name was refused")

    monkeypatch.setattr(report, "run_all", no_runs)
    out = tmp_path / ("x" * 240)
    assert main(["report", "--quick", "--out", str(out)]) == 2
    message = capsys.readouterr().err
    assert "is 240 bytes" in message and "choose a shorter name" in message
    assert not out.exists() and _hidden(tmp_path) == []


@pytest.mark.parametrize("name", ["evil\n", "tmpl\n"])
def test_a_scenario_name_ending_in_a_newline_is_refused(tmp_path, capsys, name):
    """The name pattern ended in `$`, which also matches before a final newline."""
    assert main(["new", "scenario", name, "--out", str(tmp_path)]) == 2
    assert "expected letters, digits" in capsys.readouterr().err
    scenario = tmp_path / "nl.toml"
    scenario.write_text(f'name = {json.dumps(name)}\nduration_s = 0.01\n[reference]\n'
                        'kind = "step"\n[plant]\nkind = "lti"\n')
    assert main(["run", str(scenario), "--out", str(tmp_path / "out")]) == 2
    assert "expected letters, digits" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["nl.toml"]


def test_a_sweep_case_is_run_again_once_a_shipped_file_changed(tmp_path, monkeypatch):
    """A resumed sweep reused records computed with the estimator file before
    `cosim train --kalman-xgb --update-shipped`: the key now covers the shipped files a run
    reads (not the training reports)."""
    from cosim import paths
    from cosim.sweep import plan

    models = tmp_path / "models"
    shutil.copytree(paths.MODELS_DIR, models)
    monkeypatch.setattr(paths, "MODELS_DIR", models)
    doc = {"name": "x"}
    before = plan.referenced_file_digests(doc, None)
    (models / "estimator_training.json").write_text("{}")  # a report: read by no run
    assert plan.referenced_file_digests(doc, None) == before
    data = bytearray((models / "estimator_kalman_xgb.onnx").read_bytes())
    data[-1] ^= 1
    (models / "estimator_kalman_xgb.onnx").write_bytes(bytes(data))
    after = plan.referenced_file_digests(doc, None)
    assert set(after) == {"models/"} and after != before
    assert plan.scenario_hash(doc, after) != plan.scenario_hash(doc, before)


def test_a_sweep_leaves_no_plot_of_a_parameter_it_no_longer_varies(tmp_path):
    """A plot an earlier sweep wrote into the folder (listed in its manifest) stayed beside the
    new tables and looked current; it is removed. A user's file of that pattern stays."""
    out = tmp_path / "sweep"
    out.mkdir()
    files.write_owned_bytes(out / "vs_plant.b1_scale.png", b"an earlier sweep's plot")
    (out / "vs_mine.png").write_bytes(b"the user's")
    removed = files.remove_owned_files(out, "vs_*.png", keep=["vs_plant.noise_std_um.png"])
    assert removed == ["vs_plant.b1_scale.png"]
    assert sorted(p.name for p in out.iterdir()) == [files.MANIFEST_NAME, "vs_mine.png"]
    doc = json.loads((out / files.MANIFEST_NAME).read_text())
    assert "vs_plant.b1_scale.png" not in doc["exports"]
    files.write_owned_bytes(out / "vs_a.png", b"plot")
    (out / "vs_a.png").write_bytes(b"changed by the user")
    assert files.remove_owned_files(out, "vs_*.png") == []  # changed since: the user's now


def test_a_sweeps_tables_replace_the_earlier_sweeps_plots(tmp_path):
    sweep_file = tmp_path / "s.toml"
    out = tmp_path / "out"
    text = ('name = "s"\nbase = ["{base}"]\n[set]\nduration_s = 0.05\n"plant.kind" = "lti"\n'
            '[grid]\n"{key}" = [{values}]\n')
    from cosim.paths import SCENARIOS_DIR

    base = (SCENARIOS_DIR / "square_cs.toml").as_posix()
    sweep_file.write_text(text.format(base=base, key="plant.b1_scale", values="1.0, 1.1"))
    assert main(["sweep", str(sweep_file), "--out", str(out), "--no-progress"]) == 0
    assert (out / "vs_plant.b1_scale.png").exists()
    sweep_file.write_text(text.format(base=base, key="plant.b0_scale", values="1.0, 1.1"))
    assert main(["sweep", str(sweep_file), "--out", str(out), "--no-progress"]) == 0
    plots = sorted(p.name for p in out.glob("vs_*.png"))
    assert plots == ["vs_plant.b0_scale.png"]


def test_a_kalman_file_given_as_a_windowed_estimator_is_named_for_what_it_is(tmp_path):
    """It was refused for its operator Cos, which said nothing of the real mismatch."""
    from cosim.loop.scenario import parse_scenario
    from cosim.paths import MODELS_DIR

    doc = {"name": "k", "duration_s": 0.1, "reference": {"kind": "step", "final_um": 10.0},
           "plant": {"kind": "lti"},
           "estimation": {"enabled": True, "estimator": "onnx",
                          "onnx_path": str(MODELS_DIR / "estimator_kalman.onnx")}}
    with pytest.raises(UserError, match="a Kalman filter file .*estimator = \"kalman\""):
        parse_scenario(doc, "k.toml", tmp_path)


def test_a_scratch_folder_that_cannot_be_held_is_not_left_behind(tmp_path, monkeypatch):
    def refuse(folder):
        raise OSError(24, "Too many open files")

    monkeypatch.setattr(files, "hold_folder", refuse)
    with pytest.raises(UserError, match="Too many open files"):
        with files.scratch_folder(tmp_path, "x.ssp"):
            pass
    assert list(tmp_path.iterdir()) == []


def test_the_shipped_digest_ignores_hidden_and_foreign_files(tmp_path, monkeypatch):
    """A concurrent `--update-shipped`'s hidden temporary, an editor's backup: no new key."""
    from cosim import paths
    from cosim.sweep import plan

    models = tmp_path / "models"
    shutil.copytree(paths.MODELS_DIR, models)
    monkeypatch.setattr(paths, "MODELS_DIR", models)
    before = plan.shipped_models_digest()
    (models / ".estimator.onnx.123-ab.tmp").write_bytes(b"half")
    (models / ".plants.toml").write_text("a hidden copy")
    (models / "plants.toml~").write_text("backup")
    assert plan.shipped_models_digest() == before
    (models / "plants.toml").write_text((models / "plants.toml").read_text() + "\n")
    assert plan.shipped_models_digest() != before


def _descendants(pid: int) -> list[int]:
    """The processes under ``pid`` (Linux /proc)."""
    children, out = {}, []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parent = int(stat.rsplit(")", 1)[1].split()[1])
            children.setdefault(parent, []).append(int(entry.name))
    todo = list(children.get(pid, []))
    while todo:
        child = todo.pop()
        out.append(child)
        todo.extend(children.get(child, []))
    return out


def _signal_set_has_sigint(status_path: Path, field: str) -> bool:
    for line in status_path.read_text().splitlines():
        if line.startswith(f"{field}:"):
            return bool(int(line.split()[1], 16) & (1 << (signal.SIGINT - 1)))
    return False


def _never_takes_sigint(pid: int) -> bool:
    """The process ignores SIGINT, or every one of its threads blocks it (a Ctrl-C then stays
    pending in it): either way a terminal's Ctrl-C never reaches its code."""
    if _signal_set_has_sigint(Path(f"/proc/{pid}/status"), "SigIgn"):
        return True
    threads = list(Path(f"/proc/{pid}/task").iterdir())
    return bool(threads) and all(_signal_set_has_sigint(t / "status", "SigBlk") for t in threads)


@pytest.mark.slow
def test_ctrl_c_at_the_terminal_stops_a_local_dask_sweep_with_one_message(tmp_path):
    """A terminal's Ctrl-C reaches the whole process group: Dask's nannies and workers printed
    tracebacks of their own (CancelledError, KeyboardInterrupt) while the sweep stopped them.
    They now never take SIGINT (the cluster's processes inherit it blocked; the local
    executor's workers ignore it), and are quiet below errors."""
    pytest.importorskip("distributed")
    from cosim.paths import SCENARIOS_DIR

    sweep_file = tmp_path / "long.toml"
    sweep_file.write_text(
        f'name = "long"\nbase = ["{(SCENARIOS_DIR / "square_cs.toml").as_posix()}"]\n'
        '[set]\nduration_s = 600.0\n"plant.kind" = "lti"\n"outputs.plot" = false\n'
        '[grid]\n"plant.b1_scale" = [0.9, 0.95, 1.0, 1.05, 1.1, 1.15, 1.2, 1.25]\n')
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "wb") as stderr:
        proc = subprocess.Popen(COSIM + ["sweep", str(sweep_file), "--out", str(tmp_path / "o"),
                                         "--dask", "local:2"], stdout=subprocess.DEVNULL,
                                stderr=stderr, start_new_session=True)
        try:
            deadline = time.monotonic() + 180
            while "done=" not in stderr_path.read_text(errors="replace"):
                assert proc.poll() is None and time.monotonic() < deadline, \
                    stderr_path.read_text(errors="replace")
                time.sleep(0.05)
            # no process the sweep started takes SIGINT: ignored or blocked in all its threads
            # (deterministic, where whether their tracebacks reach stderr before they are
            # stopped depends on the machine's load)
            children = _descendants(proc.pid)
            assert children and all(_never_takes_sigint(pid) for pid in children), children
            assert not _never_takes_sigint(os.getpid())  # the check can tell: this one takes it
            os.killpg(proc.pid, signal.SIGINT)  # what the terminal does
            status = proc.wait(timeout=120)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    message = stderr_path.read_text(errors="replace")
    assert status == 130, message
    assert "sweep interrupted" in message
    assert "Traceback" not in message and "WARNING" not in message, message


def test_previous_results_the_machine_will_not_remove_are_named_not_hidden(tmp_path, capsys,
                                                                          monkeypatch):
    """An immutable file in the old results (`chattr +i`) made each run leave a hidden `.old`
    folder in silence; the new results still land, and a warning names what stayed."""
    target = tmp_path / "square_cs"
    with files.atomic_folder(target) as temp:
        (temp / "metrics.json").write_text("{}")
    real_unlink = os.unlink

    def refuse_old(path, *args, **kwargs):  # by name in its folder (rmtree) or by path
        if str(path).endswith("metrics.json") and (kwargs.get("dir_fd") is not None
                                                   or ".old-" in str(path)):
            raise PermissionError(1, "Operation not permitted", str(path))
        return real_unlink(path, *args, **kwargs)

    monkeypatch.setattr(os, "unlink", refuse_old)
    with files.atomic_folder(target) as temp:
        (temp / "metrics.json").write_text('{"new": 1}')
    monkeypatch.setattr(os, "unlink", real_unlink)
    assert json.loads((target / "metrics.json").read_text()) == {"new": 1}
    message = capsys.readouterr().err
    assert "could not be removed wholly" in message and "Operation not permitted" in message
    assert any(".old-" in name for name in _hidden(tmp_path))  # named above, not hidden


def _a_finished_sweep(tmp_path):
    """A two-case sweep run to its end: its folder, spec, cases and stored records."""
    from cosim.paths import SCENARIOS_DIR
    from cosim.sweep import load_sweep, resolve_cases
    from cosim.sweep.run import CaseStore

    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(f'name = "s"\nbase = ["{(SCENARIOS_DIR / "square_cs.toml").as_posix()}"]\n'
                          '[set]\nduration_s = 0.05\n"plant.kind" = "lti"\n'
                          '[grid]\n"plant.b1_scale" = [1.0, 1.1]\n')
    out = tmp_path / "out"
    assert main(["sweep", str(sweep_file), "--out", str(out), "--no-progress"]) == 0
    spec = load_sweep(sweep_file)
    cases = resolve_cases(spec)
    return out, spec, cases, {c.case_hash: CaseStore(out).load(c.case_hash) for c in cases}


def test_a_sweeps_tables_and_plots_are_written_whole_through_an_interrupt(tmp_path,
                                                                          monkeypatch):
    """A Ctrl-C while the first table is written: every table and plot of the set is still
    written, then the interrupt is raised (before, the rest stayed those of an earlier sweep)."""
    from cosim.sweep import summary

    out, spec, cases, records = _a_finished_sweep(tmp_path)
    for name in ("cases.csv", "summary.json", "distributions.png", "vs_plant.b1_scale.png"):
        (out / name).unlink()
    from cosim import files

    real_write = files._write_temporary
    calls = []

    def write_then_interrupt(path, data):
        calls.append(Path(path).name)
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
        return real_write(path, data)

    monkeypatch.setattr(files, "_write_temporary", write_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        summary.write_results(spec, cases, records, out)
    for name in ("cases.csv", "summary.json", "distributions.png", "vs_plant.b1_scale.png"):
        assert (out / name).is_file(), name
    assert [name.split(".")[1] for name in calls[:4]] == ["cases", "summary", "distributions",
                                                           "vs_plant"]


def test_a_sweeps_set_of_tables_that_cannot_be_written_whole_leaves_the_old_set(tmp_path,
                                                                               monkeypatch):
    """A full disk at the third file: the earlier set stays as it was, every file of it (before,
    the new tables were in place beside the old plots), and no temporary file is left."""
    import errno

    from cosim import files
    from cosim.errors import UserError
    from cosim.sweep import summary

    out, spec, cases, records = _a_finished_sweep(tmp_path)
    names = ("cases.csv", "summary.json", "distributions.png", "vs_plant.b1_scale.png")
    before = {name: (out / name).read_bytes() for name in names}
    records[cases[0].case_hash] = {**records[cases[0].case_hash], "status": "diverged"}
    real_write = files._write_temporary
    calls = []

    def full_at_the_third(path, data):
        calls.append(path)
        if len(calls) == 3:
            path.write_bytes(data[: len(data) // 2])
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(path, data)

    monkeypatch.setattr(files, "_write_temporary", full_at_the_third)
    with pytest.raises(UserError, match=r"the outputs cannot be written \(No space left on "
                                        r"device\); the previous ones are left as they were"):
        summary.write_results(spec, cases, records, out)
    assert {name: (out / name).read_bytes() for name in names} == before
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]


def test_sigterm_during_local_workers_is_deferred_like_ctrl_c():
    from cosim.sweep.executors import _DeferredInterrupt

    with _DeferredInterrupt() as interrupt:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.05)
        assert interrupt.requested  # recorded, the process alive
        with pytest.raises(KeyboardInterrupt):
            interrupt.raise_if_requested()


def test_a_dask_address_with_a_trailing_newline_is_refused():
    from cosim.sweep.executors import parse_dask_option

    assert parse_dask_option("tcp://host:8786") == ("tcp://host:8786", None)
    for bad in ("tcp://host:8786\n", "local:2\n"):
        with pytest.raises(UserError):
            parse_dask_option(bad)


@pytest.mark.parametrize("argv", [
    ["design", "--json", "{models}/design.json"],
    ["export", "fmu", "--out", "{models}"],
    ["export", "onnx", "--out", "{models}"],
    ["train", "--quick", "--out", "{models}"],
    ["run", "square_cs", "--out", "{models}/runs"],
    ["export", "ssp", "square_cs", "--out", "{models}/../models/ssp"],
])
def test_no_output_lands_in_the_shipped_models_folder_without_update_shipped(argv, tmp_path,
                                                                            monkeypatch,
                                                                            capsys):
    """What every run reads by default (the estimators, design.json) changes only with
    ``--update-shipped``: an ``--out`` or ``--json`` naming that folder, or a folder under it,
    is refused before any work, naming the option, and the folder is left as it was."""
    import cosim.paths

    models = tmp_path / "pkg" / "models"
    shutil.copytree(cosim.paths.MODELS_DIR, models)
    before = {p.relative_to(models): p.read_bytes() for p in models.rglob("*") if p.is_file()}
    monkeypatch.setattr(cosim.paths, "MODELS_DIR", models)
    argv = [word.replace("{models}", str(models)) for word in argv]
    option = "--json" if "--json" in argv else "--out"
    assert main(argv) == 2
    message = capsys.readouterr().err
    assert message.startswith(f"cosim: error: {option} {argv[argv.index(option) + 1]}: is in "
                              "the toolchain's shipped models folder")
    assert "--update-shipped" in message and "Traceback" not in message
    after = {p.relative_to(models): p.read_bytes() for p in models.rglob("*") if p.is_file()}
    assert after == before


def test_the_compilers_temporary_files_go_with_the_builds_scratch_folder(tmp_path,
                                                                         monkeypatch):
    """An interrupt kills ``cc`` before it removes its temporary files; they are made in the
    build's scratch folder (``TMPDIR``), which goes whatever happens, so none is left in the
    system's temporary folder.  A ``cc`` on PATH that records its TMPDIR and leaves a file there
    (as a killed compiler does) shows both."""
    from cosim.fmu.build import build_plant_fmu

    real_cc = shutil.which("cc")
    tools = tmp_path / "tools"
    tools.mkdir()
    record = tmp_path / "tmpdir.txt"
    (tools / "cc").write_text(f'#!/bin/sh\necho "$TMPDIR" > "{record}"\n'
                              f'touch "$TMPDIR/ccLEFT.o"\nexec "{real_cc}" "$@"\n')
    (tools / "cc").chmod(0o755)
    monkeypatch.setenv("PATH", f"{tools}{os.pathsep}{os.environ['PATH']}")
    out = tmp_path / "out"
    fmu = build_plant_fmu(out)
    used = Path(record.read_text().strip())
    assert used.name == "cc-tmp" and used.parent.name.startswith(".pzt_stage.fmu.partial-")
    assert used.parent.parent == out and not used.parent.exists()
    assert sorted(p.name for p in out.iterdir()) == [fmu.name]


def test_a_build_cache_that_cannot_be_made_is_named_as_the_cache(tmp_path, monkeypatch, capsys):
    """A run builds its plant FMU in the cache: a cache folder that cannot be made is refused
    as the cache (with the variable that moves it), not as if the run's output were at fault,
    and the run's --out is not created."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("COSIM_BUILD_DIR", str(blocker / "cache"))
    assert main(["run", "square_cs", "--out", str(tmp_path / "results")]) == 2
    err = capsys.readouterr().err
    assert (f": {blocker / 'cache' / 'fmu'}: the cache of FMUs built on demand cannot be made "
            "(Not a directory); set COSIM_BUILD_DIR") in err
    assert "Traceback" not in err and not (tmp_path / "results").exists()
