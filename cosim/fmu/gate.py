"""The gate every plant FMU passes before it is loaded: inspect the archive, then extract it safely.

A plant FMU may come from anywhere.  :func:`inspect_plant_fmu` reads the ZIP archive's central
directory and its ``modelDescription.xml`` *without extracting or loading anything* and refuses,
with a :class:`~cosim.errors.UserError` naming the file, the entry or variable and what was
expected:

- entry names that could escape an extraction folder: ``..`` or ``.`` components, absolute paths,
  drive letters or colons, backslashes, empty components, control characters;
- symbolic links and other special files (the Unix file type in the entry's external attributes),
  encrypted entries, compression methods other than stored / deflated, duplicate entries, a name
  that is both a file and a folder;
- archives that unpack beyond a size limit (in total or per entry), hold too many entries, or
  compress an entry suspiciously well (a zip-bomb ratio);
- a missing, oversized, malformed or DTD-carrying ``modelDescription.xml`` (no DTDs, no
  entities: the defensive parse never resolves anything), one that fmpy's schema validation
  rejects, an FMI version other than 2.0 (or 3.x where the caller allows it), no CoSimulation
  interface, a model identifier that is not a C identifier;
- required variables that are missing, have the wrong causality, type or shape;
- no shared library for this platform where fmpy will look for it
  (``binaries/<fmpy.platform>/<modelIdentifier>.so`` for FMI 2,
  ``binaries/<fmpy.platform_tuple>/...`` for FMI 3), or one whose ELF header is not a shared
  library for this machine (read from the archive, never mapped).

:func:`safe_extract_fmu` inspects first, then writes entry by entry into an empty destination
folder with byte accounting (the declared sizes are not trusted), creating every file with
``O_EXCL | O_NOFOLLOW`` and checking every folder it walks through, so nothing lands outside the
destination; on any failure it removes what it wrote.
"""

from __future__ import annotations

import io
import os
import re
import stat
import struct
import sys
import zipfile
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Iterator, Mapping

from cosim.errors import UserError

__all__ = [
    "DEFAULT_MAX_COMPRESSION_RATIO", "DEFAULT_MAX_ENTRIES",
    "DEFAULT_MAX_MODEL_DESCRIPTION_BYTES", "DEFAULT_MAX_UNPACKED_BYTES", "FmuInfo",
    "FmuLimits", "MODEL_DESCRIPTION", "RATIO_CHECK_MIN_BYTES", "REQUIRED_FUNCTIONS",
    "elf_defined_functions", "inspect_plant_fmu", "safe_extract_fmu",
]

MODEL_DESCRIPTION = "modelDescription.xml"

DEFAULT_MAX_UNPACKED_BYTES = 512 * 1024 * 1024
"""Default limit on the bytes an FMU may unpack to, all entries together (512 MiB)."""

DEFAULT_MAX_ENTRIES = 10_000
DEFAULT_MAX_COMPRESSION_RATIO = 200.0
DEFAULT_MAX_MODEL_DESCRIPTION_BYTES = 64 * 1024 * 1024

RATIO_CHECK_MIN_BYTES = 1024 * 1024
"""Entries smaller than this are not held to the compression-ratio limit (they are harmless)."""

_CHUNK_BYTES = 1 << 16
#: What reading a damaged entry raises: zipfile's own errors, and zlib's for a broken deflate
#: stream (which zipfile lets through unwrapped).
_CORRUPT_ENTRY_ERRORS = (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError,
                         NotImplementedError)
_ALLOWED_COMPRESSION = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflated"}
_C_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_DRIVE_LETTER = re.compile(r"[A-Za-z]:")
_FLAG_ENCRYPTED = 0x1
_ELF_MAGIC = b"\x7fELF"
_ELF_TYPE_SHARED = 3
_ELF_MACHINES = {"x86_64": 62, "amd64": 62, "aarch64": 183, "arm64": 183, "i686": 3, "i386": 3}


@dataclass(frozen=True)
class FmuLimits:
    """Resource limits an FMU archive is held to (bytes unless stated).

    ``max_entry_bytes`` defaults to ``max_unpacked_bytes``.  The compression ratio (unpacked /
    compressed size) is checked only for entries of at least ``RATIO_CHECK_MIN_BYTES``.
    """

    max_unpacked_bytes: int = DEFAULT_MAX_UNPACKED_BYTES
    max_entry_bytes: int | None = None
    max_entries: int = DEFAULT_MAX_ENTRIES
    max_compression_ratio: float = DEFAULT_MAX_COMPRESSION_RATIO
    max_model_description_bytes: int = DEFAULT_MAX_MODEL_DESCRIPTION_BYTES

    def __post_init__(self):
        for name in ("max_unpacked_bytes", "max_entries", "max_model_description_bytes"):
            if int(getattr(self, name)) <= 0:
                raise ValueError(f"FmuLimits.{name} must be > 0")
        if self.max_entry_bytes is not None and self.max_entry_bytes <= 0:
            raise ValueError("FmuLimits.max_entry_bytes must be > 0 or None")
        if not self.max_compression_ratio > 1.0:
            raise ValueError("FmuLimits.max_compression_ratio must be > 1")

    @property
    def entry_bytes(self) -> int:
        """The effective per-entry limit."""
        if self.max_entry_bytes is None:
            return self.max_unpacked_bytes
        return min(self.max_entry_bytes, self.max_unpacked_bytes)


