"""The FMU gate's checks at the places its mutation run found untested: the declared units, the
defensive parse of a model description the raw-bytes check cannot read, fmpy's refusals in
full, FMI 3 arrays, the bounded read, the ELF reader's sanity checks, an entry name with a NUL.

Every FMU is built here with ``zipfile``.  Its library, where the gate gets that far, is a
hand-made ELF image of this machine (section headers, ``.dynsym`` and its names only): the gate
reads it and never loads it, so no compiler is needed.
"""

from __future__ import annotations

import struct
import sys
import tracemalloc
import zipfile
from pathlib import Path

import fmpy
import numpy as np
import pytest

from cosim.errors import UserError
from cosim.fmu.gate import (REQUIRED_FUNCTIONS, _host_elf_machine, _read_entry_bounded,
                            elf_defined_functions, inspect_plant_fmu)

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux") or _host_elf_machine() is None
                                or struct.calcsize("P") != 8 or sys.byteorder != "little",
                                reason="the hand-made library is a 64-bit little-endian ELF")

IDENTIFIER = "plant"
FMI2_BINARY = f"binaries/{fmpy.platform}/{IDENTIFIER}{fmpy.sharedLibraryExtension}"
FMI3_BINARY = f"binaries/{fmpy.platform_tuple}/{IDENTIFIER}{fmpy.sharedLibraryExtension}"
DESCRIPTION = "modelDescription.xml"
MIB = 1024 * 1024
GLOBAL_FUNCTION = (1 << 4) | 2  # st_info: STB_GLOBAL, STT_FUNC


# ------------------------------------------------------------------------------------------------
# builders


def elf_library(symbols, extra_strings=()) -> bytes:
    """A 64-bit little-endian ELF shared object of this machine with a ``.dynstr`` and a
    ``.dynsym`` section: ``symbols`` are names (global functions defined in section 7) or
    ``(name, info, shndx, value)``; ``extra_strings`` are names no symbol uses, first in
    ``.dynstr`` (the first at offset 1)."""
    rows = [s if isinstance(s, tuple) else (s, GLOBAL_FUNCTION, 7, 0x1000) for s in symbols]
    strings, offsets = b"\0", {}
    for name in list(extra_strings) + [name for name, *_ in rows]:
        offsets.setdefault(name, len(strings))
        strings += name.encode() + b"\0"
    symtab = struct.pack("<IBBHQQ", 0, 0, 0, 0, 0, 0) + b"".join(
        struct.pack("<IBBHQQ", offsets[name], info, 0, shndx, value, 8)
        for name, info, shndx, value in rows)
    strings_at, symtab_at = 64, 64 + len(strings)
    headers_at = symtab_at + len(symtab)
    sections = (struct.pack("<IIQQQQIIQQ", *([0] * 10))
                + struct.pack("<IIQQQQIIQQ", 1, 3, 0, 0, strings_at, len(strings), 0, 0, 1, 0)
                + struct.pack("<IIQQQQIIQQ", 9, 11, 0, 0, symtab_at, len(symtab), 1, 1, 8, 24))
    ident = b"\x7fELF" + bytes([2, 1, 1]) + bytes(9)
    header = ident + struct.pack("<HHIQQQIHHHHHH", 3, _host_elf_machine(), 1, 0, 0, headers_at,
                                 0, 64, 0, 0, 64, 3, 0)
    return header + strings + symtab + sections


def fmi2_description(variables: str, definitions: str = "") -> bytes:
    """An FMI 2 co-simulation model description: ``variables`` the ScalarVariable elements
    (their outputs listed in the model structure), ``definitions`` the unit and type
    definitions before them."""
    elements = variables.split("<ScalarVariable")[1:]
    outputs = "".join(f'<Unknown index="{i}"/>' for i, text in enumerate(elements, start=1)
                      if 'causality="output"' in text)
    return (
        '<?xml version="1.0" encoding="UTF-8"?>'
        '<fmiModelDescription fmiVersion="2.0" modelName="plant" '
        'guid="{8c4e810f-3df3-4a00-8276-176fa3c9f000}">'
        f'<CoSimulation modelIdentifier="{IDENTIFIER}"/>{definitions}'
        f"<ModelVariables>{variables}</ModelVariables>"
        f"<ModelStructure><Outputs>{outputs}</Outputs></ModelStructure>"
        "</fmiModelDescription>"
    ).encode()


