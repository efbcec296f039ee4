"""The plant-FMU gate: hostile archives are refused before any of their code runs, nothing lands
outside the extraction folder, and a valid FMU passes.

Every archive is built here with ``zipfile``.  Its shared library is, where a C compiler exists, a
real ``.so`` whose constructor creates a marker file outside the extraction folder: had anything
loaded it, the marker would exist (and ``/proc/self/maps`` would list it).
"""

from __future__ import annotations

import os
import platform
import shutil
import stat
import struct
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest

from cosim.errors import UserError
from cosim.fmu.gate import REQUIRED_FUNCTIONS, FmuInfo, inspect_plant_fmu, safe_extract_fmu

IDENTIFIER = "plant"
FMI2_BINARY = f"binaries/{fmpy.platform}/{IDENTIFIER}{fmpy.sharedLibraryExtension}"
FMI3_BINARY = f"binaries/{fmpy.platform_tuple}/{IDENTIFIER}{fmpy.sharedLibraryExtension}"
MIB = 1024 * 1024
ENCRYPTED_NAME = "resources/secret.bin"

TRAP_SOURCE = r"""
#include <fcntl.h>
#include <unistd.h>
__attribute__((constructor)) static void loaded(void) {
    int fd = open(MARKER, O_WRONLY | O_CREAT, 0644);
    if (fd >= 0) close(fd);
}
int plant_marker(void) { return 42; }
""" + "".join(f"int {name}(void) {{ return 0; }}\n"  # every FMI entry point the gate requires
              for names in REQUIRED_FUNCTIONS.values() for name in names)

DEFAULT_VARIABLES = (("v", 1, "input", "Real"), ("y", 2, "output", "Real"))


# ------------------------------------------------------------------------------------------------
# builders


@pytest.fixture(scope="session")
def trap_library(tmp_path_factory):
    """``(so_bytes, marker_path)``: a library that leaves the marker behind if it is ever loaded.

    Really compiled, or every test using it FAILS: with a stand-in that cannot be loaded, "the
    marker was never written" would prove nothing (the toolchain needs a C compiler anyway, to
    build its FMUs).
    """
    folder = tmp_path_factory.mktemp("trap")
    marker = folder / "LOADED"
    source = folder / "trap.c"
    source.write_text(TRAP_SOURCE)
    output = folder / "trap.so"
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.fail("no C compiler (cc or gcc) on PATH: the trap library cannot be built")
    command = [compiler, "-shared", "-fPIC", f'-DMARKER="{marker}"', str(source), "-o",
               str(output)]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    if result.returncode != 0:
        pytest.fail(f"compiling the trap library failed: {result.stderr[-2000:]}")
    return output.read_bytes(), marker


def fmi2_xml(
    *,
    version: str = "2.0",
    identifier: str = IDENTIFIER,
    variables=DEFAULT_VARIABLES,
    co_simulation: bool = True,
    prolog: str = "",
) -> bytes:
    """An FMI 2 model description (valid by default) with the given scalar variables."""
    rows, outputs = [], []
    for index, (name, reference, causality, kind) in enumerate(variables, start=1):
        start = ' start="0"' if causality == "input" else ""
        variability = "" if kind == "Real" else ' variability="discrete"'
        rows.append(
            f'<ScalarVariable name="{name}" valueReference="{reference}" causality="{causality}"'
            f"{variability}><{kind}{start}/></ScalarVariable>"
        )
        if causality == "output":
            outputs.append(f'<Unknown index="{index}"/>')
    structure = f"<Outputs>{''.join(outputs)}</Outputs>" if outputs else ""
    interface = (
        f'<CoSimulation modelIdentifier="{identifier}" canGetAndSetFMUstate="true"/>'
        if co_simulation
        else f'<ModelExchange modelIdentifier="{identifier}"/>'
    )
    return (
        f'<?xml version="1.0" encoding="UTF-8"?>{prolog}'
        f'<fmiModelDescription fmiVersion="{version}" modelName="plant" '
        'guid="{8c4e810f-3df3-4a00-8276-176fa3c9f000}">'
        f"{interface}<ModelVariables>{''.join(rows)}</ModelVariables>"
        f"<ModelStructure>{structure}</ModelStructure>"
        "</fmiModelDescription>"
    ).encode()


def fmi3_xml(identifier: str = IDENTIFIER) -> bytes:
    """A valid FMI 3 co-simulation model description with Float64 ``v`` (input), ``y`` (output)."""
    return (
        '<?xml version="1.0" encoding="UTF-8"?>'
        '<fmiModelDescription fmiVersion="3.0" modelName="plant" '
        'instantiationToken="{8c4e810f-3df3-4a00-8276-176fa3c9f000}">'
        f'<CoSimulation modelIdentifier="{identifier}"/>'
        '<ModelVariables>'
        '<Float64 name="time" valueReference="0" causality="independent" variability="continuous"/>'
        '<Float64 name="v" valueReference="1" causality="input" start="0"/>'
        '<Float64 name="y" valueReference="2" causality="output"/>'
        '</ModelVariables>'
        '<ModelStructure><Output valueReference="2"/></ModelStructure>'
        "</fmiModelDescription>"
    ).encode()


def good_entries(library: bytes) -> dict:
    return {
        "modelDescription.xml": fmi2_xml(),
        FMI2_BINARY: library,
        "sources/model.c": b"int plant_marker(void) { return 42; }\n",
        "documentation/index.html": b"<html></html>\n",
    }


def write_fmu(path: Path, entries) -> Path:
    """Write ``entries`` (a dict name -> bytes, or a list of (name or ZipInfo, bytes)).

    An entry named ``ENCRYPTED_NAME`` gets the "encrypted" flag set afterwards (``zipfile``
    cannot write encrypted entries).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    items = entries.items() if isinstance(entries, dict) else entries
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about duplicate names
        with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
            for name, data in items:
                archive.writestr(name, data)
    if ENCRYPTED_NAME in dict(items):
        set_encrypted_flag(path, ENCRYPTED_NAME)
    return path


def central_header_offset(raw: bytes, name: str) -> int:
    """Offset of the central-directory header of entry ``name`` in the archive bytes."""
    encoded = name.encode()
    central = raw.find(b"PK\x01\x02")
    while central >= 0:
        length = int.from_bytes(raw[central + 28:central + 30], "little")
        if raw[central + 46:central + 46 + length] == encoded:
            return central
        central = raw.find(b"PK\x01\x02", central + 4)
    raise AssertionError(f"no central header for {name}")


def set_encrypted_flag(path: Path, name: str) -> None:
    """Set bit 0 of the general purpose flags of entry ``name`` in both of its headers."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        local = archive.getinfo(name).header_offset
    raw[local + 6] |= 0x1
    raw[central_header_offset(raw, name) + 8] |= 0x1
    path.write_bytes(bytes(raw))


def set_declared_size(path: Path, name: str, size: int) -> None:
    """Make the central directory lie about the unpacked size of entry ``name``."""
    raw = bytearray(path.read_bytes())
    central = central_header_offset(raw, name)
    raw[central + 24:central + 28] = size.to_bytes(4, "little")
    path.write_bytes(bytes(raw))


def unix_entry(name: str, file_type: int) -> zipfile.ZipInfo:
    """An entry carrying a Unix file type (a link, a FIFO, ...) in its external attributes."""
    info = zipfile.ZipInfo(name)
    info.create_system = 3
    info.external_attr = (file_type | 0o777) << 16
    return info


def symlink_entry(name: str) -> zipfile.ZipInfo:
    return unix_entry(name, stat.S_IFLNK)


