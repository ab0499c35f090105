"""Helpers shared by the test modules (which never import each other), by role:

- `support.processes`: free ports, service processes, polling, /proc walks, the `d2sr` runner;
- `support.bus`: queries to running services, waiting for a queryable, publishing from a process;
- `support.data`: episodes, batches, the hand-built FetchReach expert, a trained run without training;
- `support.learner`: small TD3 agents and batches for the learner's unit tests;
- `support.oracles`: what the code must give, written again from the contract;
- `support.hostile`: bad inputs, damage and mutations for the fuzzers.

The benchmarks' timer is beside them (tests/bench/timing.py); fixtures are in conftest.py.
Import from the module; `from support import NAME` still finds any of them, for a test
written before the split.
"""

from __future__ import annotations

import importlib

_MODULES = ("processes", "bus", "data", "oracles", "hostile")


def __getattr__(name: str) -> object:
    for module in _MODULES:
        found = importlib.import_module(f"support.{module}")
        if hasattr(found, name) and not name.startswith("_"):
            return getattr(found, name)
    raise AttributeError(f"module 'support' has no attribute {name!r}")
