"""The one FMU builder: every model folder under ``fmus/`` becomes an FMI 2.0 or FMI 3.0 FMU.

As in the Modelica Reference FMUs, a model is one folder ``fmus/<model>/`` holding ``config.h.in``
(identifier, token, value references, model data), ``model.c`` (written against the FMI-neutral
interface ``fmus/common/model.h``), ``buildDescription.xml.in`` and one model-description template
per FMI version (``modelDescription.xml.in``, ``modelDescription3.xml.in``).  A model is described
to the builder by an :class:`FmuModel` (its folder, identifier, variables and the values its
templates are rendered with); :func:`build_fmu` then

1. renders ``config.h``, ``buildDescription.xml`` and ``modelDescription.xml``,
2. copies ``model.c``, the FMI layer of the version (``fmi2Functions.c`` or ``fmi3Functions.c``
   in ``fmus/common``) and its headers (``fmus/include``) into ``sources/``,
3. compiles them with the machine's C compiler ``cc`` into ``binaries/<platform>/<id>.so``,
4. checks that the binary exports the standard FMI names, packages the FMU (``sources/``
   included, so ``fmpy compile`` can rebuild it) and validates it with ``fmpy.validation``.

What differs between FMI 2 and FMI 3 is one :class:`FmiWriter` per version in :data:`WRITERS`:
the FMI layer, its preprocessor definitions, the binaries folder, the variable element
(``ScalarVariable`` with a type child, or one ``Float64``/``Int32``/``Boolean`` element with the
independent variable ``time`` at value reference 0) and the model-structure elements.

The plant, ``fmus/pzt_stage`` (:func:`build_plant_fmu`, ``cosim export fmu``), offers
co-simulation and model exchange, model identifier ``pzt_stage``, the semantics documented in
:mod:`cosim.plant.lti` and the variables of :data:`VARIABLES` with the same value references in
both versions; :func:`ensure_plant_fmu` keeps one build per content hash under the project's
git-ignored ``build/fmu/``.  The switching controller, ``fmus/controller``, is described by
:mod:`cosim.interop.controller_fmu`.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import shutil
import string
import subprocess
import uuid
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Mapping, Sequence

from cosim.errors import UserError
from cosim.files import (check_writable_folder, folder_lock, install_file, install_owned_file,
                         make_output_folder, make_scratch_folder, mark_scratch_folder,
                         remove_own_folder, scratch_folder, scratch_path, unmark_scratch_folder)
from cosim.paths import BUILD_DIR_ENV, FMU_SOURCES_DIR, PROJECT_ROOT, build_root
from cosim.plant.data import PlantModel

__all__ = [
    "COMPILE_FLAGS", "FMI_VERSIONS", "FMU_NAME", "FmiWriter", "FmuModel", "LINK_PRIVATE_FLAGS",
    "COEFFICIENT_UNITS", "MODEL_IDENTIFIER", "PLANT_COEFFICIENTS", "PLANT_VR_BASE", "UNITS", "VARIABLES",
    "Variable", "WRITERS", "binary_folder", "build_fmu", "build_plant_fmu",
    "check_binary_exports", "compile_binary", "content_hash", "ensure_fmu", "ensure_plant_fmu",
    "instantiation_token", "model_content_hash", "package_folder", "plant_model",
    "plant_variables", "render_build_description", "render_config_h",
    "render_model_description", "render_sources", "units_xml", "validate_fmu", "writer_for",
    "xml_escape",
]


# Only the fmi* entry points leave the library, and its own calls bind to its own code, so
# two FMUs of these sources never call into each other (see fmus/common/model.h).
LINK_PRIVATE_FLAGS = ("-fvisibility=hidden", "-Wl,-Bsymbolic")
COMPILE_FLAGS = ("-O2", "-std=c99", "-Wall")
"""Optimisation, language and warnings of every FMU binary (and of the benchmark's C timing)."""
_COMMON_DIR = FMU_SOURCES_DIR / "common"
_INCLUDE_DIR = FMU_SOURCES_DIR / "include"
FMI_VERSIONS = (2, 3)
_SANITIZE_FLAGS = ("-fsanitize=address,undefined", "-fno-omit-frame-pointer", "-g")


# ----------------------------------------------------------------------------------------------
# Variables and units


@dataclass(frozen=True)
class Variable:
    """One scalar variable of the model description.

    ``type`` is the FMI 2 name (``Real``, ``Integer``, ``Boolean``); ``start`` the text of the
    start value (``INF``/``-INF`` for infinities, ``true``/``false`` for a Boolean).
    """

    name: str
    vr: int
    causality: str
    variability: str
    type: str = "Real"
    start: str | None = None
    initial: str | None = None
    unit: str | None = None
    description: str = ""
    derivative_of: str | None = None
    #: an output's dependencies, by name (inputs and continuous states it depends on at a
    #: communication point; ``()``: none, no direct feedthrough); None: not declared, i.e. on
    #: every known (FMI's default)
    depends_on: tuple[str, ...] | None = None


UNITS = {
    "V": 'kg="1" m="2" s="-3" A="-1"',
    "um": 'm="1" factor="1e-6"',
    "um/s": 'm="1" s="-1" factor="1e-6"',
    "um/s2": 'm="1" s="-2" factor="1e-6"',
    "s": 's="1"',
    "1/s": 's="-1"',
    "1/V": 'kg="-1" m="-2" s="3" A="1"',
    "Hz": 's="-1"',
    "deg": 'rad="1" factor="0.017453292519943295"',
    "rad/s": 'rad="1" s="-1"',
    "V/um": 'kg="1" m="1" s="-3" A="-1" factor="1e6"',
    "V/(um.s)": 'kg="1" m="1" s="-4" A="-1" factor="1e6"',
    "um/(V.s)": 'kg="-1" m="-1" s="2" A="1" factor="1e-6"',
    "um/(V.s2)": 'kg="-1" m="-1" s="1" A="1" factor="1e-6"',
    "1/s2": 's="-2"',
}
"""Every unit a model variable may name, as SI base-unit exponents (and a factor)."""


def xml_escape(text: str) -> str:
    """``text`` as an XML attribute value (between double quotes)."""
    return (text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


def units_xml(variables: Sequence[Variable]) -> str:
    """The ``<Unit>`` elements of the units ``variables`` use, in the order of :data:`UNITS`."""
    used = {v.unit for v in variables if v.unit}
    unknown = used - set(UNITS)
    if unknown:
        raise ValueError(f"units without a definition in cosim.fmu.build.UNITS: {sorted(unknown)}")
    return "\n".join(f'    <Unit name="{xml_escape(name)}"><BaseUnit {base}/></Unit>'
                     for name, base in UNITS.items() if name in used)


def _common_attributes(var: Variable) -> list[str]:
    attrs = [f'name="{xml_escape(var.name)}"', f'valueReference="{var.vr}"']
    if var.description:
        attrs.append(f'description="{xml_escape(var.description)}"')
    attrs += [f'causality="{var.causality}"', f'variability="{var.variability}"']
    if var.initial:
        attrs.append(f'initial="{var.initial}"')
    return attrs


def _is_initial_unknown(var: Variable) -> bool:
    return (var.causality == "output" and var.initial == "calculated") or bool(var.derivative_of)


# ----------------------------------------------------------------------------------------------
# One writer per FMI version


def _variables_xml2(variables: Sequence[Variable]) -> str:
    index_of = {v.name: i + 1 for i, v in enumerate(variables)}
    out = []
    for var in variables:
        inner = []
        if var.start is not None:
            inner.append(f'start="{var.start}"')
        if var.unit:
            inner.append(f'unit="{xml_escape(var.unit)}"')
        if var.derivative_of:
            inner.append(f'derivative="{index_of[var.derivative_of]}"')
        out.append(f'    <ScalarVariable {" ".join(_common_attributes(var))}>\n'
                   f'      <{var.type} {" ".join(inner)}/>\n    </ScalarVariable>')
    return "\n".join(out)


def _structure2(variables: Sequence[Variable], dependencies: str | None) -> dict[str, str]:
    index_of = {v.name: i + 1 for i, v in enumerate(variables)}
    extra = "" if dependencies is None else f' dependencies="{dependencies}"'
    initial = sorted(index_of[v.name] for v in variables if _is_initial_unknown(v))
    return {
        "OUTPUTS": "\n".join(
            f'      <Unknown index="{index_of[v.name]}"{_output_dependencies(v, index_of)}/>'
            for v in variables if v.causality == "output"),
        "DERIVATIVES": "\n".join(f'      <Unknown index="{index_of[v.name]}"/>'
                                 for v in variables if v.derivative_of),
        "INITIAL_UNKNOWNS": "\n".join(f'      <Unknown index="{i}"{extra}/>' for i in initial),
    }


_FMI3_TYPES = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}
_TIME_VARIABLE_XML3 = ('    <Float64 name="time" valueReference="0" causality="independent" '
                       'variability="continuous" unit="s" description="simulation time"/>')


def _variables_xml3(variables: Sequence[Variable]) -> str:
    vr_of = {v.name: v.vr for v in variables}
    out = [_TIME_VARIABLE_XML3]
    for var in variables:
        attrs = _common_attributes(var)
        if var.start is not None:
            attrs.append(f'start="{var.start}"')
        if var.unit:
            attrs.append(f'unit="{xml_escape(var.unit)}"')
        if var.derivative_of:
            attrs.append(f'derivative="{vr_of[var.derivative_of]}"')
        out.append(f'    <{_FMI3_TYPES[var.type]} {" ".join(attrs)}/>')
    return "\n".join(out)


def _output_dependencies(var: Variable, key_of: dict) -> str:
    """The ``dependencies`` attribute of an output (FMI 2: indices, FMI 3: value references of
    the knowns), or nothing when it declares none."""
    if var.depends_on is None:
        return ""
    return f' dependencies="{" ".join(str(key_of[name]) for name in var.depends_on)}"'


def _structure3(variables: Sequence[Variable], dependencies: str | None) -> dict[str, str]:
    extra = "" if dependencies is None else f' dependencies="{dependencies}"'
    vr_of = {v.name: v.vr for v in variables}
    rows = ([f'    <Output valueReference="{v.vr}"{_output_dependencies(v, vr_of)}/>'
             for v in variables if v.causality == "output"]
            + [f'    <ContinuousStateDerivative valueReference="{v.vr}"/>'
               for v in variables if v.derivative_of]
            + [f'    <InitialUnknown valueReference="{v.vr}"{extra}/>'
               for v in variables if _is_initial_unknown(v)])
    return {"STRUCTURE": "\n".join(rows)}


def _fmpy_platform(fmi_version: int) -> str:
    import fmpy

    return fmpy.platform if fmi_version == 2 else fmpy.platform_tuple


@dataclass(frozen=True)
class FmiWriter:
    """What one FMI version needs: its C layer, template, variable and structure writers."""

    version: int
    functions_c: str
    """The FMI layer in ``fmus/common``."""
    header_prefix: str
    """``fmus/include`` headers of this version start with it."""
    preprocessor_definitions: tuple[str, ...]
    description_template: str
    """The model-description template's name in the model folder."""
    variables_xml: Callable[[Sequence[Variable]], str]
    structure: Callable[[Sequence[Variable], str | None], dict[str, str]]

    def binary_folder(self) -> str:
        """``binaries/`` sub-folder for this machine: FMI 2 platform or FMI 3 platform tuple."""
        return _fmpy_platform(self.version)


WRITERS: dict[int, FmiWriter] = {
    2: FmiWriter(2, "fmi2Functions.c", "fmi2", (), "modelDescription.xml.in",
                 _variables_xml2, _structure2),
    # fmi3Functions.c prefixes its names with MODEL_IDENTIFIER_ (source-code FMU) unless told
    # not to; fmpy's CMake build removes the prefix only on Windows, so the build description
    # must say it.
    3: FmiWriter(3, "fmi3Functions.c", "fmi3", ("DISABLE_PREFIX",), "modelDescription3.xml.in",
                 _variables_xml3, _structure3),
}


def writer_for(fmi_version: int) -> FmiWriter:
    """The :class:`FmiWriter` of ``fmi_version``; anything but 2 or 3 raises UserError."""
    try:
        return WRITERS[int(fmi_version)]
    except (KeyError, TypeError, ValueError):
        raise UserError(f"fmi_version = {fmi_version!r} (--fmi-version): expected 2 or 3") from None


def binary_folder(fmi_version: int) -> str:
    """``binaries/`` sub-folder for this machine: FMI 2 platform name or FMI 3 platform tuple."""
    return writer_for(fmi_version).binary_folder()


# ----------------------------------------------------------------------------------------------
# A model folder and its build


@dataclass(frozen=True)
class FmuModel:
    """One model folder of ``fmus/`` with the data its templates are rendered with.

    Attributes
    ----------
    folder : str
        The folder under ``fmus/`` (config.h.in, model.c, the templates).
    model_identifier : str
        The FMU's model identifier (and binary name).
    variables : tuple of Variable
        The model variables in model-description order.
    config : mapping
        ``config.h.in`` placeholders besides ``INSTANTIATION_TOKEN``.
    description : mapping
        Model-description placeholders besides the token, identifier, units, variables and
        structure (a description text, the default experiment, ...).
    hash_data : bytes
        Everything besides the template sources that the FMU's bytes depend on (the content
        hash and the instantiation token cover it).
    initial_dependencies : str or None
        ``dependencies`` of every initial unknown (``""``: depends on nothing); None leaves
        the attribute out (depends on everything).
    """

    folder: str
    model_identifier: str
    variables: tuple[Variable, ...]
    config: Mapping[str, object] = field(default_factory=dict)
    description: Mapping[str, object] = field(default_factory=dict)
    hash_data: bytes = b""
    initial_dependencies: str | None = None

    @property
    def model_dir(self) -> Path:
        return FMU_SOURCES_DIR / self.folder

    @property
    def fmu_name(self) -> str:
        return f"{self.model_identifier}.fmu"


def _template(model: FmuModel, name: str) -> string.Template:
    path = model.model_dir / name
    if not path.is_file():
        raise UserError(f"{path.relative_to(PROJECT_ROOT)}: missing (expected the template of "
                        f"model folder {model.folder!r})")
    return string.Template(path.read_text())


def render_model_description(model: FmuModel, token: str, fmi_version: int = 2) -> str:
    """The FMI 2.0 or 3.0 ``modelDescription.xml`` of ``model``."""
    writer = writer_for(fmi_version)
    return _template(model, writer.description_template).substitute(
        dict(model.description),
        INSTANTIATION_TOKEN=token,
        MODEL_IDENTIFIER=model.model_identifier,
        UNITS=units_xml(model.variables),
        VARIABLES=writer.variables_xml(model.variables),
        **writer.structure(model.variables, model.initial_dependencies),
    )


def render_config_h(model: FmuModel, token: str) -> str:
    """``config.h`` of ``model`` (token and the model's placeholders)."""
    return _template(model, "config.h.in").substitute(dict(model.config),
                                                      INSTANTIATION_TOKEN=token)


def render_build_description(model: FmuModel, fmi_version: int) -> str:
    """``sources/buildDescription.xml``: model.c, the FMI layer and its preprocessor definitions."""
    writer = writer_for(fmi_version)
    definitions = "\n".join(f'      <PreprocessorDefinition name="{name}"/>'
                            for name in writer.preprocessor_definitions)
    return _template(model, "buildDescription.xml.in").substitute(
        MODEL_IDENTIFIER=model.model_identifier, FMI_FUNCTIONS=writer.functions_c,
        PREPROCESSOR_DEFINITIONS=definitions)


def _template_files(model: FmuModel) -> list[Path]:
    return sorted([*model.model_dir.iterdir(), *_COMMON_DIR.iterdir(), *_INCLUDE_DIR.iterdir()])


def model_content_hash(model: FmuModel, fmi_version: int, sanitize: bool) -> str:
    """SHA-256 of the template sources, everything the model renders into them (its variables,
    ``config.h`` values, description values and initial dependencies), its own data and the
    build options: a cached build is reused only if it would come out the same."""
    digest = hashlib.sha256()
    for path in _template_files(model):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    digest.update(repr((model.variables, sorted(model.config.items()),
                        sorted(model.description.items()),
                        model.initial_dependencies)).encode())
    digest.update(model.hash_data)
    digest.update(repr((fmi_version, sanitize)).encode())
    return digest.hexdigest()


def instantiation_token(digest: str) -> str:
    """The GUID / instantiation token ``{...}`` made of a content hash."""
    return "{" + str(uuid.UUID(bytes=bytes.fromhex(digest[:32]))) + "}"


def render_sources(src_dir: Path, model: FmuModel, token: str, fmi_version: int = 2) -> None:
    """Write the complete ``sources/`` folder (rendered templates, shared code, FMI headers)."""
    writer = writer_for(fmi_version)
    others = tuple(w.header_prefix for w in WRITERS.values() if w.version != writer.version)
    src_dir.mkdir(parents=True, exist_ok=True)
    (src_dir / "config.h").write_text(render_config_h(model, token))
    (src_dir / "buildDescription.xml").write_text(render_build_description(model, fmi_version))
    shutil.copy2(model.model_dir / "model.c", src_dir / "model.c")
    for path in (*_COMMON_DIR.iterdir(), *_INCLUDE_DIR.iterdir()):
        if not path.name.startswith(others):  # the other versions' layers and headers stay out
            shutil.copy2(path, src_dir / path.name)


def compile_binary(src_dir: Path, out_so: Path, sanitize: bool, fmi_version: int = 2,
                   model_folder: str = "", temp_dir: Path | None = None) -> None:
    """Compile ``sources/`` into a shared object with ``cc``; a failure raises UserError.

    The sources and preprocessor definitions are those of ``sources/buildDescription.xml``.
    ``temp_dir`` (made here, removed by the caller) takes the compiler's own temporary files
    (``TMPDIR``): an interrupt kills the compiler before it removes them, and they then go with
    the caller's scratch folder instead of staying in the system's temporary folder.
    """
    writer = writer_for(fmi_version)
    compiler = shutil.which("cc")
    if compiler is None:
        raise UserError("no C compiler 'cc' on PATH (expected gcc or clang) to build the FMU")
    out_so.parent.mkdir(parents=True, exist_ok=True)
    cmd = [compiler, "-shared", "-fPIC", *COMPILE_FLAGS, *LINK_PRIVATE_FLAGS,
           "-I", str(src_dir), *(f"-D{name}" for name in writer.preprocessor_definitions),
           "-o", str(out_so), str(src_dir / "model.c"), str(src_dir / writer.functions_c), "-lm"]
    if sanitize:
        cmd[1:1] = list(_SANITIZE_FLAGS)
    env = None
    if temp_dir is not None:
        temp_dir.mkdir(parents=True, exist_ok=True)
        env = {**os.environ, "TMPDIR": str(temp_dir)}
    result = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if result.returncode != 0:
        raise UserError(f"fmus/{model_folder}: the C compiler failed (exit {result.returncode}):"
                        f"\n{result.stderr.strip()}")


def check_binary_exports(binary: Path, fmi_version: int) -> None:
    """Load the fresh binary and call ``fmiNGetVersion`` by its standard (unprefixed) name.

    fmpy's validation reads only the XML; this catches a binary whose FMI functions carry a
    source-code prefix or are missing.  Not for sanitizer builds (they need the ASan runtime
    preloaded).
    """
    import ctypes

    name = f"fmi{fmi_version}GetVersion"
    try:
        function = getattr(ctypes.CDLL(str(binary)), name)
    except (OSError, AttributeError) as exc:
        raise UserError(f"{binary.name}: cannot load '{name}' from the built binary ({exc}); "
                        "expected the standard FMI function names") from None
    function.restype = ctypes.c_char_p
    version = function().decode()
    if version != f"{fmi_version}.0":
        raise UserError(f"{binary.name}: {name}() returned {version!r}; expected '{fmi_version}.0'")


#: The time stamp of every archive entry: the same build gives the same bytes (the earliest a
#: zip file can hold; the build's own time says nothing about its content).
ZIP_ENTRY_TIME = (1980, 1, 1, 0, 0, 0)


def write_archive(archive: Path, entries) -> None:
    """Zip ``entries`` (name in the archive -> bytes, in the order given) into ``archive``,
    deflated, each with :data:`ZIP_ENTRY_TIME` and mode 0644: an archive's bytes depend on its
    content alone, so two exports of the same thing are the same file."""
    with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries:
            info = zipfile.ZipInfo(name, date_time=ZIP_ENTRY_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, data)


def package_folder(stage: Path, archive: Path) -> None:
    """Zip every file under ``stage`` into ``archive`` (sorted, paths relative to ``stage``;
    :func:`write_archive`)."""
    write_archive(archive, ((path.relative_to(stage).as_posix(), path.read_bytes())
                            for path in sorted(stage.rglob("*")) if path.is_file()))


def validate_fmu(fmu_path: Path) -> None:
    """Run ``fmpy.validation.validate_fmu``; any problem raises UserError listing them."""
    from fmpy.validation import validate_fmu as fmpy_validate

    problems = fmpy_validate(str(fmu_path))
    if problems:
        raise UserError(f"{fmu_path}: fmpy validation failed:\n" + "\n".join(problems))


def build_fmu(model: FmuModel, out_dir: Path | str, fmi_version: int = 2,
              sanitize: bool = False, owned: bool = False) -> Path:
    """Render, compile, package and validate ``out_dir/<model identifier>.fmu``.

    Parameters
    ----------
    model : FmuModel
        The model folder and its data.
    out_dir : Path
        Folder to write the FMU into (created if missing).  The FMU is built in a temporary
        folder and moved into place, so a failure leaves nothing half-written.
    fmi_version : int
        2 (FMI 2.0) or 3 (FMI 3.0).
    sanitize : bool
        Compile with ``-fsanitize=address,undefined`` (a test build: load it with the ASan
        runtime preloaded).
    owned : bool
        ``out_dir`` may hold the user's files (an export): an FMU already there is replaced
        only when the toolchain wrote it (:func:`cosim.files.install_owned_file`).

    Returns
    -------
    Path
        The FMU.
    """
    writer = writer_for(fmi_version)
    out_dir = make_output_folder(out_dir)
    token = instantiation_token(model_content_hash(model, writer.version, sanitize))
    with scratch_folder(out_dir, model.fmu_name) as tmp:
        stage = Path(tmp) / "stage"
        src = stage / "sources"
        render_sources(src, model, token, writer.version)
        (stage / "modelDescription.xml").write_text(
            render_model_description(model, token, writer.version))
        binary = stage / "binaries" / writer.binary_folder() / f"{model.model_identifier}.so"
        compile_binary(src, binary, sanitize, writer.version, model.folder,
                       temp_dir=Path(tmp) / "cc-tmp")
        if not sanitize:
            check_binary_exports(binary, writer.version)
        tmp_fmu = Path(tmp) / model.fmu_name
        package_folder(stage, tmp_fmu)
        validate_fmu(tmp_fmu)
        install = install_owned_file if owned else install_file
        final = install(tmp_fmu, out_dir / model.fmu_name)
    return final


def ensure_fmu(model: FmuModel, build_dir: Path, fmi_version: int = 2,
               sanitize: bool = False) -> Path:
    """``model``'s FMU under ``build_dir/<hash>/``, built when absent, stale or damaged.

    The key is the content hash.  Two processes calling this at once each build in a temporary
    folder and the first rename wins.  A damaged entry (its FMU's bytes not those its digest
    records) is moved away under the build folder's lock, checked again there, so that no
    process discards the good build another has just renamed into place.
    """
    key = model_content_hash(model, int(fmi_version), sanitize)[:16]
    final_dir = build_dir / key
    fmu = final_dir / model.fmu_name
    if _intact_build(fmu):
        return fmu
    _check_build_cache(build_dir)
    _discard_damaged_build(build_dir, final_dir, fmu, key)
    tmp_dir = make_scratch_folder(scratch_path(build_dir, key))
    try:
        built = build_fmu(model, tmp_dir, fmi_version=fmi_version, sanitize=sanitize)
        _digest_path(built).write_text(_file_sha256(built) + "\n", encoding="ascii")
        try:
            os.rename(tmp_dir, final_dir)
        except OSError:
            if not _intact_build(fmu):
                raise
        else:  # the cache entry holds the build alone (a kill before leaves a harmless marker)
            with contextlib.suppress(OSError):
                unmark_scratch_folder(final_dir)
    finally:
        remove_own_folder(tmp_dir)
    return fmu


def _check_build_cache(build_dir: Path) -> None:
    """Refuse, as the cache it is, a build folder that cannot be made or written (a scenario's
    run builds there: the message would otherwise read as if the run's output were at fault)."""
    moved_by = (f"set {BUILD_DIR_ENV} (or, for an installed package, COSIM_CACHE_DIR) to a "
                "writable folder")
    try:
        build_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{build_dir}: the cache of FMUs built on demand cannot be made "
                        f"({exc.strerror or exc}); {moved_by}") from None
    try:
        check_writable_folder(build_dir)
    except UserError as exc:
        raise UserError(f"the cache of FMUs built on demand: {exc}; {moved_by}") from None