def snapshot(root: Path) -> dict:
    """Every path under ``root`` (links not followed) with its type, size and modification time."""
    found = {}
    for folder, dirs, files in os.walk(root):
        for name in dirs + files:
            full = Path(folder) / name
            info = os.lstat(full)
            key = str(full.relative_to(root))
            found[key] = (stat.S_IFMT(info.st_mode), info.st_size, info.st_mtime_ns)
    return found


def mapped_files() -> str:
    """The process's memory map (empty where /proc is not available)."""
    maps = Path("/proc/self/maps")
    return maps.read_text() if maps.exists() else ""


def assert_nothing_ran_or_leaked(tmp_path: Path, before: dict, marker: Path, touched=()) -> None:
    """Same files as ``before`` (folders in ``touched`` may have a new modification time only)."""
    after = snapshot(tmp_path)
    for folder in touched:
        before, after = dict(before), dict(after)
        before[folder], after[folder] = before[folder][:2], after[folder][:2]
    assert after == before, "something was written under the test folder"
    assert not marker.exists(), "the archive's library was loaded"
    assert str(tmp_path) not in mapped_files(), "a file of the test folder is mapped"


# ------------------------------------------------------------------------------------------------
# hostile archives: each (entries builder, inspection options, message fragments)


def _traversal(lib, tmp):
    return {**good_entries(lib), "../x": b"escaped"}


def _nested_traversal(lib, tmp):
    return {**good_entries(lib), "binaries/../../x": b"escaped"}


def _absolute(lib, tmp):
    return {**good_entries(lib), f"{tmp}/abs_x": b"escaped"}


def _drive_letter(lib, tmp):
    return {**good_entries(lib), "C:/x": b"escaped"}


def _backslash(lib, tmp):
    return {**good_entries(lib), "..\\x": b"escaped"}


def _control_char(lib, tmp):
    return {**good_entries(lib), "resources/a\nb": b"x"}


def _symlink(lib, tmp):
    return list(good_entries(lib).items()) + [(symlink_entry("resources/link"), b"/etc/passwd")]


def _symlinked_binary(lib, tmp):
    entries = good_entries(lib)
    del entries[FMI2_BINARY]
    link = (symlink_entry(FMI2_BINARY), str(tmp / "elsewhere.so").encode())
    return list(entries.items()) + [link]


def _fifo(lib, tmp):
    return list(good_entries(lib).items()) + [(unix_entry("resources/pipe", stat.S_IFIFO), b"")]


def _duplicate(lib, tmp):
    return list(good_entries(lib).items()) + [("modelDescription.xml", fmi2_xml())]


def _file_and_folder(lib, tmp):
    return {**good_entries(lib), "resources": b"a file", "resources/data.txt": b"in a folder"}


def _encrypted(lib, tmp):
    return {**good_entries(lib), ENCRYPTED_NAME: b"not really encrypted"}


