"""cosim.files directly: bounded reads, JSON, output folders, file installs, temp folders,
ownership manifests (each refusal with its message)."""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from cosim import files
from cosim.errors import UserError
from hostile import writers_leftover


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                           capture_output=True, text=True, check=True)
    return int(child.stdout)


# --------------------------------------------------------------------------------------------
# reading


def test_bounded_reads_return_the_bytes_up_to_the_limit(tmp_path):
    data = np.random.default_rng(0).bytes(200_000)  # several chunks
    path = tmp_path / "data.bin"
    path.write_bytes(data)
    assert files.read_bytes_bounded(path, len(data)) == data
    link = tmp_path / "link.bin"
    link.symlink_to(path)
    assert files.read_bytes_bounded(link, len(data)) == data
    with pytest.raises(UserError) as refused:
        files.read_bytes_bounded(path, len(data) - 1, "reference CSV")
    assert str(refused.value) == (f"{path}: reference CSV has {len(data)} bytes; expected at "
                                  f"most {len(data) - 1}")


def test_bounded_reads_refuse_what_is_not_a_readable_regular_file(tmp_path):
    with pytest.raises(UserError) as missing:
        files.read_bytes_bounded(tmp_path / "none.toml", 10, "scenario")
    assert str(missing.value) == (f"{tmp_path / 'none.toml'}: cannot read scenario (No such file "
                                  "or directory)")
    with pytest.raises(UserError) as folder:
        files.read_bytes_bounded(tmp_path, 10, "scenario")
    assert str(folder.value) == (f"{tmp_path}: scenario is not a regular file (a folder, device, "
                                 "FIFO or socket); expected a file")
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    with pytest.raises(UserError, match="is not a regular file"):  # and never waits
        files.read_bytes_bounded(fifo, 10)


def test_text_and_toml_reads_refuse_what_is_not_text_or_not_toml(tmp_path):
    text = tmp_path / "t.toml"
    text.write_text('a = 1\n[b]\nc = "é"\n', encoding="utf-8")
    assert files.read_text_bounded(text, 100) == 'a = 1\n[b]\nc = "é"\n'
    assert files.read_toml(text) == {"a": 1, "b": {"c": "é"}}
    binary = tmp_path / "b.toml"
    binary.write_bytes(b"\xff\xfe\x00a")
    with pytest.raises(UserError) as not_text:
        files.read_toml(binary, "scenario file")
    assert str(not_text.value) == f"{binary}: scenario file is not a text file (expected UTF-8)"
    broken = tmp_path / "broken.toml"
    broken.write_text("a = = 1\n")
    with pytest.raises(UserError, match=rf"^{broken}: not valid TOML \("):
        files.read_toml(broken)
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(UserError) as nested:
        files.read_toml(deep, "sweep file", max_bytes=1_000_000)
    assert str(nested.value) == (f"{deep}: sweep file is nested too deeply (expected plain "
                                 "tables of values)")
    big = tmp_path / "big.toml"
    big.write_text("a = 1\n" * 200_000)
    with pytest.raises(UserError, match="expected at most 1048576$"):
        files.read_toml(big)


# --------------------------------------------------------------------------------------------
# JSON


def test_json_safe_gives_plain_json_types():
    value = {1: np.float32(0.5), "nan": math.nan, "inf": np.inf, "ints": np.arange(3),
             "flag": np.bool_(True), "nested": (np.int64(4), [np.float64(-1.5), None, "s"]),
             "bool": False, "int": 7}
    safe = files.json_safe(value)
    assert safe == {"1": 0.5, "nan": None, "inf": None, "ints": [0, 1, 2], "flag": True,
                    "nested": [4, [-1.5, None, "s"]], "bool": False, "int": 7}
    assert type(safe["flag"]) is bool and type(safe["nested"][0]) is int
    assert type(safe["1"]) is float and type(safe["ints"][0]) is int
    json.dumps(safe, allow_nan=False)


# --------------------------------------------------------------------------------------------
# output folders and files


