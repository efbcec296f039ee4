"""A plant FMU written elsewhere, run as a plain plant (``plant.fmu_input`` / ``fmu_output``).

Unlike ``tests/test_plain_fmu_plant.py`` (the toolchain's own plant library behind a renamed
model description), the FMU here is built at test time from the C source below, written from
scratch against the FMI 2.0 headers fmpy ships: a 4th-order stage, the nominal G0 (um/V) times
a lightly damped 3 kHz resonance, input ``u`` in volts, output ``x`` in metres (declared
``unit="m"``), RK4 with 1 us substeps.  What a control engineer's FMU does differently from the
toolchain's: other units, a model description that declares them, and its own ways of failing
at start (a GUID that does not match its binary, a refused initialization).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest

from cosim.cli import main
from cosim.errors import UserError
from cosim.loop.scenario import load_scenario

pytestmark = pytest.mark.slow

GUID = "{6b1e2c3a-0d6f-4c1e-9b7a-5a0c0ffee002}"

SOURCE = r"""
#include <math.h>
#include <stdlib.h>
#include <string.h>
#include "fmi2Functions.h"
#ifndef GUID
#define GUID "{6b1e2c3a-0d6f-4c1e-9b7a-5a0c0ffee002}"
#endif
enum { VR_U = 0, VR_X = 1, NVR = 2 };
typedef struct { double r[NVR], s[4]; int stepping; fmi2CallbackFunctions cb; } Inst;
static const double B1 = 148.9e-6, B0 = 3.2e5 * 1e-6, A1 = 521.3, A0 = 4.5e4;
static const double WN = 2.0 * M_PI * 3000.0, ZETA = 0.02, H_MAX = 1e-6;
static void deriv(const double *s, double u, double *d) {
    d[0] = -A1 * s[0] + s[1] + B1 * u;
    d[1] = -A0 * s[0] + B0 * u;
    d[2] = WN * s[3];
    d[3] = WN * (s[0] - s[2]) - 2.0 * ZETA * WN * s[3];
}
static void say(Inst *c, const char *m) {
    if (c->cb.logger) c->cb.logger(c->cb.componentEnvironment, "stage", fmi2Error, "logStatusError", m);
}
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }
fmi2Component fmi2Instantiate(fmi2String n, fmi2Type t, fmi2String g, fmi2String l,
                              const fmi2CallbackFunctions *cb, fmi2Boolean v, fmi2Boolean o) {
    (void)n; (void)l; (void)v; (void)o;
    if (t != fmi2CoSimulation || !g || strcmp(g, GUID) != 0) {
        if (cb && cb->logger) cb->logger(cb->componentEnvironment, "stage", fmi2Error,
                                         "logStatusError", "stage: GUID does not match the binary");
        return NULL;
    }
    Inst *c = calloc(1, sizeof(Inst));
    if (c) c->cb = *cb;
    return c;
}
void fmi2FreeInstance(fmi2Component c) { free(c); }
fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean o, size_t n, const fmi2String k[]) { (void)c; (void)o; (void)n; (void)k; return fmi2OK; }
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean a, fmi2Real b, fmi2Real t0, fmi2Boolean d, fmi2Real e) { (void)c; (void)a; (void)b; (void)t0; (void)d; (void)e; return fmi2OK; }
fmi2Status fmi2EnterInitializationMode(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
#ifdef FAIL_INIT
    say(c, "stage: the calibration table is missing"); return fmi2Error;
#endif
    ((Inst *)c)->stepping = 1; return fmi2OK;
}
fmi2Status fmi2Terminate(fmi2Component c) { (void)c; return fmi2OK; }
fmi2Status fmi2Reset(fmi2Component c) { Inst *i = c; memset(i->s, 0, sizeof i->s); memset(i->r, 0, sizeof i->r); i->stepping = 0; return fmi2OK; }
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    for (size_t j = 0; j < n; j++) { if (vr[j] >= NVR) return fmi2Error; v[j] = ((Inst *)c)->r[vr[j]]; }
    return fmi2OK; }
fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    for (size_t j = 0; j < n; j++) { if (vr[j] != VR_U || !isfinite(v[j])) return fmi2Error; ((Inst *)c)->r[VR_U] = v[j]; }
    return fmi2OK; }