def _too_big_in_total(lib, tmp):
    half = bytes(MIB // 2)
    return {**good_entries(lib), "resources/a.bin": half, "resources/b.bin": half}


def _too_big_entry(lib, tmp):
    return {**good_entries(lib), "resources/zeros.bin": bytes(2 * MIB)}


def _bomb_ratio(lib, tmp):
    return {**good_entries(lib), "resources/zeros.bin": bytes(8 * MIB)}


def _too_many_entries(lib, tmp):
    return {**good_entries(lib), **{f"resources/{i}.txt": b"x" for i in range(30)}}


def _no_model_description(lib, tmp):
    entries = good_entries(lib)
    del entries["modelDescription.xml"]
    return entries


def _broken_xml(lib, tmp):
    return {**good_entries(lib), "modelDescription.xml": b"<fmiModelDescription fmiVersion='2.0'"}


def _binary_garbage_xml(lib, tmp):
    return {**good_entries(lib), "modelDescription.xml": os.urandom(256)}


def _external_entity(lib, tmp):
    prolog = '<!DOCTYPE fmiModelDescription [<!ENTITY leak SYSTEM "file:///etc/hostname">]>'
    xml = fmi2_xml(prolog=prolog).replace(b'modelName="plant"', b'modelName="&leak;"')
    return {**good_entries(lib), "modelDescription.xml": xml}


def _entity_expansion(lib, tmp):
    prolog = (
        '<!DOCTYPE fmiModelDescription [<!ENTITY a "aaaaaaaaaa">'
        '<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;"><!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;">]>'
    )
    xml = fmi2_xml(prolog=prolog).replace(b'modelName="plant"', b'modelName="&c;"')
    return {**good_entries(lib), "modelDescription.xml": xml}


def _wrong_root(lib, tmp):
    return {**good_entries(lib), "modelDescription.xml": b"<html><body/></html>"}


def _schema_invalid(lib, tmp):
    xml = fmi2_xml().replace(b'guid="{8c4e810f-3df3-4a00-8276-176fa3c9f000}"', b"")
    return {**good_entries(lib), "modelDescription.xml": xml}


def _fmi1(lib, tmp):
    return {**good_entries(lib), "modelDescription.xml": fmi2_xml(version="1.0")}


def _fmi3_not_allowed(lib, tmp):
    return {"modelDescription.xml": fmi3_xml(), FMI3_BINARY: lib}


def _fmi3_wrong_folder(lib, tmp):
    return {"modelDescription.xml": fmi3_xml(), FMI2_BINARY: lib}


def _no_co_simulation(lib, tmp):
    return {**good_entries(lib), "modelDescription.xml": fmi2_xml(co_simulation=False)}


def _bad_identifier(lib, tmp):
    return {**good_entries(lib), "modelDescription.xml": fmi2_xml(identifier="../../evil")}


def _without(name):
    def build(lib, tmp):
        kept = tuple(row for row in DEFAULT_VARIABLES if row[0] != name)
        return {**good_entries(lib), "modelDescription.xml": fmi2_xml(variables=kept)}

    return build


def _with_variables(*variables):
    def build(lib, tmp):
        return {**good_entries(lib), "modelDescription.xml": fmi2_xml(variables=variables)}

    return build


def _other_platform_only(lib, tmp):
    entries = good_entries(lib)
    del entries[FMI2_BINARY]
    others = {"binaries/win64/plant.dll": b"MZ\x90", "binaries/darwin64/plant.dylib": b"\xcf"}
    return {**entries, **others}


def _binary_of_other_identifier(lib, tmp):
    entries = good_entries(lib)
    del entries[FMI2_BINARY]
    return {**entries, f"binaries/{fmpy.platform}/other{fmpy.sharedLibraryExtension}": lib}


def _not_elf(lib, tmp):
    return {**good_entries(lib), FMI2_BINARY: b"#!/bin/sh\nrm -rf /\n"}


def _wrong_machine(lib, tmp):
    ident = b"\x7fELF" + bytes([2, 1, 1]) + bytes(9)
    foreign = 183 if platform.machine() != "aarch64" else 62
    header = ident + struct.pack("<HHI", 3, foreign, 1)
    return {**good_entries(lib), FMI2_BINARY: header + bytes(64)}


HOSTILE = {
    "path traversal ../x": (_traversal, {}, ["'../x'", "'..' component"]),
    "nested traversal": (_nested_traversal, {}, ["binaries/../../x", "'..' component"]),
    "absolute path": (_absolute, {}, ["abs_x", "absolute path"]),
    "drive letter": (_drive_letter, {}, ["'C:/x'", "drive letter"]),
    "backslash": (_backslash, {}, ["backslash"]),
    "control character": (_control_char, {}, ["control character"]),
    "symlink entry": (_symlink, {}, ["'resources/link'", "symbolic link"]),
    "symlink as the binary": (_symlinked_binary, {}, [FMI2_BINARY, "symbolic link"]),
    "FIFO entry": (_fifo, {}, ["'resources/pipe' is a special file"]),
    "duplicate entry": (_duplicate, {}, ["'modelDescription.xml' appears twice"]),
    "file and folder": (_file_and_folder, {}, ["'resources' is both a file and a folder"]),
    "encrypted entry": (_encrypted, {}, ["'resources/secret.bin' is encrypted"]),
    "beyond total size limit": (
        _too_big_in_total,
        {"max_unpacked_bytes": MIB},
        ["'resources/b.bin'", f"{MIB} bytes in total"],
    ),
    "beyond per-entry limit": (
        _too_big_entry,
        {"max_entry_bytes": MIB},
        ["'resources/zeros.bin' unpacks to 2097152 bytes", "per entry"],
    ),
    "zip bomb ratio": (_bomb_ratio, {}, ["'resources/zeros.bin' expands", "zip-bomb ratio"]),
    "too many entries": (_too_many_entries, {"max_entries": 10}, ["34 entries", "at most 10"]),
    "missing modelDescription.xml": (
        _no_model_description, {}, ["'modelDescription.xml' is missing"]
    ),
    "broken XML": (_broken_xml, {}, ["not well-formed XML"]),
    "binary garbage as XML": (_binary_garbage_xml, {}, ["modelDescription.xml", "expected"]),
    "external entity (XXE)": (_external_entity, {}, ["declares a DTD or entities"]),
    "entity expansion": (_entity_expansion, {}, ["declares a DTD or entities"]),
    "wrong root element": (_wrong_root, {}, ["root element is <html>"]),
    "schema invalid": (_schema_invalid, {}, ["fails validation"]),
    "FMI 1.0": (_fmi1, {}, ["fmiVersion is '1.0'", "expected '2.0'"]),
    "FMI 3 not allowed": (_fmi3_not_allowed, {}, ["fmiVersion is '3.0'", "expected '2.0'"]),
    "FMI 3 binary in the FMI 2 folder": (
        _fmi3_wrong_folder, {"allow_fmi3": True}, [f"expected entry '{FMI3_BINARY}'", fmpy.platform]
    ),
    "no CoSimulation": (_no_co_simulation, {}, ["no CoSimulation interface"]),
    "model identifier not a C identifier": (
        _bad_identifier, {}, ["'../../evil' is not a C identifier"]
    ),
    "missing v": (_without("v"), {}, ["variable 'v' is missing", "causality 'input'"]),
    "missing y": (_without("y"), {}, ["variable 'y' is missing", "causality 'output'"]),
    "v is an output": (
        _with_variables(("v", 1, "output", "Real"), ("y", 2, "output", "Real")), {},
        [
            "variable 'v' has causality 'output'",
            "expected a scalar Real variable with causality 'input'",
        ],
    ),
    "y is an Integer": (
        _with_variables(("v", 1, "input", "Real"), ("y", 2, "output", "Integer")), {},
        ["variable 'y' has type 'Integer'", "Real"],
    ),
    "v and y share a reference": (
        _with_variables(("v", 1, "input", "Real"), ("y", 1, "output", "Real")), {},
        ["share value reference 1"],
    ),
    "required extra output missing": (
        _with_variables(*DEFAULT_VARIABLES),
        {"required_outputs": ("y", "y_true")},
        ["variable 'y_true' is missing"],
    ),
    "other platforms only": (
        _other_platform_only,
        {},
        [f"expected entry '{FMI2_BINARY}'", "platforms present: darwin64, win64"],
    ),
    "binary of another identifier": (
        _binary_of_other_identifier, {}, [f"expected entry '{FMI2_BINARY}'"]
    ),
    "binary not ELF": (_not_elf, {}, [FMI2_BINARY, "not an ELF file"]),
    "binary for another machine": (_wrong_machine, {}, [FMI2_BINARY, "ELF machine"]),
}


@pytest.mark.parametrize("case", sorted(HOSTILE), ids=sorted(HOSTILE))
def test_hostile_archive_is_refused_before_anything_runs_or_is_written(
    case, tmp_path, trap_library
):
    library, marker = trap_library
    build, options, fragments = HOSTILE[case]
    fmu = write_fmu(tmp_path / "in" / "foreign.fmu", build(library, tmp_path))
    dest = tmp_path / "work" / "extracted"
    dest.parent.mkdir()
    before = snapshot(tmp_path)

    with pytest.raises(UserError) as inspected:
        inspect_plant_fmu(fmu, **options)
    with pytest.raises(UserError) as extracted:
        safe_extract_fmu(fmu, dest, **options)

    for message in (str(inspected.value), str(extracted.value)):
        assert str(fmu) in message
        for fragment in fragments:
            assert fragment in message, message
    assert not dest.exists()
    assert_nothing_ran_or_leaked(tmp_path, before, marker)


def test_a_file_that_is_not_a_zip_archive_is_refused(tmp_path):
    fmu = tmp_path / "plain.fmu"
    fmu.write_bytes(b"this is not a zip archive\n" * 10)
    with pytest.raises(UserError, match="not a readable ZIP archive"):
        inspect_plant_fmu(fmu)
    with pytest.raises(UserError, match="no such FMU file"):
        inspect_plant_fmu(tmp_path / "missing.fmu")


def test_extraction_that_fails_midway_removes_what_it_wrote(tmp_path, trap_library):
    """A stored entry corrupted after packing passes inspection but fails its CRC on extraction."""
    library, marker = trap_library
    payload = b"PAYLOAD-" * 512
    entries = list(good_entries(library).items())
    fmu = tmp_path / "in" / "corrupt.fmu"
    fmu.parent.mkdir()
    with zipfile.ZipFile(fmu, "w", zipfile.ZIP_STORED) as archive:
        for name, data in entries:
            archive.writestr(name, data)
        archive.writestr("resources/zz_data.bin", payload)
    raw = fmu.read_bytes()
    fmu.write_bytes(raw.replace(payload, payload[:-8] + b"TAMPERED", 1))
    inspect_plant_fmu(fmu)  # the entries inspection reads are intact
    dest = tmp_path / "work" / "extracted"
    dest.parent.mkdir()
    before = snapshot(tmp_path)

    with pytest.raises(UserError, match=r"'resources/zz_data.bin' is corrupt"):
        safe_extract_fmu(fmu, dest)

    assert not dest.exists()
    assert_nothing_ran_or_leaked(tmp_path, before, marker, touched=("work",))


def test_an_entry_that_unpacks_beyond_its_declared_size_is_cut_off(tmp_path, trap_library):
    """The central directory says 1000 bytes, the data is 4 MiB of zeros: extraction stops."""
    library, marker = trap_library
    entries = {**good_entries(library), "resources/zeros.bin": bytes(4 * MIB)}
    fmu = write_fmu(tmp_path / "in" / "liar.fmu", entries)
    set_declared_size(fmu, "resources/zeros.bin", 1000)
    assert inspect_plant_fmu(fmu, max_unpacked_bytes=MIB).unpacked_bytes < MIB
    dest = tmp_path / "work" / "extracted"
    dest.parent.mkdir()
    before = snapshot(tmp_path)

    with pytest.raises(UserError, match=r"'resources/zeros.bin' (is corrupt|unpacks to more)"):
        safe_extract_fmu(fmu, dest, max_unpacked_bytes=MIB)

    assert not dest.exists()
    assert_nothing_ran_or_leaked(tmp_path, before, marker, touched=("work",))


# ------------------------------------------------------------------------------------------------
# valid FMUs


def test_valid_fmi2_fmu_is_inspected_without_extracting(tmp_path, trap_library):
    library, marker = trap_library
    fmu = write_fmu(tmp_path / "good.fmu", good_entries(library))
    before = snapshot(tmp_path)

    info = inspect_plant_fmu(fmu)

    assert isinstance(info, FmuInfo)
    assert info.fmi_version == "2.0"
    assert info.model_identifier == IDENTIFIER
    assert dict(info.value_references) == {"v": 1, "y": 2}
    assert info.platforms == (fmpy.platform,)
    assert info.binary_entry == FMI2_BINARY
    assert info.entry_count == 4
    assert not info.has_model_exchange
    assert_nothing_ran_or_leaked(tmp_path, before, marker)


def test_valid_fmu_extracts_inside_the_folder_only(tmp_path, trap_library):
    library, marker = trap_library
    entries = good_entries(library)
    fmu = write_fmu(tmp_path / "in" / "good.fmu", entries)
    dest = tmp_path / "work" / "extracted"
    dest.parent.mkdir()
    before = snapshot(tmp_path)

    result = safe_extract_fmu(fmu, dest)

    assert result == dest.resolve()
    for name, data in entries.items():
        assert (dest / name).read_bytes() == data
    after = snapshot(tmp_path)
    inside = os.path.join("work", "extracted")
    added = set(after) - set(before)
    assert added and all(path == inside or path.startswith(inside + os.sep) for path in added)
    unchanged = {key: value for key, value in after.items() if key in before and key != "work"}
    assert unchanged == {key: value for key, value in before.items() if key != "work"}
    assert not marker.exists() and str(dest) not in mapped_files()


def test_valid_fmi3_fmu_is_accepted_when_allowed(tmp_path, trap_library):
    library, marker = trap_library
    entries = {"modelDescription.xml": fmi3_xml(), FMI3_BINARY: library}
    fmu = write_fmu(tmp_path / "good3.fmu", entries)

    info = inspect_plant_fmu(fmu, allow_fmi3=True)

    assert info.fmi_version == "3.0"
    assert info.binary_entry == FMI3_BINARY
    assert dict(info.value_references) == {"v": 1, "y": 2}
    assert info.instantiation_token == "{8c4e810f-3df3-4a00-8276-176fa3c9f000}"
    assert not marker.exists()


@pytest.mark.parametrize("occupant", ["file", "symlink"])
def test_destination_that_is_not_an_empty_folder_is_refused(tmp_path, trap_library, occupant):
    library, _ = trap_library
    fmu = write_fmu(tmp_path / "good.fmu", good_entries(library))
    dest = tmp_path / "dest"
    target = tmp_path / "elsewhere"
    target.mkdir()
    if occupant == "file":
        dest.mkdir()
        (dest / "previous.txt").write_text("keep me")
        expected = "is not empty"
    else:
        dest.symlink_to(target, target_is_directory=True)
        expected = "is a link or a file"
    before = snapshot(tmp_path)

    with pytest.raises(UserError, match=expected):
        safe_extract_fmu(fmu, dest)

    assert snapshot(tmp_path) == before
    assert not any(target.iterdir())


def test_an_existing_empty_folder_is_used(tmp_path, trap_library):
    library, _ = trap_library
    fmu = write_fmu(tmp_path / "good.fmu", good_entries(library))
    dest = tmp_path / "dest"
    dest.mkdir()
    assert safe_extract_fmu(fmu, dest) == dest.resolve()
    assert (dest / FMI2_BINARY).is_file()


def test_a_destination_without_parent_folder_is_refused(tmp_path, trap_library):
    library, _ = trap_library
    fmu = write_fmu(tmp_path / "good.fmu", good_entries(library))
    before = snapshot(tmp_path)
    with pytest.raises(UserError, match="parent folder does not exist"):
        safe_extract_fmu(fmu, tmp_path / "missing" / "dest")
    assert snapshot(tmp_path) == before


def test_the_toolchains_own_plant_fmu_passes(tmp_path):
    from cosim.fmu.build import build_plant_fmu

    fmu = Path(build_plant_fmu(tmp_path / "build"))

    info = inspect_plant_fmu(fmu, required_outputs=("y", "y_true"))
    dest = safe_extract_fmu(fmu, tmp_path / "extracted", required_outputs=("y", "y_true"))

    assert info.model_identifier == "pzt_stage"
    assert (dest / info.binary_entry).is_file()


def test_the_trap_library_is_armed(tmp_path, trap_library):
    """The detector works: loading the trap library (in a child process) leaves the marker."""
    library, marker = trap_library
    armed = tmp_path / "armed.so"
    armed.write_bytes(library)
    load = f"import ctypes; ctypes.CDLL({str(armed)!r})"
    assert not marker.exists()
    result = subprocess.run([sys.executable, "-c", load], capture_output=True, timeout=60)
    assert result.returncode == 0, result.stderr
    try:
        assert marker.exists()
    finally:
        marker.unlink(missing_ok=True)


# ------------------------------------------------------------------------------------------------
# extraction in detail: folder entries, names, modes, what appears in the destination meanwhile,
# the byte accounting, the memory bound, the undo into an existing folder


def _folder_entry(name: str) -> zipfile.ZipInfo:
    info = zipfile.ZipInfo(name)
    info.external_attr = (stat.S_IFDIR | 0o755) << 16
    return info


def test_folder_entries_and_every_name_are_extracted_as_they_are(tmp_path, trap_library):
    """Folder entries first (as many zip tools write them), an empty folder, names ending in
    'X' and in a space: each lands under its own name; files get mode 0644, folders 0755."""
    library, marker = trap_library
    files = {**good_entries(library), "resources/MATRIX": b"x" * 10, "resources/notes ": b"n",
             "sources/BOX": b"b", "sources/BO": b"o"}
    entries = [(_folder_entry("resources/"), b""), (_folder_entry("empty/"), b""),
               (_folder_entry("binaries/"), b""), *files.items()]
    fmu = write_fmu(tmp_path / "in" / "folders.fmu", entries)
    dest = tmp_path / "out"
    previous = os.umask(0)
    try:
        safe_extract_fmu(fmu, dest)
    finally:
        os.umask(previous)
    for name, data in files.items():
        assert (dest / name).read_bytes() == data, name
        assert stat.S_IMODE(os.lstat(dest / name).st_mode) == 0o644, name
    for folder in ("resources", "empty", "binaries", f"binaries/{fmpy.platform}", "sources"):
        assert stat.S_IMODE(os.lstat(dest / folder).st_mode) == 0o755, folder
    assert not any((dest / "empty").iterdir())
    assert sorted(p.name for p in (dest / "resources").iterdir()) == ["MATRIX", "notes "]
    assert not marker.exists()


def _corrupt_last_entry_fmu(path: Path, library: bytes) -> Path:
    """A valid FMU with folder entries and a stored last entry whose data is damaged."""
    payload = b"PAYLOAD-" * 512
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr(_folder_entry("resources/"), b"")
        for name, data in good_entries(library).items():
            archive.writestr(name, data)
        archive.writestr("zz_data.bin", payload)
    path.write_bytes(path.read_bytes().replace(payload, payload[:-8] + b"TAMPERED", 1))
    return path


def test_a_failed_extraction_into_an_existing_folder_empties_it_and_keeps_it(tmp_path,
                                                                              trap_library):
    library, marker = trap_library
    fmu = _corrupt_last_entry_fmu(tmp_path / "in" / "corrupt.fmu", library)
    dest = tmp_path / "dest"
    dest.mkdir()
    with pytest.raises(UserError, match=r"'zz_data.bin' is corrupt"):
        safe_extract_fmu(fmu, dest)
    assert dest.is_dir() and not any(dest.iterdir())
    assert not marker.exists()


def _open_fmu(tmp_path: Path, library: bytes, extra=None):
    fmu = write_fmu(tmp_path / "in" / "good.fmu", {**good_entries(library), **(extra or {})})
    return fmu, zipfile.ZipFile(fmu)


def test_a_link_or_file_that_appears_in_the_destination_is_not_followed(tmp_path, trap_library):
    """Another process may put a link or a file into the destination after it was found
    empty: the extraction (here given such a destination directly) refuses to go through a
    linked folder or to write through a linked or existing file, naming the FMU and entry."""
    from cosim.fmu.gate import FmuLimits, _extract_entries

    library, _ = trap_library
    fmu, archive = _open_fmu(tmp_path, library)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "model.c").write_bytes(b"keep")
    cases = {
        "linked folder": (lambda d: (d / "sources").symlink_to(outside, target_is_directory=True),
                          r"'sources/model.c': '.*sources' is not a real folder; expected to "
                          "extract into folders this extraction created$"),
        "linked file": (lambda d: ((d / "sources").mkdir(),
                                   (d / "sources" / "model.c").symlink_to(outside / "model.c")),
                        r"'sources/model.c': cannot write '.*model.c'"),
        "existing file": (lambda d: ((d / "sources").mkdir(),
                                     (d / "sources" / "model.c").write_bytes(b"mine")),
                          r"'sources/model.c': cannot write '.*model.c'"),
    }
    with archive:
        for case, (prepare, message) in cases.items():
            dest = tmp_path / case.replace(" ", "_")
            dest.mkdir()
            prepare(dest)
            with pytest.raises(UserError, match=message) as refused:
                _extract_entries(fmu, archive, dest.resolve(), FmuLimits())
            assert str(refused.value).startswith(f"{fmu}: entry "), case
            assert (outside / "model.c").read_bytes() == b"keep" and \
                sorted(p.name for p in outside.iterdir()) == ["model.c"], case
    assert (tmp_path / "existing_file" / "sources" / "model.c").read_bytes() == b"mine"


