"""Files and folders the toolchain reads and writes: bounded reads, atomic writes, ownership.

Reading (:func:`read_bytes_bounded`, :func:`read_text_bounded`, :func:`read_toml`)
    Only regular files are read (a FIFO, a device such as ``/dev/zero`` or a folder is refused
    without blocking), at most ``max_bytes`` of them; a deeply nested TOML document, malformed
    TOML or non-UTF-8 text is a :class:`~cosim.errors.UserError` naming the file.

Writing a file (:func:`atomic_write_bytes`, :func:`atomic_write_text`)
    Through a hidden temporary sibling ``.<name>.<pid>-<token>.tmp``, flushed and renamed into
    place; on any error the temporary file is removed and the previous file is left as it was.
    Only a regular file (never a folder or a symbolic link) is replaced.

Writing a folder (:func:`atomic_folder`)
    Into a hidden sibling ``.<name>.partial-<pid>-<token>``, renamed into place only when the
    body finished.  Every folder written this way carries :data:`MANIFEST_NAME`, the list of
    the files the toolchain put there; an existing folder is replaced only when it has that
    manifest and holds nothing else (the toolchain replaces only what it wrote itself).  A
    user's file added to such a folder, a folder without the manifest, a file or a symbolic
    link at the target are refused with a :class:`~cosim.errors.UserError` (exit 2) and left
    untouched.  The swap of the old and new folder happens under an exclusive lock of the parent
    folder (``flock``), so concurrent writers of the same folder never fail and the last one to
    finish wins; no ``.old`` folder survives a write.  What a killed writer (SIGKILL, power loss)
    leaves behind -- the hidden partial folder of a process that no longer exists -- is removed
    by the next write in the same parent folder, and only when it is provably the toolchain's:
    a partial folder carries :data:`SCRATCH_MARKER_NAME` (naming its process) from the moment
    it is made until its manifest is written, and an ``.old`` folder is a previous result whose
    manifest still lists all it holds.  A user's folder that happens to have a writer's name is
    left alone.

Writing a file into a user's folder (:func:`write_owned_bytes`, :func:`install_owned_file`)
    The exports and the other single-file outputs (an FMU, an SSP, estimator files, a sweep's
    tables) go into folders that may hold the user's own files.  An existing file there is
    replaced only when the folder's :data:`MANIFEST_NAME` lists it with the digest it has now
    (the toolchain wrote it and nobody changed it since); each file written is added to that
    manifest among its ``exports``, and a folder holding an export is not replaced as a whole
    (a new run there would delete it).  The write and a whole-folder write of the same folder
    hold the same lock (the folder's parent's).  :func:`check_file_replaceable` refuses the
    same before work starts.  The shipped ``models/`` folder is the toolchain's own and gets
    no manifest; every writer here refuses a path in it or under it
    (:func:`shipped_models_problem`), except a file directly in it written with
    ``shipped=True`` (what ``--update-shipped`` passes, in a source checkout).

Every ``OSError`` of a write (read-only folder or mount, full disk, a path that is a file) is a
:class:`~cosim.errors.UserError` naming the path.

Working folders (:func:`scratch_folder`, :func:`temp_work_folder`)
    Hidden ``.<name>.partial-<pid>-<token>`` folders beside an output, and ``<prefix><pid>-*``
    folders in the system temp folder (FMU extractions); those of dead processes are removed by
    the next one made.

JSON (:func:`json_safe`)
    Plain JSON types for numpy scalars and arrays; non-finite floats become ``None``.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import math
import os
import re
import secrets
import shutil
import stat
import tomllib
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import numpy as np

from cosim.errors import UserError

__all__ = [
    "MANIFEST_NAME", "MAX_TOML_BYTES", "SCRATCH_MARKER_NAME", "TEMP_MARKER_NAME", "atomic_folder",
    "atomic_write_bytes",
    "atomic_write_text", "broken_link", "check_file_replaceable", "check_replaceable", "check_writable_folder",
    "clean_stale_folders", "clean_stale_temp_folders", "clean_stale_temporary_files",
    "folder_lock", "hold_folder", "file_ownership_problem", "install_file",
    "handled_signals", "install_owned_file", "interrupts_deferred", "json_safe",
    "make_output_folder",
    "ownership_problem", "read_bytes_bounded", "read_text_bounded", "read_toml",
    "make_scratch_folder", "mark_scratch_folder", "remove_own_folder", "remove_owned_files", "remove_temp_work_folder",
    "refuse_shipped_models", "removed_if_left_empty", "scratch_folder", "scratch_path",
    "shipped_models_problem",
    "unmark_scratch_folder",
    "temp_work_folder", "write_manifest", "write_owned_bytes", "write_owned_set",
]

#: The file that marks a folder as written by the toolchain (and lists what it wrote there).
MANIFEST_NAME = "cosim-manifest.json"
#: Largest scenario, sweep or design TOML file read, bytes.
MAX_TOML_BYTES = 1024 * 1024
_CHUNK_BYTES = 1 << 16


# --------------------------------------------------------------------------------------------
# Reading


def _reason(exc: OSError) -> str:
    return exc.strerror or str(exc)


def read_bytes_bounded(path: Path | str, max_bytes: int, what: str = "file") -> bytes:
    """The bytes of the regular file ``path``, refused beyond ``max_bytes``.

    The file is opened without blocking (a FIFO never waits for a writer) and checked to be a
    regular file before anything is read; a symbolic link is followed to its target, which must
    be a regular file too.

    Raises
    ------
    UserError
        Missing or unreadable, not a regular file, or larger than ``max_bytes``.
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise UserError(f"{path}: cannot read {what} ({_reason(exc)})") from None
    except ValueError as exc:  # a NUL character, or one the file system encoding cannot write
        raise UserError(f"{str(path)!r}: cannot read {what} (not a file name this system "
                        f"can open: {exc})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise UserError(f"{path}: {what} is not a regular file (a folder, device, FIFO or "
                            "socket); expected a file")
        if info.st_size > max_bytes:
            raise UserError(f"{path}: {what} has {info.st_size} bytes; expected at most "
                            f"{max_bytes}")
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, _CHUNK_BYTES)
            if not chunk:
                break
            total += len(chunk)
            if total > max_bytes:
                raise UserError(f"{path}: {what} grew beyond {max_bytes} bytes while read")
            chunks.append(chunk)
        return b"".join(chunks)
    except OSError as exc:
        raise UserError(f"{path}: cannot read {what} ({_reason(exc)})") from None
    finally:
        os.close(fd)


