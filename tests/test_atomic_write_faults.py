"""Fault injection for the writers that must never leave a half-written result.

:func:`cosim.files.atomic_folder` (a run's or the report's folder) and
:func:`cosim.files.atomic_write_bytes` (each sweep record, ``cases.csv``, ``summary.json``):

- a failure *between* the two renames of ``atomic_folder`` (the old folder moved aside, the new
  one not yet in place) puts the old folder back;
- a process killed (SIGKILL, no clean-up of its own) in the middle of the body, between the two
  renames, or after a record's bytes are written but before its rename, leaves the previous
  result readable where it was (or nothing, for a new record), never a partial one; the next
  writer cleans what the dead one left.

The kills are not timed: the child process kills itself at the exact point, from a hook on the
call that comes next (``os.replace``, ``os.fsync``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from cosim import files
from cosim.paths import PROJECT_ROOT
from cosim.sweep import run as sweep_run
from hostile import writers_leftover


def _tree(folder: Path) -> dict[str, bytes]:
    """The result files of a folder (its manifest, written by atomic_folder, aside)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != files.MANIFEST_NAME}


def _record(case_hash: str, rmse_um: float) -> dict:
    """A well-formed ok record (the store refuses others on load)."""
    return sweep_run.make_record({"case_hash": case_hash, "scenario": {}}, "ok", "",
                                 {"rmse_um": rmse_um}, 0.0, 0.0)


@pytest.fixture
def previous(tmp_path):
    """``tmp_path/out/run`` holding a complete earlier result."""
    target = tmp_path / "out" / "run"
    with files.atomic_folder(target) as temp:
        (temp / "metrics.json").write_text('{"rmse_um": 1.0}')
        (temp / "timeseries.csv").write_text("t_s,y_um\n0,0\n")
    return target


def _siblings(target: Path) -> list[str]:
    return sorted(p.name for p in target.parent.iterdir())


# --------------------------------------------------------------------------------------------
# atomic_folder: failures raised in-process