@dataclass(frozen=True)
class FmuInfo:
    """What :func:`inspect_plant_fmu` found in an accepted plant FMU.

    Attributes
    ----------
    path : Path
        The FMU file.
    fmi_version : str
        ``"2.0"`` or a ``"3.x"`` version.
    model_identifier : str
        The CoSimulation model identifier (the shared library's base name).
    instantiation_token : str or None
        The FMI 2 ``guid`` or FMI 3 ``instantiationToken``.
    value_references : Mapping[str, int]
        Value reference of each required variable, by name.
    platforms : tuple of str
        The ``binaries/`` sub-folders that hold at least one file, sorted.
    binary_entry : str
        The archive entry of this platform's shared library (what fmpy will load).
    has_model_exchange : bool
        Whether the FMU also declares a ModelExchange interface.
    entry_count : int
        Number of entries in the archive.
    unpacked_bytes : int
        Declared unpacked size of all entries together.
    variables : Mapping[str, tuple[str, str]]
        ``(causality, type)`` of every scalar model variable, by name (what a caller needs to
        check an FMU's whole interface before loading it).
    units : Mapping[str, tuple[str, tuple[int, ...] | None, float]]
        The declared unit of every scalar variable that has one (its own ``unit`` or its
        declared type's), by name: ``(unit name, SI base-unit exponents (kg, m, s, A, K, mol,
        cd, rad) or None when the model description does not define the unit, factor)``; a
        value in that unit is ``factor`` times the SI base units.
    """

    path: Path
    fmi_version: str
    model_identifier: str
    instantiation_token: str | None
    value_references: Mapping[str, int]
    platforms: tuple[str, ...]
    binary_entry: str
    has_model_exchange: bool
    entry_count: int
    unpacked_bytes: int
    variables: Mapping[str, tuple[str, str]] = field(default_factory=lambda: MappingProxyType({}))
    units: Mapping[str, tuple[str, tuple[int, ...] | None, float]] = field(
        default_factory=lambda: MappingProxyType({}))


# --------------------------------------------------------------------------------------------
# public API


def inspect_plant_fmu(
    fmu_path,
    *,
    max_unpacked_bytes: int = DEFAULT_MAX_UNPACKED_BYTES,
    max_entry_bytes: int | None = None,
    max_entries: int = DEFAULT_MAX_ENTRIES,
    max_compression_ratio: float = DEFAULT_MAX_COMPRESSION_RATIO,
    max_model_description_bytes: int = DEFAULT_MAX_MODEL_DESCRIPTION_BYTES,
    allow_fmi3: bool = False,
    required_inputs: tuple[str, ...] = ("v",),
    required_outputs: tuple[str, ...] = ("y",),
) -> FmuInfo:
    """Check a plant FMU without extracting it or loading any of its code.

    Parameters
    ----------
    fmu_path : str or PathLike
        The ``.fmu`` archive.
    max_unpacked_bytes : int
        Limit on the unpacked size of all entries together, bytes.
    max_entry_bytes : int, optional
        Limit on the unpacked size of one entry, bytes (default: ``max_unpacked_bytes``).
    max_entries : int
        Limit on the number of entries.
    max_compression_ratio : float
        Limit on unpacked / compressed size of an entry of at least ``RATIO_CHECK_MIN_BYTES``.
    max_model_description_bytes : int
        Limit on the size of ``modelDescription.xml``, bytes.
    allow_fmi3 : bool
        Accept FMI 3.x as well as FMI 2.0.
    required_inputs, required_outputs : tuple of str
        Names of the real (FMI 3: Float64) scalar variables that must exist with causality
        ``input`` and ``output``.

    Returns
    -------
    FmuInfo
        Model identifier, FMI version, value references of the required variables, platforms.

    Raises
    ------
    UserError
        For every defect listed in the module docstring; the message names the file, the entry or
        variable, and what was expected.
    """
    limits = FmuLimits(
        max_unpacked_bytes=max_unpacked_bytes,
        max_entry_bytes=max_entry_bytes,
        max_entries=max_entries,
        max_compression_ratio=max_compression_ratio,
        max_model_description_bytes=max_model_description_bytes,
    )
    path = Path(fmu_path)
    with _open_archive(path) as archive:
        return _inspect_open_archive(
            path, archive, limits, allow_fmi3, tuple(required_inputs), tuple(required_outputs)
        )


