"""Tests written for the mutants of the master, the PI bank and the references that the rest of
the suite let through (benchmarks/mutation.py, groups ``master``, ``controllers``, ``signals``)."""

from __future__ import annotations