def test_output_folders_are_made_and_proven_writable(tmp_path):
    deep = tmp_path / "a" / "b"
    assert files.check_writable_folder(deep) == deep and deep.is_dir()
    assert list(deep.iterdir()) == []  # the probe is gone
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(UserError) as refused:
        files.make_output_folder(a_file)
    assert str(refused.value) == f"{a_file}: exists and is not a folder; expected an output folder"
    with pytest.raises(UserError, match=rf"^{a_file / 'sub'}: cannot create the output folder "):
        files.make_output_folder(a_file / "sub")
    with pytest.raises(UserError, match=r"^/sys: output folder is not writable \("):
        files.check_writable_folder("/sys")


def test_an_output_folder_behind_a_broken_symbolic_link_says_so(tmp_path):
    """mkdir said only "File exists" for a dangling link (and "Too many levels of symbolic
    links" for a loop): the message says which link is broken and how."""
    dangling = tmp_path / "dl"
    dangling.symlink_to(tmp_path / "nowhere")
    (tmp_path / "loop1").symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(tmp_path / "loop1")
    for path, says in (
            (dangling, f"{dangling}: a symbolic link to a missing target"),
            (dangling / "sub", f"{dangling / 'sub'}: {dangling} is a symbolic link to a missing "
                               "target"),
            (tmp_path / "loop1", f"{tmp_path / 'loop1'}: a loop of symbolic links"),
            (tmp_path / "loop1" / "sub", f"{tmp_path / 'loop1' / 'sub'}: {tmp_path / 'loop1'} "
                                         "is a loop of symbolic links")):
        with pytest.raises(UserError) as refused:
            files.make_output_folder(path)
        assert str(refused.value) == f"{says}; expected an output folder"
    assert not (tmp_path / "nowhere").exists()
    assert files.broken_link(tmp_path / "missing" / "sub") is None  # missing, no link broken


def test_text_is_written_whole_in_utf8_and_files_are_installed_by_rename(tmp_path):
    target = tmp_path / "out" / "report.md"
    assert files.atomic_write_text(target, "µm ✓\n") == target
    assert target.read_bytes() == "µm ✓\n".encode("utf-8")
    assert sorted(p.name for p in target.parent.iterdir()) == ["report.md"]
    source = tmp_path / "done.bin"
    source.write_bytes(b"new")
    assert files.install_file(source, target) == target
    assert target.read_bytes() == b"new" and not source.exists()
    for occupied in (tmp_path / "folder", tmp_path / "link"):
        if occupied.name == "folder":
            occupied.mkdir()
        else:
            occupied.symlink_to(target)
        source.write_bytes(b"x")
        with pytest.raises(UserError) as refused:
            files.install_file(source, occupied)
        assert str(refused.value) == (f"{occupied}: exists and is not a regular file; not "
                                      "replaced (remove it or choose another path)")
    with pytest.raises(UserError, match=rf"^{tmp_path / 'missing' / 'x'}: cannot write \("):
        files.install_file(source, tmp_path / "missing" / "x")


def test_scratch_paths_are_fresh_and_dead_writers_leftovers_go(tmp_path):
    dead = _dead_pid()
    stale = writers_leftover(tmp_path / f".result.partial-{dead}-abcd1234")
    alive = writers_leftover(tmp_path / f".result.partial-{os.getpid()}-abcd1234")
    other = writers_leftover(tmp_path / f".other.partial-{dead}-abcd1234")
    path = files.scratch_path(tmp_path, "result")
    assert path.parent == tmp_path and path.name.startswith(f".result.partial-{os.getpid()}-")
    assert not path.exists() and not stale.exists() and alive.exists() and other.exists()
    assert files.scratch_path(tmp_path, "result") != path


def _marked(folder, pid):
    folder.mkdir()
    (folder / files.TEMP_MARKER_NAME).write_text(f"cosim work folder of process {pid}\n")
    return folder