def safe_extract_fmu(fmu_path, dest_dir, **limits) -> Path:
    """Inspect a plant FMU, then extract it into ``dest_dir`` without writing anywhere else.

    Parameters
    ----------
    fmu_path : str or PathLike
        The ``.fmu`` archive.
    dest_dir : str or PathLike
        The extraction folder: created if missing (its parent must exist), must be an empty real
        folder if present (a link or a file there is refused).
    **limits
        Keyword arguments of :func:`inspect_plant_fmu` (size limits, ``allow_fmi3``, required
        variables).

    Returns
    -------
    Path
        The extraction folder, resolved.

    Raises
    ------
    UserError
        When inspection refuses the archive (nothing is written then), when the destination is
        unusable, or when an entry turns out to unpack to more than it declared or than the limits
        allow (what was written is removed again).
    """
    path = Path(fmu_path)
    with _open_archive(path) as archive:
        _inspect_open_archive(path, archive, *_split_inspect_options(limits))
        entry_limits = _limits_from_options(limits)
        dest, created = _prepare_destination(Path(dest_dir))
        try:
            _extract_entries(path, archive, dest, entry_limits)
        except BaseException:
            _remove_written(dest, created)
            raise
    return dest


# --------------------------------------------------------------------------------------------
# inspection


def _inspect_open_archive(path, archive, limits, allow_fmi3, required_inputs, required_outputs):
    infos = _checked_entries(path, archive, limits)
    xml_bytes = _read_model_description(path, archive, limits)
    root = _parse_defensively(path, xml_bytes)
    fmi_version = _check_fmi_version(path, root, allow_fmi3)
    description = _read_with_fmpy(path, xml_bytes)
    model_identifier = _co_simulation_identifier(path, description)
    value_references = _required_value_references(
        path, description, fmi_version, required_inputs, required_outputs
    )
    binary_entry = _require_platform_binary(path, infos, fmi_version, model_identifier)
    _check_shared_library_header(path, archive, binary_entry)
    _check_exported_functions(path, archive, binary_entry, fmi_version, limits)
    return FmuInfo(
        path=path,
        fmi_version=fmi_version,
        model_identifier=model_identifier,
        instantiation_token=description.guid,
        value_references=MappingProxyType(value_references),
        platforms=_platforms_present(infos),
        binary_entry=binary_entry,
        has_model_exchange=description.modelExchange is not None,
        entry_count=len(infos),
        unpacked_bytes=sum(info.file_size for info in infos),
        variables=MappingProxyType({
            v.name: (str(v.causality), str(v.type)) for v in description.modelVariables
            if not getattr(v, "dimensions", None)}),
        units=MappingProxyType(_declared_units(description)),
    )


_BASE_UNITS = ("kg", "m", "s", "A", "K", "mol", "cd", "rad")


def _declared_units(description) -> dict[str, tuple[str, tuple[int, ...] | None, float]]:
    """:attr:`FmuInfo.units` of a parsed model description."""
    definitions = {}
    for unit in description.unitDefinitions or ():
        base = unit.baseUnit
        if base is not None:
            definitions[unit.name] = (tuple(int(getattr(base, n) or 0) for n in _BASE_UNITS),
                                      float(base.factor if base.factor is not None else 1.0))
    units = {}
    for v in description.modelVariables:
        declared = getattr(v, "declaredType", None)
        name = getattr(v, "unit", None) or (getattr(declared, "unit", None) if declared else None)
        if name and not getattr(v, "dimensions", None):
            exponents, factor = definitions.get(name, (None, 1.0))
            units[v.name] = (str(name), exponents, factor)
    return units


@contextmanager
def _open_archive(path: Path) -> Iterator[zipfile.ZipFile]:
    """Open ``path`` as a ZIP archive, turning every way that can fail into a ``UserError``."""
    if not path.is_file():
        what = ("is a folder" if path.is_dir() else "is not a regular file") if path.exists() \
            else "no such FMU file"
        raise UserError(f"{path}: {what} (expected a .fmu ZIP archive)")
    try:
        archive = zipfile.ZipFile(path, "r")
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError) as exc:
        raise UserError(f"{path}: not a readable ZIP archive ({exc}); expected an FMU") from None
    with archive:
        yield archive


def _checked_entries(path, archive, limits: FmuLimits) -> list[zipfile.ZipInfo]:
    """All entries, each checked for its name, its type, its size; the archive for its totals."""
    infos = archive.infolist()
    if len(infos) > limits.max_entries:
        raise UserError(
            f"{path}: the archive has {len(infos)} entries; expected at most {limits.max_entries}"
        )
    total_bytes = 0
    for info in infos:
        _check_entry_name(path, info)
        _check_entry_kind(path, info)
        _check_entry_size(path, info, limits)
        total_bytes += info.file_size
        if total_bytes > limits.max_unpacked_bytes:
            raise UserError(
                f"{path}: entry '{info.filename}': the archive unpacks to more than "
                f"{limits.max_unpacked_bytes} bytes in total; expected at most that "
                "(raise max_unpacked_bytes if the FMU is genuine)"
            )
    _check_total_ratio(path, infos, limits)
    _check_no_collisions(path, infos)
    return infos