def scalar(name: str, reference: int, causality: str, real: str = "<Real/>") -> str:
    start = real.replace("<Real", '<Real start="0"', 1) if causality == "input" else real
    return (f'<ScalarVariable name="{name}" valueReference="{reference}" '
            f'causality="{causality}">{start}</ScalarVariable>')


PLAIN_FMI2 = fmi2_description(scalar("v", 1, "input") + scalar("y", 2, "output"))


def fmi3_description(version: str = "3.0", v_body: str = "", more: str = "",
                     y_unit: str = "", definitions: str = "") -> bytes:
    """An FMI 3 co-simulation model description with Float64 ``time``, ``v`` (input, with
    ``v_body`` inside it) and ``y`` (output), then ``more`` variables."""
    unit = f' unit="{y_unit}"' if y_unit else ""
    return (
        '<?xml version="1.0" encoding="UTF-8"?>'
        f'<fmiModelDescription fmiVersion="{version}" modelName="plant" '
        'instantiationToken="{8c4e810f-3df3-4a00-8276-176fa3c9f000}">'
        f'<CoSimulation modelIdentifier="{IDENTIFIER}"/>{definitions}'
        "<ModelVariables>"
        '<Float64 name="time" valueReference="0" causality="independent" '
        'variability="continuous"/>'
        f'<Float64 name="v" valueReference="1" causality="input" start="0">{v_body}</Float64>'
        f'<Float64 name="y" valueReference="2" causality="output"{unit}/>{more}'
        "</ModelVariables>"
        '<ModelStructure><Output valueReference="2"/></ModelStructure>'
        "</fmiModelDescription>"
    ).encode()


def write_fmu(path: Path, entries: dict, compression=zipfile.ZIP_DEFLATED) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", compression) as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
    return path


def fmi2_fmu(path: Path, description: bytes = PLAIN_FMI2, library: bytes | None = None,
             **more) -> Path:
    library = elf_library(REQUIRED_FUNCTIONS["2.0"]) if library is None else library
    return write_fmu(path, {DESCRIPTION: description, FMI2_BINARY: library, **more})


def fmi3_fmu(path: Path, description: bytes, library: bytes | None = None) -> Path:
    library = elf_library(REQUIRED_FUNCTIONS["3.0"]) if library is None else library
    return write_fmu(path, {DESCRIPTION: description, FMI3_BINARY: library})


def refusal(fmu: Path, **options) -> str:
    """The gate's message for ``fmu``, without the leading ``"<fmu>: "``."""
    with pytest.raises(UserError) as refused:
        inspect_plant_fmu(fmu, **options)
    message = str(refused.value)
    assert message.startswith(f"{fmu}: "), message
    return message.removeprefix(f"{fmu}: ")


# ------------------------------------------------------------------------------------------------
# the declared units and the scalar interface


UNITS = ("<UnitDefinitions>"
         '<Unit name="V"><BaseUnit kg="1" m="2" s="-3" A="-1"/></Unit>'
         '<Unit name="um"><BaseUnit m="1" factor="1e-6"/></Unit>'
         '<Unit name="count"/>'
         "</UnitDefinitions>"
         "<TypeDefinitions>"
         '<SimpleType name="Position"><Real unit="um"/></SimpleType>'
         '<SimpleType name="Plain"><Real/></SimpleType>'
         "</TypeDefinitions>")


def test_each_variables_unit_is_its_own_or_its_declared_types_with_its_base_units(tmp_path):
    """``v`` has its own unit (volt: every exponent given or 0, factor 1 by default), ``y`` its
    declared type's (micrometre, factor 1e-6), ``y_count`` its own over its type's, ``n`` a
    unit the description names without base units (no exponents, factor 1); ``plain`` and
    ``bare`` have none and are left out."""
    variables = (scalar("v", 1, "input", '<Real unit="V"/>')
                 + scalar("y", 2, "output", '<Real declaredType="Position"/>')
                 + scalar("y_count", 3, "output", '<Real declaredType="Position" unit="count"/>')
                 + scalar("n", 4, "local", '<Real unit="count"/>')
                 + scalar("plain", 5, "local", '<Real declaredType="Plain"/>')
                 + scalar("bare", 6, "local"))
    info = inspect_plant_fmu(fmi2_fmu(tmp_path / "units.fmu", fmi2_description(variables, UNITS)))
    assert dict(info.units) == {
        "v": ("V", (1, 2, -3, -1, 0, 0, 0, 0), 1.0),
        "y": ("um", (0, 1, 0, 0, 0, 0, 0, 0), 1e-6),
        "y_count": ("count", None, 1.0),
        "n": ("count", None, 1.0),
    }
    assert set(info.variables) == {"v", "y", "y_count", "n", "plain", "bare"}


