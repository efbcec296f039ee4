"""cosim.files: what the cleaning of dead writers' leftovers may delete, and the refusals'
exact conditions and messages (the cases the mutation testing of the module asked for).

The rule: the toolchain replaces or removes only what it wrote itself.  A hidden folder is a
dead writer's leftover only in the exact form its writers give it,
``.<name>.partial-<pid>-<token>`` or ``.<name>.old-<pid>-<token>`` with the token's 8 hex
digits; a temp folder only with the marker naming its pid.  Each test builds several entries
(iteration order is the file system's), so that one skipped never stops the cleaning of the
others."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from cosim import files
from hostile import writers_leftover


def _dead_pids(count: int) -> list[int]:
    """Pids of processes that have exited (and been reaped): ``count`` distinct ones."""
    pids: list[int] = []
    while len(pids) < count:
        child = subprocess.Popen([sys.executable, "-c", "pass"])
        child.wait(timeout=60)
        if child.pid not in pids and not files._process_alive(child.pid):
            pids.append(child.pid)
    return pids


def _folder(path: Path, note: str = "x") -> Path:
    path.mkdir()
    (path / "inside.txt").write_text(note)
    return path


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# --------------------------------------------------------------------------------------------
# hidden partial and old folders beside an output


def test_a_users_hidden_folders_that_resemble_leftovers_survive_a_write(tmp_path):
    """A user's ``.data.old-<n>-backup``, ``.photos.partial-<n>`` or ``.thesis.old-<n>-v2``
    (n the pid of a process now gone) beside an output folder are not leftovers of the
    toolchain: a whole-folder write there leaves them where they are, with their files, and
    does not rename one to ``thesis``."""
    dead = _dead_pids(1)[0]
    (tmp_path / "data").mkdir()
    users = [
        _folder(tmp_path / f".data.old-{dead}-backup", "precious"),
        _folder(tmp_path / f".photos.partial-{dead}"),
        _folder(tmp_path / f".thesis.old-{dead}-v2"),
        _folder(tmp_path / f".notes.partial-{dead}-0123abc"),  # 7 hex digits, not 8
        _folder(tmp_path / f".notes.partial-{dead}-0123abcd0"),  # 9
        _folder(tmp_path / f".notes.partial-{dead}-0123ABCD"),  # upper case: not a token
        _folder(tmp_path / f".notes.old-{dead}-0123abcd.bak"),
    ]
    with files.atomic_folder(tmp_path / "result") as temp:
        (temp / "metrics.json").write_text("{}")
    assert _names(tmp_path) == sorted(["data", "result"] + [p.name for p in users])
    assert (users[0] / "inside.txt").read_text() == "precious"
    files.clean_stale_folders(tmp_path)  # the same with every name at once
    files.clean_stale_folders(tmp_path, "data")
    assert _names(tmp_path) == sorted(["data", "result"] + [p.name for p in users])


def test_a_users_folder_named_exactly_as_a_dead_writers_is_left_alone(tmp_path):
    """The name alone does not make a leftover: a user's ``.result.partial-<pid>-<8 hex>`` (pid
    a process now gone) is removed only with the marker its writer put in it, naming that pid,
    and a ``.result.old-<pid>-<8 hex>`` only when the toolchain's manifest lists all it holds.
    Neither is removed, nor an old one renamed to its target, by a write or a cleaning."""
    dead = _dead_pids(2)
    marker = files.SCRATCH_MARKER_NAME
    users = [
        _folder(tmp_path / f".result.partial-{dead[0]}-0123abcd", "precious"),  # no marker
        _folder(tmp_path / f".gone.old-{dead[0]}-0123abcd", "precious"),  # no manifest: kept
    ]
    other_pid = _folder(tmp_path / f".result.partial-{dead[0]}-89abcdef")  # another's marker
    (other_pid / marker).write_bytes(f"cosim partial folder of process {dead[1]}\n".encode())
    longer = _folder(tmp_path / f".result.partial-{dead[0]}-4567cdef")  # the text and more
    (longer / marker).write_bytes(f"cosim partial folder of process {dead[0]}\nmine".encode())
    linked = _folder(tmp_path / f".result.partial-{dead[0]}-fedcba98")  # a link to the text
    (tmp_path / "text").write_bytes(f"cosim partial folder of process {dead[0]}\n".encode())
    (linked / marker).symlink_to(tmp_path / "text")
    folder_marker = _folder(tmp_path / f".result.partial-{dead[0]}-76543210")
    (folder_marker / marker).mkdir()  # a folder of the marker's name
    added = writers_leftover(tmp_path / f".result.old-{dead[1]}-0123abcd")
    (added / "mine.txt").write_text("added since")  # a result the user has added to
    users += [other_pid, longer, linked, folder_marker, added]
    before = _names(tmp_path)
    with files.atomic_folder(tmp_path / "result") as temp:
        (temp / "metrics.json").write_text("{}")
    files.clean_stale_folders(tmp_path)
    assert _names(tmp_path) == sorted(before + ["result"])
    assert all((p / "inside.txt").exists() for p in users)
    assert (users[0] / "inside.txt").read_text() == "precious"


def test_a_writers_partial_folder_is_its_own_by_marker_then_by_manifest(tmp_path):
    """While the body writes, the partial folder carries the marker naming this process; the
    finished folder has neither the marker nor a manifest entry for it.  A dead writer's
    partial folder whose manifest was written (the marker then gone) is still its own."""
    seen = []
    with files.atomic_folder(tmp_path / "result") as temp:
        seen.append((temp / files.SCRATCH_MARKER_NAME).read_bytes())
        (temp / "metrics.json").write_text("{}")
    assert seen == [f"cosim partial folder of process {os.getpid()}\n".encode()]
    assert _names(tmp_path / "result") == [files.MANIFEST_NAME, "metrics.json"]
    assert files.ownership_problem(tmp_path / "result") is None
    dead = _dead_pids(1)[0]
    manifested = _folder(tmp_path / f".result.partial-{dead}-0123abcd")
    files.write_manifest(manifested)
    files.clean_stale_folders(tmp_path)
    assert _names(tmp_path) == ["result"]


def test_a_scratch_folder_carries_its_marker_and_leaves_nothing(tmp_path):
    with files.scratch_folder(tmp_path, "loop.ssp") as folder:
        assert _names(folder) == [files.SCRATCH_MARKER_NAME]
        assert files._toolchains_leftover(folder, "partial", os.getpid())  # noqa: SLF001
        assert not files._toolchains_leftover(folder, "partial", os.getpid() + 1)  # noqa: SLF001
    assert _names(tmp_path) == []
    made = files.make_scratch_folder(tmp_path / ".x.partial-1-0123abcd")
    files.unmark_scratch_folder(made)
    files.unmark_scratch_folder(made)  # twice: nothing to remove is no error
    assert _names(made) == []


def test_only_dead_writers_leftovers_of_the_exact_form_are_cleaned_whatever_the_order(
        tmp_path):
    """Several leftovers to clean among several entries to skip (a user's folder, a file and a
    link of the leftover form, a live writer's, a held one): however the folder lists them,
    every skipped entry leaves the cleaning of the later ones going."""
    dead = _dead_pids(6)
    (tmp_path / "my-run").mkdir()  # the target exists: its dead writers' folders go
    stale = [writers_leftover(tmp_path / f".my-run.partial-{pid}-0123abcd") for pid in dead[:3]]
    stale += [writers_leftover(tmp_path / f".my-run.old-{pid}-89abcdef") for pid in dead[3:]]
    # a target whose own name holds the marks: the pid is the last one's
    stale.append(writers_leftover(
        tmp_path / f".a.partial-1-0123abcd.old-2.partial-{dead[0]}-fedcba98"))
    kept = [
        _folder(tmp_path / f".my-run.backup-{dead[0]}-0123abcd"),
        _folder(tmp_path / f"my-run.partial-{dead[0]}-0123abcd"),  # not hidden
        writers_leftover(tmp_path / f".my-run.partial-{os.getpid()}-0123abcd"),  # live writer's
        _folder(tmp_path / f".my-run.partial-{dead[1]}-{dead[2]}"),  # no token
    ]
    a_file = tmp_path / f".my-run.partial-{dead[1]}-aaaabbbb"
    a_file.write_text("a file of the form: not a folder")
    link = tmp_path / f".my-run.partial-{dead[2]}-ccccdddd"
    link.symlink_to(tmp_path / "my-run")
    held = writers_leftover(tmp_path / f".my-run.partial-{dead[3]}-eeeeffff")
    holder = files.hold_folder(held)
    try:
        files.clean_stale_folders(tmp_path)
    finally:
        os.close(holder)
    assert _names(tmp_path) == sorted(["my-run", a_file.name, link.name, held.name]
                                      + [p.name for p in kept])
    assert (tmp_path / "my-run").is_dir() and not any((tmp_path / "my-run").iterdir())


def test_the_cleaning_of_one_name_leaves_the_leftovers_of_others(tmp_path):
    dead = _dead_pids(4)
    for other in ("run", "my-run-2", "my", "my-run.old"):
        writers_leftover(tmp_path / f".{other}.partial-{dead[0]}-0123abcd")
    ours = [writers_leftover(tmp_path / f".my-run.partial-{pid}-0123abcd") for pid in dead]
    files.clean_stale_folders(tmp_path, "my-run")
    assert not any(p.exists() for p in ours)
    assert _names(tmp_path) == sorted(f".{other}.partial-{dead[0]}-0123abcd"
                                      for other in ("run", "my-run-2", "my", "my-run.old"))


def test_a_link_named_as_a_dead_writers_old_folder_is_not_put_back(tmp_path):
    """Not even when it points to a folder the toolchain wrote (its manifest listing all it
    holds), nor one named as a partial folder to a folder with the dead writer's marker: a link
    is not followed."""
    dead = _dead_pids(1)[0]
    users = _folder(tmp_path / "users")
    files.write_manifest(users)
    marked = writers_leftover(tmp_path / f".kept.partial-{dead}-0123abcd")
    link = tmp_path / f".gone.old-{dead}-0123abcd"
    link.symlink_to(users)
    partial_link = tmp_path / f".kept2.partial-{dead}-0123abcd"
    partial_link.symlink_to(marked)
    holder = files.hold_folder(marked)  # the folder it points to is held: itself kept
    try:
        files.clean_stale_folders(tmp_path)
    finally:
        os.close(holder)
    assert _names(tmp_path) == sorted([link.name, partial_link.name, marked.name, "users"])
    assert link.is_symlink() and partial_link.is_symlink()
    assert _names(marked) == [files.SCRATCH_MARKER_NAME, "inside.txt"]


def test_a_users_folder_of_a_writers_name_listed_first_leaves_the_cleaning_going(tmp_path,
                                                                                   monkeypatch):
    """The folders listed in name order, a user's before and after each leftover: every
    leftover goes, every user's folder stays."""
    dead = _dead_pids(1)[0]
    names = [f".{c}.partial-{dead}-0123abcd" for c in "abcdef"]
    users = [_folder(tmp_path / name) for name in names[::2]]
    ours = [writers_leftover(tmp_path / name) for name in names[1::2]]
    listed = Path.iterdir
    monkeypatch.setattr(Path, "iterdir", lambda self: iter(sorted(listed(self))))
    files.clean_stale_folders(tmp_path)
    assert _names(tmp_path) == [p.name for p in users] and not any(p.exists() for p in ours)


def test_a_marker_that_cannot_be_read_makes_no_leftover(tmp_path, monkeypatch):
    dead = _dead_pids(1)[0]
    leftover = writers_leftover(tmp_path / f".r.partial-{dead}-0123abcd")
    real_open = Path.open

    def refusing_open(self, *args, **kwargs):
        if self.name == files.SCRATCH_MARKER_NAME:
            raise PermissionError(13, "Permission denied")
        return real_open(self, *args, **kwargs)

    monkeypatch.setattr(Path, "open", refusing_open)
    files.clean_stale_folders(tmp_path)
    assert _names(leftover) == [files.SCRATCH_MARKER_NAME, "inside.txt"]


def test_a_scratch_folder_whose_marker_cannot_be_written_is_not_left(tmp_path, monkeypatch):
    def refuse(folder):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files, "mark_scratch_folder", refuse)
    with pytest.raises(OSError, match="No space left"):
        files.make_scratch_folder(tmp_path / ".r.partial-1-0123abcd")
    assert _names(tmp_path) == []