def _check_total_ratio(path, infos, limits: FmuLimits) -> None:
    """Refuse an archive whose entries together expand like a bomb (many small entries each
    below the per-entry check's :data:`RATIO_CHECK_MIN_BYTES`)."""
    unpacked = sum(info.file_size for info in infos)
    packed = sum(info.compress_size for info in infos)
    if unpacked < RATIO_CHECK_MIN_BYTES:
        return
    ratio = unpacked / max(packed, 1)
    if ratio > limits.max_compression_ratio:
        raise UserError(
            f"{path}: the archive's {len(infos)} entries expand {ratio:.0f}-fold together "
            f"({packed} -> {unpacked} bytes), a zip-bomb ratio; expected at most "
            f"{limits.max_compression_ratio:g}-fold"
        )


def _entry_name_problem(name: str) -> str | None:
    """Why an entry name could escape or confuse an extraction folder, or None if it is safe."""
    if not name:
        return "has an empty name"
    if any(ord(char) < 32 or ord(char) == 127 for char in name):
        return "contains a control character"
    if "\\" in name:
        return "contains a backslash"
    if name.startswith("/"):
        return "is an absolute path"
    if _DRIVE_LETTER.match(name) or ":" in name:
        return "has a drive letter or a colon"
    components = name[:-1].split("/") if name.endswith("/") else name.split("/")
    if ".." in components:
        return "has a '..' component"
    if "." in components:
        return "has a '.' component"
    if "" in components:
        return "has an empty path component"
    return None


def _check_entry_name(path, info: zipfile.ZipInfo) -> None:
    # zipfile truncates a name at a NUL byte; the original name keeps it
    problem = _entry_name_problem(info.orig_filename) or _entry_name_problem(info.filename)
    if problem:
        raise UserError(
            f"{path}: entry {info.orig_filename!r} {problem}; expected a relative path inside "
            "the FMU (forward slashes, no '..', no drive, no leading '/')"
        )


def _check_entry_kind(path, info: zipfile.ZipInfo) -> None:
    """Refuse links, special files, encrypted entries and unusual compression methods."""
    file_type = stat.S_IFMT(info.external_attr >> 16)
    if file_type == stat.S_IFLNK:
        raise UserError(
            f"{path}: entry '{info.filename}' is a symbolic link; expected regular files and "
            "folders only"
        )
    if file_type not in (0, stat.S_IFREG, stat.S_IFDIR):
        raise UserError(
            f"{path}: entry '{info.filename}' is a special file (file type {oct(file_type)}); "
            "expected regular files and folders only"
        )
    if info.flag_bits & _FLAG_ENCRYPTED:
        raise UserError(f"{path}: entry '{info.filename}' is encrypted; expected plain entries")
    if info.compress_type not in _ALLOWED_COMPRESSION:
        raise UserError(
            f"{path}: entry '{info.filename}' uses compression method {info.compress_type}; "
            "expected stored or deflated"
        )
    if info.is_dir() and info.file_size != 0:
        raise UserError(f"{path}: folder entry '{info.filename}' has content; expected none")


def _check_entry_size(path, info: zipfile.ZipInfo, limits: FmuLimits) -> None:
    """Refuse one entry that unpacks beyond the per-entry limit or compresses like a bomb."""
    if info.file_size > limits.entry_bytes:
        raise UserError(
            f"{path}: entry '{info.filename}' unpacks to {info.file_size} bytes; expected at "
            f"most {limits.entry_bytes} per entry"
        )
    if info.file_size >= RATIO_CHECK_MIN_BYTES:
        ratio = info.file_size / max(info.compress_size, 1)
        if ratio > limits.max_compression_ratio:
            raise UserError(
                f"{path}: entry '{info.filename}' expands {ratio:.0f}-fold ({info.compress_size} "
                f"-> {info.file_size} bytes), a zip-bomb ratio; expected at most "
                f"{limits.max_compression_ratio:g}-fold"
            )


def _check_no_collisions(path, infos) -> None:
    """Refuse two entries of one name, and a name that is both a file and a folder."""
    seen: set[str] = set()
    folders: set[str] = set()
    files: set[str] = set()
    for info in infos:
        name = info.filename.rstrip("/")
        if name in seen:
            raise UserError(f"{path}: entry '{name}' appears twice; expected unique entries")
        seen.add(name)
        parts = name.split("/")
        folders.update("/".join(parts[:i]) for i in range(1, len(parts)))
        (folders if info.is_dir() else files).add(name)
    clash = sorted(files & folders)
    if clash:
        raise UserError(
            f"{path}: entry '{clash[0]}' is both a file and a folder; expected one or the other"
        )