def test_an_fmi3_array_is_neither_a_listed_variable_nor_a_unit(tmp_path):
    """An FMI 3 array (``w``, 2 elements, in metres) beside scalars: the interface lists the
    scalars only, and the units the scalar ``y`` only."""
    units = '<UnitDefinitions><Unit name="m"><BaseUnit m="1"/></Unit></UnitDefinitions>'
    array = ('<Float64 name="w" valueReference="5" causality="local" unit="m">'
             '<Dimension start="2"/></Float64>')
    info = inspect_plant_fmu(fmi3_fmu(tmp_path / "array.fmu", fmi3_description(
        more=array, y_unit="m", definitions=units)), allow_fmi3=True)
    assert dict(info.variables) == {"time": ("independent", "Float64"),
                                    "v": ("input", "Float64"), "y": ("output", "Float64")}
    assert dict(info.units) == {"y": ("m", (0, 1, 0, 0, 0, 0, 0, 0), 1.0)}


def test_a_required_variable_that_is_an_fmi3_array_is_refused(tmp_path):
    fmu = fmi3_fmu(tmp_path / "vector.fmu", fmi3_description(v_body='<Dimension start="3"/>'))
    assert refusal(fmu, allow_fmi3=True) == (
        "entry 'modelDescription.xml': variable 'v' is an array; expected a scalar Float64 "
        "variable with causality 'input'")


def test_two_required_variables_sharing_a_reference_are_both_named(tmp_path):
    fmu = fmi2_fmu(tmp_path / "shared.fmu",
                   fmi2_description(scalar("v", 7, "input") + scalar("y", 7, "output")))
    assert refusal(fmu) == (
        "entry 'modelDescription.xml': variables 'v' and 'y' share value reference 7; expected "
        "distinct references")


# ------------------------------------------------------------------------------------------------
# the library's exported functions for every FMI 3 minor version


def test_an_fmi3_minor_version_is_held_to_fmi3_functions(tmp_path):
    """An FMI 3.1 library lacking every FMI function is refused like a 3.0 one (it was passed
    unchecked: only "3.0" had a list), and one with them is accepted."""
    description = fmi3_description(version="3.1")
    bare = fmi3_fmu(tmp_path / "bare.fmu", description, elf_library(["plant_marker"]))
    required = REQUIRED_FUNCTIONS["3.0"]
    assert refusal(bare, allow_fmi3=True) == (
        f"entry '{FMI3_BINARY}' does not export {len(required)} FMI 3.1 function(s) "
        f"({', '.join(required[:5])}, ...); expected every one of the standard's "
        "co-simulation functions")
    info = inspect_plant_fmu(fmi3_fmu(tmp_path / "full.fmu", description), allow_fmi3=True)
    assert info.fmi_version == "3.1" and info.binary_entry == FMI3_BINARY


def test_a_library_damaged_past_its_header_is_refused_naming_the_fmu(tmp_path):
    """A stored library of 12 kB whose bytes are altered past its first 4 KiB (what zipfile
    reads for the 20-byte header): the header reads, the whole entry then fails its CRC, and
    the refusal names the FMU and the entry."""
    library = elf_library(REQUIRED_FUNCTIONS["2.0"], extra_strings=["padding" * 1500])
    fmu = write_fmu(tmp_path / "crc.fmu", {DESCRIPTION: PLAIN_FMI2, FMI2_BINARY: library},
                    zipfile.ZIP_STORED)
    raw = fmu.read_bytes()
    at = raw.index(library) + 8000
    assert len(library) > 8000
    fmu.write_bytes(raw[:at] + bytes([raw[at] ^ 0xFF]) + raw[at + 1:])
    assert refusal(fmu) == (f"entry '{FMI2_BINARY}' is corrupt (Bad CRC-32 for file "
                            f"'{FMI2_BINARY}'); expected an intact ZIP entry")