def test_a_dead_writers_old_folder_is_put_back_under_its_own_name(tmp_path):
    """The target's name is all before the last ``.old-<pid>-<token>``, dashes and marks in it
    included: ``.my-run.old-1.old-<pid>-<token>`` comes back as ``my-run.old-1``."""
    dead = _dead_pids(2)
    first = writers_leftover(tmp_path / f".my-run.old-1.old-{dead[0]}-0123abcd", "first")
    second = writers_leftover(tmp_path / f".b-2.partial-3.old-{dead[1]}-0123abcd", "second")
    files.clean_stale_folders(tmp_path)
    assert _names(tmp_path) == ["b-2.partial-3", "my-run.old-1"]
    assert (tmp_path / "my-run.old-1" / "inside.txt").read_text() == "first"
    assert (tmp_path / "b-2.partial-3" / "inside.txt").read_text() == "second"
    assert not first.exists() and not second.exists()


# --------------------------------------------------------------------------------------------
# locks and processes


def test_a_folder_or_file_nobody_can_hold_is_not_held(tmp_path, monkeypatch):
    """_held: a path that is gone is held by nobody; so is one whose lock cannot be taken for
    another reason than another's lock (no locks on this file system)."""
    import errno
    import fcntl

    assert files._held(tmp_path / "gone") is False
    assert files._held(tmp_path / "gone.tmp", folder=False) is False
    holder = files.hold_folder(tmp_path)
    try:
        assert files._held(tmp_path) is True
    finally:
        os.close(holder)
    assert files._held(tmp_path) is False

    def no_locks(fd, operation):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(files.fcntl, "flock", no_locks)
    assert files._held(tmp_path) is False
    assert fcntl.LOCK_NB  # (the module's own fcntl is the one patched)