def _digest_path(fmu: Path) -> Path:
    """The SHA-256 a cached build keeps beside its FMU (``<name>.fmu.sha256``)."""
    return fmu.with_name(fmu.name + ".sha256")


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _intact_build(fmu: Path) -> bool:
    """Whether a cached build is there and its FMU's bytes are the ones it was built with (a
    truncated or altered file, or a build from before the digest was kept, is not)."""
    try:
        if not fmu.is_file() or fmu.is_symlink():
            return False
        expected = _digest_path(fmu).read_text(encoding="ascii").strip()
        return _file_sha256(fmu) == expected
    except (OSError, UnicodeDecodeError):
        return False


def _discard_damaged_build(build_dir: Path, final_dir: Path, fmu: Path, key: str) -> None:
    """Move a damaged cached build out of the way and remove it: the cache holds only what the
    toolchain built.

    Under the build folder's lock the entry is seen to exist first and then found damaged: a
    build renamed into place is complete (its digest is written before the rename) and cannot
    replace an existing entry, so what was seen is the damaged one, not a fresh build; and the
    lock keeps a second discarder from moving the rebuild that follows the first.
    """
    discarded = scratch_path(build_dir, key + ".damaged")  # a fresh name (takes the lock itself)
    with folder_lock(build_dir):
        if not (final_dir.exists() or final_dir.is_symlink()) or _intact_build(fmu):
            return  # absent (to be built), or another process's fresh build
        if final_dir.is_dir() and not final_dir.is_symlink():
            with contextlib.suppress(OSError):  # a kill before the removal leaves it the cache's
                mark_scratch_folder(final_dir)
        os.rename(final_dir, discarded)
    if discarded.is_dir() and not discarded.is_symlink():
        remove_own_folder(discarded)
    else:
        discarded.unlink(missing_ok=True)