# ------------------------------------------------------------------------------------------------
# the defensive parse behind the raw-bytes check: a model description in UTF-32


def _utf32(text: str) -> bytes:
    """``text`` in UTF-32 with its byte-order mark: libxml2 reads it, and ``<!DOCTYPE`` in it
    is neither ASCII nor UTF-16, so only the parse can find the DTD."""
    data = text.encode("utf-32")
    assert b"<!DOCTYPE" not in data and "<!DOCTYPE".encode("utf-16-le") not in data
    return data


def _with_doctype(doctype: str, model_name: str = "plant") -> str:
    return PLAIN_FMI2.decode().replace('<?xml version="1.0" encoding="UTF-8"?>', doctype, 1) \
        .replace('modelName="plant"', f'modelName="{model_name}"', 1)


DTD_REFUSAL = ("entry 'modelDescription.xml': declares a DTD or entities; expected plain XML "
               "without <!DOCTYPE>")


def test_a_dtd_the_raw_check_cannot_read_is_refused_after_the_parse(tmp_path):
    fmu = fmi2_fmu(tmp_path / "dtd.fmu",
                   _utf32(_with_doctype("<!DOCTYPE fmiModelDescription>")))
    assert refusal(fmu) == DTD_REFUSAL


def test_an_undeclared_entity_is_left_unresolved_and_refused_as_an_entity(tmp_path):
    """``&zz;`` under an external DOCTYPE: a parser that resolved entities would fail on it
    (not well-formed); the gate's leaves it a reference and refuses the DTD."""
    text = _with_doctype('<!DOCTYPE fmiModelDescription SYSTEM "missing.dtd">', "&zz;")
    assert refusal(fmi2_fmu(tmp_path / "entity.fmu", _utf32(text))) == DTD_REFUSAL


def test_an_external_dtd_is_never_read(tmp_path):
    """The DOCTYPE names a malformed DTD file: loading it would fail the parse; the gate never
    opens it and refuses the DOCTYPE itself."""
    dtd = tmp_path / "broken.dtd"
    dtd.write_text("<!ELEMENT oops")
    text = _with_doctype(f'<!DOCTYPE fmiModelDescription SYSTEM "{dtd.as_uri()}">')
    assert refusal(fmi2_fmu(tmp_path / "external.fmu", _utf32(text))) == DTD_REFUSAL


def test_a_model_description_nested_too_deep_is_not_well_formed(tmp_path):
    """300 nested elements: beyond libxml2's depth limit without its huge-tree option."""
    deep = PLAIN_FMI2.replace(b"<ModelStructure>",
                              b"<Annotations>" + b"<a>" * 300 + b"</a>" * 300
                              + b"</Annotations><ModelStructure>")
    message = refusal(fmi2_fmu(tmp_path / "deep.fmu", deep))
    assert message.startswith("entry 'modelDescription.xml': not well-formed XML (Excessive "
                              "depth in document"), message
    assert message.endswith("; expected an FMI model description")


# ------------------------------------------------------------------------------------------------
# fmpy's refusals in full


def test_a_schema_refusal_shows_fmpys_first_three_problems(tmp_path):
    """Five variables of unknown causalities: the message carries the first three of fmpy's
    five problems, joined by '; '."""
    from fmpy import read_model_description
    from fmpy.model_description import ValidationError

    bad = "".join(scalar(f"b{i}", 10 + i, f"bogus{i}") for i in range(5))
    description = fmi2_description(scalar("v", 1, "input") + scalar("y", 2, "output") + bad)
    alone = tmp_path / DESCRIPTION
    alone.write_bytes(description)
    with pytest.raises(ValidationError) as by_fmpy:
        read_model_description(str(alone))
    problems = [str(problem) for problem in by_fmpy.value.problems]
    assert len(problems) == 5
    message = refusal(fmi2_fmu(tmp_path / "invalid.fmu", description))
    assert message == (f"entry 'modelDescription.xml': fails validation ({'; '.join(problems[:3])}"
                       "); expected a valid model description")
    assert "'bogus2'" in message and "'bogus3'" not in message