def read_text_bounded(path: Path | str, max_bytes: int, what: str = "file") -> str:
    """:func:`read_bytes_bounded` decoded as UTF-8 (a UserError when it is not)."""
    data = read_bytes_bounded(path, max_bytes, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise UserError(f"{path}: {what} is not a text file (expected UTF-8)") from None


def read_toml(path: Path | str, what: str = "TOML file", max_bytes: int = MAX_TOML_BYTES) -> dict:
    """Parse the TOML file ``path`` (bounded, regular files only).

    Raises
    ------
    UserError
        Unreadable, not a regular file, too large, not UTF-8, not valid TOML, or nested too
        deeply for the parser.
    """
    text = read_text_bounded(path, max_bytes, what)
    # a byte-order mark (some editors on Windows write one) is not TOML: read past it
    text = text.removeprefix("\ufeff")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    except RecursionError:
        raise UserError(f"{path}: {what} is nested too deeply (expected plain tables of "
                        "values)") from None


# --------------------------------------------------------------------------------------------
# JSON


def json_safe(value):
    """Plain JSON types: numpy scalars and arrays become numbers and lists, NaN/inf ``None``."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


# --------------------------------------------------------------------------------------------
# Writing: folders to write into


def broken_link(path: Path | str) -> str | None:
    """What makes ``path`` unreachable through a symbolic link, said for a message: ``"a
    symbolic link to a missing target"`` or ``"a loop of symbolic links"`` when ``path`` is
    one, ``"<p> is ..."`` when its nearest-the-root broken link is its folder ``p``; None when
    no symbolic link on the way is broken (``path`` itself may still be missing)."""
    path = Path(path)
    for part in (*reversed(path.parents), path):
        if not part.is_symlink():
            continue
        try:
            os.stat(part)
        except OSError as exc:
            what = ("a loop of symbolic links" if exc.errno == errno.ELOOP
                    else "a symbolic link to a missing target")
            return what if part == path else f"{part} is {what}"
    return None


def make_output_folder(path: Path | str) -> Path:
    """Create ``path`` (and its parents) or raise a UserError naming it."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{path}: exists and is not a folder; expected an output folder")
    if not path.exists():
        problem = broken_link(path)  # mkdir said only "File exists" (or "Too many levels")
        if problem is not None:
            raise UserError(f"{path}: {problem}; expected an output folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{path}: cannot create the output folder ({_reason(exc)})") from None
    return path


@contextmanager
def removed_if_left_empty(path: Path | str) -> Iterator[None]:
    """Remove ``path``, and the parents made with it, when the block fails and leaves them
    empty: a refused command writes nothing, not even its output folder."""
    missing = []
    folder = Path(path)
    while not folder.exists() and not folder.is_symlink() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    try:
        yield
    except BaseException:
        for made in missing:  # the deepest first
            try:
                made.rmdir()
            except OSError:
                break
        raise


#: ``os.open`` flags of a file that must be new: never an existing file, never through a link.
NEW_FILE_FLAGS = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


def write_new_file(path: Path | str, data: bytes, exists: str = "exists; not replaced") -> Path:
    """Write ``data`` into ``path``, which must not exist yet (:data:`NEW_FILE_FLAGS`: not over a
    file that appeared since a check, not through a link, a dangling one included); a failed
    write leaves no partial file.  UserError naming the path (``exists`` says why when it
    exists)."""
    path = Path(path)
    try:
        descriptor = os.open(path, NEW_FILE_FLAGS, 0o644)
    except FileExistsError:
        raise UserError(f"{path}: {exists}") from None
    except OSError as exc:
        raise UserError(f"{path}: cannot be written ({_reason(exc)})") from None
    try:
        with os.fdopen(descriptor, "wb") as handle:
            handle.write(data)
    except OSError as exc:
        path.unlink(missing_ok=True)
        raise UserError(f"{path}: cannot be written ({_reason(exc)})") from None
    return path


def check_writable_folder(path: Path | str) -> Path:
    """Create ``path`` and prove it writable by writing and removing a probe file.

    Used before work starts (a sweep checks its folder before its first case runs).
    """
    path = make_output_folder(path)
    probe = path / f".cosim-probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        with open(probe, "wb") as handle:
            handle.write(b"0")
            handle.flush()
            os.fsync(handle.fileno())
    except OSError as exc:
        raise UserError(f"{path}: output folder is not writable ({_reason(exc)})") from None
    finally:
        try:
            probe.unlink()
        except OSError:
            pass
    return path