# ----------------------------------------------------------------------------------------------
# The plant: fmus/pzt_stage


MODEL_IDENTIFIER = "pzt_stage"
FMU_NAME = f"{MODEL_IDENTIFIER}.fmu"

VARIABLES: tuple[Variable, ...] = (
    Variable("v", 1, "input", "continuous", start="0", unit="V",
             description="amplifier input voltage (held over a step)"),
    # the outputs depend on the state x1 (y_true), not on v: no direct feedthrough
    Variable("y", 2, "output", "continuous", initial="calculated", unit="um",
             description="measured displacement (y_true plus sensor noise)",
             depends_on=("y_true",)),
    Variable("y_true", 3, "output", "continuous", initial="exact", start="0", unit="um",
             description="true displacement, state x1", depends_on=("y_true",)),
    Variable("plant_index", 4, "output", "discrete", type="Integer", initial="calculated",
             description="1-based index of the active plant", depends_on=()),
    Variable("x2", 5, "local", "continuous", initial="exact", start="0", unit="um/s",
             description="second state of the observer canonical form"),
    Variable("der(y_true)", 6, "local", "continuous", initial="calculated", unit="um/s",
             derivative_of="y_true"),
    Variable("der(x2)", 7, "local", "continuous", initial="calculated", unit="um/s2",
             derivative_of="x2"),
    Variable("hysteresis", 8, "local", "discrete", initial="calculated", unit="V",
             description="Bouc-Wen state h; the plant is driven by v_sat - h"),
    Variable("active_index", 10, "parameter", "fixed", type="Integer", initial="exact",
             start="4", description="active plant when switch_period = 0"),
    Variable("switch_period", 11, "parameter", "fixed", initial="exact", start="0", unit="s",
             description="random plant redraw period (0 = off, else >= 1e-06 s)"),
    Variable("switch_seed", 12, "parameter", "fixed", type="Integer", initial="exact",
             start="0", description="seed of the plant redraw"),
    Variable("noise_std", 13, "parameter", "fixed", initial="exact", start="0", unit="um",
             description="sensor noise standard deviation (at most 1000 um)"),
    Variable("noise_seed", 14, "parameter", "fixed", type="Integer", initial="exact", start="0",
             description="seed of the sensor noise"),
    Variable("v_min", 15, "parameter", "fixed", initial="exact", start="-INF", unit="V",
             description="amplifier saturation, lower limit"),
    Variable("v_max", 16, "parameter", "fixed", initial="exact", start="INF", unit="V",
             description="amplifier saturation, upper limit"),
    Variable("bw_alpha", 17, "parameter", "fixed", initial="exact", start="0",
             description="Bouc-Wen alpha (0 with beta = gamma = 0: off)"),
    Variable("bw_beta", 18, "parameter", "fixed", initial="exact", start="0", unit="1/V",
             description="Bouc-Wen beta"),
    Variable("bw_gamma", 19, "parameter", "fixed", initial="exact", start="0", unit="1/V",
             description="Bouc-Wen gamma"),
    Variable("bw_substeps", 20, "parameter", "fixed", type="Integer", initial="exact",
             start="16",
             description="RK4 sub-steps over one change of the held input (1..65536)"),
    Variable("gain_drift", 21, "parameter", "fixed", initial="exact", start="0", unit="1/s",
             description="the plant gain is scaled by 1 + gain_drift t"),
    Variable("n_plants", 22, "parameter", "fixed", type="Integer", initial="exact",
             start="{N_PLANTS}", description="plants 1..n_plants take part"),
    Variable("redraw_state", 23, "parameter", "fixed", type="Integer", initial="exact",
             start="1", description="at a redraw keep y and dy/dt (1, physical) or the "
             "observer-canonical state (0, canonical)"),
)
"""The fixed variables; the plant coefficients ``G<i>.b1 .b0 .a1 .a0`` follow (vr 100 + 4(i-1) + c)."""