#define NONE(T, name) fmi2Status name(fmi2Component c, const fmi2ValueReference vr[], size_t n, T v[]) { (void)c; (void)vr; (void)v; return n ? fmi2Error : fmi2OK; }
NONE(fmi2Integer, fmi2GetInteger) NONE(fmi2Boolean, fmi2GetBoolean) NONE(fmi2String, fmi2GetString)
NONE(const fmi2Integer, fmi2SetInteger) NONE(const fmi2Boolean, fmi2SetBoolean) NONE(const fmi2String, fmi2SetString)
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *s) { (void)c; (void)s; return fmi2Error; }
fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate s, size_t *n) { (void)c; (void)s; (void)n; return fmi2Error; }
fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate s, fmi2Byte b[], size_t n) { (void)c; (void)s; (void)b; (void)n; return fmi2Error; }
fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte b[], size_t n, fmi2FMUstate *s) { (void)c; (void)s; (void)b; (void)n; return fmi2Error; }
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference a[], size_t na, const fmi2ValueReference b[], size_t nb, const fmi2Real d[], fmi2Real r[]) { (void)c; (void)a; (void)na; (void)b; (void)nb; (void)d; (void)r; return fmi2Error; }
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], const fmi2Real v[]) { (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi2Error; }
fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[]) { (void)c; (void)vr; (void)n; (void)o; (void)v; return fmi2Error; }
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean ns) {
    Inst *i = c; (void)t; (void)ns;
    if (!i->stepping || !(h > 0)) return fmi2Error;
    int n = (int)ceil(h / H_MAX - 1e-9); double dt = h / n, u = i->r[VR_U], *s = i->s;
    double k1[4], k2[4], k3[4], k4[4], w[4];
    for (int m = 0; m < n; m++) {
        deriv(s, u, k1); for (int q = 0; q < 4; q++) w[q] = s[q] + 0.5 * dt * k1[q];
        deriv(w, u, k2); for (int q = 0; q < 4; q++) w[q] = s[q] + 0.5 * dt * k2[q];
        deriv(w, u, k3); for (int q = 0; q < 4; q++) w[q] = s[q] + dt * k3[q];
        deriv(w, u, k4);
        for (int q = 0; q < 4; q++) s[q] += dt / 6.0 * (k1[q] + 2 * k2[q] + 2 * k3[q] + k4[q]);
    }
    i->r[VR_X] = s[2];
    return fmi2OK;
}
fmi2Status fmi2CancelStep(fmi2Component c) { (void)c; return fmi2Error; }
fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind k, fmi2Status *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind k, fmi2Real *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind k, fmi2Integer *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind k, fmi2Boolean *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind k, fmi2String *v) { (void)c; (void)k; (void)v; return fmi2Discard; }
"""

MODEL_DESCRIPTION = """<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="Stage" guid="{guid}" generationTool="by hand">
  <CoSimulation modelIdentifier="stage" canHandleVariableCommunicationStepSize="true"/>
  <UnitDefinitions>
    <Unit name="V"><BaseUnit kg="1" m="2" s="-3" A="-1"/></Unit>
    <Unit name="m"><BaseUnit m="1"/></Unit>
  </UnitDefinitions>
  <ModelVariables>
    <ScalarVariable name="u" valueReference="0" causality="input" variability="continuous">
      <Real unit="V" start="0"/></ScalarVariable>
    <ScalarVariable name="x" valueReference="1" causality="output" variability="continuous"
      initial="calculated"><Real unit="m"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="2" dependencies=""/></Outputs>
    <InitialUnknowns><Unknown index="2" dependencies=""/></InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""


def build_stage_fmu(folder: Path, name: str = "stage", defines=(), guid: str = GUID) -> Path:
    """The stage FMU, compiled from SOURCE with ``defines``; its model description's ``guid``."""
    import fmpy

    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler")
    work = folder / f"{name}_build"
    work.mkdir(parents=True)
    (work / "stage.c").write_text(SOURCE)
    library = work / "stage.so"
    headers = Path(os.path.dirname(fmpy.__file__)) / "c-code"
    subprocess.run([compiler, "-shared", "-fPIC", "-O2", f"-I{headers}",
                    *(f"-D{d}" for d in defines), str(work / "stage.c"), "-o", str(library),
                    "-lm"], check=True, capture_output=True, timeout=120)
    path = folder / f"{name}.fmu"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("modelDescription.xml", MODEL_DESCRIPTION.format(guid=guid))
        archive.write(library, "binaries/linux64/stage.so")
    return path


def scenario(folder: Path, fmu: Path, plant_extra: str = "", name: str = "stage_run") -> Path:
    path = folder / f"{name}.toml"
    path.write_text(f'name = "{name}"\nduration_s = 1.0\n[reference]\nkind = "square"\n'
                    'period_s = 1.0\nfirst_rise_s = 0.1\n[outputs]\nplot = false\n'
                    f'[plant]\nfmu_path = "{fmu.name}"\nfmu_input = "u"\nfmu_output = "x"\n'
                    + plant_extra)
    return path


def exact_zoh_response(v_volt: np.ndarray, sample_time_s: float) -> np.ndarray:
    """y (um) at the sample points of the stage held at ``v_volt`` over each sample (exact ZOH)."""
    from scipy.linalg import expm

    wn, zeta = 2 * np.pi * 3000.0, 0.02
    a = np.array([[-521.3, 1, 0, 0], [-4.5e4, 0, 0, 0], [0, 0, 0, wn],
                  [wn, 0, -wn, -2 * zeta * wn]])
    m = np.zeros((5, 5))
    m[:4, :4], m[:4, 4] = a, [148.9, 3.2e5, 0, 0]
    e = expm(m * sample_time_s)
    phi, gamma = e[:4, :4], e[:4, 4]
    s, y = np.zeros(4), [0.0]
    for v in v_volt[:-1]:
        s = phi @ s + gamma * v
        y.append(s[2])
    return np.array(y)