def _write_error(path: Path, exc: OSError) -> UserError:
    if exc.errno == errno.ENOSPC:
        return UserError(f"{path}: cannot write: the disk is full")
    return UserError(f"{path}: cannot write ({_reason(exc)})")


def _token() -> str:
    return f"{os.getpid()}-{secrets.token_hex(4)}"


# --------------------------------------------------------------------------------------------
# Writing: files


def atomic_write_bytes(path: Path | str, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary sibling and a rename.

    Raises
    ------
    UserError
        ``path`` is a folder or a symbolic link (not replaced), or the write failed (the old
        file is then left as it was and no temporary file remains).
    """
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise UserError(f"{path}: exists and is not a regular file; not replaced (remove it or "
                        "choose another path)")
    parent = make_output_folder(path.parent)
    tmp = parent / f".{path.name}.{_token()}.tmp"
    try:
        with _write_temporary(tmp, data):
            os.replace(tmp, path)
    except OSError as exc:
        raise _write_error(path, exc) from None
    finally:
        try:
            tmp.unlink()
        except OSError:
            pass
    return path


def atomic_write_text(path: Path | str, text: str) -> Path:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    return atomic_write_bytes(path, text.encode("utf-8"))


# --------------------------------------------------------------------------------------------
# Writing: folders


@contextmanager
def _write_temporary(tmp: Path, data: bytes) -> Iterator[None]:
    """Write and sync the new file ``tmp`` (``.<name>.<pid>-<token>.tmp``), and hold a lock on
    it until the block (its rename) ends: what :func:`clean_stale_temporary_files` tells a
    live writer by, where the pid cannot (another PID namespace)."""
    with open(tmp, "xb") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
        yield


_TEMPORARY_FILE = re.compile(r"\..+\.(\d+)-[0-9a-f]{8}\.tmp")


def clean_stale_temporary_files(folder: Path | str) -> list[str]:
    """Remove the temporary files (``.<name>.<pid>-<token>.tmp``) that writers killed before
    their rename left in ``folder``: those of a process that is gone and whose lock nobody
    holds (a live writer holds it until its rename).  Returns the names removed."""
    removed = []
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return removed
    for entry in entries:
        match = _TEMPORARY_FILE.fullmatch(entry.name)
        if match is None or entry.is_symlink() or not entry.is_file():
            continue
        if _process_alive(int(match.group(1))) or _held(entry, folder=False):
            continue
        try:
            entry.unlink()
            removed.append(entry.name)
        except OSError:
            pass
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: A writer's hidden folder, exactly as :func:`atomic_folder` and :func:`scratch_path` name it:
#: ``.<x>.partial-<pid>-<token>`` (the new folder) or ``.<x>.old-<pid>-<token>`` (the one it
#: replaces), the token 8 hex digits (:func:`_token`).  Nothing else is a leftover: a user's
#: ``.data.old-2023-backup`` is not.
_LEFTOVER_FOLDER = re.compile(r"\.(.+)\.(partial|old)-(\d+)-[0-9a-f]{8}")


#: The file a writer's hidden partial folder holds from the moment it is made
#: (:func:`make_scratch_folder`) until the folder is whole (its manifest written, or its
#: content moved on): with the pid of its folder's name inside, the proof that a dead
#: writer's leftover is the toolchain's and not a user's folder of the same name.
SCRATCH_MARKER_NAME = ".cosim-partial"


def _scratch_marker_text(pid: int) -> bytes:
    return f"cosim partial folder of process {pid}\n".encode()


def make_scratch_folder(folder: Path | str) -> Path:
    """Make the hidden partial folder ``folder`` (a :func:`scratch_path`) with its
    :data:`SCRATCH_MARKER_NAME` in it; nothing is left when either fails (OSError)."""
    folder = Path(folder)
    folder.mkdir()
    try:
        mark_scratch_folder(folder)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return folder


def mark_scratch_folder(folder: Path | str) -> None:
    """Put this process's :data:`SCRATCH_MARKER_NAME` into ``folder``: a file of that name
    there, or a link (never followed: what it points to is left alone), is replaced."""
    marker = Path(folder) / SCRATCH_MARKER_NAME
    marker.unlink(missing_ok=True)
    descriptor = os.open(marker, NEW_FILE_FLAGS, 0o644)
    with os.fdopen(descriptor, "wb") as handle:
        handle.write(_scratch_marker_text(os.getpid()))


def unmark_scratch_folder(folder: Path | str) -> None:
    """Remove ``folder``'s :data:`SCRATCH_MARKER_NAME`: its content goes on to be an output."""
    (Path(folder) / SCRATCH_MARKER_NAME).unlink(missing_ok=True)


def _carries_marker(folder: Path, name: str, text: bytes) -> bool:
    """Whether ``folder/name`` is a regular file whose content is ``text`` exactly."""
    marker = folder / name
    if marker.is_symlink() or not marker.is_file():
        return False
    try:
        with marker.open("rb") as stream:
            return stream.read(len(text) + 1) == text
    except OSError:
        return False


def _toolchains_leftover(folder: Path, kind: str, pid: int) -> bool:
    """Whether the dead writer's folder ``folder`` (of :func:`_leftover`'s ``kind`` and ``pid``)
    is provably the toolchain's: a partial folder with its process's marker, or a folder (an
    ``.old`` one, or a partial one whose manifest was written) of the toolchain's manifest
    listing all it holds.  A user's folder that merely has a writer's name is neither."""
    if kind == "partial" and _carries_marker(folder, SCRATCH_MARKER_NAME,
                                             _scratch_marker_text(pid)):
        return True
    return (folder / MANIFEST_NAME).is_file() and ownership_problem(folder) is None


def _leftover(name: str) -> tuple[str, str, int] | None:
    """``(x, kind, pid)`` of the writer's hidden folder ``name`` (kind "partial" or "old"), or
    None when ``name`` is not of that form."""
    match = _LEFTOVER_FOLDER.fullmatch(name)
    if match is None:
        return None
    return match.group(1), match.group(2), int(match.group(3))


def hold_folder(folder: Path | str) -> int:
    """An open descriptor of ``folder`` with an exclusive lock on it (close it to release),
    held by its writer for as long as it works there (closed, or the process gone, the lock
    goes); BlockingIOError when another holds it.  What tells a live writer from a dead one
    where the pid cannot (a writer in another PID namespace, a container sharing the folder)."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise
    return fd


def _held(path: Path, folder: bool = True) -> bool:
    """Whether a writer holds the lock of ``path`` (a folder's, :func:`hold_folder`, or a
    temporary file's, :func:`_write_temporary`) now."""
    try:
        fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if folder else 0))
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)
    return False


