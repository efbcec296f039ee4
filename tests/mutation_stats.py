"""Fixtures shared across tests, except in mutmut's stats run (``benchmarks/mutation.py``).

mutmut selects, for each mutant, the tests that called the mutated function; it learns which
in its stats run (``MUTANT_UNDER_TEST=stats``).  A result made once and shared (a module or
session fixture) is made from the first test that asks for it only, so the other tests that
read it would never be given that function's mutants.  In the stats run the result is made
again for every test that reads it; in every other run (and in the mutants' own runs) it is
shared as usual.
"""

from __future__ import annotations

import os


def in_mutmut_stats_run() -> bool:
    """Whether this is mutmut's stats run."""
    return os.environ.get("MUTANT_UNDER_TEST") == "stats"


def shared_unless_stats_run(request, once_fixture: str, make):
    """``make()`` in mutmut's stats run, else the value of the shared fixture ``once_fixture``
    (which makes it once)."""
    return make() if in_mutmut_stats_run() else request.getfixturevalue(once_fixture)