def test_a_path_outside_the_destination_is_refused_by_the_last_check(tmp_path):
    from cosim.fmu.gate import _check_inside

    dest = tmp_path / "dest"
    dest.mkdir()
    info = zipfile.ZipInfo("resources/x")
    _check_inside("a.fmu", dest, dest / "resources", info)  # inside: no error
    _check_inside("a.fmu", dest, dest, info)
    with pytest.raises(UserError) as refused:
        _check_inside("a.fmu", dest, tmp_path / "dest-sibling", info)
    assert str(refused.value) == (f"a.fmu: entry 'resources/x' resolves outside the extraction "
                                  f"folder {dest}; expected a path inside it")


def test_names_too_long_for_the_file_system_are_user_errors_and_nothing_stays(tmp_path,
                                                                             trap_library):
    library, _ = trap_library
    long = "a" * 300
    for extra, message in (({f"resources/{long}/x.txt": b"x"}, "cannot create"),
                           ({f"resources/{long}": b"x"}, "cannot write")):
        fmu = write_fmu(tmp_path / "in" / f"{message[-5:]}.fmu", {**good_entries(library), **extra})
        dest = tmp_path / f"dest-{message[-5:]}"
        with pytest.raises(UserError, match=f"^{fmu}: entry 'resources/{long}.*': {message} ") \
                as refused:
            safe_extract_fmu(fmu, dest)
        assert "File name too long" in str(refused.value)
        assert not dest.exists()