def test_asking_whether_a_process_is_alive_sends_it_no_signal():
    import signal

    received = []
    previous = signal.signal(signal.SIGHUP, lambda signum, frame: received.append(signum))
    try:
        assert files._process_alive(os.getpid()) is True
    finally:
        signal.signal(signal.SIGHUP, previous)
    assert received == []


def test_folder_lock_excludes_another_lock_of_the_folder(tmp_path):
    import fcntl

    with files.folder_lock(tmp_path):
        fd = os.open(tmp_path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            with pytest.raises(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
    fd = os.open(tmp_path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# temp folders and temporary files


def _marked(folder: Path, pid: int) -> Path:
    folder.mkdir()
    (folder / files.TEMP_MARKER_NAME).write_text(f"cosim work folder of process {pid}\n")
    (folder / "work").mkdir()
    return folder


def test_dead_processes_temp_folders_go_and_every_other_entry_stays(tmp_path):
    dead = _dead_pids(4)
    stale = [_marked(tmp_path / f"cosim-x-{pid}-abc", pid) for pid in dead]
    # the pid is what follows the prefix up to the first dash; the rest is any suffix
    stale.append(_marked(tmp_path / f"cosim-x-{dead[0]}-a-b", dead[0]))
    kept = [
        _marked(tmp_path / f"cosim-x-{os.getpid()}-abc", os.getpid()),  # alive
        _marked(tmp_path / f"cosim-x-{dead[1]}-other", dead[2]),  # another pid's marker
        _folder(tmp_path / f"cosim-x-{dead[1]}-unmarked"),
        _folder(tmp_path / "cosim-x-abc-def"),  # no pid
        _folder(tmp_path / f"cosim-x-{dead[1]}x-def"),
    ]
    target = _marked(tmp_path / "elsewhere", dead[3])
    for pid in dead:
        a_file = tmp_path / f"cosim-x-{pid}-file"
        a_file.write_text("x")
        link = tmp_path / f"cosim-x-{pid}-link"
        link.symlink_to(target)
        kept += [a_file, link]
    removed = files.clean_stale_temp_folders("cosim-x-", tmp_path)
    assert sorted(removed) == sorted(stale)
    assert _names(tmp_path) == sorted(["elsewhere"] + [p.name for p in kept])
    assert (target / files.TEMP_MARKER_NAME).is_file()


def test_a_temp_folder_that_cannot_be_removed_wholly_does_not_stop_the_cleaning(
        tmp_path, monkeypatch):
    """A file the machine refuses to remove (as an immutable one would be) stays; no error."""
    dead = _dead_pids(1)[0]
    stale = _marked(tmp_path / f"cosim-x-{dead}-abc", dead)
    (stale / "work" / "stuck.bin").write_text("x")
    real_unlink = os.unlink

    def refuse_stuck(path, *args, **kwargs):
        if os.fspath(path).endswith("stuck.bin"):
            raise PermissionError(1, "Operation not permitted")
        return real_unlink(path, *args, **kwargs)

    monkeypatch.setattr(os, "unlink", refuse_stuck)
    assert files.clean_stale_temp_folders("cosim-x-", tmp_path) == [stale]
    monkeypatch.undo()
    assert (stale / "work" / "stuck.bin").exists()
    assert not (stale / files.TEMP_MARKER_NAME).exists()


def test_a_new_temp_work_folder_first_removes_the_dead_ones_of_its_prefix(tmp_path):
    import tempfile
    import uuid

    prefix = f"cosim-test-mutants-{uuid.uuid4().hex[:8]}-"
    dead = _dead_pids(1)[0]
    stale = _marked(Path(tempfile.gettempdir()) / f"{prefix}{dead}-abc", dead)
    made = Path(files.temp_work_folder(prefix))
    try:
        assert made.parent.parent == Path(tempfile.gettempdir())
        assert not stale.exists()
    finally:
        if made.is_absolute() and made.parent.parent == Path(tempfile.gettempdir()):
            files.remove_temp_work_folder(made)
        if stale.exists():
            import shutil
            shutil.rmtree(stale)
    assert not made.parent.exists()
    files.remove_temp_work_folder(made)  # removing it again does nothing, and raises nothing


def test_dead_writers_temporary_files_go_and_links_folders_and_live_ones_stay(tmp_path):
    """Eight of each: dead writers' files (removed), and links, folders, files of another form,
    live writers' files (kept), so that whatever the listing's order a kept one comes before a
    removed one."""
    import fcntl

    dead = _dead_pids(8)
    stale = []
    for i, pid in enumerate(dead):
        path = tmp_path / f".r{i}.json.{pid}-0123abcd.tmp"
        path.write_text("half")
        stale.append(path.name)
    target = tmp_path / "mine.json"
    target.write_text("the user's")
    kept = [target]
    for i, pid in enumerate(dead):
        link = tmp_path / f".l{i}.json.{pid}-89abcdef.tmp"
        link.symlink_to(target)
        kept.append(link)
        kept.append(_folder(tmp_path / f".f{i}.json.{pid}-89abcdef.tmp"))
        other = tmp_path / f".n{i}.json.{pid}-89ABCDEF.tmp"  # not the form: upper-case token
        other.write_text("x")
        live = tmp_path / f".v{i}.json.{os.getpid()}-89abcdef.tmp"  # this process: alive
        live.write_text("being written")
        kept += [other, live]
    held = tmp_path / f".h.json.{dead[0]}-4567cdef.tmp"  # a pid gone, its lock held
    held.write_text("being written")
    kept.append(held)
    with open(held, "rb") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        assert sorted(files.clean_stale_temporary_files(tmp_path)) == sorted(stale)
    assert _names(tmp_path) == sorted(p.name for p in kept)
    assert all(p.is_symlink() for p in kept if p.name.startswith(".l"))
    assert target.read_text() == "the user's"


# --------------------------------------------------------------------------------------------
# single files: what is not replaced, and the messages


def test_a_file_write_refuses_a_folder_or_a_link_and_names_a_failed_write(tmp_path):
    refusal = "exists and is not a regular file; not replaced (remove it or choose another path)"
    folder = _folder(tmp_path / "folder")
    target = tmp_path / "target.json"
    target.write_text("the user's")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    dangling = tmp_path / "dangling.json"
    dangling.symlink_to(tmp_path / "nowhere")
    for occupied in (folder, link, dangling):
        with pytest.raises(files.UserError) as refused:
            files.atomic_write_bytes(occupied, b"new")
        assert str(refused.value) == f"{occupied}: {refusal}"
    assert link.is_symlink() and target.read_text() == "the user's"
    assert dangling.is_symlink() and not (tmp_path / "nowhere").exists()
    assert (folder / "inside.txt").read_text() == "x"
    with pytest.raises(files.UserError, match=r"^/sys/cosim-mutants\.json: cannot write \("):
        files.atomic_write_bytes("/sys/cosim-mutants.json", b"{}")


def test_a_new_file_is_written_only_where_nothing_is(tmp_path, monkeypatch):
    path = files.write_new_file(tmp_path / "doc.md", b"text")
    assert path == tmp_path / "doc.md" and path.read_bytes() == b"text"
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o644 & ~umask
    with pytest.raises(files.UserError) as exists:
        files.write_new_file(path, b"other")
    assert str(exists.value) == f"{path}: exists; not replaced"
    dangling = tmp_path / "dangling.md"
    dangling.symlink_to(tmp_path / "nowhere.md")
    with pytest.raises(files.UserError) as linked:
        files.write_new_file(dangling, b"x", exists="is in the way")
    assert str(linked.value) == f"{dangling}: is in the way"
    assert not (tmp_path / "nowhere.md").exists() and path.read_bytes() == b"text"
    with pytest.raises(files.UserError) as missing:
        files.write_new_file(tmp_path / "no" / "doc.md", b"x")
    assert str(missing.value) == (f"{tmp_path / 'no' / 'doc.md'}: cannot be written (No such "
                                  "file or directory)")
    real_fdopen = os.fdopen

    class Full:
        def __init__(self, handle):
            self.handle = handle

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.handle.close()

        def write(self, data):
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, "fdopen", lambda fd, mode: Full(real_fdopen(fd, mode)))
    with pytest.raises(files.UserError) as full:
        files.write_new_file(tmp_path / "big.md", b"x" * 100)
    assert str(full.value) == f"{tmp_path / 'big.md'}: cannot be written (No space left on device)"
    assert not (tmp_path / "big.md").exists()


def test_a_byte_order_mark_before_the_toml_is_read_past(tmp_path):
    path = tmp_path / "s.toml"
    path.write_bytes("\ufeffa = 1\n".encode("utf-8"))
    assert files.read_toml(path) == {"a": 1}


def test_a_read_that_fails_after_the_open_names_the_file_and_the_reason(tmp_path, monkeypatch):
    path = tmp_path / "data.csv"
    path.write_text("1,2\n")

    def failing(error):
        def read(fd, size):
            raise error
        return read

    monkeypatch.setattr(files.os, "read", failing(OSError(5, "Input/output error")))
    with pytest.raises(files.UserError) as refused:
        files.read_bytes_bounded(path, 100, "reference")
    assert str(refused.value) == f"{path}: cannot read reference (Input/output error)"
    monkeypatch.setattr(files.os, "read", failing(OSError("the device went away")))
    with pytest.raises(files.UserError) as refused:  # no strerror: the error's own text
        files.read_bytes_bounded(path, 100, "reference")
    assert str(refused.value) == f"{path}: cannot read reference (the device went away)"


# --------------------------------------------------------------------------------------------
# what a whole-folder write may replace


def test_the_current_folder_given_by_its_own_path_is_refused(tmp_path, monkeypatch):
    message = ("expected a sub-folder to write into, not the current, parent or root folder")
    work = _folder(tmp_path / "work")
    monkeypatch.chdir(work)
    for special in (work, Path("."), Path(".."), Path("/")):
        with pytest.raises(files.UserError) as refused:
            files.check_replaceable(special)
        assert str(refused.value) == f"{special}: {message}"
    assert (work / "inside.txt").read_text() == "x"


def test_a_folder_name_is_refused_exactly_when_its_hidden_sibling_would_not_fit(tmp_path):
    """The hidden folder is ``.<name>.partial-<pid>-<8 hex digits>``: 19 bytes and the pid's
    digits more than the name.  A name of NAME_MAX minus those bytes is written; one byte more
    is refused, naming the sizes (in bytes: "é" is two)."""
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    extra = 19 + len(str(os.getpid()))
    fits = "é" * 10 + "a" * (name_max - extra - 20)
    assert len(fits.encode()) == name_max - extra
    with files.atomic_folder(tmp_path / fits) as temp:
        (temp / "metrics.json").write_text("{}")
    assert (tmp_path / fits / "metrics.json").read_text() == "{}"
    too_long = fits + "b"
    for check in (files.check_replaceable, files.atomic_folder):
        with pytest.raises(files.UserError) as refused:
            with check(tmp_path / too_long):
                pass
        assert str(refused.value) == (
            f"{tmp_path / too_long}: the folder name is {name_max - extra + 1} bytes; with the "
            f"hidden temporary folder's {extra} more it exceeds this file system's {name_max} "
            "(choose a shorter name)")
    assert _names(tmp_path) == [fits]


def _owned(root: Path) -> Path:
    folder = root / "result"
    with files.atomic_folder(folder) as temp:
        (temp / "a.json").write_text("{}")
        (temp / "sub").mkdir()
        (temp / "sub" / "b.csv").write_text("1,2\n")
    return folder


def test_ownership_problems_name_at_most_three_files(tmp_path):
    three = _owned(tmp_path / "three")
    for name in ("x1", "x2", "x3"):
        (three / name).write_text("the user's")
    assert files.ownership_problem(three) == "holds file(s) cosim did not write (x1, x2, x3)"
    exported = _owned(tmp_path / "exported")
    for name in ("e1.fmu", "e2.fmu", "e3.fmu", "e4.fmu"):
        files.write_owned_bytes(exported / name, b"fmu")
    assert files.ownership_problem(exported) == (
        "holds file(s) exported into it (e1.fmu, e2.fmu, e3.fmu, ...), which replacing the "
        "folder would delete")


def test_a_users_empty_folder_or_file_beside_an_export_is_not_the_toolchains(tmp_path):
    empty = _owned(tmp_path / "empty")
    (empty / "sub" / "mine").mkdir()
    assert files.ownership_problem(empty) == "holds the folder sub/mine/, which cosim did not write"
    beside = _owned(tmp_path / "beside")
    files.write_owned_bytes(beside / "sub" / "d.json", b"{}")
    (beside / "sub" / "notes.txt").write_text("the user's")  # not among the sub-folder's exports
    assert files.ownership_problem(beside) == "holds file(s) cosim did not write (sub/notes.txt)"
    foreign = _owned(tmp_path / "foreign")
    (foreign / "sub" / files.MANIFEST_NAME).write_text('{"written_by": "someone", "files": {}}')
    (foreign / "sub" / "theirs.csv").write_text("x")
    assert files.ownership_problem(foreign) == (
        f"holds file(s) cosim did not write (sub/{files.MANIFEST_NAME}, sub/theirs.csv)")


# --------------------------------------------------------------------------------------------
# single files into a user's folder


def test_file_ownership_problems_are_named_exactly(tmp_path, monkeypatch):
    folder = _folder(tmp_path / "folder")
    target = tmp_path / "t.bin"
    target.write_bytes(b"x")
    link = tmp_path / "link.bin"
    link.symlink_to(target)
    for occupied in (folder, link):
        assert files.file_ownership_problem(occupied) == "exists and is not a regular file"
    path = files.write_owned_bytes(tmp_path / "out" / "s.json", b"{}")
    path.write_bytes(b"[]")
    assert files.file_ownership_problem(path) == "changed since cosim wrote it"
    # a manifest that is a link (even to one the toolchain wrote) is not the toolchain's
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / files.MANIFEST_NAME).symlink_to(tmp_path / "out" / files.MANIFEST_NAME)
    assert files.file_ownership_problem(linked / "new.bin") == (
        f"its folder holds a {files.MANIFEST_NAME} that cosim did not write")
    real_open = os.open

    def unreadable(path, flags, *args, **kwargs):
        if Path(path) == tmp_path / "out":
            raise PermissionError(13, "Permission denied")
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(files.os, "open", unreadable)
    assert files.file_ownership_problem(tmp_path / "out" / "new.bin") == (
        "its folder cannot be opened to lock it (Permission denied)")
    with pytest.raises(files.UserError) as refused:
        files.write_owned_bytes(tmp_path / "out" / "new.bin", b"x")
    assert str(refused.value) == (f"{tmp_path / 'out' / 'new.bin'}: cannot be written "
                                  "(Permission denied)")


def test_every_owned_write_names_the_option_to_change(tmp_path):
    mine = tmp_path / "pzt_stage.fmu"
    mine.write_text("mine")
    source = tmp_path / "built.fmu"
    source.write_bytes(b"fmu")
    problem = f"exists and is not listed in its folder's {files.MANIFEST_NAME} as written by cosim"
    writes = [
        (lambda **o: files.write_owned_bytes(mine, b"new", **o)),
        (lambda **o: files.install_owned_file(source, mine, **o)),
        (lambda **o: files.check_file_replaceable(mine, **o)),
        (lambda **o: files.write_owned_set(tmp_path, {"a.csv": b"1", mine.name: b"new"}, **o)),
    ]
    for write in writes:
        for option, shown in (({}, "--out"), ({"option": "--fmu"}, "--fmu")):
            with pytest.raises(files.UserError) as refused:
                write(**option)
            assert str(refused.value) == (f"{mine}: {problem}; not replaced (move it away or "
                                          f"choose another {shown})")
    assert mine.read_text() == "mine" and source.read_bytes() == b"fmu"
    assert not (tmp_path / "a.csv").exists()


def test_a_set_that_fails_says_whether_the_previous_files_are_left(tmp_path, monkeypatch):
    out = tmp_path / "out"
    files.write_owned_set(out, {"a.csv": b"1", "b.csv": b"1"})

    def full(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    with pytest.raises(files.UserError) as before:
        files.write_owned_set(out, {"a.csv": b"2", "b.csv": b"2"})
    assert str(before.value) == (f"{out}: the outputs cannot be written (No space left on "
                                 "device); the previous ones are left as they were")
    monkeypatch.undo()
    assert (out / "a.csv").read_bytes() == b"1" and (out / "b.csv").read_bytes() == b"1"

    def broken(src, dst):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(files.os, "replace", broken)
    with pytest.raises(files.UserError) as during:
        files.write_owned_set(out, {"a.csv": b"3"})
    assert str(during.value) == f"{out}: the outputs cannot be written (Input/output error)"
    monkeypatch.undo()
    assert _names(out) == sorted([files.MANIFEST_NAME, "a.csv", "b.csv"])  # no temporary left


def test_only_unchanged_files_the_toolchain_wrote_are_removed_and_unlisted(tmp_path):
    """remove_owned_files: in name order, each matching file is removed when the manifest
    lists it (among the whole-folder write's files or the exports) with the digest it has; a
    user's file, a changed one, a link or a folder put in a listed file's place, and the names
    kept stay.  The manifest then lists what is left."""
    import hashlib
    import json

    folder = tmp_path / "sweep"
    with files.atomic_folder(folder) as temp:
        for name in ("vs_b.png", "vs_d.png", "vs_e.png", "vs_f.png", "vs_g.png", "vs_h.png",
                     "table.csv"):
            (temp / name).write_bytes(name.encode())
    files.write_owned_bytes(folder / "vs_c.png", b"export")
    (folder / "vs_a.png").write_text("the user's")  # first in name order
    (folder / "vs_d.png").write_text("changed")
    (folder / "vs_e.png").unlink()
    (folder / "vs_e.png").symlink_to(folder / "table.csv")
    (folder / "vs_f.png").unlink()
    (folder / "vs_f.png").mkdir()
    removed = files.remove_owned_files(folder, "vs_*.png", keep={"vs_h.png"})
    assert removed == ["vs_b.png", "vs_c.png", "vs_g.png"]
    assert _names(folder) == sorted([files.MANIFEST_NAME, "table.csv", "vs_a.png", "vs_d.png",
                                     "vs_e.png", "vs_f.png", "vs_h.png"])
    doc = json.loads((folder / files.MANIFEST_NAME).read_text())
    digest = {name: hashlib.sha256(name.encode()).hexdigest()
              for name in ("vs_d.png", "vs_e.png", "vs_f.png", "vs_h.png", "table.csv")}
    assert doc == {"written_by": "cosim", "files": digest, "exports": {}}
    assert files.remove_owned_files(folder, "vs_*.png", keep={"vs_h.png"}) == []
    assert files.remove_owned_files(tmp_path / "none", "*") == []
    (folder / files.MANIFEST_NAME).write_text('{"written_by": "someone"}')
    assert files.remove_owned_files(folder, "*") == []
    assert (folder / "table.csv").exists()


# --------------------------------------------------------------------------------------------
# removing an old folder that the machine refuses in part


def test_what_cannot_be_removed_of_an_old_folder_is_named_once(tmp_path, monkeypatch, capsys):
    old = tmp_path / ".run.old-1-0123abcd"
    (old / "sub").mkdir(parents=True)
    (old / "gone.txt").write_text("x")
    (old / "sub" / "stuck.bin").write_text("x")
    files._remove_or_warn(_folder(tmp_path / "plain"), "the previous results")
    assert capsys.readouterr().err == "" and not (tmp_path / "plain").exists()
    real_unlink = os.unlink

    def refuse_stuck(path, *args, **kwargs):
        if os.fspath(path).endswith("stuck.bin"):
            raise PermissionError(1, "Operation not permitted")
        return real_unlink(path, *args, **kwargs)

    def gone_meanwhile(path, *args, **kwargs):  # another cleaner removed it first
        real_unlink(path, *args, **kwargs)
        raise FileNotFoundError(2, "No such file or directory")

    raced = _folder(tmp_path / "raced")
    monkeypatch.setattr(os, "unlink", gone_meanwhile)
    files._remove_or_warn(raced, "the previous results")
    assert capsys.readouterr().err == "" and not raced.exists()  # nothing stayed
    monkeypatch.setattr(os, "unlink", refuse_stuck)
    files._remove_or_warn(old, "the previous results")
    monkeypatch.undo()
    assert (old / "sub" / "stuck.bin").exists() and not (old / "gone.txt").exists()
    assert capsys.readouterr().err == (
        f"cosim: warning: {old}: the previous results could not be removed wholly: "
        f"{old / 'sub' / 'stuck.bin'} (Operation not permitted); remove it by hand\n")


def test_a_writers_folder_loses_its_proof_last_so_a_kill_midway_leaves_it_cleanable(
        tmp_path, monkeypatch):
    """``shutil.rmtree`` goes in the file system's order and may remove the marker or the
    manifest first; a kill then left a folder nothing would ever clean.  The toolchain removes
    its folders with the proofs last: interrupted after its first file, the folder still
    carries them, and the next cleaning removes it."""
    dead = _dead_pids(1)[0]
    for kind in ("partial", "old"):
        folder = writers_leftover(tmp_path / f".r{kind}.{kind}-{dead}-0123abcd")
        for i in range(5):
            (folder / f"f{i}.txt").write_text("x")
        if kind == "old":
            files.write_manifest(folder)
        removed: list[str] = []
        real_unlink = Path.unlink

        def unlink_then_die(self, missing_ok=False):
            real_unlink(self, missing_ok=missing_ok)
            removed.append(self.name)
            if len(removed) == 1:
                raise KeyboardInterrupt  # stands for the kill

        monkeypatch.setattr(Path, "unlink", unlink_then_die)
        with pytest.raises(KeyboardInterrupt):
            files.remove_own_folder(folder)
        monkeypatch.setattr(Path, "unlink", real_unlink)
        assert removed[0] not in (files.MANIFEST_NAME, files.SCRATCH_MARKER_NAME)
        (tmp_path / f"r{kind}").mkdir()  # the target is there: the leftover is to go
        files.clean_stale_folders(tmp_path, f"r{kind}")
        assert not folder.exists(), kind
    order: list[str] = []
    folder = writers_leftover(tmp_path / f".z.partial-{dead}-0123abcd")
    files.write_manifest(folder)
    real_unlink = Path.unlink
    monkeypatch.setattr(Path, "unlink", lambda self, missing_ok=False: (
        order.append(self.name), real_unlink(self, missing_ok=missing_ok)))
    files.remove_own_folder(folder)
    assert order[-2:] == [files.MANIFEST_NAME, files.SCRATCH_MARKER_NAME] and not folder.exists()


def test_the_marker_is_never_written_through_a_link(tmp_path):
    """A link named as the marker in a folder being marked (a damaged cache entry) is replaced
    by the marker; the file it pointed to is left as it was."""
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    folder = tmp_path / "entry"
    folder.mkdir()
    (folder / files.SCRATCH_MARKER_NAME).symlink_to(notes)
    files.mark_scratch_folder(folder)
    assert notes.read_text() == "mine"
    marker = folder / files.SCRATCH_MARKER_NAME
    assert not marker.is_symlink()
    assert marker.read_bytes() == f"cosim partial folder of process {os.getpid()}\n".encode()


def test_what_the_machine_refuses_in_a_removal_is_noted_and_the_rest_goes(tmp_path,
                                                                           monkeypatch):
    """:func:`remove_own_folder` notes each refusal as ``path (reason)`` and goes on: a file it
    may not unlink, a folder it may not list, a folder it may not remove; without a list to
    note into it raises nothing.  A proof that is not there (a partial folder past its
    manifest has no marker) is no refusal."""
    folder = tmp_path / ".r.partial-1-0123abcd"
    folder.mkdir()
    for name in ("a.txt", "b.txt", "keep.txt"):
        (folder / name).write_text("x")
    (folder / "sub").mkdir()
    (folder / "sub" / "c.txt").write_text("x")
    files.write_manifest(folder)
    real_unlink = Path.unlink

    def refuse(self, missing_ok=False):
        if self.name == "keep.txt":
            raise PermissionError(1, "Operation not permitted", str(self))
        return real_unlink(self, missing_ok=missing_ok)

    monkeypatch.setattr(Path, "unlink", refuse)
    refused: list[str] = []
    files.remove_own_folder(folder, refused)
    assert refused == [f"{folder / 'keep.txt'} (Operation not permitted)",
                       f"{folder} ({os.strerror(39)})"]
    assert _names(folder) == ["keep.txt"]
    files.remove_own_folder(folder)  # no list: noted nowhere, raised never
    monkeypatch.setattr(Path, "unlink", real_unlink)
    files.remove_own_folder(folder, refused := [])
    assert refused == [] and not folder.exists()


def test_a_folder_that_cannot_be_listed_or_removed_is_noted(tmp_path, monkeypatch):
    folder = tmp_path / "f"
    folder.mkdir()
    real_iterdir, real_rmdir = Path.iterdir, Path.rmdir

    def no_listing(self):
        if self == folder:
            raise PermissionError(13, "Permission denied", str(self))
        return real_iterdir(self)

    monkeypatch.setattr(Path, "iterdir", no_listing)
    files.remove_own_folder(folder, refused := [])
    assert refused == [f"{folder} (Permission denied)"] and folder.is_dir()
    monkeypatch.setattr(Path, "iterdir", real_iterdir)

    def no_rmdir(self):
        raise OSError(16, "Device or resource busy", str(self))

    monkeypatch.setattr(Path, "rmdir", no_rmdir)
    files.remove_own_folder(folder, refused := [])
    assert refused == [f"{folder} (Device or resource busy)"]
    monkeypatch.setattr(Path, "rmdir", real_rmdir)


def test_a_link_given_for_removal_is_not_followed(tmp_path):
    users = _folder(tmp_path / "users", "precious")
    link = tmp_path / ".l.partial-1-0123abcd"
    link.symlink_to(users)
    files.remove_own_folder(link, refused := [])
    assert refused == [] and link.is_symlink()
    assert (users / "inside.txt").read_text() == "precious"