PLANT_COEFFICIENTS = ("b1", "b0", "a1", "a0")
COEFFICIENT_UNITS = {"b1": "um/(V.s)", "b0": "um/(V.s2)", "a1": "1/s", "a0": "1/s2"}
"""The unit of each coefficient of (b1 s + b0) / (s^2 + a1 s + a0), in um/V."""
PLANT_VR_BASE = 100


def plant_variables(plants: Sequence[PlantModel]) -> list[Variable]:
    """The parameters ``G<i>.<coefficient>`` of the candidate plants (defaults from ``plants``)."""
    out = []
    for i, model in enumerate(plants):
        for c, name in enumerate(PLANT_COEFFICIENTS):
            out.append(Variable(
                f"G{i + 1}.{name}", PLANT_VR_BASE + 4 * i + c, "parameter", "fixed",
                initial="exact", start=repr(float(getattr(model, name))),
                unit=COEFFICIENT_UNITS[name],
                description=f"{model.name}: {name} of (b1 s + b0) / (s^2 + a1 s + a0)",
            ))
    return out


def _default_plants() -> tuple[PlantModel, ...]:
    from cosim.plant.data import load_plant_set

    return load_plant_set().identified


PARAMETER_DEFAULTS = {
    "switch_period": 0.0, "noise_std": 0.0, "v_min": -math.inf, "v_max": math.inf,
    "bw_alpha": 0.0, "bw_beta": 0.0, "bw_gamma": 0.0, "gain_drift": 0.0,
    "switch_seed": 0, "noise_seed": 0, "redraw_state": 1,
}
"""The plant FMU's parameters with a fixed start value; ``active_index`` starts at 4 (1 with
fewer than four plants) and ``n_plants`` at the number of plants built."""


