"""The plant FMU built with -fsanitize=address,undefined runs a noisy redraw run, refused inputs
and FMU state serialisation in a subprocess (ASan runtime preloaded) with no sanitizer report."""

import os
import subprocess
import sys
import zipfile

import pytest

from cosim.fmu.build import build_plant_fmu

pytestmark = pytest.mark.slow

SCRIPT = """
import math, sys
from cosim.plant.interface import PlantConfig
from cosim.fmu.plant import FmuPlant
from cosim.plant.data import load_plant_set
cfg = PlantConfig(plants=load_plant_set().identified, switch_period_s=0.05, noise_std_um=0.01)
with FmuPlant(cfg, sys.argv[1]) as f:
    for k in range(2000):
        f.step(math.sin(k * 0.01), 1e-3)
        f.read()
    for v, dt in [(math.nan, 1e-3), (math.inf, 1e-3), (1.0, 0.0), (1e308, 1e-3)]:
        try:
            f.step(v, dt)
        except ValueError:
            pass
    s = f.slave.getFMUstate()
    s2 = f.slave.deSerializeFMUstate(f.slave.serializeFMUstate(s))
    f.slave.setFMUstate(s2)
    f.slave.freeFMUstate(s)
    f.slave.freeFMUstate(s2)
print("finished")
"""


def test_sanitized_fmu_runs_without_a_sanitizer_report(tmp_path):
    libasan = subprocess.run(["cc", "-print-file-name=libasan.so"], capture_output=True,
                             text=True).stdout.strip()
    if not os.path.isabs(libasan):
        pytest.skip("the C compiler ships no libasan.so")
    fmu = build_plant_fmu(tmp_path / "fmu", sanitize=True)
    so = tmp_path / "pzt_stage.so"
    so.write_bytes(zipfile.ZipFile(fmu).read("binaries/linux64/pzt_stage.so"))
    needed = subprocess.run(["readelf", "-d", str(so)], capture_output=True, text=True).stdout
    assert "libasan" in needed and "libubsan" in needed  # the build really is instrumented
    script = tmp_path / "run.py"
    script.write_text(SCRIPT)
    env = dict(os.environ, LD_PRELOAD=libasan, ASAN_OPTIONS="detect_leaks=0",
               UBSAN_OPTIONS="print_stacktrace=1")
    result = subprocess.run([sys.executable, str(script), str(fmu)], capture_output=True,
                            text=True, env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "finished" in result.stdout
    for marker in ("AddressSanitizer", "runtime error", "UndefinedBehaviorSanitizer"):
        assert marker not in result.stderr


def test_the_sanitizer_export_says_it_is_a_test_build(tmp_path, capsys):
    """``cosim export fmu --sanitize`` writes an FMU that loads only with the sanitizer runtime
    preloaded: its success message says so, so nobody ships it as the plant."""
    from cosim.cli import main

    assert main(["export", "fmu", "--sanitize", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "validated by fmpy" in out
    assert "note: a sanitizer test build: it loads only with the sanitizer runtime preloaded" in out
    assert main(["export", "fmu", "--out", str(tmp_path)]) == 0
    assert "note:" not in capsys.readouterr().out