def clean_stale_folders(parent: Path, name: str | None = None) -> None:
    """Remove the hidden partial and old folders that dead writers left in ``parent``: only
    folders named exactly ``.<name>.partial-<pid>-<token>`` or ``.<name>.old-<pid>-<token>``
    (:data:`_LEFTOVER_FOLDER`) and provably the toolchain's (:func:`_toolchains_leftover`: its
    marker, or its manifest listing all it holds), never a user's folder, of that name or not.

    ``name`` limits the cleaning to the leftovers of ``parent/name`` (default: all).
    Called under the parent's lock.  A ``.<name>.old-*`` folder of a dead process is put back
    as ``<name>`` when ``<name>`` is missing (the kill fell between the two renames of a swap).
    Folders of live processes are left alone: a process of that pid, or a writer holding the
    folder's lock (:func:`hold_folder`; its pid may be another PID namespace's).
    """
    try:
        entries = list(parent.iterdir())
    except OSError:
        return
    for leftover in entries:
        found = _leftover(leftover.name)
        if found is None or leftover.is_symlink() or not leftover.is_dir():
            continue
        target_name, kind, pid = found
        if (name is not None and target_name != name) or _process_alive(pid) or _held(leftover):
            continue
        if not _toolchains_leftover(leftover, kind, pid):
            continue
        target = parent / target_name
        if kind == "old" and not target.exists():
            os.replace(leftover, target)
        else:
            remove_own_folder(leftover)


def handled_signals(signals) -> tuple:
    """The ``signals`` this process does not ignore.  A signal ignored when the process
    started (SIGINT in a job started with ``&`` from a script) stays ignored: catching it for a
    while would make it count in some spans of the run and not in others."""
    import signal

    return tuple(signum for signum in signals if signal.getsignal(signum) is not signal.SIG_IGN)


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Ctrl-C (SIGINT) and SIGTERM held until the block ends, then raised (KeyboardInterrupt):
    for a set of outputs written one file at a time that must be left whole, all new or (the
    interrupt came before the block) all old.  A no-op outside the main thread, where no
    handler can be installed."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[int] = []

    def record(signum, frame):  # noqa: ARG001 - signal handler signature
        received.append(signum)

    previous = {signum: signal.signal(signum, record) for signum in handled_signals(
        (signal.SIGINT, signal.SIGTERM))}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if received:
        raise KeyboardInterrupt()


def scratch_path(parent: Path | str, name: str) -> Path:
    """A fresh hidden path ``parent/.<name>.partial-<pid>-<token>`` (not created).

    Dead writers' scratch folders of that form are removed first (:func:`clean_stale_folders`),
    so a SIGKILL leaves nothing behind for longer than until the next write there.
    """
    parent = make_output_folder(parent)
    with _locked(parent):
        clean_stale_folders(parent, name)
    return parent / f".{name}.partial-{_token()}"


@contextmanager
def scratch_folder(parent: Path | str, name: str) -> Iterator[Path]:
    """A hidden working folder in ``parent`` (see :func:`scratch_path`), removed on exit."""
    folder = scratch_path(parent, name)
    try:
        with _locked(folder.parent):  # made and held before a cleaner may look at it
            make_scratch_folder(folder)
            try:
                holder = hold_folder(folder)
            except OSError:
                shutil.rmtree(folder, ignore_errors=True)
                raise
    except OSError as exc:
        raise _write_error(folder, exc) from None
    try:
        yield folder
    finally:
        os.close(holder)
        remove_own_folder(folder)


def install_file(source: Path | str, path: Path | str) -> Path:
    """Move the finished file ``source`` to ``path`` in one rename (same file system).

    Raises
    ------
    UserError
        ``path`` is a folder or a symbolic link (not replaced), or the rename failed.
    """
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise UserError(f"{path}: exists and is not a regular file; not replaced (remove it or "
                        "choose another path)")
    try:
        os.replace(source, path)
    except OSError as exc:
        raise _write_error(path, exc) from None
    return path