def _literal(value, c_code: bool = False) -> str:
    """``value`` as a start value of the model description, or with ``c_code`` as a C literal."""
    if isinstance(value, int):
        return str(value)
    if math.isinf(value):
        sign = "" if value > 0 else "-"
        return f"({sign}INFINITY)" if c_code else f"{sign}INF"
    return repr(float(value))


def plant_model(plants: Sequence[PlantModel] | None = None,
                parameters: dict | None = None) -> FmuModel:
    """The :class:`FmuModel` of ``fmus/pzt_stage`` for ``plants`` (default: the ten identified).

    ``parameters`` (name -> value, the names of :data:`PARAMETER_DEFAULTS`, ``active_index``
    and ``n_plants``) become start values, in the model description and compiled into the C
    code: an importer that sets no parameter then runs that plant (an SSP archive's, under a
    master that ignores the archive's bindings)."""
    plants = tuple(plants) if plants is not None else _default_plants()
    if not plants:
        raise UserError("build_plant_fmu: no plants given (expected at least one)")
    starts = {**PARAMETER_DEFAULTS, "active_index": 4 if len(plants) >= 4 else 1,
              "n_plants": len(plants)}
    given = dict(parameters or {})
    unknown = sorted(set(given) - set(starts))
    if unknown:
        raise ValueError(f"plant FMU parameters {unknown}: expected some of {sorted(starts)}")
    for name, value in given.items():
        starts[name] = int(value) if isinstance(starts[name], int) else float(value)
    fixed = [replace(v, start=_literal(starts[v.name])) if v.name in starts else v
             for v in VARIABLES]
    rows = ", ".join(
        "{" + ", ".join(repr(float(getattr(m, c))) for c in PLANT_COEFFICIENTS) + "}"
        for m in plants)
    hash_data = b"".join(repr((m.name, m.b1, m.b0, m.a1, m.a0)).encode() for m in plants)
    if given:
        hash_data += repr(sorted(starts.items())).encode()
    from cosim.plant.lti import MAX_NOISE_STD_UM, MIN_SWITCH_PERIOD_S

    config = {"N_PLANTS": len(plants), "DEFAULT_PLANTS": rows,
              "MIN_SWITCH_PERIOD": repr(float(MIN_SWITCH_PERIOD_S)),
              "MAX_NOISE_STD": repr(float(MAX_NOISE_STD_UM))}
    config.update({f"DEFAULT_{name.upper()}": _literal(value, c_code=True)
                   for name, value in starts.items()})
    return FmuModel(folder="pzt_stage", model_identifier=MODEL_IDENTIFIER,
                    variables=tuple(fixed + plant_variables(plants)),
                    config=config, hash_data=hash_data)