def test_a_failure_between_the_two_renames_puts_the_old_folder_back(previous, monkeypatch):
    before = _tree(previous)
    real_replace = os.replace
    calls = []

    def failing_second_rename(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if len(calls) == 2:  # target -> .old went through; .partial -> target fails
            raise OSError(28, "No space left on device")
        real_replace(src, dst)

    monkeypatch.setattr(files.os, "replace", failing_second_rename)
    with pytest.raises((OSError, files.UserError), match="No space left|disk is full"):
        with files.atomic_folder(previous) as temp:
            (temp / "metrics.json").write_text('{"rmse_um": 2.0}')
    monkeypatch.setattr(files.os, "replace", real_replace)
    assert calls[0][0] == "run" and calls[0][1].startswith(f".run.old-{os.getpid()}")
    assert calls[1][0].startswith(f".run.partial-{os.getpid()}") and calls[1][1] == "run"
    assert _tree(previous) == before
    assert _siblings(previous) == ["run"]


def test_a_failure_in_the_body_leaves_the_old_folder_and_no_partial_one(previous):
    before = _tree(previous)
    with pytest.raises(KeyboardInterrupt):
        with files.atomic_folder(previous) as temp:
            (temp / "metrics.json").write_text("{")
            raise KeyboardInterrupt
    assert _tree(previous) == before and _siblings(previous) == ["run"]


def test_a_complete_write_replaces_the_folder_and_leaves_nothing_else(previous):
    with files.atomic_folder(previous) as temp:
        (temp / "new.txt").write_text("new")
    assert _tree(previous) == {"new.txt": b"new"}
    assert "new.txt" in (previous / files.MANIFEST_NAME).read_text()
    assert _siblings(previous) == ["run"]


# --------------------------------------------------------------------------------------------
# Killed writers (SIGKILL at a chosen point, in a child process)

CHILD = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from cosim import files
    from cosim.sweep import run as core

    point, target = sys.argv[1], Path(sys.argv[2])

    def die(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGKILL)

    if point == "body":
        with files.atomic_folder(target) as temp:
            (temp / "metrics.json").write_text('{"rmse_um": 2.0}')
            (temp / "timeseries.csv").write_text("t_s,y_um\\n0,")
            die()
    elif point == "between_renames":
        real_replace, calls = os.replace, []
        def replace_then_die(src, dst):
            calls.append(src)
            if len(calls) == 2:
                die()
            real_replace(src, dst)
        files.os.replace = replace_then_die
        with files.atomic_folder(target) as temp:
            (temp / "metrics.json").write_text('{"rmse_um": 2.0}')
    elif point == "record_before_rename":
        core.os.fsync = die  # the bytes are in the temporary file; the rename is next
        core.CaseStore(target).save(core.make_record({"case_hash": "abc", "scenario": {}},
                                                     "ok", "", {"rmse_um": 2.0}, 0.0, 0.0))
    print("not killed")
""")


def _run_child_until_killed(point: str, target: Path) -> None:
    result = subprocess.run([sys.executable, "-c", CHILD, point, str(target)],
                            cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == -signal.SIGKILL, (result.returncode, result.stdout,
                                                  result.stderr[-2000:])


def test_a_writer_killed_in_its_body_leaves_the_old_folder_and_the_next_cleans_up(previous):
    before = _tree(previous)
    _run_child_until_killed("body", previous)
    assert _tree(previous) == before
    leftovers = [n for n in _siblings(previous) if n != "run"]
    assert len(leftovers) == 1 and leftovers[0].startswith(".run.partial-")
    files.clean_stale_folders(previous.parent, "run")
    assert _siblings(previous) == ["run"] and _tree(previous) == before


def test_a_writer_killed_between_the_renames_has_its_old_folder_restored(previous):
    before = _tree(previous)
    _run_child_until_killed("between_renames", previous)
    assert not previous.exists()  # the kill fell after target -> .old
    names = _siblings(previous)
    assert any(n.startswith(".run.old-") for n in names), names
    files.clean_stale_folders(previous.parent, "run")  # what the next write does first
    assert _siblings(previous) == ["run"] and _tree(previous) == before
    with files.atomic_folder(previous) as temp:  # and the next write then goes through
        (temp / "x").write_text("x")
    assert _tree(previous) == {"x": b"x"} and _siblings(previous) == ["run"]


# --------------------------------------------------------------------------------------------
# Sweep records


def test_a_sweep_record_killed_before_its_rename_leaves_the_previous_record(tmp_path):
    store = sweep_run.CaseStore(tmp_path)
    store.save(_record("abc", 1.0))
    before = store.path("abc").read_bytes()
    _run_child_until_killed("record_before_rename", tmp_path)
    assert store.path("abc").read_bytes() == before
    assert store.load("abc")["metrics"]["rmse_um"] == 1.0
    # the dead writer's temporary file is not a record (the store reads only <hash>.json)
    assert sorted(p.name for p in store.folder.glob("*.json")) == ["abc.json"]


def test_a_new_sweep_record_killed_before_its_rename_is_absent_not_partial(tmp_path):
    _run_child_until_killed("record_before_rename", tmp_path)
    store = sweep_run.CaseStore(tmp_path)
    assert not store.path("abc").exists() and store.load("abc") is None


def test_a_failed_record_rename_leaves_the_old_record_and_no_temporary_file(tmp_path,
                                                                            monkeypatch):
    store = sweep_run.CaseStore(tmp_path)
    store.save(_record("abc", 1.0))

    def no_rename(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(sweep_run.os, "replace", no_rename)
    with pytest.raises((OSError, files.UserError)):
        store.save(_record("abc", 2.0))
    monkeypatch.undo()
    assert json.loads(store.path("abc").read_text())["metrics"]["rmse_um"] == 1.0
    assert sorted(p.name for p in store.folder.iterdir()) == ["abc.json"]


# --------------------------------------------------------------------------------------------
# Output folders and the clean-up of dead writers' leftovers


def test_make_output_folder_creates_parents_or_names_the_folder_and_the_reason(tmp_path):
    nested = tmp_path / "a" / "b" / "c"
    assert files.make_output_folder(nested) == nested and nested.is_dir()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(files.UserError) as refused:
        files.make_output_folder(blocker / "sub")
    assert str(refused.value) == f"{blocker / 'sub'}: cannot create the output folder " \
                                 "(Not a directory)"


def test_process_alive_for_a_running_and_a_finished_child():
    echo = "import sys\nfor line in sys.stdin:\n    print(line, end='', flush=True)"
    child = subprocess.Popen([sys.executable, "-c", echo], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert files._process_alive(child.pid) is True
        child.stdin.write("still there?\n")
        child.stdin.flush()
        assert child.stdout.readline() == "still there?\n"  # asking did not signal it
    finally:
        child.stdin.close()
        child.wait(timeout=60)
        child.stdout.close()
    assert files._process_alive(child.pid) is False


def test_process_alive_when_not_allowed_to_signal_it(monkeypatch):
    def refused(pid, signum):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(files.os, "kill", refused)
    assert files._process_alive(12345) is True  # someone else's live process


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait(timeout=60)
    return child.pid


def test_clean_stale_folders_removes_only_dead_writers_leftovers(tmp_path):
    name = "my-run"  # a name with a dash: the PID is what follows the last one
    (tmp_path / name).mkdir()
    dead = [_dead_pid() for _ in range(4)]
    for pid in dead:  # as the writers leave them: .<name>.<kind>-<pid>-<8 hex digits>
        writers_leftover(tmp_path / f".{name}.partial-{pid}-0123abcd")
        writers_leftover(tmp_path / f".{name}.old-{pid}-4567cdef")
    live = writers_leftover(tmp_path / f".{name}.partial-{os.getpid()}-89abcdef")
    odd = tmp_path / f".{name}.partial-abc-0123abcd"
    odd.mkdir()
    files.clean_stale_folders(tmp_path, name)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([name, live.name, odd.name])


def test_a_dead_writers_old_folder_comes_back_only_when_the_target_is_missing(tmp_path):
    pid = _dead_pid()
    old = writers_leftover(tmp_path / f".run.old-{pid}-0123abcd", "old")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.json").write_text("new")
    files.clean_stale_folders(tmp_path, "run")  # the target exists: the old copy is dropped
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
    assert (tmp_path / "run" / "metrics.json").read_text() == "new"