def _read_entry_bounded(path, archive, info: zipfile.ZipInfo, max_bytes: int) -> bytes:
    """The entry's bytes, refusing more than ``max_bytes`` whatever the header declares."""
    chunks, size = [], 0
    try:
        with archive.open(info) as stream:
            while chunk := stream.read(_CHUNK_BYTES):
                size += len(chunk)
                if size > max_bytes:
                    raise UserError(
                        f"{path}: entry '{info.filename}' unpacks to more than {max_bytes} "
                        "bytes; expected at most that"
                    )
                chunks.append(chunk)
    except _CORRUPT_ENTRY_ERRORS as exc:
        raise UserError(
            f"{path}: entry '{info.filename}' is corrupt ({exc}); expected an intact ZIP entry"
        ) from None
    return b"".join(chunks)


def _read_model_description(path, archive, limits: FmuLimits) -> bytes:
    try:
        info = archive.getinfo(MODEL_DESCRIPTION)
    except KeyError:
        raise UserError(
            f"{path}: entry '{MODEL_DESCRIPTION}' is missing; expected it at the archive's root"
        ) from None
    if info.is_dir():
        raise UserError(f"{path}: entry '{MODEL_DESCRIPTION}' is a folder; expected an XML file")
    limit = min(limits.max_model_description_bytes, limits.entry_bytes)
    return _read_entry_bounded(path, archive, info, limit)


def _parse_defensively(path, xml_bytes: bytes):
    """Parse without DTDs, entities or network; refuse a document that carries any of them."""
    from lxml import etree

    where = f"{path}: entry '{MODEL_DESCRIPTION}'"
    parser = etree.XMLParser(
        resolve_entities=False, no_network=True, load_dtd=False, dtd_validation=False,
        huge_tree=False,
    )
    if _mentions_doctype(xml_bytes):
        raise UserError(
            f"{where}: declares a DTD or entities; expected plain XML without <!DOCTYPE>"
        )
    try:
        root = etree.fromstring(xml_bytes, parser)
    except (etree.XMLSyntaxError, ValueError) as exc:
        raise UserError(
            f"{where}: not well-formed XML ({exc}); expected an FMI model description"
        ) from None
    docinfo = root.getroottree().docinfo
    has_entities = next(root.iter(etree.Entity), None) is not None
    if docinfo.doctype or docinfo.internalDTD is not None or has_entities:
        raise UserError(
            f"{where}: declares a DTD or entities; expected plain XML without <!DOCTYPE>"
        )
    if root.tag != "fmiModelDescription":
        raise UserError(f"{where}: root element is <{root.tag}>; expected <fmiModelDescription>")
    return root


def _mentions_doctype(xml_bytes: bytes) -> bool:
    """Whether the raw bytes hold ``<!DOCTYPE`` in an ASCII-compatible or UTF-16 encoding."""
    keyword = "<!DOCTYPE"
    return any(keyword.encode(codec) in xml_bytes for codec in ("ascii", "utf-16-le", "utf-16-be"))


def _check_fmi_version(path, root, allow_fmi3: bool) -> str:
    version = root.get("fmiVersion")
    if version == "2.0" or (allow_fmi3 and version is not None and version.startswith("3.")):
        return version
    expected = "'2.0' or '3.x'" if allow_fmi3 else "'2.0'"
    raise UserError(
        f"{path}: entry '{MODEL_DESCRIPTION}': fmiVersion is {version!r}; expected {expected}"
    )


def _read_with_fmpy(path, xml_bytes: bytes):
    """fmpy's reader and schema validation, fed exactly the bytes already checked."""
    from fmpy import read_model_description
    from fmpy.model_description import ValidationError

    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as only_description:
        only_description.writestr(MODEL_DESCRIPTION, xml_bytes)
    buffer.seek(0)
    where = f"{path}: entry '{MODEL_DESCRIPTION}'"
    try:
        return read_model_description(buffer, validate=True)
    except ValidationError as exc:
        problems = "; ".join(str(problem) for problem in exc.problems[:3])
        raise UserError(f"{where}: fails validation ({problems}); expected a valid "
                        "model description") from None
    except Exception as exc:  # fmpy raises bare Exception for many defects
        raise UserError(
            f"{where}: unreadable by fmpy ({exc}); expected a valid model description"
        ) from None


def _co_simulation_identifier(path, description) -> str:
    where = f"{path}: entry '{MODEL_DESCRIPTION}'"
    if description.coSimulation is None:
        raise UserError(f"{where}: no CoSimulation interface; expected a <CoSimulation> element")
    identifier = description.coSimulation.modelIdentifier
    if not identifier or not _C_IDENTIFIER.match(identifier):
        raise UserError(
            f"{where}: CoSimulation modelIdentifier {identifier!r} is not a C identifier; "
            "expected letters, digits and '_' only"
        )
    return identifier