def content_hash(plants: Sequence[PlantModel], fmi_version: int, sanitize: bool) -> str:
    """SHA-256 of the plant FMU's template sources, the plant data and the build options."""
    return model_content_hash(plant_model(plants), fmi_version, sanitize)


def build_plant_fmu(out_dir: Path | str, fmi_version: int = 2, sanitize: bool = False,
                    plants: Sequence[PlantModel] | None = None, owned: bool = False,
                    parameters: dict | None = None) -> Path:
    """Render, compile, package and validate ``out_dir/pzt_stage.fmu``.

    Parameters
    ----------
    out_dir : Path
        Folder to write ``pzt_stage.fmu`` into (created if missing).  The FMU is built in a
        temporary folder and moved into place, so a failure leaves nothing half-written.
    fmi_version : int
        2 (FMI 2.0) or 3 (FMI 3.0); both with co-simulation and model exchange.
    sanitize : bool
        Compile with ``-fsanitize=address,undefined`` (a test build: load it with the ASan
        runtime preloaded).
    plants : sequence of PlantModel, optional
        The candidate plants (default: the ten of ``models/plants.toml``).
    owned : bool
        An export into a folder that may hold the user's files (:func:`build_fmu`).
    parameters : dict, optional
        Start values of the parameters, compiled in (:func:`plant_model`).

    Returns
    -------
    Path
        The FMU.
    """
    writer_for(fmi_version)
    return build_fmu(plant_model(plants, parameters), out_dir, fmi_version, sanitize, owned)


def ensure_plant_fmu(sanitize: bool = False, plants: Sequence[PlantModel] | None = None,
                     fmi_version: int = 2) -> Path:
    """The default plant FMU under ``build/fmu/<hash>/``, built when absent or stale.

    ``build/`` is :func:`cosim.paths.build_root` (``$COSIM_BUILD_DIR`` when set: a test run
    keeps its builds in a temporary folder).
    """
    return ensure_fmu(plant_model(plants), build_root() / "fmu", fmi_version, sanitize)
