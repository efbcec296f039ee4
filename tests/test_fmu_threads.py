"""Two instances of the controller FMU stepped at the same time from two threads, as a master
that runs its FMUs in parallel does (libcosim with several worker threads, a parallel Monte
Carlo): each gives the run it gives alone.  The least-squares estimator (`estimator = 0`) kept
its data columns in one static buffer that every instance of the library shared, so two
estimates computed at once overwrote each other's data (estimates off by orders of magnitude,
silently)."""

from __future__ import annotations

import ctypes
import threading

import numpy as np
import pytest
from fmpy import extract, read_model_description

pytestmark = pytest.mark.slow

N_SAMPLES = 2000
T_S = 1e-3

_LOGGER = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                           ctypes.c_char_p)


class _Callbacks(ctypes.Structure):
    _fields_ = [("logger", _LOGGER), ("allocateMemory", ctypes.c_void_p),
                ("freeMemory", ctypes.c_void_p), ("stepFinished", ctypes.c_void_p),
                ("componentEnvironment", ctypes.c_void_p)]


class _Library:
    """The FMU's FMI 2 entry points through ctypes alone: a call releases the GIL and costs
    about a microsecond, so two threads' steps really run at the same time."""

    def __init__(self, fmu, tmp_path):
        md = read_model_description(str(fmu))
        self.guid = md.guid.encode()
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        folder = extract(str(fmu), str(tmp_path / "unzipped"))
        self.dll = ctypes.CDLL(str(folder / "binaries" / "linux64" / "pzt_controller.so"))
        libc = ctypes.CDLL(None)
        self._logger = _LOGGER(lambda *args: None)
        self.callbacks = _Callbacks(self._logger, ctypes.cast(libc.calloc, ctypes.c_void_p),
                                    ctypes.cast(libc.free, ctypes.c_void_p), None, None)
        dll = self.dll
        dll.fmi2Instantiate.restype = ctypes.c_void_p
        dll.fmi2Instantiate.argtypes = [ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p,
                                        ctypes.c_char_p, ctypes.POINTER(_Callbacks),
                                        ctypes.c_int, ctypes.c_int]
        dll.fmi2SetupExperiment.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.c_double,
                                            ctypes.c_double, ctypes.c_int, ctypes.c_double]
        dll.fmi2DoStep.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double,
                                   ctypes.c_int]
        for name in ("fmi2SetReal", "fmi2GetReal", "fmi2SetInteger", "fmi2SetBoolean"):
            getattr(dll, name).argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t,
                                           ctypes.c_void_p]
        for name in ("fmi2EnterInitializationMode", "fmi2ExitInitializationMode",
                     "fmi2FreeInstance"):
            getattr(dll, name).argtypes = [ctypes.c_void_p]

    def instance(self, name: str, estimator: int):
        dll = self.dll
        c = dll.fmi2Instantiate(name.encode(), 1, self.guid, b"", ctypes.byref(self.callbacks),
                                0, 0)
        assert c
        assert dll.fmi2SetupExperiment(c, 0, 0.0, 0.0, 0, 0.0) == 0
        assert dll.fmi2EnterInitializationMode(c) == 0

        def one(variable, value):
            return (ctypes.c_uint * 1)(self.vr[variable]), 1, (ctypes.c_int * 1)(value)

        assert dll.fmi2SetBoolean(c, *one("estimation", 1)) == 0  # fmi2Boolean is an int
        assert dll.fmi2SetInteger(c, *one("update_period_samples", 1)) == 0  # a fit a sample
        assert dll.fmi2SetInteger(c, *one("estimator", estimator)) == 0
        assert dll.fmi2ExitInitializationMode(c) == 0
        return c

    def drive(self, c, y, out, start: threading.Barrier | None = None):
        dll = self.dll
        vr_y = (ctypes.c_uint * 1)(self.vr["y"])
        outputs = ("v", "estimate.p1", "estimate.p2", "estimate.z", "estimate.k")
        vr_out = (ctypes.c_uint * len(outputs))(*(self.vr[n] for n in outputs))
        value = (ctypes.c_double * 1)()
        result = (ctypes.c_double * len(outputs))()
        if start is not None:
            start.wait()
        for k in range(N_SAMPLES):
            value[0] = y[k]
            dll.fmi2SetReal(c, vr_y, 1, value)
            assert dll.fmi2DoStep(c, k * T_S, T_S, 1) == 0
            dll.fmi2GetReal(c, vr_out, len(outputs), result)
            out.append(tuple(result))


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory):
    from cosim.interop.controller_fmu import build_controller_fmu

    return build_controller_fmu(tmp_path_factory.mktemp("controller"))


@pytest.mark.parametrize("estimator", [0, 1], ids=["onnx_least_squares", "kalman"])
def test_two_instances_stepped_in_parallel_threads_give_their_own_runs(controller_fmu, tmp_path,
                                                                      estimator):
    lib = _Library(controller_fmu, tmp_path)
    rng = np.random.default_rng(0)
    measured = [np.cumsum(rng.normal(0.0, 0.3, N_SAMPLES)) for _ in range(2)]
    alone = []
    for i in range(2):
        c = lib.instance(f"alone{i}", estimator)
        out: list = []
        lib.drive(c, measured[i], out)
        lib.dll.fmi2FreeInstance(c)
        alone.append(np.array(out))
    assert np.any(alone[0][:, 1:] != 0.0)  # the estimator ran
    for trial in range(4):
        instances = [lib.instance(f"parallel{i}", estimator) for i in range(2)]
        outs: list = [[], []]
        start = threading.Barrier(2)
        threads = [threading.Thread(target=lib.drive, args=(instances[i], measured[i], outs[i],
                                                            start)) for i in range(2)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        for c in instances:
            lib.dll.fmi2FreeInstance(c)
        for i in range(2):
            got = np.array(outs[i])
            same = (got == alone[i]) | (np.isnan(got) & np.isnan(alone[i]))  # NaN: complex poles
            differing = int(np.sum(~np.all(same, axis=1)))
            assert differing == 0, (f"trial {trial}, instance {i}: {differing} of {N_SAMPLES} "
                                    "samples differ from the instance's run alone")
