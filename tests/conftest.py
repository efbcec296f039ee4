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

import signal

import pytest
from hypothesis import settings

settings.register_profile("cosim", derandomize=True, database=None)
settings.load_profile("cosim")

from cosim.paths import BUILD_DIR_ENV

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session", autouse=True)
def isolated_build_cache(tmp_path_factory):
    """``$COSIM_BUILD_DIR`` -> a fresh temporary folder for the whole session."""
    folder = tmp_path_factory.mktemp("build_cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv(BUILD_DIR_ENV, str(folder))
        yield folder
