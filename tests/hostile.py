"""Builders of the hostile corpus: bad FMUs, ONNX files, inputs, all generated at test time.

Nothing here is a committed binary: each builder writes its file into a test's temporary folder
(FMU libraries are compiled from the C source below with the system compiler).  Used by
``tests/test_hostile.py``; the module-level case functions are importable by sweep workers.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np

from cosim.fmu.gate import REQUIRED_FUNCTIONS

# ------------------------------------------------------------------------------------------------
# inputs

SCENARIO = """
name = "{name}"
duration_s = {duration}
[reference]
kind = "square"
period_s = 1.0
first_rise_s = 0.1
[plant]
kind = "{plant}"
{plant_extra}
[outputs]
plot = false
"""


def scenario_file(folder: Path, name: str = "loop", duration: float = 0.2, plant: str = "lti",
                  plant_extra: str = "", body: str | None = None) -> Path:
    """A small valid scenario (or ``body`` verbatim) at ``folder/<name>.toml``."""
    folder.mkdir(parents=True, exist_ok=True)
    text = body if body is not None else SCENARIO.format(
        name=name, duration=duration, plant=plant, plant_extra=plant_extra)
    path = folder / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


#: A short square-wave scenario with no [plant] table: the plant-FMU tests append their own.
SQUARE_SCENARIO = """name = "own"
duration_s = {duration}
[reference]
kind = "square"
period_s = 1.0
first_rise_s = 0.1
[outputs]
plot = false
"""


def square_scenario(folder: Path, text: str, duration: float, name: str = "s.toml") -> Path:
    """``folder/name``: :data:`SQUARE_SCENARIO` of ``duration`` s followed by ``text``."""
    path = folder / name
    path.write_text(SQUARE_SCENARIO.format(duration=duration) + text, encoding="utf-8")
    return path


def writers_leftover(path: Path, note: str = "x") -> Path:
    """The hidden folder ``path`` (``.<name>.partial-<pid>-<token>`` or ``.<name>.old-...``) as a
    writer of that pid leaves it when killed: a partial folder with its marker naming the pid
    (what :func:`cosim.files.make_scratch_folder` writes), an old one a previous result with
    its manifest; either with ``inside.txt`` holding ``note``."""
    from cosim import files

    found = files._leftover(path.name)  # noqa: SLF001 - the writers' own form
    assert found is not None, f"{path.name} is not named as a writer names its folders"
    _, kind, pid = found
    path.mkdir()
    (path / "inside.txt").write_text(note)
    if kind == "partial":
        (path / files.SCRATCH_MARKER_NAME).write_bytes(
            f"cosim partial folder of process {pid}\n".encode())
    else:
        files.write_manifest(path)
    return path


def nested_toml(depth: int = 100_000) -> str:
    """A TOML document nested ``depth`` arrays deep (the parser's recursion runs out)."""
    return "duration_s = 1.0\nx = " + "[" * depth + "]" * depth + "\n"


# ------------------------------------------------------------------------------------------------
# FMUs

STUB_LIBRARY = r"""
#include <signal.h>
#include <stddef.h>
static int instance;
const char *fmi2GetTypesPlatform(void) { return "default"; }
const char *fmi2GetVersion(void) { return "2.0"; }
void *fmi2Instantiate(const char *a, int b, const char *c, const char *d, const void *e,
                      int f, int g) { return &instance; }
void fmi2FreeInstance(void *c) { }
int fmi2DoStep(void *c, double t, double h, int no_prior) {
#if defined(CRASH)
    raise(SIGSEGV);
#elif defined(HANG)
    signal(SIGTERM, SIG_IGN);
    for (;;) { }
#endif
    return 0;
}
"""


def _stub_source(behaviour: str | None) -> str:
    defined = {"fmi2GetTypesPlatform", "fmi2GetVersion", "fmi2Instantiate", "fmi2FreeInstance",
               "fmi2DoStep"}
    lines = [STUB_LIBRARY]
    for name in REQUIRED_FUNCTIONS["2.0"]:
        if name not in defined:
            lines.append(f"int {name}(void) {{ return 0; }}\n")
    return "".join(lines)


def compile_library(folder: Path, source: str, defines=()) -> bytes:
    """Compile ``source`` into a shared library; its bytes."""
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        import pytest

        pytest.skip("no C compiler")
    folder.mkdir(parents=True, exist_ok=True)
    c_file = folder / "lib.c"
    c_file.write_text(source)
    output = folder / "lib.so"
    command = [compiler, "-shared", "-fPIC", *(f"-D{d}" for d in defines), str(c_file), "-o",
               str(output)]
    subprocess.run(command, check=True, capture_output=True, timeout=120)
    return output.read_bytes()


def repackaged_plant_fmu(folder: Path, name: str, library: bytes | None = None,
                         model_description=None) -> Path:
    """The toolchain's plant FMU with its library (and/or model description) replaced."""
    from cosim.fmu.build import ensure_plant_fmu

    good = ensure_plant_fmu()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.fmu"
    with zipfile.ZipFile(good) as src, zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = src.read(item)
            if library is not None and item.filename.startswith("binaries/") \
                    and item.filename.endswith(".so"):
                data = library
            if model_description is not None and item.filename == "modelDescription.xml":
                data = model_description(data)
            dst.writestr(item.filename, data)
    return path


def misbehaving_fmu(folder: Path, behaviour: str) -> Path:
    """A plant FMU with the pzt_stage interface whose fmi2DoStep crashes (``"CRASH"``: SIGSEGV)
    or hangs ignoring SIGTERM (``"HANG"``)."""
    library = compile_library(folder / behaviour.lower(), _stub_source(behaviour), (behaviour,))
    return repackaged_plant_fmu(folder, behaviour.lower(), library)


def fmu_with_only(folder: Path, kept=("v", "y", "y_true"), renamed=None) -> Path:
    """The plant FMU's model description cut down to the scalar variables ``kept``, each
    renamed by ``renamed`` (a dict, old name to new) if given: an FMU of another interface with
    the same library (the value references are unchanged)."""
    renamed = dict(renamed or {})

    def rename(variable: str) -> str:
        name = re.search(r'name="([^"]+)"', variable).group(1)
        return variable.replace(f'name="{name}"', f'name="{renamed.get(name, name)}"', 1)

    def cut(xml: bytes) -> bytes:
        text = xml.decode()
        variables = re.findall(r"<ScalarVariable.*?</ScalarVariable>", text, re.S)
        keep = [rename(v) for v in variables
                if re.search(r'name="([^"]+)"', v).group(1) in kept]
        body = "<ModelVariables>" + "".join(keep) + "</ModelVariables>"
        text = re.sub(r"<ModelVariables>.*</ModelVariables>", body, text, flags=re.S)
        outputs = [i + 1 for i, v in enumerate(keep) if 'causality="output"' in v]
        structure = "<Outputs>" + "".join(f'<Unknown index="{i}"/>' for i in outputs) + \
            "</Outputs>"
        text = re.sub(r"<ModelStructure>.*</ModelStructure>",
                      f"<ModelStructure>{structure}</ModelStructure>", text, flags=re.S)
        return text.encode()

    name = "only_" + "_".join(renamed.get(k, k) for k in kept)
    return repackaged_plant_fmu(folder, name, model_description=cut)


def small_entries_bomb(path: Path, entries: int = 530, entry_bytes: int = 1_000_000) -> Path:
    """An otherwise plain archive of many entries each just below the per-entry ratio check."""
    zeros = bytes(entry_bytes)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        for i in range(entries):
            archive.writestr(f"resources/zeros_{i:04d}.bin", zeros)
    return path


# ------------------------------------------------------------------------------------------------
# ONNX estimators


def _estimator_model(nodes, initializers, window_length: int, extra_inputs=()):
    import onnx
    from onnx import TensorProto, helper

    history = helper.make_tensor_value_info("history", TensorProto.FLOAT, ["N", window_length, 2])
    params = helper.make_tensor_value_info("params", TensorProto.FLOAT, ["N", 4])
    graph = helper.make_graph(nodes, "hostile", [history, *extra_inputs], [params],
                              initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    for key, value in (("window_length", str(window_length)), ("sample_time_s", "0.001"),
                       ("targets", "p1,p2,z,k")):
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    return model


def spinning_loop_estimator(path: Path, trip_count: int = 2 ** 62) -> Path:
    """A contract-shaped estimator whose graph is a Loop of ``trip_count`` iterations."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    body = helper.make_graph(
        [helper.make_node("Identity", ["cond_in"], ["cond_out"]),
         helper.make_node("Identity", ["acc_in"], ["acc_out"])],
        "body",
        [helper.make_tensor_value_info("i", TensorProto.INT64, []),
         helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
         helper.make_tensor_value_info("acc_in", TensorProto.FLOAT, None)],
        [helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
         helper.make_tensor_value_info("acc_out", TensorProto.FLOAT, None)])
    nodes = [
        helper.make_node("ReduceMean", ["history"], ["mean"], axes=[1], keepdims=0),
        helper.make_node("Concat", ["mean", "mean"], ["start"], axis=1),
        helper.make_node("Loop", ["trips", "cond", "start"], ["params"], body=body),
    ]
    initializers = [numpy_helper.from_array(np.array(trip_count, np.int64), "trips"),
                    numpy_helper.from_array(np.array(True), "cond")]
    onnx.save(_estimator_model(nodes, initializers, 3), path)
    return path


def huge_window_estimator(path: Path, window_length: int = 2 ** 31) -> Path:
    """A contract-shaped estimator declaring ``history`` ``[N, 2^31, 2]`` (32 GiB a window)."""
    import onnx
    from onnx import helper

    nodes = [helper.make_node("ReduceMean", ["history"], ["mean"], axes=[1], keepdims=0),
             helper.make_node("Concat", ["mean", "mean"], ["params"], axis=1)]
    onnx.save(_estimator_model(nodes, [], window_length), path)
    return path


def slow_estimator(path: Path, pairs: int = 3000, side: int = 200, wide: int = 5000) -> Path:
    """Allowed operators only, but slow: ``pairs`` chained products [side x side] @ [side x
    wide] @ [wide x side] (a minute or more on one core); onnxruntime can stop it between
    nodes."""
    import onnx
    from onnx import helper, numpy_helper

    window_length = side * side // 2
    rng = np.random.default_rng(0)
    nodes = [helper.make_node("Reshape", ["history", "square_shape"], ["x0"])]
    for i in range(pairs):
        nodes.append(helper.make_node("MatMul", [f"x{i}", "w_out"], [f"u{i}"]))
        nodes.append(helper.make_node("MatMul", [f"u{i}", "w_in"], [f"x{i + 1}"]))
    nodes += [helper.make_node("MatMul", [f"x{pairs}", "w4"], ["rows"]),
              helper.make_node("ReduceMean", ["rows"], ["params"], axes=[0], keepdims=1)]
    initializers = [
        numpy_helper.from_array(np.array([side, side], np.int64), "square_shape"),
        numpy_helper.from_array(rng.normal(0, 1e-3, (side, wide)).astype(np.float32), "w_out"),
        numpy_helper.from_array(rng.normal(0, 1e-3, (wide, side)).astype(np.float32), "w_in"),
        numpy_helper.from_array(np.ones((side, 4), np.float32), "w4")]
    onnx.save(_estimator_model(nodes, initializers, window_length), path)
    return path


# ------------------------------------------------------------------------------------------------
# sweep case functions (module level: sweep workers import them by name)


def crash_on_marked_case(task: dict) -> dict:
    """A worker's case function: SIGSEGV itself for a task marked ``crash``, else a record."""
    from cosim.sweep import run as sweep

    if task["scenario"].get("crash"):
        os.kill(os.getpid(), signal.SIGSEGV)
    return sweep.make_record(task, sweep.STATUS_OK, "", {"rmse_um": 0.25}, 0.0, 0.0)


def crash_then_hang(task: dict) -> dict:
    """A worker's case function: SIGSEGV itself the first time (leaving the marker file the
    task names), then, run again, hang for a minute."""
    import time

    marker = Path(task["scenario"]["marker"])
    if not marker.exists():
        marker.write_text("crashed once")
        os.kill(os.getpid(), signal.SIGSEGV)
    time.sleep(60.0)
    return {}


def record_with_pid(task: dict) -> dict:
    """A worker's case function: a record after ``task["scenario"]["sleep_s"]`` seconds, its
    metrics naming the worker process that ran it."""
    import time

    from cosim.sweep import run as sweep

    time.sleep(task["scenario"].get("sleep_s", 0.0))
    return sweep.make_record(task, sweep.STATUS_OK, "", {"rmse_um": 0.25, "pid": os.getpid()},
                             0.0, 0.0)


def children_of(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[1]) == pid:
            found.append(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


COSIM = [sys.executable, "-m", "cosim.cli"]


# ------------------------------------------------------------------------------------------------
# the controller FMU, driven call by call


def controller_fmu3_slave(folder: Path):
    """The default controller FMU (FMI 3.0) built into ``folder`` and instantiated with a log
    that collects its messages, in initialization mode: ``(slave, value references by name,
    messages)`` for a test that sets parameters and ends the initialization itself."""
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Slave

    from cosim.interop.controller_fmu import MODEL_IDENTIFIER, build_controller_fmu

    fmu = build_controller_fmu(folder, fmi_version=3)
    md = read_model_description(str(fmu))
    messages: list[str] = []
    slave = FMU3Slave(guid=md.guid, unzipDirectory=extract(str(fmu), str(folder / "x")),
                      modelIdentifier=MODEL_IDENTIFIER, instanceName="controller")
    slave.instantiate(logMessage=lambda env, status, category, message:
                      messages.append(message.decode("utf-8", "replace")))
    slave.enterInitializationMode(startTime=0.0)
    return slave, {v.name: v for v in md.modelVariables}, messages