#: The file :func:`temp_work_folder` writes into each folder it makes: the proof that the folder
#: is the toolchain's, without which :func:`clean_stale_temp_folders` leaves it alone.
TEMP_MARKER_NAME = ".cosim-work-folder"


def _is_our_temp_folder(folder: Path, pid_text: str) -> bool:
    """Whether ``folder`` carries the marker of a :func:`temp_work_folder` made by ``pid``."""
    return _carries_marker(folder, TEMP_MARKER_NAME, _temp_marker_text(int(pid_text)))


def _temp_marker_text(pid: int) -> bytes:
    return f"cosim work folder of process {pid}\n".encode()


def clean_stale_temp_folders(prefix: str, temp_dir: Path | str | None = None) -> list[Path]:
    """Remove ``<prefix><pid>-*`` folders of the system temp folder whose process is gone.

    Only folders that :func:`temp_work_folder` made (its marker file inside names the pid) are
    removed: a folder of a user's that happens to match the pattern is never touched.
    """
    import tempfile

    removed = []
    for folder in Path(temp_dir or tempfile.gettempdir()).glob(f"{prefix}*-*"):
        pid_text = folder.name[len(prefix):].split("-", 1)[0]
        if folder.is_symlink() or not folder.is_dir() or not pid_text.isdigit():
            continue
        if not _process_alive(int(pid_text)) and _is_our_temp_folder(folder, pid_text):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def temp_work_folder(prefix: str) -> str:
    """A fresh, empty folder ``<prefix><pid>-XXXX/work`` in the system temp folder.

    ``<prefix><pid>-XXXX`` holds it and the marker that makes it the toolchain's
    (:data:`TEMP_MARKER_NAME`); those that dead processes left are removed first
    (:func:`clean_stale_temp_folders`).  :func:`remove_temp_work_folder` removes both.
    """
    import tempfile

    clean_stale_temp_folders(prefix)
    folder = tempfile.mkdtemp(prefix=f"{prefix}{os.getpid()}-")
    with open(os.path.join(folder, TEMP_MARKER_NAME), "xb") as stream:
        stream.write(_temp_marker_text(os.getpid()))
    work = os.path.join(folder, "work")
    os.mkdir(work)
    return work


def remove_temp_work_folder(work: Path | str) -> None:
    """Remove a folder of :func:`temp_work_folder` with the one that holds it."""
    shutil.rmtree(Path(work).parent, ignore_errors=True)


def folder_lock(parent: Path | str):
    """An exclusive lock of the folder ``parent`` among the toolchain's processes (a context
    manager; not reentrant: a process that holds it must not take it again, which
    :func:`scratch_path` does)."""
    return _locked(Path(parent))