def test_dead_processes_temp_folders_are_removed_and_fresh_ones_made(tmp_path):
    dead = _dead_pid()
    stale = _marked(tmp_path / f"cosim-x-{dead}-abc", dead)
    live = _marked(tmp_path / f"cosim-x-{os.getpid()}-abc", os.getpid())
    not_pid = tmp_path / "cosim-x-abc-def"
    not_pid.mkdir()
    a_file = tmp_path / f"cosim-x-{dead}-file"
    a_file.write_text("x")
    assert files.clean_stale_temp_folders("cosim-x-", tmp_path) == [stale]
    assert not stale.exists() and live.exists() and not_pid.exists() and a_file.exists()
    made = Path(files.temp_work_folder("cosim-test-files-"))
    # removed below only when it is where it must be: a wrong path handed back (a relative
    # "work", whose parent is the current folder) must not have its parent deleted by the test
    in_temp = made.is_absolute() and made.parent.parent == Path(tempfile.gettempdir())
    try:
        assert in_temp, made
        assert made.is_dir() and not any(made.iterdir()) and made.name == "work"
        holder = made.parent
        assert holder.name.startswith(f"cosim-test-files-{os.getpid()}-")
        assert sorted(p.name for p in holder.iterdir()) == [files.TEMP_MARKER_NAME, "work"]
        assert files._is_our_temp_folder(holder, str(os.getpid()))
    finally:
        if in_temp:
            files.remove_temp_work_folder(made)
    assert not made.parent.exists()


def test_a_users_folder_that_looks_like_a_dead_processes_work_folder_is_kept(tmp_path):
    """Only a folder with the toolchain's marker naming its pid is the toolchain's: a user's
    ``pzt_stage-2024-unzipped`` (process 2024 gone), one with a marker of another pid or a
    marker that is a link, are left with everything in them."""
    dead = _dead_pid()
    users = tmp_path / f"pzt_stage-{dead}-unzipped"
    users.mkdir()
    (users / "README.txt").write_text("notes")
    other_pid = _marked(tmp_path / f"pzt_stage-{dead}-other", dead + 1)
    linked = tmp_path / f"pzt_stage-{dead}-linked"
    linked.mkdir()
    (tmp_path / "elsewhere").write_text(f"cosim work folder of process {dead}\n")
    (linked / files.TEMP_MARKER_NAME).symlink_to(tmp_path / "elsewhere")
    ours = _marked(tmp_path / f"pzt_stage-{dead}-ours", dead)
    assert files.clean_stale_temp_folders("pzt_stage-", tmp_path) == [ours]
    assert (users / "README.txt").read_text() == "notes"
    assert other_pid.is_dir() and linked.is_dir() and not ours.exists()


# --------------------------------------------------------------------------------------------
# ownership: what the toolchain may replace


def _owned_folder(root: Path) -> Path:
    folder = root / "result"
    (folder / "sub").mkdir(parents=True)
    (folder / "a.json").write_text("{}")
    (folder / "sub" / "b.csv").write_text("1,2\n")
    files.write_manifest(folder)
    return folder


def test_the_manifest_lists_every_file_with_its_digest(tmp_path):
    folder = _owned_folder(tmp_path)
    doc = json.loads((folder / files.MANIFEST_NAME).read_text())
    assert doc == {"written_by": "cosim", "files": {
        "a.json": hashlib.sha256(b"{}").hexdigest(),
        "sub/b.csv": hashlib.sha256(b"1,2\n").hexdigest()}}
    assert files.ownership_problem(folder) is None


def test_ownership_problems_are_named(tmp_path):
    assert files.ownership_problem(tmp_path / "absent") is None
    link = tmp_path / "link"
    link.symlink_to(tmp_path)
    assert files.ownership_problem(link) == "is a symbolic link"
    a_file = tmp_path / "file"
    a_file.write_text("x")
    assert files.ownership_problem(a_file) == "is a file, not a folder the toolchain wrote"
    bare = tmp_path / "bare"
    bare.mkdir()
    assert files.ownership_problem(bare) == (f"has no {files.MANIFEST_NAME} (it was not written "
                                             "by cosim)")
    for bad in ('{"written_by": "other", "files": {}}', "[1]", "{", '{"written_by": "cosim"}'):
        (bare / files.MANIFEST_NAME).write_text(bad)
        assert files.ownership_problem(bare) == (
            f"has a {files.MANIFEST_NAME} that is not one cosim wrote (unreadable, or not its "
            "form)"), bad
    folder = _owned_folder(tmp_path / "one")
    for name in ("x1", "x2", "x3", "x4"):
        (folder / name).write_text("foreign")
    assert files.ownership_problem(folder) == ("holds file(s) cosim did not write (x1, x2, x3, "
                                               "...)")
    folder = _owned_folder(tmp_path / "two")
    (folder / "sub" / "b.csv").write_text("changed\n")
    assert files.ownership_problem(folder) == "holds sub/b.csv, changed since cosim wrote it"
    folder = _owned_folder(tmp_path / "three")
    (folder / "sub" / "link").symlink_to(tmp_path)
    assert files.ownership_problem(folder) == "holds sub/link, which cosim did not write"


