"""The controller FMU's hand-on in C (``fmus/controller/model.c``, ``setModel``), driven from a
small C program compiled with the FMU's own sources: when Cpre's design fails for an accepted
estimate, the bank, the predictor and the guard's model in use stay on the model in use, as
:func:`cosim.loop.master.run_master` undoes the hand-on in Python (the PIs set back)."""

import shutil
import subprocess

import pytest

from cosim.fmu.build import COMPILE_FLAGS, render_sources, writer_for
from cosim.interop import controller_fmu as cf
from cosim.loop.scenario import load_scenario
from cosim.paths import SCENARIOS_DIR

HARNESS = r"""
#include "model.c"
#include <stdio.h>

static int same(const ModelData *a, const ModelData *b) {
    return memcmp(a->model, b->model, sizeof a->model) == 0
        && memcmp(a->kp_act, b->kp_act, sizeof a->kp_act) == 0
        && memcmp(a->ki_act, b->ki_act, sizeof a->ki_act) == 0
        && memcmp(a->arx, b->arx, sizeof a->arx) == 0
        && memcmp(a->cpre_coef, b->cpre_coef, sizeof a->cpre_coef) == 0
        && a->p1 == b->p1 && a->p2 == b->p2 && a->z == b->z && a->k == b->k;
}

int main(void) {
    static ModelInstance comp;
    ModelData *d = &comp.s.data;
    setStartValues(&comp);
    if (initializeModel(&comp) != OK) return 2;
    /* a model in use other than G0, adopted with Cpre designed for it */
    double g1[4] = {d->nominal[0] * 1.04, d->nominal[1] * 1.02, d->nominal[2] * 0.98,
                    d->nominal[3] * 1.01};
    if (!setModel(d, g1)) return 3;
    static ModelData before;
    before = *d;
    /* Cpre's design now fails (a NaN pole) for the next accepted estimate */
    d->cpre_pole = NAN;
    double g2[4] = {d->nominal[0] * 0.97, d->nominal[1] * 1.03, d->nominal[2], d->nominal[3]};
    int adopted = setModel(d, g2);
    d->cpre_pole = before.cpre_pole;
    printf("adopted %d same %d\n", adopted, same(d, &before));
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler")
def test_a_model_cpre_cannot_be_designed_for_leaves_the_c_bank_on_the_model_in_use(tmp_path):
    design = cf.design_from_scenario(load_scenario(SCENARIOS_DIR / "sine2_me_cs_cpre.toml"))
    assert design.precompensator != "off"
    src = tmp_path / "sources"
    render_sources(src, cf.controller_model(design), "test-token")
    (src / "harness.c").write_text(HARNESS)
    writer = writer_for(2)
    program = tmp_path / "harness"
    subprocess.run(["cc", *COMPILE_FLAGS, "-I", str(src),
                    *(f"-D{name}" for name in writer.preprocessor_definitions),
                    "-o", str(program), str(src / "harness.c"), str(src / writer.functions_c),
                    "-lm"], check=True, capture_output=True, text=True)
    result = subprocess.run([str(program)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ["adopted", "0", "same", "1"]
