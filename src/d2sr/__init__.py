"""d2sr: the D2SR method (dense-to-sparse reward switch with network reset) as a
distributed actor-replay-learner service over Zenoh.

Layers, bottom up, each importing only itself and those below it (tests/test_layers.py):
the generated wire code (`d2sr.v1`); the core the services share (`d2sr.core`: rewards,
methods, codec, keys, config, transport, networks, the episode loop); the three services
(`d2sr.actor`, `d2sr.replay`, `d2sr.learner`), which never import one another; the library
(the Python API `d2sr.api`, `d2sr.evaluation`, `d2sr.export`, `d2sr.analysis`,
`d2sr.episode_logs`, `d2sr.training`, `d2sr.experiments`, `d2sr.operations`, `d2sr.router`);
and the commands (`d2sr.cli`), which parse arguments and call the library. This module is the
API's facade: `action, _ = d2sr.load_policy(path).predict(obs)`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from d2sr.core.version import __version__

__all__ = ["PolicyError", "TrainedPolicy", "__version__", "evaluate", "load_policy"]

if TYPE_CHECKING:
    from d2sr.api import PolicyError, TrainedPolicy, evaluate, load_policy


def __getattr__(name: str) -> Any:
    # Imported on first use: `d2sr --version` and the services need no torch or MuJoCo for it.
    if name in ("PolicyError", "TrainedPolicy", "evaluate", "load_policy"):
        from d2sr import api

        return getattr(api, name)
    raise AttributeError(f"module 'd2sr' has no attribute {name!r}")