def test_replacing_is_refused_early_for_special_or_foreign_targets(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for special in (".", "..", "/"):
        with pytest.raises(UserError, match="expected a sub-folder to write into"):
            files.check_replaceable(special)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    with pytest.raises(UserError) as refused:
        files.check_replaceable(foreign)
    assert str(refused.value) == (f"{foreign}: has no {files.MANIFEST_NAME} (it was not written "
                                  "by cosim); not replaced (move it away or choose another --out)")
    owned = _owned_folder(tmp_path / "mine")
    assert files.check_replaceable(owned) == owned
    assert files.check_replaceable(tmp_path / "new" / "out") == tmp_path / "new" / "out"
    with pytest.raises(UserError, match=r"^/sys/cosim-out: cannot be written \("):
        files.check_replaceable("/sys/cosim-out")


def test_the_default_names_in_read_messages_and_the_growth_check(tmp_path):
    big = tmp_path / "big.bin"
    big.write_bytes(b"x" * 10)
    with pytest.raises(UserError, match=f"^{big}: file has 10 bytes; expected at most 5$"):
        files.read_bytes_bounded(big, 5)
    with pytest.raises(UserError, match=f"^{big}: file has 10 bytes; expected at most 5$"):
        files.read_text_bounded(big, 5)
    with pytest.raises(UserError, match=f"^{big}: TOML file has 10 bytes; expected at most 5$"):
        files.read_toml(big, max_bytes=5)
    with pytest.raises(UserError, match=f"^{tmp_path / 'no.csv'}: cannot read reference "
                                        r"\(No such file or directory\)$"):
        files.read_text_bounded(tmp_path / "no.csv", 5, "reference")


def test_a_file_that_grows_while_read_is_refused(tmp_path, monkeypatch):
    """fstat says 100 bytes; the file then yields 200 000 (as a growing log would): the read
    stops at the limit, whatever the chunks."""
    path = tmp_path / "growing.bin"
    path.write_bytes(b"y" * 200_000)
    real_fstat = os.fstat

    class Small:
        def __init__(self, info):
            self.st_mode, self.st_size = info.st_mode, 100

    monkeypatch.setattr(files.os, "fstat", lambda fd: Small(real_fstat(fd)))
    with pytest.raises(UserError) as refused:
        files.read_bytes_bounded(path, 100_000, "log")
    assert str(refused.value) == f"{path}: log grew beyond 100000 bytes while read"


# --------------------------------------------------------------------------------------------
# single files into a user's folder (exports, a sweep's tables)


def test_an_owned_write_never_replaces_a_users_file(tmp_path):
    mine = tmp_path / "pzt_stage.fmu"
    mine.write_text("mine")
    with pytest.raises(UserError, match="pzt_stage.fmu: exists and is not listed in its "
                                        "folder's cosim-manifest.json as written by cosim; "
                                        "not replaced"):
        files.write_owned_bytes(mine, b"new")
    assert mine.read_text() == "mine"
    assert not (tmp_path / files.MANIFEST_NAME).exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pzt_stage.fmu"]  # no temp file left


def test_an_owned_write_replaces_what_it_wrote_and_lists_it(tmp_path):
    (tmp_path / "notes.txt").write_text("the user's")
    path = files.write_owned_bytes(tmp_path / "a.onnx", b"one")
    files.write_owned_bytes(path, b"two")  # its own, unchanged since: replaced
    assert path.read_bytes() == b"two"
    doc = json.loads((tmp_path / files.MANIFEST_NAME).read_text())
    assert doc == {"written_by": "cosim", "files": {},
                   "exports": {"a.onnx": hashlib.sha256(b"two").hexdigest()}}
    assert (tmp_path / "notes.txt").read_text() == "the user's"
    # the folder holds a file cosim did not write: it is not cosim's to replace as a whole
    assert "notes.txt" in files.ownership_problem(tmp_path)


def test_a_result_folder_that_received_an_export_is_not_replaced_as_a_whole(tmp_path):
    """Replacing it would delete the export: refused, naming the exported files."""
    target = tmp_path / "square_cs"
    with files.atomic_folder(target) as temp:
        (temp / "metrics.json").write_text("{}")
    assert files.ownership_problem(target) is None
    files.write_owned_bytes(target / "pzt_stage.fmu", b"fmu")
    files.write_owned_bytes(target / "sub" / "d.json", b"{}")
    assert files.ownership_problem(target) == (
        "holds file(s) exported into it (pzt_stage.fmu, sub/cosim-manifest.json, sub/d.json), "
        "which replacing the folder would delete")
    with pytest.raises(UserError, match="exported into it"):
        with files.atomic_folder(target) as temp:
            (temp / "metrics.json").write_text("{}")
    assert (target / "pzt_stage.fmu").read_bytes() == b"fmu"
    # its own result file is still the folder's: a single-file write may replace it, and it
    # then counts as an export
    files.write_owned_bytes(target / "metrics.json", b"{}")
    doc = json.loads((target / files.MANIFEST_NAME).read_text())
    assert set(doc["files"]) == set() and set(doc["exports"]) == {"metrics.json", "pzt_stage.fmu"}


def test_an_owned_write_locks_the_folder_and_its_parent(tmp_path, monkeypatch):
    """The parent's lock is the one a whole-folder write of the folder takes (atomic_folder):
    an export into a result folder and a run replacing that folder never interleave."""
    locked = []
    real = files._locked

    @files.contextmanager
    def recording(folder):
        locked.append(Path(folder))
        with real(folder):
            yield

    monkeypatch.setattr(files, "_locked", recording)
    folder = tmp_path / "results" / "square_cs"
    files.write_owned_bytes(folder / "pzt_stage.fmu", b"fmu")
    assert locked == [folder.resolve().parent, folder]


def test_an_owned_write_refuses_its_own_file_once_changed(tmp_path):
    path = files.write_owned_bytes(tmp_path / "summary.json", b"{}")
    path.write_bytes(b'{"edited": true}')
    with pytest.raises(UserError, match="changed since cosim wrote it"):
        files.write_owned_bytes(path, b"{}")
    assert path.read_bytes() == b'{"edited": true}'


def test_an_owned_write_refuses_a_folder_with_someone_elses_manifest(tmp_path):
    (tmp_path / files.MANIFEST_NAME).write_text('{"written_by": "someone"}')
    with pytest.raises(UserError, match=f"holds a {files.MANIFEST_NAME} that cosim did not "
                                        "write"):
        files.write_owned_bytes(tmp_path / "new.csv", b"x")
    assert not (tmp_path / "new.csv").exists()
    assert (tmp_path / files.MANIFEST_NAME).read_text() == '{"written_by": "someone"}'


def test_an_owned_install_follows_the_same_rule(tmp_path):
    mine = tmp_path / "square_cs.ssp"
    mine.write_text("mine")
    source = tmp_path / "built.ssp"
    source.write_bytes(b"archive")
    with pytest.raises(UserError, match="square_cs.ssp: exists and is not listed in its "
                                        "folder's cosim-manifest.json"):
        files.install_owned_file(source, mine)
    assert mine.read_text() == "mine" and source.exists()
    target = files.install_owned_file(source, tmp_path / "other.ssp")
    assert target.read_bytes() == b"archive"
    assert files.file_ownership_problem(target) is None


def test_the_shipped_models_folder_is_replaced_without_a_manifest(tmp_path, monkeypatch):
    """``--update-shipped`` (``shipped=True``): the files there are the toolchain's own
    (tracked by git)."""
    import cosim.paths

    shipped = tmp_path / "models"
    shipped.mkdir()
    (shipped / "estimator.onnx").write_bytes(b"old")
    monkeypatch.setattr(cosim.paths, "MODELS_DIR", shipped)
    files.write_owned_bytes(shipped / "estimator.onnx", b"new", shipped=True)
    assert (shipped / "estimator.onnx").read_bytes() == b"new"
    assert not (shipped / files.MANIFEST_NAME).exists()
    # shipped=True reaches the folder itself only, not a folder under it
    with pytest.raises(UserError, match="shipped models folder"):
        files.write_owned_bytes(shipped / "sub" / "x.onnx", b"new", shipped=True)
    assert sorted(p.name for p in shipped.iterdir()) == ["estimator.onnx"]


def _shipped_copy(tmp_path, monkeypatch):
    import cosim.paths

    shipped = tmp_path / "pkg" / "models"
    shipped.mkdir(parents=True)
    (shipped / "estimator.onnx").write_bytes(b"shipped")
    monkeypatch.setattr(cosim.paths, "MODELS_DIR", shipped)
    return shipped


@pytest.mark.parametrize("write", [
    lambda m: files.write_owned_bytes(m / "estimator.onnx", b"mine"),
    lambda m: files.write_owned_bytes(m / "new.json", b"mine"),
    lambda m: files.write_owned_bytes(m / "runs" / "new.json", b"mine"),
    lambda m: files.write_owned_bytes(m.parent / "models" / "estimator.onnx", b"mine"),
    lambda m: files.install_owned_file(m.parent / "source.bin", m / "plant.fmu"),
    lambda m: files.write_owned_set(m / "sweep", {"summary.csv": b"x"}),
    lambda m: files.write_owned_set(m, {"summary.csv": b"x"}),
    lambda m: files.check_file_replaceable(m / "design.json", "--json"),
    lambda m: files.check_replaceable(m / "square_cs"),
    lambda m: files.atomic_folder(m / "square_cs").__enter__(),
    lambda m: files.atomic_folder(m).__enter__(),
])
def test_no_writer_of_the_python_api_writes_into_the_shipped_models_folder(write, tmp_path,
                                                                           monkeypatch):
    """The rule the CLI states for ``--out``/``--json`` holds in the writers themselves, so a
    script that names the shipped ``models/`` folder (or a folder under it) is refused too,
    naming the path, and the folder is left as it was (no file, no folder made)."""
    shipped = _shipped_copy(tmp_path, monkeypatch)
    (shipped.parent / "source.bin").write_bytes(b"fmu")
    with pytest.raises(UserError) as refused:
        write(shipped)
    assert "is in the toolchain's shipped models folder" in str(refused.value)
    assert sorted(p.name for p in shipped.iterdir()) == ["estimator.onnx"]
    assert (shipped / "estimator.onnx").read_bytes() == b"shipped"


def test_the_shipped_models_rule_sees_through_a_link(tmp_path, monkeypatch):
    shipped = _shipped_copy(tmp_path, monkeypatch)
    link = tmp_path / "elsewhere"
    link.symlink_to(shipped, target_is_directory=True)
    assert files.shipped_models_problem(link / "estimator.onnx") is not None
    assert files.shipped_models_problem(link / "estimator.onnx", shipped=True) is None
    assert files.shipped_models_problem(tmp_path / "pkg" / "modelsX" / "a") is None
    assert files.shipped_models_problem(tmp_path / "pkg" / "a") is None


def test_a_failed_block_removes_the_folders_it_made_only_when_left_empty(tmp_path):
    made = tmp_path / "a" / "b" / "c"
    with pytest.raises(UserError):
        with files.removed_if_left_empty(made):
            made.mkdir(parents=True)
            raise UserError("refused")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # a, b and c: all made here
    kept = tmp_path / "kept"
    with pytest.raises(KeyboardInterrupt):
        with files.removed_if_left_empty(kept / "x"):
            (kept / "x").mkdir(parents=True)
            (kept / "x" / "record.json").write_text("{}")  # what finished is kept
            raise KeyboardInterrupt
    assert (kept / "x" / "record.json").exists()
    with files.removed_if_left_empty(tmp_path / "ok"):
        (tmp_path / "ok").mkdir()
    assert (tmp_path / "ok").is_dir()  # success: kept, even empty


def test_temporary_files_of_dead_writers_are_removed_and_held_ones_kept(tmp_path):
    """A writer killed between its write and its rename leaves ``.<name>.<pid>-<token>.tmp``:
    the next write into the folder removes it when the process is gone and nobody holds the
    file's lock (a writer holds it until its rename, so one in another PID namespace, whose pid
    looks gone from here, keeps its file)."""
    import fcntl

    dead = _dead_pid()
    stale = tmp_path / f".r.json.{dead}-0123abcd.tmp"
    stale.write_bytes(b"half")
    held = tmp_path / f".s.json.{dead}-4567cdef.tmp"
    held.write_bytes(b"being written")
    live = tmp_path / f".t.json.{os.getpid()}-89abcdef.tmp"
    live.write_bytes(b"mine")
    other = tmp_path / ".notes.tmp"
    other.write_text("a user's")
    with open(held, "rb") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        assert files.clean_stale_temporary_files(tmp_path) == [stale.name]
    assert held.exists() and live.exists() and other.exists() and not stale.exists()
    files.atomic_write_bytes(tmp_path / "r.json", b"{}")  # a write leaves no file of its own
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [held.name, live.name, other.name, "r.json"])