def test_the_byte_accounting_refuses_more_than_allowed_whatever_the_chunks(tmp_path,
                                                                          trap_library):
    """200 KiB written in 64 KiB chunks against an allowance of 100,000 bytes: refused at the
    second chunk (the count is of all chunks together), the message names the allowance."""
    from cosim.fmu.gate import _write_entry

    library, _ = trap_library
    data = np.random.default_rng(0).bytes(200 * 1024)
    fmu, archive = _open_fmu(tmp_path, library, {"resources/big.bin": data})
    with archive:
        info = archive.getinfo("resources/big.bin")
        with pytest.raises(UserError) as refused:
            _write_entry(fmu, archive, info, tmp_path / "big.bin", 100_000)
        assert str(refused.value) == (
            f"{fmu}: entry 'resources/big.bin' unpacks to more than it declared or the limits "
            "allow (100000 bytes); expected an honest archive")
        assert _write_entry(fmu, archive, info, tmp_path / "whole.bin", len(data)) == len(data)
    assert (tmp_path / "whole.bin").read_bytes() == data


def test_extraction_holds_one_chunk_of_an_entry_in_memory_not_the_entry(tmp_path, trap_library):
    """A 6 MiB entry (incompressible, so no bomb) is copied in 64 KiB chunks: the traced peak
    stays below 1 MiB."""
    import tracemalloc

    library, _ = trap_library
    fmu = write_fmu(tmp_path / "in" / "big.fmu",
                    {**good_entries(library),
                     "resources/big.bin": np.random.default_rng(1).bytes(6 * MIB)})
    inspect_plant_fmu(fmu)
    tracemalloc.start()
    try:
        safe_extract_fmu(fmu, tmp_path / "out")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert (tmp_path / "out" / "resources" / "big.bin").stat().st_size == 6 * MIB
    assert peak < MIB, peak


def test_a_destination_that_is_a_file_or_lies_under_one_is_refused(tmp_path, trap_library):
    library, _ = trap_library
    fmu = write_fmu(tmp_path / "good.fmu", good_entries(library))
    a_file = tmp_path / "a_file"
    a_file.write_text("keep")
    with pytest.raises(UserError, match=f"^{a_file}: is a link or a file; expected an empty or "
                                        "new extraction folder$"):
        safe_extract_fmu(fmu, a_file)
    with pytest.raises(UserError, match=f"^{a_file / 'dest'}: cannot use as extraction folder "
                                        r"\(.*Not a directory"):
        safe_extract_fmu(fmu, a_file / "dest")
    assert a_file.read_text() == "keep"


# ------------------------------------------------------------------------------------------------
# the ELF symbol reader on hand-made images of every word size and byte order