def test_a_stage_in_metres_with_its_scale_runs_as_its_exact_zoh_model(tmp_path):
    """Positive control: with ``fmu_output_scale = 1e6`` the loop's y is the exact ZOH
    response of the same 4th-order model to the v the loop applied (RK4 at 1 us: ~1e-10 um)."""
    from cosim.loop.runner import simulate

    fmu = build_stage_fmu(tmp_path)
    result = simulate(load_scenario(scenario(tmp_path, fmu, "fmu_output_scale = 1e6\n")))
    ts = result.timeseries
    np.testing.assert_allclose(ts["y_um"], exact_zoh_response(ts["v_volt"], 1e-3),
                               rtol=0, atol=1e-8)
    assert abs(ts["y_um"][-1] - ts["r_um"][-1]) < 1e-3  # settled on the reference, in um
    assert result.metrics["overshoot_pct"] == pytest.approx(6.416, abs=0.01)


@pytest.mark.parametrize("defines, guid, fragment", [
    ((), "{00000000-0000-0000-0000-000000000000}", "GUID does not match the binary"),
    (("FAIL_INIT",), GUID, "the calibration table is missing"),
], ids=["GUID not the binary's", "initialization refused"])
def test_an_fmu_that_will_not_start_is_one_message_naming_the_file(
        tmp_path, capsys, defines, guid, fragment):
    """An FMU whose instantiation returns NULL (its model description's GUID is not the one its
    binary was built with: a rebuilt binary beside a stale modelDescription.xml) or whose
    exitInitializationMode fails: `cosim run` exits 2 with one message naming the scenario and
    the FMU and passing on the FMU's own log message, no traceback, nothing written.
    (Found: a ValueError traceback, exit 1, "Failed to instantiate model" /
    "stage FMU refused the call: ...", neither file named.)"""
    fmu = build_stage_fmu(tmp_path, defines=defines, guid=guid)
    path = scenario(tmp_path, fmu, "fmu_output_scale = 1e6\n")
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert str(path) in err or path.name in err
    assert fmu.name in err
    assert fragment in err
    assert not (out / "stage_run").exists()


def test_an_output_declared_in_metres_without_a_scale_is_refused(tmp_path):
    """The FMU declares x in "m" (a unit of BaseUnit m = 1, no factor); the loop reads y in um.
    Left without ``fmu_output_scale``, the run was accepted and ran to the end (exit 0,
    "complete": the integrator wound v up to 679 V over 6 s, y stayed below 0.005 um,
    "overshoot 0 %").  Proposed: a declared length unit that is not um is refused when the
    scenario loads unless a scale is given, the message naming plant.fmu_output_scale and the
    factor (1e6)."""
    fmu = build_stage_fmu(tmp_path)
    with pytest.raises(UserError) as excinfo:
        load_scenario(scenario(tmp_path, fmu))
    assert "plant.fmu_output_scale" in str(excinfo.value)
    assert "1e6" in str(excinfo.value) or "1e+06" in str(excinfo.value)


def test_a_report_of_own_scenarios_does_not_claim_the_shipped_files(tmp_path):
    """`cosim report --scenarios DIR` of the study's files edited to run a plant FMU of one's
    own: report.md said "Mode: full (the shipped scenario files as they are)", listed every run
    as `scenarios/<name>.toml`, and gave the command as `cosim report`: nothing in it says which
    files ran, nor on which plant.  Expected: the folder (or each file) and the FMU named, and
    not the shipped mode line."""
    from cosim.paths import PROJECT_ROOT
    from cosim.report import CONFIGURATIONS, INPUTS, SINES, FULL_MODE

    folder = tmp_path / "mine"
    folder.mkdir()
    fmu = build_stage_fmu(folder)
    for input_name in INPUTS:
        for configuration in (CONFIGURATIONS if input_name in SINES else CONFIGURATIONS[:2]):
            name = f"{input_name}_{configuration}.toml"
            text = (PROJECT_ROOT / "scenarios" / name).read_text()
            text = text.replace("switch_period_s = 0.5\n",
                                f'fmu_path = "{fmu.name}"\nfmu_input = "u"\nfmu_output = "x"\n'
                                "fmu_output_scale = 1e6\n")
            assert fmu.name in text, name
            (folder / name).write_text(text)
    out = tmp_path / "report"
    assert main(["report", "--scenarios", str(folder), "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert FULL_MODE not in report
    assert fmu.name in report
    assert "`scenarios/square_cs.toml`" not in report
    # no true plant: no nu-gaps to one (they were computed against G10 as plant_index 0)
    from cosim.report import NO_TRUE_PLANT

    assert NO_TRUE_PLANT in report and not (out / "estimation_sine2.png").exists()
