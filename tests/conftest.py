"""Session-wide test settings.

The FMU build cache of a test run lives in a temporary folder: ``COSIM_BUILD_DIR`` (honoured by
:func:`cosim.paths.build_root`, hence by ``ensure_plant_fmu``) points there for this process and
every subprocess it starts, so no run reuses (or leaves) builds of another in the project.

Hypothesis draws the same examples on every run (``derandomize``, no example database): a
property test fails the same way each time or not at all.

SIGINT is caught here when the suite starts with it ignored (a background job of a
non-interactive shell: ``pytest ... &``): a child process inherits an ignored signal, and Python
then keeps it ignored, so the interrupt tests' children would never see their Ctrl-C.  A caught
signal is reset to its default across ``exec``, so every child starts with Python's own handler.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import signal
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("cosim", derandomize=True, database=None)
settings.load_profile("cosim")

from cosim.paths import BUILD_DIR_ENV
from mutation_stats import shared_unless_stats_run

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session", autouse=True)
def isolated_build_cache(tmp_path_factory):
    """``$COSIM_BUILD_DIR`` -> a fresh temporary folder for the whole session."""
    folder = tmp_path_factory.mktemp("build_cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(BUILD_DIR_ENV, str(folder))
        yield folder


@dataclasses.dataclass(frozen=True)
class ExportRun:
    """One ``cosim export onnx`` of the shipped bundles: what it returned, wrote and printed,
    and what ``build_all`` handed it (the models and the parity report)."""

    code: int
    out_dir: Path
    stdout: str
    stderr: str
    models: dict
    report: dict


def _export_shipped_bundles(out_dir: Path) -> ExportRun:
    """``cosim export onnx --models models --windows 200 --seed 1`` into ``out_dir``."""
    from cosim.cli import main
    from cosim.estimators import export
    from cosim.paths import MODELS_DIR

    handed = {}
    real_build_all = export.build_all

    def recording_build_all(*args, **kwargs):
        handed["models"], handed["report"] = real_build_all(*args, **kwargs)
        return handed["models"], handed["report"]

    stdout, stderr = io.StringIO(), io.StringIO()
    with pytest.MonkeyPatch.context() as patch, contextlib.redirect_stdout(stdout), \
            contextlib.redirect_stderr(stderr):
        patch.setattr(export, "build_all", recording_build_all)
        code = main(["export", "onnx", "--models", str(MODELS_DIR), "--out", str(out_dir),
                     "--windows", "200", "--seed", "1"])
    return ExportRun(code, out_dir, stdout.getvalue(), stderr.getvalue(),
                     handed.get("models", {}), handed.get("report", {}))


@pytest.fixture(scope="session")
def _shipped_export_once(tmp_path_factory) -> ExportRun:
    return _export_shipped_bundles(tmp_path_factory.mktemp("shipped_export"))


@pytest.fixture
def shipped_export(request, tmp_path_factory) -> ExportRun:
    """The shipped bundles' export, run once for the session and shared by the export tests
    (building the graphs and the Kalman parity take ~7 s; run for each test in mutmut's stats
    run, ``tests/mutation_stats.py``, so that each is selected for the export's mutants)."""
    return shared_unless_stats_run(
        request, "_shipped_export_once",
        lambda: _export_shipped_bundles(tmp_path_factory.mktemp("shipped_export")))