def _elf_image(bits: int, order: str, symbols, last: str = "headers") -> bytes:
    """An ELF shared object with only a .dynstr and a .dynsym section: ``symbols`` are
    ``(name, bind, type, shndx)``; ``last`` is the part that ends the file ("headers" (the
    section headers), "symbols" or "strings")."""
    end = "<" if order == "little" else ">"
    strings = b"\0" + b"".join(name.encode() + b"\0" for name, *_ in symbols)
    offsets, at = [], 1
    for name, *_ in symbols:
        offsets.append(at)
        at += len(name) + 1
    if bits == 64:
        sym = [struct.pack(end + "IBBHQQ", 0, 0, 0, 0, 0, 0)]
        sym += [struct.pack(end + "IBBHQQ", off, (bind << 4) | kind, 0, shndx, 0x1000, 8)
                for off, (_, bind, kind, shndx) in zip(offsets, symbols)]
        sym_size, sec_fmt = 24, "IIQQQQIIQQ"
    else:
        sym = [struct.pack(end + "IIIBBH", 0, 0, 0, 0, 0, 0)]
        sym += [struct.pack(end + "IIIBBH", off, 0x1000, 8, (bind << 4) | kind, 0, shndx)
                for off, (_, bind, kind, shndx) in zip(offsets, symbols)]
        sym_size, sec_fmt = 16, "IIIIIIIIII"
    symtab = b"".join(sym)
    sh_size, n_sections = struct.calcsize(end + sec_fmt), 3
    order_of_parts = {"headers": ("strings", "symbols", "headers"),
                      "symbols": ("strings", "headers", "symbols"),
                      "strings": ("symbols", "headers", "strings")}[last]
    sizes = {"strings": len(strings), "symbols": len(symtab), "headers": n_sections * sh_size}
    where, at = {}, 64
    for part in order_of_parts:
        where[part] = at
        at += sizes[part]
    sections = [
        struct.pack(end + sec_fmt, *([0] * 10)),
        struct.pack(end + sec_fmt, 1, 3, 0, 0, where["strings"], len(strings), 0, 0, 1, 0),
        struct.pack(end + sec_fmt, 9, 11, 0, 0, where["symbols"], len(symtab), 1, 1, 8,
                    sym_size),
    ]
    ident = b"\x7fELF" + bytes([2 if bits == 64 else 1, 1 if order == "little" else 2, 1]) \
        + bytes(9)
    if bits == 64:
        rest = struct.pack(end + "HHIQQQIHHHHHH", 3, 62, 1, 0, 0, where["headers"], 0, 64, 0, 0,
                           sh_size, n_sections, 0)
    else:
        rest = struct.pack(end + "HHIIIIIHHHHHH", 3, 3, 1, 0, 0, where["headers"], 0, 52, 0, 0,
                           sh_size, n_sections, 0)
    blobs = {"strings": strings, "symbols": symtab, "headers": b"".join(sections)}
    return (ident + rest).ljust(64, b"\0") + b"".join(blobs[part] for part in order_of_parts)


ELF_SYMBOLS = [("fmi2DoStep", 1, 2, 7), ("weak_function", 2, 2, 7), ("undefined_call", 1, 2, 0),
               ("a_variable", 1, 1, 7), ("local_helper", 0, 2, 7), ("absolute_fn", 1, 2, 0xFFF1),
               ("", 1, 2, 7)]  # the last: a defined function without a name


@pytest.mark.parametrize("bits, order", [(64, "little"), (64, "big"), (32, "little"),
                                         (32, "big")])
@pytest.mark.parametrize("last", ["headers", "symbols", "strings"])
def test_the_elf_reader_finds_the_defined_global_and_weak_functions(bits, order, last):
    from cosim.fmu.gate import elf_defined_functions

    image = _elf_image(bits, order, ELF_SYMBOLS, last)
    assert elf_defined_functions(image) == {"fmi2DoStep", "weak_function", "absolute_fn"}


def test_the_elf_reader_on_the_compiled_trap_library(tmp_path, trap_library):
    from cosim.fmu.gate import elf_defined_functions

    library, _ = trap_library
    names = elf_defined_functions(library)
    assert "plant_marker" in names and set(REQUIRED_FUNCTIONS["2.0"]) <= names
    assert "loaded" not in names  # static: a local symbol
    assert "open" not in names and "close" not in names  # imported: undefined here
    nm = shutil.which("nm")
    if nm is not None:  # binutils' own reading of the dynamic symbols agrees exactly
        armed = tmp_path / "trap.so"
        armed.write_bytes(library)
        listing = subprocess.run([nm, "-D", "--defined-only", str(armed)],
                                 capture_output=True, text=True, check=True).stdout
        functions = {line.split()[-1] for line in listing.splitlines()
                     if len(line.split()) == 3 and line.split()[1] in ("T", "W")}
        assert names == functions


def test_the_elf_reader_keeps_a_non_ascii_name_readable():
    from cosim.fmu.gate import elf_defined_functions

    image = _elf_image(64, "little", [("caf\u00e9", 1, 2, 7)])
    assert elf_defined_functions(image) == {"caf\ufffd\ufffd"}


def test_the_elf_reader_refuses_truncated_and_inconsistent_images():
    from cosim.fmu.gate import elf_defined_functions

    good = _elf_image(64, "little", ELF_SYMBOLS)
    cases = {
        b"\x7fELF" + bytes(40): "not an ELF file",  # an ELF header cut short
        b"MZ" + bytes(200): "not an ELF file",
        good[:64].replace(good[0x28:0x30], bytes(8)): "no section headers",  # exactly 64 bytes
        good[:-10]: "no section headers",  # the section headers cut
    }
    for image, message in cases.items():
        with pytest.raises(ValueError, match=f"^{message}$"):
            elf_defined_functions(image)
    # the symbol table's link or extent outside the file, its names beyond the end
    sym_header_at = len(good) - 64
    strings_header_at = len(good) - 128

    def patched(at: int, fmt: str, value: int) -> bytes:
        image = bytearray(good)
        image[at: at + struct.calcsize(fmt)] = struct.pack(fmt, value)
        return bytes(image)

    sym_offset = struct.unpack_from("<Q", good, sym_header_at + 24)[0]
    strings_offset = struct.unpack_from("<Q", good, strings_header_at + 24)[0]
    for image, message in (
            (patched(sym_header_at + 40, "<I", 3), "dynamic symbol table outside the file"),
            (patched(sym_header_at + 32, "<Q", len(good) - sym_offset + 1),
             "dynamic symbol table outside the file"),
            (patched(strings_header_at + 32, "<Q", len(good) - strings_offset + 1),
             "symbol names outside the file")):
        with pytest.raises(ValueError, match=f"^{message}$"):
            elf_defined_functions(image)


def test_a_destination_that_cannot_be_created_is_a_user_error(tmp_path, trap_library):
    """sysfs refuses new folders to everyone (root included): mkdir fails other than for a
    missing parent."""
    library, _ = trap_library
    fmu = write_fmu(tmp_path / "good.fmu", good_entries(library))
    dest = Path("/sys/cosim-test-extraction")
    assert Path("/sys").is_dir() and not dest.exists()
    with pytest.raises(UserError, match=f"^{dest}: cannot create the extraction folder "
                                        r"\(.*Operation not permitted"):
        safe_extract_fmu(fmu, dest)


# ------------------------------------------------------------------------------------------------
# the library's header and exports, the archive's total ratio: the messages in full


def _refusal(tmp_path: Path, entries, name: str = "x.fmu", **options) -> str:
    fmu = write_fmu(tmp_path / name, entries)
    with pytest.raises(UserError) as refused:
        inspect_plant_fmu(fmu, **options)
    return str(refused.value).removeprefix(f"{fmu}: ")


def test_a_library_missing_fmi_functions_is_refused_naming_them(tmp_path, trap_library):
    library, _ = trap_library
    required = REQUIRED_FUNCTIONS["2.0"]
    symbols = [(name, 1, 2, 7) for name in required]
    cases = {
        "one function": ([("fmi2DoStep", 1, 2, 7)], required[:5], len(required) - 1, True),
        "five missing": (symbols[5:], required[:5], 5, False),
        "six missing": (symbols[6:], required[:5], 6, True),
    }
    for case, (present, shown, count, more) in cases.items():
        image = _elf_image(64, "little", present)
        message = _refusal(tmp_path, {**good_entries(library), FMI2_BINARY: image},
                           f"{count}.fmu")
        assert message == (
            f"entry '{FMI2_BINARY}' does not export {count} FMI 2.0 function(s) "
            f"({', '.join(shown)}{', ...' if more else ''}); expected every one of the "
            "standard's co-simulation functions"), case
    fmi3 = _refusal(tmp_path, {"modelDescription.xml": fmi3_xml(),
                               FMI3_BINARY: _elf_image(64, "little", [("fmi3DoStep", 1, 2, 7)])},
                    "fmi3.fmu", allow_fmi3=True)
    assert fmi3.startswith(f"entry '{FMI3_BINARY}' does not export 8 FMI 3.0 function(s) "
                           "(fmi3GetVersion, fmi3InstantiateCoSimulation, ")
    broken = _elf_image(64, "little", symbols)[:200]  # the section headers cut off
    assert _refusal(tmp_path, {**good_entries(library), FMI2_BINARY: broken}, "cut.fmu") == (
        f"entry '{FMI2_BINARY}': cannot read its symbol table (no section headers); expected "
        "an intact ELF shared library")