def _required_value_references(path, description, fmi_version, inputs, outputs) -> dict[str, int]:
    """Value reference of each required variable, checked for causality, type and shape."""
    real_type = "Real" if fmi_version == "2.0" else "Float64"
    by_name = {variable.name: variable for variable in description.modelVariables}
    wanted = [(name, "input") for name in inputs] + [(name, "output") for name in outputs]
    references: dict[str, int] = {}
    for name, causality in wanted:
        expected = f"a scalar {real_type} variable with causality '{causality}'"
        where = f"{path}: entry '{MODEL_DESCRIPTION}': variable '{name}'"
        variable = by_name.get(name)
        if variable is None:
            raise UserError(f"{where} is missing; expected {expected}")
        if variable.causality != causality:
            raise UserError(f"{where} has causality '{variable.causality}'; expected {expected}")
        if variable.type != real_type:
            raise UserError(f"{where} has type '{variable.type}'; expected {expected}")
        if getattr(variable, "dimensions", None):
            raise UserError(f"{where} is an array; expected {expected}")
        references[name] = int(variable.valueReference)
    _check_distinct_references(path, references)
    return references


def _check_distinct_references(path, references: dict[str, int]) -> None:
    owner: dict[int, str] = {}
    for name, reference in references.items():
        if reference in owner:
            raise UserError(
                f"{path}: entry '{MODEL_DESCRIPTION}': variables '{owner[reference]}' and "
                f"'{name}' share value reference {reference}; expected distinct references"
            )
        owner[reference] = name


def _binary_folder(fmi_version: str) -> str:
    """The ``binaries/`` sub-folder fmpy loads from on this machine."""
    import fmpy

    return fmpy.platform if fmi_version == "2.0" else fmpy.platform_tuple


def _platforms_present(infos) -> tuple[str, ...]:
    platforms = set()
    for info in infos:
        parts = info.filename.split("/")
        if len(parts) >= 3 and parts[0] == "binaries" and not info.is_dir():
            platforms.add(parts[1])
    return tuple(sorted(platforms))


def _require_platform_binary(path, infos, fmi_version: str, model_identifier: str) -> str:
    import fmpy

    library = model_identifier + fmpy.sharedLibraryExtension
    entry = f"binaries/{_binary_folder(fmi_version)}/{library}"
    if any(info.filename == entry and not info.is_dir() for info in infos):
        return entry
    present = ", ".join(_platforms_present(infos)) or "none"
    raise UserError(
        f"{path}: no binary for this platform; expected entry '{entry}' "
        f"(FMI {fmi_version}); platforms present: {present}"
    )


def _host_elf_machine() -> int | None:
    import platform

    return _ELF_MACHINES.get(platform.machine().lower())


def _check_shared_library_header(path, archive, entry: str) -> None:
    """On Linux, refuse a binary whose ELF header is not a shared library for this machine."""
    if not sys.platform.startswith("linux"):
        return
    header = _read_entry_head(path, archive, archive.getinfo(entry), 20)
    where = f"{path}: entry '{entry}'"
    if len(header) < 20 or header[:4] != _ELF_MAGIC:
        raise UserError(f"{where} is not an ELF file; expected a Linux shared library")
    is_64bit = struct.calcsize("P") == 8
    little = sys.byteorder == "little"
    if header[4] != (2 if is_64bit else 1) or header[5] != (1 if little else 2):
        raise UserError(
            f"{where} is built for another word size or byte order; expected a "
            f"{64 if is_64bit else 32}-bit {sys.byteorder}-endian shared library"
        )
    elf_type, machine = struct.unpack("<HH" if little else ">HH", header[16:20])
    if elf_type != _ELF_TYPE_SHARED:
        raise UserError(f"{where} has ELF type {elf_type}; expected a shared library (3)")
    host = _host_elf_machine()
    if host is not None and machine != host:
        raise UserError(
            f"{where} is built for ELF machine {machine}; expected {host} (this machine)"
        )


#: The functions a co-simulation library must export (checked in its dynamic symbol table,
#: without loading it): FMI 2.0 section 2.1 and 4.2, FMI 3.0 the calls a master makes (every
#: 3.x is held to 3.0's: a minor version keeps them).
REQUIRED_FUNCTIONS = {
    "2.0": tuple(f"fmi2{name}" for name in (
        "GetTypesPlatform", "GetVersion", "SetDebugLogging", "Instantiate", "FreeInstance",
        "SetupExperiment", "EnterInitializationMode", "ExitInitializationMode", "Terminate",
        "Reset", "GetReal", "GetInteger", "GetBoolean", "GetString", "SetReal", "SetInteger",
        "SetBoolean", "SetString", "GetFMUstate", "SetFMUstate", "FreeFMUstate",
        "SerializedFMUstateSize", "SerializeFMUstate", "DeSerializeFMUstate",
        "GetDirectionalDerivative", "SetRealInputDerivatives", "GetRealOutputDerivatives",
        "DoStep", "CancelStep", "GetStatus", "GetRealStatus", "GetIntegerStatus",
        "GetBooleanStatus", "GetStringStatus")),
    "3.0": tuple(f"fmi3{name}" for name in (
        "GetVersion", "InstantiateCoSimulation", "FreeInstance", "EnterInitializationMode",
        "ExitInitializationMode", "Terminate", "DoStep", "GetFloat64", "SetFloat64")),
}
_SHT_DYNSYM = 11
_SHN_UNDEF = 0
_STT_FUNC = 2
_STB_GLOBAL, _STB_WEAK = 1, 2