@contextmanager
def _locked(parent: Path) -> Iterator[None]:
    """An exclusive ``flock`` of the folder ``parent`` (nothing is written for the lock)."""
    fd = os.open(parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _manifest_entries(folder: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file under ``folder`` (the manifest and a partial
    folder's marker excluded)."""
    entries = {}
    for path in sorted(folder.rglob("*")):
        if path.is_file() and path.relative_to(folder).as_posix() not in (MANIFEST_NAME,
                                                                         SCRATCH_MARKER_NAME):
            entries[path.relative_to(folder).as_posix()] = hashlib.sha256(
                path.read_bytes()).hexdigest()
    return entries


def write_manifest(folder: Path) -> None:
    """Mark ``folder`` as the toolchain's: :data:`MANIFEST_NAME` listing every file in it."""
    doc = {"written_by": "cosim", "files": _manifest_entries(folder)}
    (folder / MANIFEST_NAME).write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n",
                                        encoding="utf-8")


def ownership_problem(target: Path) -> str | None:
    """Why ``target`` may not be replaced (None when the toolchain wrote all of it)."""
    if target.is_symlink():
        return "is a symbolic link"
    if not target.exists():
        return None
    if not target.is_dir():
        return "is a file, not a folder the toolchain wrote"
    has_manifest = (target / MANIFEST_NAME).exists()
    lists = _manifest_lists(target) if has_manifest else None
    if lists is None:
        if has_manifest:
            return (f"has a {MANIFEST_NAME} that is not one cosim wrote (unreadable, or not its "
                    "form)")
        return f"has no {MANIFEST_NAME} (it was not written by cosim)"
    listed = lists[0]
    present, folders = set(), set()
    for path in target.rglob("*"):
        relative = path.relative_to(target).as_posix()
        if path.is_symlink() or not (path.is_file() or path.is_dir()):
            return f"holds {relative}, which cosim did not write"
        if path.is_file() and relative != MANIFEST_NAME:
            present.add(relative)
        elif path.is_dir():
            folders.add(relative)
    unlisted = sorted(present - set(listed))
    foreign = [relative for relative in unlisted if not _exported(target, relative)]
    if foreign:
        shown = ", ".join(foreign[:3]) + (", ..." if len(foreign) > 3 else "")
        return f"holds file(s) cosim did not write ({shown})"
    if unlisted:
        shown = ", ".join(unlisted[:3]) + (", ..." if len(unlisted) > 3 else "")
        return (f"holds file(s) exported into it ({shown}), which replacing the folder would "
                "delete")
    # a folder with no file in it (cosim writes none) is the user's: replacing would delete it
    holding = {parent.as_posix() for name in present | {MANIFEST_NAME}
               for parent in Path(name).parents}
    empty = sorted(folders - holding)
    if empty:
        return f"holds the folder {empty[0]}/, which cosim did not write"
    for relative in sorted(present):
        digest = hashlib.sha256((target / relative).read_bytes()).hexdigest()
        if digest != listed[relative]:
            return f"holds {relative}, changed since cosim wrote it"
    return None


# --------------------------------------------------------------------------------------------
# Writing: single files into a user's folder


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _manifest_lists(folder: Path) -> tuple[dict[str, str], dict[str, str]] | None:
    """``(files, exports)`` of ``folder``'s manifest (name -> sha256): what a whole-folder write
    put there and what single-file writes added; two empty dicts without a manifest; None when
    a file of that name is there but is not the toolchain's."""
    manifest = folder / MANIFEST_NAME
    if not manifest.exists() and not manifest.is_symlink():
        return {}, {}
    try:
        if manifest.is_symlink() or not manifest.is_file():
            return None
        doc = json.loads(manifest.read_text(encoding="utf-8"))
        if doc.get("written_by") != "cosim":
            return None
        return dict(doc["files"]), dict(doc.get("exports", {}))
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _exported(target: Path, relative: str) -> bool:
    """Whether ``target/relative`` is a file a single-file write added (or the manifest of a
    sub-folder that received one)."""
    path = target / relative
    lists = _manifest_lists(path.parent)
    if lists is None:
        return False
    return (path.name == MANIFEST_NAME and path.parent != target) or path.name in lists[1]


def _shipped_models_folder(folder: Path) -> bool:
    from cosim.paths import MODELS_DIR

    try:
        return folder.resolve() == MODELS_DIR.resolve()
    except OSError:
        return False


def shipped_models_problem(path: Path | str, shipped: bool = False) -> str | None:
    """Why nothing may be written at ``path``: it is the shipped ``models/`` folder or in or
    under it (the estimators and the design every run reads by default), unless ``shipped``
    and ``path`` is a file directly in that folder (``--update-shipped``).  None otherwise."""
    from cosim.paths import MODELS_DIR

    path = Path(path)
    try:
        resolved, models = path.resolve(), MODELS_DIR.resolve()
        inside = resolved.is_relative_to(models)
    except (OSError, RuntimeError):  # a link loop: the write itself refuses it with its reason
        return None
    if not inside or (shipped and resolved.parent == models):
        return None
    return (f"is in the toolchain's shipped models folder ({MODELS_DIR}), the files every run "
            "reads by default, which only `cosim train`, `cosim export onnx` and `cosim design` "
            "write, with --update-shipped, in a source checkout")


def refuse_shipped_models(path: Path | str, shipped: bool = False) -> None:
    """Raise a UserError naming ``path`` when :func:`shipped_models_problem` has one (for a
    writer that makes its folders itself: a sweep's case store, a cache file)."""
    path = Path(path)
    problem = shipped_models_problem(path, shipped)
    if problem is not None:
        raise UserError(f"{path}: {problem}; not written (choose another folder)")


def file_ownership_problem(path: Path | str, shipped: bool = False) -> str | None:
    """Why the file ``path`` may not be replaced (None: it is absent, or the toolchain wrote it
    and it is unchanged since, or, with ``shipped``, it is in the shipped ``models/`` folder:
    :func:`shipped_models_problem`)."""
    path = Path(path)
    problem = shipped_models_problem(path, shipped)
    if problem is not None:
        return problem
    if path.is_symlink() or (path.exists() and not path.is_file()):
        return "exists and is not a regular file"
    lists = _manifest_lists(path.parent) if path.parent.is_dir() else ({}, {})
    if lists is None:
        return f"its folder holds a {MANIFEST_NAME} that cosim did not write"
    if path.parent.is_dir():
        try:
            os.close(os.open(path.parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0)))
        except OSError as exc:
            return f"its folder cannot be opened to lock it ({_reason(exc)})"
    if not path.exists() or _shipped_models_folder(path.parent):
        return None
    listed = {**lists[0], **lists[1]}
    if path.name not in listed:
        return f"exists and is not listed in its folder's {MANIFEST_NAME} as written by cosim"
    if _sha256(path) != listed[path.name]:
        return "changed since cosim wrote it"
    return None


def check_file_replaceable(path: Path | str, option: str = "--out", shipped: bool = False) -> Path:
    """Refuse now (a UserError naming the file) what :func:`write_owned_bytes` would refuse."""
    path = Path(path)
    refuse_shipped_models(path, shipped)
    problem = file_ownership_problem(path, shipped)
    if problem is not None:
        raise UserError(f"{path}: {problem}; not replaced (move it away or choose another "
                        f"{option})")
    return path


def _claim(*paths: Path) -> None:
    """Add ``paths`` (just written, in one folder) to its manifest, among the single-file
    writes: a folder holding one is not replaced as a whole (:func:`ownership_problem`), so a
    later run into it cannot delete an export."""
    folder = paths[0].parent
    if _shipped_models_folder(folder):
        return
    files, exports = _manifest_lists(folder) or ({}, {})
    for path in paths:
        files.pop(path.name, None)
        exports[path.name] = _sha256(path)
    _write_manifest_lists(folder, files, exports)


def _write_manifest_lists(folder: Path, files: dict, exports: dict) -> None:
    doc = {"written_by": "cosim", "files": files, "exports": exports}
    atomic_write_text(folder / MANIFEST_NAME, json.dumps(doc, indent=1, sort_keys=True) + "\n")


def _folder_locks(folder: Path):
    """The locks a write into ``folder`` takes: its parent's (which a whole-folder write of
    ``folder`` takes) and its own."""
    locks = contextlib.ExitStack()
    if folder.resolve().parent != folder.resolve():
        locks.enter_context(_locked(folder.resolve().parent))
    locks.enter_context(_locked(folder))
    return locks


def remove_owned_files(folder: Path | str, pattern: str, keep=()) -> list[str]:
    """Delete the files of ``folder`` matching the glob ``pattern`` that the toolchain wrote
    there (listed in its manifest, unchanged since), except those named in ``keep``: outputs an
    earlier run wrote that this one does not (a sweep's plot of a parameter no longer varied).
    A file the user wrote or changed stays.  Returns the names removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    with _folder_locks(folder):
        return _remove_owned(folder, pattern, keep)


def _remove_owned(folder: Path, pattern: str, keep) -> list[str]:
    """:func:`remove_owned_files` under the folder's locks (taken by the caller)."""
    removed = []
    lists = _manifest_lists(folder)
    if lists is None:
        return []
    files, exports = lists
    for path in sorted(folder.glob(pattern)):
        name = path.name
        digest = exports.get(name, files.get(name))
        if (name in keep or path.is_symlink() or not path.is_file() or digest is None
                or _sha256(path) != digest):
            continue
        path.unlink()
        files.pop(name, None)
        exports.pop(name, None)
        removed.append(name)
    if removed:
        _write_manifest_lists(folder, files, exports)
    return removed


def write_owned_set(folder: Path | str, outputs: dict[str, bytes], stale_pattern: str | None = None,
                    option: str = "--out") -> list[Path]:
    """Write the files ``outputs`` (name -> bytes) into ``folder`` as one set, under the
    folder's locks (another writer's set never interleaves with this one): every name checked
    as :func:`write_owned_bytes` checks it, every file written in full to a temporary file
    before any is renamed into place (a write that fails, a full disk, leaves the old set
    whole), then the files of the toolchain's matching ``stale_pattern`` that the set does not
    name removed (an earlier run's outputs this one does not write)."""
    refuse_shipped_models(Path(folder))
    folder = make_output_folder(folder)
    written: list[tuple[Path, Path]] = []
    renamed = False
    try:
        with _folder_locks(folder):
            clean_stale_temporary_files(folder)
            targets = [folder / name for name in outputs]
            for target in targets:
                check_file_replaceable(target, option)
            with contextlib.ExitStack() as held:
                for target, data in zip(targets, outputs.values()):
                    tmp = folder / f".{target.name}.{_token()}.tmp"
                    written.append((tmp, target))
                    held.enter_context(_write_temporary(tmp, data))
                renamed = True
                for tmp, target in written:
                    os.replace(tmp, target)
            _claim(*targets)
            if stale_pattern is not None:
                _remove_owned(folder, stale_pattern, keep=set(outputs))
    except OSError as exc:
        kept = "" if renamed else "; the previous ones are left as they were"
        raise UserError(f"{folder}: the outputs cannot be written ({_reason(exc)}){kept}"
                        ) from None
    finally:
        for tmp, _target in written:
            try:
                tmp.unlink()
            except OSError:
                pass
    return targets


def _put_owned(path: Path | str, option: str, put, shipped: bool = False) -> Path:
    """Refuse a file the toolchain did not write, ``put(path)`` the new one, list it in the
    manifest; under the locks of the folder and of its parent, which a whole-folder write of
    that folder takes (:func:`atomic_folder`), so the two never interleave."""
    path = Path(path)
    refuse_shipped_models(path, shipped)  # before its folder is made
    folder = make_output_folder(path.parent)
    try:
        with _folder_locks(folder):
            check_file_replaceable(path, option, shipped)
            put(path)
            _claim(path)
    except OSError as exc:
        raise UserError(f"{path}: cannot be written ({_reason(exc)})") from None
    return path


def write_owned_bytes(path: Path | str, data: bytes, option: str = "--out",
                      shipped: bool = False) -> Path:
    """:func:`atomic_write_bytes` of an output into a folder that may hold the user's files:
    an existing file is replaced only when the toolchain wrote it (module docstring).  A path
    in the shipped ``models/`` folder is refused unless ``shipped`` (``--update-shipped``)."""
    return _put_owned(path, option, lambda target: atomic_write_bytes(target, data), shipped)


def install_owned_file(source: Path | str, path: Path | str, option: str = "--out") -> Path:
    """:func:`install_file` with the ownership rule of :func:`write_owned_bytes`."""
    return _put_owned(path, option, lambda target: install_file(source, target))


def _refuse_special_target(target: Path) -> None:
    try:
        resolved = target.resolve()
    except (OSError, RuntimeError):  # a loop of symbolic links (RuntimeError before 3.13)
        raise UserError(f"{target}: {broken_link(target) or 'cannot be resolved'}; expected a "
                        "folder to write into") from None
    if resolved == Path.cwd().resolve() or resolved.parent == resolved or target.name in ("", ".", ".."):
        raise UserError(f"{target}: expected a sub-folder to write into, not the current, "
                        "parent or root folder")
    # the hidden sibling the folder is written in first must fit a file name too (refused now,
    # not after the work)
    hidden = len(f".{target.name}.partial-{_token()}".encode())
    try:
        name_max = os.pathconf(target.parent if target.parent.is_dir() else ".", "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    if hidden > name_max:
        raise UserError(f"{target}: the folder name is {len(target.name.encode())} bytes; with "
                        f"the hidden temporary folder's {hidden - len(target.name.encode())} "
                        f"more it exceeds this file system's {name_max} (choose a shorter "
                        "name)")


def check_replaceable(target: Path | str) -> Path:
    """Refuse now what :func:`atomic_folder` would refuse at the end (before work starts)."""
    target = Path(target)
    _refuse_special_target(target)
    refuse_shipped_models(target)
    problem = None
    if target.parent.is_dir():
        with _locked(target.parent):
            problem = ownership_problem(target)
    if problem is not None:
        raise UserError(f"{target}: {problem}; not replaced (move it away or choose another "
                        "--out)")
    try:
        check_writable_folder(target.parent)
    except UserError as exc:
        raise UserError(f"{target}: cannot be written ({exc})") from None
    return target


def remove_own_folder(folder: Path | str, refused: list[str] | None = None) -> None:
    """Remove the toolchain's folder ``folder`` (a link or a missing folder: nothing) with its
    proofs of ownership last: every other entry first, then :data:`MANIFEST_NAME` and
    :data:`SCRATCH_MARKER_NAME`, then the folder.  A kill midway (``shutil.rmtree`` goes in
    the file system's order, the proof perhaps first) leaves a folder the next cleaning still
    knows for the toolchain's (:func:`clean_stale_folders`), not one left for ever.  What the
    machine refuses is appended to ``refused`` (path and reason), the rest goes on."""
    import sys

    folder = Path(folder)
    if folder.is_symlink() or not folder.is_dir():
        return
    notes = refused if refused is not None else []

    def note(function, path, error):  # noqa: ARG001 - shutil's onexc signature
        error = error[1] if isinstance(error, tuple) else error  # onerror's exc_info
        notes.append(f"{path} ({_reason(error) if isinstance(error, OSError) else error})")

    def remove(path: Path) -> None:
        try:
            if path.is_dir() and not path.is_symlink():
                if sys.version_info >= (3, 12):
                    shutil.rmtree(path, onexc=note)
                else:
                    shutil.rmtree(path, onerror=note)
            else:
                path.unlink(missing_ok=True)
        except OSError as exc:
            note(None, path, exc)

    proofs = (MANIFEST_NAME, SCRATCH_MARKER_NAME)
    try:
        entries = list(folder.iterdir())
    except OSError as exc:
        note(None, folder, exc)
        return
    for entry in entries:
        if entry.name not in proofs:
            remove(entry)
    for name in proofs:
        remove(folder / name)
    try:
        folder.rmdir()
    except OSError as exc:
        note(None, folder, exc)


def _remove_or_warn(folder: Path, what: str) -> None:
    """:func:`remove_own_folder`; where the machine refuses part of it (an immutable file, a
    read-only sub-folder) the rest goes and one warning on stderr names what stayed, instead of
    a hidden folder left in silence."""
    import sys

    refused: list[str] = []
    remove_own_folder(folder, refused)
    if refused and folder.exists():
        print(f"cosim: warning: {folder}: {what} could not be removed wholly: {refused[0]}; "
              "remove it by hand", file=sys.stderr)


@contextmanager
def atomic_folder(target: Path | str) -> Iterator[Path]:
    """Yield an empty temporary folder that replaces ``target`` when the block completes.

    The new folder gets :data:`MANIFEST_NAME`.  ``target`` must be absent or a folder this
    function wrote with nothing added since (checked before the body runs and again, under the
    parent's lock, before the swap).

    Raises
    ------
    UserError
        ``target`` is not the toolchain's to replace, or writing failed (nothing is changed
        then, and no hidden folder is left behind).
    """
    target = Path(target)
    _refuse_special_target(target)
    refuse_shipped_models(target)  # before its parent is made
    parent = make_output_folder(target.parent)
    with _locked(parent):  # a concurrent writer's swap never shows half a folder
        problem = ownership_problem(target)
    if problem is not None:
        raise UserError(f"{target}: {problem}; not replaced (move it away or choose another "
                        "--out)")
    token = _token()
    temp = parent / f".{target.name}.partial-{token}"
    old = parent / f".{target.name}.old-{token}"
    holder = None
    try:
        try:
            with _locked(parent):  # made and held before another cleaner may look at it
                clean_stale_folders(parent)
                make_scratch_folder(temp)
                holder = hold_folder(temp)
            yield temp
            write_manifest(temp)  # the toolchain's by its manifest now: the marker may go
            unmark_scratch_folder(temp)
            with _locked(parent):
                problem = ownership_problem(target)
                if problem is not None:
                    raise UserError(f"{target}: {problem}; not replaced (move it away or choose "
                                    "another --out)")
                try:  # both renames: an interrupt just after the first puts the old folder back
                    if target.exists():
                        os.replace(target, old)
                    os.replace(temp, target)
                except BaseException:
                    if old.exists() and not target.exists():
                        os.replace(old, target)
                    raise
                _remove_or_warn(old, "the previous results")
        except OSError as exc:
            raise _write_error(target, exc) from None
    finally:
        if holder is not None:
            os.close(holder)
        remove_own_folder(temp)
        remove_own_folder(old)