def test_a_set_with_a_users_file_in_the_way_writes_none_of_it(tmp_path):
    """write_owned_set checks every name before it writes any: a user's file of one of the
    names stops the whole set (exit 2 at the CLI), nothing of it written, no temporary left;
    files the toolchain wrote are replaced, and a stale one of its own removed."""
    out = tmp_path / "out"
    files.write_owned_set(out, {"a.csv": b"1", "vs_x.png": b"p"}, stale_pattern="vs_*.png")
    (out / "b.json").write_text("the user's")
    with pytest.raises(UserError, match="b.json"):
        files.write_owned_set(out, {"a.csv": b"2", "b.json": b"{}"}, stale_pattern="vs_*.png")
    assert (out / "a.csv").read_bytes() == b"1" and (out / "b.json").read_text() == "the user's"
    assert (out / "vs_x.png").exists()
    assert not [p.name for p in out.iterdir() if p.name.endswith(".tmp")]
    files.write_owned_set(out, {"a.csv": b"3"}, stale_pattern="vs_*.png")
    assert (out / "a.csv").read_bytes() == b"3" and not (out / "vs_x.png").exists()
    assert (out / "b.json").read_text() == "the user's"


def test_the_estimator_writers_refuse_the_shipped_models_folder_before_any_work(tmp_path,
                                                                               monkeypatch):
    """``train_all``, ``train_kalman_xgb`` and ``write_models`` refuse the shipped folder at
    once (no data drawn, no training: each would take minutes first) unless ``shipped``."""
    from cosim.estimators.export import write_models
    from cosim.estimators.kalman_xgb_training import train_kalman_xgb
    from cosim.estimators.training import train_all

    shipped = _shipped_copy(tmp_path, monkeypatch)

    class Model:
        def SerializeToString(self):
            return b"graph"

    for call in (lambda: train_all(shipped, 0, quick=True, progress=False),
                 lambda: train_kalman_xgb(shipped, 0, quick=True, progress=False),
                 lambda: write_models({"estimator.onnx": Model()}, shipped),
                 lambda: write_models({"estimator.onnx": Model()}, shipped / "sub", shipped=True)):
        with pytest.raises(UserError, match="shipped models folder"):
            call()
    assert sorted(p.name for p in shipped.iterdir()) == ["estimator.onnx"]
    assert (shipped / "estimator.onnx").read_bytes() == b"shipped"
    write_models({"estimator.onnx": Model()}, shipped, shipped=True)
    assert (shipped / "estimator.onnx").read_bytes() == b"graph"


def test_a_sweep_into_the_shipped_models_folder_is_refused_before_any_case(tmp_path,
                                                                           monkeypatch):
    """The case store makes its folders itself: the refusal comes before the first case (it
    came at the tables, after every case had written its record there)."""
    from cosim.sweep.run import run_sweep

    shipped = _shipped_copy(tmp_path, monkeypatch)

    class NoExecutor:
        def run(self, function, tasks):  # pragma: no cover - never reached
            raise AssertionError("a case ran")

    with pytest.raises(UserError, match="shipped models folder"):
        run_sweep([], shipped / "mystudy", NoExecutor(), progress=False)
    assert sorted(p.name for p in shipped.iterdir()) == ["estimator.onnx"]
