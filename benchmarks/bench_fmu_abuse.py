"""The plant FMU under abuse: figures for the README's reliability section.

Builds the plant FMU and runs the harness of ``tests/test_reliability_fmu.py`` in subprocesses:
random ``fmi2DoStep`` calls through fmpy (30 % NaN / inf / +-1e308 / denormal voltages, 2 % bad
step sizes) and repeated instantiate / step / state get-serialise-set-free / free cycles.
Prints calls, refused calls, non-finite outputs with OK status, calls per second, and the RSS
before and after the cycles.  Not a test: nothing is asserted.

    python benchmarks/bench_fmu_abuse.py [--calls 1000000] [--cycles 2000]
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cosim.fmu.build import build_plant_fmu

ROOT = Path(__file__).resolve().parent.parent


def load_harness() -> str:
    spec = importlib.util.spec_from_file_location(
        "test_reliability_fmu", ROOT / "tests" / "test_reliability_fmu.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.HARNESS


def run(script: Path, fmu: Path, mode: str, count: int) -> tuple[dict, float]:
    start = time.perf_counter()
    result = subprocess.run([sys.executable, str(script), str(fmu), mode, str(count)],
                            capture_output=True, text=True, timeout=3600)
    elapsed = time.perf_counter() - start
    if result.returncode != 0:
        raise SystemExit(f"{mode}: exit {result.returncode}\n{result.stderr[-3000:]}")
    return json.loads(result.stdout.splitlines()[0]), elapsed


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=1_000_000)
    parser.add_argument("--cycles", type=int, default=2000)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        fmu = build_plant_fmu(Path(tmp) / "fmu")
        script = Path(tmp) / "harness.py"
        script.write_text(load_harness())
        abuse, abuse_s = run(script, fmu, "abuse", args.calls)
        cycles, cycles_s = run(script, fmu, "cycles", args.cycles)
    growth_kb = cycles["after_kb"] - cycles["before_kb"]
    print(f"doStep abuse: {abuse['calls']} calls, {abuse['ok']} OK, {abuse['errors']} refused "
          f"(fmi2Error, {abuse['messages']} log messages), {abuse['bad_outputs']} non-finite "
          f"outputs with OK status, {abuse['restarts']} re-instantiations; "
          f"{abuse['calls'] / abuse_s:,.0f} calls/s (process included)")
    print(f"instantiate/free: {cycles['cycles']} cycles after 200 warm-up, RSS "
          f"{cycles['before_kb']} -> {cycles['after_kb']} kB ({growth_kb:+d} kB, "
          f"{1024 * growth_kb / cycles['cycles']:+.0f} B a cycle); {cycles_s:.1f} s")
    return 0


if __name__ == "__main__":
    from cosim.errors import exit_status_of

    sys.exit(exit_status_of(main, "bench_fmu_abuse.py"))
