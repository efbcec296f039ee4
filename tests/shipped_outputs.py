"""The outputs of every shipped scenario, ``cosim report`` and ``cosim design``, as sha256 digests.

Pinned by ``tests/test_shipped_outputs.py`` against ``tests/data/shipped_outputs.json``: a change
of the code that is meant to leave behaviour alone (a refactor) must leave every byte of these
files as it was.  When a change is meant to alter results, regenerate the digests with

    python tests/shipped_outputs.py --write

and say in the commit which outputs changed and why.  Plots are left out: PNG bytes depend on the
installed matplotlib and FreeType, not only on this code.

The bytes also depend on the machine: the runs with model estimation go through onnxruntime's
and OpenBLAS's kernels, which differ from CPU to CPU in the last bits (and the design's
near-optimal gamma carries such bits into design.json's sixth digit).  On an AMD EPYC whose
OpenBLAS runs its Haswell kernels every M.E. scenario's timeseries.csv differed from the digests
pinned on the machine before, while every C.S. and fixed-PI run was the same to the byte.  So
the digests are kept per machine (:func:`machine_signature`: the kernels' CPU type and the
numerical packages' versions); ``--write`` pins them for the machine it runs on, and the test
compares on a machine whose digests are pinned.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MANIFEST = ROOT / "tests" / "data" / "shipped_outputs.json"
PINNED_NAMES = ("timeseries.csv", "metrics.json", "table2.json", "design.json")


def machine_signature() -> str:
    """What the bytes of the outputs depend on besides the code: the CPU kernels OpenBLAS
    picked, whether the CPU has AVX-512 (onnxruntime's kernels), and the numerical packages'
    versions."""
    import platform

    import numpy
    import onnxruntime
    import scipy
    from threadpoolctl import threadpool_info

    cores = sorted({str(info.get("architecture")) for info in threadpool_info()
                    if info.get("internal_api") == "openblas"})
    try:
        flags = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
        avx512 = "avx512f" in flags
    except OSError:
        avx512 = None
    return (f"{platform.machine()} openblas={'+'.join(cores) or 'none'} avx512={avx512} "
            f"numpy={numpy.__version__} scipy={scipy.__version__} "
            f"onnxruntime={onnxruntime.__version__}")


def pinned_for_this_machine() -> dict[str, str] | None:
    """The digests pinned for this machine (:func:`machine_signature`), or None."""
    return json.loads(MANIFEST.read_text(encoding="utf-8")).get(machine_signature())


def _cosim(*args: str, cwd: Path) -> None:
    subprocess.run([sys.executable, "-m", "cosim.cli", *args], cwd=cwd, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)


def compute_digests(work_dir: Path) -> dict[str, str]:
    """Run every shipped scenario, the report and the design into ``work_dir``; digest them."""
    scenarios = sorted(str(p) for p in (ROOT / "scenarios").glob("*.toml"))
    _cosim("run", *scenarios, "--out", str(work_dir / "results"), cwd=ROOT)
    _cosim("report", "--out", str(work_dir / "report"), cwd=ROOT)
    _cosim("design", "--json", str(work_dir / "design.json"), cwd=ROOT)
    digests = {}
    for path in sorted(work_dir.rglob("*")):
        if path.is_file() and path.name in PINNED_NAMES:
            digests[path.relative_to(work_dir).as_posix()] = hashlib.sha256(
                path.read_bytes()).hexdigest()
    return digests


def main(argv: list[str]) -> int:
    with tempfile.TemporaryDirectory() as tmp:
        digests = compute_digests(Path(tmp))
    if "--write" in argv:
        # a change meant to alter results makes every other machine's digests stale: only this
        # machine's are kept
        pinned = {machine_signature(): digests}
        MANIFEST.write_text(json.dumps(pinned, indent=2, sort_keys=True) + "\n", encoding="utf-8")
        print(f"wrote {len(digests)} digests for {machine_signature()} to "
              f"{MANIFEST.relative_to(ROOT)}")
    else:
        print(json.dumps(digests, indent=2, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