def test_a_library_of_another_kind_is_refused_by_its_header(tmp_path, trap_library):
    library, _ = trap_library
    header = bytearray(library[:64])
    where = f"entry '{FMI2_BINARY}'"
    expected_kind = f"expected a 64-bit {sys.byteorder}-endian shared library"
    for position, value in ((4, 1), (5, 2)):  # 32-bit; big-endian
        image = bytearray(library)
        image[position] = value
        assert _refusal(tmp_path, {**good_entries(library), FMI2_BINARY: bytes(image)},
                        f"kind{position}.fmu") == (
            f"{where} is built for another word size or byte order; {expected_kind}")
    executable = bytearray(library)
    executable[16:18] = struct.pack("<H", 2)
    assert _refusal(tmp_path, {**good_entries(library), FMI2_BINARY: bytes(executable)},
                    "exe.fmu") == f"{where} has ELF type 2; expected a shared library (3)"
    short = bytes(header[:12])
    assert _refusal(tmp_path, {**good_entries(library), FMI2_BINARY: short}, "short.fmu") == (
        f"{where} is not an ELF file; expected a Linux shared library")


def test_many_small_entries_that_expand_like_a_bomb_together_are_refused(tmp_path,
                                                                         trap_library):
    """40 entries of 512 KiB of zeros: each below the per-entry ratio check's 1 MiB, together
    20 MiB from a few kB."""
    library, _ = trap_library
    zeros = {f"resources/z{i:02d}.bin": bytes(MIB // 2) for i in range(40)}
    fmu = write_fmu(tmp_path / "bombs.fmu", {**good_entries(library), **zeros})
    with zipfile.ZipFile(fmu) as archive:
        infos = archive.infolist()
    unpacked = sum(i.file_size for i in infos)
    packed = sum(i.compress_size for i in infos)
    with pytest.raises(UserError) as refused:
        inspect_plant_fmu(fmu)
    assert str(refused.value) == (
        f"{fmu}: the archive's 44 entries expand {unpacked / packed:.0f}-fold together "
        f"({packed} -> {unpacked} bytes), a zip-bomb ratio; expected at most 200-fold")
    inspect_plant_fmu(fmu, max_compression_ratio=unpacked / packed * 1.01)  # within the limit



# ------------------------------------------------------------------------------------------------
# each check's verdict at its boundary and its message in full


@pytest.mark.parametrize("name, problem", [
    ("", "has an empty name"), ("a\x1fb", "contains a control character"),
    ("a\x7fb", "contains a control character"), ("a b/c d.txt", None), ("caf\x80", None),
    ("a\\b", "contains a backslash"), ("/etc/x", "is an absolute path"),
    ("C:x", "has a drive letter or a colon"), ("a/b:c", "has a drive letter or a colon"),
    ("dir/", None), ("a/b", None), ("../x/", "has a '..' component"),
    ("a/../", "has a '..' component"), ("x/../", "has a '..' component"),
    ("a/./b", "has a '.' component"), ("a//b", "has an empty path component"),
    ("a/", None), ("a/b/c/", None),
])
def test_each_entry_name_problem_is_named(name, problem):
    from cosim.fmu.gate import _entry_name_problem

    assert _entry_name_problem(name) == problem


def test_an_entry_name_refusal_says_what_was_expected(tmp_path, trap_library):
    library, _ = trap_library
    message = _refusal(tmp_path, {**good_entries(library), "../x": b"escaped"})
    assert message == ("entry '../x' has a '..' component; expected a relative path inside the "
                       "FMU (forward slashes, no '..', no drive, no leading '/')")


def test_the_limits_refuse_nonsense_and_take_the_smaller_entry_limit():
    from cosim.fmu.gate import FmuLimits

    for name in ("max_unpacked_bytes", "max_entries", "max_model_description_bytes"):
        with pytest.raises(ValueError, match=f"^FmuLimits.{name} must be > 0$"):
            FmuLimits(**{name: 0})
        FmuLimits(**{name: 1})
    with pytest.raises(ValueError, match="^FmuLimits.max_entry_bytes must be > 0 or None$"):
        FmuLimits(max_entry_bytes=0)
    with pytest.raises(ValueError, match="^FmuLimits.max_compression_ratio must be > 1$"):
        FmuLimits(max_compression_ratio=1.0)
    FmuLimits(max_compression_ratio=1.001)
    assert FmuLimits(max_unpacked_bytes=10, max_entry_bytes=1).entry_bytes == 1
    assert FmuLimits(max_unpacked_bytes=10, max_entry_bytes=20).entry_bytes == 10
    assert FmuLimits(max_unpacked_bytes=10).entry_bytes == 10


def test_the_inspection_reports_the_whole_interface(tmp_path, trap_library):
    library, _ = trap_library
    both = fmi2_xml().replace(b"<ModelVariables>",
                              f'<ModelExchange modelIdentifier="{IDENTIFIER}"/><ModelVariables>'
                              .encode())
    fmu = write_fmu(tmp_path / "both.fmu", {**good_entries(library), "modelDescription.xml": both})
    info = inspect_plant_fmu(fmu)
    assert info.path == fmu and info.has_model_exchange
    assert dict(info.variables) == {"v": ("input", "Real"), "y": ("output", "Real")}
    plain = inspect_plant_fmu(write_fmu(tmp_path / "plain.fmu", good_entries(library)))
    assert not plain.has_model_exchange
    assert plain.unpacked_bytes == sum(len(d) for d in good_entries(library).values())


def test_entry_kinds_and_sizes_at_their_limits(tmp_path, trap_library):
    library, _ = trap_library
    entries = good_entries(library)
    largest = max(len(d) for d in entries.values())
    total = sum(len(d) for d in entries.values())
    fmu = write_fmu(tmp_path / "good.fmu", entries)
    inspect_plant_fmu(fmu, max_entry_bytes=largest, max_unpacked_bytes=total,
                      max_entries=len(entries))
    # one more entry than allowed, one byte more than allowed
    assert "5 entries; expected at most 4" in _refusal(
        tmp_path, {**entries, "resources/e.txt": b""}, "five.fmu", max_entries=4)
    with pytest.raises(UserError):
        inspect_plant_fmu(fmu, max_unpacked_bytes=total - 1)
    assert _refusal(tmp_path, {**entries, "resources/a.bin": bytes(MIB // 2),
                               "resources/b.bin": bytes(MIB // 2)}, "total.fmu",
                    max_unpacked_bytes=MIB) == (
        f"entry 'resources/b.bin': the archive unpacks to more than {MIB} bytes in total; "
        "expected at most that (raise max_unpacked_bytes if the FMU is genuine)")
    # exactly 1 MiB of zeros is held to the ratio, entry by entry
    assert "entry 'resources/zeros.bin' expands" in _refusal(
        tmp_path, {**entries, "resources/zeros.bin": bytes(MIB)}, "mib.fmu")
    inspect_plant_fmu(write_fmu(tmp_path / "noise.fmu", {
        **entries, "resources/noise.bin": np.random.default_rng(2).bytes(MIB)}))
    # a special file, another compression method, a folder with content
    fifo = list(entries.items()) + [(unix_entry("resources/pipe", stat.S_IFIFO), b"")]
    assert _refusal(tmp_path, fifo, "fifo.fmu") == (
        f"entry 'resources/pipe' is a special file (file type {oct(stat.S_IFIFO)}); expected "
        "regular files and folders only")
    link = list(entries.items()) + [(symlink_entry("resources/link"), b"/etc/passwd")]
    assert _refusal(tmp_path, link, "link.fmu") == (
        "entry 'resources/link' is a symbolic link; expected regular files and folders only")
    bz = tmp_path / "bz.fmu"
    with zipfile.ZipFile(bz, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
        archive.writestr("resources/b.txt", b"x" * 100, compress_type=zipfile.ZIP_BZIP2)
    with pytest.raises(UserError) as refused:
        inspect_plant_fmu(bz)
    assert str(refused.value) == (f"{bz}: entry 'resources/b.txt' uses compression method 12; "
                                  "expected stored or deflated")
    folder = _folder_entry("resources/")
    assert _refusal(tmp_path, list(entries.items()) + [(folder, b"content")], "dir.fmu") == (
        "folder entry 'resources/' has content; expected none")


def test_collisions_of_names_and_folders(tmp_path, trap_library):
    library, _ = trap_library
    entries = good_entries(library)
    nested = {**entries, "resources/a/b": b"file", "resources/a/b/c": b"under it"}
    assert _refusal(tmp_path, nested, "nested.fmu") == (
        "entry 'resources/a/b' is both a file and a folder; expected one or the other")
    twice = list(entries.items()) + [("resources", b"a file"), (_folder_entry("resources/"), b"")]
    assert _refusal(tmp_path, twice, "twice.fmu") == (
        "entry 'resources' appears twice; expected unique entries")


def test_unknown_extraction_options_and_the_inspection_options_pass_through(tmp_path,
                                                                            trap_library):
    library, _ = trap_library
    fmu = write_fmu(tmp_path / "good.fmu", good_entries(library))
    with pytest.raises(TypeError, match=r"^safe_extract_fmu: unknown option\(s\) \['bogus'\]$"):
        safe_extract_fmu(fmu, tmp_path / "out", bogus=1)
    with pytest.raises(UserError, match="variable 'w' is missing"):
        safe_extract_fmu(fmu, tmp_path / "out", required_inputs=("w",))
    with pytest.raises(UserError, match="variable 'z' is missing"):
        safe_extract_fmu(fmu, tmp_path / "out", required_outputs=("y", "z"))
    fmi3 = write_fmu(tmp_path / "three.fmu", {"modelDescription.xml": fmi3_xml(),
                                              FMI3_BINARY: library})
    with pytest.raises(UserError, match="fmiVersion is '3.0'; expected '2.0'$"):
        safe_extract_fmu(fmi3, tmp_path / "out")
    assert (safe_extract_fmu(fmi3, tmp_path / "out3", allow_fmi3=True) / FMI3_BINARY).is_file()
    assert not (tmp_path / "out").exists()


def test_the_model_description_is_read_whole_and_bounded(tmp_path, trap_library):
    library, _ = trap_library
    entries = good_entries(library)
    xml = entries["modelDescription.xml"]
    info = inspect_plant_fmu(write_fmu(tmp_path / "good.fmu", entries),
                             max_model_description_bytes=len(xml))
    assert info.model_identifier == IDENTIFIER
    assert _refusal(tmp_path, entries, "md.fmu", max_model_description_bytes=len(xml) - 1) == (
        f"entry 'modelDescription.xml' unpacks to more than {len(xml) - 1} bytes; expected at "
        "most that")
    # a long description (comment padding: read in several chunks, joined as it was)
    padded = xml.replace(b"<ModelVariables>", b"<!--" + b"p" * 200_000 + b"-->" + b"<ModelVariables>")
    assert inspect_plant_fmu(write_fmu(tmp_path / "long.fmu", {
        **entries, "modelDescription.xml": padded})).model_identifier == IDENTIFIER
    fmi3 = {"modelDescription.xml": fmi3_xml().replace(b'fmiVersion="3.0"', b'fmiVersion="4.0"'),
            FMI3_BINARY: library}
    assert _refusal(tmp_path, fmi3, "four.fmu", allow_fmi3=True) == (
        "entry 'modelDescription.xml': fmiVersion is '4.0'; expected '2.0' or '3.x'")
    bad_id = {**entries, "modelDescription.xml": fmi2_xml(identifier="a-b")}
    assert _refusal(tmp_path, bad_id, "id.fmu") == (
        "entry 'modelDescription.xml': CoSimulation modelIdentifier 'a-b' is not a C "
        "identifier; expected letters, digits and '_' only")
    nowhere = {n: d for n, d in entries.items() if not n.startswith("binaries/")}
    assert _refusal(tmp_path, nowhere, "nobin.fmu") == (
        f"no binary for this platform; expected entry '{FMI2_BINARY}' (FMI 2.0); platforms "
        "present: none")


def _damage_deflate_stream(path: Path, name: str) -> None:
    """Overwrite the first bytes of entry ``name``'s compressed data (a broken deflate
    stream: zlib fails on the first read, before any CRC check)."""
    raw = bytearray(path.read_bytes())
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(name)
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    raw[start:start + 16] = b"\xff" * 16
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("name", ["modelDescription.xml", FMI2_BINARY, "sources/model.c"])
def test_a_broken_deflate_stream_is_a_user_error_naming_the_entry(tmp_path, trap_library, name):
    """zipfile lets zlib's error through for a damaged deflate stream: the gate still answers
    with a UserError naming the FMU and the entry (the model description and the library are
    read by the inspection, the sources only by the extraction)."""
    library, marker = trap_library
    entries = {**good_entries(library), "sources/model.c": bytes(range(256)) * 64}
    fmu = write_fmu(tmp_path / "in" / "damaged.fmu", entries)
    _damage_deflate_stream(fmu, name)
    dest = tmp_path / "out"
    with pytest.raises(UserError) as refused:
        safe_extract_fmu(fmu, dest)
    assert str(refused.value).startswith(f"{fmu}: entry '{name}' is corrupt (Error -3 while "
                                         "decompressing data")
    assert not dest.exists() and not marker.exists()


def test_a_linked_folder_met_by_a_folder_entry_is_refused(tmp_path, trap_library):
    from cosim.fmu.gate import FmuLimits, _extract_entries

    library, _ = trap_library
    fmu = write_fmu(tmp_path / "in" / "folders.fmu",
                    [(_folder_entry("sources/"), b""), *good_entries(library).items()])
    outside = tmp_path / "outside"
    outside.mkdir()
    dest = tmp_path / "dest"
    dest.mkdir()
    (dest / "sources").symlink_to(outside, target_is_directory=True)
    with zipfile.ZipFile(fmu) as archive, pytest.raises(UserError) as refused:
        _extract_entries(fmu, archive, dest.resolve(), FmuLimits())
    assert str(refused.value).startswith(f"{fmu}: entry 'sources/': ")
    assert not any(outside.iterdir())


def test_only_binaries_folders_count_as_platforms(tmp_path, trap_library):
    library, _ = trap_library
    fmu = write_fmu(tmp_path / "p.fmu", {**good_entries(library), "resources/x/y.txt": b"y",
                                         "sources/a/b.c": b"b"})
    assert inspect_plant_fmu(fmu).platforms == (fmpy.platform,)