def elf_defined_functions(image: bytes) -> set[str]:
    """Names of the functions an ELF shared library defines in its dynamic symbol table.

    Read from the bytes alone (section headers, ``.dynsym`` and its string table); nothing is
    loaded.  Raises ``ValueError`` for a truncated or inconsistent file.
    """
    if len(image) < 64 or image[:4] != _ELF_MAGIC:
        raise ValueError("not an ELF file")
    is_64 = image[4] == 2
    end = "<" if image[5] == 1 else ">"
    if is_64:
        shoff, = struct.unpack_from(end + "Q", image, 0x28)
        shentsize, shnum = struct.unpack_from(end + "HH", image, 0x3A)
        section = end + "IIQQQQIIQQ"
        symbol, symbol_size = end + "IBBHQQ", 24
    else:
        shoff, = struct.unpack_from(end + "I", image, 0x20)
        shentsize, shnum = struct.unpack_from(end + "HH", image, 0x2E)
        section = end + "IIIIIIIIII"
        symbol, symbol_size = end + "IIIBBH", 16
    if shoff == 0 or shnum == 0 or shentsize < struct.calcsize(section) \
            or shoff + shnum * shentsize > len(image):
        raise ValueError("no section headers")
    headers = [struct.unpack_from(section, image, shoff + i * shentsize) for i in range(shnum)]
    names = set()
    for header in headers:
        if header[1] != _SHT_DYNSYM:
            continue
        offset, size, link = header[4], header[5], header[6]
        if link >= shnum or offset + size > len(image):
            raise ValueError("dynamic symbol table outside the file")
        strings_offset, strings_size = headers[link][4], headers[link][5]
        if strings_offset + strings_size > len(image):
            raise ValueError("symbol names outside the file")
        strings = image[strings_offset:strings_offset + strings_size]
        for start in range(offset, offset + size - symbol_size + 1, symbol_size):
            fields = struct.unpack_from(symbol, image, start)
            if is_64:
                name_at, info, _, shndx = fields[0], fields[1], fields[2], fields[3]
            else:
                name_at, info, shndx = fields[0], fields[3], fields[5]
            if shndx == _SHN_UNDEF or (info & 0xF) != _STT_FUNC \
                    or (info >> 4) not in (_STB_GLOBAL, _STB_WEAK):
                continue
            stop = strings.find(b"\0", name_at)
            if name_at < len(strings) and stop > name_at:
                names.add(strings[name_at:stop].decode("ascii", "replace"))
    return names


def _check_exported_functions(path, archive, entry: str, fmi_version: str,
                              limits: FmuLimits) -> None:
    """On Linux, refuse a library that lacks an FMI entry point, before any of it is loaded."""
    if not sys.platform.startswith("linux"):
        return
    image = _read_entry_bounded(path, archive, archive.getinfo(entry), limits.entry_bytes)
    try:
        defined = elf_defined_functions(image)
    except (ValueError, struct.error) as exc:
        raise UserError(f"{path}: entry '{entry}': cannot read its symbol table ({exc}); "
                        "expected an intact ELF shared library") from None
    required = REQUIRED_FUNCTIONS["2.0" if fmi_version == "2.0" else "3.0"]
    missing = [name for name in required if name not in defined]
    if missing:
        shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise UserError(f"{path}: entry '{entry}' does not export {len(missing)} FMI "
                        f"{fmi_version} function(s) ({shown}); expected every one of the "
                        "standard's co-simulation functions")


def _read_entry_head(path, archive, info: zipfile.ZipInfo, count: int) -> bytes:
    try:
        with archive.open(info) as stream:
            return stream.read(count)
    except _CORRUPT_ENTRY_ERRORS as exc:
        raise UserError(
            f"{path}: entry '{info.filename}' is corrupt ({exc}); expected an intact ZIP entry"
        ) from None


# --------------------------------------------------------------------------------------------
# extraction

_INSPECT_OPTIONS = ("allow_fmi3", "required_inputs", "required_outputs")
_LIMIT_OPTIONS = (
    "max_unpacked_bytes", "max_entry_bytes", "max_entries", "max_compression_ratio",
    "max_model_description_bytes",
)