def test_a_description_fmpy_cannot_read_is_refused_with_its_reason(tmp_path):
    """A variable of a declared type that is not defined: fmpy raises a bare Exception."""
    description = fmi2_description(scalar("v", 1, "input", '<Real declaredType="Nope"/>')
                                   + scalar("y", 2, "output"))
    assert refusal(fmi2_fmu(tmp_path / "unreadable.fmu", description)) == (
        "entry 'modelDescription.xml': unreadable by fmpy (Variable \"v\" (line 1) has "
        "declaredType=\"Nope\" which has not been defined.); expected a valid model "
        "description")


# ------------------------------------------------------------------------------------------------
# the bounded read


def test_an_entry_read_in_several_chunks_is_its_bytes(tmp_path):
    from cosim.fmu.gate import _CHUNK_BYTES

    data = np.random.default_rng(4).bytes(3 * _CHUNK_BYTES + 1234)
    fmu = write_fmu(tmp_path / "chunks.fmu", {"resources/data.bin": data})
    with zipfile.ZipFile(fmu) as archive:
        info = archive.getinfo("resources/data.bin")
        assert _read_entry_bounded(fmu, archive, info, len(data)) == data


def test_an_oversized_model_description_is_refused_after_reading_little_more_than_the_limit(
        tmp_path):
    """4 MiB (incompressible) against a 100,000-byte limit: refused by the count of all chunks
    read, with the traced memory below 1 MiB (the entry is never read whole)."""
    huge = np.random.default_rng(5).bytes(4 * MIB)
    fmu = fmi2_fmu(tmp_path / "huge.fmu", huge)
    tracemalloc.start()
    try:
        with pytest.raises(UserError) as refused:
            inspect_plant_fmu(fmu, max_model_description_bytes=100_000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert str(refused.value) == (f"{fmu}: entry 'modelDescription.xml' unpacks to more than "
                                  "100000 bytes; expected at most that")
    assert peak < MIB, peak


# ------------------------------------------------------------------------------------------------
# entry names, the ELF reader


def test_an_entry_name_with_a_nul_byte_is_refused_though_zipfile_cuts_it_there(tmp_path):
    """zipfile reads 'resources/a<NUL>b' as 'resources/a', a safe name: the name as stored
    is what is judged."""
    fmu = fmi2_fmu(tmp_path / "nul.fmu", **{"resources/aXb": b"x"})
    fmu.write_bytes(fmu.read_bytes().replace(b"resources/aXb", b"resources/a\0b"))
    with zipfile.ZipFile(fmu) as archive:
        assert "resources/a" in archive.namelist()
    assert refusal(fmu) == (
        "entry 'resources/a\\x00b' contains a control character; expected a relative path "
        "inside the FMU (forward slashes, no '..', no drive, no leading '/')")


def test_the_elf_reader_walks_the_symbol_table_entry_by_entry():
    """A symbol's 8-byte value holds, read from its own offset, a valid global function
    entry naming 'ghost': only symbols at whole entries count."""
    fake = struct.unpack("<Q", struct.pack("<IBBH", 1, GLOBAL_FUNCTION, 0, 7))[0]
    image = elf_library([("first", GLOBAL_FUNCTION, 7, fake), "second"], extra_strings=["ghost"])
    assert elf_defined_functions(image) == {"first", "second"}


@pytest.mark.parametrize("field, value", [
    ("shoff", 0),  # no section headers, in a file long enough to read some at offset 0
    ("shnum", 0),  # none counted
    ("shentsize", 32),  # entries smaller than a section header
])
def test_the_elf_reader_refuses_an_image_without_usable_section_headers(field, value):
    image = bytearray(elf_library(REQUIRED_FUNCTIONS["2.0"]))
    at, fmt = {"shoff": (0x28, "<Q"), "shnum": (0x3C, "<H"), "shentsize": (0x3A, "<H")}[field]
    assert elf_defined_functions(bytes(image)) == set(REQUIRED_FUNCTIONS["2.0"])
    image[at:at + struct.calcsize(fmt)] = struct.pack(fmt, value)
    with pytest.raises(ValueError, match="^no section headers$"):
        elf_defined_functions(bytes(image))