def _limits_from_options(options: dict) -> FmuLimits:
    unknown = set(options) - set(_INSPECT_OPTIONS) - set(_LIMIT_OPTIONS)
    if unknown:
        raise TypeError(f"safe_extract_fmu: unknown option(s) {sorted(unknown)}")
    return FmuLimits(**{key: options[key] for key in _LIMIT_OPTIONS if key in options})


def _split_inspect_options(options: dict):
    """``(limits, allow_fmi3, required_inputs, required_outputs)`` for the inspection."""
    return (
        _limits_from_options(options),
        bool(options.get("allow_fmi3", False)),
        tuple(options.get("required_inputs", ("v",))),
        tuple(options.get("required_outputs", ("y",))),
    )


def _prepare_destination(dest: Path) -> tuple[Path, bool]:
    """Create ``dest`` or accept it if it is an empty real folder; ``(resolved, created)``."""
    try:
        mode = os.lstat(dest).st_mode
    except FileNotFoundError:
        mode = None
    except OSError as exc:
        raise UserError(f"{dest}: cannot use as extraction folder ({exc})") from None
    if mode is None:
        try:
            dest.mkdir()
        except FileNotFoundError:
            raise UserError(
                f"{dest}: its parent folder does not exist; expected an existing parent folder"
            ) from None
        except OSError as exc:
            raise UserError(f"{dest}: cannot create the extraction folder ({exc})") from None
        return dest.resolve(strict=True), True
    if stat.S_ISLNK(mode) or not stat.S_ISDIR(mode):
        raise UserError(f"{dest}: is a link or a file; expected an empty or new extraction folder")
    if any(dest.iterdir()):
        raise UserError(f"{dest}: is not empty; expected an empty or new extraction folder")
    return dest.resolve(strict=True), False


def _extract_entries(path, archive, dest: Path, limits: FmuLimits) -> None:
    """Write every entry under ``dest``, counting the bytes actually unpacked."""
    remaining_bytes = limits.max_unpacked_bytes
    for info in archive.infolist():
        parts = info.filename.rstrip("/").split("/")
        if info.is_dir():
            _make_folders(path, dest, parts, info)
            continue
        folder = _make_folders(path, dest, parts[:-1], info)
        allowed_bytes = min(info.file_size, limits.entry_bytes, remaining_bytes)
        remaining_bytes -= _write_entry(path, archive, info, folder / parts[-1], allowed_bytes)


def _make_folders(path, dest: Path, parts, info) -> Path:
    """Create ``dest/parts...`` one real folder at a time; refuse anything that is not one."""
    folder = dest
    for part in parts:
        folder = folder / part
        try:
            os.mkdir(folder, 0o755)
        except FileExistsError:
            if not stat.S_ISDIR(os.lstat(folder).st_mode):
                raise UserError(
                    f"{path}: entry '{info.filename}': '{folder}' is not a real folder; "
                    "expected to extract into folders this extraction created"
                ) from None
        except OSError as exc:
            raise UserError(
                f"{path}: entry '{info.filename}': cannot create '{folder}' ({exc})"
            ) from None
    _check_inside(path, dest, folder, info)
    return folder


def _check_inside(path, dest: Path, target: Path, info) -> None:
    real = os.path.realpath(target)
    if real != str(dest) and not real.startswith(str(dest) + os.sep):
        raise UserError(
            f"{path}: entry '{info.filename}' resolves outside the extraction folder {dest}; "
            "expected a path inside it"
        )


def _write_entry(path, archive, info, target: Path, allowed_bytes: int) -> int:
    """Copy one entry to a new file, refusing more than ``allowed_bytes``; the bytes written."""
    from cosim.files import NEW_FILE_FLAGS

    written = 0
    try:
        descriptor = os.open(target, NEW_FILE_FLAGS, 0o644)
        with os.fdopen(descriptor, "wb") as out, archive.open(info) as stream:
            while chunk := stream.read(_CHUNK_BYTES):
                written += len(chunk)
                if written > allowed_bytes:
                    raise UserError(
                        f"{path}: entry '{info.filename}' unpacks to more than it declared or "
                        f"the limits allow ({allowed_bytes} bytes); expected an honest archive"
                    )
                out.write(chunk)
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, NotImplementedError) as exc:
        raise UserError(f"{path}: entry '{info.filename}' is corrupt ({exc})") from None
    except OSError as exc:
        raise UserError(
            f"{path}: entry '{info.filename}': cannot write '{target}' ({exc})"
        ) from None
    return written


def _remove_written(dest: Path, created: bool) -> None:
    """Undo a failed extraction: remove ``dest`` if it was created, else empty it again."""
    import shutil

    if created:
        shutil.rmtree(dest, ignore_errors=True)
        return
    for child in dest.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child, ignore_errors=True)
        else:
            child.unlink(missing_ok=True)
